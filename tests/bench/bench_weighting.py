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

Measured on the committed sample (max |error| over R, G, B; 2026-12-13, ``--iterations 0 3``,
307 s; ``distance`` = 1/d times the extrapolated-sky factor 1 / (1 + (x/0.1)²) of
coherence.distance_weights, each view's triangles weighing together by coherence.illumination_cluster_weights;
the back-projection leaving out the pixels at every surface edge):

    iterations  cluster      equal    distance   distance+variance
    0           blue_wall    0.0047   0.0008     0.0011
                red_wall     0.0076   0.0037     0.0037
                white_box    0.0123   0.0025     0.0025
                mean         0.0082   0.0023     0.0024
    3           blue_wall    0.0031   0.0044     0.0044
                red_wall     0.0004   0.0010     0.0010
                white_box    0.0110   0.0054     0.0054
                mean         0.0048   0.0036     0.0036

Before those changes (per-triangle weights with the factor at x₀ = 0.1, only the sky's mixed
pixels left out) ``distance`` gave 0.0245 / 0.0103 / 0.0297 at 0 iterations and 0.0104 / 0.0109 /
0.0132 at 3, equal weights 0.0090 / 0.0050 / 0.0373 and 0.0009 / 0.0096 / 0.0140 (blue / red /
box); with the earlier factor (1 − x)², 0.0196 / 0.0103 / 0.0205 and 0.0154 / 0.0113 / 0.0102. On
other generated captures (``usdrelight sample room --seed N``, whole calibrate -> materials, 3
rendered iterations; blue / red / box), measured before those changes:

    seed 5    equal 0.0197 / 0.0099 / 0.0321    distance 0.0130 / 0.0032 / 0.0133   ((1 − x)²: 0.0263 / 0.0030 / 0.0115)
    seed 11   equal 0.0074 / 0.1576 / 0.0265    distance 0.0059 / 0.0018 / 0.0276   ((1 − x)²: 0.0143 / 0.0024 / 0.0269)

and, with ``distance`` as it is now, seed 5 0.0072 / 0.0028 / 0.0024 and seed 11 0.0031 / 0.0097 /
0.0125 (the table of coherence.illumination_cluster_weights).

So equal weights can fail badly (seed 11's red wall: its far triangles see light the probes do not
measure well), and 1/d stays the default; it is now better than equal weights on the sample too
(mean 0.0036 against 0.0048), though not on every cluster. The variance term changes
little: few triangles vary much inside, and the robust outlier rejection already drops the worst
ones. (What the clusters miss is the sky the probes did not see: with the true sky in those
directions, an experiment outside the package with the (1 − x)² factor, seed 5 gives 0.0031 /
0.0096 / 0.0089 and seed 11 0.0010 / 0.0072 / 0.0066.)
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
