"""Score stage outputs against a generated sample's ray-traced ground truth (truth/ folder).

Used by the tests and by the results report (samplegen/report.py); the truth comes from Mitsuba
ray tracing through the true sphere (samplegen/room_truth.py), never from usdrelight's own mirror model.

Truth is in metres in the generator's Y-up frame; a stage in centimetres or Z-up records its frame
in truth.json's ``stage_frame`` (stage_frame.py). Stage outputs are mapped into the truth's frame
before they are compared (scores stay in metres), and truth given to the product
(:func:`true_probe_view`) is mapped into the stage's.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from usdrelight.io.exr import read_exr
from usdrelight.samplegen.stage_frame import frame_from_truth, offset_from_truth


def load_truth(sample_dir: Path) -> dict:
    return json.loads((Path(sample_dir) / "truth" / "truth.json").read_text())


def stage_points_to_truth(truth: dict, points: np.ndarray) -> np.ndarray:
    """(..., 3) float64 metres in the truth's Y-up frame of (..., 3) stage points:
    p_truth = rotationᵀ (p_stage − offset) / scale (truth.json's ``stage_frame``; none: unchanged)."""
    scale, rotation = frame_from_truth(truth)
    return ((np.asarray(points, dtype=np.float64) - offset_from_truth(truth)) @ rotation) / scale


def truth_points_to_stage(truth: dict, points: np.ndarray) -> np.ndarray:
    """(..., 3) float64 stage coordinates of (..., 3) truth points (metres, Y up): scale · rotation · p + offset."""
    scale, rotation = frame_from_truth(truth)
    return scale * (np.asarray(points, dtype=np.float64) @ rotation.T) + offset_from_truth(truth)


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
    """For every valid lat-long pixel: distance (metres) between p and the point its chosen probe
    pixel reflects in truth (the paper's warping accuracy, against ray tracing).

    position : (..., 3) stage coordinates (the radiance stage's output, mapped into the truth's
    frame here); probe_pixel : (..., 2) pixels; valid : (...) bool
    """
    points, hit = true_reflections(sample_dir, entry)
    mask = valid & np.all(np.isfinite(probe_pixel), axis=-1) & np.all(np.isfinite(position), axis=-1)
    truth_points, truth_valid, spread = reflected_point_at(points, hit, probe_pixel[mask])
    distance = np.linalg.norm(truth_points - stage_points_to_truth(load_truth(sample_dir), position[mask]), axis=1)
    local = np.linalg.norm(points[hit].std(axis=0))  # scene scale
    same_patch = truth_valid & (spread < 0.05 * local)
    distance = distance[same_patch]
    return RegistrationScore(float(np.median(distance)), float(np.percentile(distance, 99)), float(distance.max()),
                             int(distance.size), int(mask.sum() - distance.size))


def true_probe_view(sample_dir: Path, probe_name: str, size: int | None = None):
    """A sample probe with its TRUE calibration (truth.json), as registration takes it, and the
    sample's scene: (ProbeView, SceneMesh), both in the stage's units and axes (truth.json's
    ``stage_frame``). For benchmarks and tests that need no earlier stage.

    size : resample the photo to size x size (same field of view, bilinear at the new pixel
    centres); None keeps the photo as it is
    """
    from pxr import Usd

    import usdrelight  # noqa: F401  (registers the schemas)
    from usdrelight.radiance.latlong_registration import ProbeView
    from usdrelight.scene.scene_mesh import SceneMesh
    from usdrelight.io.image_reader import read_image
    from usdrelight.optics.camera import Intrinsics
    from usdrelight.optics.image_sampling import resample_image
    from usdrelight.usd.capture import read_capture

    sample_dir = Path(sample_dir)
    truth = load_truth(sample_dir)
    frame_scale, rotation = frame_from_truth(truth)  # stage units per metre, (3, 3) truth-to-stage
    entry = truth["probes"][probe_name]
    photo = read_image(sample_dir / entry["image"])
    width, height = (size, size) if size is not None else (photo.width, photo.height)
    scale = photo.width / width
    rgb = resample_image(photo.rgb, width, height) if size is not None else photo.rgb
    intrinsics_entry = entry["intrinsics"]
    intrinsics = Intrinsics(intrinsics_entry["focal_length"], intrinsics_entry["horizontal_aperture"],
                            intrinsics_entry["vertical_aperture"], width, height)
    ellipse = entry["outline_ellipse"]
    probe = ProbeView(
        radiance=rgb.reshape(height, width, 3) / np.float32(entry["reflectance"][0]),
        valid=np.ones((height, width), bool), intrinsics=intrinsics,
        camera_rotation=rotation @ np.array(entry["camera"]["rotation"]),
        camera_center=truth_points_to_stage(truth, np.array(entry["camera"]["center"])),
        sphere_center=truth_points_to_stage(truth, np.array(entry["sphere_center"])),
        sphere_radius=frame_scale * entry["sphere_radius"],
        outline_center=np.array(ellipse["center"]) / scale,
        outline_radius=float(np.sqrt(ellipse["axes"][0] * ellipse["axes"][1])) / scale)
    scene = SceneMesh.from_capture(read_capture(Usd.Stage.Open(str(sample_dir / "stage.usda"))))
    return probe, scene
