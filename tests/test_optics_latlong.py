"""Latitude-longitude maps: the OpenEXR / UsdLuxDomeLight convention, round trips, solid angles."""

from __future__ import annotations

import numpy as np
import pytest

from usdrelight.optics.latlong import (
    directions_to_latlong_pixels,
    latlong_grid_directions,
    latlong_pixel_solid_angles,
    latlong_pixels_to_directions,
)

WIDTH, HEIGHT = 64, 32

# (direction, pixel) pairs stated in latlong.py's docstring: OpenEXR ImfEnvmap LatLong and the
# UsdLuxDomeLight_1 schema doc ("latitude 0, longitude 0 ... negative Y" for a Z pole).
Y_UP_AXES = [
    ((0, 0, 1), (WIDTH / 2, HEIGHT / 2)),            # centre column: +Z
    ((1, 0, 0), (WIDTH / 4, HEIGHT / 2)),            # u = 0.25: +X (longitude +π/2)
    ((-1, 0, 0), (3 * WIDTH / 4, HEIGHT / 2)),       # u = 0.75: −X
    ((0, 0, -1), (0.0, HEIGHT / 2)),                 # left edge: −Z (longitude π)
    ((0, 1, 0), (WIDTH / 2, 0.0)),                   # top: +Y pole
    ((0, -1, 0), (WIDTH / 2, HEIGHT)),               # bottom: −Y pole
]
Z_UP_AXES = [
    ((0, -1, 0), (WIDTH / 2, HEIGHT / 2)),           # centre column: −Y
    ((1, 0, 0), (WIDTH / 4, HEIGHT / 2)),            # u = 0.25: +X
    ((-1, 0, 0), (3 * WIDTH / 4, HEIGHT / 2)),
    ((0, 1, 0), (0.0, HEIGHT / 2)),                  # left edge: +Y
    ((0, 0, 1), (WIDTH / 2, 0.0)),                   # top: +Z pole
    ((0, 0, -1), (WIDTH / 2, HEIGHT)),
]


@pytest.mark.parametrize("up_axis, table", [("Y", Y_UP_AXES), ("Z", Z_UP_AXES)])
def test_documented_axes_land_at_documented_pixels(up_axis, table):
    directions = np.array([d for d, _ in table], dtype=float)
    pixels = np.array([p for _, p in table], dtype=float)
    np.testing.assert_allclose(directions_to_latlong_pixels(directions, WIDTH, HEIGHT, up_axis=up_axis), pixels, atol=1e-12)
    np.testing.assert_allclose(latlong_pixels_to_directions(pixels, WIDTH, HEIGHT, up_axis=up_axis), directions, atol=1e-12)


def test_matches_openexr_latitude_longitude_formulas():
    """OpenEXR: latitude = asin(y), longitude = atan2(x, z), x decreasing with longitude."""
    rng = np.random.default_rng(0)
    directions = rng.normal(size=(1000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    pixels = directions_to_latlong_pixels(directions, WIDTH, HEIGHT)
    longitude = np.arctan2(directions[:, 0], directions[:, 2])
    latitude = np.arcsin(directions[:, 1])
    np.testing.assert_allclose(pixels[:, 0], np.mod((0.5 - longitude / (2 * np.pi)) * WIDTH, WIDTH), atol=1e-9)
    np.testing.assert_allclose(pixels[:, 1], (0.5 - latitude / np.pi) * HEIGHT, atol=1e-9)


@pytest.mark.parametrize("up_axis", ["Y", "Z"])
def test_round_trips(up_axis):
    rng = np.random.default_rng(1)
    directions = rng.normal(size=(10_000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    pixels = directions_to_latlong_pixels(directions, WIDTH, HEIGHT, up_axis=up_axis)
    assert (pixels[:, 0] >= 0).all() and (pixels[:, 0] < WIDTH).all()
    np.testing.assert_allclose(latlong_pixels_to_directions(pixels, WIDTH, HEIGHT, up_axis=up_axis), directions, atol=1e-12)
    pixels = rng.uniform([0, 0.01], [WIDTH, HEIGHT - 0.01], size=(10_000, 2))
    back = directions_to_latlong_pixels(latlong_pixels_to_directions(pixels, WIDTH, HEIGHT, up_axis=up_axis), WIDTH, HEIGHT, up_axis=up_axis)
    np.testing.assert_allclose(back, pixels, atol=1e-9)


def test_z_up_is_the_y_up_map_turned_90_degrees_about_x():
    rng = np.random.default_rng(2)
    pixels = rng.uniform([0, 0], [WIDTH, HEIGHT], size=(100, 2))
    y_up = latlong_pixels_to_directions(pixels, WIDTH, HEIGHT, up_axis="Y")
    z_up = latlong_pixels_to_directions(pixels, WIDTH, HEIGHT, up_axis="Z")
    turn = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])   # +90° about +X
    np.testing.assert_allclose(z_up, y_up @ turn.T, atol=1e-15)
    assert np.linalg.det(turn) == pytest.approx(1.0)


def test_grid_directions_are_the_pixel_centres():
    grid = latlong_grid_directions(WIDTH, HEIGHT)
    assert grid.shape == (HEIGHT, WIDTH, 3)
    np.testing.assert_allclose(np.linalg.norm(grid, axis=-1), 1.0, rtol=1e-14)
    rows, columns = 5, 17
    np.testing.assert_allclose(grid[rows, columns], latlong_pixels_to_directions(np.array([columns + 0.5, rows + 0.5]), WIDTH, HEIGHT))
    np.testing.assert_allclose(directions_to_latlong_pixels(grid.reshape(-1, 3), WIDTH, HEIGHT).reshape(HEIGHT, WIDTH, 2)[rows, columns], [columns + 0.5, rows + 0.5], atol=1e-9)
    assert grid[0, :, 1].min() > 0.99                                  # the top row is near +Y


def test_pixel_solid_angles_cover_the_sphere():
    for width, height in [(64, 32), (1024, 512), (7, 3)]:
        omega = latlong_pixel_solid_angles(width, height)
        assert omega.shape == (height,) and (omega > 0).all()
        assert width * omega.sum() == pytest.approx(4 * np.pi, rel=1e-13)
    omega = latlong_pixel_solid_angles(WIDTH, HEIGHT)
    assert WIDTH * omega[: HEIGHT // 2].sum() == pytest.approx(2 * np.pi, rel=1e-13)  # a hemisphere
    np.testing.assert_allclose(omega, omega[::-1], rtol=1e-12)                        # symmetric
    # against the small-pixel approximation cos(lat) dlat dlon on a fine map
    width, height = 2048, 1024
    latitude = np.pi * (0.5 - (np.arange(height) + 0.5) / height)
    approximation = np.cos(latitude) * (np.pi / height) * (2 * np.pi / width)
    np.testing.assert_allclose(latlong_pixel_solid_angles(width, height), approximation, rtol=1e-5)


def test_degenerate_inputs():
    pixels = directions_to_latlong_pixels(np.array([[0.0, 0.0, 0.0], [np.nan, 0.0, 1.0]]), WIDTH, HEIGHT)
    assert np.isnan(pixels).all()
    with pytest.raises(ValueError, match="up_axis"):
        latlong_grid_directions(WIDTH, HEIGHT, up_axis="X")
