"""Scoring a render against a photograph (paper section 5.4: relit render vs comparison photo I_r).

Pure numpy. Per pixel, the relative error of the colour (the L1 norm over R, G, B):

    e(x) = Σ_c |Î_c(x) − I_c(x)| / max(Σ_c I_c(x), floor)

with ``floor`` = :data:`DARK_FLOOR_FRACTION` × the median of Σ_c I over the scored pixels, so that
nearly black pixels (a corner in shadow) do not turn tiny absolute errors into huge relative ones.
Summaries over a set of pixels (e.g. the estimated surfaces): the mean and the 95th percentile of e,
and the PSNR in dB with the peak taken as the photo's 99.9th percentile of the colour mean (an HDR
image has no natural peak).

Both images carry Monte Carlo noise when they are renders (the sample's photographs are
path-traced too): the per-pixel figures include it. :func:`triangle_relative_error` sums the
pixels of each triangle first, which averages the noise out and leaves the model's error: the
median over triangles, and the mean weighted by the triangles' pixel counts (the per-pixel mean
relative error with each pixel's error replaced by its triangle's). On the sample at 256 spp, two
renders of one scene with different seeds differ by 1.2 % per triangle (median) and 26 % per
pixel (mean): the per-triangle figures measure the model, the per-pixel ones mostly the noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DARK_FLOOR_FRACTION = 0.05
PSNR_PEAK_PERCENTILE = 99.9


@dataclass(frozen=True)
class Score:
    pixels: int
    mean_relative_error: float
    p95_relative_error: float
    psnr: float
    triangle_relative_error: float  # median over triangles of |Σ Î − Σ I| / Σ I (noise averaged out)
    triangle_mean_relative_error: float = float("nan")  # its mean, weighted by the triangles' pixels

    def as_dict(self) -> dict:
        return {"pixels": self.pixels, "meanRelativeError": self.mean_relative_error,
                "p95RelativeError": self.p95_relative_error, "psnr": self.psnr,
                "triangleRelativeError": self.triangle_relative_error,
                "triangleMeanRelativeError": self.triangle_mean_relative_error}


def relative_error_image(rendered: np.ndarray, photo: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(H, W) float32 e(x) on ``mask`` (True = scored), NaN elsewhere."""
    rendered, photo = _checked(rendered, photo)
    mask = np.asarray(mask, dtype=bool) & np.all(np.isfinite(photo), axis=-1) & np.all(np.isfinite(rendered), axis=-1)
    photo_sum = photo.sum(axis=-1)
    floor = DARK_FLOOR_FRACTION * float(np.median(photo_sum[mask])) if mask.any() else 1.0
    error = np.abs(rendered - photo).sum(axis=-1) / np.maximum(photo_sum, max(floor, 1e-30))
    return np.where(mask, error, np.nan).astype(np.float32)


def score(rendered: np.ndarray, photo: np.ndarray, mask: np.ndarray, triangle_ids: np.ndarray | None = None) -> Score:
    """Summary figures of ``rendered`` against ``photo`` over ``mask``."""
    rendered, photo = _checked(rendered, photo)
    error = relative_error_image(rendered, photo, mask)
    scored = np.isfinite(error)
    if not scored.any():
        return Score(0, float("nan"), float("nan"), float("nan"), float("nan"))
    values = error[scored]
    peak = float(np.percentile(photo[scored].mean(axis=-1), PSNR_PEAK_PERCENTILE))
    mse = float(np.mean((rendered[scored] - photo[scored]) ** 2))
    psnr = 10.0 * np.log10(peak**2 / mse) if mse > 0 and peak > 0 else float("inf")
    per_triangle = per_triangle_mean = float("nan")
    if triangle_ids is not None:
        per_triangle, per_triangle_mean = triangle_relative_error(rendered, photo, scored, triangle_ids,
                                                                  with_mean=True)
    return Score(int(scored.sum()), float(values.mean()), float(np.percentile(values, 95)), float(psnr), per_triangle,
                 per_triangle_mean)


def triangle_relative_error(rendered: np.ndarray, photo: np.ndarray, mask: np.ndarray, triangle_ids: np.ndarray, *,
                            with_mean: bool = False):
    """Median over the triangles seen on ``mask`` of e_t = |Σ Î − Σ I| / Σ I (sums over the triangle's
    pixels and channels); with ``with_mean`` also (median, Σ_t n_t e_t / Σ_t n_t), n_t its pixels."""
    ids = np.asarray(triangle_ids)
    mask = np.asarray(mask, dtype=bool) & (ids >= 0)
    if not mask.any():
        return (float("nan"), float("nan")) if with_mean else float("nan")
    flat = ids[mask]
    count = int(flat.max()) + 1
    photo_sum = np.bincount(flat, photo[mask].sum(axis=-1), count)
    render_sum = np.bincount(flat, rendered[mask].sum(axis=-1), count)
    pixels = np.bincount(flat, minlength=count)
    seen = photo_sum > 0
    error = np.abs(render_sum[seen] - photo_sum[seen]) / photo_sum[seen]
    median = float(np.median(error))
    return (median, float(np.sum(error * pixels[seen]) / pixels[seen].sum())) if with_mean else median


def block_relative_error(rendered: np.ndarray, photo: np.ndarray, mask: np.ndarray, block: int = 8) -> float:
    """Mean over the ``block`` x ``block`` pixel blocks wholly inside ``mask`` (H, W) bool of
    e_b = |Σ Î − Σ I| / Σ I (sums over the block's pixels and channels): the relative error of a
    render at a scale where Monte Carlo noise has averaged out, independent of the triangulation
    (a block is pixels, not triangles). NaN where no block is wholly inside the mask."""
    rendered, photo = _checked(rendered, photo)
    height, width = (photo.shape[0] // block) * block, (photo.shape[1] // block) * block
    mask = np.asarray(mask, dtype=bool) & np.all(np.isfinite(photo), axis=-1) & np.all(np.isfinite(rendered), axis=-1)

    def blocks(values: np.ndarray) -> np.ndarray:
        return values[:height, :width].reshape(height // block, block, width // block, block, -1).sum(axis=(1, 3))

    inside = blocks(mask[..., None].astype(np.float64))[..., 0] == block * block
    photo_sum = blocks(np.where(mask[..., None], photo, 0.0)).sum(axis=-1)
    render_sum = blocks(np.where(mask[..., None], rendered, 0.0)).sum(axis=-1)
    scored = inside & (photo_sum > 0)
    if not scored.any():
        return float("nan")
    return float(np.mean(np.abs(render_sum[scored] - photo_sum[scored]) / photo_sum[scored]))


def _checked(rendered: np.ndarray, photo: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rendered = np.asarray(rendered, dtype=np.float64)
    photo = np.asarray(photo, dtype=np.float64)
    if rendered.shape != photo.shape or rendered.ndim != 3 or rendered.shape[-1] != 3:
        raise ValueError(f"render {rendered.shape} and photo {photo.shape} must both be (H, W, 3)")
    return rendered, photo
