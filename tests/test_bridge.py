"""USD stage -> Mitsuba bridge: analytic renders, sensor rays, the sample's truth, radiance emitters."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest

import usdrelight  # noqa: F401  (schemas)
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade, Vt

from usdrelight.radiance.texel_atlas import pack
from usdrelight.io.exr import read_exr, write_exr
from usdrelight.optics.camera import look_at_rotation, pixel_rays_world
from usdrelight.optics.latlong import directions_to_latlong_pixels
from usdrelight.render import bridge
from usdrelight.usd import radiance_outputs, triangle_ids
from usdrelight.usd import tokens

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "samples" / "room"
#: Relative tolerance of low-spp Monte Carlo means over many pixels.
MC_TOLERANCE = 0.03


# ---------------------------------------------------------------------------------------------
# small stages
# ---------------------------------------------------------------------------------------------

def _stage(tmp_path: Path, name: str = "scene.usda") -> Usd.Stage:
    stage = Usd.Stage.CreateNew(os.fspath(tmp_path / name))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/World").GetPrim())
    return stage


def _quad(stage, path, half=5.0, y=0.0):
    """A square in the plane y = ``y``, normal +Y (two triangles)."""
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr([(-half, y, -half), (-half, y, half), (half, y, half), (half, y, -half)])
    mesh.CreateFaceVertexCountsAttr([4])
    mesh.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    return mesh


def _diffuse_material(stage, path, albedo):
    material = UsdShade.Material.Define(stage, path)
    shader = UsdShade.Shader.Define(stage, f"{path}/Surface")
    shader.CreateIdAttr("UsdPreviewSurface")
    shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*albedo))
    material.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    return material


def _camera(stage, path, center, target, *, focal=20.0, aperture=(36.0, 27.0), up=(0.0, 1.0, 0.0)):
    camera = UsdGeom.Camera.Define(stage, path)
    camera.CreateFocalLengthAttr(focal)
    camera.CreateHorizontalApertureAttr(aperture[0])
    camera.CreateVerticalApertureAttr(aperture[1])
    camera.CreateClippingRangeAttr(Gf.Vec2f(0.01, 1000.0))
    rotation = look_at_rotation(np.asarray(center, float), np.asarray(target, float), np.asarray(up, float))
    matrix = np.eye(4)
    matrix[:3, :3], matrix[3, :3] = rotation.T, center
    camera.AddTransformOp().Set(Gf.Matrix4d(matrix.tolist()))
    return camera


# ---------------------------------------------------------------------------------------------
# analytic renders
# ---------------------------------------------------------------------------------------------

def _plane_under_a_constant_dome(tmp_path: Path):
    """(stage, albedo, L): a diffuse plane under a constant DomeLight of radiance L, seen by /World/Cam;
    every pixel on the plane is ρ L (it sees the dome's whole upper hemisphere: E = π L)."""
    stage = _stage(tmp_path)
    albedo, radiance = np.array([0.2, 0.5, 0.8]), 1.5
    plane = _quad(stage, "/World/Plane", half=50.0)
    UsdShade.MaterialBindingAPI.Apply(plane.GetPrim()).Bind(_diffuse_material(stage, "/World/Mat", albedo))
    UsdLux.DomeLight.Define(stage, "/World/Sky").CreateIntensityAttr(radiance)
    _camera(stage, "/World/Cam", (0.0, 2.0, 0.0), (0.0, 0.0, -1.0))
    return stage, albedo, radiance


def test_diffuse_plane_under_a_constant_dome_renders_albedo_times_radiance(tmp_path):
    stage, albedo, radiance = _plane_under_a_constant_dome(tmp_path)
    scene = bridge.build_scene(stage, camera="/World/Cam", width=24, height=18, spp=64,
                               integrator={"type": "path", "max_depth": 3})
    image = bridge.render(scene, 64, seed=1)
    np.testing.assert_allclose(image[12:].reshape(-1, 3).mean(axis=0), albedo * radiance, rtol=MC_TOLERANCE)


def _corner_form_factor(a: float, b: float, c: float) -> float:
    """Form factor point -> parallel a x b rectangle at height c above one of its corners."""
    x, y = a / c, b / c
    return (x / math.hypot(1, x) * math.atan(y / math.hypot(1, x))
            + y / math.hypot(1, y) * math.atan(x / math.hypot(1, y))) / (2 * math.pi)


def test_rect_light_gives_the_irradiance_formula_on_a_plane(tmp_path):
    stage = _stage(tmp_path)
    albedo, L, width, height, distance = 0.6, 4.0, 1.0, 0.6, 0.8
    plane = _quad(stage, "/World/Plane", half=5.0)
    UsdShade.MaterialBindingAPI.Apply(plane.GetPrim()).Bind(_diffuse_material(stage, "/World/Mat", (albedo,) * 3))
    light = UsdLux.RectLight.Define(stage, "/World/Light")
    light.CreateWidthAttr(width)
    light.CreateHeightAttr(height)
    light.CreateIntensityAttr(L)
    light.AddTranslateOp().Set(Gf.Vec3d(0, distance, 0))
    light.AddRotateXOp().Set(-90.0)  # local -Z (emission) -> world -Y
    _camera(stage, "/World/Cam", (1.2, 0.6, 0.0), (0.0, 0.0, 0.0), focal=300.0)
    scene = bridge.build_scene(stage, camera="/World/Cam", width=32, height=24, spp=256,
                               integrator={"type": "direct"})
    image = bridge.render(scene, 256, seed=2)
    irradiance = math.pi * L * 4 * _corner_form_factor(width / 2, height / 2, distance)
    measured = image[10:14, 14:18].mean()
    assert measured == pytest.approx(albedo / math.pi * irradiance, rel=MC_TOLERANCE)


def test_dome_latlong_orientation_matches_the_openexr_convention(tmp_path):
    """A lat-long texture encoding its own pixel position, seen in 6 directions."""
    W, H = 64, 32
    xs, ys = np.meshgrid((np.arange(W) + 0.5) / W, (np.arange(H) + 0.5) / H)
    write_exr(tmp_path / "sky.exr", np.dstack([xs, ys, np.full_like(xs, 0.5)]).astype(np.float32))
    stage = _stage(tmp_path)
    dome = UsdLux.DomeLight.Define(stage, "/World/Sky")
    dome.CreateTextureFileAttr(Sdf.AssetPath("sky.exr"))
    dome.CreateTextureFormatAttr(UsdLux.Tokens.latlong)
    directions = np.array([[1, 0.2, 0], [0, 0.3, 1], [-1, -0.1, 0.1], [0.3, 0.4, -1], [0.5, 0.8, 0.2], [0.2, -0.7, 0.5]])
    for k, d in enumerate(directions):
        up = (0.0, 0.0, 1.0) if abs(d[1]) > 0.9 else (0.0, 1.0, 0.0)
        _camera(stage, f"/World/Cam{k}", (0.0, 0.0, 0.0), d, focal=500.0, aperture=(2.0, 2.0), up=up)
        image = bridge.render(bridge.build_scene(stage, camera=f"/World/Cam{k}", width=3, height=3, spp=4), 4)
        expected = directions_to_latlong_pixels(d[None], W, H)[0] / (W, H)
        np.testing.assert_allclose(image[1, 1, :2], expected, atol=1.5 / H)


@pytest.mark.parametrize("normalize", [True, False])
def test_distant_light_irradiance_is_intensity_exposure_colour_cos(tmp_path, normalize):
    """UsdLux DistantLight on a diffuse plane: E = intensity · 2^exposure · color · cos θ with
    ``normalize`` (the angle only spreads it), π sin²(angle / 2) times that without; the plane's
    radiance is ρ E / π."""
    stage = _stage(tmp_path)
    albedo = 0.7
    plane = _quad(stage, "/World/Plane", half=50.0)
    UsdShade.MaterialBindingAPI.Apply(plane.GetPrim()).Bind(_diffuse_material(stage, "/World/Mat", (albedo,) * 3))
    light = UsdLux.DistantLight.Define(stage, "/World/Sun")
    intensity, exposure, color, angle, tilt = 3.0, -1.5, np.array([1.0, 0.6, 0.3]), 4.0, 35.0
    light.CreateIntensityAttr(intensity)
    light.CreateExposureAttr(exposure)
    light.CreateColorAttr(Gf.Vec3f(*color.tolist()))
    light.CreateAngleAttr(angle)
    light.CreateNormalizeAttr(normalize)
    light.AddRotateXOp().Set(-90.0 + tilt)  # local -Z (travel) -> world -Y tilted by θ = tilt
    _camera(stage, "/World/Cam", (0.0, 2.0, 0.0), (0.0, 0.0, -1.0))
    scene = bridge.build_scene(stage, camera="/World/Cam", width=16, height=12, spp=16,
                               integrator={"type": "direct"})
    image = bridge.render(scene, 16, seed=1)
    E = intensity * 2.0 ** exposure * color * math.cos(math.radians(tilt))
    if not normalize:
        E = E * math.pi * math.sin(math.radians(angle) / 2) ** 2
    np.testing.assert_allclose(image[8:].reshape(-1, 3).mean(axis=0), albedo * E / math.pi, rtol=1e-3)


def test_dome_light_radiance_is_intensity_exposure_colour(tmp_path):
    """A constant DomeLight's radiance is intensity · 2^exposure · color: a diffuse plane under it is
    ρ L (E = π L over its hemisphere)."""
    stage, albedo, radiance = _plane_under_a_constant_dome(tmp_path)
    dome = UsdLux.DomeLight(stage.GetPrimAtPath("/World/Sky"))
    dome.CreateExposureAttr(1.0)
    dome.CreateColorAttr(Gf.Vec3f(0.5, 1.0, 0.25))
    scene = bridge.build_scene(stage, camera="/World/Cam", width=24, height=18, spp=64,
                               integrator={"type": "path", "max_depth": 3})
    image = bridge.render(scene, 64, seed=1)
    expected = albedo * radiance * 2.0 * np.array([0.5, 1.0, 0.25])
    np.testing.assert_allclose(image[12:].reshape(-1, 3).mean(axis=0), expected, rtol=MC_TOLERANCE)


@pytest.mark.parametrize("up_axis", ["Y", "Z"])
def test_an_authored_dome_lights_the_stage_from_above_on_either_up_axis(tmp_path, up_axis):
    """usd/lighting_prims.author_dome with a lat-long texture bright (L) in the upper hemisphere and
    black below, on a Y-up and a Z-up stage: a plane facing up is lit by the whole bright
    hemisphere (radiance ρ L), a plane facing down by nothing. A dome not turned for Z up would
    light each by half."""
    from usdrelight.usd.lighting_prims import DOME_ROTATION, author_dome

    height, L, albedo = 16, 2.0, 0.5
    sky = np.zeros((height, 2 * height, 3), np.float32)
    sky[: height // 2] = L  # the lat-long's top rows: the +Y pole's hemisphere in its own frame
    write_exr(tmp_path / "sky.exr", sky)
    stage = _stage(tmp_path)
    UsdGeom.SetStageUpAxis(stage, up_axis)
    up = DOME_ROTATION[up_axis] @ np.array([0.0, 1.0, 0.0])
    assert np.allclose(up, [0, 0, 1] if up_axis == "Z" else [0, 1, 0])
    parent = UsdGeom.Xform.Define(stage, "/World/Rig")
    parent.AddRotateYOp().Set(30.0)  # a parent rotation the dome must undo
    author_dome(stage, Sdf.Path("/World/Rig/Sky"), "sky.exr", tokens.LIGHTING_ROLE_DISTANT)
    # two small one-sided planes through the origin: up-facing at +1 along the side axis, down-facing at -1
    side = np.array([1.0, 0.0, 0.0])
    tangent = np.cross(up, side)
    material = _diffuse_material(stage, "/World/Mat", (albedo,) * 3)
    for name, offset, normal in (("Up", 1.0, up), ("Down", -1.0, -up)):
        centre = offset * side
        a, b = 0.4 * side, 0.4 * tangent
        corners = [centre - a - b, centre + a - b, centre + a + b, centre - a + b]
        if np.dot(np.cross(corners[1] - corners[0], corners[2] - corners[0]), normal) < 0:
            corners = corners[::-1]
        mesh = UsdGeom.Mesh.Define(stage, f"/World/{name}")
        mesh.CreatePointsAttr([Gf.Vec3f(*map(float, c)) for c in corners])
        mesh.CreateFaceVertexCountsAttr([4])
        mesh.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
        UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)
        _camera(stage, f"/World/Cam{name}", centre + 2.0 * normal, centre, focal=200.0, aperture=(2.0, 2.0),
                up=tuple(side))
        image = bridge.render(bridge.build_scene(stage, camera=f"/World/Cam{name}", width=8, height=8, spp=256,
                                                 integrator={"type": "direct"}), 256, seed=3)
        centre_pixels = image[2:6, 2:6].reshape(-1, 3).mean(axis=0)
        if name == "Up":
            np.testing.assert_allclose(centre_pixels, albedo * L, rtol=0.05)
        else:
            assert centre_pixels.max() < 0.02 * albedo * L


def test_a_textured_emissive_surface_shows_its_texels_and_holes_hide_faces(tmp_path):
    """UsdPreviewSurface ``emissiveColor`` from a UsdUVTexture (raw EXR, st faceVarying): a black
    quad seen head-on shows the texel each pixel's st looks up (USD's t = 0 at the image's bottom
    row); a face listed in the mesh's ``holeIndices`` is not rendered."""
    colours = np.array([[(1, 0, 0), (0, 1, 0)], [(0, 0, 1), (1, 1, 0)]], np.float32)  # [top/bottom][left/right]
    texture = np.repeat(np.repeat(colours, 8, axis=0), 8, axis=1)  # 16 x 16: blocks wider than the bilinear blend
    write_exr(tmp_path / "emission.exr", texture)
    stage = _stage(tmp_path)
    mesh = UsdGeom.Mesh.Define(stage, "/World/Panel")  # two quads in z = 0 facing +Z: x in [-1, 0] and [0, 1]
    mesh.CreatePointsAttr([(-1, -1, 0), (0, -1, 0), (0, 1, 0), (-1, 1, 0), (1, -1, 0), (1, 1, 0)])
    mesh.CreateFaceVertexCountsAttr([4, 4])
    mesh.CreateFaceVertexIndicesAttr([0, 1, 2, 3, 1, 4, 5, 2])
    st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying)
    st.Set(Vt.Vec2fArray([(0, 0), (0.5, 0), (0.5, 1), (0, 1), (0.5, 0), (1, 0), (1, 1), (0.5, 1)]))
    material = UsdShade.Material.Define(stage, "/World/Emit")
    surface = UsdShade.Shader.Define(stage, "/World/Emit/Surface")
    surface.CreateIdAttr("UsdPreviewSurface")
    surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(0, 0, 0))
    reader = UsdShade.Shader.Define(stage, "/World/Emit/St")
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
    reader.CreateOutput("result", Sdf.ValueTypeNames.Float2)
    tex = UsdShade.Shader.Define(stage, "/World/Emit/Texture")
    tex.CreateIdAttr("UsdUVTexture")
    tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath("emission.exr"))
    tex.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("raw")
    tex.CreateInput("wrapS", Sdf.ValueTypeNames.Token).Set("clamp")
    tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(reader.ConnectableAPI(), "result")
    tex.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
    surface.CreateInput("emissiveColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(tex.ConnectableAPI(), "rgb")
    material.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)
    _camera(stage, "/World/Cam", (0.0, 0.0, 10.0), (0.0, 0.0, 0.0), focal=40.0, aperture=(8.0, 8.0))  # 2 x 2 units
    scene = bridge.build_scene(stage, camera="/World/Cam", width=8, height=8, spp=4,
                               integrator={"type": "direct"}, rfilter="box")
    image = bridge.render(scene, 4)
    # pixel rows 0-3 are the top (y > 0, t > 0.5: the image's top row), columns 0-3 the left (x < 0)
    quads = {(1, 1): colours[0, 0], (1, 5): colours[0, 1], (5, 1): colours[1, 0], (5, 5): colours[1, 1]}
    for (row, column), expected in quads.items():
        np.testing.assert_allclose(image[row:row + 2, column:column + 2].reshape(-1, 3).mean(axis=0), expected,
                                   atol=0.02)
    mesh.CreateHoleIndicesAttr([1])
    image = bridge.render(bridge.build_scene(stage, camera="/World/Cam", width=8, height=8, spp=4,
                                             integrator={"type": "direct"}, rfilter="box"), 4)
    assert image[:, 4:].max() == 0.0 and image[:, :4].max() > 0.5


# ---------------------------------------------------------------------------------------------
# cameras
# ---------------------------------------------------------------------------------------------

def test_sensor_rays_match_pixel_rays_world(tmp_path):
    import mitsuba as mi

    from usdrelight.usd.capture import CameraData, world_pose

    stage = _stage(tmp_path)
    camera = _camera(stage, "/World/Cam", (0.3, 1.2, 2.0), (-0.5, 0.8, -1.0), focal=24.0)
    width, height = 40, 30
    sensor = mi.load_dict(bridge.sensor_dict(camera.GetPrim(), width, height))
    rotation, center = world_pose(camera.GetPrim())
    data = CameraData("/World/Cam", 24.0, 36.0, 27.0, rotation, center)
    pixels = np.array([[0.5, 0.5], [20.0, 15.0], [39.5, 0.5], [3.25, 28.75], [39.9, 29.9]])
    position = mi.Point2f(mi.Float((pixels[:, 0] / width).astype(np.float32)),
                          mi.Float((pixels[:, 1] / height).astype(np.float32)))
    ray, _ = sensor.sample_ray(0.0, 0.5, position, mi.Point2f(0.5, 0.5))
    origins, directions = np.array(ray.o, dtype=np.float64).T, np.array(ray.d, dtype=np.float64).T
    _, expected = pixel_rays_world(pixels, data.intrinsics(width, height), rotation, center)
    np.testing.assert_allclose(directions, expected, atol=1e-5)
    # Mitsuba starts the ray on the near plane, on the same line through the centre
    along = origins - center
    np.testing.assert_allclose(along / np.linalg.norm(along, axis=1, keepdims=True), expected, atol=1e-4)


# ---------------------------------------------------------------------------------------------
# the sample room's ground truth
# ---------------------------------------------------------------------------------------------

needs_sample = pytest.mark.skipif(not (SAMPLE / "truth" / "truth.json").is_file(), reason="no sample room")


@pytest.fixture(scope="module")
def evening_truth_stage(tmp_path_factory):
    """The sample's true materials and lights (evening) written into a private copy of the sample."""
    import shutil

    from usdrelight.samplegen.room_truth_usd import write_truth_stage

    copy = tmp_path_factory.mktemp("truth") / "room"
    shutil.copytree(SAMPLE, copy, ignore=shutil.ignore_patterns("*.usdrelight", "results"))
    return Usd.Stage.Open(os.fspath(write_truth_stage(copy, "evening")))


def _blocks(image: np.ndarray, size: int) -> np.ndarray:
    h, w = image.shape[0] // size, image.shape[1] // size
    return image[:h * size, :w * size].reshape(h, size, w, size, -1).mean(axis=(1, 3))


@needs_sample
def test_truth_stage_render_matches_the_evening_input_image(evening_truth_stage):
    stage = evening_truth_stage
    reference = read_exr(SAMPLE / "images" / "evening_view.exr").rgb()  # 320 x 240
    scale = 4
    width, height = reference.shape[1] // scale, reference.shape[0] // scale
    scene = bridge.build_scene(stage, camera="/Room/Capture/Views/evening", width=width, height=height, spp=32)
    image = bridge.render(scene, 32, seed=3)
    rendered, truth = _blocks(image, 10), _blocks(_blocks(reference, scale), 10)
    relative = np.abs(rendered - truth) / np.maximum(truth, 1e-4)
    # measured: 3.9 % mean over 8 x 6 blocks of 10 x 10 pixels (80 x 60, 32 spp)
    assert relative.mean() < 0.07
    np.testing.assert_allclose(image.mean(axis=(0, 1)), reference.mean(axis=(0, 1)), rtol=0.03)


@needs_sample
def test_triangle_ids_agree_with_embree(evening_truth_stage):
    from usdrelight.scene.raycast import RayCaster, embree_available
    from usdrelight.scene.scene_mesh import SceneMesh
    from usdrelight.usd.capture import read_capture

    stage = evening_truth_stage
    width, height = 80, 60
    ids = bridge.render_triangle_ids(stage, "/Room/Capture/Views/evening", width, height)
    capture = read_capture(stage)
    view = next(v for v in capture.views if v.path == "/Room/Capture/Views/evening")
    xs, ys = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    origins, directions = pixel_rays_world(np.stack([xs.ravel(), ys.ravel()], 1), view.camera.intrinsics(width, height),
                                           view.camera.camera_rotation, view.camera.camera_center)
    caster = RayCaster(SceneMesh.from_capture(capture), backend="embree" if embree_available() else "numpy")
    expected = caster.intersect(origins, directions).triangle.reshape(height, width)
    assert (ids == expected).mean() > 0.99  # measured: 100 % of 80 x 60 pixels
    assert len(np.unique(ids)) > 50


# ---------------------------------------------------------------------------------------------
# back-projected radiance emitters
# ---------------------------------------------------------------------------------------------

def _radiance_stage(tmp_path: Path) -> tuple[Usd.Stage, np.ndarray, np.ndarray]:
    """A 2 x 2 grid of quads (8 triangles) with a proxy whose atlas gives each triangle a colour."""
    stage = _stage(tmp_path)
    points, faces = [], []
    for i in range(3):
        for j in range(3):
            points.append((i - 1.0, 0.0, j - 1.0))
    for i in range(2):
        for j in range(2):
            a, b, c, d = i * 3 + j, i * 3 + j + 1, (i + 1) * 3 + j + 1, (i + 1) * 3 + j
            faces += [a, b, c, d]
    mesh = UsdGeom.Mesh.Define(stage, "/World/Floor")
    mesh.CreatePointsAttr(points)
    mesh.CreateFaceVertexCountsAttr([4] * 4)
    mesh.CreateFaceVertexIndicesAttr(faces)
    from usdrelight.usd.capture import _read_mesh

    data = _read_mesh(mesh.GetPrim(), [])
    triangles = data.points_world[data.triangles]  # (8, 3, 3)
    atlas = pack(np.full(len(triangles), 8, dtype=np.int64))
    colours = np.random.default_rng(3).uniform(0.5, 3.0, size=(len(triangles), 3)).astype(np.float32)
    rgb = np.where(atlas.texel_triangle[..., None] >= 0, colours[np.maximum(atlas.texel_triangle, 0)], 0.0)
    write_exr(tmp_path / "atlas.exr", {"R": rgb[..., 0].astype(np.float32), "G": rgb[..., 1].astype(np.float32),
                                       "B": rgb[..., 2].astype(np.float32),
                                       "A": (atlas.texel_triangle >= 0).astype(np.float32)})
    probe = stage.DefinePrim("/World/Probe", tokens.LIGHT_PROBE)
    probe.CreateAttribute(tokens.RADIANCE_ATLAS, Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath("atlas.exr"))
    UsdGeom.Xform.Define(stage, f"/World/{tokens.RADIANCE_SCOPE}")
    stage.SetDefaultPrim(stage.GetPrimAtPath("/World"))
    variants = stage.GetPrimAtPath("/World").GetVariantSets().AddVariantSet(tokens.RADIANCE_VARIANT_SET)
    variants.AddVariant(tokens.RADIANCE_VARIANT_NONE)
    variants.AddVariant("Probe")
    variants.SetVariantSelection("Probe")
    with variants.GetVariantEditContext():
        proxy = UsdGeom.Mesh.Define(stage, f"/World/{tokens.RADIANCE_SCOPE}/Probe/Floor")
        proxy.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(triangles.reshape(-1, 3).astype(np.float32)))
        proxy.CreateFaceVertexCountsAttr([3] * len(triangles))
        proxy.CreateFaceVertexIndicesAttr(list(range(3 * len(triangles))))
        UsdGeom.PrimvarsAPI(proxy).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                  UsdGeom.Tokens.faceVarying).Set(
            Vt.Vec2fArray.FromNumpy(atlas.corner_uvs().reshape(-1, 2)))
        proxy.GetPrim().ApplyAPI(tokens.RADIANCE_PROXY_API)
        proxy.GetPrim().CreateRelationship(tokens.RADIANCE_SOURCE_MESH).SetTargets([Sdf.Path("/World/Floor")])
        proxy.GetPrim().CreateRelationship(tokens.RADIANCE_PROBE_REL).SetTargets([Sdf.Path("/World/Probe")])
    variants.SetVariantSelection(tokens.RADIANCE_VARIANT_NONE)
    stage.GetRootLayer().Save()
    return stage, colours, triangles



def test_radiance_emitter_texels_land_on_their_triangles(tmp_path):
    import mitsuba as mi

    stage, colours, triangles = _radiance_stage(tmp_path)
    emitters = bridge.radiance_emitters(stage, "/World/Probe")
    shapes = emitters.pop(bridge.META_KEY)["shapes"]
    assert list(shapes) == ["radiance_Probe"]  # one merged emitter, one-sided proxy
    np.testing.assert_array_equal(shapes["radiance_Probe"], np.arange(8))
    # look straight down at each triangle's centroid through a narrow camera
    centroids = triangles.mean(axis=1)
    sensor = {"type": "perspective", "fov": 1.0, "film": {"type": "hdrfilm", "width": 3, "height": 3,
                                                          "rfilter": {"type": "box"}},
              "sampler": {"type": "independent", "sample_count": 4}}
    for k, c in enumerate(centroids):
        scene = dict(type="scene", integrator={"type": "path", "max_depth": 1}, **{
            key: value for key, value in emitters.items()})
        scene["sensor"] = dict(sensor, to_world=mi.ScalarTransform4f().look_at(
            origin=[float(c[0]), 2.0, float(c[2])], target=[float(c[0]), 0.0, float(c[2])], up=[0, 0, 1]))
        image = bridge.render(scene, 4)
        np.testing.assert_allclose(image[1, 1], colours[k], rtol=1e-3)
    # the variant selection of the stage is left as it was
    holder = stage.GetPrimAtPath("/World")
    assert holder.GetVariantSets().GetVariantSelection(tokens.RADIANCE_VARIANT_SET) == tokens.RADIANCE_VARIANT_NONE


def test_probe_lights_replace_the_emitting_triangles_and_keep_global_ids(tmp_path):
    stage, colours, triangles = _radiance_stage(tmp_path)
    # without a position map / latlong the environment cannot be built: author a black one
    write_exr(tmp_path / "latlong.exr", np.ones((8, 16, 4), dtype=np.float32))
    write_exr(tmp_path / "position.exr", {"distant": np.zeros((8, 16), dtype=np.float32)})
    probe = stage.GetPrimAtPath("/World/Probe")
    probe.CreateAttribute(tokens.RADIANCE_LATLONG, Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath("latlong.exr"))
    probe.CreateAttribute(tokens.RADIANCE_POSITION_MAP, Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath("position.exr"))
    _camera(stage, "/World/Cam", (0.0, 3.0, 0.01), (0.0, 0.0, 0.0), focal=20.0, aperture=(36.0, 36.0))
    keep = np.array([0, 1, 2, 3])
    scene = bridge.build_scene(stage, camera="/World/Cam", width=16, height=16, spp=1, lights="/World/Probe",
                               emitter_triangles=keep)
    shapes = scene[bridge.META_KEY]["shapes"]
    np.testing.assert_array_equal(shapes["radiance_Probe"], keep)
    np.testing.assert_array_equal(shapes["World_Floor"], [4, 5, 6, 7])
    ids = bridge.render_triangle_ids(scene)
    assert set(np.unique(ids)) - {-1} == set(range(8))  # emitters and the remaining floor both map back


def test_sample_proxies_seen_from_the_input_view_reproduce_it(processed_room):
    """All triangles as back-projected emitters: the evening view sees its own radiance again."""
    stage = Usd.Stage.Open(os.fspath(processed_room / "stage.usdrelight" / "result.usda"))
    reference = _blocks(read_exr(SAMPLE / "images" / "evening_view.exr").rgb(), 4)
    scene = bridge.build_scene(stage, camera="/Room/Capture/Views/evening", width=80, height=60, spp=8,
                               lights="/Room/Capture/Probes/evening")
    image = bridge.render(scene, 8, seed=4)
    relative = np.abs(_blocks(image, 10) - _blocks(reference, 10)) / np.maximum(_blocks(reference, 10), 1e-4)
    assert relative.mean() < 0.05  # measured: 1.5 %


def test_an_unsupported_texture_node_falls_back_to_the_documented_default(tmp_path, caplog):
    """A UsdPreviewSurface whose diffuseColor comes from a node the bridge cannot translate renders
    with the default diffuse albedo and says so (a warning naming the material and the node)."""
    import logging

    stage = Usd.Stage.CreateInMemory()
    material = UsdShade.Material.Define(stage, "/Looks/Odd")
    surface = UsdShade.Shader.Define(stage, "/Looks/Odd/Surface")
    surface.CreateIdAttr("UsdPreviewSurface")
    node = UsdShade.Shader.Define(stage, "/Looks/Odd/Noise")
    node.CreateIdAttr("ND_noise3d_color3")
    surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(node.ConnectableAPI(), "out")
    material.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
    with caplog.at_level(logging.WARNING):
        bsdf, emission, _ = bridge.material_bsdf(material)
    assert "/Looks/Odd" in caplog.text and "Noise" in caplog.text
    assert emission is None
    assert bsdf["type"] == "diffuse"
    np.testing.assert_allclose(bsdf["reflectance"]["value"], bridge.DEFAULT_ALBEDO)


def test_per_triangle_albedo_override_renders_each_triangle_with_its_value(tmp_path):
    """Two triangles of one plane with different albedos under a constant dome L: each renders ρ_t·L."""
    stage = Usd.Stage.CreateNew(os.fspath(tmp_path / "plane.usda"))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    mesh = UsdGeom.Mesh.Define(stage, "/World/Plane")
    mesh.CreatePointsAttr([(-1, 0, -1), (1, 0, -1), (1, 0, 1), (-1, 0, 1)])
    mesh.CreateFaceVertexCountsAttr([3, 3])
    mesh.CreateFaceVertexIndicesAttr([0, 2, 1, 0, 3, 2])  # normals +Y
    dome = UsdLux.DomeLight.Define(stage, "/World/Sky")
    dome.CreateIntensityAttr(1.0)
    camera = UsdGeom.Camera.Define(stage, "/World/Camera")
    camera.CreateFocalLengthAttr(10.0)
    camera.CreateHorizontalApertureAttr(20.0)
    camera.CreateVerticalApertureAttr(20.0)
    camera.AddTranslateOp().Set((0.0, 1.2, 0.0))
    camera.AddRotateXOp().Set(-90.0)  # look down -Y
    stage.GetRootLayer().Save()
    albedo = {"/World/Plane": np.array([[0.2, 0.2, 0.2], [0.7, 0.7, 0.7]])}
    scene = bridge.build_scene(stage, camera="/World/Camera", width=32, height=32, spp=64, albedo=albedo)
    image = bridge.render(scene, 64, seed=0)
    ids = bridge.render_triangle_ids(scene)
    for triangle, value in enumerate((0.2, 0.7)):
        inside = ids == triangle
        assert inside.sum() > 50
        assert np.mean(image[inside]) == pytest.approx(value, rel=0.05)


# ---------------------------------------------------------------------------------------------
# relighting additions: Lambertian estimates, virtual objects, rigs
# ---------------------------------------------------------------------------------------------

def _estimate_like_material(stage, path, albedo):
    """What the materials stage authors: specular workflow with a black specular colour."""
    material = _diffuse_material(stage, path, albedo)
    shader = UsdShade.Shader(stage.GetPrimAtPath(f"{path}/Surface"))
    shader.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(1.0)
    shader.CreateInput("specularColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(0, 0, 0))
    shader.CreateInput("useSpecularWorkflow", Sdf.ValueTypeNames.Int).Set(1)
    return material


def test_a_preview_surface_without_specular_renders_lambertian(tmp_path):
    """ρ L under a constant dome at grazing view angles: Mitsuba's principled BSDF (Disney diffuse)
    would not give it (measured: 37 % off here), so the estimates must become ``diffuse``."""
    stage = _stage(tmp_path)
    albedo, radiance = np.array([0.6, 0.1, 0.08]), 2.0
    plane = _quad(stage, "/World/Plane", half=50.0)
    UsdShade.MaterialBindingAPI.Apply(plane.GetPrim()).Bind(_estimate_like_material(stage, "/World/Mat", albedo))
    UsdLux.DomeLight.Define(stage, "/World/Sky").CreateIntensityAttr(radiance)
    _camera(stage, "/World/Cam", (0.0, 0.5, 0.0), (0.0, 0.0, -6.0))  # grazing: ~5° above the plane
    scene = bridge.build_scene(stage, camera="/World/Cam", width=24, height=18, spp=64,
                               integrator={"type": "path", "max_depth": 3})
    image = bridge.render(scene, 64, seed=4)
    np.testing.assert_allclose(image[12:].reshape(-1, 3).mean(axis=0), albedo * radiance, rtol=MC_TOLERANCE)


def test_a_virtual_sphere_renders_at_its_pose_with_its_material(tmp_path):
    """A diffuse sphere under a constant dome (no other geometry) has radiance ρ L everywhere it is
    seen, and covers the analytic solid angle of a sphere of radius r at distance d."""
    stage = _stage(tmp_path)
    albedo, radiance, radius, distance = 0.7, 1.0, 0.5, 4.0
    sphere = UsdGeom.Sphere.Define(stage, "/World/Ball")
    sphere.CreateRadiusAttr(radius / 2.0)
    sphere.AddTranslateOp().Set(Gf.Vec3d(1.0, 2.0, -distance))
    sphere.AddScaleOp().Set(Gf.Vec3f(2.0, 2.0, 2.0))  # the radius is scaled by the xform
    UsdShade.MaterialBindingAPI.Apply(sphere.GetPrim()).Bind(_diffuse_material(stage, "/World/Mat", (albedo,) * 3))
    UsdLux.DomeLight.Define(stage, "/World/Sky").CreateIntensityAttr(radiance)
    focal, aperture, width = 50.0, 36.0, 96
    _camera(stage, "/World/Cam", (1.0, 2.0, 0.0), (1.0, 2.0, -1.0), focal=focal, aperture=(aperture, aperture))
    scene = bridge.build_scene(stage, camera="/World/Cam", width=width, height=width, spp=16)
    ids = bridge.render_triangle_ids(scene)
    pixel = aperture / width / focal  # pixel size at unit depth (radians, small angles)
    expected_pixels = math.pi * (radius / math.sqrt(distance**2 - radius**2)) ** 2 / pixel**2
    assert np.sum(ids == bridge.VIRTUAL_ID) == pytest.approx(expected_pixels, rel=0.05)
    image = bridge.render(scene, 16, seed=5)
    inside = ids == bridge.VIRTUAL_ID
    assert image[inside].mean() == pytest.approx(albedo * radiance, rel=MC_TOLERANCE)


def test_virtual_meshes_keep_the_capture_numbering(tmp_path):
    """A mesh marked relight:role = virtual (even before the set in stage order) gets no capture ids."""
    stage = _stage(tmp_path)
    virtual = _quad(stage, "/World/AVirtual", half=0.5, y=0.5)
    virtual.GetPrim().ApplyAPI(tokens.MATERIAL_API)
    virtual.GetPrim().CreateAttribute(tokens.ROLE, Sdf.ValueTypeNames.Token).Set(tokens.ROLE_VIRTUAL)
    _quad(stage, "/World/Set", half=5.0)
    assert triangle_ids.mesh_offsets(stage) == {"/World/Set": 0, "": 2}
    _camera(stage, "/World/Cam", (0.0, 3.0, 0.0), (0.0, 0.0, 0.0), up=(0.0, 0.0, -1.0))
    ids = bridge.render_triangle_ids(stage, "/World/Cam", 32, 24)
    assert set(np.unique(ids)) == {bridge.VIRTUAL_ID, 0, 1}
    assert ids[12, 16] == bridge.VIRTUAL_ID


def test_light_roots_keep_only_the_rig_lights(tmp_path):
    """Two rigs: with light_roots = [rig A], the plane receives rig A's irradiance formula only."""
    stage = _stage(tmp_path)
    albedo, L, width, height, distance = 0.6, 4.0, 1.0, 0.6, 0.8
    plane = _quad(stage, "/World/Plane", half=5.0)
    UsdShade.MaterialBindingAPI.Apply(plane.GetPrim()).Bind(_diffuse_material(stage, "/World/Mat", (albedo,) * 3))
    for rig, intensity in (("A", L), ("B", 10 * L)):
        UsdGeom.Xform.Define(stage, f"/World/{rig}").GetPrim().ApplyAPI(tokens.LIGHTING_RIG_API)
        light = UsdLux.RectLight.Define(stage, f"/World/{rig}/Light")
        light.CreateWidthAttr(width)
        light.CreateHeightAttr(height)
        light.CreateIntensityAttr(intensity)
        light.AddTranslateOp().Set(Gf.Vec3d(0, distance, 0))
        light.AddRotateXOp().Set(-90.0)
    UsdLux.DomeLight.Define(stage, "/World/Sky").CreateIntensityAttr(100.0)  # in no rig: off too
    _camera(stage, "/World/Cam", (1.2, 0.6, 0.0), (0.0, 0.0, 0.0), focal=300.0)
    scene = bridge.build_scene(stage, camera="/World/Cam", width=32, height=24, spp=256,
                               integrator={"type": "direct"}, light_roots=["/World/A"])
    image = bridge.render(scene, 256, seed=2)
    irradiance = math.pi * L * 4 * _corner_form_factor(width / 2, height / 2, distance)
    assert image[10:14, 14:18].mean() == pytest.approx(albedo / math.pi * irradiance, rel=MC_TOLERANCE)


def test_a_virtual_object_with_an_unsupported_material_renders_the_default_and_warns(tmp_path, caplog):
    """A MaterialX surface (not UsdPreviewSurface) on a virtual object: the documented fallback,
    diffuse DEFAULT_ALBEDO, renders ρ L under a constant dome, with a warning naming the material."""
    import logging

    stage = _stage(tmp_path)
    material = UsdShade.Material.Define(stage, "/World/Looks/Standard")
    shader = UsdShade.Shader.Define(stage, "/World/Looks/Standard/Surface")
    shader.CreateIdAttr("ND_standard_surface_surfaceshader")
    material.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    sphere = UsdGeom.Sphere.Define(stage, "/World/Ball")
    sphere.AddTranslateOp().Set(Gf.Vec3d(0.0, 0.0, -4.0))
    UsdShade.MaterialBindingAPI.Apply(sphere.GetPrim()).Bind(material)
    UsdLux.DomeLight.Define(stage, "/World/Sky").CreateIntensityAttr(2.0)
    _camera(stage, "/World/Cam", (0.0, 0.0, 0.0), (0.0, 0.0, -1.0), focal=50.0, aperture=(36.0, 36.0))
    with caplog.at_level(logging.WARNING):
        scene = bridge.build_scene(stage, camera="/World/Cam", width=48, height=48, spp=16)
    assert "/World/Looks/Standard" in caplog.text and "not supported" in caplog.text
    ids = bridge.render_triangle_ids(scene)
    image = bridge.render(scene, 16, seed=6)
    assert image[ids == bridge.VIRTUAL_ID].mean() == pytest.approx(bridge.DEFAULT_ALBEDO[0] * 2.0, rel=MC_TOLERANCE)


def test_refined_meshes_look_the_atlas_up_where_their_parents_do(processed_room):
    """The materials stage may refine estimated meshes after the radiance stage (RelightRefinedMeshAPI):
    the renderer's emitters and radiance_atlas then map every refined triangle into its parent's
    atlas cell. Checked geometrically: the st at each triangle's centroid equals the st of that
    world point in the proxy triangle that contains it (found by a point-in-triangle search)."""
    from usdrelight.scene.scene_mesh import SceneMesh
    from usdrelight.usd.capture import read_capture

    stage = Usd.Stage.Open(os.fspath(processed_room / "stage.usdrelight" / "result.usda"))
    probe = "/Room/Capture/Probes/relight"
    atlas = radiance_outputs.radiance_atlas(stage, probe).atlas
    scene = SceneMesh.from_capture(read_capture(stage))
    refined = 0
    for proxy in radiance_outputs.proxy_meshes(stage, probe):
        ids = scene.triangle_ids(proxy.source)
        refined += len(ids) != len(proxy.triangles)
        centroid = scene.centroids[ids]
        corners = proxy.points[proxy.triangles]  # (k, 3, 3)
        e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
        normal = np.cross(e1, e2)
        offset = centroid[:, None] - corners[None, :, 0]  # (t, k, 3)
        u = np.einsum("tkj,kj->tk", np.cross(offset, e2[None]), normal) / np.einsum("kj,kj->k", normal, normal)
        v = np.einsum("tkj,kj->tk", np.cross(e1[None], offset), normal) / np.einsum("kj,kj->k", normal, normal)
        height = np.abs(np.einsum("tkj,kj->tk", offset, normal)) / np.linalg.norm(normal, axis=1)
        inside = (u >= -1e-6) & (v >= -1e-6) & (u + v <= 1 + 1e-6) & (height < 1e-5)
        assert inside.any(axis=1).all()
        parent = np.argmax(inside, axis=1)
        rows = np.arange(len(ids))
        w = np.stack([1 - u[rows, parent] - v[rows, parent], u[rows, parent], v[rows, parent]], axis=1)
        expected = np.einsum("tj,tjk->tk", w, proxy.st[parent])
        np.testing.assert_allclose(atlas.corner_st[ids].mean(axis=1), expected, atol=1e-5)
    print(f"{refined} refined mesh(es) checked against their proxies")


def test_render_without_lighting_renders_a_plain_stage_under_its_own_lights(tmp_path, capsys):
    """``usdrelight render`` on a stage with no ``lighting`` VariantSet (any USD scene): its own UsdLux
    lights, here a constant dome over a diffuse plane (:func:`_plane_under_a_constant_dome`: ρ L)."""
    from usdrelight import cli
    from usdrelight.io.exr import read_exr

    stage, albedo, radiance = _plane_under_a_constant_dome(tmp_path)
    stage.GetRootLayer().Save()
    out = tmp_path / "render.exr"
    assert cli.main(["render", stage.GetRootLayer().realPath, "--camera", "/World/Cam", "-o", str(out),
                     "--spp", "64", "--resolution", "24", "18", "-q"]) == 0
    assert "the stage's own lights" in capsys.readouterr().out
    image = read_exr(out).rgb()
    np.testing.assert_allclose(image[12:].reshape(-1, 3).mean(axis=0), albedo * radiance, rtol=MC_TOLERANCE)
