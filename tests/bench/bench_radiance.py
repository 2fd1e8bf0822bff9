"""Benchmark of radiance registration (a script, not a test).

    python tests/bench/bench_radiance.py [--width 2048] [--probe-size 1024] [--repeats 3]

Builds a 2048 x 1024 lat-long map from a 1024² probe photo of the committed sample room (its
morning probe, resampled to 1024², with the TRUE calibration from truth.json so that no earlier
stage is needed) and times, in the same run:

* the baseline: the naive unwarp of the same probe (skylibs/HDRShop-style, vectorized numpy:
  directions -> orthographic mirror-ball pixels -> bilinear resampling);
* usdrelight's registration: position map, Alhazen per point, occlusion of the reflected segments,
  resampling; and the naive map + distortion image that the stage also writes. Twice: with the
  position map rasterized exactly (geometry/latlong_raster.py, the default for scenes of up to
  ``latlong_raster.MAX_TRIANGLES`` triangles; it also proves most reflected segments unblocked, so
  only the rest are ray-cast) and with one Embree ray per pixel (the path for larger scenes).

Prints seconds per step, the ratio (registration core / naive unwarp), Alhazen solves/s, rays/s and
the peak memory (ru_maxrss). Timings never gate tests: the machine is shared and noisy.

The registration runs all its steps chunk by chunk (a few lat-long rows at a time) on
``--threads`` threads (default: all cores), so a step's line is its thread-seconds summed over the
chunks divided by the number of threads -- its share of the wall time; the steps add up to about
the core's wall time. Both the baseline and the core are also given in process CPU seconds, which a
machine busy with other work disturbs less than the wall clock (the ratio of the wall times is the
one the issue asks for). ``--threads 1`` gives each step's plain single-core cost.
"""

from __future__ import annotations

import argparse
import resource
import time
from pathlib import Path

from usdrelight.geometry import probe_registration
from usdrelight.geometry.probe_registration import grid_directions, naive_unwarp, register_probe
from usdrelight.geometry.raycast import RayCaster
from usdrelight.samplegen.scoring import true_probe_view

SAMPLE = Path(__file__).resolve().parents[2] / "samples" / "room"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=2048)
    parser.add_argument("--probe-size", type=int, default=1024)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None, help="pipeline threads (default: all cores)")
    args = parser.parse_args()
    if args.threads is not None:
        probe_registration.PIPELINE_THREADS = max(1, args.threads)
    width, height = args.width, args.width // 2
    probe, scene = true_probe_view(SAMPLE, "morning", args.probe_size)
    caster = RayCaster(scene)
    print(f"{width}x{height} lat-long from a {args.probe_size}² probe; {scene.triangle_count} triangles; "
          f"ray casting: {caster.backend}; {probe_registration.PIPELINE_THREADS} pipeline thread(s)")

    variants = {"rasterized": True, "ray-cast": False}  # position map: latlong_raster or Embree per pixel
    naive_times, naive_cpu = [], []
    core_times = {name: [] for name in variants}
    core_cpu = {name: [] for name in variants}
    steps = {name: [] for name in variants}
    for _ in range(args.repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        # a competent vectorized baseline: separable direction grid (sines/cosines per row and column),
        # threaded cache-sized bilinear chunks -- the same building blocks the registration uses
        directions = grid_directions(width, height)
        naive_unwarp(probe, directions)
        naive_times.append(time.perf_counter() - start)
        naive_cpu.append(time.process_time() - start_cpu)
        for name, rasterize in variants.items():
            probe_registration.RASTERIZE_POSITION_MAP = rasterize
            timings: dict = {}
            start, start_cpu = time.perf_counter(), time.process_time()
            register_probe(caster, scene.face_normals, probe, width, height, naive=False, distortion=False,
                           timings=timings)
            core_times[name].append(time.perf_counter() - start)
            core_cpu[name].append(time.process_time() - start_cpu)
            full: dict = {}
            register_probe(caster, scene.face_normals, probe, width, height, timings=full)
            steps[name].append({**timings, "naive": full["naive"], "distortion": full["distortion"]})
    probe_registration.RASTERIZE_POSITION_MAP = True

    naive_s = min(naive_times)
    n = width * height
    print(f"naive unwarp (baseline)           : {naive_s:7.3f} s  (CPU {min(naive_cpu):6.3f} s)")
    for name in variants:
        core_s = min(core_times[name])
        best = {key: min(s[key] for s in steps[name]) for key in steps[name][0]}
        print(f"registration core, {name:<15}: {core_s:7.3f} s  = {core_s / naive_s:5.2f} x the naive unwarp  "
              f"(CPU {min(core_cpu[name]):6.3f} s = {min(core_cpu[name]) / min(naive_cpu):5.2f} x)")
        for key in ("position_map", "alhazen", "occlusion", "resampling", "naive", "distortion"):
            print(f"  {key:<32}: {best[key]:7.3f} s")
        print(f"  Alhazen solves/s                : {n / best['alhazen'] / 1e6:7.2f} M/s")
        print(f"  position map, pixels/s          : {n / best['position_map'] / 1e6:7.2f} M/s")
    print(f"peak memory (ru_maxrss)           : {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:7.0f} MiB")


if __name__ == "__main__":
    main()
