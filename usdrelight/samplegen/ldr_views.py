"""Input views as a camera's 8-bit photographs: sRGB PNG or JPEG, exposed so that highlights clip.

A view's HDR render (linear Rec.709 radiance) is exposed by ``exposure`` stops, clipped to
[0, 1] and encoded with the sRGB transfer function (IEC 61966-2-1, written out here: the truth does
not go through the product's colour code), then rounded to 8-bit code values:

    code = round(255 · oetf(min(1, radiance · 2^exposure)))

so that decoding (``relight:colorSpace = "srgb_tx"``) gives radiance · 2^exposure where nothing
clipped, and the stage's ``relight:exposure = exposure`` undoes it: radiance = decoded · 2^−exposure.
The exposure is chosen per view so that :data:`CLIP_FRACTION` of its pixels have a channel past
full scale, rounded to :data:`EXPOSURE_STEP` stops.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

#: Share of a view's pixels whose brightest channel is driven past full scale (clipped highlights).
CLIP_FRACTION = 0.015
#: Exposures are rounded to this many stops (a camera's eighth-stop steps; exact in float32).
EXPOSURE_STEP = 0.125
#: JPEG quality (1-100) of the JPEG views: high, as a careful photographer's camera writes them.
JPEG_QUALITY = 95
#: The LDR formats by name -> file extension.
LDR_FORMATS = {"png": ".png", "jpeg": ".jpg"}
#: The colour space authored on LDR views (``relight:colorSpace``): sRGB-encoded Rec.709.
LDR_COLOR_SPACE = "srgb_tx"


def srgb_oetf(linear: np.ndarray) -> np.ndarray:
    """sRGB encoding of linear values in [0, 1]: 12.92 v below 0.0031308, else 1.055 v^(1/2.4) − 0.055."""
    v = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    return np.where(v <= 0.0031308, 12.92 * v, 1.055 * np.power(v, 1.0 / 2.4) - 0.055)


def srgb_eotf(encoded: np.ndarray) -> np.ndarray:
    """Inverse of :func:`srgb_oetf`: linear values of sRGB-encoded values in [0, 1]."""
    e = np.clip(np.asarray(encoded, dtype=np.float64), 0.0, 1.0)
    return np.where(e <= 0.04045, e / 12.92, np.power((e + 0.055) / 1.055, 2.4))


def clipping_exposure(radiance: np.ndarray, clip_fraction: float = CLIP_FRACTION) -> float:
    """Exposure (stops) that drives ``clip_fraction`` of the (H, W, 3) radiance's pixels past full
    scale: −log2 of the (1 − clip_fraction) quantile of each pixel's brightest channel, rounded to
    :data:`EXPOSURE_STEP`. 0 for an image with no positive pixel."""
    peak = np.asarray(radiance, dtype=np.float64).max(axis=-1)
    level = float(np.quantile(peak, 1.0 - clip_fraction))
    if not level > 0.0 or not math.isfinite(level):
        return 0.0
    return float(np.round(-math.log2(level) / EXPOSURE_STEP) * EXPOSURE_STEP)


def encode_view(radiance: np.ndarray, exposure: float) -> np.ndarray:
    """(H, W, 3) uint8 sRGB code values of (H, W, 3) linear radiance exposed by ``exposure`` stops."""
    exposed = np.asarray(radiance, dtype=np.float64) * 2.0 ** float(exposure)
    return np.rint(255.0 * srgb_oetf(exposed)).astype(np.uint8)


def write_ldr_view(path: Path, codes: np.ndarray, ldr_format: str) -> None:
    """Write (H, W, 3) uint8 code values as ``ldr_format`` ("png": lossless; "jpeg": quality
    :data:`JPEG_QUALITY`, through Mitsuba's Bitmap)."""
    if ldr_format == "png":
        from usdrelight.io import ldr

        ldr.write_png(path, codes)
    elif ldr_format == "jpeg":
        from usdrelight.samplegen import raytrace

        mi = raytrace.mitsuba()
        bitmap = mi.Bitmap(np.ascontiguousarray(codes), mi.Bitmap.PixelFormat.RGB)
        bitmap.write(os.fspath(path), mi.Bitmap.FileFormat.JPEG, JPEG_QUALITY)
    else:
        raise ValueError(f"LDR view format must be one of {sorted(LDR_FORMATS)}, got {ldr_format!r}")


def ldr_format_name(ldr_views) -> str | None:
    """The LDR format of a generator's ``ldr_views`` option: False/None -> None (HDR EXR views),
    True -> "png", or a name of :data:`LDR_FORMATS`."""
    if ldr_views is None or ldr_views is False:
        return None
    if ldr_views is True:
        return "png"
    name = str(ldr_views).lower()
    if name == "jpg":
        name = "jpeg"
    if name not in LDR_FORMATS:
        raise ValueError(f"ldr_views must be True, False or one of {sorted(LDR_FORMATS)}, got {ldr_views!r}")
    return name
