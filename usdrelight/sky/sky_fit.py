"""The sky the sphere did not see, fitted to the surfaces it saw lit (paper sections 4.4, 5.2.1, 5.4).

A probe sees the distant scene (a window's sky, the sun) only in the directions its position map
marks *distant*; a surface elsewhere in the room sees it through the same opening in other
directions (parallax). The unseen directions are unknowns on a coarse lat-long grid
(:data:`SKY_FIT_GRID_WIDTH`), solved non-negative by least squares so that the irradiance each
observed patch receives -- its measured radiance over its albedo, ρ E / π = L -- is explained by the
surface light it sees (the atlas), the seen distant radiance and the fitted one
(:func:`fit_unseen_sky`); smoothness and ridge weights chosen by cross-validation over the
observations' groups. A compact source the grid smears (a sun) is searched coarse to fine with
exact ray-cast visibility and kept only where it lowers the cross-validated error
(:func:`keep_compact_source`). The rows come from sky/surface_observations.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from usdrelight.reflectance.radiance_field import (DISTANT_INTEGRATION_WIDTH, RadianceField, filled_distant_map,
                                                irradiance_importance, sky_visibility, tangent_frames)
from usdrelight.scene.raycast import RayCaster
from usdrelight.io.color import REC709_LUMINANCE
from usdrelight.optics import latlong


#: Width of the coarse lat-long grid (height = width / 2) of the unseen sky's unknowns: 5.6° cells.
#: Coarser cells blur a sun's window patch.
SKY_FIT_GRID_WIDTH = 64  # resolution budget, not tuned
#: Candidate penalty weights (relative to the data term's mean diagonal): smoothness (first
#: differences between cells) and ridge (shrinkage towards 0), chosen by cross-validation.
SKY_FIT_SMOOTHNESS = (1e-4, 1e-2)  # candidates only: cross-validation picks per capture
SKY_FIT_RIDGE = (0.0, 1e-2, 1e-1)  # candidates only: cross-validation picks per capture
#: Folds of the cross-validation when the caller gives no grouping (or a single group).
SKY_FIT_FOLDS = 5  # the usual k-fold choice, not tuned
#: Surface-light samples per observation point (irradiance_importance): on most patches the unseen
#: sky is a small share of the irradiance, and E_s's Monte Carlo error must stay below it.
SKY_FIT_SURFACE_SAMPLES = 512  # Monte Carlo budget, not tuned
#: Observations whose surface irradiance is known for less than this share of its power are left out.
SKY_FIT_MIN_KNOWN = 0.8  # tuned on the committed sample, not yet re-chosen across the family (docs/limits.md)
#: Compact source (a sun the grid smears, :func:`_compact_source_search`): coarse candidates (integration
#: grid pixels) given a joint solve, per ranking; refinement levels (7 x 7 directions each, the
#: step a third of the previous one, from a third of an integration pixel: 0.94°, 0.31°, 0.10°)
#: and the candidates of each given a joint solve. It is kept when it lowers the cross-validated
#: error by SKY_SOURCE_MIN_CV_GAIN, or, not raising it, lowers the fit's relative RMS residual by
#: the share SKY_SOURCE_MIN_GAIN and the amount SKY_SOURCE_MIN_DROP, or carries most of the light of
#: the patches it lights (SKY_SOURCE_MIN_CARRIED).
SKY_SOURCE_CANDIDATES = 8  # search budget, not tuned
SKY_SOURCE_REFINE_LEVELS = 3  # search budget (0.1° final step), not tuned
SKY_SOURCE_REFINE_SOLVES = 8  # search budget, not tuned
SKY_SOURCE_MIN_CV_GAIN = 0.2  # tuned on the committed sample, not yet re-chosen across the family (docs/limits.md)
SKY_SOURCE_MIN_GAIN = 0.1  # tuned on the committed sample, not yet re-chosen across the family (docs/limits.md)
SKY_SOURCE_MIN_DROP = 0.02  # tuned on the committed sample, not yet re-chosen across the family (docs/limits.md)
#: ... or, not raising it, carries at least this share of the unseen light of the rows it lights (a
#: sun's window patch is lit mostly by the sun; a spurious point fitted to a residual carries little).
SKY_SOURCE_MIN_CARRIED = 0.5  # tuned on the committed sample, not yet re-chosen across the family (docs/limits.md)
#: Shrinkage of the source's amplitude in the cross-validation, relative to its column's squared
#: norm over all rows. A source that lights one plane only (a sun's window patch on one wall) is
#: unconstrained when that plane is held out; without shrinkage a single row lit by its edge set
#: the amplitude.
SKY_SOURCE_CV_RIDGE = 1e-2  # tuned on the committed sample, not yet re-chosen across the family (docs/limits.md)
#: Subdivision of an observed patch for the compact source's columns (4² points, 8² per triangle of
#: OBSERVATION_PATCHES² patches): a sun's window patch has sharp edges across the triangles, and a
#: coarse quadrature's error in a patch's lit share biases the amplitude (relative residuals weigh
#: an over-predicted dim patch more than an under-predicted bright one).
SKY_SOURCE_SUBDIVISION = 4  # quadrature budget, not tuned
#: A row whose points the kept source lights in a share within (this, 1 - this) is an edge row.
SKY_SOURCE_EDGE = 0.05  # tuned on the committed sample, not yet re-chosen across the family (docs/limits.md)


@dataclass
class SkyFit:
    """The distant radiance in every direction: seen pixels as the sphere saw them, the rest fitted."""

    radiance: np.ndarray  # (H, W, 3) float32, the probe's lat-long grid
    seen: np.ndarray  # (H, W) bool: the sphere saw the pixel as distant
    observations: int  # surface patches that constrained the fit
    weights: tuple[float, float]  # the chosen (smoothness, ridge) (nan: no observations, smooth extension)
    residual: float  # relative RMS of (fitted - observed) irradiance over the observations
    residual_nearest: float  # the same with the nearest-seen extrapolation (filled_distant_map)
    # a compact source (the sun) in the unseen directions, not part of ``radiance`` (rendered as a
    # directional light, relight.lighting_scene): its direction (3,) unit, towards it (None: none
    # kept), and its irradiance E⊥ (3,) on a plane facing it (radiance · sr)
    source_direction: np.ndarray | None = None
    source_irradiance: np.ndarray | None = None


def _bilinear_operator(width: int, grid_width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bilinear interpolation of a grid_width x grid_width/2 lat-long grid (cell centres) at the
    pixel centres of a width x width/2 one, longitude wrapping, latitude clamped.

    returns : fine pixel (4 m,), coarse cell (4 m,), weight (4 m,) (flat row-major indices)
    """
    height, grid_height = width // 2, grid_width // 2
    rows, columns = np.divmod(np.arange(width * height), width)
    gx = (columns + 0.5) * grid_width / width - 0.5
    gy = np.clip((rows + 0.5) * grid_height / height - 0.5, 0.0, grid_height - 1.0)
    x0, y0 = np.floor(gx).astype(np.int64), np.minimum(np.floor(gy).astype(np.int64), grid_height - 2)
    fx, fy = gx - x0, gy - y0
    fine, coarse, weight = [], [], []
    for dy, dx, w in ((0, 0, (1 - fx) * (1 - fy)), (0, 1, fx * (1 - fy)), (1, 0, (1 - fx) * fy), (1, 1, fx * fy)):
        fine.append(rows * width + columns)
        coarse.append((y0 + dy) * grid_width + np.mod(x0 + dx, grid_width))
        weight.append(w)
    return np.concatenate(fine), np.concatenate(coarse), np.concatenate(weight)


def _grid_differences(grid_width: int) -> np.ndarray:
    """(e, m) first differences between neighbouring cells of the coarse grid (longitude wraps; a
    longitude step is shorter by cos latitude, so its difference weighs 1 / cos latitude more)."""
    grid_height = grid_width // 2
    latitude = np.pi * (0.5 - (np.arange(grid_height) + 0.5) / grid_height)
    rows, columns = np.divmod(np.arange(grid_width * grid_height), grid_width)
    here = np.arange(grid_width * grid_height)
    east = rows * grid_width + (columns + 1) % grid_width
    south = here + grid_width
    has_south = rows + 1 < grid_height
    first = np.concatenate([here, here[has_south]])
    second = np.concatenate([east, south[has_south]])
    weight = np.concatenate([1.0 / np.maximum(np.cos(latitude[rows]), 0.1), np.ones(int(has_south.sum()))])
    difference = np.zeros((len(first), grid_width * grid_height))
    difference[np.arange(len(first)), first] = weight
    difference[np.arange(len(first)), second] = -weight
    return difference


def _nonnegative_solve(q: np.ndarray, c: np.ndarray, free: np.ndarray | None = None) -> np.ndarray:
    """argmin ½ xᵀ Q x − cᵀ x subject to x ≥ 0, Q symmetric positive definite.

    Block principal pivoting (Kim & Park 2011, "Fast nonnegative matrix factorization", alg. 2 on
    the normal equations): with y = Q x − c, the optimum has x ≥ 0, y ≥ 0, x · y = 0; every
    variable that breaks it swaps between the free and the zero set at once, with the single-swap
    safeguard that guarantees termination. ``free``: a starting guess of the positive variables
    (e.g. a neighbouring problem's solution > 0); default none. n = 0 gives an empty solution.
    Kept over scipy.optimize.nnls on the Cholesky factor: it stops at a slightly different active
    set (optimality conditions met far less tightly), and lsq_linear's BVLS is much slower.
    """
    n = len(c)
    if n == 0:
        return np.zeros(0)
    free = np.zeros(n, dtype=bool) if free is None else np.asarray(free, dtype=bool).copy()
    x = np.zeros(n)
    best, backup = n + 1, 3
    for _ in range(10 * n + 10):
        x[:] = 0.0
        if free.any():
            x[free] = np.linalg.solve(q[np.ix_(free, free)], c[free])
        y = q @ x - c
        tolerance = 1e-12 * max(float(np.abs(c).max()), 1e-300)
        infeasible = (free & (x < 0)) | (~free & (y < -tolerance))
        count = int(infeasible.sum())
        if count == 0:
            break
        if count < best:
            best, backup = count, 3
            free ^= infeasible
        elif backup > 0:
            backup -= 1
            free ^= infeasible
        else:
            free[np.flatnonzero(infeasible)[-1]] ^= True
    return np.maximum(x, 0.0)


def _source_columns(caster: RayCaster, points: np.ndarray, normals: np.ndarray, point_row: np.ndarray, row_count: int,
                    directions: np.ndarray, share: bool = False) -> np.ndarray:
    """(rows, m) Σ_x∈row max(0, n_x·d) V(x, d) of a distant point source in each direction d (one
    occlusion query for every point and direction); ``share``: Σ_x∈row [n_x·d > 0] V(x, d) instead."""
    cosine = normals @ directions.T
    point_index, direction_index = np.nonzero(cosine > 0)
    open_sky = ~caster.occluded(points[point_index], directions[direction_index], np.inf, t_min=1e-4)
    columns = np.zeros((row_count, len(directions)))
    np.add.at(columns, (point_row[point_index[open_sky]], direction_index[open_sky]),
              1.0 if share else cosine[point_index[open_sky], direction_index[open_sky]])
    return columns


@dataclass(frozen=True)
class _FitRows:
    """The unseen-sky fit's rows and their visibility pairs, as :func:`_compact_source_search` reads them.

    caster : the scene's RayCaster; distant : the seen DistantRadiance
    points, normals : (m, 3) the observations' quadrature points and normals; group : (m,) their patch
    rows : (r,) the patches that are rows of the fit; per_patch : (patches,) points per patch;
        scale : (r,) each row's scale (its target's magnitude)
    point_index, pixel_index, weight : (pairs,) the open-sky pairs (radiance_field.sky_visibility):
        quadrature point, pixel of the integration grid (``fine_width`` wide), weight cos θ Ω
    seen_fraction : (fine pixels,) the share of each integration pixel the sphere saw
    design : (r, n) the grid's columns; target : (r,) the luminance target
    """

    caster: RayCaster
    distant: object
    points: np.ndarray
    normals: np.ndarray
    group: np.ndarray
    rows: np.ndarray
    per_patch: np.ndarray
    scale: np.ndarray
    point_index: np.ndarray
    pixel_index: np.ndarray
    weight: np.ndarray
    seen_fraction: np.ndarray
    fine_width: int
    design: np.ndarray
    target: np.ndarray


def _compact_source_search(fit_rows: _FitRows, joint_system, quadrature=None):
    """The direction d of a compact source (a sun) among the unseen distant directions, and its
    column of the fit: a_g(d) = mean_x∈g max(0, n_x·d) V(x, d) / scale_g (its irradiance E⊥ on a plane
    facing it is the unknown; irradiance at x is E⊥ max(0, n·d) V(x, d)).

    A sun that the sphere did not see lights sharp window patches; a 5.6° grid cell, bilinear and
    smoothed, spreads it over a wider patch and the cross-validated penalties shrink it. Coarse: the
    integration grid's unseen pixel centres (their columns come free with the design's visibility
    pairs), ranked
    by a matched filter against the grid-only fit's residual and against the target, the best
    :data:`SKY_SOURCE_CANDIDATES` of each given a joint solve (grid + source). Fine: 7 x 7 exact
    directions around the best (ray cast on ``quadrature``'s points where given), ranked by the
    matched filter with the grid held at the last solution, the best :data:`SKY_SOURCE_REFINE_SOLVES`
    given a joint solve, the step divided by 3 per level. ``joint_system(column)``: the penalised
    normal equations (luminance). All rows and points are arrays: no per-point Python loop.
    returns : (direction (3,), column (rows,), lit share of each row's points (rows,)) or None when no
        unseen direction reaches an observation
    """
    caster, distant, points, normals, group = (fit_rows.caster, fit_rows.distant, fit_rows.points,
                                               fit_rows.normals, fit_rows.group)
    rows, per_patch, scale = fit_rows.rows, fit_rows.per_patch, fit_rows.scale
    point_index, pixel_index, weight = fit_rows.point_index, fit_rows.pixel_index, fit_rows.weight
    seen_fraction, fine_width = fit_rows.seen_fraction, fit_rows.fine_width
    a_all, target_y = fit_rows.design, fit_rows.target
    fine_height = fine_width // 2
    n_active = a_all.shape[1]
    row_of_patch = np.full(len(per_patch), -1)
    row_of_patch[rows] = np.arange(rows.size)
    pair_row = row_of_patch[group[point_index]]
    keep = (pair_row >= 0) & (seen_fraction[pixel_index] < 0.5) & (weight > 0)
    if not keep.any():
        return None
    normaliser = per_patch[rows] * scale
    omega = latlong.latlong_pixel_solid_angles(fine_width, fine_height)[pixel_index[keep] // fine_width]
    pixels, column_of = np.unique(pixel_index[keep], return_inverse=True)
    coarse = np.zeros((rows.size, pixels.size))
    np.add.at(coarse, (pair_row[keep], column_of), weight[keep] / omega)  # cos θ V at the pixel centre
    coarse /= normaliser[:, None]

    def joint(column, free=None):
        q, linear = joint_system(column)
        x = _nonnegative_solve(q, linear, free)
        return x, float(np.sum((np.column_stack([a_all, column]) @ x - target_y) ** 2))

    q, linear = joint_system(None)
    grid_only = _nonnegative_solve(q, linear)
    norms = np.maximum(np.einsum("ij,ij->j", coarse, coarse), 1e-300)
    picks = []
    for residual in (target_y - a_all @ grid_only, target_y):
        gain = np.maximum(coarse.T @ residual, 0.0) ** 2 / norms
        picks.extend(np.argsort(gain)[::-1][:SKY_SOURCE_CANDIDATES].tolist())
    picks = np.unique(picks)
    solved = [joint(coarse[:, k]) for k in picks]
    best = int(np.argmin([error for _, error in solved]))
    solution = solved[best][0]
    pixel = pixels[picks[best]]
    direction = latlong.latlong_pixels_to_directions(
        np.array([[pixel % fine_width + 0.5, pixel // fine_width + 0.5]], dtype=np.float64), fine_width, fine_height,
        up_axis=distant.up_axis)[0]
    column = coarse[:, picks[best]]

    if quadrature is not None:  # a denser quadrature of the same patches for the exact columns
        points, normals, group = (np.asarray(a) for a in quadrature)
    observed = row_of_patch[group] >= 0
    observed_points, observed_normals = points[observed], normals[observed]
    observed_row = row_of_patch[group[observed]]
    normaliser = np.bincount(observed_row, minlength=rows.size) * scale
    height, width = distant.valid.shape
    step = (2.0 * np.pi / fine_width) / 3.0
    offsets = np.arange(-3, 4) * 1.0
    for _ in range(SKY_SOURCE_REFINE_LEVELS):
        tangent, bitangent = (axis[0] for axis in tangent_frames(direction[None]))
        u, v = np.meshgrid(np.tan(offsets * step), np.tan(offsets * step))
        directions = direction + u.reshape(-1, 1) * tangent + v.reshape(-1, 1) * bitangent
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        on_map = latlong.directions_to_latlong_pixels(directions, width, height, up_axis=distant.up_axis)
        seen = distant.valid[np.clip(on_map[:, 1].astype(np.int64), 0, height - 1),
                             np.clip(on_map[:, 0].astype(np.int64), 0, width - 1)]
        columns = _source_columns(caster, observed_points, observed_normals, observed_row, rows.size,
                                  directions) / normaliser[:, None]
        # the best candidates by a matched filter (the grid held at the last solution), then each
        # given a joint solve (grid + source): the matched filter alone favours directions next to
        # the last one
        residual = target_y - a_all @ solution[:n_active]
        dot = columns.T @ residual
        squared = np.einsum("ij,ij->j", columns, columns)
        usable = ~seen & (squared > 0)
        gain = np.where(usable, np.maximum(dot, 0.0) ** 2 / np.maximum(squared, 1e-300), -np.inf)
        errors = np.full(len(directions), np.inf)
        for k in np.argsort(-gain)[:SKY_SOURCE_REFINE_SOLVES]:
            if usable[k]:
                errors[k] = joint(columns[:, k], solution > 0)[1]
        k = int(np.argmin(errors))
        if np.isfinite(errors[k]):
            direction, column = directions[k], columns[:, k]
        step /= 3.0
    lit = _source_columns(caster, observed_points, observed_normals, observed_row, rows.size, direction[None],
                          share=True)[:, 0] / np.maximum(np.bincount(observed_row, minlength=rows.size), 1)
    return direction, column, lit


def keep_compact_source(cv_ratio: float, rms_before: float, rms_after: float, carried: float) -> bool:
    """Whether :func:`fit_unseen_sky` keeps the compact source it found: its cross-validated error
    ratio (with / without it), the fit's relative RMS residual without and with it, and the share of
    the unseen light of the patches it lights that it carries. Kept when it lowers the held-out
    error by SKY_SOURCE_MIN_CV_GAIN, or, not raising it, lowers the residual by the share
    SKY_SOURCE_MIN_GAIN and the amount SKY_SOURCE_MIN_DROP, or carries SKY_SOURCE_MIN_CARRIED."""
    if cv_ratio <= 1.0 - SKY_SOURCE_MIN_CV_GAIN:
        return True
    if cv_ratio > 1.0:
        return False
    explains = rms_after <= (1.0 - SKY_SOURCE_MIN_GAIN) * rms_before and rms_before - rms_after >= SKY_SOURCE_MIN_DROP
    return explains or carried >= SKY_SOURCE_MIN_CARRIED


def fit_unseen_sky(field: RadianceField, points: np.ndarray, normals: np.ndarray, group: np.ndarray,
                   radiance: np.ndarray, albedo: np.ndarray, triangle_power: np.ndarray, *,
                   fold: np.ndarray | None = None,
                   grid_width: int = SKY_FIT_GRID_WIDTH, integration_width: int = DISTANT_INTEGRATION_WIDTH,
                   samples: int = SKY_FIT_SURFACE_SAMPLES, seed: int = 0, compact_source: bool = True,
                   source_quadrature: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> SkyFit:
    """The distant radiance in the directions the sphere did not see as distant, from the diffuse
    surfaces of known albedo that it saw lit (paper section 4.4: the probe's radiance back-projected
    onto the geometry; section 5.2.1: eq. 2 read the other way round).

    A sphere sees the sky through a window only along the rays from its centre through the opening;
    each wall point sees it along others (parallax), and nothing else in the photo tells them apart.
    But the sphere also sees those walls: a Lambertian patch g of albedo ρ_g and mean radiance L_g
    receives Ē_g = π L_g / ρ_g on average, of which the scene's surfaces give E_s (their
    back-projected radiance, ``field.atlas``) and the seen sky E_seen. The rest comes from the unseen
    sky s, on a coarse lat-long grid (``grid_width``):

        Σ_k A_gk s_k = π L_g / ρ_g − mean_x∈g [E_s(x) + E_seen(x)],
        A_gk = mean_x∈g Σ_j cos θ_xj Ω_j V(x, j) (1 − f_j) B_jk

    with j the pixels of the integration grid, f_j the share of pixel j the sphere saw, B the
    bilinear interpolation of the coarse grid and V the visibility of each direction (ray casting).
    A patch is observed through many probe texels (L_g averages their noise); its sample points x
    average the geometry. Residuals are relative to π L_g / ρ_g: relative errors of a render.

    The solution is the non-negative least-squares one with two penalties: smoothness between
    neighbouring cells (anchored to the seen sky in the cells that hold some of it) and a ridge
    towards 0. The ridge matters where few patches constrain a direction: there the fit would
    otherwise put light that stands in for any model error (an albedo a little off, a strip of wall
    the probe could not measure), and light it onto the surfaces the probe did not see; towards 0,
    an unconstrained direction's error is bounded by the true radiance there. The weights are
    chosen by cross-validation over ``fold`` (leave one group out): with one group per plane, each
    candidate must predict a whole surface from the others, which is what the fit is for -- random
    folds interleave the held-out patches with their neighbours and always pick the weakest
    penalty. Directions that
    no observed point sees minimise the same penalties with the fitted cells given (the harmonic
    extension, decaying towards 0 with the ridge): no unbounded extrapolation.

    A sun the sphere did not see is a compact source the grid cannot hold: spread over a 5.6° cell,
    bilinear and smoothed, its sharp window patch blurs and the cross-validated penalties shrink it.
    With ``compact_source`` the model gets one more unknown, a distant point source of irradiance
    E⊥ ≥ 0 in a direction d
    among the unseen ones, unpenalised:

        Σ_k A_gk s_k + E⊥ a_g(d) = π L_g / ρ_g − mean_x∈g [E_s(x) + E_seen(x)],
        a_g(d) = mean_x∈g max(0, n_x·d) V(x, d)

    d by a coarse-to-fine search (:func:`_compact_source_search`, exact ray-cast visibility, on
    ``source_quadrature``'s denser points where given). It is kept when it lowers the
    leave-one-plane-out error by :data:`SKY_SOURCE_MIN_CV_GAIN`, or, not raising it, lowers the fit's
    relative RMS residual by :data:`SKY_SOURCE_MIN_GAIN` of it and by :data:`SKY_SOURCE_MIN_DROP`:
    the plane cross-validation alone may not vouch for a sun that lights one plane only (held out,
    no other plane predicts it, with or without the source). Rows it lights in part are left out
    of the final solve (below).
    Mitsuba renders it as a ``directional`` light (relight.lighting_scene), not as a texel of the map.

    field : the lighting's radiance (atlas for E_s; ``field.distant``: the seen distant radiance)
    points, normals : (n, 3) sample points on the observed patches (just off the surface) and their
        normals on the side the sphere saw; group : (n,) int, the patch of each point, in [0, g)
    radiance : (g, 3) mean back-projected radiance of each patch; albedo : (g, 3) its albedo as rendered
    triangle_power : (T,) importance of each triangle as a light for E_s (:func:`irradiance_importance`)
    fold : (g,) int, the cross-validation group of each patch (e.g. its plane); None: K random folds
    compact_source : also fit a distant point source (above); source_quadrature : (points, normals,
        group) a denser quadrature of the same patches for its columns (default: ``points``)
    returns : SkyFit on ``field.distant``'s grid
    """
    distant = field.distant
    if distant is None:
        raise ValueError("fit_unseen_sky: the field has no distant radiance")
    height, width = distant.valid.shape
    luminance = REC709_LUMINANCE

    # ---------------- the seen sky on the integration grid: seen share f and mean radiance ------
    factor = max(1, width // integration_width)
    fine_height, fine_width = height // factor, width // factor
    blocks = distant.valid[: fine_height * factor, : fine_width * factor].reshape(
        fine_height, factor, fine_width, factor)
    values = distant.radiance[: fine_height * factor, : fine_width * factor].reshape(
        fine_height, factor, fine_width, factor, 3)
    count = blocks.sum(axis=(1, 3)).ravel()
    seen_fraction = count / float(factor * factor)
    seen_mean = (values * blocks[..., None]).sum(axis=(1, 3)).reshape(-1, 3) / np.maximum(count, 1)[:, None]
    cells = grid_width * (grid_width // 2)
    fine_index, coarse_index, interpolation = _bilinear_operator(fine_width, grid_width)
    # anchors: a coarse cell holding seen pixels continues the seen sky (weight: its seen share)
    anchor_weight = np.zeros(cells)
    anchor_value = np.zeros((cells, 3))
    share = interpolation * seen_fraction[fine_index]
    np.add.at(anchor_weight, coarse_index, share)
    np.add.at(anchor_value, coarse_index, share[:, None] * seen_mean[fine_index])
    anchored = anchor_weight > 0
    anchor_value[anchored] /= anchor_weight[anchored, None]
    anchor_weight /= max(float(anchor_weight.max()), 1e-300)
    difference = _grid_differences(grid_width)

    # ---------------- observations: one row per patch -------------------------------------------
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    normals = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    group = np.asarray(group, dtype=np.int64).reshape(-1)
    radiance = np.asarray(radiance, dtype=np.float64).reshape(-1, 3)
    albedo = np.asarray(albedo, dtype=np.float64).reshape(-1, 3)
    patches = len(radiance)
    if len(albedo) != patches or len(normals) != len(points) or len(group) != len(points) or \
            (group.size and (group.min() < 0 or group.max() >= patches)):
        raise ValueError("fit_unseen_sky: points, normals and group must have one row per point, radiance and "
                         "albedo one per patch, group values in [0, patches)")
    usable = np.all(np.isfinite(radiance), axis=1) & np.all(np.isfinite(albedo) & (albedo > 0), axis=1) & \
        (np.bincount(group, minlength=patches) > 0)
    total = np.pi * radiance / np.where(usable[:, None], albedo, 1.0)
    keep = usable[group]
    points, normals, group = points[keep], normals[keep], group[keep]
    per_patch = np.maximum(np.bincount(group, minlength=patches), 1).astype(np.float64)
    known_share = np.ones(patches)
    other = np.zeros((patches, 3))  # mean E_s + E_seen per patch
    if len(points):
        surfaces_only = RadianceField(field.scene, field.caster, field.view, field.atlas, None)
        surface, known, _ = irradiance_importance(surfaces_only, points, normals, triangle_power, samples=samples,
                                                  seed=seed)
        known_share = np.bincount(group, known, patches) / per_patch
        for c in range(3):
            other[:, c] = np.bincount(group, surface[:, c], patches) / per_patch
    point_index, pixel_index, weight = sky_visibility(field.caster, points, normals, fine_width,
                                                      up_axis=distant.up_axis, coarse=True)
    patch_of_pair = group[point_index]
    seen_part = (weight * seen_fraction[pixel_index] / per_patch[patch_of_pair])[:, None] * seen_mean[pixel_index]
    for c in range(3):
        other[:, c] += np.bincount(patch_of_pair, seen_part[:, c], patches)
    unseen_weight = weight * (1.0 - seen_fraction[pixel_index]) / per_patch[patch_of_pair]
    corners = coarse_index.reshape(4, -1).T  # (pixels, 4): _bilinear_operator lists corner by corner
    corner_weights = interpolation.reshape(4, -1).T
    design = np.zeros((patches, cells))
    for corner in range(4):
        np.add.at(design, (patch_of_pair, corners[pixel_index, corner]),
                  unseen_weight * corner_weights[pixel_index, corner])
    # patches whose surface irradiance is mostly unknown would blame the sky for it: left out
    usable &= known_share >= SKY_FIT_MIN_KNOWN
    rows = np.flatnonzero(usable)
    scale = np.maximum(total[rows] @ luminance, 1e-12)
    design_w = design[rows] / scale[:, None]
    target_w = (total[rows] - other[rows]) / scale[:, None]  # the unseen sky's share, relative
    residual_nearest = float("nan")
    if rows.size:
        nearest, nearest_seen = filled_distant_map(distant, width=fine_width)
        nearest_unseen = np.where(nearest_seen.ravel()[:, None], 0.0, nearest.reshape(-1, 3))
        predicted = np.zeros((patches, 3))
        contribution = (unseen_weight[:, None] * nearest_unseen[pixel_index])
        for c in range(3):
            predicted[:, c] = np.bincount(patch_of_pair, contribution[:, c], patches)
        residual_nearest = float(np.sqrt(np.mean((((predicted[rows] / scale[:, None]) - target_w) @ luminance) ** 2)))

    # ---------------- solve: non-negative, smooth, anchored, shrunk ---------------------------
    # Only the cells that some observation sees, or that hold seen sky, and their neighbours are
    # unknowns of the least-squares problem (a few hundred of the grid's cells); the others follow
    # from the same penalties with no data (below).
    seen_by_data = np.sqrt(np.einsum("ij,ij->j", design_w, design_w))
    active = (seen_by_data > 1e-6 * max(float(seen_by_data.max(initial=0.0)), 1e-300)) | anchored
    touching = np.abs(difference[:, active]).sum(axis=1) > 0
    active |= np.abs(difference[touching]).sum(axis=0) > 0  # one ring of neighbours
    inner = (np.abs(difference[:, ~active]).sum(axis=1) == 0)  # differences between active cells
    smooth = difference[np.ix_(inner, active)]
    n_active = int(active.sum())
    regular = smooth.T @ smooth + np.diag(anchor_weight[active])
    a_all = design_w[:, active]
    anchor_term = anchor_weight[active, None] * anchor_value[active]
    data_scale = max(float(np.einsum("ij,ij->", a_all, a_all)) / max(n_active, 1), 1e-300)
    identity = np.eye(n_active)

    def penalty(weights: tuple[float, float]) -> np.ndarray:
        return data_scale * (weights[0] * regular + (weights[1] + 1e-9) * identity)

    def system(a, target, weights, column, anchor, source_ridge=0.0):
        """Normal equations of the penalised problem; ``column``: the compact source's (unpenalised
        but for ``source_ridge``)."""
        if column is None:
            return a.T @ a + penalty(weights), a.T @ target + data_scale * weights[0] * anchor
        full = np.column_stack([a, column])
        q, linear = full.T @ full, full.T @ target
        q[:n_active, :n_active] += penalty(weights)
        q[-1, -1] += 1e-9 * data_scale + source_ridge
        linear[:n_active] += data_scale * weights[0] * anchor
        return q, linear

    def design_with(a, column):
        return a if column is None else np.column_stack([a, column])

    candidates = [(smoothness, ridge) for smoothness in SKY_FIT_SMOOTHNESS for ridge in SKY_FIT_RIDGE]
    source_direction, source_irradiance, source_column = None, np.zeros(3), None
    if rows.size and np.any(a_all):
        # cross-validation on the luminance (one solve per fold and weight pair instead of three)
        groups = np.asarray(fold)[rows] if fold is not None else None
        if groups is None or np.unique(groups).size < 2:
            groups = np.arange(rows.size) % SKY_FIT_FOLDS
        target_y, anchor_y = target_w @ luminance, anchor_term @ luminance

        def cross_validation(weights, column):
            q, linear = system(a_all, target_y, weights, column, anchor_y)
            start = _nonnegative_solve(q, linear) > 0
            # a fold whose training rows barely see the source cannot set its amplitude: shrunk
            # (SKY_SOURCE_CV_RIDGE), it predicts the held-out rows as the grid alone would
            source_ridge = 0.0 if column is None else SKY_SOURCE_CV_RIDGE * float(column @ column)
            squared = 0.0
            for held_out in np.unique(groups):
                held = groups == held_out
                q, linear = system(a_all[~held], target_y[~held], weights,
                                   None if column is None else column[~held], anchor_y, source_ridge)
                x = _nonnegative_solve(q, linear, start)
                squared += float(np.sum((design_with(a_all[held], None if column is None else column[held]) @ x
                                         - target_y[held]) ** 2))
            return squared, start

        scored = [cross_validation(weights, None) for weights in candidates]
        best = int(np.argmin([error for error, _ in scored]))
        chosen, start = candidates[best], scored[best][1]
        if compact_source:
            # a compact source (the sun) the grid smears: its direction by a coarse-to-fine search,
            # kept where the held-out planes are predicted better, or no worse and the residual drops
            # enough or the source carries most of the light of the patches it lights
            fit_rows = _FitRows(field.caster, distant, points, normals, group, rows, per_patch, scale, point_index,
                                pixel_index, weight, seen_fraction, fine_width, a_all, target_y)
            search = _compact_source_search(
                fit_rows, lambda column: system(a_all, target_y, chosen, column, anchor_y), source_quadrature)
            if search is not None:
                direction, column, lit_share = search
                with_source = [cross_validation(weights, column) for weights in candidates]
                best_source = int(np.argmin([error for error, _ in with_source]))

                def fitted(weights, column, free):
                    """(squared residual, solution) of the whole data."""
                    q, linear = system(a_all, target_y, weights, column, anchor_y)
                    x = _nonnegative_solve(q, linear, free)
                    return float(np.sum((design_with(a_all, column) @ x - target_y) ** 2)), x

                # RMS of the relative residual without and with the source
                before = np.sqrt(fitted(chosen, None, start)[0] / rows.size)
                squared, solution = fitted(candidates[best_source], column, with_source[best_source][1])
                after = np.sqrt(squared / rows.size)
                # the share of the unseen light of the rows it lights that the source carries
                lit_rows = column > 0
                carried = float(np.sum(column[lit_rows]) * solution[-1] / max(np.sum(target_y[lit_rows]), 1e-300))
                if keep_compact_source(with_source[best_source][0] / max(scored[best][0], 1e-300), before, after,
                                       carried):
                    chosen, start = candidates[best_source], with_source[best_source][1]
                    source_direction, source_column = direction, column
        whole = np.ones(rows.size, dtype=bool)
        if source_column is not None:
            # rows the source lights in part hinge on where its patch's edge falls (0.2° of d moves
            # it 1.2 cm at 3.5 m; the sun's disk and glow soften it): left out of the final solve, where
            # over-predicted edge rows would hold E⊥ down.
            edge = (lit_share > SKY_SOURCE_EDGE) & (lit_share < 1.0 - SKY_SOURCE_EDGE)
            if np.any(~edge & (source_column > 0)):
                whole = ~edge
        q, linear = system(a_all[whole], target_w[whole], chosen, None if source_column is None
                           else source_column[whole], anchor_term)  # (active [+1], 3)
        solution = np.stack([_nonnegative_solve(q, linear[:, c], start) for c in range(3)], axis=1)
        residual = float(np.sqrt(np.mean(((design_with(a_all, source_column) @ solution - target_w) @ luminance) ** 2)))
        sky_active = solution[:n_active]
        if source_column is not None:
            source_irradiance = solution[n_active]
    elif n_active:  # nothing observed sees the unseen sky: the smooth continuation of the seen sky
        chosen, residual = (float("nan"), float("nan")), float("nan")
        sky_active = np.stack([_nonnegative_solve(regular + 1e-9 * identity, anchor_term[:, c])
                               for c in range(3)], axis=1)
    else:  # no sky at all (a closed room): no observation sees a distant direction, none was seen
        chosen, residual = (float("nan"), float("nan")), float("nan")
        sky_active = np.zeros((0, 3))
    # the cells no observation sees: the minimum of the same penalties with the active cells given
    # (with no ridge the harmonic extension, bounded by the active values; a ridge decays it to 0;
    # with no active cell, 0 everywhere)
    sky = np.zeros((cells, 3))
    sky[active] = sky_active
    if n_active and not active.all():
        laplacian = difference.T @ difference
        outside = ~active
        ridge = chosen[1] / chosen[0] if np.isfinite(chosen[0]) and chosen[0] > 0 else 0.0
        screened = laplacian[np.ix_(outside, outside)] + (ridge + 1e-9) * np.eye(int(outside.sum()))
        sky[outside] = np.linalg.solve(screened, -laplacian[np.ix_(outside, active)] @ sky_active)
        sky = np.maximum(sky, 0.0)

    # ---------------- the map on the probe's grid: seen pixels kept, the rest interpolated ------
    full_index, full_coarse, full_weight = _bilinear_operator(width, grid_width)
    fitted = np.zeros((width * height, 3))
    np.add.at(fitted, full_index, full_weight[:, None] * sky[full_coarse])
    result = np.where(distant.valid.reshape(-1, 1), distant.radiance.reshape(-1, 3), fitted)
    return SkyFit(result.reshape(height, width, 3).astype(np.float32), distant.valid.copy(), int(rows.size), chosen,
                  residual, residual_nearest, source_direction, np.asarray(source_irradiance, dtype=np.float64))

