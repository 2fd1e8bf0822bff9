"""A composed USD stage -> a Mitsuba 3 scene dict (the stage is the model; Mitsuba is a view of it).

One converter per kind of prim (``functools.singledispatch`` on the UsdGeom / UsdLux schema
class): meshes, cameras, lights. Prims of other kinds are skipped with a logged warning, so a
stage with one prim we cannot show still renders. Materials dispatch on the shader id (``UsdPreviewSurface``).

Conventions (each one is checked by ``tests/test_bridge.py``):

* **Units and axes**: the scene is rendered in the stage's own units and axes (radiance does not
  depend on the unit of length). Points are world positions (``ComputeLocalToWorldTransform``).
* **Meshes**: fan-triangulated exactly as :mod:`usdrelight.usd.capture` does (the same function),
  so triangle k of mesh m is the global triangle id of :class:`~usdrelight.scene.scene_mesh.SceneMesh`
  (meshes in stage order, ``RelightRadiance`` proxies left out). Left-handed meshes are re-wound;
  normals are the face normals of the winding (no smoothing). ``doubleSided`` wraps the BSDF in
  ``twosided``. A ``materialBind`` GeomSubset becomes its own Mitsuba shape; every shape keeps the
  global ids of its triangles in the scene's metadata (:data:`META_KEY`).
* **Cameras**: Mitsuba ``perspective`` sensor, ``to_world = T(C) . [R . diag(-1, 1, -1)]``,
  ``fov_axis = "x"``, fov from ``horizontalAperture`` and ``focalLength`` (square pixels).
* **Texture coordinates**: Mitsuba's uv has v = 0 at the image's *top* row; USD's st has t = 0 at
  the bottom. The bridge writes ``uv = (s, 1 - t)``.
* **Lat-long maps**: USD / OpenEXR lat-long with the +Y pole (``optics/latlong.py``) is the
  mapping of Mitsuba's ``envmap`` in its local frame (u = atan2(x, -z) / 2π = 1/2 - atan2(x, z) / 2π,
  t = acos(y) / π). A DomeLight's ``to_world`` is its world rotation; ``DomeLight_1`` with
  ``poleAxis = "Z"`` (or ``"scene"`` on a Z-up stage), and the probes' lat-long maps on a Z-up stage,
  add a +90° turn about +X (Y pole -> Z pole).
* **Lights**: radiance L = intensity · 2^exposure · color (``normalize`` divides by the world
  area). RectLight / DiskLight emit towards their local -Z (Mitsuba ``rectangle`` / ``disk`` turned
  180° about Y); SphereLight is a ``sphere`` (``treatAsPoint``: a ``point`` of intensity π r² L,
  the same power); DistantLight is ``directional`` with irradiance E = π sin²(angle / 2) L (E = L
  with ``normalize``); DomeLight is ``envmap`` (or ``constant`` without a texture). Colour
  temperature is not converted (warning).
* **Materials** (UsdPreviewSurface): only ``diffuseColor`` authored -> ``diffuse``; ``metallic``,
  ``roughness``, ``specularColor``/``useSpecularWorkflow``, ``ior`` or ``clearcoat`` authored ->
  ``principled`` (base_color, metallic, roughness, specular = F0 / 0.08 with
  F0 = ((ior - 1) / (ior + 1))², clearcoat). ``opacity`` < 1 or a connected opacity -> ``mask``.
  ``emissiveColor`` (a value) -> an ``area`` emitter. UsdUVTexture ``file`` -> ``bitmap``:
  ``raw`` -> raw; ``sRGB`` / ``auto`` -> Mitsuba's own decoding (sRGB for 8-bit, linear for float
  EXR/HDR: the UsdUVTexture ``auto`` rule), looked up with the primvar named by the ``varname`` of
  the ``UsdPrimvarReader_float2`` feeding its ``st`` (``st`` without one, :func:`texture_st_name`;
  faceVarying, vertex or varying). Unbound meshes: ``diffuse`` 0.5 grey
  (:data:`DEFAULT_ALBEDO`).
* **Back-projected radiance** (paper §5.2.1): the probe's proxy meshes become ONE merged ``area``
  emitter (one-sided along the source winding; ``two_sided=True`` adds a reversed copy, see
  :func:`radiance_emitters`) textured with the atlas (``raw``, no sRGB),
  with a black BSDF. In ``lights=<probe>`` mode the emitting triangles are *removed* from the
  ordinary geometry so that no surface is doubled. A mesh that the materials stage refined after
  the radiance stage (``RelightRefinedMeshAPI``) emits its refined triangles, each looking the atlas
  up in its parent proxy triangle's cell through its lineage (:func:`radiance_atlas` does the same).

Scene dicts are plain dicts plus one extra key, :data:`META_KEY`, which :func:`load_scene` strips
before ``mi.load_dict``.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field
from functools import singledispatch
from pathlib import Path

import numpy as np
from pxr import Sdf, Usd, UsdGeom, UsdLux, UsdShade

from usdrelight.errors import InputError, UnsupportedShading
from usdrelight.render.mitsuba_env import select_variant
from usdrelight.usd import tokens
from usdrelight.usd.capture import Problem, _read_mesh, scene_prims, triangle_corner_indices, world_pose
from usdrelight.usd.radiance_outputs import distant_radiance_map, probe_asset, probe_prim, proxy_meshes, proxy_on_stage
from usdrelight.usd.triangle_ids import as_stage, face_corner_values, is_radiance_proxy, mesh_offsets, scene_meshes

logger = logging.getLogger(__name__)

#: Extra key of a bridge scene dict: {"shapes": {shape key: (t,) int64 global triangle ids}, ...}.
META_KEY = "usdrelight"
#: Albedo of meshes without a bound material.
DEFAULT_ALBEDO = (0.5, 0.5, 0.5)
#: Triangle id of virtual objects (``relight:role = "virtual"`` meshes, UsdGeomSphere) in
#: :func:`render_triangle_ids`: they are not part of the captured set (-1 is the background).
VIRTUAL_ID = -2
#: Mitsuba's principled BSDF: F0 = 0.08 · specular.
PRINCIPLED_F0_PER_SPECULAR = 0.08
DEFAULT_INTEGRATOR = {"type": "path", "max_depth": 8}
#: USD camera frame (looks -Z, +X right) -> Mitsuba's (looks +Z, +X left).
USD_TO_MITSUBA_CAMERA = np.diag([-1.0, 1.0, -1.0])
#: Y-pole lat-long frame -> Z-up world (+90° about +X): (x, y, z) -> (x, -z, y).
Y_POLE_TO_Z_UP = np.array([[1.0, 0, 0, 0], [0, 0, -1.0, 0], [0, 1.0, 0, 0], [0, 0, 0, 1.0]])


def _mi():
    select_variant()
    import mitsuba as mi

    return mi


# =============================================================================================
# the conversion context
# =============================================================================================

@dataclass
class _Build:
    stage: Usd.Stage
    lights: str  # "usdlux" or a probe path
    light_roots: tuple[str, ...] | None = None  # "usdlux": only UsdLux lights under these prims
    albedo: dict = field(default_factory=dict)
    removed_triangles: np.ndarray | None = None  # global ids left out of the ordinary geometry
    scene: dict = field(default_factory=dict)
    shapes: dict = field(default_factory=dict)  # shape key -> (t,) global ids
    mesh_offsets: dict = field(default_factory=dict)  # mesh path -> first global id
    has_envmap: bool = False

    @property
    def up_axis(self) -> str:
        return str(UsdGeom.GetStageUpAxis(self.stage))

    def add(self, key: str, value, global_ids: np.ndarray | None = None) -> None:
        key = _unique_key(self.scene, key)
        if isinstance(value, dict) and value.get("type") in ("envmap", "constant"):
            if self.has_envmap:
                logger.warning("%s: Mitsuba takes one environment emitter; this one is skipped", key)
                return
            self.has_envmap = True
        if hasattr(value, "set_id"):
            value.set_id(key)
        self.scene[key] = value
        if global_ids is not None:
            self.shapes[key] = np.asarray(global_ids, dtype=np.int64)


def _unique_key(scene: dict, key: str) -> str:
    key = key.strip("/").replace("/", "_").replace(":", "_") or "prim"
    candidate, n = key, 1
    while candidate in scene:
        n += 1
        candidate = f"{key}_{n}"
    return candidate


# =============================================================================================
# prim converters (singledispatch on the schema class)
# =============================================================================================

#: Schema classes tried in order (the most derived first).
_SCHEMAS = (UsdGeom.Mesh, UsdGeom.Sphere, UsdGeom.Camera, UsdLux.RectLight, UsdLux.DiskLight, UsdLux.SphereLight,
            UsdLux.DistantLight, UsdLux.DomeLight, UsdLux.DomeLight_1, UsdLux.CylinderLight)
#: Prim types that carry no renderable content of their own (no warning).
_STRUCTURAL = {"", "Xform", "Scope", "Material", "Shader", "NodeGraph", "GeomSubset", "Camera"}


def _typed(prim: Usd.Prim):
    for schema in _SCHEMAS:
        if prim.IsA(schema):
            return schema(prim)
    return prim


@singledispatch
def convert(prim, build: _Build) -> None:
    """Add the Mitsuba view of one prim to ``build.scene``.

    Fallback for kinds without a converter: a logged warning and the prim is skipped (a stage with
    one unsupported prim still renders).
    Prims with nothing to render (Xform, Scope, Material, ...) are skipped silently.
    """
    base = prim.GetPrim() if not isinstance(prim, Usd.Prim) else prim
    renderable = not isinstance(prim, Usd.Prim) or base.IsA(UsdGeom.Gprim) or base.HasAPI(UsdLux.LightAPI)
    if renderable and base.GetTypeName() not in _STRUCTURAL:
        logger.warning("Cannot convert %s (%s) to Mitsuba: skipped", base.GetPath(), base.GetTypeName())


@convert.register
def _(mesh: UsdGeom.Mesh, build: _Build) -> None:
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
    else:  # a virtual object: no capture triangle ids
        global_ids = np.full(len(data.triangles), VIRTUAL_ID, dtype=np.int64)
    keep = np.ones(len(global_ids), dtype=bool)
    if build.removed_triangles is not None:
        keep &= ~np.isin(global_ids, build.removed_triangles)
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
            emission = _mesh_light_radiance(prim, data.points_world, data.triangles) if in_rig else None
        attributes = {"face_albedo": albedo[local]} if albedo is not None else {}
        st = face_corner_values(mesh, corners, texture_st_name(material)) if uses_uv else None
        uv = st[local] if st is not None else None
        shape = make_mesh(f"{path}_{suffix}" if suffix else path, data.points_world, data.triangles[local],
                          uv=uv, bsdf=bsdf,
                          emitter=None if emission is None else {"type": "area", "radiance": _rgb(emission)},
                          attributes=attributes)
        build.add(f"{path}_{suffix}" if suffix else path, shape, global_ids[local])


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
def _(sphere: UsdGeom.Sphere, build: _Build) -> None:
    """A UsdGeomSphere (e.g. a virtual chrome ball) -> Mitsuba ``sphere`` (id :data:`VIRTUAL_ID`)."""
    prim = sphere.GetPrim()
    matrix = _world_matrix(prim)
    scales = np.linalg.norm(matrix[:3, :3], axis=0)
    if not np.allclose(scales, scales[0], rtol=1e-4):
        logger.warning("%s: non-uniform scale %s: rendered as a sphere of the largest scale", prim.GetPath(),
                       np.round(scales, 4).tolist())
    radius = float(sphere.GetRadiusAttr().Get()) * float(scales.max())
    material = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()[0]
    bsdf, emission, _ = material_bsdf(material)
    shape = {"type": "sphere", "center": matrix[:3, 3].tolist(), "radius": radius, "bsdf": bsdf}
    if emission is not None and build.lights == "usdlux":
        shape["emitter"] = {"type": "area", "radiance": _rgb(emission)}
    build.add(str(prim.GetPath()), shape, np.array([VIRTUAL_ID]))


def texture_st_name(material: UsdShade.Material | None) -> str:
    """The primvar a material's textures read their coordinates from: the ``varname`` of the
    ``UsdPrimvarReader_float2`` connected to a UsdUVTexture's ``st`` (the first found), else ``st``.
    One name per material: Mitsuba meshes carry one uv set."""
    shader = material.ComputeSurfaceSource()[0] if material else None
    for surface_input in (shader.GetInputs() if shader else []):
        _, texture, _ = _input_value(shader, surface_input.GetBaseName())
        if texture is None or texture.GetIdAttr().Get() != "UsdUVTexture" or not texture.GetInput("st"):
            continue
        _, reader, _ = _input_value(texture, "st")
        if reader is not None and str(reader.GetIdAttr().Get()).startswith("UsdPrimvarReader"):
            varname = reader.GetInput("varname").Get() if reader.GetInput("varname") else None
            if varname:
                return str(varname)
    return "st"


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
    mi = _mi()
    triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    points = np.asarray(points, dtype=np.float64)
    if uv is not None:
        points = points[triangles].reshape(-1, 3)
        triangles = np.arange(len(points), dtype=np.int64).reshape(-1, 3)
    else:  # only the vertices used
        used, inverse = np.unique(triangles, return_inverse=True)
        points, triangles = points[used], inverse.reshape(-1, 3)
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf or _diffuse(DEFAULT_ALBEDO))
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


@convert.register
def _(camera: UsdGeom.Camera, build: _Build) -> None:
    return  # the sensor is made by build_scene for the chosen camera only


# ---------------------------------------------------------------------------------------------
# lights
# ---------------------------------------------------------------------------------------------

def light_radiance(light) -> np.ndarray:
    """(3,) L = intensity · 2^exposure · color (before ``normalize``)."""
    intensity = float(light.GetIntensityAttr().Get())
    exposure = float(light.GetExposureAttr().Get())
    color = np.asarray(light.GetColorAttr().Get(), dtype=np.float64)
    if light.GetEnableColorTemperatureAttr().Get():
        logger.warning("%s: colour temperature is not converted (the light's color is used)", light.GetPath())
    return intensity * 2.0 ** exposure * color


def _normalized(light) -> bool:
    return bool(light.GetNormalizeAttr().Get())


def _world_matrix(prim: Usd.Prim) -> np.ndarray:
    """(4, 4) column-vector local-to-world matrix."""
    return np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default()), dtype=np.float64).T


def _transform(matrix: np.ndarray):
    return _mi().ScalarTransform4f(np.asarray(matrix, dtype=np.float64).tolist())


def _rgb(value) -> dict:
    return {"type": "rgb", "value": [float(v) for v in np.asarray(value, dtype=np.float64).reshape(3)]}


def _skip_light(light, build: _Build) -> bool:
    """Lights are skipped under a probe's lighting (its radiance replaces them) and, with
    ``light_roots``, outside the selected rigs."""
    if build.lights != "usdlux":
        return True
    if build.light_roots is not None and not any(
            light.GetPath().HasPrefix(Sdf.Path(root)) for root in build.light_roots):
        return True
    if light.GetPrim().HasAttribute("inputs:texture:file") and not light.GetPrim().IsA(UsdLux.DomeLight) \
            and light.GetPrim().GetAttribute("inputs:texture:file").Get():
        logger.warning("%s: light textures are not converted (uniform radiance used)", light.GetPath())
    return False


def _planar_light(light, build: _Build, shape: str, half_x: float, half_y: float, area_local: float) -> None:
    matrix = _world_matrix(light.GetPrim())
    L = light_radiance(light)
    if _normalized(light):
        scale_xy = np.linalg.norm(matrix[:3, 0]) * np.linalg.norm(matrix[:3, 1])
        L = L / max(area_local * scale_xy, 1e-30)
    # rectangle/disk: local XY, normal +Z; UsdLux emits towards -Z: turn 180° about Y
    local = np.diag([-half_x, half_y, -1.0, 1.0])
    build.add(str(light.GetPath()), {"type": shape, "to_world": _transform(matrix @ local),
                                     "bsdf": {"type": "diffuse", "reflectance": _rgb((0, 0, 0))},
                                     "emitter": {"type": "area", "radiance": _rgb(L)}})


@convert.register
def _(light: UsdLux.RectLight, build: _Build) -> None:
    if _skip_light(light, build):
        return
    w, h = float(light.GetWidthAttr().Get()), float(light.GetHeightAttr().Get())
    _planar_light(light, build, "rectangle", w / 2, h / 2, w * h)


@convert.register
def _(light: UsdLux.DiskLight, build: _Build) -> None:
    if _skip_light(light, build):
        return
    r = float(light.GetRadiusAttr().Get())
    _planar_light(light, build, "disk", r, r, math.pi * r * r)


@convert.register
def _(light: UsdLux.SphereLight, build: _Build) -> None:
    if _skip_light(light, build):
        return
    matrix = _world_matrix(light.GetPrim())
    r = float(light.GetRadiusAttr().Get()) * float(np.max(np.linalg.norm(matrix[:3, :3], axis=0)))
    L = light_radiance(light)
    if _normalized(light):
        L = L / max(4 * math.pi * r * r, 1e-30)
    center = matrix[:3, 3].tolist()
    if light.GetTreatAsPointAttr().Get() or r <= 0:
        if r <= 0:
            logger.warning("%s: radius 0: a point light of zero power", light.GetPath())
        build.add(str(light.GetPath()), {"type": "point", "position": center, "intensity": _rgb(math.pi * r * r * L)})
        return
    build.add(str(light.GetPath()), {"type": "sphere", "center": center, "radius": r,
                                     "bsdf": {"type": "diffuse", "reflectance": _rgb((0, 0, 0))},
                                     "emitter": {"type": "area", "radiance": _rgb(L)}})


def distant_light(light: UsdLux.DistantLight) -> dict:
    """A UsdLux DistantLight as Mitsuba's ``directional`` emitter: it shines along its world -Z
    with irradiance E = π sin²(angle / 2) L on a plane facing it (E = L with ``normalize``)."""
    matrix = _world_matrix(light.GetPrim())
    direction = matrix[:3, :3] @ np.array([0.0, 0.0, -1.0])
    L = light_radiance(light)
    half_angle = math.radians(float(light.GetAngleAttr().Get())) / 2
    irradiance = L if _normalized(light) else math.pi * math.sin(half_angle) ** 2 * L
    return {"type": "directional", "direction": (direction / np.linalg.norm(direction)).tolist(),
            "irradiance": _rgb(irradiance)}


@convert.register
def _(light: UsdLux.DistantLight, build: _Build) -> None:
    if _skip_light(light, build):
        return
    build.add(str(light.GetPath()), distant_light(light))


def _dome(light, build: _Build, pole: str) -> None:
    if _skip_light(light, build):
        return
    rotation, _ = world_pose(light.GetPrim())
    to_world = np.eye(4)
    to_world[:3, :3] = rotation
    if pole == "Z":
        to_world = to_world @ Y_POLE_TO_Z_UP
    L = light_radiance(light)
    file_attr = light.GetTextureFileAttr().Get()
    if file_attr is None or not file_attr.path:
        build.add(str(light.GetPath()), {"type": "constant", "radiance": _rgb(L)})
        return
    texture_format = light.GetTextureFormatAttr().Get()
    if texture_format not in ("latlong", "automatic"):
        logger.warning("%s: texture format %s is not supported (latlong only): skipped", light.GetPath(), texture_format)
        return
    resolved = file_attr.resolvedPath or file_attr.path
    color = L / max(L.max(), 1e-30) if L.max() > 0 else np.ones(3)
    emitter = {"type": "envmap", "to_world": _transform(to_world), "scale": float(L.max())}
    if np.allclose(color, 1.0):
        emitter["filename"] = os.fspath(resolved)
    else:  # a tinted dome: the texture times the colour
        from usdrelight.io.exr import read_exr

        emitter["bitmap"] = _mi().Bitmap(np.ascontiguousarray(read_exr(resolved).rgb() * color.astype(np.float32)))
    build.add(str(light.GetPath()), emitter)


@convert.register
def _(light: UsdLux.DomeLight, build: _Build) -> None:
    _dome(light, build, "Y")


@convert.register
def _(light: UsdLux.DomeLight_1, build: _Build) -> None:
    pole = light.GetPoleAxisAttr().Get()
    _dome(light, build, build.up_axis if pole == "scene" else str(pole))


def _mesh_light_radiance(prim: Usd.Prim, points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    light = UsdLux.LightAPI(prim)
    L = light_radiance(light)
    if _normalized(light):
        v = points[triangles]
        area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1).sum()
        L = L / max(area, 1e-30)
    return L


# =============================================================================================
# materials (dispatch on the shader id)
# =============================================================================================

def _diffuse(albedo) -> dict:
    return {"type": "diffuse", "reflectance": _rgb(albedo)}


def _input_value(shader: UsdShade.Shader, name: str):
    """(value or None, connected source shader or None, source output name)."""
    shader_input = shader.GetInput(name)
    if not shader_input:
        return None, None, None
    if shader_input.HasConnectedSource():
        source, output, _ = shader_input.GetConnectedSource()
        return None, UsdShade.Shader(source.GetPrim()), str(output)
    attribute = shader_input.GetAttr()
    return (attribute.Get() if attribute.HasAuthoredValue() else None), None, None


def _texture(shader: UsdShade.Shader, output: str, *, scalar: bool = False) -> dict:
    """A Mitsuba ``bitmap`` for a UsdUVTexture output (rgb, or one channel r/g/b/a)."""
    if shader.GetIdAttr().Get() != "UsdUVTexture":
        raise UnsupportedShading(f"cannot convert texture node {shader.GetPath()} ({shader.GetIdAttr().Get()})")
    asset = shader.GetInput("file").Get()
    path = os.fspath(asset.resolvedPath or asset.path)
    space = shader.GetInput("sourceColorSpace").Get() if shader.GetInput("sourceColorSpace") else "auto"
    wrap = shader.GetInput("wrapS").Get() if shader.GetInput("wrapS") else "repeat"
    wrap_mode = {"clamp": "clamp", "mirror": "mirror", "repeat": "repeat", "black": "clamp"}.get(wrap or "repeat",
                                                                                              "repeat")
    texture = {"type": "bitmap", "wrap_mode": wrap_mode, "raw": space == "raw"}
    if scalar or output in ("r", "g", "b", "a"):
        from usdrelight.io.image_reader import read_image

        image = read_image(path, "raw" if space == "raw" else "auto")
        channel = "rgba".index(output) if output in "rgba" and output else 0
        pixels = image.rgb[..., channel] if channel < 3 else (
            image.alpha if getattr(image, "alpha", None) is not None else np.ones(image.rgb.shape[:2]))
        texture["bitmap"] = _mi().Bitmap(np.ascontiguousarray(pixels[..., None], dtype=np.float32))
        texture["raw"] = True
    else:
        texture["filename"] = path
    return texture


def _color_input(shader: UsdShade.Shader, name: str, default) -> dict:
    value, source, output = _input_value(shader, name)
    if source is not None:
        return _texture(shader=source, output=output)
    return _rgb(default if value is None else value)


def _float_input(shader, name: str, default: float) -> float | dict:
    value, source, output = _input_value(shader, name)
    if source is not None:
        return _texture(source, output, scalar=True)
    return float(default if value is None else value)


def _preview_surface(shader: UsdShade.Shader, face_albedo: bool) -> tuple[dict, np.ndarray | None, bool]:
    """(bsdf dict, emitted radiance (3,) or None, uses texture coordinates)."""
    authored = {i.GetBaseName() for i in shader.GetInputs() if i.HasConnectedSource() or i.GetAttr().HasAuthoredValue()}
    diffuse = {"type": "mesh_attribute", "name": "face_albedo"} if face_albedo else _color_input(
        shader, "diffuseColor", (0.18, 0.18, 0.18))
    uses_uv = any(_input_value(shader, n)[1] is not None for n in authored)
    if authored & SPECULAR_INPUTS and not _no_specular_lobe(shader):
        ior = float(_input_value(shader, "ior")[0] or 1.5)
        f0 = ((ior - 1) / (ior + 1)) ** 2
        bsdf = {"type": "principled", "base_color": diffuse, "roughness": _float_input(shader, "roughness", 0.5),
                "metallic": _float_input(shader, "metallic", 0.0),
                "specular": min(f0 / PRINCIPLED_F0_PER_SPECULAR, 1.0)}
        if _input_value(shader, "useSpecularWorkflow")[0] and _input_value(shader, "specularColor")[1] is None:
            logger.warning("%s: specular workflow approximated by principled (specularColor ignored)",
                           shader.GetPath())
        clearcoat = _input_value(shader, "clearcoat")[0]
        if clearcoat:
            bsdf["clearcoat"] = float(clearcoat)
            bsdf["clearcoat_gloss"] = 1.0 - float(_input_value(shader, "clearcoatRoughness")[0] or 0.01)
    else:
        bsdf = {"type": "diffuse", "reflectance": diffuse}
    opacity, opacity_source, _ = _input_value(shader, "opacity")
    if opacity_source is not None or (opacity is not None and float(opacity) < 1.0):
        bsdf = {"type": "mask", "opacity": _float_input(shader, "opacity", 1.0), "bsdf": bsdf}
    emission, emission_source, _ = _input_value(shader, "emissiveColor")
    if emission_source is not None:
        logger.warning("%s: textured emissiveColor is not converted", shader.GetPath())
    emitted = np.asarray(emission, dtype=np.float64) if emission is not None and np.any(emission) else None
    return bsdf, emitted, uses_uv


#: UsdPreviewSurface inputs that make it more than a Lambertian surface.
SPECULAR_INPUTS = {"metallic", "roughness", "specularColor", "useSpecularWorkflow", "ior", "clearcoat"}


def _no_specular_lobe(shader: UsdShade.Shader) -> bool:
    """True for a UsdPreviewSurface whose specular lobe is zero (the materials stage's estimates:
    ``useSpecularWorkflow = 1``, ``specularColor = 0``, no metal, no clearcoat). It is exactly
    Lambertian, and must render as ``diffuse``: Mitsuba's ``principled`` with specular 0 still has
    the Disney diffuse lobe (retro-reflection at grazing angles), which is not the estimated BRDF."""
    inputs = {name: _input_value(shader, name) for name in ("useSpecularWorkflow", "specularColor", "clearcoat")}
    if any(source is not None for _, source, _ in inputs.values()):
        return False  # a textured input: not a constant zero
    workflow, specular, clearcoat = (inputs[name][0] for name in inputs)
    # the metallic workflow always has the dielectric (ior) lobe; the specular one has specularColor
    return bool(workflow) and not np.any(np.asarray(specular if specular is not None else 0.0, dtype=float)) \
        and not clearcoat


#: shader id -> converter(shader, face_albedo) -> (bsdf, emission, uses_uv)
SHADERS = {"UsdPreviewSurface": _preview_surface}


def material_bsdf(material: UsdShade.Material | None, *, double_sided: bool = False,
                  face_albedo: bool = False) -> tuple[dict, np.ndarray | None, bool]:
    """(Mitsuba bsdf dict, emitted radiance or None, uses uv) of a bound material (None: the default)."""
    bsdf, emission, uses_uv = (
        {"type": "diffuse", "reflectance": {"type": "mesh_attribute", "name": "face_albedo"}} if face_albedo
        else _diffuse(DEFAULT_ALBEDO)), None, False
    if material:
        shader = material.ComputeSurfaceSource()[0]
        shader_id = shader.GetIdAttr().Get() if shader else None
        converter = SHADERS.get(shader_id)
        if converter is None:
            logger.warning("%s: surface shader %s is not supported: default diffuse %s", material.GetPath(), shader_id,
                           DEFAULT_ALBEDO)
        else:
            try:
                bsdf, emission, uses_uv = converter(shader, face_albedo)
            except UnsupportedShading as err:
                logger.warning("%s: %s: default diffuse", material.GetPath(), err)
    if double_sided:
        bsdf = {"type": "twosided", "bsdf": bsdf}
    return bsdf, emission, uses_uv


# =============================================================================================
# cameras
# =============================================================================================

def camera_prim(stage: Usd.Stage, camera) -> Usd.Prim:
    """The UsdGeomCamera prim (or path) ``camera``; InputError when it is none or has no intrinsics."""
    if isinstance(camera, Usd.Prim):
        prim = camera
    else:
        prim = stage.GetPrimAtPath(str(camera)) if str(camera).startswith("/") else Usd.Prim()
    where = str(prim.GetPath()) if prim else str(camera)
    if not prim:
        raise InputError(f"no prim at {camera}", where=where, fix="pass the path of a UsdGeomCamera prim")
    if not prim.IsA(UsdGeom.Camera):
        raise InputError(f"{where} is a {prim.GetTypeName() or 'typeless prim'}, not a UsdGeomCamera", where=where,
                         fix="pass the path of a UsdGeomCamera prim")
    schema = UsdGeom.Camera(prim)
    if not schema.GetFocalLengthAttr().Get() or not schema.GetHorizontalApertureAttr().Get():
        raise InputError("the camera has no focal length or horizontal aperture", where=where,
                         fix="author focalLength and horizontalAperture")
    return prim


def sensor_to_world(camera_rotation: np.ndarray, camera_center: np.ndarray) -> np.ndarray:
    """(4, 4) Mitsuba ``to_world`` = T(C) · [R · diag(-1, 1, -1)]."""
    to_world = np.eye(4)
    to_world[:3, :3] = np.asarray(camera_rotation, dtype=np.float64) @ USD_TO_MITSUBA_CAMERA
    to_world[:3, 3] = camera_center
    return to_world


def sensor_dict(prim: Usd.Prim, width: int, height: int, *, spp: int = 16, rfilter: str = "box",
                sampler: dict | None = None) -> dict:
    """Mitsuba ``perspective`` sensor of a UsdGeomCamera (pinhole; square pixels)."""
    camera = UsdGeom.Camera(prim)
    focal = float(camera.GetFocalLengthAttr().Get())
    horizontal = float(camera.GetHorizontalApertureAttr().Get())
    vertical = float(camera.GetVerticalApertureAttr().Get())
    if abs(vertical - horizontal * height / width) > 0.01 * vertical:
        logger.warning("%s: aperture aspect %.4f differs from the image's %dx%d: the horizontal field of view is kept",
                       prim.GetPath(), horizontal / vertical, width, height)
    if camera.GetHorizontalApertureOffsetAttr().Get() or camera.GetVerticalApertureOffsetAttr().Get():
        logger.warning("%s: aperture offsets are ignored", prim.GetPath())
    near, far = camera.GetClippingRangeAttr().Get()
    rotation, center = world_pose(prim)
    return {
        "type": "perspective",
        "fov": math.degrees(2.0 * math.atan(horizontal / (2.0 * focal))),
        "fov_axis": "x",
        "near_clip": float(near),
        "far_clip": float(far),
        "to_world": _transform(sensor_to_world(rotation, center)),
        "sampler": sampler or {"type": "independent", "sample_count": int(spp)},
        "film": {"type": "hdrfilm", "width": int(width), "height": int(height), "rfilter": {"type": rfilter},
                 "pixel_format": "rgb"},
    }


# =============================================================================================
# back-projected radiance
# =============================================================================================


def radiance_emitters(stage, probe_path, *, triangles=None, two_sided: bool = False,
                      sampling_weight: float = 1.0) -> dict:
    """The probe's back-projected radiance as black textured area emitters (paper §5.2.1).

    triangles : optional (n,) global triangle ids to keep (e.g. the neutral ones); default all
    two_sided : add a back-facing copy of the emitter mesh. Off by default although the proxies are
        authored ``doubleSided`` (for display): in Mitsuba the coincident reversed copy, with its black
        BSDF, occludes the front one about half of the time. Use it only for
        open surfaces seen from both sides, where the wrong side is never seen.
    returns {shape key: mi.Mesh} (one merged mesh, two for two-sided proxies) and, under
    :data:`META_KEY`, {"shapes": {key: (t,) global ids}}
    """
    mi = _mi()
    stage = as_stage(stage)
    probe_path = str(probe_path)
    prim = probe_prim(stage, probe_path)
    offsets = mesh_offsets(stage)
    points, faces, st, ids = [], [], [], []
    base = 0
    for proxy in proxy_meshes(stage, probe_path):
        mapped = proxy_on_stage(stage, proxy, offsets)
        if mapped is None:
            logger.warning("%s: proxy of %s without a source mesh or st: skipped", probe_path, proxy.source)
            continue
        global_ids, corners, corner_st, _ = mapped
        keep = np.ones(len(global_ids), dtype=bool) if triangles is None else np.isin(global_ids, triangles)
        if not keep.any():
            continue
        tri_points = corners[keep].reshape(-1, 3)
        points.append(tri_points)
        faces.append(base + np.arange(len(tri_points)).reshape(-1, 3))
        st.append(corner_st[keep])
        ids.append(global_ids[keep])
        base += len(tri_points)
    if not points:
        raise ValueError(f"{probe_path}: none of the requested triangles has a radiance proxy")
    points, faces, st, ids = (np.concatenate(a) for a in (points, faces, st, ids))
    atlas = _atlas_bitmap(probe_asset(prim, tokens.RADIANCE_ATLAS))
    emitter = {"type": "area", "radiance": {"type": "bitmap", "bitmap": atlas, "raw": True,
                                            "wrap_mode": "clamp"}, "sampling_weight": float(sampling_weight)}
    black = _diffuse((0.0, 0.0, 0.0))
    name = f"radiance_{Sdf.Path(probe_path).name}"
    result = {name: make_mesh(name, points, faces, uv=st, bsdf=black, emitter=emitter)}
    shapes = {name: ids}
    if two_sided:
        back = f"{name}_back"
        result[back] = make_mesh(back, points, faces[:, [0, 2, 1]], uv=st[:, [0, 2, 1]], bsdf=black, emitter=emitter)
        shapes[back] = ids
    for key, shape in result.items():
        shape.set_id(key)
    result[META_KEY] = {"shapes": shapes}
    return result


def _atlas_bitmap(path: Path):
    """The atlas as a float32 ``mi.Bitmap``: the radiance stage's estimate where the texel is unknown
    (backprojection.fill_unknown; an atlas without it: 0 where A says unknown)."""
    from usdrelight.radiance.backprojection import atlas_values
    from usdrelight.io.exr import read_exr

    return _mi().Bitmap(atlas_values(read_exr(path).channels, filled=True)[0])


def distant_environment(stage, probe_path, *, sampling_weight: float = 1.0, fill_unseen: bool = False,
                        radiance: np.ndarray | None = None) -> dict:
    """The probe's lat-long radiance where its position map says ``distant`` (else 0) as an envmap dict.

    fill_unseen : extrapolate the distant radiance into the directions the sphere did not see as
        distant (geometry_field.filled_distant_map): a surface sees the sky through a window in
        other directions than the sphere does (parallax); scene geometry still occludes them.
    radiance : (H, W, 3) a lat-long map (stage axes, the probe's convention) to use as it is, e.g.
        sky_fit.fit_unseen_sky's (``fill_unseen`` is then ignored)
    """
    stage = as_stage(stage)
    if radiance is None:
        rgb = distant_radiance_map(stage, probe_path, fill_unseen=fill_unseen)
    else:
        probe_prim(stage, str(probe_path))
        rgb = np.asarray(radiance, dtype=np.float32)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[1] != 2 * rgb.shape[0] or \
                not np.all(np.isfinite(rgb)) or np.any(rgb < 0):
            raise ValueError(f"{probe_path}: the environment must be a finite, non-negative (H, 2H, 3) lat-long "
                             f"map, got shape {rgb.shape}")
    to_world = Y_POLE_TO_Z_UP if str(UsdGeom.GetStageUpAxis(stage)) == "Z" else np.eye(4)
    return {"type": "envmap", "bitmap": _mi().Bitmap(np.ascontiguousarray(rgb)), "to_world": _transform(to_world),
            "sampling_weight": float(sampling_weight)}


def directional_light(direction_to_light, irradiance) -> dict:
    """A distant point source (the sun) as Mitsuba's ``directional`` emitter.

    direction_to_light : (3,) world (stage axes, as the scene's meshes), from the scene towards it
    irradiance : (3,) linear RGB irradiance on a plane facing it (radiance integrated over its solid angle)
    """
    direction = np.asarray(direction_to_light, dtype=np.float64)
    direction = direction / np.linalg.norm(direction)
    return {"type": "directional", "direction": [float(c) for c in -direction],
            "irradiance": {"type": "rgb", "value": [float(c) for c in np.asarray(irradiance, dtype=np.float64)]}}


# =============================================================================================
# scenes
# =============================================================================================

def build_scene(stage, *, camera, width: int, height: int, spp: int = 16, lights: str = "usdlux",
                albedo: dict | None = None, integrator: dict | None = None, emitter_triangles=None,
                rfilter: str = "box", sampler: dict | None = None, fill_unseen_sky: bool = False,
                light_roots=None, environment: np.ndarray | None = None) -> dict:
    """The Mitsuba scene dict of a composed stage seen from ``camera``.

    lights : "usdlux" (the stage's UsdLux lights and emissive meshes) or a probe path (its
        back-projected radiance, restricted to ``emitter_triangles`` global ids if given, plus its
        distant environment; those triangles leave the ordinary geometry)
    albedo : {mesh path: (t, 3) float} per-triangle diffuse albedo overrides
    light_roots : with "usdlux", only the UsdLux lights (and MeshLightAPI meshes) under these prim
        paths shine (a lighting rig); None: all of them
    environment : with a probe, (H, W, 3) lat-long distant radiance to use instead of the probe's own
        (e.g. sky_fit.fit_unseen_sky's); ``fill_unseen_sky`` is then ignored
    """
    stage = as_stage(stage)
    build = _Build(stage, "usdlux" if lights == "usdlux" else str(lights), albedo=dict(albedo or {}),
                   light_roots=None if light_roots is None else tuple(str(r) for r in light_roots))
    build.mesh_offsets = mesh_offsets(stage)
    build.scene = {"type": "scene", "integrator": dict(integrator or DEFAULT_INTEGRATOR)}
    if camera is not None:
        build.scene["sensor"] = sensor_dict(camera_prim(stage, camera), width, height, spp=spp, rfilter=rfilter,
                                            sampler=sampler)
    if build.lights != "usdlux":
        emitters = radiance_emitters(stage, build.lights, triangles=emitter_triangles)
        meta = emitters.pop(META_KEY)
        removed = np.concatenate(list(meta["shapes"].values()))
        build.removed_triangles = np.unique(removed)
        for key, shape in emitters.items():
            build.scene[key] = shape
            build.shapes[key] = meta["shapes"][key]
        build.add("distant_environment", distant_environment(stage, build.lights, fill_unseen=fill_unseen_sky,
                                                             radiance=environment))
    for prim in scene_prims(stage.GetPseudoRoot()):
        if prim.IsA(UsdGeom.Imageable) and prim.HasAttribute("visibility") and \
                UsdGeom.Imageable(prim).ComputeVisibility() == UsdGeom.Tokens.invisible:
            continue
        convert(_typed(prim), build)
    build.scene[META_KEY] = {"shapes": build.shapes, "triangle_count": build.mesh_offsets[""]}
    return build.scene


def load_scene(scene_dict: dict):
    """``mi.load_dict`` of a bridge scene dict (the :data:`META_KEY` entry removed)."""
    mi = _mi()
    return mi.load_dict({k: v for k, v in scene_dict.items() if k != META_KEY})


def render(scene_dict: dict, spp: int, seed: int = 0) -> np.ndarray:
    """(H, W, 3) float32 radiance."""
    mi = _mi()
    image = mi.render(load_scene(scene_dict), spp=int(spp), seed=int(seed))
    return np.array(image, dtype=np.float32)[..., :3]


def shape_registry_ids(scene) -> dict[str, int]:
    """{shape id (dict key): Dr.Jit registry id} of a loaded scene (the ``shape_index`` AOV values)."""
    mi = _mi()
    import drjit as dr

    return {shape.id(): int(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(shape))[0]) for shape in scene.shapes()}


def render_triangle_ids(stage_or_scene, camera=None, width: int | None = None, height: int | None = None) -> np.ndarray:
    """(H, W) int64 global triangle id seen through each pixel centre (-1: background).

    ``aov`` integrator (prim_index, shape_index), 1 sample at the pixel centre (``stratified``
    without jitter), box filter; registry ids mapped to shapes, shapes to global ids.
    """
    mi = _mi()
    if isinstance(stage_or_scene, dict):
        if camera is not None:
            raise ValueError("render_triangle_ids: pass a camera with a stage, not with a scene dict")
        scene_dict = dict(stage_or_scene)
    else:
        scene_dict = build_scene(stage_or_scene, camera=camera, width=width, height=height, spp=1)
    scene_dict["integrator"] = {"type": "aov", "aovs": "pi:prim_index,si:shape_index"}
    sensor = dict(scene_dict["sensor"])
    sensor["sampler"] = {"type": "stratified", "sample_count": 1, "jitter": False}
    sensor["film"] = dict(sensor["film"], rfilter={"type": "box"})
    scene_dict["sensor"] = sensor
    scene = load_scene(scene_dict)
    image = np.array(mi.render(scene, spp=1), dtype=np.float64)
    prim_index = np.rint(image[..., -2]).astype(np.int64)
    registry = np.rint(image[..., -1]).astype(np.int64)
    ids = shape_registry_ids(scene)
    shapes = scene_dict[META_KEY]["shapes"]
    result = np.full(prim_index.shape, -1, dtype=np.int64)
    for key, registry_id in ids.items():
        if key not in shapes:
            continue
        here = registry == registry_id
        local = np.clip(prim_index[here], 0, len(shapes[key]) - 1)
        result[here] = shapes[key][local]
    return result
