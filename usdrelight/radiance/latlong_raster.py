r"""Exact spherical rasterization of a triangle soup into a lat-long map seen from one point (numpy).

The position map of radiance registration (latlong_registration.py, paper section 4.3) casts one ray
per lat-long pixel from the sphere centre S. Every one of those rays starts at S, so instead of
casting them one by one, each triangle can be *rasterized* onto the sphere of directions around S,
exactly, the way a GPU rasterizes a triangle onto the screen -- with the screen replaced by the
lat-long grid, and the edge functions by the planes through S and each edge:

* With P_k = V_k − S (the triangle's vertices seen from S), the directions ω whose ray from S
  meets the triangle form the cone {Σ λ_k P_k, λ_k ≥ 0}. Its three faces are the planes through S
  and the edges, with inward normals

      n_01 = o · (P_0 × P_1),   n_12 = o · (P_1 × P_2),   n_20 = o · (P_2 × P_0),   o = sign(det[P_0 P_1 P_2]),

  and ω is inside iff n_k·ω ≥ 0 for all k (the *edge functions*).
* The ray meets the triangle's plane, with normal N = (P_1 − P_0) × (P_2 − P_0), at distance
  t = (P_0·N) / (ω·N) (the closest hit: a z-buffer keeps the smallest t > t_min per pixel).
* Lat-long pixel (row j, column i) has, in the OpenEXR Y-up frame of optics/latlong.py,
  ω = (cos φ_j sin λ_i, sin φ_j, cos φ_j cos λ_i), so any n·ω is separable:
  n·ω = cos φ_j (n_x sin λ_i + n_z cos λ_i) + sin φ_j n_y -- a multiply-add per pixel from a
  per-column factor, no (pixels, 3) arrays.

**Watertight by construction.** Two triangles sharing an edge (a, b) compute its edge function from
the same two vertex vectors: P_b × P_a = −(P_a × P_b) bit for bit in IEEE arithmetic (the products
are the same numbers, x − y = −(y − x) exactly), and so is every per-column factor and every edge
value, in float64 or in the float32 the sign tests use (each normal is first scaled by a power of
two, which is exact and the same for n and −n) -- one triangle's edge function is exactly the
negation of the other's. The test is closed (>= 0), so a pixel exactly on a shared edge is inside
both and the z-buffer keeps one: no pixel of a closed surface is lost along an edge (the property
Embree's watertight intersection has). The depth is float64 (Embree's is float32).

**Where it is cheaper than ray casting.** The map is cut into tiles (:data:`TILE_ROWS` x
:data:`TILE_COLUMNS` pixels) and the work into (tile, triangle) pairs, one per tile that a
triangle's lat-long bounding rectangle (its spherical latitude/longitude box, plus a pixel of
margin) touches. Whole tiles are settled first, exactly, from the separable edge values (a tile
the triangle misses is dropped, one it covers needs no per-pixel edge test); the rest cost a
dozen branch-free numpy operations per pixel (masked numpy writes cost ~10x more than arithmetic,
hence the w-buffer of 1/t and the z-buffer update by gather, compare and scatter of whole tiles).
Batches of pairs are large numpy calls, so they run on threads. For a set of hundreds of large
triangles (the sample room: 636 triangles, 2 M pixels) it costs ~1/3 of the CPU time of one
Embree ray per pixel through embreex; the cost grows with the pairs, so for meshes of many small
triangles the callers use Embree instead (:data:`MAX_TRIANGLES`; tests/bench/bench_radiance.py
measures the crossover).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from usdrelight.optics import latlong

#: Above this many triangles, rasterizing costs about what Embree's ray casting of a 2048 x 1024
#: map does (~0.18 s on 2 cores): callers fall back to ray casting. (tests/bench/bench_radiance.py,
#: process CPU seconds, the sample room subdivided: 636 triangles 0.09 s against 0.32 s ray-cast,
#: 2544 0.15 s against 0.36 s, 10176 0.38 s against 0.37 s.)
MAX_TRIANGLES = 6000
#: Pixels of margin around each triangle's lat-long bounding rectangle (the exact edge test decides;
#: the margin only guards the bounding box against rounding in atan2/asin).
BOX_MARGIN_PX = 1
#: A vertex closer than this (relative to its distance) to the polar axis through S has no usable
#: longitude: its triangle's bounding box takes every column.
POLE_TOLERANCE = 1.0e-12


@dataclass
class SphericalTriangles:
    """Per-triangle data of the rasterization, in the Y-up lat-long frame centred on S.

    edge_normals : (T, 3, 3) inward edge-plane normals n_k (k = 01, 12, 20), coordinates last
    edge_normals32 : the same in float32, each scaled by a power of two (exact) into float32's range
    plane_normals : (T, 3) N; plane_offsets : (T,) P_0·N (t = P_0·N / ω·N)
    plane_distances : (T,) distance from S to the triangle's plane (a lower bound of every hit's t)
    usable : (T,) bool: a proper triangle whose plane does not pass through S
    row_ranges : (T, 2) int first and last+1 row of the bounding box
    column_ranges : (T, 2) int first column in [0, W) and last+1 (past W: wraps around to column 0)
    angular_boxes : (T, 4) top, bottom latitude, west, east longitude (rad, Y-up lat-long frame)
    touches_pole : (T,) bool: the triangle contains or touches a pole (every longitude)
    """

    edge_normals: np.ndarray
    edge_normals32: np.ndarray
    plane_normals: np.ndarray
    plane_offsets: np.ndarray
    plane_distances: np.ndarray
    usable: np.ndarray
    row_ranges: np.ndarray
    column_ranges: np.ndarray
    angular_boxes: np.ndarray
    touches_pole: np.ndarray


def spherical_triangles(triangle_vertices: np.ndarray, center: np.ndarray, width: int, height: int,
                        up_axis: str = "Y") -> SphericalTriangles:
    """Edge functions, planes and lat-long bounding boxes of triangles seen from ``center``.

    triangle_vertices : (T, 3, 3) float world positions; center : (3,) world
    """
    latlong._check_up_axis(up_axis)
    relative = np.asarray(triangle_vertices, dtype=np.float64) - np.asarray(center, dtype=np.float64)
    local = latlong._world_to_y_up(relative, up_axis)  # a signed permutation: exact
    p0, p1, p2 = local[:, 0], local[:, 1], local[:, 2]
    edges = np.stack([np.cross(p0, p1), np.cross(p1, p2), np.cross(p2, p0)], axis=1)  # (T, 3, 3)
    determinant = np.einsum("ij,ij->i", p0, edges[:, 1])  # P_0·(P_1 × P_2)
    orientation = np.sign(determinant)
    edges *= orientation[:, None, None]  # inward normals (a sign flip: exact)
    plane_normals = np.cross(p1 - p0, p2 - p0)
    plane_offsets = np.einsum("ij,ij->i", p0, plane_normals)
    usable = np.isfinite(determinant) & (determinant != 0.0) & (plane_offsets != 0.0)
    usable &= np.isfinite(edges).all(axis=(1, 2))
    edges[~usable] = 0.0
    boxes = _angular_boxes(local, edges)
    row_ranges, column_ranges = _pixel_ranges(*boxes, usable, width, height)
    plane_distances = np.abs(plane_offsets) / np.maximum(np.linalg.norm(plane_normals, axis=1), 1e-300)
    # float32 copies for the sign tests: scale each normal by a power of two (exact, sign-symmetric)
    # so that its largest coordinate is ~1, then round: n and −n still round to exact negatives
    exponent = np.frexp(np.abs(edges).max(axis=2, keepdims=True))[1]
    edges32 = np.ldexp(edges, -exponent).astype(np.float32)
    return SphericalTriangles(edges, edges32, plane_normals, plane_offsets, plane_distances, usable, row_ranges,
                              column_ranges, np.stack(boxes[:4], axis=1), boxes[4])


def _angular_boxes(local: np.ndarray, edges: np.ndarray):
    """(top, bottom, west, east) latitudes and longitudes (T,) of each triangle's directions, and
    (T,) bool: it contains or touches a pole (then every longitude).

    Latitude: the extremes over the spherical triangle are at a vertex, at the top (bottom) of an
    edge's great-circle arc, or at a pole the triangle contains. Longitude: along a minor
    great-circle arc that misses the poles, longitude moves monotonically by less than π, so a
    triangle containing no pole spans the range of its vertices' longitudes unwrapped along its
    edges; one containing (or touching) a pole takes every column.
    """
    norms = np.linalg.norm(local, axis=2)  # (T, 3)
    unit = local / np.where(norms > 0, norms, 1.0)[..., None]
    latitude = np.arcsin(np.clip(unit[..., 1], -1.0, 1.0))
    horizontal = np.hypot(unit[..., 0], unit[..., 2])
    longitude = np.arctan2(unit[..., 0], unit[..., 2])
    top, bottom = latitude.max(axis=1), latitude.min(axis=1)
    for k, (a, b) in enumerate(((0, 1), (1, 2), (2, 0))):
        ua, ub = unit[:, a], unit[:, b]
        normal = np.cross(ua, ub)
        normal_length = np.linalg.norm(normal, axis=1)
        normal /= np.where(normal_length > 0, normal_length, 1.0)[:, None]
        # the highest point of the edge's great circle: the pole projected onto its plane
        highest = np.zeros_like(ua)
        highest[:, 1] = 1.0
        highest -= normal[:, 1:2] * normal
        highest_length = np.linalg.norm(highest, axis=1)
        highest /= np.where(highest_length > 0, highest_length, 1.0)[:, None]
        for sign in (1.0, -1.0):
            extreme = sign * highest
            on_arc = (np.einsum("ij,ij->i", np.cross(ua, extreme), normal) >= 0) & (
                np.einsum("ij,ij->i", np.cross(extreme, ub), normal) >= 0) & (normal_length > 0)
            value = np.arcsin(np.clip(extreme[:, 1], -1.0, 1.0))
            if sign > 0:
                top = np.where(on_arc, np.maximum(top, value), top)
            else:
                bottom = np.where(on_arc, np.minimum(bottom, value), bottom)
    contains_north = (edges[:, :, 1] >= 0.0).all(axis=1)  # n_k·(0, 1, 0) >= 0 for all k
    contains_south = (edges[:, :, 1] <= 0.0).all(axis=1)
    top = np.where(contains_north, np.pi / 2, top)
    bottom = np.where(contains_south, -np.pi / 2, bottom)
    touches_pole = contains_north | contains_south | (horizontal < POLE_TOLERANCE).any(axis=1)

    # longitude unwrapped along the edges 0 -> 1 -> 2, relative to vertex 0
    step01 = _wrapped(longitude[:, 1] - longitude[:, 0])
    step12 = _wrapped(longitude[:, 2] - longitude[:, 1])
    relative = np.stack([np.zeros(len(local)), step01, step01 + step12], axis=1)
    west, east = longitude[:, 0] + relative.min(axis=1), longitude[:, 0] + relative.max(axis=1)
    return top, bottom, west, east, touches_pole


def _pixel_ranges(top, bottom, west, east, full_longitude, usable, width: int, height: int):
    """Rows and columns (with :data:`BOX_MARGIN_PX`) whose pixel centres can lie in angular boxes."""
    # pixel centres: column i at x = i + 1/2 with x = W (1/2 − λ / 2π); row j at y = j + 1/2 with
    # y = H (1/2 − φ / π); x decreases with λ and y with φ. Centres inside [lo, hi]: ceil(lo − 1/2)
    # to floor(hi − 1/2), inclusive.
    row_first = np.ceil(height * (0.5 - top / np.pi) - 0.5).astype(np.int64) - BOX_MARGIN_PX
    row_end = np.floor(height * (0.5 - bottom / np.pi) - 0.5).astype(np.int64) + 1 + BOX_MARGIN_PX
    column_first = np.ceil(width * (0.5 - east / (2 * np.pi)) - 0.5).astype(np.int64) - BOX_MARGIN_PX
    column_end = np.floor(width * (0.5 - west / (2 * np.pi)) - 0.5).astype(np.int64) + 1 + BOX_MARGIN_PX
    full = full_longitude | (column_end - column_first >= width)
    shift = np.floor_divide(column_first, width) * width  # first column into [0, W); the end may pass W
    column_first, column_end = np.where(full, 0, column_first - shift), np.where(full, width, column_end - shift)
    row_ranges = np.stack([np.clip(row_first, 0, height), np.clip(row_end, 0, height)], axis=1)
    column_ranges = np.stack([column_first, column_end], axis=1)
    row_ranges[~usable] = 0
    column_ranges[~usable] = 0
    return row_ranges, column_ranges


def _wrapped(angle: np.ndarray) -> np.ndarray:
    """Angle differences wrapped into [−π, π)."""
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


class LatlongRasterizer:
    """Closest hits from one point S for every pixel of a W x H lat-long map (exact, float64).

    Equivalent to casting a ray from S through every pixel centre (``RayCaster.closest_hit_rows``
    with ``t_min``) and keeping the distance and triangle id of the first hit.
    """

    def __init__(self, width: int, height: int, up_axis: str = "Y"):
        latlong._check_up_axis(up_axis)
        self.width, self.height, self.up_axis = int(width), int(height), up_axis
        longitude = (0.5 - (np.arange(width) + 0.5) / width) * 2.0 * np.pi
        latitude = (0.5 - (np.arange(height) + 0.5) / height) * np.pi
        self.sin_longitude, self.cos_longitude = np.sin(longitude), np.cos(longitude)
        self.cos_latitude, self.sin_latitude = np.cos(latitude), np.sin(latitude)
        self.tan_latitude = np.tan(latitude)
        self.sin_longitude32, self.cos_longitude32 = (self.sin_longitude.astype(np.float32),
                                                      self.cos_longitude.astype(np.float32))
        self.tan_latitude32 = self.tan_latitude.astype(np.float32)
        self._tables = None  # per-tile factors, made on first use (_tile_tables)

    def triangles(self, triangle_vertices: np.ndarray, center: np.ndarray) -> SphericalTriangles:
        """The per-triangle data of :meth:`closest_hits` and :meth:`occlusion_candidates` (compute once)."""
        return spherical_triangles(triangle_vertices, center, self.width, self.height, self.up_axis)

    def closest_hits(self, triangles: SphericalTriangles, t_min: float = 0.0,
                     out: tuple[np.ndarray, np.ndarray] | None = None,
                     rows: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Distance t (H, W) float64 (inf: no hit) and triangle id (H, W) int64 (-1: no hit).

        triangles : :meth:`triangles` of the scene seen from S; t_min : hits at t <= t_min are
        ignored (as a ray's t_min); out : optional (distance, triangle) (H, W) arrays to fill;
        rows : (first, last) fill only these rows (a caller working band by band)

        Batched over (tile, triangle) pairs (:class:`_TilePairs`) on :data:`RASTER_THREADS` threads,
        each owning whole tile rows of the z-buffer: a batch is a few dozen numpy calls on arrays of
        ~10⁵ elements, which release the GIL, so the threads scale (a Python loop over the
        triangles, one rectangle each, was ~20 calls on a few thousand elements per triangle:
        glue-bound, one thread).
        """
        shape = (self.height, self.width)
        distance, triangle = out if out is not None else (np.empty(shape), np.empty(shape, dtype=np.int64))
        first, last = rows if rows is not None else (0, self.height)
        tiles = _TilePairs(triangles, self.width, self.height, first, last, self._tile_tables())
        inverse_distance = np.zeros((tiles.tile_count, TILE_ROWS, TILE_COLUMNS))  # the w-buffer: 0 = no hit
        triangle32 = np.full((tiles.tile_count, TILE_ROWS, TILE_COLUMNS), -1, dtype=np.int32)
        self._run_tiles(tiles, lambda pairs: self._rasterize_pairs(triangles, float(t_min), tiles, pairs,
                                                                   inverse_distance, triangle32))
        with np.errstate(divide="ignore"):
            tiles.write_map(inverse_distance, distance, first, last, np.reciprocal)  # 1/0 = inf: no hit
        tiles.write_map(triangle32, triangle, first, last)
        return distance, triangle

    @staticmethod
    def _run_tiles(tiles: "_TilePairs", work) -> None:
        """Call ``work(pairs)`` on every batch of pairs, the tile rows split between the threads."""
        parts = tiles.thread_parts(RASTER_THREADS)
        if len(parts) <= 1:
            for part in parts:
                for pairs in part:
                    work(pairs)
            return
        with ThreadPoolExecutor(max_workers=len(parts)) as pool:
            for future in [pool.submit(lambda part=part: [work(pairs) for pairs in part]) for part in parts]:
                future.result()

    def _tile_tables(self):
        """Per-tile row and column factors (padded to whole tiles; the padding is cropped at the end)."""
        if self._tables is None:
            rows = -(-self.height // TILE_ROWS) * TILE_ROWS
            columns = -(-self.width // TILE_COLUMNS) * TILE_COLUMNS

            def by_rows(values):
                return np.pad(values, (0, rows - values.size), mode="edge").reshape(-1, TILE_ROWS)

            def by_columns(values):
                return np.pad(values, (0, columns - values.size), mode="edge").reshape(-1, TILE_COLUMNS)

            self._tables = {
                "tan32": by_rows(self.tan_latitude32), "cos_latitude": by_rows(self.cos_latitude),
                "sin_latitude": by_rows(self.sin_latitude), "sin32": by_columns(self.sin_longitude32),
                "cos32": by_columns(self.cos_longitude32), "sin": by_columns(self.sin_longitude),
                "cos": by_columns(self.cos_longitude),
            }
        return self._tables

    def _rasterize_pairs(self, triangles, t_min, tiles, pairs, inverse_distance, triangle) -> None:
        """One batch of (tile, triangle) pairs, every tile at most once (one rank of _TilePairs)."""
        tables = self._tile_tables()
        index, tile_row, tile_column = tiles.triangle[pairs], tiles.tile_row[pairs], tiles.tile_column[pairs]
        # Edge tests. Dividing n·ω by cos φ > 0 keeps its sign: n·ω >= 0 <=> (n_x sin λ + n_z cos λ)
        # + tan φ n_y >= 0, one outer sum per edge, in float32 (a sign needs no more, and the negation
        # symmetry that makes shared edges watertight holds in any precision). min_k >= 0 <=> inside;
        # closed, so a pixel exactly on a shared edge is inside both triangles and the z-buffer keeps
        # the lower triangle id: no gaps, no double hits. Pixels of a tile outside the triangle's
        # bounding box fail the exact test like any other outside pixel (the box only culls).
        # (_TilePairs leaves out the tiles a triangle misses and flags those it covers only in part.)
        partial = np.flatnonzero(tiles.partial[pairs])
        inside = np.ones((len(pairs), TILE_ROWS, TILE_COLUMNS), dtype=bool)
        if partial.size:
            normals = triangles.edge_normals32[index[partial]]  # (k, 3, 3)
            columns = normals[:, :, 0, None] * tables["sin32"][tile_column[partial]][:, None, :]  # (k, 3, TILE_COLUMNS)
            columns += normals[:, :, 2, None] * tables["cos32"][tile_column[partial]][:, None, :]
            rows = normals[:, :, 1, None] * tables["tan32"][tile_row[partial]][:, None, :]  # (k, 3, TILE_ROWS)
            values = np.add(columns[:, :, None, :], rows[..., None])
            inside[partial] = np.greater_equal(values.min(axis=1), 0.0)
        # Inverse depth 1/t = ω·N / (P_0·N) = cos φ (N_x sin λ + N_z cos λ)/(P_0·N) + sin φ N_y/(P_0·N),
        # float64, > 0 inside; 0 outside (a w-buffer: the closest hit has the largest 1/t, a miss 0).
        # Branch-free (masked numpy writes cost ~5 ns per element, arithmetic ~0.5).
        normal = triangles.plane_normals[index] / triangles.plane_offsets[index][:, None]
        column = normal[:, 0, None] * tables["sin"][tile_column]
        column += normal[:, 2, None] * tables["cos"][tile_column]
        inverse = np.multiply(tables["cos_latitude"][tile_row][:, :, None], column[:, None, :])
        inverse += (tables["sin_latitude"][tile_row] * normal[:, 1, None])[:, :, None]
        if partial.size:
            inverse *= inside
        np.maximum(inverse, 0.0, out=inverse)  # (−0 from a negative product becomes +0)
        near = np.flatnonzero(triangles.plane_distances[index] <= t_min)  # the plane passes within t_min of S
        if near.size:
            close = inverse[near]
            close[close >= 1.0 / t_min] = 0.0
            inverse[near] = close
        tile = tiles.tile[pairs]
        buffer = inverse_distance[tile]
        closer = np.greater(inverse, buffer, out=inside)
        np.maximum(buffer, inverse, out=buffer)
        inverse_distance[tile] = buffer
        triangle[tile] = np.where(closer, index.astype(np.int32)[:, None, None], triangle[tile])

    # --- which reflected segments can be blocked at all ------------------------------------------

    def occlusion_cull(self, triangles: SphericalTriangles, triangle_vertices: np.ndarray, center: np.ndarray,
                       radius: float) -> "OcclusionCull | None":
        """What decides which reflected segments x -> p *can* be blocked; None: every one can.

        Radiance registration tests the segment from the reflection point x (on the sphere, so
        |x − S| = R) to p = S + t ω (the position-map hit, or the point at infinity along ω) for
        occluders. A triangle T blocks it only at an interior point X of the segment; then:

        * **sidedness** -- if the sphere lies strictly on one side of T's plane, x does, and the
          plane meets the segment between x and p only if p lies strictly on the other side (a
          linear function positive at x and zero at X < p is negative at p). A triangle with no
          scene vertex strictly behind its plane (a wall of a convex room) can block nothing; the
          others only pixels whose p is behind it;
        * **direction** -- X lies in the convex hull of the sphere and p, so its component across
          ω is at most R and, when |X − S| > √2 R, ω is within asin(R / |X − S|) of the
          direction of X: ω lies in T's spherical footprint dilated by α = asin(R / ρ_T), ρ_T the
          distance from S to T (n̂_k·ω >= −sin α for the unit inward edge normals, and in the
          dilated latitude/longitude box).

        Every pixel outside the union of those sets is exactly unblocked, so only the candidates
        (:meth:`occlusion_candidates`) need an occlusion ray (on the sample room ~4 % of the map).
        Returns None (test every pixel) when a triangle comes within √2 R of S or the scene has
        more than :data:`MAX_TRIANGLES`.

        triangles : :meth:`triangles` of the same vertices and S; triangle_vertices : (T, 3, 3)
        world; center : (3,) S; radius : R
        """
        vertices = np.asarray(triangle_vertices, dtype=np.float64)
        if len(vertices) > MAX_TRIANGLES:
            return None
        relative = latlong._world_to_y_up(vertices - np.asarray(center, dtype=np.float64), self.up_axis)
        nearest = _distance_to_triangles(relative)
        if np.any(nearest[triangles.usable] <= np.sqrt(2.0) * radius * (1.0 + SIDE_TOLERANCE)):
            return None
        # sidedness: f_T(X) = N·(X − S) − P_0·N; S is at f = −offset; the sphere straddles the plane
        # when the plane passes within R of S
        normal_length = np.linalg.norm(triangles.plane_normals, axis=1)
        offsets = triangles.plane_offsets
        straddles = triangles.plane_distances <= radius * (1.0 + SIDE_TOLERANCE)
        points = relative.reshape(-1, 3)
        scale = np.abs(points).max() + 1.0
        behind_values = (points @ triangles.plane_normals.T - offsets) * np.sign(offsets)  # (3T, T) > 0: behind
        has_vertex_behind = (behind_values > SIDE_TOLERANCE * scale * normal_length).any(axis=0)
        # dilated footprints of every triangle
        sine = radius / nearest
        top, bottom, west, east = (triangles.angular_boxes[:, k] for k in range(4))
        dilation = np.arcsin(np.clip(sine, 0.0, 1.0))
        top, bottom = np.minimum(top + dilation, np.pi / 2), np.maximum(bottom - dilation, -np.pi / 2)
        cos_extreme = np.cos(np.maximum(np.abs(top), np.abs(bottom)))
        full = triangles.touches_pole | (sine >= cos_extreme)
        widening = np.arcsin(np.clip(sine / np.where(full, 1.0, cos_extreme), 0.0, 1.0))
        rows, columns = _pixel_ranges(top, bottom, west - widening, east + widening, full, triangles.usable,
                                      self.width, self.height)
        unit_edges = triangles.edge_normals / np.maximum(np.linalg.norm(triangles.edge_normals, axis=2,
                                                                        keepdims=True), 1e-300)
        return OcclusionCull(triangles, rows, columns, sine, unit_edges, straddles, scale * normal_length,
                             np.flatnonzero(triangles.usable & (has_vertex_behind | straddles)),
                             triangles.usable & ~(has_vertex_behind | straddles))

    def occlusion_candidates(self, cull: "OcclusionCull", distance: np.ndarray,
                             rows: tuple[int, int] | None = None) -> np.ndarray:
        """(rows, W) bool: the pixels whose reflected segment can be blocked (see
        :meth:`occlusion_cull`), over map rows ``rows`` (default: all).

        distance : (H, W) the position map's t (inf where the ray from S leaves the scene); only
        the rows asked for are read
        """
        first, last = rows if rows is not None else (0, self.height)
        triangles = cull.triangles
        candidates = np.zeros((last - first, self.width), dtype=bool)
        for index in cull.behind:
            (r0, r1), (c0, c1) = cull.rows[index], cull.columns[index]
            r0, r1 = max(int(r0), first), min(int(r1), last)
            spans = ((c0, self.width), (0, c1 - self.width)) if c1 > self.width else ((c0, c1),)
            for s0, s1 in spans:
                if s1 > s0 and r1 > r0:
                    self._mark_candidates(triangles.plane_normals[index], triangles.plane_offsets[index],
                                          bool(cull.straddles[index]), cull.tolerances[index], r0, r1, int(s0),
                                          int(s1), first, distance, candidates)
        # A distant p (the ray from S leaves the scene) is a point at infinity, behind every plane its
        # ray crosses -- the wall around a window. For a triangle with nothing else behind it, only
        # distant pixels can be candidates: test just those (few).
        distant = np.isinf(distance[first:last])
        distant_rows = np.flatnonzero(distant.any(axis=1))
        if distant_rows.size:
            band_rows = np.clip(cull.rows - first, 0, last - first)
            selected = cull.distant_only & _any_in_ranges(distant, distant_rows, band_rows, cull.columns)
            self._mark_distant_candidates(np.flatnonzero(selected), cull, distant, distant_rows, first, candidates)
        return candidates

    def _separable(self, vector: np.ndarray, r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
        """vector·ω over rows r0:r1, columns c0:c1: cos φ (v_x sin λ + v_z cos λ) + sin φ v_y (float64)."""
        column = vector[0] * self.sin_longitude[c0:c1] + vector[2] * self.cos_longitude[c0:c1]
        values = np.multiply(self.cos_latitude[r0:r1, None], column[None, :])
        if vector[1] != 0.0:
            values += (self.sin_latitude[r0:r1] * vector[1])[:, None]
        return values

    def _mark_distant_candidates(self, selected, cull, distant, distant_rows, first_row, candidates) -> None:
        """Mark the distant pixels in the dilated footprints of ``selected`` triangles whose ray goes
        to the back of the triangle's plane (ω·N with the sign of P_0·N); ``distant`` and
        ``candidates`` start at map row ``first_row``. Only the pixels inside a triangle's dilated
        box are tested against it: the box bounds the directions within α of the triangle, the
        edge test narrows it."""
        if selected.size == 0 or distant_rows.size == 0:
            return
        triangles, unit_edges, sine = cull.triangles, cull.unit_edges, cull.sine
        local_rows, columns = np.nonzero(distant[distant_rows])
        local_rows = distant_rows[local_rows]
        rows = local_rows + first_row
        cos_latitude = self.cos_latitude[rows]
        directions = (cos_latitude * self.sin_longitude[columns], self.sin_latitude[rows],
                      cos_latitude * self.cos_longitude[columns])
        marked = np.zeros(rows.size, dtype=bool)
        batch = max(1, DISTANT_BATCH_VALUES // max(3 * rows.size, 1))
        for first in range(0, selected.size, batch):
            chosen = selected[first:first + batch]
            box_rows, box_columns = cull.rows[chosen], cull.columns[chosen]
            in_box = (rows >= box_rows[:, 0:1]) & (rows < box_rows[:, 1:2])  # (k, m); columns may wrap past W
            in_box &= ((columns >= box_columns[:, 0:1]) & (columns < box_columns[:, 1:2])) | (
                columns + self.width < box_columns[:, 1:2])
            owner, pixel = np.nonzero(in_box)
            triangle = chosen[owner]
            omega = [component[pixel] for component in directions]

            def dots(vectors):  # ω·v per pair, vectors (pairs, 3)
                values = omega[0] * vectors[:, 0]
                values += omega[1] * vectors[:, 1]
                values += omega[2] * vectors[:, 2]
                return values

            # min_k n̂_k·ω + sin α >= 0: in the dilated footprint; ω·N sign(P_0·N) > 0: towards the back
            footprint = dots(unit_edges[triangle, 0])
            for k in (1, 2):
                np.minimum(footprint, dots(unit_edges[triangle, k]), out=footprint)
            footprint += sine[triangle]
            np.minimum(footprint, dots(triangles.plane_normals[triangle] * np.sign(triangles.plane_offsets[triangle])[:, None]),
                       out=footprint)  # > 0 in both: a candidate
            marked[pixel[footprint > 0.0]] = True
        candidates[local_rows[marked], columns[marked]] = True

    def _mark_candidates(self, plane_normal, offset, straddles, tolerance, r0, r1, c0, c1, first_row, distance,
                         candidates) -> None:
        """Mark the pixels of a dilated box whose p lies behind the triangle's plane (all of them when
        the sphere straddles the plane). The dilated edge test is left out here: each extra
        candidate costs one occlusion ray (~25 ns), about what testing it would cost."""
        marked = candidates[r0 - first_row:r1 - first_row, c0:c1]
        if straddles:
            marked[...] = True
            return
        # p = S + t ω behind the plane: (t ω·N − P_0·N) has the sign of P_0·N (S's value is −P_0·N);
        # a distant p (t = inf) is behind when ω·N has that sign (inf·0 = NaN: kept, conservatively)
        with np.errstate(invalid="ignore"):
            value = self._separable(plane_normal, r0, r1, c0, c1)
            value *= distance[r0:r1, c0:c1]
            value -= offset
            value *= np.sign(offset)
            marked |= ~(value <= tolerance * SIDE_TOLERANCE)


#: Tiles of the batched rasterization (rows x columns of the lat-long map). Smaller tiles waste
#: fewer pixels around each triangle's box, larger ones make numpy's inner loops longer (columns)
#: and the pairs fewer.
TILE_ROWS, TILE_COLUMNS = 16, 32
#: Pairs per batch: a batch's edge values are 3 x TILE_ROWS x TILE_COLUMNS float32 per pair (~0.8 MB).
TILE_BATCH_PAIRS = 256
#: Threads of the batched rasterization (numpy releases the GIL in its loops).
RASTER_THREADS = max(1, min(os.cpu_count() or 1, 8))


def _enumerate_ranges(starts: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(owner, value): for each i, the values starts[i] ... starts[i] + counts[i] − 1, owned by i."""
    owner = np.repeat(np.arange(len(counts)), counts)
    return owner, np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts - starts, counts)


class _TilePairs:
    """The (tile, triangle) pairs of a rasterization: every tile of the map that a usable
    triangle's bounding box touches, within map rows [first, last), sorted by tile and, within a
    tile, by triangle id, and ranked: rank r is the tile's r-th triangle. Batches take one rank at a
    time, so no tile repeats within a batch (the z-buffer update is a gather, a compare and a
    scatter), and lower ranks run first, so at equal depth the lower triangle id wins, as in a
    sequential loop over the triangles.
    """

    def __init__(self, triangles: SphericalTriangles, width: int, height: int, first: int, last: int, tables: dict):
        self.width, self.height = width, height
        self.tile_rows, self.tile_columns = -(-height // TILE_ROWS), -(-width // TILE_COLUMNS)
        self.tile_count = self.tile_rows * self.tile_columns
        ids = np.flatnonzero(triangles.usable)
        r0 = np.maximum(triangles.row_ranges[ids, 0], first)
        r1 = np.minimum(triangles.row_ranges[ids, 1], last)
        c0, c1 = triangles.column_ranges[ids, 0], triangles.column_ranges[ids, 1]
        # a box past column W wraps around to column 0: two spans
        wraps = c1 > width
        span_ids = np.concatenate([ids, ids[wraps]])
        span_rows = np.concatenate([np.stack([r0, r1], 1), np.stack([r0, r1], 1)[wraps]])
        span_columns = np.concatenate([np.stack([c0, np.minimum(c1, width)], 1),
                                       np.stack([np.zeros(int(wraps.sum()), dtype=c1.dtype), c1[wraps] - width], 1)])
        keep = (span_rows[:, 1] > span_rows[:, 0]) & (span_columns[:, 1] > span_columns[:, 0])
        span_ids, span_rows, span_columns = span_ids[keep], span_rows[keep], span_columns[keep]
        row_first, row_end = span_rows[:, 0] // TILE_ROWS, -(-span_rows[:, 1] // TILE_ROWS)
        column_first, column_end = span_columns[:, 0] // TILE_COLUMNS, -(-span_columns[:, 1] // TILE_COLUMNS)
        across, down = column_end - column_first, row_end - row_first
        # Whole tiles at once: an edge value is separable, f_k = A_k(λ) + B_k(φ) with
        # A_k = n_x sin λ + n_z cos λ (per column) and B_k = n_y tan φ (per row), and rounding is
        # monotonic, so over a tile max f_k = fl(max A_k + max B_k) and min f_k = fl(min A_k + min B_k)
        # for the very float32 values the per-pixel test forms. A pair with max f_k < 0 for some k
        # has no pixel inside (dropped); one with min f_k >= 0 for every k has all of them inside
        # (no per-pixel edge test). On the sample room ~40 % of the pairs are dropped. The extremes
        # are taken once per (span, tile column) and (span, tile row), not per pair.
        normals = triangles.edge_normals32[span_ids]  # (spans, 3, 3)
        column_span, column_tile = _enumerate_ranges(column_first, across)
        values = normals[column_span, :, 0, None] * tables["sin32"][column_tile][:, None, :]
        values += normals[column_span, :, 2, None] * tables["cos32"][column_tile][:, None, :]  # (., 3, TILE_COLUMNS)
        column_high, column_low = values.max(axis=2), values.min(axis=2)
        row_span, row_tile = _enumerate_ranges(row_first, down)
        values = normals[row_span, :, 1, None] * tables["tan32"][row_tile][:, None, :]  # (., 3, TILE_ROWS)
        row_high, row_low = values.max(axis=2), values.min(axis=2)
        # the pairs: every (tile row, tile column) of each span's ranges
        span, local = _enumerate_ranges(np.zeros_like(down), down * across)
        row_entry = (np.cumsum(down) - down)[span] + local // across[span]  # into row_tile / row_high
        column_entry = (np.cumsum(across) - across)[span] + local % across[span]
        touched = ((column_high[column_entry] + row_high[row_entry]) >= 0.0).all(axis=1)
        partial = ~((column_low[column_entry] + row_low[row_entry]) >= 0.0).all(axis=1)  # test each pixel
        tile = row_tile[row_entry] * self.tile_columns + column_tile[column_entry]
        key, first_pair = np.unique((tile * len(triangles.usable) + span_ids[span])[touched], return_index=True)
        self.tile, self.triangle = key // len(triangles.usable), key % len(triangles.usable)
        self.tile_row, self.tile_column = self.tile // self.tile_columns, self.tile % self.tile_columns
        self.partial = partial[touched][first_pair]
        group_start = np.flatnonzero(np.r_[True, self.tile[1:] != self.tile[:-1]])
        group_size = np.diff(np.r_[group_start, len(key)])
        self.rank = np.arange(len(key)) - np.repeat(group_start, group_size)

    def thread_parts(self, threads: int) -> list[list[np.ndarray]]:
        """The batches (index arrays into the pairs) of each thread: contiguous tile rows with about
        equal numbers of pairs, each split by rank, then into TILE_BATCH_PAIRS."""
        if len(self.tile) == 0:
            return []
        threads = max(1, min(threads, self.tile_rows))
        pairs_per_row = np.bincount(self.tile_row, minlength=self.tile_rows)
        bounds = np.searchsorted(np.cumsum(pairs_per_row), np.arange(1, threads) * len(self.tile) / threads)
        owner = np.searchsorted(bounds, self.tile_row, side="right")  # the thread of each pair
        parts = []
        for thread in range(threads):
            mine = np.flatnonzero(owner == thread)
            if mine.size == 0:
                continue
            mine = mine[np.argsort(self.rank[mine], kind="stable")]
            rank_start = np.flatnonzero(np.r_[True, np.diff(self.rank[mine]) != 0])
            batches = []
            for begin, end in zip(rank_start, np.r_[rank_start[1:], mine.size]):
                batches.extend(mine[b:min(b + TILE_BATCH_PAIRS, end)] for b in range(begin, end, TILE_BATCH_PAIRS))
            parts.append(batches)
        return parts

    def write_map(self, tiled: np.ndarray, out: np.ndarray, first: int, last: int, function=None) -> None:
        """out (H, W)[first:last] = function(tiled) for (tiles, TILE_ROWS, TILE_COLUMNS) tiles
        (function: a ufunc of one argument, or None: a copy). One strided pass when the rows are
        whole tiles and ``out`` is contiguous, else through a cropped copy."""
        grid = tiled.reshape(self.tile_rows, self.tile_columns, TILE_ROWS, TILE_COLUMNS)
        whole = (self.height % TILE_ROWS == 0 and self.width % TILE_COLUMNS == 0 and first == 0
                 and last == self.height and out.flags.c_contiguous)
        if whole:
            target = out.reshape(self.tile_rows, TILE_ROWS, self.tile_columns, TILE_COLUMNS).transpose(0, 2, 1, 3)
            source = grid
        else:
            target = out[first:last]
            source = grid.transpose(0, 2, 1, 3).reshape(self.tile_rows * TILE_ROWS, -1)[first:last, :self.width]
        if function is None:
            np.copyto(target, source)
        else:
            function(source, out=target)


@dataclass
class OcclusionCull:
    """The per-triangle part of the occlusion cull (:meth:`LatlongRasterizer.occlusion_cull`).

    rows, columns : (T, 2) dilated pixel boxes; sine : (T,) sin α = R / ρ_T; unit_edges : (T, 3, 3);
    straddles : (T,) the sphere meets the plane; tolerances : (T,) sidedness tolerance (scene
    scale x |N|); behind : ids of the triangles with scene vertices behind them (or straddled);
    distant_only : (T,) bool, the others, which only distant pixels can have behind them
    """

    triangles: SphericalTriangles
    rows: np.ndarray
    columns: np.ndarray
    sine: np.ndarray
    unit_edges: np.ndarray
    straddles: np.ndarray
    tolerances: np.ndarray
    behind: np.ndarray
    distant_only: np.ndarray


#: Values per batch (pixels x triangles x 3) of the distant-pixel candidate test's box masks.
DISTANT_BATCH_VALUES = 1 << 22
#: Relative tolerance of the sidedness tests (scene scale): a p within it of T's plane (on T, or on a
#: coplanar neighbour) counts as in front -- the occlusion test itself leaves the last
#: OCCLUSION_MARGIN (1e-4) of every segment out, far more than this.
SIDE_TOLERANCE = 1.0e-9


#: Block size (pixels) of the occupancy grid that :func:`_any_in_ranges` counts on.
OCCUPANCY_BLOCK_PX = 8


def _any_in_ranges(mask: np.ndarray, mask_rows: np.ndarray, rows: np.ndarray, columns: np.ndarray) -> np.ndarray:
    """(T,) bool: may ``mask`` (H, W) have a True pixel in each row range x column range (columns
    may wrap past W)? ``mask_rows``: the rows holding any True (sorted, not empty). Conservative:
    counted on a grid of OCCUPANCY_BLOCK_PX blocks (a summed-area table of the blocks holding any
    True pixel), each range widened to whole blocks."""
    height, width = mask.shape
    block = OCCUPANCY_BLOCK_PX
    block_rows, block_columns = -(-height // block), -(-width // block)
    first, last = mask_rows[0] // block, mask_rows[-1] // block + 1  # the block rows that can hold True
    padded = np.zeros(((last - first) * block, block_columns * block), dtype=bool)
    span = mask[first * block:min(last * block, height)]
    padded[:len(span), :width] = span
    occupied = np.zeros((block_rows, block_columns), dtype=bool)
    occupied[first:last] = padded.reshape(last - first, block, block_columns, block).any(axis=(1, 3))
    table = np.zeros((block_rows + 1, 2 * block_columns + 1), dtype=np.int32)  # columns doubled: wrap
    np.cumsum(np.cumsum(np.concatenate([occupied, occupied], axis=1), axis=0, dtype=np.int32), axis=1,
              out=table[1:, 1:])
    r0, r1 = rows[:, 0] // block, -(-rows[:, 1] // block)
    c0 = columns[:, 0] // block
    c1 = np.minimum(-(-columns[:, 1] // block), c0 + block_columns)
    return (table[r1, c1] - table[r0, c1] - table[r1, c0] + table[r0, c0]) > 0


def _distance_to_triangles(relative: np.ndarray) -> np.ndarray:
    """(T,) distance from the origin to each triangle (T, 3, 3): the plane distance where the origin
    projects inside the triangle, else the nearest of its three edges."""
    p0, p1, p2 = relative[:, 0], relative[:, 1], relative[:, 2]
    normal = np.cross(p1 - p0, p2 - p0)
    normal_squared = np.einsum("ij,ij->i", normal, normal)
    projected = normal * (np.einsum("ij,ij->i", p0, normal) / np.maximum(normal_squared, 1e-300))[:, None]
    inside = np.ones(len(relative), dtype=bool)
    nearest = np.full(len(relative), np.inf)
    for a, b in ((p0, p1), (p1, p2), (p2, p0)):
        inside &= np.einsum("ij,ij->i", np.cross(b - a, projected - a), normal) >= 0
        edge = b - a
        along = np.clip(-np.einsum("ij,ij->i", a, edge) / np.maximum(np.einsum("ij,ij->i", edge, edge), 1e-300),
                        0.0, 1.0)
        nearest = np.minimum(nearest, np.linalg.norm(a + along[:, None] * edge, axis=1))
    return np.where(inside & (normal_squared > 0), np.linalg.norm(projected, axis=1), nearest)
