"""Comparison of the coherence weightings of the materials stage (paper §5.2.2; a script, not a test).

    python tests/bench/bench_weighting.py [--processed OUTDIR] [--iterations 0 [3]]

The coherent albedo of a material cluster is a weighted mean of its triangles' estimates. The
paper weights by w_t ∝ 1/d_t (d_t: the triangle's distance to the sphere whose probe lit it: the
radiance is most accurate near the sphere) and suggests adding the triangle's radiance variance
("the per triangle BRDF estimate is less accurate for triangles with a large texture variance").
The stage's ``weighting`` parameter: ``distance`` (the paper's), ``distance+variance`` (times
1/(1 + cv_t²), cv_t the relative std of the triangle's radiance in its view) and ``equal`` (the
baseline). All three keep the stage's robust outlier rejection.

Processes a copy of the committed sample (calibrate and radiance once, into a temporary OUTDIR, or
reuses a processed OUTDIR given with ``--processed``), then runs the materials stage once per
weighting and per ``--iterations`` value (0 = the eq. 2 estimate only, fast; 3 = the default
rendered refinement, ~2 min per run on 2 cores), and prints per cluster the true albedo
(truth/truth.json), each weighting's estimate and its max absolute error over R, G, B.

What was measured with it, and why ``distance`` is the default: docs/notes/2026-12-13-coherence-weightings.md.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

SAMPLE = Path(__file__).resolve().parents[2] / "samples" / "room"
WEIGHTINGS = ("equal", "distance", "distance+variance")


def _format(values) -> str:
    return "(" + ", ".join(f"{v:.3f}" for v in values) + ")"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--processed", type=Path, default=None,
                        help="a processed OUTDIR of the sample (calibrate and radiance have run)")
    parser.add_argument("--iterations", type=int, nargs="+", default=[0])
    args = parser.parse_args()

    import usdrelight
    from usdrelight.samplegen.scoring import load_truth

    started = time.perf_counter()
    if args.processed is not None:
        from pxr import Sdf

        out_dir = Path(args.processed).resolve()
        # result.usda sublayers the user's stage last (pipeline.write_result_layer)
        result_layer = Sdf.Layer.FindOrOpen(str(out_dir / "result.usda"))
        stage_path = (out_dir / list(result_layer.subLayerPaths)[-1]).resolve()
    else:
        folder = Path(tempfile.mkdtemp(prefix="bench_weighting_")) / "room"
        shutil.copytree(SAMPLE, folder, ignore=shutil.ignore_patterns("stage.usdrelight"))
        stage_path, out_dir = folder / "stage.usda", folder / "out"
        usdrelight.process(stage_path, out_dir=out_dir, stages=["calibrate", "radiance"])
        print(f"processed the sample (calibrate, radiance) in {time.perf_counter() - started:.1f} s -> {out_dir}")
    truth = load_truth(SAMPLE)["materials"]
    clusters = sorted(name for name, entry in truth.items() if entry["role"] == "estimate")

    for iterations in args.iterations:
        estimates, seconds = {}, {}
        for weighting in WEIGHTINGS:
            run_started = time.perf_counter()
            result = usdrelight.process(stage_path, out_dir=out_dir, stages=["materials"],
                                        parameters={"materials.weighting": weighting,
                                                    "materials.iterations": iterations, "materials.preview": False})
            seconds[weighting] = time.perf_counter() - run_started
            figures = result.outcomes[0].report.figures
            estimates[weighting] = {name: np.asarray(figures[name]["albedo"]) for name in clusters if name in figures}
        print(f"\nmaterials stage, iterations = {iterations} (" + ", ".join(
            f"{w} {s:.0f} s" for w, s in seconds.items()) + "): estimate and max |error| over R, G, B per weighting")
        header = f"{'cluster':11s} {'true albedo':>21s}" + "".join(f" | {w:>31s}" for w in WEIGHTINGS)
        print(header)
        totals = {w: [] for w in WEIGHTINGS}
        for name in clusters:
            true = np.asarray(truth[name]["albedo"])
            row = f"{name:11s} {_format(true):>21s}"
            for weighting in WEIGHTINGS:
                value = estimates[weighting].get(name)
                if value is None:
                    row += f" | {'not estimated':>31s}"
                    continue
                error = float(np.abs(value - true).max())
                totals[weighting].append(error)
                row += f" | {_format(value):>21s} err {error:.4f}"
            print(row)
        print(f"{'mean error':33s}" + "".join(f" | {np.mean(totals[w]):31.4f}" for w in WEIGHTINGS))
    print(f"\ntotal {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
