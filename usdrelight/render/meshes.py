"""UsdGeomMesh and UsdGeomSphere -> Mitsuba shapes (one per ``materialBind`` GeomSubset).

Meshes are fan-triangulated as the capture reader does, so a shape's triangles keep their global
ids (:data:`~usdrelight.render.conversion.META_KEY`); face normals only; USD st -> Mitsuba uv
(s, 1 - t). See :mod:`usdrelight.render.bridge`.
"""

from __future__ import annotations

import logging

import numpy as np
from pxr import Sdf, UsdGeom, UsdLux, UsdShade

from usdrelight.usd import tokens
from usdrelight.usd.capture import Problem, _read_mesh, triangle_corner_indices
from usdrelight.usd.triangle_ids import as_stage, face_corner_values, is_radiance_proxy, mesh_offsets, scene_meshes
from usdrelight.render.conversion import SceneBuild, VIRTUAL_ID, convert, mitsuba, rgb, world_matrix
from usdrelight.render.lights import mesh_light_radiance
from usdrelight.render.shading import DEFAULT_ALBEDO, diffuse_bsdf, material_bsdf, texture_st_name

logger = logging.getLogger(__name__)


@convert.register
def _(mesh: UsdGeom.Mesh, build: SceneBuild) -> None:
    prim = mesh.GetPrim()
    if is_radiance_proxy(prim):
        return
    path = str(prim.GetPath())
    problems: list[Problem] = []
    data = _read_mesh(prim, problems)
    if data is None:
        logger.warning("%s: %s: skipped", path, "; ".join(p.message for p in problems) or "empty mesh")
        return
    if path in build.mesh_offsets:
        global_ids = build.mesh_offsets[path] + np.arange(len(data.triangles), dtype=np.int64)
    else:  # a virtual object (no capture triangle ids) or a lighting's NeutralRadiance mesh
        global_ids = _source_triangles(mesh, data.triangle_faces, build.mesh_offsets.get("", 0))
    keep = np.ones(len(global_ids), dtype=bool)
    if build.removed_triangles is not None:
        keep &= ~np.isin(global_ids, build.removed_triangles)
    holes = mesh.GetHoleIndicesAttr().Get()
    if holes:  # faces made invisible (UsdGeomMesh.holeIndices)
        keep &= ~np.isin(data.triangle_faces, np.asarray(holes, dtype=np.int64))
    corners = triangle_corner_indices(mesh)
    albedo = build.albedo.get(path)
    if albedo is not None:
        albedo = np.asarray(albedo, dtype=np.float32).reshape(-1, 3)
        if len(albedo) != len(global_ids):
            raise ValueError(f"{path}: albedo override has {len(albedo)} rows for {len(global_ids)} triangles")
    double_sided = bool(mesh.GetDoubleSidedAttr().Get())
    for suffix, local, material in _material_pieces(mesh, data.triangle_faces):
        local = local[keep[local]]
        if local.size == 0:
            continue
        bsdf, emission, uses_uv = material_bsdf(material, double_sided=double_sided,
                                                 face_albedo=albedo is not None)
        if build.lights != "usdlux":
            emission = None  # the probe's radiance replaces every emitter of the stage
        elif prim.HasAPI(UsdLux.MeshLightAPI):
            in_rig = build.light_roots is None or any(prim.GetPath().HasPrefix(Sdf.Path(r)) for r in build.light_roots)
            radiance = mesh_light_radiance(prim, data.points_world, data.triangles) if in_rig else None
            emission = None if radiance is None else rgb(radiance)
        attributes = {"face_albedo": albedo[local]} if albedo is not None else {}
        st = face_corner_values(mesh, corners, texture_st_name(material)) if uses_uv else None
        uv = st[local] if st is not None else None
        shape = make_mesh(f"{path}_{suffix}" if suffix else path, data.points_world, data.triangles[local],
                          uv=uv, bsdf=bsdf,
                          emitter=None if emission is None else {"type": "area", "radiance": emission},
                          attributes=attributes)
        build.add(f"{path}_{suffix}" if suffix else path, shape, global_ids[local])


def _source_triangles(mesh: UsdGeom.Mesh, triangle_faces: np.ndarray, triangle_count: int) -> np.ndarray:
    """(t,) ids of a mesh that owns no capture triangle ids: the global ids its
    ``relight:lighting:sourceTriangle`` primvar gives each face (a lighting's NeutralRadiance mesh,
    usd/lighting_prims.py; ids outside the capture are ignored), else :data:`VIRTUAL_ID`."""
    ids = np.full(len(triangle_faces), VIRTUAL_ID, dtype=np.int64)
    primvar = UsdGeom.PrimvarsAPI(mesh).GetPrimvar(tokens.LIGHTING_SOURCE_TRIANGLE_PRIMVAR.removeprefix("primvars:"))
    values = primvar.Get() if primvar and primvar.HasValue() else None
    if values is None or primvar.GetInterpolation() != UsdGeom.Tokens.uniform:
        return ids
    values = np.asarray(values, dtype=np.int64)
    if len(values) != int(triangle_faces.max(initial=-1)) + 1:
        logger.warning("%s: %s has %d values for %d faces: ignored", mesh.GetPath(),
                       tokens.LIGHTING_SOURCE_TRIANGLE_PRIMVAR, len(values), int(triangle_faces.max(initial=-1)) + 1)
        return ids
    source = values[triangle_faces]
    inside = (source >= 0) & (source < triangle_count)
    ids[inside] = source[inside]
    return ids


def _material_pieces(mesh: UsdGeom.Mesh, triangle_faces: np.ndarray) -> list[tuple[str, np.ndarray, object]]:
    """[(suffix, local triangle indices, bound material)]: the mesh's own binding ("") for the
    triangles of no ``materialBind`` GeomSubset, then one piece per subset (the first subset wins)."""
    pieces = []
    assigned = np.zeros(len(triangle_faces), dtype=bool)
    for subset in UsdGeom.Subset.GetGeomSubsets(mesh, UsdGeom.Tokens.face, "materialBind"):
        faces = np.asarray(subset.GetIndicesAttr().Get() or [], dtype=np.int64)
        local = np.flatnonzero(np.isin(triangle_faces, faces) & ~assigned)
        assigned[local] = True
        material = UsdShade.MaterialBindingAPI(subset.GetPrim()).ComputeBoundMaterial()[0]
        pieces.append((subset.GetPrim().GetName(), local, material))
    rest = np.flatnonzero(~assigned)
    if rest.size:
        pieces.insert(0, ("", rest, UsdShade.MaterialBindingAPI(mesh.GetPrim()).ComputeBoundMaterial()[0]))
    return pieces


def diffuse_albedo(stage) -> np.ndarray:
    """(T, 3) float64 the Lambertian albedo each capture triangle renders with (global ids), NaN
    where its BSDF is not a constant ``diffuse`` (a texture, a specular lobe, a mask)."""
    stage = as_stage(stage)
    offsets = mesh_offsets(stage)
    albedo = np.full((offsets[""], 3), np.nan)
    for prim in scene_meshes(stage):
        data = _read_mesh(prim, [])
        if data is None:
            continue
        first = offsets[str(prim.GetPath())]
        for _, local, material in _material_pieces(UsdGeom.Mesh(prim), data.triangle_faces):
            bsdf = material_bsdf(material)[0]
            reflectance = bsdf.get("reflectance", {}) if bsdf.get("type") == "diffuse" else {}
            if reflectance.get("type") == "rgb":
                albedo[first + local] = reflectance["value"]
    return albedo


@convert.register
def _(sphere: UsdGeom.Sphere, build: SceneBuild) -> None:
    """A UsdGeomSphere (e.g. a virtual chrome ball) -> Mitsuba ``sphere`` (id :data:`VIRTUAL_ID`)."""
    prim = sphere.GetPrim()
    matrix = world_matrix(prim)
    scales = np.linalg.norm(matrix[:3, :3], axis=0)
    if not np.allclose(scales, scales[0], rtol=1e-4):
        logger.warning("%s: non-uniform scale %s: rendered as a sphere of the largest scale", prim.GetPath(),
                       np.round(scales, 4).tolist())
    radius = float(sphere.GetRadiusAttr().Get()) * float(scales.max())
    material = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()[0]
    bsdf, emission, _ = material_bsdf(material)
    shape = {"type": "sphere", "center": matrix[:3, 3].tolist(), "radius": radius, "bsdf": bsdf}
    if emission is not None and build.lights == "usdlux":
        shape["emitter"] = {"type": "area", "radiance": emission}
    build.add(str(prim.GetPath()), shape, np.array([VIRTUAL_ID]))


def usd_st_to_mitsuba_uv(st: np.ndarray) -> np.ndarray:
    """Mitsuba uv (v = 0 at the image's top row) of USD st (t = 0 at the bottom): (s, 1 - t)."""
    st = np.asarray(st, dtype=np.float32)
    return np.stack([st[..., 0], 1.0 - st[..., 1]], axis=-1)


def make_mesh(name: str, points: np.ndarray, triangles: np.ndarray, *, uv: np.ndarray | None = None,
              bsdf: dict | None = None, emitter: dict | None = None, attributes: dict | None = None):
    """A ``mi.Mesh`` from numpy, face normals only.

    points : (v, 3) float world; triangles : (t, 3) int; uv : (t, 3, 2) USD st per corner or None
    (a triangle soup is built when given); attributes : {"face_xxx": (t, k) float}
    """
    mi = mitsuba()
    triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    points = np.asarray(points, dtype=np.float64)
    if uv is not None:
        points = points[triangles].reshape(-1, 3)
        triangles = np.arange(len(points), dtype=np.int64).reshape(-1, 3)
    else:  # only the vertices used
        used, inverse = np.unique(triangles, return_inverse=True)
        points, triangles = points[used], inverse.reshape(-1, 3)
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf or diffuse_bsdf(DEFAULT_ALBEDO))
    if emitter is not None:
        props["emitter"] = mi.load_dict(emitter)
    mesh = mi.Mesh(name, len(points), len(triangles), props, has_vertex_normals=False,
                   has_vertex_texcoords=uv is not None)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(np.ascontiguousarray(points, dtype=np.float32).ravel())
    params["faces"] = mi.UInt32(np.ascontiguousarray(triangles, dtype=np.uint32).ravel())
    if uv is not None:
        params["vertex_texcoords"] = mi.Float(np.ascontiguousarray(usd_st_to_mitsuba_uv(uv).reshape(-1, 2)).ravel())
    params.update()
    for key, values in (attributes or {}).items():
        values = np.asarray(values, dtype=np.float32).reshape(len(triangles), -1)
        mesh.add_attribute(key, values.shape[1], mi.Float(np.ascontiguousarray(values).ravel()))
    return mesh
