"""Refinement of estimated surfaces by a radiance-variance and an area constraint (paper section 5.1):
the pure module against analytic cases, and the materials stage's refined topology over the sample."""

from __future__ import annotations

import os
import shutil

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, Vt

from usdrelight.errors import InputError
from usdrelight.reflectance.refinement import pixel_noise_variance, radiance_variation, refine, triangle_areas

# ------------------------------------------------------------------------------------------------
# small meshes and a pixel grid "photograph" of them (truth computed here, not by the module)
# ------------------------------------------------------------------------------------------------


def _grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    """The unit square in the z = 0 plane as n x n cells of two triangles, normals +z."""
    ys, xs = np.mgrid[0:n + 1, 0:n + 1] / n
    vertices = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)
    i, j = np.mgrid[0:n, 0:n]
    a = (i * (n + 1) + j).ravel()
    b, c, d = a + 1, a + n + 2, a + n + 1
    return vertices, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def _octahedron() -> tuple[np.ndarray, np.ndarray]:
    """A closed surface (every edge shared by two faces), outward normals."""
    vertices = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1.0]])
    faces = [(0, 2, 4), (2, 1, 4), (1, 3, 4), (3, 0, 4), (2, 0, 5), (1, 2, 5), (3, 1, 5), (0, 3, 5)]
    return vertices, np.array(faces)


def _barycentric_2d(points: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """(m, 3) barycentric coordinates of points (m, 2) in triangles (m, 3, 2)."""
    e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    d = points - corners[:, 0]
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    u = (d[:, 0] * e2[:, 1] - d[:, 1] * e2[:, 0]) / det
    v = (e1[:, 0] * d[:, 1] - e1[:, 1] * d[:, 0]) / det
    return np.stack([1 - u - v, u, v], axis=1)


def _photograph(vertices, triangles, resolution: int):
    """Pixel centres of a resolution² orthographic photo of the unit square: their points (h, w, 2),
    the triangle each sees (h, w) and its barycentric (u, v) (h, w, 2)."""
    ys, xs = (np.mgrid[0:resolution, 0:resolution] + 0.5) / resolution
    points = np.stack([xs.ravel(), ys.ravel()], axis=1)
    corners = vertices[triangles][:, :, :2]
    lam = np.stack([_barycentric_2d(points, np.broadcast_to(c, (len(points), 3, 2))) for c in corners], axis=1)
    triangle = np.argmax(lam.min(axis=2), axis=1)  # the triangle that contains the pixel centre
    barycentric = lam[np.arange(len(points)), triangle][:, 1:]
    shape = (resolution, resolution)
    return points.reshape(shape + (2,)), triangle.reshape(shape), barycentric.reshape(shape + (2,))


def _edges(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pairs = np.sort(np.stack([triangles, np.roll(triangles, -1, axis=1)], axis=-1).reshape(-1, 2), axis=1)
    return np.unique(pairs, axis=0, return_counts=True)


def _hanging_vertices(vertices: np.ndarray, triangles: np.ndarray) -> int:
    """Vertices that lie strictly inside an edge of the mesh (T-junctions)."""
    edges, _ = _edges(triangles)
    a, b = vertices[edges[:, 0]], vertices[edges[:, 1]]
    d = b - a
    t = ((vertices[:, None] - a[None]) * d[None]).sum(-1) / (d * d).sum(-1)[None]
    distance = np.linalg.norm(vertices[:, None] - (a[None] + t[..., None] * d[None]), axis=-1)
    return int(np.sum((t > 1e-9) & (t < 1 - 1e-9) & (distance < 1e-12)))


def _face_normals(corners: np.ndarray) -> np.ndarray:
    """(n, 3) (v1 − v0) × (v2 − v0) of (n, 3, 3) triangles as given (their authored winding)."""
    return np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])


def _min_angle(corners: np.ndarray) -> float:
    a, b = np.roll(corners, -1, axis=1) - corners, np.roll(corners, 1, axis=1) - corners
    cos = (a * b).sum(-1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)
    return float(np.degrees(np.arccos(np.clip(cos, -1, 1))).min())


def _analytic_variation(corners: np.ndarray, gradient: np.ndarray, offset: float) -> np.ndarray:
    """cv of L(p) = offset + gradient · p over triangles (n, 3, 3), uniform density: the variance is
    gᵀ Σ g with Σ = Σ_i (v_i − c)(v_i − c)ᵀ / 12, the mean L(c)."""
    centroid = corners.mean(axis=1)
    spread = corners - centroid[:, None]
    variance = np.einsum("nid,d->ni", spread, gradient) ** 2
    return np.sqrt(variance.sum(axis=1) / 12.0) / (offset + centroid @ gradient)


# ------------------------------------------------------------------------------------------------
# the pure module
# ------------------------------------------------------------------------------------------------

def test_area_bound_on_a_closed_surface_is_met_conforming_and_area_preserving():
    vertices, triangles = _octahedron()
    source_areas = triangle_areas(vertices[triangles])  # sqrt(3)/2 each
    result = refine(vertices, triangles, max_area=0.05, max_depth=6)
    areas = result.areas()
    assert areas.max() <= 0.05 and result.face_count > 8 * 16
    # children's areas sum to their parent's (planar splits of planar triangles)
    np.testing.assert_allclose(np.bincount(result.parent, areas, 8), source_areas, rtol=1e-12)
    # conforming: on a closed surface every edge is shared by exactly two faces, and no vertex lies
    # inside another face's edge
    _, uses = _edges(result.triangles)
    assert set(uses.tolist()) == {2}
    assert _hanging_vertices(result.vertices, result.triangles) == 0
    # winding of the parent (outward normals), angles >= half the input's (longest-edge bisection)
    corners = result.vertices[result.triangles]
    assert np.all((_face_normals(corners) * corners.mean(axis=1)).sum(axis=1) > 0)
    assert _min_angle(corners) >= 0.5 * _min_angle(vertices[triangles]) - 1e-9  # equilateral: exactly 30°
    # the input vertices keep their indices; every other vertex is a midpoint on the surface
    np.testing.assert_array_equal(result.vertices[:6], vertices)
    assert result.input_vertex_count == 6
    np.testing.assert_allclose(np.abs(result.vertices).sum(axis=1), 1.0, atol=1e-12)  # |x|+|y|+|z| = 1


def test_a_linear_radiance_gradient_is_refined_where_a_constant_one_is_not():
    vertices, triangles = _grid(2)
    points, triangle, barycentric = _photograph(vertices, triangles, 160)
    gradient, threshold, min_samples = np.array([3.0, 0.0, 0.0]), 0.06, 16

    constant = refine(vertices, triangles, max_variation=threshold, sample_triangle=triangle.ravel(),
                      sample_barycentric=barycentric.reshape(-1, 2), sample_value=np.full(triangle.size, 2.0),
                      min_samples=min_samples, max_depth=8)
    assert constant.levels == 0 and constant.face_count == len(triangles)
    np.testing.assert_array_equal(constant.triangles, triangles)

    value = 1.0 + points[..., 0] * gradient[0]
    result = refine(vertices, triangles, max_variation=threshold, sample_triangle=triangle.ravel(),
                    sample_barycentric=barycentric.reshape(-1, 2), sample_value=value.ravel(),
                    min_samples=min_samples, max_depth=8)
    analytic_before = _analytic_variation(vertices[triangles], gradient, 1.0)
    analytic = _analytic_variation(result.vertices[result.triangles], gradient, 1.0)
    assert analytic_before.min() > 1.5 * threshold and result.levels >= 2
    measurable = result.sample_count >= 2 * min_samples
    # the measured cv is the analytic one (up to the pixel grid), and the bound holds where it can
    # be measured (here: everywhere; the refinement stopped by the bound, not by the depth)
    np.testing.assert_allclose(result.variation[measurable], analytic[measurable], rtol=0.1)
    assert measurable.all() and analytic.max() <= threshold and result.levels < 8
    # the gradient runs along x: triangles spanning less x are more homogeneous, area alone says nothing
    assert result.face_count > 4 * len(triangles)
    # every sample lies in the face it was assigned to
    corners = result.vertices[result.triangles[result.sample_face]][:, :, :2]
    assert _barycentric_2d(points.reshape(-1, 2), corners).min() > -1e-9
    np.testing.assert_array_equal(result.sample_count, np.bincount(result.sample_face, minlength=result.face_count))


def test_adaptive_refinement_of_a_radiance_step_stays_conforming():
    """A shadow edge at x = 0.3: only triangles across it split (locally), the closure keeps the
    mesh crack-free, and what remains inhomogeneous is below the photo's pixel footprint."""
    vertices, triangles = _grid(4)
    points, triangle, barycentric = _photograph(vertices, triangles, 96)
    value = np.where(points[..., 0] < 0.3, 1.0, 2.0)
    result = refine(vertices, triangles, max_variation=0.05, sample_triangle=triangle.ravel(),
                    sample_barycentric=barycentric.reshape(-1, 2), sample_value=value.ravel(), min_samples=8,
                    max_depth=10)
    assert result.levels >= 3
    assert _hanging_vertices(result.vertices, result.triangles) == 0
    edges, uses = _edges(result.triangles)
    boundary = edges[uses == 1]
    on_border = np.isclose(result.vertices[boundary][..., :2], 0) | np.isclose(result.vertices[boundary][..., :2], 1)
    assert set(uses.tolist()) == {1, 2} and np.all(on_border.all(axis=1).any(axis=1))  # only the square's border
    np.testing.assert_allclose(result.areas().sum(), 1.0, rtol=1e-12)
    corners = result.vertices[result.triangles]
    crosses = (corners[..., 0].min(axis=1) < 0.3) & (corners[..., 0].max(axis=1) > 0.3)
    untouched = np.isin(np.arange(len(triangles)), result.parent[result.depth > 0], invert=True)
    # cells away from the step are not split; faces still across it are below the footprint
    assert untouched.sum() >= 12
    assert np.all(result.sample_count[crosses & (result.variation > 0.05)] < 16)


def test_pixel_noise_is_not_inhomogeneity():
    """Homogeneous radiance under per-pixel noise: its variance cannot be split away. With the noise
    removed (von Neumann's estimate) nothing is refined; without, every triangle is split down to the
    pixel footprint."""
    vertices, triangles = _grid(1)
    points, triangle, barycentric = _photograph(vertices, triangles, 128)
    rng = np.random.default_rng(4)
    sigma = 0.3
    value = 1.0 + sigma * rng.standard_normal(points.shape[:2])
    noise = pixel_noise_variance(value, triangle)
    assert np.nanmean(noise) == pytest.approx(sigma**2, rel=0.03)
    count, variation = radiance_variation(triangle.ravel(), value.ravel(), 2, noise.ravel())
    assert count.tolist() == np.bincount(triangle.ravel()).tolist() and variation.max() < 0.03
    arguments = dict(max_variation=0.1, sample_triangle=triangle.ravel(), sample_barycentric=barycentric.reshape(-1, 2),
                     sample_value=value.ravel(), min_samples=32, max_depth=10)
    assert refine(vertices, triangles, sample_noise=noise.ravel(), **arguments).face_count == 2
    noisy = refine(vertices, triangles, **arguments)
    assert noisy.face_count > 100 and np.all(noisy.sample_count[noisy.variation > 0.1] < 64)
    # a black (or unseen) face has no measurable variation: +inf, never split for it
    assert np.isinf(radiance_variation(np.array([0, 0]), np.zeros(2), 2)[1]).all()


def test_parent_mapping_and_primvar_carry_over():
    vertices, triangles = _grid(2)
    vertices[:, 2] = 0.3 * vertices[:, 0] ** 2  # not planar overall: each triangle is its own plane
    result = refine(vertices, triangles, max_area=0.01, max_depth=5)
    assert result.areas().max() <= 0.01
    # the parent, found independently: the input triangle that contains the face's centroid
    centroid = result.vertices[result.triangles].mean(axis=1)[:, :2]
    inside = np.stack([_barycentric_2d(centroid, np.broadcast_to(vertices[t][:, :2], (len(centroid), 3, 2))).min(axis=1)
                       for t in triangles], axis=1)
    np.testing.assert_array_equal(result.parent, np.argmax(inside, axis=1))
    # corners = their barycentric origin in the parent (so the children lie on the parent's plane)
    lifted = np.einsum("fck,fkd->fcd", result.corner_barycentric, vertices[triangles[result.parent]])
    np.testing.assert_allclose(lifted, result.vertices[result.triangles], atol=1e-15)
    # uniform: exact copy of the parent's value
    face_value = np.arange(len(triangles)) * 1.5 + 0.25
    np.testing.assert_array_equal(result.expand_uniform(face_value), face_value[np.argmax(inside, axis=1)])
    # vertex: data linear in the position interpolates exactly (to rounding)
    A, b = np.array([[1.0, -2.0], [0.5, 3.0], [2.0, 1.0]]), np.array([0.1, -0.2])
    np.testing.assert_allclose(result.interpolate_vertex(vertices @ A + b), result.vertices @ A + b, atol=1e-14)
    # faceVarying: a different linear function per input triangle (discontinuous across edges)
    slopes = np.random.default_rng(0).normal(size=(len(triangles), 3, 2))
    corner_values = np.einsum("tkd,tdc->tkc", vertices[triangles], slopes)
    expected = np.einsum("fkd,fdc->fkc", result.vertices[result.triangles], slopes[result.parent])
    np.testing.assert_allclose(result.interpolate_corners(corner_values), expected, atol=1e-14)
    # data that does not interpolate takes a source's value
    ids = np.arange(len(vertices)) * 10
    nearest = result.interpolate_vertex(ids, nearest=True)
    np.testing.assert_array_equal(nearest[:len(vertices)], ids)
    assert np.all(np.isin(nearest, ids))
    assert np.all(np.isin(result.interpolate_corners(np.stack([ids[t] for t in triangles]), nearest=True),
                          ids[triangles][result.parent]))


def test_bad_bounds_are_errors():
    vertices, triangles = _grid(1)
    for bad in ({"max_area": 0.0}, {"max_variation": -1.0}, {"max_depth": -1}, {"min_samples": 0}):
        with pytest.raises(ValueError, match="refine"):
            refine(vertices, triangles, **bad)
    with pytest.raises(ValueError, match="one row per sample"):
        refine(vertices, triangles, sample_triangle=[0, 1], sample_barycentric=[[0.1, 0.1]], sample_value=[1.0, 1.0])

    from usdrelight.stages.materials import DEFAULTS, _check_parameters

    for name, value in (("refine_max_depth", -1), ("refine_max_depth", 1.5), ("refine_max_depth", 99),
                        ("refine_max_area", "big"), ("refine_variance", -0.1), ("refine_min_pixels", 0)):
        with pytest.raises(InputError, match=f"materials.{name}"):
            _check_parameters(dict(DEFAULTS, **{name: value}))


# ------------------------------------------------------------------------------------------------
# the materials stage on the sample: the refined topology over the authored one
# ------------------------------------------------------------------------------------------------

WALL = "/Room/Geometry/WallLeft"


def _decorate_wall(geometry_path) -> dict:
    """Author on the sample's (estimated) left wall: left-handed winding (the same triangles: each
    face reversed), a uniform primvar, an indexed uniform one, a vertex primvar linear in the
    position, a faceVarying one that is discontinuous across faces, faceVarying normals, a
    materialBind face subset with its own material and a point subset. returns the authored truth."""
    layer = Sdf.Layer.FindOrOpen(os.fspath(geometry_path))
    stage = Usd.Stage.Open(layer)
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(WALL))
    points = np.asarray(mesh.GetPointsAttr().Get(), dtype=np.float64)
    faces = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(), dtype=np.int64).reshape(-1, 3)[:, [0, 2, 1]]
    mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(faces.ravel().astype(np.int32)))
    mesh.CreateOrientationAttr(UsdGeom.Tokens.leftHanded)
    n = len(faces)
    truth = {"points": points, "faces": faces, "slope": np.array([[0.5, -1.0], [2.0, 0.25], [-0.75, 1.5]])}
    api = UsdGeom.PrimvarsAPI(mesh)
    truth["uniform"] = np.arange(n, dtype=np.float32) * 0.5
    api.CreatePrimvar("faceValue", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.uniform).Set(truth["uniform"])
    truth["labels"], truth["label_index"] = ["plaster", "paint"], np.arange(n) % 2
    indexed = api.CreatePrimvar("finish", Sdf.ValueTypeNames.TokenArray, UsdGeom.Tokens.uniform)
    indexed.Set(truth["labels"])
    indexed.SetIndices(Vt.IntArray.FromNumpy(truth["label_index"].astype(np.int32)))
    api.CreatePrimvar("pointValue", Sdf.ValueTypeNames.Float2Array, UsdGeom.Tokens.vertex).Set(
        Vt.Vec2fArray.FromNumpy((points @ truth["slope"]).astype(np.float32)))
    corner_points = points[faces]  # (n, 3, 3)
    truth["corner"] = lambda p, face: p @ truth["slope"] + 10.0 * face[..., None]
    api.CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying).Set(
        Vt.Vec2fArray.FromNumpy(truth["corner"](corner_points, np.repeat(np.arange(n)[:, None], 3, 1))
                                .reshape(-1, 2).astype(np.float32)))
    normal = np.cross(points[faces[0, 1]] - points[faces[0, 0]], points[faces[0, 2]] - points[faces[0, 0]])
    truth["normal"] = normal / np.linalg.norm(normal)
    mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(np.tile(truth["normal"], (3 * n, 1)).astype(np.float32)))
    mesh.SetNormalsInterpolation(UsdGeom.Tokens.faceVarying)
    truth["subset_faces"] = np.arange(0, n, 3)
    subset = UsdGeom.Subset.CreateGeomSubset(mesh, "Panel", UsdGeom.Tokens.face,
                                             Vt.IntArray.FromNumpy(truth["subset_faces"].astype(np.int32)),
                                             familyName="materialBind")
    UsdGeom.Subset.SetFamilyType(mesh, "materialBind", UsdGeom.Tokens.nonOverlapping)
    paint = UsdShade.Material.Define(stage, "/Room/Looks/Paint")
    shader = UsdShade.Shader.Define(stage, "/Room/Looks/Paint/Surface")
    shader.CreateIdAttr("UsdPreviewSurface")
    shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(0.2, 0.6, 0.2))
    paint.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    UsdShade.MaterialBindingAPI.Apply(subset.GetPrim()).Bind(paint)
    truth["subset_points"] = np.unique(faces[:4])
    UsdGeom.Subset.CreateGeomSubset(mesh, "Corner", UsdGeom.Tokens.point,
                                    Vt.IntArray.FromNumpy(truth["subset_points"].astype(np.int32)), familyName="pins")
    layer.Save()
    return truth


def test_refined_topology_composes_validates_and_carries_primvars_and_subsets(processed_room, tmp_path):
    from usdrelight.scene.scene_mesh import SceneMesh
    from usdrelight.pipeline import process
    from usdrelight.render import bridge
    from usdrelight.usd import triangle_ids
    from usdrelight.usd.capture import read_capture
    from usdrelight.usd.validate import validate

    copy = tmp_path / "room"
    shutil.copytree(processed_room, copy)
    truth = _decorate_wall(copy / "geometry.usda")
    assert [f for f in validate(copy / "stage.usda") if f.severity == "error"] == []
    result = process(copy / "stage.usda", stages=["materials"],
                     parameters={"materials.iterations": 0, "materials.preview": False})
    figures = result.outcomes[0].report.figures["refinement"]
    assert WALL in figures and figures[WALL]["triangles_after"] > figures[WALL]["triangles_before"] == 84
    stage = Usd.Stage.Open(os.fspath(result.result_path))
    prim = stage.GetPrimAtPath(WALL)
    mesh = UsdGeom.Mesh(prim)
    assert prim.HasAPI("RelightRefinedMeshAPI")
    api = UsdGeom.PrimvarsAPI(mesh)
    parent_face = np.asarray(api.GetPrimvar("relight:parentFace").Get())
    faces = np.asarray(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)
    points = np.asarray(mesh.GetPointsAttr().Get(), dtype=np.float64)
    assert set(np.asarray(mesh.GetFaceVertexCountsAttr().Get()).tolist()) == {3} and len(faces) == len(parent_face)
    np.testing.assert_array_equal(points[:len(truth["points"])], truth["points"])  # the authored points stay

    # geometry: the refined faces tile each authored face (areas) and lie inside it
    source_areas = triangle_areas(truth["points"][truth["faces"]])
    areas = triangle_areas(points[faces])
    np.testing.assert_allclose(np.bincount(parent_face, areas, len(source_areas)), source_areas, rtol=1e-5)
    # parentBarycentric: rows = the refined face's corners as authored, columns = the parent's corners
    # in the radiance proxy's order (right-handed: this left-handed face re-wound)
    barycentric = np.asarray(api.GetPrimvar("relight:parentBarycentric").Get(), dtype=np.float64).reshape(-1, 3, 3)
    lifted = np.einsum("fck,fkd->fcd", barycentric, truth["points"][truth["faces"][parent_face][:, [0, 2, 1]]])
    np.testing.assert_allclose(lifted, points[faces], atol=1e-5)
    assert mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded  # each face wound as its parent
    assert np.all((_face_normals(points[faces]) * _face_normals(truth["points"][truth["faces"][parent_face]]))
                  .sum(axis=1) > 0)

    # primvars: uniform exact, indexed uniform re-indexed, vertex and faceVarying interpolated
    np.testing.assert_array_equal(np.asarray(api.GetPrimvar("faceValue").Get()), truth["uniform"][parent_face])
    finish = api.GetPrimvar("finish")
    np.testing.assert_array_equal(np.asarray(finish.GetIndices()), truth["label_index"][parent_face])
    assert list(finish.Get()) == truth["labels"]
    np.testing.assert_allclose(np.asarray(api.GetPrimvar("pointValue").Get()), points @ truth["slope"], atol=1e-5)
    st = np.asarray(api.GetPrimvar("st").Get()).reshape(-1, 3, 2)
    np.testing.assert_allclose(st, truth["corner"](points[faces], np.repeat(parent_face[:, None], 3, 1)), atol=1e-4)
    normals = np.asarray(mesh.GetNormalsAttr().Get())
    assert len(normals) == 3 * len(faces) and mesh.GetNormalsInterpolation() == UsdGeom.Tokens.faceVarying
    np.testing.assert_allclose(normals, np.broadcast_to(truth["normal"], normals.shape), atol=1e-6)
    albedo = api.GetPrimvar("relight:albedo")
    assert len(albedo.Get()) == len(faces) and albedo.GetInterpolation() == UsdGeom.Tokens.uniform

    # GeomSubsets: the face subset holds the refined faces of its faces (same area), the point
    # subset its points and the new points between them
    panel = UsdGeom.Subset(stage.GetPrimAtPath(f"{WALL}/Panel"))
    panel_faces = np.asarray(panel.GetIndicesAttr().Get())
    np.testing.assert_array_equal(panel_faces, np.flatnonzero(np.isin(parent_face, truth["subset_faces"])))
    assert areas[panel_faces].sum() == pytest.approx(source_areas[truth["subset_faces"]].sum(), rel=1e-5)
    pins = set(np.asarray(UsdGeom.Subset(stage.GetPrimAtPath(f"{WALL}/Corner")).GetIndicesAttr().Get()).tolist())
    assert set(truth["subset_points"].tolist()) <= pins
    hull = np.isin(truth["faces"][parent_face], truth["subset_points"]).all(axis=1)  # faces inside the subset's faces
    assert hull.any() and set(faces[hull].ravel().tolist()) <= pins

    # numbering: the capture reader, the bridge and the proxies agree on the composed stage
    scene = SceneMesh.from_capture(read_capture(stage))
    offsets = triangle_ids.mesh_offsets(stage)
    assert [offsets[p] for p in scene.mesh_paths] + [offsets[""]] == scene.mesh_offsets.tolist()
    estimated = triangle_ids.estimated_triangles(stage)
    assert estimated.sum() == sum(scene.mesh_offsets[i + 1] - scene.mesh_offsets[i]
                                  for i, m in enumerate(read_capture(stage).meshes) if m.role == "estimate")
    parent_triangle = np.asarray(api.GetPrimvar("relight:parentTriangle").Get())
    assert parent_triangle.max() == 83 and np.all(np.diff(parent_triangle) >= 0)
    # the lineage indexes the radiance stage's proxy (world-space triangle soup of the modelled mesh)
    from usdrelight.usd import radiance_variants

    probe = "/Room/Capture/Probes/morning"
    with radiance_variants.probe_selected(stage, probe):
        proxy = UsdGeom.Mesh(stage.GetPrimAtPath(radiance_variants.proxy_group(stage, probe).AppendChild("WallLeft")))
        proxy_corners = np.asarray(proxy.GetPointsAttr().Get(), dtype=np.float64).reshape(-1, 3, 3)
    world = np.array(mesh.ComputeLocalToWorldTransform(Usd.TimeCode.Default()))
    np.testing.assert_allclose(np.einsum("fck,fkd->fcd", barycentric, proxy_corners[parent_triangle]),
                               points[faces] @ world[:3, :3] + world[3, :3], atol=1e-5)
    scene_dict = bridge.build_scene(stage, camera="/Room/Capture/Views/morning", width=16, height=12, spp=1)
    shapes = scene_dict[bridge.META_KEY]["shapes"]
    wall_ids = np.concatenate([ids for key, ids in shapes.items() if key.startswith("Room_Geometry_WallLeft")])
    start, end = offsets[WALL], offsets[WALL] + len(faces)
    np.testing.assert_array_equal(np.sort(wall_ids), np.arange(start, end))  # two shapes: the subset and the rest
    panel_shape = next(ids for key, ids in shapes.items() if key.endswith("Panel"))
    np.testing.assert_array_equal(np.sort(panel_shape), start + panel_faces)

    layer = copy / "stage.usdrelight" / "materials.usda"
    assert [f for f in validate(layer) if f.severity == "error"] == []
    assert [f for f in validate(result.result_path) if f.severity == "error"] == []
