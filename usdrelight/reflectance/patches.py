"""Estimation patches: a scan's small triangles grouped at the photographs' pixel footprint.

The paper's section 5 estimates one albedo per triangle, from the triangle's mean radiance in a
view. That assumes each triangle covers many pixels: a LiDAR or photogrammetry mesh has
triangles far below a pixel, and none of them alone has enough pixels to be estimated (what a
surface yields would depend on how it was tessellated). A *patch* is the unit of estimation
instead: the reverse of section 5.1's refinement, which still splits large triangles.

* A triangle a view can expect at least ``min_pixels`` pixels of (its area over the pixel
  footprint of the view that frames it at the finest scale, :func:`pixel_footprint_areas`) is its
  own patch: a modelled set's large faces are estimated exactly as before.
* Smaller triangles are grouped: connected across shared edges of one mesh (vertices welded by
  position, scene_mesh.edge_neighbours), in
  the same group (a material cluster), with normals within :data:`MAX_NORMAL_ANGLE_DEGREES`, and in
  the same cell of a grid whose cell side is the smallest power of two (times the finest cell)
  that holds ``PATCH_PIXEL_FACTOR · min_pixels`` pixels of the triangle's footprint face-on.
  Cells split a surface at the footprint's scale whatever its triangles; a fragment a cell's
  border leaves with fewer than ``min_pixels`` expected pixels joins its best-covered admissible
  neighbour (framed into framed).
* Triangles no view frames are grouped alike at the coarsest footprint of their group's framed
  triangles: no view estimates them, but the renders and the relight stage's sky fit take them
  patch by patch, so a scan's unframed millions do not become millions of units.

Everything is vectorised over triangles (numpy and scipy.sparse.csgraph): no per-triangle
Python objects, so millions of triangles are grouped in seconds. Radiance similarity is not a
grouping criterion: a patch is a few pixels across, below the scale at which section 5.1's
variance test can tell lighting from noise; a patch that straddles a sun patch's edge is found by
the same explained-light test as a triangle (usdrelight/stages/materials/).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from usdrelight.scene.scene_mesh import SceneMesh, edge_neighbours
from usdrelight.optics.camera import project_points

#: A patch of small triangles aims at this many times ``min_pixels`` pixels (its grid cell holds
#: 1-4 times that face-on): enough that border fragments rarely fall below ``min_pixels``, small
#: enough that a patch stays a few pixels across (well inside one surface's lighting).
PATCH_PIXEL_FACTOR = 2  # a priori, not tuned; checked on 2 captures only, not across the family
#: Adjacent small triangles whose normals differ by more than this are not grouped: a box's edge
#: or a wall's corner separates patches, a scan's noise (a few degrees) does not.
MAX_NORMAL_ANGLE_DEGREES = 30.0  # not tuned: backprojection.CREASE_DEGREES, the crease the radiance stage uses
#: Cosine of the incidence below which the footprint stops growing (a grazing triangle's pixels are
#: few; the bound keeps the footprint finite exactly edge-on).
MIN_FOOTPRINT_COSINE = 1e-3  # a numerical guard, not tuned (edge-on only)


@dataclass(frozen=True)
class Patches:
    """A partition of the scene's triangles into estimation units.

    of_triangle : (T,) int64 patch of every triangle (patches numbered 0 .. count - 1)
    representative : (P,) int64 the member triangle nearest the patch's area-weighted centroid:
        its centroid and normal are where the patch's irradiance is gathered (eq. 2)
    areas : (P,) float64 total area (scene units²); expected_pixels : (P,) pixels the finest view
        can expect of the patch (0 where no view frames it)
    """

    of_triangle: np.ndarray
    representative: np.ndarray
    areas: np.ndarray
    expected_pixels: np.ndarray

    @property
    def count(self) -> int:
        return int(len(self.representative))

    @property
    def is_identity(self) -> bool:
        """Every triangle is its own patch, in order (a modelled set of large faces)."""
        return self.count == len(self.of_triangle) and bool(np.all(self.of_triangle == np.arange(self.count)))

    def expand(self, values: np.ndarray) -> np.ndarray:
        """Per-patch (P, ...) values -> per-triangle (T, ...), each triangle its patch's value."""
        return np.asarray(values)[self.of_triangle]

    def of(self, triangles: np.ndarray) -> np.ndarray:
        """The patches (sorted, unique) that the given triangles belong to."""
        return np.unique(self.of_triangle[np.asarray(triangles, dtype=np.int64)])

    def triangles_of(self, patches: np.ndarray) -> np.ndarray:
        """(n,) the triangles of the given patches, ascending."""
        member = np.zeros(self.count, dtype=bool)
        member[np.asarray(patches, dtype=np.int64)] = True
        return np.flatnonzero(member[self.of_triangle])

    @classmethod
    def identity(cls, scene: SceneMesh) -> Patches:
        count = scene.triangle_count
        ids = np.arange(count, dtype=np.int64)
        return cls(ids, ids.copy(), scene.areas.astype(np.float64), np.zeros(count))


def pixel_footprint_areas(scene: SceneMesh, cameras) -> np.ndarray:
    """(T,) area (scene units²) one pixel covers on each triangle, in the view that frames its
    centroid with the smallest footprint; inf where no view frames it (occlusion is not tested:
    the footprint sets the patches' scale, the views' pixels then decide what is seen).

    A pixel of a pinhole camera with focal lengths (f_x, f_y) pixels covers d² / (f_x f_y cos θ) of
    a surface at distance d seen at incidence θ.
    cameras : iterable of (intrinsics, camera_rotation (3, 3), camera_center (3,))
    """
    best = np.full(scene.triangle_count, np.inf)
    centroids, normals = scene.centroids, scene.face_normals
    for intrinsics, rotation, center in cameras:
        pixels, in_front = project_points(centroids, intrinsics, rotation, center)
        inside = in_front & (pixels[:, 0] >= 0) & (pixels[:, 0] <= intrinsics.width) & (pixels[:, 1] >= 0) & (
            pixels[:, 1] <= intrinsics.height)
        offset = np.asarray(center, dtype=np.float64)[None] - centroids
        distance = np.linalg.norm(offset, axis=1)
        cosine = np.abs(np.einsum("ij,ij->i", normals, offset)) / np.maximum(distance, 1e-300)
        fx, fy = intrinsics.pixel_focal
        area = distance**2 / (fx * fy * np.maximum(cosine, MIN_FOOTPRINT_COSINE))
        best = np.where(inside, np.minimum(best, area), best)
    return best


def estimation_patches(scene: SceneMesh, group: np.ndarray, footprint_area: np.ndarray, min_pixels: int) -> Patches:
    """Group the scene's small triangles into patches (module docstring).

    group : (T,) int64 grouping key (a material cluster's index); -1: the triangle is never grouped
        (neutral surfaces: its own patch)
    footprint_area : (T,) pixel footprint (:func:`pixel_footprint_areas`; inf: no view frames it)
    min_pixels : the pixels a unit needs to be estimated (materials ``min_pixels``)
    returns : :class:`Patches`; the identity when no triangle is small
    """
    group = np.asarray(group, dtype=np.int64)
    footprint_area = np.asarray(footprint_area, dtype=np.float64)
    areas = scene.areas.astype(np.float64)
    framed = np.isfinite(footprint_area) & (footprint_area > 0)
    expected = np.where(framed, areas / np.where(framed, footprint_area, 1.0), 0.0)
    # unframed triangles: the coarsest footprint of their group's framed ones (of any, if none)
    coarsest = float(footprint_area[framed].max()) if framed.any() else np.inf
    grouped = group >= 0
    by_group = np.full(int(group.max()) + 1 if grouped.any() else 0, -np.inf)
    np.maximum.at(by_group, group[grouped & framed], footprint_area[grouped & framed])
    by_group[~np.isfinite(by_group)] = coarsest
    footprint_area = np.where(framed | ~grouped, footprint_area, by_group[np.maximum(group, 0)])
    reachable = np.isfinite(footprint_area) & (footprint_area > 0)
    small = grouped & reachable & (areas < min_pixels * np.where(reachable, footprint_area, 1.0))
    if not small.any():
        patches = Patches.identity(scene)
        return Patches(patches.of_triangle, patches.representative, patches.areas, expected)
    target = PATCH_PIXEL_FACTOR * float(min_pixels)
    side = np.sqrt(target * np.where(small, footprint_area, np.nan))
    finest = float(np.nanmin(side))
    level = np.zeros(scene.triangle_count, dtype=np.int64)
    level[small] = np.maximum(np.ceil(np.log2(side[small] / finest) - 1e-9), 0).astype(np.int64)
    cell_size = finest * 2.0 ** level
    cell = np.floor(scene.centroids / cell_size[:, None]).astype(np.int64)
    _, cell_id = np.unique(np.column_stack([framed, level, cell]), axis=0, return_inverse=True)
    cell_id = cell_id.reshape(-1)

    a, b = edge_neighbours(scene)
    normals = scene.face_normals
    admissible = (small[a] & small[b] & (group[a] == group[b])
                  & (np.einsum("ij,ij->i", normals[a], normals[b]) >= np.cos(np.radians(MAX_NORMAL_ANGLE_DEGREES))))
    joined = admissible & (cell_id[a] == cell_id[b])
    label = _components(scene.triangle_count, a[joined], b[joined])

    # fragments (a cell border cut them below min_pixels) join their best-covered admissible neighbour
    component_pixels = np.bincount(label, expected, label.max() + 1)
    across = admissible & (label[a] != label[b])
    la, lb = label[a[across]], label[b[across]]
    source = np.concatenate([la, lb])
    neighbour = np.concatenate([lb, la])
    # (framed fragments into framed neighbours: an unframed cell has no pixels to gain, and merged
    # into a framed patch it would move that patch's representative point off what the view shows)
    fragment = (component_pixels[source] > 0) & (component_pixels[source] < min_pixels) & (
        component_pixels[neighbour] > 0)
    source, neighbour = source[fragment], neighbour[fragment]
    if source.size:
        order = np.lexsort((-component_pixels[neighbour], source))
        source, neighbour = source[order], neighbour[order]
        first = np.concatenate([[True], source[1:] != source[:-1]])
        merged = _components(len(component_pixels), source[first], neighbour[first])
        label = merged[label]
    label = _renumbered(label)
    return _summarise(scene, label, expected)


def _components(count: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    graph = coo_matrix((np.ones(len(a), dtype=np.int8), (a, b)), shape=(count, count)).tocsr()
    return connected_components(graph, directed=False)[1].astype(np.int64)


def _renumbered(label: np.ndarray) -> np.ndarray:
    """Labels numbered by their first triangle, so patches follow the triangles' order."""
    _, first = np.unique(label, return_index=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    _, inverse = np.unique(label, return_inverse=True)
    return rank[inverse.reshape(-1)].astype(np.int64)


def _summarise(scene: SceneMesh, label: np.ndarray, expected: np.ndarray) -> Patches:
    count = int(label.max()) + 1
    areas = scene.areas.astype(np.float64)
    total = np.bincount(label, areas, count)
    centroid = np.stack([np.bincount(label, areas * scene.centroids[:, c], count) for c in range(3)], axis=1)
    centroid /= np.maximum(total, 1e-300)[:, None]
    distance = np.linalg.norm(scene.centroids - centroid[label], axis=1)
    order = np.lexsort((distance, label))  # per patch, its nearest triangle first
    starts = np.concatenate([[True], label[order][1:] != label[order][:-1]])
    representative = np.empty(count, dtype=np.int64)
    representative[label[order][starts]] = order[starts]
    return Patches(label, representative, total, np.bincount(label, expected, count))
