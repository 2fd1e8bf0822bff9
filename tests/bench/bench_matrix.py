"""Issue 18's matrix: every stage on every variant of the capture family, one table (a script, not a test).

    python tests/bench/bench_matrix.py [--quality full|ci] [--seeds 3 4] [--variants closed chrome ...]
                                       [--out DIR] [--json rows.json] [--markdown docs/results-family.md]
    python tests/bench/bench_matrix.py --rescore DIR ... [--markdown FILE]   (score captures processed before)

For each variant (``usdrelight sample --list``) and seed it generates the capture
(``--quality full``: the generator's full quality, 320 x 240 views and 384 px probes at 256 spp;
``ci``: :data:`usdrelight.samplegen.matrix.CI_QUALITY`, what tests/test_family_matrix.py runs), runs
calibrate, radiance, materials and relight, and prints one markdown table
(:func:`usdrelight.samplegen.matrix.table`): variant × (the largest sphere-centre error, the median
registration error over the probes, the worst albedo error of an estimated cluster, the clusters'
statuses against the truth's, the largest authored albedo, the relit comparison view's per-triangle
median and 8 x 8-block mean errors, seconds). The seeds default to ones no constant of the pipeline
was chosen on. With ``--json`` the rows are also written as JSON; with ``--markdown`` the table goes
into that file with the command, commit and date (docs/results-family.md, linked from the README).
``--rescore`` scores capture folders already processed (``--out`` of an earlier run) without
generating or processing anything: the table of a run that was stopped before its end.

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
    parser.add_argument("--markdown", type=Path, default=None, help="also write the table (with how it was made) here")
    parser.add_argument("--rescore", type=Path, nargs="+", default=None,
                        help="score these processed capture folders (VARIANT-SEED) instead of generating")
    args = parser.parse_args(argv)
    if args.rescore:
        rows = [_rescore(folder) for folder in args.rescore]
        print(matrix.table(rows))
        if args.markdown:
            _write_markdown(args.markdown, rows, "(rescored) " + " ".join(sys.argv[1:]), args.quality, None)
        return 0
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
    if args.markdown:
        _write_markdown(args.markdown, rows, " ".join(sys.argv[1:]), args.quality, args.seeds)
    return 0


def _rescore(folder: Path):
    """The matrix row of a capture folder ``VARIANT-SEED`` processed before (its result.usda; the
    processing seconds are not known then)."""
    variant, _, seed = folder.name.rpartition("-")
    result = folder / "stage.usdrelight" / "result.usda"
    if not result.is_file():
        raise SystemExit(f"{folder}: not processed (no {result})")
    return matrix.score(folder, result, variant=variant, seed=int(seed))


def _write_markdown(path: Path, rows, command: str, quality: str, seeds) -> None:
    import datetime
    import subprocess

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=Path(__file__).resolve().parents[2]).stdout.strip() or "unknown"
    text = (f"# The capture family: every stage on every variant\n\n"
            f"Generated by `python tests/bench/bench_matrix.py {command}` at commit {commit} on "
            f"{datetime.date.today().isoformat()} ({quality} quality; 2-core machine). Each row is one capture of "
            f"`usdrelight sample VARIANT --seed N` with exact truth, through calibrate, radiance, materials and "
            f"relight with the default parameters. Columns: the largest sphere-centre error (exact clicks), the "
            f"median lat-long registration error, the worst albedo error of an estimated cluster (max over R, G, B), "
            f"the clusters whose status is not `estimated` or not the truth's, the largest authored albedo, the "
            f"relit comparison view's median per-triangle and mean 8 x 8-block errors on the estimated surfaces "
            f"(issue 18's targets: 2 mm, 2 mm, 0.02, every status right, <= 1, 5 %, 5 %), seconds of processing.\n\n"
            + matrix.table(rows) + "\n")
    path.write_text(text)
    print(f"wrote {path}")


if __name__ == "__main__":
    raise SystemExit(main())
