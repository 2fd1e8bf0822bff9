"""Score stage outputs against a generated sample's ray-traced ground truth (truth/ folder).

Used by the tests and by the README figures script; the truth comes from Mitsuba ray tracing
through the true sphere (samplegen/room_truth.py), never from usdrelight's own mirror model.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from usdrelight.images.exr import read_exr


def load_truth(sample_dir: Path) -> dict:
    return json.loads((Path(sample_dir) / "truth" / "truth.json").read_text())


def probe_truth(truth: dict, probe_path: str) -> tuple[str, dict]:
    for name, entry in truth["probes"].items():
        if entry["prim"] == probe_path:
            return name, entry
    raise KeyError(probe_path)


def true_reflections(sample_dir: Path, entry: dict) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) world point each probe pixel centre reflects, (H, W) bool on room geometry."""
    image = read_exr(Path(sample_dir) / entry["reflections"])
    points = np.dstack([image.channels["X"], image.channels["Y"], image.channels["Z"]]).astype(np.float64)
    return points, image.channels["hit"] > 0.5


def reflected_point_at(points: np.ndarray, hit: np.ndarray, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Truth world point at continuous probe pixels: bilinear over the four neighbouring pixel
    centres, valid only where all four hit room geometry (no interpolation across silhouettes of
    different surfaces is attempted: those pixels are left out, and counted)."""
    height, width = hit.shape
    x = pixels[:, 0] - 0.5
    y = pixels[:, 1] - 0.5
    x0 = np.clip(np.floor(x).astype(np.int64), 0, width - 2)
    y0 = np.clip(np.floor(y).astype(np.int64), 0, height - 2)
    fx = np.clip(x - x0, 0, 1)[:, None]
    fy = np.clip(y - y0, 0, 1)[:, None]
    taps = [(y0, x0, (1 - fx) * (1 - fy)), (y0, x0 + 1, fx * (1 - fy)), (y0 + 1, x0, (1 - fx) * fy), (y0 + 1, x0 + 1, fx * fy)]
    value = sum(points[r, c] * w for r, c, w in taps)
    valid = np.logical_and.reduce([hit[r, c] for r, c, _ in taps])
    corners = np.stack([points[r, c] for r, c, _ in taps])
    # the four taps must lie on one surface patch (no depth discontinuity inside the pixel square)
    spread = np.max(np.linalg.norm(corners - corners.mean(axis=0), axis=2), axis=0)
    return value, valid, spread


@dataclass
class RegistrationScore:
    median_m: float
    p99_m: float
    max_m: float
    scored: int  # lat-long pixels scored
    skipped: int  # valid pixels whose truth lookup straddles a silhouette


def score_registration(sample_dir: Path, entry: dict, position: np.ndarray, probe_pixel: np.ndarray,
                       valid: np.ndarray) -> RegistrationScore:
    """For every valid lat-long pixel: distance between p and the point its chosen probe pixel
    reflects in truth (the paper's warping accuracy, against ray tracing)."""
    points, hit = true_reflections(sample_dir, entry)
    mask = valid & np.all(np.isfinite(probe_pixel), axis=-1) & np.all(np.isfinite(position), axis=-1)
    truth_points, truth_valid, spread = reflected_point_at(points, hit, probe_pixel[mask])
    distance = np.linalg.norm(truth_points - position[mask], axis=1)
    local = np.linalg.norm(points[hit].std(axis=0))  # scene scale
    same_patch = truth_valid & (spread < 0.05 * local)
    distance = distance[same_patch]
    return RegistrationScore(float(np.median(distance)), float(np.percentile(distance, 99)), float(distance.max()),
                             int(distance.size), int(mask.sum() - distance.size))
