"""Alhazen's problem on the mirror sphere, against ray tracing and brute-force minimisation."""

from __future__ import annotations

import numpy as np
import pytest

from usdrelight.optics import alhazen
from usdrelight.optics.alhazen import (
    quartic_roots_aberth,
    quartic_roots_eigvals,
    scene_points_to_pixels,
    solve_plane_angles,
    solve_reflection_points,
)
from usdrelight.optics.camera import Intrinsics, look_at_rotation
from usdrelight.optics.mirror_sphere import blind_cone_visible, intersect_sphere, reflect, reflect_pixels

#: The acceptance bound of the brief: the reflected ray passes within this · |p − S| of p.
MISS_BOUND = 1e-6
INTRINSICS = Intrinsics(focal_length=85.0, horizontal_aperture=36.0, vertical_aperture=24.0, width=1200, height=800)


def _unit(vectors):
    return vectors / np.linalg.norm(vectors, axis=-1, keepdims=True)


def _random_units(rng, n):
    return _unit(rng.normal(size=(n, 3)))


def _perpendicular_units(rng, axes):
    other = rng.normal(size=axes.shape)
    other -= np.sum(other * axes, 1)[:, None] * axes
    return _unit(other)


def random_visible_configurations(rng, n, *, visibility_fraction=(0.0, 1.0)):
    """c = D/R in [1.5, 50], |p − S|/R in [1.2, 80], δ a fraction of the visibility limit."""
    sphere_radius = rng.uniform(0.05, 4.0, n)
    sphere_center = rng.uniform(-10.0, 10.0, (n, 3))
    c = rng.uniform(1.5, 50.0, n)
    rho = rng.uniform(1.2, 80.0, n)
    e1 = _random_units(rng, n)
    e2 = _perpendicular_units(rng, e1)
    limit = np.arccos(1.0 / c) + np.arccos(1.0 / rho)
    delta = rng.uniform(*visibility_fraction, n) * limit
    camera_center = sphere_center + (c * sphere_radius)[:, None] * e1
    scene_points = sphere_center + (rho * sphere_radius)[:, None] * (
        np.cos(delta)[:, None] * e1 + np.sin(delta)[:, None] * e2
    )
    return camera_center, sphere_center, sphere_radius, scene_points


def relative_miss(reflection_points, camera_center, sphere_center, sphere_radius, scene_points):
    """Distance of p from the ray C -> q reflected at q, over |p − S|; +inf if p is behind the ray."""
    incoming = _unit(reflection_points - camera_center)
    normals = (reflection_points - sphere_center) / np.reshape(sphere_radius, (-1, 1))
    reflected = reflect(incoming, normals)
    to_point = scene_points - reflection_points
    along = np.sum(to_point * reflected, 1)
    miss = np.linalg.norm(to_point - along[:, None] * reflected, axis=1)
    miss = np.where(along > 0, miss, np.inf)
    return miss / np.linalg.norm(scene_points - sphere_center, axis=1)


def test_reflected_rays_pass_through_the_scene_points_for_1e5_random_configurations():
    rng = np.random.default_rng(20240601)
    camera_center, sphere_center, sphere_radius, scene_points = random_visible_configurations(rng, 100_000)
    assert blind_cone_visible(scene_points, camera_center, sphere_center, sphere_radius).all()
    reflection_points, valid = solve_reflection_points(scene_points, camera_center, sphere_center, sphere_radius)
    assert valid.all()
    np.testing.assert_allclose(np.linalg.norm(reflection_points - sphere_center, axis=1), sphere_radius, rtol=1e-12)
    miss = relative_miss(reflection_points, camera_center, sphere_center, sphere_radius, scene_points)
    assert miss.max() < MISS_BOUND
    # the camera sees the reflection point: q is on the camera-facing side
    assert (np.sum((reflection_points - sphere_center) * (camera_center - reflection_points), 1) > 0).all()


@pytest.mark.parametrize("distance_over_radius", [1.5, 4.0, 50.0])
def test_forward_model_of_the_computed_pixel_reaches_the_scene_point(distance_over_radius):
    rng = np.random.default_rng(int(distance_over_radius * 10))
    sphere_center, sphere_radius = np.array([1.0, 0.5, -2.0]), 0.3
    camera_center = sphere_center + distance_over_radius * sphere_radius * _unit(np.array([0.2, 0.3, 1.0]))
    rotation = look_at_rotation(camera_center, sphere_center)
    n = 20_000
    rho = rng.uniform(1.2, 80.0, n)
    scene_points = sphere_center + (rho * sphere_radius)[:, None] * _random_units(rng, n)
    pixels, valid = scene_points_to_pixels(scene_points, INTRINSICS, rotation, camera_center, sphere_center, sphere_radius)
    visible = blind_cone_visible(scene_points, camera_center, sphere_center, sphere_radius)
    assert np.array_equal(valid, visible)
    assert np.isnan(pixels[~valid]).all()
    points, directions, hit = reflect_pixels(pixels[valid], INTRINSICS, rotation, camera_center, sphere_center, sphere_radius)
    assert hit.all()
    to_point = scene_points[valid] - points
    along = np.sum(to_point * directions, 1)
    miss = np.linalg.norm(to_point - along[:, None] * directions, axis=1)
    # A pixel carries ~1e-16 relative error; the sphere magnifies it by about D/R near the limb.
    scale = np.linalg.norm(scene_points[valid] - sphere_center, axis=1) * max(1.0, distance_over_radius)
    assert (along > 0).all()
    assert (miss / scale).max() < MISS_BOUND


def test_inverse_recovers_reflection_points_generated_by_forward_ray_tracing():
    """Independent truth: trace random camera rays, pick p on the reflected ray, solve back."""
    rng = np.random.default_rng(7)
    n = 50_000
    sphere_center, sphere_radius = np.zeros(3), 1.0
    camera_center = np.array([0.0, 0.0, 6.0])
    axis = np.array([0.0, 0.0, -1.0])
    cone = np.arcsin(sphere_radius / 6.0) * np.sqrt(rng.uniform(0.0, 0.999, n))
    azimuth = rng.uniform(0.0, 2 * np.pi, n)
    directions = np.stack([np.sin(cone) * np.cos(azimuth), np.sin(cone) * np.sin(azimuth), -np.cos(cone)], 1)
    assert np.allclose(directions @ axis, np.cos(cone))
    origins = np.tile(camera_center, (n, 1))
    t, hit = intersect_sphere(origins, directions, sphere_center, sphere_radius)
    truth = origins + t[:, None] * directions
    reflected = reflect(directions, truth)
    scene_points = truth + rng.uniform(0.3, 60.0, n)[:, None] * reflected
    outside = np.linalg.norm(scene_points, axis=1) > 1.2
    reflection_points, valid = solve_reflection_points(scene_points[outside], camera_center, sphere_center, sphere_radius)
    assert hit.all() and valid.all()
    np.testing.assert_allclose(reflection_points, truth[outside], atol=1e-9)


def _path_length(theta, c, P):
    z = np.exp(1j * theta)
    return np.abs(c - z) + np.abs(P - z)


def test_plane_angles_match_brute_force_minimisation_of_the_path_length():
    """Fermat: on a convex mirror the reflection minimises |C − q| + |q − p| over the visible arc."""
    rng = np.random.default_rng(11)
    n = 400
    c = rng.uniform(1.5, 50.0, n)
    rho = rng.uniform(1.2, 80.0, n)
    delta = rng.uniform(0.0, 1.0, n) * (np.arccos(1 / c) + np.arccos(1 / rho))
    theta, valid = solve_plane_angles(c, rho, delta)
    assert valid.all()
    P = rho * np.exp(1j * delta)
    # dense grid over [0, δ], then golden-section refinement around the best sample
    samples = np.linspace(0.0, 1.0, 4001)[None, :] * delta[:, None]
    best = np.argmin(_path_length(samples, c[:, None], P[:, None]), axis=1)
    step = delta / 4000
    low = np.maximum(samples[np.arange(n), best] - step, 0.0)
    high = np.minimum(samples[np.arange(n), best] + step, delta)
    golden = (np.sqrt(5) - 1) / 2
    for _ in range(80):
        a = high - golden * (high - low)
        b = low + golden * (high - low)
        left_better = _path_length(a, c, P) < _path_length(b, c, P)
        high = np.where(left_better, b, high)
        low = np.where(left_better, low, a)
    brute_force = 0.5 * (low + high)
    # path length is flat to second order at the minimum: agreement to ~sqrt(eps)
    np.testing.assert_allclose(theta, brute_force, atol=1e-6)


def test_reflection_points_match_dense_sampling_of_the_sphere():
    rng = np.random.default_rng(3)
    count = 200_000
    # Fibonacci sphere: near-uniform samples, spacing about sqrt(4π / count) radians
    k = np.arange(count) + 0.5
    polar = np.arccos(1 - 2 * k / count)
    azimuth = np.pi * (1 + 5**0.5) * k
    samples = np.stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar)], 1)
    spacing = np.sqrt(4 * np.pi / count)
    camera_center, sphere_center, sphere_radius, scene_points = random_visible_configurations(
        rng, 12, visibility_fraction=(0.0, 0.9)
    )
    reflection_points, valid = solve_reflection_points(scene_points, camera_center, sphere_center, sphere_radius)
    assert valid.all()
    for i in range(12):
        q = sphere_center[i] + sphere_radius[i] * samples
        seen = (np.sum(samples * (camera_center[i] - q), 1) > 0) & (np.sum(samples * (scene_points[i] - q), 1) > 0)
        length = np.linalg.norm(camera_center[i] - q, axis=1) + np.linalg.norm(scene_points[i] - q, axis=1)
        length[~seen] = np.inf
        nearest = q[np.argmin(length)]
        assert np.linalg.norm(nearest - reflection_points[i]) < 3 * spacing * sphere_radius[i]


def test_quartic_solvers_agree_and_roots_satisfy_the_quartic():
    rng = np.random.default_rng(5)
    c = rng.uniform(1.5, 50.0, 2000)
    P = rng.uniform(1.2, 80.0, 2000) * np.exp(1j * rng.uniform(0, np.pi, 2000))
    for roots in (quartic_roots_aberth(c, P), quartic_roots_eigvals(c, P)):
        value = (c * np.conj(P))[:, None] * roots**4 - (c + np.conj(P))[:, None] * roots**3 + (c + P)[:, None] * roots - (c * P)[:, None]
        scale = np.abs(c * P)[:, None] * np.maximum(np.abs(roots), 1.0) ** 4
        assert (np.abs(value) / scale).max() < 1e-12
    aberth = np.sort_complex(np.round(quartic_roots_aberth(c, P), 8))
    eigvals = np.sort_complex(np.round(quartic_roots_eigvals(c, P), 8))
    assert np.mean(np.abs(aberth - eigvals) < 1e-6) > 0.99      # (rounding can split near ties)
    theta_aberth, valid_aberth = solve_plane_angles(c, np.abs(P), np.angle(P), method="aberth")
    theta_eigvals, valid_eigvals = solve_plane_angles(c, np.abs(P), np.angle(P), method="eigvals")
    theta_halley, valid_halley = solve_plane_angles(c, np.abs(P), np.angle(P), method="halley")
    assert np.array_equal(valid_aberth, valid_eigvals) and np.array_equal(valid_aberth, valid_halley)
    np.testing.assert_allclose(theta_aberth[valid_aberth], theta_eigvals[valid_eigvals], atol=1e-12)
    np.testing.assert_allclose(theta_halley[valid_halley], theta_aberth[valid_aberth], atol=1e-12)


# ------------------------------------------------------------------------------------------------
# the default Halley solver against the quartic path (its fallback)
# ------------------------------------------------------------------------------------------------


def test_halley_and_quartic_paths_agree_on_1e5_random_configurations():
    rng = np.random.default_rng(21)
    camera_center, sphere_center, sphere_radius, scene_points = random_visible_configurations(rng, 100_000)
    info = {}
    halley, valid_halley = solve_reflection_points(scene_points, camera_center, sphere_center, sphere_radius, info=info)
    aberth, valid_aberth = solve_reflection_points(
        scene_points, camera_center, sphere_center, sphere_radius, method="aberth"
    )
    assert valid_halley.all() and valid_aberth.all()
    assert info["fallbacks"] <= 10                                   # measured: 0
    np.testing.assert_allclose(halley, aberth, rtol=0, atol=1e-12 * sphere_radius.max())
    miss = relative_miss(halley, camera_center, sphere_center, sphere_radius, scene_points)
    assert miss.max() < 1e-12                                        # machine precision, not just the bound


def test_near_the_visibility_limit_halley_matches_the_exact_visibility_and_the_quartic_path():
    rng = np.random.default_rng(22)
    n = 20_000
    c = rng.uniform(1.5, 50.0, n)
    rho = rng.uniform(1.2, 80.0, n)
    limit = np.arccos(1.0 / c) + np.arccos(1.0 / rho)
    # approaching the limit from inside, exactly at it, one ulp and a little beyond it
    gaps = np.concatenate([10.0 ** rng.uniform(-15, -2, n - 4 * (n // 8)), np.zeros(n // 8)])
    delta = np.concatenate([limit[: gaps.size] * (1 - gaps), np.nextafter(limit[-3 * (n // 8):-2 * (n // 8)], 4.0),
                            limit[-2 * (n // 8):] * (1 + 10.0 ** rng.uniform(-14, -6, 2 * (n // 8)))])
    inside = delta <= limit
    info = {}
    theta, valid = solve_plane_angles(c, rho, delta, info=info)
    theta_aberth, valid_aberth = solve_plane_angles(c, rho, delta, method="aberth")
    assert np.array_equal(valid, inside) and np.array_equal(valid_aberth, inside)
    assert np.isnan(theta[~valid]).all()
    z = np.exp(1j * theta[valid])
    P = rho[valid] * np.exp(1j * delta[valid])
    g = np.imag((c[valid] - z) * (P - z) / z**2)
    assert (np.abs(g) / (np.abs(c[valid] - z) * rho[valid])).max() < 1e-9
    # away from the double root at grazing both paths give θ to machine precision
    clear = valid & (limit - delta > 1e-6)
    np.testing.assert_allclose(theta[clear], theta_aberth[clear], atol=1e-12)


def test_the_single_precision_solve_keeps_the_decisions_and_reflects_within_its_tolerance():
    """solve_plane_cosines(single=True), the lat-long registration's solve: the same valid points as
    the float64 solve (visibility stays float64; uncertified points take the float64 fallback), θ
    within 1e-6 rad, and the reflected ray within SINGLE_MISS_TOLERANCE·|p − S| of p -- over the
    whole domain, near-sphere points and cameras (ρ, c down to 1.01) and the visibility limit."""
    rng = np.random.default_rng(24)
    n = 60_000
    c = np.concatenate([rng.uniform(1.5, 50.0, n // 2), rng.uniform(1.01, 3.0, n // 2)])
    rho = np.concatenate([rng.uniform(1.2, 80.0, n // 2), rng.uniform(1.01, 3.0, n // 2)])
    limit = np.arccos(1.0 / c) + np.arccos(1.0 / rho)
    fraction = np.concatenate([rng.uniform(0.0, 1.1, n - 2000), 1.0 - 10.0 ** rng.uniform(-12, -3, 2000)])
    delta = np.minimum(fraction * limit, np.pi)
    delta[:50] = 0.0                                                      # on the axis, in front
    cos_delta, sin_delta = np.cos(delta), np.sin(delta)
    sin_delta[:50] = 0.0
    info = {}
    cos_double, sin_double, valid_double = alhazen.solve_plane_cosines(c, rho, cos_delta, sin_delta)
    cos_single, sin_single, valid_single = alhazen.solve_plane_cosines(c, rho, cos_delta, sin_delta, single=True,
                                                                       info=info)
    assert np.array_equal(valid_single, valid_double)
    assert 0.6 < valid_double.mean() < 0.99                                # both sides of the limit
    assert cos_single.dtype == np.float64 and np.isnan(cos_single[~valid_single]).all()
    theta_double = np.arctan2(sin_double[valid_double], cos_double[valid_double])
    theta_single = np.arctan2(sin_single[valid_single], cos_single[valid_single])
    error = np.abs(theta_single - theta_double)
    print(f"single precision: max |Δθ| {error.max():.2e} rad, {info['fallbacks']} of {n} to the float64 fallback")
    assert error.max() < 1e-6
    z = np.exp(1j * theta_single)
    P = rho[valid_single] * np.exp(1j * delta[valid_single])
    miss = np.abs(np.imag((c[valid_single] - z) * (P - z) / z**2)) / (np.abs(c[valid_single] - z) * rho[valid_single])
    assert miss.max() <= alhazen.SINGLE_MISS_TOLERANCE
    assert info["fallbacks"] < 0.05 * n                                    # the float32 path does the work


def test_points_that_do_not_converge_fall_back_to_the_quartic_path(monkeypatch):
    rng = np.random.default_rng(23)
    camera_center, sphere_center, sphere_radius, scene_points = random_visible_configurations(rng, 5000)
    reference, _ = solve_reflection_points(scene_points, camera_center, sphere_center, sphere_radius)
    monkeypatch.setattr(alhazen, "HALLEY_ITERATIONS", 0)             # only the far-field start
    info = {}
    reflection_points, valid = solve_reflection_points(scene_points, camera_center, sphere_center, sphere_radius, info=info)
    assert info["fallbacks"] > 4000                                   # nearly all, solved by Aberth
    assert valid.all()
    np.testing.assert_allclose(reflection_points, reference, atol=1e-12 * sphere_radius.max())


def test_plane_angles_outside_the_domain_are_invalid_and_unknown_methods_raise():
    c = np.array([8.0, 8.0, 8.0, 8.0, np.nan, 8.0, 1.0])
    rho = np.array([3.0, 3.0, 3.0, 3.0, 3.0, np.inf, 3.0])
    delta = np.array([0.5, -0.1, 2 * np.pi - 0.5, np.nan, 0.5, 0.5, 0.5])
    theta, valid = solve_plane_angles(c, rho, delta)
    assert valid.tolist() == [True] + [False] * 6
    assert np.isnan(theta[1:]).all()
    with pytest.raises(ValueError):
        solve_plane_angles(c, rho, delta, method="newton-raphson")
    with pytest.raises(ValueError):
        solve_reflection_points(np.ones((2, 3)), CAMERA_CENTER, SPHERE_CENTER, SPHERE_RADIUS, method="roots")


# ------------------------------------------------------------------------------------------------
# degenerate and invalid cases (module docstring of alhazen.py)
# ------------------------------------------------------------------------------------------------

SPHERE_CENTER = np.array([0.5, 1.0, -3.0])
SPHERE_RADIUS = 0.25
CAMERA_CENTER = SPHERE_CENTER + np.array([0.0, 0.0, 2.0])     # c = 8, looking along -Z


def test_point_on_the_axis_in_front_reflects_at_the_point_facing_the_camera():
    scene_points = SPHERE_CENTER + np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 5.0], [0.0, 0.0, 2.0]])  # last: at C
    reflection_points, valid = solve_reflection_points(scene_points, CAMERA_CENTER, SPHERE_CENTER, SPHERE_RADIUS)
    assert valid.all()
    np.testing.assert_allclose(reflection_points, np.tile(SPHERE_CENTER + [0, 0, SPHERE_RADIUS], (3, 1)), atol=1e-15)


def test_point_on_the_axis_behind_the_sphere_is_blind():
    scene_points = SPHERE_CENTER + np.array([[0.0, 0.0, -1.0], [0.0, 0.0, -40.0]])
    reflection_points, valid = solve_reflection_points(scene_points, CAMERA_CENTER, SPHERE_CENTER, SPHERE_RADIUS)
    assert not valid.any() and np.isnan(reflection_points).all()


def test_points_inside_on_the_surface_or_non_finite_are_invalid():
    scene_points = np.array(
        [
            SPHERE_CENTER,
            SPHERE_CENTER + [0.1, 0.0, 0.1],
            SPHERE_CENTER + [0.0, SPHERE_RADIUS, 0.0],     # on the surface
            [np.nan, 0.0, 0.0],
            [np.inf, 1.0, 0.0],
        ]
    )
    reflection_points, valid = solve_reflection_points(scene_points, CAMERA_CENTER, SPHERE_CENTER, SPHERE_RADIUS)
    assert not valid.any() and np.isnan(reflection_points).all()


def test_camera_inside_the_sphere_gives_nothing():
    scene_points = SPHERE_CENTER + np.array([[0.0, 0.0, 2.0], [1.0, 1.0, 1.0]])
    _, valid = solve_reflection_points(scene_points, SPHERE_CENTER + [0.0, 0.1, 0.0], SPHERE_CENTER, SPHERE_RADIUS)
    assert not valid.any()


def test_grazing_point_at_the_visibility_limit_reflects_at_the_tangent_point():
    """p on the continuation of a tangent ray from C: the reflection point is the tangent point."""
    c = 8.0
    tangent_theta = np.arccos(1 / c)                                  # where C's tangent touches
    distances = np.array([0.5, 3.0, 30.0]) * SPHERE_RADIUS
    tangent_point = np.array([np.sin(tangent_theta), 0.0, np.cos(tangent_theta)])      # S->C is +Z
    along_tangent = _unit(tangent_point * SPHERE_RADIUS - (CAMERA_CENTER - SPHERE_CENTER))
    scene_points = SPHERE_CENTER + tangent_point * SPHERE_RADIUS + distances[:, None] * along_tangent
    reflection_points, valid = solve_reflection_points(scene_points, CAMERA_CENTER, SPHERE_CENTER, SPHERE_RADIUS)
    assert valid.all()
    # θ is determined only to ~sqrt(eps) at a double root; the ray still passes through p
    np.testing.assert_allclose(reflection_points, np.tile(SPHERE_CENTER + tangent_point * SPHERE_RADIUS, (3, 1)), atol=1e-6)
    miss = relative_miss(reflection_points, CAMERA_CENTER, SPHERE_CENTER, SPHERE_RADIUS, scene_points)
    assert miss.max() < MISS_BOUND
    # just beyond the limit (rotated further round the sphere) the point is blind
    beyond = 1e-7
    rotation = np.array([[np.cos(beyond), 0, np.sin(beyond)], [0, 1, 0], [-np.sin(beyond), 0, np.cos(beyond)]])
    rotated = SPHERE_CENTER + (scene_points - SPHERE_CENTER) @ rotation.T
    _, valid_beyond = solve_reflection_points(rotated, CAMERA_CENTER, SPHERE_CENTER, SPHERE_RADIUS)
    assert not valid_beyond.any()


def test_no_valid_but_wrong_over_random_points_anywhere():
    rng = np.random.default_rng(99)
    n = 100_000
    half_widths = np.where(rng.uniform(size=(n, 1)) < 0.5, 2.0, 20.0) * SPHERE_RADIUS   # near and far
    scene_points = SPHERE_CENTER + rng.uniform(-1.0, 1.0, (n, 3)) * half_widths
    reflection_points, valid = solve_reflection_points(scene_points, CAMERA_CENTER, SPHERE_CENTER, SPHERE_RADIUS)
    visible = blind_cone_visible(scene_points, CAMERA_CENTER, SPHERE_CENTER, SPHERE_RADIUS)
    assert np.array_equal(valid, visible)
    assert (~valid).sum() > 5000 and valid.sum() > 50_000          # both kinds well represented
    miss = relative_miss(reflection_points[valid], CAMERA_CENTER, SPHERE_CENTER, SPHERE_RADIUS, scene_points[valid])
    assert miss.max() < MISS_BOUND                                  # the fraction valid-but-wrong is 0
    assert np.isnan(reflection_points[~valid]).all()


def test_per_point_camera_centres_broadcast_like_a_single_camera():
    rng = np.random.default_rng(4)
    scene_points = SPHERE_CENTER + 3.0 * _random_units(rng, 1000)
    single, valid_single = solve_reflection_points(scene_points, CAMERA_CENTER, SPHERE_CENTER, SPHERE_RADIUS)
    per_point, valid_per_point = solve_reflection_points(
        scene_points, np.tile(CAMERA_CENTER, (1000, 1)), SPHERE_CENTER, SPHERE_RADIUS
    )
    assert np.array_equal(valid_single, valid_per_point)
    np.testing.assert_array_equal(single[valid_single], per_point[valid_single])


def test_reflection_points_are_smooth_in_the_camera_centre():
    """Central differences in C converge (the polish reaches machine precision, no root jumps)."""
    rng = np.random.default_rng(8)
    camera_center, sphere_center, sphere_radius, scene_points = random_visible_configurations(
        rng, 200, visibility_fraction=(0.05, 0.9)
    )
    jacobians = []
    for step in (1e-4, 1e-5):
        offsets = step * sphere_radius[:, None] * np.eye(3)[0]
        plus, _ = solve_reflection_points(scene_points, camera_center + offsets, sphere_center, sphere_radius)
        minus, _ = solve_reflection_points(scene_points, camera_center - offsets, sphere_center, sphere_radius)
        jacobians.append((plus - minus) / (2 * offsets[:, :1]))
    np.testing.assert_allclose(jacobians[0], jacobians[1], atol=1e-5)


def test_scene_points_to_pixels_flags_blind_points_and_lands_on_the_sphere_disc():
    rotation = look_at_rotation(CAMERA_CENTER, SPHERE_CENTER)
    scene_points = SPHERE_CENTER + np.array([[0.0, 0.0, 1.0], [3.0, 0.0, 0.0], [0.0, 0.0, -3.0], [0.0, 0.0, 0.1]])
    pixels, valid = scene_points_to_pixels(scene_points, INTRINSICS, rotation, CAMERA_CENTER, SPHERE_CENTER, SPHERE_RADIUS)
    assert valid.tolist() == [True, True, False, False]
    np.testing.assert_allclose(pixels[0], [INTRINSICS.width / 2, INTRINSICS.height / 2], atol=1e-9)
    # a point to the +X side of the sphere appears right of centre, inside the disc of radius f·tan(asin(R/D))
    fx, _ = INTRINSICS.pixel_focal
    disc_radius = fx * np.tan(np.arcsin(SPHERE_RADIUS / 2.0))
    assert INTRINSICS.width / 2 < pixels[1, 0] < INTRINSICS.width / 2 + disc_radius
    assert pixels[1, 1] == pytest.approx(INTRINSICS.height / 2, abs=1e-9)
    assert np.isnan(pixels[2:]).all()
