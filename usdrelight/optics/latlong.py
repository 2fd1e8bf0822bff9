"""Latitude-longitude environment maps: directions <-> pixels, solid angles (numpy only).

Convention: OpenEXR's LatLong map, which UsdLuxDomeLight adopts for ``inputs:texture:format =
"latlong"`` (sources: OpenEXR ``src/lib/OpenEXR/ImfEnvmap.cpp``/``ImfEnvmap.h``, namespace
``LatLongMap``; the UsdLuxDomeLight and DomeLight_1 schema docs, usd-core's
``pxr/pluginfo/usdLux/resources/usdLux/schema.usda``):

* latitude = asin(y / |d|) in [-π/2, π/2], +π/2 at the +Y pole;
  longitude = atan2(x, z) in (-π, π]; latitude 0, longitude 0 is +Z; longitude +π/2 is +X.
* direction(lat, lon) = (sin lon · cos lat, sin lat, cos lon · cos lat).
* x decreases with longitude and y with latitude: the top-left pixel has latitude +π/2 and
  longitude +π, the bottom-right latitude −π/2 and longitude −π.

OpenEXR maps longitude onto [data window min, max] (pixel *centres* at the edges, width − 1
intervals). usdrelight uses its own pixel convention (camera.py: top-left origin, centres at +0.5)
with the image *edges* at ±π, so that a W x H map covers longitude 2π with W pixels and latitude
π with H pixels:

    x = W · (1/2 − longitude / 2π),    y = H · (1/2 − latitude / π).

Hence, with ``up_axis="Y"`` (DomeLight, or DomeLight_1 with poleAxis "Y", or "scene" on a Y-up
stage):

* the centre column (x = W/2) looks towards **+Z**;
* x = W/4 (u = 0.25) looks towards **+X**, x = 3W/4 (u = 0.75) towards **−X**;
* the left and right edges (x = 0, x = W) look towards **−Z**;
* the top row is +Y, the bottom row −Y.

With ``up_axis="Z"`` (DomeLight_1 with poleAxis "Z", or "scene" on a Z-up stage) the dome is
turned +90° about +X: the schema says latitudes ±π/2 become ±Z and "latitude 0, longitude 0 will
instead point into the negative Y direction". A Y-up direction (x, y, z) becomes (x, −z, y):

* the centre column looks towards **−Y**;
* u = 0.25 looks towards **+X**, u = 0.75 towards **−X**;
* the left and right edges look towards **+Y**;
* the top row is +Z, the bottom row −Z.

Directions are in the dome's frame (world space for an untransformed DomeLight).
"""

from __future__ import annotations

import numpy as np

UP_AXES = ("Y", "Z")


def _check_up_axis(up_axis: str) -> None:
    if up_axis not in UP_AXES:
        raise ValueError(f"latlong: up_axis must be one of {UP_AXES}, got {up_axis!r}")


def _world_to_y_up(directions: np.ndarray, up_axis: str) -> np.ndarray:
    """Directions in the OpenEXR (Y-pole) frame: inverse of the +90° turn about X for Z-up."""
    if up_axis == "Y":
        return directions
    return np.stack([directions[..., 0], directions[..., 2], -directions[..., 1]], axis=-1)


def _y_up_to_world(directions: np.ndarray, up_axis: str) -> np.ndarray:
    if up_axis == "Y":
        return directions
    return np.stack([directions[..., 0], -directions[..., 2], directions[..., 1]], axis=-1)


def directions_to_latlong_pixels(
    directions: np.ndarray, width: int, height: int, *, up_axis: str = "Y"
) -> np.ndarray:
    """Continuous latlong pixel positions of directions.

    directions : (n, 3) float, world space (need not be unit)
    width, height : map size in pixels (normally width = 2 · height)
    up_axis : "Y" or "Z", the pole axis (see the module docstring)
    returns : (n, 2) float64 pixel coordinates (x, y), x in [0, width), y in [0, height];
              NaN for zero-length or non-finite directions. At the poles longitude is 0 (x = W/2).
    """
    _check_up_axis(up_axis)
    local = _world_to_y_up(np.asarray(directions, dtype=np.float64), up_axis)
    x, y, z = local[..., 0], local[..., 1], local[..., 2]
    horizontal = np.hypot(x, z)
    latitude = np.arctan2(y, horizontal)                 # accurate near the poles, unlike asin
    # OpenEXR: atan2(x, z), and 0 at the poles (explicitly: atan2(0, -0.0) would give π)
    longitude = np.where(horizontal > 0, np.arctan2(x, z), 0.0)
    pixels = np.stack(
        [
            np.mod(width * (0.5 - longitude / (2.0 * np.pi)), width),
            height * (0.5 - latitude / np.pi),
        ],
        axis=-1,
    )
    usable = np.isfinite(local).all(axis=-1) & ((horizontal > 0) | (y != 0))
    pixels[~usable] = np.nan
    return pixels


def latlong_pixels_to_directions(
    pixels: np.ndarray, width: int, height: int, *, up_axis: str = "Y"
) -> np.ndarray:
    """Unit directions through continuous latlong pixel positions.

    pixels : (n, 2) float, (x, y) pixel coordinates (centres at +0.5)
    returns : (n, 3) float64 unit vectors, world space (NaN for non-finite pixels)
    """
    _check_up_axis(up_axis)
    pixels = np.asarray(pixels, dtype=np.float64)
    longitude = (0.5 - pixels[..., 0] / width) * 2.0 * np.pi
    latitude = (0.5 - pixels[..., 1] / height) * np.pi
    cos_latitude = np.cos(latitude)
    local = np.stack(
        [np.sin(longitude) * cos_latitude, np.sin(latitude), np.cos(longitude) * cos_latitude], axis=-1
    )
    return _y_up_to_world(local, up_axis)


def latlong_grid_directions(width: int, height: int, *, up_axis: str = "Y") -> np.ndarray:
    """Unit directions through every pixel centre.

    returns : (height, width, 3) float64, world space; [j, i] is pixel (i + 0.5, j + 0.5)
    """
    columns, rows = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    pixels = np.stack([columns, rows], axis=-1)
    return latlong_pixels_to_directions(pixels, width, height, up_axis=up_axis)


def latlong_pixel_solid_angles(width: int, height: int) -> np.ndarray:
    """Solid angle of one pixel in each row, exact for the pixel's latitude band.

    Ω_j = (2π / W) · (sin lat_top(j) − sin lat_bottom(j)), with lat_top(j) = π (1/2 − j/H).
    returns : (height,) float64, steradians; ``width * latlong_pixel_solid_angles(W, H).sum()`` is
              4π (broadcast as ``image * omega[:, None]`` to integrate an (H, W) map)
    """
    edges = np.pi * (0.5 - np.arange(height + 1) / height)   # latitudes of the row edges
    return (2.0 * np.pi / width) * (np.sin(edges[:-1]) - np.sin(edges[1:]))
