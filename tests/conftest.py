"""Shared fixtures: small real capture stages (USD layers + EXR files), no mocks."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

import usdrelight  # noqa: F401  (schemas)
from pxr import Gf, Sdf, Usd, UsdGeom, Vt

from usdrelight.io.exr import write_exr
from usdrelight.usd import tokens


def _box_mesh(stage: Usd.Stage, path: str, size=(4.0, 3.0, 3.5)) -> Usd.Prim:
    sx, sy, sz = (s / 2 for s in size)
    points = [(-sx, 0, -sz), (sx, 0, -sz), (sx, 0, sz), (-sx, 0, sz),
              (-sx, 2 * sy, -sz), (sx, 2 * sy, -sz), (sx, 2 * sy, sz), (-sx, 2 * sy, sz)]
    # faces wound so that normals point into the room
    faces = [(3, 2, 1, 0), (5, 6, 7, 4), (1, 5, 4, 0), (7, 6, 2, 3), (4, 7, 3, 0), (2, 6, 5, 1)]
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr(Vt.Vec3fArray([Gf.Vec3f(*p) for p in points]))
    mesh.CreateFaceVertexCountsAttr([4] * len(faces))
    mesh.CreateFaceVertexIndicesAttr([i for f in faces for i in f])
    prim = mesh.GetPrim()
    prim.ApplyAPI(tokens.MATERIAL_API)
    prim.CreateAttribute(tokens.MATERIAL_CLUSTER, Sdf.ValueTypeNames.Token).Set("walls")
    return prim


def make_minimal_capture(folder: Path, *, n_points: int = 8, probe_size=(64, 64), view_size=(48, 32)) -> Path:
    """A small capture in the contract: root layer + geometry + capture sublayers, real EXRs.

    It passes the contract checks; its correspondences are not physically consistent (use the
    sample generator for calibratable data).
    """
    folder = Path(folder)
    (folder / "images").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(7)
    write_exr(folder / "images" / "probe.exr", rng.random((probe_size[1], probe_size[0], 3), dtype=np.float32))
    write_exr(folder / "images" / "view.exr", rng.random((view_size[1], view_size[0], 3), dtype=np.float32))

    geometry = Usd.Stage.CreateNew(os.fspath(folder / "geometry.usda"))
    UsdGeom.Xform.Define(geometry, "/Set")
    _box_mesh(geometry, "/Set/Geometry/Room")
    geometry.GetRootLayer().Save()

    capture = Usd.Stage.CreateNew(os.fspath(folder / "capture.usda"))
    view = UsdGeom.Camera.Define(capture, "/Set/Capture/View")
    view.CreateFocalLengthAttr(24.0)
    view.CreateHorizontalApertureAttr(36.0)
    view.CreateVerticalApertureAttr(24.0)
    view.AddTranslateOp().Set(Gf.Vec3d(0, 1.5, 1.5))
    view.GetPrim().ApplyAPI(tokens.CAPTURE_API)
    view.GetPrim().CreateAttribute(tokens.IMAGE, Sdf.ValueTypeNames.Asset).Set("./images/view.exr")
    probe_camera = UsdGeom.Camera.Define(capture, "/Set/Capture/ProbeCamera")
    probe_camera.CreateFocalLengthAttr(200.0)
    probe_camera.CreateHorizontalApertureAttr(36.0)
    probe_camera.CreateVerticalApertureAttr(36.0)
    probe = capture.DefinePrim("/Set/Capture/Probe", tokens.LIGHT_PROBE)
    probe.CreateAttribute(tokens.IMAGE, Sdf.ValueTypeNames.Asset).Set("./images/probe.exr")
    probe.CreateAttribute(tokens.SPHERE_RADIUS, Sdf.ValueTypeNames.Double).Set(0.05)
    probe.CreateRelationship(tokens.CAMERA_REL).SetTargets([probe_camera.GetPath()])
    probe.CreateRelationship(tokens.INPUT_VIEW_REL).SetTargets([view.GetPath()])
    scene_points = rng.uniform([-2, 0, -1.75], [2, 3, 1.75], (n_points, 3))
    image_points = rng.uniform(10, 54, (n_points, 2))
    probe.CreateAttribute(tokens.SCENE_POINTS, Sdf.ValueTypeNames.Point3fArray).Set(Vt.Vec3fArray.FromNumpy(scene_points.astype(np.float32)))
    probe.CreateAttribute(tokens.IMAGE_POINTS, Sdf.ValueTypeNames.Float2Array).Set(Vt.Vec2fArray.FromNumpy(image_points.astype(np.float32)))
    capture.WriteFallbackPrimTypes()
    capture.GetRootLayer().Save()

    root = Sdf.Layer.CreateNew(os.fspath(folder / "stage.usda"))
    root.subLayerPaths = ["./capture.usda", "./geometry.usda"]
    root.defaultPrim = "Set"
    root.pseudoRoot.SetInfo("metersPerUnit", 1.0)
    root.pseudoRoot.SetInfo("upAxis", "Y")
    root.Save()
    return folder / "stage.usda"


@pytest.fixture
def minimal_capture(tmp_path) -> Path:
    return make_minimal_capture(tmp_path / "capture")


@pytest.fixture(scope="session")
def quick_sample(tmp_path_factory) -> Path:
    """A quick synthetic room capture rendered with Mitsuba (generated once per test session).

    Tests must not modify it: copy it (``copy_sample``) before editing.
    """
    from usdrelight.samplegen import SAMPLES

    return Path(SAMPLES["room"](tmp_path_factory.mktemp("quick_room"), seed=3, quick=True))


@pytest.fixture
def sample_copy(quick_sample, tmp_path) -> Path:
    """A private copy of the quick sample's folder; returns its stage path."""
    import shutil

    target = tmp_path / "room"
    shutil.copytree(quick_sample.parent, target)
    return target / quick_sample.name


SAMPLE_ROOM = Path(__file__).resolve().parents[1] / "samples" / "room"


@pytest.fixture(scope="session")
def processed_room(tmp_path_factory) -> Path:
    """The committed sample, copied and processed through every stage (once per session).

    Returns the copy's folder; outputs are in ``<folder>/stage.usdrelight``. Read-only for tests.
    """
    import shutil

    from usdrelight.pipeline import process

    folder = tmp_path_factory.mktemp("processed") / "room"
    shutil.copytree(SAMPLE_ROOM, folder)
    # relight: the scored views at the default 256 spp, the others at 16 (they are only looked at)
    process(folder / "stage.usda", parameters={"relight.spp": 16})
    return folder
