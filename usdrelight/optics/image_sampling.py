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


class BilinearImage:
    """An image prepared once for many bilinear reads (see :func:`bilinear_sample`).

    Holds the flattened float32 texels and the (H, W) mask of "all four taps valid" per top-left
    tap (one gather per sample instead of four), so that callers that sample in their own
    cache-sized chunks, on their own threads, do not redo that per chunk.

    image : (H, W, C) float; valid_mask : (H, W) bool or None
    """

    def __init__(self, image: np.ndarray, valid_mask: np.ndarray | None = None):
        self.height, self.width = image.shape[:2]
        self.channels = image.shape[2] if image.ndim == 3 else 1
        self.flat = np.ascontiguousarray(image, dtype=np.float32).reshape(self.height * self.width, self.channels)
        self.step_x = 1 if self.width > 1 else 0
        self.step_y = self.width if self.height > 1 else 0
        self.quad = None
        if valid_mask is not None:
            mask = np.asarray(valid_mask, dtype=bool).reshape(-1)
            if not mask.all():
                step_x, step_y = self.step_x, self.step_y
                quad = mask.copy()
                quad[: mask.size - step_x] &= mask[step_x:]
                quad[: mask.size - step_y] &= mask[step_y:]
                quad[: mask.size - step_x - step_y] &= mask[step_x + step_y:]
                self.quad = quad

    def sample_into(self, x: np.ndarray, y: np.ndarray, values: np.ndarray, valid: np.ndarray) -> None:
        """Bilinear values at pixel positions (x, y) (+0.5-centre convention), one chunk, this thread.

        x, y : (m,) float64, overwritten (used as scratch); values : (m, C) float32 output (0 where
        invalid); valid : (m,) bool output
        """
        x -= 0.5
        y -= 0.5
        self._sample_shifted(x, y, values, valid)

    def _sample_shifted(self, x, y, values, valid) -> None:
        """:meth:`sample_into` with x, y already minus 0.5 (overwritten)."""
        width, height, flat, step_x, step_y = self.width, self.height, self.flat, self.step_x, self.step_y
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
        fx1 = 1 - fx
        fy1 = 1 - fy
        top_left = y0 * width
        top_left += x0
        top_right = top_left + step_x
        bottom_left = top_left + step_y
        bottom_right = bottom_left + step_x
        # One channel at a time, gathering from the channel's strided column of the flattened image:
        # 1-D gathers and 1-D arithmetic. (Gathering (m, C) rows and weighting them by (m, 1) columns
        # runs numpy's inner loops over the C channels: twice slower.) Same operations in the same
        # order as the interleaved form: bit-identical values.
        for channel in range(self.channels):
            plane = flat[:, channel]
            top = plane[top_left]
            top *= fx1
            tap = plane[top_right]
            tap *= fx
            top += tap
            bottom = plane[bottom_left]
            bottom *= fx1
            tap = plane[bottom_right]
            tap *= fx
            bottom += tap
            top *= fy1
            bottom *= fy
            np.add(top, bottom, out=values[:, channel])
        ok = inside
        if self.quad is not None:
            ok &= self.quad[top_left]
        if not ok.all():
            values[~ok] = 0.0
        valid[:] = ok


def bilinear_sample(image: np.ndarray, pixels: np.ndarray, valid_mask: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear interpolation of ``image`` at continuous pixel positions.

    image : (H, W, C) float
    pixels : (n, 2) float, (x, y) in the +0.5-centre convention
    valid_mask : (H, W) bool or None; a sample is valid only if its four taps are valid
    returns : values (n, C) float32 (0 where invalid), valid (n,) bool
    Samples within half a pixel of the border clamp to the edge texels; samples outside the image
    are invalid. Kept over scipy.ndimage.map_coordinates (order=1, same values to float32
    rounding): that one is single-threaded float64 with no tap mask, and slower here.
    """
    prepared = BilinearImage(image, valid_mask)
    pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    n = len(pixels)
    values = np.empty((n, prepared.channels), dtype=np.float32)
    valid = np.empty(n, dtype=bool)

    def chunk(rows: slice) -> None:
        prepared._sample_shifted(pixels[rows, 0] - 0.5, pixels[rows, 1] - 0.5, values[rows], valid[rows])

    chunks = [slice(first, min(first + SAMPLE_CHUNK, n)) for first in range(0, n, SAMPLE_CHUNK)]
    if len(chunks) <= 1 or _THREADS <= 1:
        for rows in chunks:
            chunk(rows)
    else:
        with ThreadPoolExecutor(max_workers=_THREADS) as pool:
            for _ in pool.map(chunk, chunks):
                pass
    return values, valid


def resample_image(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W, C) image -> (height, width, C): bilinear at the new pixel centres (same field of view)."""
    source_height, source_width = image.shape[:2]
    ys, xs = np.mgrid[0:height, 0:width]
    pixels = np.stack([(xs.ravel() + 0.5) * source_width / width, (ys.ravel() + 0.5) * source_height / height], 1)
    values, _ = bilinear_sample(image, pixels)
    return values.reshape(height, width, -1)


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
