"""SceneMesh and RayCaster: both backends against analytic box rooms (and against each other)."""

from __future__ import annotations

import logging
import os

import numpy as np
import pytest
from pxr import Usd

from usdrelight.errors import CaptureError
from usdrelight.scene import raycast
from usdrelight.scene.raycast import RayCaster, RayHits
from usdrelight.scene.scene_mesh import SceneMesh
from usdrelight.usd.capture import read_capture

ROOM_LOW, ROOM_HIGH = np.array([-2.0, 0.0, -1.75]), np.array([2.0, 3.0, 1.75])  # 4 x 3 x 3.5 m
#: Closed, floating boxes (no face shared with the room or each other, so every hit is unambiguous).
INTERIOR_BOXES = [
    (np.array([-0.5, 1.0, -0.5]), np.array([0.5, 2.0, 0.5])),
    (np.array([1.0, 0.2, 0.6]), np.array([1.6, 0.9, 1.4])),
    (np.array([-1.7, 0.1, -1.5]), np.array([-1.1, 0.5, -0.9])),
]
FAR_OFFSET = np.full(3, 1e4)

#: Hit points against the analytic ray/plane intersection (metres).
POINT_TOLERANCE = 1e-6
#: The same, for the scene moved FAR_OFFSET away from the origin, with Embree.
FAR_POINT_TOLERANCE = 1e-5
#: Barycentric reconstruction of the hit point (metres).
BARYCENTRIC_TOLERANCE = 1e-9
#: A hit this close (barycentric) to an edge may legitimately go to either neighbour.
EDGE_TIE = 1e-5
#: Segment ends are kept this far (fraction of the segment) from their own surfaces.
SEGMENT_MARGIN = 1e-4

BACKENDS = ["numpy", pytest.param("embree", marks=pytest.mark.skipif(not raycast.embree_available(),
                                                                      reason="embreex not installed"))]


# ---------------------------------------------------------------------------------------------
# scenes and analytic truth
# ---------------------------------------------------------------------------------------------

def box_arrays(low, high, *, inward: bool) -> tuple[np.ndarray, np.ndarray]:
    """8 corners and 12 triangles of an axis-aligned box, normals outward (or inward)."""
    (x0, y0, z0), (x1, y1, z1) = low, high
    vertices = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                         [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], dtype=np.float64)
    # quads counter-clockwise seen from outside
    quads = [(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (3, 7, 6, 2), (0, 4, 7, 3), (1, 2, 6, 5)]
    triangles = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))], dtype=np.int64)
    return vertices, (triangles[:, ::-1].copy() if inward else triangles)


def room_scene(offset=np.zeros(3)) -> SceneMesh:
    meshes = [("/Room", *box_arrays(ROOM_LOW + offset, ROOM_HIGH + offset, inward=True))]
    meshes += [(f"/Box{i}", *box_arrays(low + offset, high + offset, inward=False))
               for i, (low, high) in enumerate(INTERIOR_BOXES)]
    return SceneMesh.from_arrays(meshes)


def _inside(points, low, high):
    return np.all((points > low) & (points < high), axis=-1)


def random_rays(n: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) origins inside the room, outside the boxes; (n, 3) unit directions."""
    rng = np.random.default_rng(seed)
    origins = rng.uniform(ROOM_LOW + 0.01, ROOM_HIGH - 0.01, (4 * n, 3))
    for low, high in INTERIOR_BOXES:
        origins = origins[~_inside(origins, low - 0.01, high + 0.01)]
    directions = rng.normal(size=(n, 3))
    return origins[:n], directions / np.linalg.norm(directions, axis=1, keepdims=True)


def _slab(origins, directions, low, high) -> tuple[np.ndarray, np.ndarray]:
    """(t_enter, t_exit) of rays with the box [low, high] (t_enter > t_exit: no intersection)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (low - origins) / directions, (high - origins) / directions
    return np.max(np.minimum(t1, t2), axis=1), np.min(np.maximum(t1, t2), axis=1)


def analytic_hits(origins, directions) -> tuple[np.ndarray, np.ndarray]:
    """(t (n,), mesh index (n,)) of the closest hit, for origins in the room outside the boxes."""
    t = _slab(origins, directions, ROOM_LOW, ROOM_HIGH)[1]
    mesh = np.zeros(len(origins), dtype=np.int64)
    for i, (low, high) in enumerate(INTERIOR_BOXES):
        enter, leave = _slab(origins, directions, low, high)
        closer = (enter <= leave) & (enter > 0) & (enter < t)
        t, mesh = np.where(closer, enter, t), np.where(closer, i + 1, mesh)
    return t, mesh


def segment_blocked(a, b, margin) -> np.ndarray:
    """(n,) bool: the segment a -> b crosses a box within (margin, 1 - margin) of its length."""
    blocked = np.zeros(len(a), dtype=bool)
    for low, high in INTERIOR_BOXES:
        enter, leave = _slab(a, b - a, low, high)
        blocked |= (enter <= leave) & (leave > margin) & (enter < 1 - margin)
    return blocked


def _edge_distance(hits: RayHits) -> np.ndarray:
    u, v = hits.barycentric.T
    return np.min(np.stack([u, v, 1 - u - v]), axis=0)


# ---------------------------------------------------------------------------------------------
# SceneMesh
# ---------------------------------------------------------------------------------------------

def test_scene_mesh_ids_offsets_and_geometry_by_hand():
    triangle = ("/A", np.array([[0, 0, 0], [2, 0, 0], [0, 1, 0]], float), np.array([[0, 1, 2]]))
    quad = ("/B", np.array([[0, 0, 1], [0, 3, 1], [0, 3, 4], [0, 0, 4]], float), np.array([[0, 1, 2], [0, 2, 3]]))
    scene = SceneMesh.from_arrays([triangle, quad])

    assert scene.mesh_paths == ["/A", "/B"]
    np.testing.assert_array_equal(scene.mesh_offsets, [0, 1, 3])
    np.testing.assert_array_equal(scene.mesh_of_triangle, [0, 1, 1])
    assert scene.mesh_of_triangle.dtype == np.int32 and scene.mesh_offsets.dtype == np.int64
    np.testing.assert_array_equal(scene.triangles, [[0, 1, 2], [3, 4, 5], [3, 5, 6]])
    np.testing.assert_array_equal(scene.triangle_faces, [0, 0, 1])
    np.testing.assert_array_equal(scene.triangle_ids("/B"), [1, 2])
    mesh, local = scene.local_triangle(np.array([0, 2]))
    np.testing.assert_array_equal(mesh, [0, 1])
    np.testing.assert_array_equal(local, [0, 1])

    # (v1 - v0) x (v2 - v0): +z for /A; (0,3,0) x (0,3,3) = (9,0,0) -> +x for /B
    np.testing.assert_allclose(scene.face_normals, [[0, 0, 1], [1, 0, 0], [1, 0, 0]])
    np.testing.assert_allclose(scene.areas, [1.0, 4.5, 4.5])
    np.testing.assert_allclose(scene.centroids, [[2 / 3, 1 / 3, 0], [0, 2, 2], [0, 1, 3]])
    assert scene.triangle_vertices.shape == (3, 3, 3)
    np.testing.assert_array_equal(scene.triangle_vertices[1], quad[1][[0, 1, 2]])
    low, high = scene.bounds
    np.testing.assert_array_equal(low, [0, 0, 0])
    np.testing.assert_array_equal(high, [2, 3, 4])
    assert scene.scale == pytest.approx(np.sqrt(4 + 9 + 16))


def test_scene_mesh_room_normals_face_inward():
    scene = room_scene()
    assert scene.triangle_count == 12 * (1 + len(INTERIOR_BOXES))
    room = scene.triangle_ids("/Room")
    to_center = 0.5 * (ROOM_LOW + ROOM_HIGH) - scene.centroids[room]
    assert np.all(np.einsum("ij,ij->i", scene.face_normals[room], to_center) > 0)
    assert scene.areas[room].sum() == pytest.approx(2 * (4 * 3 + 4 * 3.5 + 3 * 3.5))


def test_scene_mesh_rejects_bad_arrays_naming_the_mesh():
    with pytest.raises(CaptureError, match="/Bad"):
        SceneMesh.from_arrays([("/Bad", np.zeros((3, 3)), np.array([[0, 1, 3]]))])
    with pytest.raises(CaptureError, match="/Bad"):
        SceneMesh.from_arrays([("/Bad", np.zeros((3, 2)), np.array([[0, 1, 2]]))])


def test_scene_mesh_from_capture(minimal_capture):
    capture = read_capture(Usd.Stage.Open(os.fspath(minimal_capture)))
    scene = SceneMesh.from_capture(capture)
    assert scene.mesh_paths == [m.path for m in capture.meshes]
    assert scene.triangle_count == sum(len(m.triangles) for m in capture.meshes)
    np.testing.assert_array_equal(scene.triangle_faces, np.concatenate([m.triangle_faces for m in capture.meshes]))
    axes = np.vstack([np.eye(3), -np.eye(3)])
    hits = RayCaster(scene, backend="numpy").intersect(np.tile(scene.center, (6, 1)), axes)
    assert hits.hit.all()
    # every hit wall is perpendicular to the axis ray that found it (orientation: the fixture's own)
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", scene.face_normals[hits.triangle], axes)), 1.0)
    np.testing.assert_allclose(np.abs(hits.points - scene.center).max(axis=1), [2.0, 1.5, 1.75] * 2)


# ---------------------------------------------------------------------------------------------
# RayCaster, each backend
# ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def scene() -> SceneMesh:
    return room_scene()


@pytest.fixture(scope="module")
def rays():
    return random_rays(3000)


@pytest.mark.parametrize("backend", BACKENDS)
def test_every_ray_from_inside_hits_the_analytic_point(scene, rays, backend):
    origins, directions = rays
    hits = RayCaster(scene, backend=backend).intersect(origins, directions)
    t_true, mesh_true = analytic_hits(origins, directions)

    assert hits.hit.all()
    np.testing.assert_allclose(hits.t, t_true, rtol=0, atol=POINT_TOLERANCE)
    assert np.max(np.linalg.norm(hits.points - (origins + t_true[:, None] * directions), axis=1)) < POINT_TOLERANCE
    clear = _edge_distance(hits) > EDGE_TIE
    np.testing.assert_array_equal(scene.mesh_of_triangle[hits.triangle][clear], mesh_true[clear])


@pytest.mark.parametrize("backend", BACKENDS)
def test_barycentrics_reconstruct_the_points(scene, rays, backend):
    hits = RayCaster(scene, backend=backend).intersect(*rays)
    u, v = hits.barycentric.T
    v0, v1, v2 = np.moveaxis(scene.triangle_vertices[hits.triangle], 1, 0)
    reconstructed = (1 - u - v)[:, None] * v0 + u[:, None] * v1 + v[:, None] * v2
    assert np.max(np.linalg.norm(reconstructed - hits.points, axis=1)) < BARYCENTRIC_TOLERANCE
    assert np.all(_edge_distance(hits) > -1e-6)


@pytest.mark.parametrize("backend", BACKENDS)
def test_t_min_and_t_max(scene, backend):
    caster = RayCaster(scene, backend=backend)
    origin, direction = np.array([[-1.5, 1.5, 0.0]]), np.array([[1.0, 0.0, 0.0]])
    # box 0 spans x in [-0.5, 0.5]: entered at t = 1, left at t = 2; the wall x = 2 is at t = 3.5
    for t_min, t_max, expected_t in [(0.0, np.inf, 1.0), (1.5, np.inf, 2.0), (2.5, np.inf, 3.5),
                                     (0.0, 1.1, 1.0), (0.0, 0.9, np.inf), (1.5, 1.9, np.inf), (1.5, 2.1, 2.0)]:
        hits = caster.intersect(origin, direction, t_min=t_min, t_max=t_max)
        assert hits.t[0] == pytest.approx(expected_t, abs=POINT_TOLERANCE), (t_min, t_max)
        assert hits.hit[0] == np.isfinite(expected_t)
    # per-ray bounds, and a direction of length 2 (t in units of |d|)
    hits = caster.intersect(np.repeat(origin, 3, 0), 2 * np.repeat(direction, 3, 0),
                            t_min=np.array([0.0, 0.75, 1.25]), t_max=np.array([np.inf, np.inf, 1.5]))
    np.testing.assert_allclose(hits.t, [0.5, 1.0, np.inf], atol=POINT_TOLERANCE)
    np.testing.assert_array_equal(hits.triangle[2], -1)
    assert np.isnan(hits.points[2]).all() and np.isnan(hits.barycentric[2]).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_occlusion_of_segments_both_ways(scene, backend):
    caster = RayCaster(scene, backend=backend)
    a = np.array([[-1.5, 1.5, 0.0], [-1.5, 0.5, 0.0], [0.0, 2.999, 0.0]])
    b = np.array([[1.5, 1.5, 0.0], [1.5, 0.5, 0.0], [0.0, 0.0, 0.0]])  # through box 0; under it; wall to floor
    expected = [True, False, True]
    np.testing.assert_array_equal(caster.occluded(a, b - a, 1.0), expected)
    np.testing.assert_array_equal(caster.occluded(b, a - b, 1.0, t_min=0.0), expected)
    # the ceiling-to-floor segment's own end surfaces do not count with a margin; box 0 still does
    np.testing.assert_array_equal(caster.occluded(a[2:], b[2:] - a[2:], 1 - SEGMENT_MARGIN, t_min=SEGMENT_MARGIN),
                                  [True])
    # a segment that stops short of the box is clear
    assert not caster.occluded(a[:1], b[:1] - a[:1], 0.3)[0]


@pytest.mark.parametrize("backend", BACKENDS)
def test_occlusion_of_random_segments_matches_the_analytic_test(scene, backend):
    a, _ = random_rays(2000, seed=2)
    b, _ = random_rays(2000, seed=3)
    blocked = segment_blocked(a, b, SEGMENT_MARGIN)
    assert 0.1 < blocked.mean() < 0.9
    caster = RayCaster(scene, backend=backend)
    np.testing.assert_array_equal(caster.occluded(a, b - a, 1 - SEGMENT_MARGIN, t_min=SEGMENT_MARGIN), blocked)
    np.testing.assert_array_equal(caster.occluded(b, a - b, 1 - SEGMENT_MARGIN, t_min=SEGMENT_MARGIN), blocked)


@pytest.mark.parametrize("backend", BACKENDS)
def test_degenerate_rays_miss(scene, backend):
    caster = RayCaster(scene, backend=backend)
    origins = np.array([[0.0, 0.5, 0.0], [np.nan, 0.5, 0.0], [0.0, 0.5, 0.0], [0.0, 0.5, 0.0]])
    directions = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, np.inf], [1.0, 0.0, 0.0]])
    t_max = np.array([10.0, 10.0, 10.0, -1.0])  # the last ray is fine but has t_max < t_min
    np.testing.assert_array_equal(caster.intersect(origins, directions, t_max=t_max).hit, False)
    np.testing.assert_array_equal(caster.occluded(origins, directions, t_max), False)
    assert len(caster.intersect(np.zeros((0, 3)), np.zeros((0, 3)))) == 0


# ---------------------------------------------------------------------------------------------
# Embree against numpy
# ---------------------------------------------------------------------------------------------

embree_only = pytest.mark.skipif(not raycast.embree_available(), reason="embreex not installed")


@embree_only
def test_backends_agree_on_triangle_ids(scene, rays):
    fast = RayCaster(scene, backend="embree").intersect(*rays)
    reference = RayCaster(scene, backend="numpy").intersect(*rays)
    clear = (_edge_distance(fast) > EDGE_TIE) & (_edge_distance(reference) > EDGE_TIE)
    assert clear.mean() > 0.99
    np.testing.assert_array_equal(fast.triangle[clear], reference.triangle[clear])
    np.testing.assert_allclose(fast.t, reference.t, rtol=0, atol=1e-9)


@embree_only
def test_far_from_the_origin_embree_keeps_its_accuracy(rays):
    far = room_scene(FAR_OFFSET)
    origins, directions = rays
    t_true, _ = analytic_hits(origins, directions)
    points_true = FAR_OFFSET + origins + t_true[:, None] * directions
    fast = RayCaster(far, backend="embree").intersect(origins + FAR_OFFSET, directions)
    reference = RayCaster(far, backend="numpy").intersect(origins + FAR_OFFSET, directions)

    assert fast.hit.all()
    assert np.max(np.linalg.norm(fast.points - points_true, axis=1)) < FAR_POINT_TOLERANCE
    clear = (_edge_distance(fast) > EDGE_TIE) & (_edge_distance(reference) > EDGE_TIE)
    np.testing.assert_array_equal(fast.triangle[clear], reference.triangle[clear])

    a, _ = random_rays(500, seed=4)
    b, _ = random_rays(500, seed=5)
    blocked = RayCaster(far, backend="embree").occluded(a + FAR_OFFSET, b - a, 1 - SEGMENT_MARGIN,
                                                       t_min=SEGMENT_MARGIN)
    np.testing.assert_array_equal(blocked, segment_blocked(a, b, SEGMENT_MARGIN))


@embree_only
def test_embree_chunks_give_the_same_hits(scene, rays, monkeypatch):
    whole = RayCaster(scene, backend="embree").intersect(*rays)
    monkeypatch.setattr(raycast, "EMBREE_RAY_CHUNK", 257)
    chunked = RayCaster(scene, backend="embree")
    np.testing.assert_array_equal(chunked.intersect(*rays).triangle, whole.triangle)
    np.testing.assert_array_equal(chunked.occluded(*rays, 1.0), whole.t < 1.0)


def test_numpy_blocks_give_the_same_hits(scene, rays, monkeypatch):
    rays = (rays[0][:300], rays[1][:300])
    whole = RayCaster(scene, backend="numpy").intersect(*rays)
    monkeypatch.setattr(raycast, "NUMPY_PAIR_CHUNK", 40)  # < 48 triangles: splits the triangles too
    chunked = RayCaster(scene, backend="numpy").intersect(*rays)
    np.testing.assert_array_equal(chunked.triangle, whole.triangle)
    np.testing.assert_array_equal(chunked.t, whole.t)


# ---------------------------------------------------------------------------------------------
# backend selection
# ---------------------------------------------------------------------------------------------

def test_auto_falls_back_to_numpy_with_a_warning(scene, monkeypatch, caplog):
    monkeypatch.setattr(raycast, "embree_available", lambda: False)
    with caplog.at_level(logging.WARNING, logger="usdrelight.scene.raycast"):
        caster = RayCaster(scene)
    assert caster.backend == "numpy"
    assert "embreex" in caplog.text
    with pytest.raises(raycast.EnvironmentProblem, match="embreex"):
        RayCaster(scene, backend="embree")
    with pytest.raises(ValueError, match="optix"):
        RayCaster(scene, backend="optix")


@embree_only
def test_auto_uses_embree_when_installed(scene):
    assert RayCaster(scene).backend == "embree"


# ---- unknown texels of the back-projected atlas (backprojection.fill_unknown)


def _fill_scene():
    """A floor of 2 x 2 quads (8 triangles, its own vertices per quad: welded by position) with a
    vertical wall of 2 triangles on part of its x = 2 edge, and a separate square nothing saw."""
    floor_vertices, floor_triangles = [], []
    for i in range(2):
        for j in range(2):
            base = len(floor_vertices)
            floor_vertices += [(i, 0, j), (i + 1, 0, j), (i + 1, 0, j + 1), (i, 0, j + 1)]
            floor_triangles += [(base, base + 1, base + 2), (base, base + 2, base + 3)]
    wall = np.array([(2, 0, 0), (2, 1, 0), (2, 1, 1), (2, 0, 1)], dtype=float)
    vertices = np.vstack([floor_vertices, wall])
    triangles = np.vstack([floor_triangles, [(16, 17, 18), (16, 18, 19)]])
    lone = (np.array([(5, 0, 5), (6, 0, 5), (6, 0, 6), (5, 0, 6)], dtype=float), np.array([(0, 1, 2), (0, 2, 3)]))
    return SceneMesh.from_arrays([("/Set", vertices, triangles), ("/Lone", *lone)])


def test_fill_unknown_texels_by_triangle_then_coplanar_neighbours():
    from usdrelight.radiance import texel_atlas as atlas_layout
    from usdrelight.radiance.backprojection import _mean_per_triangle, fill_unknown

    scene = _fill_scene()
    atlas = atlas_layout.pack(np.full(scene.triangle_count, 4))
    texel_triangle = atlas.texel_triangle
    rng = np.random.default_rng(0)
    radiance = np.zeros(texel_triangle.shape + (3,), dtype=np.float32)
    inside = texel_triangle >= 0
    # floor triangles 0-3 measured (value 1 + t, texel noise), 4-7 not; triangle 2 only half seen;
    # the wall (8, 9) measured at 10: a wrong value for the floor's unseen half
    truth = np.array([1, 2, 3, 4, 0, 0, 0, 0, 10, 10, 0, 0], dtype=float)
    known = inside & np.isin(texel_triangle, [0, 1, 2, 3, 8, 9])
    half = (texel_triangle == 2) & (np.arange(texel_triangle.shape[1])[None, :] % 2 == 0)
    known &= ~half
    radiance[known] = (truth[texel_triangle[known]][:, None] * (1 + 0.1 * rng.standard_normal((known.sum(), 1))))
    triangle_radiance = _mean_per_triangle(texel_triangle[known], radiance[known], scene.triangle_count)

    filled, valid, per_triangle = fill_unknown(scene, texel_triangle, atlas.texel_barycentric, radiance, known,
                                               triangle_radiance)

    np.testing.assert_array_equal(filled[known], radiance[known])  # measured texels untouched
    # the half-seen triangle's unknown texels (every other atlas column) continue its own known
    # texels: each the mean of its known left / right neighbours in the same triangle
    for row, column in zip(*np.nonzero(half)):
        neighbours = [radiance[row, c] for c in (column - 1, column + 1)
                      if 0 <= c < texel_triangle.shape[1] and texel_triangle[row, c] == 2 and known[row, c]]
        np.testing.assert_allclose(filled[row, column], np.mean(neighbours, axis=0), rtol=1e-6)
    # the unseen floor quads take floor values only (coplanar first), never the wall's 10
    assert np.all(per_triangle[4:8, 0] < 5.0) and np.all(per_triangle[4:8, 0] > 0.5)
    # their texels interpolate between the floor values at their corners: no wall value, no steps
    unseen = np.isin(texel_triangle, [4, 5, 6, 7])
    assert np.all(filled[unseen] > 0.5) and np.all(filled[unseen] < 5.0)
    assert np.ptp(filled[texel_triangle == 5][:, 0]) > 0.1
    # the separate square has no measured neighbour: left unknown, not invented
    lone = np.isin(texel_triangle, [10, 11])
    assert not valid[lone].any() and np.all(filled[lone] == 0) and np.all(np.isnan(per_triangle[10:]))
    assert valid[inside & ~lone].all()


def test_fill_unknown_continues_the_nearest_known_texels_not_the_triangle_mean():
    """A strip the sphere could not see beside a bright edge (a ceiling along a lamp) takes the
    edge's value, grown texel by texel from it, and never a neighbouring triangle's texels that
    happen to lie next to it in the atlas."""
    from usdrelight.radiance import texel_atlas as atlas_layout
    from usdrelight.radiance.backprojection import _mean_per_triangle, fill_unknown

    scene = _fill_scene()
    atlas = atlas_layout.pack(np.full(scene.triangle_count, 8))
    texel_triangle = atlas.texel_triangle
    rows, columns = np.nonzero(texel_triangle == 2)
    local = columns - columns.min()  # the triangle's 8 x 8 cell
    known = texel_triangle >= 0
    radiance = np.ones(texel_triangle.shape + (3,), dtype=np.float32)
    strip = np.zeros(known.shape, dtype=bool)
    strip[rows[local >= 4], columns[local >= 4]] = True
    known &= ~strip
    radiance[rows[local == 3], columns[local == 3]] = 100.0  # the bright edge next to the unseen strip
    # the atlas cell to the right of the strip belongs to triangle 3, measured much brighter
    right = texel_triangle[rows, np.minimum(columns.max() + 1, texel_triangle.shape[1] - 1)]
    assert np.all(right >= 0) and np.all(right != 2)
    radiance[np.isin(texel_triangle, right)] = 1000.0
    radiance[strip] = 0.0
    triangle_radiance = _mean_per_triangle(texel_triangle[known], radiance[known], scene.triangle_count)

    filled, valid, _ = fill_unknown(scene, texel_triangle, atlas.texel_barycentric, radiance, known,
                                    triangle_radiance)

    assert valid[strip].all()
    np.testing.assert_allclose(filled[strip], 100.0)  # the known mean would be 50.5
    assert triangle_radiance[2, 0] < 60.0
    # without growth (a relighting probe, whose view fills nothing) the strip takes the mean
    filled, valid, _ = fill_unknown(scene, texel_triangle, atlas.texel_barycentric, radiance, known,
                                    triangle_radiance, grow=False)
    assert valid[strip].all()
    np.testing.assert_allclose(filled[strip], np.broadcast_to(triangle_radiance[2], filled[strip].shape), rtol=1e-6)


def test_fill_unknown_crosses_to_other_planes_only_when_its_own_has_nothing():
    from usdrelight.radiance import texel_atlas as atlas_layout
    from usdrelight.radiance.backprojection import fill_unknown

    scene = _fill_scene()
    atlas = atlas_layout.pack(np.full(scene.triangle_count, 3))
    texel_triangle = atlas.texel_triangle
    known = np.isin(texel_triangle, [8, 9])  # only the wall was seen
    radiance = np.repeat(np.where(known[..., None], 10.0, 0.0), 3, axis=2).astype(np.float32)
    triangle_radiance = np.full((scene.triangle_count, 3), np.nan)
    triangle_radiance[8:10] = 10.0
    _, valid, per_triangle = fill_unknown(scene, texel_triangle, atlas.texel_barycentric, radiance, known,
                                          triangle_radiance)
    np.testing.assert_allclose(per_triangle[:8], 10.0)  # the whole floor, through its edge with the wall
    assert valid[np.isin(texel_triangle, np.arange(10))].all()


def test_fill_unknown_ends_when_only_degenerate_neighbours_are_left():
    """A zero-area measured triangle gives no weight: the fill stops instead of looping forever."""
    from usdrelight.radiance import texel_atlas as atlas_layout
    from usdrelight.radiance.backprojection import fill_unknown

    vertices = np.array([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0.5, 0, 0)], dtype=float)
    # the 2nd triangle is collinear (zero area) and shares the edge (0, 1) with the 1st
    scene = SceneMesh.from_arrays([("/Sliver", vertices, np.array([(0, 1, 2), (1, 0, 3)]))])
    atlas = atlas_layout.pack(np.full(scene.triangle_count, 2))
    known = atlas.texel_triangle == 1
    radiance = np.zeros(known.shape + (3,), dtype=np.float32)
    triangle_radiance = np.array([[np.nan] * 3, [1.0] * 3])
    _, valid, per_triangle = fill_unknown(scene, atlas.texel_triangle, atlas.texel_barycentric, radiance, known,
                                          triangle_radiance)
    assert np.all(np.isnan(per_triangle[0])) and not valid[atlas.texel_triangle == 0].any()
