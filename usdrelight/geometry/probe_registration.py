"""Radiance registration of one calibrated probe (paper section 4.3, without "scene at infinity").

For every pixel of a latitude-longitude map centred on the sphere centre S:

1. **position map** -- cast a ray from S along the pixel's direction ω: the first scene point p it
   hits (triangle, barycentrics, distance), or *distant* when the ray leaves the scene (a window,
   the sky);
2. **Alhazen** -- solve for the point x on the sphere whose mirror reflection sends the camera's
   view to p (optics/alhazen.py), hence p's pixel q in the probe photo; for a distant pixel the
   reflected ray must be parallel to ω, i.e. p at infinity along ω;
3. **visibility** -- the reflected segment x -> p (or ray x -> ∞ along ω) must not be blocked by
   other geometry: it is *not* the ray from S, and near surfaces the two differ;
4. **resampling** -- radiance L(p) = photo(q) / ρ_sphere (bilinear).

Also: the *naive* map (HDRShop/skylibs: orthographic camera, scene at infinity; see
optics/probe_sampling.py) and the **distortion image** (section 4.5): for every p, the distance to
the point b that the naive reading of the same probe pixel q puts p's radiance on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from usdrelight.geometry.raycast import RayCaster
from usdrelight.optics import latlong
from usdrelight.optics.alhazen import solve_reflection_points
from usdrelight.optics.camera import Intrinsics, project_points
from usdrelight.optics.probe_sampling import bilinear_sample, naive_directions_to_pixels, naive_pixels_to_directions

#: Distance, in sphere radii, at which a distant direction's point is placed for Alhazen (the
#: reflected ray's angle to ω is then below R / (FAR * R) ~ 1e-7 rad).
DISTANT_POINT_RADII = 1.0e7
#: Fraction of the segment x -> p left out at both ends of the occlusion test (self-hits at p and
#: at the sphere's own surface are not occluders).
OCCLUSION_MARGIN = 1.0e-4


@dataclass
class ProbeView:
    """A calibrated probe: its photo (already divided by the sphere reflectance) and its pose."""

    radiance: np.ndarray  # (H, W, 3) float32, working colour space
    valid: np.ndarray  # (H, W) bool
    intrinsics: Intrinsics
    camera_rotation: np.ndarray  # (3, 3)
    camera_center: np.ndarray  # (3,)
    sphere_center: np.ndarray  # (3,)
    sphere_radius: float
    outline_center: np.ndarray  # (2,) pixels, for the naive model
    outline_radius: float  # pixels, for the naive model


@dataclass
class LatlongMaps:
    """All per-pixel outputs of :func:`register_probe` (H x W lat-long maps)."""

    width: int
    height: int
    radiance: np.ndarray  # (H, W, 3) float32, 0 where invalid
    valid: np.ndarray  # (H, W) bool: radiance known (local or distant)
    hit: np.ndarray  # (H, W) bool: the ray from S hit geometry
    distant: np.ndarray  # (H, W) bool: the ray from S left the scene
    position: np.ndarray  # (H, W, 3) float64 world, NaN where no hit
    distance: np.ndarray  # (H, W) float64 |p - S|, inf where no hit
    triangle: np.ndarray  # (H, W) int64, -1 where no hit
    probe_pixel: np.ndarray  # (H, W, 2) continuous probe pixel read, NaN where invalid
    occluded: np.ndarray  # (H, W) bool: the reflected segment is blocked
    naive_radiance: np.ndarray  # (H, W, 3) float32
    naive_valid: np.ndarray  # (H, W) bool
    distortion: np.ndarray  # (H, W) float64 |p - b|, NaN where undefined
    back_facing_fraction: float  # fraction of hits seen from behind (S inside geometry?)


def register_probe(caster: RayCaster, face_normals: np.ndarray, probe: ProbeView, width: int, height: int,
                   up_axis: str = "Y", *, naive: bool = True, distortion: bool = True,
                   timings: dict | None = None) -> LatlongMaps:
    """Build the corrected and naive lat-long maps, position map and distortion image of a probe.

    naive, distortion : compute the naive map / the distortion image (else they are left empty)
    timings : if given, filled with the seconds spent per step (for the benchmark)
    """
    import time

    clock = time.perf_counter
    timings = {} if timings is None else timings
    start = clock()
    directions = grid_directions(width, height, up_axis=up_axis)
    n = directions.shape[0]
    origins = np.broadcast_to(probe.sphere_center, directions.shape)

    # --- 1. position map: what the sphere centre sees -----------------------------------------
    # float32 hits are ample here: ~1e-7 x the distance (sub-micron), far below any probe pixel
    hits = caster.intersect(origins, directions, t_min=probe.sphere_radius, refine=False)
    distant = ~hits.hit
    hit_rows = np.flatnonzero(hits.hit)
    back_facing_count = int(np.count_nonzero(
        np.einsum("ij,ij->i", face_normals[hits.triangle[hit_rows]], directions[hit_rows]) > 0))
    timings["position_map"] = clock() - start
    start = clock()

    # --- 2. Alhazen: the reflection point of every p (distant: p at infinity along ω) ----------
    targets = hits.points  # read only below; distant rows get their far point (on a copy)
    far_rows = np.flatnonzero(distant)
    if len(far_rows):
        targets = targets.copy()
        targets[far_rows] = probe.sphere_center + directions[far_rows] * (DISTANT_POINT_RADII * probe.sphere_radius)
    reflection_points, solvable = solve_reflection_points(targets, probe.camera_center, probe.sphere_center,
                                                          probe.sphere_radius)
    pixels, in_front = project_points(np.where(solvable[:, None], reflection_points, probe.sphere_center),
                                      probe.intrinsics, probe.camera_rotation, probe.camera_center)
    solvable &= in_front
    timings["alhazen"] = clock() - start
    start = clock()

    # --- 3. visibility of the reflected segment x -> p (or ray x -> ∞) ------------------------
    segment = targets - reflection_points
    length = np.linalg.norm(segment, axis=1)
    unit = segment / np.where(length > 0, length, 1.0)[:, None]
    t_max = np.where(hits.hit, length * (1.0 - OCCLUSION_MARGIN), np.inf)
    t_max[~solvable] = -np.inf  # not cast (t_max <= t_min): unoccluded, without gathering the rest
    occluded = caster.occluded(reflection_points, unit, t_max, t_min=probe.sphere_radius * OCCLUSION_MARGIN)
    timings["occlusion"] = clock() - start
    start = clock()

    # --- 4. resampling -------------------------------------------------------------------------
    usable = solvable & ~occluded
    values, sampled = bilinear_sample(probe.radiance, np.where(usable[:, None], pixels, np.nan), probe.valid)
    valid = usable & sampled
    values[~valid] = 0.0
    probe_pixel = np.where(valid[:, None], pixels, np.nan)
    timings["resampling"] = clock() - start
    start = clock()

    # --- naive map and distortion image --------------------------------------------------------
    if naive:
        naive_values, naive_valid = naive_unwarp(probe, directions)
    else:
        naive_values, naive_valid = np.zeros((n, 3), np.float32), np.zeros(n, bool)
    timings["naive"] = clock() - start
    start = clock()
    distortion_image = _distortion(caster, probe, hits, pixels, valid) if distortion else np.full(n, np.nan)
    timings["distortion"] = clock() - start

    shape2, shape3 = (height, width), (height, width, 3)
    return LatlongMaps(
        width=width, height=height, radiance=values.reshape(shape3), valid=valid.reshape(shape2),
        hit=hits.hit.reshape(shape2), distant=distant.reshape(shape2), position=hits.points.reshape(shape3),
        distance=hits.t.reshape(shape2), triangle=hits.triangle.reshape(shape2),
        probe_pixel=probe_pixel.reshape(height, width, 2), occluded=occluded.reshape(shape2),
        naive_radiance=naive_values.reshape(shape3), naive_valid=naive_valid.reshape(shape2),
        distortion=distortion_image.reshape(shape2),
        back_facing_fraction=float(back_facing_count / max(len(hit_rows), 1)),
    )


def grid_directions(width: int, height: int, up_axis: str = "Y") -> np.ndarray:
    """(height * width, 3) float64 unit directions through the lat-long pixel centres, row-major.

    Bit-identical to ``latlong.latlong_grid_directions(width, height).reshape(-1, 3)``, but the sines
    and cosines are taken once per column and per row (separable grid) instead of once per pixel.
    """
    latlong._check_up_axis(up_axis)
    longitude = (0.5 - (np.arange(width) + 0.5) / width) * 2.0 * np.pi
    latitude = (0.5 - (np.arange(height) + 0.5) / height) * np.pi
    cos_latitude = np.cos(latitude)[:, None]
    local = np.empty((height, width, 3))
    np.multiply(np.sin(longitude)[None, :], cos_latitude, out=local[..., 0])
    local[..., 1] = np.sin(latitude)[:, None]
    np.multiply(np.cos(longitude)[None, :], cos_latitude, out=local[..., 2])
    return latlong._y_up_to_world(local, up_axis).reshape(-1, 3)


def naive_unwarp(probe: ProbeView, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The naive lat-long map (HDRShop/skylibs): radiance (n, 3) and validity (n,) per direction."""
    naive_pixels, naive_ok = naive_directions_to_pixels(directions, probe.camera_rotation, probe.outline_center,
                                                        probe.outline_radius)
    values, sampled = bilinear_sample(probe.radiance, naive_pixels, probe.valid)
    return values, naive_ok & sampled


def _distortion(caster: RayCaster, probe: ProbeView, hits, pixels: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """|p - b| (section 4.5): b is where the naive reading of p's probe pixel sends its radiance."""
    distortion = np.full(len(valid), np.nan)
    local = np.flatnonzero(valid & hits.hit)
    naive_directions, inside = naive_pixels_to_directions(pixels[local], probe.camera_rotation, probe.outline_center,
                                                          probe.outline_radius)
    local, naive_directions = local[inside], naive_directions[inside]
    naive_hits = caster.intersect(np.broadcast_to(probe.sphere_center, naive_directions.shape), naive_directions,
                                  t_min=probe.sphere_radius)
    far = ~naive_hits.hit
    gap = np.linalg.norm(naive_hits.points - hits.points[local], axis=1)
    gap[far] = np.inf  # the naive reading sends p's radiance out of the scene
    distortion[local] = gap
    return distortion
