"""All meshes of a capture as one triangle soup with a global triangle id (pure numpy).

The **global triangle id** numbers the triangles of every mesh, meshes in ``capture.meshes`` order
(the stage's prim order) and triangles in each mesh's own order (the fan triangulation of
:mod:`usdrelight.usd.capture`). Mesh ``m`` owns the ids ``mesh_offsets[m] : mesh_offsets[m + 1]``.
Ray casting (:mod:`usdrelight.scene.raycast`), per-triangle radiance and material clusters all
index with this id.

Winding is right-handed: the face normal of triangle ``(v0, v1, v2)`` is
``(v1 - v0) x (v2 - v0) / |(v1 - v0) x (v2 - v0)|`` (a left-handed USD mesh was already reordered
when the capture was read).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np
import trimesh.grouping

from usdrelight.errors import CaptureError

if TYPE_CHECKING:  # the scene model does not need pxr at run time
    from usdrelight.usd.capture import Capture

#: Triangles with |(v1 - v0) x (v2 - v0)| below this (scene units squared) have no normal: their
#: normal is reported as (0, 0, 0) instead of NaN.
DEGENERATE_DOUBLE_AREA = 1e-300


@dataclass(eq=False)
class SceneMesh:
    """One triangle soup; world units of the stage. Treat it as immutable: per-triangle geometry is
    computed once and cached.

    vertices : (V, 3) float64 world positions
    triangles : (T, 3) int64 indices into ``vertices``
    mesh_of_triangle : (T,) int32 index into ``mesh_paths`` of the mesh owning each triangle
    mesh_offsets : (M + 1,) int64, global ids ``mesh_offsets[m] : mesh_offsets[m + 1]`` are mesh m's
    mesh_paths : M prim paths (or names), in order
    triangle_faces : (T,) int64 authored face index (within its mesh) of each triangle
    """

    vertices: np.ndarray
    triangles: np.ndarray
    mesh_of_triangle: np.ndarray
    mesh_offsets: np.ndarray
    mesh_paths: list[str]
    triangle_faces: np.ndarray = field(default=None)

    def __post_init__(self) -> None:
        if self.triangle_faces is None:
            self.triangle_faces = np.arange(len(self.triangles), dtype=np.int64) - self.mesh_offsets[
                self.mesh_of_triangle]

    # ------------------------------------------------------------------------------------------
    # constructors
    # ------------------------------------------------------------------------------------------

    @classmethod
    def from_arrays(
        cls,
        meshes: Sequence[tuple[str, np.ndarray, np.ndarray]],
        triangle_faces: Sequence[np.ndarray] | None = None,
    ) -> SceneMesh:
        """Concatenate ``(path, vertices (v, 3), triangles (t, 3))`` meshes, in order.

        triangle_faces : optional, one (t,) int64 array per mesh (default: ``arange(t)``)
        Raises CaptureError (naming the mesh) if a mesh's arrays have the wrong shape, indices out
        of range or non-finite vertices.
        """
        if not meshes:
            raise CaptureError("no meshes to build a scene from", fix="add at least one mesh with triangles")
        vertex_blocks, triangle_blocks, vertex_offset = [], [], 0
        for path, vertices, triangles in meshes:
            vertices, triangles = _checked_mesh_arrays(path, vertices, triangles)
            vertex_blocks.append(vertices)
            triangle_blocks.append(triangles + vertex_offset)
            vertex_offset += len(vertices)
        counts = np.array([len(t) for t in triangle_blocks], dtype=np.int64)
        mesh_offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        faces = None
        if triangle_faces is not None:
            faces = np.concatenate([np.asarray(f, dtype=np.int64).reshape(-1) for f in triangle_faces])
            if len(faces) != mesh_offsets[-1]:
                raise CaptureError(f"{len(faces)} triangle face ids for {mesh_offsets[-1]} triangles",
                                   fix="pass one face id per triangle")
        return cls(
            vertices=np.concatenate(vertex_blocks),
            triangles=np.concatenate(triangle_blocks),
            mesh_of_triangle=np.repeat(np.arange(len(counts), dtype=np.int32), counts),
            mesh_offsets=mesh_offsets,
            mesh_paths=[str(path) for path, _, _ in meshes],
            triangle_faces=faces,
        )

    @classmethod
    def from_capture(cls, capture: Capture) -> SceneMesh:
        """The capture's meshes (``capture.meshes`` order) in world coordinates."""
        meshes = [(m.path, m.points_world, m.triangles) for m in capture.meshes]
        return cls.from_arrays(meshes, triangle_faces=[m.triangle_faces for m in capture.meshes])

    # ------------------------------------------------------------------------------------------
    # sizes and id look-ups
    # ------------------------------------------------------------------------------------------

    @property
    def triangle_count(self) -> int:
        return int(self.mesh_offsets[-1])

    @property
    def mesh_count(self) -> int:
        return len(self.mesh_paths)

    def mesh_index(self, path: str) -> int:
        """Index in ``mesh_paths`` of the mesh at ``path`` (KeyError if absent)."""
        try:
            return self.mesh_paths.index(path)
        except ValueError:
            raise KeyError(path) from None

    def triangle_ids(self, path: str) -> np.ndarray:
        """(t,) int64 global ids of the mesh at ``path``."""
        m = self.mesh_index(path)
        return np.arange(self.mesh_offsets[m], self.mesh_offsets[m + 1], dtype=np.int64)

    def local_triangle(self, triangle: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Global ids (n,) -> (mesh index (n,) int32, triangle index within that mesh (n,) int64)."""
        triangle = np.asarray(triangle, dtype=np.int64)
        mesh = self.mesh_of_triangle[triangle]
        return mesh, triangle - self.mesh_offsets[mesh]

    # ------------------------------------------------------------------------------------------
    # per-triangle geometry (computed once)
    # ------------------------------------------------------------------------------------------

    @cached_property
    def triangle_vertices(self) -> np.ndarray:
        """(T, 3, 3) float64: ``[t, k]`` is vertex k of triangle t."""
        return self.vertices[self.triangles]

    @cached_property
    def _double_area_normals(self) -> np.ndarray:
        """(T, 3) float64 (v1 - v0) x (v2 - v0): direction = normal, length = 2 area."""
        v = self.triangle_vertices
        return np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])

    @cached_property
    def areas(self) -> np.ndarray:
        """(T,) float64 triangle areas, world units squared."""
        return 0.5 * np.linalg.norm(self._double_area_normals, axis=1)

    @cached_property
    def face_normals(self) -> np.ndarray:
        """(T, 3) float64 unit normals (right-handed winding); (0, 0, 0) for degenerate triangles."""
        double_area = 2.0 * self.areas
        valid = double_area > DEGENERATE_DOUBLE_AREA
        normals = np.zeros_like(self._double_area_normals)
        normals[valid] = self._double_area_normals[valid] / double_area[valid, None]
        return normals

    @cached_property
    def centroids(self) -> np.ndarray:
        """(T, 3) float64 triangle centroids (mean of the three vertices)."""
        return self.triangle_vertices.mean(axis=1)

    @cached_property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """((3,), (3,)) float64 axis-aligned bounding box (min, max) of the triangles' vertices."""
        used = self.vertices[np.unique(self.triangles)] if self.triangle_count else self.vertices
        return used.min(axis=0), used.max(axis=0)

    @property
    def center(self) -> np.ndarray:
        """(3,) float64 centre of :attr:`bounds`."""
        low, high = self.bounds
        return 0.5 * (low + high)

    @property
    def scale(self) -> float:
        """Length of the bounding-box diagonal, world units."""
        low, high = self.bounds
        return float(np.linalg.norm(high - low))


def _checked_mesh_arrays(path: str, vertices, triangles) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (v, 3) float64, triangles (t, 3) int64) or CaptureError naming ``path``."""
    vertices = np.asarray(vertices, dtype=np.float64)
    triangles = np.asarray(triangles)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise CaptureError(f"vertices have shape {vertices.shape}, expected (v, 3)", where=str(path),
                           fix="pass world positions as an (v, 3) array")
    if triangles.size == 0:
        triangles = triangles.reshape(0, 3)
    if triangles.ndim != 2 or triangles.shape[1] != 3 or not np.issubdtype(triangles.dtype, np.integer):
        raise CaptureError(f"triangles have shape {triangles.shape} / dtype {triangles.dtype}, expected (t, 3) int",
                           where=str(path), fix="pass vertex indices as an (t, 3) integer array")
    triangles = triangles.astype(np.int64)
    if triangles.size and (triangles.min() < 0 or triangles.max() >= len(vertices)):
        raise CaptureError(f"triangle indices span [{triangles.min()}, {triangles.max()}] but the mesh has "
                           f"{len(vertices)} vertices", where=str(path), fix="re-export the mesh")
    if not np.all(np.isfinite(vertices)):
        raise CaptureError("vertices contain NaN or Inf", where=str(path), fix="re-export the mesh")
    return vertices, triangles


#: Triangles of one mesh whose unit normals agree to this step per component and whose plane
#: offsets agree to PLANE_OFFSET_STEP x the scene's size are one plane (:func:`planes`).
PLANE_NORMAL_STEP = 1e-2
PLANE_OFFSET_STEP = 1e-4


def planes(scene: "SceneMesh") -> np.ndarray:
    """(T,) int: the plane of each triangle, numbered over the scene; two triangles share one when
    they belong to the same mesh and are coplanar (quantised normals and offsets agree), e.g. the
    cross-validation groups of sky_fit.fit_unseen_sky, the corners backprojection.fill_unknown
    interpolates between."""
    normals = scene.face_normals
    offsets = np.einsum("ij,ij->i", normals, scene.centroids) / max(scene.scale, 1e-12)
    keys = np.column_stack([scene.mesh_of_triangle, np.rint(normals / PLANE_NORMAL_STEP),
                            np.rint(offsets / PLANE_OFFSET_STEP)])
    return np.unique(keys, axis=0, return_inverse=True)[1].reshape(-1)


def _row_labels(rows: np.ndarray) -> np.ndarray:
    """(n,) int64 label of each row of integer ``rows`` (n, k): equal rows share one, labels are the
    rows' lexicographic ranks (as ``np.unique(rows, axis=0, return_inverse=True)``; grouped by
    trimesh.grouping.unique_rows, which hashes the rows instead of sorting all of them)."""
    if len(rows) == 0:
        return np.zeros(0, dtype=np.int64)
    first, inverse = trimesh.grouping.unique_rows(rows)
    rank = np.empty(len(first), dtype=np.int64)
    rank[np.lexsort(rows[first].T[::-1])] = np.arange(len(first))
    return rank[inverse]


def welded_corners(scene: SceneMesh) -> np.ndarray:
    """(T, 3) int64 vertex id of each triangle corner, vertices welded by position (a mesh split at
    normal or uv seams still connects there)."""
    scale = max(scene.scale, 1e-12)
    welded = _row_labels(np.round(scene.triangle_vertices.reshape(-1, 3) / (1e-7 * scale)).astype(np.int64))
    return welded.reshape(-1, 3)


def edge_neighbours(scene: SceneMesh) -> tuple[np.ndarray, np.ndarray]:
    """(pairs,) triangle ids ``first``, ``second`` sharing an edge in the same mesh (welded vertices:
    backprojection.fill_unknown's neighbours, patches.estimation_patches' adjacency). Every two
    consecutive triangles around an edge are a pair, so a non-manifold edge (3+ triangles) still
    connects them all (trimesh's face_adjacency keeps only edges of exactly two faces)."""
    corners = welded_corners(scene)
    edges = np.sort(np.stack([corners[:, [0, 1]], corners[:, [1, 2]], corners[:, [2, 0]]], axis=1), axis=2)
    keys = np.column_stack([np.repeat(scene.mesh_of_triangle, 3), edges.reshape(-1, 2)])
    group = _row_labels(keys.astype(np.int64))
    order = np.argsort(group, kind="stable")
    triangle = np.repeat(np.arange(scene.triangle_count), 3)[order]
    same = group[order][1:] == group[order][:-1]  # consecutive entries of one edge (2 on a manifold edge)
    first, second = triangle[:-1][same], triangle[1:][same]
    distinct = first != second
    return first[distinct], second[distinct]
