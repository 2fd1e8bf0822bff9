"""Layers that usdrelight writes: creation, provenance, content hashing, atomic save.

Every processing stage authors one layer (``OUTDIR/<stage>.usda``) plus the asset files that the
layer references (``OUTDIR/<stage>/<input hash>/...``). A layer is published by one ``os.replace``
of a fully written temporary file, so a process killed mid-stage leaves the previous layer (and the
asset folder it references, which a new run never overwrites) intact.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
from pathlib import Path
from typing import Any, Iterable

from pxr import Sdf, Usd, Vt

from usdrelight.atomic import atomic_output_path

from usdrelight.usd import tokens

#: Root-layer metadata that a stage takes only from its root layer: copied onto every layer we
#: write, so that each layer opened alone (or in usdview) keeps the user's units and up axis.
STAGE_METADATA_KEYS = ("upAxis", "metersPerUnit", "defaultPrim")

#: The one wall-clock field allowed in a layer (excluded from content hashes).
CREATED_AT_KEY = "createdAt"


def open_stage(path: Path, *, what: str = "USD file") -> Usd.Stage:
    """Open a stage from a file, or raise InputError naming the file (missing, or not USD)."""
    from usdrelight.errors import InputError

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{what} not found", where=str(path), fix="give the path of a .usda/.usdc/.usd file")
    stage = Usd.Stage.Open(os.fspath(path))
    if stage is None:
        raise InputError(f"USD cannot open the {what}", where=str(path), fix="check its syntax with 'usdrelight validate'")
    return stage


def new_layer(tag: str = "usdrelight") -> Sdf.Layer:
    """An anonymous layer to author a stage's opinions into before it is saved."""
    return Sdf.Layer.CreateAnonymous(f"{tag}.usda")


def copy_stage_metadata(source_root: Sdf.Layer, target: Sdf.Layer) -> None:
    """Copy upAxis / metersPerUnit / defaultPrim / fallbackPrimTypes from the user's root layer."""
    for key in STAGE_METADATA_KEYS:
        if source_root.pseudoRoot.HasInfo(key):
            target.pseudoRoot.SetInfo(key, source_root.pseudoRoot.GetInfo(key))
    if source_root.pseudoRoot.HasInfo("fallbackPrimTypes"):
        target.pseudoRoot.SetInfo("fallbackPrimTypes", source_root.pseudoRoot.GetInfo("fallbackPrimTypes"))


def write_fallback_types(layer: Sdf.Layer) -> None:
    """Author ``fallbackPrimTypes`` for our typed schemas, so readers without the plugin see Xforms."""
    stage = Usd.Stage.Open(layer)
    stage.WriteFallbackPrimTypes()


def set_provenance(layer: Sdf.Layer, provenance: dict[str, Any], working_color_space: str) -> None:
    """Record provenance and the working colour space in ``customLayerData``."""
    data = dict(layer.customLayerData)
    # Python lists do not round-trip through customLayerData: author typed string arrays.
    stamped = {key: Vt.StringArray([str(v) for v in value]) if isinstance(value, (list, tuple)) else value
               for key, value in provenance.items()}
    stamped[CREATED_AT_KEY] = _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()
    data[tokens.PROVENANCE_KEY] = stamped
    data[tokens.WORKING_COLOR_SPACE_KEY] = working_color_space
    layer.customLayerData = data


def get_provenance(layer_path: Path) -> dict[str, Any] | None:
    """The provenance dictionary of a saved layer, or None (missing file, foreign layer)."""
    if not layer_path.is_file():
        return None
    layer = Sdf.Layer.OpenAsAnonymous(os.fspath(layer_path), metadataOnly=True)
    if layer is None:
        return None
    value = layer.customLayerData.get(tokens.PROVENANCE_KEY)
    return dict(value) if value is not None else None


def layer_content_digest(layer: Sdf.Layer) -> str:
    """SHA-256 of a layer's content, ignoring the provenance timestamp and the layer's location.

    Identical opinions give identical digests wherever the layer lies and whenever it was written.
    """
    copy = Sdf.Layer.CreateAnonymous(".usda")
    copy.TransferContent(layer)
    data = dict(copy.customLayerData)
    provenance = data.get(tokens.PROVENANCE_KEY)
    if provenance is not None:
        provenance = dict(provenance)
        provenance.pop(CREATED_AT_KEY, None)
        data[tokens.PROVENANCE_KEY] = provenance
        copy.customLayerData = data
    return hashlib.sha256(copy.ExportToString().encode()).hexdigest()


def file_digest(path: Path, chunk_size: int = 1 << 20) -> str:
    """SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while chunk := handle.read(chunk_size):
            digest.update(chunk)
    return digest.hexdigest()


def stage_asset_paths(stage: Usd.Stage) -> list[Path]:
    """Every existing file referenced by an asset-valued attribute of the composed stage.

    These are the files a stage may read (photographs, earlier stages' EXRs); hashing them makes
    skip-if-unchanged notice an edited image even when no layer changed.
    """
    found: set[Path] = set()
    for prim in stage.TraverseAll():
        for attribute in prim.GetAttributes():
            type_name = attribute.GetTypeName()
            if type_name not in (Sdf.ValueTypeNames.Asset, Sdf.ValueTypeNames.AssetArray):
                continue
            value = attribute.Get()
            values = value if type_name == Sdf.ValueTypeNames.AssetArray else [value]
            for asset in values or ():
                resolved = asset.resolvedPath if asset is not None else ""
                if resolved and os.path.isfile(resolved):
                    found.add(Path(resolved))
    return sorted(found)


def inputs_digest(stage: Usd.Stage, parameters: dict[str, Any], extra: Iterable[str] = ()) -> str:
    """Hash of everything a processing stage reads: composed layers, asset files and parameters."""
    digest = hashlib.sha256()
    # Anonymous layers (the session layer, the pipeline's in-memory composition root, whose
    # sublayer paths are absolute) are left out: the digest must not depend on where files lie.
    layer_digests = sorted(layer_content_digest(layer) for layer in stage.GetUsedLayers() if not layer.anonymous)
    for item in layer_digests:
        digest.update(item.encode())
    for path in stage_asset_paths(stage):
        digest.update(file_digest(path).encode())
    digest.update(json.dumps(parameters, sort_keys=True, default=str).encode())
    for item in extra:
        digest.update(item.encode())
    return digest.hexdigest()


def atomic_export(layer: Sdf.Layer, destination: Path) -> None:
    """Export ``layer`` to ``destination`` atomically (format from the extension: usda or usdc)."""
    destination = Path(destination)
    destination.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output_path(destination) as temporary:
        if not layer.Export(temporary):
            raise OSError(f"USD could not export layer to {temporary}")


def relative_asset_path(target: Path, layer_path: Path) -> str:
    """An asset path to ``target`` relative to the folder of ``layer_path`` ("./..." form)."""
    relative = os.path.relpath(Path(target).resolve(), Path(layer_path).resolve().parent)
    relative = relative.replace(os.sep, "/")
    return relative if relative.startswith("../") else f"./{relative}"
