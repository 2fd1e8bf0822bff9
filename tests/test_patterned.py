"""Patterned surfaces (issue 5 §2-4; paper 5.1, 5.2.1): the red wall of the quick sample in stripes
of two known albedos, against the generator's per-pixel truth (Mitsuba's albedo AOV), no mocks."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest
from pxr import Usd, UsdGeom, UsdShade

from usdrelight.reflectance import texel_albedo
from usdrelight.usd.validate import validate

VIEWS = ("morning", "evening", "night")
#: The quick sample at twice its image size (160 x 120 px, 16 spp): a 0.3 m stripe is then 4-7
#: pixels wide in the views that see the wall. At the plain quick size (80 x 60) it is 2-4 pixels,
#: and the map is about twice as coarse (measured there: median error 0.13-0.16 against the
#: constant's 0.29; patterned share 0.35, of the blue wall 0.13).
SCALE = 2.0


@pytest.fixture(scope="module")
def patterned_room(tmp_path_factory):
    """The quick patterned capture, processed through calibrate, radiance and materials (once)."""
    from usdrelight.pipeline import process
    from usdrelight.samplegen.room import generate_room

    started = time.perf_counter()
    stage = generate_room(tmp_path_factory.mktemp("patterned") / "room", seed=3, quick=True, scale=SCALE,
                          patterned=True)
    generated = time.perf_counter()
    result = process(stage, stages=["calibrate", "radiance", "materials"], parameters={"materials.preview": False})
    print(f"\ngenerated in {generated - started:.1f} s, processed in {time.perf_counter() - generated:.1f} s")
    report = next(o.report for o in result.outcomes if o.name == "materials")
    return stage.parent, Usd.Stage.Open(os.fspath(result.result_path)), report


def _material(stage: Usd.Stage, cluster: str) -> UsdShade.Material:
    return UsdShade.Material(stage.GetDefaultPrim().GetChild("RelightMaterials").GetChild(cluster))


def _wall_pixels(folder, stage: Usd.Stage, view: str):
    """(RayHits of the pixel centres of ``view`` on the composed stage, first triangle id of the
    wall, (h * w,) bool: pixels on the red wall both here and in the generator's truth)."""
    from usdrelight.scene.raycast import RayCaster
    from usdrelight.scene.scene_mesh import SceneMesh
    from usdrelight.io.exr import read_exr
    from usdrelight.optics.camera import pixel_rays_world
    from usdrelight.samplegen import scoring
    from usdrelight.usd.capture import read_capture

    capture = read_capture(stage)
    scene = SceneMesh.from_capture(capture)
    wall = scene.mesh_paths.index("/Room/Geometry/WallLeft")
    first, last = scene.mesh_offsets[wall], scene.mesh_offsets[wall + 1]
    camera = next(v for v in capture.views if v.path.endswith(f"/{view}"))
    width, height = camera.image_size
    ys, xs = np.mgrid[0:height, 0:width]
    pixels = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], axis=1)
    hits = RayCaster(scene).intersect(*pixel_rays_world(pixels, camera.camera.intrinsics(width, height),
                                                        camera.camera.camera_rotation, camera.camera.camera_center))
    truth = scoring.load_truth(folder)
    entry = next(m for m in truth["meshes"] if m["name"] == "WallLeft")
    true_triangle = read_exr(folder / "truth" / f"{view}_view_triangle.exr").channels["triangle"].ravel()
    on_wall = (hits.triangle >= first) & (hits.triangle < last) & (true_triangle >= entry["triangle_offset"]) & (
        true_triangle < entry["triangle_offset"] + entry["triangle_count"])
    return hits, first, on_wall


def _wall_lookup(folder, stage: Usd.Stage, view: str):
    """Per pixel of ``view`` on the red wall: the authored map looked up at the authored st
    (interpolated with the pixel's hit barycentrics on the refined wall), the true albedo, and the
    coherent constant."""
    from usdrelight.io.exr import read_exr

    hits, first, on_wall = _wall_pixels(folder, stage, view)
    # the authored st of each hit triangle's corners (faceVarying, all faces triangles), interpolated
    mesh = stage.GetPrimAtPath("/Room/Geometry/WallLeft")
    st = np.asarray(UsdGeom.PrimvarsAPI(mesh).GetPrimvar("relight:albedoSt").ComputeFlattened()).reshape(-1, 3, 2)
    local = hits.triangle[on_wall] - first
    u, v = hits.barycentric[on_wall, :1], hits.barycentric[on_wall, 1:]
    pixel_st = (1 - u - v) * st[local, 0] + u * st[local, 1] + v * st[local, 2]
    texture = UsdShade.Shader(_material(stage, "red_wall").GetPrim().GetChild("AlbedoTexture"))
    image = read_exr(texture.GetInput("file").Get().resolvedPath).rgb()
    surface = UsdShade.Shader(_material(stage, "red_wall").GetPrim().GetChild("PreviewSurface"))
    constant = np.asarray(surface.GetInput("diffuseColor").GetAttr().Get())
    true = read_exr(folder / "truth" / f"{view}_view_albedo.exr").rgb().reshape(-1, 3)[on_wall]
    return texel_albedo.lookup(image, pixel_st), true, constant


def test_the_striped_wall_is_patterned_and_the_plain_clusters_are_not(patterned_room):
    _, _, report = patterned_room
    shares = {name: round(report.figures[name]["patterned_share"], 3) for name in ("red_wall", "blue_wall", "white_box")}
    print(shares)
    assert report.figures["red_wall"]["patterned"]
    assert not report.figures["blue_wall"]["patterned"] and not report.figures["white_box"]["patterned"]


#: Median |ρ_map − ρ_true| over the red wall's pixels of every view that sees it (RGB channels
#: pooled). Measured 0.074 (night view 0.064 over 7914 pixels, morning 0.136 over 2051; the evening
#: view does not see the wall), against 0.303 for the coherent constant. What remains is the photos'
#: path-tracing noise (16 spp: the map carries each pixel's noise, as the paper's per-pixel estimate
#: does), stripe edges blurred over one pixel, and triangles whose own ρ_t is off (the per-triangle E
#: the paper keeps "for noise reduction": no coherence corrects a patterned triangle).
MAP_TOLERANCE = 0.10


def test_the_diffuse_map_matches_the_true_albedo_per_pixel(patterned_room):
    folder, stage, _ = patterned_room
    rows, pooled, pooled_constant = [], [], []
    for view in VIEWS:
        looked_up, true, constant = _wall_lookup(folder, stage, view)
        if not len(true):
            continue
        pooled.append(np.abs(looked_up - true))
        pooled_constant.append(np.abs(constant - true))
        rows.append(f"{view}: map {np.median(pooled[-1]):.3f}, constant {np.median(pooled_constant[-1]):.3f} "
                    f"({len(true)} pixels)")
    error, constant_error = np.median(np.concatenate(pooled)), np.median(np.concatenate(pooled_constant))
    print(f"median |ρ - ρ_true| on the red wall: map {error:.3f}, constant {constant_error:.3f}; " + "; ".join(rows))
    assert error < MAP_TOLERANCE
    assert error < 0.4 * constant_error


def test_the_bridge_renders_the_map(patterned_room):
    """The USD -> Mitsuba bridge reads the texture through primvars:relight:albedoSt: Mitsuba's albedo
    AOV of the result stage on the wall matches the truth as the direct look-up does."""
    from usdrelight.io.exr import read_exr
    from usdrelight.render import bridge

    folder, stage, _ = patterned_room
    looked_up, true, _ = _wall_lookup(folder, stage, "night")
    width, height = read_exr(folder / "truth" / "night_view_albedo.exr").rgb().shape[1::-1]
    scene = bridge.build_scene(stage, camera="/Room/Capture/Views/night", width=width, height=height, spp=4,
                               integrator={"type": "aov", "aovs": "albedo:albedo"})
    rendered = bridge.render(scene, 4)
    _, _, on_wall = _wall_pixels(folder, stage, "night")
    error = np.median(np.abs(rendered.reshape(-1, 3)[on_wall] - true))
    print(f"bridge albedo AOV on the red wall: median error {error:.3f} (direct look-up "
          f"{np.median(np.abs(looked_up - true)):.3f})")
    assert error < MAP_TOLERANCE


def test_the_material_reads_the_map_and_the_stage_validates(patterned_room):
    folder, stage, _ = patterned_room
    surface = UsdShade.Shader(_material(stage, "red_wall").GetPrim().GetChild("PreviewSurface"))
    diffuse = surface.GetInput("diffuseColor")
    source, output, _ = diffuse.GetConnectedSource()
    texture = UsdShade.Shader(source.GetPrim())
    assert texture.GetIdAttr().Get() == "UsdUVTexture" and output == "rgb"
    assert texture.GetInput("sourceColorSpace").Get() == "raw"
    reader = UsdShade.Shader(texture.GetInput("st").GetConnectedSource()[0].GetPrim())
    assert reader.GetIdAttr().Get() == "UsdPrimvarReader_float2"
    assert reader.GetInput("varname").Get() == "relight:albedoSt"
    assert diffuse.GetAttr().Get() is not None  # the coherent constant stays as the fallback value
    primvar = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/Room/Geometry/WallLeft")).GetPrimvar("relight:albedoSt")
    assert primvar.GetInterpolation() == UsdGeom.Tokens.faceVarying
    assert UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/Room/Geometry/WallLeft")).GetPrimvar("relight:albedo")
    for plain in ("blue_wall", "white_box"):
        shader = UsdShade.Shader(_material(stage, plain).GetPrim().GetChild("PreviewSurface"))
        assert not shader.GetInput("diffuseColor").HasConnectedSource()
    out = folder / "stage.usdrelight"
    for layer in (out / "materials.usda", out / "result.usda"):
        assert [f for f in validate(layer) if f.severity == "error"] == [], layer


def test_texel_albedo_is_the_triangle_albedo_times_the_relative_radiance():
    """texel_albedo on known arrays: ρ_texel = ρ_t · L_texel / L̄_t, unmeasured texels ρ_t, and the map looked up at a triangle's corner st is its corner's."""
    from usdrelight.radiance.texel_atlas import pack

    atlas = pack(np.array([4, 2]))
    vertices = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 0, 1], [1, 0, 1], [0, 1, 1]]], dtype=np.float64)
    texel, triangle, points = texel_albedo.texel_points(atlas, vertices)
    radiance = np.repeat(1.0 + points[:, :1], 3, axis=1)  # L = 1 + x
    measured = triangle == 0  # the second triangle's view saw nothing
    rho_t = np.array([[0.5, 0.4, 0.3], [0.2, 0.2, 0.2]])
    rho = texel_albedo.diffuse_map(atlas, texel, triangle, radiance, measured, rho_t).reshape(-1, 3)[texel]
    sampled = (triangle == 0) & ~atlas.texel_mirrored.ravel()[texel]
    mean = radiance[sampled].mean(axis=0)
    assert np.allclose(rho[triangle == 0], rho_t[0] * radiance[triangle == 0] / mean, atol=1e-6)
    assert np.allclose(rho[triangle == 1], rho_t[1])
    corner_st = atlas.corner_uvs()
    looked_up = texel_albedo.lookup(texel_albedo.diffuse_map(atlas, texel, triangle, radiance, measured, rho_t),
                                    corner_st[0])
    assert np.allclose(looked_up, rho_t[0] * (1.0 + vertices[0, :, :1]) / mean, atol=1e-6)
