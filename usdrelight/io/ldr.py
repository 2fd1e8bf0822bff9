"""8-bit (and Radiance .hdr) images: reading through Mitsuba's Bitmap, writing PNG in pure numpy.

Reading: ``mi.Bitmap`` decodes PNG, JPEG and Radiance HDR; ``np.array(bitmap)`` gives the stored
code values (uint8 for 8-bit PNG/JPEG, uint16 for 16-bit PNG, float32 for .hdr) with no gamma
conversion; the sRGB flag of the bitmap only records how to interpret them.

Writing: a minimal PNG encoder (8-bit grey/RGB/RGBA, filter type 0, zlib), independent of Mitsuba,
so that previews need no renderer.
"""

from __future__ import annotations

import os
import struct
import zlib

import numpy as np

from usdrelight.errors import ImageError
from usdrelight.io.exr import atomic_output_path

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_COLOR_TYPES = {1: 0, 2: 4, 3: 2, 4: 6}  # channels -> PNG colour type (grey, grey+A, RGB, RGBA)
PNG_ZLIB_LEVEL = 6  # zlib's default: ~as small as 9 for photographs, several times faster
JPEG_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # start-of-frame markers


# ---------------------------------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------------------------------


def read_bitmap_pixels(path: str | os.PathLike) -> np.ndarray:
    """Stored pixels of a PNG/JPEG/HDR file: (H, W, C) with C in 1..4, raw code values.

    dtype is uint8 (8-bit files), uint16 (16-bit PNG) or float32 (Radiance .hdr). Raises ImageError
    if the file is missing or cannot be decoded.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ImageError("image file not found", where=path, fix="check the path")
    mi = _mitsuba()
    try:
        pixels = np.array(mi.Bitmap(path))
    except RuntimeError as err:
        raise ImageError(
            f"cannot decode image ({err})", where=path, fix="the file is truncated or corrupt: re-export it"
        ) from err
    if pixels.ndim == 2:
        pixels = pixels[..., np.newaxis]
    return pixels


def code_values_to_unit(code_values: np.ndarray) -> np.ndarray:
    """Integer code values -> float32 in [0, 1] (code / max code); float input is returned as float32."""
    if np.issubdtype(code_values.dtype, np.integer):
        return code_values.astype(np.float32) / np.float32(np.iinfo(code_values.dtype).max)
    return code_values.astype(np.float32, copy=False)


def _mitsuba():
    """Mitsuba, with a variant set (scalar_rgb) only if the process has not chosen one yet."""
    import mitsuba as mi

    if mi.variant() is None:
        mi.set_variant("scalar_rgb")
    return mi


# ---------------------------------------------------------------------------------------------------
# writing PNG
# ---------------------------------------------------------------------------------------------------


def encode_png(pixels: np.ndarray) -> bytes:
    """PNG file bytes of (H, W), (H, W, 1..4) uint8 pixels (grey, grey+alpha, RGB, RGBA)."""
    if pixels.dtype != np.uint8:
        raise ValueError(f"PNG pixels must be uint8, got {pixels.dtype}")
    if pixels.ndim == 2:
        pixels = pixels[..., np.newaxis]
    if pixels.ndim != 3 or pixels.shape[2] not in PNG_COLOR_TYPES or 0 in pixels.shape:
        raise ValueError(f"PNG pixels must be (H, W, 1..4) and non-empty, got {pixels.shape}")
    height, width, channels = pixels.shape
    # Each scanline starts with its filter type byte (0 = none).
    scanlines = np.zeros((height, 1 + width * channels), dtype=np.uint8)
    scanlines[:, 1:] = pixels.reshape(height, width * channels)
    header = struct.pack(">IIBBBBB", width, height, 8, PNG_COLOR_TYPES[channels], 0, 0, 0)
    return b"".join(
        [
            PNG_SIGNATURE,
            _png_chunk(b"IHDR", header),
            _png_chunk(b"IDAT", zlib.compress(scanlines.tobytes(), PNG_ZLIB_LEVEL)),
            _png_chunk(b"IEND", b""),
        ]
    )


def write_png(path: str | os.PathLike, pixels: np.ndarray) -> None:
    """Write (H, W[, C]) uint8 pixels as a PNG, atomically."""
    data = encode_png(pixels)
    with atomic_output_path(path) as temporary_path:
        with open(temporary_path, "wb") as stream:
            stream.write(data)


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    crc = zlib.crc32(kind + data) & 0xFFFFFFFF
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)


# ---------------------------------------------------------------------------------------------------
# sizes without decoding
# ---------------------------------------------------------------------------------------------------


def png_size(path: str | os.PathLike) -> tuple[int, int]:
    """(width, height) from the PNG IHDR chunk (the first 24 bytes)."""
    head = _read_head(path, 24)
    if len(head) < 24 or head[:8] != PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise ImageError("not a PNG file (bad signature or IHDR)", where=os.fspath(path), fix="re-export it as PNG")
    return struct.unpack(">II", head[16:24])


def jpeg_size(path: str | os.PathLike) -> tuple[int, int]:
    """(width, height) from the JPEG start-of-frame segment, without decoding."""
    width, height, _ = _jpeg_frame(path)
    return width, height


def jpeg_chroma_footprint(path: str | os.PathLike) -> tuple[int, int]:
    """(rows, columns) of full-resolution pixels that share one stored chroma sample, from the
    start-of-frame sampling factors: (2, 2) for 4:2:0, (1, 2) for 4:2:2, (1, 1) for 4:4:4 and grey."""
    _, _, sampling = _jpeg_frame(path)
    if len(sampling) < 3:
        return 1, 1
    horizontal = max(h for h, _ in sampling)
    vertical = max(v for _, v in sampling)
    chroma_h, chroma_v = sampling[1]
    return max(vertical // chroma_v, 1), max(horizontal // chroma_h, 1)


def _jpeg_frame(path: str | os.PathLike) -> tuple[int, int, list[tuple[int, int]]]:
    """(width, height, [(horizontal, vertical) sampling factor per component]) of the JPEG frame."""
    path = os.fspath(path)
    data = _read_head(path, None)
    position = 2
    if data[:2] == b"\xff\xd8":
        while position + 9 <= len(data):
            if data[position] != 0xFF:
                break
            marker = data[position + 1]
            if marker == 0xFF:  # fill byte
                position += 1
                continue
            (segment_length,) = struct.unpack(">H", data[position + 2 : position + 4])
            if marker in JPEG_SOF_MARKERS:
                height, width = struct.unpack(">HH", data[position + 5 : position + 9])
                components = data[position + 10 : position + 10 + 3 * data[position + 9]]
                sampling = [(byte >> 4, byte & 0x0F) for byte in components[1::3]]
                if not sampling or min(min(pair) for pair in sampling) < 1:
                    break
                return width, height, sampling
            position += 2 + segment_length
    raise ImageError("not a JPEG file, or no frame header found", where=path, fix="re-export it as JPEG")


def hdr_size(path: str | os.PathLike) -> tuple[int, int]:
    """(width, height) from a Radiance .hdr header (resolution line ``-Y H +X W``)."""
    path = os.fspath(path)
    lines = _read_head(path, 4096).split(b"\n")
    if not lines[0].startswith(b"#?"):
        raise ImageError("not a Radiance HDR file", where=path, fix="re-export it as .hdr or .exr")
    for line in lines[1:]:
        fields = line.split()
        if len(fields) == 4 and fields[0] in (b"-Y", b"+Y") and fields[2] in (b"+X", b"-X"):
            return int(fields[3]), int(fields[1])
    raise ImageError("Radiance HDR without a resolution line", where=path, fix="re-export the image")


def _read_head(path: str | os.PathLike, size: int | None) -> bytes:
    path = os.fspath(path)
    try:
        with open(path, "rb") as stream:
            return stream.read(-1 if size is None else size)
    except FileNotFoundError as err:
        raise ImageError("image file not found", where=path, fix="check the path") from err
    except OSError as err:
        raise ImageError(f"cannot read image ({err.strerror})", where=path, fix="check the permissions") from err
