"""8-bit PNG previews: tone-mapped colour through an OCIO display view, and false colour for scalars.

Previews are for eyes only (never read back as data). Masked-out pixels are shown as a dim grey
checkerboard so that "no data" is never confused with "black".
"""

from __future__ import annotations

import functools
import os

import numpy as np
import PyOpenColorIO as ocio

from usdrelight.io import color, ldr

DISPLAY = "sRGB - Display"
DEFAULT_VIEW = "ACES 2.0 - SDR 100 nits (Rec.709)"
MID_GREY = 0.18  # scene-linear reflectance placed at the middle of the display range
AUTO_EXPOSURE_PERCENTILES = (50.0, 90.0)  # luminance band whose mean lands on MID_GREY
MAX_AUTO_EXPOSURE_STOPS = 20.0
CHECKER_SIZE = 8  # pixels per checker square
CHECKER_DISPLAY_VALUES = (0.22, 0.32)  # display-encoded greys of the two checker squares
MASKED_IMAGE_WEIGHT = 0.25  # how much of the image still shows through the checker
FALSE_COLOR_PERCENTILES = (1.0, 99.0)  # default vmin/vmax: robust to a few outliers

# Viridis (matplotlib, CC0), display-encoded sRGB at 9 evenly spaced positions; perceptually uniform
# and monotonic in lightness, readable by colour-blind viewers.
VIRIDIS_STOPS = np.array(
    [
        [0.267004, 0.004874, 0.329415],
        [0.282623, 0.140926, 0.457517],
        [0.253935, 0.265254, 0.529983],
        [0.206756, 0.371758, 0.553117],
        [0.163625, 0.471133, 0.558148],
        [0.127568, 0.566949, 0.550556],
        [0.134692, 0.658636, 0.517649],
        [0.266941, 0.748751, 0.440573],
        [0.993248, 0.906157, 0.143936],
    ],
    dtype=np.float32,
)


# ---------------------------------------------------------------------------------------------------
# tone-mapped colour previews
# ---------------------------------------------------------------------------------------------------


@functools.cache
def display_processor(view: str = DEFAULT_VIEW, display: str = DISPLAY) -> ocio.CPUProcessor:
    """Cached CPU processor: working space -> ``display`` through ``view`` (forward)."""
    processor = color.get_config().getProcessor(
        color.canonical_color_space(color.WORKING_COLOR_SPACE), display, view, ocio.TRANSFORM_DIR_FORWARD
    )
    return processor.getDefaultCPUProcessor()


def display_encode(rgb_linear: np.ndarray, *, exposure: float = 0.0, view: str = DEFAULT_VIEW) -> np.ndarray:
    """(H, W, 3) working-space linear -> (H, W, 3) float32 display values in [0, 1].

    exposure : stops, the image is scaled by 2**exposure before the view transform.
    Non-finite values are shown as 0.
    """
    scaled = np.array(rgb_linear, dtype=np.float32, order="C", copy=True)
    if scaled.ndim != 3 or scaled.shape[2] != 3:
        raise ValueError(f"expected (H, W, 3) RGB, got {scaled.shape}")
    scaled[~np.isfinite(scaled)] = 0.0
    scaled *= np.float32(2.0**exposure)
    display_processor(view).applyRGB(scaled)
    return np.clip(scaled, 0.0, 1.0)


def write_preview_png(
    path: str | os.PathLike,
    rgb_linear: np.ndarray,
    *,
    exposure: float = 0.0,
    view: str = DEFAULT_VIEW,
    mask: np.ndarray | None = None,
) -> None:
    """Tone-map (H, W, 3) working-space pixels through the OCIO ``view`` of ``sRGB - Display``
    and write an 8-bit RGB PNG atomically.

    mask : (H, W) bool, True = valid; invalid pixels are shown dimmed over a grey checkerboard.
    """
    display = display_encode(rgb_linear, exposure=exposure, view=view)
    if mask is not None:
        display = _dim_masked(display, np.asarray(mask, dtype=bool))
    ldr.write_png(path, _to_uint8(display))


def auto_exposure(rgb_linear: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Exposure in stops that places the mean luminance of the 50th-90th percentile band at mid grey.

    The band ignores dark backgrounds (half the pixels) and small highlights (sun, lamps).
    rgb_linear : (H, W, 3) working space; mask : (H, W) bool, True = use. Returns 0 with no data.
    """
    luminance = np.asarray(rgb_linear, dtype=np.float32) @ color.REC709_LUMINANCE.astype(np.float32)
    usable = np.isfinite(luminance) & (luminance > 0)
    if mask is not None:
        usable &= np.asarray(mask, dtype=bool)
    values = luminance[usable]
    if values.size == 0:
        return 0.0
    low, high = np.percentile(values, AUTO_EXPOSURE_PERCENTILES)
    key = float(values[(values >= low) & (values <= high)].mean())
    stops = float(np.log2(MID_GREY / key))
    return float(np.clip(stops, -MAX_AUTO_EXPOSURE_STOPS, MAX_AUTO_EXPOSURE_STOPS))


# ---------------------------------------------------------------------------------------------------
# false colour
# ---------------------------------------------------------------------------------------------------


def viridis(t: np.ndarray) -> np.ndarray:
    """(...) values in [0, 1] (clipped) -> (..., 3) float32 display sRGB, piecewise-linear viridis."""
    t = np.clip(np.asarray(t, dtype=np.float32), 0.0, 1.0)
    positions = np.linspace(0.0, 1.0, len(VIRIDIS_STOPS), dtype=np.float32)
    return np.stack([np.interp(t, positions, VIRIDIS_STOPS[:, c]) for c in range(3)], axis=-1).astype(np.float32)


def write_false_color_png(
    path: str | os.PathLike,
    scalar: np.ndarray,
    *,
    vmin: float | None = None,
    vmax: float | None = None,
    mask: np.ndarray | None = None,
) -> tuple[float, float]:
    """Write (H, W) scalar values (distortion, error...) as a viridis 8-bit PNG, atomically.

    vmin, vmax : values mapped to the ends of the colormap; by default the 1st and 99th percentiles
        of the finite valid values. mask : (H, W) bool, True = valid; invalid and non-finite pixels
        are shown as the grey checkerboard. Returns the (vmin, vmax) used, for a legend.
    """
    scalar = np.asarray(scalar, dtype=np.float32)
    if scalar.ndim != 2:
        raise ValueError(f"expected (H, W) scalar values, got {scalar.shape}")
    valid = np.isfinite(scalar)
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    vmin, vmax = _value_range(scalar[valid], vmin, vmax)
    normalized = (np.where(valid, scalar, vmin) - vmin) / max(vmax - vmin, np.finfo(np.float32).tiny)
    display = viridis(normalized)
    display = np.where(valid[..., np.newaxis], display, _checkerboard(scalar.shape))
    ldr.write_png(path, _to_uint8(display))
    return vmin, vmax


# ---------------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------------


def _value_range(values: np.ndarray, vmin: float | None, vmax: float | None) -> tuple[float, float]:
    if values.size:
        low, high = np.percentile(values, FALSE_COLOR_PERCENTILES)
    else:
        low, high = 0.0, 1.0
    vmin = float(low if vmin is None else vmin)
    vmax = float(high if vmax is None else vmax)
    return vmin, vmax


def _checkerboard(shape: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) float32 display greys alternating every CHECKER_SIZE pixels."""
    rows = np.arange(shape[0])[:, np.newaxis] // CHECKER_SIZE
    columns = np.arange(shape[1])[np.newaxis, :] // CHECKER_SIZE
    dark, light = CHECKER_DISPLAY_VALUES
    grey = np.where((rows + columns) % 2 == 0, dark, light).astype(np.float32)
    return np.repeat(grey[..., np.newaxis], 3, axis=-1)


def _dim_masked(display: np.ndarray, valid: np.ndarray) -> np.ndarray:
    checker = _checkerboard(display.shape[:2])
    dimmed = MASKED_IMAGE_WEIGHT * display + (1.0 - MASKED_IMAGE_WEIGHT) * checker
    return np.where(valid[..., np.newaxis], display, dimmed)


def _to_uint8(display: np.ndarray) -> np.ndarray:
    """[0, 1] display values -> uint8 code values (rounded)."""
    return np.round(np.clip(display, 0.0, 1.0) * 255.0).astype(np.uint8)
