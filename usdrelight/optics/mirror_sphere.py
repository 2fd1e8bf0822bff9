"""The mirror sphere as arrays: ray intersection, mirror reflection, the forward model (numpy only).

Forward model of a lightprobe photograph (paper, sections 4.1 and 4.3): a camera pixel defines a
ray from the camera centre C; its first hit q on the sphere (centre S, radius R) reflects it about
the outward normal n = (q - S) / R; the reflected ray leaves q towards the scene point whose
radiance the pixel records.

Visibility (paper 4.3, generalised to 3D): with D = |C - S| and δ the angle between S->C and S->p,
a scene point p outside the sphere is seen in the sphere iff

    δ <= acos(R / D) + acos(R / |p - S|)

(the two terms are the angular radii, seen from S, of the sphere caps visible from C and from p).
Points beyond that limit lie in the *blind cone* behind the sphere. The camera sees the sphere
inside a cone of half-angle asin(R / D) (paper 4.1: sin(α_t) = R / D).

Shapes: ``n`` is the number of rays or points; world units throughout; directions are unit.
"""

from __future__ import annotations

import numpy as np

from usdrelight.optics.camera import Intrinsics, pixel_rays_world

#: Rays whose squared miss distance exceeds R² by less than this fraction of R² still count as
#: hits (grazing rays computed from tangent constructions land within rounding of the silhouette).
TANGENT_RELATIVE_TOLERANCE = 1e-12


def _as_points(array: np.ndarray) -> np.ndarray:
    return np.asarray(array, dtype=np.float64)


def intersect_sphere(
    origins: np.ndarray, directions: np.ndarray, sphere_center: np.ndarray, sphere_radius: float
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest positive intersection of rays with a sphere.

    origins : (n, 3) float, world units
    directions : (n, 3) float, unit vectors
    sphere_center : (3,) or (n, 3) float, world units
    sphere_radius : float or (n,), world units, > 0
    returns : t (n,) float64, ray parameter of the first hit with t > 0 (NaN where none);
              hit (n,) bool

    The hit point is ``origins + t[:, None] * directions``. A ray starting inside the sphere hits
    its exit point. Tangent rays (miss distance == R, within ``TANGENT_RELATIVE_TOLERANCE``) hit
    at the tangent point.
    """
    origins = _as_points(origins)
    directions = _as_points(directions)
    radius = np.asarray(sphere_radius, dtype=np.float64)
    offsets = origins - _as_points(sphere_center)                       # o - S
    along = np.einsum("...i,...i->...", offsets, directions)            # b = d·(o - S)
    perpendicular = offsets - along[..., None] * directions              # o - S projected ⟂ d
    # disc = R² - |(o - S)⟂|²: the squared half-chord, computed without the cancellation of b² - c
    half_chord_squared = radius**2 - np.einsum("...i,...i->...", perpendicular, perpendicular)
    grazing = half_chord_squared >= -TANGENT_RELATIVE_TOLERANCE * radius**2
    half_chord = np.sqrt(np.where(grazing, np.maximum(half_chord_squared, 0.0), 0.0))
    t_near = -along - half_chord
    t_far = -along + half_chord
    t = np.where(t_near > 0, t_near, t_far)
    hit = grazing & (t > 0) & np.isfinite(t)
    return np.where(hit, t, np.nan), hit


def reflect(directions: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Mirror reflection r = d - 2 (d·n) n.

    directions : (n, 3) float, incoming directions (towards the surface)
    normals : (n, 3) float, unit normals
    returns : (n, 3) float64, reflected directions (unit when ``directions`` is unit)
    """
    directions = _as_points(directions)
    normals = _as_points(normals)
    return directions - 2.0 * np.einsum("...i,...i->...", directions, normals)[..., None] * normals


def reflect_pixels(
    pixels: np.ndarray,
    intrinsics: Intrinsics,
    camera_rotation: np.ndarray,
    camera_center: np.ndarray,
    sphere_center: np.ndarray,
    sphere_radius: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Forward model: camera pixel -> camera ray -> first hit on the sphere -> reflected ray.

    pixels : (n, 2) float, pixel coordinates (top-left origin, centres at +0.5; see camera.py)
    camera_rotation : (3, 3) world-from-camera; camera_center : (3,) world units
    sphere_center : (3,) world units; sphere_radius : float, world units
    returns : reflection_points (n, 3) float64, world units (NaN where no hit);
              reflected_directions (n, 3) float64, unit (NaN where no hit);
              hit (n,) bool
    """
    origins, directions = pixel_rays_world(pixels, intrinsics, camera_rotation, camera_center)
    t, hit = intersect_sphere(origins, directions, sphere_center, sphere_radius)
    reflection_points = origins + t[..., None] * directions
    normals = (reflection_points - _as_points(sphere_center)) / float(sphere_radius)
    reflected_directions = reflect(directions, normals)
    reflected_directions /= np.linalg.norm(reflected_directions, axis=-1, keepdims=True)
    reflection_points[~hit] = np.nan
    reflected_directions[~hit] = np.nan
    return reflection_points, reflected_directions, hit


def tangent_half_angle(camera_distance, sphere_radius):
    """Half-angle of the cone of rays from the camera tangent to the sphere (paper 4.1).

    sin(α_t) = R / D, so α_t = asin(R / D).
    camera_distance : float or (n,) array, D = |C - S|, world units
    sphere_radius : float or (n,) array, R, world units
    returns : float64 (same shape), radians; NaN where D <= R (camera inside or on the sphere)
    """
    distance = np.asarray(camera_distance, dtype=np.float64)
    radius = np.asarray(sphere_radius, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = radius / distance
    outside = (distance > radius) & (radius > 0)
    angle = np.arcsin(np.where(outside, ratio, 0.0))
    return np.where(outside, angle, np.nan)[()]


def blind_cone_visible(
    scene_points: np.ndarray, camera_center: np.ndarray, sphere_center: np.ndarray, sphere_radius: float
) -> np.ndarray:
    """Whether scene points are seen (by single reflection) in the sphere from the camera.

    Visible iff p is outside the sphere and δ <= acos(R / D) + acos(R / |p - S|), with δ the angle
    between S->C and S->p (paper 4.3). Points on the boundary count as visible (grazing reflection).
    scene_points : (n, 3) float, world units
    camera_center : (3,) or (n, 3) float, world units (False everywhere if inside the sphere)
    sphere_center : (3,) or (n, 3) float, world units; sphere_radius : float or (n,), world units
    returns : (n,) bool (False for non-finite input)
    """
    to_points = _as_points(scene_points) - _as_points(sphere_center)
    to_camera = np.broadcast_to(_as_points(camera_center) - _as_points(sphere_center), to_points.shape)
    radius = np.asarray(sphere_radius, dtype=np.float64)
    point_distance = np.linalg.norm(to_points, axis=-1)
    camera_distance = np.linalg.norm(to_camera, axis=-1)
    # δ by atan2 of |cross| and dot: accurate near 0 and π, where acos of a dot product is not
    cross = np.linalg.norm(np.cross(to_camera, to_points), axis=-1)
    delta = np.arctan2(cross, np.einsum("...i,...i->...", to_camera, to_points))
    outside = (point_distance > radius) & (camera_distance > radius)
    with np.errstate(divide="ignore", invalid="ignore"):
        limit = np.arccos(np.clip(radius / camera_distance, -1.0, 1.0)) + np.arccos(
            np.clip(radius / point_distance, -1.0, 1.0)
        )
    return outside & np.isfinite(delta) & np.isfinite(limit) & (delta <= limit)
