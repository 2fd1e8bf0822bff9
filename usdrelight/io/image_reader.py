"""The one image entry point of the processing stages: any supported file -> linear working space.

EXR is read through OpenEXR (:mod:`usdrelight.io.exr`), every other format through
OpenImageIO (:mod:`usdrelight.io.ldr`).

Rules
- EXR, Radiance HDR and float TIFF (32-bit or half) hold float scene-linear values:
  ``color_space="auto"`` means they are already in the working space
  (:data:`usdrelight.io.color.WORKING_COLOR_SPACE`).
- PNG, JPEG and integer TIFF hold 8-bit or 16-bit code values (code / 255 or code / 65535):
  ``"auto"`` means ``srgb_tx`` (the sRGB transfer function, Rec.709 primaries), linearised through
  OCIO. Pixels with any colour channel at or above :data:`SATURATION_CODE_VALUE` / 255 of full
  scale are clipped by the camera: they are masked out.
- JPEG is lossy, so a clipped channel decodes below full scale: its 8x8 DCT blocks are quantised,
  and its chroma is stored once per chroma sample (2x2 pixels in 4:2:0), so a clipped pixel's colour
  is averaged with its neighbours'. A JPEG pixel is masked where the brightest channel of
  max(decoded, luma x the mean chromaticity of its chroma sample) is at or above
  :data:`JPEG_SATURATION_CODE_VALUE` (see :func:`_saturated_jpeg_pixels`). A clipped pixel whose
  hue differs from the rest of its chroma sample cannot be told apart from an unclipped one, and
  stays valid.
- NaN/Inf pixels are masked out in every format (and set to 0), with a warning.
- Pixels with alpha exactly 0 are masked out (nothing was measured there).
"""

from __future__ import annotations

import logging
import os
import warnings
from dataclasses import dataclass

import numpy as np

from usdrelight.errors import ImageError
from usdrelight.io import color, exr, ldr

logger = logging.getLogger(__name__)

AUTO_COLOR_SPACE = "auto"
SATURATION_CODE_VALUE = 250  # of 255: at or above, a camera channel is treated as clipped
#: of 255, JPEG: SATURATION_CODE_VALUE less three standard deviations of a channel's 8x8-DCT
#: quantisation error at quality 95 (the error of quality 90 or lower is larger and not covered).
JPEG_SATURATION_CODE_VALUE = 240
#: JFIF luma weights of R, G, B (ITU-R BT.601): the channel JPEG stores at full resolution.
JPEG_LUMA_WEIGHTS = (0.299, 0.587, 0.114)
EXR_EXTENSIONS = (".exr",)
HDR_EXTENSIONS = (".hdr",)
JPEG_EXTENSIONS = (".jpg", ".jpeg")
TIFF_EXTENSIONS = (".tif", ".tiff")  # integer (code values) or float (scene-linear) samples
LDR_EXTENSIONS = (".png",) + JPEG_EXTENSIONS
SUPPORTED_EXTENSIONS = EXR_EXTENSIONS + HDR_EXTENSIONS + LDR_EXTENSIONS + TIFF_EXTENSIONS


@dataclass
class LinearImage:
    """An image in the linear working colour space, with a validity mask.

    rgb : (H, W, 3) float32, working space (scene-linear Rec.709); 0 where not finite in the file.
    valid : (H, W) bool, False where saturated, non-finite or fully transparent.
    saturated_fraction : fraction of pixels with a clipped channel (integer files only, else 0).
    nonfinite_fraction : fraction of pixels with a NaN/Inf channel.
    source_color_space : canonical OCIO name of the colour space the file was read in.
    """

    rgb: np.ndarray
    valid: np.ndarray
    saturated_fraction: float
    nonfinite_fraction: float
    source_color_space: str
    path: str

    @property
    def height(self) -> int:
        return self.rgb.shape[0]

    @property
    def width(self) -> int:
        return self.rgb.shape[1]


def read_image(path: str | os.PathLike, color_space: str = AUTO_COLOR_SPACE) -> LinearImage:
    """Read an EXR/HDR/PNG/JPEG/TIFF file into the working colour space with a validity mask.

    color_space : ``"auto"`` (see the module rules) or any name/alias of
        :func:`usdrelight.io.color.valid_color_space_names`, overriding the rule.
    """
    path = os.fspath(path)
    extension = _extension(path)
    stored_rgb, alpha, is_integer = _read_stored_pixels(path, extension)
    source_space = _source_color_space(path, is_integer, color_space)
    if not is_integer:
        saturated = np.zeros(stored_rgb.shape[:2], bool)
    elif extension in JPEG_EXTENSIONS:
        saturated = _saturated_jpeg_pixels(stored_rgb, ldr.jpeg_chroma_footprint(path))
    else:
        saturated = _saturated_pixels(stored_rgb)
    rgb_source = ldr.code_values_to_unit(stored_rgb)
    nonfinite = ~np.isfinite(rgb_source).all(axis=-1)
    if nonfinite.any():
        rgb_source = np.where(nonfinite[..., np.newaxis], np.float32(0.0), rgb_source)
    rgb = color.to_working(rgb_source, source_space)
    valid = ~(saturated | nonfinite)
    if alpha is not None:
        valid &= ldr.code_values_to_unit(alpha) > 0
    image = LinearImage(
        rgb=rgb,
        valid=valid,
        saturated_fraction=float(saturated.mean()),
        nonfinite_fraction=float(nonfinite.mean()),
        source_color_space=source_space,
        path=path,
    )
    if image.nonfinite_fraction > 0:
        warnings.warn(
            f"{path}: {100 * image.nonfinite_fraction:.3g}% of pixels are NaN/Inf; they are masked out",
            RuntimeWarning,
            stacklevel=2,
        )
    return image


def image_size(path: str | os.PathLike) -> tuple[int, int]:
    """(width, height) in pixels from the file header, without decoding the pixels."""
    path = os.fspath(path)
    extension = _extension(path)
    if extension in EXR_EXTENSIONS:
        return exr.exr_size(path)
    return ldr.bitmap_size(path)


def check_readable(path: str | os.PathLike) -> None:
    """Decode the file fully (no colour conversion); ImageError if missing, unreadable, not
    RGB/RGBA/grey, or of an unsupported sample type."""
    path = os.fspath(path)
    _read_stored_pixels(path, _extension(path))


# ---------------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------------


def _extension(path: str) -> str:
    extension = os.path.splitext(path)[1].lower()
    if extension not in SUPPORTED_EXTENSIONS:
        raise ImageError(
            f"unsupported image extension {extension or '(none)'!r}",
            where=path,
            fix=f"use one of {', '.join(SUPPORTED_EXTENSIONS)}",
        )
    return extension


def _source_color_space(path: str, is_integer: bool, color_space: str) -> str:
    """Canonical name of the file's colour space; ``"auto"``: sRGB-encoded for integer code values,
    the working space for float values."""
    if color_space == AUTO_COLOR_SPACE:
        color_space = color.SRGB_TEXTURE_COLOR_SPACE if is_integer else color.WORKING_COLOR_SPACE
    try:
        return color.canonical_color_space(color_space)
    except ImageError as err:
        raise ImageError(f"colour space {color_space!r} is not valid", where=path, fix=err.fix) from err


def _read_stored_pixels(path: str, extension: str) -> tuple[np.ndarray, np.ndarray | None, bool]:
    """(rgb (H, W, 3) stored values, alpha (H, W) or None, True if integer code values)."""
    if extension in EXR_EXTENSIONS:
        return _exr_rgb_alpha(exr.read_exr(path)) + (False,)
    pixels = ldr.read_bitmap_pixels(path)
    channel_count = pixels.shape[2]
    if channel_count not in (1, 2, 3, 4):
        raise ImageError(
            f"image has {channel_count} channels", where=path, fix="save it as grey, RGB or RGBA"
        )
    colour_count = 3 if channel_count >= 3 else 1
    rgb = pixels[..., :colour_count]
    if colour_count == 1:
        rgb = np.repeat(rgb, 3, axis=-1)
    alpha = pixels[..., colour_count] if channel_count in (2, 4) else None
    return rgb, alpha, np.issubdtype(pixels.dtype, np.integer)


def _exr_rgb_alpha(image: exr.ExrImage) -> tuple[np.ndarray, np.ndarray | None]:
    alpha = image.channels["A"].astype(np.float32, copy=False) if image.has("A") else None
    if all(image.has(name) for name in "RGB"):
        return image.rgb(), alpha
    if image.has("Y"):
        return np.repeat(image.stack(("Y",)), 3, axis=-1), alpha
    raise ImageError(
        f"EXR has no R, G, B (or Y) channels; it has {sorted(image.channels)}",
        where=image.path,
        fix="write the colour as R, G, B channels",
    )


def _saturated_pixels(code_values: np.ndarray) -> np.ndarray:
    """(H, W) bool: any colour channel at or above SATURATION_CODE_VALUE / 255 of full scale."""
    full_scale = np.iinfo(code_values.dtype).max
    threshold = SATURATION_CODE_VALUE / 255 * full_scale
    return (code_values >= threshold).any(axis=-1)


def _saturated_jpeg_pixels(code_values: np.ndarray, chroma_footprint: tuple[int, int]) -> np.ndarray:
    """(H, W) bool: pixels of an 8-bit JPEG whose brightest channel may have been clipped.

    JPEG keeps each pixel's luma Y = JPEG_LUMA_WEIGHTS . (R, G, B) but only the mean colour of each
    ``chroma_footprint`` (rows, columns) block of the JPEG grid. Assuming the chromaticity
    c / Y is constant inside a footprint F, a pixel's channel c is estimated as

        ĉ = Y · mean_F(c) / mean_F(Y),

    which gives back the peak of a bright pixel whose colour the subsampling spread over darker
    neighbours. Saturated where max(c, ĉ) >= JPEG_SATURATION_CODE_VALUE / 255 of full scale in any
    channel.
    """
    c = code_values.astype(np.float64)
    luma = c @ np.asarray(JPEG_LUMA_WEIGHTS)
    footprint_c = _footprint_mean(c, chroma_footprint)
    footprint_luma = _footprint_mean(luma[..., np.newaxis], chroma_footprint)
    chromaticity = np.divide(footprint_c, footprint_luma, out=np.zeros_like(footprint_c), where=footprint_luma > 0)
    estimate = np.maximum(c, luma[..., np.newaxis] * chromaticity)
    threshold = JPEG_SATURATION_CODE_VALUE / 255 * np.iinfo(code_values.dtype).max
    return (estimate >= threshold).any(axis=-1)


def _footprint_mean(values: np.ndarray, footprint: tuple[int, int]) -> np.ndarray:
    """(H, W, C) mean of (H, W, C) values over the (rows, columns) blocks of the grid from the top
    left, each pixel given its block's mean; edge blocks are padded by replicating the last
    row/column, as a JPEG encoder does."""
    rows, columns = footprint
    height, width, channels = values.shape
    padded = np.pad(values, ((0, -height % rows), (0, -width % columns), (0, 0)), mode="edge")
    blocks = padded.reshape(padded.shape[0] // rows, rows, padded.shape[1] // columns, columns, channels)
    means = blocks.mean(axis=(1, 3))
    return np.repeat(np.repeat(means, rows, axis=0), columns, axis=1)[:height, :width]
