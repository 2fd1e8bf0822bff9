"""The radiance stage's outputs, read back through USD: the one reader of them.

The radiance stage authors, per probe: the back-projected atlas (EXR, ``relight:radiance:atlas``)
on proxy meshes inside the probe's ``relightRadiance`` variant (usd/radiance_variants.py), the
lat-long radiance and position map of the distant scene, and per proxy triangle its mean radiance.
The materials stage, the relight stage and the Mitsuba bridge read them here, on the capture's
global triangle ids (usd/triangle_ids.py); a mesh the materials stage refined afterwards
(RelightRefinedMeshAPI) is looked up through its lineage.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pxr import Sdf, Usd, UsdGeom

from usdrelight.errors import StageOrderError
from usdrelight.usd import tokens
from usdrelight.usd.capture import _read_mesh, triangle_corner_indices
from usdrelight.usd.triangle_ids import as_stage, face_corner_values, mesh_offsets

logger = logging.getLogger(__name__)


def probe_prim(stage: Usd.Stage, probe_path) -> Usd.Prim:
    """The RelightLightProbe prim at ``probe_path`` (ValueError: no such probe)."""
    prim = stage.GetPrimAtPath(str(probe_path))
    if not prim or prim.GetTypeName() != tokens.LIGHT_PROBE:
        raise ValueError(f"{probe_path} is not a {tokens.LIGHT_PROBE} prim on the stage")
    return prim


def probe_asset(prim: Usd.Prim, name: str) -> Path:
    """The file of the probe's asset attribute ``name`` (a StageOrderError where it is not authored)."""
    value = prim.GetAttribute(name).Get() if prim.GetAttribute(name) else None
    if value is None or not value.path:
        raise StageOrderError(f"{name} is not authored", where=str(prim.GetPath()),
                              fix="run 'usdrelight process' (the radiance stage authors it)")
    return Path(value.resolvedPath or value.path)


def proxy_meshes(stage: Usd.Stage, probe_path: str) -> list:
    """The proxy meshes of a probe (its ``relightRadiance`` variant selected in the session layer)."""
    from usdrelight.usd import radiance_variants

    found = []
    with radiance_variants.probe_selected(stage, probe_path) as selected:
        if selected:
            group = stage.GetPrimAtPath(radiance_variants.proxy_group(stage, probe_path))
            for prim in Usd.PrimRange(group) if group else ():
                relationship = prim.GetRelationship(tokens.RADIANCE_PROBE_REL)
                if prim.IsA(UsdGeom.Mesh) and relationship and Sdf.Path(probe_path) in relationship.GetTargets():
                    found.append(ProxyMesh.read(prim))
    if not found:
        raise ValueError(f"{probe_path} has no radiance proxy meshes on the stage: open the result stage "
                         "(stage.usdrelight/result.usda) after the radiance stage")
    return found


@dataclass
class ProxyMesh:
    source: str  # source mesh path
    points: np.ndarray  # (v, 3) world
    triangles: np.ndarray  # (t, 3)
    st: np.ndarray | None  # (t, 3, 2)
    double_sided: bool
    radiance: np.ndarray | None = None  # (t, 3) mean known radiance per triangle (NaN: none)

    @classmethod
    def read(cls, prim: Usd.Prim) -> ProxyMesh:
        mesh = UsdGeom.Mesh(prim)
        data = _read_mesh(prim, [])
        st = face_corner_values(mesh, triangle_corner_indices(mesh))
        source = prim.GetRelationship(tokens.RADIANCE_SOURCE_MESH).GetTargets()
        primvar = UsdGeom.PrimvarsAPI(mesh).GetPrimvar(tokens.RADIANCE_TRIANGLE_PRIMVAR.removeprefix("primvars:"))
        radiance = (np.asarray(primvar.Get(), dtype=np.float64).reshape(-1, 3)
                    if primvar and primvar.HasValue() else None)
        return cls(str(source[0]) if source else "", data.points_world, data.triangles, st,
                   bool(mesh.GetDoubleSidedAttr().Get()),
                   radiance if radiance is not None and len(radiance) == len(data.triangles) else None)


@dataclass
class RadianceAtlas:
    """A probe's back-projected radiance as the renderer reads it, on the capture's triangle ids."""

    atlas: object  # radiance_field.Atlas: RGB, where it has a value, corner st of every capture triangle
    #   (unknown texels carry the radiance stage's estimate, backprojection.fill_unknown; ``source`` says
    #   which texels were measured)
    source: np.ndarray  # (h, w) uint8 backprojection.SOURCE_* of each texel
    triangle_radiance: np.ndarray  # (T, 3) mean known radiance per triangle (NaN: none, or no proxy)
    triangle_filled: np.ndarray  # (T, 3) the same, the estimate where nothing was measured (NaN: none)


def refinement_lineage(prim: Usd.Prim) -> tuple[np.ndarray, np.ndarray] | None:
    """(parent (t,) int64, weights (t, 3, 3)) of a refined mesh's triangles (None: not refined; an
    incomplete lineage gives no triangles and a warning)."""
    mesh = UsdGeom.Mesh(prim)
    parent = UsdGeom.PrimvarsAPI(mesh).GetPrimvar(tokens.PARENT_TRIANGLE_PRIMVAR)
    if not parent or not parent.HasValue():
        return None
    weights = face_corner_values(mesh, triangle_corner_indices(mesh), tokens.PARENT_BARYCENTRIC_PRIMVAR, components=3)
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(), dtype=np.int64)
    parent = np.asarray(parent.ComputeFlattened(), dtype=np.int64)
    if weights is None or np.any(counts != 3) or len(parent) != len(counts):
        logger.warning("%s: refined mesh without a complete lineage: its radiance is not looked up", prim.GetPath())
        return np.zeros(0, dtype=np.int64), np.zeros((0, 3, 3))
    return parent, weights.astype(np.float64)


def proxy_on_stage(stage: Usd.Stage, proxy: ProxyMesh, offsets: dict):
    """(global ids (t,), corner points (t, 3, 3), corner st (t, 3, 2), mean radiance (t, 3) or None) of
    a proxy's triangles on the composed stage's numbering; None without a source mesh or st.

    A mesh that the materials stage refined after the radiance stage (RelightRefinedMeshAPI) has
    other triangles than its proxy: each refined triangle takes its own corners and looks the atlas
    up in its parent's cell, corner st = Σ_j w_j st_parent,j (its lineage's weights).
    """
    if proxy.source not in offsets or proxy.st is None:
        return None
    source = stage.GetPrimAtPath(proxy.source)
    lineage = refinement_lineage(source)
    if lineage is None:
        ids = offsets[proxy.source] + np.arange(len(proxy.triangles))
        return ids, proxy.points[proxy.triangles], proxy.st, proxy.radiance
    parent, weights = lineage
    data = _read_mesh(source, [])
    if data is None or len(data.triangles) != len(parent) or \
            (parent.size and (parent.min() < 0 or parent.max() >= len(proxy.triangles))):
        logger.warning("%s: its refinement lineage does not match the radiance proxy (%d triangles): not looked up",
                       proxy.source, len(proxy.triangles))
        return None
    corner_st = np.einsum("tcj,tjk->tck", weights, proxy.st[parent].astype(np.float64)).astype(np.float32)
    radiance = None if proxy.radiance is None else proxy.radiance[parent]
    return offsets[proxy.source] + np.arange(len(parent)), data.points_world[data.triangles], corner_st, radiance


def proxy_triangles(stage, probe_path, triangles=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(global ids (t,), corner points (t, 3, 3) world, corner st (t, 3, 2)) of the probe's proxy
    triangles on the composed stage's numbering (:func:`proxy_on_stage`), in proxy order; only the
    global ids in ``triangles`` if given. A proxy without a source mesh or st is skipped (warning).
    ValueError where none of the requested triangles has a proxy."""
    stage = as_stage(stage)
    offsets = mesh_offsets(stage)
    ids, corners, st = [], [], []
    for proxy in proxy_meshes(stage, str(probe_path)):
        mapped = proxy_on_stage(stage, proxy, offsets)
        if mapped is None:
            logger.warning("%s: proxy of %s without a source mesh or st: skipped", probe_path, proxy.source)
            continue
        global_ids, proxy_corners, corner_st, _ = mapped
        keep = np.ones(len(global_ids), dtype=bool) if triangles is None else np.isin(global_ids, triangles)
        if keep.any():
            ids.append(global_ids[keep])
            corners.append(proxy_corners[keep])
            st.append(corner_st[keep])
    if not ids:
        raise ValueError(f"{probe_path}: none of the requested triangles has a radiance proxy")
    return np.concatenate(ids), np.concatenate(corners), np.concatenate(st)


def filled_atlas_radiance(probe: Usd.Prim) -> np.ndarray:
    """(h, w, 3) float32 the probe's atlas as renderers read it: the measured radiance, and the
    radiance stage's estimate where the texel is unknown (backprojection.fill_unknown; an atlas
    without it: 0 where A says unknown)."""
    from usdrelight.radiance.backprojection import atlas_values
    from usdrelight.io.exr import read_exr

    return np.ascontiguousarray(atlas_values(read_exr(probe_asset(probe, tokens.RADIANCE_ATLAS)).channels,
                                             filled=True)[0], dtype=np.float32)


def radiance_atlas(stage, probe_path) -> RadianceAtlas:
    """The probe's atlas with every capture triangle's corner st (NaN for triangles without a proxy);
    refined meshes are looked up through their lineage (:func:`proxy_on_stage`)."""
    from usdrelight.radiance.backprojection import atlas_values
    from usdrelight.reflectance.radiance_field import Atlas
    from usdrelight.io.exr import read_exr

    stage = as_stage(stage)
    prim = probe_prim(stage, str(probe_path))
    offsets = mesh_offsets(stage)
    corner_st = np.full((offsets[""], 3, 2), np.nan)
    triangle_radiance = np.full((offsets[""], 3), np.nan)
    for proxy in proxy_meshes(stage, str(probe_path)):
        mapped = proxy_on_stage(stage, proxy, offsets)
        if mapped is None:
            continue
        ids, _, st, radiance = mapped
        corner_st[ids] = st
        if radiance is not None:
            triangle_radiance[ids] = radiance
    image = read_exr(probe_asset(prim, tokens.RADIANCE_ATLAS))
    radiance, valid = atlas_values(image.channels, filled=True)
    known = atlas_values(image.channels, filled=False)[1]
    source = image.channels["source"].astype(np.uint8) if image.has("source") else known.astype(np.uint8)
    atlas = Atlas(radiance, valid, corner_st)
    return RadianceAtlas(atlas, source, triangle_radiance, atlas.triangle_values(triangle_radiance))


def seen_distant_radiance(stage, probe_path):
    """``radiance_field.DistantRadiance``: the probe's lat-long radiance where its position map says
    ``distant`` and the map is valid (else 0), in the stage's axes."""
    from usdrelight.reflectance.radiance_field import DistantRadiance
    from usdrelight.io.exr import read_exr

    stage = as_stage(stage)
    prim = probe_prim(stage, str(probe_path))
    latlong = read_exr(probe_asset(prim, tokens.RADIANCE_LATLONG))
    position = read_exr(probe_asset(prim, tokens.RADIANCE_POSITION_MAP))
    mask = position.channels["distant"] > 0.5
    if latlong.has("A"):
        mask &= latlong.channels["A"] > 0.5
    rgb = np.where(mask[..., None], latlong.rgb(), 0.0).astype(np.float32)
    return DistantRadiance(rgb, mask, str(UsdGeom.GetStageUpAxis(stage)))


def probe_latlong(stage, probe_path) -> np.ndarray:
    """(H, 2H, 3) float32 the probe's whole corrected lat-long from its sphere centre (near and
    distant scene; stage axes, the probe's convention), the directions it did not see (behind the
    sphere, A = 0) filled with the nearest seen radiance (radiance_field.filled_distant_map at the
    map's own width)."""
    from usdrelight.reflectance.radiance_field import DistantRadiance, filled_distant_map
    from usdrelight.io.exr import read_exr

    stage = as_stage(stage)
    latlong = read_exr(probe_asset(probe_prim(stage, str(probe_path)), tokens.RADIANCE_LATLONG))
    rgb = np.nan_to_num(latlong.rgb().astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    valid = latlong.channels["A"] > 0.5 if latlong.has("A") else np.ones(rgb.shape[:2], dtype=bool)
    valid &= np.all(np.isfinite(latlong.rgb()), axis=-1)
    if valid.all() or not valid.any():
        return np.clip(rgb, 0.0, None)
    filled = filled_distant_map(DistantRadiance(np.where(valid[..., None], rgb, 0.0), valid,
                                                str(UsdGeom.GetStageUpAxis(stage))), width=rgb.shape[1])[0]
    return np.clip(np.asarray(filled, dtype=np.float32), 0.0, None)


def distant_radiance_map(stage, probe_path, *, fill_unseen: bool = False) -> np.ndarray:
    """(H, 2H, 3) float32 the probe's lat-long distant radiance (stage axes, the probe's convention):
    0 where the sphere did not see the distant scene, or, with ``fill_unseen``, the nearest seen
    radiance there (radiance_field.filled_distant_map)."""
    distant = seen_distant_radiance(as_stage(stage), probe_path)
    rgb = distant.radiance
    if fill_unseen and distant.valid.any():
        from usdrelight.reflectance.radiance_field import filled_distant_map

        rgb = filled_distant_map(distant, width=rgb.shape[1])[0]
    return np.asarray(rgb, dtype=np.float32)

