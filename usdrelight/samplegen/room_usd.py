"""The synthetic room as USD layers: geometry.usda, capture.usda and the root stage.usda."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np

from usdrelight.optics.camera import Intrinsics
from usdrelight.samplegen.room_scene import CLIPPING_RANGE, ROOM_LAYOUT, Layout, Placement, Pose, Surface
from usdrelight.samplegen.stage_frame import DEFAULT_FRAME, StageFrame

# Every writer takes the stage's ``frame`` (stage_frame.StageFrame: metersPerUnit and upAxis): the
# scene model is in metres, Y up, and every length, point, pose and light transform is mapped
# through the frame as it is authored; the default frame authors the model unchanged.


def write_geometry_layer(path: Path, surfaces: list[Surface], frame: StageFrame = DEFAULT_FRAME) -> None:
    """geometry.usda: /Room (Xform, defaultPrim) / Geometry / one triangle Mesh per surface, with
    RelightMaterialAPI (cluster, role) and a neutral grey displayColor (the true albedo stays out)."""
    from pxr import Sdf, Usd, UsdGeom, Vt

    from usdrelight.usd import tokens

    stage = Usd.Stage.CreateNew(os.fspath(path))
    _stage_metadata(stage, frame)
    UsdGeom.Xform.Define(stage, "/Room")
    UsdGeom.Xform.Define(stage, "/Room/Geometry")
    for surface in surfaces:
        mesh = UsdGeom.Mesh.Define(stage, f"/Room/Geometry/{surface.name}")
        points = frame.points(surface.vertices).astype(np.float32)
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


def _stage_metadata(stage, frame: StageFrame = DEFAULT_FRAME) -> None:
    from pxr import UsdGeom

    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if frame.up_axis == "Z" else UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, frame.meters_per_unit)


def _define_camera(stage, path: str, intrinsics: Intrinsics, pose: Pose | None, frame: StageFrame = DEFAULT_FRAME):
    """A UsdGeomCamera: focal length and apertures as given (mm, whatever the stage's units),
    clipping range and pose in the stage's frame."""
    from pxr import Gf, UsdGeom

    camera = UsdGeom.Camera.Define(stage, path)
    camera.CreateFocalLengthAttr(float(intrinsics.focal_length))
    camera.CreateHorizontalApertureAttr(float(intrinsics.horizontal_aperture))
    camera.CreateVerticalApertureAttr(float(intrinsics.vertical_aperture))
    camera.CreateClippingRangeAttr(Gf.Vec2f(*(frame.length(c) for c in CLIPPING_RANGE)))
    camera.CreateProjectionAttr(UsdGeom.Tokens.perspective)
    if pose is not None:
        matrix = pose.usd_matrix() if frame.is_default else frame.usd_matrix(pose.rotation, pose.center)
        camera.AddTransformOp().Set(Gf.Matrix4d(matrix.tolist()))
    return camera


def write_capture_layer(path: Path, placements: dict[str, Placement], correspondences: dict, seed: int,
                        layout: Layout | None = None, frame: StageFrame = DEFAULT_FRAME,
                        view_images: dict[str, dict] | None = None) -> None:
    """capture.usda: per condition an input-view Camera (pose, RelightCaptureAPI), a probe Camera
    (intrinsics only: its pose is estimated by calibration) and a RelightLightProbe (image, radius,
    correspondences, usage, reflectance; no transform, no outline: both are estimated).

    layout : default :data:`ROOM_LAYOUT`; a condition whose probe is a named conductor
    (``probe_material``) leaves ``relight:reflectance`` unauthored (the user does not know it).
    frame : the stage's units and up axis (sphere radius, correspondences' scene points, poses)
    view_images : {condition: {"image": relative path, "color_space": name, "exposure": stops}} of
        input views not written as the default ``images/<condition>_view.exr`` (auto, exposure 0)
    """
    layout = layout or ROOM_LAYOUT
    view_images = view_images or {}
    from pxr import Gf, Sdf, Usd, UsdGeom, Vt

    from usdrelight.usd import tokens

    stage = Usd.Stage.CreateNew(os.fspath(path))
    _stage_metadata(stage, frame)
    stage.OverridePrim("/Room")
    for scope in ("/Room/Capture", "/Room/Capture/Views", "/Room/Capture/ProbeCameras", "/Room/Capture/Probes"):
        UsdGeom.Scope.Define(stage, scope)
    for condition in layout.conditions:
        placement = placements[condition.name]
        view = _define_camera(stage, f"/Room/Capture/Views/{condition.name}", placement.view_intrinsics, placement.view_pose,
                              frame)
        view_prim = view.GetPrim()
        view_prim.ApplyAPI(tokens.CAPTURE_API)
        image = view_images.get(condition.name, {"image": f"images/{condition.name}_view.exr",
                                                 "color_space": tokens.COLOR_SPACE_AUTO, "exposure": 0.0})
        view_prim.CreateAttribute(tokens.IMAGE, Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(image["image"]))
        view_prim.CreateAttribute(tokens.COLOR_SPACE, Sdf.ValueTypeNames.Token).Set(image["color_space"])
        view_prim.CreateAttribute(tokens.EXPOSURE, Sdf.ValueTypeNames.Float).Set(float(image["exposure"]))
        probe_camera = _define_camera(stage, f"/Room/Capture/ProbeCameras/{condition.name}", placement.probe_intrinsics, None,
                                      frame)

        probe = stage.DefinePrim(f"/Room/Capture/Probes/{condition.name}", tokens.LIGHT_PROBE)
        probe.CreateAttribute(tokens.IMAGE, Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(f"images/{condition.name}_probe.exr"))
        probe.CreateAttribute(tokens.COLOR_SPACE, Sdf.ValueTypeNames.Token).Set(tokens.COLOR_SPACE_AUTO)
        probe.CreateAttribute(tokens.SPHERE_RADIUS, Sdf.ValueTypeNames.Double).Set(frame.length(layout.sphere_radius))
        probe.CreateRelationship(tokens.CAMERA_REL).SetTargets([probe_camera.GetPath()])
        probe.CreateRelationship(tokens.INPUT_VIEW_REL).SetTargets([view.GetPath()])
        probe.CreateAttribute(tokens.USAGE, Sdf.ValueTypeNames.Token, variability=Sdf.VariabilityUniform).Set(condition.usage)
        if condition.probe_material is None:
            probe.CreateAttribute(tokens.REFLECTANCE, Sdf.ValueTypeNames.Color3f).Set(
                Gf.Vec3f(*[layout.sphere_reflectance] * 3))
        scene_points, image_points = correspondences[condition.name]
        probe.CreateAttribute(tokens.SCENE_POINTS, Sdf.ValueTypeNames.Point3fArray).Set(
            Vt.Vec3fArray.FromNumpy(frame.points(scene_points).astype(np.float32))
        )
        probe.CreateAttribute(tokens.IMAGE_POINTS, Sdf.ValueTypeNames.Float2Array).Set(
            Vt.Vec2fArray.FromNumpy(image_points.astype(np.float32))
        )
    layer = stage.GetRootLayer()
    layer.GetPrimAtPath("/Room").specifier = Sdf.SpecifierOver  # the geometry layer defines /Room
    provenance = {"generator": "usdrelight.samplegen.room", "seed": int(seed)}
    if not layout.is_room:
        provenance["variant"] = layout.name
    layer.customLayerData = {tokens.PROVENANCE_KEY: provenance}
    stage.WriteFallbackPrimTypes()
    layer.Save()


#: World-from-local rotation of USD's rotateX(-90) (column vectors): the soft box's local -Z to world -Y.
_ROTATE_X_MINUS_90 = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

#: The sample's lighting rig (RelightLightingRigAPI; paper section 5.4: a novel UsdLux illumination):
#: a soft box under the ceiling and a sky through the window.
RIG_NAME = "StudioRig"
RIG_HDRI = "courtyard.exr"
RIG_SOFTBOX = {"intensity": 12.0, "color": (1.0, 0.9, 0.8), "size": 0.8, "center": (0.0, 2.9, 0.0)}


def write_lighting_layer(path: Path, hdri_dir: Path, layout: Layout | None = None,
                         frame: StageFrame = DEFAULT_FRAME) -> None:
    """lighting.usda: /Room/Lighting/StudioRig (RelightLightingRigAPI) with a RectLight and a DomeLight.

    The DomeLight's HDRI is copied to ``images/`` beside the layer and referenced relatively.
    layout : default :data:`ROOM_LAYOUT`; in others the soft box hangs 0.1 m under the ceiling's
    centre (the room's is :data:`RIG_SOFTBOX`'s centre).
    frame : the stage's units and up axis; in any but the default the soft box's and the dome's
    transforms are one ``xformOp:transform`` each (the Y-up rig's, turned by the frame: the
    ``DomeLight``'s Y pole turns with it), the soft box's size in stage units.
    """
    layout = layout or ROOM_LAYOUT
    center = RIG_SOFTBOX["center"] if layout.is_room else (
        float(0.5 * (layout.room_min[0] + layout.room_max[0])), float(layout.room_max[1] - 0.1),
        float(0.5 * (layout.room_min[2] + layout.room_max[2])))
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux

    from usdrelight.usd import tokens

    stage = Usd.Stage.CreateNew(os.fspath(path))
    _stage_metadata(stage, frame)
    UsdGeom.Xform.Define(stage, "/Room/Lighting")
    rig = UsdGeom.Xform.Define(stage, f"/Room/Lighting/{RIG_NAME}").GetPrim()
    rig.ApplyAPI(tokens.LIGHTING_RIG_API)
    softbox = UsdLux.RectLight.Define(stage, rig.GetPath().AppendChild("Softbox"))
    softbox.CreateIntensityAttr(RIG_SOFTBOX["intensity"])
    softbox.CreateColorAttr(Gf.Vec3f(*RIG_SOFTBOX["color"]))
    softbox.CreateWidthAttr(frame.length(RIG_SOFTBOX["size"]))
    softbox.CreateHeightAttr(frame.length(RIG_SOFTBOX["size"]))
    dome = UsdLux.DomeLight.Define(stage, rig.GetPath().AppendChild("Sky"))
    if frame.is_default:
        softbox.AddTranslateOp().Set(Gf.Vec3d(*center))
        softbox.AddRotateXOp().Set(-90.0)  # RectLight emits along its local -Z: turned to face the floor
    else:
        softbox.AddTransformOp().Set(Gf.Matrix4d(frame.usd_matrix(_ROTATE_X_MINUS_90, center).tolist()))
        dome.AddTransformOp().Set(Gf.Matrix4d(frame.usd_matrix(np.eye(3), np.zeros(3)).tolist()))
    # A copy beside the layer keeps the sample self-contained (the HDRIs are CC0, samples/hdri).
    images = Path(path).parent / "images"
    images.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(Path(hdri_dir) / RIG_HDRI, images / RIG_HDRI)
    dome.CreateTextureFileAttr(Sdf.AssetPath(f"./images/{RIG_HDRI}"))
    dome.CreateTextureFormatAttr(UsdLux.Tokens.latlong)
    stage.GetRootLayer().GetPrimAtPath("/Room").specifier = Sdf.SpecifierOver  # defined by geometry.usda
    stage.GetRootLayer().Save()


def write_root_layer(path: Path, frame: StageFrame = DEFAULT_FRAME) -> None:
    """stage.usda: metadata (metersPerUnit, upAxis of ``frame``) and subLayers = [lighting.usda,
    capture.usda, geometry.usda] (relative)."""
    from pxr import Usd

    stage = Usd.Stage.CreateNew(os.fspath(path))
    _stage_metadata(stage, frame)
    stage.GetRootLayer().subLayerPaths = ["lighting.usda", "capture.usda", "geometry.usda"]
    stage.SetDefaultPrim(stage.GetPrimAtPath("/Room"))
    stage.WriteFallbackPrimTypes()
    stage.GetRootLayer().Save()


#: The Fig. 13 example (paper section 5.4): virtual objects and a material edit over the result.
VIRTUAL_OBJECTS_LAYER = "virtual_objects.usda"
CHROME_BALL_RADIUS = 0.2
CLAY_BLOB_RADIUS = 0.16
CHROME = {"diffuseColor": (0.95, 0.95, 0.95), "metallic": 1.0, "roughness": 0.05}
CLAY = {"diffuseColor": (0.72, 0.55, 0.45), "roughness": 1.0, "specularColor": (0.0, 0.0, 0.0), "useSpecularWorkflow": 1}


def floor_spots(view: Pose, radii: tuple[float, ...], margin: float = 0.08, layout: Layout | None = None
                ) -> list[np.ndarray]:
    """Centres on the floor for objects of the given radii, side by side between the box and the
    ``view`` (the relight view looks at the sphere above the box), clear of the box and the walls:
    moved out from the box towards the camera until every object fits."""
    layout = layout or ROOM_LAYOUT
    box_center = 0.5 * (layout.box_min + layout.box_max)
    towards_camera = np.array([view.center[0] - box_center[0], 0.0, view.center[2] - box_center[2]])
    towards_camera /= np.linalg.norm(towards_camera)
    side = np.cross(towards_camera, [0.0, 1.0, 0.0])
    spacing = 2.6 * max(radii)
    for distance in np.arange(0.3, 2.5, 0.05):
        base = box_center + distance * towards_camera
        spots = [base + (index - (len(radii) - 1) / 2) * spacing * side for index in range(len(radii))]
        spots = [np.array([p[0], r, p[2]]) for p, r in zip(spots, radii)]
        if all(_clear(p, r + margin, layout) for p, r in zip(spots, radii)):
            return spots
    raise RuntimeError("no free floor spot in front of the box")  # pragma: no cover - constants


def _clear(center: np.ndarray, radius: float, layout: Layout) -> bool:
    lo, hi = layout.room_min, layout.room_max
    inside = np.all(center[[0, 2]] - radius > lo[[0, 2]]) and np.all(center[[0, 2]] + radius < hi[[0, 2]])
    nearest = np.clip(center, layout.box_min, layout.box_max)
    return bool(inside and np.linalg.norm((center - nearest)[[0, 2]]) > radius)


def write_virtual_objects_layer(path: Path, view: Pose, layout: Layout | None = None,
                                frame: StageFrame = DEFAULT_FRAME) -> None:
    """virtual_objects.usda over ``stage.usdrelight/result.usda``: a chrome ball (UsdGeomSphere) and
    a clay blob (a Mesh with ``relight:role = "virtual"``) on the floor in front of the relight
    view, and the estimated box re-bound to clay (a material edit in a stronger layer).
    view : the relight view's pose in the generator's frame; frame : the stage's (radii, points
    and translations authored in it)."""
    import trimesh
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, Vt

    from usdrelight.usd import tokens

    stage = Usd.Stage.CreateNew(os.fspath(path))
    _stage_metadata(stage, frame)
    stage.GetRootLayer().subLayerPaths = ["stage.usdrelight/result.usda"]
    stage.GetRootLayer().documentation = (
        "Paper Fig. 13: virtual objects (a chrome ball, a clay blob) and an edited material (the box as clay) "
        "over the processed sample. Process samples/room/stage.usda first, then e.g. "
        "usdrelight render virtual_objects.usda --camera /Room/Capture/Views/relight --lighting relight -o fig13.exr")
    UsdGeom.Scope.Define(stage, "/Room/VirtualMaterials")
    materials = {}
    for name, inputs in (("Chrome", CHROME), ("Clay", CLAY)):
        material = UsdShade.Material.Define(stage, f"/Room/VirtualMaterials/{name}")
        shader = UsdShade.Shader.Define(stage, material.GetPath().AppendChild("PreviewSurface"))
        shader.CreateIdAttr("UsdPreviewSurface")
        for key, value in inputs.items():
            kind = {tuple: Sdf.ValueTypeNames.Color3f, int: Sdf.ValueTypeNames.Int}.get(type(value), Sdf.ValueTypeNames.Float)
            shader.CreateInput(key, kind).Set(Gf.Vec3f(*value) if isinstance(value, tuple) else value)
        material.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
        materials[name] = material
    ball_center, blob_center = floor_spots(view, (CHROME_BALL_RADIUS, CLAY_BLOB_RADIUS), layout=layout)
    UsdGeom.Xform.Define(stage, "/Room/Virtual")
    ball = UsdGeom.Sphere.Define(stage, "/Room/Virtual/ChromeBall")
    ball.CreateRadiusAttr(frame.length(CHROME_BALL_RADIUS))
    ball.AddTranslateOp().Set(Gf.Vec3d(*map(float, frame.points(ball_center))))
    UsdShade.MaterialBindingAPI.Apply(ball.GetPrim()).Bind(materials["Chrome"])
    blob = trimesh.creation.icosphere(subdivisions=2, radius=CLAY_BLOB_RADIUS)
    mesh = UsdGeom.Mesh.Define(stage, "/Room/Virtual/ClayBlob")
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(frame.local_points(np.asarray(blob.vertices)).astype(np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(blob.faces), 3, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.asarray(blob.faces, dtype=np.int32).ravel()))
    mesh.AddTranslateOp().Set(Gf.Vec3d(*map(float, frame.points(blob_center))))
    mesh.GetPrim().ApplyAPI(tokens.MATERIAL_API)
    mesh.GetPrim().CreateAttribute(tokens.ROLE, Sdf.ValueTypeNames.Token, custom=False,
                                   variability=Sdf.VariabilityUniform).Set(tokens.ROLE_VIRTUAL)
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(materials["Clay"])
    box = stage.OverridePrim("/Room/Geometry/Box")
    UsdShade.MaterialBindingAPI.Apply(box).Bind(materials["Clay"])
    for over in ("/Room", "/Room/Geometry"):  # defined by geometry.usda
        stage.GetRootLayer().GetPrimAtPath(over).specifier = Sdf.SpecifierOver
    stage.GetRootLayer().Save()
