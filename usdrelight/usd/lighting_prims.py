"""A probe lighting as plain USD: UsdLux lights and emissive UsdPreviewSurface any renderer reads.

The relight stage authors these inside a probe's ``lighting`` variant (usd/lighting.py), under
``/<defaultPrim>/RelightLighting``; the Mitsuba bridge renders them like any other UsdLux light and
material (render/bridge.py, ``lights="usdlux"``), so Karma, RenderMan, Arnold or Storm see what
Mitsuba sees. Each carries ``relight:lighting:role`` (RelightLightingRoleAPI):

* ``DistantRadiance`` (role ``distantRadiance``): a ``UsdLux.DomeLight`` with the distant radiance
  as a lat-long texture (``inputs:texture:format = "latlong"``), the directions the sphere did not
  see filled by the relight stage's estimate. UsdLux's lat-long has the +Y pole; on a Z-up stage the
  light is turned +90° about +X (+Y -> +Z), as Z-up pipelines orient dome lights.
* ``UnseenSource`` (role ``unseenSource``): the sun the sphere did not see, a ``UsdLux.DistantLight``
  (usd/lighting.author_distant_lighting).
* ``NeutralRadiance`` (role ``neutralRadiance``): one mesh holding every neutral triangle (the
  surfaces that are not estimated), each at its world position, bound to a UsdPreviewSurface with
  ``diffuseColor`` 0 and ``emissiveColor`` from a ``UsdUVTexture`` of the probe's back-projected
  atlas (``raw``, clamped): the paper's "black emitters" (section 5.2.1). The source meshes are
  hidden in the variant (``visibility``, or ``holeIndices`` on a mesh that is partly estimated),
  so nothing is doubled. One mesh, not one per source mesh: renderers that pick an emitter
  uniformly (Mitsuba does) then sample the neutral surfaces by area, as one light.
* ``ProbeDome`` (role ``probeDome``, ``active = false``): the probe's whole corrected lat-long from
  its sphere centre (near and distant scene), for lighting CG elements placed at the probe;
  translated to the sphere centre (dome lights ignore it: it only records where the light was
  measured). Activate it, and deactivate the other three, to light an element there.

Every UsdLux light and ``MeshLightAPI`` mesh of the stage that is not under the variant's own
lighting is hidden in the variant: a probe captured the set's own lights already.

Functions here author and read USD only; writing the textures is the caller's.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade, Vt

from usdrelight.usd import tokens
from usdrelight.usd.capture import _read_mesh, instance_root, scene_prims
from usdrelight.usd.triangle_ids import mesh_offsets, scene_meshes

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class NeutralSurfaces:
    """The neutral triangles as the NeutralRadiance mesh carries them.

    ids : (t,) int64 global triangle ids; corners : (t, 3, 3) world corner points (stage units);
    st : (t, 3, 2) atlas coordinates of each corner (USD st, t = 0 at the bottom)
    """

    ids: np.ndarray
    corners: np.ndarray
    st: np.ndarray


def apply_role(prim: Usd.Prim, role: str) -> None:
    """RelightLightingRoleAPI with ``relight:lighting:role = role`` on ``prim``."""
    prim.ApplyAPI(tokens.LIGHTING_ROLE_API)
    prim.CreateAttribute(tokens.LIGHTING_ROLE, Sdf.ValueTypeNames.Token, custom=False,
                         variability=Sdf.VariabilityUniform).Set(role)


def _world_rotation_op(stage: Usd.Stage, prim: UsdGeom.Xformable, world_rotation: np.ndarray,
                       translation=None) -> None:
    """Author one matrix op giving ``prim`` the world rotation ``world_rotation`` (3, 3) whatever its
    parent's transform (rotation and scale divided out), and optionally a world translation."""
    parent = UsdGeom.Imageable(stage.GetPrimAtPath(prim.GetPath().GetParentPath()))
    parent_world = np.eye(4) if not parent else np.array(
        parent.ComputeLocalToWorldTransform(Usd.TimeCode.Default()), dtype=np.float64).T
    world = np.eye(4)
    world[:3, :3] = world_rotation
    if translation is not None:
        world[:3, 3] = np.asarray(translation, dtype=np.float64)
    local = np.linalg.solve(parent_world, world)
    if translation is None:
        local[:3, 3] = 0.0
    prim.MakeMatrixXform().Set(Gf.Matrix4d(local.T.tolist()))  # Gf is row-vector: the transpose


#: The dome's world rotation: UsdLux's lat-long has the +Y pole; a Z-up stage turns it +90° about +X
#: (geometry of the convention, not tuned).
DOME_ROTATION = {"Y": np.eye(3), "Z": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])}


def author_dome(stage: Usd.Stage, path: Sdf.Path, texture_asset: str, role: str, *, active: bool = True,
                translation=None) -> UsdLux.DomeLight:
    """A DomeLight at ``path`` showing the lat-long EXR ``texture_asset`` (radiance, linear Rec.709,
    the probe's convention) with intensity 1: L(ω) = texel(ω). Oriented for the stage's up axis
    (:data:`DOME_ROTATION`)."""
    light = UsdLux.DomeLight.Define(stage, path)
    light.CreateTextureFileAttr().Set(Sdf.AssetPath(texture_asset))
    light.CreateTextureFormatAttr().Set(UsdLux.Tokens.latlong)
    light.CreateIntensityAttr().Set(1.0)
    light.CreateExposureAttr().Set(0.0)
    light.CreateColorAttr().Set(Gf.Vec3f(1.0, 1.0, 1.0))
    _world_rotation_op(stage, light, DOME_ROTATION[str(UsdGeom.GetStageUpAxis(stage))], translation)
    apply_role(light.GetPrim(), role)
    if not active:
        light.GetPrim().SetActive(False)
    return light


def author_neutral_radiance(stage: Usd.Stage, path: Sdf.Path, surfaces: NeutralSurfaces, atlas_asset: str) -> None:
    """The NeutralRadiance mesh at ``path`` (an Xform that resets the transform stack: world
    points) and its emissive material ``<path>/Radiance`` (see the module docstring)."""
    root = UsdGeom.Xform.Define(stage, path)
    root.SetResetXformStack(True)
    mesh = UsdGeom.Mesh.Define(stage, path.AppendChild("Surfaces"))
    points = np.ascontiguousarray(surfaces.corners.reshape(-1, 3), dtype=np.float32)
    count = len(surfaces.ids)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(count, 3, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.arange(3 * count, dtype=np.int32)))
    mesh.CreateDoubleSidedAttr(False)  # emits on its front (the source winding), as it was measured
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*points.min(axis=0).tolist()), Gf.Vec3f(*points.max(axis=0).tolist())]))
    primvars = UsdGeom.PrimvarsAPI(mesh)
    primvars.CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying).Set(
        Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(surfaces.st.reshape(-1, 2), dtype=np.float32)))
    primvars.CreatePrimvar(tokens.LIGHTING_SOURCE_TRIANGLE_PRIMVAR.removeprefix("primvars:"),
                           Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.uniform).Set(
        Vt.IntArray.FromNumpy(surfaces.ids.astype(np.int32)))
    apply_role(mesh.GetPrim(), tokens.LIGHTING_ROLE_NEUTRAL)
    material = emission_material(stage, path.AppendChild("Radiance"), atlas_asset)
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)


def keep_mesh_order(stage: Usd.Stage) -> None:
    """Author an ``over`` for every scene mesh, in stage order, before any other opinion of a
    variant: the children of a prim compose in the order of the strongest layer's specs first, so
    hiding only some meshes would move them ahead of the others and renumber the capture's global
    triangle ids (usd/triangle_ids.py numbers meshes in stage order). Call first inside the
    variant's edit context."""
    target = stage.GetEditTarget()
    for prim in scene_meshes(stage):
        if not prim.IsInstanceProxy():  # (Usd.Stage.OverridePrim authors nothing on a defined prim)
            Sdf.CreatePrimInLayer(target.GetLayer(), target.MapToSpecPath(prim.GetPath()))


def emission_material(stage: Usd.Stage, path: Sdf.Path, atlas_asset: str) -> UsdShade.Material:
    """A UsdPreviewSurface at ``path`` emitting a radiance atlas (the EXR ``atlas_asset``, raw,
    clamped, looked up with the ``st`` primvar) over a black diffuse: the paper's "black emitter"
    (section 5.2.1). The radiance stage's proxies and the lighting variants' NeutralRadiance mesh
    bind it."""
    material = UsdShade.Material.Define(stage, path)
    surface = UsdShade.Shader.Define(stage, path.AppendChild("PreviewSurface"))
    surface.CreateIdAttr("UsdPreviewSurface")
    surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(0.0, 0.0, 0.0))
    surface.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(1.0)
    reader = UsdShade.Shader.Define(stage, path.AppendChild("StReader"))
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
    reader.CreateOutput("result", Sdf.ValueTypeNames.Float2)
    texture = UsdShade.Shader.Define(stage, path.AppendChild("RadianceTexture"))
    texture.CreateIdAttr("UsdUVTexture")
    # authored inside a variant, the asset path stays relative to the authoring layer
    texture.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(atlas_asset))
    texture.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("raw")
    texture.CreateInput("wrapS", Sdf.ValueTypeNames.Token).Set("clamp")
    texture.CreateInput("wrapT", Sdf.ValueTypeNames.Token).Set("clamp")
    texture.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(reader.ConnectableAPI(), "result")
    texture.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
    surface.CreateInput("emissiveColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(texture.ConnectableAPI(), "rgb")
    material.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
    return material


def hide_neutral_sources(stage: Usd.Stage, neutral: np.ndarray) -> None:
    """Hide the source geometry of the neutral triangles (``neutral`` (T,) bool on global ids): a
    mesh all of whose triangles are neutral gets ``visibility = invisible`` (an instanced one: its
    instance, when every mesh in it is neutral), a partly neutral mesh ``holeIndices`` += its faces
    all of whose triangles are neutral. Author inside the variant's edit context."""
    offsets = mesh_offsets(stage)
    instances: dict[Sdf.Path, list[bool]] = {}
    for prim in scene_meshes(stage):
        data = _read_mesh(prim, [])
        if data is None or len(data.triangles) == 0:
            continue
        first = offsets[str(prim.GetPath())]
        mask = np.asarray(neutral[first:first + len(data.triangles)], dtype=bool)
        root = instance_root(prim)
        if root is not None:
            instances.setdefault(root.GetPath(), []).append(bool(mask.all()))
            continue
        if not mask.any():
            continue
        if mask.all():
            UsdGeom.Imageable(prim).CreateVisibilityAttr().Set(UsdGeom.Tokens.invisible)
            continue
        faces = np.asarray(data.triangle_faces, dtype=np.int64)
        triangles_per_face = np.bincount(faces)
        neutral_per_face = np.bincount(faces, weights=mask.astype(np.float64), minlength=len(triangles_per_face))
        hidden = np.flatnonzero((triangles_per_face > 0) & (neutral_per_face == triangles_per_face))
        if len(hidden) < int(mask.sum()) and np.any((neutral_per_face > 0) & (neutral_per_face < triangles_per_face)):
            logger.warning("%s: a face is partly neutral: it is kept visible and its neutral triangles are doubled "
                           "by the NeutralRadiance emitter", prim.GetPath())
        mesh = UsdGeom.Mesh(prim)
        existing = mesh.GetHoleIndicesAttr().Get() if mesh.GetHoleIndicesAttr().HasAuthoredValue() else []
        holes = np.union1d(np.asarray(existing or [], dtype=np.int64), hidden).astype(np.int32)
        mesh.CreateHoleIndicesAttr().Set(Vt.IntArray.FromNumpy(holes))
    for root, all_neutral in instances.items():
        if all(all_neutral):
            UsdGeom.Imageable(stage.GetPrimAtPath(root)).CreateVisibilityAttr().Set(UsdGeom.Tokens.invisible)
        elif any(all_neutral):
            logger.warning("%s: an instance that is partly neutral cannot be hidden in part (instance proxies are "
                           "read-only): its neutral surfaces are doubled by the NeutralRadiance emitter", root)


def hide_other_lights(stage: Usd.Stage, keep_roots) -> list[str]:
    """``visibility = invisible`` on every UsdLux light of the stage not under one of ``keep_roots``
    (paths); returns the paths hidden. ``MeshLightAPI`` meshes are left visible (hiding a light
    mesh hides its geometry) with a warning. Author inside the variant's edit context."""
    keep = [Sdf.Path(str(root)) for root in keep_roots]
    hidden = []
    for prim in scene_prims(stage.GetPseudoRoot()):
        if not prim.HasAPI(UsdLux.LightAPI) or any(prim.GetPath().HasPrefix(root) for root in keep):
            continue
        if prim.IsA(UsdGeom.Gprim):
            logger.warning("%s: a mesh light outside the lighting still shines in its variant", prim.GetPath())
            continue
        target = instance_root(prim) or prim
        UsdGeom.Imageable(target).CreateVisibilityAttr().Set(UsdGeom.Tokens.invisible)
        hidden.append(str(target.GetPath()))
    return hidden


def lighting_emitters(stage: Usd.Stage, root) -> list[str]:
    """Paths of what lights the scene under ``root`` (a RelightLighting scope or a rig) as plain USD:
    active, visible UsdLux lights and meshes bound to a material with an ``emissiveColor``."""
    prim = stage.GetPrimAtPath(str(root))
    found = []
    for child in (Usd.PrimRange(prim) if prim else ()):
        if child.IsA(UsdGeom.Imageable) and UsdGeom.Imageable(child).ComputeVisibility() == UsdGeom.Tokens.invisible:
            continue
        if child.HasAPI(UsdLux.LightAPI):
            found.append(str(child.GetPath()))
        elif child.IsA(UsdGeom.Mesh):
            material = UsdShade.MaterialBindingAPI(child).ComputeBoundMaterial()[0]
            shader = material.ComputeSurfaceSource()[0] if material else None
            emission = shader.GetInput("emissiveColor") if shader else None
            if emission and (emission.HasConnectedSource() or np.any(np.asarray(emission.Get() or (0, 0, 0)))):
                found.append(str(child.GetPath()))
    return found
