"""Benchmark of the vectorized Alhazen solver (a script, not a test).

    python tests/bench/bench_alhazen.py [--points 1000000] [--baseline-points 1000] [--skip-eigvals]

Times (best of a few runs: wall clock, and the process CPU time, which a busy machine disturbs
less), in one run on the same machine:
* solve_reflection_points for N random visible configurations (a camera and a sphere per point),
  with the default Halley method (and how many points it handed to its quartic fallback), the
  Aberth and the companion-eigenvalue quartic solvers;
* solve_plane_angles for the same N (c, ρ, δ), Halley and Aberth;
* the radiance-stage case: one camera and one sphere, the 2048 x 1024 directions of a lat-long
  map at random distances (2.1 M points), by solve_reflection_points and by solve_plane_cosines
  (the plane form that the registration pipeline calls: cos δ and sin δ per direction, no δ);
* scene_points_to_pixels for N points (solve + facing test + projection);
* the forward model reflect_pixels for N pixels (ray–sphere intersection and reflection);
* a per-point baseline: np.roots on (Q), root selection and the same Newton polish, in a Python
  loop over a subset, extrapolated to N.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from usdrelight.optics.alhazen import (
    _newton_polish,
    scene_points_to_pixels,
    solve_plane_angles,
    solve_plane_cosines,
    solve_reflection_points,
)
from usdrelight.optics.camera import Intrinsics, look_at_rotation
from usdrelight.optics.mirror_sphere import reflect_pixels


def _random_configurations(rng, n):
    sphere_radius = rng.uniform(0.05, 4.0, n)
    sphere_center = rng.uniform(-10.0, 10.0, (n, 3))
    c = rng.uniform(1.5, 50.0, n)
    rho = rng.uniform(1.2, 80.0, n)
    e1 = rng.normal(size=(n, 3))
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = rng.normal(size=(n, 3))
    e2 -= np.sum(e2 * e1, 1)[:, None] * e1
    e2 /= np.linalg.norm(e2, axis=1, keepdims=True)
    delta = rng.uniform(0.0, 1.0, n) * (np.arccos(1 / c) + np.arccos(1 / rho))
    camera_center = sphere_center + (c * sphere_radius)[:, None] * e1
    scene_points = sphere_center + (rho * sphere_radius)[:, None] * (np.cos(delta)[:, None] * e1 + np.sin(delta)[:, None] * e2)
    return camera_center, sphere_center, sphere_radius, scene_points, c, rho, delta


def _timed(function, repeats=3):
    """Best wall-clock and best CPU seconds over ``repeats`` calls, and the last result."""
    best, best_cpu = np.inf, np.inf
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        result = function()
        best = min(best, time.perf_counter() - start)
        best_cpu = min(best_cpu, time.process_time() - start_cpu)
    return best, best_cpu, result


def _report(name, seconds, cpu_seconds, n, extra=""):
    print(f"{name:40s}: {seconds:7.3f} s for {n} = {n / seconds / 1e6:6.3f} M/s "
          f"(CPU {cpu_seconds:6.3f} s = {n / cpu_seconds / 1e6:6.3f} M/s){extra}")


def _latlong_points(rng, width=2048, height=1024):
    """Scene points in every direction of a lat-long map, at random distances, around the origin."""
    longitude = (np.arange(width) + 0.5) / width * 2 * np.pi - np.pi
    latitude = np.pi / 2 - (np.arange(height) + 0.5) / height * np.pi
    lon, lat = np.meshgrid(longitude, latitude)
    directions = np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), -np.cos(lat) * np.cos(lon)], -1).reshape(-1, 3)
    return directions * rng.uniform(1.5, 40.0, (directions.shape[0], 1))


def _per_point_np_roots(c, rho, delta):
    """The naive baseline: one np.roots call per point, then the same selection and polish."""
    thetas = np.empty(c.shape)
    for i in range(c.shape[0]):
        P = rho[i] * np.exp(1j * delta[i])
        roots = np.roots([c[i] * np.conj(P), -(c[i] + np.conj(P)), 0.0, c[i] + P, -c[i] * P])
        low, high = max(0.0, delta[i] - np.arccos(1 / rho[i])), min(delta[i], np.arccos(1 / c[i]))
        angles = np.angle(roots)
        ok = (np.abs(np.abs(roots) - 1) < 1e-4) & (angles >= low - 1e-6) & (angles <= high + 1e-6)
        theta = angles[ok][0] if ok.any() else 0.5 * (low + high)
        thetas[i] = _newton_polish(np.array([theta]), c[i : i + 1], np.array([P]), np.array([low]), np.array([high]), 3)[0]
    return thetas


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--baseline-points", type=int, default=1000)
    parser.add_argument("--skip-eigvals", action="store_true", help="skip the slow eigenvalue method (~20 s)")
    arguments = parser.parse_args()
    n = arguments.points
    rng = np.random.default_rng(0)
    camera_center, sphere_center, sphere_radius, scene_points, c, rho, delta = _random_configurations(rng, n)

    figures = {}
    methods = ("halley", "aberth") if arguments.skip_eigvals else ("halley", "aberth", "eigvals")
    for method in methods:
        info = {}
        seconds, cpu, (_, valid) = _timed(
            lambda: solve_reflection_points(
                scene_points, camera_center, sphere_center, sphere_radius, method=method, info=info
            ),
            repeats={"halley": 5, "aberth": 2}.get(method, 1),
        )
        figures[f"solve_reflection_points[{method}]"] = seconds
        _report(f"solve_reflection_points method={method}", seconds, cpu, n,
                f" valid {valid.mean():.4f}" + (f", fallbacks {info['fallbacks']}" if method == "halley" else ""))
    for method in ("halley", "aberth"):
        info = {}
        seconds, cpu, (_, valid) = _timed(
            lambda: solve_plane_angles(c, rho, delta, method=method, info=info), repeats=5 if method == "halley" else 2
        )
        figures[f"solve_plane_angles[{method}]"] = seconds
        _report(f"solve_plane_angles method={method}", seconds, cpu, n,
                f" valid {valid.mean():.4f}" + (f", fallbacks {info['fallbacks']}" if method == "halley" else ""))

    # the radiance stage: one camera, one sphere, a whole 2048 x 1024 lat-long map
    latlong = _latlong_points(rng)
    probe_camera = np.array([0.3, 0.2, 4.0])
    info = {}
    seconds, cpu, (_, valid) = _timed(
        lambda: solve_reflection_points(latlong, probe_camera, np.zeros(3), 1.0, info=info), repeats=5
    )
    figures["lat-long 2048x1024, one camera"] = seconds * n / latlong.shape[0]
    _report("lat-long 2048x1024, one camera [halley]", seconds, cpu, latlong.shape[0],
            f" visible {valid.mean():.3f}, fallbacks {info['fallbacks']}")
    distance = np.linalg.norm(latlong, axis=1)
    to_camera = probe_camera / np.linalg.norm(probe_camera)
    cos_delta = latlong @ to_camera / distance
    sin_delta = np.linalg.norm(np.cross(latlong, to_camera), axis=1) / distance
    info = {}
    seconds, cpu, (_, _, valid_plane) = _timed(
        lambda: solve_plane_cosines(np.linalg.norm(probe_camera), distance, cos_delta, sin_delta, info=info), repeats=5
    )
    figures["lat-long 2048x1024, solve_plane_cosines"] = seconds * n / latlong.shape[0]
    _report("lat-long 2048x1024, solve_plane_cosines", seconds, cpu, latlong.shape[0],
            f" visible {valid_plane.mean():.3f}, fallbacks {info['fallbacks']}, "
            f"same decisions: {np.array_equal(valid_plane, valid)}")

    # one probe camera for the projection and the forward model
    sphere, radius = np.zeros(3), 1.0
    camera = np.array([0.0, 0.0, 4.0])
    rotation = look_at_rotation(camera, sphere)
    intrinsics = Intrinsics(50.0, 36.0, 24.0, 1500, 1000)
    points = rng.normal(size=(n, 3))
    points *= (rng.uniform(1.2, 80.0, n) / np.linalg.norm(points, axis=1))[:, None]
    for method in ("halley", "aberth"):
        info = {}
        seconds, cpu, (_, valid) = _timed(
            lambda: scene_points_to_pixels(points, intrinsics, rotation, camera, sphere, radius, method=method, info=info),
            repeats=5 if method == "halley" else 2,
        )
        figures[f"scene_points_to_pixels[{method}]"] = seconds
        _report(f"scene_points_to_pixels method={method}", seconds, cpu, n,
                f" visible {valid.mean():.3f}" + (f", fallbacks {info['fallbacks']}" if method == "halley" else ""))
    pixels = rng.uniform([0, 0], [intrinsics.width, intrinsics.height], (n, 2))
    seconds, cpu, _ = _timed(lambda: reflect_pixels(pixels, intrinsics, rotation, camera, sphere, radius), repeats=2)
    figures["reflect_pixels (forward model)"] = seconds
    _report("reflect_pixels (forward model)", seconds, cpu, n)

    m = min(arguments.baseline_points, n)
    seconds, _, _ = _timed(lambda: _per_point_np_roots(c[:m], rho[:m], delta[:m]), repeats=1)
    extrapolated = seconds * n / m
    figures["per-point np.roots (extrapolated)"] = extrapolated
    print(f"{'per-point np.roots baseline':40s}: {seconds:7.3f} s for {m} points -> {extrapolated:7.1f} s "
          f"extrapolated to {n} = {m / seconds / 1e6:6.4f} M/s")

    reference = figures["solve_reflection_points[aberth]"]
    print(f"\nspeed-up of solve_reflection_points[halley] over [aberth]: "
          f"{reference / figures['solve_reflection_points[halley]']:.1f}x; solve_plane_angles: "
          f"{figures['solve_plane_angles[aberth]'] / figures['solve_plane_angles[halley]']:.1f}x")
    print("ratios to solve_reflection_points[aberth] (time / its time, per N points):")
    for name, seconds in figures.items():
        print(f"  {name:40s} {seconds / reference:8.3f}x")


if __name__ == "__main__":
    main()
