"""Adaptive refinement of a triangle mesh by a radiance-variance and an area constraint (pure numpy).

Paper section 5.1: "the original triangles are further triangulated based on a variance and area
constraint with the objective to subdivide the scene such that the radiance over a triangle is
homogeneous". :func:`refine` splits triangles, level by level, until every triangle has

* area A_t ≤ ``max_area``, and
* relative radiance variation cv_t = σ_t / μ_t ≤ ``max_variation``, where μ_t and σ_t² are the mean
  and the variance of the samples (the input-view pixels) that land on the triangle -- with the
  photograph's pixel noise taken out when it is given: σ_t² = max(s_t² − σ_n,t², 0). Noise (a
  sensor's, or a path tracer's) adds σ_n² to every triangle's variance whatever its size, so no
  split can reduce it; only the variance of the scene radiance tells where a triangle is not
  homogeneous (:func:`pixel_noise_variance` estimates σ_n² from adjacent pixels).

A triangle is split for its variation only while it holds at least ``2 · min_samples`` samples
(each bisection child then expects ``min_samples``): below that the variance cannot be measured.
This is a hard limit of the data -- a triangle cannot be made homogeneous below the photograph's
pixel footprint, and a variation that remains at that size (a texture, a shadow edge) is the
paper's *patterned* case. ``max_depth`` bounds the number of levels.

**Scheme: conforming longest-edge bisection** (Rivara). Each level marks the triangles that break a
constraint and splits their longest edge at its midpoint; a triangle that shares a split edge must
then also split (closure: its own longest edge first, until the set of split edges is stable). A
triangle with split edges is cut into 2, 3 or 4 children: bisected at the midpoint m of its longest
edge (c0, c1), then the half that holds another split edge bisected again at that edge's midpoint.
Why this scheme and not the 1 → 4 midpoint split:

* *Crack-free*: splits are decided per edge and every triangle on a split edge uses its midpoint,
  so the output has no T-junctions (a T-junction leaves a hairline crack in a ray tracer such as
  Embree or Mitsuba: rays that pass between the edge and the hanging vertex hit what is behind).
* *Shape*: longest-edge bisection keeps every angle ≥ half the smallest angle of the input
  (Rosenberg and Stenger 1975); a closure of 1 → 4 splits needs "green" triangles with bad angles
  that must be undone before the next level.
* *Adaptive*: a marked triangle halves (not quarters) per level, so the area and the pixel count
  reach their bounds with less overshoot and fewer triangles.

Every output triangle lies in one input triangle (``parent``) and has the winding of its parent;
its corners are convex combinations of the parent's corners (``corner_barycentric``, dyadic
weights: exact in floating point), so uniform (per-face) data carries over exactly and vertex or
face-varying data interpolates linearly (:meth:`Refinement.expand_uniform`,
:meth:`Refinement.interpolate_vertex`, :meth:`Refinement.interpolate_corners`). The input vertices
keep their indices; each split edge adds one vertex (its midpoint). The areas of a triangle's
children sum to its area.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: A triangle is split for its radiance variation only if it holds at least this many times
#: ``min_samples``: its bisection children then expect ``min_samples`` each.
SPLIT_SAMPLE_FACTOR = 2
#: Edge lengths within this relative tolerance count as equal when picking the longest edge (ties
#: go to the edge with the smaller id, so the choice does not depend on rounding).
LENGTH_TIE_RTOL = 1e-9
#: Children of a split triangle, in output order: (slot name, corners in the rotated frame where
#: (c0, c1) is the longest edge; m, p, q are the midpoints of (c0, c1), (c1, c2), (c2, c0)).
_CHILDREN = (("T1", ("c0", "m", "c2")), ("T1a", ("c0", "m", "q")), ("T1b", ("q", "m", "c2")),
             ("T2", ("m", "c1", "c2")), ("T2a", ("m", "c1", "p")), ("T2b", ("m", "p", "c2")))


@dataclass
class Refinement:
    """A refined mesh and where each of its elements comes from.

    vertices : (V', 3) float64; the input vertices first (same indices), then one per split edge
    triangles : (F', 3) int64, same winding as their parent; grouped by parent, parents in order
    parent : (F',) int64 input triangle each output triangle lies in
    corner_barycentric : (F', 3, 3) float64; ``[f, c]`` = weights of the parent's corners
        (in the parent's corner order) at corner c of f; rows sum to 1
    vertex_sources : (V', 3) int64 input vertices each output vertex is a combination of ...
    vertex_weights : (V', 3) float64 ... with these weights (input vertices: themselves, (1, 0, 0))
    sample_face : (m,) int64 output triangle each sample lies in (-1: dropped, non-finite)
    sample_count : (F',) int64 samples per output triangle
    variation : (F',) float64 relative variation cv of the samples (:func:`radiance_variation`)
    depth : (F',) int64 number of bisections between each output triangle and its parent
    levels : number of levels that split something
    input_vertex_count : V, the input vertices are ``vertices[:V]``
    """

    vertices: np.ndarray
    triangles: np.ndarray
    parent: np.ndarray
    corner_barycentric: np.ndarray
    vertex_sources: np.ndarray
    vertex_weights: np.ndarray
    sample_face: np.ndarray
    sample_count: np.ndarray
    variation: np.ndarray
    depth: np.ndarray
    levels: int
    input_vertex_count: int

    @property
    def face_count(self) -> int:
        return len(self.triangles)

    def areas(self) -> np.ndarray:
        """(F',) float64 output triangle areas."""
        return triangle_areas(self.vertices[self.triangles])

    def expand_uniform(self, values: np.ndarray) -> np.ndarray:
        """Per-face data of the input (n, ...) -> of the output (F', ...): each child takes its
        parent's value (exact)."""
        return np.asarray(values)[self.parent]

    def interpolate_vertex(self, values: np.ndarray, nearest: bool = False) -> np.ndarray:
        """Per-vertex data of the input (V, ...) -> of the output (V', ...): linear interpolation
        Σ_k w_k values[source_k] (exact for data linear over each input triangle). ``nearest``:
        the value of the source with the largest weight (for data that does not interpolate:
        integers, tokens, booleans)."""
        values = np.asarray(values)
        if nearest:
            strongest = np.argmax(self.vertex_weights, axis=1)
            return values[self.vertex_sources[np.arange(len(self.vertex_sources)), strongest]]
        flat = values.reshape(len(values), -1)[self.vertex_sources]  # (V', 3, k)
        return np.einsum("vs,vsk->vk", self.vertex_weights, flat).reshape((len(flat),) + values.shape[1:])

    def interpolate_corners(self, values: np.ndarray, nearest: bool = False) -> np.ndarray:
        """Per-corner data of the input triangles (n, 3, ...) -> of the output (F', 3, ...): each
        corner interpolates its parent's three corner values (face-varying data: discontinuities
        across input edges are kept). ``nearest`` as in :meth:`interpolate_vertex`."""
        values = np.asarray(values)[self.parent]  # (F', 3, ...)
        if nearest:
            corner = np.argmax(self.corner_barycentric, axis=2)  # (F', 3)
            return values[np.arange(len(values))[:, None], corner]
        flat = values.reshape(len(values), 3, -1)
        return np.einsum("fck,fkd->fcd", self.corner_barycentric, flat).reshape(values.shape)


def triangle_areas(triangle_vertices: np.ndarray) -> np.ndarray:
    """(n,) float64 areas ½ |(v1 − v0) × (v2 − v0)| of (n, 3, 3) triangles."""
    v = np.asarray(triangle_vertices, dtype=np.float64)
    return 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)


def radiance_variation(face: np.ndarray, value: np.ndarray, face_count: int,
                       noise_variance: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Samples per face (F,) int64 and their relative variation cv = σ / μ (F,) float64.

    face : (m,) int64 face of each sample; value : (m,) float64 (e.g. luminance)
    noise_variance : optional (m,) float64 per-sample noise variance σ_n² (NaN: unknown); then
        σ² = max(s² − mean(σ_n²), 0) with s² the samples' variance, else σ² = s²
    cv is +inf where μ ≤ 0 (no radiance measured: an unseen or black face)
    """
    face = np.asarray(face, dtype=np.int64)
    value = np.asarray(value, dtype=np.float64)
    count = np.bincount(face, minlength=face_count)
    safe = np.maximum(count, 1)
    mean = np.bincount(face, value, face_count) / safe
    variance = np.maximum(np.bincount(face, value**2, face_count) / safe - mean**2, 0.0)
    if noise_variance is not None:
        noise_variance = np.asarray(noise_variance, dtype=np.float64)
        known = np.isfinite(noise_variance)
        noise_count = np.maximum(np.bincount(face[known], minlength=face_count), 1)
        variance = np.maximum(variance - np.bincount(face[known], noise_variance[known], face_count) / noise_count, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        variation = np.where(mean > 0, np.sqrt(variance) / np.maximum(mean, 1e-300), np.inf)
    return count, variation


def pixel_noise_variance(value: np.ndarray, label: np.ndarray) -> np.ndarray:
    """(h, w) float64 per-pixel noise variance σ_n² of an image, NaN where it cannot be estimated.

    von Neumann's estimator: σ_n² ≈ ½ (x_i − x_j)² for adjacent pixels i, j (right and down
    neighbours, averaged) that see the same face (``label`` (h, w) int, < 0: nothing); smooth
    radiance contributes only its squared gradient per pixel, independent noise 2 σ_n².
    value : (h, w) float (e.g. luminance)
    """
    value = np.asarray(value, dtype=np.float64)
    label = np.asarray(label)
    total = np.zeros(value.shape)
    pairs = np.zeros(value.shape)
    for axis in (0, 1):
        here = [slice(None), slice(None)]
        there = [slice(None), slice(None)]
        here[axis], there[axis] = slice(None, -1), slice(1, None)
        here, there = tuple(here), tuple(there)
        same = (label[here] == label[there]) & (label[here] >= 0)
        half_square = np.where(same, 0.5 * (value[here] - value[there]) ** 2, 0.0)
        for part in (here, there):  # the pair informs both pixels
            total[part] += half_square
            pairs[part] += same
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(pairs > 0, total / np.maximum(pairs, 1), np.nan)


def refine(vertices: np.ndarray, triangles: np.ndarray, *, max_area: float = np.inf,
           max_variation: float = np.inf, sample_triangle: np.ndarray | None = None,
           sample_barycentric: np.ndarray | None = None, sample_value: np.ndarray | None = None,
           sample_noise: np.ndarray | None = None, min_samples: int = 16, max_depth: int = 3) -> Refinement:
    """Split triangles until area ≤ ``max_area`` and radiance variation ≤ ``max_variation``.

    vertices : (V, 3) float; triangles : (n, 3) int indices (shared vertices make shared edges:
        conformity is kept across them)
    max_area : area bound, units of ``vertices`` squared (inf: none)
    max_variation : bound on the relative variation cv (see the module docstring; inf: none)
    sample_triangle : (m,) int input triangle of each sample (e.g. the pixel hits of a photo)
    sample_barycentric : (m, 2) float (u, v): the sample lies at (1 − u − v) v0 + u v1 + v v2
    sample_value : (m,) float radiance statistic (e.g. luminance); samples with a non-finite
        value or barycentric are dropped
    sample_noise : optional (m,) float noise variance of each sample (:func:`pixel_noise_variance`)
    min_samples : samples a child must expect for a split by variation (see SPLIT_SAMPLE_FACTOR)
    max_depth : levels at most (a triangle is cut at most twice per level: ≤ 4^max_depth children)
    Raises ValueError for bad bounds or inconsistent arrays.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    if not (max_area > 0) or not (max_variation >= 0) or int(max_depth) < 0 or int(min_samples) < 1:
        raise ValueError(f"refine: need max_area > 0, max_variation >= 0, max_depth >= 0 and min_samples >= 1 "
                         f"(got {max_area}, {max_variation}, {max_depth}, {min_samples})")
    if triangles.size and (triangles.min() < 0 or triangles.max() >= len(vertices)):
        raise ValueError(f"refine: triangle indices outside [0, {len(vertices)})")
    n = len(triangles)
    samples = _Samples.of(n, sample_triangle, sample_barycentric, sample_value, sample_noise)

    tris = triangles.copy()
    parent = np.arange(n, dtype=np.int64)
    corner_bary = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    depth = np.zeros(n, dtype=np.int64)
    verts = [vertices]
    vertex_sources = [np.repeat(np.arange(len(vertices), dtype=np.int64)[:, None], 3, axis=1)]
    vertex_weights = [np.broadcast_to([1.0, 0.0, 0.0], (len(vertices), 3))]
    vertex_count = len(vertices)
    levels = 0
    for _ in range(int(max_depth)):
        points = np.concatenate(verts) if len(verts) > 1 else verts[0]
        count, variation = samples.statistics(len(tris))
        marked = triangle_areas(points[tris]) > max_area
        if np.isfinite(max_variation):
            measurable = count >= SPLIT_SAMPLE_FACTOR * int(min_samples)
            marked |= measurable & np.isfinite(variation) & (variation > max_variation)
        if not marked.any():
            break
        levels += 1
        edge_id, edge_ends = _edges(tris)
        longest = _longest_edges(points, tris, edge_id)
        split_edge = _closure(edge_id, longest, marked)
        # one new vertex per split edge, its midpoint; its origin from one triangle that has it
        split_ids = np.flatnonzero(split_edge)
        midpoint = np.full(len(split_edge), -1, dtype=np.int64)
        midpoint[split_ids] = vertex_count + np.arange(split_ids.size)
        ends = edge_ends[split_ids]
        verts.append(0.5 * (points[ends[:, 0]] + points[ends[:, 1]]))
        occurrence = np.flatnonzero(split_edge[edge_id.ravel()])
        _, first = np.unique(edge_id.ravel()[occurrence], return_index=True)
        face, k = np.divmod(occurrence[first], 3)
        weights = 0.5 * (corner_bary[face, k] + corner_bary[face, (k + 1) % 3])  # in the parent's corners
        vertex_sources.append(triangles[parent[face]])
        vertex_weights.append(weights)
        vertex_count += split_ids.size
        tris, parent, corner_bary, depth, samples = _split(tris, parent, corner_bary, depth, samples,
                                                           midpoint[edge_id], longest)
    points = np.concatenate(verts) if len(verts) > 1 else verts[0]
    count, variation = samples.statistics(len(tris))
    return Refinement(vertices=points, triangles=tris, parent=parent, corner_barycentric=corner_bary,
                      vertex_sources=np.concatenate(vertex_sources),
                      vertex_weights=np.concatenate(vertex_weights).astype(np.float64),
                      sample_face=samples.sample_face(), sample_count=count, variation=variation, depth=depth,
                      levels=levels, input_vertex_count=len(vertices))


# ------------------------------------------------------------------------------------------------
# one level
# ------------------------------------------------------------------------------------------------

def _edges(tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F, 3) int64 id of local edge k = (corner k, corner k + 1) of each triangle, and (E, 2) ends."""
    a, b = tris, np.roll(tris, -1, axis=1)
    low, high = np.minimum(a, b).ravel(), np.maximum(a, b).ravel()
    stride = int(high.max()) + 1 if high.size else 1
    keys, edge_id = np.unique(low * stride + high, return_inverse=True)
    return edge_id.reshape(-1, 3), np.stack(np.divmod(keys, stride), axis=1)


def _longest_edges(points: np.ndarray, tris: np.ndarray, edge_id: np.ndarray) -> np.ndarray:
    """(F,) local index k of each triangle's longest edge (ties: the smaller edge id)."""
    corners = points[tris]
    length = np.linalg.norm(np.roll(corners, -1, axis=1) - corners, axis=2)
    tied = length >= length.max(axis=1, keepdims=True) * (1.0 - LENGTH_TIE_RTOL)
    return np.argmin(np.where(tied, edge_id, np.iinfo(np.int64).max), axis=1)


def _closure(edge_id: np.ndarray, longest: np.ndarray, marked: np.ndarray) -> np.ndarray:
    """(E,) bool edges to split: the marked triangles' longest edges, closed so that every triangle
    with a split edge also splits its longest edge (the conformity rule of longest-edge bisection)."""
    rows = np.arange(len(edge_id))
    split = np.zeros(int(edge_id.max()) + 1 if edge_id.size else 0, dtype=bool)
    split[edge_id[marked, longest[marked]]] = True
    while True:
        has = split[edge_id]
        need = has.any(axis=1) & ~has[rows, longest]
        if not need.any():
            return split
        split[edge_id[need, longest[need]]] = True


def _split(tris, parent, corner_bary, depth, samples, midpoint, longest):
    """Cut every triangle with split edges into its children (module docstring); keep the others.

    midpoint : (F, 3) int64 vertex index of the midpoint of local edge k, -1 if not split
    """
    rows = np.arange(len(tris))
    order = (longest[:, None] + np.arange(3)) % 3  # rotated frame: (c0, c1) is the longest edge
    c = tris[rows[:, None], order]
    b = corner_bary[rows[:, None], order]
    mid = midpoint[rows[:, None], order]  # midpoints of (c0, c1), (c1, c2), (c2, c0)
    split = mid[:, 0] >= 0
    has_p, has_q = mid[:, 1] >= 0, mid[:, 2] >= 0
    index = {"c0": c[:, 0], "c1": c[:, 1], "c2": c[:, 2], "m": mid[:, 0], "p": mid[:, 1], "q": mid[:, 2]}
    bary = {"c0": b[:, 0], "c1": b[:, 1], "c2": b[:, 2], "m": 0.5 * (b[:, 0] + b[:, 1]),
            "p": 0.5 * (b[:, 1] + b[:, 2]), "q": 0.5 * (b[:, 2] + b[:, 0])}
    valid = {"T1": split & ~has_q, "T1a": split & has_q, "T1b": split & has_q,
             "T2": split & ~has_p, "T2a": split & has_p, "T2b": split & has_p}
    cuts = {"T1": 1, "T1a": 2, "T1b": 2, "T2": 1, "T2a": 2, "T2b": 2}
    # slot 0: the triangle itself, unchanged (unsplit); then the children
    slot_tris = [tris] + [np.stack([index[n] for n in corners], axis=1) for _, corners in _CHILDREN]
    slot_bary = [corner_bary] + [np.stack([bary[n] for n in corners], axis=1) for _, corners in _CHILDREN]
    slot_valid = np.stack([~split] + [valid[name] for name, _ in _CHILDREN], axis=1)  # (F, 7)
    slot_depth = np.stack([depth] + [depth + cuts[name] for name, _ in _CHILDREN], axis=1)
    new_index = (np.cumsum(slot_valid.ravel()) - 1).reshape(slot_valid.shape)
    keep = slot_valid.ravel()
    new_tris = np.stack(slot_tris, axis=1).reshape(-1, 3)[keep]
    new_bary = np.stack(slot_bary, axis=1).reshape(-1, 3, 3)[keep]
    new_parent = np.repeat(parent, slot_valid.sum(axis=1))
    new_depth = slot_depth.ravel()[keep]
    samples.split(split, has_p, has_q, order, new_index)
    return new_tris, new_parent, new_bary, new_depth, samples


@dataclass
class _Samples:
    """Samples tracked through the levels: the face each lies in and its barycentric λ there
    (in that face's corner order)."""

    index: np.ndarray  # (k,) int64 positions in the caller's arrays of the kept samples
    total: int  # m, the caller's sample count
    face: np.ndarray  # (k,) int64
    lam: np.ndarray  # (k, 3) float64
    value: np.ndarray  # (k,) float64
    noise: np.ndarray | None  # (k,) float64

    @classmethod
    def of(cls, n, triangle, barycentric, value, noise) -> _Samples:
        if triangle is None:
            empty = np.zeros(0, dtype=np.int64)
            return cls(empty, 0, empty, np.zeros((0, 3)), np.zeros(0), None)
        triangle = np.asarray(triangle, dtype=np.int64).reshape(-1)
        barycentric = np.asarray(barycentric, dtype=np.float64).reshape(-1, 2)
        value = np.asarray(value, dtype=np.float64).reshape(-1)
        m = len(triangle)
        if len(barycentric) != m or len(value) != m or (noise is not None and np.size(noise) != m):
            raise ValueError("refine: sample_triangle, sample_barycentric, sample_value (and sample_noise) "
                             "need one row per sample")
        if m and (triangle.min() < 0 or triangle.max() >= n):
            raise ValueError(f"refine: sample triangles outside [0, {n})")
        kept = np.flatnonzero(np.isfinite(value) & np.all(np.isfinite(barycentric), axis=1))
        u, v = barycentric[kept, 0], barycentric[kept, 1]
        lam = np.stack([1.0 - u - v, u, v], axis=1)
        noise = None if noise is None else np.asarray(noise, dtype=np.float64).reshape(-1)[kept]
        return cls(kept, m, triangle[kept], lam, value[kept], noise)

    def statistics(self, face_count: int) -> tuple[np.ndarray, np.ndarray]:
        return radiance_variation(self.face, self.value, face_count, self.noise)

    def sample_face(self) -> np.ndarray:
        face = np.full(self.total, -1, dtype=np.int64)
        face[self.index] = self.face
        return face

    def split(self, split, has_p, has_q, order, new_index) -> None:
        """Move every sample to the child of its face that holds it (exact dyadic updates of λ)."""
        face = self.face
        slot = np.zeros(len(face), dtype=np.int64)  # unsplit faces: slot 0
        moving = np.flatnonzero(split[face])
        if moving.size:
            f = face[moving]
            lam = np.take_along_axis(self.lam[moving], order[f], axis=1)  # rotated frame
            l0, l1, l2 = lam[:, 0], lam[:, 1], lam[:, 2]
            first = l0 >= l1  # T1 = (c0, m, c2) holds λ0 ≥ λ1; T2 = (m, c1, c2) the rest
            # T1 coordinates (c0, m, c2): (λ0 − λ1, 2 λ1, λ2); T2 (m, c1, c2): (2 λ0, λ1 − λ0, λ2)
            a = np.where(first, l0 - l1, 2.0 * l0)
            b = np.where(first, 2.0 * l1, l1 - l0)
            cc = l2.copy()
            names = np.where(first, 1, 4)  # slot of T1 / T2 (slot 0 is the unsplit face)
            # T1 cut at q (midpoint of c2 c0): (c0, m, q) where a ≥ c, else (q, m, c2)
            cut = first & has_q[f]
            near = cut & (a >= cc)
            far = cut & ~near
            a, b, cc, names = _update(near, (a - cc, b, 2.0 * cc), 2, a, b, cc, names)
            a, b, cc, names = _update(far, (2.0 * a, b, cc - a), 3, a, b, cc, names)
            # T2 cut at p (midpoint of c1 c2): (m, c1, p) where b ≥ c, else (m, p, c2)
            cut = ~first & has_p[f]
            near = cut & (b >= cc)
            far = cut & ~near
            a, b, cc, names = _update(near, (a, b - cc, 2.0 * cc), 5, a, b, cc, names)
            a, b, cc, names = _update(far, (a, 2.0 * b, cc - b), 6, a, b, cc, names)
            self.lam[moving] = np.stack([a, b, cc], axis=1)
            slot[moving] = names
        self.face = new_index[face, slot]


def _update(where, values, slot, a, b, c, names):
    new_a, new_b, new_c = values
    return (np.where(where, new_a, a), np.where(where, new_b, b), np.where(where, new_c, c),
            np.where(where, slot, names))
