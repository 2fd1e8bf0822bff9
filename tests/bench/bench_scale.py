"""Issue 23's scale benchmark: the stages on scan-like tessellations of the quick room (a script, not a test).

    python tests/bench/bench_scale.py [LEVEL ...] [--variant closed] [--stages calibrate radiance materials relight]
                                      [--out DIR] [--seed 0]

For each tessellation level K (default 0 3 5) it generates the quick capture (``usdrelight sample
VARIANT --quick --tessellate K``: every modelled triangle split into 4^K irregular ones, the same
surfaces and photographs), then runs the stages (default calibrate, radiance) through
:func:`usdrelight.pipeline.process` in a child process, one stage after the other, and prints a
table: per level and stage the triangles, the seconds, the child's peak RSS after that stage
(``resource.getrusage``; the peak is cumulative over the child's life, so a later stage's figure
includes the earlier ones') and the time against the smallest level measured in the same run.
Generation is not timed. Timings are wall-clock on a shared machine: compare levels within one run.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

#: What the child process runs: the stages one by one, a JSON line per stage on stdout.
CHILD = r"""
import json, resource, sys, time
from usdrelight.pipeline import process
from usdrelight.scene.scene_mesh import SceneMesh
from usdrelight.usd.capture import read_capture
from pxr import Usd

stage_path, out_dir, stages = sys.argv[1], sys.argv[2], sys.argv[3].split(",")
triangles = SceneMesh.from_capture(read_capture(Usd.Stage.Open(stage_path))).triangle_count
for name in stages:
    started = time.perf_counter()
    process(stage_path, out_dir, stages=[name], force=True)
    seconds = time.perf_counter() - started
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kB on Linux
    print("BENCH " + json.dumps({"stage": name, "triangles": triangles, "seconds": seconds, "peak_mb": peak}),
          flush=True)
if "materials" in stages:
    from pathlib import Path
    from usdrelight.samplegen import matrix
    row = matrix.score(Path(stage_path).parent, Path(out_dir) / "result.usda", variant="bench", seed=0)
    print("SCORE " + json.dumps({"clusters": {n: c["albedo"] for n, c in row.clusters.items()},
                                 "errors": {n: c["error"] for n, c in row.clusters.items()},
                                 "relit_triangle_median": row.relit_triangle_median,
                                 "relit_block_mean": row.relit_block_mean}), flush=True)
"""


def generate(variant: str, out: Path, level: int, seed: int) -> Path:
    subprocess.run(["usdrelight", "sample", variant, str(out), "--quick", "--tessellate", str(level),
                    "--seed", str(seed), "-q"], check=True)
    return out / "stage.usda"


def measure(stage: Path, stages: list[str]) -> tuple[list[dict], dict | None]:
    """The child's per-stage rows (a failing stage ends the level with what it measured so far) and,
    with the materials stage, its scores against the truth (albedos; relit errors with relight)."""
    done = subprocess.run([sys.executable, "-c", CHILD, str(stage), str(stage.parent / "out"), ",".join(stages)],
                          capture_output=True, text=True)
    rows = [json.loads(line[6:]) for line in done.stdout.splitlines() if line.startswith("BENCH ")]
    scores = [json.loads(line[6:]) for line in done.stdout.splitlines() if line.startswith("SCORE ")]
    if done.returncode:
        print(f"{stage}: the child failed (exit {done.returncode}):\n{done.stderr[-2000:]}", file=sys.stderr)
    return rows, (scores[0] if scores else None)


def score_table(scores: dict[int, dict]) -> str:
    """Per level: the worst albedo error against the truth, the largest difference from the
    smallest level's albedos (issue 23: tessellation must not change them), the relit errors."""
    levels = [level for level in sorted(scores) if scores[level]]
    if not levels:
        return ""
    base = scores[levels[0]]["clusters"]
    lines = [f"| K | worst albedo error | max |albedo − K={levels[0]}| | relit median | relit blocks |",
             "|---|---:|---:|---:|---:|"]
    for level in levels:
        entry = scores[level]
        errors = [e for e in entry["errors"].values() if e is not None and e == e]
        differences = [max(abs(a - b) for a, b in zip(entry["clusters"][n], base[n])) for n in base
                       if base[n] is not None and entry["clusters"].get(n) is not None]
        lines.append(f"| {level} | {max(errors, default=float('nan')):.4f} | "
                     f"{max(differences, default=float('nan')):.4f} | {entry['relit_triangle_median']:.4f} | "
                     f"{entry['relit_block_mean']:.4f} |")
    return "\n".join(lines)


def table(results: dict[int, list[dict]]) -> str:
    levels = sorted(results)
    base = {row["stage"]: row["seconds"] for row in results[levels[0]]} if levels else {}
    lines = [f"| K | triangles | stage | seconds | peak RSS MB | × K={levels[0] if levels else 0} |",
             "|---|---:|---|---:|---:|---:|"]
    for level in levels:
        for row in results[level]:
            ratio = row["seconds"] / base[row["stage"]] if base.get(row["stage"]) else float("nan")
            lines.append(f"| {level} | {row['triangles']} | {row['stage']} | {row['seconds']:.1f} | "
                         f"{row['peak_mb']:.0f} | {ratio:.1f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("levels", type=int, nargs="*", default=[0, 3, 5], help="tessellation levels K")
    parser.add_argument("--variant", default="room", help="sample name (room, or a variant: usdrelight sample --list)")
    parser.add_argument("--stages", nargs="+", default=["calibrate", "radiance"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="keep the captures here (default: a temporary folder)")
    args = parser.parse_args(argv)
    results: dict[int, list[dict]] = {}
    scores: dict[int, dict] = {}
    with tempfile.TemporaryDirectory() as scratch:
        root = args.out or Path(scratch)
        for level in args.levels:
            started = time.perf_counter()
            stage = generate(args.variant, root / f"{args.variant}-K{level}", level, args.seed)
            generated = time.perf_counter() - started
            results[level], scores[level] = measure(stage, args.stages)
            total = sum(row["seconds"] for row in results[level])
            print(f"K={level}: generated in {generated:.0f} s, {' + '.join(args.stages)} in {total:.1f} s", flush=True)
    print(f"\n{args.variant} --quick, stages {', '.join(args.stages)}\n")
    print(table(results))
    if any(scores.values()):
        print("\n" + score_table(scores))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
