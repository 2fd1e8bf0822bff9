"""The coherent albedo of a material cluster (paper sections 5.1 and 5.2.2), from per-view estimates.

Each input view I_i, lit by its probe LP_i, gives every triangle it shows an eq. 2 estimate
ρ_t = π L_t / E_t. This module decides which of those estimates the captured light explains
(:func:`explained_estimates`), which view each triangle is estimated from (:func:`choose_views`:
its illumination cluster, section 5.1), how much each estimate weighs (:func:`coherence_weights`:
the paper's w_t ∝ 1/d_t, made an inverse-variance weight with the share of guessed light), and the
cluster's robust weighted mean (:func:`coherent_albedo`). Pure numpy: arrays in, arrays out.
"""

from __future__ import annotations

import numpy as np

from usdrelight.io.color import REC709_LUMINANCE


def measured_light_share(extrapolated: np.ndarray) -> np.ndarray:
    """(n,) in (0, 1]: how far a triangle's own estimate is trusted in the renders, 1 / (1 + (x_t /
    x₀)²) -- the extrapolated-sky factor of the coherence weights (:func:`distance_weights`), x_t the share
    of its irradiance from sky its probe did not see."""
    share = np.clip(np.nan_to_num(extrapolated, nan=1.0), 0.0, 1.0) / EXTRAPOLATED_SHARE_SCALE
    return 1.0 / (1.0 + share**2)


def coherence_weights(weighting: str, distance: np.ndarray, extrapolated: np.ndarray,
                      variation: np.ndarray, group: np.ndarray | None = None,
                      pixels: np.ndarray | None = None) -> np.ndarray:
    """Per-unit (triangle or patch) weights of the coherent estimate (section 5.2.2) for one of
    WEIGHTINGS.

    ``distance``: the paper's w_t ∝ 1/d_t times the extrapolated-sky factor (:func:`distance_weights`),
    times the unit's usable ``pixels`` in the view it is estimated from when given (weights per
    surface shown, not per triangle: a surface tessellated finer does not weigh more), each
    illumination cluster's total then set by :func:`illumination_cluster_weights` (``group``:
    the index of the view each unit was estimated from, -1 for none); ``distance+variance``:
    also 1/(1 + cv_t²), cv_t the triangle's relative radiance variation (the paper: "the per
    triangle BRDF estimate is less accurate for triangles with a large texture variance");
    ``equal``: 1 (the plain mean, the baseline).
    """
    if weighting == "equal":
        return np.ones(len(distance))
    weights = distance_weights(distance, extrapolated)
    if pixels is not None:
        weights = weights * np.maximum(np.nan_to_num(np.asarray(pixels, dtype=np.float64)), 1.0)
    if weighting == "distance+variance":
        spread = np.clip(np.nan_to_num(variation, nan=0.0, posinf=1e3), 0.0, 1e3)
        weights = weights / (1.0 + spread**2)
    if group is not None:
        weights = illumination_cluster_weights(weights, distance, extrapolated, group, pixels)
    return weights


#: x₀ of the extrapolated-sky factor 1 / (1 + (x / x₀)²) (:func:`distance_weights`,
#: :func:`illumination_cluster_weights`, :func:`measured_light_share`).
EXTRAPOLATED_SHARE_SCALE = 0.1  # tuned on the committed sample, not yet re-chosen across the family (docs/limits.md)


def distance_weights(distance: np.ndarray, extrapolated: np.ndarray) -> np.ndarray:
    """Per-triangle coherence weights: the paper's w_t ∝ 1/d_t (section 5.2.2), times 1 / (1 + (x_t /
    x₀)²) (:func:`measured_light_share`), where x_t is the share of the triangle's irradiance that
    comes from sky directions its probe did not see (extrapolated, nearest-seen): the estimate is
    only as good as the light it was computed from. An inverse-variance weight: the estimate's
    relative error variance is σ² + (x_t σ_sky)², and the extrapolated sky is far less certain than
    the rest (sky_fit.SkyFit.residual_nearest says how far off), so x₀ = σ /
    σ_sky = :data:`EXTRAPOLATED_SHARE_SCALE`.
    """
    inverse_distance = 1.0 / np.maximum(np.nan_to_num(distance, nan=np.inf), 1e-6)
    return inverse_distance * measured_light_share(extrapolated) + 1e-12


def illumination_cluster_weights(weights: np.ndarray, distance: np.ndarray, extrapolated: np.ndarray,
                                 group: np.ndarray, pixels: np.ndarray | None = None) -> np.ndarray:
    """``weights`` rescaled so that the units of each illumination cluster v (section 5.1: a
    material's triangles or patches estimated from the same view) weigh, together,

        W_v = mean_v(1/d_t) / (1/n_v + (x̄_v / x₀)²),    x̄_v = Σ_v w_t x_t / Σ_v w_t,

    the inverse variance of the cluster's mean when each unit has an independent error σ and
    all share one of x̄_v σ_sky: the guessed sky of a view is *one* guess, and its error does not
    average out over that view's units. With ``pixels`` (each unit's usable pixels), n_v counts
    footprint patches, Σ_v pixels / :data:`INDEPENDENT_PIXELS`, and the mean of 1/d is over
    pixels: what a surface shows, whatever its tessellation (n_v as a count of triangles let a
    view whose surfaces were split finer outweigh the others). Per-triangle inverse variances alone let a view's many
    triangles outvote a few well-lit ones. Triangles with ``group`` < 0 keep
    their weight.
    """
    weights = weights.copy()
    inverse_distance = 1.0 / np.maximum(np.nan_to_num(distance, nan=np.inf), 1e-6)
    share = np.clip(np.nan_to_num(extrapolated, nan=1.0), 0.0, 1.0)
    area = None if pixels is None else np.maximum(np.nan_to_num(np.asarray(pixels, dtype=np.float64)), 1.0)
    for view in np.unique(group[group >= 0]):
        members = group == view
        total = weights[members].sum()
        mean_share = float(np.sum(weights[members] * share[members]) / total)
        if area is None:
            units, mean_inverse = float(members.sum()), inverse_distance[members].mean()
        else:
            units = float(area[members].sum()) / INDEPENDENT_PIXELS
            mean_inverse = float(np.sum(area[members] * inverse_distance[members]) / area[members].sum())
        cluster_weight = mean_inverse / (1.0 / units + (mean_share / EXTRAPOLATED_SHARE_SCALE) ** 2)
        weights[members] *= cluster_weight / total
    return weights


#: Pixels of one independent eq. 2 measurement in :func:`illumination_cluster_weights`: a footprint
#: patch (patches.PATCH_PIXEL_FACTOR x the default min_pixels), the unit a scan's surfaces are
#: estimated in.
INDEPENDENT_PIXELS = 16.0  # derived (2 x 8 pixels), not tuned; checked on 2 captures only, not across the family


#: Triangles whose estimate lies further than this many robust standard deviations (1.4826 MAD)
#: from the cluster's weighted median are left out of the coherent estimate.
OUTLIER_SIGMAS = 3.0  # a 3 σ test on a measured σ, not tuned


def weighted_median(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Per column weighted median of (n, c) values."""
    order = np.argsort(values, axis=0)
    sorted_values = np.take_along_axis(values, order, axis=0)
    cumulative = np.cumsum(weights[order], axis=0)
    index = np.argmax(cumulative >= 0.5 * cumulative[-1], axis=0)
    return sorted_values[index, np.arange(values.shape[1])]


def coherent_albedo(albedo: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Coherent cluster albedo (section 5.2.2): Σ w_t ρ_t / Σ w_t over the triangles that agree.

    The paper's weighted mean, made robust: a triangle lit by something its probe did not see (a
    sun patch the sphere was not in) has an impossible estimate; one far from the cluster's
    weighted median (OUTLIER_SIGMAS robust sigmas, any channel) is left out.
    returns : albedo (3,), kept (n,) bool
    """
    median = weighted_median(albedo, weights)
    spread = 1.4826 * weighted_median(np.abs(albedo - median), weights)
    spread = np.maximum(spread, 0.01 * np.abs(median) + 1e-6)
    kept = np.all(np.abs(albedo - median) <= OUTLIER_SIGMAS * spread, axis=1)
    if kept.sum() == 0:
        kept[:] = True
    # a passive surface reflects at most what it receives: the mean of explained estimates can
    # still exceed 1 by their noise (a white surface), never by more (explained_estimates)
    value = (weights[kept, None] * albedo[kept]).sum(axis=0) / weights[kept].sum()
    return np.clip(value, 0.0, 1.0), kept


#: Robust standard deviation (1.4826 MAD) of one eq. 2 estimate's log below which estimates are not
#: told apart: the floor of :func:`explained_estimates`' tolerance, and its value where too few
#: triangles are seen twice to measure it (eq. 2's hemisphere sampling alone is a few % per triangle).
MIN_LOG_SPREAD = 0.02  # eq. 2's Monte Carlo error floor, not tuned


#: Pairs of estimates needed to measure that spread from the capture itself.
MIN_SPREAD_PAIRS = 8  # a minimum sample for a spread, not tuned


def explained_estimates(estimates: np.ndarray, candidates: np.ndarray,
                        extrapolated: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Which views' eq. 2 estimates a triangle's captured light explains.

    Light the capture never measured (a sun patch the probe did not see, a lamp it did not
    resolve) adds to a triangle's radiance L_r and not to the irradiance E gathered from the probe
    and the view, so it can only make eq. 2's ρ = π L_r / E too *high*. Both tests are on the log
    of the estimate, whose error is relative, with the error model of the coherence weights
    (:func:`distance_weights`): σ_vt = σ √(1 + (x_vt / x₀)²), x_vt the share of the triangle's light that
    view v's probe did not see (guessed):

    * across views: a triangle has one albedo; view v's estimate is unexplained when it lies more
      than :data:`OUTLIER_SIGMAS` · √(σ_vt² + σ_wt²) above another view w's;
    * the physical bound: an albedo above 1 in any channel by more than :data:`OUTLIER_SIGMAS` σ_vt
      is impossible for a passive surface.

    σ is measured from the capture: for every pair of views, the log ratios of their estimates of
    the triangles both show, less the pair's median (a whole lighting may be off: a lamp its probe
    did not resolve shifts every estimate of that view), pooled, 1.4826 × their median absolute
    value / √2 -- at least :data:`MIN_LOG_SPREAD`.

    estimates : (V, T, 3) eq. 2 albedo per view and triangle (NaN: none)
    candidates : (V, T) bool, the views that show each triangle with enough usable pixels
    extrapolated : (V, T) guessed share x_vt (default 0)
    returns : explained (V, T) bool (a candidate with a finite estimate that passes both tests), and σ
    """
    estimates = np.asarray(estimates, dtype=np.float64)
    views = estimates.shape[0]
    finite = candidates & np.all(np.isfinite(estimates), axis=2) & np.all(estimates > 0, axis=2)
    log_luminance = np.log(np.where(finite, estimates @ REC709_LUMINANCE, 1.0))
    deviations = []
    for v in range(views):
        for w in range(v + 1, views):
            both = finite[v] & finite[w]
            if both.sum() >= 2:
                ratio = log_luminance[v, both] - log_luminance[w, both]
                deviations.append(np.abs(ratio - np.median(ratio)))
    deviations = np.concatenate(deviations) if deviations else np.zeros(0)
    sigma = MIN_LOG_SPREAD
    if deviations.size >= MIN_SPREAD_PAIRS:
        sigma = max(MIN_LOG_SPREAD, 1.4826 * float(np.median(deviations)) / np.sqrt(2.0))
    guessed = np.zeros(finite.shape) if extrapolated is None else np.clip(
        np.nan_to_num(np.asarray(extrapolated, dtype=np.float64), nan=1.0), 0.0, 1.0)
    variance = sigma**2 * (1.0 + (guessed / EXTRAPOLATED_SHARE_SCALE) ** 2)  # (V, T)
    consistent = finite.copy()
    for w in range(views):
        excess = log_luminance - log_luminance[w][None]
        too_high = finite & finite[w][None] & (excess > OUTLIER_SIGMAS * np.sqrt(variance + variance[w][None]))
        consistent &= ~too_high
    with np.errstate(divide="ignore"):
        brightest = np.log(np.where(finite[..., None], estimates, 1.0)).max(axis=2)
    possible = brightest <= OUTLIER_SIGMAS * np.sqrt(variance)
    return finite & consistent & possible, float(sigma)


def choose_views(counts: np.ndarray, extrapolated: np.ndarray, explained: np.ndarray) -> np.ndarray:
    """(T,) index of the view each triangle is estimated from, -1 for none (section 5.1: the input
    view I_i, and so the probe LP_i, of its illumination cluster).

    Among the views whose estimate is explained (:func:`explained_estimates`), the one that shows the
    triangle with the most usable pixels; between views that show it equally (one camera for every
    condition, as a locked-off set is shot), the one whose light was least guessed (the smallest
    share of extrapolated sky).

    counts : (V, T) usable pixels; extrapolated : (V, T) share of the irradiance from sky the probe
    did not see; explained : (V, T) bool
    """
    counts = np.where(explained, np.asarray(counts, dtype=np.float64), -np.inf)
    most = counts.max(axis=0)
    tied = explained & (counts == most[None])
    guessed = np.where(tied, np.nan_to_num(np.asarray(extrapolated, dtype=np.float64), nan=1.0), np.inf)
    best = np.argmin(guessed, axis=0)
    return np.where(explained.any(axis=0), best, -1)

