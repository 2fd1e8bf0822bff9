"""The materials stage's refinement of the estimated meshes (paper section 5.1), authored over their topology.

:func:`refine_estimated_meshes` splits each estimated mesh with reflectance/refinement.py from the
pixels of its best view and authors the result (usd/refined_mesh.py); :class:`Lineage` maps the
refined triangles back to the capture's own (the numbering of the radiance stage's proxies).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pxr import Usd, UsdGeom

from usdrelight.io.color import REC709_LUMINANCE
from usdrelight.scene.raycast import RayCaster
from usdrelight.reflectance.refinement import SPLIT_SAMPLE_FACTOR, Refinement, pixel_noise_variance, refine
from usdrelight.scene.scene_mesh import SceneMesh
from usdrelight.stages.context import StageContext, StageReport
from usdrelight.usd import refined_mesh, tokens
from usdrelight.stages.materials.observation import black_triangles, pixel_hits


#: Most refinement levels accepted (each level can cut a triangle into 4).
MAX_REFINE_DEPTH = 8  # a bound on the parameter, not tuned
#: A refined mesh read back must match the refinement to this fraction of the scene's size (the
#: points are authored as float32).
READ_BACK_TOLERANCE = 1e-5  # float32 rounding, not tuned


@dataclass
class Lineage:
    """Where each triangle of the scene the stage computes on comes from in the capture's own
    triangulation (``source``: the numbering of the radiance stage's proxies)."""

    source: SceneMesh
    parent: np.ndarray  # (T,) int64 source triangle of each triangle
    corner_barycentric: np.ndarray  # (T, 3, 3) weights of the source triangle's corners at each corner
    refined: bool = False

    @classmethod
    def identity(cls, source: SceneMesh) -> Lineage:
        count = source.triangle_count
        return cls(source, np.arange(count, dtype=np.int64), np.broadcast_to(np.eye(3), (count, 3, 3)))

    def corners(self, values: np.ndarray) -> np.ndarray:
        """Per-corner data of the source triangles (T0, 3, k) -> of the triangles (T, 3, k)."""
        values = np.asarray(values)[self.parent]
        finite = np.isfinite(values).all(axis=(1, 2))  # NaN corners (no proxy) stay NaN
        lifted = np.full_like(values, np.nan)
        lifted[finite] = np.einsum("tck,tkd->tcd", self.corner_barycentric[finite], values[finite])
        return lifted

    def filled(self, values: np.ndarray, areas: np.ndarray) -> np.ndarray:
        """(T, k) ``values`` with each non-finite row of a refined triangle replaced by the
        area-weighted mean (``areas`` (T,)) of the finite rows of the other triangles of its source
        triangle (NaN where none has one)."""
        own = np.all(np.isfinite(values), axis=1)
        if not self.refined or own.all():
            return values
        count = self.source.triangle_count
        weight = np.bincount(self.parent[own], areas[own], count)
        total = np.stack([np.bincount(self.parent[own], areas[own] * values[own, c], count)
                          for c in range(values.shape[1])], axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.where(weight[:, None] > 0, total / np.maximum(weight, 1e-300)[:, None], np.nan)
        filled = values.copy()
        filled[~own] = mean[self.parent[~own]]
        return filled

    def check(self, scene: SceneMesh) -> SceneMesh:
        """``scene`` (read back from the composed stage) if it is the refined scene, triangle by
        triangle; else an internal error (the numbering the later stages see would differ)."""
        expected = np.einsum("tck,tkd->tcd", self.corner_barycentric, self.source.triangle_vertices[self.parent])
        if scene.triangle_count != len(self.parent) or scene.mesh_paths != self.source.mesh_paths or not np.allclose(
                scene.triangle_vertices, expected, rtol=0.0, atol=READ_BACK_TOLERANCE * max(self.source.scale, 1.0)):
            raise RuntimeError("materials: the refined meshes read back from the stage differ from the refinement")
        return scene


def refine_estimated_meshes(context: StageContext, scene: SceneMesh, caster: RayCaster, estimated: np.ndarray, pairs, photos,
            report: StageReport) -> Lineage:
    """Refine the estimated meshes (paper 5.1: "further triangulated based on a variance and area
    constraint") and author the refined topology over theirs in this stage's layer.

    Each source triangle is refined with the pixels of the input view that shows it with the most
    usable pixels (the view it is estimated from, unless a child is better seen elsewhere), their
    luminance as the radiance statistic and the photo's pixel noise removed from its variance
    (reflectance/refinement.py). Meshes that need no split keep their authored topology.
    returns the lineage of the triangles (identity when nothing was refined)
    """
    parameters = context.parameters
    lineage = Lineage.identity(scene)
    depth = int(parameters["refine_max_depth"])
    units = float(context.capture.meters_per_unit)
    max_area = float(parameters["refine_max_area"]) / units**2 if parameters["refine_max_area"] else np.inf
    max_variation = float(parameters["refine_variance"]) or np.inf
    min_pixels = int(parameters["refine_min_pixels"])
    if depth == 0 or (max_area == np.inf and max_variation == np.inf):
        return lineage

    # ---- samples: per estimated triangle, the pixels of its best view --------------------------
    views = []
    for _, view in pairs:
        image, radiance = photos[view.path]
        hits = pixel_hits(caster, view)
        valid = hits.hit & image.valid.ravel()
        luminance = radiance.reshape(-1, 3).astype(np.float64) @ REC709_LUMINANCE
        black = black_triangles(radiance.reshape(-1, 3)[valid], hits.triangle[valid], scene.triangle_count,
                                radiance[image.valid])
        valid &= ~black[np.where(hits.hit, hits.triangle, 0)]
        label = np.where(valid, hits.triangle, -1)
        noise = pixel_noise_variance(luminance.reshape(image.valid.shape), label.reshape(image.valid.shape)).ravel()
        views.append((label, hits.barycentric, luminance, noise))
    counts = np.stack([np.bincount(label[label >= 0], minlength=scene.triangle_count) for label, *_ in views])
    best = np.argmax(counts, axis=0)
    chosen = [(label >= 0) & estimated[np.maximum(label, 0)] & (best[np.maximum(label, 0)] == index)
              for index, (label, *_) in enumerate(views)]
    sample_triangle = np.concatenate([label[keep] for keep, (label, *_) in zip(chosen, views)])
    sample_barycentric = np.concatenate([bary[keep] for keep, (_, bary, _, _) in zip(chosen, views)])
    sample_value = np.concatenate([value[keep] for keep, (_, _, value, _) in zip(chosen, views)])
    sample_noise = np.concatenate([noise[keep] for keep, (*_, noise) in zip(chosen, views)])

    # ---- refine and author, mesh by mesh ------------------------------------------------------
    parents, barycentrics, summary = [], [], {}
    for index, mesh in enumerate(context.capture.meshes):
        start, end = scene.mesh_offsets[index], scene.mesh_offsets[index + 1]
        refinement = None
        if mesh.role == tokens.ROLE_ESTIMATE:
            here = (sample_triangle >= start) & (sample_triangle < end)
            refinement = refine(mesh.points_world, mesh.triangles, max_area=max_area, max_variation=max_variation,
                                sample_triangle=sample_triangle[here] - start,
                                sample_barycentric=sample_barycentric[here], sample_value=sample_value[here],
                                sample_noise=sample_noise[here], min_samples=min_pixels, max_depth=depth)
            prim = context.stage.GetPrimAtPath(mesh.path)
            if refinement.levels and _animated(prim):
                context.logger.warning("materials: %s has time-sampled points or topology: not refined", mesh.path)
                refinement = None
        if refinement is None or not refinement.levels:
            parents.append(np.arange(start, end, dtype=np.int64))
            barycentrics.append(lineage.corner_barycentric[start:end])
            continue
        refined_mesh.author_refined_mesh(context.stage.GetPrimAtPath(mesh.path), mesh, refinement)
        parents.append(start + refinement.parent)
        barycentrics.append(refinement.corner_barycentric)
        summary[mesh.path] = _refinement_summary(refinement, max_area, max_variation, min_pixels, depth)
        figures = summary[mesh.path]
        report.lines.append(
            f"{mesh.path}: refined {end - start} -> {refinement.face_count} triangles in {refinement.levels} level(s) "
            f"(area <= {parameters['refine_max_area']} m², radiance variation <= {parameters['refine_variance']}); "
            f"{figures['unresolved_footprint']} still vary more with fewer than "
            f"{SPLIT_SAMPLE_FACTOR * min_pixels} pixels (the photo's footprint), "
            f"{figures['unresolved_depth']} at the depth limit")
    report.figures["refinement"] = summary
    if not summary:
        report.lines.append("refinement: every estimated triangle already meets the area and variance bounds")
        return lineage
    return Lineage(scene, np.concatenate(parents), np.concatenate(barycentrics), refined=True)


def _refinement_summary(refinement: Refinement, max_area: float, max_variation: float, min_pixels: int,
                        depth: int) -> dict:
    """Triangle counts, and the triangles that still break a bound: below the photo's pixel
    footprint (too few pixels to split by variance) or at the depth limit."""
    varies = np.isfinite(refinement.variation) & (refinement.variation > max_variation)
    measurable = refinement.sample_count >= SPLIT_SAMPLE_FACTOR * min_pixels
    return {"triangles_before": int(refinement.parent.max()) + 1 if refinement.face_count else 0,
            "triangles_after": refinement.face_count, "levels": refinement.levels,
            "unresolved_footprint": int(np.sum(varies & ~measurable)),
            "unresolved_depth": int(np.sum((varies & measurable) | (refinement.areas() > max_area)))}


def _animated(prim: Usd.Prim) -> bool:
    mesh = UsdGeom.Mesh(prim)
    return any(attribute.GetNumTimeSamples() > 0 for attribute in
               (mesh.GetPointsAttr(), mesh.GetFaceVertexCountsAttr(), mesh.GetFaceVertexIndicesAttr()))
