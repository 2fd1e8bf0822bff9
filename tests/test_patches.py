"""Scan-like tessellation (samplegen.tessellation) and estimation patches (geometry.patches).

Truths: exact geometry (areas, planes, barycentric containment), the pinhole footprint formula
against pixel-centre ray casting, and graph properties checked by brute force (connectivity by a
breadth-first walk, groups, normals).
"""

from __future__ import annotations

import numpy as np
import pytest

from usdrelight.reflectance.patches import (MAX_NORMAL_ANGLE_DEGREES, Patches, estimation_patches,
                                         pixel_footprint_areas)
from usdrelight.scene.raycast import RayCaster
from usdrelight.scene.scene_mesh import SceneMesh
from usdrelight.optics.camera import Intrinsics, look_at_rotation, pixel_rays_world
from usdrelight.samplegen.tessellation import modelled_triangle, subdivide

CUBE_VERTICES = np.array([[x, y, z] for x in (0.0, 1.0) for y in (0.0, 1.0) for z in (0.0, 1.0)])
CUBE_TRIANGLES = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                           [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])


def _areas(vertices, triangles):
    corners = vertices[triangles]
    return 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)


@pytest.mark.parametrize("levels", [1, 3])
def test_subdivide_keeps_the_surface_and_the_numbering(levels):
    vertices, triangles = subdivide(CUBE_VERTICES, CUBE_TRIANGLES, levels, seed=3)
    assert len(triangles) == len(CUBE_TRIANGLES) * 4**levels
    np.testing.assert_array_equal(vertices[: len(CUBE_VERTICES)], CUBE_VERTICES)  # originals first, unchanged
    parent = modelled_triangle(np.arange(len(triangles)), levels)
    # every child lies in its parent's plane and inside it (barycentrics of its corners in [0, 1])
    corners = CUBE_VERTICES[CUBE_TRIANGLES[parent]]  # (n, 3, 3)
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    for k in range(3):
        point = vertices[triangles[:, k]]
        assert np.abs(np.einsum("ij,ij->i", point - corners[:, 0], normal)).max() < 1e-12
        lam = np.linalg.lstsq(np.stack([corners[0, 1] - corners[0, 0], corners[0, 2] - corners[0, 0]], 1),
                              (point[parent == 0] - corners[0, 0]).T, rcond=None)[0]
        assert lam.min() > -1e-9 and lam.sum(axis=0).max() < 1 + 1e-9
    # the children tile their parent: areas add up, orientation kept (no child flipped by the jitter)
    child_area = _areas(vertices, triangles)
    np.testing.assert_allclose(np.bincount(parent, child_area), _areas(CUBE_VERTICES, CUBE_TRIANGLES), rtol=1e-12)
    child_normal = np.cross(vertices[triangles[:, 1]] - vertices[triangles[:, 0]],
                            vertices[triangles[:, 2]] - vertices[triangles[:, 0]])
    assert np.all(np.einsum("ij,ij->i", child_normal, normal) > 0)
    # welded: the closed cube stays closed (every edge shared by exactly two triangles)
    edges = np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), axis=1)
    _, shared = np.unique(edges, axis=0, return_counts=True)
    assert np.all(shared == 2)
    # irregular: the jitter moved the inner vertices (levels >= 2 have some)
    if levels >= 2:
        regular, _ = subdivide(CUBE_VERTICES, CUBE_TRIANGLES, levels, jitter=0.0)
        assert np.abs(vertices - regular).max() > 0


def _camera(width=64, height=48):
    intrinsics = Intrinsics(focal_length=35.0, horizontal_aperture=36.0, vertical_aperture=27.0, width=width,
                            height=height)
    center = np.array([0.5, 0.5, 3.0])
    return intrinsics, look_at_rotation(center, np.array([0.5, 0.5, 0.0]), np.array([0.0, 1.0, 0.0])), center


def _plane(levels: int) -> SceneMesh:
    """The unit square z = 0 facing +z, split into 2 · 4^levels triangles."""
    vertices = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    points, triangles = subdivide(vertices, np.array([[0, 1, 2], [0, 2, 3]]), levels, seed=1)
    return SceneMesh.from_arrays([("/Plane", points, triangles)])


def test_pixel_footprint_matches_the_pixels_a_camera_casts():
    """Σ over the square of area / footprint = the pixel-centre rays that hit it (to the square's
    pixel-boundary error)."""
    scene = _plane(2)
    intrinsics, rotation, center = _camera()
    footprint = pixel_footprint_areas(scene, [(intrinsics, rotation, center)])
    expected = float(np.sum(scene.areas / footprint))
    ys, xs = np.mgrid[0:intrinsics.height, 0:intrinsics.width]
    origins, directions = pixel_rays_world(np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], 1), intrinsics, rotation,
                                           center)
    hits = RayCaster(scene).intersect(origins, directions)
    assert abs(expected - hits.hit.sum()) < 0.05 * hits.hit.sum()
    # nothing frames a camera looking away
    away = pixel_footprint_areas(scene, [(intrinsics, look_at_rotation(center, center + [0, 0, 1.0],
                                                                       np.array([0.0, 1.0, 0.0])), center)])
    assert np.all(np.isinf(away))


def _connected(members: np.ndarray, scene: SceneMesh) -> bool:
    """Breadth-first walk over shared edges (brute force)."""
    tris = scene.triangles[members]
    edges = {}
    for index, tri in enumerate(tris):
        for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
            edges.setdefault((min(a, b), max(a, b)), []).append(index)
    neighbours = [set() for _ in members]
    for owners in edges.values():
        for i in owners:
            neighbours[i].update(owners)
    seen, todo = {0}, [0]
    while todo:
        for j in neighbours[todo.pop()] - seen:
            seen.add(j)
            todo.append(j)
    return len(seen) == len(members)


def test_patches_group_small_triangles_at_the_footprint():
    intrinsics, rotation, center = _camera()
    coarse = _plane(0)
    cameras = [(intrinsics, rotation, center)]
    identity = estimation_patches(coarse, np.zeros(2, np.int64), pixel_footprint_areas(coarse, cameras), 8)
    assert identity.is_identity  # large triangles stay their own units
    fine = _plane(5)  # 2048 triangles, ~0.5 pixel each
    footprint = pixel_footprint_areas(fine, cameras)
    patches = estimation_patches(fine, np.zeros(fine.triangle_count, np.int64), footprint, 8)
    assert not patches.is_identity
    assert patches.count < fine.triangle_count / 8
    # conserved: every triangle in exactly one patch, areas and expected pixels add up
    np.testing.assert_allclose(patches.areas.sum(), fine.areas.sum(), rtol=1e-12)
    np.testing.assert_allclose(patches.expected_pixels.sum(), np.sum(fine.areas / footprint), rtol=1e-9)
    # every patch can be estimated (min_pixels), is connected, and its representative is a member
    assert patches.expected_pixels.min() >= 8
    assert np.all(patches.of_triangle[patches.representative] == np.arange(patches.count))
    for patch in range(patches.count):
        assert _connected(np.flatnonzero(patches.of_triangle == patch), fine)
    # expand / of / triangles_of agree
    values = np.arange(patches.count, dtype=float)
    np.testing.assert_array_equal(patches.expand(values), patches.of_triangle)
    some = np.array([0, patches.count - 1])
    np.testing.assert_array_equal(patches.of(patches.triangles_of(some)), some)


def test_patches_respect_groups_and_creases():
    """A cube's faces (creases of 90°) and two groups: no patch mixes groups or normals beyond
    MAX_NORMAL_ANGLE_DEGREES; an ungrouped (-1) triangle stays single."""
    vertices, triangles = subdivide(CUBE_VERTICES, CUBE_TRIANGLES, 4, seed=2)
    scene = SceneMesh.from_arrays([("/Cube", vertices, triangles)])
    parent = modelled_triangle(np.arange(scene.triangle_count), 4)
    group = np.where(parent < 6, 0, 1)
    group[parent == 11] = -1
    intrinsics, _, _ = _camera(160, 120)
    cameras = []
    for eye in ([3.0, 2.5, 2.0], [-2.0, -1.5, -2.5]):
        eye = np.asarray(eye)
        cameras.append((intrinsics, look_at_rotation(eye, np.array([0.5, 0.5, 0.5]), np.array([0.0, 1.0, 0.0])), eye))
    patches = estimation_patches(scene, group, pixel_footprint_areas(scene, cameras), 8)
    label = patches.of_triangle
    for patch in np.unique(label):
        members = label == patch
        assert np.unique(group[members]).size == 1
        normals = scene.face_normals[members]
        assert np.min(normals @ normals[0]) >= np.cos(np.radians(2 * MAX_NORMAL_ANGLE_DEGREES))
    ungrouped = np.flatnonzero(group < 0)
    assert np.unique(label[ungrouped]).size == ungrouped.size


def test_identity_patches_are_the_triangles():
    scene = _plane(1)
    patches = Patches.identity(scene)
    assert patches.is_identity and patches.count == scene.triangle_count
    np.testing.assert_array_equal(patches.triangles_of([3, 1]), [1, 3])


def test_unframed_triangles_are_grouped_apart_from_the_framed_ones():
    """Half of a finely split square outside the frame: its triangles are grouped too (the renders
    and the sky fit take them patch by patch), in patches of their own -- none mixes triangles a view
    frames with triangles none does -- with no expected pixels."""
    fine = _plane(5)
    intrinsics, _, _ = _camera()
    eye = np.array([0.2, 0.5, 1.2])
    cameras = [(intrinsics, look_at_rotation(eye, np.array([0.2, 0.5, 0.0]), np.array([0.0, 1.0, 0.0])), eye)]
    footprint = pixel_footprint_areas(fine, cameras)
    framed = np.isfinite(footprint)
    assert 0.2 < framed.mean() < 0.9
    patches = estimation_patches(fine, np.zeros(fine.triangle_count, np.int64), footprint, 8)
    mixed = np.bincount(patches.of_triangle, framed, patches.count)
    size = np.bincount(patches.of_triangle, minlength=patches.count)
    assert np.all((mixed == 0) | (mixed == size))
    unframed = np.unique(patches.of_triangle[~framed])
    assert unframed.size < (~framed).sum() / 8
    assert np.all(patches.expected_pixels[unframed] == 0)
