"""A capture's meshes re-tessellated like a scan: the same surfaces in many small triangles.

Real sets reach a pipeline as LiDAR or photogrammetry meshes of millions of small, irregular
triangles. :func:`subdivide` splits every triangle of a mesh into 4^k by midpoint subdivision
(``k`` levels), welded (an edge shared by two triangles gets one midpoint, so a closed mesh stays
closed), and moves the vertices inside each original triangle within its plane by a seeded
jitter, so the triangles are irregular. The surface is exactly the modelled one: photographs and
probes rendered from the modelled room are the photographs of the tessellated one.

Numbering: the children of a mesh's triangle ``t`` are its triangles ``t * 4^k`` to
``(t + 1) * 4^k - 1``, and since every triangle of every mesh is split alike, the same holds for
the global triangle id (usdrelight/scene/scene_mesh.py): a tessellated capture's triangle ``g``
lies in the modelled triangle ``g // 4^k`` of truth.json (:func:`modelled_triangle`).
"""

from __future__ import annotations

import os

import numpy as np

#: Jitter of the vertices inside an original triangle, as a fraction of the shortest edge of the
#: subdivided triangles around them: at most 0.15 keeps every triangle's orientation (a sub-triangle's
#: altitudes are at least ~0.4 of its shortest edge on the room's right-angled faces) and makes the
#: triangles visibly irregular.
JITTER = 0.15  # a generator's geometric bound (orientation kept), not a pipeline constant


def subdivide(vertices: np.ndarray, triangles: np.ndarray, levels: int, *, seed: int = 0,
              jitter: float = JITTER) -> tuple[np.ndarray, np.ndarray]:
    """Split every triangle into 4^``levels`` (midpoint subdivision, children in parent order).

    vertices : (V, 3) float; triangles : (T, 3) int
    levels : 0 returns the mesh unchanged
    jitter : in-plane displacement of the new vertices strictly inside an original triangle, in
        units of the shortest subdivided edge (uniform in a disc of that radius; 0: regular)
    returns vertices (V', 3) float64 (the originals first, unchanged), triangles (T·4^levels, 3) int64
    """
    points = [np.asarray(vertices, dtype=np.float64)]
    tris = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    count = len(points[0])
    original = np.arange(len(tris))  # original triangle of each current triangle
    boundary = np.ones((len(tris), 3), dtype=bool)  # edge (i, i+1) lies on an original edge
    interior_vertex = np.zeros(count, dtype=np.int64) - 1  # original triangle a new vertex is inside
    for _ in range(int(levels)):
        every = np.concatenate(points)
        edges = np.stack([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]], axis=1)  # (T, 3, 2)
        keys = np.sort(edges.reshape(-1, 2), axis=1)
        unique, inverse = np.unique(keys, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1, 3)
        midpoints = 0.5 * (every[unique[:, 0]] + every[unique[:, 1]])
        mid = count + inverse  # (T, 3): midpoint of edges ab, bc, ca
        # a midpoint is inside an original triangle when its edge is not on an original edge
        inside = np.full(len(unique), -1, dtype=np.int64)
        inside[inverse[~boundary]] = np.broadcast_to(original[:, None], boundary.shape)[~boundary]
        interior_vertex = np.concatenate([interior_vertex, inside])
        points.append(midpoints)
        count += len(unique)
        a, b, c = tris.T
        ab, bc, ca = mid.T
        tris = np.stack([np.stack([a, ab, ca], 1), np.stack([ab, b, bc], 1), np.stack([ca, bc, c], 1),
                         np.stack([ab, bc, ca], 1)], axis=1).reshape(-1, 3)
        f_ab, f_bc, f_ca = boundary.T
        interior = np.zeros_like(f_ab)
        boundary = np.stack([np.stack([f_ab, interior, f_ca], 1), np.stack([f_ab, f_bc, interior], 1),
                             np.stack([interior, f_bc, f_ca], 1), np.stack([interior, interior, interior], 1)],
                            axis=1).reshape(-1, 3)
        original = np.repeat(original, 4)
    every = np.concatenate(points)
    moving = np.flatnonzero(interior_vertex >= 0)
    if jitter > 0 and moving.size:
        rng = np.random.default_rng(seed)
        corners = every[np.asarray(triangles, dtype=np.int64).reshape(-1, 3)]
        normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        edge = np.linalg.norm(every[tris] - every[np.roll(tris, 1, axis=1)], axis=2).min()
        offset = rng.normal(size=(moving.size, 3))
        plane = normal[interior_vertex[moving]]
        offset -= np.sum(offset * plane, axis=1, keepdims=True) * plane
        offset /= np.maximum(np.linalg.norm(offset, axis=1, keepdims=True), 1e-300)
        radius = jitter * edge * np.sqrt(rng.uniform(size=(moving.size, 1)))
        every = every.copy()
        every[moving] += radius * offset
    return every, tris


def modelled_triangle(triangle: np.ndarray, levels: int) -> np.ndarray:
    """Global ids of a capture tessellated by :func:`tessellate_geometry_layer` -> the modelled
    triangle of truth.json each lies in (negative ids, no triangle, stay as they are)."""
    triangle = np.asarray(triangle)
    return np.where(triangle >= 0, triangle // (4 ** int(levels)), triangle)


def tessellate_geometry_layer(path, levels: int, *, seed: int = 0, jitter: float = JITTER) -> int:
    """Re-tessellate every Mesh of the geometry layer at ``path`` in place (:func:`subdivide`; the
    meshes must be all triangles, as the sample's are); returns the triangle count written."""
    from pxr import Usd, UsdGeom, Vt

    stage = Usd.Stage.Open(os.fspath(path))
    total = 0
    for index, prim in enumerate(p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)):
        mesh = UsdGeom.Mesh(prim)
        counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get())
        if np.any(counts != 3):
            raise ValueError(f"{prim.GetPath()}: tessellation needs a triangle mesh")
        vertices = np.asarray(mesh.GetPointsAttr().Get(), dtype=np.float64)
        triangles = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(), dtype=np.int64).reshape(-1, 3)
        points, tris = subdivide(vertices, triangles, levels, seed=seed * 7919 + index, jitter=jitter)
        points = points.astype(np.float32)
        mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(points))
        mesh.GetFaceVertexCountsAttr().Set(Vt.IntArray.FromNumpy(np.full(len(tris), 3, dtype=np.int32)))
        mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(tris.astype(np.int32).ravel()))
        mesh.GetExtentAttr().Set(Vt.Vec3fArray.FromNumpy(np.stack([points.min(0), points.max(0)])))
        total += len(tris)
    stage.GetRootLayer().Save()
    return total
