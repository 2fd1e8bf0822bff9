"""The units of the materials stage (paper section 5.1): the estimated triangles of the capture,
their material clusters, the estimation patches (reflectance/patches.py), and why a cluster has
no estimate (:func:`cluster_status`).
"""

from __future__ import annotations

import numpy as np
from pxr import Sdf

from usdrelight.reflectance.patches import Patches, estimation_patches, pixel_footprint_areas
from usdrelight.scene.scene_mesh import SceneMesh
from usdrelight.usd import tokens


def estimated_triangles(capture, scene: SceneMesh) -> np.ndarray:
    """(T,) bool per triangle of ``scene``: its mesh has ``relight:role = "estimate"``."""
    estimated = np.zeros(scene.triangle_count, dtype=bool)
    for index, mesh in enumerate(capture.meshes):
        if mesh.role == tokens.ROLE_ESTIMATE:
            estimated[scene.mesh_offsets[index]:scene.mesh_offsets[index + 1]] = True
    return estimated


def material_clusters(capture, scene: SceneMesh, estimated: np.ndarray) -> dict[str, np.ndarray]:
    """{cluster: (n,) triangle ids}: the estimated meshes' triangles by ``relight:materialCluster``
    (the mesh's name where it has none), in stage order."""
    clusters: dict[str, list[np.ndarray]] = {}
    for index, mesh in enumerate(capture.meshes):
        if mesh.role != tokens.ROLE_ESTIMATE:
            continue
        name = mesh.material_cluster or Sdf.Path(mesh.path).name
        clusters.setdefault(name, []).append(np.arange(scene.mesh_offsets[index], scene.mesh_offsets[index + 1]))
    return {name: np.concatenate(parts) for name, parts in clusters.items()}


def estimation_units(capture, scene: SceneMesh, clusters: dict, views, min_pixels: int) -> Patches:
    """The estimation units (usdrelight/reflectance/patches.py): every estimated triangle its own patch
    unless the finest view can expect fewer than ``min_pixels`` pixels of it; neutral triangles
    stay single."""
    group = np.full(scene.triangle_count, -1, dtype=np.int64)
    for index, members in enumerate(clusters.values()):
        group[members] = index
    cameras = [(view.camera.intrinsics(*view.image_size), view.camera.camera_rotation, view.camera.camera_center)
               for view in {view.path: view for view in views}.values()]
    return estimation_patches(scene, group, pixel_footprint_areas(scene, cameras), min_pixels)


#: Why a cluster is not estimated, and what to do (the report's line; the Material's status).
STATUS_REASONS = {
    tokens.ESTIMATE_STATUS_UNOBSERVED: "no input view shows it with enough usable pixels (materials.min_pixels), so "
                                       "no albedo is estimated and no diffuseColor authored -- frame it in an input "
                                       "view, or mark it relight:role = \"neutral\"",
    tokens.ESTIMATE_STATUS_UNEXPLAINED: "every view that shows it shows light its probe never captured (a sun patch "
                                        "or a lamp the sphere did not see, or less than half of its hemisphere "
                                        "known), so no albedo is estimated and no diffuseColor authored -- shoot a "
                                        "condition whose probe sees what lights it, or mark it neutral",
}


def cluster_status(clusters: dict, estimated: np.ndarray, shown: np.ndarray) -> dict:
    """{cluster: status}: ``estimated`` when some triangle of it has an estimate (``estimated`` (T,)
    bool), else ``unobserved`` when no view shows any of its triangles (``shown`` (T,) bool: some view
    has enough usable pixels of it), else ``unexplained`` (every view that shows it shows light its
    probe did not capture, :func:`usdrelight.reflectance.coherence.explained_estimates`, or too little of its light is known)."""
    status = {}
    for name, triangles in clusters.items():
        if estimated[triangles].any():
            status[name] = tokens.ESTIMATE_STATUS_ESTIMATED
        elif not shown[triangles].any():
            status[name] = tokens.ESTIMATE_STATUS_UNOBSERVED
        else:
            status[name] = tokens.ESTIMATE_STATUS_UNEXPLAINED
    return status


#: A cluster is patterned when more than this share of its estimated area is in patterned triangles:
#: a shadow edge or a sun patch makes a few triangles vary (lighting, not a pattern), and a pattern
#: at the triangles' scale leaves uniform the triangles inside one of its parts.
PATTERNED_CLUSTER_SHARE = 0.25  # tuned on the committed sample, not yet re-chosen across the family (docs/limits.md)


def patterned_share(patterned: np.ndarray, areas: np.ndarray) -> float:
    """Σ A_t [t patterned] / Σ A_t over a cluster's estimated triangles (0 without any)."""
    total = float(np.sum(areas))
    return float(np.sum(areas[patterned]) / total) if total > 0 else 0.0
