r"""Where is the mirror sphere in the scene? Lightprobe registration (paper 4.2, then better).

Data model
----------
A calibrated probe is (camera_rotation R_c, sphere_center S, camera_distance D) plus the cone axis
``a``: the unit camera-space direction from the camera centre towards S (from the sphere's outline,
:func:`usdrelight.calibration.sphere_outline.outline_cone`). The **probe frame** has its origin at S and the
probe camera's axes (rotation R_c), so a world point p has probe coordinates p' = R_cᵀ (p − S), and
the camera centre is

    C = S − D · R_c · a          (probe frame: c' = −D·a; (0, 0, D) when the sphere is centred)

The world -> probe transform is p' = R_wp p + T with R_wp = R_cᵀ and T = −R_cᵀ S.

Methods
-------
* :func:`linear_registration`, the paper's method (4.2): each pixel q_k gives, by reflecting its
  camera ray off the sphere, a direction r_k in the probe frame; the distant-scene assumption says
  p'_k = s_k · r_k. With M = [A | T] (12 unknowns) and one scale s_k per point:

      M · [p_k; 1] − s_k · r_k = 0          (3 equations per correspondence)

  a homogeneous 3n × (12 + n) system solved by SVD (n >= 6); A is projected onto a rotation (SVD)
  and the overall scale and sign are fixed by it. ``ray_origin="reflection_point"`` uses instead the
  exact line of the reflected ray, p'_k = m_k + s_k r_k (m_k the reflection point), which is
  inhomogeneous and exact for exact data (no distant-scene assumption); RANSAC uses it.
* :func:`ransac_registration`: 8-point samples of the paper's linear solver (better conditioned
  under click noise than minimal samples of the exact-line one), each hypothesis scored by the
  **exact** finite-distance mirror model (Alhazen; the same model as
  :func:`usdrelight.optics.alhazen.scene_points_to_pixels`, evaluated for a whole batch of
  hypotheses at once in the probe frame), MSAC score, local optimisation on new bests, adaptive
  iteration count; it returns the best-scoring hypothesis.
* :func:`refine_registration`: Levenberg–Marquardt on the pixel reprojection error through the exact
  model, robust loss by IRLS (or plain least squares), analytic Jacobian (implicit differentiation
  of the reflection point, :func:`_mirror_pixel_jacobians`); covariance of S = σ̂² (JᵀWJ)⁻¹.
* :func:`sphere_center_lower_bound`: the Cramér–Rao bound on Cov(S) for a given pose, click noise
  and outline precision: what any unbiased estimator can reach.
* :func:`estimate_cone_from_correspondences`: D and the cone axis from the clicks alone (no outline).
* :func:`calibrate_probe`: all of it, with the checks and errors a user needs: RANSAC, a robust
  LM, then the maximum-likelihood fit (plain least squares) on the inliers.

Units: scene units throughout (whatever the caller uses); pixels as in camera.py. Every estimate is
invariant to the choice of units and to rotations of the world frame (scene points are normalised,
LM parameters live in the camera frame and are scaled by D).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from usdrelight.errors import CalibrationError
from usdrelight.optics.alhazen import scene_points_to_pixels, solve_reflection_points
from usdrelight.optics.camera import Intrinsics, camera_directions_to_pixels, pixels_to_camera_directions
from usdrelight.optics.mirror_sphere import reflect_pixels, tangent_half_angle
from usdrelight.calibration.sphere_outline import SphereOutline, camera_distance as distance_from_half_angle, outline_cone

#: Correspondences needed by the linear solver (18 equations for 12 + 6 unknowns).
MINIMAL_SAMPLE = 6
#: Extent of the scene points along their thinnest principal direction, relative to the largest,
#: below which they count as coplanar (second direction: collinear).
FLATNESS_TOLERANCE = 1e-2
#: Smallest accepted ratio of the last significant singular value to the largest of the linear system.
RANK_TOLERANCE = 1e-9
#: RANSAC sample size (non-minimal: see ransac_registration), default inlier threshold (px),
#: confidence, iteration caps.
RANSAC_SAMPLE = 8
DEFAULT_RANSAC_THRESHOLD_PX = 5.0
RANSAC_CONFIDENCE = 0.999
RANSAC_MIN_ITERATIONS = 16
RANSAC_MAX_ITERATIONS = 512
RANSAC_BATCH = 32
#: Robust loss of the refinement: Huber (or Cauchy) scale in px.
ROBUST_LOSS_SCALE_PX = 2.0
#: Residual (px, per image axis) given to points invisible from a candidate pose.
INVISIBLE_RESIDUAL_PX = 1e3
#: Weight of the outline's prior on D and on the cone axis, as pixel residuals: the outline is
#: measured over hundreds of rim points, about this many times more precisely than a clicked point.
OUTLINE_PRIOR_WEIGHT = 5.0
#: Levenberg–Marquardt: initial damping, iteration cap, stopping tolerances: a step whose predicted
#: (Gauss–Newton model) decrease is below LM_RELATIVE_COST_TOLERANCE of the cost or below
#: LM_ABSOLUTE_COST_TOLERANCE px² is not tried (at the optimum such steps only fail on rounding),
#: nor a step below LM_STEP_TOLERANCE.
LM_INITIAL_DAMPING = 1e-3
LM_MAX_ITERATIONS = 60
LM_RELATIVE_COST_TOLERANCE = 1e-10
LM_ABSOLUTE_COST_TOLERANCE = 1e-20
LM_STEP_TOLERANCE = 1e-12


# --------------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LinearRegistration:
    """A pose from the linear solver. Rotations world-from-camera; world units.

    camera_rotation (3, 3); camera_center (3,); sphere_center (3,); scales (n,): s_k along r_k;
    singular_values (12 + n,) of the (normalised) system, descending; ray_origin: which model.
    """

    camera_rotation: np.ndarray
    camera_center: np.ndarray
    sphere_center: np.ndarray
    scales: np.ndarray
    singular_values: np.ndarray
    ray_origin: str


@dataclass(frozen=True)
class RansacRegistration:
    """pose: the best-scoring linear fit (a sample's or a re-fit on its inliers; ``scales`` are those
    of the points it was fitted to); inliers (n,) bool; errors_px (n,) exact reprojection errors of
    ``pose`` (inf where invisible); iterations: hypotheses tried."""

    pose: LinearRegistration
    inliers: np.ndarray
    errors_px: np.ndarray
    iterations: int


@dataclass(frozen=True)
class RefinedRegistration:
    """The refined pose and its uncertainty.

    camera_rotation (3, 3); camera_center (3,); sphere_center (3,); camera_distance D; cone_axis
    (3,) camera space; residuals_px (n,) reprojection error of every point (inf: invisible);
    rms_px over the points used; sphere_center_covariance (3, 3) and sphere_center_std (3,) in
    world units (σ̂² (JᵀWJ)⁻¹); iterations; converged.
    """

    camera_rotation: np.ndarray
    camera_center: np.ndarray
    sphere_center: np.ndarray
    camera_distance: float
    cone_axis: np.ndarray
    residuals_px: np.ndarray
    rms_px: float
    sphere_center_covariance: np.ndarray
    sphere_center_std: np.ndarray
    iterations: int
    converged: bool


@dataclass(frozen=True)
class ProbeCalibration:
    """A calibrated lightprobe (see the module docstring for the frame conventions).

    camera_rotation (3, 3) world-from-camera; camera_center (3,); sphere_center (3,);
    camera_distance D; cone_axis (3,) camera space; sphere_center_std (3,) world units;
    residuals_px (n,); rms_px (inliers); inliers (n,) bool; method; linear_sphere_center (3,):
    the paper's linear estimate on the same inliers, for comparison.
    """

    camera_rotation: np.ndarray
    camera_center: np.ndarray
    sphere_center: np.ndarray
    camera_distance: float
    cone_axis: np.ndarray
    sphere_center_std: np.ndarray
    residuals_px: np.ndarray
    rms_px: float
    inliers: np.ndarray
    method: str
    linear_sphere_center: np.ndarray


# --------------------------------------------------------------------------------------------
# Input checks
# --------------------------------------------------------------------------------------------


def _check_inputs(scene_points, image_points, sphere_radius) -> tuple[np.ndarray, np.ndarray]:
    scene_points = np.asarray(scene_points, dtype=np.float64)
    image_points = np.asarray(image_points, dtype=np.float64)
    if not (np.isfinite(sphere_radius) and sphere_radius > 0):
        raise CalibrationError(f"sphere radius must be > 0, got {sphere_radius}", fix="author relight:sphereRadius")
    if scene_points.ndim != 2 or scene_points.shape[1] != 3 or image_points.ndim != 2 or image_points.shape[1] != 2:
        raise CalibrationError(
            f"correspondences must be (n, 3) scene points and (n, 2) pixels, got {scene_points.shape} and {image_points.shape}"
        )
    if scene_points.shape[0] != image_points.shape[0]:
        raise CalibrationError(
            f"{scene_points.shape[0]} scene points but {image_points.shape[0]} image points: the arrays must pair up",
            fix="give every correspondence both a scene point and a pixel",
        )
    if scene_points.shape[0] < MINIMAL_SAMPLE:
        raise CalibrationError(
            f"{scene_points.shape[0]} correspondences: at least {MINIMAL_SAMPLE} are needed",
            fix="add points spread around the sphere",
        )
    bad = np.flatnonzero(~(np.isfinite(scene_points).all(axis=1) & np.isfinite(image_points).all(axis=1)))
    if bad.size:
        raise CalibrationError(f"correspondences {bad.tolist()} are not finite")
    return scene_points, image_points


def check_configuration(scene_points: np.ndarray) -> None:
    """Raise CalibrationError if the scene points are (nearly) collinear or coplanar.

    The paper's linear system has an affine 3×3 block: points on a plane leave its column along the
    plane's normal free, points on a line two more.
    """
    centred = scene_points - scene_points.mean(axis=0)
    extent = np.linalg.svd(centred, compute_uv=False)
    if extent[0] <= 0 or extent[1] < FLATNESS_TOLERANCE * extent[0]:
        raise CalibrationError(
            "correspondences are nearly collinear: add points spread around the sphere",
            fix="pick scene points in several directions (walls, floor, ceiling, furniture)",
        )
    if extent[2] < FLATNESS_TOLERANCE * extent[0]:
        raise CalibrationError(
            "correspondences are nearly coplanar (the linear solver is rank-deficient): add points off that plane",
            fix="pick scene points on at least two non-parallel surfaces",
        )


def _probe_rays(image_points, intrinsics, cone_axis, camera_distance, sphere_radius):
    """Reflected camera rays in the probe frame: origins (n, 3) on the sphere, directions (n, 3), hit.

    The camera sits at the origin of camera space and S at D·a; the probe frame has the same axes
    with the origin moved to S.
    """
    sphere_center_camera = camera_distance * np.asarray(cone_axis, dtype=np.float64)
    points, directions, hit = reflect_pixels(
        image_points, intrinsics, np.eye(3), np.zeros(3), sphere_center_camera, sphere_radius
    )
    return points - sphere_center_camera, directions, hit


# --------------------------------------------------------------------------------------------
# Linear solver (batched over hypotheses)
# --------------------------------------------------------------------------------------------


def _project_to_rotation(matrices: np.ndarray) -> np.ndarray:
    """Nearest rotations (k, 3, 3) of (k, 3, 3) matrices (SVD, det fixed to +1). Kept over
    scipy's ``Rotation.from_matrix`` (same matrices to rounding): that is slower on these batches."""
    u, _, vt = np.linalg.svd(matrices)
    sign = np.sign(np.linalg.det(u @ vt))
    u = u.copy()
    u[:, :, 2] *= sign[:, None]
    return u @ vt


def _solve_linear_batch(scene_points, ray_origins, ray_directions, homogeneous: bool):
    """Linear pose for k problems of m correspondences each (SVD of the full system; the cone search
    uses the reduced form of :func:`_homogeneous_reduced_batch`).

    scene_points (k, m, 3); ray_origins (k, m, 3) probe frame (ignored if homogeneous);
    ray_directions (k, m, 3) unit
    returns : rotation_world_to_probe (k, 3, 3), translation T (k, 3), scales (k, m),
              singular_values (k, 12 + m)
    """
    k, m, _ = scene_points.shape
    center = scene_points.mean(axis=1, keepdims=True)
    scale = np.sqrt(np.mean(np.sum((scene_points - center) ** 2, axis=2), axis=1))[:, None, None]
    scale = np.where(scale > 0, scale, 1.0)
    normalised = (scene_points - center) / scale                            # p̂ = (p − c) / σ
    design = np.zeros((k, m, 3, 12 + m))
    for row in range(3):
        design[:, :, row, 3 * row:3 * row + 3] = normalised
        design[:, :, row, 9 + row] = 1.0
    design[:, np.arange(m), :, 12 + np.arange(m)] = -np.moveaxis(ray_directions, 1, 0)
    design = design.reshape(k, 3 * m, 12 + m)
    u, singular_values, vt = np.linalg.svd(design, full_matrices=False)
    if homogeneous:
        solution = vt[:, -1, :]                                             # M p̃ − s r = 0, |x| = 1
    else:                                                                   # M p̃ − s r = m̂ (least squares)
        rhs = (ray_origins / scale).reshape(k, 3 * m)
        with np.errstate(divide="ignore", invalid="ignore"):
            inverse = np.where(singular_values > RANK_TOLERANCE * singular_values[:, :1], 1.0 / singular_values, 0.0)
        # x = V Σ⁺ Uᵀ b as batched matrix products (einsum over four operands was the hot spot)
        projected = (np.swapaxes(u, 1, 2) @ rhs[..., None])[..., 0] * inverse
        solution = (np.swapaxes(vt, 1, 2) @ projected[..., None])[..., 0]
    return _finish_linear(solution, scene_points, ray_origins, ray_directions, center, scale, homogeneous) + (
        singular_values,)


def _finish_linear(solution, scene_points, ray_origins, ray_directions, center, scale, homogeneous):
    """Rotation, translation and per-point scales from the stacked linear solution (k, 12 + m)."""
    normalised = (scene_points - center) / scale
    affine = solution[:, :9].reshape(-1, 3, 3)
    if homogeneous:
        flip = np.where(np.linalg.det(affine) < 0, -1.0, 1.0)                # sign: a proper rotation
        solution = solution * flip[:, None]
        affine = affine * flip[:, None, None]
        magnitude = np.linalg.svd(affine, compute_uv=False).mean(axis=1)    # scale: |A| = 1 per axis
        solution = solution / magnitude[:, None]
    rotation = _project_to_rotation(solution[:, :9].reshape(-1, 3, 3))
    if homogeneous:
        translation_normalised = solution[:, 9:12]
    else:
        # with the rotation fixed, T̂ minimises Σ |(I − r rᵀ)(R p̂ + T̂ − ô)|² (closest point to lines)
        projector = np.eye(3) - ray_directions[..., :, None] * ray_directions[..., None, :]
        offset = np.einsum("kij,kmj->kmi", rotation, normalised) - ray_origins / scale
        translation_normalised = -np.linalg.solve(
            projector.sum(axis=1), np.einsum("kmij,kmj->ki", projector, offset)[..., None]
        )[..., 0]
    translation = scale[:, :, 0] * translation_normalised - np.einsum("kij,kj->ki", rotation, center[:, 0])
    probe_points = np.einsum("kij,kmj->kmi", rotation, scene_points) + translation[:, None, :]
    origins = 0.0 if homogeneous else ray_origins
    scales = np.einsum("kmi,kmi->km", probe_points - origins, ray_directions)
    return rotation, translation, scales


def _pose_from_transform(rotation_world_to_probe, translation, cone_axis, camera_distance):
    """(R_c, S, C) from p' = R_wp p + T: R_c = R_wpᵀ, S = −R_wpᵀ T, C = S − D R_c a."""
    camera_rotation = np.swapaxes(rotation_world_to_probe, -1, -2)
    sphere_center = -np.einsum("...ij,...j->...i", camera_rotation, translation)
    camera_center = sphere_center - camera_distance * np.einsum("...ij,j->...i", camera_rotation, cone_axis)
    return camera_rotation, sphere_center, camera_center


def linear_registration(
    scene_points: np.ndarray,
    image_points: np.ndarray,
    intrinsics: Intrinsics,
    cone_axis: np.ndarray,
    camera_distance: float,
    sphere_radius: float,
    *,
    ray_origin: str = "sphere_center",
) -> LinearRegistration:
    """The paper's linear registration (4.2) over all n >= 6 correspondences.

    scene_points : (n, 3) world units; image_points : (n, 2) px in the probe photograph
    cone_axis : (3,) unit camera-space direction towards S; camera_distance : D; sphere_radius : R
    ray_origin : "sphere_center" (the paper: p' = s·r, distant scene) or "reflection_point"
        (p' = m + s·r, exact lines)
    returns : LinearRegistration
    raises : CalibrationError (too few, mismatched, collinear/coplanar, rank-deficient, a pixel off
        the sphere)
    """
    scene_points, image_points = _check_inputs(scene_points, image_points, sphere_radius)
    if ray_origin not in ("sphere_center", "reflection_point"):
        raise ValueError(f"ray_origin must be 'sphere_center' or 'reflection_point', not {ray_origin!r}")
    check_configuration(scene_points)
    origins, directions, hit = _probe_rays(image_points, intrinsics, cone_axis, camera_distance, sphere_radius)
    if not hit.all():
        raise CalibrationError(
            f"image points {np.flatnonzero(~hit).tolist()} lie outside the sphere's outline",
            fix="check the pixels or the sphere outline",
        )
    homogeneous = ray_origin == "sphere_center"
    rotation, translation, scales, singular_values = _solve_linear_batch(
        scene_points[None], origins[None], directions[None], homogeneous
    )
    significant = singular_values[0, -2] if homogeneous else singular_values[0, -1]
    if not significant > RANK_TOLERANCE * singular_values[0, 0]:
        raise CalibrationError(
            "the correspondences give a rank-deficient linear system (degenerate configuration): no pose",
            fix="add points spread around the sphere, on several surfaces",
        )
    camera_rotation, sphere_center, camera_center = _pose_from_transform(
        rotation[0], translation[0], np.asarray(cone_axis, dtype=np.float64), camera_distance
    )
    return LinearRegistration(camera_rotation, camera_center, sphere_center, scales[0], singular_values[0], ray_origin)


# --------------------------------------------------------------------------------------------
# The exact model in the probe frame, batched, and its analytic Jacobian
# --------------------------------------------------------------------------------------------


def _probe_frame_pixels(points_probe, cameras_probe, intrinsics, sphere_radius, *, return_reflections=False):
    """Pixels of probe-frame points through the exact mirror model (Alhazen), batched.

    points_probe : (k, n, 3) scene points in probe frames (camera axes, origin S)
    cameras_probe : (k, 3) camera centres in those frames (−D·a)
    returns : pixels (k, n, 2) (NaN where invalid), valid (k, n)[, reflection points (k, n, 3)]
    """
    k, n, _ = points_probe.shape
    cameras = np.broadcast_to(cameras_probe[:, None, :], (k, n, 3)).reshape(-1, 3)
    reflection, valid = solve_reflection_points(points_probe.reshape(-1, 3), cameras, np.zeros(3), sphere_radius)
    with np.errstate(invalid="ignore"):
        facing = np.einsum("ij,ij->i", reflection, cameras - reflection) >= 0.0
    pixels, in_front = camera_directions_to_pixels(reflection - cameras, intrinsics)
    valid = valid & facing & in_front & np.isfinite(pixels).all(axis=1)
    pixels[~valid] = np.nan
    if return_reflections:
        return pixels.reshape(k, n, 2), valid.reshape(k, n), reflection.reshape(k, n, 3)
    return pixels.reshape(k, n, 2), valid.reshape(k, n)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b over the last axis (np.cross costs more than the arithmetic on small arrays)."""
    out = np.empty(a.shape if a.ndim >= b.ndim else b.shape)
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def _tangent_bases(vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal (e1, e2) perpendicular to each unit vector (..., 3), e1 × e2 = v."""
    helper = np.where(np.abs(vectors[..., :1]) < 0.9, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    first = _cross(vectors, helper)
    first /= np.linalg.norm(first, axis=-1, keepdims=True)
    return first, _cross(vectors, first)


def _mirror_pixel_jacobians(points_probe, cameras_probe, reflection, intrinsics, sphere_radius):
    """Analytic derivatives of the exact mirror projection: d pixel / d p' and d pixel / d c (..., 2, 3).

    The reflection point q is where the path length L(q) = |q − c| + |q − p'| is stationary on the
    sphere (Fermat; the reflection law of paper 4.3 is its first-order condition). With q(t) =
    R·normalise(n + E t) (E: an orthonormal tangent basis at the normal n = q/R), the condition
    R·Eᵀ∇L = 0 gives, by the implicit function theorem,

        dq = R² E H⁻¹ Eᵀ (H_p dp' + H_c dc),     H = R² Eᵀ (H_c + H_p) E − R (n·∇L) I₂

    where ∇L = u_c + u_p (unit vectors c→q, p'→q) and H_x = (I − u_x u_xᵀ)/|q − x| (the Hessian of
    a distance). The pixel is the pinhole projection of q − c (the probe frame has the camera's
    axes). Checked against central differences of the Alhazen solver in the tests. This replaces
    a finite-difference Jacobian that cost 2 × (parameters) extra Alhazen solves per LM iteration.

    points_probe, reflection : (..., 3); cameras_probe : (..., 3) or (3,); returns d_point, d_camera
    """
    fx, fy = intrinsics.pixel_focal
    eye = np.eye(3)
    normal = reflection / sphere_radius
    to_camera = reflection - cameras_probe                      # also the camera-space ray to q
    camera_length = np.linalg.norm(to_camera, axis=-1)
    camera_unit = to_camera / camera_length[..., None]
    to_point = reflection - points_probe
    point_length = np.linalg.norm(to_point, axis=-1)
    point_unit = to_point / point_length[..., None]
    hessian_camera = (eye - camera_unit[..., :, None] * camera_unit[..., None, :]) / camera_length[..., None, None]
    hessian_point = (eye - point_unit[..., :, None] * point_unit[..., None, :]) / point_length[..., None, None]
    first, second = _tangent_bases(normal)
    tangent = np.stack([first, second], axis=-1)                # (..., 3, 2)
    along_normal = np.sum(normal * (camera_unit + point_unit), axis=-1)
    reduced = sphere_radius**2 * np.swapaxes(tangent, -1, -2) @ (hessian_camera + hessian_point) @ tangent
    reduced[..., 0, 0] -= sphere_radius * along_normal
    reduced[..., 1, 1] -= sphere_radius * along_normal
    determinant = reduced[..., 0, 0] * reduced[..., 1, 1] - reduced[..., 0, 1] * reduced[..., 1, 0]
    inverse = np.empty_like(reduced)                            # 2 × 2 inverses in closed form
    inverse[..., 0, 0], inverse[..., 1, 1] = reduced[..., 1, 1], reduced[..., 0, 0]
    inverse[..., 0, 1], inverse[..., 1, 0] = -reduced[..., 0, 1], -reduced[..., 1, 0]
    inverse /= determinant[..., None, None]
    sensitivity = sphere_radius**2 * tangent @ inverse @ np.swapaxes(tangent, -1, -2)   # (..., 3, 3)
    depth = -to_camera[..., 2]
    projection = np.zeros(to_camera.shape[:-1] + (2, 3))
    projection[..., 0, 0] = fx / depth
    projection[..., 0, 2] = fx * to_camera[..., 0] / depth**2
    projection[..., 1, 1] = -fy / depth
    projection[..., 1, 2] = -fy * to_camera[..., 1] / depth**2
    d_point = projection @ sensitivity @ hessian_point
    d_camera = projection @ (sensitivity @ hessian_camera - eye)
    return d_point, d_camera


def _reprojection_errors(rotation_world_to_probe, translation, scene_points, image_points, intrinsics,
                         camera_probe, sphere_radius):
    """Exact pixel errors (k, n) of k hypotheses (inf where invisible)."""
    points_probe = np.einsum("kij,nj->kni", rotation_world_to_probe, scene_points) + translation[:, None, :]
    cameras = np.broadcast_to(camera_probe, (points_probe.shape[0], 3))
    pixels, valid = _probe_frame_pixels(points_probe, cameras, intrinsics, sphere_radius)
    errors = np.linalg.norm(pixels - image_points[None], axis=2)
    return np.where(valid, errors, np.inf)


# --------------------------------------------------------------------------------------------
# RANSAC
# --------------------------------------------------------------------------------------------


def _msac_cost(errors, threshold_px):
    """Σ min(e², τ²) per hypothesis (MSAC; inf errors count as τ²)."""
    return np.sum(np.minimum(np.where(np.isfinite(errors), errors, np.inf) ** 2, threshold_px**2), axis=-1)


def ransac_registration(
    scene_points: np.ndarray,
    image_points: np.ndarray,
    intrinsics: Intrinsics,
    cone_axis: np.ndarray,
    camera_distance: float,
    sphere_radius: float,
    *,
    threshold_px: float = DEFAULT_RANSAC_THRESHOLD_PX,
    seed: int = 0,
    confidence: float = RANSAC_CONFIDENCE,
    max_iterations: int = RANSAC_MAX_ITERATIONS,
) -> RansacRegistration:
    """RANSAC over 8-point samples of the paper's linear solver, exact reprojection scoring.

    Hypotheses come in batches of RANSAC_BATCH from ``np.random.default_rng(seed)``; each is scored
    on all points by the exact finite-distance mirror model (MSAC); a new best is re-fitted on its
    inliers (local optimisation) by both linear solvers, the exact-line one and the paper's (lines
    through S), and a re-fit is kept only if it scores better. Why not minimal 6-point samples of
    the exact-line solver: its affine 3 × 3 block is ill-conditioned under click noise, so
    its hypotheses rarely gather the inliers, and its solve of many noisy points can be far worse
    than a sample. The number of iterations adapts to the inlier
    ratio w as log(1 − confidence) / log(1 − w^m) (m = the sample size).
    returns : RansacRegistration (``pose``: the best-scoring hypothesis; ``errors_px`` its errors)
    raises : CalibrationError if fewer than 6 points are consistent with any hypothesis
    """
    scene_points, image_points = _check_inputs(scene_points, image_points, sphere_radius)
    cone_axis = np.asarray(cone_axis, dtype=np.float64)
    origins, directions, hit = _probe_rays(image_points, intrinsics, cone_axis, camera_distance, sphere_radius)
    candidates = np.flatnonzero(hit)                                       # pixels on the sphere
    if candidates.size < MINIMAL_SAMPLE:
        raise CalibrationError(
            f"only {candidates.size} image points lie inside the sphere's outline: at least {MINIMAL_SAMPLE} needed",
            fix="check the pixels or the sphere outline",
        )
    camera_probe = -camera_distance * cone_axis
    rng = np.random.default_rng(seed)

    def fit(indices_batch, homogeneous=False):
        """(rotations, translations, scales, singular values, errors (k, n)) of k linear fits."""
        fitted = _solve_linear_batch(scene_points[indices_batch], origins[indices_batch],
                                     directions[indices_batch], homogeneous=homogeneous)
        errors = _reprojection_errors(fitted[0], fitted[1], scene_points, image_points, intrinsics,
                                      camera_probe, sphere_radius)
        singular_values = fitted[3]
        rank_index = -2 if homogeneous else -1                  # the homogeneous system has a null vector
        degenerate = ~(singular_values[:, rank_index] > RANK_TOLERANCE * singular_values[:, 0])
        errors[degenerate] = np.inf
        return fitted + (errors,)

    sample_size = min(RANSAC_SAMPLE, candidates.size)
    best, best_cost = None, np.inf                              # best: (rotation, T, scales, sv, errors, kind)
    iterations, required = 0, RANSAC_MIN_ITERATIONS
    while iterations < min(required, max_iterations):
        samples = np.argsort(rng.random((RANSAC_BATCH, candidates.size)), axis=1)[:, :sample_size]
        rotation, translation, scales, singular_values, errors = fit(candidates[samples], homogeneous=True)
        iterations += RANSAC_BATCH
        costs = _msac_cost(errors, threshold_px)
        index = int(np.argmin(costs))
        if costs[index] < best_cost:
            best_cost = costs[index]
            best = (rotation[index], translation[index], scales[index], singular_values[index], errors[index],
                    "sphere_center")
            # local optimisation: re-fit on the inliers (both solvers) until the cost stops improving
            for _ in range(3):
                inliers = np.flatnonzero((best[4] < threshold_px) & hit)
                if inliers.size < MINIMAL_SAMPLE:
                    break
                refits = [fit(inliers[None], homogeneous) for homogeneous in (False, True)]
                refit_costs = [_msac_cost(refit[4][0], threshold_px) for refit in refits]
                choice = int(np.argmin(refit_costs))
                if refit_costs[choice] >= best_cost:
                    break
                best_cost = refit_costs[choice]
                best = tuple(value[0] for value in refits[choice]) + (("reflection_point", "sphere_center")[choice],)
            inlier_ratio = np.mean(best[4] < threshold_px)
            if inlier_ratio >= 1.0:
                required = RANSAC_MIN_ITERATIONS
            elif inlier_ratio > 0:
                required = int(np.ceil(np.log(1 - confidence) / np.log(1 - inlier_ratio**sample_size)))
    inliers = (best[4] < threshold_px) & hit if best is not None else np.zeros_like(hit)
    if inliers.sum() < MINIMAL_SAMPLE:
        raise CalibrationError(
            f"no pose explains {MINIMAL_SAMPLE} or more correspondences within {threshold_px} px",
            fix="check the correspondences (scene points vs pixels) and the sphere outline",
        )
    rotation, translation, scales, singular_values, errors, kind = best
    camera_rotation, sphere_center, camera_center = _pose_from_transform(rotation, translation, cone_axis,
                                                                         camera_distance)
    pose = LinearRegistration(camera_rotation, camera_center, sphere_center, scales, singular_values, kind)
    return RansacRegistration(pose, inliers, errors, iterations)


# --------------------------------------------------------------------------------------------
# Levenberg–Marquardt refinement
# --------------------------------------------------------------------------------------------


def _rotation_vectors_to_matrices(vectors: np.ndarray) -> np.ndarray:
    """Rodrigues: (k, 3) axis-angle (rad) -> (k, 3, 3) rotation matrices (scipy Rotation)."""
    return Rotation.from_rotvec(vectors).as_matrix()


def _skew(vectors: np.ndarray) -> np.ndarray:
    """[v]× (..., 3, 3): [v]× w = v × w."""
    skew = np.zeros(vectors.shape[:-1] + (3, 3))
    skew[..., 0, 1], skew[..., 0, 2], skew[..., 1, 2] = -vectors[..., 2], vectors[..., 1], -vectors[..., 0]
    return skew - np.swapaxes(skew, -1, -2)


@dataclass(frozen=True)
class _PoseState:
    """A full probe pose: R_c (3, 3) world-from-camera, S (3,), D, cone axis a (3,) camera space."""

    rotation: np.ndarray
    center: np.ndarray
    distance: float
    axis: np.ndarray


class _PoseModel:
    """Residuals and analytic Jacobian of a pose, for steps x = [ω (3), δs (3), ℓ, u, v] (some optional).

    Steps are taken about the current pose (no accumulated parametrisation): R_c ← R_c · exp([ω]),
    S ← S + D · R_c · δs, D ← D · e^ℓ, a ← normalise(a + u e1 + v e2) (e1, e2 ⊥ a); all
    dimensionless, so LM is unit- and rotation-invariant. These are the 9 degrees of freedom of the
    problem (camera pose 6, sphere centre 3; a sphere has no orientation of its own): D and a are
    the sphere's position in the camera frame, which its outline measures (paper 4.1); with
    ``refine_distance``/``refine_axis`` off they are held fixed (a hard outline constraint).
    """

    def __init__(self, scene_points, image_points, intrinsics, sphere_radius, refine_distance, refine_axis,
                 observed_half_angle, observed_axis, prior_weight):
        self.scene_points, self.image_points, self.intrinsics = scene_points, image_points, intrinsics
        self.radius, self.prior_weight = sphere_radius, float(prior_weight)
        self.refine_distance, self.refine_axis = refine_distance, refine_axis
        self.observed_half_angle, self.observed_axis = observed_half_angle, observed_axis
        self.observed_basis = _tangent_bases(observed_axis)
        self.focal_px = float(np.mean(intrinsics.pixel_focal))
        self.size = 6 + int(refine_distance) + 2 * int(refine_axis)
        self.prior_count = (int(refine_distance) + 2 * int(refine_axis)) if self.prior_weight > 0 else 0

    def step(self, state: _PoseState, x: np.ndarray) -> _PoseState:
        rotation = state.rotation @ _rotation_vectors_to_matrices(x[None, 0:3])[0]
        center = state.center + state.distance * state.rotation @ x[3:6]
        distance, axis, column = state.distance, state.axis, 6
        if self.refine_distance:
            distance, column = state.distance * np.exp(x[6]), 7
        if self.refine_axis:
            first, second = _tangent_bases(state.axis)
            axis = state.axis + x[column] * first + x[column + 1] * second
            axis = axis / np.linalg.norm(axis)
        return _PoseState(rotation, center, float(distance), axis)

    def evaluate(self, state: _PoseState):
        """(residuals (2n + p,), valid (n,), cache for :meth:`jacobian`): pixel residuals (x, y
        interleaved; INVISIBLE_RESIDUAL_PX where a point is invisible), then the outline priors."""
        points_probe = (self.scene_points - state.center) @ state.rotation
        camera_probe = -state.distance * state.axis
        pixels, valid, reflection = _probe_frame_pixels(points_probe[None], camera_probe[None], self.intrinsics,
                                                        self.radius, return_reflections=True)
        pixels, valid, reflection = pixels[0], valid[0], reflection[0]
        residuals = np.where(valid[:, None], pixels - self.image_points, INVISIBLE_RESIDUAL_PX).ravel()
        if self.prior_count:
            prior = []
            if self.refine_distance:
                prior.append(self.focal_px * (float(tangent_half_angle(state.distance, self.radius))
                                              - self.observed_half_angle))
            if self.refine_axis:
                prior += [self.focal_px * (state.axis - self.observed_axis) @ basis for basis in self.observed_basis]
            residuals = np.concatenate([residuals, self.prior_weight * np.asarray(prior)])
        return residuals, valid, (points_probe, camera_probe, reflection, valid)

    def jacobian(self, state: _PoseState, cache) -> np.ndarray:
        """Analytic Jacobian (2n + p, size) of :meth:`evaluate`'s residuals w.r.t. the step x."""
        points_probe, camera_probe, reflection, valid = cache
        n = points_probe.shape[0]
        # invisible points have constant residuals: any point on the sphere keeps the algebra finite
        reflection = np.where(valid[:, None], reflection,
                              self.radius * points_probe / np.linalg.norm(points_probe, axis=1, keepdims=True))
        with np.errstate(all="ignore"):
            d_point, d_camera = _mirror_pixel_jacobians(points_probe, camera_probe, reflection, self.intrinsics,
                                                        self.radius)
        columns = [d_point @ _skew(points_probe), -state.distance * d_point]   # dp'/dω = [p']×, dp'/dδs = −D
        if self.refine_distance:
            columns.append((d_camera @ camera_probe)[..., None])                 # dc/dℓ = c
        if self.refine_axis:
            first, second = _tangent_bases(state.axis)                           # dc/d(u, v) = −D (e1, e2)
            columns.append(-state.distance * np.stack([d_camera @ first, d_camera @ second], axis=-1))
        point_jacobian = np.concatenate(columns, axis=-1)                        # (n, 2, size)
        point_jacobian[~valid] = 0.0
        jacobian = np.zeros((2 * n + self.prior_count, self.size))
        jacobian[: 2 * n] = point_jacobian.reshape(2 * n, self.size)
        if self.prior_count:
            row, column = 2 * n, 6
            scale = self.prior_weight * self.focal_px
            if self.refine_distance:
                half_angle = float(tangent_half_angle(state.distance, self.radius))
                jacobian[row, 6] = -scale * np.tan(half_angle)                   # d asin(R/D) / dℓ = −tan α_t
                row, column = row + 1, 7
            if self.refine_axis:
                for i, basis in enumerate(self.observed_basis):
                    jacobian[row + i, column:column + 2] = scale * np.array([first @ basis, second @ basis])
        return jacobian


def _robust_weights(point_norms: np.ndarray, loss: str, scale: float) -> np.ndarray:
    """IRLS weights w(e) = ρ'(e)/e: Huber min(1, c/e), Cauchy 1/(1 + (e/c)²), or 1 ("linear")."""
    if loss == "huber":
        return np.minimum(1.0, scale / np.maximum(point_norms, 1e-300))
    if loss == "cauchy":
        return 1.0 / (1.0 + (point_norms / scale) ** 2)
    if loss == "linear":
        return np.ones_like(point_norms)
    raise ValueError(f"loss must be 'huber', 'cauchy' or 'linear', not {loss!r}")


def _robust_cost(point_norms: np.ndarray, loss: str, scale: float) -> np.ndarray:
    """Σ ρ(e) over the last axis: Huber (quadratic inside c), Cauchy c² log(1 + (e/c)²), or e²."""
    if loss == "huber":
        rho = np.where(point_norms <= scale, point_norms**2, 2 * scale * point_norms - scale**2)
    elif loss == "cauchy":
        rho = scale**2 * np.log1p((point_norms / scale) ** 2)
    else:
        rho = point_norms**2
    return rho.sum(axis=-1)


def _center_covariance(model: _PoseModel, state: _PoseState, jacobian: np.ndarray, weights: np.ndarray,
                       sigma_squared: float) -> np.ndarray:
    """σ² (JᵀWJ)⁻¹ of the δs block, mapped to world units (S = S0 + D R_c δs)."""
    normal = jacobian.T @ (weights[:, None] * jacobian)
    covariance_parameters = sigma_squared * np.linalg.pinv(normal)
    to_world = state.distance * state.rotation
    return to_world @ covariance_parameters[3:6, 3:6] @ to_world.T


def refine_registration(
    scene_points: np.ndarray,
    image_points: np.ndarray,
    intrinsics: Intrinsics,
    camera_rotation: np.ndarray,
    sphere_center: np.ndarray,
    cone_axis: np.ndarray,
    camera_distance: float,
    sphere_radius: float,
    *,
    inliers: np.ndarray | None = None,
    refine_distance: bool = True,
    refine_axis: bool = False,
    loss: str = "huber",
    loss_scale_px: float = ROBUST_LOSS_SCALE_PX,
    max_iterations: int = LM_MAX_ITERATIONS,
    outline_prior_weight: float = OUTLINE_PRIOR_WEIGHT,
    observed_axis: np.ndarray | None = None,
    observed_distance: float | None = None,
) -> RefinedRegistration:
    """Levenberg–Marquardt of the pose on the exact reprojection error (no distant-scene assumption).

    Minimises Σ_k ρ(|π(p_k; R_c, S, D, a) − q_k|) + |priors|² over the ``inliers``, where π is the
    finite-distance mirror model (Alhazen) and ρ the robust loss (IRLS weights; ``"linear"``: plain
    least squares, the maximum-likelihood estimate for Gaussian click noise). The Jacobian is
    analytic (:func:`_mirror_pixel_jacobians`). With ``refine_distance`` (``refine_axis``) D (the
    cone axis) is refined too, tied to the outline's values (``observed_distance``/``observed_axis``,
    default: the start) by a prior of weight ``outline_prior_weight`` (pixel-equivalent residuals
    f·Δα_t and f·Δa, about the outline's radius and centre errors in px: weight w says the outline
    is w times more precise than a click); without them D (a) is held at the start (hard constraint).
    Covariance of S: σ̂² (JᵀWJ)⁻¹ with σ̂² = Σ w r² / (2 n_in − parameters), mapped to world units.
    Hand-written LM kept over scipy.optimize.least_squares: scipy's losses act per residual component,
    not on a point's 2D error, and with robustified residuals its per-call overhead made it slower.
    returns : RefinedRegistration (residuals of all points, inf where invisible)
    """
    scene_points, image_points = _check_inputs(scene_points, image_points, sphere_radius)
    inliers = np.ones(scene_points.shape[0], dtype=bool) if inliers is None else np.asarray(inliers, dtype=bool)
    cone_axis = np.asarray(cone_axis, dtype=np.float64)
    cone_axis = cone_axis / np.linalg.norm(cone_axis)
    observed_axis = cone_axis if observed_axis is None else np.asarray(observed_axis, dtype=np.float64)
    observed_distance = float(camera_distance) if observed_distance is None else float(observed_distance)
    model = _PoseModel(
        scene_points[inliers], image_points[inliers], intrinsics, float(sphere_radius), refine_distance, refine_axis,
        float(tangent_half_angle(observed_distance, sphere_radius)), observed_axis, outline_prior_weight,
    )
    state = _PoseState(np.asarray(camera_rotation, dtype=np.float64), np.asarray(sphere_center, dtype=np.float64),
                       float(camera_distance), cone_axis)
    n_points = int(inliers.sum())

    def cost_of(residual):
        norms = np.linalg.norm(residual[: 2 * n_points].reshape(n_points, 2), axis=1)
        return float(_robust_cost(norms, loss, loss_scale_px) + np.sum(residual[2 * n_points:] ** 2))

    def weights_of(residual):
        norms = np.linalg.norm(residual[: 2 * n_points].reshape(n_points, 2), axis=1)
        return np.concatenate([np.repeat(_robust_weights(norms, loss, loss_scale_px), 2),
                               np.ones(residual.size - 2 * n_points)])

    residual, _, cache = model.evaluate(state)
    jacobian = model.jacobian(state, cache)
    cost = cost_of(residual)
    damping = LM_INITIAL_DAMPING
    converged, iteration = False, 0
    for iteration in range(1, max_iterations + 1):
        weights = weights_of(residual)
        normal = jacobian.T @ (weights[:, None] * jacobian)
        gradient = jacobian.T @ (weights * residual)
        improved, step = False, np.zeros(model.size)
        for _ in range(12):
            try:
                step = np.linalg.solve(normal + damping * np.diag(np.diag(normal) + 1e-300), -gradient)
            except np.linalg.LinAlgError:
                damping *= 10
                continue
            # decrease of Σ w r² that the Gauss–Newton model predicts for this step: too small, converged
            predicted = -(2.0 * gradient @ step + step @ normal @ step)
            if predicted < max(LM_RELATIVE_COST_TOLERANCE * cost, LM_ABSOLUTE_COST_TOLERANCE) \
                    or np.max(np.abs(step)) < LM_STEP_TOLERANCE:
                break
            candidate = model.step(state, step)
            candidate_residual, _, candidate_cache = model.evaluate(candidate)
            candidate_cost = cost_of(candidate_residual)
            if candidate_cost < cost:
                improved = True
                state, cost, residual, cache = candidate, candidate_cost, candidate_residual, candidate_cache
                damping = max(damping / 3, 1e-12)
                break
            damping *= 4
        if not improved:
            converged = True
            break
        jacobian = model.jacobian(state, cache)

    # ---- covariance of S at the optimum: σ̂² (JᵀWJ)⁻¹
    weights = weights_of(residual)
    dof = max(2 * n_points - model.size, 1)
    sigma_squared = float(np.sum(weights[: 2 * n_points] * residual[: 2 * n_points] ** 2)) / dof
    covariance_center = _center_covariance(model, state, jacobian, weights, sigma_squared)

    rotation, center, distance, axis = state.rotation, state.center, state.distance, state.axis
    camera_center = center - distance * rotation @ axis
    pixels, visible = scene_points_to_pixels(scene_points, intrinsics, rotation, camera_center, center, sphere_radius)
    residuals_px = np.where(visible, np.linalg.norm(pixels - image_points, axis=1), np.inf)
    used = residuals_px[inliers]
    rms = float(np.sqrt(np.mean(np.where(np.isfinite(used), used, INVISIBLE_RESIDUAL_PX) ** 2)))
    return RefinedRegistration(
        rotation, camera_center, center, float(distance), axis, residuals_px, rms, covariance_center,
        np.sqrt(np.maximum(np.diag(covariance_center), 0.0)), iteration, converged,
    )


# --------------------------------------------------------------------------------------------
# The bound: how well can S be known at all?
# --------------------------------------------------------------------------------------------


def sphere_center_lower_bound(
    scene_points: np.ndarray,
    intrinsics: Intrinsics,
    camera_rotation: np.ndarray,
    camera_center: np.ndarray,
    sphere_center: np.ndarray,
    sphere_radius: float,
    *,
    noise_px: float = 1.0,
    outline_std_px: float | None = None,
) -> np.ndarray:
    """Cramér–Rao lower bound on the covariance (3, 3) of S, world units, for a given true pose.

    Independent Gaussian click noise of ``noise_px`` per image axis on the pixels of
    ``scene_points``; the Fisher information is JᵀJ / σ² with J the Jacobian of the exact model
    (9 parameters: camera pose and S). ``outline_std_px``: None, no outline (D and the cone axis
    come from the clicks alone); 0, an exact outline (D and the axis fixed: 6 parameters); σ_o > 0,
    an outline whose radius and centre are known to σ_o px (priors f·Δα_t, f·Δa of weight
    noise_px/σ_o). Any unbiased estimator has Cov(Ŝ) ⪰ this; √trace is the RMS error it can reach.
    """
    scene_points = np.asarray(scene_points, dtype=np.float64)
    camera_rotation = np.asarray(camera_rotation, dtype=np.float64)
    sphere_center = np.asarray(sphere_center, dtype=np.float64)
    offset = camera_rotation.T @ (sphere_center - np.asarray(camera_center, dtype=np.float64))
    distance = float(np.linalg.norm(offset))
    state = _PoseState(camera_rotation, sphere_center, distance, offset / distance)
    hard = outline_std_px is not None and outline_std_px == 0
    weight = 0.0 if outline_std_px is None or hard else noise_px / float(outline_std_px)
    model = _PoseModel(scene_points, np.zeros((scene_points.shape[0], 2)), intrinsics, float(sphere_radius),
                       not hard, not hard, float(tangent_half_angle(distance, sphere_radius)), state.axis, weight)
    _, valid, cache = model.evaluate(state)
    jacobian = model.jacobian(state, cache)
    if not valid.all():
        raise CalibrationError(f"scene points {np.flatnonzero(~valid).tolist()} are not visible in the sphere")
    return _center_covariance(model, state, jacobian, np.ones(jacobian.shape[0]), noise_px**2)


# --------------------------------------------------------------------------------------------
# The cone of tangent rays from the correspondences alone (no outline in the photo)
# --------------------------------------------------------------------------------------------

#: Search of the cone (S's pixel (u, v) and log D): a coarse grid of CONE_SEARCH_GRID³ cones over
#: ± CONE_SEARCH_SPAN (fraction of the image points' spread, log D) around the start, then the
#: CONE_SEARCH_BEAMS best separated grid cones are each refined by CONE_SEARCH_FINE_LEVELS levels of
#: a 3 × 3 × 3 pattern search whose step halves per level, and the best of them wins. Several beams
#: because one greedy coarse-to-fine path can pick a wrong basin while the true one is among the
#: best few coarse cones. The fine levels end at ~1 px and 0.3 % of D: the 9-parameter LM
#: that follows converges from there in a few iterations.
CONE_SEARCH_GRID = 9
CONE_SEARCH_SPAN = 0.45
#: Outline radii of the coarse grid, relative to the smallest disc about the candidate centre that
#: holds every click (slightly less: clicks are noisy; more: clicks rarely reach the rim), and the
#: first log-D step of the pattern search.
CONE_SEARCH_RADIUS_MARGINS = (-0.01, 0.04, 0.1, 0.18, 0.3)
CONE_SEARCH_LOG_STEP = 0.04
CONE_SEARCH_BEAMS = 3
CONE_SEARCH_FINE_LEVELS = 4
#: Rays passing within this many radii of a candidate sphere count as grazing hits.
CONE_SEARCH_GRAZE = 1.05
#: Smallest robust-cost cap (px): at the finest levels, clicked points are this noisy.
CONE_SEARCH_MIN_TAU_PX = 10.0
#: Cauchy re-weighted re-solves of each candidate's linear pose (see _cone_candidates_errors).
CONE_SEARCH_REWEIGHT_ROUNDS = 1
CONE_SEARCH_COARSE_REWEIGHT = 1
#: Newton iterations of the polar decomposition; inverse iterations of a warm-started eigenvector.
POLAR_ITERATIONS = 5
INVERSE_ITERATIONS = 2


def _nearest_rotations_polar(matrices: np.ndarray, iterations: int = POLAR_ITERATIONS) -> np.ndarray:
    """Nearest rotations (k, 3, 3) of matrices with det > 0: the orthogonal polar factor, by scaled
    Newton iteration X ← (ζX + (ζX)⁻ᵀ)/2, ζ = |det X|^(−1/3) (quadratic convergence; the same
    result as the SVD projection of :func:`_project_to_rotation`, without a LAPACK call per matrix:
    the cone search projects hundreds of matrices per level). Kept over ``Rotation.from_matrix``
    and ``scipy.linalg.polar`` (same result to rounding): both are slower on these batches."""
    current = matrices
    for _ in range(iterations):
        first, second, third = current[..., 0, :], current[..., 1, :], current[..., 2, :]
        cofactors = np.stack([_cross(second, third), _cross(third, first), _cross(first, second)], axis=-2)
        determinant = np.sum(first * cofactors[..., 0, :], axis=-1)[..., None, None]   # (X⁻ᵀ = cof / det)
        zeta = np.abs(determinant) ** (-1.0 / 3.0)
        current = 0.5 * (zeta * current + cofactors / (zeta * determinant))
    return current


def _homogeneous_reduced_batch(scene_points, ray_directions, weights, start=None):
    """The paper's homogeneous solve (M p̃_k = s_k r_k) for k candidate cones, scales eliminated.

    For fixed X = [A | T] the best scale is s_k = r_kᵀ X p̃_k, which leaves the residual
    (I − r_k r_kᵀ) X p̃_k: the (12 + n)-unknown system of :func:`_solve_linear_batch` reduces to the
    12 × 12 Gram matrix G = Σ_k w_k (p̃_k p̃_kᵀ) ⊗ (I − r_k r_kᵀ), whose least eigenvector is X (up to
    scale, fixed as in the full solve). Same minimiser of the algebraic error as the full system up
    to its normalisation (|X| = 1 here, |X|² + Σ s_k² = 1 there), and a 12 × 12 instead of a
    (12 + n)² eigenproblem per candidate: the cone search solves hundreds of them. With ``start``
    (k, 12) (a neighbouring cone's X) the eigenvector comes from INVERSE_ITERATIONS steps of inverse
    iteration instead of an eigendecomposition (one batched solve each, ~15 × cheaper than eigh).

    scene_points (n, 3) shared; ray_directions (k, n, 3) unit; weights (k, n) >= 0
    returns : rotation_world_to_probe (k, 3, 3), translation T (k, 3), X (k, 12) unit, row-major
    """
    k, n, _ = ray_directions.shape
    center = scene_points.mean(axis=0)
    scale = float(np.sqrt(np.mean(np.sum((scene_points - center) ** 2, axis=1)))) or 1.0
    homogeneous_points = np.concatenate([(scene_points - center) / scale, np.ones((n, 1))], axis=1)   # p̃ (n, 4)
    projectors = np.eye(3) - ray_directions[..., :, None] * ray_directions[..., None, :]              # (k, n, 3, 3)
    outer = (homogeneous_points[:, :, None] * homogeneous_points[:, None, :]).reshape(n, 16)
    gram = np.swapaxes(projectors.reshape(k, n, 9) * weights[..., None], 1, 2) @ outer              # (k, 9, 16)
    gram = gram.reshape(k, 3, 3, 4, 4).transpose(0, 1, 3, 2, 4).reshape(k, 12, 12)   # X row-major: (i b), (j c)
    if start is None:
        solution = np.linalg.eigh(gram)[1][:, :, 0]
    else:
        shifted = gram + 1e-12 * np.trace(gram, axis1=1, axis2=2)[:, None, None] * np.eye(12)
        solution = start
        for _ in range(INVERSE_ITERATIONS):
            solution = np.linalg.solve(shifted, solution[..., None])[..., 0]
            solution /= np.linalg.norm(solution, axis=1, keepdims=True)
    affine, translation = solution.reshape(k, 3, 4)[:, :, :3], solution.reshape(k, 3, 4)[:, :, 3]
    determinant = np.linalg.det(affine)
    sign = np.where(determinant < 0, -1.0, 1.0)                    # a proper rotation, not a reflection
    magnitude = np.abs(determinant) ** (1.0 / 3.0)                 # |A| = 1: geometric mean of its scales
    rotation = _nearest_rotations_polar(sign[:, None, None] * affine / magnitude[:, None, None])
    translation = (scale * sign / magnitude)[:, None] * translation - rotation @ center
    return rotation, translation, solution


def _batched_probe_rays(image_points, intrinsics, sphere_centers_camera, sphere_radius):
    """Reflected camera rays for k candidate sphere centres at once (camera space, origin C).

    sphere_centers_camera : (k, 3); returns origins (k, n, 3) relative to each S, directions
    (k, n, 3), hit (k, n) (the ray hits, or grazes within CONE_SEARCH_GRAZE radii, its sphere)
    """
    rays = pixels_to_camera_directions(image_points, intrinsics)  # (n, 3) unit, from C at 0
    along = np.einsum("kj,nj->kn", sphere_centers_camera, rays)  # d·s
    discriminant = along**2 - np.sum(sphere_centers_camera**2, axis=1)[:, None] + sphere_radius**2
    # A noisy click just outside a candidate's outline grazes it (closest approach) rather than
    # ruling the candidate out: otherwise noise near the rim biases the search towards large discs.
    # discriminant = R² − (closest approach)²: allow rays passing within CONE_SEARCH_GRAZE · R
    hit = discriminant >= sphere_radius**2 * (1.0 - CONE_SEARCH_GRAZE**2)  # (k, n)
    t = along - np.sqrt(np.maximum(discriminant, 0.0))
    points = t[..., None] * rays[None]  # (k, n, 3)
    normals = (points - sphere_centers_camera[:, None, :]) / sphere_radius
    directions = rays[None] - 2.0 * np.einsum("knj,nj->kn", normals, rays)[..., None] * normals
    return points - sphere_centers_camera[:, None, :], directions, hit


def _cone_candidates_errors(scene_points, image_points, intrinsics, sphere_radius, pixels, distances, active,
                            reweight_rounds=None, start=None):
    """Exact reprojection errors (k, n) of the linear pose of each candidate cone, its X (k, 12) and
    that pose (rotation_world_to_probe (k, 3, 3), T (k, 3)).

    The pose is solved on the ``active`` points ((n,) or (k, n)) whose rays hit the candidate's
    sphere (a wild click outside the outline leaves the solve instead of ruling the candidate out),
    then re-solved ``reweight_rounds`` times with Cauchy weights 1 / (1 + (e / c)²) of its own
    errors (c = 2 × their median): the plain linear solve is least squares, and a few gross
    mis-clicks can move the pose at the true cone far enough that an unweighted
    score can rank the true cone below wrong ones. ``start`` (k, 12): warm starts for the solves.
    """
    reweight_rounds = CONE_SEARCH_REWEIGHT_ROUNDS if reweight_rounds is None else reweight_rounds
    axes = pixels_to_camera_directions(pixels, intrinsics)
    centers = distances[:, None] * axes
    _, directions, hits = _batched_probe_rays(image_points, intrinsics, centers, sphere_radius)
    weights = (hits & np.broadcast_to(active, hits.shape)).astype(np.float64)
    errors = np.full((len(pixels), len(image_points)), np.inf)
    solutions = np.zeros((len(pixels), 12))
    poses = (np.broadcast_to(np.eye(3), (len(pixels), 3, 3)).copy(), np.zeros((len(pixels), 3)))
    usable = weights.sum(axis=1) >= MINIMAL_SAMPLE
    if not usable.any():
        return errors, solutions, poses
    with np.errstate(all="ignore"):
        used = weights[usable]
        solution = None if start is None else start[usable]
        for round_ in range(reweight_rounds + 1):
            try:
                # The paper's homogeneous solve: biased by ~1 px (distant-scene assumption) but robust to
                # click noise; the exact-line solve has an ill-conditioned 12-dof affine fit (1 px of noise
                # moved S by decimetres in tests). The LM that follows removes the bias.
                rotation, translation, solution = _homogeneous_reduced_batch(scene_points, directions[usable], used,
                                                                             solution)
            except np.linalg.LinAlgError:
                return errors, solutions, poses
            points_probe = scene_points @ np.swapaxes(rotation, 1, 2) + translation[:, None, :]
            projected, valid = _probe_frame_pixels(points_probe, -centers[usable], intrinsics, sphere_radius)
            candidate_errors = np.where(valid, np.linalg.norm(projected - image_points[None], axis=2), np.inf)
            if round_ < reweight_rounds:
                # median error over the points in the solve (lower median; sorting beats nanmedian here)
                counted = np.isfinite(candidate_errors) & (weights[usable] > 0)
                ordered = np.sort(np.where(counted, candidate_errors, np.inf), axis=1)
                middle = np.maximum(counted.sum(axis=1) - 1, 0) // 2
                scale = 2.0 * np.maximum(ordered[np.arange(len(ordered)), middle], 1e-3)[:, None]
                used = weights[usable] / (1.0 + (np.where(np.isfinite(candidate_errors), candidate_errors, 1e30)
                                                 / scale) ** 2)
        errors[usable], solutions[usable] = candidate_errors, solution
        poses[0][usable], poses[1][usable] = rotation, translation
    return errors, solutions, poses


def _active_points(errors, tau, previous):
    """Points the next linear solves use: those within max(3 median, 3 τ) of a hypothesis (k, n)
    (IRLS-like: wild clicks drop out), or the previous set where fewer than 6 would remain."""
    limit = np.maximum(3.0 * np.median(np.where(np.isfinite(errors), errors, 1e30), axis=1), 3.0 * tau)
    candidate = errors < limit[:, None]
    return np.where((candidate.sum(axis=1) >= MINIMAL_SAMPLE)[:, None], candidate, previous)


def estimate_cone_from_correspondences(scene_points: np.ndarray, image_points: np.ndarray, intrinsics: Intrinsics,
                                       sphere_radius: float) -> tuple[np.ndarray, float, float]:
    """The sphere's direction and distance (the cone of tangent rays) from the correspondences.

    When the photo gives no usable outline (a mirror sphere's rim is only a ~10% step in brightness
    against what it reflects at grazing angles), the correspondences still fix it: for the right
    cone the linear solve reproduces every clicked pixel through the exact mirror model (to its
    ~1 px distant-scene bias); for a wrong one it cannot. Each candidate cone (S's pixel, log D) is
    scored by the robust reprojection cost Σ min(e, τ)² of its linear pose (τ shrinking with the
    search step); see CONE_SEARCH_* for the search. The LM of :func:`refine_registration` then
    polishes the cone jointly with the pose. Starts from the image points' centroid and spread
    (they lie inside the outline).

    returns : cone_axis (3,) unit camera space, camera_distance D, final cost (px²)
    """
    search = _search_cone(scene_points, image_points, intrinsics, sphere_radius)
    return search.cone_axis, search.camera_distance, search.cost


@dataclass(frozen=True)
class _ConeSearch:
    """The searched cone (axis, D, robust cost), the linear pose there (world-from-camera rotation,
    S) and the points its linear solves used (``active``, (n,) bool: wild clicks left out)."""

    cone_axis: np.ndarray
    camera_distance: float
    cost: float
    camera_rotation: np.ndarray
    sphere_center: np.ndarray
    active: np.ndarray


def _search_cone(scene_points, image_points, intrinsics, sphere_radius, *, beams=None, fine_levels=None) -> _ConeSearch:
    """:func:`estimate_cone_from_correspondences`, with the linear pose and the points used."""
    beams = CONE_SEARCH_BEAMS if beams is None else beams
    fine_levels = CONE_SEARCH_FINE_LEVELS if fine_levels is None else fine_levels
    focal = float(np.sqrt(np.prod(intrinsics.pixel_focal)))
    n = len(image_points)
    centroid = image_points.mean(axis=0)
    spread = 1.1 * float(np.max(np.linalg.norm(image_points - centroid, axis=1)))

    def score(centers_px, log_distances, active, step_px, reweight_rounds=None, start=None):
        tau = max(CONE_SEARCH_MIN_TAU_PX, 0.8 * step_px)
        errors, solutions, poses = _cone_candidates_errors(scene_points, image_points, intrinsics, sphere_radius,
                                                           centers_px, np.exp(log_distances), active, reweight_rounds,
                                                           start)
        return np.sum(np.minimum(errors, tau) ** 2, axis=1), errors, tau, (solutions, poses)

    # ---- coarse grid: outline centres around the centroid × outline radii that contain the clicks
    # (every clicked pixel lies inside the outline: r >= max_k |q_k − centre|, up to noise), so that
    # no candidate is wasted on a disc that leaves clicks outside, and D follows from r
    # (the outline subtends α_t ≈ atan(r / f), D = R / sin α_t, paper 4.1).
    grid = np.linspace(-1.0, 1.0, CONE_SEARCH_GRID)
    margins = np.asarray(CONE_SEARCH_RADIUS_MARGINS)
    cells = np.stack(np.meshgrid(grid, grid, np.arange(margins.size), indexing="ij"), axis=-1).reshape(-1, 3)
    centers_px = centroid + CONE_SEARCH_SPAN * spread * cells[:, :2]
    enclosing = np.max(np.linalg.norm(image_points[None] - centers_px[:, None], axis=2), axis=1)
    radii_px = enclosing * (1.0 + margins[cells[:, 2].astype(int)])
    log_distances = np.log(sphere_radius / np.sin(np.arctan(radii_px / focal)))
    spacing = CONE_SEARCH_SPAN * spread * (grid[1] - grid[0])
    costs, errors, tau, (solutions, poses) = score(centers_px, log_distances, np.ones(n, dtype=bool), spacing,
                                                   CONE_SEARCH_COARSE_REWEIGHT)
    chosen: list[int] = []
    open_cells = np.isfinite(costs)
    while len(chosen) < beams and open_cells.any():  # the best cones that are not grid neighbours of a better one
        index = int(np.argmin(np.where(open_cells, costs, np.inf)))
        chosen.append(index)
        open_cells &= np.max(np.abs(cells - cells[index]), axis=1) > 1.5
    if not chosen:
        raise CalibrationError(
            "the sphere's outline is not authored and could not be found from the correspondences",
            fix="author relight:sphereCenterPixel and relight:sphereRadiusPixels (pixels)")
    chosen = np.array(chosen)
    beam_centers, beam_logs, beam_costs = centers_px[chosen], log_distances[chosen], costs[chosen]
    beam_solutions, beam_rotations, beam_translations = solutions[chosen], poses[0][chosen], poses[1][chosen]
    active = _active_points(errors[chosen], tau, np.ones((len(chosen), n), dtype=bool))
    step = np.array([spacing / 2, spacing / 2, CONE_SEARCH_LOG_STEP])  # the optimum is within half a cell

    # ---- pattern search per beam (all beams in one batch): 27 cones around each, step halving
    pattern = np.stack(np.meshgrid(*(np.array([-1.0, 0.0, 1.0]),) * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    for _ in range(fine_levels):
        offsets = pattern[None] * step                               # (1, 27, 3)
        centers_px = (beam_centers[:, None] + offsets[..., :2]).reshape(-1, 2)
        log_distances = (beam_logs[:, None] + offsets[..., 2]).reshape(-1)
        costs, errors, tau, (solutions, poses) = score(centers_px, log_distances,
                                                       np.repeat(active, len(pattern), axis=0), step[0],
                                                       start=np.repeat(beam_solutions, len(pattern), axis=0))
        costs, errors = costs.reshape(len(chosen), len(pattern)), errors.reshape(len(chosen), len(pattern), n)
        best = np.argmin(costs, axis=1)
        rows = np.arange(len(chosen))
        beam_centers = centers_px.reshape(len(chosen), len(pattern), 2)[rows, best]
        beam_logs = log_distances.reshape(len(chosen), len(pattern))[rows, best]
        beam_costs = costs[rows, best]
        picked = rows * len(pattern) + best
        beam_solutions, beam_rotations, beam_translations = solutions[picked], poses[0][picked], poses[1][picked]
        active = _active_points(errors[rows, best], tau, active)
        step = step / 2
    winner = int(np.argmin(beam_costs))
    if not np.isfinite(beam_costs[winner]):
        raise CalibrationError(
            "the sphere's outline is not authored and could not be found from the correspondences",
            fix="author relight:sphereCenterPixel and relight:sphereRadiusPixels (pixels)")
    axis = pixels_to_camera_directions(beam_centers[winner][None], intrinsics)[0]
    distance = float(np.exp(beam_logs[winner]))
    camera_rotation, sphere_center, _ = _pose_from_transform(beam_rotations[winner], beam_translations[winner], axis,
                                                             distance)
    return _ConeSearch(axis, distance, float(beam_costs[winner]), camera_rotation, sphere_center, active[winner])


# --------------------------------------------------------------------------------------------
# Front end
# --------------------------------------------------------------------------------------------


def calibrate_probe(
    scene_points: np.ndarray,
    image_points: np.ndarray,
    intrinsics: Intrinsics,
    sphere_radius: float,
    *,
    outline: SphereOutline | tuple | None = None,
    seed: int = 0,
    ransac_threshold_px: float = DEFAULT_RANSAC_THRESHOLD_PX,
    refine_distance: bool = True,
    refine_axis: bool = False,
) -> ProbeCalibration:
    """Calibrate a lightprobe: linear (paper 4.2) -> RANSAC (exact model) -> LM (exact model).

    scene_points : (n, 3) world units; image_points : (n, 2) px in the probe photograph, n >= 6
    sphere_radius : R, world units; outline : SphereOutline (detected) or (center (2,) px, radius px)
    (authored relight:sphereCenterPixel / relight:sphereRadiusPixels): it gives the cone axis and D
    (paper 4.1); None: the cone is searched from the correspondences
    (:func:`estimate_cone_from_correspondences`) and refined freely.
    Steps: RANSAC (inliers, a start); a robust (Huber) LM from it on RANSAC's inliers; then the
    maximum-likelihood fit for Gaussian click noise, plain least squares on the inliers of the
    robust fit (re-classified until stable): on inliers a robust loss only discards information
    (Huber at 2 px down-weights 14 % of 1 px-noise clicks).
    returns : ProbeCalibration (``linear_sphere_center``: the paper's linear estimate on the inliers)
    raises : CalibrationError for: R <= 0, mismatched or too few correspondences, collinear/coplanar
        or rank-deficient configurations, no consistent pose, or a scene point that the final camera
        cannot see in the sphere (the message names its index)
    """
    scene_points, image_points = _check_inputs(scene_points, image_points, sphere_radius)
    check_configuration(scene_points)

    def refine(start, inliers, loss, weight, observed):
        rotation, center, axis, start_distance = start
        return refine_registration(scene_points, image_points, intrinsics, rotation, center, axis, start_distance,
                                   sphere_radius, inliers=inliers, loss=loss, outline_prior_weight=weight,
                                   refine_distance=refine_distance, refine_axis=refine_axis,
                                   observed_axis=observed[0], observed_distance=observed[1])

    if outline is None:
        # No outline: the cone comes from the correspondences and LM refines it freely (no prior):
        # first from the search's linear pose on the points it kept, so that RANSAC then works with
        # an exact cone (the searched one is a few px off, which costs RANSAC inliers).
        search = _search_cone(scene_points, image_points, intrinsics, sphere_radius)
        refine_distance, refine_axis, prior_weight = True, True, 0.0
        observed = (search.cone_axis, search.camera_distance)
        refined = refine((search.camera_rotation, search.sphere_center, search.cone_axis, search.camera_distance),
                         search.active, "huber", 0.0, observed)
        cone_axis, distance = refined.cone_axis, refined.camera_distance
        method = "correspondence-cone+linear+ransac+lm"
    else:
        cone_axis, half_angle = outline_cone(outline, intrinsics)
        distance = distance_from_half_angle(half_angle, sphere_radius)
        prior_weight = OUTLINE_PRIOR_WEIGHT
        observed = (cone_axis, distance)
        method = "outline-cone+linear+ransac+lm"
    ransac = ransac_registration(
        scene_points, image_points, intrinsics, cone_axis, distance, sphere_radius,
        threshold_px=ransac_threshold_px, seed=seed,
    )
    # A robust LM from RANSAC's pose on its inliers (a mis-click within the threshold weighs little).
    # Without an outline it is a second start beside the LM from the search: the better one, by the
    # MSAC score of all points, goes on.
    from_ransac = refine((ransac.pose.camera_rotation, ransac.pose.sphere_center, cone_axis, distance),
                         ransac.inliers, "huber", prior_weight, observed)
    if outline is not None or _msac_cost(from_ransac.residuals_px, ransac_threshold_px) < _msac_cost(
            refined.residuals_px, ransac_threshold_px):
        refined = from_ransac
    # Maximum likelihood for Gaussian click noise: plain least squares on the inliers of the robust
    # fit, re-classified until stable.
    inliers = refined.residuals_px < ransac_threshold_px
    for _ in range(3):
        if inliers.sum() < MINIMAL_SAMPLE:
            break
        refined = refine((refined.camera_rotation, refined.sphere_center, refined.cone_axis, refined.camera_distance),
                         inliers, "linear", prior_weight, observed)
        reclassified = refined.residuals_px < ransac_threshold_px
        if np.array_equal(reclassified, inliers):
            break
        inliers = reclassified
    inliers = refined.residuals_px < ransac_threshold_px
    if inliers.sum() < MINIMAL_SAMPLE:
        raise CalibrationError(
            f"only {int(inliers.sum())} correspondences agree with the refined pose within {ransac_threshold_px} px",
            fix="check the correspondences (scene points vs pixels) and the sphere outline",
        )
    invisible = np.flatnonzero(~np.isfinite(refined.residuals_px))
    if invisible.size:
        raise CalibrationError(
            f"scene points {invisible.tolist()} cannot be seen in the sphere from the calibrated camera "
            "(inside the sphere or in the blind cone behind it)",
            fix="check those scene points' coordinates, or remove them",
        )
    # The paper's linear estimate, for comparison, with the refined cone (the paper's D and sphere
    # pixel centre come from the photo; ours are at least as good).
    linear = linear_registration(
        scene_points[inliers], image_points[inliers], intrinsics, refined.cone_axis, refined.camera_distance,
        sphere_radius, ray_origin="sphere_center",
    )
    return ProbeCalibration(
        refined.camera_rotation, refined.camera_center, refined.sphere_center, refined.camera_distance,
        refined.cone_axis, refined.sphere_center_std, refined.residuals_px,
        float(np.sqrt(np.mean(refined.residuals_px[inliers] ** 2))), inliers, method,
        linear.sphere_center,
    )
