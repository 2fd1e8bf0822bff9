"""One lighting of a result as a single plain-USD layer: flattened, optionally without usdrelight's schemas.

``usdrelight flatten RESULT --lighting NAME -o OUT.usda [--strip]`` selects the ``lighting``
variant ``NAME``, flattens the composed stage into one layer (variants, sublayers and references
composed away; asset paths made absolute, so the layer can be written anywhere beside or away from
its textures), and with ``strip`` removes every ``relight:*`` property (``primvars:relight:*``
included) and every ``Relight*`` API schema. What is left is UsdGeom, UsdShade (UsdPreviewSurface,
UsdUVTexture) and UsdLux: what Karma, RenderMan, Arnold, Storm or Blender's importer read. The
prims typed with usdrelight's own schemas (the RelightLightProbe prims) stay, without their
attributes: renderers ignore prim types they do not know.

Pure USD: the layer is returned; writing it is the caller's (:func:`write_flattened`, atomic).
"""

from __future__ import annotations

import os
from pathlib import Path

from pxr import Sdf, Usd

from usdrelight.errors import InputError

#: usdrelight's namespace: a property whose name has this component anywhere is usdrelight's.
RELIGHT_NAMESPACE = "relight"
#: usdrelight's API schemas all start with this.
RELIGHT_SCHEMA_PREFIX = "Relight"


def flatten_lighting(stage: Usd.Stage, lighting: str | None, *, strip: bool = False) -> Sdf.Layer:
    """The composed ``stage`` with the ``lighting`` variant selected (None: as it is), flattened into
    one anonymous layer; with ``strip``, usdrelight's properties and API schemas removed (module
    docstring). InputError names the variants when ``lighting`` is not one of them."""
    from usdrelight.usd.lighting import lighting_selected

    if lighting is None:
        layer = stage.Flatten()
    else:
        with lighting_selected(stage, lighting):
            layer = stage.Flatten()
    if strip:
        strip_relight(layer)
    return layer


def strip_relight(layer: Sdf.Layer) -> None:
    """Remove every ``relight:*`` / ``primvars:relight:*`` property and ``Relight*`` API schema from
    every prim spec of ``layer`` (in place)."""
    specs: list[Sdf.PrimSpec] = []
    layer.Traverse(Sdf.Path.absoluteRootPath,
                   lambda path: specs.append(layer.GetPrimAtPath(path)) if path.IsPrimPath() else None)
    for spec in specs:
        if spec is None:
            continue
        for prop in list(spec.properties):
            if RELIGHT_NAMESPACE in prop.name.split(":"):
                spec.RemoveProperty(prop)
        if spec.HasInfo("apiSchemas"):
            schemas = spec.GetInfo("apiSchemas")
            kept = [name for name in schemas.GetAddedOrExplicitItems() if not name.startswith(RELIGHT_SCHEMA_PREFIX)]
            if kept:
                spec.SetInfo("apiSchemas", Sdf.TokenListOp.CreateExplicit(kept))
            else:
                spec.ClearInfo("apiSchemas")
        for key in list(spec.customData.keys()):
            if key.startswith(RELIGHT_NAMESPACE):
                del spec.customData[key]
    # the layer's provenance (usdrelight's customLayerData) is metadata, not scene description: kept


def write_flattened(layer: Sdf.Layer, out_path) -> Path:
    """Write ``layer`` to ``out_path`` (.usd / .usda / .usdc) atomically; returns the path."""
    from usdrelight.usd.layers import atomic_export

    out_path = Path(out_path)
    if out_path.suffix.lower() not in (".usd", ".usda", ".usdc"):
        raise InputError(f"the output must be a USD file (.usda, .usdc or .usd), got '{out_path.name}'",
                         where=os.fspath(out_path), fix="pass -o NAME.usda")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    atomic_export(layer, out_path)
    return out_path


__all__ = ["RELIGHT_NAMESPACE", "RELIGHT_SCHEMA_PREFIX", "flatten_lighting", "strip_relight", "write_flattened"]
