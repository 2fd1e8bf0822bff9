"""Issue 18's matrix: every stage on every variant of the capture family, one table (a script, not a test).

    python tests/bench/bench_matrix.py [--quality full|ci] [--seeds 3 4] [--variants closed chrome ...]
                                       [--out DIR] [--json rows.json]

For each variant (``usdrelight sample --list``) and seed it generates the capture
(``--quality full``: the generator's full quality, 320 x 240 views and 384 px probes at 256 spp;
``ci``: :data:`usdrelight.samplegen.matrix.CI_QUALITY`, what tests/test_family_matrix.py runs), runs
calibrate, radiance, materials and relight, and prints one markdown table
(:func:`usdrelight.samplegen.matrix.table`): variant × (the largest sphere-centre error, the median
registration error over the probes, the worst albedo error of an estimated cluster, the clusters'
statuses against the truth's, the largest authored albedo, the relit comparison view's per-triangle
median and 8 x 8-block mean errors, seconds). The seeds default to ones no constant of the pipeline
was chosen on. With ``--json`` the rows are also written as JSON (for docs/results.md).

Full quality takes several minutes per capture on 2 cores (the generator's renders dominate).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from usdrelight.samplegen import VARIANTS, matrix  # noqa: E402

#: What ``--quality full`` passes to the generator (its defaults) and to the stages (theirs).
FULL_QUALITY: dict = {}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quality", choices=("full", "ci"), default="full")
    parser.add_argument("--seeds", type=int, nargs="+", default=[3, 4])
    parser.add_argument("--variants", nargs="+", default=[v for v in VARIANTS if v != "room"])
    parser.add_argument("--out", type=Path, default=None, help="keep the captures here (default: a temporary folder)")
    parser.add_argument("--json", type=Path, default=None, help="also write the rows as JSON")
    args = parser.parse_args(argv)
    quality = FULL_QUALITY if args.quality == "full" else matrix.CI_QUALITY
    parameters = {} if args.quality == "full" else matrix.CI_PARAMETERS
    rows = []
    with tempfile.TemporaryDirectory() as scratch:
        root = args.out or Path(scratch)
        for variant in args.variants:
            for seed in args.seeds:
                started = time.perf_counter()
                stage = matrix.generate(variant, root / f"{variant}-{seed}", seed=seed, quality=quality)
                generated = time.perf_counter() - started
                rows.append(matrix.process_and_score(stage, variant=variant, seed=seed, parameters=parameters))
                print(f"{variant} seed {seed}: generated in {generated:.0f} s, processed in "
                      f"{sum(rows[-1].seconds.values()):.0f} s", flush=True)
    print(f"\nquality {args.quality}, seeds {args.seeds}\n")
    print(matrix.table(rows))
    if args.json:
        matrix.write_rows(args.json, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
