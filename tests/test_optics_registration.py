"""Lightprobe registration (paper 4.2 and the exact-model refinement) on forward-traced data.

Independent truth: correspondences are made by forward ray tracing, never by the Alhazen inverse:
random pixels inside the sphere's outline -> camera ray -> mirror reflection
(mirror_sphere.reflect_pixels) -> first hit on the walls of a 4 × 3 × 3.5 m box room. The pair
(scene point, pixel) is then exact.
"""

from __future__ import annotations

import numpy as np
import pytest

from usdrelight.errors import CalibrationError
from usdrelight.optics.alhazen import scene_points_to_pixels
from usdrelight.optics.camera import Intrinsics, look_at_rotation
from usdrelight.optics.mirror_sphere import reflect_pixels
from usdrelight.calibration.sphere_outline import SphereOutline, project_sphere_outline
from usdrelight.calibration.probe_pose import (
    calibrate_probe,
    linear_registration,
    ransac_registration,
    refine_registration,
    sphere_center_lower_bound,
)

SPHERE_RADIUS = 0.05                                    # m
ROOM_MIN = np.array([-2.0, 0.0, -1.75])                 # 4 × 3 × 3.5 m, Y up
ROOM_MAX = np.array([2.0, 3.0, 1.75])
CORRESPONDENCES = 20


def room_hits(origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """First hit of rays (starting inside) with the walls of the box room: (n, 3)."""
    with np.errstate(divide="ignore"):
        t_planes = np.where(directions > 0, (ROOM_MAX - origins) / directions, (ROOM_MIN - origins) / directions)
    return origins + np.min(t_planes, axis=1)[:, None] * directions


def make_probe(seed: int, n: int = CORRESPONDENCES):
    """A synthetic probe: camera, sphere, intrinsics, exact outline and forward-traced pairs."""
    rng = np.random.default_rng(seed)
    sphere_center = np.array([rng.uniform(-0.8, 0.8), rng.uniform(0.8, 1.6), rng.uniform(-0.6, 0.6)])
    distance = rng.uniform(0.5, 1.5)
    azimuth, elevation = rng.uniform(0, 2 * np.pi), rng.uniform(-0.3, 0.4)
    view = np.array([np.cos(elevation) * np.cos(azimuth), np.sin(elevation), np.cos(elevation) * np.sin(azimuth)])
    camera_center = sphere_center + distance * view
    # aim a little beside the sphere, so that it is off the optical axis
    target = sphere_center + rng.normal(0, 0.01 * distance, 3)
    camera_rotation = look_at_rotation(camera_center, target)
    # a lens that makes the sphere about 60% of the image height
    height = 900
    half_angle = np.arcsin(SPHERE_RADIUS / distance)
    focal_px = 0.3 * height / np.tan(half_angle)
    intrinsics = Intrinsics(focal_length=focal_px * 24.0 / height, horizontal_aperture=32.0,
                            vertical_aperture=24.0, width=1200, height=height)
    sphere_camera = camera_rotation.T @ (sphere_center - camera_center)
    center, semi_axes, angle = project_sphere_outline(sphere_camera, SPHERE_RADIUS, intrinsics)
    outline = SphereOutline(center, semi_axes, angle)
    # random pixels inside the outline (up to 95% of its radius)
    radius_fraction = 0.95 * np.sqrt(rng.uniform(0, 1, n))
    theta = rng.uniform(0, 2 * np.pi, n)
    u = np.array([np.cos(angle), np.sin(angle)])
    v = np.array([-np.sin(angle), np.cos(angle)])
    pixels = (center + (semi_axes[0] * radius_fraction * np.cos(theta))[:, None] * u
              + (semi_axes[1] * radius_fraction * np.sin(theta))[:, None] * v)
    reflection_points, reflected, hit = reflect_pixels(
        pixels, intrinsics, camera_rotation, camera_center, sphere_center, SPHERE_RADIUS
    )
    assert hit.all()
    scene_points = room_hits(reflection_points, reflected)
    return dict(
        scene_points=scene_points, image_points=pixels, intrinsics=intrinsics, outline=outline,
        camera_rotation=camera_rotation, camera_center=camera_center, sphere_center=sphere_center,
        distance=distance,
    )


def calibrate(probe, **kwargs):
    return calibrate_probe(probe["scene_points"], probe["image_points"], probe["intrinsics"], SPHERE_RADIUS,
                           outline=probe["outline"], **kwargs)


def noisy_probe(seed: int, noise_px: float = 1.0, outliers=(3, 11), draw: int = 0):
    """make_probe(seed) with Gaussian click noise and gross outliers; ``draw`` > 0: another noise draw."""
    probe = make_probe(seed)
    rng = np.random.default_rng(seed + 1000 if draw == 0 else [seed, draw])
    image_points = probe["image_points"] + rng.normal(0.0, noise_px, probe["image_points"].shape)
    for index in outliers:                                  # gross outliers: another pixel on the sphere
        shift = rng.uniform(40, 80) * np.array([np.cos(index), np.sin(index)])
        image_points[index] = probe["image_points"][index] + shift
        if np.linalg.norm(image_points[index] - probe["outline"].center) > 0.95 * probe["outline"].semi_axes[1]:
            image_points[index] = probe["image_points"][index] - shift
    probe["image_points"] = image_points
    return probe


# ---- the forward data is what the exact model predicts ------------------------------------------


def test_forward_traced_pairs_agree_with_alhazen():
    probe = make_probe(0)
    pixels, valid = scene_points_to_pixels(
        probe["scene_points"], probe["intrinsics"], probe["camera_rotation"], probe["camera_center"],
        probe["sphere_center"], SPHERE_RADIUS,
    )
    assert valid.all()
    np.testing.assert_allclose(pixels, probe["image_points"], atol=1e-6)


# ---- exact data ---------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_exact_correspondences(seed):
    probe = make_probe(seed)
    result = calibrate(probe)
    center_error = np.linalg.norm(result.sphere_center - probe["sphere_center"])
    camera_error = np.linalg.norm(result.camera_center - probe["camera_center"])
    linear_error = np.linalg.norm(result.linear_sphere_center - probe["sphere_center"])
    print(f"seed {seed}: D={probe['distance']:.2f} m; refined centre error {center_error * 1e3:.4f} mm, "
          f"camera {camera_error * 1e3:.4f} mm; paper linear {linear_error * 1e3:.2f} mm; rms {result.rms_px:.2e} px")
    assert center_error < 2e-3
    assert camera_error < 1e-2
    assert result.inliers.all()
    assert result.method == "outline-cone+linear+ransac+lm"
    rotation_error = np.linalg.norm(result.camera_rotation - probe["camera_rotation"])
    assert rotation_error < 1e-4


def test_reflection_point_linear_is_exact_on_exact_data():
    probe = make_probe(1)
    from usdrelight.calibration.sphere_outline import outline_cone, camera_distance

    axis, half_angle = outline_cone(probe["outline"], probe["intrinsics"])
    distance = camera_distance(half_angle, SPHERE_RADIUS)
    exact = linear_registration(probe["scene_points"], probe["image_points"], probe["intrinsics"], axis, distance,
                                SPHERE_RADIUS, ray_origin="reflection_point")
    assert np.linalg.norm(exact.sphere_center - probe["sphere_center"]) < 1e-8
    paper = linear_registration(probe["scene_points"], probe["image_points"], probe["intrinsics"], axis, distance,
                                SPHERE_RADIUS)
    assert np.all(paper.scales > 0)
    assert paper.singular_values.shape == (12 + CORRESPONDENCES,)


# ---- noise and outliers -------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_noise_and_outliers(seed):
    probe = noisy_probe(seed)
    result = calibrate(probe)
    center_error = np.linalg.norm(result.sphere_center - probe["sphere_center"])
    linear_error = np.linalg.norm(result.linear_sphere_center - probe["sphere_center"])
    camera_error = np.linalg.norm(result.camera_center - probe["camera_center"])
    print(f"seed {seed} (1 px noise + 2 outliers): refined centre error {center_error * 1e3:.2f} mm "
          f"(std {np.round(result.sphere_center_std * 1e3, 2)} mm), camera {camera_error * 1e3:.1f} mm; "
          f"paper linear {linear_error * 1e3:.2f} mm; rms {result.rms_px:.2f} px; inliers {result.inliers.sum()}")
    assert center_error < 1e-2
    assert not result.inliers[3] and not result.inliers[11]
    assert result.inliers.sum() >= CORRESPONDENCES - 3
    assert center_error < linear_error                                   # refined beats the paper's method
    assert np.all(result.sphere_center_std > 0) and np.all(result.sphere_center_std < 1e-2)


def test_refined_beats_linear_on_noisy_inliers():
    probe = noisy_probe(4, outliers=())
    result = calibrate(probe)
    refined = np.linalg.norm(result.sphere_center - probe["sphere_center"])
    linear = np.linalg.norm(result.linear_sphere_center - probe["sphere_center"])
    print(f"1 px noise: refined {refined * 1e3:.2f} mm vs paper linear {linear * 1e3:.2f} mm")
    assert refined < linear


def test_ransac_flags_outliers_and_refine_reports_residuals():
    probe = noisy_probe(5)
    from usdrelight.calibration.sphere_outline import outline_cone, camera_distance

    axis, half_angle = outline_cone(probe["outline"], probe["intrinsics"])
    distance = camera_distance(half_angle, SPHERE_RADIUS)
    ransac = ransac_registration(probe["scene_points"], probe["image_points"], probe["intrinsics"], axis, distance,
                                 SPHERE_RADIUS, seed=3)
    assert not ransac.inliers[3] and not ransac.inliers[11]
    refined = refine_registration(probe["scene_points"], probe["image_points"], probe["intrinsics"],
                                  ransac.pose.camera_rotation, ransac.pose.sphere_center, axis, distance,
                                  SPHERE_RADIUS, inliers=ransac.inliers, loss="cauchy")
    assert refined.converged
    assert refined.residuals_px.shape == (CORRESPONDENCES,)
    assert refined.residuals_px[3] > 10 and refined.residuals_px[11] > 10
    assert refined.rms_px < 3.0


# ---- units and frames -----------------------------------------------------------------------------


def test_centimetres_and_z_up_give_identical_results():
    probe = noisy_probe(6)
    metres = calibrate(probe)
    z_up = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])     # Y-up -> Z-up
    centimetres = calibrate_probe(100.0 * probe["scene_points"] @ z_up.T, probe["image_points"],
                                  probe["intrinsics"], 100.0 * SPHERE_RADIUS, outline=probe["outline"])
    back_center = z_up.T @ centimetres.sphere_center / 100.0
    back_camera = z_up.T @ centimetres.camera_center / 100.0
    scale = np.linalg.norm(metres.sphere_center)
    assert np.linalg.norm(back_center - metres.sphere_center) < 1e-6 * scale
    assert np.linalg.norm(back_camera - metres.camera_center) < 1e-6 * scale
    np.testing.assert_allclose(z_up.T @ centimetres.camera_rotation, metres.camera_rotation, atol=1e-6)
    np.testing.assert_allclose(centimetres.sphere_center_std / 100.0, metres.sphere_center_std[[0, 2, 1]],
                               rtol=1e-3)
    np.testing.assert_allclose(centimetres.residuals_px, metres.residuals_px, rtol=1e-6, atol=1e-9)
    np.testing.assert_array_equal(centimetres.inliers, metres.inliers)


def test_circle_outline_is_accepted():
    probe = make_probe(2)
    outline = probe["outline"]
    result = calibrate_probe(probe["scene_points"], probe["image_points"], probe["intrinsics"], SPHERE_RADIUS,
                             outline=(outline.center, outline.mean_radius), refine_axis=True)
    error = np.linalg.norm(result.sphere_center - probe["sphere_center"])
    print(f"circle outline (off-axis approximation): centre error {error * 1e3:.3f} mm")
    assert error < 5e-3


# ---- errors ---------------------------------------------------------------------------------------


def test_too_few_correspondences():
    probe = make_probe(0)
    with pytest.raises(CalibrationError, match="at least 6"):
        calibrate_probe(probe["scene_points"][:5], probe["image_points"][:5], probe["intrinsics"], SPHERE_RADIUS,
                        outline=probe["outline"])


def test_mismatched_lengths():
    probe = make_probe(0)
    with pytest.raises(CalibrationError, match="pair up"):
        calibrate_probe(probe["scene_points"], probe["image_points"][:-1], probe["intrinsics"], SPHERE_RADIUS,
                        outline=probe["outline"])


@pytest.mark.parametrize("radius", [0.0, -0.05, float("nan")])
def test_bad_sphere_radius(radius):
    probe = make_probe(0)
    with pytest.raises(CalibrationError, match="radius"):
        calibrate_probe(probe["scene_points"], probe["image_points"], probe["intrinsics"], radius,
                        outline=probe["outline"])


@pytest.mark.parametrize("seed", range(3))
def test_without_an_outline_the_cone_comes_from_the_correspondences(seed):
    """No outline (photo rim too weak, nothing authored): the cone of tangent rays is searched
    from the correspondences and refined freely; on exact data the pose is exact."""
    probe = make_probe(seed)
    result = calibrate_probe(probe["scene_points"], probe["image_points"], probe["intrinsics"], SPHERE_RADIUS)
    assert result.method == "correspondence-cone+linear+ransac+lm"
    assert np.linalg.norm(result.sphere_center - probe["sphere_center"]) < 1e-6
    assert np.linalg.norm(result.camera_center - probe["camera_center"]) < 1e-5
    assert result.inliers.all()


def test_without_an_outline_noise_and_outliers_are_still_handled():
    probe = make_probe(1)
    rng = np.random.default_rng(3)
    noisy = probe["image_points"] + rng.normal(0, 1.0, probe["image_points"].shape)
    noisy[[2, 9]] += 40.0
    result = calibrate_probe(probe["scene_points"], noisy, probe["intrinsics"], SPHERE_RADIUS)
    assert not result.inliers[2] and not result.inliers[9]
    # Without the photo's outline, 1 px of click noise leaves D and the sphere's direction less
    # constrained: the Cramér–Rao bound for these 18 clicks is ~16 mm RMS (see test_lower_bound_*).
    assert np.linalg.norm(result.sphere_center - probe["sphere_center"]) < 0.03


# ---- the bound, and reaching it ---------------------------------------------------------------


def _good_clicks(probe, outliers=(3, 11)):
    return np.setdiff1d(np.arange(len(probe["scene_points"])), outliers)


def _numeric_lower_bound(probe, points, outline_exact):
    """Independent CRB: central differences of the Alhazen projection w.r.t. the world pose
    (camera rotation, camera centre, sphere centre; with an exact outline the sphere's camera-space
    position is fixed, C = S − R_c s_cam), 1 px noise."""
    from usdrelight.calibration.probe_pose import _rotation_vectors_to_matrices

    rotation0, camera0, center0 = probe["camera_rotation"], probe["camera_center"], probe["sphere_center"]
    sphere_camera = rotation0.T @ (center0 - camera0)

    def pixels(x):
        rotation = rotation0 @ _rotation_vectors_to_matrices(x[None, :3])[0]
        center = center0 + x[-3:]
        camera = center - rotation @ sphere_camera if outline_exact else camera0 + x[3:6]
        values, valid = scene_points_to_pixels(points, probe["intrinsics"], rotation, camera, center, SPHERE_RADIUS)
        assert valid.all()
        return values.ravel()

    size = 6 if outline_exact else 9
    step = 1e-7
    jacobian = np.stack([(pixels(step * e) - pixels(-step * e)) / (2 * step) for e in np.eye(size)], axis=1)
    return np.linalg.inv(jacobian.T @ jacobian)[-3:, -3:]


@pytest.mark.parametrize("seed", [0, 3])
def test_lower_bound_matches_an_independent_numeric_bound(seed):
    probe = make_probe(seed)
    points = probe["scene_points"][_good_clicks(probe)]
    arguments = (points, probe["intrinsics"], probe["camera_rotation"], probe["camera_center"], probe["sphere_center"],
                 SPHERE_RADIUS)
    exact = sphere_center_lower_bound(*arguments, outline_std_px=0.0)
    free = sphere_center_lower_bound(*arguments, outline_std_px=None)
    np.testing.assert_allclose(exact, _numeric_lower_bound(probe, points, True), rtol=1e-4, atol=1e-12)
    np.testing.assert_allclose(free, _numeric_lower_bound(probe, points, False), rtol=1e-4, atol=1e-12)
    partial = sphere_center_lower_bound(*arguments, outline_std_px=0.2)
    rms = [1e3 * np.sqrt(np.trace(c)) for c in (exact, partial, free)]
    print(f"seed {seed}: CRB √trace, 18 clicks at 1 px: exact outline {rms[0]:.2f} mm, outline to 0.2 px "
          f"{rms[1]:.2f} mm, no outline {rms[2]:.2f} mm")
    assert rms[0] < rms[1] < rms[2]
    # scales with the click noise
    np.testing.assert_allclose(sphere_center_lower_bound(*arguments, noise_px=2.0, outline_std_px=None), 4 * free)


def test_analytic_jacobian_matches_finite_differences():
    """The LM's analytic Jacobian (implicit differentiation of the reflection point) against
    central differences of its own residuals, all 9 parameters and both priors."""
    from usdrelight.calibration.probe_pose import _PoseModel, _PoseState
    from usdrelight.optics.mirror_sphere import tangent_half_angle

    probe = make_probe(2)
    rotation = probe["camera_rotation"]
    offset = rotation.T @ (probe["sphere_center"] - probe["camera_center"])
    distance = float(np.linalg.norm(offset))
    # a pose a little off the truth, and an observed outline a little off too: priors non-zero
    state = _PoseState(rotation, probe["sphere_center"] + 0.003, distance * 1.01, offset / distance)
    observed_axis = state.axis + np.array([0.002, -0.001, 0.0])
    model = _PoseModel(probe["scene_points"], probe["image_points"], probe["intrinsics"], SPHERE_RADIUS, True, True,
                       float(tangent_half_angle(distance, SPHERE_RADIUS)), observed_axis / np.linalg.norm(observed_axis),
                       5.0)
    residuals, valid, cache = model.evaluate(state)
    assert valid.all()
    analytic = model.jacobian(state, cache)
    step = 1e-7
    numeric = np.stack([(model.evaluate(model.step(state, step * e))[0] - model.evaluate(model.step(state, -step * e))[0])
                        / (2 * step) for e in np.eye(model.size)], axis=1)
    assert analytic.shape == numeric.shape == (2 * len(probe["scene_points"]) + 3, 9)
    np.testing.assert_allclose(analytic, numeric, rtol=1e-5, atol=1e-5 * np.abs(numeric).max())


def test_refined_estimate_reaches_the_bound():
    """Monte Carlo over 40 noise draws (1 px, 2 gross outliers): the pipeline's RMS centre error is
    the Cramér–Rao bound's (an efficient estimator), every outlier is flagged, and the reported
    uncertainty agrees with the bound."""
    probe = noisy_probe(1)
    bound = sphere_center_lower_bound(probe["scene_points"][_good_clicks(probe)], probe["intrinsics"],
                                      probe["camera_rotation"], probe["camera_center"], probe["sphere_center"],
                                      SPHERE_RADIUS, outline_std_px=0.0)
    errors, stds = [], []
    for draw in range(1, 41):
        probe = noisy_probe(1, draw=draw)
        result = calibrate(probe)
        assert not result.inliers[3] and not result.inliers[11] and result.inliers.sum() >= 17
        errors.append(result.sphere_center - probe["sphere_center"])
        stds.append(result.sphere_center_std)
    rms = np.sqrt(np.mean(np.sum(np.square(errors), axis=1)))
    print(f"RMS centre error {rms * 1e3:.2f} mm over 40 draws; Cramér–Rao bound {np.sqrt(np.trace(bound)) * 1e3:.2f} mm")
    assert 0.75 < rms / np.sqrt(np.trace(bound)) < 1.3                   # 40 draws: ±11 % (1σ) on the RMS
    np.testing.assert_allclose(np.median(stds, axis=0), np.sqrt(np.diag(bound)), rtol=0.35)


@pytest.mark.parametrize("use_outline", [True, False])
def test_harder_noise_and_more_outliers(use_outline):
    """1.5 px noise and 4 gross outliers of 20 (inlier threshold 4σ = 6 px): every outlier flagged
    and no good click lost, in every draw. The previous RANSAC (minimal 6-point exact-line samples,
    its final re-fit unchecked) failed on 5 of 36 such draws with the outline and 12 without,
    including those below."""
    for seed, draw in [(2, 3), (3, 2), (5, 1), (7, 1), (10, 2)]:
        probe = noisy_probe(seed, noise_px=1.5, outliers=(3, 5, 11, 17), draw=draw)
        result = calibrate_probe(probe["scene_points"], probe["image_points"], probe["intrinsics"], SPHERE_RADIUS,
                                 outline=probe["outline"] if use_outline else None, ransac_threshold_px=6.0)
        assert np.array_equal(np.flatnonzero(~result.inliers), [3, 5, 11, 17]), (seed, draw)
        assert np.linalg.norm(result.sphere_center - probe["sphere_center"]) < 0.06


def _exact_pixels(probe, scene_points):
    pixels, valid = scene_points_to_pixels(scene_points, probe["intrinsics"], probe["camera_rotation"],
                                           probe["camera_center"], probe["sphere_center"], SPHERE_RADIUS)
    assert valid.all()
    return pixels


def test_collinear_points():
    probe = make_probe(0)
    line = ROOM_MIN + np.linspace(0.1, 0.9, 10)[:, None] * (ROOM_MAX - ROOM_MIN)
    line[:, 1] = 2.9
    with pytest.raises(CalibrationError, match="collinear"):
        calibrate_probe(line, _exact_pixels(probe, line), probe["intrinsics"], SPHERE_RADIUS,
                        outline=probe["outline"])


def test_coplanar_points():
    probe = make_probe(0)
    rng = np.random.default_rng(1)
    floor = np.column_stack([rng.uniform(-1.9, 1.9, 12), np.zeros(12), rng.uniform(-1.7, 1.7, 12)])
    with pytest.raises(CalibrationError, match="coplanar"):
        calibrate_probe(floor, _exact_pixels(probe, floor), probe["intrinsics"], SPHERE_RADIUS,
                        outline=probe["outline"])


def test_rank_deficient_linear_system():
    probe = make_probe(0)
    from usdrelight.calibration.sphere_outline import outline_cone, camera_distance

    axis, half_angle = outline_cone(probe["outline"], probe["intrinsics"])
    # six copies of one pixel: every reflected direction is the same
    pixels = np.repeat(probe["image_points"][:1], 6, axis=0)
    with pytest.raises(CalibrationError, match="rank-deficient"):
        linear_registration(probe["scene_points"][:6], pixels, probe["intrinsics"], axis,
                            camera_distance(half_angle, SPHERE_RADIUS), SPHERE_RADIUS)


def test_invisible_scene_point_is_named():
    probe = make_probe(0)
    scene_points = probe["scene_points"].copy()
    behind = probe["sphere_center"] + 0.5 * (probe["sphere_center"] - probe["camera_center"]) / probe["distance"]
    scene_points[7] = behind                                              # in the blind cone
    with pytest.raises(CalibrationError, match=r"\[7\]"):
        calibrate_probe(scene_points, probe["image_points"], probe["intrinsics"], SPHERE_RADIUS,
                        outline=probe["outline"])


def test_pixel_outside_outline_in_linear():
    probe = make_probe(0)
    from usdrelight.calibration.sphere_outline import outline_cone, camera_distance

    axis, half_angle = outline_cone(probe["outline"], probe["intrinsics"])
    pixels = probe["image_points"].copy()
    pixels[2] = [1.0, 1.0]
    with pytest.raises(CalibrationError, match=r"\[2\]"):
        linear_registration(probe["scene_points"], pixels, probe["intrinsics"], axis,
                            camera_distance(half_angle, SPHERE_RADIUS), SPHERE_RADIUS)
