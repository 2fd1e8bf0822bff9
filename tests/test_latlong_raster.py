"""Exact spherical rasterization (radiance/latlong_raster.py) against brute-force ray casting."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from test_geometry import room_scene

from usdrelight.radiance import latlong_raster, latlong_registration as probe_registration
from usdrelight.radiance.latlong_raster import LatlongRasterizer
from usdrelight.radiance.latlong_registration import grid_directions, register_probe
from usdrelight.scene.raycast import RayCaster
from usdrelight.scene.scene_mesh import SceneMesh
from usdrelight.samplegen.scoring import true_probe_view

SAMPLE = Path(__file__).resolve().parents[1] / "samples" / "room"
WIDTH, HEIGHT = 256, 128
#: Where the brute-force hit is this close (barycentric) to an edge, either neighbour is right.
EDGE_TIE = 1e-9
#: Distances: the rasterizer's t = P_0·N / ω·N against the brute-force float64 ray/plane hit.
DISTANCE_RTOL = 1e-11


def _soup_scene(seed: int = 4) -> SceneMesh:
    """The analytic room and its boxes, plus random triangles around S = (0.1, 1.3, 0.2): some across
    the lat-long seam (behind, −Z), one over the north pole, one under the south pole, overlapping."""
    rng = np.random.default_rng(seed)
    center = np.array([0.1, 1.3, 0.2])
    soup = rng.normal(0.0, 0.6, (200, 3, 3))
    soup = center + soup[latlong_raster._distance_to_triangles(soup) > 0.3][:60]  # behind the three below
    seam = center + 0.2 * np.array([[-0.3, -0.2, -0.8], [0.3, -0.1, -0.9], [0.0, 0.4, -0.7]])
    north = center + 0.2 * np.array([[-0.4, 0.6, -0.3], [0.5, 0.7, -0.2], [0.0, 0.65, 0.5]])
    south = center + 0.2 * np.array([[-0.4, -0.9, 0.3], [0.0, -0.8, -0.5], [0.5, -0.85, 0.2]])
    triangles = np.concatenate([soup, seam[None], north[None], south[None]])
    vertices = triangles.reshape(-1, 3)
    meshes = [("/Soup", vertices, np.arange(len(vertices)).reshape(-1, 3))]
    room = room_scene()
    meshes.append(("/Room", room.vertices, room.triangles))  # the room and its boxes, as one mesh
    return SceneMesh.from_arrays(meshes), center


def _brute_force(scene: SceneMesh, center, up_axis: str, t_min: float, width=WIDTH, height=HEIGHT,
                 backend: str = "numpy"):
    directions = grid_directions(width, height, up_axis)
    hits = RayCaster(scene, backend=backend).intersect(np.broadcast_to(center, directions.shape), directions,
                                                       t_min=t_min)
    edge = np.minimum(np.minimum(hits.barycentric[:, 0], hits.barycentric[:, 1]), 1 - hits.barycentric.sum(axis=1))
    return hits.t.reshape(height, width), hits.triangle.reshape(height, width), edge.reshape(height, width)


@pytest.mark.parametrize("up_axis", ["Y", "Z"])
def test_closest_hits_match_brute_force_rays(up_axis):
    scene, center = _soup_scene()
    t_true, triangle_true, edge = _brute_force(scene, center, up_axis, t_min=0.05)
    rasterizer = LatlongRasterizer(WIDTH, HEIGHT, up_axis)
    t, triangle = rasterizer.closest_hits(rasterizer.triangles(scene.triangle_vertices, center), t_min=0.05)

    clear = ~(np.isfinite(edge) & (edge < EDGE_TIE))
    mismatched = (triangle != triangle_true) & clear
    print(f"{up_axis}-up: {np.count_nonzero(triangle >= 0)} hits, {np.count_nonzero(mismatched)} mismatches, "
          f"{np.count_nonzero(~clear)} edge ties")
    assert not mismatched.any()
    assert np.array_equal(np.isfinite(t), triangle >= 0)
    same = triangle == triangle_true
    np.testing.assert_allclose(t[same & (triangle >= 0)], t_true[same & (triangle >= 0)], rtol=DISTANCE_RTOL)
    # the seam and both poles are covered by their triangles
    soup_count = 63
    for name, index in (("seam", soup_count - 3), ("north", soup_count - 2), ("south", soup_count - 1)):
        assert np.count_nonzero(triangle_true == index) > 0, name
        assert np.count_nonzero(triangle == index) == np.count_nonzero(triangle_true == index), name


@pytest.mark.parametrize("width, height", [(250, 131), (97, 40)])
def test_maps_of_partial_tiles_and_bands_of_rows_match_brute_force(width, height, monkeypatch):
    """Map sizes that are not whole tiles (latlong_raster.TILE_ROWS x TILE_COLUMNS: the padded
    tiles are cropped), a band of rows (the rest of the output left untouched), one thread."""
    scene, center = _soup_scene()
    t_true, triangle_true, edge = _brute_force(scene, center, "Y", t_min=0.05, width=width, height=height)
    rasterizer = LatlongRasterizer(width, height)
    triangles = rasterizer.triangles(scene.triangle_vertices, center)
    t, triangle = rasterizer.closest_hits(triangles, t_min=0.05)
    clear = ~(np.isfinite(edge) & (edge < EDGE_TIE))
    assert not ((triangle != triangle_true) & clear).any()
    same = (triangle == triangle_true) & (triangle >= 0)
    np.testing.assert_allclose(t[same], t_true[same], rtol=DISTANCE_RTOL)
    band = (height // 3, height - 7)
    t_band, triangle_band = np.full((height, width), -2.0), np.full((height, width), -2, dtype=np.int64)
    rasterizer.closest_hits(triangles, t_min=0.05, out=(t_band, triangle_band), rows=band)
    rows = slice(*band)
    np.testing.assert_array_equal(t_band[rows], t[rows])
    np.testing.assert_array_equal(triangle_band[rows], triangle[rows])
    outside = np.ones(height, dtype=bool)
    outside[rows] = False
    assert (t_band[outside] == -2.0).all() and (triangle_band[outside] == -2).all()
    monkeypatch.setattr(latlong_raster, "RASTER_THREADS", 1)  # the threads own disjoint tiles: same bits
    t_one, triangle_one = rasterizer.closest_hits(triangles, t_min=0.05)
    np.testing.assert_array_equal(t_one, t)
    np.testing.assert_array_equal(triangle_one, triangle)


def test_t_min_ignores_hits_inside_it():
    scene, center = _soup_scene()
    rasterizer = LatlongRasterizer(WIDTH, HEIGHT)
    triangles = rasterizer.triangles(scene.triangle_vertices, center)
    t_all, _ = rasterizer.closest_hits(triangles, t_min=0.0)
    t_far, _ = rasterizer.closest_hits(triangles, t_min=0.5)
    t_true, _, _ = _brute_force(scene, center, "Y", t_min=0.5)
    assert (t_all < 0.5).any()
    assert (t_far[np.isfinite(t_far)] > 0.5).all()
    np.testing.assert_array_equal(np.isfinite(t_far), np.isfinite(t_true))


def test_a_closed_mesh_has_no_cracks():
    """Thousands of shared edges and vertices, seen from inside: every pixel hits exactly one
    triangle (watertight edge functions), at Embree's distance (float32)."""
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    scene = SceneMesh.from_arrays([("/Ball", sphere.vertices * [1.0, 0.8, 1.2], sphere.faces[:, ::-1].copy())])
    center = np.array([0.13, -0.07, 0.21])
    width, height = 1024, 512
    rasterizer = LatlongRasterizer(width, height)
    t, triangle = rasterizer.closest_hits(rasterizer.triangles(scene.triangle_vertices, center))
    assert (triangle >= 0).all()
    t_true, _, _ = _brute_force(scene, center, "Y", t_min=0.0, width=width, height=height, backend="auto")
    np.testing.assert_allclose(t, t_true, rtol=1e-6)


def test_a_triangle_through_the_centre_is_skipped_not_a_crash():
    vertices = np.array([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],  # S on the triangle
                         [[1.0, 1.0, 1.0], [1.0, 1.0, 1.0], [2.0, 1.0, 1.0]]])  # degenerate
    rasterizer = LatlongRasterizer(64, 32)
    t, triangle = rasterizer.closest_hits(rasterizer.triangles(vertices, np.zeros(3)))
    assert (triangle == -1).all() and np.isinf(t).all()


# ---- the registration with the rasterized position map and the occlusion cull --------------------

@pytest.mark.parametrize("chunk_rows, threads", [(None, None), (8, 2), (8, 1)])
def test_registration_is_the_same_rasterized_or_ray_cast(monkeypatch, chunk_rows, threads):
    """The sample's morning probe (true pose), 512 x 256: the rasterized position map and the
    occlusion candidates change nothing but float32 -> float64 rounding, and most reflected
    segments need no occlusion ray. Also with short chunks (32 of them), on two threads and on one."""
    if chunk_rows is not None:
        monkeypatch.setattr(probe_registration, "PIPELINE_CHUNK_PIXELS", 512 * chunk_rows)
        monkeypatch.setattr(probe_registration, "PIPELINE_THREADS", threads)
    probe, scene = true_probe_view(SAMPLE, "morning", 256)
    caster = RayCaster(scene)
    maps = {}
    for rasterize in (False, True):
        monkeypatch.setattr(probe_registration, "RASTERIZE_POSITION_MAP", rasterize)
        maps[rasterize] = register_probe(caster, scene.face_normals, probe, 512, 256, naive=False)
    cast, rasterized = maps[False], maps[True]
    np.testing.assert_array_equal(rasterized.triangle, cast.triangle)
    np.testing.assert_array_equal(rasterized.occluded, cast.occluded)
    np.testing.assert_array_equal(rasterized.valid, cast.valid)
    hit = cast.hit
    np.testing.assert_allclose(rasterized.distance[hit], cast.distance[hit], rtol=1e-6)  # Embree: float32
    valid = cast.valid
    np.testing.assert_allclose(rasterized.probe_pixel[valid], cast.probe_pixel[valid], atol=1e-3)
    assert cast.occluded.sum() > 50  # the box hides part of the room from the sphere: a real test

    rasterizer = LatlongRasterizer(512, 256)
    triangles = rasterizer.triangles(scene.triangle_vertices, probe.sphere_center)
    cull = rasterizer.occlusion_cull(triangles, scene.triangle_vertices, probe.sphere_center, probe.sphere_radius)
    candidates = rasterizer.occlusion_candidates(cull, rasterized.distance)
    # band by band (as the registration calls it) gives the same candidates
    halves = [rasterizer.occlusion_candidates(cull, rasterized.distance, rows=rows) for rows in ((0, 100), (100, 256))]
    np.testing.assert_array_equal(np.concatenate(halves), candidates)
    print(f"occlusion candidates: {candidates.mean():.1%} of the map; occluded {cast.occluded.mean():.2%}")
    assert not (cast.occluded & ~candidates).any()
    assert candidates.mean() < 0.2


def test_occlusion_candidates_give_up_near_geometry():
    """A triangle within √2 R of the sphere centre breaks the direction bound: no cull (None: every
    pixel is a candidate); one triangle more than MAX_TRIANGLES neither."""
    scene, center = _soup_scene()
    rasterizer = LatlongRasterizer(WIDTH, HEIGHT)
    triangles = rasterizer.triangles(scene.triangle_vertices, center)
    nearest = latlong_raster._distance_to_triangles(scene.triangle_vertices - center).min()
    assert rasterizer.occlusion_cull(triangles, scene.triangle_vertices, center, nearest) is None
    assert rasterizer.occlusion_cull(triangles, scene.triangle_vertices, center, nearest / 10) is not None
    many = np.repeat(scene.triangle_vertices, -(-(latlong_raster.MAX_TRIANGLES + 1) // len(scene.triangle_vertices)),
                     axis=0)
    assert rasterizer.occlusion_cull(rasterizer.triangles(many, center), many, center, nearest / 10) is None


def test_distance_to_triangles_matches_dense_sampling():
    rng = np.random.default_rng(1)
    triangles = rng.normal(0.0, 1.0, (200, 3, 3))
    weights = rng.dirichlet(np.ones(3), 20000)
    samples = np.einsum("sk,tkj->tsj", weights, triangles)
    sampled = np.linalg.norm(samples, axis=2).min(axis=1)
    exact = latlong_raster._distance_to_triangles(triangles)
    assert (exact <= sampled + 1e-12).all()
    assert np.median(sampled - exact) < 0.02
