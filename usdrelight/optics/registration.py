r"""Where is the mirror sphere in the scene? Lightprobe registration (paper 4.2, then better).

Data model
----------
A calibrated probe is (camera_rotation R_c, sphere_center S, camera_distance D) plus the cone axis
``a``: the unit camera-space direction from the camera centre towards S (from the sphere's outline,
:func:`usdrelight.optics.outline.outline_cone`). The **probe frame** has its origin at S and the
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
* :func:`ransac_registration`: minimal 6-point samples of the linear solver, each hypothesis scored by
  the **exact** finite-distance mirror model (Alhazen; the same model as
  :func:`usdrelight.optics.alhazen.scene_points_to_pixels`, evaluated for a whole batch of
  hypotheses at once in the probe frame), MSAC score, local optimisation on new bests, adaptive
  iteration count.
* :func:`refine_registration`: Levenberg–Marquardt on the pixel reprojection error through the exact
  model, robust loss by IRLS, central-difference Jacobian vectorized over points and parameters;
  covariance of S = σ̂² (JᵀWJ)⁻¹ at the optimum.
* :func:`calibrate_probe`: all of it, with the checks and errors a user needs.

Units: scene units throughout (whatever the caller uses); pixels as in camera.py. Every estimate is
invariant to the choice of units and to rotations of the world frame (scene points are normalised,
LM parameters live in the camera frame and are scaled by D).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from usdrelight.errors import CalibrationError
from usdrelight.optics.alhazen import scene_points_to_pixels, solve_reflection_points
from usdrelight.optics.camera import Intrinsics, camera_directions_to_pixels
from usdrelight.optics.mirror_sphere import reflect_pixels, tangent_half_angle
from usdrelight.optics.outline import SphereOutline, camera_distance as distance_from_half_angle, outline_cone

#: Correspondences needed by the linear solver (18 equations for 12 + 6 unknowns).
MINIMAL_SAMPLE = 6
#: Extent of the scene points along their thinnest principal direction, relative to the largest,
#: below which they count as coplanar (second direction: collinear).
FLATNESS_TOLERANCE = 1e-2
#: Smallest accepted ratio of the last significant singular value to the largest of the linear system.
RANK_TOLERANCE = 1e-9
#: Default RANSAC inlier threshold (px) and confidence; iteration caps.
DEFAULT_RANSAC_THRESHOLD_PX = 5.0
RANSAC_CONFIDENCE = 0.999
RANSAC_MIN_ITERATIONS = 16
RANSAC_MAX_ITERATIONS = 2000
RANSAC_BATCH = 32
#: Robust loss of the refinement: Huber (or Cauchy) scale in px.
ROBUST_LOSS_SCALE_PX = 2.0
#: Residual (px, per image axis) given to points invisible from a candidate pose.
INVISIBLE_RESIDUAL_PX = 1e3
#: Weight of the outline's prior on D and on the cone axis, as pixel residuals: the outline is
#: measured over hundreds of rim points, about this many times more precisely than a clicked point.
OUTLINE_PRIOR_WEIGHT = 5.0
#: Prior weight tying the first LM to a cone searched from the correspondences (then released).
SEARCHED_CONE_PRIOR_WEIGHT = 1.0
#: Levenberg–Marquardt: relative central-difference step, damping, stopping tolerances.
JACOBIAN_STEP = 1e-6
LM_INITIAL_DAMPING = 1e-3
LM_MAX_ITERATIONS = 60
LM_RELATIVE_COST_TOLERANCE = 1e-14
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
    """pose: the linear fit on the inliers; inliers (n,) bool; errors_px (n,) exact reprojection
    errors of ``pose`` (inf where invisible); iterations: hypotheses tried."""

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
    """Nearest rotations (k, 3, 3) of (k, 3, 3) matrices (SVD, det fixed to +1)."""
    u, _, vt = np.linalg.svd(matrices)
    sign = np.sign(np.linalg.det(u @ vt))
    u = u.copy()
    u[:, :, 2] *= sign[:, None]
    return u @ vt


def _solve_linear_batch(scene_points, ray_origins, ray_directions, homogeneous: bool, *, normal_equations=False,
                        weights=None):
    """Linear pose for k problems of m correspondences each.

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
    if weights is not None:  # (k, m) in {0, 1}: points left out of each problem (normal equations only)
        design = design * weights[:, :, None, None]
    design = design.reshape(k, 3 * m, 12 + m)
    if normal_equations:
        # Fast path for scoring many hypotheses (the cone search), through the Gram matrix AᵀA:
        # homogeneous: its eigenvector of the smallest eigenvalue; else (AᵀA) x = Aᵀ b. No rank report.
        gram = np.swapaxes(design, 1, 2) @ design
        if weights is not None:  # decouple the scales of left-out points (else a spurious null space)
            scale_diagonal = np.arange(12, 12 + m)
            gram[:, scale_diagonal, scale_diagonal] += (1.0 - weights) * np.trace(gram, axis1=1, axis2=2)[:, None]
        if homogeneous:
            _, vectors = np.linalg.eigh(gram)
            solution = vectors[:, :, 0]
        else:
            gram += 1e-12 * np.trace(gram, axis1=1, axis2=2)[:, None, None] * np.eye(12 + m)
            rhs = (np.swapaxes(design, 1, 2) @ (ray_origins / scale).reshape(k, 3 * m, 1))[..., 0]
            solution = np.linalg.solve(gram, rhs[..., None])[..., 0]
        singular_values = np.full((k, 12 + m), np.nan)
        return _finish_linear(solution, scene_points, ray_origins, ray_directions, center, scale, homogeneous) + (
            singular_values,)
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
# The exact model in the probe frame, batched
# --------------------------------------------------------------------------------------------


def _probe_frame_pixels(points_probe, cameras_probe, intrinsics, sphere_radius):
    """Pixels of probe-frame points through the exact mirror model (Alhazen), batched.

    points_probe : (k, n, 3) scene points in probe frames (camera axes, origin S)
    cameras_probe : (k, 3) camera centres in those frames (−D·a)
    returns : pixels (k, n, 2) (NaN where invalid), valid (k, n)
    """
    k, n, _ = points_probe.shape
    cameras = np.broadcast_to(cameras_probe[:, None, :], (k, n, 3)).reshape(-1, 3)
    reflection, valid = solve_reflection_points(points_probe.reshape(-1, 3), cameras, np.zeros(3), sphere_radius)
    with np.errstate(invalid="ignore"):
        facing = np.einsum("ij,ij->i", reflection, cameras - reflection) >= 0.0
    pixels, in_front = camera_directions_to_pixels(reflection - cameras, intrinsics)
    valid = valid & facing & in_front & np.isfinite(pixels).all(axis=1)
    pixels[~valid] = np.nan
    return pixels.reshape(k, n, 2), valid.reshape(k, n)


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
    """RANSAC over minimal 6-point samples of the exact-line linear solver, exact reprojection scoring.

    Hypotheses come in batches of RANSAC_BATCH from ``np.random.default_rng(seed)``; each is scored
    on all points by the exact finite-distance mirror model (MSAC); a new best is re-fitted on its
    inliers (local optimisation); the number of iterations adapts to the inlier ratio w as
    log(1 − confidence) / log(1 − w⁶).
    returns : RansacRegistration (``pose`` is the linear fit on the final inliers)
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

    def fit(indices_batch):
        rotation, translation, _, singular_values = _solve_linear_batch(
            scene_points[indices_batch], origins[indices_batch], directions[indices_batch], homogeneous=False
        )
        errors = _reprojection_errors(rotation, translation, scene_points, image_points, intrinsics,
                                      camera_probe, sphere_radius)
        degenerate = ~(singular_values[:, -1] > RANK_TOLERANCE * singular_values[:, 0])
        errors[degenerate] = np.inf
        return errors

    best_errors, best_cost = None, np.inf
    iterations, required = 0, RANSAC_MIN_ITERATIONS
    while iterations < min(required, max_iterations):
        samples = np.argsort(rng.random((RANSAC_BATCH, candidates.size)), axis=1)[:, :MINIMAL_SAMPLE]
        errors = fit(candidates[samples])
        iterations += RANSAC_BATCH
        costs = _msac_cost(errors, threshold_px)
        best = int(np.argmin(costs))
        if costs[best] < best_cost:
            best_cost, best_errors = costs[best], errors[best]
            # local optimisation: re-fit on the inliers until the cost stops improving
            for _ in range(3):
                inliers = np.flatnonzero((best_errors < threshold_px) & hit)
                if inliers.size < MINIMAL_SAMPLE:
                    break
                refit_errors = fit(inliers[None])[0]
                refit_cost = _msac_cost(refit_errors, threshold_px)
                if refit_cost >= best_cost:
                    break
                best_cost, best_errors = refit_cost, refit_errors
            inlier_ratio = np.mean(best_errors < threshold_px)
            if inlier_ratio >= 1.0:
                required = RANSAC_MIN_ITERATIONS
            elif inlier_ratio > 0:
                required = int(np.ceil(np.log(1 - confidence) / np.log(1 - inlier_ratio**MINIMAL_SAMPLE)))
    inliers = (best_errors < threshold_px) & hit if best_errors is not None else np.zeros_like(hit)
    if inliers.sum() < MINIMAL_SAMPLE:
        raise CalibrationError(
            f"no pose explains {MINIMAL_SAMPLE} or more correspondences within {threshold_px} px",
            fix="check the correspondences (scene points vs pixels) and the sphere outline",
        )
    pose = linear_registration(
        scene_points[inliers], image_points[inliers], intrinsics, cone_axis, camera_distance, sphere_radius,
        ray_origin="reflection_point",
    )
    rotation = pose.camera_rotation.T[None]
    translation = (-pose.camera_rotation.T @ pose.sphere_center)[None]
    errors = _reprojection_errors(rotation, translation, scene_points, image_points, intrinsics,
                                  camera_probe, sphere_radius)[0]
    return RansacRegistration(pose, inliers, errors, iterations)


# --------------------------------------------------------------------------------------------
# Levenberg–Marquardt refinement
# --------------------------------------------------------------------------------------------


def _rotation_vectors_to_matrices(vectors: np.ndarray) -> np.ndarray:
    """Rodrigues: (k, 3) axis-angle -> (k, 3, 3)."""
    angle = np.linalg.norm(vectors, axis=1)
    safe = np.where(angle > 0, angle, 1.0)
    axis = vectors / safe[:, None]
    skew = np.zeros((vectors.shape[0], 3, 3))
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    skew = skew - np.swapaxes(skew, 1, 2)
    sin, cos = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + sin * skew + (1 - cos) * skew @ skew


class _PoseModel:
    """Residuals of parameter vectors x = [ω (3), δs (3), log(D/D0), u, v] (some optional).

    R_c = R_c0 · exp([ω]) (camera frame), S = S0 + D0 · R_c0 · δs, D = D0 · e^{ℓ},
    a = normalise(a0 + u e1 + v e2): all dimensionless, so LM is unit- and rotation-invariant.
    """

    def __init__(self, scene_points, image_points, intrinsics, camera_rotation, sphere_center, cone_axis,
                 camera_distance, sphere_radius, refine_distance, refine_axis, observed_half_angle, observed_axis,
                 prior_weight=OUTLINE_PRIOR_WEIGHT):
        self.prior_weight = prior_weight
        self.scene_points, self.image_points, self.intrinsics = scene_points, image_points, intrinsics
        self.rotation0, self.center0 = camera_rotation, sphere_center
        self.axis0, self.distance0, self.radius = cone_axis, camera_distance, sphere_radius
        self.refine_distance, self.refine_axis = refine_distance, refine_axis
        self.observed_half_angle, self.observed_axis = observed_half_angle, observed_axis
        helper = np.array([1.0, 0.0, 0.0]) if abs(cone_axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        self.e1 = np.cross(cone_axis, helper) / np.linalg.norm(np.cross(cone_axis, helper))
        self.e2 = np.cross(cone_axis, self.e1)
        self.focal_px = float(np.mean(intrinsics.pixel_focal))
        self.size = 6 + int(refine_distance) + 2 * int(refine_axis)

    def pose(self, x: np.ndarray):
        """(R_c (k,3,3), S (k,3), D (k,), a (k,3)) for parameters x (k, size)."""
        rotation = self.rotation0 @ _rotation_vectors_to_matrices(x[:, 0:3])
        center = self.center0 + self.distance0 * x[:, 3:6] @ self.rotation0.T
        distance = self.distance0 * np.exp(x[:, 6]) if self.refine_distance else np.full(x.shape[0], self.distance0)
        axis = np.broadcast_to(self.axis0, (x.shape[0], 3))
        if self.refine_axis:
            column = 7 if self.refine_distance else 6
            axis = axis + x[:, column:column + 1] * self.e1 + x[:, column + 1:column + 2] * self.e2
            axis = axis / np.linalg.norm(axis, axis=1, keepdims=True)
        return rotation, center, distance, axis

    def point_residuals(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel residuals (k, n, 2) (INVISIBLE_RESIDUAL_PX where invalid) and valid (k, n)."""
        rotation, center, distance, axis = self.pose(x)
        points_probe = np.einsum("knj,kji->kni", self.scene_points[None] - center[:, None, :], rotation)
        pixels, valid = _probe_frame_pixels(points_probe, -distance[:, None] * axis, self.intrinsics, self.radius)
        residuals = np.where(valid[..., None], pixels - self.image_points[None], INVISIBLE_RESIDUAL_PX)
        return residuals, valid

    def prior_residuals(self, x: np.ndarray) -> np.ndarray:
        """Outline priors as pixel-equivalent residuals (k, p): f·Δα_t and f·Δaxis."""
        _, _, distance, axis = self.pose(x)
        columns = []
        if self.refine_distance:
            columns.append(self.focal_px * (tangent_half_angle(distance, self.radius) - self.observed_half_angle))
        if self.refine_axis:
            difference = axis - self.observed_axis
            columns += [self.focal_px * difference @ self.e1, self.focal_px * difference @ self.e2]
        if not columns or self.prior_weight == 0:
            return np.zeros((x.shape[0], 0))
        return self.prior_weight * np.stack(columns, axis=1)

    def residuals(self, x: np.ndarray) -> np.ndarray:
        """All residuals (k, 2n + p): points (x, y interleaved), then priors."""
        point, _ = self.point_residuals(x)
        return np.concatenate([point.reshape(x.shape[0], -1), self.prior_residuals(x)], axis=1)

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """Central differences, all parameters in one batched call: (2n + p, size)."""
        steps = JACOBIAN_STEP * np.eye(self.size)
        batch = np.concatenate([x + steps, x - steps], axis=0)
        values = self.residuals(batch)
        return ((values[: self.size] - values[self.size:]) / (2 * JACOBIAN_STEP)).T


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
) -> RefinedRegistration:
    """Levenberg–Marquardt of the pose on the exact reprojection error (no distant-scene assumption).

    Minimises Σ_k ρ(|π(p_k; R_c, S, D, a) − q_k|) + |priors|² over the ``inliers``, where π is the
    finite-distance mirror model (Alhazen) and ρ the robust loss (IRLS weights). With
    ``refine_distance`` (``refine_axis``) D (the cone axis) is refined too, tied to the outline's
    values by a prior of weight OUTLINE_PRIOR_WEIGHT (pixel-equivalent residuals).
    Covariance of S: σ̂² (JᵀWJ)⁻¹ with σ̂² = Σ w r² / (2 n_in − parameters), mapped to world units.
    returns : RefinedRegistration (residuals of all points, inf where invisible)
    """
    scene_points, image_points = _check_inputs(scene_points, image_points, sphere_radius)
    inliers = np.ones(scene_points.shape[0], dtype=bool) if inliers is None else np.asarray(inliers, dtype=bool)
    cone_axis = np.asarray(cone_axis, dtype=np.float64)
    observed_half_angle = float(tangent_half_angle(camera_distance, sphere_radius))
    model = _PoseModel(
        scene_points[inliers], image_points[inliers], intrinsics, np.asarray(camera_rotation, dtype=np.float64),
        np.asarray(sphere_center, dtype=np.float64), cone_axis, float(camera_distance), float(sphere_radius),
        refine_distance, refine_axis, observed_half_angle, cone_axis, outline_prior_weight,
    )
    n_points = int(inliers.sum())

    def cost_of(residual_rows):
        points = residual_rows[:, : 2 * n_points].reshape(residual_rows.shape[0], n_points, 2)
        priors = residual_rows[:, 2 * n_points:]
        return _robust_cost(np.linalg.norm(points, axis=2), loss, loss_scale_px) + np.sum(priors**2, axis=1)

    def weights_of(residual_row):
        norms = np.linalg.norm(residual_row[: 2 * n_points].reshape(n_points, 2), axis=1)
        return np.concatenate([np.repeat(_robust_weights(norms, loss, loss_scale_px), 2),
                               np.ones(residual_row.size - 2 * n_points)])

    x = np.zeros(model.size)
    residual = model.residuals(x[None])[0]
    cost = cost_of(residual[None])[0]
    damping = LM_INITIAL_DAMPING
    converged, iteration = False, 0
    for iteration in range(1, max_iterations + 1):
        jacobian = model.jacobian(x[None])
        weights = weights_of(residual)
        normal = jacobian.T @ (weights[:, None] * jacobian)
        gradient = jacobian.T @ (weights * residual)
        improved = False
        for _ in range(12):
            try:
                step = np.linalg.solve(normal + damping * np.diag(np.diag(normal) + 1e-300), -gradient)
            except np.linalg.LinAlgError:
                damping *= 10
                continue
            candidate = x + step
            candidate_residual = model.residuals(candidate[None])[0]
            candidate_cost = cost_of(candidate_residual[None])[0]
            if candidate_cost < cost:
                improved = True
                relative_decrease = (cost - candidate_cost) / max(cost, 1e-300)
                x, residual, cost = candidate, candidate_residual, candidate_cost
                damping = max(damping / 3, 1e-12)
                break
            damping *= 4
        if not improved or relative_decrease < LM_RELATIVE_COST_TOLERANCE or np.max(np.abs(step)) < LM_STEP_TOLERANCE:
            converged = True
            break

    # ---- covariance of S at the optimum: σ̂² (JᵀWJ)⁻¹, S = S0 + D0 R_c0 δs
    jacobian = model.jacobian(x[None])
    weights = weights_of(residual)
    normal = jacobian.T @ (weights[:, None] * jacobian)
    dof = max(2 * n_points - model.size, 1)
    sigma_squared = float(np.sum(weights[: 2 * n_points] * residual[: 2 * n_points] ** 2)) / dof
    covariance_parameters = sigma_squared * np.linalg.pinv(normal)
    to_world = model.distance0 * model.rotation0
    covariance_center = to_world @ covariance_parameters[3:6, 3:6] @ to_world.T

    rotation, center, distance, axis = (value[0] for value in model.pose(x[None]))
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
# The cone of tangent rays from the correspondences alone (no outline in the photo)
# --------------------------------------------------------------------------------------------

#: Coarse-to-fine search of the cone (S's pixel (u, v) and log D): grid points per axis, levels,
#: and the half-width of the first level (fraction of the image points' spread, log D).
CONE_SEARCH_GRID = 5
CONE_SEARCH_LEVELS = 9
CONE_SEARCH_SPAN = (0.45, 0.4)
CONE_SEARCH_SHRINK = 0.45
#: Rays passing within this many radii of a candidate sphere count as grazing hits.
CONE_SEARCH_GRAZE = 1.05
#: Smallest robust-cost cap (px): at the finest levels, clicked points are this noisy.
CONE_SEARCH_MIN_TAU_PX = 3.0


def _batched_probe_rays(image_points, intrinsics, sphere_centers_camera, sphere_radius):
    """Reflected camera rays for k candidate sphere centres at once (camera space, origin C).

    sphere_centers_camera : (k, 3); returns origins (k, n, 3) relative to each S, directions
    (k, n, 3), hit (k, n) (the ray hits, or grazes within CONE_SEARCH_GRAZE radii, its sphere)
    """
    from usdrelight.optics.camera import pixels_to_camera_directions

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


def _cone_candidates_errors(scene_points, image_points, intrinsics, sphere_radius, pixels, distances, active):
    """Exact reprojection errors (k, n) of the linear pose of each candidate cone.

    The pose is solved on the ``active`` points whose rays hit the candidate's sphere (a wild click
    outside the outline leaves the solve instead of ruling the candidate out).
    """
    from usdrelight.optics.camera import pixels_to_camera_directions

    axes = pixels_to_camera_directions(pixels, intrinsics)
    centers = distances[:, None] * axes
    origins, directions, hits = _batched_probe_rays(image_points, intrinsics, centers, sphere_radius)
    weights = (hits & active[None]).astype(np.float64)
    errors = np.full((len(pixels), len(image_points)), np.inf)
    usable = weights.sum(axis=1) >= MINIMAL_SAMPLE
    if not usable.any():
        return errors
    k = int(usable.sum())
    stacked = np.broadcast_to(scene_points, (k,) + scene_points.shape)
    with np.errstate(all="ignore"):
        try:
            # The paper's homogeneous solve: biased by ~1 px (distant-scene assumption) but robust to
            # click noise; the exact-line solve has an ill-conditioned 12-dof affine fit (1 px of noise
            # moved S by decimetres in tests). The LM that follows removes the bias.
            rotation, translation, _, _ = _solve_linear_batch(stacked, origins[usable], directions[usable], True,
                                                              normal_equations=True, weights=weights[usable])
        except np.linalg.LinAlgError:
            return errors
        points_probe = np.einsum("kij,nj->kni", rotation, scene_points) + translation[:, None, :]
        projected, valid = _probe_frame_pixels(points_probe, -centers[usable], intrinsics, sphere_radius)
        errors[usable] = np.where(valid, np.linalg.norm(projected - image_points[None], axis=2), np.inf)
    return errors


def estimate_cone_from_correspondences(scene_points: np.ndarray, image_points: np.ndarray, intrinsics: Intrinsics,
                                       sphere_radius: float) -> tuple[np.ndarray, float, float]:
    """The sphere's direction and distance (the cone of tangent rays) from the correspondences.

    When the photo gives no usable outline (a mirror sphere's rim is only a ~10% step in brightness
    against what it reflects at grazing angles), the correspondences still fix it: for the right
    cone the exact linear solve (reflected lines, ``ray_origin="reflection_point"``) reproduces every
    clicked pixel through the exact mirror model; for a wrong one it cannot. A coarse-to-fine grid
    over (S's pixel, log D), scored by the robust reprojection cost Σ min(e, τ)² (τ shrinking with
    the grid), finds it; the LM of :func:`refine_registration` then polishes it jointly with the pose.
    Starts from the image points' centroid and spread (they lie inside the outline).

    returns : cone_axis (3,) unit camera space, camera_distance D, final cost (px²)
    """
    fx, fy = intrinsics.pixel_focal
    centroid = image_points.mean(axis=0)
    spread = 1.1 * float(np.max(np.linalg.norm(image_points - centroid, axis=1)))
    # D from the spread: the outline subtends asin(R / D) ~ atan(spread / f)
    distance = sphere_radius / np.sin(np.arctan(spread / np.sqrt(fx * fy)))
    center, log_distance = centroid.copy(), np.log(distance)
    span_px, span_log = CONE_SEARCH_SPAN[0] * spread, CONE_SEARCH_SPAN[1]
    grid = np.linspace(-1.0, 1.0, CONE_SEARCH_GRID)
    cost = np.inf
    active = np.ones(len(image_points), dtype=bool)  # points the linear solves use (outliers drop out)
    for level in range(CONE_SEARCH_LEVELS):
        du, dv, dl = (axis.ravel() for axis in np.meshgrid(grid * span_px, grid * span_px, grid * span_log, indexing="ij"))
        pixels = np.stack([center[0] + du, center[1] + dv], axis=1)
        distances = np.exp(log_distance + dl)
        tau = max(CONE_SEARCH_MIN_TAU_PX, 2.0 * span_px / CONE_SEARCH_GRID)
        errors = _cone_candidates_errors(scene_points, image_points, intrinsics, sphere_radius, pixels, distances,
                                         active)
        costs = np.sum(np.minimum(errors, tau) ** 2, axis=1)
        best = int(np.argmin(costs))
        if np.isfinite(costs[best]):
            center, log_distance, cost = pixels[best], float(np.log(distances[best])), float(costs[best])
            # points far off the best hypothesis leave the linear solves (IRLS-like, keeps >= 6)
            limit = max(3.0 * float(np.median(errors[best])), 3.0 * tau)
            candidate = errors[best] < limit
            if candidate.sum() >= MINIMAL_SAMPLE:
                active = candidate
        span_px *= CONE_SEARCH_SHRINK
        span_log *= CONE_SEARCH_SHRINK
    from usdrelight.optics.camera import pixels_to_camera_directions

    if not np.isfinite(cost):
        raise CalibrationError(
            "the sphere's outline is not authored and could not be found from the correspondences",
            fix="author relight:sphereCenterPixel and relight:sphereRadiusPixels (pixels)")
    return pixels_to_camera_directions(center[None], intrinsics)[0], float(np.exp(log_distance)), cost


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
    (authored relight:sphereCenterPixel / relight:sphereRadiusPixels); required: it gives the cone
    axis and D (paper 4.1).
    returns : ProbeCalibration (``linear_sphere_center``: the paper's linear estimate on the inliers)
    raises : CalibrationError for: R <= 0, mismatched or too few correspondences, collinear/coplanar
        or rank-deficient configurations, no consistent pose, or a scene point that the final camera
        cannot see in the sphere (the message names its index)
    """
    scene_points, image_points = _check_inputs(scene_points, image_points, sphere_radius)
    check_configuration(scene_points)
    if outline is None:
        # No outline: the cone comes from the correspondences, and LM refines it freely (no prior).
        cone_axis, distance, _ = estimate_cone_from_correspondences(scene_points, image_points, intrinsics,
                                                                    sphere_radius)
        refine_distance, refine_axis, prior_weight = True, True, 0.0
        method = "correspondence-cone+linear+ransac+lm"
    else:
        cone_axis, half_angle = outline_cone(outline, intrinsics)
        distance = distance_from_half_angle(half_angle, sphere_radius)
        prior_weight = OUTLINE_PRIOR_WEIGHT
        method = "outline-cone+linear+ransac+lm"

    ransac = ransac_registration(
        scene_points, image_points, intrinsics, cone_axis, distance, sphere_radius,
        threshold_px=ransac_threshold_px, seed=seed,
    )
    refined = refine_registration(
        scene_points, image_points, intrinsics, ransac.pose.camera_rotation, ransac.pose.sphere_center,
        cone_axis, distance, sphere_radius, inliers=ransac.inliers,
        refine_distance=refine_distance, refine_axis=refine_axis,
        outline_prior_weight=prior_weight if prior_weight > 0 else SEARCHED_CONE_PRIOR_WEIGHT,
    )
    if prior_weight == 0.0:
        # The searched cone is only a starting point: a weak prior keeps the first LM in its basin
        # (RANSAC's pose can be far off when the cone is slightly wrong), then the cone is freed.
        refined = refine_registration(
            scene_points, image_points, intrinsics, refined.camera_rotation, refined.sphere_center,
            refined.cone_axis, refined.camera_distance, sphere_radius, inliers=ransac.inliers,
            refine_distance=True, refine_axis=True, outline_prior_weight=0.0,
        )
    inliers = refined.residuals_px < ransac_threshold_px
    if inliers.sum() >= MINIMAL_SAMPLE and not np.array_equal(inliers, ransac.inliers):
        free = prior_weight == 0.0  # no outline to stay close to: restart from the refined cone
        refined = refine_registration(
            scene_points, image_points, intrinsics, refined.camera_rotation, refined.sphere_center,
            refined.cone_axis if free else cone_axis, refined.camera_distance if free else distance,
            sphere_radius, inliers=inliers,
            refine_distance=refine_distance, refine_axis=refine_axis, outline_prior_weight=prior_weight,
        )
        inliers = refined.residuals_px < ransac_threshold_px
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
