"""Benchmark: time to calibrate one probe (20 forward-traced correspondences, 1 px noise, 2 outliers).

Run: python tests/bench/bench_calibration.py [repeats]
Reports the full pipeline (RANSAC + LM, :func:`calibrate_probe`) against the paper's linear solver
(:func:`linear_registration`) on the same data, in the same run, and their ratio.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from test_optics_registration import SPHERE_RADIUS, noisy_probe  # noqa: E402

from usdrelight.optics.outline import camera_distance, outline_cone  # noqa: E402
from usdrelight.optics.registration import calibrate_probe, linear_registration  # noqa: E402


def _best_time(function, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return min(times)


def main(repeats: int = 5) -> None:
    probes = [noisy_probe(seed) for seed in range(5)]
    full, linear, errors_full, errors_linear = [], [], [], []
    no_outline, errors_no_outline = [], []
    for probe in probes:
        args = (probe["scene_points"], probe["image_points"], probe["intrinsics"])
        axis, half_angle = outline_cone(probe["outline"], probe["intrinsics"])
        distance = camera_distance(half_angle, SPHERE_RADIUS)
        inliers = np.ones(len(probe["scene_points"]), dtype=bool)
        inliers[[3, 11]] = False
        full.append(_best_time(lambda: calibrate_probe(*args, SPHERE_RADIUS, outline=probe["outline"]), repeats))
        linear.append(_best_time(lambda: linear_registration(
            probe["scene_points"][inliers], probe["image_points"][inliers], probe["intrinsics"], axis, distance,
            SPHERE_RADIUS), repeats))
        result = calibrate_probe(*args, SPHERE_RADIUS, outline=probe["outline"])
        errors_full.append(np.linalg.norm(result.sphere_center - probe["sphere_center"]))
        errors_linear.append(np.linalg.norm(result.linear_sphere_center - probe["sphere_center"]))
        # no outline authored: the cone of tangent rays is searched from the correspondences first
        no_outline.append(_best_time(lambda: calibrate_probe(*args, SPHERE_RADIUS), max(1, repeats // 2)))
        free = calibrate_probe(*args, SPHERE_RADIUS)
        errors_no_outline.append(np.linalg.norm(free.sphere_center - probe["sphere_center"]))
    print(f"probes: {len(probes)}, 20 correspondences each (1 px noise, 2 outliers), best of {repeats}")
    print(f"calibrate_probe (linear + RANSAC + LM): median {np.median(full) * 1e3:.1f} ms per probe "
          f"(max {np.max(full) * 1e3:.1f} ms; target < 200 ms)")
    print(f"linear_registration (paper, inliers only): median {np.median(linear) * 1e3:.2f} ms per probe")
    print(f"ratio full / linear: {np.median(full) / np.median(linear):.0f}x")
    print(f"sphere-centre error: refined median {np.median(errors_full) * 1e3:.2f} mm, "
          f"paper linear median {np.median(errors_linear) * 1e3:.2f} mm")
    print(f"without an outline (cone searched from the correspondences): median {np.median(no_outline) * 1e3:.0f} ms "
          f"per probe = {np.median(no_outline) / np.median(full):.1f}x the outline case; sphere-centre error "
          f"median {np.median(errors_no_outline) * 1e3:.2f} mm")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 5)
