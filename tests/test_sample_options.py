"""The capture options of every sample (issue 18, part A): centimetres, Z up, 8-bit input views.

One variant (``chrome``: its unauthored probe reflectance makes the radiance stage pair view
pixels with probe pixels, so the views' exposure matters) is generated once per session in each
option, seed 0, quick. Each option is checked against the plain (metres, Y up, HDR) capture of the
same seed: its layers are the plain layers under the stated change of units or axes, its truth is
the plain truth plus the frame, and calibrate + radiance on it give the plain results mapped
through that change.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import usdrelight
from usdrelight.io.exr import read_exr
from usdrelight.io.image_reader import read_image
from usdrelight.samplegen import SAMPLES, scoring
from usdrelight.usd import tokens

pytestmark = pytest.mark.slow

VARIANT = "chrome"
#: The generator options under test, by name; "plain" is the default capture they are compared with.
OPTIONS = {
    "plain": {}, "cm": {"units": "cm"}, "z_up": {"up_axis": "Z"},
    "ldr_png": {"ldr_views": True}, "ldr_jpeg": {"ldr_views": "jpeg"},
    "site": {"yaw_degrees": 37.0, "offset": (250.0, 3.0, -120.0)},
    "cm_z_up": {"units": "cm", "up_axis": "Z"},
    "cm_z_up_site": {"units": "cm", "up_axis": "Z", "yaw_degrees": -58.0, "offset": (31000.0, -8000.0, 420.0)},
}
#: A turn of 37° about +Y (the generator's up): a site's walls at an angle to the axes.
_YAW_37 = np.array([[np.cos(np.radians(37.0)), 0.0, np.sin(np.radians(37.0))], [0.0, 1.0, 0.0],
                    [-np.sin(np.radians(37.0)), 0.0, np.cos(np.radians(37.0))]])
#: Stage units per metre, the generator-to-stage rotation and the offset (stage units) each option
#: states (the test's own copy): p_stage = scale * rotation @ p + offset.
FRAMES = {
    "plain": (1.0, np.eye(3), np.zeros(3)), "cm": (100.0, np.eye(3), np.zeros(3)),
    "z_up": (1.0, np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]), np.zeros(3)),
    "site": (1.0, _YAW_37, np.array([250.0, 3.0, -120.0])),
}
#: The options whose layers and truth are the plain ones under a change of frame.
FRAME_OPTIONS = ["cm", "z_up", "site"]
#: Relative agreement of calibrated sphere centres across a change of units or axes (the issue's 1e-3).
CENTRE_RTOL = 1e-3
#: float32 points scaled or rotated, against the float32 of the scaled float64 points.
POINT_RTOL = 1e-6
#: Largest 8-bit error (code values) of a PNG view against its HDR render: half a step of rounding,
#: plus the colour library's float precision.
PNG_CODE_TOLERANCE = 0.51
#: Median error (code values) allowed of a JPEG view: lossy compression of noisy quick renders.
JPEG_MEDIAN_CODE_TOLERANCE = 8.0
#: Share of a view's pixels whose exposure clips a channel: "the brightest 1-2 %", with the
#: eighth-stop rounding of the exposure.
CLIPPED_SHARE = (0.005, 0.03)
#: Probe reflectance estimated from 8-bit views against from HDR views (F(0) per channel): the
#: 8-bit rounding of the views' dark pixels moves the fit; a wrong exposure sign moves it by 2^(2k).
LDR_REFLECTANCE_TOLERANCE = 0.04


@pytest.fixture(scope="session")
def captures(tmp_path_factory):
    """{option: folder}, each generated once (``VARIANT``, seed 0, quick) on first use."""
    cache: dict[str, Path] = {}

    def get(option: str) -> Path:
        if option not in cache:
            out = tmp_path_factory.mktemp(f"options_{option}")
            assert SAMPLES[VARIANT](out, seed=0, quick=True, **OPTIONS[option]) == out / "stage.usda"
            cache[option] = out
        return cache[option]

    return get


@pytest.fixture(scope="session")
def processed(captures):
    """{option: ProcessResult} of calibrate + radiance, each run once on first use."""
    cache: dict = {}

    def get(option: str):
        if option not in cache:
            cache[option] = usdrelight.process(captures(option) / "stage.usda", stages=["calibrate", "radiance"])
        return cache[option]

    return get


def _stage(path: Path):
    from pxr import Usd

    return Usd.Stage.Open(str(path))


def _truth(folder: Path) -> dict:
    return json.loads((folder / "truth" / "truth.json").read_text())


def _composed(folder: Path):
    """The capture with virtual_objects.usda over it, without the processed result that layer
    sublayers (whether or not a stage has run)."""
    from pxr import Sdf, Usd

    virtual = Sdf.Layer.OpenAsAnonymous(str(folder / "virtual_objects.usda"))
    del virtual.subLayerPaths[:]
    root = Sdf.Layer.CreateAnonymous(".usda")
    root.subLayerPaths = [virtual.identifier, str(folder / "stage.usda")]
    stage = Usd.Stage.Open(root)
    stage.layers_held = (virtual, root)  # anonymous layers live as long as a reference to them
    return stage


def _world_mesh_points(stage) -> dict[str, np.ndarray]:
    """{mesh path: (n, 3) float64 world points} of every Mesh of the stage (virtual ones included)."""
    from pxr import UsdGeom

    points = {}
    for prim in stage.Traverse():
        if prim.IsA(UsdGeom.Mesh):
            local = np.asarray(UsdGeom.Mesh(prim).GetPointsAttr().Get(), dtype=np.float64)
            world = _world(prim)
            points[str(prim.GetPath())] = local @ world[:3, :3] + world[3, :3]
    return points


def _world(prim) -> np.ndarray:
    """(4, 4) row-vector local-to-world matrix of an Xformable prim."""
    from pxr import UsdGeom

    return np.asarray(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(0.0), dtype=np.float64)


def _srgb_codes(linear: np.ndarray) -> np.ndarray:
    """255 x the sRGB encoding of linear values in [0, 1] (IEC 61966-2-1, this test's own copy)."""
    v = np.clip(linear.astype(np.float64), 0.0, 1.0)
    return 255.0 * np.where(v <= 0.0031308, 12.92 * v, 1.055 * v ** (1 / 2.4) - 0.055)


# --- command line and defaults ---------------------------------------------------------------


def test_cli_options_combine_on_a_variant(tmp_path):
    """``--centimetres --z-up --ldr-views jpeg`` together: every layer says 0.01 and Z, views are
    JPEG, probes stay EXR, truth.json records the frame."""
    from pxr import Sdf, UsdGeom

    from usdrelight.cli import main

    out = tmp_path / "closed"
    assert main(["sample", "closed", str(out), "--quick", "--centimetres", "--z-up", "--ldr-views", "jpeg"]) == 0
    for layer in ("stage.usda", "geometry.usda", "capture.usda", "lighting.usda", "virtual_objects.usda"):
        opened = Sdf.Layer.FindOrOpen(str(out / layer))  # held: a spec of a released layer is expired
        assert opened.pseudoRoot.GetInfo("metersPerUnit") == 0.01 and opened.pseudoRoot.GetInfo("upAxis") == "Z", layer
    stage = _stage(out / "stage.usda")
    assert UsdGeom.GetStageMetersPerUnit(stage) == 0.01 and UsdGeom.GetStageUpAxis(stage) == "Z"
    truth = _truth(out)
    assert truth["stage_frame"]["units"] == 0.01 and truth["stage_frame"]["up_axis"] == "Z"
    for view in truth["views"].values():
        assert view["image"].endswith(".jpg") and (out / view["image"]).is_file()
    for probe in truth["probes"].values():
        assert probe["image"].endswith(".exr")
    assert not any(usdrelight.validate(out / "stage.usda")), "a valid capture has no problem at all"


def test_options_default_off():
    import inspect

    from usdrelight.samplegen.room import generate_room

    for generator in (generate_room, SAMPLES[VARIANT]):
        parameters = inspect.signature(generator).parameters
        assert parameters["units"].default == "m" and parameters["up_axis"].default == "Y"
        assert parameters["ldr_views"].default is False
    committed = json.loads((Path(__file__).parents[1] / "samples" / "room" / "truth" / "truth.json").read_text())
    assert "stage_frame" not in committed  # the committed room's truth predates the options


def test_unknown_option_values_are_refused(tmp_path):
    with pytest.raises(ValueError, match="units"):
        SAMPLES[VARIANT](tmp_path / "a", quick=True, units="mm")
    with pytest.raises(ValueError, match="up axis"):
        SAMPLES[VARIANT](tmp_path / "b", quick=True, up_axis="X")
    with pytest.raises(ValueError, match="ldr_views"):
        SAMPLES[VARIANT](tmp_path / "c", quick=True, ldr_views="tiff")


# --- every option: a valid capture ------------------------------------------------------------


@pytest.mark.parametrize("option", ["cm", "z_up", "ldr_png", "ldr_jpeg"])
def test_option_stage_is_a_valid_capture(captures, option):
    from usdrelight.usd.capture import read_capture

    folder = captures(option)
    errors = [str(f) for f in usdrelight.validate(folder / "stage.usda") if f.severity == "error"]
    assert not errors
    capture = read_capture(_stage(folder / "stage.usda"))
    scale = FRAMES.get(option, (1.0, None, None))[0]
    assert capture.meters_per_unit == pytest.approx(1.0 / scale)
    assert capture.up_axis == ("Z" if option == "z_up" else "Y")
    assert len(capture.probes) == len(capture.views) == 4


# --- centimetres and Z up: the plain layers under the change of frame --------------------------


@pytest.mark.parametrize("option", FRAME_OPTIONS)
def test_layers_are_the_plain_layers_in_the_new_frame(captures, option):
    """Mesh points (virtual objects' included), camera and light poses, clipping ranges, light and
    sphere sizes, probe radii, correspondences: scale x rotation (+ offset) of the plain stage's;
    intrinsics, clicked pixels and every image file unchanged."""
    from pxr import UsdGeom, UsdLux

    scale, rotation, offset = FRAMES[option]
    plain_dir, other_dir = captures("plain"), captures(option)
    plain, other = _composed(plain_dir), _composed(other_dir)
    plain_points, other_points = _world_mesh_points(plain), _world_mesh_points(other)
    assert plain_points.keys() == other_points.keys() and "/Room/Virtual/ClayBlob" in plain_points
    for path, points in plain_points.items():
        np.testing.assert_allclose(other_points[path], scale * points @ rotation.T + offset, rtol=POINT_RTOL,
                                   atol=POINT_RTOL * scale, err_msg=path)
    checked = {"camera": 0, "light": 0, "probe": 0, "sphere": 0}
    for prim in plain.Traverse():
        path = prim.GetPath()
        twin = other.GetPrimAtPath(path)
        posed = prim.IsA(UsdGeom.Camera) and UsdGeom.Xformable(prim).GetOrderedXformOps()  # probe cameras: estimated
        if posed or prim.HasAPI(UsdLux.LightAPI) and not prim.IsA(UsdGeom.Mesh):
            world, world_other = _world(prim), _world(twin)  # row vectors: M[:3, :3] = R^T, M[3, :3] = t
            np.testing.assert_allclose(world_other[:3, :3], world[:3, :3] @ rotation.T, atol=1e-9, err_msg=str(path))
            if not prim.IsA(UsdLux.DomeLight):  # a dome's position is meaningless (and not offset)
                np.testing.assert_allclose(world_other[3, :3], scale * world[3, :3] @ rotation.T + offset,
                                           atol=1e-9 * scale, err_msg=str(path))
            checked["camera" if prim.IsA(UsdGeom.Camera) else "light"] += 1
        if prim.IsA(UsdGeom.Camera):
            for name in ("focalLength", "horizontalAperture", "verticalAperture"):
                assert prim.GetAttribute(name).Get() == twin.GetAttribute(name).Get(), (path, name)
            np.testing.assert_allclose(np.asarray(UsdGeom.Camera(twin).GetClippingRangeAttr().Get()),
                                       scale * np.asarray(UsdGeom.Camera(prim).GetClippingRangeAttr().Get()),
                                       rtol=POINT_RTOL)
        if prim.GetTypeName() == tokens.LIGHT_PROBE:
            assert twin.GetAttribute(tokens.SPHERE_RADIUS).Get() == pytest.approx(
                scale * prim.GetAttribute(tokens.SPHERE_RADIUS).Get(), rel=1e-12)
            points = np.asarray(prim.GetAttribute(tokens.SCENE_POINTS).Get(), dtype=np.float64)
            np.testing.assert_allclose(np.asarray(twin.GetAttribute(tokens.SCENE_POINTS).Get(), dtype=np.float64),
                                       scale * points @ rotation.T + offset, rtol=POINT_RTOL, atol=POINT_RTOL * scale)
            np.testing.assert_array_equal(np.asarray(prim.GetAttribute(tokens.IMAGE_POINTS).Get()),
                                          np.asarray(twin.GetAttribute(tokens.IMAGE_POINTS).Get()))
            checked["probe"] += 1
        if prim.IsA(UsdLux.RectLight):
            for name in ("inputs:width", "inputs:height"):
                assert twin.GetAttribute(name).Get() == pytest.approx(scale * prim.GetAttribute(name).Get())
        if prim.IsA(UsdGeom.Sphere):
            assert twin.GetAttribute("radius").Get() == pytest.approx(scale * prim.GetAttribute("radius").Get())
            np.testing.assert_allclose(_world(twin)[3, :3], scale * _world(prim)[3, :3] @ rotation.T + offset,
                                       atol=1e-9 * scale)
            checked["sphere"] += 1
    # 4 posed views; the rig's soft box and dome; 4 probes; the chrome ball
    assert checked == {"camera": 4, "light": 2, "probe": 4, "sphere": 1}
    for image in sorted((plain_dir / "images").iterdir()):
        assert (other_dir / "images" / image.name).read_bytes() == image.read_bytes(), image.name


def test_z_up_rotation_is_proper_and_takes_y_to_z():
    _, rotation, _ = FRAMES["z_up"]
    assert np.linalg.det(rotation) == pytest.approx(1.0)
    np.testing.assert_array_equal(rotation @ [0.0, 1.0, 0.0], [0.0, 0.0, 1.0])
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3))


@pytest.mark.parametrize("option", FRAME_OPTIONS)
def test_truth_stays_in_metres_y_up_and_records_the_frame(captures, option):
    """truth.json: the plain truth (metres, Y up) plus ``stage_frame``, which maps the true view
    cameras and sphere centres onto the stage's cameras and correspondences."""
    from pxr import UsdGeom

    scale, rotation, offset = FRAMES[option]
    plain, truth = _truth(captures("plain")), _truth(captures(option))
    frame = truth["stage_frame"]
    assert frame["units"] == frame["meters_per_unit"] == pytest.approx(1.0 / scale)
    assert frame["scale"] == scale
    np.testing.assert_allclose(frame["rotation"], rotation, atol=1e-15)
    np.testing.assert_array_equal(frame.get("offset", np.zeros(3)), offset)
    assert truth["probes"] == plain["probes"] and truth["views"] == plain["views"]
    assert truth["room"] == plain["room"] and truth["conditions"] == plain["conditions"]
    stage = _stage(captures(option) / "stage.usda")
    for view in truth["views"].values():
        world = _world(stage.GetPrimAtPath(view["prim"]))
        np.testing.assert_allclose(world[3, :3], scoring.truth_points_to_stage(truth, view["camera"]["center"]),
                                   atol=1e-9 * scale)
        np.testing.assert_allclose(scoring.stage_points_to_truth(truth, world[3, :3]), view["camera"]["center"],
                                   atol=1e-9)
        np.testing.assert_allclose(world[:3, :3].T, rotation @ np.asarray(view["camera"]["rotation"]), atol=1e-9)
    for probe in truth["probes"].values():
        prim = stage.GetPrimAtPath(probe["prim"])
        centre = scoring.truth_points_to_stage(truth, probe["sphere_center"])
        points = np.asarray(prim.GetAttribute(tokens.SCENE_POINTS).Get(), dtype=np.float64)
        # the clicked scene points are room points, farther from the true centre than the sphere
        assert np.all(np.linalg.norm(points - centre, axis=1) > prim.GetAttribute(tokens.SPHERE_RADIUS).Get())
    assert UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(1.0 / scale)


def test_true_probe_view_is_in_stage_coordinates(captures):
    """scoring.true_probe_view on the centimetre and Z-up stages: the same probe as
    on the plain stage, mapped into the stage's frame (its scene read from that stage)."""
    plain_probe, plain_scene = scoring.true_probe_view(captures("plain"), "morning")
    for option in FRAME_OPTIONS:
        scale, rotation, offset = FRAMES[option]
        probe, scene = scoring.true_probe_view(captures(option), "morning")
        np.testing.assert_allclose(probe.sphere_center, scale * rotation @ plain_probe.sphere_center + offset,
                                   atol=1e-9 * scale)
        np.testing.assert_allclose(probe.camera_center, scale * rotation @ plain_probe.camera_center + offset,
                                   atol=1e-9 * scale)
        np.testing.assert_allclose(probe.camera_rotation, rotation @ plain_probe.camera_rotation, atol=1e-12)
        assert probe.sphere_radius == pytest.approx(scale * plain_probe.sphere_radius)
        np.testing.assert_allclose(scene.vertices, scale * plain_scene.vertices @ rotation.T + offset, rtol=POINT_RTOL,
                                   atol=POINT_RTOL * scale)


# --- 8-bit views ------------------------------------------------------------------------------


def test_ldr_png_views_decode_to_the_hdr_render(captures):
    """Through usdrelight's reader: within 8-bit rounding of the HDR render x 2^exposure where no
    channel clipped; every clipped pixel masked; the authored exposure and colour space as truth says."""
    from usdrelight.usd.capture import read_capture

    folder = captures("ldr_png")
    truth = _truth(folder)
    views = {v.path: v for v in read_capture(_stage(folder / "stage.usda")).views}
    for name, entry in truth["views"].items():
        assert entry["image"] == f"images/{name}_view.png" and not (folder / "images" / f"{name}_view.exr").exists()
        view = views[entry["prim"]]
        exposure = entry["ldr"]["exposure"]
        assert view.exposure == exposure and view.color_space == "srgb_tx"
        image = read_image(folder / entry["image"], view.color_space)
        hdr = read_exr(folder / entry["hdr_image"]).rgb().astype(np.float64)
        exposed = hdr * 2.0 ** exposure
        clipped = np.any(exposed >= 1.0, axis=-1)
        assert CLIPPED_SHARE[0] <= clipped.mean() <= CLIPPED_SHARE[1], name
        assert clipped.mean() == pytest.approx(entry["ldr"]["clipped_fraction"])
        error = np.abs(_srgb_codes(image.rgb) - _srgb_codes(exposed))
        assert error[~clipped].max() <= PNG_CODE_TOLERANCE, name
        assert not image.valid[clipped].any(), name
        # radiance = decoded x 2^-exposure: the HDR render, where valid
        radiance = image.rgb.astype(np.float64) * 2.0 ** -exposure
        bright = image.valid & np.all(exposed > 0.05, axis=-1)
        np.testing.assert_allclose(radiance[bright], hdr[bright], rtol=0.03)


def test_ldr_jpeg_views_decode_near_the_hdr_render(captures):
    folder = captures("ldr_jpeg")
    for name, entry in _truth(folder)["views"].items():
        assert entry["image"].endswith(".jpg") and entry["ldr"]["format"] == "jpeg"
        image = read_image(folder / entry["image"])
        assert image.source_color_space == read_image(captures("ldr_png") / f"images/{name}_view.png").source_color_space
        exposed = read_exr(folder / entry["hdr_image"]).rgb().astype(np.float64) * 2.0 ** entry["ldr"]["exposure"]
        clipped = np.any(exposed >= 1.0, axis=-1)
        error = np.abs(_srgb_codes(image.rgb) - _srgb_codes(exposed))
        assert np.median(error[~clipped]) <= JPEG_MEDIAN_CODE_TOLERANCE, name


@pytest.mark.xfail(strict=True, reason="product limit (io/image_reader.py _saturated_jpeg_pixels): 4:2:0 chroma averages a "
                                       "clipped one-pixel firefly's colour with its neighbours': only masking most of the view would catch it")
def test_ldr_jpeg_clipped_pixels_are_masked(captures):
    folder = captures("ldr_jpeg")
    for entry in _truth(folder)["views"].values():
        image = read_image(folder / entry["image"])
        exposed = read_exr(folder / entry["hdr_image"]).rgb().astype(np.float64) * 2.0 ** entry["ldr"]["exposure"]
        assert not image.valid[np.any(exposed >= 1.0, axis=-1)].any()


# --- end to end: calibrate and radiance do not see the change of units or axes ------------------


def _calibrated(result) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{probe path: (sphere centre S, probe camera centre C)} as the calibrate stage authored them."""
    from usdrelight.usd.capture import read_calibration, read_capture

    stage = _stage(result.result_path)
    calibrated = {}
    for probe in read_capture(stage).probes:
        calibration = read_calibration(stage, probe)
        assert calibration is not None, probe.path
        assert stage.GetPrimAtPath(probe.path).GetAttribute(tokens.CAMERA_DISTANCE).HasAuthoredValue()
        calibrated[probe.path] = (calibration.sphere_center, calibration.camera_center)
    return calibrated


def _radiance_maps(result) -> dict[str, tuple]:
    """{probe path: (lat-long RGB (h, w, 3), position map XYZ (h, w, 3), probe pixels (h, w, 2), valid (h, w))}."""
    from usdrelight.usd.capture import read_capture

    stage = _stage(result.result_path)
    maps = {}
    for probe in read_capture(stage).probes:
        prim = stage.GetPrimAtPath(probe.path)
        latlong = read_exr(prim.GetAttribute(tokens.RADIANCE_LATLONG).Get().resolvedPath)
        position = read_exr(prim.GetAttribute(tokens.RADIANCE_POSITION_MAP).Get().resolvedPath)
        xyz = np.dstack([position.channels[c] for c in "RGB"]).astype(np.float64)
        pixels = np.dstack([position.channels["probe_x"], position.channels["probe_y"]]).astype(np.float64)
        valid = (position.channels["A"] > 0.5) & np.isfinite(pixels[..., 0])
        maps[probe.path] = (latlong.rgb().astype(np.float64), xyz, pixels, valid)
    return maps


@pytest.mark.parametrize("option", FRAME_OPTIONS)
def test_calibrate_and_radiance_agree_across_units_and_axes(captures, processed, option):
    """The calibrated sphere and camera centres of the cm / Z-up / site stage, mapped back to metres Y up,
    are the plain stage's within 1e-3 relative; the lat-long radiance maps (each in its stage's
    dome convention; a yaw turns them) are the same; the position maps are the plain ones mapped into the frame, and
    score the same against the ray-traced truth (scoring.score_registration)."""
    scale, rotation, offset = FRAMES[option]
    plain, other = processed("plain"), processed(option)
    assert [o.status for o in other.outcomes] == ["ran", "ran"]
    reference, calibrated = _calibrated(plain), _calibrated(other)
    assert reference.keys() == calibrated.keys()
    for path, (centre, camera) in calibrated.items():
        back = ((centre - offset) @ rotation) / scale
        error = np.linalg.norm(back - reference[path][0]) / np.linalg.norm(reference[path][0])
        print(f"{option} {path}: |dS| / |S| = {error:.2e}, |dS| = {np.linalg.norm(back - reference[path][0]):.2e} m")
        assert error < CENTRE_RTOL, path
        np.testing.assert_allclose(((camera - offset) @ rotation) / scale, reference[path][1], rtol=CENTRE_RTOL)
    truth = _truth(captures(option))
    plain_maps, maps = _radiance_maps(plain), _radiance_maps(other)
    turned = OPTIONS[option].get("yaw_degrees", 0.0) != 0.0  # the world-fixed lat-long grid turns with a yaw
    for path, (latlong, xyz, pixels, valid) in maps.items():
        latlong_ref, xyz_ref, pixels_ref, valid_ref = plain_maps[path]
        assert latlong.shape == latlong_ref.shape, path
        if not turned:  # else only the registration scores compare
            assert (valid == valid_ref).mean() > 0.999, path
            both = valid & valid_ref
            np.testing.assert_allclose(latlong[both], latlong_ref[both], rtol=1e-3, atol=1e-4 * latlong_ref.max())
            np.testing.assert_allclose(xyz[both], scale * xyz_ref[both] @ rotation.T + offset, rtol=1e-3,
                                       atol=1e-4 * scale)
        name, entry = scoring.probe_truth(truth, path)
        score = scoring.score_registration(captures(option), entry, xyz, pixels, valid)
        score_ref = scoring.score_registration(captures("plain"), entry, xyz_ref, pixels_ref, valid_ref)
        print(f"{option} {name}: registration median {score.median_m * 1000:.3f} mm "
              f"(plain {score_ref.median_m * 1000:.3f} mm)")
        # a turned grid's pixels look along other directions: its median is of another sample of them
        assert score.median_m == pytest.approx(score_ref.median_m, rel=0.05 if turned else 0.01, abs=1e-5), name


def test_ldr_views_give_the_hdr_calibration_and_probe_reflectance(processed):
    """Probes stay HDR: the calibration is the plain one; the probe reflectance the radiance stage
    estimates from view/probe pairs (relight:reflectance unauthored) agrees with the HDR views'
    once the 8-bit views' exposure is undone."""
    plain, ldr = processed("plain"), processed("ldr_png")
    reference, calibrated = _calibrated(plain), _calibrated(ldr)
    for path, (centre, _) in calibrated.items():
        np.testing.assert_allclose(centre, reference[path][0], rtol=1e-9)
    stage, stage_ref = _stage(ldr.result_path), _stage(plain.result_path)
    for path in calibrated:
        fitted = stage.GetPrimAtPath(path).GetAttribute(tokens.RADIANCE_REFLECTANCE).Get()
        fitted_ref = stage_ref.GetPrimAtPath(path).GetAttribute(tokens.RADIANCE_REFLECTANCE).Get()
        assert fitted is not None and fitted_ref is not None, path
        print(f"{path}: F(0) from 8-bit views {tuple(round(c, 4) for c in fitted)}, "
              f"from HDR views {tuple(round(c, 4) for c in fitted_ref)}")
        np.testing.assert_allclose(np.asarray(fitted), np.asarray(fitted_ref), atol=LDR_REFLECTANCE_TOLERANCE)


def test_truth_stage_dome_turns_with_a_z_up_room(captures):
    """room_truth_usd on the Z-up capture: the window's DomeLight is the Y-up truth's envmap
    rotation after the frame's (world-from-dome = rotation @ to_world)."""
    from pxr import UsdLux

    from usdrelight.samplegen.room_truth_usd import LIGHTS_SCOPE, write_truth_stage

    _, rotation, _ = FRAMES["z_up"]
    folder = captures("z_up")
    truth = _truth(folder)
    name = next(n for n, c in truth["conditions"].items() if any(light["type"] == "envmap" for light in c["lights"]))
    envmap = next(light for light in truth["conditions"][name]["lights"] if light["type"] == "envmap")
    stage = _stage(write_truth_stage(folder, name))
    dome = stage.GetPrimAtPath(f"/Room/{LIGHTS_SCOPE}/Window")
    assert dome.IsA(UsdLux.DomeLight)
    world = _world(dome)
    # rotateY is a float opinion: its angle is rounded to float32
    np.testing.assert_allclose(world[:3, :3].T, rotation @ np.asarray(envmap["to_world"])[:3, :3], atol=1e-6)


#: The relit views of the plain and the centimetre Z-up capture, per triangle: the renders use the
#: same sampler sequences in a rotated, scaled frame, so they differ only by float32 geometry and
#: the estimates' solver round-off. Bounds set from the room, seed 3 (median 0.7 %, mean 1.5 %);
#: checked here on the chrome variant, seed 0, which did not choose them.
RELIT_TRIANGLE_MEDIAN, RELIT_TRIANGLE_MEAN = 0.01, 0.03


#: The same bounds for a capture whose room is also turned about its up axis (a site's yaw): the
#: world-fixed lat-long grids and hemisphere samples then turn against the room, so every estimate
#: is another Monte Carlo realisation of itself. Measured 1.1 % / 4.5 % on the chrome variant,
#: seed 0, at cm + Z up + yaw -58°: bounds at about twice that -- chosen on that one capture, not
#: across the family, and not yet checked on a seed that did not choose them.
TURNED_RELIT_TRIANGLE_MEDIAN, TURNED_RELIT_TRIANGLE_MEAN = 0.03, 0.08


@pytest.fixture(scope="module")
def relit_renders(captures, tmp_path_factory):
    """{option: (relit view (h, w, 3), triangle ids (h, w))} of the relighting view under the
    relighting probe's plain-USD lighting, every stage run once per option on first use."""
    from pxr import Sdf

    from usdrelight.usd import lighting as lighting_usd

    parameters = {"relight.spp": 1, "relight.score_spp": 64, "relight.preview": False, "materials.preview": False,
                  "radiance.preview": False, "calibrate.preview": False}
    cache: dict = {}

    def get(option: str):
        if option not in cache:
            result = usdrelight.process(captures(option) / "stage.usda", out_dir=tmp_path_factory.mktemp(f"relit_{option}"),
                                        parameters=parameters)
            stage = _stage(result.result_path)
            with lighting_usd.lighting_selected(stage, "relight") as lighting:
                assert lighting.input_view is not None
                render = stage.GetPrimAtPath(lighting_usd.renders_scope(stage).AppendChild(
                    Sdf.Path(lighting.input_view).name))
                image = read_exr(render.GetAttribute(tokens.RENDER_IMAGE).Get().resolvedPath).rgb()
                ids = read_exr(render.GetAttribute(tokens.SCORE_ERROR_IMAGE).Get().resolvedPath).channels["triangle"]
            cache[option] = (image, ids.astype(np.int64))
        return cache[option]

    return get


@pytest.mark.parametrize("option, median_bound, mean_bound", [
    ("cm_z_up", RELIT_TRIANGLE_MEDIAN, RELIT_TRIANGLE_MEAN),
    ("cm_z_up_site", TURNED_RELIT_TRIANGLE_MEDIAN, TURNED_RELIT_TRIANGLE_MEAN)])
def test_relit_images_agree_across_units_and_axes(relit_renders, option, median_bound, mean_bound):
    """Issue 22: the centimetre Z-up capture (and the same one turned and moved like a site's
    scan), processed through every stage, renders the relighting view under the relighting probe's
    plain-USD lighting (its DomeLight turned for Z up and the yaw) as the plain capture does:
    per-triangle sums (triangles of >= 20 pixels) within the bounds (median, mean)."""
    (image, ids), (other, other_ids) = relit_renders("plain"), relit_renders(option)
    assert np.mean(ids == other_ids) > 0.999
    triangles, counts = np.unique(ids[ids >= 0], return_counts=True)
    big = triangles[counts >= 20]
    sums = np.array([image[ids == k].sum() for k in big])
    other_sums = np.array([other[ids == k].sum() for k in big])
    lit = sums > 0
    difference = np.abs(other_sums[lit] - sums[lit]) / sums[lit]
    print(f"relit view, {option} against plain: {lit.sum()} triangles, per-triangle median "
          f"{np.median(difference):.2%}, mean {difference.mean():.2%}")
    assert lit.sum() > 20
    assert np.median(difference) < median_bound and difference.mean() < mean_bound
