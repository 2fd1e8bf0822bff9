"""Authoring the materials stage's results: one UsdShade Material per estimated cluster.

The coherent albedo as UsdPreviewSurface ``diffuseColor``, the history and status on the
Material, the per-face estimates as ``primvars:relight:albedo``, a patterned cluster's diffuse
map as a UsdUVTexture read through ``primvars:relight:albedoSt``, and the estimation patches as
``primvars:relight:estimatePatch``. See docs/data-model.md.
"""

from __future__ import annotations

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, Vt

from usdrelight.reflectance.patches import Patches
from usdrelight.scene.scene_mesh import SceneMesh
from usdrelight.io.exr import write_exr
from usdrelight.stages.context import StageContext
from usdrelight.usd import tokens
from usdrelight.usd.capture import triangle_corner_indices
from usdrelight.stages.materials.diffuse_map import DiffuseMap
from usdrelight.stages.materials.topology_refinement import Lineage


MATERIALS_SCOPE = "RelightMaterials"
#: The faceVarying texture coordinates of the diffuse maps (the materials layer's own: a user ``st``
#: stays as authored) and the shaders that read them.
ALBEDO_ST_PRIMVAR = "relight:albedoSt"
ALBEDO_TEXTURE = "AlbedoTexture"
ALBEDO_ST_READER = "AlbedoStReader"


def _texturable(context: StageContext, name: str, mesh_paths: list[str]) -> bool:
    """A per-triangle atlas is a faceVarying st only where every face is a triangle (a polygon's fan
    triangles share corners): else the cluster keeps its constant, with a warning."""
    polygons = [path for path in mesh_paths
                if np.any(np.asarray(UsdGeom.Mesh(context.stage.GetPrimAtPath(path)).GetFaceVertexCountsAttr().Get()) != 3)]
    if polygons:
        context.logger.warning("materials: patterned cluster '%s': %s has faces of more than 3 vertices: no diffuse "
                               "map (the constant estimate is kept) -- triangulate the mesh, or let the refinement "
                               "split it (refine_max_area)", name, ", ".join(polygons))
    return not polygons


def _author_diffuse_map(context: StageContext, material: UsdShade.Material, surface: UsdShade.Shader, name: str,
                        value: np.ndarray, diffuse_map: DiffuseMap) -> None:
    """diffuseColor <- UsdUVTexture (the map, raw) <- UsdPrimvarReader_float2 (primvars:relight:albedoSt);
    the coherent value stays authored on diffuseColor and as the texture's fallback."""
    path, asset_path = context.asset(f"albedo_{identifier(name)}.exr")
    write_exr(path, {"RGB": np.ascontiguousarray(diffuse_map.image, dtype=np.float32)})
    stage = context.stage
    reader = UsdShade.Shader.Define(stage, material.GetPath().AppendChild(ALBEDO_ST_READER))
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set(ALBEDO_ST_PRIMVAR)
    texture = UsdShade.Shader.Define(stage, material.GetPath().AppendChild(ALBEDO_TEXTURE))
    texture.CreateIdAttr("UsdUVTexture")
    texture.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(asset_path))
    texture.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("raw")
    for wrap in ("wrapS", "wrapT"):
        texture.CreateInput(wrap, Sdf.ValueTypeNames.Token).Set("clamp")
    texture.CreateInput("fallback", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(*map(float, value), 1.0))
    texture.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(
        reader.CreateOutput("result", Sdf.ValueTypeNames.Float2))
    surface.GetInput("diffuseColor").ConnectToSource(texture.CreateOutput("rgb", Sdf.ValueTypeNames.Float3))


def _author_albedo_st(prim: Usd.Prim, global_ids: np.ndarray, diffuse_map: DiffuseMap) -> None:
    """primvars:relight:albedoSt (faceVarying texCoord2f): each corner's st in the diffuse map."""
    geom = UsdGeom.Mesh(prim)
    corners = triangle_corner_indices(geom)
    position = np.full(int(max(global_ids.max(), diffuse_map.triangles.max())) + 1, -1, dtype=np.int64)
    position[diffuse_map.triangles] = np.arange(diffuse_map.triangles.size)
    st = np.zeros((int(corners.max()) + 1, 2), dtype=np.float32)
    st[corners.ravel()] = diffuse_map.corner_st[position[global_ids]].reshape(-1, 2)
    UsdGeom.PrimvarsAPI(prim).CreatePrimvar(ALBEDO_ST_PRIMVAR, Sdf.ValueTypeNames.TexCoord2fArray,
                                            UsdGeom.Tokens.faceVarying).Set(Vt.Vec2fArray.FromNumpy(st))


def author_materials(context: StageContext, scene: SceneMesh, clusters: dict, coherent: dict, albedo: np.ndarray,
            history: dict, lineage: Lineage, maps: dict | None = None, status: dict | None = None,
            patches: Patches | None = None) -> None:
    stage = context.stage
    if patches is not None and not patches.is_identity:
        _author_patches(context, scene, patches)
    face_albedo = np.clip(lineage.filled(albedo, scene.areas), 0.0, 1.0)
    default = stage.GetDefaultPrim()
    scope_path = (default.GetPath() if default else Sdf.Path.absoluteRootPath).AppendChild(MATERIALS_SCOPE)
    UsdGeom.Scope.Define(stage, scope_path)
    capture = context.capture
    for name in [n for n in clusters if n not in coherent]:
        # a cluster with no estimate: its Material says why, carries no diffuseColor and is bound to
        # nothing (its meshes keep whatever material they had)
        material = UsdShade.Material.Define(stage, scope_path.AppendChild(identifier(name)))
        prim = material.GetPrim()
        prim.ApplyAPI(tokens.MATERIAL_ESTIMATE_API)
        prim.CreateAttribute(tokens.MATERIAL_CLUSTER, Sdf.ValueTypeNames.Token, custom=False).Set(name)
        prim.CreateAttribute(tokens.ESTIMATE_STATUS, Sdf.ValueTypeNames.Token, custom=False).Set(
            (status or {}).get(name, tokens.ESTIMATE_STATUS_UNOBSERVED))
        prim.CreateAttribute(tokens.ESTIMATE_TRIANGLES, Sdf.ValueTypeNames.Int, custom=False).Set(0)
    for name, value in coherent.items():
        material = UsdShade.Material.Define(stage, scope_path.AppendChild(identifier(name)))
        material.GetPrim().CreateAttribute(tokens.ESTIMATE_STATUS, Sdf.ValueTypeNames.Token, custom=False).Set(
            tokens.ESTIMATE_STATUS_ESTIMATED)
        surface = UsdShade.Shader.Define(stage, material.GetPath().AppendChild("PreviewSurface"))
        surface.CreateIdAttr("UsdPreviewSurface")
        surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*map(float, value)))
        surface.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(1.0)
        surface.CreateInput("specularColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(0, 0, 0))
        surface.CreateInput("useSpecularWorkflow", Sdf.ValueTypeNames.Int).Set(1)
        material.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
        prim = material.GetPrim()
        prim.ApplyAPI(tokens.MATERIAL_ESTIMATE_API)
        prim.CreateAttribute(tokens.MATERIAL_CLUSTER, Sdf.ValueTypeNames.Token, custom=False).Set(name)
        prim.CreateAttribute(tokens.ESTIMATE_TRIANGLES, Sdf.ValueTypeNames.Int, custom=False).Set(
            int(np.sum(np.all(np.isfinite(albedo[clusters[name]]), axis=1))))
        prim.CreateAttribute(tokens.ESTIMATE_HISTORY, Sdf.ValueTypeNames.Color3fArray, custom=False).Set(
            Vt.Vec3fArray([Gf.Vec3f(*map(float, step)) for step in history.get(name, [value])]))
        members = [index for index, mesh in enumerate(capture.meshes)
                   if mesh.role == tokens.ROLE_ESTIMATE and (mesh.material_cluster or Sdf.Path(mesh.path).name) == name]
        diffuse_map = (maps or {}).get(name)
        if diffuse_map is not None and not _texturable(context, name, [capture.meshes[i].path for i in members]):
            diffuse_map = None
        if diffuse_map is not None:
            _author_diffuse_map(context, material, surface, name, value, diffuse_map)
        for index in members:
            mesh = capture.meshes[index]
            mesh_prim = stage.GetPrimAtPath(mesh.path)
            UsdShade.MaterialBindingAPI.Apply(mesh_prim).Bind(material)
            ids = np.arange(scene.mesh_offsets[index], scene.mesh_offsets[index + 1])
            _author_face_albedo(mesh_prim, mesh, face_albedo[ids], value)
            if diffuse_map is not None:
                _author_albedo_st(mesh_prim, ids, diffuse_map)


def _author_patches(context: StageContext, scene: SceneMesh, patches: Patches) -> None:
    """``primvars:relight:estimatePatch`` (uniform int, the global patch id of each authored face's
    first triangle) on every estimated mesh whose triangles are not each their own patch: the
    relight stage's sky fit observes the surfaces patch by patch (render/relight.py)."""
    alone = np.bincount(patches.of_triangle, minlength=patches.count)[patches.of_triangle] == 1
    for index, mesh in enumerate(context.capture.meshes):
        start, end = scene.mesh_offsets[index], scene.mesh_offsets[index + 1]
        if mesh.role != tokens.ROLE_ESTIMATE or alone[start:end].all():
            continue
        faces = mesh.triangle_faces
        first = np.full(int(faces.max()) + 1, -1, dtype=np.int64)
        first[faces[::-1]] = np.arange(end - start)[::-1]  # each face's first triangle
        UsdGeom.PrimvarsAPI(context.stage.GetPrimAtPath(mesh.path)).CreatePrimvar(
            tokens.ESTIMATE_PATCH_PRIMVAR.removeprefix("primvars:"), Sdf.ValueTypeNames.IntArray,
            UsdGeom.Tokens.uniform).Set(Vt.IntArray.FromNumpy(patches.of_triangle[start + first].astype(np.int32)))


def identifier(name: str) -> str:
    import re

    identifier = re.sub(r"\W", "_", name)
    return identifier if identifier and not identifier[0].isdigit() else f"_{identifier}"


def _author_face_albedo(prim, mesh, triangle_albedo: np.ndarray, coherent: np.ndarray) -> None:
    """Per authored face: the mean of its triangles' estimates; a face with none (no view estimated
    it) takes its cluster's ``coherent`` value (3,), so the primvar holds no NaN."""
    faces = mesh.triangle_faces
    face_count = int(faces.max()) + 1 if faces.size else 0
    finite = np.all(np.isfinite(triangle_albedo), axis=1)
    sums = np.zeros((face_count, 3))
    np.add.at(sums, faces[finite], triangle_albedo[finite])
    counts = np.bincount(faces[finite], minlength=face_count)
    with np.errstate(invalid="ignore", divide="ignore"):
        face_albedo = np.where(counts[:, None] > 0, sums / np.maximum(counts, 1)[:, None],
                               np.asarray(coherent, dtype=np.float64)[None])
    primvar = UsdGeom.PrimvarsAPI(prim).CreatePrimvar("relight:albedo", Sdf.ValueTypeNames.Color3fArray,
                                                       UsdGeom.Tokens.uniform)
    primvar.Set(Vt.Vec3fArray.FromNumpy(face_albedo.astype(np.float32)))
