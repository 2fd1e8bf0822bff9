"""Benchmark of radiance registration (a script, not a test).

    python tests/bench/bench_radiance.py [--width 2048] [--probe-size 1024] [--repeats 3]

Builds a 2048 x 1024 lat-long map from a 1024² probe photo of the committed sample room (its
morning probe, resampled to 1024², with the TRUE calibration from truth.json so that no earlier
stage is needed) and times, in the same run:

* the baseline: the naive unwarp of the same probe (skylibs/HDRShop-style, vectorized numpy:
  directions -> orthographic mirror-ball pixels -> bilinear resampling);
* usdrelight's registration: position map, Alhazen per point, occlusion of the reflected segments,
  resampling; and the naive map + distortion image that the stage also writes. Twice: with the
  position map rasterized exactly (radiance/latlong_raster.py, the default for scenes of up to
  ``latlong_raster.MAX_TRIANGLES`` triangles; it also proves most reflected segments unblocked, so
  only the rest are ray-cast) and with one Embree ray per pixel (the path for larger scenes).

Prints seconds per step, the ratio (registration core / naive unwarp), Alhazen solves/s, rays/s and
the peak memory (ru_maxrss). Timings never gate tests: the machine is shared and noisy.

The registration runs all its steps chunk by chunk (a few lat-long rows at a time) on
``--threads`` threads (default: all cores; the rasterizer's batches too), so a step's line is its
thread-seconds summed over the chunks divided by the number of threads -- its share of the wall
time; the steps add up to about the core's wall time. Both the baseline and the core are also
given in process CPU seconds, which a machine busy with other work disturbs less than the wall
clock (the ratio of the wall times is the one the issue asks for). ``--threads 1`` gives each
step's plain single-core cost.
"""

from __future__ import annotations

import argparse
import resource
import time
from pathlib import Path

import numpy as np

from usdrelight.radiance import latlong_raster, latlong_registration
from usdrelight.radiance.latlong_registration import grid_directions, naive_unwarp, register_probe
from usdrelight.scene.raycast import RayCaster
from usdrelight.scene.scene_mesh import SceneMesh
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
        latlong_registration.PIPELINE_THREADS = max(1, args.threads)
        latlong_raster.RASTER_THREADS = max(1, args.threads)
    width, height = args.width, args.width // 2
    probe, scene = true_probe_view(SAMPLE, "morning", args.probe_size)
    caster = RayCaster(scene)
    print(f"{width}x{height} lat-long from a {args.probe_size}² probe; {scene.triangle_count} triangles; "
          f"ray casting: {caster.backend}; {latlong_registration.PIPELINE_THREADS} pipeline thread(s), "
          f"{latlong_raster.RASTER_THREADS} rasterizer thread(s)")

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
            latlong_registration.RASTERIZE_POSITION_MAP = rasterize
            timings: dict = {}
            start, start_cpu = time.perf_counter(), time.process_time()
            register_probe(caster, scene.face_normals, probe, width, height, naive=False, distortion=False,
                           timings=timings)
            core_times[name].append(time.perf_counter() - start)
            core_cpu[name].append(time.process_time() - start_cpu)
            full: dict = {}
            register_probe(caster, scene.face_normals, probe, width, height, timings=full)
            steps[name].append({**timings, "naive": full["naive"], "distortion": full["distortion"]})
    latlong_registration.RASTERIZE_POSITION_MAP = True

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
    _crossover(scene, probe, width, height, args.repeats)


def _crossover(scene, probe, width: int, height: int, repeats: int) -> None:
    """Position map alone, rasterized vs one Embree ray per pixel, for the scene's triangles split
    1 -> 4 (midpoints) 0, 1, 2 times: where latlong_raster.MAX_TRIANGLES should sit."""
    directions = grid_directions(width, height).T.copy()
    triangles = scene.triangle_vertices
    print("position map alone (process CPU seconds, all threads):")
    for level in range(3):
        subdivided = SceneMesh.from_arrays([("/Split", triangles.reshape(-1, 3),
                                             np.arange(3 * len(triangles)).reshape(-1, 3))])
        caster = RayCaster(subdivided)
        rasterizer = latlong_raster.LatlongRasterizer(width, height)

        def rasterize():
            rasterizer.closest_hits(rasterizer.triangles(triangles, probe.sphere_center), t_min=probe.sphere_radius)

        def cast():
            caster.closest_hit_rows(probe.sphere_center, directions, t_min=probe.sphere_radius)

        seconds = {}
        for name, work in (("rasterized", rasterize), ("ray-cast", cast)):
            best = np.inf
            for _ in range(repeats):
                start = time.process_time()
                work()
                best = min(best, time.process_time() - start)
            seconds[name] = best
        print(f"  {len(triangles):6d} triangles: rasterized {seconds['rasterized']:6.3f} s, ray-cast "
              f"{seconds['ray-cast']:6.3f} s  (ratio {seconds['rasterized'] / seconds['ray-cast']:5.2f})")
        triangles = _split(triangles)


def _split(triangles: np.ndarray) -> np.ndarray:
    """Each triangle (T, 3, 3) into four at its edge midpoints (same surface)."""
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    ab, bc, ca = (a + b) / 2, (b + c) / 2, (c + a) / 2
    return np.concatenate([np.stack(t, axis=1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])


if __name__ == "__main__":
    main()
