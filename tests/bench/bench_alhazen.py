"""Benchmark of the vectorized Alhazen solver (a script, not a test).

    python tests/bench/bench_alhazen.py [--points 1000000] [--baseline-points 1000]

Times, in one run on the same machine:
* solve_reflection_points for N random visible configurations, with the Aberth (default) and the
  companion-eigenvalue quartic solvers;
* scene_points_to_pixels for N points (solve + projection);
* the forward model reflect_pixels for N pixels (ray–sphere intersection and reflection);
* a per-point baseline: np.roots on (Q), root selection and the same Newton polish, in a Python
  loop over a subset, extrapolated to N.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from usdrelight.optics.alhazen import _newton_polish, solve_reflection_points, scene_points_to_pixels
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
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        best = min(best, time.perf_counter() - start)
    return best, result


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
    arguments = parser.parse_args()
    n = arguments.points
    rng = np.random.default_rng(0)
    camera_center, sphere_center, sphere_radius, scene_points, c, rho, delta = _random_configurations(rng, n)

    figures = {}
    for method in ("aberth", "eigvals"):
        seconds, (_, valid) = _timed(
            lambda: solve_reflection_points(scene_points, camera_center, sphere_center, sphere_radius, method=method),
            repeats=2 if method == "aberth" else 1,
        )
        figures[f"solve_reflection_points[{method}]"] = seconds
        print(f"solve_reflection_points method={method:8s}: {seconds:7.3f} s for {n} points "
              f"= {n / seconds / 1e6:6.3f} M solves/s (valid {valid.mean():.4f})")

    # one probe camera for the projection and the forward model
    sphere, radius = np.zeros(3), 1.0
    camera = np.array([0.0, 0.0, 4.0])
    rotation = look_at_rotation(camera, sphere)
    intrinsics = Intrinsics(50.0, 36.0, 24.0, 1500, 1000)
    points = rng.normal(size=(n, 3))
    points *= (rng.uniform(1.2, 80.0, n) / np.linalg.norm(points, axis=1))[:, None]
    seconds, (_, valid) = _timed(lambda: scene_points_to_pixels(points, intrinsics, rotation, camera, sphere, radius), repeats=2)
    figures["scene_points_to_pixels"] = seconds
    print(f"scene_points_to_pixels              : {seconds:7.3f} s for {n} points "
          f"= {n / seconds / 1e6:6.3f} M/s (visible {valid.mean():.3f})")
    pixels = rng.uniform([0, 0], [intrinsics.width, intrinsics.height], (n, 2))
    seconds, _ = _timed(lambda: reflect_pixels(pixels, intrinsics, rotation, camera, sphere, radius), repeats=2)
    figures["reflect_pixels (forward model)"] = seconds
    print(f"reflect_pixels (forward model)      : {seconds:7.3f} s for {n} pixels = {n / seconds / 1e6:6.3f} M/s")

    m = min(arguments.baseline_points, n)
    seconds, _ = _timed(lambda: _per_point_np_roots(c[:m], rho[:m], delta[:m]), repeats=1)
    extrapolated = seconds * n / m
    figures["per-point np.roots (extrapolated)"] = extrapolated
    print(f"per-point np.roots baseline         : {seconds:7.3f} s for {m} points -> {extrapolated:7.1f} s "
          f"extrapolated to {n} = {m / seconds / 1e6:6.4f} M solves/s")

    reference = figures["solve_reflection_points[aberth]"]
    print("\nratios to solve_reflection_points[aberth] (time / its time):")
    for name, seconds in figures.items():
        print(f"  {name:36s} {seconds / reference:8.2f}x")


if __name__ == "__main__":
    main()
