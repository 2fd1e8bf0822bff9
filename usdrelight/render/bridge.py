"""A composed USD stage -> a Mitsuba 3 scene dict (the stage is the model; Mitsuba is a view of it).

The entry points: :func:`build_scene`, :func:`render`, :func:`render_triangle_ids`. One converter
per kind of prim (``functools.singledispatch`` on the UsdGeom / UsdLux schema class,
:mod:`usdrelight.render.conversion`), one module per kind: :mod:`~usdrelight.render.meshes`,
:mod:`~usdrelight.render.cameras`, :mod:`~usdrelight.render.lights`; materials dispatch on the
shader id (:mod:`~usdrelight.render.shading`); the radiance stage's outputs become emitters in
:mod:`~usdrelight.render.radiance_emitters`. Prims of other kinds are skipped with a logged
warning, so a stage with one prim we cannot show still renders.

Conventions (each one is checked by ``tests/test_bridge.py``):

* **Units and axes**: the scene is rendered in the stage's own units and axes (radiance does not
  depend on the unit of length). Points are world positions (``ComputeLocalToWorldTransform``).
* **Meshes**: fan-triangulated exactly as :mod:`usdrelight.usd.capture` does (the same function),
  so triangle k of mesh m is the global triangle id of :class:`~usdrelight.scene.scene_mesh.SceneMesh`
  (meshes in stage order, ``RelightRadiance`` proxies left out). Left-handed meshes are re-wound;
  normals are the face normals of the winding (no smoothing). ``doubleSided`` wraps the BSDF in
  ``twosided``; ``holeIndices`` faces are left out. A lighting variant's NeutralRadiance mesh
  (usd/lighting_prims.py) reports its source triangles' ids (``relight:lighting:sourceTriangle``). A ``materialBind`` GeomSubset becomes its own Mitsuba shape; every shape keeps the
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
  ``emissiveColor`` (a value or a UsdUVTexture) -> an ``area`` emitter (one-sided). UsdUVTexture ``file`` -> ``bitmap``:
  ``raw`` -> raw; ``sRGB`` / ``auto`` -> Mitsuba's own decoding (sRGB for 8-bit, linear for float
  EXR/HDR: the UsdUVTexture ``auto`` rule), looked up with the primvar named by the ``varname`` of
  the ``UsdPrimvarReader_float2`` feeding its ``st`` (``st`` without one, :func:`texture_st_name`;
  faceVarying, vertex or varying). Unbound meshes: ``diffuse`` 0.5 grey
  (:data:`DEFAULT_ALBEDO`).
* **Asset paths** resolve through USD (``resolvedPath``), or through the resolver a stage run sets
  for its own unpublished layer (:func:`~usdrelight.render.conversion.assets_resolved_by`).
* **Back-projected radiance** (paper §5.2.1; ``lights=<probe>``, the materials stage's renders;
  the relight stage renders the same through its variants' plain USD): the probe's proxy meshes
  become ONE merged ``area``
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

import numpy as np
from pxr import UsdGeom

from usdrelight.usd.capture import scene_prims
from usdrelight.usd.triangle_ids import as_stage, mesh_offsets
from usdrelight.render.cameras import camera_prim, sensor_dict
from usdrelight.render.conversion import META_KEY, SceneBuild, convert, mitsuba, typed
from usdrelight.render.radiance_emitters import distant_environment, radiance_emitters
# the converters register themselves with ``convert`` when their modules are imported
from usdrelight.render import cameras as _cameras, lights as _lights, meshes as _meshes  # noqa: F401
# the bridge's public names, wherever they are defined (callers import them from here)
from usdrelight.render.conversion import VIRTUAL_ID  # noqa: F401
from usdrelight.render.lights import directional_light, distant_light, light_radiance  # noqa: F401
from usdrelight.render.meshes import diffuse_albedo, make_mesh, usd_st_to_mitsuba_uv  # noqa: F401
from usdrelight.render.mitsuba_env import select_variant  # noqa: F401
from usdrelight.render.shading import DEFAULT_ALBEDO, material_bsdf, texture_st_name  # noqa: F401
from usdrelight.render.cameras import sensor_to_world  # noqa: F401

__all__ = ["DEFAULT_ALBEDO", "DEFAULT_INTEGRATOR", "META_KEY", "VIRTUAL_ID", "build_scene", "camera_prim",
           "diffuse_albedo", "directional_light", "distant_environment", "distant_light", "light_radiance",
           "load_scene", "make_mesh", "material_bsdf", "radiance_emitters", "render", "render_triangle_ids",
           "select_variant", "sensor_dict", "sensor_to_world", "shape_registry_ids", "texture_st_name",
           "usd_st_to_mitsuba_uv"]
DEFAULT_INTEGRATOR = {"type": "path", "max_depth": 8}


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
    build = SceneBuild(stage, "usdlux" if lights == "usdlux" else str(lights), albedo=dict(albedo or {}),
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
        convert(typed(prim), build)
    build.scene[META_KEY] = {"shapes": build.shapes, "triangle_count": build.mesh_offsets[""]}
    return build.scene


def load_scene(scene_dict: dict):
    """``mi.load_dict`` of a bridge scene dict (the :data:`META_KEY` entry removed)."""
    mi = mitsuba()
    return mi.load_dict({k: v for k, v in scene_dict.items() if k != META_KEY})


def render(scene_dict: dict, spp: int, seed: int = 0) -> np.ndarray:
    """(H, W, 3) float32 radiance."""
    mi = mitsuba()
    image = mi.render(load_scene(scene_dict), spp=int(spp), seed=int(seed))
    return np.array(image, dtype=np.float32)[..., :3]


def shape_registry_ids(scene) -> dict[str, int]:
    """{shape id (dict key): Dr.Jit registry id} of a loaded scene (the ``shape_index`` AOV values)."""
    mi = mitsuba()
    import drjit as dr

    return {shape.id(): int(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(shape))[0]) for shape in scene.shapes()}


def render_triangle_ids(stage_or_scene, camera=None, width: int | None = None, height: int | None = None) -> np.ndarray:
    """(H, W) int64 global triangle id seen through each pixel centre (-1: background).

    ``aov`` integrator (prim_index, shape_index), 1 sample at the pixel centre (``stratified``
    without jitter), box filter; registry ids mapped to shapes, shapes to global ids.
    """
    mi = mitsuba()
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
