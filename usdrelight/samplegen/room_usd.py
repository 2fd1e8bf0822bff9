"""The synthetic room as USD layers: geometry.usda, capture.usda and the root stage.usda."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from usdrelight.optics.camera import Intrinsics
from usdrelight.samplegen.room_scene import CLIPPING_RANGE, CONDITIONS, SPHERE_RADIUS, SPHERE_REFLECTANCE, Placement, Pose, Surface


def write_geometry_layer(path: Path, surfaces: list[Surface]) -> None:
    """geometry.usda: /Room (Xform, defaultPrim) / Geometry / one triangle Mesh per surface, with
    RelightMaterialAPI (cluster, role) and a neutral grey displayColor (the true albedo stays out)."""
    from pxr import Sdf, Usd, UsdGeom, Vt

    from usdrelight.usd import tokens

    stage = Usd.Stage.CreateNew(os.fspath(path))
    _stage_metadata(stage)
    UsdGeom.Xform.Define(stage, "/Room")
    UsdGeom.Xform.Define(stage, "/Room/Geometry")
    for surface in surfaces:
        mesh = UsdGeom.Mesh.Define(stage, f"/Room/Geometry/{surface.name}")
        points = surface.vertices.astype(np.float32)
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points))
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(surface.triangles), 3, dtype=np.int32)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(surface.triangles.astype(np.int32).ravel()))
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
        mesh.CreateDoubleSidedAttr(False)
        mesh.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([points.min(0), points.max(0)])))
        mesh.CreateDisplayColorAttr(Vt.Vec3fArray.FromNumpy(np.full((1, 3), 0.5, dtype=np.float32)))
        prim = mesh.GetPrim()
        prim.ApplyAPI(tokens.MATERIAL_API)
        prim.CreateAttribute(tokens.MATERIAL_CLUSTER, Sdf.ValueTypeNames.Token).Set(surface.cluster)
        prim.CreateAttribute(tokens.ROLE, Sdf.ValueTypeNames.Token, variability=Sdf.VariabilityUniform).Set(surface.role)
    stage.SetDefaultPrim(stage.GetPrimAtPath("/Room"))
    stage.GetRootLayer().Save()


def _stage_metadata(stage) -> None:
    from pxr import UsdGeom

    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)


def _define_camera(stage, path: str, intrinsics: Intrinsics, pose: Pose | None):
    from pxr import Gf, UsdGeom

    camera = UsdGeom.Camera.Define(stage, path)
    camera.CreateFocalLengthAttr(float(intrinsics.focal_length))
    camera.CreateHorizontalApertureAttr(float(intrinsics.horizontal_aperture))
    camera.CreateVerticalApertureAttr(float(intrinsics.vertical_aperture))
    camera.CreateClippingRangeAttr(Gf.Vec2f(*CLIPPING_RANGE))
    camera.CreateProjectionAttr(UsdGeom.Tokens.perspective)
    if pose is not None:
        camera.AddTransformOp().Set(Gf.Matrix4d(pose.usd_matrix().tolist()))
    return camera


def write_capture_layer(path: Path, placements: dict[str, Placement], correspondences: dict, seed: int) -> None:
    """capture.usda: per condition an input-view Camera (pose, RelightCaptureAPI), a probe Camera
    (intrinsics only: its pose is estimated by calibration) and a RelightLightProbe (image, radius,
    correspondences, usage, reflectance; no transform, no outline: both are estimated)."""
    from pxr import Gf, Sdf, Usd, UsdGeom, Vt

    from usdrelight.usd import tokens

    stage = Usd.Stage.CreateNew(os.fspath(path))
    _stage_metadata(stage)
    stage.OverridePrim("/Room")
    for scope in ("/Room/Capture", "/Room/Capture/Views", "/Room/Capture/ProbeCameras", "/Room/Capture/Probes"):
        UsdGeom.Scope.Define(stage, scope)
    for condition in CONDITIONS:
        placement = placements[condition.name]
        view = _define_camera(stage, f"/Room/Capture/Views/{condition.name}", placement.view_intrinsics, placement.view_pose)
        view_prim = view.GetPrim()
        view_prim.ApplyAPI(tokens.CAPTURE_API)
        view_prim.CreateAttribute(tokens.IMAGE, Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(f"images/{condition.name}_view.exr"))
        view_prim.CreateAttribute(tokens.COLOR_SPACE, Sdf.ValueTypeNames.Token).Set(tokens.COLOR_SPACE_AUTO)
        view_prim.CreateAttribute(tokens.EXPOSURE, Sdf.ValueTypeNames.Float).Set(0.0)
        probe_camera = _define_camera(stage, f"/Room/Capture/ProbeCameras/{condition.name}", placement.probe_intrinsics, None)

        probe = stage.DefinePrim(f"/Room/Capture/Probes/{condition.name}", tokens.LIGHT_PROBE)
        probe.CreateAttribute(tokens.IMAGE, Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(f"images/{condition.name}_probe.exr"))
        probe.CreateAttribute(tokens.COLOR_SPACE, Sdf.ValueTypeNames.Token).Set(tokens.COLOR_SPACE_AUTO)
        probe.CreateAttribute(tokens.SPHERE_RADIUS, Sdf.ValueTypeNames.Double).Set(SPHERE_RADIUS)
        probe.CreateRelationship(tokens.CAMERA_REL).SetTargets([probe_camera.GetPath()])
        probe.CreateRelationship(tokens.INPUT_VIEW_REL).SetTargets([view.GetPath()])
        probe.CreateAttribute(tokens.USAGE, Sdf.ValueTypeNames.Token, variability=Sdf.VariabilityUniform).Set(condition.usage)
        probe.CreateAttribute(tokens.REFLECTANCE, Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*[SPHERE_REFLECTANCE] * 3))
        scene_points, image_points = correspondences[condition.name]
        probe.CreateAttribute(tokens.SCENE_POINTS, Sdf.ValueTypeNames.Point3fArray).Set(
            Vt.Vec3fArray.FromNumpy(scene_points.astype(np.float32))
        )
        probe.CreateAttribute(tokens.IMAGE_POINTS, Sdf.ValueTypeNames.Float2Array).Set(
            Vt.Vec2fArray.FromNumpy(image_points.astype(np.float32))
        )
    layer = stage.GetRootLayer()
    layer.GetPrimAtPath("/Room").specifier = Sdf.SpecifierOver  # the geometry layer defines /Room
    layer.customLayerData = {tokens.PROVENANCE_KEY: {"generator": "usdrelight.samplegen.room", "seed": int(seed)}}
    stage.WriteFallbackPrimTypes()
    layer.Save()


def write_root_layer(path: Path) -> None:
    """stage.usda: metadata and subLayers = [capture.usda, geometry.usda] (relative paths)."""
    from pxr import Usd

    stage = Usd.Stage.CreateNew(os.fspath(path))
    _stage_metadata(stage)
    stage.GetRootLayer().subLayerPaths = ["capture.usda", "geometry.usda"]
    stage.SetDefaultPrim(stage.GetPrimAtPath("/Room"))
    stage.WriteFallbackPrimTypes()
    stage.GetRootLayer().Save()
