"""Image I/O, colour management and previews, with real files written and read back."""

from __future__ import annotations

import os
import struct
import warnings
import zlib

import numpy as np
import pytest

from usdrelight.errors import ImageError
from usdrelight.images import color, exr, io, ldr, preview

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
    from usdrelight.images import compare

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
