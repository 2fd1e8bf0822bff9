"""The USD -> Mitsuba conversion context and its dispatch on the prim's schema class.

:class:`SceneBuild` holds the scene dict being built; :func:`convert` (``functools.singledispatch``
on the UsdGeom / UsdLux schema class) adds one prim to it. The converters register themselves in
:mod:`~usdrelight.render.meshes`, :mod:`~usdrelight.render.lights` and
:mod:`~usdrelight.render.cameras`; :mod:`usdrelight.render.bridge` imports them all. Conventions:
see :mod:`usdrelight.render.bridge`.
"""

from __future__ import annotations

import contextlib
import contextvars
import logging
import os
from dataclasses import dataclass, field
from functools import singledispatch
from typing import Callable, Iterator

import numpy as np
from pxr import Sdf, Usd, UsdGeom, UsdLux

from usdrelight.render.mitsuba_env import select_variant

logger = logging.getLogger(__name__)

#: Extra key of a bridge scene dict: {"shapes": {shape key: (t,) int64 global triangle ids}, ...}.
META_KEY = "usdrelight"
#: Triangle id of virtual objects (``relight:role = "virtual"`` meshes, UsdGeomSphere) in
#: :func:`render_triangle_ids`: they are not part of the captured set (-1 is the background).
VIRTUAL_ID = -2


def mitsuba():
    """The ``mitsuba`` module with usdrelight's variant selected (render/mitsuba_env.py)."""
    select_variant()
    import mitsuba as mi

    return mi


@dataclass
class SceneBuild:
    """The Mitsuba scene dict being built from a stage, and what the converters need to know."""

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


#: Schema classes tried in order (the most derived first).
_SCHEMAS = (UsdGeom.Mesh, UsdGeom.Sphere, UsdGeom.Camera, UsdLux.RectLight, UsdLux.DiskLight, UsdLux.SphereLight,
            UsdLux.DistantLight, UsdLux.DomeLight, UsdLux.DomeLight_1, UsdLux.CylinderLight)
#: Prim types that carry no renderable content of their own (no warning).
_STRUCTURAL = {"", "Xform", "Scope", "Material", "Shader", "NodeGraph", "GeomSubset", "Camera"}


#: How asset paths (textures) become files while a scene is built: see :func:`assets_resolved_by`.
_ASSET_RESOLVER: contextvars.ContextVar[Callable[[Sdf.AssetPath], str | None] | None] = \
    contextvars.ContextVar("usdrelight_asset_resolver", default=None)


@contextlib.contextmanager
def assets_resolved_by(resolver: Callable[[Sdf.AssetPath], str | None] | None) -> Iterator[None]:
    """Resolve asset paths with ``resolver`` (Sdf.AssetPath -> file path, or None for USD's own
    resolution) while converting prims in the block. A stage run renders its own output layer before
    it is published, when its assets still lie in the staging folder (stages/context.StageContext)."""
    token = _ASSET_RESOLVER.set(resolver)
    try:
        yield
    finally:
        _ASSET_RESOLVER.reset(token)


def asset_file(asset: Sdf.AssetPath) -> str:
    """The file of an authored asset path: the active resolver's (:func:`assets_resolved_by`), else
    USD's resolved path, else the path as authored."""
    resolver = _ASSET_RESOLVER.get()
    found = resolver(asset) if resolver is not None else None
    return os.fspath(found or asset.resolvedPath or asset.path)


def typed(prim: Usd.Prim):
    for schema in _SCHEMAS:
        if prim.IsA(schema):
            return schema(prim)
    return prim


@singledispatch
def convert(prim, build: SceneBuild) -> None:
    """Add the Mitsuba view of one prim to ``build.scene``.

    Fallback for kinds without a converter: a logged warning and the prim is skipped (a stage with
    one unsupported prim still renders).
    Prims with nothing to render (Xform, Scope, Material, ...) are skipped silently.
    """
    base = prim.GetPrim() if not isinstance(prim, Usd.Prim) else prim
    renderable = not isinstance(prim, Usd.Prim) or base.IsA(UsdGeom.Gprim) or base.HasAPI(UsdLux.LightAPI)
    if renderable and base.GetTypeName() not in _STRUCTURAL:
        logger.warning("Cannot convert %s (%s) to Mitsuba: skipped", base.GetPath(), base.GetTypeName())


def world_matrix(prim: Usd.Prim) -> np.ndarray:
    """(4, 4) column-vector local-to-world matrix."""
    return np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default()), dtype=np.float64).T


def mitsuba_transform(matrix: np.ndarray):
    return mitsuba().ScalarTransform4f(np.asarray(matrix, dtype=np.float64).tolist())


def rgb(value) -> dict:
    return {"type": "rgb", "value": [float(v) for v in np.asarray(value, dtype=np.float64).reshape(3)]}
