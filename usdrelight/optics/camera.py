"""Pinhole cameras as arrays: pixels <-> rays, projection (numpy only).

Conventions (part of usdrelight's public contract):

* **Pixels**: origin at the top-left corner of the image, x right, y down, pixel centres at +0.5
  (pixel (i, j) covers [i, i+1) x [j, j+1)).
* **Camera space**: USD's: the camera looks down -Z, +Y is up, +X is right.
* **Intrinsics** (USD camera attributes): ``focal_length``, ``horizontal_aperture`` and
  ``vertical_aperture`` in the same unit (USD authors millimetres), image ``width`` x ``height``
  pixels. The aperture spans the whole image: pixel x maps to the film coordinate
  ``(x / width - 0.5) * horizontal_aperture``. No lens distortion.
* **Pose**: ``camera_rotation`` (3, 3) maps camera-space vectors to world space (its columns are the
  camera's +X, +Y, +Z axes in world coordinates); ``camera_center`` (3,) is the centre of
  projection in world space. (USD's row-vector matrix M has ``camera_rotation = M[:3, :3].T`` and
  ``camera_center = M[3, :3]``.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of one photograph (see the module docstring for units)."""

    focal_length: float
    horizontal_aperture: float
    vertical_aperture: float
    width: int
    height: int

    @property
    def pixel_focal(self) -> tuple[float, float]:
        """Focal length in pixels along x and y: (f_x, f_y)."""
        return (
            self.focal_length * self.width / self.horizontal_aperture,
            self.focal_length * self.height / self.vertical_aperture,
        )

    @property
    def principal_point(self) -> tuple[float, float]:
        """The image centre in pixels (USD cameras without aperture offsets)."""
        return (0.5 * self.width, 0.5 * self.height)


def pixels_to_camera_directions(pixels: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """Unit ray directions in camera space through continuous pixel positions.

    pixels : (n, 2) float, pixel coordinates (x, y)
    returns : (n, 3) float64, unit vectors; d = ((x - c_x)/f_x, -(y - c_y)/f_y, -1) / |.|
    """
    pixels = np.asarray(pixels, dtype=np.float64)
    fx, fy = intrinsics.pixel_focal
    cx, cy = intrinsics.principal_point
    directions = np.empty(pixels.shape[:-1] + (3,), dtype=np.float64)
    directions[..., 0] = (pixels[..., 0] - cx) / fx
    directions[..., 1] = -(pixels[..., 1] - cy) / fy
    directions[..., 2] = -1.0
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    return directions


def camera_directions_to_pixels(directions: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Pixels hit by camera-space directions (inverse of :func:`pixels_to_camera_directions`).

    directions : (n, 3) float, camera space (need not be unit)
    returns : pixels (n, 2) float64 (NaN where invalid), in_front (n,) bool (direction has z < 0)
    """
    directions = np.asarray(directions, dtype=np.float64)
    fx, fy = intrinsics.pixel_focal
    cx, cy = intrinsics.principal_point
    depth = -directions[..., 2]
    in_front = depth > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        pixels = np.stack(
            [cx + fx * directions[..., 0] / depth, cy - fy * directions[..., 1] / depth], axis=-1
        )
    pixels[~in_front] = np.nan
    return pixels, in_front


def pixel_rays_world(
    pixels: np.ndarray, intrinsics: Intrinsics, camera_rotation: np.ndarray, camera_center: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World-space rays through pixels.

    returns : origins (n, 3) (all ``camera_center``), unit directions (n, 3)
    """
    directions = pixels_to_camera_directions(pixels, intrinsics) @ np.asarray(camera_rotation, dtype=np.float64).T
    origins = np.broadcast_to(np.asarray(camera_center, dtype=np.float64), directions.shape).copy()
    return origins, directions


def project_points(
    points_world: np.ndarray, intrinsics: Intrinsics, camera_rotation: np.ndarray, camera_center: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Project world points into the image.

    points_world : (n, 3) float
    returns : pixels (n, 2) float64 (NaN behind the camera), in_front (n,) bool
    """
    offsets = np.asarray(points_world, dtype=np.float64) - np.asarray(camera_center, dtype=np.float64)
    camera_space = offsets @ np.asarray(camera_rotation, dtype=np.float64)
    return camera_directions_to_pixels(camera_space, intrinsics)


def look_at_rotation(camera_center: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 1.0, 0.0)) -> np.ndarray:
    """Camera rotation (world-from-camera, USD convention) looking from ``camera_center`` at ``target``.

    The camera's -Z points at the target; +Y is as close to ``up`` as possible.
    returns : (3, 3) float64 with columns (+X, +Y, +Z) of the camera in world space
    """
    forward = np.asarray(target, dtype=np.float64) - np.asarray(camera_center, dtype=np.float64)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(up, dtype=np.float64))
    norm = np.linalg.norm(right)
    if norm < 1e-12:
        raise ValueError("look_at_rotation: 'up' is parallel to the viewing direction")
    right /= norm
    true_up = np.cross(right, forward)
    return np.stack([right, true_up, -forward], axis=1)
