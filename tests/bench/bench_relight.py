"""Benchmark of relit renders (a script, not a test).

    python tests/bench/bench_relight.py [--result OUTDIR/result.usda] [--lighting relight]

Without ``--result`` it first processes a copy of the committed sample (every stage, the relight
stage's own renders at 1 spp; a few minutes). Then, in the same run, with the lighting's variant
selected (its lighting as plain UsdLux / UsdPreviewSurface, as the relight stage and ``usdrelight
render`` render it):

* a 640 x 480 render of the relight input view under the lighting at the relight stage's default
  spp, timed end to end (scene build + render + triangle ids) and in samples per second (issue
  target: < 30 s here);
* noise against spp: 320 x 240 renders at 4 ... 256 spp against a 1024-spp reference of the same
  scene; the relative RMS error over the estimated surfaces should fall as 1 / sqrt(spp).

Timings never gate tests: the machine is shared and noisy.
"""

from __future__ import annotations

import argparse
import contextlib
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

SAMPLE = Path(__file__).resolve().parents[2] / "samples" / "room"
VIEW = "/Room/Capture/Views/relight"


def _result(argument: str | None) -> Path:
    if argument:
        return Path(argument)
    from usdrelight.pipeline import process

    folder = Path(tempfile.mkdtemp(prefix="bench_relight_")) / "room"
    shutil.copytree(SAMPLE, folder, ignore=shutil.ignore_patterns("*.usdrelight"))
    print(f"processing a copy of the sample in {folder} (every stage; the relight stage's own renders at 1 spp) ...",
          flush=True)
    process(folder / "stage.usda", parameters={"relight.spp": 1, "relight.score_spp": 1, "relight.preview": False})
    return folder / "stage.usdrelight" / "result.usda"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--result", default=None, help="a processed result.usda (default: process the sample)")
    parser.add_argument("--lighting", default="relight", help="a probe or rig name of the stage")
    arguments = parser.parse_args()

    from pxr import Usd

    import usdrelight  # noqa: F401
    from usdrelight.render import bridge, relight
    from usdrelight.usd import triangle_ids
    from usdrelight.render.mitsuba_env import select_variant
    from usdrelight.stages.relight import DEFAULTS
    from usdrelight.usd.lighting import lighting_selected

    stage = Usd.Stage.Open(str(_result(arguments.result)))
    scope = contextlib.ExitStack()  # the variant stays selected for the whole run
    lighting = scope.enter_context(lighting_selected(stage, arguments.lighting))
    print(f"Mitsuba variant: {select_variant()}; lighting '{lighting.name}' ({lighting.kind})")
    relight.render_lighting(stage, lighting, VIEW, 64, 48, 4)  # JIT warm-up, not timed
    spp = int(DEFAULTS["spp"])
    started = time.perf_counter()
    _, _, rate = relight.render_lighting(stage, lighting, VIEW, 640, 480, spp)
    seconds = time.perf_counter() - started
    print(f"640x480 @ {spp} spp: {seconds:.1f} s end to end (target < 30 s), render {rate / 1e6:.2f} M samples/s")

    width, height = 320, 240
    scene = relight.lighting_scene(stage, lighting, VIEW, width, height, 1024)
    ids = bridge.render_triangle_ids(scene)
    estimated = triangle_ids.estimated_triangles(stage)
    mask = (ids >= 0) & (ids < len(estimated)) & estimated[np.clip(ids, 0, None)]
    reference, _ = relight.render_progressive(scene, 1024, seed=99)
    print(f"noise on the estimated surfaces ({mask.sum()} px) vs a 1024-spp reference, {width}x{height}:")
    print("   spp   rel. RMS   x sqrt(spp)   seconds")
    for count in (4, 16, 64, 256):
        started = time.perf_counter()
        image, _ = relight.render_progressive(scene, count, seed=1)
        seconds = time.perf_counter() - started
        relative = np.sqrt(np.mean((image[mask] - reference[mask]) ** 2)) / np.mean(reference[mask])
        print(f"  {count:4d}   {relative:8.4f}   {relative * np.sqrt(count):10.3f}   {seconds:7.2f}")


if __name__ == "__main__":
    main()
