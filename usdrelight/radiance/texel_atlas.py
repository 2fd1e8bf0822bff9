"""Per-triangle texture atlases (pure numpy): where back-projected radiance lives on the geometry.

Each triangle t gets a square cell of k_t x k_t texels. Its corners map to the cell as
v0 -> (0, 0), v1 -> (k, 0), v2 -> (0, k) (inset by half a texel so bilinear lookups stay inside);
the texels whose centres fall in the lower-left half (u + v <= 1) sample the triangle, the others
copy their mirror texel so that filtering at the diagonal never mixes in another cell. Cells are
packed in shelves, one size per shelf, largest first. The atlas's v axis points down the image
(row 0 = v = 1 in USD's
st convention, which the UVs below account for).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Bounds of the cell size in texels per side.
MIN_CELL_TEXELS = 2
MAX_CELL_TEXELS = 32


@dataclass
class AtlasLayout:
    """Where each triangle's cell lies in a texel atlas, and what each texel samples (:func:`pack`)."""

    width: int
    height: int
    cell_origin: np.ndarray  # (T, 2) int64 texel (x, y) of each triangle's cell
    cell_size: np.ndarray  # (T,) int64 k_t
    texel_triangle: np.ndarray  # (height, width) int64, -1 outside every cell
    texel_barycentric: np.ndarray  # (height, width, 2) float64 (u, v) of the sampled point
    texel_mirrored: np.ndarray  # (height, width) bool: upper-half texel (copies its mirror)

    def corner_uvs(self) -> np.ndarray:
        """(T, 3, 2) float32 USD st of each triangle's corners (v up, origin at the bottom-left)."""
        k = self.cell_size.astype(np.float64)
        x0, y0 = self.cell_origin[:, 0].astype(np.float64), self.cell_origin[:, 1].astype(np.float64)
        inset = 0.5
        corners_x = np.stack([x0 + inset, x0 + k - inset, x0 + inset], axis=1)
        corners_y = np.stack([y0 + inset, y0 + inset, y0 + k - inset], axis=1)
        return np.stack([corners_x / self.width, 1.0 - corners_y / self.height], axis=2).astype(np.float32)


def cell_sizes(triangle_edge_lengths: np.ndarray, texel_world_size: np.ndarray) -> np.ndarray:
    """k_t = the longest edge measured in texels, clamped to [MIN, MAX]."""
    longest = np.max(triangle_edge_lengths, axis=1)
    k = np.ceil(longest / np.maximum(texel_world_size, 1e-12)).astype(np.int64)
    return np.clip(k, MIN_CELL_TEXELS, MAX_CELL_TEXELS)


def pack(cell_size: np.ndarray, *, max_width: int = 4096) -> AtlasLayout:
    """Shelf-pack square cells and tabulate every texel's triangle and barycentrics.

    Cells of one size k fill shelves of height k, ``width // k`` cells per shelf, largest sizes
    first: positions follow arithmetically from a cell's rank within its size (no per-cell loop).
    """
    count = cell_size.size
    cell_size = np.asarray(cell_size, dtype=np.int64)
    total_area = int(np.sum(cell_size ** 2))
    width = int(min(max_width, max(64, 2 ** int(np.ceil(np.log2(np.sqrt(total_area * 1.15) + 1))))))
    width = max(width, int(cell_size.max(initial=1)))
    origin = np.zeros((count, 2), dtype=np.int64)
    y = 0
    for k in np.unique(cell_size)[::-1]:  # <= MAX_CELL_TEXELS distinct sizes
        members = np.flatnonzero(cell_size == k)
        per_shelf = width // k
        rank = np.arange(members.size)
        origin[members, 0] = (rank % per_shelf) * k
        origin[members, 1] = y + (rank // per_shelf) * k
        y += int(np.ceil(members.size / per_shelf)) * k
    height = max(8, int(np.ceil(y / 8) * 8))
    texel_triangle, barycentric, mirrored = _tabulate(origin, cell_size, width, height)
    return AtlasLayout(width, height, origin, cell_size, texel_triangle, barycentric, mirrored)


def _tabulate(origin: np.ndarray, cell_size: np.ndarray, width: int, height: int):
    texel_triangle = np.full((height, width), -1, dtype=np.int64)
    barycentric = np.zeros((height, width, 2), dtype=np.float64)
    mirrored = np.zeros((height, width), dtype=bool)
    for k in np.unique(cell_size):  # one vectorized pass per distinct cell size (<= 31 passes)
        triangles = np.flatnonzero(cell_size == k)
        i, j = np.meshgrid(np.arange(k), np.arange(k), indexing="xy")  # i: x, j: y within the cell
        # texel centre in cell coordinates, mapped to barycentrics with the half-texel inset
        u = (i + 0.5 - 0.5) / max(k - 1, 1)
        v = (j + 0.5 - 0.5) / max(k - 1, 1)
        upper = u + v > 1.0 + 1e-9
        u_sample = np.where(upper, 1.0 - v, u)  # mirror across the diagonal
        v_sample = np.where(upper, 1.0 - u, v)
        xs = origin[triangles, 0][:, None, None] + i[None]
        ys = origin[triangles, 1][:, None, None] + j[None]
        texel_triangle[ys, xs] = triangles[:, None, None]
        barycentric[ys, xs, 0] = u_sample[None]
        barycentric[ys, xs, 1] = v_sample[None]
        mirrored[ys, xs] = upper[None]
    return texel_triangle, barycentric, mirrored
