"""The probe photo's sphere-outline detector (paper 4.1), kept here after it left the package.

No processing stage calls it: calibrate takes the outline as authored, or from the sphere it fits
to the correspondences (usdrelight/stages/calibrate.py). The code is kept runnable against the
package's outline geometry (usdrelight/calibration/sphere_outline.py) for whoever picks image-based outline
detection up again; see README.md beside it for the analysis.

    PYTHONPATH=. python3 -m pytest docs/notes/rim-detector/test_rim_detector.py

Outline detection (:func:`detect_sphere_outline`): at the rim the chrome shows, at grazing
reflection, what is seen directly beside it times its reflectance (about 0.9): a small step, darker
inside, all around the sphere. Just inside, the reflected direction turns like 2·acos(r/r0) ≈
2·sqrt(2(r0 − r)/r0), so the whole hemisphere behind the sphere is compressed into a few pixels: the
profile there has a square-root singularity whose sign depends on the environment (this, not the
step, dominates gradients at the rim, and biases a plain gradient-peak detector by ~0.5 px).
Stages: (1) centre guess: a Hough vote of log-luminance gradient directions; (2a) along 360 rays,
the places that look most like a rim over the whole radius range (evidence = log of the residual
ratio smooth fit / rim-model fit, darker inside), then consensus by two rules (a 3-point circle
RANSAC that counts each ray once, and a 5-point ellipse RANSAC restricted to sphere-like ellipses);
(2b) sub-pixel rim points by fitting the rim profile model (step + sqrt + linear inside, linear
outside, blurred by a Gaussian whose σ is chosen per image) in linear luminance, on a 0.05 px grid
of rim positions refined by a parabola; (3) a robust ellipse: RANSAC over 5-point conics, then IRLS
gradient-weighted Fitzgibbon fits (Halir–Flusser form) with a Huber weight on the Sampson distance.
(2b)-(3) run MODEL_PASSES times; of the two consensus starts, the fit with more inliers wins.

Known limits (test_rim_detector.py here): off-axis spheres are found a few px off, an initial
centre *and* radius together can lock onto a wrong rim, and on path-traced probes the detector
is not sub-pixel: their per-pixel noise is larger than the rim step (the reflectance), and the
first pixel inside the rim already shows a different part of the room. The paper's §4.1 takes
the sphere's pixel diameter as known. calibrate (usdrelight/stages/calibrate.py) therefore fits
the cone of tangent rays to the correspondences when no outline is authored, and does not call
this detector.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter, map_coordinates

from usdrelight.errors import CalibrationError
from usdrelight.calibration.sphere_outline import (_FIX, SphereOutline, _orient_inside_negative, conic_to_ellipse,
                                       sampson_distance)

#: Luminance below this fraction of the 99th percentile is clamped before the logarithm.
LOG_FLOOR_RELATIVE = 1e-4


#: Gaussian smoothing (px) of log-luminance for the Hough vote of the centre.
COARSE_SMOOTHING_SIGMA_PX = 2.0


#: Radius search range, as fractions of min(height, width) (the sphere fills 40-80% of the height).
COARSE_MIN_RADIUS_FRACTION = 0.08


COARSE_MAX_RADIUS_FRACTION = 0.5


#: Pixels whose smoothed log-luminance gradient is below this (per px) do not vote.
COARSE_MIN_GRADIENT = 0.004


#: At most this many voters (a fixed-seed random subset of the rest).
COARSE_MAX_VOTERS = 20000


#: The accumulator has about this many cells along min(height, width).
COARSE_ACCUMULATOR_CELLS = 160


#: Rays cast from the centre for radial profiles.
RAY_COUNT = 360


#: Profile sampling step (px) of the rim model fit.
PROFILE_STEP_PX = 0.25


#: Rim model fit (stage 2b): samples over ±MODEL_SAMPLE_HALF_WIDTH_PX around the expected rim,
#: candidate rim positions every MODEL_CANDIDATE_STEP_PX within ±MODEL_SEARCH_HALF_WIDTH_PX, and the
#: Gaussian blurs (px) tried for the optics + pixel + interpolation kernel (one is chosen per image).
MODEL_SAMPLE_HALF_WIDTH_PX = 5.0


MODEL_INNER_HALF_WIDTH_PX = 5.0


MODEL_SEARCH_HALF_WIDTH_PX = 2.0


MODEL_CANDIDATE_STEP_PX = 0.05


MODEL_BLUR_SIGMAS_PX = (0.4, 0.55, 0.75, 1.0, 1.4, 2.0)


#: Rim search over the whole radius range (stage 2a): samples every 0.5 px over ±this half-width
#: around each candidate radius, candidates every SEARCH_RADIUS_STEP_PX, one blur, and the least
#: log residual ratio (smooth fit / rim fit) that counts as a rim.
SEARCH_SAMPLE_HALF_WIDTH_PX = 5.0


SEARCH_RADIUS_STEP_PX = 0.5


SEARCH_BLUR_SIGMA_PX = 0.75


SEARCH_MIN_EVIDENCE = 1.0


SEARCH_CANDIDATES_PER_RAY = 4


#: Circle RANSAC over the stage-2a candidates: hypotheses, inlier band max(px, fraction · r).
CIRCLE_RANSAC_HYPOTHESES = 4000


CIRCLE_THRESHOLD_PX = 2.0


CIRCLE_THRESHOLD_FRACTION = 0.03


#: Ellipse RANSAC threshold (px) for the coarse rim points of stage 2a (on a 0.5 px grid).
SEARCH_RANSAC_THRESHOLD_PX = 1.5


#: Model-fit passes after the first (stage-2a) ellipse.
MODEL_PASSES = 2


ELLIPSE_RANSAC_HYPOTHESES = 256


#: Hypotheses for the first ellipse from rim candidates (several per ray: mostly outliers).
SEARCH_RANSAC_HYPOTHESES = 6000


ELLIPSE_RANSAC_THRESHOLD_PX = 1.0


#: Huber threshold (px) on the Sampson distance in the IRLS refit, and its iterations.
ELLIPSE_HUBER_PX = 0.3


ELLIPSE_IRLS_ITERATIONS = 12


MIN_EDGE_POINTS = 24


MIN_INLIER_FRACTION = 0.5


MAX_OUTLINE_RMS_PX = 1.0


MAX_AXIS_RATIO = 2.0


#: Median rim step (relative luminance drop into the sphere) required: chrome reflects <= ~98%.
MIN_RIM_CONTRAST = 0.02


#: Coarse ellipse hypotheses must be rounder than this (spheres within ~45° of the optical axis).
MAX_HYPOTHESIS_AXIS_RATIO = 1.4


def _conic_vector_to_matrix(vector: np.ndarray) -> np.ndarray:
    """(…, 6) coefficients (A, B, C, D, E, F) of Ax² + Bxy + Cy² + Dx + Ey + F -> (…, 3, 3)."""
    a, b, c, d, e, f = np.moveaxis(vector, -1, 0)
    return np.stack(
        [np.stack([a, b / 2, d / 2], -1), np.stack([b / 2, c, e / 2], -1), np.stack([d / 2, e / 2, f], -1)], -2
    )


def _normalisation(points: np.ndarray) -> np.ndarray:
    """Similarity T (3, 3) mapping points to zero mean and unit RMS distance (conditioning)."""
    mean = points.mean(axis=0)
    scale = np.sqrt(np.mean(np.sum((points - mean) ** 2, axis=1))) or 1.0
    return np.array([[1 / scale, 0, -mean[0] / scale], [0, 1 / scale, -mean[1] / scale], [0, 0, 1]])


def fit_ellipse_direct(points: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Weighted direct least-squares ellipse fit (Fitzgibbon et al. 1999, Halir–Flusser form).

    Minimises Σ w_i (xᵢᵀ Q xᵢ)² subject to 4AC − B² = 1, on normalised coordinates.
    points : (m, 2) px, m >= 5; weights : (m,) >= 0 or None
    returns : (3, 3) conic in pixel coordinates (negative inside); raises ValueError if none
    """
    normaliser = _normalisation(points)
    x, y = (points @ normaliser[:2, :2].T + normaliser[:2, 2]).T
    w = np.ones_like(x) if weights is None else np.sqrt(np.asarray(weights, dtype=np.float64))
    quadratic_part = np.stack([x * x, x * y, y * y], axis=1) * w[:, None]
    linear_part = np.stack([x, y, np.ones_like(x)], axis=1) * w[:, None]
    s1 = quadratic_part.T @ quadratic_part
    s2 = quadratic_part.T @ linear_part
    s3 = linear_part.T @ linear_part
    try:
        linear_from_quadratic = -np.linalg.solve(s3, s2.T)
    except np.linalg.LinAlgError as err:
        raise ValueError("ellipse fit: degenerate points") from err
    reduced = s1 + s2 @ linear_from_quadratic
    constraint_inverse = np.array([[0.0, 0.0, 0.5], [0.0, -1.0, 0.0], [0.5, 0.0, 0.0]])
    eigenvalues, eigenvectors = np.linalg.eig(constraint_inverse @ reduced)
    eigenvectors = np.real(eigenvectors)
    ellipse_condition = 4 * eigenvectors[0] * eigenvectors[2] - eigenvectors[1] ** 2
    candidates = np.flatnonzero(ellipse_condition > 0)
    if candidates.size == 0:
        raise ValueError("ellipse fit: no elliptic solution")
    quadratic_coefficients = eigenvectors[:, candidates[0]]
    coefficients = np.concatenate([quadratic_coefficients, linear_from_quadratic @ quadratic_coefficients])
    conic = normaliser.T @ _conic_vector_to_matrix(coefficients) @ normaliser
    return _orient_inside_negative(conic)


def _conics_through_five(samples: np.ndarray) -> np.ndarray:
    """Conics through 5 points each: samples (k, 5, 2) normalised -> (k, 3, 3) (null vectors)."""
    x, y = samples[..., 0], samples[..., 1]
    design = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], axis=-1)       # (k, 5, 6)
    _, _, vt = np.linalg.svd(design)
    return _conic_vector_to_matrix(vt[:, -1, :])


def _ellipse_radius_along(conic: np.ndarray, center: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Distance from ``center`` (inside) to the conic along each direction (cos φ, sin φ), px."""
    directions = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    h_center = np.append(center, 1.0)
    quadratic = np.einsum("mi,ij,mj->m", directions, conic[:2, :2], directions)
    linear = 2.0 * directions @ (conic[:2, :] @ h_center)
    constant = h_center @ conic @ h_center                                # < 0 inside
    return (-linear + np.sqrt(np.maximum(linear**2 - 4 * quadratic * constant, 0.0))) / (2 * quadratic)


def _plausible_outlines(conics: np.ndarray, semi_axis_range) -> np.ndarray:
    """(k,) bool: ellipse conics whose semi-axes lie in ``semi_axis_range`` with a sphere-like ratio."""
    quadratic = conics[:, :2, :2]
    with np.errstate(all="ignore"):
        center = np.linalg.solve(quadratic + 1e-300 * np.eye(2), -conics[:, :2, 2:])[..., 0]
        value = conics[:, 2, 2] + np.einsum("ki,ki->k", conics[:, 2, :2], center)
        eigenvalues = np.linalg.eigvalsh(quadratic) / -value[:, None]
        semi_axes = 1.0 / np.sqrt(eigenvalues)
    ok = np.all(np.isfinite(semi_axes), axis=1) & np.all(eigenvalues > 0, axis=1)
    ok &= (semi_axes.min(axis=1) >= semi_axis_range[0]) & (semi_axes.max(axis=1) <= semi_axis_range[1])
    return ok & (semi_axes.max(axis=1) <= MAX_HYPOTHESIS_AXIS_RATIO * semi_axes.min(axis=1))


def fit_ellipse_robust(
    points: np.ndarray,
    rng: np.random.Generator,
    threshold_px: float = ELLIPSE_RANSAC_THRESHOLD_PX,
    hypotheses_count: int = ELLIPSE_RANSAC_HYPOTHESES,
    groups: np.ndarray | None = None,
    weights: np.ndarray | None = None,
    semi_axis_range: tuple[float, float] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """RANSAC over 5-point conics, then IRLS (Huber on the Sampson distance) direct fits.

    points : (m, 2) px; threshold_px : RANSAC inlier distance (Sampson), px
    groups : (m,) ascending ints or None: a hypothesis scores, per group (ray), the largest weight
        of its inliers there, so that several candidates along one ray count once
    weights : (m,) >= 0 or None (ones): e.g. the rim evidence of each candidate
    semi_axis_range : (min, max) px or None: hypotheses must have both semi-axes in it and an axis
        ratio <= MAX_AXIS_RATIO (a sphere's outline)
    returns : conic (3, 3), inliers (m,) bool. Raises ValueError if no ellipse.
    """
    m = points.shape[0]
    if m < 5:
        raise ValueError("fewer than 5 rim points")
    normaliser = _normalisation(points)
    normalised = points @ normaliser[:2, :2].T + normaliser[:2, 2]
    pick = np.sort(rng.integers(0, m, (hypotheses_count, 5)), axis=1)
    distinct = np.all(np.diff(pick, axis=1) > 0, axis=1)                  # samples with repeats are dropped
    hypotheses = normaliser.T @ _conics_through_five(normalised[pick]) @ normaliser
    is_ellipse = distinct & (np.linalg.det(hypotheses[:, :2, :2]) > 0)
    if semi_axis_range is not None:
        is_ellipse &= _plausible_outlines(hypotheses, semi_axis_range)
    distances = sampson_distance(hypotheses, points)
    within = np.where(is_ellipse[:, None], distances < threshold_px, False)
    weighted = within * (np.ones(m) if weights is None else np.asarray(weights, dtype=np.float64))
    if groups is None:
        support = weighted.sum(axis=1)
    else:
        starts = np.flatnonzero(np.r_[True, np.diff(groups) > 0])
        support = np.maximum.reduceat(weighted, starts, axis=1).sum(axis=1)
    inliers = distances[np.argmax(support)] < threshold_px
    if inliers.sum() < 5:
        raise ValueError("no ellipse supported by 5 or more rim points")
    conic = fit_ellipse_direct(points[inliers])
    for _ in range(ELLIPSE_IRLS_ITERATIONS):
        distance = sampson_distance(conic, points)
        inliers = distance < threshold_px
        gradient = 2.0 * np.linalg.norm(
            (np.concatenate([points, np.ones((m, 1))], axis=1) @ conic.T)[:, :2], axis=1
        )
        huber = np.minimum(1.0, ELLIPSE_HUBER_PX / np.maximum(distance, 1e-12))
        # Sampson distance² = Q(x)² / |∇Q|²: weight the algebraic residual by 1 / |∇Q|² (at the last fit)
        weights = np.where(inliers, huber / gradient**2, 0.0)
        conic = fit_ellipse_direct(points, weights / weights.max())
    inliers = sampson_distance(conic, points) < threshold_px
    return conic, inliers


def _gaussian_blur(image: np.ndarray, sigma: float) -> np.ndarray:
    """(H, W) float64 Gaussian blur of σ px, kernel radius ⌈3σ⌉ px, edges replicated (scipy.ndimage)."""
    return gaussian_filter(np.asarray(image, dtype=np.float64), sigma, mode="nearest",
                           radius=max(1, int(np.ceil(3.0 * sigma))))


def _bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples at continuous pixel positions (centres at +0.5); NaN outside the image."""
    height, width = image.shape
    u, v = x - 0.5, y - 0.5
    inside = (u >= 0) & (v >= 0) & (u <= width - 1) & (v <= height - 1)
    samples = map_coordinates(np.asarray(image, dtype=np.float64), np.stack([np.ravel(v), np.ravel(u)]), order=1,
                              mode="nearest", prefilter=False).reshape(np.shape(u))
    return np.where(inside, samples, np.nan)


def _log_luminance(image_luminance: np.ndarray) -> np.ndarray:
    image = np.asarray(image_luminance, dtype=np.float64)
    if image.ndim != 2 or min(image.shape) < 16:
        raise CalibrationError(
            f"sphere outline: expected a 2D luminance image of at least 16x16 px, got shape {image.shape}",
            fix=_FIX,
        )
    if not np.all(np.isfinite(image)):
        raise CalibrationError("sphere outline: the probe image has non-finite pixels", fix=_FIX)
    reference = np.percentile(image, 99.0)
    if reference <= 0:
        raise CalibrationError("sphere outline: the probe image is black", fix=_FIX)
    return np.log(np.maximum(image, LOG_FLOOR_RELATIVE * reference))


def _hough_center(gradient_x, gradient_y, radius_range, rng) -> np.ndarray:
    """Centre voted by gradient directions: a rim pixel p votes for p − r·∇L/|∇L| (darker inside)."""
    height, width = gradient_x.shape
    magnitude = np.hypot(gradient_x, gradient_y)
    rows, cols = np.nonzero(magnitude > COARSE_MIN_GRADIENT)
    if rows.size < MIN_EDGE_POINTS:
        raise CalibrationError("no sphere found: the probe image has almost no edges", fix=_FIX)
    if rows.size > COARSE_MAX_VOTERS:
        keep = rng.choice(rows.size, COARSE_MAX_VOTERS, replace=False)
        rows, cols = rows[keep], cols[keep]
    cell = max(1.0, min(height, width) / COARSE_ACCUMULATOR_CELLS)
    radii = np.arange(radius_range[0], radius_range[1], cell)
    unit_x = gradient_x[rows, cols] / magnitude[rows, cols]
    unit_y = gradient_y[rows, cols] / magnitude[rows, cols]
    vote_x = (cols + 0.5)[:, None] - radii[None, :] * unit_x[:, None]
    vote_y = (rows + 0.5)[:, None] - radii[None, :] * unit_y[:, None]
    cells_x, cells_y = int(np.ceil(width / cell)), int(np.ceil(height / cell))
    ix, iy = np.floor(vote_x / cell).astype(np.int64), np.floor(vote_y / cell).astype(np.int64)
    inside = (ix >= 0) & (iy >= 0) & (ix < cells_x) & (iy < cells_y)
    accumulator = np.bincount(iy[inside] * cells_x + ix[inside], minlength=cells_x * cells_y)
    accumulator = _gaussian_blur(accumulator.reshape(cells_y, cells_x).astype(np.float64), 1.0)
    best_y, best_x = np.unravel_index(np.argmax(accumulator), accumulator.shape)
    return np.array([(best_x + 0.5) * cell, (best_y + 0.5) * cell])


def _blurred_rim_basis_table(sigma: float, half_width: float):
    """Rim profile basis functions of u = r − r0 (px, negative inside), blurred by N(0, σ²).

    Near the rim the reflected direction turns like 2·acos(r/r0) ≈ 2·sqrt(2 (r0 − r)/r0), so the
    log-luminance inside is a step (the reflectance, log 0.9) plus a + b·sqrt(r0 − r) + c·(r0 − r)
    (the environment's slope across the compressed directions); outside it is smooth (the
    environment seen directly): a + d·(r − r0). Basis: 1, H(−u), u₊, u₋, sqrt(u₋).
    returns : (u grid (k,), basis (k, 5))
    """
    step = 0.005
    u = np.arange(-half_width - 6 * sigma, half_width + 6 * sigma + step / 2, step)
    inside = np.maximum(-u, 0.0)
    raw = np.stack([np.ones_like(u), (u < 0).astype(np.float64), np.maximum(u, 0.0), inside, np.sqrt(inside)], axis=1)
    kernel_u = np.arange(-int(np.ceil(5 * sigma / step)), int(np.ceil(5 * sigma / step)) + 1) * step
    kernel = np.exp(-0.5 * (kernel_u / sigma) ** 2)
    kernel /= kernel.sum()
    blurred = np.stack([np.convolve(raw[:, j], kernel, mode="same") for j in range(raw.shape[1])], axis=1)
    keep = np.abs(u) <= half_width
    return u[keep], blurred[keep]


def _rim_basis(sigma: float, offsets: np.ndarray) -> np.ndarray:
    """(s, 5) blurred rim basis sampled at ``offsets`` (px, rim at 0)."""
    table_u, table = _blurred_rim_basis_table(sigma, 2 * MODEL_SAMPLE_HALF_WIDTH_PX)
    return np.stack([np.interp(offsets, table_u, table[:, j]) for j in range(table.shape[1])], axis=-1)


def _rim_points_search(log_luminance, center, radius_range) -> np.ndarray:
    """Per ray, the radius with the strongest rim evidence over ``radius_range`` (stage 2a).

    Evidence of a rim at r: log(residual of a smooth fit (1, u) / residual of the rim model) of the
    profile sampled around r, counted only where the rim model's step is darker inside.
    returns : points (m, 2) px (up to SEARCH_CANDIDATES_PER_RAY per ray), ray_index (m,) ascending,
        evidence (m,)
    """
    angles = np.linspace(0.0, 2 * np.pi, RAY_COUNT, endpoint=False)
    offsets = np.arange(-SEARCH_SAMPLE_HALF_WIDTH_PX, SEARCH_SAMPLE_HALF_WIDTH_PX + 1e-9, 0.5)
    radii = np.arange(radius_range[0], radius_range[1], SEARCH_RADIUS_STEP_PX)
    cos, sin = np.cos(angles)[:, None, None], np.sin(angles)[:, None, None]
    sample_radii = radii[None, :, None] + offsets[None, None, :]
    profiles = _bilinear(log_luminance, center[0] + sample_radii * cos, center[1] + sample_radii * sin)
    usable = np.isfinite(profiles).all(axis=2)
    profiles = np.where(np.isfinite(profiles), profiles, 0.0)
    rim_basis = _rim_basis(SEARCH_BLUR_SIGMA_PX, offsets)
    smooth_basis = np.stack([np.ones_like(offsets), offsets], axis=1)
    rim_fit = profiles @ (rim_basis @ np.linalg.pinv(rim_basis)).T
    smooth_fit = profiles @ (smooth_basis @ np.linalg.pinv(smooth_basis)).T
    floor = 1e-12 * offsets.size
    rim_residual = np.sum((profiles - rim_fit) ** 2, axis=2) + floor
    smooth_residual = np.sum((profiles - smooth_fit) ** 2, axis=2) + floor
    darker_inside = (profiles @ np.linalg.pinv(rim_basis).T)[..., 1] < 0
    evidence = np.where(usable & darker_inside, np.log(smooth_residual / rim_residual), 0.0)
    # the SEARCH_CANDIDATES_PER_RAY strongest local maxima of the evidence along each ray
    padded = np.pad(evidence, ((0, 0), (1, 1)), constant_values=-np.inf)
    local_maximum = (evidence >= padded[:, :-2]) & (evidence > padded[:, 2:]) & (evidence > SEARCH_MIN_EVIDENCE)
    ranked = np.argsort(np.where(local_maximum, -evidence, np.inf), axis=1)[:, :SEARCH_CANDIDATES_PER_RAY]
    keep = np.take_along_axis(local_maximum, ranked, axis=1)
    ray_index = np.broadcast_to(np.arange(RAY_COUNT)[:, None], ranked.shape)[keep]
    radius = radii[ranked[keep]]
    strength = np.take_along_axis(evidence, ranked, axis=1)[keep]
    points = center + radius[:, None] * np.stack([np.cos(angles[ray_index]), np.sin(angles[ray_index])], axis=1)
    return points, ray_index, strength


def _circle_consensus(points, ray_index, evidence, radius_range, rng) -> np.ndarray:
    """The rim candidates of the best-supported circle (3-point RANSAC), one per ray.

    A circle scores, per ray, the largest rim evidence among its candidates within
    max(CIRCLE_THRESHOLD_PX, CIRCLE_THRESHOLD_FRACTION·r) of it (the outline is an ellipse only
    slightly off a circle); its closest candidate on each supporting ray is returned, (m, 2) px.
    """
    m = points.shape[0]
    if m < 3:
        raise CalibrationError("no sphere found: too few rim candidates", fix=_FIX)
    pick = rng.integers(0, m, (CIRCLE_RANSAC_HYPOTHESES, 3))
    a, b, c = points[pick[:, 0]], points[pick[:, 1]], points[pick[:, 2]]
    # circumcentre of the triangle (a, b, c)
    ab, ac = b - a, c - a
    cross = ab[:, 0] * ac[:, 1] - ab[:, 1] * ac[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        ux = (ac[:, 1] * np.sum(ab**2, 1) - ab[:, 1] * np.sum(ac**2, 1)) / (2 * cross)
        uy = (ab[:, 0] * np.sum(ac**2, 1) - ac[:, 0] * np.sum(ab**2, 1)) / (2 * cross)
    centers = a + np.stack([ux, uy], axis=1)
    radii = np.hypot(ux, uy)
    plausible = np.isfinite(radii) & (radii >= radius_range[0]) & (radii <= radius_range[1])
    plausible &= (ray_index[pick[:, 0]] != ray_index[pick[:, 1]]) & (ray_index[pick[:, 1]] != ray_index[pick[:, 2]])
    centers, radii = centers[plausible], radii[plausible]
    if radii.size == 0:
        raise CalibrationError("no sphere found: no circle through the rim candidates fits the size range", fix=_FIX)
    distance = np.abs(np.linalg.norm(points[None] - centers[:, None], axis=2) - radii[:, None])
    threshold = np.maximum(CIRCLE_THRESHOLD_PX, CIRCLE_THRESHOLD_FRACTION * radii)[:, None]
    starts = np.flatnonzero(np.r_[True, np.diff(ray_index) > 0])
    support = np.maximum.reduceat(np.where(distance < threshold, evidence, 0.0), starts, axis=1).sum(axis=1)
    best = int(np.argmax(support))
    close = distance[best] < threshold[best]
    # the closest supporting candidate per ray
    order = np.lexsort((distance[best], ray_index))
    first_of_ray = np.r_[True, np.diff(ray_index[order]) > 0]
    chosen = order[first_of_ray & close[order]]
    return points[chosen]


def _rim_points_model(log_luminance, center, expected_radii):
    """Sub-pixel rim points by fitting the rim profile model along each ray (no smoothing bias).

    For every candidate rim position r0 (a grid around ``expected_radii``) and blur σ, the profile
    is fitted by linear least squares in the basis of :func:`_blurred_rim_basis_table`; the
    candidate with the least residual wins (σ: the one best over all rays; r0: per ray, refined by
    a parabola through the residuals).
    expected_radii : (RAY_COUNT,) px from ``center``
    returns : points (m, 2) px; contrast (m,): the rim step relative to the profile's mean (> 0)
    """
    angles = np.linspace(0.0, 2 * np.pi, RAY_COUNT, endpoint=False)
    offsets = np.arange(-MODEL_INNER_HALF_WIDTH_PX, MODEL_SAMPLE_HALF_WIDTH_PX + 1e-9, PROFILE_STEP_PX)
    candidates = np.arange(-MODEL_SEARCH_HALF_WIDTH_PX, MODEL_SEARCH_HALF_WIDTH_PX + 1e-9, MODEL_CANDIDATE_STEP_PX)
    radii = expected_radii[:, None] + offsets[None, :]
    cos, sin = np.cos(angles)[:, None], np.sin(angles)[:, None]
    # linear luminance (the pixel and the lens average radiance, not its logarithm), per-ray scale
    profiles = _bilinear(np.exp(log_luminance), center[0] + radii * cos, center[1] + radii * sin)
    usable = np.isfinite(profiles).all(axis=1)
    profiles = np.where(np.isfinite(profiles), profiles, 0.0)
    profiles /= np.maximum(np.mean(np.abs(profiles), axis=1, keepdims=True), np.finfo(float).tiny)
    best = None
    for sigma in MODEL_BLUR_SIGMAS_PX:
        table_u, table = _blurred_rim_basis_table(sigma, 2 * MODEL_SAMPLE_HALF_WIDTH_PX)
        u = offsets[None, :] - candidates[:, None]                          # (c, s)
        basis = np.stack([np.interp(u, table_u, table[:, j]) for j in range(table.shape[1])], axis=-1)
        hat = basis @ np.linalg.pinv(basis)                                 # (c, s, s) projections
        fitted = np.einsum("cst,rt->crs", hat, profiles)
        residual = np.sum((profiles[None] - fitted) ** 2, axis=2)          # (c, rays)
        coefficients = np.einsum("cks,rs->crk", np.linalg.pinv(basis), profiles)
        score = np.sum(np.min(residual[:, usable], axis=0)) if usable.any() else np.inf
        if best is None or score < best[0]:
            best = (score, residual, coefficients)
    _, residual, coefficients = best
    rays = np.arange(RAY_COUNT)
    index = np.argmin(residual, axis=0)
    interior = (index > 0) & (index < candidates.size - 1)
    safe = np.clip(index, 1, candidates.size - 2)
    left, middle, right = residual[safe - 1, rays], residual[safe, rays], residual[safe + 1, rays]
    curvature = left - 2 * middle + right
    with np.errstate(divide="ignore", invalid="ignore"):
        shift = np.where(curvature > 0, 0.5 * (left - right) / curvature, 0.0)
    step_coefficient = coefficients[index, rays, 1]
    usable &= interior & (step_coefficient < 0) & (np.abs(shift) <= 1.0)    # darker inside
    radius = expected_radii + candidates[index] + np.clip(shift, -1, 1) * MODEL_CANDIDATE_STEP_PX
    points = center + radius[:, None] * np.concatenate([cos, sin], axis=1)
    return points[usable], -step_coefficient[usable]


def _fit_rim(points, rng, threshold_px=ELLIPSE_RANSAC_THRESHOLD_PX, hypotheses_count=ELLIPSE_RANSAC_HYPOTHESES,
             groups=None, weights=None, semi_axis_range=None):
    if points.shape[0] < MIN_EDGE_POINTS:
        raise CalibrationError(
            f"no sphere found: only {points.shape[0]} of {RAY_COUNT} rays show a rim edge", fix=_FIX
        )
    try:
        conic, inliers = fit_ellipse_robust(points, rng, threshold_px, hypotheses_count, groups, weights, semi_axis_range)
        ellipse = conic_to_ellipse(conic)
    except ValueError as err:
        raise CalibrationError(f"no sphere found: the rim points do not form an ellipse ({err})", fix=_FIX) from err
    return conic, ellipse, points, inliers


def _refine_rim(log_luminance, conic, rng):
    """Stage 2b-3: MODEL_PASSES of model-fitted rim points around the ellipse, each refitted."""
    angles = np.linspace(0.0, 2 * np.pi, RAY_COUNT, endpoint=False)
    result, contrast = None, 0.0
    for _ in range(MODEL_PASSES):
        center = conic_to_ellipse(conic)[0]
        points, contrasts = _rim_points_model(log_luminance, center, _ellipse_radius_along(conic, center, angles))
        try:
            result = _fit_rim(points, rng)
        except CalibrationError:
            break
        conic = result[0]
        contrast = float(np.median(contrasts[result[3]])) if result[3].any() else 0.0
    if result is None:
        return conic, conic_to_ellipse(conic), np.zeros((0, 2)), np.zeros(0, dtype=bool), 0.0
    return (*result, contrast)


def detect_sphere_outline(
    image_luminance: np.ndarray, *, initial_center=None, initial_radius: float | None = None, seed: int = 0
) -> SphereOutline:
    """Find the mirror sphere's outline (an ellipse) with sub-pixel accuracy.

    image_luminance : (H, W) float, linear luminance (any positive scale)
    initial_center : (2,) px or None (then found by a Hough vote); initial_radius : px or None
    seed : fixed seed of the voter subset and of RANSAC (results are deterministic)
    returns : SphereOutline
    raises : CalibrationError when no sphere is found (the message says why)
    """
    log_luminance = _log_luminance(image_luminance)
    height, width = log_luminance.shape
    rng = np.random.default_rng(seed)
    radius_range = (COARSE_MIN_RADIUS_FRACTION * min(height, width), COARSE_MAX_RADIUS_FRACTION * min(height, width))

    # ---- stage 1: coarse disc
    coarse_gy, coarse_gx = np.gradient(_gaussian_blur(log_luminance, COARSE_SMOOTHING_SIGMA_PX))
    if initial_center is None:
        if initial_radius is not None:
            radius_range = (0.8 * initial_radius, 1.2 * initial_radius)
        center = _hough_center(coarse_gx, coarse_gy, radius_range, rng)
    else:
        center = np.asarray(initial_center, dtype=np.float64)
    if initial_radius is not None:
        radius_range = (max(2.0, 0.85 * initial_radius), 1.15 * initial_radius)

    # ---- stage 2a: along each ray, the most rim-like place over the whole radius range
    candidates, ray_index, evidence = _rim_points_search(log_luminance, center, radius_range)
    starts = []                                  # two consensus rules; the better final fit wins
    try:
        starts.append(_fit_rim(_circle_consensus(candidates, ray_index, evidence, radius_range, rng), rng,
                               SEARCH_RANSAC_THRESHOLD_PX)[0])
    except CalibrationError:
        pass
    try:
        starts.append(_fit_rim(candidates, rng, SEARCH_RANSAC_THRESHOLD_PX, SEARCH_RANSAC_HYPOTHESES, ray_index,
                               evidence, (0.8 * radius_range[0], 1.25 * radius_range[1]))[0])
    except CalibrationError:
        pass
    if not starts:
        raise CalibrationError("no sphere found: the rim candidates do not form an ellipse", fix=_FIX)
    fits = [_refine_rim(log_luminance, conic, rng) for conic in starts]
    conic, (center_fit, semi_axes, angle), points, inliers, contrast = max(fits, key=lambda fit: fit[3].sum())

    # ---- acceptance
    rms = float(np.sqrt(np.mean(sampson_distance(conic, points[inliers]) ** 2)))
    inlier_fraction = float(inliers.sum()) / RAY_COUNT
    problems = []
    if inlier_fraction < MIN_INLIER_FRACTION:
        problems.append(f"only {inlier_fraction:.0%} of the rim fits one ellipse")
    if rms > MAX_OUTLINE_RMS_PX:
        problems.append(f"rim RMS {rms:.2f} px")
    if contrast < MIN_RIM_CONTRAST:
        problems.append(f"the rim step is {contrast:.1%} (a chrome sphere shows >= {MIN_RIM_CONTRAST:.0%})")
    if semi_axes[0] > MAX_AXIS_RATIO * semi_axes[1]:
        problems.append(f"axis ratio {semi_axes[0] / semi_axes[1]:.2f} is not a sphere's outline")
    if problems:
        raise CalibrationError("no sphere found: " + "; ".join(problems), fix=_FIX)
    return SphereOutline(center_fit, semi_axes, angle, points[inliers], rms, inlier_fraction)

