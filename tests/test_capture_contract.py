"""The capture contract: a valid capture reads; each invalid input exits 2 and writes nothing."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, Vt

from usdrelight import cli
from usdrelight.errors import CaptureError, ImageError
from usdrelight.usd import tokens
from usdrelight.usd.capture import read_capture
from usdrelight.usd.validate import validate


def _edit(stage_path: Path, layer: str, edit) -> None:
    layer_obj = Sdf.Layer.FindOrOpen(os.fspath(stage_path.parent / layer))
    stage = Usd.Stage.Open(layer_obj)
    edit(stage)
    layer_obj.Save()


def test_valid_capture_round_trips(minimal_capture):
    capture = read_capture(Usd.Stage.Open(os.fspath(minimal_capture)))
    assert capture.meters_per_unit == 1.0 and capture.up_axis == "Y"
    (probe,) = capture.probes
    assert probe.image_size == (64, 64)
    assert probe.sphere_radius == pytest.approx(0.05)
    assert probe.scene_points.shape == (8, 3) and probe.image_points.shape == (8, 2)
    assert probe.input_view == "/Set/Capture/View"
    assert probe.intrinsics.pixel_focal == pytest.approx((200 * 64 / 36, 200 * 64 / 36))
    (view,) = capture.views
    assert np.allclose(view.camera.camera_center, (0, 1.5, 1.5))
    (mesh,) = capture.meshes
    assert mesh.triangles.shape == (12, 3) and mesh.material_cluster == "walls"
    assert validate(minimal_capture) == [] or all(f.severity != "error" for f in validate(minimal_capture))


def _set(path, value, type_name):
    def edit(stage):
        prim_path, _, name = path.rpartition(".")
        prim = stage.GetPrimAtPath(prim_path) or stage.OverridePrim(prim_path)
        prim.CreateAttribute(name, type_name).Set(value)
    return edit


def _missing_image(stage_path):
    os.unlink(stage_path.parent / "images" / "probe.exr")


def _unreadable_exr(stage_path):
    path = stage_path.parent / "images" / "probe.exr"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])


def _wrong_channels(stage_path):
    from usdrelight.io.exr import write_exr

    write_exr(stage_path.parent / "images" / "probe.exr", {"Z": np.ones((64, 64), np.float32), "W": np.ones((64, 64), np.float32)})


def _remove_camera_intrinsics(stage_path):
    layer = Sdf.Layer.FindOrOpen(os.fspath(stage_path.parent / "capture.usda"))
    layer.GetPrimAtPath("/Set/Capture/ProbeCamera").RemoveProperty(
        layer.GetAttributeAtPath("/Set/Capture/ProbeCamera.focalLength"))
    layer.Save()


def _empty_mesh(stage_path):
    _edit(stage_path, "geometry.usda", _set("/Set/Geometry/Room.faceVertexCounts", Vt.IntArray(), Sdf.ValueTypeNames.IntArray))
    _edit(stage_path, "geometry.usda", _set("/Set/Geometry/Room.faceVertexIndices", Vt.IntArray(), Sdf.ValueTypeNames.IntArray))


def _time_sampled_pose(stage_path, default=False):
    """The input view's translate only as a time sample (a DCC export at the photo's frame), or
    with ``default`` as a default and samples."""
    def edit(stage):
        attribute = UsdGeom.Xformable(stage.GetPrimAtPath("/Set/Capture/View")).GetOrderedXformOps()[0].GetAttr()
        value = attribute.Get()
        if not default:
            attribute.Clear()
        attribute.Set(value, 1.0)
        attribute.Set(value + Gf.Vec3d(0.1, 0, 0), 2.0)
    _edit(stage_path, "capture.usda", edit)


INVALID = {
    "pose only time-sampled": (_time_sampled_pose, CaptureError, "no default value"),
    "missing image file": (_missing_image, ImageError, "not found"),
    "unreadable EXR": (_unreadable_exr, ImageError, "probe.exr"),
    "wrong channel count": (_wrong_channels, ImageError, "channel"),
    "unknown colour space": (lambda p: _edit(p, "capture.usda", _set("/Set/Capture/Probe." + tokens.COLOR_SPACE, "sRGB gamma 9", Sdf.ValueTypeNames.Token)),
                             ImageError, "lin_rec709"),
    "non-positive radius": (lambda p: _edit(p, "capture.usda", _set("/Set/Capture/Probe." + tokens.SPHERE_RADIUS, -0.05, Sdf.ValueTypeNames.Double)),
                            CaptureError, "must be > 0"),
    "array length mismatch": (lambda p: _edit(p, "capture.usda", _set("/Set/Capture/Probe." + tokens.IMAGE_POINTS,
                                                                      Vt.Vec2fArray.FromNumpy(np.ones((5, 2), np.float32)), Sdf.ValueTypeNames.Float2Array)),
                              CaptureError, "8 scene points but 5 image points"),
    "too few correspondences": (lambda p: (_edit(p, "capture.usda", _set("/Set/Capture/Probe." + tokens.IMAGE_POINTS,
                                                                         Vt.Vec2fArray.FromNumpy(np.ones((4, 2), np.float32)), Sdf.ValueTypeNames.Float2Array)),
                                           _edit(p, "capture.usda", _set("/Set/Capture/Probe." + tokens.SCENE_POINTS,
                                                                         Vt.Vec3fArray.FromNumpy(np.ones((4, 3), np.float32)), Sdf.ValueTypeNames.Point3fArray))),
                                CaptureError, "at least 6"),
    "camera without intrinsics": (_remove_camera_intrinsics, CaptureError, "focalLength"),
    "mesh with no faces": (_empty_mesh, CaptureError, "no points or no faces"),
}


@pytest.mark.parametrize("case", sorted(INVALID))
def test_invalid_input_exits_2_and_writes_nothing(case, minimal_capture, capsys):
    corrupt, error_type, text = INVALID[case]
    corrupt(minimal_capture)
    with pytest.raises(error_type) as raised:
        read_capture(Usd.Stage.Open(os.fspath(minimal_capture)))
    assert text in str(raised.value)
    out_dir = minimal_capture.parent / "out"
    before = sorted(p.name for p in minimal_capture.parent.rglob("*"))
    assert cli.main(["process", os.fspath(minimal_capture), "-o", os.fspath(out_dir)]) == 2
    message = capsys.readouterr().err
    assert text in message and ("/Set/" in message or "probe.exr" in message)
    assert not out_dir.exists()
    assert sorted(p.name for p in minimal_capture.parent.rglob("*")) == before


def test_validate_finds_a_planted_error(minimal_capture, capsys):
    assert cli.main(["validate", os.fspath(minimal_capture)]) == 0
    _edit(minimal_capture, "capture.usda", _set("/Set/Capture/Probe." + tokens.SPHERE_RADIUS, 0.0, Sdf.ValueTypeNames.Double))
    assert cli.main(["validate", os.fspath(minimal_capture)]) == 2
    out = capsys.readouterr().out
    assert "/Set/Capture/Probe.relight:sphereRadius" in out and "1 error(s)" in out


def test_validate_runs_usd_validators(tmp_path):
    layer = Sdf.Layer.CreateNew(os.fspath(tmp_path / "bare.usda"))
    Usd.Stage.Open(layer).DefinePrim("/A", "Xform")
    layer.Save()
    findings = validate(tmp_path / "bare.usda")
    sources = {f.source for f in findings if f.severity == "error"}
    assert any("StageMetadataChecker" in s for s in sources)


def test_command_line_exit_code_as_subprocess(minimal_capture):
    _missing_image(minimal_capture)
    result = subprocess.run([sys.executable, "-m", "usdrelight.cli", "process", os.fspath(minimal_capture)],
                            capture_output=True, text=True)
    assert result.returncode == 2, result.stderr
    assert "probe.exr" in result.stderr and "not found" in result.stderr
    assert "Traceback" not in result.stderr


def test_degenerate_meshes_and_triangles_are_named_in_a_warning(minimal_capture, caplog):
    """A mesh whose points all coincide, and a mesh with one zero-area triangle among good ones, are
    accepted (the capture stays valid) with a warning naming each prim; a clean mesh gets none."""
    import logging

    def add(stage):
        collapsed = UsdGeom.Mesh.Define(stage, "/Set/Geometry/Collapsed")
        collapsed.CreatePointsAttr([(1, 1, 1)] * 4)
        collapsed.CreateFaceVertexCountsAttr([4])
        collapsed.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
        sliver = UsdGeom.Mesh.Define(stage, "/Set/Geometry/Sliver")
        sliver.CreatePointsAttr([(0, 0, 0), (1, 0, 0), (0, 1, 0), (2, 0, 0)])
        sliver.CreateFaceVertexCountsAttr([3, 3])
        sliver.CreateFaceVertexIndicesAttr([0, 1, 2, 0, 1, 3])  # the second is on a line
    _edit(minimal_capture, "geometry.usda", add)
    with caplog.at_level(logging.WARNING, logger="usdrelight"):
        read_capture(Usd.Stage.Open(os.fspath(minimal_capture)))
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any("/Set/Geometry/Collapsed" in w and "points all coincide" in w for w in warnings), warnings
    assert any("/Set/Geometry/Sliver" in w and "1 of 2 triangles have zero area" in w for w in warnings), warnings
    assert not any("/Set/Geometry/Room" in w for w in warnings)
    findings = [f for f in validate(minimal_capture) if "Collapsed" in str(f) or "Sliver" in str(f)]
    assert findings and all(f.severity == "warning" for f in findings)


def instance_mesh(stage_path: Path, layer: str, mesh_path: str, *, translate=(0.0, 0.0, 0.0)) -> str:
    """Move the mesh ``mesh_path`` of ``layer`` into an asset layer (props.usda) and put an
    instanceable Xform referencing it in its place, translated by ``translate`` with the asset's
    mesh moved back by as much (the world geometry is unchanged); returns the instance proxy's path."""
    source = Sdf.Layer.FindOrOpen(os.fspath(stage_path.parent / layer))
    name = Sdf.Path(mesh_path).name
    props = Sdf.Layer.CreateNew(os.fspath(stage_path.parent / "props.usda"))
    Usd.Stage.Open(props).DefinePrim("/Prop", "Xform")
    Sdf.CopySpec(source, mesh_path, props, f"/Prop/{name}")
    props.defaultPrim = "Prop"
    if any(translate):
        asset = Usd.Stage.Open(props)
        mesh = UsdGeom.Mesh(asset.GetPrimAtPath(f"/Prop/{name}"))
        points = np.asarray(mesh.GetPointsAttr().Get(), dtype=np.float64) - np.asarray(translate)
        mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(points.astype(np.float32)))
    props.Save()
    parent = source.GetPrimAtPath(Sdf.Path(mesh_path).GetParentPath())
    del parent.nameChildren[name]
    source.Save()
    stage = Usd.Stage.Open(source)
    instance = UsdGeom.Xform.Define(stage, Sdf.Path(mesh_path).GetParentPath().AppendChild(f"{name}Instance"))
    instance.AddTranslateOp().Set(Gf.Vec3d(*translate))
    instance.GetPrim().GetReferences().AddReference("./props.usda", "/Prop")
    instance.GetPrim().SetInstanceable(True)
    source.Save()
    return str(instance.GetPath().AppendChild(name))


def test_a_mesh_inside_an_instance_is_scene_geometry_with_its_world_transform(minimal_capture):
    """Set dressing is instanced in production: a mesh inside an instanceable reference (an
    instance proxy) is read like any other, at its world position -- not skipped (it was: the
    photographs showed a surface the scene did not have)."""
    before = read_capture(Usd.Stage.Open(os.fspath(minimal_capture))).meshes[0]
    path = instance_mesh(minimal_capture, "geometry.usda", before.path, translate=(0.3, -0.2, 0.5))
    stage = Usd.Stage.Open(os.fspath(minimal_capture))
    assert stage.GetPrimAtPath(path).IsInstanceProxy()
    meshes = read_capture(stage).meshes
    assert [m.path for m in meshes] == [path]
    np.testing.assert_allclose(meshes[0].points_world[meshes[0].triangles], before.points_world[before.triangles],
                               atol=1e-6)


def test_an_estimated_mesh_inside_an_instance_is_an_input_error(minimal_capture, capsys):
    """Its Material binding and per-face primvars cannot be authored on an instance proxy: exit 2,
    naming the mesh and its instance, nothing written."""
    def estimate(stage):
        prim = stage.GetPrimAtPath("/Set/Geometry/Room")
        prim.ApplyAPI(tokens.MATERIAL_API)
        prim.CreateAttribute(tokens.ROLE, Sdf.ValueTypeNames.Token).Set(tokens.ROLE_ESTIMATE)
        prim.CreateAttribute(tokens.MATERIAL_CLUSTER, Sdf.ValueTypeNames.Token).Set("walls")
    _edit(minimal_capture, "geometry.usda", estimate)
    path = instance_mesh(minimal_capture, "geometry.usda", "/Set/Geometry/Room")
    with pytest.raises(CaptureError) as raised:
        read_capture(Usd.Stage.Open(os.fspath(minimal_capture)))
    assert path in str(raised.value) and "/Set/Geometry/RoomInstance" in str(raised.value)
    out_dir = minimal_capture.parent / "out"
    assert cli.main(["process", os.fspath(minimal_capture), "-o", os.fspath(out_dir)]) == 2
    assert "instanceable = false" in capsys.readouterr().err
    assert not out_dir.exists()


def test_time_samples_beside_a_default_are_a_warning_naming_the_attribute(minimal_capture, caplog):
    """A capture is read at the default time: samples beside a default are ignored, and said so."""
    import logging

    _time_sampled_pose(minimal_capture, default=True)
    with caplog.at_level(logging.WARNING, logger="usdrelight"):
        capture = read_capture(Usd.Stage.Open(os.fspath(minimal_capture)))
    np.testing.assert_allclose(capture.views[0].camera.camera_center, [0.0, 1.5, 1.5])
    assert any("/Set/Capture/View.xformOp:translate" in r.getMessage() and "time sample" in r.getMessage()
               for r in caplog.records)
