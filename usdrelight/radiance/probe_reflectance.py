"""The reflectance of a real lightprobe: a conductor's Fresnel curve, and its fit to the capture.

A lightprobe is a chrome or steel ball, not an ideal mirror. Its reflectance depends on the angle
of incidence θ_i between the probe camera's ray and the sphere's normal at the reflection point:
about 0.55-0.65 at normal incidence for chromium and steel, rising to 1 at grazing incidence
(θ_i -> 90°, the sphere's rim). The paper (section 4.3, "L(p) = photo(q) / ρ_sphere") divides by a
constant; a probe photographed with a constant of 1 makes every radiance, and every albedo divided
by it, too dark (the albedos clamp at 1).

Model (exact, unpolarised, from air onto a conductor of complex index of refraction n = η + iκ)::

    c = cos θ_i,  w = sqrt(n² − sin² θ_i)            (principal branch: Re w ≥ 0)
    r_s = (c − w) / (c + w),   r_p = (n² c − w) / (n² c + w)
    F(θ_i) = (|r_s|² + |r_p|²) / 2

per colour channel (:func:`conductor_fresnel`). F(0) = ((η − 1)² + κ²) / ((η + 1)² + κ²), F(90°) = 1.

Parametrisation of the fit: below the rim many (η, κ) pairs give nearly the same curve, so η and
κ are not fitted directly but through Gulbrandsen's reflectivity r = F(0) and edge tint g, both in
[0, 1] (O. Gulbrandsen, "Artist Friendly Metallic Fresnel", JCGT 3(4), 2014;
:func:`gulbrandsen_ior`): a one-to-one, well-scaled map onto the conductors with
η ≥ (1 − r) / (1 + r) (chromium, steel, tungsten, aluminium, silver), whose curve is still the
exact formula above. r is what the data fix; g shapes the rise towards the rim, which few usable
samples reach (a probe pixel there spans a long strip of the scene and mixes surfaces).

Measurement (:func:`ratio_bins`, :func:`fit_conductor_fresnel`): a diffuse surface point seen by
both the probe and the input view of the same lighting has one radiance L; the probe pixel reads
F(θ_i) L and the view reads L, so their ratio is F(θ_i) per channel. The ratios are grouped in
bins of θ_i (:data:`BIN_DEGREES`); in each bin, samples whose log ratio lies more than
:data:`OUTLIER_MADS` robust deviations from the bin's median are left out (specular highlights,
surfaces that are not diffuse, misregistered edges), and the bin's ratio is Σ probe / Σ view over
the rest (a ratio of sums: the mean of per-sample ratios is biased up by the view's noise, E[1/L̂] >
1/L). The curve is then fitted to the bins' ratios by robust (soft-L1) least squares, each residual
divided by its bin's standard error (:func:`fit_conductor_fresnel`).

Limits (what happens):

* Fewer than :data:`MIN_FIT_BINS` bins with at least :data:`MIN_BIN_SAMPLES` samples, or fewer
  than :data:`MIN_FIT_SAMPLES` samples in all: no fit (:func:`fit_conductor_fresnel` returns
  None); the radiance stage then uses the fit pooled over the other capture probes, else assumes
  1 and warns.
* Angles outside the measured range are extrapolated by the model; the rim (above ~80°) is set by
  g, which is weakly constrained when few bins lie above ~60°.
* The ratio absorbs everything that differs between the probe photo and the view in the same
  way at every angle: an exposure not authored on either, a white-balance difference. That is
  what has to be divided out of the probe for its radiance to match the view's.
* Surfaces that are not diffuse bias the ratio (radiance then depends on the direction it is seen
  from); the outlier rejection removes isolated ones, not a whole glossy set.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from usdrelight.optics.camera import Intrinsics, pixel_rays_world
from usdrelight.optics.mirror_sphere import intersect_sphere

#: Width of one incidence-angle bin, degrees: narrow enough that F varies by < 0.01 across a bin
#: below 70° for chromium and steel, wide enough to hold tens of samples on a small probe.
BIN_DEGREES = 2.5
#: A bin needs this many samples to enter the fit (its median and spread must be meaningful).
MIN_BIN_SAMPLES = 8
#: A fit needs this many bins: two parameters per channel and a check of the curve's shape.
MIN_FIT_BINS = 4
#: A fit needs this many samples in all (per channel, after the outlier rejection).
MIN_FIT_SAMPLES = 60
#: Samples farther than this many robust standard deviations (1.4826 MAD) from their bin's median
#: log ratio are outliers: 3 keeps 99.7 % of Gaussian noise.
OUTLIER_MADS = 3.0
#: Relative floor of a bin's standard error: keeps a bin of near-identical samples (a flat, clean
#: wall) from outweighing all others; 0.5 % is below the fit's target accuracy.
MIN_RELATIVE_ERROR = 0.005
#: Soft-L1 scale of the robust loss, in standard errors: residuals beyond 2 σ weigh linearly.
ROBUST_SCALE = 2.0
#: Bounds of the fitted reflectivity r = F(0): every real conductor and dielectric lies inside; the
#: open ends keep Gulbrandsen's map finite (r = 1 gives κ = ∞).
REFLECTIVITY_BOUNDS = (0.01, 0.99)
#: The global search's grid over (r, g): steps of 0.01 in r and 0.02 in g, finer than the basin of
#: any minimum the polish then finds.
FIT_GRID = (99, 51)
#: Levenberg-Marquardt polish steps after the grid (the 2-parameter problem converges in < 10).
FIT_ITERATIONS = 25
#: Central-difference step of the polish's Jacobian, in r and g (both dimensionless in [0, 1]).
FIT_DIFFERENCE_STEP = 1e-5
#: Samples darker than this fraction of the median view radiance are black: their ratio is noise.
BLACK_FRACTION = 0.02


@dataclass
class AngleBins:
    """Probe / view ratios binned by incidence angle, per channel.

    angle_degrees : (m,) float64, the bins' mean incidence angle θ_i
    ratio : (m, 3) float64, Σ probe / Σ view over each bin's inliers (NaN where the bin is too small)
    standard_error : (m, 3) float64, the ratio's standard error (NaN where too small)
    count : (m, 3) int64, inliers per bin and channel
    """

    angle_degrees: np.ndarray
    ratio: np.ndarray
    standard_error: np.ndarray
    count: np.ndarray

    def usable(self) -> np.ndarray:
        """(m, 3) bool: bins that enter the fit."""
        return (self.count >= MIN_BIN_SAMPLES) & np.isfinite(self.ratio) & np.isfinite(self.standard_error)


@dataclass
class FresnelFit:
    """A fitted conductor Fresnel curve, per channel (R, G, B).

    eta, kappa : (3,) float64, complex index of refraction η + iκ
    reflectivity, edge_tint : (3,) float64, Gulbrandsen's r = F(0) and g
    rms : (3,) float64, RMS of the fit's residuals in standard errors (≈ 1 when the model explains
        the bins within their noise)
    sample_count : int, samples in the fit's bins (the smallest over channels)
    angle_range_degrees : (2,) float64, the smallest and largest mean angle of the fitted bins
    bins : the :class:`AngleBins` it was fitted to
    """

    eta: np.ndarray
    kappa: np.ndarray
    reflectivity: np.ndarray
    edge_tint: np.ndarray
    rms: np.ndarray
    sample_count: int
    angle_range_degrees: np.ndarray
    bins: AngleBins

    def reflectance(self, cos_incidence: np.ndarray) -> np.ndarray:
        """(..., 3) float64: F(θ_i) per channel at ``cos_incidence`` (...) = cos θ_i."""
        return conductor_fresnel(cos_incidence, self.eta, self.kappa)


# ------------------------------------------------------------------------------------------------
# the model
# ------------------------------------------------------------------------------------------------

def conductor_fresnel(cos_incidence: np.ndarray, eta: np.ndarray, kappa: np.ndarray) -> np.ndarray:
    """Unpolarised Fresnel reflectance from air onto a conductor of index η + iκ (module docstring).

    cos_incidence : (...) float, cos θ_i, clipped to [0, 1]
    eta, kappa : float or (c,) float, per channel, η > 0, κ ≥ 0
    returns : (..., c) float64 in [0, 1] (a scalar η, κ gives c = 1); 1 where cos θ_i = 0
    """
    c = np.asarray(cos_incidence, dtype=np.float64)[..., None]
    return _fresnel(c, np.atleast_1d(np.asarray(eta, dtype=np.float64)), np.atleast_1d(np.asarray(kappa, dtype=np.float64)))


def _fresnel(cos_incidence: np.ndarray, eta: np.ndarray, kappa: np.ndarray) -> np.ndarray:
    """:func:`conductor_fresnel` elementwise: the three arrays broadcast together."""
    c = np.clip(cos_incidence, 0.0, 1.0)
    n2 = (eta + 1j * kappa) ** 2
    w = np.sqrt(n2 - (1.0 - c * c))  # numpy's principal branch has Re w >= 0: the transmitted wave decays
    r_s = (c - w) / (c + w)
    r_p = (n2 * c - w) / (n2 * c + w)
    return 0.5 * (np.abs(r_s) ** 2 + np.abs(r_p) ** 2)


def gulbrandsen_ior(reflectivity: np.ndarray, edge_tint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gulbrandsen's (r, g) -> (η, κ) (JCGT 3(4), 2014, eqs. 4-5): F(0) of η + iκ is exactly r.

    n_min = (1 − r) / (1 + r),  n_max = (1 + √r) / (1 − √r),  η = g n_min + (1 − g) n_max,
    κ = sqrt((r (η + 1)² − (η − 1)²) / (1 − r)).
    reflectivity : (...) float in (0, 1); edge_tint : (...) float in [0, 1]
    returns : eta, kappa, (...) float64
    """
    r = np.asarray(reflectivity, dtype=np.float64)
    g = np.asarray(edge_tint, dtype=np.float64)
    root = np.sqrt(r)
    eta = g * (1.0 - r) / (1.0 + r) + (1.0 - g) * (1.0 + root) / (1.0 - root)
    kappa = np.sqrt(np.maximum(r * (eta + 1.0) ** 2 - (eta - 1.0) ** 2, 0.0) / (1.0 - r))
    return eta, kappa


def gulbrandsen_parameters(eta: np.ndarray, kappa: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of :func:`gulbrandsen_ior`: (η, κ) -> (r, g), r = F(0).

    eta, kappa : (...) float; returns : reflectivity, edge_tint (...) float64 (g lies outside [0, 1]
    for conductors Gulbrandsen's map does not reach: η below (1 − r) / (1 + r))
    """
    eta = np.asarray(eta, dtype=np.float64)
    kappa = np.asarray(kappa, dtype=np.float64)
    r = ((eta - 1.0) ** 2 + kappa ** 2) / ((eta + 1.0) ** 2 + kappa ** 2)
    root = np.sqrt(r)
    n_min, n_max = (1.0 - r) / (1.0 + r), (1.0 + root) / (1.0 - root)
    return r, (n_max - eta) / (n_max - n_min)


# ------------------------------------------------------------------------------------------------
# incidence angles
# ------------------------------------------------------------------------------------------------

def incidence_cosines(points_on_sphere: np.ndarray, camera_center: np.ndarray, sphere_center: np.ndarray
                      ) -> np.ndarray:
    """cos θ_i = n · (C − x) / |C − x| at reflection points x on the sphere, n = (x − S) / |x − S|.

    points_on_sphere : (n, 3) float, world units; camera_center, sphere_center : (3,) world units
    returns : (n,) float64 in [-1, 1] (NaN where x is NaN)
    """
    x = np.asarray(points_on_sphere, dtype=np.float64)
    normal = x - np.asarray(sphere_center, dtype=np.float64)
    to_camera = np.asarray(camera_center, dtype=np.float64) - x
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.einsum("ij,ij->i", normal, to_camera) / (np.linalg.norm(normal, axis=1)
                                                           * np.linalg.norm(to_camera, axis=1))


def incidence_cosine_image(intrinsics: Intrinsics, camera_rotation: np.ndarray, camera_center: np.ndarray,
                           sphere_center: np.ndarray, sphere_radius: float) -> np.ndarray:
    """cos θ_i of every probe pixel's centre ray, by exact ray-sphere intersection from the camera.

    The ray d through the pixel centre first hits the sphere at q = C + t d; θ_i is the angle
    between −d and the outward normal (q − S) / R there: cos θ_i = −d · (q − S) / R.
    intrinsics : the probe photo's (width × height pixels); camera_rotation : (3, 3) world-from-camera;
    camera_center, sphere_center : (3,) world units; sphere_radius : world units
    returns : (H, W) float64 in [0, 1], NaN where the pixel's ray misses the sphere
    """
    height, width = intrinsics.height, intrinsics.width
    ys, xs = np.mgrid[0:height, 0:width]
    pixels = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], axis=1).astype(np.float64)
    origins, directions = pixel_rays_world(pixels, intrinsics, camera_rotation, camera_center)
    t, hit = intersect_sphere(origins, directions, sphere_center, sphere_radius)
    normals = (origins + t[:, None] * directions - np.asarray(sphere_center, dtype=np.float64)) / float(sphere_radius)
    cosine = np.clip(-np.einsum("ij,ij->i", directions, normals), 0.0, 1.0)
    return np.where(hit, cosine, np.nan).reshape(height, width)


def divide_reflectance(radiance: np.ndarray, cos_image: np.ndarray, fit: FresnelFit) -> np.ndarray:
    """A probe photo's radiance (H, W, 3) divided by F(θ_i) of each pixel (cos_image (H, W)).

    Pixels off the sphere (NaN cosine) are left as they are (F = 1 at the rim: continuous there;
    they are never read as the sphere's reflection). returns (H, W, 3) float32
    """
    on = np.isfinite(cos_image)
    factor = np.ones(radiance.shape, dtype=np.float64)
    factor[on] = fit.reflectance(cos_image[on])
    return (np.asarray(radiance, dtype=np.float64) / factor).astype(np.float32)


# ------------------------------------------------------------------------------------------------
# the measurement and the fit
# ------------------------------------------------------------------------------------------------

def usable_samples(probe_radiance: np.ndarray, view_radiance: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(n,) bool: samples with a finite, not-black radiance in both photos (all channels):
    ``valid`` (n,) and each radiance (n, 3) above :data:`BLACK_FRACTION` of its photo's median over
    the valid samples, per channel."""
    probe_radiance = np.asarray(probe_radiance, dtype=np.float64)
    view_radiance = np.asarray(view_radiance, dtype=np.float64)
    finite = valid & np.all(np.isfinite(probe_radiance), axis=1) & np.all(np.isfinite(view_radiance), axis=1)
    if not finite.any():
        return finite
    view_floor = BLACK_FRACTION * np.median(view_radiance[finite], axis=0)
    probe_floor = BLACK_FRACTION * np.median(probe_radiance[finite], axis=0)
    return finite & np.all(view_radiance > view_floor, axis=1) & np.all(probe_radiance > probe_floor, axis=1)


def ratio_bins(cos_incidence: np.ndarray, probe_radiance: np.ndarray, view_radiance: np.ndarray) -> AngleBins:
    """Bin probe / view ratios by incidence angle, rejecting outliers within each bin (module docstring).

    cos_incidence : (n,) float, cos θ_i of each sample's reflection point
    probe_radiance : (n, 3) float, the raw probe photo at the sample (not divided by anything)
    view_radiance : (n, 3) float, the input view at the same scene point (exposure applied)
    Samples must already be usable (:func:`usable_samples`).
    returns : :class:`AngleBins` over [0°, 90°] in steps of :data:`BIN_DEGREES`
    """
    angle = np.degrees(np.arccos(np.clip(np.asarray(cos_incidence, dtype=np.float64), 0.0, 1.0)))
    edges = np.arange(0.0, 90.0 + BIN_DEGREES, BIN_DEGREES)
    m = len(edges) - 1
    bin_of = np.clip(np.digitize(angle, edges) - 1, 0, m - 1)
    probe = np.asarray(probe_radiance, dtype=np.float64)
    view = np.asarray(view_radiance, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        log_ratio = np.log(probe / view)
    ratio = np.full((m, 3), np.nan)
    error = np.full((m, 3), np.nan)
    count = np.zeros((m, 3), dtype=np.int64)
    angle_sum = np.zeros(m)
    angle_count = np.zeros(m)
    for c in range(3):  # per channel (three vectorised passes)
        median = _group_median(log_ratio[:, c], bin_of, m)
        spread = 1.4826 * _group_median(np.abs(log_ratio[:, c] - median[bin_of]), bin_of, m)
        keep = np.abs(log_ratio[:, c] - median[bin_of]) <= OUTLIER_MADS * np.maximum(spread[bin_of], 1e-6)
        count[:, c] = np.bincount(bin_of[keep], minlength=m)
        probe_sum = np.bincount(bin_of[keep], probe[keep, c], minlength=m)
        view_sum = np.bincount(bin_of[keep], view[keep, c], minlength=m)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio_c = probe_sum / view_sum
            # the ratio of sums' standard error: residuals p − R v about it, scaled by Σ v
            residual = probe[keep, c] - ratio_c[bin_of[keep]] * view[keep, c]
            variance = np.bincount(bin_of[keep], residual ** 2, minlength=m) / np.maximum(count[:, c] - 1, 1)
            error_c = np.sqrt(variance * count[:, c]) / view_sum
        big = count[:, c] >= MIN_BIN_SAMPLES
        ratio[big, c] = ratio_c[big]
        error[big, c] = np.maximum(error_c[big], MIN_RELATIVE_ERROR * ratio_c[big])
        angle_sum += np.bincount(bin_of[keep], angle[keep], minlength=m)
        angle_count += count[:, c]
    with np.errstate(divide="ignore", invalid="ignore"):
        centres = np.where(angle_count > 0, angle_sum / angle_count, 0.5 * (edges[:-1] + edges[1:]))
    return AngleBins(centres, ratio, error, count)


def _group_median(values: np.ndarray, group: np.ndarray, count: int) -> np.ndarray:
    """(count,) the median of ``values`` (n,) within each ``group`` (n,) int in [0, count) (NaN when empty)."""
    order = np.lexsort((values, group))
    sizes = np.bincount(group, minlength=count)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    result = np.full(count, np.nan)
    present = sizes > 0
    sorted_values = values[order]
    low = sorted_values[starts[present] + (sizes[present] - 1) // 2]
    high = sorted_values[starts[present] + sizes[present] // 2]
    result[present] = 0.5 * (low + high)
    return result


def fit_conductor_fresnel(bins: AngleBins) -> FresnelFit | None:
    """Fit a conductor Fresnel curve per channel to binned ratios (module docstring).

    Robust least squares on the residuals (F(θ_b; r, g) − R_b) / σ_b with the soft-L1 loss
    ρ(z) = 2 s² (sqrt(1 + (z / s)²) − 1), s = :data:`ROBUST_SCALE`: a global grid search over the
    bounded (r, g) square (:data:`FIT_GRID`) finds the basin, then iteratively reweighted
    Levenberg-Marquardt steps (weights 1 / sqrt(1 + (z / s)²), the loss's IRLS weights) polish it
    within the bounds. (scipy.optimize.least_squares would do the same; scipy is not a dependency.)
    bins : :class:`AngleBins` (:func:`ratio_bins`; several probes' samples may be pooled before binning)
    returns : :class:`FresnelFit`, or None when a channel has fewer than :data:`MIN_FIT_BINS` usable
        bins or :data:`MIN_FIT_SAMPLES` samples (too few to fit two parameters and check them)
    """
    usable = bins.usable()
    counts = np.where(usable, bins.count, 0).sum(axis=0)
    if np.any(usable.sum(axis=0) < MIN_FIT_BINS) or np.any(counts < MIN_FIT_SAMPLES):
        return None
    cosine = np.cos(np.radians(bins.angle_degrees))
    target = np.where(usable, bins.ratio, 0.0)  # (m, 3)
    inverse_sigma = np.where(usable, 1.0 / np.where(usable, bins.standard_error, 1.0), 0.0)  # 0: not in the fit

    def residuals(r: np.ndarray, g: np.ndarray) -> np.ndarray:
        """(k, m, 3) for parameters (k, 3)."""
        eta, kappa = gulbrandsen_ior(r, g)  # (k, 3)
        curve = _fresnel(cosine[None, :, None], eta[:, None, :], kappa[:, None, :])  # (k, m, 3)
        return (curve - target) * inverse_sigma

    def cost(z: np.ndarray) -> np.ndarray:
        return (2.0 * ROBUST_SCALE ** 2 * (np.sqrt(1.0 + (z / ROBUST_SCALE) ** 2) - 1.0)).sum(axis=-2)

    # global search: every grid point for all three channels at once
    grid_r = np.linspace(*REFLECTIVITY_BOUNDS, FIT_GRID[0])
    grid_g = np.linspace(0.0, 1.0, FIT_GRID[1])
    r_all, g_all = (a.ravel() for a in np.meshgrid(grid_r, grid_g, indexing="ij"))
    grid_cost = cost(residuals(np.repeat(r_all[:, None], 3, 1), np.repeat(g_all[:, None], 3, 1)))  # (k, 3)
    best = np.argmin(grid_cost, axis=0)
    parameters = np.stack([r_all[best], g_all[best]], axis=1)  # (3 channels, 2)
    low = np.array([REFLECTIVITY_BOUNDS[0], 0.0])
    high = np.array([REFLECTIVITY_BOUNDS[1], 1.0])
    damping = np.full(3, 1e-3)
    current = cost(residuals(parameters[None, :, 0], parameters[None, :, 1]))[0]
    for _ in range(FIT_ITERATIONS):
        z = residuals(parameters[None, :, 0], parameters[None, :, 1])[0]  # (m, 3)
        weight = 1.0 / np.sqrt(1.0 + (z / ROBUST_SCALE) ** 2)
        # central differences, clipped inside the bounds: J (m, 3 channels, 2 parameters)
        jacobian = np.empty(z.shape + (2,))
        for p in range(2):
            step = np.zeros(2)
            step[p] = FIT_DIFFERENCE_STEP
            plus, minus = np.minimum(parameters + step, high), np.maximum(parameters - step, low)
            jacobian[..., p] = (residuals(plus[None, :, 0], plus[None, :, 1])[0]
                                - residuals(minus[None, :, 0], minus[None, :, 1])[0]) / (plus[:, p] - minus[:, p])
        normal = np.einsum("mc,mcp,mcq->cpq", weight, jacobian, jacobian)
        gradient = np.einsum("mc,mcp,mc->cp", weight, jacobian, z)
        scaled = normal + damping[:, None, None] * np.diagonal(normal, axis1=1, axis2=2)[..., None] * np.eye(2)
        step = -np.linalg.solve(scaled + 1e-12 * np.eye(2), gradient[..., None])[..., 0]
        trial = np.clip(parameters + step, low, high)
        trial_cost = cost(residuals(trial[None, :, 0], trial[None, :, 1]))[0]
        better = trial_cost < current
        parameters[better] = trial[better]
        current = np.where(better, trial_cost, current)
        damping = np.where(better, damping / 3.0, damping * 4.0)
    reflectivity, edge_tint = parameters[:, 0], parameters[:, 1]
    final = residuals(reflectivity[None], edge_tint[None])[0]
    rms = np.sqrt((final ** 2).sum(axis=0) / usable.sum(axis=0))
    eta, kappa = gulbrandsen_ior(reflectivity, edge_tint)
    fitted = bins.angle_degrees[np.any(usable, axis=1)]
    return FresnelFit(eta=eta, kappa=kappa, reflectivity=reflectivity, edge_tint=edge_tint, rms=rms,
                      sample_count=int(counts.min()), angle_range_degrees=np.array([fitted.min(), fitted.max()]),
                      bins=bins)


#: Two fitted curves are taken for the same ball when they agree within this (max over channels and
#: over 0° to :data:`AGREEMENT_MAX_DEGREES`): above the combined estimation noise of two small, noisy
#: probes, below the gap between a chromium and a steel ball (0.1-0.25 in some channel). Not yet
#: checked across the capture family.
SAME_BALL_TOLERANCE = 0.08
#: Curves are compared up to this incidence angle (degrees): the range every probe measures well;
#: beyond it each fit is mostly the model's extrapolation towards 1 at the rim.
AGREEMENT_MAX_DEGREES = 70.0


def largest_agreeing_group(fits: list[FresnelFit], weights: np.ndarray | None = None, *,
                           tolerance: float = SAME_BALL_TOLERANCE) -> np.ndarray:
    """The fits that describe one ball: the largest set agreeing with one of them.

    For each fit i, the fits whose curves lie within ``tolerance`` of i's over 0° to
    :data:`AGREEMENT_MAX_DEGREES` (max over channels; i included); the largest such set wins, ties
    broken by the total of ``weights`` (e.g. sample counts; default 1 each). Several balls in one
    capture (a chromium and a steel probe) give several sets: the majority is returned. With two
    disagreeing fits the heavier one alone wins.
    fits : p fitted curves; weights : (p,) float or None
    returns : (k,) int64 sorted indices into ``fits`` (empty when ``fits`` is)
    """
    if not fits:
        return np.zeros(0, dtype=np.int64)
    cosine = np.cos(np.radians(np.linspace(0.0, AGREEMENT_MAX_DEGREES, 36)))
    curves = np.stack([fit.reflectance(cosine) for fit in fits])  # (p, a, 3)
    distance = np.abs(curves[:, None] - curves[None, :]).max(axis=(2, 3))  # (p, p)
    agree = distance <= tolerance
    weights = np.ones(len(fits)) if weights is None else np.asarray(weights, dtype=np.float64)
    size, mass = agree.sum(axis=1), agree @ weights
    best = np.lexsort((-mass, -size))[0]
    return np.flatnonzero(agree[best])
