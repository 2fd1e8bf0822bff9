"""A mesh's topology overridden with its refinement (paper section 5.1), carrying what is authored on it.

The materials stage splits estimated triangles where one albedo cannot explain their radiance
(reflectance/refinement.py) and authors the refined topology over the mesh, in its own layer: the
composed mesh is then the refinement, triangle for triangle, with its primvars, normals, GeomSubsets
and holes carried over, and RelightRefinedMeshAPI's lineage (usd/radiance_outputs.py reads it to
look the radiance stage's atlas up on the refined triangles).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from pxr import Sdf, Usd, UsdGeom, Vt

from usdrelight.reflectance.refinement import Refinement
from usdrelight.usd import tokens
from usdrelight.usd.capture import MeshData, triangle_corner_indices

logger = logging.getLogger(__name__)


def author_refined_mesh(prim: Usd.Prim, mesh: MeshData, refinement: Refinement) -> None:
    """Override the mesh's topology with the refinement, in the stage's edit target.

    * ``points`` = the authored points, then the new ones (each interpolates the points of its
      parent triangle: an edge midpoint); ``faceVertexCounts`` all 3; ``faceVertexIndices`` the
      refined triangles, in the mesh's ``orientation`` (so the fan triangulation of the composed
      mesh is the refinement, triangle for triangle, in the order of their parents);
    * primvars (and ``normals``, ``velocities``, ``accelerations``): constant unchanged; uniform
      expanded through the parent face (exact: indexed ones get new indices over the same values);
      vertex / varying / faceVarying interpolated with the barycentric origin (normals
      renormalised; integers, booleans and tokens take the nearest corner's value) and authored
      flattened (their indices blocked); time samples are not carried (the default value is);
    * GeomSubsets: face subsets get the refined faces of their faces; point subsets keep their
      points plus the new points between them; ``holeIndices`` likewise;
    * the lineage: RelightRefinedMeshAPI with ``primvars:relight:parentFace`` (the authored face),
      ``primvars:relight:parentTriangle`` (the source fan triangle: the radiance proxies' index)
      and ``primvars:relight:parentBarycentric`` (faceVarying: at each corner of a refined face, in
      its authored order, the weights of the source triangle's corners in the order of the radiance
      proxy's triangle -- the fan triangle re-wound right-handed, as capture.py reads it).
    """
    geom = UsdGeom.Mesh(prim)
    counts = np.asarray(geom.GetFaceVertexCountsAttr().Get(), dtype=np.int64)
    # the refinement works on right-handed triangles (capture.py re-winds left-handed meshes); the
    # authored faces, face-varying data and lineage follow the mesh's own orientation
    left_handed = geom.GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded
    # the corners (face-vertex indices) of each source triangle, as capture.py triangulates
    corners = triangle_corner_indices(geom)
    winding = [0, 2, 1] if left_handed else [0, 1, 2]  # authored corner order <-> right-handed (an involution)
    carry = _Carry(refinement, mesh.triangle_faces[refinement.parent], corners, winding, len(counts))

    points = np.asarray(geom.GetPointsAttr().Get(), dtype=np.float64)
    geom.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(refinement.interpolate_vertex(points).astype(np.float32)))
    geom.GetFaceVertexCountsAttr().Set(Vt.IntArray.FromNumpy(np.full(refinement.face_count, 3, dtype=np.int32)))
    geom.GetFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(
        np.ascontiguousarray(refinement.triangles[:, winding], dtype=np.int32).ravel()))

    for primvar in UsdGeom.PrimvarsAPI(prim).GetPrimvarsWithAuthoredValues():
        _carry_primvar(primvar, carry)
    for attribute, interpolation in ((geom.GetNormalsAttr(), geom.GetNormalsInterpolation()),
                                     (geom.GetVelocitiesAttr(), UsdGeom.Tokens.vertex),
                                     (geom.GetAccelerationsAttr(), UsdGeom.Tokens.vertex)):
        if attribute.HasAuthoredValue() and interpolation != UsdGeom.Tokens.constant:
            values = carry.values(np.asarray(attribute.Get()), interpolation, 1, attribute.GetName() == "normals")
            if values is None:
                logger.warning("materials: %s.%s does not match the topology: not carried over",
                                       prim.GetPath(), attribute.GetName())
            else:
                attribute.Set(_vt_like(attribute.Get(), values))
    holes = geom.GetHoleIndicesAttr()
    if holes.HasAuthoredValue() and len(holes.Get()):
        holes.Set(Vt.IntArray.FromNumpy(carry.faces(np.asarray(holes.Get())).astype(np.int32)))
    if geom.GetCreaseIndicesAttr().HasAuthoredValue() or geom.GetCornerIndicesAttr().HasAuthoredValue():
        logger.warning("materials: %s: subdivision creases and corners refer to the source cage's edges and "
                               "vertices: kept as authored", prim.GetPath())
    for subset in UsdGeom.Subset.GetAllGeomSubsets(geom):
        element = subset.GetElementTypeAttr().Get()
        indices = np.asarray(subset.GetIndicesAttr().Get() or [], dtype=np.int64)
        if element == UsdGeom.Tokens.face:
            subset.GetIndicesAttr().Set(Vt.IntArray.FromNumpy(carry.faces(indices).astype(np.int32)))
        elif element == UsdGeom.Tokens.point:
            subset.GetIndicesAttr().Set(Vt.IntArray.FromNumpy(carry.points(indices, len(points)).astype(np.int32)))
        else:
            logger.warning("materials: GeomSubset %s has elementType '%s': not remapped to the refined "
                                   "topology", subset.GetPath(), element)

    prim.ApplyAPI(tokens.REFINED_MESH_API)
    primvars = UsdGeom.PrimvarsAPI(prim)
    primvars.CreatePrimvar(tokens.PARENT_FACE_PRIMVAR, Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.uniform).Set(
        Vt.IntArray.FromNumpy(carry.parent_face.astype(np.int32)))
    primvars.CreatePrimvar(tokens.PARENT_TRIANGLE_PRIMVAR, Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.uniform).Set(
        Vt.IntArray.FromNumpy(refinement.parent.astype(np.int32)))
    primvars.CreatePrimvar(tokens.PARENT_BARYCENTRIC_PRIMVAR, Sdf.ValueTypeNames.Float3Array, UsdGeom.Tokens.faceVarying).Set(
        Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(refinement.corner_barycentric[:, winding], dtype=np.float32)
                                .reshape(-1, 3)))


@dataclass
class _Carry:
    """How per-face, per-point and per-corner data of a source mesh maps onto its refinement."""

    refinement: Refinement
    parent_face: np.ndarray  # (F',) int64 authored source face of each refined face
    corners: np.ndarray  # (n, 3) int64 face-vertex index of each source triangle's corners (right-handed)
    winding: list  # authored corner order of a refined face
    face_count: int  # authored source faces

    def values(self, values: np.ndarray, interpolation: str, element_size: int = 1,
               normalize: bool = False) -> np.ndarray | None:
        """Data of one interpolation on the source -> on the refinement (None: sizes do not match)."""
        refinement = self.refinement
        size = {UsdGeom.Tokens.uniform: self.face_count, UsdGeom.Tokens.vertex: refinement.input_vertex_count,
                UsdGeom.Tokens.varying: refinement.input_vertex_count,
                UsdGeom.Tokens.faceVarying: int(self.corners.max()) + 1 if self.corners.size else 0}.get(interpolation)
        if size is None or len(values) != size * element_size:
            return None
        rows = values.reshape(size, -1)
        nearest = not np.issubdtype(rows.dtype, np.floating)
        if interpolation == UsdGeom.Tokens.uniform:
            carried = rows[self.parent_face]
        elif interpolation == UsdGeom.Tokens.faceVarying:
            carried = refinement.interpolate_corners(rows[self.corners], nearest)[:, self.winding]
            carried = carried.reshape(-1, rows.shape[1])
        else:
            carried = refinement.interpolate_vertex(rows, nearest)
        carried = carried.reshape((-1,) + values.shape[1:])
        if normalize and not nearest:
            length = np.linalg.norm(carried, axis=-1, keepdims=True)
            carried = np.where(length > 0, carried / np.maximum(length, 1e-30), carried)
        return carried

    def faces(self, source_faces: np.ndarray) -> np.ndarray:
        """Refined faces of a set of source faces (sorted)."""
        return np.flatnonzero(np.isin(self.parent_face, source_faces))

    def points(self, source_points: np.ndarray, point_count: int) -> np.ndarray:
        """Refined points of a set of source points: themselves and the new points whose every
        source (non-zero weight) is in the set."""
        member = np.zeros(point_count, dtype=bool)
        member[source_points[(source_points >= 0) & (source_points < point_count)]] = True
        inside = member[self.refinement.vertex_sources] | (self.refinement.vertex_weights == 0)
        return np.flatnonzero(inside.all(axis=1))


def _carry_primvar(primvar: UsdGeom.Primvar, carry: _Carry) -> None:
    interpolation = primvar.GetInterpolation()
    if interpolation == UsdGeom.Tokens.constant:
        return
    where = f"{primvar.GetAttr().GetPath()}"
    if primvar.GetAttr().GetNumTimeSamples() > 0:
        logger.warning("materials: %s is time-sampled: its default value is carried over to the refined "
                               "topology", where)
    if interpolation == UsdGeom.Tokens.uniform and primvar.IsIndexed():
        indices = carry.values(np.asarray(primvar.GetIndices()), interpolation, primvar.GetElementSize())
        if indices is not None:
            primvar.SetIndices(Vt.IntArray.FromNumpy(np.ascontiguousarray(indices, dtype=np.int32)))
            return
    else:
        template = primvar.ComputeFlattened()
        values = carry.values(np.asarray(template), interpolation, primvar.GetElementSize(),
                              primvar.GetPrimvarName() == "normals")
        if values is not None:
            primvar.Set(_vt_like(template, values))
            if primvar.IsIndexed():
                primvar.BlockIndices()
            return
    logger.warning("materials: %s (%s) does not match the mesh's topology: not carried over", where,
                           interpolation)


def _vt_like(template, values: np.ndarray):
    """``values`` as a Vt array of the type of ``template``."""
    kind = type(template)
    if hasattr(kind, "FromNumpy") and np.asarray(template).dtype != object:
        return kind.FromNumpy(np.ascontiguousarray(values, dtype=np.asarray(template).dtype))
    return kind([v.item() if hasattr(v, "item") else v for v in values])

