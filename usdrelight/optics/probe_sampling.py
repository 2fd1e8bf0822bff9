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

import numpy as np

#: Directions closer than this (|ω + v|) to the view axis' antipode are the naive model's blind pole.
NAIVE_POLE_EPSILON = 1e-9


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
    pixels = np.asarray(pixels, dtype=np.float64)
    x = pixels[:, 0] - 0.5
    y = pixels[:, 1] - 0.5
    with np.errstate(invalid="ignore"):
        inside = (x >= -0.5) & (y >= -0.5) & (x <= width - 0.5) & (y <= height - 0.5)  # False for NaN
    x = np.clip(np.where(inside, x, 0.0), 0.0, width - 1.0)
    y = np.clip(np.where(inside, y, 0.0), 0.0, height - 1.0)
    x0 = np.minimum(x.astype(np.int64), max(width - 2, 0))  # x >= 0: truncation is floor
    y0 = np.minimum(y.astype(np.int64), max(height - 2, 0))
    fx = (x - x0).astype(np.float32)
    fy = (y - y0).astype(np.float32)
    step_x = 1 if width > 1 else 0
    step_y = width if height > 1 else 0
    index00 = y0 * width + x0
    # Gathers on the flattened image (one index per tap) are several times faster than 2-D fancy indexing.
    top = flat[index00] * (1 - fx)[:, None] + flat[index00 + step_x] * fx[:, None]
    bottom = flat[index00 + step_y] * (1 - fx)[:, None] + flat[index00 + step_y + step_x] * fx[:, None]
    values = top * (1 - fy)[:, None] + bottom * fy[:, None]
    valid = inside
    if valid_mask is not None:
        mask = valid_mask.reshape(-1)
        valid &= mask[index00] & mask[index00 + step_x] & mask[index00 + step_y] & mask[index00 + step_y + step_x]
    values[~valid] = 0.0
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
