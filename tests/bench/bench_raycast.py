"""Benchmark of the ray caster (a script, not a test).

    PYTHONPATH=. python tests/bench/bench_raycast.py [--width 2048] [--height 1024] [--baseline-rays 16384]

Casts one ray per pixel of a width x height lat-long map from a point inside the sample room
(:func:`usdrelight.samplegen.room_scene.build_room_surfaces`: walls, floor, ceiling, box, light; a window
lets some rays out) and times, in one run on the same machine:

* ``RayCaster(backend="embree").intersect`` (closest hit, float64 refinement included) and
  ``occluded`` (segments to 1 m) on all the rays;
* the coordinate-row queries ``closest_hit_rows`` / ``occluded_rows`` (float32 distances, no
  refinement) as the radiance pipeline calls them: chunks of 16384 rays, one call per chunk, on
  all cores -- essentially Embree's own tracing time, the floor of the registration's ray casting;
* the numpy backend on the first ``--baseline-rays`` rays, as the same-run baseline (rays/s);

then prints absolute rays/s and the Embree / numpy ratio, and checks that both backends agree on
the baseline rays.
"""

from __future__ import annotations

import argparse
import os
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from usdrelight.scene.raycast import RayCaster
from usdrelight.scene.scene_mesh import SceneMesh
from usdrelight.samplegen.room_scene import build_room_surfaces

#: Where the rays start: inside the room, off-centre, clear of the box.
VIEWPOINT = np.array([0.4, 1.3, 0.2])


def latlong_directions(width: int, height: int) -> np.ndarray:
    """(height * width, 3) unit directions at the pixel centres of a Y-up lat-long map."""
    phi = (np.arange(width) + 0.5) / width * 2 * np.pi
    theta = (np.arange(height) + 0.5) / height * np.pi
    sin_theta = np.sin(theta)[:, None]
    directions = np.stack(np.broadcast_arrays(sin_theta * np.sin(phi), np.cos(theta)[:, None],
                                              sin_theta * np.cos(phi)), axis=-1)
    return directions.reshape(-1, 3)


def _timed(function, repeats: int):
    best, result = np.inf, None
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        best = min(best, time.perf_counter() - start)
    return best, result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=2048)
    parser.add_argument("--height", type=int, default=1024)
    parser.add_argument("--baseline-rays", type=int, default=16384)
    parser.add_argument("--repeats", type=int, default=3)
    arguments = parser.parse_args()

    surfaces = build_room_surfaces()
    scene = SceneMesh.from_arrays([(s.name, s.vertices, s.triangles) for s in surfaces])
    directions = latlong_directions(arguments.width, arguments.height)
    origins = np.broadcast_to(VIEWPOINT, directions.shape)
    n, n_baseline = len(directions), min(arguments.baseline_rays, len(directions))
    print(f"scene: {scene.triangle_count} triangles in {scene.mesh_count} meshes; "
          f"{arguments.width}x{arguments.height} = {n} rays")

    build_seconds, embree = _timed(lambda: RayCaster(scene, backend="embree"), 1)
    intersect_seconds, hits = _timed(lambda: embree.intersect(origins, directions), arguments.repeats)
    occluded_seconds, _ = _timed(lambda: embree.occluded(origins, directions, 1.0), arguments.repeats)
    direction_rows = np.ascontiguousarray(directions.T)
    chunks = [slice(start, min(start + 16384, n)) for start in range(0, n, 16384)]
    threads = max(1, min(os.cpu_count() or 1, 8))

    def in_chunks(query):
        with ThreadPoolExecutor(max_workers=threads) as pool:
            return list(pool.map(query, chunks))

    rows_seconds, _ = _timed(
        lambda: in_chunks(lambda rows: embree.closest_hit_rows(VIEWPOINT, direction_rows[:, rows])), arguments.repeats)
    rows_occluded_seconds, _ = _timed(
        lambda: in_chunks(lambda rows: embree.occluded_rows(VIEWPOINT, direction_rows[:, rows], 1.0)),
        arguments.repeats)
    numpy_caster = RayCaster(scene, backend="numpy")
    baseline_seconds, reference = _timed(
        lambda: numpy_caster.intersect(origins[:n_baseline], directions[:n_baseline]), 1)

    embree_rate, occluded_rate, numpy_rate = n / intersect_seconds, n / occluded_seconds, n_baseline / baseline_seconds
    agree = np.mean(hits.triangle[:n_baseline] == reference.triangle)
    print(f"embree build:        {build_seconds * 1e3:8.1f} ms")
    print(f"embree intersect:    {intersect_seconds:8.3f} s  {embree_rate / 1e6:8.2f} Mrays/s  "
          f"({hits.hit.mean():.1%} hit; best of {arguments.repeats})")
    print(f"embree occluded:     {occluded_seconds:8.3f} s  {occluded_rate / 1e6:8.2f} Mrays/s")
    print(f"embree rows closest: {rows_seconds:8.3f} s  {n / rows_seconds / 1e6:8.2f} Mrays/s  "
          f"(closest_hit_rows, 16384-ray chunks on {threads} threads)")
    print(f"embree rows occluded:{rows_occluded_seconds:8.3f} s  {n / rows_occluded_seconds / 1e6:8.2f} Mrays/s")
    print(f"numpy intersect:     {baseline_seconds:8.3f} s  {numpy_rate / 1e6:8.4f} Mrays/s  "
          f"({n_baseline} rays; {n / numpy_rate:.1f} s extrapolated to {n})")
    print(f"ratio embree/numpy:  {embree_rate / numpy_rate:8.1f}x  (triangle ids equal on {agree:.4%} of the baseline)")


if __name__ == "__main__":
    main()
