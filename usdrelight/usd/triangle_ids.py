"""The capture's global triangle numbering on a composed stage, read through USD.

Every scene mesh (a UsdGeomMesh that is neither a radiance proxy nor a virtual object) owns a run
of global triangle ids, in stage order, its faces fan-triangulated: the numbering of
``scene/scene_mesh.SceneMesh``, the radiance stage's atlas, the materials stage's estimates
and the Mitsuba bridge's triangle ids. This module says which ids a mesh owns, which are
estimated, which share an estimation patch, and reads a primvar per triangle corner.
"""

from __future__ import annotations

import logging
import os

import numpy as np
from pxr import Usd, UsdGeom

from usdrelight.usd import tokens
from usdrelight.usd.capture import _read_mesh, is_virtual, scene_prims

logger = logging.getLogger(__name__)


def as_stage(stage) -> Usd.Stage:
    """``stage`` itself, or the stage opened from a path."""
    if isinstance(stage, Usd.Stage):
        return stage
    opened = Usd.Stage.Open(os.fspath(stage))
    if opened is None:
        raise FileNotFoundError(f"cannot open USD stage {stage}")
    return opened


def is_radiance_proxy(prim: Usd.Prim) -> bool:
    return prim.HasAPI(tokens.RADIANCE_PROXY_API) or any(
        p.name == tokens.RADIANCE_SCOPE for p in prim.GetPath().GetAncestorsRange())


def is_lighting_geometry(prim: Usd.Prim) -> bool:
    """A prim of a lighting variant (under ``RelightLighting``: the NeutralRadiance emitter mesh),
    not of the captured set."""
    return prim.HasAPI(tokens.LIGHTING_ROLE_API) or any(
        p.name == tokens.LIGHTING_SCOPE for p in prim.GetPath().GetAncestorsRange())


def scene_meshes(stage: Usd.Stage) -> list[Usd.Prim]:
    """The UsdGeomMesh prims that own global triangle ids, in stage order (no radiance proxies, no
    lighting geometry, no virtual objects: the numbering is the capture's,
    :class:`~usdrelight.scene.scene_mesh.SceneMesh`)."""
    return [p for p in scene_prims(stage.GetPseudoRoot())
            if p.IsA(UsdGeom.Mesh) and not is_radiance_proxy(p) and not is_lighting_geometry(p) and not is_virtual(p)]


def estimated_triangles(stage: Usd.Stage) -> np.ndarray:
    """(n,) bool per global triangle id: its mesh has ``relight:role = "estimate"`` and its material
    cluster was estimated -- not one whose Material's ``relight:estimate:status`` says
    ``unobserved`` or ``unexplained`` (no albedo: the probes' radiance is all that is known of it).

    The others are *neutral*: under a probe's lighting they are black emitters (section 5.2.1).
    """
    offsets = mesh_offsets(stage)
    estimated = np.zeros(offsets[""], dtype=bool)
    meshes = scene_meshes(stage)
    ends = [offsets[str(p.GetPath())] for p in meshes[1:]] + [offsets[""]]
    not_estimated = {prim.GetAttribute(tokens.MATERIAL_CLUSTER).Get() for prim in Usd.PrimRange(stage.GetPseudoRoot())
                     if prim.HasAPI(tokens.MATERIAL_ESTIMATE_API) and prim.GetAttribute(tokens.ESTIMATE_STATUS)
                     and prim.GetAttribute(tokens.ESTIMATE_STATUS).Get() != tokens.ESTIMATE_STATUS_ESTIMATED}
    for prim, end in zip(meshes, ends):
        role = prim.GetAttribute(tokens.ROLE)
        if prim.HasAPI(tokens.MATERIAL_API) and role and role.Get() == tokens.ROLE_ESTIMATE:
            cluster = prim.GetAttribute(tokens.MATERIAL_CLUSTER)
            name = cluster.Get() if cluster and cluster.Get() else prim.GetName()
            if name not in not_estimated:
                estimated[offsets[str(prim.GetPath())]:end] = True
    return estimated


def estimation_patches(stage: Usd.Stage) -> np.ndarray:
    """(T,) int64 per global triangle id: a label shared by the triangles of one estimation patch
    (the materials stage's ``primvars:relight:estimatePatch``, reflectance/patches.py), the triangle's
    own id where none is authored -- only equality of labels means anything."""
    offsets = mesh_offsets(stage)
    count = offsets[""]
    label = np.arange(count, dtype=np.int64)
    for prim in scene_meshes(stage):
        primvar = UsdGeom.PrimvarsAPI(prim).GetPrimvar(tokens.ESTIMATE_PATCH_PRIMVAR.removeprefix("primvars:"))
        values = primvar.Get() if primvar else None
        if values is None or not len(values):
            continue
        data = _read_mesh(prim, [])
        if data is None:
            continue
        faces = np.asarray(data.triangle_faces)
        values = np.asarray(values, dtype=np.int64)
        if faces.size and faces.max() < len(values):
            first = offsets[str(prim.GetPath())]
            label[first:first + faces.size] = count + values[faces]  # above every triangle id
    return label


def mesh_offsets(stage: Usd.Stage) -> dict[str, int]:
    """{mesh path: global id of its first triangle} (the SceneMesh numbering)."""
    offsets, total = {}, 0
    for prim in scene_meshes(stage):
        counts = np.asarray(UsdGeom.Mesh(prim).GetFaceVertexCountsAttr().Get() or [], dtype=np.int64)
        offsets[str(prim.GetPath())] = total
        total += int(np.maximum(counts - 2, 0).sum())
    offsets[""] = total
    return offsets


def face_corner_values(mesh: UsdGeom.Mesh, corners: np.ndarray, name: str = "st", components: int = 2
                    ) -> np.ndarray | None:
    """(t, 3, components) float32 per triangle corner of a primvar, USD st by default (None without it)."""
    primvar = UsdGeom.PrimvarsAPI(mesh).GetPrimvar(name)
    if not primvar or not primvar.HasValue():
        return None
    values = np.asarray(primvar.ComputeFlattened(), dtype=np.float32).reshape(-1, components)
    interpolation = primvar.GetInterpolation()
    if interpolation == UsdGeom.Tokens.faceVarying:
        return values[corners]
    if interpolation in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying):
        indices = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(), dtype=np.int64)
        return values[indices[corners]]
    logger.warning("%s: primvars:%s has %s interpolation; texture coordinates ignored", mesh.GetPath(), name,
                   interpolation)
    return None

