"""OpenEXR reading and atomic writing, channel by channel.

Pixels are ``(H, W)`` arrays per channel; float channels are returned as float32 (half is widened),
``UINT`` channels (ids such as ``triangle``) stay uint32 so that large ids survive.

Pitfalls of OpenEXR 3.5: non-contiguous numpy views are written
wrongly, so every array is made C-contiguous before it reaches the library; reads are
single-threaded unless ``OpenEXR.set_global_thread_count`` is called, which we do once.
"""

from __future__ import annotations

import functools
import logging
import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field

import numpy as np
import OpenEXR

from usdrelight.atomic import atomic_output_path  # noqa: F401  (re-exported for ldr)
from usdrelight.errors import ImageError

logger = logging.getLogger(__name__)

COMPRESSIONS = {
    "none": OpenEXR.NO_COMPRESSION,
    "rle": OpenEXR.RLE_COMPRESSION,
    "zips": OpenEXR.ZIPS_COMPRESSION,
    "zip": OpenEXR.ZIP_COMPRESSION,
    "piz": OpenEXR.PIZ_COMPRESSION,
    "pxr24": OpenEXR.PXR24_COMPRESSION,
    "b44": OpenEXR.B44_COMPRESSION,
    "b44a": OpenEXR.B44A_COMPRESSION,
    "dwaa": OpenEXR.DWAA_COMPRESSION,
    "dwab": OpenEXR.DWAB_COMPRESSION,
}
"""Compression names accepted by :func:`write_exr`. ZIP/PIZ are lossless and universally readable;
PXR24 is lossy for float32, B44/DWA are lossy (previews only). ZSTD/HTJ2K are left out on purpose:
older readers cannot open them."""

DEFAULT_COMPRESSION = "zip"
HALF_MAX = float(np.finfo(np.float16).max)  # 65504: larger float values overflow to inf in half
COLOR_CHANNEL_KEYS = ("RGB", "RGBA")  # keys of (H, W, 3|4) arrays in a channel dict


@functools.cache
def _enable_threaded_io() -> None:
    """Let OpenEXR decode/encode with one thread per core (called once, on first I/O)."""
    OpenEXR.set_global_thread_count(os.cpu_count() or 1)


@dataclass
class ExrImage:
    """The channels and header of one EXR part.

    channels : name -> (H, W) float32 (uint32 for UINT channels), e.g. ``R``, ``G``, ``B``,
        ``A``, ``triangle``, ``position.X``.
    header : the file's header attributes (``compression``, ``dataWindow``, custom str/int/float...).
    """

    channels: dict[str, np.ndarray]
    header: dict = field(default_factory=dict)
    path: str | None = None

    def has(self, name: str) -> bool:
        """True if the image has a channel called ``name``."""
        return name in self.channels

    @property
    def height(self) -> int:
        return next(iter(self.channels.values())).shape[0]

    @property
    def width(self) -> int:
        return next(iter(self.channels.values())).shape[1]

    def stack(self, names: tuple[str, ...]) -> np.ndarray:
        """(H, W, len(names)) float32 of the named channels; ImageError if one is missing."""
        missing = [name for name in names if name not in self.channels]
        if missing:
            raise ImageError(
                f"EXR has no channel(s) {', '.join(missing)}; it has {sorted(self.channels)}",
                where=self.path,
                fix=f"write the image with channels {', '.join(names)}",
            )
        return np.stack([self.channels[name].astype(np.float32, copy=False) for name in names], axis=-1)

    def rgb(self) -> np.ndarray:
        """(H, W, 3) float32 from R, G, B."""
        return self.stack(("R", "G", "B"))

    def rgba(self) -> np.ndarray:
        """(H, W, 4) float32 from R, G, B, A; A is 1 where the file has no alpha."""
        if self.has("A"):
            return self.stack(("R", "G", "B", "A"))
        rgb = self.rgb()
        return np.concatenate([rgb, np.ones_like(rgb[..., :1])], axis=-1)


def read_exr(path: str | os.PathLike) -> ExrImage:
    """Read the first part of an EXR file into separate (H, W) channels.

    Raises ImageError if the file is missing, not an EXR, or truncated/corrupt.
    """
    path = os.fspath(path)
    _require_exr_file(path)
    _enable_threaded_io()
    try:
        exr_file = OpenEXR.File(path, separate_channels=True)
        parts = exr_file.parts
        if not parts:
            raise ValueError("no readable part")
        channels = {name: _widen(channel.pixels) for name, channel in parts[0].channels.items()}
        header = dict(parts[0].header)
    except (RuntimeError, ValueError, TypeError) as err:
        raise ImageError(
            f"cannot read EXR pixels ({err})",
            where=path,
            fix="the file is truncated or corrupt: re-export it",
        ) from err
    if len(parts) > 1:
        logger.warning("%s: multi-part EXR, only part 0 of %d is read", path, len(parts))
    if not channels:
        raise ImageError("EXR has no channels", where=path, fix="re-export the image with pixels")
    return ExrImage(channels=channels, header=header, path=path)


def read_exr_header(path: str | os.PathLike) -> dict:
    """The header of the first part, without reading pixels (``dataWindow``, ``channels``...)."""
    path = os.fspath(path)
    _require_exr_file(path)
    try:
        return dict(OpenEXR.File(path, header_only=True).header())
    except (RuntimeError, ValueError, TypeError) as err:
        raise ImageError(f"cannot read EXR header ({err})", where=path, fix="re-export the image") from err


def exr_size(path: str | os.PathLike) -> tuple[int, int]:
    """(width, height) in pixels from the EXR data window, without reading pixels."""
    (x_min, y_min), (x_max, y_max) = read_exr_header(path)["dataWindow"]
    return int(x_max - x_min + 1), int(y_max - y_min + 1)


def write_exr(
    path: str | os.PathLike,
    channels_or_array: np.ndarray | Mapping[str, np.ndarray],
    *,
    half: bool = False,
    compression: str = DEFAULT_COMPRESSION,
    header: Mapping[str, object] | None = None,
) -> None:
    """Write an EXR atomically (temporary file in the same folder, then ``os.replace``).

    channels_or_array : (H, W, 3) RGB or (H, W, 4) RGBA array, or a dict of channels: (H, W) arrays
        under any name (``triangle``, ``probe_x``...), plus optionally ``"RGB"``/``"RGBA"`` (H, W, 3|4).
        Float arrays are stored as float32 (or half with ``half=True``), unsigned integer arrays as
        UINT (uint32).
    compression : a key of :data:`COMPRESSIONS`; ZIP (lossless) by default.
    header : extra attributes (str, int, float, ...) stored as they are.
    """
    path = os.fspath(path)
    if compression not in COMPRESSIONS:
        raise ValueError(f"unknown EXR compression {compression!r}; valid: {', '.join(COMPRESSIONS)}")
    channels = _channels_for_writing(channels_or_array, half=half, path=path)
    exr_header = dict(header or {})
    exr_header["compression"] = COMPRESSIONS[compression]
    exr_header["type"] = OpenEXR.scanlineimage
    _enable_threaded_io()
    with atomic_output_path(path) as temporary_path:
        OpenEXR.File(exr_header, channels).write(temporary_path)


# ---------------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------------


def _require_exr_file(path: str) -> None:
    if not os.path.isfile(path):
        raise ImageError("image file not found", where=path, fix="check the path")
    try:
        is_exr = OpenEXR.isOpenExrFile(path)
    except (RuntimeError, OSError) as err:
        raise ImageError(f"cannot open image ({err})", where=path, fix="check the file permissions") from err
    if not is_exr:
        raise ImageError("not an OpenEXR file (bad magic number)", where=path, fix="re-export it as .exr")


def _widen(pixels: np.ndarray) -> np.ndarray:
    """float16 -> float32; float32 and uint32 unchanged."""
    if pixels.dtype == np.float16:
        return pixels.astype(np.float32)
    return pixels


def _channels_for_writing(
    channels_or_array: np.ndarray | Mapping[str, np.ndarray], *, half: bool, path: str
) -> dict[str, np.ndarray]:
    """Validate shapes and convert to C-contiguous float32/float16/uint32 arrays."""
    if isinstance(channels_or_array, np.ndarray):
        named = {_color_key(channels_or_array, path): channels_or_array}
    else:
        named = dict(channels_or_array)
    if not named:
        raise ValueError(f"{path}: no channels to write")
    shapes = set()
    converted = {}
    for name, pixels in named.items():
        pixels = np.asarray(pixels)
        if name in COLOR_CHANNEL_KEYS:
            if _color_key(pixels, path) != name:
                raise ValueError(f"{path}: channel {name!r} must be (H, W, {len(name)}), got {pixels.shape}")
        elif pixels.ndim != 2:
            raise ValueError(f"{path}: channel {name!r} must be (H, W), got {pixels.shape}")
        shapes.add(pixels.shape[:2])
        converted[name] = _storage_array(pixels, half=half, name=name, path=path)
    if len(shapes) != 1:
        raise ValueError(f"{path}: channels differ in size: {sorted(shapes)}")
    return converted


def _color_key(pixels: np.ndarray, path: str) -> str:
    if pixels.ndim == 3 and pixels.shape[2] in (3, 4):
        return COLOR_CHANNEL_KEYS[pixels.shape[2] - 3]
    raise ValueError(f"{path}: colour pixels must be (H, W, 3) or (H, W, 4), got {pixels.shape}")


def _storage_array(pixels: np.ndarray, *, half: bool, name: str, path: str) -> np.ndarray:
    if np.issubdtype(pixels.dtype, np.unsignedinteger) or pixels.dtype == np.bool_:
        return np.ascontiguousarray(pixels, dtype=np.uint32)
    if not half:
        return np.ascontiguousarray(pixels, dtype=np.float32)
    overflow = np.isfinite(pixels) & (np.abs(pixels) > HALF_MAX)
    if overflow.any():
        logger.warning(
            "%s: %.3g%% of channel %r exceed the half-float range and are clamped to %g",
            path, 100.0 * overflow.mean(), name, HALF_MAX,
        )
        pixels = np.where(overflow, np.sign(pixels) * HALF_MAX, pixels)
    return np.ascontiguousarray(pixels, dtype=np.float16)
