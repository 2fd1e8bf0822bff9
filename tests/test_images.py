"""Image I/O, colour management and previews, with real files written and read back."""

from __future__ import annotations

import os
import struct
import warnings
import zlib

import numpy as np
import pytest

from usdrelight.errors import ImageError
from usdrelight.io import color, exr, image_reader as io, ldr, preview

SRGB_EOTF_TOLERANCE = 1e-3
HALF_RELATIVE_TOLERANCE = 1e-3  # half has 11 significant bits: relative error <= 2**-11
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def srgb_eotf(encoded: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB decoding, encoded [0, 1] -> linear [0, 1]."""
    return np.where(encoded <= 0.04045, encoded / 12.92, ((encoded + 0.055) / 1.055) ** 2.4)


def decode_png_filter0(data: bytes) -> np.ndarray:
    """Minimal decoder for 8-bit, non-interlaced PNGs with filter type 0 (what ldr.write_png writes)."""
    assert data[:8] == PNG_SIGNATURE
    position, idat, header = 8, b"", None
    while position < len(data):
        (length,) = struct.unpack(">I", data[position : position + 4])
        kind = data[position + 4 : position + 8]
        body = data[position + 8 : position + 8 + length]
        assert zlib.crc32(kind + body) & 0xFFFFFFFF == struct.unpack(">I", data[position + 8 + length : position + 12 + length])[0]
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat += body
        position += 12 + length
    width, height, bit_depth, color_type, _, _, interlace = header
    assert bit_depth == 8 and interlace == 0
    channels = {0: 1, 4: 2, 2: 3, 6: 4}[color_type]
    rows = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(height, 1 + width * channels)
    assert (rows[:, 0] == 0).all()
    return rows[:, 1:].reshape(height, width, channels)


@pytest.fixture
def rng():
    return np.random.default_rng(7)


# ---------------------------------------------------------------------------------------------------
# EXR
# ---------------------------------------------------------------------------------------------------


def test_exr_float_round_trip_is_exact(tmp_path, rng):
    rgb = rng.uniform(0, 1000, (6, 9, 3)).astype(np.float32)
    path = tmp_path / "float.exr"
    exr.write_exr(path, rgb, header={"usdrelight:note": "probe 1", "frame": 12, "gain": 1.5})
    image = exr.read_exr(path)
    np.testing.assert_array_equal(image.rgb(), rgb)
    assert image.rgb().dtype == np.float32
    assert image.header["usdrelight:note"] == "probe 1"
    assert image.header["frame"] == 12 and image.header["gain"] == 1.5
    assert image.header["compression"] == exr.COMPRESSIONS["zip"]
    assert exr.exr_size(path) == (9, 6)


def test_exr_half_round_trip(tmp_path, rng):
    rgb = rng.uniform(0.01, 100, (5, 4, 3)).astype(np.float32)
    path = tmp_path / "half.exr"
    exr.write_exr(path, rgb, half=True)
    import OpenEXR

    assert OpenEXR.File(str(path)).channels()["RGB"].pixels.dtype == np.float16  # stored as half
    np.testing.assert_allclose(exr.read_exr(path).rgb(), rgb, rtol=HALF_RELATIVE_TOLERANCE)


def test_exr_rgba_and_extra_channels(tmp_path, rng):
    rgba = rng.uniform(0, 1, (4, 5, 4)).astype(np.float32)
    triangle = np.arange(20, dtype=np.uint32).reshape(4, 5) + 2**30  # beyond float32's exact ints
    probe_x = rng.uniform(-1, 1, (4, 5))  # float64: stored as float32
    path = tmp_path / "extra.exr"
    exr.write_exr(path, {"RGBA": rgba, "triangle": triangle, "probe_x": probe_x})
    image = exr.read_exr(path)
    assert set(image.channels) == {"R", "G", "B", "A", "triangle", "probe_x"}
    np.testing.assert_array_equal(image.rgba(), rgba)
    np.testing.assert_array_equal(image.channels["triangle"], triangle)
    np.testing.assert_array_equal(image.channels["probe_x"], probe_x.astype(np.float32))
    assert image.has("probe_x") and not image.has("Z")


def test_exr_rgba_defaults_alpha_to_one(tmp_path, rng):
    path = tmp_path / "rgb.exr"
    exr.write_exr(path, rng.uniform(0, 1, (3, 3, 3)))
    assert (exr.read_exr(path).rgba()[..., 3] == 1).all()


def test_exr_non_contiguous_views_are_written_correctly(tmp_path, rng):
    base = rng.uniform(0, 1, (7, 5, 3)).astype(np.float32)
    transposed = base.transpose(1, 0, 2)  # (5, 7, 3) view with swapped strides
    strided = base[::2, :, 0]  # (4, 5) view with a row step
    assert not transposed.flags.c_contiguous and not strided.flags.c_contiguous
    path = tmp_path / "views.exr"
    exr.write_exr(path, {"RGB": transposed, "mask": base[::-1, :, 1].T})
    np.testing.assert_array_equal(exr.read_exr(path).rgb(), transposed)
    np.testing.assert_array_equal(exr.read_exr(path).channels["mask"], base[::-1, :, 1].T)
    exr.write_exr(path, {"strided": strided})
    np.testing.assert_array_equal(exr.read_exr(path).channels["strided"], strided)


def test_atomic_write_replaces_and_leaves_no_temporary_files(tmp_path, rng):
    path = tmp_path / "atomic.exr"
    exr.write_exr(path, np.zeros((2, 2, 3), np.float32))
    inode_before = os.stat(path).st_ino
    exr.write_exr(path, np.ones((2, 2, 3), np.float32))
    assert os.stat(path).st_ino != inode_before  # a new file was renamed over the old one
    assert (exr.read_exr(path).rgb() == 1).all()
    ldr.write_png(tmp_path / "atomic.png", np.zeros((2, 2, 3), np.uint8))
    assert sorted(os.listdir(tmp_path)) == ["atomic.exr", "atomic.png"]


def test_failed_write_keeps_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "keep.exr"
    exr.write_exr(path, np.full((2, 2, 3), 3.0, np.float32))
    with pytest.raises(ValueError):
        exr.write_exr(path, {"R": np.zeros((2, 2)), "G": np.zeros((3, 3))})
    with pytest.raises(ZeroDivisionError):
        with exr.atomic_output_path(path) as temporary_path:
            open(temporary_path, "wb").write(b"partial")
            raise ZeroDivisionError
    assert os.listdir(tmp_path) == ["keep.exr"]
    assert (exr.read_exr(path).rgb() == 3).all()


def test_truncated_exr_raises_image_error_naming_the_file(tmp_path, rng):
    path = tmp_path / "truncated.exr"
    exr.write_exr(path, rng.uniform(0, 1, (64, 64, 3)))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ImageError) as caught:
        exr.read_exr(path)
    assert str(path) in str(caught.value) and caught.value.where == str(path)
    with pytest.raises(ImageError):
        io.check_readable(path)


def test_not_an_exr_and_missing_file_raise_image_error(tmp_path):
    text = tmp_path / "text.exr"
    text.write_text("not an image")
    with pytest.raises(ImageError, match="not an OpenEXR"):
        exr.read_exr(text)
    missing = tmp_path / "missing.exr"
    for read in (exr.read_exr, io.read_image, io.check_readable, io.image_size):
        with pytest.raises(ImageError, match="not found") as caught:
            read(missing)
        assert caught.value.where == str(missing)
    with pytest.raises(ImageError, match="not found"):
        io.read_image(tmp_path / "missing.png")


def test_wrong_channels_raise_image_error(tmp_path):
    path = tmp_path / "depth.exr"
    exr.write_exr(path, {"Z": np.zeros((3, 3)), "probe_x": np.zeros((3, 3))})
    for read in (io.read_image, io.check_readable):
        with pytest.raises(ImageError, match="no R, G, B") as caught:
            read(path)
        assert caught.value.where == str(path)
    with pytest.raises(ImageError, match="no channel"):
        exr.read_exr(path).rgb()
    with pytest.raises(ValueError):
        exr.write_exr(tmp_path / "two.exr", np.zeros((3, 3, 2)))


# ---------------------------------------------------------------------------------------------------
# colour
# ---------------------------------------------------------------------------------------------------


def test_canonical_names_and_aliases():
    assert color.canonical_color_space("lin_rec709") == "Linear Rec.709 (sRGB)"
    assert color.canonical_color_space("srgb_tx") == "sRGB Encoded Rec.709 (sRGB)"
    assert color.canonical_color_space("ACEScg") == "ACEScg"
    assert "ACEScg" in color.valid_color_space_names()
    assert color.get_config() is color.get_config()


@pytest.mark.parametrize("name", ["rec709ish", "sRGB - Display"])
def test_unknown_color_space_lists_valid_names(name):
    with pytest.raises(ImageError) as caught:
        color.canonical_color_space(name)
    message = str(caught.value)
    assert name in message
    assert all(valid in message for valid in color.valid_color_space_names())


def test_unknown_color_space_on_read_names_the_file(tmp_path):
    path = tmp_path / "plate.exr"
    exr.write_exr(path, np.zeros((2, 2, 3)))
    with pytest.raises(ImageError, match="ACEScg") as caught:
        io.read_image(path, color_space="linear-ish")
    assert caught.value.where == str(path)


def test_acescg_round_trip_and_known_primaries(rng):
    pixels = rng.uniform(0, 4, (8, 8, 3)).astype(np.float32)
    round_trip = color.from_working(color.to_working(pixels, "ACEScg"), "ACEScg")
    np.testing.assert_allclose(round_trip, pixels, atol=1e-5)
    # White stays white (both D65-adapted); pure Rec.709 red is inside AP1: all components >= 0.
    white = color.from_working(np.ones((1, 1, 3), np.float32), "ACEScg")
    np.testing.assert_allclose(white, 1.0, atol=1e-4)
    red_in_ap1 = color.from_working(np.array([[[1.0, 0, 0]]], np.float32), "ACEScg")
    assert (red_in_ap1 >= 0).all() and red_in_ap1[0, 0, 0] < 1


def test_working_space_fast_path_returns_input():
    pixels = np.ones((2, 2, 3), np.float32)
    assert color.to_working(pixels, "Linear Rec.709 (sRGB)") is pixels
    assert color.from_working(pixels, "lin_rec709") is pixels


# ---------------------------------------------------------------------------------------------------
# 8-bit images and read_image
# ---------------------------------------------------------------------------------------------------


def all_codes_png(path) -> np.ndarray:
    """Write a 16x16 RGB PNG holding every 8-bit code value once per channel; return the codes."""
    codes = np.arange(256, dtype=np.uint8).reshape(16, 16)
    pixels = np.stack([codes, codes[::-1], codes.T], axis=-1)
    ldr.write_png(path, pixels)
    return pixels


def test_read_bitmap_pixels_gives_raw_code_values(tmp_path):
    pixels = all_codes_png(tmp_path / "codes.png")
    stored = ldr.read_bitmap_pixels(tmp_path / "codes.png")
    assert stored.dtype == np.uint8
    np.testing.assert_array_equal(stored, pixels)


def test_png_encoder_round_trips_through_our_decoder(tmp_path, rng):
    for channels in (1, 3, 4):
        pixels = rng.integers(0, 256, (5, 7, channels), dtype=np.uint8)
        path = tmp_path / f"c{channels}.png"
        ldr.write_png(path, pixels)
        np.testing.assert_array_equal(decode_png_filter0(path.read_bytes()), pixels)
        assert io.image_size(path) == (7, 5)


def test_srgb_png_linearises_to_the_analytic_eotf(tmp_path):
    path = tmp_path / "codes.png"
    pixels = all_codes_png(path)
    image = io.read_image(path)
    assert image.source_color_space == "sRGB Encoded Rec.709 (sRGB)"
    assert image.rgb.dtype == np.float32 and image.rgb.shape == (16, 16, 3)
    np.testing.assert_allclose(image.rgb, srgb_eotf(pixels / 255.0), atol=SRGB_EOTF_TOLERANCE)


def test_saturation_mask(tmp_path):
    pixels = np.full((4, 4, 3), 128, np.uint8)
    pixels[0, 0] = (io.SATURATION_CODE_VALUE, 10, 10)  # one clipped channel is enough
    pixels[1, 1] = (io.SATURATION_CODE_VALUE - 1,) * 3  # just below: valid
    pixels[2, 2, 2] = 255
    path = tmp_path / "clipped.png"
    ldr.write_png(path, pixels)
    image = io.read_image(path)
    expected_invalid = np.zeros((4, 4), bool)
    expected_invalid[0, 0] = expected_invalid[2, 2] = True
    np.testing.assert_array_equal(~image.valid, expected_invalid)
    assert image.saturated_fraction == pytest.approx(2 / 16)


def test_transparent_pixels_are_invalid_and_grey_is_replicated(tmp_path):
    pixels = np.full((2, 3, 2), 100, np.uint8)
    pixels[0, 0, 1] = 0
    path = tmp_path / "grey_alpha.png"
    ldr.write_png(path, pixels)
    image = io.read_image(path)
    assert image.valid.sum() == 5 and not image.valid[0, 0]
    assert np.allclose(image.rgb, image.rgb[..., :1])


def test_jpeg_written_by_mitsuba_reads_back(tmp_path):
    import mitsuba as mi

    path = tmp_path / "photo.jpg"
    mi.Bitmap(np.full((6, 10, 3), 200, np.uint8)).write(str(path))
    assert io.image_size(path) == (10, 6)
    image = io.read_image(path)
    np.testing.assert_allclose(image.rgb, srgb_eotf(200 / 255), atol=0.02)  # JPEG is lossy


def test_nonfinite_pixels_are_masked_with_a_warning(tmp_path):
    rgb = np.ones((4, 4, 3), np.float32)
    rgb[0, 0, 1] = np.nan
    rgb[3, 2, 0] = np.inf
    path = tmp_path / "nan.exr"
    exr.write_exr(path, rgb)
    with pytest.warns(RuntimeWarning, match="12.5% of pixels are NaN/Inf"):
        image = io.read_image(path)
    assert image.nonfinite_fraction == pytest.approx(2 / 16)
    assert not image.valid[0, 0] and not image.valid[3, 2] and image.valid.sum() == 14
    assert np.isfinite(image.rgb).all() and (image.rgb[0, 0] == 0).all()


def test_exr_auto_is_working_space_and_explicit_space_converts(tmp_path, rng):
    rgb = rng.uniform(0, 2, (3, 4, 3)).astype(np.float32)
    path = tmp_path / "plate.exr"
    exr.write_exr(path, rgb)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        image = io.read_image(path)
    assert image.source_color_space == "Linear Rec.709 (sRGB)"
    np.testing.assert_array_equal(image.rgb, rgb)
    assert image.valid.all() and image.saturated_fraction == 0
    acescg = io.read_image(path, color_space="ACEScg")
    np.testing.assert_allclose(acescg.rgb, color.to_working(rgb, "ACEScg"))


def test_unknown_extension_raises_image_error(tmp_path):
    path = tmp_path / "image.bmp"
    path.write_bytes(b"BM")
    for read in (io.read_image, io.image_size, io.check_readable):
        with pytest.raises(ImageError, match="unsupported image extension"):
            read(path)


def test_corrupt_png_raises_image_error(tmp_path):
    path = tmp_path / "broken.png"
    ldr.write_png(path, np.zeros((8, 8, 3), np.uint8))
    path.write_bytes(path.read_bytes()[:30])
    with pytest.raises(ImageError) as caught:
        io.read_image(path)
    assert caught.value.where == str(path)


def test_radiance_hdr_size_and_read(tmp_path, rng):
    import mitsuba as mi

    rgb = rng.uniform(0.1, 10, (5, 8, 3)).astype(np.float32)
    path = tmp_path / "env.hdr"
    mi.Bitmap(rgb).write(str(path))
    assert io.image_size(path) == (8, 5)
    # RGBE: one shared exponent, 8-bit mantissas: error up to ~1/128 of the pixel's largest channel
    np.testing.assert_allclose(io.read_image(path).rgb, rgb, atol=rgb.max() / 128)


# ---------------------------------------------------------------------------------------------------
# previews
# ---------------------------------------------------------------------------------------------------


def test_preview_png_size_and_monotonic_tone_curve(tmp_path):
    ramp = np.geomspace(1e-3, 1e3, 64, dtype=np.float32)
    rgb = np.repeat(np.tile(ramp, (3, 1))[..., np.newaxis], 3, axis=-1)  # (3, 64, 3) grey ramp
    path = tmp_path / "preview.png"
    preview.write_preview_png(path, rgb)
    decoded = decode_png_filter0(path.read_bytes())
    assert decoded.shape == (3, 64, 3)
    np.testing.assert_array_equal(ldr.read_bitmap_pixels(path), decoded)
    grey = decoded[1, :, 1].astype(int)
    assert (np.diff(grey) >= 0).all() and grey[0] < 10 and grey[-1] > 240
    # Exposure +1 stop brightens.
    preview.write_preview_png(path, rgb, exposure=1.0)
    assert (decode_png_filter0(path.read_bytes())[1, :, 1].astype(int) >= grey).all()


def test_preview_mask_shows_a_checkerboard(tmp_path):
    rgb = np.zeros((16, 16, 3), np.float32)
    mask = np.ones((16, 16), bool)
    mask[:, 8:] = False
    path = tmp_path / "masked.png"
    preview.write_preview_png(path, rgb, mask=mask)
    decoded = decode_png_filter0(path.read_bytes())
    assert (decoded[:, :8] == 0).all()
    assert len(np.unique(decoded[:, 8:, 0])) == 2  # two checker greys


def test_auto_exposure_places_the_band_at_mid_grey(rng):
    luminance = rng.uniform(0.5, 2.0, (32, 32)).astype(np.float32)
    rgb = np.repeat(luminance[..., np.newaxis], 3, axis=-1)
    stops = preview.auto_exposure(rgb)
    band = luminance[(luminance >= np.percentile(luminance, 50)) & (luminance <= np.percentile(luminance, 90))]
    assert band.mean() * 2**stops == pytest.approx(preview.MID_GREY, rel=1e-4)
    assert preview.auto_exposure(np.zeros((4, 4, 3))) == 0.0
    assert preview.auto_exposure(rgb * 4, mask=np.ones((32, 32), bool)) == pytest.approx(stops - 2, abs=1e-4)


def test_false_color_png(tmp_path):
    scalar = np.tile(np.linspace(0, 1, 32, dtype=np.float32), (4, 1))
    scalar[0, 0] = np.nan
    path = tmp_path / "error.png"
    vmin, vmax = preview.write_false_color_png(path, scalar, vmin=0.0, vmax=1.0)
    assert (vmin, vmax) == (0.0, 1.0)
    decoded = decode_png_filter0(path.read_bytes()).astype(float)
    assert decoded.shape == (4, 32, 3)
    lightness = decoded[1] @ [0.2126, 0.7152, 0.0722]
    assert (np.diff(lightness) > 0).all()  # viridis is monotonic in lightness
    assert decoded[0, 0, 0] == decoded[0, 0, 1] == decoded[0, 0, 2]  # NaN shown as grey checker
    scalar[3, 31] = 1000.0  # one outlier must not squash the colour range
    default_range = preview.write_false_color_png(path, scalar)
    assert 0.0 <= default_range[0] < 0.05 and 0.95 < default_range[1] <= 1.0


def test_block_relative_error_is_the_mean_error_of_whole_blocks_inside_the_mask():
    """compare.block_relative_error on a 16 x 24 image: blocks 8 x 8; the left block's render is 10 %
    bright, the middle one exact, the right one only half inside the mask (not scored); per-pixel
    noise of zero mean inside a block averages out."""
    from usdrelight.io import compare

    rng = np.random.default_rng(2)
    photo = np.full((16, 24, 3), 0.5)
    rendered = photo.copy()
    rendered[:, :8] *= 1.1
    noise = rng.normal(0.0, 0.05, (16, 24, 1))
    noise -= noise.reshape(2, 8, 3, 8, 1).mean(axis=(1, 3), keepdims=True).repeat(8, 1).repeat(8, 3).reshape(16, 24, 1)
    rendered[:, 8:16] += noise[:, 8:16]
    mask = np.ones((16, 24), dtype=bool)
    mask[:, 20:] = False
    assert compare.block_relative_error(rendered, photo, mask) == pytest.approx((0.1 + 0.1 + 0.0 + 0.0) / 4)
    assert np.isnan(compare.block_relative_error(rendered, photo, np.zeros((16, 24), bool)))


def test_clipped_disc_in_a_jpeg_is_masked_and_the_far_background_is_not(tmp_path):
    """A warm highlight clipped in red (a disc), written as the JPEG views are (Mitsuba's Bitmap,
    quality 95, 4:2:0 chroma): the reader masks every disc pixel, though JPEG decodes some of them
    below SATURATION_CODE_VALUE, and no pixel farther than one 16 x 16 macroblock from the disc."""
    import mitsuba as mi

    from usdrelight.samplegen.ldr_views import JPEG_QUALITY

    ys, xs = np.mgrid[0:64, 0:64]
    distance = np.hypot(ys + 0.5 - 29.3, xs + 0.5 - 34.6)
    disc = distance <= 11.0
    pixels = np.empty((64, 64, 3), np.uint8)
    pixels[:] = (120, 96, 80)
    pixels[disc] = (255, 214, 170)
    path = tmp_path / "highlight.jpg"
    mi.Bitmap(pixels, mi.Bitmap.PixelFormat.RGB).write(str(path), mi.Bitmap.FileFormat.JPEG, JPEG_QUALITY)
    assert ldr.jpeg_chroma_footprint(path) == (2, 2)
    decoded = ldr.read_bitmap_pixels(path)
    assert (decoded[disc].max(axis=-1) < io.SATURATION_CODE_VALUE).any()  # the lossless rule would miss these
    image = io.read_image(path)
    assert not image.valid[disc].any()
    assert image.valid[distance > 11.0 + 16].all()


def test_jpeg_chroma_footprint_of_a_grey_jpeg_is_one_pixel(tmp_path):
    import mitsuba as mi

    path = tmp_path / "grey.jpg"
    mi.Bitmap(np.full((8, 8, 1), 200, np.uint8), mi.Bitmap.PixelFormat.Y).write(str(path), mi.Bitmap.FileFormat.JPEG, 95)
    assert ldr.jpeg_chroma_footprint(path) == (1, 1)
    assert io.image_size(path) == (8, 8)


# ---------------------------------------------------------------------------------------------------
# TIFF input, the PNG writer and sizes (OpenImageIO)
# ---------------------------------------------------------------------------------------------------

#: Largest |difference| between the albedos authored from EXR and from float TIFF input images.
ALBEDO_FORMAT_TOLERANCE = 1e-5


def write_tiff(path, pixels: np.ndarray) -> None:
    """Write (H, W, C) pixels as a TIFF with OpenImageIO, storing the array's own sample type
    (uint8, uint16, int16, float16 or float32); alpha (C = 2 or 4) stays unassociated."""
    import OpenImageIO as oiio

    sample_types = {np.uint8: oiio.UINT8, np.uint16: oiio.UINT16, np.int16: oiio.INT16,
                    np.float16: oiio.HALF, np.float32: oiio.FLOAT}
    height, width, channels = pixels.shape
    spec = oiio.ImageSpec(width, height, channels, sample_types[pixels.dtype.type])
    spec.attribute("oiio:UnassociatedAlpha", 1)
    if pixels.dtype == np.float16:
        spec.attribute("tiff:half", 1)  # else OpenImageIO's TIFF writer widens half to float
    output = oiio.ImageOutput.create(str(path))
    assert output.open(str(path), spec) and output.write_image(np.ascontiguousarray(pixels)), output.geterror()
    output.close()


def stored_tiff_type(path) -> str:
    import OpenImageIO as oiio

    image_input = oiio.ImageInput.open(str(path))
    try:
        return str(image_input.spec().format)
    finally:
        image_input.close()


def write_png16(path, pixels: np.ndarray) -> None:
    """Write (H, W, 3) uint16 code values as a 16-bit PNG (OpenImageIO; write_png is 8-bit only)."""
    import OpenImageIO as oiio

    height, width, channels = pixels.shape
    output = oiio.ImageOutput.create(str(path))
    assert output.open(str(path), oiio.ImageSpec(width, height, channels, oiio.UINT16))
    assert output.write_image(np.ascontiguousarray(pixels)), output.geterror()
    output.close()


def test_8bit_tiff_reads_like_the_png_of_the_same_codes(tmp_path):
    pixels = all_codes_png(tmp_path / "codes.png")
    write_tiff(tmp_path / "codes.tif", pixels)
    assert stored_tiff_type(tmp_path / "codes.tif") == "uint8"
    np.testing.assert_array_equal(ldr.read_bitmap_pixels(tmp_path / "codes.tif"), pixels)
    tiff, png = io.read_image(tmp_path / "codes.tif"), io.read_image(tmp_path / "codes.png")
    assert tiff.source_color_space == png.source_color_space == "sRGB Encoded Rec.709 (sRGB)"
    np.testing.assert_allclose(tiff.rgb, srgb_eotf(pixels / 255.0), atol=SRGB_EOTF_TOLERANCE)
    np.testing.assert_array_equal(tiff.rgb, png.rgb)
    np.testing.assert_array_equal(tiff.valid, png.valid)
    assert tiff.saturated_fraction == png.saturated_fraction > 0  # codes 250..255 are clipped


def test_16bit_tiff_reads_like_the_16bit_png_of_the_same_codes(tmp_path, rng):
    codes = rng.integers(0, 64250, (6, 9, 3), dtype=np.uint16)
    codes[0, 0], codes[0, 1] = (0, 1, 2), (64249, 65535 // 2, 257)  # extremes kept valid
    write_tiff(tmp_path / "codes.tiff", codes)
    write_png16(tmp_path / "codes.png", codes)
    assert stored_tiff_type(tmp_path / "codes.tiff") == "uint16"
    tiff, png = io.read_image(tmp_path / "codes.tiff"), io.read_image(tmp_path / "codes.png")
    assert tiff.source_color_space == "sRGB Encoded Rec.709 (sRGB)"
    np.testing.assert_allclose(tiff.rgb, srgb_eotf(codes / 65535.0), atol=SRGB_EOTF_TOLERANCE)
    np.testing.assert_array_equal(tiff.rgb, png.rgb)
    assert tiff.valid.all() and tiff.saturated_fraction == 0
    linear = io.read_image(tmp_path / "codes.tiff", color_space="lin_rec709")
    np.testing.assert_allclose(linear.rgb, codes / 65535.0, rtol=1e-6)  # code / 65535, no transfer


def test_saturated_tiff_codes_are_masked_as_for_png(tmp_path):
    full_scale = {np.uint8: 255, np.uint16: 65535}
    for dtype, scale in full_scale.items():
        threshold = io.SATURATION_CODE_VALUE * scale // 255  # 250 of 255, 64250 of 65535
        pixels = np.full((4, 4, 3), scale // 2, dtype)
        pixels[0, 0] = (threshold, 10, 10)  # one clipped channel is enough
        pixels[1, 1] = (threshold - 1,) * 3  # just below: valid
        pixels[2, 2, 2] = scale
        path = tmp_path / f"clipped_{np.dtype(dtype).name}.tif"
        write_tiff(path, pixels)
        image = io.read_image(path)
        expected_invalid = np.zeros((4, 4), bool)
        expected_invalid[0, 0] = expected_invalid[2, 2] = True
        np.testing.assert_array_equal(~image.valid, expected_invalid)
        assert image.saturated_fraction == pytest.approx(2 / 16)


def test_float_tiffs_read_like_the_exr_of_the_same_array(tmp_path, rng):
    rgb = rng.uniform(0, 1000, (6, 9, 3)).astype(np.float32)  # scene-linear: far above 1, unmasked
    rgb[0, 0] = (0.0, 1e-3, 4.0e4)  # half-normal values: relative error <= 2**-11
    write_tiff(tmp_path / "float.tif", rgb)
    exr.write_exr(tmp_path / "float.exr", rgb)
    assert stored_tiff_type(tmp_path / "float.tif") == "float"
    tiff, from_exr = io.read_image(tmp_path / "float.tif"), io.read_image(tmp_path / "float.exr")
    assert tiff.source_color_space == from_exr.source_color_space == "Linear Rec.709 (sRGB)"
    np.testing.assert_array_equal(tiff.rgb, rgb)
    np.testing.assert_array_equal(tiff.rgb, from_exr.rgb)
    assert tiff.valid.all() and tiff.saturated_fraction == 0
    acescg = io.read_image(tmp_path / "float.tif", color_space="ACEScg")
    np.testing.assert_array_equal(acescg.rgb, io.read_image(tmp_path / "float.exr", color_space="ACEScg").rgb)

    half = rgb.astype(np.float16)
    write_tiff(tmp_path / "half.tif", half)
    exr.write_exr(tmp_path / "half.exr", rgb, half=True)
    assert stored_tiff_type(tmp_path / "half.tif") == "half"
    assert ldr.read_bitmap_pixels(tmp_path / "half.tif").dtype == np.float16
    half_tiff = io.read_image(tmp_path / "half.tif")
    assert half_tiff.source_color_space == "Linear Rec.709 (sRGB)"
    np.testing.assert_allclose(half_tiff.rgb, rgb, rtol=HALF_RELATIVE_TOLERANCE)
    np.testing.assert_array_equal(half_tiff.rgb, io.read_image(tmp_path / "half.exr").rgb)


def test_float_tiff_alpha_nonfinite_and_grey(tmp_path, rng):
    rgba = rng.uniform(0.1, 2, (3, 4, 4)).astype(np.float32)
    rgba[0, 0, 3] = 0.0
    rgba[2, 3, 1] = np.nan
    write_tiff(tmp_path / "rgba.tif", rgba)
    with pytest.warns(RuntimeWarning, match="NaN/Inf"):
        image = io.read_image(tmp_path / "rgba.tif")
    assert not image.valid[0, 0] and not image.valid[2, 3] and image.valid.sum() == 10
    np.testing.assert_array_equal(image.rgb[0, 0], rgba[0, 0, :3])  # colour kept where alpha is 0
    grey = rng.integers(0, 60000, (3, 4, 1), dtype=np.uint16)
    write_tiff(tmp_path / "grey.tif", grey)
    image = io.read_image(tmp_path / "grey.tif")
    np.testing.assert_allclose(image.rgb, np.repeat(srgb_eotf(grey / 65535.0), 3, axis=-1), atol=SRGB_EOTF_TOLERANCE)


def test_unsupported_or_broken_tiffs_raise_image_errors_naming_the_file(tmp_path):
    signed = tmp_path / "signed.tif"
    write_tiff(signed, np.zeros((2, 2, 3), np.int16))
    for read in (io.read_image, io.check_readable):
        with pytest.raises(ImageError, match="int16 samples") as caught:
            read(signed)
        assert caught.value.where == str(signed) and "8-bit or 16-bit" in caught.value.fix
    text = tmp_path / "text.tiff"
    text.write_text("not an image")
    for read in (io.read_image, io.check_readable, io.image_size):
        with pytest.raises(ImageError, match="cannot open image") as caught:
            read(text)
        assert caught.value.where == str(text) and caught.value.fix
    truncated = tmp_path / "truncated.tif"
    write_tiff(truncated, np.random.default_rng(1).uniform(0, 1, (64, 64, 3)).astype(np.float32))
    truncated.write_bytes(truncated.read_bytes()[: truncated.stat().st_size // 2])
    with pytest.raises(ImageError, match="cannot decode image") as caught:
        io.read_image(truncated)
    assert caught.value.where == str(truncated)


def test_truncated_jpeg_raises_image_error(tmp_path, rng):
    """libjpeg decodes a JPEG cut short with a warning, filling the missing rows: refused."""
    import mitsuba as mi

    path = tmp_path / "cut.jpg"
    mi.Bitmap(rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)).write(str(path))
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    for read in (io.read_image, io.check_readable):
        with pytest.raises(ImageError, match="cannot decode image") as caught:
            read(path)
        assert caught.value.where == str(path)


def test_a_file_of_another_format_than_its_extension_is_refused(tmp_path):
    import mitsuba as mi

    path = tmp_path / "photo.png"
    mi.Bitmap(np.full((4, 4, 3), 100, np.uint8)).write(str(tmp_path / "photo.jpg"))
    os.replace(tmp_path / "photo.jpg", path)
    for read in (io.read_image, io.image_size, io.check_readable):
        with pytest.raises(ImageError, match="holds a jpeg image, not png") as caught:
            read(path)
        assert caught.value.where == str(path)


def test_png_writer_round_trips_through_oiio_and_mitsuba(tmp_path, rng):
    import mitsuba as mi
    import OpenImageIO as oiio

    for channels in (1, 2, 3, 4):
        pixels = rng.integers(0, 256, (5, 7, channels), dtype=np.uint8)
        if channels in (2, 4):
            pixels[0, :, -1] = 0  # transparent pixels keep their colour (not premultiplied)
        path = tmp_path / f"c{channels}.png"
        ldr.write_png(path, pixels)
        config = oiio.ImageSpec()
        config.attribute("oiio:UnassociatedAlpha", 1)
        image_input = oiio.ImageInput.open(str(path), config)
        assert image_input.spec().format == oiio.UINT8 and image_input.spec().nchannels == channels
        np.testing.assert_array_equal(image_input.read_image(oiio.UNKNOWN).reshape(pixels.shape), pixels)
        image_input.close()
        np.testing.assert_array_equal(np.array(mi.Bitmap(str(path))).reshape(pixels.shape), pixels)
    ldr.write_png(tmp_path / "2d.png", pixels[..., 0])
    np.testing.assert_array_equal(decode_png_filter0((tmp_path / "2d.png").read_bytes())[..., 0], pixels[..., 0])


def test_png_writer_refuses_other_types_and_shapes(tmp_path):
    for bad in (np.zeros((2, 2, 3), np.uint16), np.zeros((2, 2, 5), np.uint8), np.zeros((0, 2, 3), np.uint8)):
        with pytest.raises(ValueError):
            ldr.write_png(tmp_path / "bad.png", bad)
    assert not os.listdir(tmp_path)


def test_sizes_of_png_jpeg_hdr_and_tiff(tmp_path):
    import mitsuba as mi

    width, height = 11, 6
    ldr.write_png(tmp_path / "a.png", np.zeros((height, width, 3), np.uint8))
    mi.Bitmap(np.zeros((height, width, 3), np.uint8)).write(str(tmp_path / "a.jpg"))
    mi.Bitmap(np.zeros((height, width, 3), np.uint8)).write(str(tmp_path / "a.jpeg"))
    mi.Bitmap(np.ones((height, width, 3), np.float32)).write(str(tmp_path / "a.hdr"))
    for name, dtype in (("a8.tif", np.uint8), ("a16.tiff", np.uint16), ("af.tif", np.float32), ("ah.tif", np.float16)):
        write_tiff(tmp_path / name, np.zeros((height, width, 3), dtype))
    exr.write_exr(tmp_path / "a.exr", np.zeros((height, width, 3), np.float32))
    for name in sorted(os.listdir(tmp_path)):
        assert io.image_size(tmp_path / name) == (width, height), name
        io.check_readable(tmp_path / name)


@pytest.mark.parametrize(("subsampling", "footprint"), [("4:4:4", (1, 1)), ("4:2:2", (1, 2)), ("4:2:0", (2, 2))])
def test_jpeg_chroma_footprint_follows_the_stored_subsampling(tmp_path, rng, subsampling, footprint):
    import OpenImageIO as oiio

    path = tmp_path / "photo.jpg"
    spec = oiio.ImageSpec(16, 16, 3, oiio.UINT8)
    spec.attribute("jpeg:subsampling", subsampling)
    spec.attribute("Compression", "jpeg:95")
    output = oiio.ImageOutput.create(str(path))
    assert output.open(str(path), spec) and output.write_image(rng.integers(0, 256, (16, 16, 3), dtype=np.uint8))
    output.close()
    assert ldr.jpeg_chroma_footprint(path) == footprint


# ---------------------------------------------------------------------------------------------------
# float TIFF input images through the stages
# ---------------------------------------------------------------------------------------------------


def _authored_albedos(result_path) -> dict[str, np.ndarray]:
    """{material prim path: diffuseColor} and {mesh path: relight:albedo primvar} of a result stage."""
    from pxr import Usd, UsdGeom, UsdShade

    stage = Usd.Stage.Open(os.fspath(result_path))
    albedos = {}
    for prim in stage.Traverse():
        if prim.IsA(UsdShade.Shader) and prim.GetName() == "PreviewSurface":
            albedos[str(prim.GetPath())] = np.asarray(UsdShade.Shader(prim).GetInput("diffuseColor").Get())
        primvar = UsdGeom.PrimvarsAPI(prim).GetPrimvar("relight:albedo") if prim.IsA(UsdGeom.Mesh) else None
        if primvar and primvar.HasAuthoredValue():
            albedos[str(prim.GetPath())] = np.asarray(primvar.Get())
    return albedos


@pytest.mark.slow
def test_float_tiff_input_images_give_the_same_albedos_as_exr(sample_copy, tmp_path):
    """Issue 21: the quick sample's EXR probe photographs and input views, rewritten as float32
    TIFFs (the EXRs deleted) and repointed in the capture layer, give the same authored albedos
    through calibrate, radiance and materials (one rendered iteration, to stay quick)."""
    import shutil

    from pxr import Sdf

    from usdrelight.pipeline import process
    from usdrelight.usd import tokens

    tiff_stage = tmp_path / "room_tiff" / sample_copy.name
    shutil.copytree(sample_copy.parent, tiff_stage.parent)
    layer = Sdf.Layer.FindOrOpen(os.fspath(tiff_stage.parent / "capture.usda"))
    converted = []

    def repoint(spec_path):
        prim = layer.GetPrimAtPath(spec_path)
        attribute = prim.attributes.get(tokens.IMAGE) if prim else None
        if attribute is None or not attribute.default.path.endswith(".exr"):
            return
        exr_path = tiff_stage.parent / attribute.default.path
        write_tiff(exr_path.with_suffix(".tif"), exr.read_exr(exr_path).rgb())
        exr_path.unlink()  # the TIFF run cannot read the EXR
        attribute.default = Sdf.AssetPath(attribute.default.path[: -len(".exr")] + ".tif")
        converted.append(spec_path)

    layer.Traverse(Sdf.Path.absoluteRootPath, repoint)
    layer.Save()
    assert len(converted) == 8  # four probes, four input views

    parameters = {"materials.iterations": 1, "materials.preview": False}
    stages = ["calibrate", "radiance", "materials"]
    from_exr = _authored_albedos(process(sample_copy, stages=stages, parameters=parameters).result_path)
    from_tiff = _authored_albedos(process(tiff_stage, stages=stages, parameters=parameters).result_path)
    assert from_exr and set(from_tiff) == set(from_exr)
    difference = max(float(np.abs(from_tiff[path] - albedo).max()) for path, albedo in from_exr.items())
    print(f"{len(from_exr)} authored albedos (materials and mesh primvars), max |TIFF - EXR| {difference:.3g}")
    for path, albedo in from_exr.items():
        np.testing.assert_allclose(from_tiff[path], albedo, rtol=0, atol=ALBEDO_FORMAT_TOLERANCE, err_msg=path)
