"""Reading a probe photograph: bilinear sampling and the naive mirror-ball mapping (numpy only).

Pixel convention as in camera.py: origin at the top-left corner, centres at +0.5.

The *naive* mapping is what HDRShop, skylibs and most mirror-ball tools do (paper section 4.3,
Fig. 5 right): the camera is assumed orthographic and infinitely far, looking along the probe's
view axis, and the scene at infinity. A direction ω seen from the sphere centre then reflects at
the sphere point whose normal bisects ω and the direction v towards the camera,
n = (ω + v) / |ω + v|, which appears in the photo at the outline centre plus the outline radius
times n's components on the camera's right and up axes. It ignores both the finite camera distance
and the finite scene distance; usdrelight uses it only to show (and measure) what it gets wrong.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

#: Directions closer than this (|ω + v|) to the view axis' antipode are the naive model's blind pole.
NAIVE_POLE_EPSILON = 1e-9


#: Samples per chunk of :func:`bilinear_sample` (cache-sized temporaries; chunks run on threads,
#: numpy releasing the GIL in its gathers and arithmetic).
SAMPLE_CHUNK = 2**16
_THREADS = max(1, min(os.cpu_count() or 1, 8))


def bilinear_sample(image: np.ndarray, pixels: np.ndarray, valid_mask: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear interpolation of ``image`` at continuous pixel positions.

    image : (H, W, C) float
    pixels : (n, 2) float, (x, y) in the +0.5-centre convention
    valid_mask : (H, W) bool or None; a sample is valid only if its four taps are valid
    returns : values (n, C) float32 (0 where invalid), valid (n,) bool
    Samples within half a pixel of the border clamp to the edge texels; samples outside the image
    are invalid.
    """
    height, width = image.shape[:2]
    channels = image.shape[2] if image.ndim == 3 else 1
    flat = np.ascontiguousarray(image, dtype=np.float32).reshape(height * width, channels)
    pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    n = len(pixels)
    step_x = 1 if width > 1 else 0
    step_y = width if height > 1 else 0
    # one (H, W) mask of "all four taps valid" per top-left tap: one gather per sample instead of four
    quad = None
    if valid_mask is not None:
        mask = np.asarray(valid_mask, dtype=bool).reshape(-1)
        if not mask.all():
            quad = mask.copy()
            quad[: mask.size - step_x] &= mask[step_x:]
            quad[: mask.size - step_y] &= mask[step_y:]
            quad[: mask.size - step_x - step_y] &= mask[step_x + step_y:]
    values = np.empty((n, channels), dtype=np.float32)
    valid = np.empty(n, dtype=bool)

    def chunk(rows: slice) -> None:
        x = pixels[rows, 0] - 0.5
        y = pixels[rows, 1] - 0.5
        with np.errstate(invalid="ignore"):
            inside = (x >= -0.5) & (y >= -0.5) & (x <= width - 0.5) & (y <= height - 0.5)  # False for NaN
        all_inside = inside.all()
        if not all_inside:
            x[~inside] = 0.0
            y[~inside] = 0.0
        np.clip(x, 0.0, width - 1.0, out=x)
        np.clip(y, 0.0, height - 1.0, out=y)
        x0 = np.minimum(x.astype(np.int64), max(width - 2, 0))  # x >= 0: truncation is floor
        y0 = np.minimum(y.astype(np.int64), max(height - 2, 0))
        fx = (x - x0).astype(np.float32)
        fy = (y - y0).astype(np.float32)
        index = y0 * width
        index += x0
        # Gathers on the flattened image (one index per tap) are several times faster than 2-D
        # fancy indexing; the arithmetic is in place but in the same order (bit-identical values).
        fx1 = (1 - fx)[:, None]
        fx = fx[:, None]
        top = flat[index]
        top *= fx1
        tap = np.take(flat, index + step_x, axis=0)
        tap *= fx
        top += tap
        index += step_y
        bottom = np.take(flat, index, axis=0)
        bottom *= fx1
        np.take(flat, index + step_x, axis=0, out=tap)
        tap *= fx
        bottom += tap
        top *= (1 - fy)[:, None]
        bottom *= fy[:, None]
        out = values[rows]
        np.add(top, bottom, out=out)
        ok = inside
        if quad is not None:
            index -= step_y
            ok &= quad[index]
        if not ok.all():
            out[~ok] = 0.0
        valid[rows] = ok

    chunks = [slice(first, min(first + SAMPLE_CHUNK, n)) for first in range(0, n, SAMPLE_CHUNK)]
    if len(chunks) <= 1 or _THREADS <= 1:
        for rows in chunks:
            chunk(rows)
    else:
        with ThreadPoolExecutor(max_workers=_THREADS) as pool:
            for _ in pool.map(chunk, chunks):
                pass
    return values, valid


def naive_directions_to_pixels(directions: np.ndarray, camera_rotation: np.ndarray, center_pixel, radius_pixels: float
                               ) -> tuple[np.ndarray, np.ndarray]:
    """Naive (orthographic, scene-at-infinity) mirror-ball pixel of world directions.

    directions : (n, 3) unit, world space, seen from the sphere centre
    camera_rotation : (3, 3) world-from-camera of the probe camera (its +Z points towards the camera)
    returns : pixels (n, 2), valid (n,) bool (False at the blind pole ω = -v)
    """
    directions = np.asarray(directions, dtype=np.float64)
    rotation = np.asarray(camera_rotation, dtype=np.float64)
    local = directions @ rotation  # camera-frame components
    local[:, 2] += 1.0  # ω + v with v = +Z (towards the camera)
    norm = np.linalg.norm(local, axis=1)
    valid = norm > NAIVE_POLE_EPSILON
    normals = local / np.where(valid, norm, 1.0)[:, None]
    cx, cy = center_pixel
    pixels = np.stack([cx + radius_pixels * normals[:, 0], cy - radius_pixels * normals[:, 1]], axis=1)
    pixels[~valid] = np.nan
    return pixels, valid


def naive_pixels_to_directions(pixels: np.ndarray, camera_rotation: np.ndarray, center_pixel, radius_pixels: float
                               ) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`naive_directions_to_pixels`: world direction a probe pixel is naively read as.

    returns : directions (n, 3) unit world, valid (n,) bool (inside the outline circle)
    """
    pixels = np.asarray(pixels, dtype=np.float64)
    cx, cy = center_pixel
    nx = (pixels[:, 0] - cx) / radius_pixels
    ny = -(pixels[:, 1] - cy) / radius_pixels
    rho2 = nx * nx + ny * ny
    valid = rho2 <= 1.0
    nz = np.sqrt(np.clip(1.0 - rho2, 0.0, None))
    # ω = reflect(-v, n) = 2 (n·v) n - v with v = +Z
    local = np.stack([2 * nz * nx, 2 * nz * ny, 2 * nz * nz - 1.0], axis=1)
    directions = local @ np.asarray(camera_rotation, dtype=np.float64).T
    directions[~valid] = np.nan
    return directions, valid
