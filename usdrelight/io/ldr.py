"""Every image file but EXR (PNG, JPEG, Radiance HDR, TIFF), read and written through OpenImageIO.

Reading gives the stored values: integer code values for 8-bit and 16-bit files, floats for HDR and
float TIFF, with no transfer function or colour conversion applied, and colour channels as stored
(no association with alpha). :mod:`usdrelight.io.image_reader` turns them into linear radiance.

Writing: 8-bit PNG (grey, grey+alpha, RGB, RGBA), atomically.
"""

from __future__ import annotations

import os

import numpy as np

from usdrelight.atomic import atomic_output_path
from usdrelight.errors import ImageError

#: OpenImageIO format name of each extension: a file whose content is another format is refused.
OIIO_FORMATS = {".png": "png", ".jpg": "jpeg", ".jpeg": "jpeg", ".hdr": "hdr", ".tif": "tiff", ".tiff": "tiff"}
#: Stored sample types read as they are; float64 is narrowed to float32, the rest is refused.
STORED_DTYPES = (np.uint8, np.uint16, np.float16, np.float32)
PNG_CHANNELS = (1, 2, 3, 4)  # grey, grey+alpha, RGB, RGBA
PNG_ZLIB_LEVEL = 6  # zlib's default: about as small as 9 for photographs, several times faster
#: libpng's PNG_FILTER_NONE: rows stored unfiltered (filter type 0), the fastest to encode.
PNG_FILTER_NONE = 0x08
#: (rows, columns) of full-resolution pixels per stored chroma sample, by OpenImageIO's
#: ``jpeg:subsampling`` name (JPEG's luma is stored at full resolution).
JPEG_CHROMA_FOOTPRINTS = {"4:4:4": (1, 1), "4:2:2": (1, 2), "4:2:0": (2, 2), "4:1:1": (1, 4)}
#: Footprint of a colour JPEG whose sampling factors OpenImageIO does not name (4:4:0 and rarer):
#: 4:2:0's, which covers 4:4:0's (2, 1).
JPEG_UNNAMED_CHROMA_FOOTPRINT = (2, 2)


# ---------------------------------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------------------------------


def read_bitmap_pixels(path: str | os.PathLike) -> np.ndarray:
    """Stored pixels of a PNG/JPEG/HDR/TIFF file: (H, W, C), C >= 1, first subimage.

    dtype is uint8 (8-bit files), uint16 (16-bit PNG/TIFF), float16 (half TIFF) or float32 (HDR,
    float TIFF; float64 TIFF is narrowed to float32). Raises ImageError if the file is missing, is
    not the format its extension names, cannot be decoded, or stores another sample type (signed or
    32-bit integers).
    """
    path = os.fspath(path)
    import OpenImageIO as oiio

    image_input = _open(path)
    try:
        stored_type = image_input.spec().format
        pixels = image_input.read_image(oiio.UNKNOWN)  # UNKNOWN: the stored type, not float
        if pixels is None or image_input.has_error:
            raise ImageError(
                f"cannot decode image ({_first_line(image_input.geterror())})",
                where=path,
                fix="the file is truncated or corrupt: re-export it",
            )
    finally:
        image_input.close()
    pixels = np.asarray(pixels)
    if pixels.dtype == np.float64:
        pixels = pixels.astype(np.float32)
    if pixels.dtype not in STORED_DTYPES:
        raise ImageError(
            f"image stores {stored_type} samples",
            where=path,
            fix="save it with 8-bit or 16-bit unsigned integer, half or float samples",
        )
    if pixels.ndim == 2:
        pixels = pixels[..., np.newaxis]
    return pixels


def code_values_to_unit(code_values: np.ndarray) -> np.ndarray:
    """Integer code values -> float32 in [0, 1] (code / max code); float input is returned as float32."""
    if np.issubdtype(code_values.dtype, np.integer):
        return code_values.astype(np.float32) / np.float32(np.iinfo(code_values.dtype).max)
    return code_values.astype(np.float32, copy=False)


def bitmap_size(path: str | os.PathLike) -> tuple[int, int]:
    """(width, height) in pixels of a PNG/JPEG/HDR/TIFF file's first subimage, from its header.

    Raises ImageError as :func:`read_bitmap_pixels` does for a missing file or another format.
    """
    image_input = _open(os.fspath(path))
    try:
        spec = image_input.spec()
        return spec.width, spec.height
    finally:
        image_input.close()


def jpeg_chroma_footprint(path: str | os.PathLike) -> tuple[int, int]:
    """(rows, columns) of full-resolution pixels that share one stored chroma sample of a JPEG:
    (2, 2) for 4:2:0, (1, 2) for 4:2:2, (1, 4) for 4:1:1, (1, 1) for 4:4:4 and grey.

    Read from OpenImageIO's ``jpeg:subsampling``; a colour JPEG whose sampling OpenImageIO does not
    name gets :data:`JPEG_UNNAMED_CHROMA_FOOTPRINT`.
    """
    image_input = _open(os.fspath(path))
    try:
        spec = image_input.spec()
        subsampling = spec.get_string_attribute("jpeg:subsampling")
    finally:
        image_input.close()
    if spec.nchannels < 3:
        return 1, 1
    return JPEG_CHROMA_FOOTPRINTS.get(subsampling, JPEG_UNNAMED_CHROMA_FOOTPRINT)


def _open(path: str):
    """An OpenImageIO ImageInput of ``path``, its header read; ImageError if the file is missing,
    cannot be opened, or holds another format than its extension names."""
    import OpenImageIO as oiio

    if not os.path.isfile(path):
        raise ImageError("image file not found", where=path, fix="check the path")
    expected = OIIO_FORMATS.get(os.path.splitext(path)[1].lower())
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)  # colour as stored, not multiplied by alpha
    image_input = oiio.ImageInput.open(path, config)
    if image_input is None:
        raise ImageError(
            f"cannot open image ({_first_line(oiio.geterror())})",
            where=path,
            fix="the file is truncated, corrupt or not an image: re-export it",
        )
    if expected is not None and image_input.format_name() != expected:
        found = image_input.format_name()
        image_input.close()
        raise ImageError(
            f"file holds a {found} image, not {expected}",
            where=path,
            fix=f"rename it with a .{found} extension or re-export it as {expected}",
        )
    return image_input


def _first_line(message: str) -> str:
    return message.strip().splitlines()[0] if message.strip() else "no reason given"


# ---------------------------------------------------------------------------------------------------
# writing PNG
# ---------------------------------------------------------------------------------------------------


def write_png(path: str | os.PathLike, pixels: np.ndarray) -> None:
    """Write (H, W) or (H, W, C) uint8 pixels, C in 1..4 (grey, grey+alpha, RGB, RGBA), as an 8-bit
    PNG, atomically. Colour is written as given (not divided by alpha).

    Raises ValueError for another dtype or shape, OSError if OpenImageIO cannot write the file.
    """
    import OpenImageIO as oiio

    if pixels.dtype != np.uint8:
        raise ValueError(f"PNG pixels must be uint8, got {pixels.dtype}")
    if pixels.ndim == 2:
        pixels = pixels[..., np.newaxis]
    if pixels.ndim != 3 or pixels.shape[2] not in PNG_CHANNELS or 0 in pixels.shape:
        raise ValueError(f"PNG pixels must be (H, W, 1..4) and non-empty, got {pixels.shape}")
    height, width, channels = pixels.shape
    spec = oiio.ImageSpec(width, height, channels, oiio.UINT8)
    spec.attribute("oiio:UnassociatedAlpha", 1)
    spec.attribute("png:compressionLevel", PNG_ZLIB_LEVEL)
    spec.attribute("png:filter", PNG_FILTER_NONE)
    with atomic_output_path(path) as temporary_path:
        image_output = oiio.ImageOutput.create("png")
        if image_output is None:
            raise OSError(f"{os.fspath(path)}: OpenImageIO has no PNG writer ({oiio.geterror()})")
        try:
            written = image_output.open(temporary_path, spec) and image_output.write_image(
                np.ascontiguousarray(pixels)
            )
            error = "" if written else image_output.geterror()
        finally:
            image_output.close()
        if not written:
            raise OSError(f"{os.fspath(path)}: cannot write PNG ({_first_line(error)})")
