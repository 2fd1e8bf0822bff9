"""The outline of a sphere in a pinhole photograph, analytically (numpy only).

The rays that graze a sphere (centre ``s``, radius ``R``, seen from the camera centre) form the
tangent cone ``(d . s)^2 = |d|^2 |s|^2 cos^2(alpha)`` with ``sin(alpha) = R / |s|`` (``s`` the
centre in camera space). With ``d = M [x, y, 1]^T`` (pixel -> camera direction, our pixel
convention), the outline is the conic ``[x, y, 1] M^T Q M [x, y, 1]^T = 0`` with
``Q = s s^T - |s|^2 cos^2(alpha) I``: an ellipse whenever the sphere lies wholly in front of the
camera.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from usdrelight.optics.camera import Intrinsics


@dataclass(frozen=True)
class Ellipse:
    """An ellipse in pixels (our convention: origin top-left, y down, centres at +0.5).

    ``axes`` = (semi-major, semi-minor) in pixels; ``angle`` = direction of the major axis in
    radians, measured from the image +x axis towards +y (clockwise on screen), in (-pi/2, pi/2].
    """

    center: tuple[float, float]
    axes: tuple[float, float]
    angle: float

    def implicit(self, pixels: np.ndarray) -> np.ndarray:
        """(n, 2) pixels -> (n,) float: < 1 inside, 1 on the outline, > 1 outside."""
        offsets = np.asarray(pixels, dtype=np.float64) - np.asarray(self.center)
        cos, sin = np.cos(self.angle), np.sin(self.angle)
        along = offsets[:, 0] * cos + offsets[:, 1] * sin
        across = -offsets[:, 0] * sin + offsets[:, 1] * cos
        return (along / self.axes[0]) ** 2 + (across / self.axes[1]) ** 2


def pixel_to_direction_matrix(intrinsics: Intrinsics) -> np.ndarray:
    """(3, 3) M with camera-space direction ``d = M [x, y, 1]^T`` (not normalised)."""
    fx, fy = intrinsics.pixel_focal
    cx, cy = intrinsics.principal_point
    return np.array([[1.0 / fx, 0.0, -cx / fx], [0.0, -1.0 / fy, cy / fy], [0.0, 0.0, -1.0]])


def sphere_outline_conic(
    intrinsics: Intrinsics,
    camera_rotation: np.ndarray,
    camera_center: np.ndarray,
    sphere_center: np.ndarray,
    sphere_radius: float,
) -> np.ndarray:
    """(3, 3) symmetric conic C of the sphere's outline: ``[x y 1] C [x y 1]^T = 0``, < 0 inside."""
    s = np.asarray(camera_rotation, dtype=np.float64).T @ (
        np.asarray(sphere_center, dtype=np.float64) - np.asarray(camera_center, dtype=np.float64)
    )
    distance_sq = float(s @ s)
    cos_sq_alpha = 1.0 - sphere_radius**2 / distance_sq
    # Inside the cone (d . s)^2 > |d|^2 |s|^2 cos^2: negate so that the inside is negative.
    cone = -(np.outer(s, s) - distance_sq * cos_sq_alpha * np.eye(3))
    m = pixel_to_direction_matrix(intrinsics)
    conic = m.T @ cone @ m
    return 0.5 * (conic + conic.T)


def conic_to_ellipse(conic: np.ndarray) -> Ellipse:
    """Centre, semi-axes and angle of the ellipse ``[x y 1] C [x y 1]^T = 0``."""
    a2 = conic[:2, :2]
    b = conic[:2, 2]
    center = -np.linalg.solve(a2, b)
    # At the centre the form reduces to (u^T A u) + k = 0 with k = c + b . center.
    k = float(conic[2, 2] + b @ center)
    eigenvalues, eigenvectors = np.linalg.eigh(a2)  # ascending: the smaller one is the major axis
    semi_axes = np.sqrt(-k / eigenvalues)
    major = eigenvectors[:, 0]
    angle = float(np.arctan2(major[1], major[0]))
    if angle <= -np.pi / 2:
        angle += np.pi
    elif angle > np.pi / 2:
        angle -= np.pi
    return Ellipse(center=(float(center[0]), float(center[1])), axes=(float(semi_axes[0]), float(semi_axes[1])), angle=angle)


def sphere_outline_ellipse(
    intrinsics: Intrinsics,
    camera_rotation: np.ndarray,
    camera_center: np.ndarray,
    sphere_center: np.ndarray,
    sphere_radius: float,
) -> Ellipse:
    """The outline of a sphere in a photograph (see the module docstring)."""
    return conic_to_ellipse(
        sphere_outline_conic(intrinsics, camera_rotation, camera_center, sphere_center, sphere_radius)
    )
