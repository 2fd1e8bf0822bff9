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
optics/image_sampling.py) and the **distortion image** (section 4.5): for every p, the distance to
the point b that the naive reading of the same probe pixel q puts p's radiance on.

How it is computed (the speed matters: a 2048 x 1024 map is 2 M rays, Alhazen solves and reads)
---------------------------------------------------------------------------------------------
* All steps run on one chunk of whole lat-long rows (``PIPELINE_CHUNK_PIXELS``) before the next, on
  ``PIPELINE_THREADS`` threads (Embree and numpy's loops release the GIL), so that a chunk's arrays
  stay in cache between the steps and every step runs on all cores.
* Seen from S, the plane quantities of Alhazen's problem (optics/alhazen.py) split into a part that
  depends only on the direction ω -- cos δ = e1·ω, with e1 the unit vector S -> C -- and the
  distance ρ = t/R. Every linear function of ω (cos δ, the rotation into the camera frame) is a
  multiply-add per pixel from per-column factors of the separable grid (:class:`_DirectionGrid`),
  the solver takes cos δ and sin δ (:func:`~usdrelight.optics.alhazen.solve_plane_cosines`), and
  the reflection point, its pixel and the reflected segment follow in closed form from cos θ and
  sin θ (:class:`_ProbeFrame`): no per-pixel trigonometry, no (n, 3) arrays. The solve runs in
  single precision (:data:`SINGLE_PRECISION`: θ to ~2e-7 rad, below 1e-4 of a probe pixel on the
  sample, at about half the cost), with float64 visibility decisions and a float64 fallback.
* The naive map reuses the camera-frame directions of the projection; the distortion image reuses
  the probe pixels and the position map, and casts only the naive rays.
* Every position-map ray starts at S, so for scenes of up to ``latlong_raster.MAX_TRIANGLES``
  triangles the whole position map is *rasterized* onto the sphere of directions instead
  (radiance/latlong_raster.py: exact, watertight, float64, ~1/3 of the CPU time of one Embree ray
  per pixel on the sample), and the same machinery proves most reflected segments unblocked (a triangle can block
  x -> p only if p lies behind its plane and ω lies near its footprint), so occlusion rays are cast
  only for the few candidates; larger scenes take Embree rays for both (:class:`_PositionMapRaster`).
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from usdrelight.radiance import latlong_raster
from usdrelight.scene.raycast import RayCaster
from usdrelight.optics import latlong
from usdrelight.optics.alhazen import solve_plane_cosines
from usdrelight.optics.camera import Intrinsics
from usdrelight.optics.image_sampling import (
    NAIVE_POLE_EPSILON,
    BilinearImage,
    bilinear_sample,
    naive_directions_to_pixels,
    naive_pixels_to_directions,
)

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
    timings : if given, filled with the seconds spent per step (for the benchmark): the steps run
        chunk by chunk on :data:`PIPELINE_THREADS` threads, so each step's entry is its thread-seconds
        summed over the chunks divided by the number of threads (its share of the wall time), and
        ``timings["wall"]`` is the whole call
    """
    clock = time.perf_counter
    wall_start = clock()
    grid = _DirectionGrid(width, height, up_axis)
    frame = _ProbeFrame(probe, grid)
    n = width * height
    outputs = _Outputs(n, naive, distortion)
    sampler = BilinearImage(probe.radiance, probe.valid)
    # A hit on triangle T from S is seen from behind iff n_T·ω > 0, and since p − S = t ω (t > 0) lies
    # in T's plane, n_T·ω has the sign of n_T·(v0_T − S): one flag per triangle, not a dot per pixel.
    # (The extra last entry, False, is what a miss's triangle id -1 reads.)
    face_normals = np.asarray(face_normals, dtype=np.float64).reshape(-1, 3)
    first_vertices = caster.scene_mesh.triangle_vertices[:, 0]
    seen_from_behind = np.zeros(len(face_normals) + 1, dtype=bool)
    seen_from_behind[:-1] = np.einsum("ij,ij->i", face_normals, first_vertices - probe.sphere_center) > 0
    rows_per_chunk = max(1, PIPELINE_CHUNK_PIXELS // width)
    bands = [(first, min(first + rows_per_chunk, height)) for first in range(0, height, rows_per_chunk)]
    workers = min(PIPELINE_THREADS, len(bands))
    raster = _PositionMapRaster.run(caster, frame, outputs, width, height, up_axis)
    step_seconds: list[dict] = []

    def run(band: tuple[int, int]) -> int:
        seconds: dict = {}
        step_seconds.append(seconds)  # list.append is atomic under the GIL
        return _register_band(caster, seen_from_behind, grid, frame, sampler, outputs, band, naive, distortion,
                              seconds, raster)

    if workers <= 1:
        back_facing_count = sum(run(band) for band in bands)
    else:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            back_facing_count = sum(pool.map(run, bands))
    if timings is not None:
        for key in STEPS:
            timings[key] = sum(seconds.get(key, 0.0) for seconds in step_seconds) / workers
        if raster is not None:  # run before the workers: its wall time adds to the steps'
            timings["position_map"] += raster.seconds["position_map"]
            timings["occlusion"] += raster.seconds["occlusion"]
        timings["wall"] = clock() - wall_start

    hit_count = int(np.count_nonzero(outputs.hit))
    shape2, shape3 = (height, width), (height, width, 3)
    return LatlongMaps(
        width=width, height=height, radiance=outputs.radiance.reshape(shape3), valid=outputs.valid.reshape(shape2),
        hit=outputs.hit.reshape(shape2), distant=~outputs.hit.reshape(shape2),
        position=outputs.position.reshape(shape3), distance=outputs.distance.reshape(shape2),
        triangle=outputs.triangle.reshape(shape2), probe_pixel=outputs.probe_pixel.reshape(height, width, 2),
        occluded=outputs.occluded.reshape(shape2), naive_radiance=outputs.naive_radiance.reshape(shape3),
        naive_valid=outputs.naive_valid.reshape(shape2), distortion=outputs.distortion.reshape(shape2),
        back_facing_fraction=float(back_facing_count / max(hit_count, 1)),
    )


#: The pipeline's steps, as reported in ``register_probe(timings=...)``.
STEPS = ("position_map", "alhazen", "occlusion", "resampling", "naive", "distortion")
#: Pixels per pipeline chunk (whole lat-long rows): a chunk's per-pixel arrays (a few dozen rows of
#: float64) stay in the caches between the steps, which whole-map arrays of 2 M pixels per step do
#: not (the whole-map version was ~2x slower for the same arithmetic); and chunks this large keep
#: the numpy calls few, hence the threads' round trips through the GIL (on 2 cores, 2048 x 1024, the
#: core with Embree position maps / rasterized ones: 16384 pixels 0.57 / 0.60 s, 32768 0.49 / 0.47 s,
#: 65536 0.49 / 0.44 s, 131072 0.49 / 0.44 s).
PIPELINE_CHUNK_PIXELS = 1 << 16
#: Solve Alhazen's problem in single precision (alhazen.SINGLE_STEP_TOLERANCE: θ to ~2e-7 rad,
#: well under 1e-3 of a probe pixel, at about half the cost); False: the float64 solve.
SINGLE_PRECISION = True
#: Threads running chunks concurrently: Embree (embreex) and numpy's loops release the GIL.
PIPELINE_THREADS = max(1, min(os.cpu_count() or 1, 8))


class _DirectionGrid:
    """The lat-long direction grid as separable factors: ω(row j, column i) = cos φ_j A(i) + sin φ_j u.

    A(i) (3, W) is the world image of (sin λ_i, 0, cos λ_i) and u (3,) that of the pole (0, 1, 0), so
    any linear function of ω (a dot product with e1, a rotation into the camera frame) is one
    multiply-add per pixel from per-column factors. The directions themselves are bit-identical to
    :func:`grid_directions`.
    """

    def __init__(self, width: int, height: int, up_axis: str):
        latlong._check_up_axis(up_axis)
        self.width, self.height = width, height
        longitude = (0.5 - (np.arange(width) + 0.5) / width) * 2.0 * np.pi
        latitude = (0.5 - (np.arange(height) + 0.5) / height) * np.pi
        self.cos_latitude, self.sin_latitude = np.cos(latitude), np.sin(latitude)
        local_columns = np.stack([np.sin(longitude), np.zeros(width), np.cos(longitude)])  # (3, W), Y-up frame
        self.columns = latlong._y_up_to_world(local_columns.T, up_axis).T.copy()  # (3, W) A(i)
        self.pole = latlong._y_up_to_world(np.array([0.0, 1.0, 0.0]), up_axis)  # u

    def linear(self, vector: np.ndarray) -> tuple[np.ndarray, float]:
        """Per-column factor vector·A(i) (W,) and the constant vector·u of the linear map ω -> vector·ω."""
        return vector @ self.columns, float(vector @ self.pole)

    def evaluate(self, factors: tuple[np.ndarray, float], band: tuple[int, int], out: np.ndarray) -> np.ndarray:
        """vector·ω over the rows of ``band`` into ``out`` (m,): cos φ_j (vector·A(i)) + sin φ_j (vector·u)."""
        column_factor, pole_factor = factors
        rows = band[1] - band[0]
        grid = out.reshape(rows, self.width)
        np.multiply(self.cos_latitude[band[0]:band[1], None], column_factor[None, :], out=grid)
        if pole_factor != 0.0:
            grid += (self.sin_latitude[band[0]:band[1]] * pole_factor)[:, None]
        return out

    def directions(self, band: tuple[int, int], out: np.ndarray) -> np.ndarray:
        """World directions of the band's pixels as coordinate rows (3, m), as :func:`grid_directions`."""
        rows = band[1] - band[0]
        for axis in range(3):
            grid = out[axis].reshape(rows, self.width)
            if self.pole[axis] != 0.0:  # the pole component: sin φ (the columns' factor is 0)
                grid[...] = (self.sin_latitude[band[0]:band[1]] * self.pole[axis])[:, None]
            else:
                np.multiply(self.columns[axis][None, :], self.cos_latitude[band[0]:band[1], None], out=grid)
        return out


class _ProbeFrame:
    """Per-probe constants of the pipeline: Alhazen's plane frame and the camera projection.

    With e1 = (C − S)/D, c = D/R, and for a pixel's direction ω: cos δ = e1·ω; p = S + t ω has
    ρ = t/R. A reflection at angle θ from e1 towards ω puts the reflection point at
    x − S = R cos θ e1 + R sin θ e2 with e2 = (ω − cos δ e1)/sin δ, i.e. x − S = α e1 + b ω with
    b = R sin θ / sin δ and α = R cos θ − b cos δ. In the camera frame (rotation M, x − C =
    x − S − D e1): Mᵀ(x − C) = (α − D) Mᵀe1 + b Mᵀω, where Mᵀω is again linear in ω (separable).
    """

    def __init__(self, probe: ProbeView, grid: _DirectionGrid):
        self.sphere_center = np.asarray(probe.sphere_center, dtype=np.float64)
        self.radius = float(probe.sphere_radius)
        to_camera = np.asarray(probe.camera_center, dtype=np.float64) - self.sphere_center
        self.camera_distance = float(np.linalg.norm(to_camera))
        self.axis = to_camera / self.camera_distance if self.camera_distance > 0 else np.full(3, np.nan)  # e1
        self.c = np.array([self.camera_distance / self.radius]) if self.radius > 0 else np.array([np.nan])
        rotation = self.rotation = np.asarray(probe.camera_rotation, dtype=np.float64)
        self.axis_camera = self.axis @ rotation  # Mᵀ e1
        self.cos_delta = grid.linear(self.axis)  # e1·ω
        self.camera = [grid.linear(rotation[:, k]) for k in range(3)]  # (Mᵀω)_k
        self.focal = probe.intrinsics.pixel_focal
        self.principal = probe.intrinsics.principal_point
        self.outline_center = np.asarray(probe.outline_center, dtype=np.float64)
        self.outline_radius = float(probe.outline_radius)
        self.usable = bool(np.all(np.isfinite(self.sphere_center)) and np.all(np.isfinite(rotation))
                           and np.all(np.isfinite(self.axis)) and self.radius > 0)


class _Outputs:
    """The whole-map output arrays, written chunk by chunk (disjoint rows) by the worker threads."""

    def __init__(self, n: int, naive: bool, distortion: bool):
        self.radiance = np.empty((n, 3), dtype=np.float32)
        self.valid = np.empty(n, dtype=bool)
        self.hit = np.empty(n, dtype=bool)
        self.position = np.empty((n, 3))
        self.distance = np.empty(n)
        self.triangle = np.empty(n, dtype=np.int64)
        self.probe_pixel = np.empty((n, 2))
        self.occluded = np.empty(n, dtype=bool)
        self.naive_radiance = np.empty((n, 3), dtype=np.float32) if naive else np.zeros((n, 3), np.float32)
        self.naive_valid = np.empty(n, dtype=bool) if naive else np.zeros(n, bool)
        self.distortion = np.empty(n) if distortion else np.full(n, np.nan)


class _PositionMapRaster:
    """The whole position map by exact spherical rasterization (radiance/latlong_raster.py), written
    into the outputs before the pipeline runs, and the occlusion candidates. Used when the scene is
    small enough for the rasterizer to beat ray casting (``latlong_raster.MAX_TRIANGLES``);
    otherwise every chunk casts Embree rays.

    Before the workers start: the rasterizer threads its own batches (latlong_raster._TilePairs),
    large numpy calls that release the GIL. It runs before the workers,
    not beside them: the two would fight over the GIL.
    """

    def __init__(self, candidates: np.ndarray | None, seconds: dict):
        self.candidates = candidates  # (H * W,) bool, or None: every segment is tested
        self.seconds = seconds

    @classmethod
    def run(cls, caster, frame, outputs, width, height, up_axis) -> "_PositionMapRaster | None":
        vertices = caster.scene_mesh.triangle_vertices
        if not frame.usable or len(vertices) > latlong_raster.MAX_TRIANGLES or not RASTERIZE_POSITION_MAP:
            return None
        clock = time.perf_counter
        start = clock()
        rasterizer = latlong_raster.LatlongRasterizer(width, height, up_axis)
        triangles = rasterizer.triangles(vertices, frame.sphere_center)
        distance = outputs.distance.reshape(height, width)
        rasterizer.closest_hits(triangles, t_min=frame.radius, out=(distance, outputs.triangle.reshape(height, width)))
        middle = clock()
        cull = rasterizer.occlusion_cull(triangles, vertices, frame.sphere_center, frame.radius)
        candidates = None if cull is None else rasterizer.occlusion_candidates(cull, distance).reshape(-1)
        return cls(candidates, {"position_map": middle - start, "occlusion": clock() - middle})


#: Use the spherical rasterizer for the position map when the scene allows (False: always Embree;
#: the tests compare both).
RASTERIZE_POSITION_MAP = True


def _register_band(caster, seen_from_behind, grid, frame, sampler, outputs, band, naive, distortion, seconds,
                   precomputed=None) -> int:
    """All steps for the pixels of lat-long rows ``band``; returns the number of back-facing hits.

    Arrays are coordinate rows ((3, m), contiguous): numpy is several times slower on (m, 3)
    arrays, whose inner loops have length 3.
    """
    clock = time.perf_counter
    start = clock()
    rows = slice(band[0] * grid.width, band[1] * grid.width)
    m = rows.stop - rows.start
    S, R = frame.sphere_center, frame.radius
    omega = grid.directions(band, np.empty((3, m)))

    # --- 1. position map: what the sphere centre sees -----------------------------------------
    # float32 hits are ample here: ~1e-7 x the distance (sub-micron), far below any probe pixel
    if precomputed is not None:  # rasterized (exact, float64) by _PositionMapRaster beforehand
        t, triangle = outputs.distance[rows], outputs.triangle[rows]
    elif frame.usable:
        t, triangle = caster.closest_hit_rows(S, omega, t_min=R)
    else:
        t, triangle = np.full(m, np.inf), np.full(m, -1, dtype=np.int64)
    hit = triangle >= 0
    all_hit = bool(hit.all())
    outputs.hit[rows] = hit
    if precomputed is None:
        outputs.distance[rows] = t
        outputs.triangle[rows] = triangle
    position = outputs.position[rows]
    scratch = np.empty(m)
    for axis in range(3):
        np.multiply(omega[axis], t, out=scratch)
        np.add(scratch, S[axis], out=position[:, axis])
    if not all_hit:
        position[~hit] = np.nan
    back_facing_count = int(np.count_nonzero(seen_from_behind[triangle]))  # S inside geometry?
    now = clock()
    seconds["position_map"] = now - start
    start = now

    # --- 2. Alhazen: the reflection point of every p (distant: p at infinity along ω) ----------
    cos_delta = grid.evaluate(frame.cos_delta, band, np.empty(m))
    sin_delta = _sine_from_cosine(cos_delta, omega, frame.axis)
    rho = np.multiply(t, 1.0 / R)
    if not all_hit:
        rho[~hit] = DISTANT_POINT_RADII
    cos_theta, sin_theta, solvable = solve_plane_cosines(frame.c, rho, cos_delta, sin_delta, single=SINGLE_PRECISION)
    # x − S = α e1 + b ω, b = R sin θ / sin δ (0 on the axis, where sin θ = 0), α = R cos θ − b cos δ
    np.maximum(sin_delta, AXIS_SINE_FLOOR, out=sin_delta)
    b = np.divide(sin_theta, sin_delta, out=sin_theta)
    b *= R
    alpha = np.multiply(cos_theta, R, out=cos_theta)
    np.multiply(b, cos_delta, out=scratch)
    alpha -= scratch
    # projection: camera coordinates (α − D) Mᵀe1 + b Mᵀω, pixel = principal point + f (x, −y) / −z
    shifted_alpha = np.subtract(alpha, frame.camera_distance, out=cos_delta)  # cos δ is no longer needed
    camera = np.empty((3, m))
    for axis in range(3):
        grid.evaluate(frame.camera[axis], band, camera[axis])
    naive_camera = camera.copy() if naive else None  # Mᵀω, for the naive map
    for axis in range(3):
        camera[axis] *= b
        np.multiply(shifted_alpha, frame.axis_camera[axis], out=scratch)
        camera[axis] += scratch
    with np.errstate(divide="ignore", invalid="ignore"):
        in_front = camera[2] < 0  # False for NaN (unsolvable)
        inverse_depth = np.divide(-1.0, camera[2], out=camera[2])
        pixel_x = np.multiply(camera[0], inverse_depth, out=camera[0])
        pixel_x *= frame.focal[0]
        pixel_x += frame.principal[0]
        pixel_y = np.multiply(camera[1], inverse_depth, out=camera[1])
        pixel_y *= -frame.focal[1]
        pixel_y += frame.principal[1]
    usable = solvable & in_front
    now = clock()
    seconds["alhazen"] = now - start
    start = now

    # --- 3. visibility of the reflected segment x -> p (or ray x -> ∞) ------------------------
    occluded = outputs.occluded[rows]
    t_min = R * OCCLUSION_MARGIN
    if precomputed is not None and precomputed.candidates is not None:
        # only the cull's candidates can be blocked (_PositionMapRaster): their segments alone
        occluded[:] = False
        cast = np.flatnonzero(usable & precomputed.candidates[rows])
        if cast.size:
            reflection, segment, t_max = _reflected_segments(frame, omega[:, cast], t[cast], b[cast], alpha[cast],
                                                             hit[cast])
            far = t_max > t_min  # (a p within the margin of the sphere: nothing to test)
            occluded[cast[far]] = caster.occluded_rows(reflection[:, far], segment[:, far], t_max[far], t_min=t_min)
    else:
        reflection, segment, t_max = _reflected_segments(frame, omega, t, b, alpha, None if all_hit else hit)
        castable = usable & (t_max > t_min)
        if castable.all():
            occluded[:] = caster.occluded_rows(reflection, segment, t_max, t_min=t_min)
        else:
            occluded[:] = False
            if castable.any():
                cast = np.flatnonzero(castable)
                occluded[cast] = caster.occluded_rows(reflection[:, cast], segment[:, cast], t_max[cast], t_min=t_min)
    now = clock()
    seconds["occlusion"] = now - start
    start = now

    # --- 4. resampling -------------------------------------------------------------------------
    read = usable & ~occluded
    probe_pixel = outputs.probe_pixel[rows]
    probe_pixel[:, 0] = pixel_x
    probe_pixel[:, 1] = pixel_y
    if not read.all():
        pixel_x[~read] = np.nan  # read as invalid (value 0)
    valid = outputs.valid[rows]
    sampler.sample_into(pixel_x, pixel_y, outputs.radiance[rows], valid)
    valid &= read
    if not valid.all():
        probe_pixel[~valid] = np.nan
    now = clock()
    seconds["resampling"] = now - start
    start = now

    # --- naive map (the same Mᵀω) and distortion image -----------------------------------------
    if naive:
        _naive_band(naive_camera, frame, sampler, outputs.naive_radiance[rows], outputs.naive_valid[rows])
        now = clock()
        seconds["naive"] = now - start
        start = now
    if distortion:
        _distortion_band(caster, frame, probe_pixel, valid & hit, omega, t, outputs.distortion[rows])
        seconds["distortion"] = clock() - start
    return back_facing_count


def _reflected_segments(frame, omega, t, b, alpha, hit):
    """The reflected segments of the pixels given as columns: reflection points x (3, k), unit
    directions of x -> p (3, k), and the lengths to test (k,) (∞ for distant pixels, ``hit`` False;
    ``hit`` None: all hit). x − S = α e1 + b ω and p − x = (t − b) ω − α e1."""
    count = len(t)
    far_t = t - b if hit is None else np.where(hit, t, DISTANT_POINT_RADII * frame.radius) - b
    segment = np.empty((3, count))
    reflection = np.empty((3, count))
    scratch = np.empty(count)
    for axis in range(3):
        np.multiply(far_t, omega[axis], out=segment[axis])
        np.multiply(alpha, frame.axis[axis], out=scratch)
        segment[axis] -= scratch
        np.multiply(b, omega[axis], out=reflection[axis])
        reflection[axis] += scratch
        reflection[axis] += frame.sphere_center[axis]
    length = np.sqrt(np.einsum("ij,ij->j", segment, segment))
    with np.errstate(divide="ignore", invalid="ignore"):
        np.divide(1.0, length, out=scratch)
    segment *= scratch
    t_max = length
    t_max *= 1.0 - OCCLUSION_MARGIN
    if hit is not None:
        t_max[~hit] = np.inf
    return reflection, segment, t_max


#: sin δ below which it is recomputed as |ω × e1| (1 − cos² δ loses digits near δ = 0); and the floor
#: dividing sin θ on the C–S axis (sin θ = 0 there, so b = 0).
SMALL_SINE = 1.0e-3
AXIS_SINE_FLOOR = 1.0e-300


def _sine_from_cosine(cos_delta: np.ndarray, omega: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """sin δ = sqrt((1 − cos δ)(1 + cos δ)), exact |ω × e1| where it is small (a few pixels)."""
    sine = np.subtract(1.0, cos_delta)
    sine *= np.add(1.0, cos_delta)
    np.maximum(sine, 0.0, out=sine)
    np.sqrt(sine, out=sine)
    small = np.flatnonzero(sine < SMALL_SINE)
    if small.size:
        sine[small] = np.linalg.norm(np.cross(omega[:, small].T, axis), axis=1)
    return sine


def _naive_band(camera_directions, frame, sampler, values, valid) -> None:
    """The naive map of a chunk from its camera-frame directions Mᵀω (3, m), overwritten: the
    arithmetic of :func:`~usdrelight.optics.image_sampling.naive_directions_to_pixels`."""
    camera_directions[2] += 1.0  # ω + v with v = +Z (towards the camera)
    norm = np.einsum("ij,ij->j", camera_directions, camera_directions)
    np.sqrt(norm, out=norm)
    ok = norm > NAIVE_POLE_EPSILON
    with np.errstate(divide="ignore"):
        scale = np.divide(frame.outline_radius, norm, out=norm)
    x = np.multiply(camera_directions[0], scale, out=camera_directions[0])
    x += frame.outline_center[0]
    y = np.multiply(camera_directions[1], scale, out=camera_directions[1])
    np.subtract(frame.outline_center[1], y, out=y)
    if not ok.all():
        x[~ok] = np.nan
    sampler.sample_into(x, y, values, valid)
    valid &= ok


def _distortion_band(caster, frame, probe_pixel, local, omega, t, out) -> None:
    """|p − b| (section 4.5) for a chunk: b is where the naive reading of p's probe pixel q sends
    p's radiance (the first hit from S along q's naive direction); NaN where undefined, inf where
    that ray leaves the scene. The arithmetic of
    :func:`~usdrelight.optics.image_sampling.naive_pixels_to_directions`, on coordinate rows."""
    out[:] = np.nan
    selected = None if local.all() else np.flatnonzero(local)  # None: every pixel of the chunk
    if selected is not None and selected.size == 0:
        return
    nx = _rows(probe_pixel[:, 0], selected) - frame.outline_center[0]
    nx /= frame.outline_radius
    ny = _rows(probe_pixel[:, 1], selected) - frame.outline_center[1]
    ny /= -frame.outline_radius
    nz = nx * nx
    nz += ny * ny
    inside = nz <= 1.0  # q inside the outline circle (elsewhere the naive reading is undefined)
    np.subtract(1.0, nz, out=nz)
    np.maximum(nz, 0.0, out=nz)
    np.sqrt(nz, out=nz)
    # ω' = reflect(−v, n) = 2 (n·v) n − v with v = +Z, in the camera frame, then to world
    twice_nz = nz + nz
    local_directions = (twice_nz * nx, twice_nz * ny, twice_nz * nz - 1.0)
    naive_directions = np.empty((3, nx.size))
    for axis in range(3):
        row = naive_directions[axis]
        np.multiply(local_directions[0], frame.rotation[axis, 0], out=row)
        row += local_directions[1] * frame.rotation[axis, 1]
        row += local_directions[2] * frame.rotation[axis, 2]
    if not inside.all():
        kept = np.flatnonzero(inside)
        selected = kept if selected is None else selected[kept]
        naive_directions = naive_directions[:, kept]
        if kept.size == 0:
            return
    naive_t, _ = caster.closest_hit_rows(frame.sphere_center, naive_directions, t_min=frame.radius)
    # b − p = t' ω' − t ω (both from S): no cancellation against S's coordinates
    gap = np.zeros(naive_t.size)
    point_t = _rows(t, selected)
    for axis in range(3):
        component = naive_directions[axis] * naive_t
        component -= _rows(omega[axis], selected) * point_t
        component *= component
        gap += component
    np.sqrt(gap, out=gap)
    gap[~np.isfinite(naive_t)] = np.inf  # the naive reading sends p's radiance out of the scene
    if selected is None:
        out[:] = gap
    else:
        out[selected] = gap


def _rows(array: np.ndarray, selected: np.ndarray | None) -> np.ndarray:
    """``array[selected]``, or ``array`` itself when ``selected`` is None (every row)."""
    return array if selected is None else array[selected]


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

