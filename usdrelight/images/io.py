"""The one image entry point of the processing stages: any supported file -> linear working space.

Rules
- EXR and Radiance HDR hold float scene-linear values: ``color_space="auto"`` means they are
  already in the working space (:data:`usdrelight.images.color.WORKING_COLOR_SPACE`).
- PNG and JPEG hold 8-bit (or 16-bit PNG) code values: ``"auto"`` means ``srgb_tx`` (the sRGB
  transfer function, Rec.709 primaries), linearised through OCIO. Pixels with any colour channel at
  or above :data:`SATURATION_CODE_VALUE` / 255 are clipped by the camera: they are masked out.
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
from usdrelight.images import color, exr, ldr

logger = logging.getLogger(__name__)

AUTO_COLOR_SPACE = "auto"
SATURATION_CODE_VALUE = 250  # of 255: at or above, a camera channel is treated as clipped
EXR_EXTENSIONS = (".exr",)
HDR_EXTENSIONS = (".hdr",)
LDR_EXTENSIONS = (".png", ".jpg", ".jpeg")
SUPPORTED_EXTENSIONS = EXR_EXTENSIONS + HDR_EXTENSIONS + LDR_EXTENSIONS


@dataclass
class LinearImage:
    """An image in the linear working colour space, with a validity mask.

    rgb : (H, W, 3) float32, working space (scene-linear Rec.709); 0 where not finite in the file.
    valid : (H, W) bool, False where saturated, non-finite or fully transparent.
    saturated_fraction : fraction of pixels with a clipped channel (8-bit files only, else 0).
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
    """Read an EXR/HDR/PNG/JPEG file into the working colour space with a validity mask.

    color_space : ``"auto"`` (see the module rules) or any name/alias of
        :func:`usdrelight.images.color.valid_color_space_names`, overriding the rule.
    """
    path = os.fspath(path)
    extension = _extension(path)
    source_space = _source_color_space(path, extension, color_space)
    stored_rgb, alpha, is_integer = _read_stored_pixels(path, extension)
    saturated = _saturated_pixels(stored_rgb) if is_integer else np.zeros(stored_rgb.shape[:2], bool)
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
    if extension in HDR_EXTENSIONS:
        return ldr.hdr_size(path)
    if extension == ".png":
        return ldr.png_size(path)
    return ldr.jpeg_size(path)


def check_readable(path: str | os.PathLike) -> None:
    """Decode the file fully (no colour conversion); ImageError if missing, unreadable or not
    RGB/RGBA/grey."""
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


def _source_color_space(path: str, extension: str, color_space: str) -> str:
    if color_space == AUTO_COLOR_SPACE:
        is_float = extension in EXR_EXTENSIONS + HDR_EXTENSIONS
        color_space = color.WORKING_COLOR_SPACE if is_float else color.SRGB_TEXTURE_COLOR_SPACE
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
