"""The calibrate stage on generated captures (other placements than the committed sample)."""

from __future__ import annotations

import os
import shutil

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, Vt

from usdrelight import cli
from usdrelight.io.exr import write_exr
from usdrelight.pipeline import process
from usdrelight.samplegen import SAMPLES, scoring
from usdrelight.usd import tokens
from usdrelight.usd.capture import read_calibration, read_capture

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module", params=[11, 12])
def placement_sample(request, tmp_path_factory):
    folder = tmp_path_factory.mktemp(f"placement{request.param}")
    # full-size photos (384² probes) at 4 spp: calibration uses geometry, not image noise (~7 s)
    return SAMPLES["room"](folder, seed=request.param, quick=False, spp=4)


def _errors(stage_path, out):
    stage = Usd.Stage.Open(os.fspath(out / "result.usda"))
    truth = scoring.load_truth(stage_path.parent)
    rows = []
    for probe in read_capture(stage).probes:
        _, entry = scoring.probe_truth(truth, probe.path)
        calibration = read_calibration(stage, probe)
        rows.append((probe.path, np.linalg.norm(calibration.sphere_center - entry["sphere_center"]),
                     np.linalg.norm(calibration.camera_center - entry["camera"]["center"])))
    return rows


def test_exact_correspondences_give_millimetre_poses(placement_sample, tmp_path):
    out = tmp_path / "out"
    process(placement_sample, out, stages=["calibrate"])
    for path, center_error, camera_error in _errors(placement_sample, out):
        print(f"{path}: sphere centre error {center_error * 1000:.2f} mm, camera {camera_error * 1000:.2f} mm")
        assert center_error < 0.002 and camera_error < 0.01


def _perturb(stage_path, rng, *, noise_px=1.0, outliers=(3, 11), outlier_px=40.0):
    from usdrelight.samplegen.matrix import perturb_clicks

    perturb_clicks(stage_path.parent / "capture.usda", rng, noise_px=noise_px, misclicks=outliers,
                   misclick_px=outlier_px)


def _author_outline(stage_path, truth, rng, noise_px=0.3):
    """What a user measuring the sphere's outline by hand would author (truth + ~0.3 px)."""
    layer = Sdf.Layer.FindOrOpen(os.fspath(stage_path.parent / "capture.usda"))
    stage = Usd.Stage.Open(layer)
    for prim in stage.TraverseAll():
        if prim.GetTypeName() != tokens.LIGHT_PROBE:
            continue
        _, entry = scoring.probe_truth(truth, str(prim.GetPath()))
        ellipse = entry["outline_ellipse"]
        center = np.asarray(ellipse["center"]) + rng.normal(0.0, noise_px, 2)
        radius = float(np.sqrt(np.prod(ellipse["axes"]))) + rng.normal(0.0, noise_px)
        prim.CreateAttribute(tokens.SPHERE_CENTER_PIXEL, Sdf.ValueTypeNames.Float2).Set(Gf.Vec2f(*center.tolist()))
        prim.CreateAttribute(tokens.SPHERE_RADIUS_PIXELS, Sdf.ValueTypeNames.Float).Set(radius)
    layer.Save()


@pytest.mark.parametrize("outline", ["authored", "fitted"])
def test_noise_and_outliers_are_handled_and_refinement_beats_the_paper(placement_sample, tmp_path, outline):
    """1 px click noise + 2 gross outliers (32 clicks). With a hand-measured outline (the usual
    workflow for noisy clicks) the centre error measured 4-15 mm; without one, the cone is fitted
    to the noisy clicks and D is less constrained (measured 10-24 mm). These are at the Cramér–Rao
    bound of these captures (probe_pose.sphere_center_lower_bound, 30 good clicks on 384² probes,
    sphere ~133 px in radius): √trace Cov(S) = 6-12 mm with an outline known to 0.3 px (4.6-8.7 mm
    were it exact), 8-30 mm without; the pipeline's RMS over 20 noise draws per probe was within
    ~10 % of it. So the issue's 1 cm target is not reachable on every probe at 1 px of noise. The
    bounds below are the measured figures with a margin, not the target."""
    copy = tmp_path / "noisy"
    shutil.copytree(placement_sample.parent, copy)
    stage_path = copy / placement_sample.name
    truth = scoring.load_truth(copy)
    _perturb(stage_path, np.random.default_rng(5))
    if outline == "authored":
        _author_outline(stage_path, truth, np.random.default_rng(6))
    result = process(stage_path, tmp_path / "out", stages=["calibrate"])
    figures = result.outcomes[0].report.figures
    bound = 0.02 if outline == "authored" else 0.1
    for path, center_error, _ in _errors(stage_path, tmp_path / "out"):
        _, entry = scoring.probe_truth(truth, path)
        linear_error = np.linalg.norm(np.asarray(figures[path]["linear_sphere_center"]) - entry["sphere_center"])
        inliers = np.asarray(figures[path]["inliers"])
        print(f"{path} ({outline} outline): refined {center_error * 1000:.1f} mm vs paper's linear "
              f"{linear_error * 1000:.1f} mm; outliers flagged: {np.flatnonzero(~inliers).tolist()}")
        assert center_error < bound
        assert not inliers[3] and not inliers[11]
        if outline == "authored":
            assert center_error < linear_error


def _convert_layer(path, scale, z_up):
    """Rewrite a layer in other units / up axis: points, translations, radii, correspondences."""
    to_z_up = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=np.float64) if z_up else np.eye(3)
    linear = scale * to_z_up  # column convention: p' = linear @ p
    layer = Sdf.Layer.FindOrOpen(os.fspath(path))
    stage = Usd.Stage.Open(layer)
    for prim in stage.TraverseAll():
        if prim.IsA(UsdGeom.Mesh):
            attribute = UsdGeom.Mesh(prim).GetPointsAttr()
            points = np.asarray(attribute.Get(), dtype=np.float64) @ linear.T
            attribute.Set(Vt.Vec3fArray.FromNumpy(points.astype(np.float32)))
            UsdGeom.Mesh(prim).GetExtentAttr().Set(Vt.Vec3fArray.FromNumpy(
                np.stack([points.min(axis=0), points.max(axis=0)]).astype(np.float32)))
        transform = prim.GetAttribute("xformOp:transform")
        if transform and transform.HasAuthoredValue():
            matrix = np.array(transform.Get(), dtype=np.float64)
            rotated = matrix.copy()
            rotated[:3, :3] = matrix[:3, :3] @ to_z_up.T  # rows are the local axes in world space
            rotated[3, :3] = linear @ matrix[3, :3]
            transform.Set(Gf.Matrix4d(rotated.tolist()))
        clipping = prim.GetAttribute("clippingRange")
        if clipping and clipping.HasAuthoredValue():
            clipping.Set(Gf.Vec2f(*(np.asarray(clipping.Get()) * scale).tolist()))
        if prim.GetTypeName() == tokens.LIGHT_PROBE:
            radius = prim.GetAttribute(tokens.SPHERE_RADIUS)
            radius.Set(radius.Get() * scale)
            scene_points = prim.GetAttribute(tokens.SCENE_POINTS)
            converted = np.asarray(scene_points.Get(), dtype=np.float64) @ linear.T
            scene_points.Set(Vt.Vec3fArray.FromNumpy(converted.astype(np.float32)))
    layer.Save()
    return linear


def test_centimetres_and_z_up_give_the_same_calibration(placement_sample, tmp_path):
    reference = process(placement_sample, tmp_path / "reference", stages=["calibrate"])
    copy = tmp_path / "cm_zup"
    shutil.copytree(placement_sample.parent, copy)
    stage_path = copy / placement_sample.name
    linear = None
    for layer in ("geometry.usda", "capture.usda"):
        linear = _convert_layer(copy / layer, 100.0, True)
    root = Sdf.Layer.FindOrOpen(os.fspath(stage_path))
    root.pseudoRoot.SetInfo("metersPerUnit", 0.01)
    root.pseudoRoot.SetInfo("upAxis", "Z")
    root.Save()
    converted = process(stage_path, tmp_path / "converted", stages=["calibrate"])
    for path, figures in reference.outcomes[0].report.figures.items():
        other = converted.outcomes[0].report.figures[path]
        expected = linear @ np.asarray(figures["sphere_center"])
        # float32 scene points in the layers limit agreement to ~1e-7 relative
        assert np.allclose(other["sphere_center"], expected, rtol=0, atol=1e-6 * np.linalg.norm(expected)), path
        assert np.allclose(other["camera_center"], linear @ np.asarray(figures["camera_center"]),
                           rtol=0, atol=1e-6 * np.linalg.norm(expected))
        assert other["camera_distance"] == pytest.approx(100.0 * figures["camera_distance"], rel=1e-6)
        assert other["inliers"] == figures["inliers"]


def test_calibration_preview_is_written_and_referenced(quick_sample, tmp_path):
    from usdrelight.io.ldr import read_bitmap_pixels

    result = process(quick_sample, tmp_path / "out", stages=["calibrate"], parameters={"calibrate.preview": True})
    stage = Usd.Stage.Open(os.fspath(result.result_path))
    for probe in read_capture(stage).probes:
        preview = stage.GetPrimAtPath(probe.path).GetAttribute(tokens.CALIBRATION_PREVIEW).Get()
        pixels = read_bitmap_pixels(preview.resolvedPath)
        assert pixels.shape[:2] == (probe.image_size[1], probe.image_size[0])


def _set_probe_attribute(stage_path, name, value, type_name, probe_index=0):
    layer = Sdf.Layer.FindOrOpen(os.fspath(stage_path.parent / "capture.usda"))
    stage = Usd.Stage.Open(layer)
    probe = [p for p in stage.TraverseAll() if p.GetTypeName() == tokens.LIGHT_PROBE][probe_index]
    probe.GetAttribute(name).Set(value) if probe.GetAttribute(name) else probe.CreateAttribute(name, type_name).Set(value)
    layer.Save()
    return probe.GetPath()


def test_collinear_correspondences_are_rejected(sample_copy, capsys):
    points = np.stack([np.linspace(-1.5, 1.5, 10), np.full(10, 1.0), np.full(10, -1.0)], axis=1).astype(np.float32)
    pixels = np.stack([np.linspace(30, 60, 10), np.linspace(30, 60, 10)], axis=1).astype(np.float32)
    path = _set_probe_attribute(sample_copy, tokens.SCENE_POINTS, Vt.Vec3fArray.FromNumpy(points), Sdf.ValueTypeNames.Point3fArray)
    _set_probe_attribute(sample_copy, tokens.IMAGE_POINTS, Vt.Vec2fArray.FromNumpy(pixels), Sdf.ValueTypeNames.Float2Array)
    assert cli.main(["process", os.fspath(sample_copy), "-o", os.fspath(sample_copy.parent / "out")]) == 2
    error = capsys.readouterr().err
    assert str(path) in error and "collinear" in error
    assert not (sample_copy.parent / "out" / "calibration.usda").exists()


def test_a_sphere_missing_from_the_photo_is_an_input_error(sample_copy, capsys):
    probe = read_capture(Usd.Stage.Open(os.fspath(sample_copy))).probes[0]
    write_exr(probe.image, np.full((probe.image_size[1], probe.image_size[0], 3), 0.3, np.float32))
    assert cli.main(["process", os.fspath(sample_copy), "-o", os.fspath(sample_copy.parent / "out")]) == 2
    error = capsys.readouterr().err
    assert probe.path in error and tokens.SPHERE_CENTER_PIXEL in error
    assert not (sample_copy.parent / "out" / "calibration.usda").exists()


def test_a_point_that_no_camera_can_see_in_the_sphere_is_reported(sample_copy, capsys):
    stage = Usd.Stage.Open(os.fspath(sample_copy))
    probe = read_capture(stage).probes[0]
    truth = scoring.load_truth(sample_copy.parent)
    _, entry = scoring.probe_truth(truth, probe.path)
    points = probe.scene_points.copy()
    # a point right behind the sphere, seen from the true camera: inside the blind cone
    center, camera = np.asarray(entry["sphere_center"]), np.asarray(entry["camera"]["center"])
    points[0] = center + (center - camera) / np.linalg.norm(center - camera) * 0.2
    _set_probe_attribute(sample_copy, tokens.SCENE_POINTS, Vt.Vec3fArray.FromNumpy(points.astype(np.float32)),
                         Sdf.ValueTypeNames.Point3fArray)
    code = cli.main(["process", os.fspath(sample_copy), "-o", os.fspath(sample_copy.parent / "out"),
                     "--stages", "calibrate"])
    error = capsys.readouterr().err
    assert code == 2 and probe.path in error and "[0]" in error
    assert not (sample_copy.parent / "out" / "calibration.usda").exists()


def test_outline_found_on_the_committed_sample_is_within_half_a_pixel(processed_room):
    """The authored (found) outline of every probe of the committed sample against the analytic
    outline of the true sphere and camera (truth.json): max distance around the ellipse < 0.5 px."""
    from usdrelight.io.draw import ellipse_points

    stage = Usd.Stage.Open(os.fspath(processed_room / "stage.usdrelight" / "result.usda"))
    truth = scoring.load_truth(processed_room)
    for probe in read_capture(stage).probes:
        prim = stage.GetPrimAtPath(probe.path)
        center = np.asarray(prim.GetAttribute(tokens.ELLIPSE_CENTER).Get(), dtype=np.float64)
        axes = np.asarray(prim.GetAttribute(tokens.ELLIPSE_AXES).Get(), dtype=np.float64)
        angle = float(prim.GetAttribute(tokens.ELLIPSE_ANGLE).Get())
        _, entry = scoring.probe_truth(truth, probe.path)
        true = entry["outline_ellipse"]
        found_points = ellipse_points(center, axes, angle, 20000)  # 0.04 px spacing
        true_points = ellipse_points(true["center"], true["axes"], true["angle"], 360)
        distance = np.min(np.linalg.norm(true_points[:, None] - found_points[None], axis=2), axis=1).max()
        print(f"{probe.path}: outline within {distance:.3f} px of the truth")
        assert distance < 0.5
