"""Annotations on 8-bit preview images (vectorized; for calibration and error previews)."""

from __future__ import annotations

import numpy as np

#: Colours of preview annotations (8-bit sRGB).
COLORS = {
    "outline": (0, 255, 255),
    "clicked": (255, 255, 255),
    "inlier": (40, 230, 40),
    "outlier": (255, 40, 40),
    "link": (255, 220, 0),
}


def _splat(image: np.ndarray, xs: np.ndarray, ys: np.ndarray, color) -> None:
    xs = np.round(np.asarray(xs, dtype=np.float64) - 0.5).astype(np.int64)  # pixel centres at +0.5
    ys = np.round(np.asarray(ys, dtype=np.float64) - 0.5).astype(np.int64)
    inside = (xs >= 0) & (ys >= 0) & (xs < image.shape[1]) & (ys < image.shape[0])
    image[ys[inside], xs[inside]] = color


def draw_polyline(image: np.ndarray, points: np.ndarray, color, *, closed: bool = False) -> None:
    """Draw line segments through ``points`` (m, 2) pixels into ``image`` (H, W, 3) uint8, in place."""
    points = np.asarray(points, dtype=np.float64)
    points = points[np.all(np.isfinite(points), axis=1)]
    if closed and len(points) > 1:
        points = np.vstack([points, points[:1]])
    if len(points) < 2:
        return
    starts, ends = points[:-1], points[1:]
    steps = np.maximum(np.ceil(np.abs(ends - starts).max(axis=1) * 2), 1).astype(np.int64)
    segment = np.repeat(np.arange(len(steps)), steps)
    fraction = (np.arange(steps.sum()) - np.repeat(np.cumsum(steps) - steps, steps)) / np.repeat(steps, steps)
    samples = starts[segment] + (ends[segment] - starts[segment]) * fraction[:, None]
    _splat(image, samples[:, 0], samples[:, 1], color)


def draw_markers(image: np.ndarray, points: np.ndarray, color, *, size: int = 4, shape: str = "cross") -> None:
    """Draw a marker ('cross', 'x' or 'square') at each of ``points`` (n, 2), in place."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    points = points[np.all(np.isfinite(points), axis=1)]
    r = np.arange(-size, size + 1, dtype=np.float64)
    zero = np.zeros_like(r)
    if shape == "cross":
        offsets = np.concatenate([np.stack([r, zero], 1), np.stack([zero, r], 1)])
    elif shape == "x":
        offsets = np.concatenate([np.stack([r, r], 1), np.stack([r, -r], 1)])
    elif shape == "square":
        s = np.full_like(r, size)
        offsets = np.concatenate([np.stack([r, s], 1), np.stack([r, -s], 1), np.stack([s, r], 1), np.stack([-s, r], 1)])
    else:
        raise ValueError(f"unknown marker shape {shape!r}")
    coordinates = (points[:, None, :] + offsets[None, :, :]).reshape(-1, 2)
    _splat(image, coordinates[:, 0], coordinates[:, 1], color)


def ellipse_points(center, semi_axes, angle: float, count: int = 360) -> np.ndarray:
    """(count, 2) points on an ellipse (centre in pixels, semi-axes in pixels, angle in radians)."""
    t = np.linspace(0.0, 2.0 * np.pi, count, endpoint=False)
    a, b = semi_axes
    local = np.stack([a * np.cos(t), b * np.sin(t)], axis=1)
    rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    return local @ rotation.T + np.asarray(center, dtype=np.float64)
