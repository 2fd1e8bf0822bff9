"""Mirror sphere: intersection, reflection and the forward model against analytic cases."""

from __future__ import annotations

import numpy as np
import pytest

from usdrelight.optics.camera import Intrinsics, look_at_rotation, pixel_rays_world
from usdrelight.optics.mirror_sphere import (
    blind_cone_visible,
    intersect_sphere,
    reflect,
    reflect_pixels,
    tangent_half_angle,
)

SPHERE_CENTER = np.array([0.3, -0.2, 1.0])
SPHERE_RADIUS = 0.5
INTRINSICS = Intrinsics(focal_length=50.0, horizontal_aperture=36.0, vertical_aperture=24.0, width=600, height=400)


def _unit(vectors):
    vectors = np.asarray(vectors, dtype=np.float64)
    return vectors / np.linalg.norm(vectors, axis=-1, keepdims=True)


def test_ray_through_the_centre_hits_the_near_side_and_reflects_back():
    origins = np.array([[0.3, -0.2, 6.0], [5.3, -0.2, 1.0]])
    directions = _unit(SPHERE_CENTER - origins)
    t, hit = intersect_sphere(origins, directions, SPHERE_CENTER, SPHERE_RADIUS)
    assert hit.all()
    np.testing.assert_allclose(t, [5.0 - SPHERE_RADIUS, 5.0 - SPHERE_RADIUS], rtol=1e-14)
    points = origins + t[:, None] * directions
    normals = (points - SPHERE_CENTER) / SPHERE_RADIUS
    np.testing.assert_allclose(reflect(directions, normals), -directions, atol=1e-15)


def test_tangent_ray_hits_at_the_tangent_point_and_continues_straight():
    # The line x = S_x + R, parallel to -Z, touches the sphere at S + (R, 0, 0).
    origins = np.array([[0.8, -0.2, 7.0]])
    directions = np.array([[0.0, 0.0, -1.0]])
    t, hit = intersect_sphere(origins, directions, SPHERE_CENTER, SPHERE_RADIUS)
    assert hit[0]
    np.testing.assert_allclose(origins + t[:, None] * directions, [[0.8, -0.2, 1.0]], atol=1e-12)
    np.testing.assert_allclose(reflect(directions, np.array([[1.0, 0.0, 0.0]])), directions)


def test_rays_just_outside_the_tangent_or_pointing_away_miss():
    origins = np.array([[0.8 + 1e-6, -0.2, 7.0], [0.3, -0.2, 7.0]])
    directions = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]])
    t, hit = intersect_sphere(origins, directions, SPHERE_CENTER, SPHERE_RADIUS)
    assert not hit.any()
    assert np.isnan(t).all()


def test_ray_from_inside_hits_the_exit_point():
    t, hit = intersect_sphere(SPHERE_CENTER[None], np.array([[0.0, 1.0, 0.0]]), SPHERE_CENTER, SPHERE_RADIUS)
    assert hit[0]
    np.testing.assert_allclose(t, [SPHERE_RADIUS])


def test_reflect_obeys_the_mirror_law():
    rng = np.random.default_rng(0)
    directions = _unit(rng.normal(size=(1000, 3)))
    normals = _unit(rng.normal(size=(1000, 3)))
    reflected = reflect(directions, normals)
    np.testing.assert_allclose(np.linalg.norm(reflected, axis=1), 1.0, rtol=1e-14)
    # equal angles with the normal, opposite sides, coplanar with d and n
    np.testing.assert_allclose(np.sum(reflected * normals, 1), -np.sum(directions * normals, 1), atol=1e-14)
    np.testing.assert_allclose(np.sum(np.cross(directions, normals) * reflected, 1), 0.0, atol=1e-14)


def _probe_camera(distance_over_radius: float):
    camera_center = SPHERE_CENTER + np.array([0.0, 0.0, distance_over_radius * SPHERE_RADIUS])
    return camera_center, look_at_rotation(camera_center, SPHERE_CENTER)


def test_centre_pixel_reflects_back_to_the_camera():
    camera_center, rotation = _probe_camera(4.0)
    centre_pixel = np.array([[INTRINSICS.width / 2, INTRINSICS.height / 2]])
    points, reflected, hit = reflect_pixels(centre_pixel, INTRINSICS, rotation, camera_center, SPHERE_CENTER, SPHERE_RADIUS)
    assert hit[0]
    np.testing.assert_allclose(points, [SPHERE_CENTER + [0, 0, SPHERE_RADIUS]], atol=1e-14)
    np.testing.assert_allclose(reflected, [[0.0, 0.0, 1.0]], atol=1e-14)


def test_forward_model_obeys_the_reflection_law_and_misses_outside_the_disc():
    camera_center, rotation = _probe_camera(3.0)
    rng = np.random.default_rng(1)
    pixels = rng.uniform([0, 0], [INTRINSICS.width, INTRINSICS.height], size=(5000, 2))
    points, reflected, hit = reflect_pixels(pixels, INTRINSICS, rotation, camera_center, SPHERE_CENTER, SPHERE_RADIUS)
    assert 0 < hit.sum() < hit.size
    normals = (points[hit] - SPHERE_CENTER) / SPHERE_RADIUS
    incoming = _unit(points[hit] - camera_center)
    np.testing.assert_allclose(np.linalg.norm(points[hit] - SPHERE_CENTER, axis=1), SPHERE_RADIUS, rtol=1e-13)
    np.testing.assert_allclose(np.sum(reflected[hit] * normals, 1), -np.sum(incoming * normals, 1), atol=1e-13)
    assert (np.sum(incoming * normals, 1) < 0).all()            # hits the camera-facing side
    assert np.isnan(points[~hit]).all() and np.isnan(reflected[~hit]).all()
    # the silhouette is the cone of half-angle asin(R/D) around the camera's view of S
    _, ray_directions = pixel_rays_world(pixels, INTRINSICS, rotation, camera_center)
    axis = _unit(SPHERE_CENTER - camera_center)
    off_axis = np.arccos(np.clip(ray_directions @ axis, -1.0, 1.0))
    half_angle = tangent_half_angle(np.linalg.norm(SPHERE_CENTER - camera_center), SPHERE_RADIUS)
    assert (off_axis[hit] <= half_angle + 1e-12).all() and (off_axis[~hit] >= half_angle - 1e-12).all()


def test_tangent_half_angle_bounds_the_hits():
    distance = 3.0 * SPHERE_RADIUS
    half_angle = tangent_half_angle(distance, SPHERE_RADIUS)
    assert half_angle == pytest.approx(np.arcsin(1.0 / 3.0), rel=1e-15)
    origin = SPHERE_CENTER + np.array([0.0, 0.0, distance])
    angles = half_angle + np.array([-1e-9, 1e-9])
    directions = np.stack([np.sin(angles), np.zeros(2), -np.cos(angles)], axis=1)
    _, hit = intersect_sphere(np.tile(origin, (2, 1)), directions, SPHERE_CENTER, SPHERE_RADIUS)
    assert hit.tolist() == [True, False]
    assert np.isnan(tangent_half_angle(0.5 * SPHERE_RADIUS, SPHERE_RADIUS))
    np.testing.assert_allclose(tangent_half_angle(np.array([2.0, 4.0]), 1.0), np.arcsin([0.5, 0.25]))


def test_blind_cone_visibility():
    camera_center = SPHERE_CENTER + np.array([0.0, 0.0, 4.0 * SPHERE_RADIUS])
    point_distance = 3.0 * SPHERE_RADIUS
    limit = np.arccos(0.25) + np.arccos(1.0 / 3.0)              # acos(R/D) + acos(R/|p − S|)
    deltas = np.array([0.0, limit - 1e-9, limit + 1e-9, np.pi])
    points = SPHERE_CENTER + point_distance * np.stack([np.sin(deltas), np.zeros(4), np.cos(deltas)], axis=1)
    visible = blind_cone_visible(points, camera_center, SPHERE_CENTER, SPHERE_RADIUS)
    assert visible.tolist() == [True, True, False, False]
    inside = SPHERE_CENTER + [[0.0, 0.0, 0.4 * SPHERE_RADIUS], [np.nan, 0.0, 0.0]]
    assert not blind_cone_visible(inside, camera_center, SPHERE_CENTER, SPHERE_RADIUS).any()
