"""Colour management with OpenColorIO and a pinned built-in config.

The config is pinned (not ``cg-config-latest``) because colour space and view names change between
config versions, and a project must read the same way next year.

Working space: ``lin_rec709`` = ``Linear Rec.709 (sRGB)``, scene-linear with Rec.709 primaries and
a D65 white. Mitsuba's ``*_rgb`` variants render in linear Rec.709 and most HDRIs (including the
project's data) are stored in linear Rec.709, so the render path needs no gamut conversion; other
sources (ACEScg plates, sRGB photographs) are converted once, on reading.
"""

from __future__ import annotations

import functools

import numpy as np
import PyOpenColorIO as ocio

from usdrelight.errors import ImageError

OCIO_CONFIG_URI = "ocio://cg-config-v5.0.0_aces-v2.1_ocio-v2.6"
WORKING_COLOR_SPACE = "lin_rec709"  # alias of "Linear Rec.709 (sRGB)" in the pinned config
SRGB_TEXTURE_COLOR_SPACE = "srgb_tx"  # alias of "sRGB Encoded Rec.709 (sRGB)": 8-bit photographs
#: Luminance Y of linear Rec.709 RGB (ITU-R BT.709 weights): the working space's luminance.
REC709_LUMINANCE = np.array([0.2126, 0.7152, 0.0722])


@functools.cache
def get_config() -> ocio.Config:
    """The pinned built-in OCIO config (loaded once; needs no files or network)."""
    return ocio.Config.CreateFromFile(OCIO_CONFIG_URI)


@functools.cache
def valid_color_space_names() -> tuple[str, ...]:
    """Canonical names of the scene-referred colour spaces an image may be declared in.

    Display-referred spaces (``sRGB - Display``...) are left out: converting from them to the
    working space would run a view transform backwards.
    """
    return tuple(
        get_config().getColorSpaceNames(ocio.SEARCH_REFERENCE_SPACE_SCENE, ocio.COLORSPACE_ACTIVE)
    )


@functools.cache
def canonical_color_space(name: str) -> str:
    """The config's canonical name for a colour space name or alias (``lin_rec709`` ->
    ``Linear Rec.709 (sRGB)``); ImageError listing the valid names when unknown."""
    color_space = get_config().getColorSpace(name)
    if color_space is None or color_space.getName() not in valid_color_space_names():
        problem = "unknown" if color_space is None else "display-referred, not an image"
        raise ImageError(
            f"colour space {name!r} is {problem}",
            fix=(
                f"use one of: {', '.join(valid_color_space_names())} "
                f"(aliases such as 'lin_rec709', 'srgb_tx', 'ACEScg' work too; config {OCIO_CONFIG_URI})"
            ),
        )
    return color_space.getName()


def is_working_space(name: str) -> bool:
    """True if ``name`` (name or alias) is the working colour space."""
    return canonical_color_space(name) == canonical_color_space(WORKING_COLOR_SPACE)


@functools.cache
def cpu_processor(source_space: str, target_space: str) -> ocio.CPUProcessor:
    """Cached OCIO CPU processor between two colour spaces (thread-safe to apply)."""
    processor = get_config().getProcessor(
        canonical_color_space(source_space), canonical_color_space(target_space)
    )
    return processor.getDefaultCPUProcessor()


def convert(pixels: np.ndarray, source_space: str, target_space: str) -> np.ndarray:
    """(..., 3) float pixels from one colour space to another -> (..., 3) float32 (a new array)."""
    converted = _float32_rgb_copy(pixels)
    cpu_processor(source_space, target_space).applyRGB(converted)
    return converted


def to_working(pixels: np.ndarray, source_space: str) -> np.ndarray:
    """(H, W, 3) float pixels in ``source_space`` -> (H, W, 3) float32 in the working space.

    Fast path: pixels already in the working space are returned without conversion (and without a
    copy when they are float32), so the result may share memory with ``pixels``.
    """
    if is_working_space(source_space):
        return _check_rgb(np.asarray(pixels, dtype=np.float32))
    return convert(pixels, source_space, WORKING_COLOR_SPACE)


def from_working(pixels: np.ndarray, target_space: str) -> np.ndarray:
    """(H, W, 3) float pixels in the working space -> (H, W, 3) float32 in ``target_space``.

    Same fast path as :func:`to_working`.
    """
    if is_working_space(target_space):
        return _check_rgb(np.asarray(pixels, dtype=np.float32))
    return convert(pixels, WORKING_COLOR_SPACE, target_space)


def _check_rgb(pixels: np.ndarray) -> np.ndarray:
    if pixels.ndim < 1 or pixels.shape[-1] != 3:
        raise ValueError(f"expected (..., 3) RGB pixels, got shape {pixels.shape}")
    return pixels


def _float32_rgb_copy(pixels: np.ndarray) -> np.ndarray:
    """A C-contiguous float32 copy: OCIO's applyRGB works in place and refuses float16."""
    return _check_rgb(np.array(pixels, dtype=np.float32, order="C", copy=True))
