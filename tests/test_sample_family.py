"""The family of synthetic captures (issue 18, part A): every variant at quick quality.

Each variant is generated once per session; its truth is checked against facts the test derives
on its own: the stage's meshes and a numpy ray caster written here, Mitsuba's own conductor BSDF,
the HDRI's pixels, the rendered photographs.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

import usdrelight  # noqa: F401 - registers the schemas
from usdrelight.io.exr import read_exr
from usdrelight.optics.camera import Intrinsics, pixel_rays_world
from usdrelight.samplegen import SAMPLES, VARIANTS, generate_room
from usdrelight.samplegen.family import PROBE_FULL_SIZE, PROBE_RADIUS_PX, ROOM_DEPTH, ROOM_HEIGHT, ROOM_WIDTH, variant_layout
from usdrelight.usd import tokens

pytestmark = pytest.mark.slow

FAMILY = [name for name in VARIANTS if name != "room"]
#: Triangle-hit tolerance of the numpy ray caster (barycentric slack, and ray t > this, metres).
RAY_EPSILON = 1e-7
#: A sunlit triangle's pixels must be this many times brighter than its cluster's shaded pixels.
SUN_PATCH_CONTRAST = 3.0
#: Outline radius slack (pixels at full quality) for the ellipse's off-axis elongation.
RADIUS_SLACK_PX = 6.0


@pytest.fixture(scope="session")
def generated(tmp_path_factory):
    """{variant: folder}, each generated once (seed 0, quick) on first use."""
    cache: dict[str, Path] = {}

    def get(name: str) -> Path:
        if name not in cache:
            out = tmp_path_factory.mktemp(name.replace("-", "_"))
            assert SAMPLES[name](out, seed=0, quick=True) == out / "stage.usda"
            cache[name] = out
        return cache[name]

    return get


def _truth(folder: Path) -> dict:
    return json.loads((folder / "truth" / "truth.json").read_text())


def _stage(folder: Path):
    from pxr import Usd

    return Usd.Stage.Open(str(folder / "stage.usda"))


def _stage_triangles(stage) -> tuple[np.ndarray, list[str]]:
    """(n, 3, 3) world triangles of /Room/Geometry's meshes in stage order, and each mesh's name per triangle."""
    from pxr import UsdGeom

    triangles, names = [], []
    for prim in stage.GetPrimAtPath("/Room/Geometry").GetChildren():
        mesh = UsdGeom.Mesh(prim)
        points = np.asarray(mesh.GetPointsAttr().Get(), dtype=np.float64)
        counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get())
        assert np.all(counts == 3), prim.GetPath()
        faces = np.asarray(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)
        triangles.append(points[faces])
        names += [prim.GetName()] * len(faces)
    return np.concatenate(triangles), names


def _ray_blocked(origins: np.ndarray, directions: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(n,) bool: the ray hits any of the (m, 3, 3) triangles at t > RAY_EPSILON (Moller-Trumbore)."""
    v0, e1, e2 = triangles[:, 0], triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]
    blocked = np.zeros(len(origins), dtype=bool)
    for start in range(0, len(origins), 256):
        o, d = origins[start:start + 256, None], directions[start:start + 256, None]
        p = np.cross(d, e2)
        det = np.sum(e1 * p, axis=-1)
        ok = np.abs(det) > 1e-12
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s = o - v0
        u = np.sum(s * p, axis=-1) * inv
        q = np.cross(s, e1)
        v = np.sum(d * q, axis=-1) * inv
        t = np.sum(e2 * q, axis=-1) * inv
        hit = ok & (u >= -RAY_EPSILON) & (v >= -RAY_EPSILON) & (u + v <= 1 + RAY_EPSILON) & (t > 1e-6)
        blocked[start:start + 256] = hit.any(axis=1)
    return blocked


def _hdri_sun(light: dict) -> np.ndarray:
    """World direction towards the HDRI's brightest texel, by the lookup truth.json states (convention)."""
    from usdrelight.samplegen.room_scene import hdri_directory

    rgb = read_exr(hdri_directory() / light["hdri"]).rgb().astype(np.float64)
    height, width = rgb.shape[:2]
    y, x = np.unravel_index(np.argmax(rgb @ [0.2126, 0.7152, 0.0722]), (height, width))
    phi, theta = 2 * math.pi * (x + 0.5) / width, math.pi * (y + 0.5) / height
    local = np.array([math.sin(theta) * math.sin(phi), math.cos(theta), -math.sin(theta) * math.cos(phi)])
    return np.asarray(light["to_world"])[:3, :3] @ local


def _view_triangle_images(folder: Path, truth: dict) -> dict[str, np.ndarray]:
    return {name: read_exr(folder / view["triangle"]).channels["triangle"].astype(np.int64)
            for name, view in truth["views"].items()}


def _cluster_of_triangle(truth: dict) -> np.ndarray:
    clusters = np.empty(truth["triangle_count"], dtype=object)
    for mesh in truth["meshes"]:
        clusters[mesh["triangle_offset"]:mesh["triangle_offset"] + mesh["triangle_count"]] = mesh["cluster"]
    return clusters


# --- registry and command line ----------------------------------------------------------------


def test_registry_names_every_variant():
    assert SAMPLES["room"] is generate_room
    assert set(SAMPLES) == set(VARIANTS) >= {"room", "chrome", "closed", "locked-off", "daylight", "hidden-surface"}


def test_cli_lists_the_variants(capsys):
    from usdrelight.cli import main

    assert main(["sample", "--list"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert [line.split()[0] for line in lines] == list(SAMPLES)
    assert all(len(line.split(maxsplit=1)[1]) > 10 for line in lines)
    assert main(["sample"]) == 2  # no name: an input error, not a crash


def test_layouts_vary_with_the_seed_within_their_ranges():
    for name in FAMILY:
        sizes = []
        for seed in range(4):
            layout = variant_layout(name, seed)
            size = layout.room_max - layout.room_min
            assert ROOM_WIDTH[0] <= size[0] <= ROOM_WIDTH[1] and ROOM_DEPTH[0] <= size[2] <= ROOM_DEPTH[1]
            assert ROOM_HEIGHT[0] <= size[1] <= ROOM_HEIGHT[1]
            assert np.all(layout.box_min >= layout.room_min) and np.all(layout.box_max <= layout.room_max)
            sizes.append(tuple(size) + tuple(layout.box_min))
        assert len(set(sizes)) == 4, name
    assert variant_layout("room", 0) is variant_layout("room", 7)  # the sample's room never moves


def test_locked_off_is_an_option_of_every_variant():
    from usdrelight.samplegen.room_scene import Quality, place_all

    quality = Quality.make(quick=True, scale=1.0, spp=None)
    for name in ("chrome", "closed", "hidden-surface"):
        for locked, distinct in ((True, 1), (False, None)):
            poses = place_all(quality, 0, variant_layout(name, 0, locked_off=locked))
            centres = {tuple(np.round(p.view_pose.center, 9)) for p in poses.values()}
            assert (len(centres) == 1) if locked else (len(centres) == len(poses)), (name, locked)


# --- every variant: a valid capture whose truth agrees with its images -------------------------


@pytest.mark.parametrize("name", FAMILY)
def test_variant_is_a_valid_capture(generated, name):
    from usdrelight.usd.capture import read_capture

    folder = generated(name)
    errors = [str(f) for f in usdrelight.validate(folder / "stage.usda") if f.severity == "error"]
    assert not errors
    capture = read_capture(_stage(folder))
    truth = _truth(folder)
    assert truth["variant"] == name and truth["format_version"] == 1
    assert len(capture.probes) == len(truth["probes"]) == len(truth["conditions"])
    usages = [p["usage"] for p in truth["probes"].values()]
    assert usages.count("relight") == 1 and usages.count("estimate") >= 2


@pytest.mark.parametrize("name", FAMILY)
def test_correspondences_reflect_through_the_true_sphere_and_outline_fits(generated, name):
    """Every probe's clicks lie on the reflected pixel rays of the true sphere; its outline radius
    spans the family's range at full quality and the outline stays inside the photo."""
    folder = generated(name)
    truth = _truth(folder)
    stage = _stage(folder)
    for condition, probe in truth["probes"].items():
        prim = stage.GetPrimAtPath(probe["prim"])
        scene_points = np.asarray(prim.GetAttribute(tokens.SCENE_POINTS).Get(), dtype=np.float64)
        pixels = np.asarray(prim.GetAttribute(tokens.IMAGE_POINTS).Get(), dtype=np.float64)
        assert len(pixels) >= 20
        origins, directions = pixel_rays_world(pixels, Intrinsics(**probe["intrinsics"]),
                                               np.asarray(probe["camera"]["rotation"]), np.asarray(probe["camera"]["center"]))
        offset = origins - np.asarray(probe["sphere_center"])
        b = np.sum(offset * directions, axis=1)
        disc = b * b - (np.sum(offset * offset, axis=1) - probe["sphere_radius"] ** 2)
        assert np.all(disc > 0)
        hit = origins + (-b - np.sqrt(disc))[:, None] * directions
        normal = (hit - probe["sphere_center"]) / probe["sphere_radius"]
        reflected = directions - 2 * np.sum(directions * normal, axis=1)[:, None] * normal
        to_point = scene_points - hit
        miss = np.linalg.norm(to_point - np.sum(to_point * reflected, axis=1)[:, None] * reflected, axis=1)
        assert miss.max() < 1e-3, condition

        mask = read_exr(folder / probe["reflections"]).channels["sphere"] > 0.5
        size = probe["intrinsics"]["height"]
        radius_full = math.sqrt(mask.sum() / math.pi) * PROBE_FULL_SIZE / size
        assert PROBE_RADIUS_PX[0] - RADIUS_SLACK_PX <= radius_full <= PROBE_RADIUS_PX[1] + RADIUS_SLACK_PX, condition
        assert not (mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any()), condition
        rows, cols = np.nonzero(mask)
        assert np.hypot(cols.mean() - size / 2, rows.mean() - size / 2) > 0.02 * size, condition  # off-centre


@pytest.mark.parametrize("name", FAMILY)
def test_view_pixel_counts_and_unobserved_clusters(generated, name):
    folder = generated(name)
    truth = _truth(folder)
    cluster_of = _cluster_of_triangle(truth)
    from usdrelight.stages.materials import PARAMETERS

    # the input views only: the relighting view is the comparison photo, never estimated from
    counts: dict[str, int] = {}
    for condition, image in _view_triangle_images(folder, truth).items():
        if truth["conditions"][condition]["usage"] != "estimate":
            continue
        clusters, number = np.unique(cluster_of[image[image >= 0]], return_counts=True)
        for cluster, n in zip(clusters, number):
            counts[cluster] = counts.get(cluster, 0) + int(n)
    for cluster, entry in truth["materials"].items():
        assert entry["view_pixel_count"] == counts.get(cluster, 0), cluster
    estimated = {c for c, e in truth["materials"].items() if e["role"] == "estimate"}
    observable = PARAMETERS["min_pixels"].default  # the materials stage's rule for "unobserved"
    assert set(truth["unobserved_clusters"]) == {c for c in estimated if counts.get(c, 0) < observable}
    assert truth["unobserved_clusters"] == (["orange_wall"] if name == "hidden-surface" else [])


# --- chrome ------------------------------------------------------------------------------------


def test_chrome_probes_are_conductors_without_authored_reflectance(generated):
    import drjit as dr

    from usdrelight.samplegen import raytrace

    folder = generated("chrome")
    truth = _truth(folder)
    stage = _stage(folder)
    mi = raytrace.mitsuba()
    materials = set()
    for name, probe in truth["probes"].items():
        attribute = stage.GetPrimAtPath(probe["prim"]).GetAttribute(tokens.REFLECTANCE)
        assert not (attribute and attribute.HasAuthoredValue()), name
        model = probe["reflectance_model"]
        assert model["type"] == "conductor" and probe["reflectance_authored"] is False
        materials.add(model["material"])
        # Mitsuba's own conductor: its eta/k, and its sampled weight (= the Fresnel reflectance) per angle.
        bsdf = mi.load_dict({"type": "conductor", "material": model["material"]})
        params = mi.traverse(bsdf)
        np.testing.assert_allclose(model["eta"], np.ravel(params["eta.value"]), rtol=1e-6)
        np.testing.assert_allclose(model["k"], np.ravel(params["k.value"]), rtol=1e-6)
        angles = np.radians(model["table"]["incidence_degrees"])
        interaction = dr.zeros(mi.SurfaceInteraction3f, len(angles))
        interaction.wi = mi.Vector3f(np.sin(angles).astype(np.float32), np.zeros(len(angles), np.float32),
                                     np.cos(angles).astype(np.float32))
        _, weight = bsdf.sample(mi.BSDFContext(), interaction, mi.Float(np.full(len(angles), 0.5, np.float32)),
                                mi.Point2f(0.5, 0.5))
        np.testing.assert_allclose(model["table"]["reflectance"], np.array(weight).T, atol=2e-5, err_msg=name)
        assert probe["reflectance"] == pytest.approx(model["table"]["reflectance"][0])
        table = np.asarray(model["table"]["reflectance"])
        assert np.all(table[0] < 0.75) and np.all(table[-1] > table[0])  # dull head-on, bright at grazing
    assert len(materials) >= 2  # chromium and a steel-like ball


# --- closed ------------------------------------------------------------------------------------


def test_closed_room_has_no_window_and_no_distant_light(generated):
    folder = generated("closed")
    truth = _truth(folder)
    assert truth["room"]["window"] is None and truth["layout"]["window"] is False
    triangles, names = _stage_triangles(_stage(folder))
    front = triangles[np.asarray(names) == "WallFront"]
    area = 0.5 * np.linalg.norm(np.cross(front[:, 1] - front[:, 0], front[:, 2] - front[:, 0]), axis=1).sum()
    size = np.asarray(truth["room"]["max"]) - np.asarray(truth["room"]["min"])
    assert area == pytest.approx(size[0] * size[1], rel=1e-6)  # no hole
    lamp_count = truth["layout"]["lamp_count"]
    assert 1 <= lamp_count <= 3
    switched = []
    for name, condition in truth["conditions"].items():
        assert all(light["type"] == "area" for light in condition["lights"]) and condition["sun"] is None
        assert len(condition["lights"]) == lamp_count and any(light["on"] for light in condition["lights"])
        switched.append(tuple(tuple(light["radiance"]) for light in condition["lights"]))
        reflections = read_exr(folder / truth["probes"][name]["reflections"]).channels
        assert not reflections["distant"].any()  # every reflected ray ends on the room
    assert len(set(switched)) > 1
    assert [c["usage"] for c in truth["conditions"].values()].count("relight") == 1
    for image in _view_triangle_images(folder, truth).values():
        assert np.all(image >= 0)  # no pixel sees out of the room


# --- locked-off --------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["locked-off", "daylight"])
def test_locked_off_views_share_one_pose(generated, name):
    from pxr import UsdGeom

    folder = generated(name)
    truth = _truth(folder)
    stage = _stage(folder)
    matrices = [np.asarray(UsdGeom.Camera(stage.GetPrimAtPath(v["prim"])).ComputeLocalToWorldTransform(0.0))
                for v in truth["views"].values()]
    assert len(matrices) == 4 and truth["layout"]["locked_off"] is True
    for matrix in matrices[1:]:
        np.testing.assert_array_equal(matrix, matrices[0])
    images = [read_exr(folder / v["image"]).rgb() for v in truth["views"].values()]
    assert not np.allclose(images[0], images[1])  # same camera, other light


def test_other_variants_keep_a_camera_per_condition(generated):
    truth = _truth(generated("chrome"))
    centres = {tuple(v["camera"]["center"]) for v in truth["views"].values()}
    assert len(centres) == len(truth["views"]) and truth["layout"]["locked_off"] is False


# --- daylight ----------------------------------------------------------------------------------


def test_daylight_sun_patch_in_one_condition_unseen_by_its_probe(generated):
    folder = generated("daylight")
    truth = _truth(folder)
    triangles, _ = _stage_triangles(_stage(folder))
    centroids = triangles.mean(axis=1)
    normals = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    roles = np.empty(len(triangles), dtype=object)
    for mesh in truth["meshes"]:
        roles[mesh["triangle_offset"]:mesh["triangle_offset"] + mesh["triangle_count"]] = mesh["role"]
    patched = []
    for name, condition in truth["conditions"].items():
        envmap = next(light for light in condition["lights"] if light["type"] == "envmap")
        sun = _hdri_sun(envmap)
        np.testing.assert_allclose(condition["sun"]["direction"], sun, atol=1e-9)
        facing = normals @ sun > 0
        lit = facing & ~_ray_blocked(centroids + 1e-4 * normals, np.broadcast_to(sun, centroids.shape), triangles)
        listed = np.zeros(len(triangles), dtype=bool)
        listed[condition["sun"]["sunlit_triangles"]] = True
        fraction = np.zeros(len(triangles))
        fraction[condition["sun"]["sunlit_triangles"]] = condition["sun"]["sunlit_fraction"]
        assert not np.any(lit & ~listed), name  # a centroid in the sun is a listed triangle
        assert np.all(lit[fraction == 1.0]), name  # a wholly sunlit triangle has its centroid in the sun
        estimated_lit = np.flatnonzero(listed & (roles == "estimate"))
        assert sorted(estimated_lit.tolist()) == sorted(condition["sun"]["sunlit_estimated_triangles"])
        if estimated_lit.size:
            patched.append(name)
            probe = truth["probes"][name]
            assert probe["usage"] == "estimate"
            centre = np.asarray(probe["sphere_center"])
            assert _ray_blocked(centre[None], sun[None], triangles)[0], name  # the probe never saw the sun
            assert condition["sun"]["probe_sees_sun"] is False
    assert patched == truth["sun_patch_conditions"] == truth["uncaptured_sun_conditions"] and len(patched) == 1


def test_daylight_sun_patch_is_in_the_photographs(generated):
    """The locked-off view's pixels on wholly sunlit estimated triangles are far brighter in the sun
    condition than the same cluster's other pixels, and not in the other conditions."""
    folder = generated("daylight")
    truth = _truth(folder)
    (sun_name,) = truth["sun_patch_conditions"]
    sun = truth["conditions"][sun_name]["sun"]
    whole = [t for t, f in zip(sun["sunlit_triangles"], sun["sunlit_fraction"]) if f == 1.0
             and t in set(sun["sunlit_estimated_triangles"])]
    cluster_of = _cluster_of_triangle(truth)
    triangle_images = _view_triangle_images(folder, truth)
    for name, view in truth["views"].items():
        triangle = triangle_images[name]
        luminance = read_exr(folder / view["image"]).rgb().astype(np.float64) @ [0.2126, 0.7152, 0.0722]
        in_sun = np.isin(triangle, whole)
        assert in_sun.sum() >= 4, "the sun patch must be in the locked-off view"
        clusters = set(cluster_of[whole])
        shade = np.isin(cluster_of[np.maximum(triangle, 0)], list(clusters)) & (triangle >= 0) & ~np.isin(
            triangle, sun["sunlit_triangles"])
        ratio = np.median(luminance[in_sun]) / np.median(luminance[shade])
        if name == sun_name:
            assert ratio > SUN_PATCH_CONTRAST, name
        else:
            assert ratio < SUN_PATCH_CONTRAST, name


# --- hidden-surface ----------------------------------------------------------------------------


def test_hidden_cluster_has_no_view_pixel_but_probe_pixels(generated):
    folder = generated("hidden-surface")
    truth = _truth(folder)
    (hidden,) = truth["unobserved_clusters"]
    entry = truth["materials"][hidden]
    assert entry["role"] == "estimate" and entry["expected_status"] == "unobserved"
    stage = _stage(folder)
    for mesh in entry["meshes"]:
        assert stage.GetPrimAtPath(f"/Room/Geometry/{mesh}").GetAttribute(tokens.ROLE).Get() == tokens.ROLE_ESTIMATE
    ids = [m for m in truth["meshes"] if m["cluster"] == hidden]
    hidden_ids = np.concatenate([np.arange(m["triangle_offset"], m["triangle_offset"] + m["triangle_count"]) for m in ids])
    for name, image in _view_triangle_images(folder, truth).items():
        assert not np.isin(image, hidden_ids).any(), name
    probe_pixels = sum(int(np.isin(read_exr(folder / p["reflections"]).channels["triangle"].astype(np.int64),
                                   hidden_ids).sum()) for p in truth["probes"].values())
    assert probe_pixels > 0 and probe_pixels == entry["probe_pixel_count"]
