"""Benchmark: accuracy and time of calibrating one probe (20 forward-traced correspondences, 1 px
noise, 2 gross outliers), against the paper's linear solver and against the Cramér–Rao bound.

Run: python tests/bench/bench_calibration.py [repeats] [draws]
For each of 5 test placements: the sphere-centre error of the full pipeline (:func:`calibrate_probe`,
RANSAC + robust LM + least squares) with the authored (exact) outline and without any outline, the
paper's linear estimate on the same data, the time per probe (best of ``repeats``), and the
Cramér–Rao bound √trace Cov(S) for the 18 good clicks (:func:`sphere_center_lower_bound`): with an
exact outline, with one known to 0.2 px (the weight the pipeline gives an authored outline), and
without. ``draws`` > 0 adds a Monte-Carlo over that many further noise draws per placement: the
RMS error of the pipeline next to the bound (an efficient estimator reaches it).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from test_optics_registration import SPHERE_RADIUS, noisy_probe  # noqa: E402

from usdrelight.calibration.sphere_outline import camera_distance, outline_cone  # noqa: E402
from usdrelight.calibration.probe_pose import (  # noqa: E402
    OUTLINE_PRIOR_WEIGHT,
    calibrate_probe,
    linear_registration,
    sphere_center_lower_bound,
)

OUTLIERS = (3, 11)


def _best_time(function, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return min(times)


def _bounds_mm(probe) -> tuple[float, float, float]:
    """√trace of the CRB (mm) for the good clicks: exact outline, outline to 1/w px, no outline."""
    good = np.setdiff1d(np.arange(len(probe["scene_points"])), OUTLIERS)
    arguments = (probe["scene_points"][good], probe["intrinsics"], probe["camera_rotation"], probe["camera_center"],
                 probe["sphere_center"], SPHERE_RADIUS)
    return tuple(1e3 * float(np.sqrt(np.trace(sphere_center_lower_bound(*arguments, outline_std_px=std))))
                 for std in (0.0, 1.0 / OUTLINE_PRIOR_WEIGHT, None))


def main(repeats: int = 5, draws: int = 0) -> None:
    rows = []
    for seed in range(5):
        probe = noisy_probe(seed)
        args = (probe["scene_points"], probe["image_points"], probe["intrinsics"], SPHERE_RADIUS)
        axis, half_angle = outline_cone(probe["outline"], probe["intrinsics"])
        distance = camera_distance(half_angle, SPHERE_RADIUS)
        good = np.ones(len(probe["scene_points"]), dtype=bool)
        good[list(OUTLIERS)] = False
        with_outline = calibrate_probe(*args, outline=probe["outline"])
        without = calibrate_probe(*args)
        error = lambda point: 1e3 * float(np.linalg.norm(point - probe["sphere_center"]))  # noqa: E731
        rows.append(dict(
            seed=seed, bounds=_bounds_mm(probe),
            outline=error(with_outline.sphere_center), outline_linear=error(with_outline.linear_sphere_center),
            free=error(without.sphere_center), free_linear=error(without.linear_sphere_center),
            time_outline=_best_time(lambda: calibrate_probe(*args, outline=probe["outline"]), repeats),
            time_free=_best_time(lambda: calibrate_probe(*args), repeats),
            time_linear=_best_time(lambda: linear_registration(
                probe["scene_points"][good], probe["image_points"][good], probe["intrinsics"], axis, distance,
                SPHERE_RADIUS), repeats),
            outliers_found=bool((~with_outline.inliers[list(OUTLIERS)]).all() and (~without.inliers[list(OUTLIERS)]).all()),
        ))
    print(f"probes: {len(rows)}, 20 correspondences each (1 px noise, 2 outliers), times best of {repeats}")
    print("sphere-centre error (mm) per probe; CRB = Cramér–Rao bound √trace Cov(S) for the 18 good clicks")
    print(" probe | CRB exact/0.2px/no outline | outline: refined  paper-linear | no outline: refined  paper-linear "
          "| ms outline / no outline")
    for row in rows:
        print(f"   {row['seed']}   | {row['bounds'][0]:5.2f} / {row['bounds'][1]:5.2f} / {row['bounds'][2]:5.2f}     "
              f"|        {row['outline']:6.2f}   {row['outline_linear']:6.2f}      |          {row['free']:6.2f}   "
              f"{row['free_linear']:6.2f}      | {row['time_outline'] * 1e3:5.1f} / {row['time_free'] * 1e3:5.1f}")
    median = lambda key: float(np.median([row[key] for row in rows]))  # noqa: E731
    print(f"with the outline: refined median {median('outline'):.2f} mm (max {max(r['outline'] for r in rows):.2f}; "
          f"target < 10), paper linear median {median('outline_linear'):.2f} mm")
    print(f"without an outline: refined median {median('free'):.2f} mm (max {max(r['free'] for r in rows):.2f}), "
          f"paper linear (with the refined cone) median {median('free_linear'):.2f} mm")
    print(f"calibrate_probe time per probe: median {median('time_outline') * 1e3:.1f} ms with the outline, "
          f"{median('time_free') * 1e3:.1f} ms without (max {max(r['time_free'] for r in rows) * 1e3:.1f}; "
          f"target < 200 ms); paper linear alone {median('time_linear') * 1e3:.2f} ms")
    print(f"gross outliers flagged in every probe: {all(r['outliers_found'] for r in rows)}")
    if draws:
        print(f"Monte Carlo, {draws} further noise draws per probe: RMS error vs the bound (mm)")
        for seed in range(5):
            errors = {"outline": [], "free": []}
            for draw in range(1, draws + 1):
                probe = noisy_probe(seed, draw=draw)
                args = (probe["scene_points"], probe["image_points"], probe["intrinsics"], SPHERE_RADIUS)
                for key, outline in (("outline", probe["outline"]), ("free", None)):
                    result = calibrate_probe(*args, outline=outline)
                    errors[key].append(np.linalg.norm(result.sphere_center - probe["sphere_center"]))
            bounds = _bounds_mm(noisy_probe(seed))
            rms = {key: 1e3 * float(np.sqrt(np.mean(np.square(value)))) for key, value in errors.items()}
            above = {key: float(np.mean(np.asarray(value) > 0.01)) for key, value in errors.items()}
            print(f"   {seed}: outline RMS {rms['outline']:5.2f} (CRB exact {bounds[0]:5.2f}, 0.2 px {bounds[1]:5.2f}), "
                  f"> 1 cm in {above['outline']:.0%} | no outline RMS {rms['free']:5.2f} (CRB {bounds[2]:5.2f}), "
                  f"> 1 cm in {above['free']:.0%}")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 5, int(sys.argv[2]) if len(sys.argv) > 2 else 0)
