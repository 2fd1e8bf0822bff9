"""Benchmark of relit renders (a script, not a test).

    python tests/bench/bench_relight.py [--result OUTDIR/result.usda] [--lighting relight]

Without ``--result`` it first processes a copy of the committed sample (calibrate, radiance,
materials; a few minutes). Then, in the same run:

* a 640 x 480 render of the relight input view under the lighting at the relight stage's default
  spp, timed end to end (scene build + render + triangle ids) and in samples per second (issue
  target: < 30 s here), with the distant radiance the stage renders with (a probe lighting's
  fitted unseen sky and sun, stages/relight/sky_estimate.lighting_environment, timed apart: the relight stage makes it
  once per lighting and authors it; ``usdrelight render`` reads it);
* noise against spp: 320 x 240 renders at 4 ... 256 spp against a 1024-spp reference of the same
  scene; the relative RMS error over the estimated surfaces should fall as 1 / sqrt(spp).

Timings never gate tests: the machine is shared and noisy.
"""

from __future__ import annotations

import argparse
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
    print(f"processing a copy of the sample in {folder} (calibrate, radiance, materials) ...", flush=True)
    process(folder / "stage.usda", stages=["calibrate", "radiance", "materials"])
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
    from usdrelight.stages.relight import DEFAULTS, lighting_environment
    from usdrelight.usd.lighting import find_lightings

    stage = Usd.Stage.Open(str(_result(arguments.result)))
    lighting = next(l for l in find_lightings(stage) if l.name == arguments.lighting)
    print(f"Mitsuba variant: {select_variant()}; lighting '{lighting.name}' ({lighting.kind})")

    # the distant radiance as the relight stage and `usdrelight render` use it: the fitted unseen sky
    # (and sun) of a probe lighting, computed once per lighting (None for a rig)
    started = time.perf_counter()
    environment, _ = lighting_environment(stage, lighting)
    if environment is not None:
        print(f"unseen-sky fit: {time.perf_counter() - started:.1f} s (once per lighting, not per render)")
    relight.render_lighting(stage, lighting, VIEW, 64, 48, 4, environment=environment)  # JIT warm-up, not timed
    spp = int(DEFAULTS["spp"])
    started = time.perf_counter()
    _, _, rate = relight.render_lighting(stage, lighting, VIEW, 640, 480, spp, environment=environment)
    seconds = time.perf_counter() - started
    print(f"640x480 @ {spp} spp: {seconds:.1f} s end to end (target < 30 s), render {rate / 1e6:.2f} M samples/s")

    width, height = 320, 240
    scene = relight.lighting_scene(stage, lighting, VIEW, width, height, 1024, environment=environment)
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
