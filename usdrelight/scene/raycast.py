"""Ray casting against a :class:`~usdrelight.scene.scene_mesh.SceneMesh`: one interface, two backends.

* ``"embree"`` -- Intel Embree 4 through ``embreex`` (float32 BVH), for production ray counts;
* ``"numpy"`` -- vectorized Möller–Trumbore over (rays x triangles) in float64 blocks: the reference
  the Embree backend is tested against, and the fallback when ``embreex`` is not installed. It costs
  O(rays x triangles): fine for scenes of a few thousand triangles.
* ``"auto"`` -- Embree when ``import embreex`` works, else numpy (with a logged warning).

Conventions (both backends)
---------------------------
A ray is ``x(t) = o + t d`` with ``d`` not necessarily unit: ``t`` is in units of ``|d|`` (world
units when ``d`` is unit). A hit is a ``t`` with ``t_min < t < t_max``. Both faces of a triangle are
hit (no culling: rooms are seen from inside). The barycentric pair ``(u, v)`` places the hit at
``(1 - u - v) v0 + u v1 + v v2`` (Embree's convention). Rays with a non-finite origin or direction,
a zero direction, or ``t_max <= t_min`` miss.

Precision of the Embree backend
-------------------------------
Embree works in float32, whose resolution at coordinate ``x`` is ``|x| 2^-24``; at 10 km from the
world origin that is ~0.6 mm. So the geometry *and* the ray origins are translated by the centre of
the scene's bounding box (in float64) before the float32 conversion: Embree then sees coordinates of
the size of the scene, and its decisions -- which triangle is hit, whether a hit lies within
``(t_min, t_max)`` -- have a resolution of about :data:`FLOAT32_EPSILON` x ``scene.scale`` wherever the
scene lies (~1e-6 m for a 5 m room), given ray origins near the scene. The reported ``t``,
barycentrics and points are then recomputed in float64 from the hit triangle's float64 vertices
(ray/plane intersection, barycentric dual vectors): they are exact to float64 rounding of the
world coordinates.

What stays float32: a ray passing within ~1e-7 x scale of a triangle edge may be given either
neighbour, and a hit within that distance of ``t_min`` or ``t_max`` may be counted or not (the
occlusion query returns Embree's float32 decision as is) -- give occlusion tests a margin larger
than :attr:`RayCaster.decision_resolution`.

``t_min`` is applied by moving each origin to ``o + t_min d`` in float64 before the conversion (Embree
4's Python bindings take no ``tnear``) and ``t_max`` as Embree's ``tfar = t_max - t_min``.
"""

from __future__ import annotations

import logging
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from usdrelight.errors import EnvironmentProblem
from usdrelight.scene.scene_mesh import SceneMesh

logger = logging.getLogger(__name__)

BACKENDS = ("auto", "embree", "numpy")

#: Barycentric slack (dimensionless) of the numpy backend, so that a ray through a shared edge
#: hits one of the two triangles instead of slipping between them.
EDGE_TOLERANCE = 1e-9
#: A ray is parallel to a triangle when |cos(angle between d and the normal)| is below this.
PARALLEL_COSINE = 1e-12
#: Relative resolution of float32 (2^-23): Embree's decisions are made at about this x scene.scale.
FLOAT32_EPSILON = float(np.finfo(np.float32).eps)
#: Largest finite float32, used for an infinite t_max.
FLOAT32_MAX = float(np.finfo(np.float32).max)
#: Rays handed to Embree per call (bounds the float32 copies and result arrays: ~25 MB per chunk;
#: small enough that the chunks keep every core busy).
EMBREE_RAY_CHUNK = 2**18
#: Threads tracing Embree chunks concurrently.
_THREADS = max(1, min(os.cpu_count() or 1, 8))
#: (ray, triangle) pairs evaluated per block by the numpy backend (~8 MB per (r, k) float64 array).
NUMPY_PAIR_CHUNK = 2**20


@dataclass
class RayHits:
    """The closest hit of each of n rays.

    hit : (n,) bool
    t : (n,) float64 ray parameter of the hit (units of |d|); inf where no hit
    triangle : (n,) int64 global triangle id; -1 where no hit
    barycentric : (n, 2) float64 (u, v), point = (1 - u - v) v0 + u v1 + v v2; NaN where no hit
    points : (n, 3) float64 world hit points o + t d; NaN where no hit
    """

    hit: np.ndarray
    t: np.ndarray
    triangle: np.ndarray
    barycentric: np.ndarray
    points: np.ndarray

    @classmethod
    def misses(cls, n: int) -> RayHits:
        """n rays that hit nothing."""
        return cls(np.zeros(n, dtype=bool), np.full(n, np.inf), np.full(n, -1, dtype=np.int64),
                   np.full((n, 2), np.nan), np.full((n, 3), np.nan))

    def __len__(self) -> int:
        return len(self.hit)


# =============================================================================================
# float64 geometry: Möller–Trumbore (numpy backend), plane refinement (Embree's hits)
# =============================================================================================


def _triangle_frames(triangle_vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(v0, e1 = v1 - v0, e2 = v2 - v0, n = e1 x e2), each (k, 3), from (k, 3, 3) vertices."""
    v0 = triangle_vertices[:, 0]
    e1 = triangle_vertices[:, 1] - v0
    e2 = triangle_vertices[:, 2] - v0
    return v0, e1, e2, np.cross(e1, e2)


@dataclass
class TrianglePlanes:
    """Per-triangle planes and barycentric dual vectors, for refining known hits in float64.

    v0 : (T, 3) first vertex; normal : (T, 3) n = (v1 - v0) x (v2 - v0) (length 2 area);
    dual_u, dual_v : (T, 3) a_u = (e2 x n) / |n|^2 and a_v = (n x e1) / |n|^2, so that a point p of
    the plane has barycentrics u = a_u . (p - v0), v = a_v . (p - v0) (a_u . e1 = a_v . e2 = 1,
    a_u . e2 = a_v . e1 = 0). Degenerate triangles have zero dual vectors.
    """

    v0: np.ndarray
    normal: np.ndarray
    dual_u: np.ndarray
    dual_v: np.ndarray

    @classmethod
    def from_vertices(cls, triangle_vertices: np.ndarray) -> TrianglePlanes:
        """From (T, 3, 3) float64 triangle vertices."""
        v0, e1, e2, normal = _triangle_frames(triangle_vertices)
        squared = np.einsum("ij,ij->i", normal, normal)[:, None]
        inverse = np.divide(1.0, squared, out=np.zeros_like(squared), where=squared > 0)
        return cls(v0, normal, np.cross(e2, normal) * inverse, np.cross(normal, e1) * inverse)

    @cached_property
    def _packed(self) -> np.ndarray:
        """(T, 4, 3) [v0, normal, dual_u, dual_v]."""
        return np.stack([self.v0, self.normal, self.dual_u, self.dual_v], axis=1)

    def intersect(self, origins: np.ndarray, directions: np.ndarray, triangle: np.ndarray):
        """Ray i against the plane of triangle ``triangle[i]`` (no bounds on t, u, v).

        origins, directions : (n, 3) float64, same frame as the vertices; triangle : (n,) int
        returns t (n,), u (n,), v (n,) float64 and valid (n,) bool (False where d is parallel to
        the plane or the triangle degenerate; t, u, v are then NaN)
        """
        v0, normal, dual_u, dual_v = np.moveaxis(self._packed[triangle], 1, 0)  # one gather, not four
        d_dot_n = np.einsum("ij,ij->i", directions, normal)
        valid = np.abs(d_dot_n) > PARALLEL_COSINE * np.sqrt(
            np.einsum("ij,ij->i", directions, directions) * np.einsum("ij,ij->i", normal, normal))
        t = np.einsum("ij,ij->i", v0 - origins, normal) / np.where(valid, d_dot_n, np.nan)
        local = origins - v0 + t[:, None] * directions
        u = np.einsum("ij,ij->i", dual_u, local)
        v = np.einsum("ij,ij->i", dual_v, local)
        return t, u, v, valid


def _closest_in_block(origins, directions, t_min, t_max, v0, e1, e2, normal, normal_length):
    """Closest hit of r rays among k triangles, as (r, k) matrix products.

    With n = e1 x e2 and m = o x d, Möller–Trumbore's scalar triple products expand into
    det = -d.n, u det = m.e2 + d.(v0 x e2), v det = -m.e1 - d.(v0 x e1), t det = o.n - v0.n,
    so that every term is an (r, 3) @ (3, k) product (no (r, k, 3) temporaries).
    returns t (r,) (inf if none), local triangle index (r,) (-1 if none), u (r,), v (r,)
    """
    m = np.cross(origins, directions)
    det = -(directions @ normal.T)
    direction_length = np.linalg.norm(directions, axis=1)
    front_or_back = np.abs(det) > PARALLEL_COSINE * direction_length[:, None] * normal_length[None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse = 1.0 / det
        u = (m @ e2.T + directions @ np.cross(v0, e2).T) * inverse
        v = -(m @ e1.T + directions @ np.cross(v0, e1).T) * inverse
        t = (origins @ normal.T - np.einsum("ij,ij->i", v0, normal)[None, :]) * inverse
        inside = (front_or_back & (u >= -EDGE_TOLERANCE) & (v >= -EDGE_TOLERANCE)
                  & (u + v <= 1.0 + EDGE_TOLERANCE) & (t > t_min[:, None]) & (t < t_max[:, None]))
    t = np.where(inside, t, np.inf)
    best = np.argmin(t, axis=1)  # ties: the lowest triangle id
    rows = np.arange(len(best))
    best_t = t[rows, best]
    found = np.isfinite(best_t)
    return best_t, np.where(found, best, -1), u[rows, best], v[rows, best]


class _NumpyBackend:
    """Brute-force reference: every ray against every triangle, in blocks of NUMPY_PAIR_CHUNK pairs."""

    name = "numpy"

    def __init__(self, scene: SceneMesh):
        self.center = scene.center
        # Recentred like the Embree backend so that far-away scenes keep their float64 digits.
        self.v0, self.e1, self.e2, self.normal = _triangle_frames(scene.triangle_vertices - self.center)
        self.normal_length = np.linalg.norm(self.normal, axis=1)

    def closest_hits(self, origins, directions, t_min, t_max, refine=True):  # always float64
        """(n,) t, triangle, u, v of the closest hits; origins in world coordinates."""
        origins = origins - self.center
        n, triangle_count = len(origins), len(self.v0)
        best_t, best_triangle = np.full(n, np.inf), np.full(n, -1, dtype=np.int64)
        best_u, best_v = np.full(n, np.nan), np.full(n, np.nan)
        triangle_block = max(1, min(triangle_count, NUMPY_PAIR_CHUNK))
        ray_block = max(1, NUMPY_PAIR_CHUNK // triangle_block)
        for ray_start in range(0, n, ray_block):
            rays = slice(ray_start, ray_start + ray_block)
            for first in range(0, triangle_count, triangle_block):
                block = slice(first, first + triangle_block)
                t, local, u, v = _closest_in_block(
                    origins[rays], directions[rays], t_min[rays], t_max[rays],
                    self.v0[block], self.e1[block], self.e2[block], self.normal[block], self.normal_length[block])
                closer = t < best_t[rays]
                best_t[rays] = np.where(closer, t, best_t[rays])
                best_triangle[rays] = np.where(closer, local + first, best_triangle[rays])
                best_u[rays] = np.where(closer, u, best_u[rays])
                best_v[rays] = np.where(closer, v, best_v[rays])
        return best_t, best_triangle, best_u, best_v

    def any_hits(self, origins, directions, t_min, t_max):
        """(n,) bool: a hit strictly within (t_min, t_max)."""
        return self.closest_hits(origins, directions, t_min, t_max)[1] >= 0


# =============================================================================================
# Embree backend
# =============================================================================================


def embree_available() -> bool:
    """Whether ``import embreex`` works."""
    try:
        import embreex  # noqa: F401
    except ImportError:
        return False
    return True


class _EmbreeBackend:
    """Embree 4 (float32) on the recentred scene; hits refined in float64 (see the module docstring)."""

    name = "embree"

    def __init__(self, scene: SceneMesh):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.center = scene.center
        self.planes = TrianglePlanes.from_vertices(scene.triangle_vertices - self.center)
        self._vertices32 = np.ascontiguousarray(scene.vertices - self.center, dtype=np.float32)
        self._triangles32 = np.ascontiguousarray(scene.triangles, dtype=np.int32)
        self._scene = rtcore_scene.EmbreeScene()
        self._mesh = TriangleMesh(self._scene, self._vertices32, self._triangles32)  # kept alive with the scene

    def _embree_rays(self, origins, directions, t_min, t_max):
        """float32 (recentred origins moved to t_min, directions, tfar = t_max - t_min)."""
        start = origins - self.center + t_min[:, None] * directions
        tfar = np.minimum(t_max - t_min, FLOAT32_MAX)
        return (np.ascontiguousarray(start, dtype=np.float32), np.ascontiguousarray(directions, dtype=np.float32),
                tfar.astype(np.float32))

    def closest_hits(self, origins, directions, t_min, t_max, refine=True):
        """(n,) t, triangle, u, v of the closest hits, refined in float64 unless ``refine`` is False."""
        n = len(origins)
        best_t, best_triangle = np.full(n, np.inf), np.full(n, -1, dtype=np.int64)
        best_u, best_v = np.full(n, np.nan), np.full(n, np.nan)

        def chunk(rays: slice) -> None:
            result = self._scene.run(*self._embree_rays(origins[rays], directions[rays], t_min[rays], t_max[rays]),
                                     output=1)
            triangle = result["primID"].astype(np.int64)
            hit = triangle >= 0
            index = np.flatnonzero(hit) + rays.start
            t32 = t_min[index] + result["tfar"][hit]
            if refine:
                t, u, v = self._refine(origins[index], directions[index], triangle[hit], t32, result["u"][hit],
                                       result["v"][hit])
            else:
                t, u, v = t32, result["u"][hit].astype(np.float64), result["v"][hit].astype(np.float64)
            best_t[index], best_triangle[index], best_u[index], best_v[index] = t, triangle[hit], u, v

        _run_chunks(chunk, n)
        return best_t, best_triangle, best_u, best_v

    def _refine(self, origins, directions, triangle, t32, u32, v32):
        """float64 (t, u, v) on the hit triangle; Embree's values where the ray grazes its plane."""
        t, u, v, valid = self.planes.intersect(origins - self.center, directions, triangle)
        return (np.where(valid, t, t32), np.where(valid, u, u32.astype(np.float64)),
                np.where(valid, v, v32.astype(np.float64)))

    def any_hits(self, origins, directions, t_min, t_max):
        """(n,) bool: Embree's occlusion query within (t_min, t_max) (float32 decision)."""
        occluded = np.zeros(len(origins), dtype=bool)

        def chunk(rays: slice) -> None:
            origins32, directions32, tfar = self._embree_rays(origins[rays], directions[rays], t_min[rays],
                                                              t_max[rays])
            occluded[rays] = self._scene.run(origins32, directions32, dists=tfar, query="OCCLUDED") != -1

        _run_chunks(chunk, len(origins))
        return occluded

    # --- lean path: no (n,) float64 copies of the inputs, per-chunk validity and float32 rays --------

    def _lean_chunk_rays(self, rays: _LeanRays, chunk: slice):
        """float32 Embree rays of one chunk's castable rays and the chunk-local indices of those rays
        (None when all are castable). The same float64 arithmetic as :meth:`_embree_rays`, so that
        Embree sees bit-identical rays."""
        directions = rays.directions[chunk]
        t_min = rays.t_min if np.ndim(rays.t_min) == 0 else rays.t_min[chunk]
        t_max = rays.t_max if np.ndim(rays.t_max) == 0 else rays.t_max[chunk]
        shifted = rays.origin - self.center if rays.origin is not None else rays.origins[chunk] - self.center
        valid = _castable_rows(rays, chunk, directions, t_min, t_max)
        castable = None
        if valid is not None:
            castable = np.flatnonzero(valid)
            directions = directions[castable]
            if rays.origin is None:
                shifted = shifted[castable]
            t_min = t_min if np.ndim(t_min) == 0 else t_min[castable]
            t_max = t_max if np.ndim(t_max) == 0 else t_max[castable]
        start = directions * (t_min if np.ndim(t_min) == 0 else t_min[:, None])
        start += shifted
        m = len(directions)
        tfar = np.minimum(np.subtract(t_max, t_min), FLOAT32_MAX)
        tfar = (np.full(m, tfar, dtype=np.float32) if np.ndim(tfar) == 0 else tfar.astype(np.float32))
        return (start.astype(np.float32), np.ascontiguousarray(directions, dtype=np.float32), tfar), castable

    def lean_closest_hits(self, rays: _LeanRays, refine: bool) -> RayHits:
        """:class:`RayHits` of all rays, written chunk by chunk (threads) straight into the outputs."""
        n = len(rays.directions)
        # np.empty: each chunk fills its own rows (misses) on its thread, page faults included
        hits = RayHits(np.empty(n, dtype=bool), np.empty(n), np.empty(n, dtype=np.int64),
                       np.empty((n, 2)), np.empty((n, 3)))

        def fill_misses(part: slice) -> None:
            hits.hit[part] = False
            hits.t[part] = np.inf
            hits.triangle[part] = -1
            hits.barycentric[part] = np.nan
            hits.points[part] = np.nan

        def chunk(part: slice) -> None:
            embree_rays, castable = self._lean_chunk_rays(rays, part)
            if len(embree_rays[0]) == 0:
                fill_misses(part)
                return
            result = self._scene.run(*embree_rays, output=1)
            triangle = result["primID"]
            hit = triangle >= 0
            if castable is None and hit.all():  # the usual case in a closed room: plain slices, no gathers
                index, hit = part, slice(None)
            else:
                fill_misses(part)
                local = np.flatnonzero(hit)
                if castable is not None:
                    local = castable[local]
                index = local + part.start
            triangle = triangle[hit].astype(np.int64)
            t_min = rays.t_min if np.ndim(rays.t_min) == 0 else rays.t_min[index]
            t = t_min + result["tfar"][hit]
            directions = np.asarray(rays.directions[index], dtype=np.float64)
            origins = rays.origin if rays.origin is not None else rays.origins[index]
            if refine:
                shifted = np.broadcast_to(origins - self.center, directions.shape)
                t, u, v = self._refine_shifted(shifted, directions, triangle, t, result["u"][hit], result["v"][hit])
            else:
                u, v = result["u"][hit], result["v"][hit]
            hits.hit[index] = True
            hits.t[index] = t
            hits.triangle[index] = triangle
            hits.barycentric[index, 0] = u
            hits.barycentric[index, 1] = v
            points = directions * t[:, None]
            hits.points[index] = np.add(origins, points, out=points)

        _run_chunks(chunk, n)
        return hits

    def _refine_shifted(self, shifted, directions, triangle, t32, u32, v32):
        """:meth:`_refine` with origins already recentred."""
        t, u, v, valid = self.planes.intersect(shifted, directions, triangle)
        return (np.where(valid, t, t32), np.where(valid, u, u32.astype(np.float64)),
                np.where(valid, v, v32.astype(np.float64)))

    def lean_any_hits(self, rays: _LeanRays) -> np.ndarray:
        """(n,) bool occlusion of all rays (uncastable rays: False)."""
        n = len(rays.directions)
        occluded = np.zeros(n, dtype=bool)

        def chunk(part: slice) -> None:
            embree_rays, castable = self._lean_chunk_rays(rays, part)
            if len(embree_rays[0]) == 0:
                return
            blocked = self._scene.run(*embree_rays[:2], dists=embree_rays[2], query="OCCLUDED") != -1
            if castable is None:
                occluded[part] = blocked
            else:
                occluded[castable + part.start] = blocked

        _run_chunks(chunk, n)
        return occluded

    # --- row path: rays as coordinate rows, one Embree call on the calling thread ----------------

    def _row_rays(self, origins, directions, t_min, t_max):
        """float32 Embree rays from (3,) or (3, m) origins and (3, m) directions (coordinate rows):
        the recentred origins moved to t_min (in float64, as :meth:`_embree_rays`), written straight
        into the (m, 3) float32 arrays that Embree reads (no (m, 3) float64 temporaries)."""
        m = directions.shape[1]
        start32 = np.empty((m, 3), dtype=np.float32)
        directions32 = np.empty((m, 3), dtype=np.float32)
        moved = np.empty(m)
        scaled = np.empty(m) if origins.ndim == 2 else None
        for axis in range(3):
            # the last float64 operation writes its float32 rounding straight into Embree's array
            if scaled is None:  # one origin: (o - centre) is a scalar
                np.multiply(directions[axis], t_min, out=moved)
                np.add(moved, origins[axis] - self.center[axis], out=start32[:, axis], casting="same_kind")
            else:
                np.subtract(origins[axis], self.center[axis], out=moved)
                np.multiply(directions[axis], t_min, out=scaled)
                np.add(moved, scaled, out=start32[:, axis], casting="same_kind")
            directions32[:, axis] = directions[axis]
        tfar = np.minimum(np.subtract(t_max, t_min), FLOAT32_MAX)
        tfar = np.full(m, tfar, dtype=np.float32) if np.ndim(tfar) == 0 else tfar.astype(np.float32)
        return start32, directions32, tfar

    def row_closest_hits(self, origins, directions, t_min, t_max):
        """Embree's float32 closest hits: t (m,) float64 (inf where none), triangle (m,) int64 (-1)."""
        result = self._scene.run(*self._row_rays(origins, directions, t_min, t_max), output=1)
        triangle = result["primID"].astype(np.int64)
        t = np.add(result["tfar"], t_min, dtype=np.float64)
        t[triangle < 0] = np.inf
        return t, triangle

    def row_any_hits(self, origins, directions, t_min, t_max):
        """Embree's occlusion query (float32 decision): (m,) bool."""
        start32, directions32, tfar = self._row_rays(origins, directions, t_min, t_max)
        return self._scene.run(start32, directions32, dists=tfar, query="OCCLUDED") != -1


@dataclass
class _LeanRays:
    """Rays as given (no copies): one ``origin`` (3,) or per-ray ``origins`` (n, 3); directions (n, 3);
    t_min, t_max float scalars or (n,) arrays; scalar conditions already checked."""

    origin: np.ndarray | None
    origins: np.ndarray | None
    directions: np.ndarray
    t_min: float | np.ndarray
    t_max: float | np.ndarray
    check_origins: bool


def _castable_rows(rays: _LeanRays, chunk: slice, directions, t_min, t_max) -> np.ndarray | None:
    """(m,) castable mask of a chunk (the :func:`_prepared_rays` conditions), None when all castable."""
    finite = np.isfinite(directions)
    valid = finite.all(axis=1)
    valid &= (directions != 0.0).any(axis=1)
    if rays.check_origins:
        valid &= np.isfinite(rays.origins[chunk]).all(axis=1)
    if np.ndim(t_min):
        valid &= np.isfinite(t_min)
    if np.ndim(t_max):
        valid &= ~np.isnan(t_max)
    if np.ndim(t_min) or np.ndim(t_max):
        with np.errstate(invalid="ignore"):
            valid &= t_max > t_min
    return None if valid.all() else valid


def _run_chunks(work, n: int) -> None:
    """Call ``work(slice)`` over [0, n) in chunks, on all cores: embreex releases the GIL while
    Embree traces, and each chunk writes disjoint output rows."""
    chunks = [slice(start, min(start + EMBREE_RAY_CHUNK, n)) for start in range(0, n, EMBREE_RAY_CHUNK)]
    if len(chunks) <= 1 or _THREADS <= 1:
        for rays in chunks:
            work(rays)
        return
    with ThreadPoolExecutor(max_workers=_THREADS) as pool:
        for _ in pool.map(work, chunks):
            pass


# =============================================================================================
# Public interface
# =============================================================================================


def _resolve_backend(backend: str) -> str:
    if backend not in BACKENDS:
        raise ValueError(f"unknown ray-casting backend {backend!r}; use one of {BACKENDS}")
    if backend == "numpy":
        return "numpy"
    if embree_available():
        return "embree"
    if backend == "embree":
        raise EnvironmentProblem("the Embree backend needs embreex: pip install 'embreex>=2.17,<5' "
                                 "(or use backend='numpy' for small scenes)")
    logger.warning("embreex is not installed: ray casting falls back to the numpy backend, which costs "
                   "O(rays x triangles) (pip install embreex for large scenes)")
    return "numpy"


class RayCaster:
    """Closest-hit and occlusion queries on a scene mesh (see the module docstring for conventions).

    scene_mesh : the scene; global triangle ids are its ids
    backend : "auto" (Embree if importable, else numpy), "embree" or "numpy"
    """

    def __init__(self, scene_mesh: SceneMesh, backend: str = "auto"):
        self.scene_mesh = scene_mesh
        self.backend = _resolve_backend(backend)
        self._engine = None
        if scene_mesh.triangle_count:
            self._engine = _EmbreeBackend(scene_mesh) if self.backend == "embree" else _NumpyBackend(scene_mesh)

    @property
    def decision_resolution(self) -> float:
        """World distance below which hit/miss and edge decisions are uncertain (float32 for Embree)."""
        epsilon = FLOAT32_EPSILON if self.backend == "embree" else float(np.finfo(np.float64).eps)
        return 8.0 * epsilon * max(self.scene_mesh.scale, 1.0)

    def intersect(self, origins, directions, *, t_min=0.0, t_max=np.inf, refine: bool = True) -> RayHits:
        """Closest hit of each ray with t_min < t < t_max.

        origins, directions : (n, 3) world coordinates (directions need not be unit)
        t_min, t_max : scalar or (n,) ray-parameter bounds
        refine : recompute t, u, v in float64 on the hit triangle (Embree). False keeps Embree's
            float32 values: ~2x faster, points within ~1e-7 x the ray length (sub-micron in a room).
        """
        if self.backend == "embree" and self._engine is not None:
            rays = _lean_rays(origins, directions, t_min, t_max)
            if rays is None:
                return RayHits.misses(len(np.asarray(directions).reshape(-1, 3)))
            return self._engine.lean_closest_hits(rays, refine)
        origins, directions, t_min, t_max, valid = _prepared_rays(origins, directions, t_min, t_max)
        n = len(origins)
        if self._engine is None or not valid.any():
            return RayHits.misses(n)
        found = self._engine.closest_hits(*_castable(valid, origins, directions, t_min, t_max), refine=refine)
        t, triangle, u, v = (_scattered(values, valid, n, fill)
                             for values, fill in zip(found, (np.inf, -1, np.nan, np.nan)))
        hit = triangle >= 0
        t_hit = np.where(hit, t, 0.0)[:, None]
        points = np.where(hit[:, None], origins + t_hit * directions, np.nan)
        return RayHits(hit, t, triangle, np.stack([u, v], axis=1), points)

    def occluded(self, origins, directions, t_max, *, t_min=0.0) -> np.ndarray:
        """(n,) bool: any hit strictly between t_min and t_max (a blocked segment).

        For the segment from a to b: ``occluded(a, b - a, 1 - margin, t_min=margin)`` with a margin
        (fraction of |b - a|) above :attr:`decision_resolution` / |b - a| to ignore a and b's own surfaces.
        """
        if self.backend == "embree" and self._engine is not None:
            rays = _lean_rays(origins, directions, t_min, t_max)
            if rays is None:
                return np.zeros(len(np.asarray(directions).reshape(-1, 3)), dtype=bool)
            return self._engine.lean_any_hits(rays)
        origins, directions, t_min, t_max, valid = _prepared_rays(origins, directions, t_min, t_max)
        if self._engine is None or not valid.any():
            return np.zeros(len(origins), dtype=bool)
        blocked = self._engine.any_hits(*_castable(valid, origins, directions, t_min, t_max))
        return _scattered(blocked, valid, len(origins), False)

    # --- coordinate-row queries, for callers that run their own cache-sized chunks on threads -----

    def closest_hit_rows(self, origins, directions, *, t_min: float = 0.0, t_max=np.inf
                         ) -> tuple[np.ndarray, np.ndarray]:
        """Closest hit distance and triangle of each ray, rays given as coordinate rows.

        A lean variant of :meth:`intersect` (``refine=False``) for a pipeline that processes its
        own chunks of a few 10⁴ rays, several chunks at once on threads: one backend call on the
        calling thread (no thread pool, no chunking), no (m, 3) float64 copies, and only the
        distance and triangle id (points are ``o + t d``, barycentrics are not computed).

        origins : (3,) one origin, or (3, m) coordinate rows, world units
        directions : (3, m) float64 coordinate rows
        t_min : float; t_max : float or (m,)
        Every ray must be castable (finite origin and direction, non-zero direction, t_max > t_min):
        the caller guarantees it (the row path does not check).
        returns : t (m,) float64 (Embree: its float32 distance, as ``refine=False``; inf where no
                  hit), triangle (m,) int64 (-1 where no hit)
        """
        origins, directions = np.asarray(origins, dtype=np.float64), np.asarray(directions, dtype=np.float64)
        m = directions.shape[1]
        if self._engine is None or m == 0:
            return np.full(m, np.inf), np.full(m, -1, dtype=np.int64)
        if self.backend == "embree":
            return self._engine.row_closest_hits(origins, directions, t_min, t_max)
        hits = self.intersect(np.broadcast_to(origins.T, (m, 3)), directions.T, t_min=t_min, t_max=t_max, refine=False)
        return hits.t, hits.triangle

    def occluded_rows(self, origins, directions, t_max, *, t_min: float = 0.0) -> np.ndarray:
        """:meth:`occluded` for rays given as coordinate rows (see :meth:`closest_hit_rows`).

        origins : (3,) or (3, m); directions : (3, m); t_max : float or (m,) (inf allowed); t_min : float
        returns : (m,) bool
        """
        origins, directions = np.asarray(origins, dtype=np.float64), np.asarray(directions, dtype=np.float64)
        m = directions.shape[1]
        if self._engine is None or m == 0:
            return np.zeros(m, dtype=bool)
        if self.backend == "embree":
            return self._engine.row_any_hits(origins, directions, t_min, t_max)
        return self.occluded(np.broadcast_to(origins.T, (m, 3)), directions.T, t_max, t_min=t_min)


def _castable(valid: np.ndarray, *arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    """The rows of each array where ``valid`` (the arrays themselves when all are valid: no copy)."""
    return arrays if valid.all() else tuple(a[valid] for a in arrays)


def _scattered(values: np.ndarray, valid: np.ndarray, n: int, fill) -> np.ndarray:
    """(n,) array: ``values`` at the valid rows, ``fill`` elsewhere (``values`` itself if all valid)."""
    if len(values) == n:
        return values
    full = np.full(n, fill, dtype=values.dtype)
    full[valid] = values
    return full


def _prepared_rays(origins, directions, t_min, t_max):
    """float64 (n, 3) origins and directions, (n,) t_min and t_max, and the (n,) mask of castable rays."""
    origins = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    directions = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    if len(origins) != len(directions):
        raise ValueError(f"{len(origins)} origins but {len(directions)} directions")
    n = len(origins)
    t_min = np.broadcast_to(np.asarray(t_min, dtype=np.float64), (n,)).copy()
    t_max = np.broadcast_to(np.asarray(t_max, dtype=np.float64), (n,)).copy()
    valid = (np.all(np.isfinite(origins), axis=1) & np.all(np.isfinite(directions), axis=1)
             & np.any(directions != 0.0, axis=1) & np.isfinite(t_min) & ~np.isnan(t_max) & (t_max > t_min))
    return origins, directions, t_min, t_max, valid


def _lean_rays(origins, directions, t_min, t_max) -> _LeanRays | None:
    """The rays as views (no (n,) copies): a single origin when ``origins`` is one point or a
    broadcast of one (zero row stride), scalar bounds kept scalar; None when no ray is castable
    for a reason common to all (non-finite single origin or scalar bounds, t_max <= t_min)."""
    directions = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    n = len(directions)
    origins = np.asarray(origins, dtype=np.float64)
    origin = None
    if origins.shape == (3,) or (origins.ndim == 2 and origins.shape[1] == 3 and origins.strides[0] == 0
                                 and len(origins) > 0):
        origin = origins.reshape(-1, 3)[0]
        if origins.ndim == 2 and len(origins) != n:
            raise ValueError(f"{len(origins)} origins but {n} directions")
        origins = None
    else:
        origins = origins.reshape(-1, 3)
        if len(origins) != n:
            raise ValueError(f"{len(origins)} origins but {n} directions")
    t_min = np.asarray(t_min, dtype=np.float64)
    t_max = np.asarray(t_max, dtype=np.float64)
    t_min = t_min[()] if t_min.ndim == 0 else np.broadcast_to(t_min, (n,))
    t_max = t_max[()] if t_max.ndim == 0 else np.broadcast_to(t_max, (n,))
    if n == 0:
        return None
    if origin is not None and not np.all(np.isfinite(origin)):
        return None
    if np.ndim(t_min) == 0 and not np.isfinite(t_min):
        return None
    if np.ndim(t_max) == 0 and np.isnan(t_max):
        return None
    if np.ndim(t_min) == 0 and np.ndim(t_max) == 0 and not t_max > t_min:
        return None
    return _LeanRays(origin, origins, directions, t_min, t_max, check_origins=origins is not None)
