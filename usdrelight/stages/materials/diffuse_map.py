"""A patterned cluster's per-texel diffuse map (paper sections 5.1 and 5.2.1: "a per pixel estimate
... stored in a diffuse map"), sampled from the views its triangles are estimated from.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from usdrelight.radiance import texel_atlas
from usdrelight.reflectance import texel_albedo
from usdrelight.reflectance.patches import Patches
from usdrelight.scene.raycast import RayCaster
from usdrelight.scene.scene_mesh import SceneMesh
from usdrelight.optics.camera import project_points
from usdrelight.optics.image_sampling import bilinear_sample
from usdrelight.stages.materials.observation import Observation


#: A texel is visible from its view when nothing lies on the segment to it before this fraction of
#: its distance (its own surface is at the end of the segment).
VISIBILITY_MARGIN = 1e-4  # numeric margin, not tuned


@dataclass
class DiffuseMap:
    """A patterned cluster's diffuse map and where its triangles are in it."""

    image: np.ndarray  # (h, w, 3) float32 albedo per texel
    triangles: np.ndarray  # (n,) int64 global ids of the cluster's triangles, in atlas order
    corner_st: np.ndarray  # (n, 3, 2) float32 USD st of their corners
    summary: dict


def patterned_diffuse_map(scene: SceneMesh, caster: RayCaster, observations: list[Observation],
                 assignment: np.ndarray, albedo: np.ndarray, triangles: np.ndarray, fallback: np.ndarray,
                 patches: Patches) -> DiffuseMap:
    """The diffuse map of one patterned cluster (section 5.2.1; usdrelight/reflectance/texel_albedo.py).

    Each triangle's cell is sized at the pixel footprint of the view it is estimated from; its
    texels look that view's photo up (bilinear) where the view sees them -- nothing in between, all
    four pixels around the texel's centre usable and on this cluster -- and become
    ρ_t · L_texel / L̄_t. ρ_t: ``albedo`` (T, 3), the triangle's estimate after the rendered
    iterations, ``fallback`` (3,) (the coherent value) where it has none; ``assignment`` (T,) per
    triangle, the views' pixel labels per patch (``patches``).
    """
    view_of = assignment[triangles]
    rho_t = albedo[triangles]
    rho_t = np.where(np.all(np.isfinite(rho_t), axis=1)[:, None], rho_t, fallback)
    # ---- cells at the footprint of each triangle's view (unassigned: the cluster's median) -----
    distance, focal = np.full(triangles.size, np.nan), np.full(triangles.size, np.nan)
    for index, observation in enumerate(observations):
        here = view_of == index
        camera = observation.view.camera
        distance[here] = np.linalg.norm(scene.centroids[triangles[here]] - camera.camera_center, axis=1)
        focal[here] = camera.intrinsics(*observation.view.image_size).pixel_focal[0]
    footprint = distance / focal
    footprint = np.where(np.isfinite(footprint), footprint,
                         np.nanmedian(footprint) if np.isfinite(footprint).any() else scene.scale * 1e-2)
    vertices = scene.triangle_vertices[triangles]
    atlas = texel_atlas.pack(texel_albedo.footprint_cell_sizes(vertices, footprint))
    texel, local, points = texel_albedo.texel_points(atlas, vertices)

    # ---- L_texel from each triangle's view ---------------------------------------------------
    radiance, measured = np.zeros((texel.size, 3)), np.zeros(texel.size, dtype=bool)
    for index, observation in enumerate(observations):
        here = np.flatnonzero(view_of[local] == index)
        if not here.size:
            continue
        view = observation.view
        camera = view.camera
        pixels, in_front = project_points(points[here], camera.intrinsics(*view.image_size), camera.camera_rotation,
                                          camera.camera_center)
        offset = points[here] - camera.camera_center
        length = np.linalg.norm(offset, axis=1)
        origins = np.broadcast_to(camera.camera_center, offset.shape)
        visible = in_front & ~caster.occluded(origins, offset / length[:, None], length * (1.0 - VISIBILITY_MARGIN))
        label = observation.pixel_unit
        # measured: all four pixels around the texel's centre usable and on this cluster
        own = np.isin(label, patches.of(triangles)) & observation.usable
        values, taps_own = bilinear_sample(observation.field.view.radiance, pixels, own)
        radiance[here] = values
        measured[here] = visible & taps_own
    image = texel_albedo.diffuse_map(atlas, texel, local, radiance, measured, rho_t)
    sampled = ~atlas.texel_mirrored.ravel()[texel]
    summary = {"size": [atlas.width, atlas.height], "texels": int(sampled.sum()),
               "measured_share": float(measured[sampled].mean()) if sampled.any() else 0.0}
    return DiffuseMap(image, triangles, atlas.corner_uvs(), summary)
