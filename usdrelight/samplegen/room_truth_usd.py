"""The sample room's ground truth as a USD layer: true materials and lights of one condition.

``truth/<condition>_truth.usda`` sublayers ``../stage.usda`` and adds what the capture does not
contain (truth.json is the source):

* a UsdPreviewSurface per material cluster with only ``diffuseColor`` authored (the true albedo;
  the bridge maps it to a Lambertian ``diffuse``, as the sample was rendered), bound to its meshes;
* the ceiling light as ``UsdLuxMeshLightAPI`` on the ``CeilingLight`` mesh (intensity 1,
  color = the emitted radiance, normalize off: radiance = the sample's emitter radiance exactly,
  one-sided along the mesh's winding like Mitsuba's ``area`` emitter);
* the window HDRI as a ``DomeLight`` (latlong, ``intensity`` = the sample's envmap scale,
  ``xformOp:rotateY`` = its rotation: Mitsuba's ``rotate(+Y, angle)`` and USD's rotateY are the
  same right-handed rotation), after the stage's frame rotation on a Z-up stage (truth.json's
  ``stage_frame``: an ``xformOp:transform`` first, so that the dome turns with the room).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade

from usdrelight.samplegen.room_scene import hdri_directory
from usdrelight.samplegen.stage_frame import frame_from_truth
from usdrelight.usd import tokens

TRUTH_DIR = "truth"
MATERIALS_SCOPE = "TruthMaterials"
LIGHTS_SCOPE = "TruthLights"


def write_truth_stage(sample_dir, condition: str) -> Path:
    """Write ``<sample_dir>/truth/<condition>_truth.usda``; returns its path."""
    sample_dir = Path(sample_dir)
    truth = json.loads((sample_dir / TRUTH_DIR / "truth.json").read_text())
    if condition not in truth["conditions"]:
        raise KeyError(f"unknown condition {condition!r}; the sample has {sorted(truth['conditions'])}")
    path = sample_dir / TRUTH_DIR / f"{condition}_truth.usda"
    layer = Sdf.Layer.FindOrOpen(os.fspath(path)) if path.exists() else None
    if layer is None:
        layer = Sdf.Layer.CreateNew(os.fspath(path))
    layer.Clear()
    layer.subLayerPaths.append("../stage.usda")
    stage = Usd.Stage.Open(layer)
    root = stage.GetDefaultPrim() or stage.GetPrimAtPath("/Room")
    layer.defaultPrim = root.GetName()
    base = Sdf.Layer.FindOrOpen(os.fspath(sample_dir / "stage.usda"))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.GetStageUpAxis(stage) if base is None else base.pseudoRoot.GetInfo("upAxis"))
    if base is not None and base.pseudoRoot.HasInfo("metersPerUnit"):
        UsdGeom.SetStageMetersPerUnit(stage, base.pseudoRoot.GetInfo("metersPerUnit"))
    mesh_prims = {m["name"]: m["prim"] for m in truth["meshes"]}
    _, rotation = frame_from_truth(truth)
    rotation = None if np.array_equal(rotation, np.eye(3)) else rotation

    # --- materials -------------------------------------------------------------------------
    scope = UsdGeom.Scope.Define(stage, root.GetPath().AppendChild(MATERIALS_SCOPE))
    for cluster, material_truth in truth["materials"].items():
        material = UsdShade.Material.Define(stage, scope.GetPath().AppendChild(cluster))
        shader = UsdShade.Shader.Define(stage, material.GetPath().AppendChild("PreviewSurface"))
        shader.CreateIdAttr("UsdPreviewSurface")
        shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*material_truth["albedo"]))
        material.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
        for mesh_name in material_truth["meshes"]:
            prim = stage.GetPrimAtPath(mesh_prims[mesh_name])
            UsdShade.MaterialBindingAPI.Apply(prim).Bind(material)

    # --- lights ------------------------------------------------------------------------------
    # The user's lighting rigs are novel light for relighting, not this condition's: deactivated.
    rigs = [prim.GetPath() for prim in stage.Traverse() if prim.HasAPI(tokens.LIGHTING_RIG_API)]
    for rig in rigs:
        stage.GetPrimAtPath(rig).SetActive(False)
    lights = truth["conditions"][condition]["lights"]
    for light in lights:
        if light["type"] == "area" and light.get("on") and any(light["radiance"]):
            prim = stage.GetPrimAtPath(mesh_prims[light["mesh"]])
            UsdLux.MeshLightAPI.Apply(prim)
            mesh_light = UsdLux.LightAPI(prim)
            mesh_light.CreateIntensityAttr(1.0)
            mesh_light.CreateColorAttr(Gf.Vec3f(*light["radiance"]))
            mesh_light.CreateNormalizeAttr(False)
        elif light["type"] == "envmap":
            dome = UsdLux.DomeLight.Define(stage, root.GetPath().AppendChild(LIGHTS_SCOPE).AppendChild("Window"))
            hdri = hdri_directory() / light["hdri"]
            dome.CreateTextureFileAttr(Sdf.AssetPath(os.path.relpath(hdri, path.parent)))
            dome.CreateTextureFormatAttr(UsdLux.Tokens.latlong)
            dome.CreateIntensityAttr(float(light["scale"]))
            if rotation is not None:
                frame_matrix = np.eye(4)
                frame_matrix[:3, :3] = rotation.T  # row-vector USD matrix of the frame's rotation
                dome.AddTransformOp().Set(Gf.Matrix4d(frame_matrix.tolist()))
            dome.AddRotateYOp().Set(float(light["rotation_y_degrees"]))
    layer.Save()
    return path


def write_all_truth_stages(sample_dir) -> list[Path]:
    """One truth layer per condition of the sample (the conditions truth.json lists)."""
    truth = json.loads((Path(sample_dir) / TRUTH_DIR / "truth.json").read_text())
    return [write_truth_stage(sample_dir, name) for name in truth["conditions"]]
