r"""The mirror sphere in the photograph: its outline and the cone of tangent rays (paper 4.1).

Paper 4.1 assumes a sphere centred in the image and gets the camera distance from its pixel size:

    tan(α_t) = (M_s / M) · tan(fov / 2),      D = R / sin(α_t)                          (4.1)

(M_s the sphere's pixel diameter, M the image height, fov the vertical field of view, R the sphere
radius). Here the same idea is generalised to a sphere anywhere in the image: the rays from the
camera centre tangent to the sphere form a circular cone whose axis points at the sphere centre S
and whose half-angle α_t satisfies sin(α_t) = R / D. Its intersection with the image plane is the
sphere's outline, an ellipse (a circle only on the optical axis). Back-projecting that ellipse
through the intrinsics gives the cone exactly (:func:`outline_cone`), hence the direction of S in
camera space and D.

Conventions: pixels as in :mod:`usdrelight.optics.camera` (top-left origin, x right, y down,
centres at +0.5); camera space is USD's (looks down -Z, +Y up). An ellipse is (centre (2,) px,
semi-axes (2,) px, angle rad): ``semi_axes[0] >= semi_axes[1]``, ``semi_axes[0]`` lies along the
direction ``(cos angle, sin angle)`` in pixel coordinates (so a positive angle turns from +x towards
+y, i.e. clockwise on screen), ``angle`` in [-π/2, π/2). A conic is the symmetric (3, 3) matrix Q
with ``[x, y, 1] Q [x, y, 1]ᵀ = 0`` on the curve and < 0 inside.

The outline comes from the capture: authored (``relight:sphereCenterPixel``,
``relight:sphereRadiusPixels``), or, when it is not, from the sphere that calibrate fits to the
correspondences (usdrelight/stages/calibrate.py). An image-based rim detector was built and
measured, and left the package because no stage calls it: on path-traced probes its rim points
are not sub-pixel. Its code, tests and analysis are in docs/notes/rim-detector/.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from usdrelight.errors import CalibrationError
from usdrelight.optics.camera import Intrinsics

_FIX = "author relight:sphereCenterPixel / relight:sphereRadiusPixels on the probe"


@dataclass(frozen=True)
class SphereOutline:
    """The sphere's outline in the probe photograph (pixels; see the module docstring).

    center : (2,) float, px; semi_axes : (2,) float, px, major first; angle : float, rad
    edge_points : (m, 2) float, the rim points the ellipse was fitted to (inliers), px
    rms_px : RMS Sampson distance of the inliers, px
    inlier_fraction : inlier rim points / rays cast (1.0 for an authored outline)
    """

    center: np.ndarray
    semi_axes: np.ndarray
    angle: float
    edge_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    rms_px: float = 0.0
    inlier_fraction: float = 1.0

    @classmethod
    def circle(cls, center, radius: float) -> "SphereOutline":
        """An authored outline: a circle (relight:sphereCenterPixel, relight:sphereRadiusPixels)."""
        return cls(np.asarray(center, dtype=np.float64), np.array([radius, radius], dtype=np.float64), 0.0)

    @property
    def conic(self) -> np.ndarray:
        """(3, 3) conic matrix of the outline (negative inside)."""
        return ellipse_to_conic(self.center, self.semi_axes, self.angle)

    @property
    def mean_radius(self) -> float:
        """sqrt(a·b), px: the radius of the circle with the same area."""
        return float(np.sqrt(self.semi_axes[0] * self.semi_axes[1]))


# --------------------------------------------------------------------------------------------
# Ellipses and conics
# --------------------------------------------------------------------------------------------


def ellipse_to_conic(center, semi_axes, angle: float) -> np.ndarray:
    """Conic Q = [[M, -M c], [-cᵀM, cᵀMc - 1]] with M = U diag(1/a², 1/b²) Uᵀ, U = rot(angle)."""
    center = np.asarray(center, dtype=np.float64)
    a, b = np.asarray(semi_axes, dtype=np.float64)
    u = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    quadratic = u @ np.diag([1.0 / a**2, 1.0 / b**2]) @ u.T
    conic = np.empty((3, 3))
    conic[:2, :2] = quadratic
    conic[:2, 2] = conic[2, :2] = -quadratic @ center
    conic[2, 2] = center @ quadratic @ center - 1.0
    return conic


def conic_to_ellipse(conic: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(centre (2,), semi_axes (2,) major first, angle in [-π/2, π/2)) of an ellipse conic.

    Raises ValueError if the conic is not a real ellipse.
    """
    conic = 0.5 * (np.asarray(conic, dtype=np.float64) + np.asarray(conic, dtype=np.float64).T)
    quadratic = conic[:2, :2]
    if np.linalg.det(quadratic) <= 0:
        raise ValueError("conic is not an ellipse (its quadratic part is not definite)")
    center = np.linalg.solve(quadratic, -conic[:2, 2])
    value_at_center = conic[2, 2] + conic[2, :2] @ center                 # Q(c) (linear terms halve)
    eigenvalues, eigenvectors = np.linalg.eigh(quadratic / -value_at_center)
    if np.any(eigenvalues <= 0):
        raise ValueError("conic is an imaginary ellipse")
    semi_axes = 1.0 / np.sqrt(eigenvalues)                                # ascending eigenvalues: major first
    major = eigenvectors[:, 0]
    angle = float(np.arctan2(major[1], major[0]))
    angle = (angle + 0.5 * np.pi) % np.pi - 0.5 * np.pi
    return center, semi_axes, angle


def sampson_distance(conic: np.ndarray, points: np.ndarray) -> np.ndarray:
    """First-order geometric distance |Q(x)| / |∇Q(x)| of points from conics.

    conic : (3, 3) or (k, 3, 3); points : (m, 2) px
    returns : (m,) or (k, m) float64, px
    """
    homogeneous = np.concatenate([points, np.ones((points.shape[0], 1))], axis=1)
    conic_times_points = np.einsum("...ij,mj->...mi", conic, homogeneous)
    value = np.einsum("...mi,mi->...m", conic_times_points, homogeneous)
    gradient_norm = 2.0 * np.linalg.norm(conic_times_points[..., :2], axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.abs(value) / gradient_norm


def _orient_inside_negative(conic: np.ndarray) -> np.ndarray:
    """Scale a conic so that it is negative inside (positive-definite quadratic part), unit norm."""
    sign = np.sign(conic[..., 0, 0] + conic[..., 1, 1])
    sign = np.where(sign == 0, 1.0, sign)
    conic = conic * sign[..., None, None]
    return conic / np.linalg.norm(conic, axis=(-2, -1), keepdims=True)


# --------------------------------------------------------------------------------------------
# The cone of tangent rays (paper 4.1, generalised)
# --------------------------------------------------------------------------------------------


def _pixel_from_camera_matrix(intrinsics: Intrinsics) -> np.ndarray:
    """K' with [x, y, 1]ᵀ ∝ K'·d for camera-space directions d (USD: -Z forward, y down in pixels)."""
    fx, fy = intrinsics.pixel_focal
    cx, cy = intrinsics.principal_point
    return np.array([[fx, 0.0, -cx], [0.0, -fy, -cy], [0.0, 0.0, -1.0]])


def _as_outline(outline) -> SphereOutline:
    if isinstance(outline, SphereOutline):
        return outline
    center, radius = outline
    return SphereOutline.circle(center, float(radius))


def outline_cone(outline, intrinsics: Intrinsics) -> tuple[np.ndarray, float]:
    """The cone of rays tangent to the sphere, from its outline: (axis_camera (3,) unit, α_t rad).

    The outline conic Q_img back-projects to the cone dᵀ (K'ᵀ Q_img K') d = 0. For a sphere that
    cone is circular, ∝ cos²α_t·I − a aᵀ: eigenvalues cos²α_t (twice) and −sin²α_t (axis a, which
    points at S). So tan²α_t = −μ_a / μ_⟂ (μ_⟂: geometric mean of the two others, which differ
    only by the outline's measurement error). Then D = R / sin α_t (:func:`camera_distance`).

    outline : SphereOutline, or (center (2,) px, radius px) for an authored circle. A circle is the
        exact outline only for a sphere on the optical axis; off-axis the true outline is an ellipse
        elongated towards the image centre, and the circle gives a cone whose axis and angle are
        off by roughly (1 − b/a) of the half-angle (e.g. ~0.3% at 8° off-axis). Prefer a detected
        SphereOutline there.
    returns : axis (3,) unit camera-space direction from the camera centre towards S (z < 0),
        half_angle α_t (rad)
    """
    outline = _as_outline(outline)
    pixel_from_camera = _pixel_from_camera_matrix(intrinsics)
    cone = pixel_from_camera.T @ outline.conic @ pixel_from_camera
    eigenvalues, eigenvectors = np.linalg.eigh(0.5 * (cone + cone.T))
    if np.sum(eigenvalues > 0) == 1:                                      # make the lone sign negative
        eigenvalues, eigenvectors = -eigenvalues[::-1], eigenvectors[:, ::-1]
    if not (eigenvalues[0] < 0 < eigenvalues[1]):
        raise CalibrationError("the sphere outline does not back-project to a cone in front of the camera", fix=_FIX)
    axis = eigenvectors[:, 0] * (-1.0 if eigenvectors[2, 0] > 0 else 1.0)
    tan_half_angle = np.sqrt(-eigenvalues[0] / np.sqrt(eigenvalues[1] * eigenvalues[2]))
    return axis, float(np.arctan(tan_half_angle))


def camera_distance(half_angle: float, sphere_radius: float) -> float:
    """D = R / sin(α_t) (paper 4.1), in the units of ``sphere_radius``."""
    return float(sphere_radius / np.sin(half_angle))


def camera_distance_centered(
    sphere_diameter_px: float, image_height_px: float, vertical_fov: float, sphere_radius: float
) -> float:
    """The paper's formula for a sphere centred in the image: tan α_t = (M_s/M)·tan(fov/2), D = R/sin α_t.

    sphere_diameter_px : M_s; image_height_px : M; vertical_fov : rad; sphere_radius : R (scene units)
    """
    half_angle = np.arctan(sphere_diameter_px / image_height_px * np.tan(0.5 * vertical_fov))
    return camera_distance(half_angle, sphere_radius)


def project_sphere_outline(
    sphere_center_camera: np.ndarray, sphere_radius: float, intrinsics: Intrinsics
) -> tuple[np.ndarray, np.ndarray, float]:
    """Analytic outline of a sphere: the image of the tangent cone (a aᵀ − cos²α_t·I), as an ellipse.

    sphere_center_camera : (3,) camera space (in front: z < 0), scene units; sphere_radius : R
    returns : center (2,) px, semi_axes (2,) px (major first), angle (rad); ValueError if the
        outline is not an ellipse (the sphere reaches the camera plane)
    """
    center = np.asarray(sphere_center_camera, dtype=np.float64)
    distance = np.linalg.norm(center)
    if not distance > sphere_radius:
        raise ValueError("the camera is inside the sphere")
    axis = center / distance
    cos_squared = 1.0 - (sphere_radius / distance) ** 2
    cone = np.outer(axis, axis) - cos_squared * np.eye(3)
    camera_from_pixel = np.linalg.inv(_pixel_from_camera_matrix(intrinsics))
    conic = camera_from_pixel.T @ cone @ camera_from_pixel
    return conic_to_ellipse(_orient_inside_negative(conic))

