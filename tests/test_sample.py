"""The synthetic room sample: capture contract, ground truth consistency, Mitsuba conventions.

One quick generation (small images, few samples) is shared by the module; two more check
determinism and the seed.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

import usdrelight  # noqa: F401 - registers the schemas
from usdrelight.io.exr import exr_size, read_exr
from usdrelight.optics.camera import Intrinsics, look_at_rotation, pixel_rays_world
from usdrelight.samplegen import SAMPLES, generate_room, raytrace
from usdrelight.samplegen import room_scene as scene
from usdrelight.samplegen.ellipse import sphere_outline_ellipse
from usdrelight.usd import tokens

#: Tolerances (named, see STYLE.md).
SENSOR_RAY_TOLERANCE = 1e-5  # unit directions and origin-to-line distances
CORRESPONDENCE_RAY_TOLERANCE = 1e-3  # metres: reflected pixel ray to its scene point
OUTLINE_TOLERANCE_PX = 0.5
AOV_POSITION_TOLERANCE = 1e-4  # metres (float32 ray tracing in a 4 m room)

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def sample(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("room_seed0")
    lines: list[str] = []
    stage_path = generate_room(out, seed=0, quick=True, progress=lines.append)
    assert stage_path == out / "stage.usda"
    assert lines and "room: done" in lines[-1]
    return out


@pytest.fixture(scope="module")
def truth(sample) -> dict:
    return json.loads((sample / "truth" / "truth.json").read_text())


@pytest.fixture(scope="module")
def stage(sample):
    from pxr import Usd

    return Usd.Stage.Open(str(sample / "stage.usda"))


def _pose(camera: dict) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(camera["rotation"]), np.asarray(camera["center"])


def _intrinsics(data: dict) -> Intrinsics:
    return Intrinsics(**data)


def _probe_points(stage, name: str) -> tuple[np.ndarray, np.ndarray]:
    prim = stage.GetPrimAtPath(f"/Room/Capture/Probes/{name}")
    scene_points = np.asarray(prim.GetAttribute(tokens.SCENE_POINTS).Get(), dtype=np.float64)
    image_points = np.asarray(prim.GetAttribute(tokens.IMAGE_POINTS).Get(), dtype=np.float64)
    return scene_points, image_points


# --- the capture contract -------------------------------------------------------------------


def test_registry_exposes_room():
    assert SAMPLES["room"] is generate_room


def test_stage_layers_and_metadata(sample, stage):
    from pxr import Sdf, UsdGeom

    assert stage.GetDefaultPrim().GetPath() == Sdf.Path("/Room")
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert list(stage.GetRootLayer().subLayerPaths) == ["lighting.usda", "capture.usda", "geometry.usda"]
    assert stage.GetPrimAtPath("/Room").GetTypeName() == "Xform"
    capture_layer = Sdf.Layer.FindOrOpen(str(sample / "capture.usda"))
    for layer in (stage.GetRootLayer(), capture_layer):  # plain readers see probes as Xforms
        assert list(dict(layer.pseudoRoot.GetInfo("fallbackPrimTypes"))["RelightLightProbe"]) == ["Xform"]
    assert capture_layer.GetPrimAtPath("/Room").specifier == Sdf.SpecifierOver


def test_probes_views_and_images(sample, stage, truth):
    from pxr import UsdGeom

    probes = list(stage.GetPrimAtPath("/Room/Capture/Probes").GetChildren())
    assert [p.GetName() for p in probes] == ["morning", "evening", "night", "relight"]
    usages = [p.GetAttribute(tokens.USAGE).Get() for p in probes]
    assert usages.count(tokens.USAGE_ESTIMATE) == 3 and usages.count(tokens.USAGE_RELIGHT) == 1
    for probe in probes:
        assert probe.IsA(tokens.LIGHT_PROBE)
        assert probe.GetAttribute(tokens.SPHERE_RADIUS).Get() == pytest.approx(0.05)
        assert tuple(probe.GetAttribute(tokens.REFLECTANCE).Get()) == pytest.approx((0.9, 0.9, 0.9))
        # Unknowns stay unauthored: they are what the pipeline estimates or detects.
        assert not probe.GetAttribute(tokens.SPHERE_CENTER_PIXEL).HasAuthoredValue()
        assert not probe.GetAttribute(tokens.SPHERE_RADIUS_PIXELS).HasAuthoredValue()
        assert not UsdGeom.Xformable(probe).GetOrderedXformOps()
        scene_points, image_points = _probe_points(stage, probe.GetName())
        assert len(scene_points) == len(image_points) >= 20

        camera_prim = stage.GetPrimAtPath(probe.GetRelationship(tokens.CAMERA_REL).GetTargets()[0])
        camera = UsdGeom.Camera(camera_prim)
        assert camera_prim.IsA(UsdGeom.Camera) and not camera.GetOrderedXformOps()  # pose unknown
        probe_truth = truth["probes"][probe.GetName()]
        image = sample / probe.GetAttribute(tokens.IMAGE).Get().path
        width, height = exr_size(image)
        assert (width, height) == (probe_truth["intrinsics"]["width"], probe_truth["intrinsics"]["height"])
        assert camera.GetFocalLengthAttr().Get() == pytest.approx(probe_truth["intrinsics"]["focal_length"], rel=1e-6)
        assert camera.GetHorizontalApertureAttr().Get() / camera.GetVerticalApertureAttr().Get() == pytest.approx(width / height)

        view_prim = stage.GetPrimAtPath(probe.GetRelationship(tokens.INPUT_VIEW_REL).GetTargets()[0])
        assert view_prim.HasAPI(tokens.CAPTURE_API)
        view = UsdGeom.Camera(view_prim)
        view_image = sample / view_prim.GetAttribute(tokens.IMAGE).Get().path
        vw, vh = exr_size(view_image)
        assert view.GetHorizontalApertureAttr().Get() / view.GetVerticalApertureAttr().Get() == pytest.approx(vw / vh)
        matrix = np.asarray(view.ComputeLocalToWorldTransform(0.0))
        view_truth = truth["views"][probe.GetName()]
        np.testing.assert_allclose(matrix, view_truth["camera"]["usd_matrix"], atol=1e-9)
        rgb = read_exr(view_image).rgb()
        assert np.isfinite(rgb).all() and rgb.mean() > 0


def test_usdrelight_validate_finds_no_errors(sample):
    from usdrelight.usd.validate import validate

    errors = [str(f) for f in validate(sample / "stage.usda") if f.severity == "error"]
    assert not errors


def test_meshes_carry_clusters_not_albedo(stage, truth):
    from pxr import UsdGeom

    meshes = [p for p in stage.GetPrimAtPath("/Room/Geometry").GetChildren()]
    assert [m.GetName() for m in meshes] == [m["name"] for m in truth["meshes"]]
    roles = {}
    for prim in meshes:
        assert prim.HasAPI(tokens.MATERIAL_API)
        cluster = prim.GetAttribute(tokens.MATERIAL_CLUSTER).Get()
        roles[cluster] = prim.GetAttribute(tokens.ROLE).Get()
        color = np.asarray(UsdGeom.Mesh(prim).GetDisplayColorAttr().Get())
        np.testing.assert_allclose(color, 0.5)
    assert roles["blue_wall"] == roles["white_box"] == tokens.ROLE_ESTIMATE
    assert roles["ceiling_light"] == roles["floor"] == tokens.ROLE_NEUTRAL


def test_mesh_normals_face_into_the_room():
    for surface in scene.build_room_surfaces():
        centroids = surface.vertices[surface.triangles].mean(axis=1)
        probes = centroids + 0.01 * surface.normals
        assert np.all(probes > scene.ROOM_MIN) and np.all(probes < scene.ROOM_MAX), surface.name
        if surface.name != "Floor":  # the floor runs on under the box (hidden there)
            assert np.all(scene._distance_to_box(probes) > 0.0), surface.name


# --- ground truth consistency ---------------------------------------------------------------


def _reflect_off_sphere(origins, directions, center, radius):
    """First hit of rays on a sphere and the mirror-reflected directions (float64, analytic)."""
    offset = origins - center
    b = np.sum(offset * directions, axis=1)
    c = np.sum(offset * offset, axis=1) - radius**2
    disc = b * b - c
    assert np.all(disc > 0), "a correspondence pixel ray misses the true sphere"
    t = -b - np.sqrt(disc)
    hit = origins + t[:, None] * directions
    normal = (hit - center) / radius
    reflected = directions - 2.0 * np.sum(directions * normal, axis=1)[:, None] * normal
    return hit, reflected


@pytest.mark.parametrize("name", ["morning", "evening", "night", "relight"])
def test_correspondences_reflect_through_true_sphere(stage, truth, name):
    probe = truth["probes"][name]
    scene_points, image_points = _probe_points(stage, name)
    rotation, center = _pose(probe["camera"])
    origins, directions = pixel_rays_world(image_points, _intrinsics(probe["intrinsics"]), rotation, center)
    hit, reflected = _reflect_off_sphere(origins, directions, np.asarray(probe["sphere_center"]), probe["sphere_radius"])
    to_point = scene_points - hit
    along = np.sum(to_point * reflected, axis=1)
    miss = np.linalg.norm(to_point - along[:, None] * reflected, axis=1)
    assert np.all(along > 0)
    assert miss.max() < CORRESPONDENCE_RAY_TOLERANCE
    # Points on room geometry only, spread over the disc (not all in one spot).
    assert np.all(scene_points >= np.asarray(truth["room"]["min"]) - 1e-4)
    assert np.all(scene_points <= np.asarray(truth["room"]["max"]) + 1e-4)
    assert np.ptp(image_points, axis=0).min() > 0.8 * probe["outline_ellipse"]["axes"][1]


@pytest.mark.parametrize("name", ["morning", "relight"])
def test_reflections_exr_agrees_with_correspondences(sample, stage, truth, name):
    channels = read_exr(sample / truth["probes"][name]["reflections"]).channels
    position = np.stack([channels[k] for k in "XYZ"], axis=-1).astype(np.float64)
    scene_points, image_points = _probe_points(stage, name)
    cols, rows = np.floor(image_points).astype(int).T
    assert np.all(channels["hit"][rows, cols] == 1) and np.all(channels["sphere"][rows, cols] == 1)
    assert np.all(channels["distant"][rows, cols] == 0) and np.all(channels["triangle"][rows, cols] >= 0)
    for (row, col), point in zip(zip(rows, cols), scene_points):
        centre = position[row, col]
        neighbours = position[row - 1:row + 2, col - 1:col + 2].reshape(-1, 3)
        spread = np.linalg.norm(neighbours - centre, axis=1).max()
        assert np.linalg.norm(point - centre) <= spread + 1e-3


@pytest.mark.parametrize("name", ["morning", "evening", "night", "relight"])
def test_outline_ellipse_matches_traced_sphere_mask(sample, truth, name):
    probe = truth["probes"][name]
    mask = read_exr(sample / probe["reflections"]).channels["sphere"] > 0.5
    e = probe["outline_ellipse"]
    ellipse = sphere_outline_ellipse(
        _intrinsics(probe["intrinsics"]), *_pose(probe["camera"]), np.asarray(probe["sphere_center"]), probe["sphere_radius"]
    )
    assert ellipse.center == pytest.approx(tuple(e["center"])) and ellipse.axes == pytest.approx(tuple(e["axes"]))
    height, width = mask.shape
    pixels = raytrace.pixel_centres(width, height)
    radial = np.sqrt(ellipse.implicit(pixels)).reshape(height, width)
    margin = OUTLINE_TOLERANCE_PX / ellipse.axes[1]
    assert mask[radial < 1.0 - margin].all()
    assert not mask[radial > 1.0 + margin].any()
    # Moments of the traced mask: centre and area-equivalent radius within a fraction of a pixel.
    rows, cols = np.nonzero(mask)
    assert np.hypot(cols.mean() + 0.5 - e["center"][0], rows.mean() + 0.5 - e["center"][1]) < 0.25
    assert math.sqrt(mask.sum() / math.pi) == pytest.approx(math.sqrt(e["axes"][0] * e["axes"][1]), abs=0.25)
    # The sphere fills about two thirds of the image height, without touching the border.
    assert 0.55 < 2 * e["axes"][1] / height < 0.8
    assert mask[0].sum() == mask[-1].sum() == mask[:, 0].sum() == mask[:, -1].sum() == 0


def test_ellipse_of_centred_sphere_is_the_tangent_circle():
    intrinsics = Intrinsics(100.0, 24.0, 24.0, 200, 200)
    center = np.array([0.0, 1.0, 2.0])
    sphere = np.array([0.0, 1.0, 1.0])
    ellipse = sphere_outline_ellipse(intrinsics, look_at_rotation(center, sphere), center, sphere, 0.05)
    expected = intrinsics.pixel_focal[0] * math.tan(math.asin(0.05))
    assert ellipse.center == pytest.approx((100.0, 100.0))
    assert ellipse.axes == pytest.approx((expected, expected))


def test_sphere_placement_and_camera_distance(truth):
    for probe in truth["probes"].values():
        center = np.asarray(probe["sphere_center"])
        assert 0.3 <= scene.nearest_surface_distance(center) <= 0.6
        distance = np.linalg.norm(np.asarray(probe["camera"]["center"]) - center)
        assert distance == pytest.approx(probe["camera_distance"]) and 0.5 <= distance <= 1.5


def test_view_truth_albedo_and_triangles(sample, truth):
    offsets = [(m["triangle_offset"], m["triangle_count"], m["cluster"]) for m in truth["meshes"]]
    for name, view in truth["views"].items():
        triangle = read_exr(sample / view["triangle"]).channels["triangle"].astype(np.int64)
        albedo = read_exr(sample / view["albedo"]).rgb()
        assert triangle.max() < truth["triangle_count"] and (triangle >= 0).mean() > 0.9
        mesh_of = np.full(triangle.shape, -1)
        for index, (offset, count, _) in enumerate(offsets):
            mesh_of[(triangle >= offset) & (triangle < offset + count)] = index
        # Interior pixels (the 3x3 neighbourhood on one mesh) see that mesh's true albedo.
        same = np.ones_like(mesh_of[1:-1, 1:-1], dtype=bool)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                same &= mesh_of[1 + dy:mesh_of.shape[0] - 1 + dy, 1 + dx:mesh_of.shape[1] - 1 + dx] == mesh_of[1:-1, 1:-1]
        inner = mesh_of[1:-1, 1:-1]
        for index, (_, _, cluster) in enumerate(offsets):
            pixels = same & (inner == index)
            if pixels.any():
                np.testing.assert_allclose(albedo[1:-1, 1:-1][pixels], np.broadcast_to(
                    truth["materials"][cluster]["albedo"], (pixels.sum(), 3)), atol=1e-4, err_msg=f"{name}: {cluster}")


# --- Mitsuba conventions --------------------------------------------------------------------


def _all_cameras(truth):
    for group in ("probes", "views"):
        for name, item in truth[group].items():
            yield f"{group}/{name}", _intrinsics(item["intrinsics"]), *_pose(item["camera"])


def test_mitsuba_sensor_rays_match_pixel_rays(truth):
    mi = raytrace.mitsuba()
    for label, intrinsics, rotation, center in _all_cameras(truth):
        sensor = mi.load_dict(raytrace.sensor_dict(intrinsics, rotation, center))
        pixels = np.concatenate([raytrace.pixel_centres(intrinsics.width, intrinsics.height)[::37],
                                 [[0.5, 0.5], [intrinsics.width - 0.5, intrinsics.height - 0.5], [3.25, 7.75]]])
        mi_origins, mi_directions = raytrace.sensor_rays(sensor, pixels, intrinsics)
        origins, directions = pixel_rays_world(pixels, intrinsics, rotation, center)
        np.testing.assert_allclose(mi_directions, directions, atol=SENSOR_RAY_TOLERANCE, err_msg=label)
        # Mitsuba starts its rays on the near plane: the origin must lie on our ray.
        offset = mi_origins - origins
        off_line = offset - np.sum(offset * directions, axis=1)[:, None] * directions
        assert np.abs(off_line).max() < SENSOR_RAY_TOLERANCE, label


def test_mitsuba_film_pixels_and_shape_index_aov(sample, truth):
    """A 1-spp render at pixel centres: the film's pixel (i, j) is our pixel (i + 0.5, j + 0.5),
    and shape_index (a registry id) + prim_index map to the truth triangle ids."""
    mi = raytrace.mitsuba()
    surfaces = scene.build_room_surfaces()
    view = truth["views"]["night"]
    intrinsics = _intrinsics(view["intrinsics"])
    rotation, center = _pose(view["camera"])
    sensor = raytrace.sensor_dict(intrinsics, rotation, center,
                                  sampler={"type": "stratified", "sample_count": 1, "jitter": False})
    geometry = mi.load_dict(scene.mitsuba_scene_dict(surfaces, None, None, sensor, integrator={
        "type": "aov", "aovs": "p:position,s:shape_index,i:prim_index"}))
    aov = np.array(mi.render(geometry, spp=1), dtype=np.float64)
    triangle = read_exr(sample / view["triangle"]).channels["triangle"].astype(np.int64)

    lookup = scene.triangle_lookup(geometry, surfaces)
    registry = np.rint(aov[..., 3]).astype(np.int64)
    aov_triangle = np.where(aov[..., 3] > 0, lookup[registry] + np.rint(aov[..., 4]).astype(np.int64), -1)
    assert (aov_triangle == triangle).mean() > 0.999

    origins, directions = pixel_rays_world(raytrace.pixel_centres(intrinsics.width, intrinsics.height), intrinsics,
                                           rotation, center)
    hits = raytrace.cast_rays(geometry, origins, directions)
    position = aov[..., :3].reshape(-1, 3)
    valid = hits["valid"]
    assert np.abs(position[valid] - hits["point"][valid]).max() < AOV_POSITION_TOLERANCE


# --- determinism ----------------------------------------------------------------------------


def test_same_seed_same_layers_other_seed_other_placements(sample, tmp_path):
    again = tmp_path / "again"
    other = tmp_path / "other"
    generate_room(again, seed=0, quick=True, spp=2)
    generate_room(other, seed=1, quick=True, spp=2)
    for layer in ("stage.usda", "geometry.usda", "capture.usda", "lighting.usda", "virtual_objects.usda"):
        assert (again / layer).read_bytes() == (sample / layer).read_bytes(), layer
    assert (other / "geometry.usda").read_bytes() == (sample / "geometry.usda").read_bytes()
    assert (other / "capture.usda").read_bytes() != (sample / "capture.usda").read_bytes()
    truth0 = json.loads((sample / "truth" / "truth.json").read_text())
    truth1 = json.loads((other / "truth" / "truth.json").read_text())
    for name in truth0["probes"]:
        assert truth0["probes"][name]["sphere_center"] != truth1["probes"][name]["sphere_center"]
        assert truth0["views"][name]["camera"]["center"] != truth1["views"][name]["camera"]["center"]


def test_envmap_lookup_convention_of_truth():
    """truth.json's ENVMAP_CONVENTION (lat-long lookup of a world direction) is Mitsuba's."""
    import drjit as dr

    mi = raytrace.mitsuba()
    condition = scene.CONDITIONS[0]
    hdri_path = scene.hdri_directory() / condition.hdri
    to_world = scene._envmap_to_world(condition.hdri_rotation_y)
    np.testing.assert_allclose(
        np.array(mi.ScalarTransform4f().rotate([0, 1, 0], condition.hdri_rotation_y).matrix), to_world, atol=1e-6
    )
    env = mi.load_dict({"type": "envmap", "filename": str(hdri_path), "to_world": mi.ScalarTransform4f(to_world.tolist())})
    hdri = read_exr(hdri_path).rgb()
    height, width = hdri.shape[:2]
    rng = np.random.default_rng(0)
    directions = rng.normal(size=(2000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    interaction = dr.zeros(mi.SurfaceInteraction3f, len(directions))
    interaction.wi = mi.Vector3f(*(-directions.T).astype(np.float32))  # eval reads -wi
    mitsuba_radiance = np.array(env.eval(interaction)).T
    local = directions @ to_world[:3, :3]  # inverse rotation
    u = (np.arctan2(local[:, 0], -local[:, 2]) / (2 * np.pi)) % 1.0
    t = np.arccos(np.clip(local[:, 1], -1, 1)) / np.pi
    ours = hdri[np.clip((t * height).astype(int), 0, height - 1), np.clip((u * width).astype(int), 0, width - 1)]
    relative = np.abs(ours - mitsuba_radiance).sum(1) / (np.abs(mitsuba_radiance).sum(1) + 1e-6)
    assert np.median(relative) < 0.05  # nearest texel against Mitsuba's bilinear lookup
