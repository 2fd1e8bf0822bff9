"""The materials stage's render-compare iterations (paper section 5.2.1): ρ ← E ρ̂, E = ΣI / ΣÎ.

Each iteration renders the input views with Mitsuba through the USD bridge (the estimated
surfaces diffuse, everything else an emitter of its back-projected radiance), compares them with
the photographs per patch and rescales the albedos; it stops on convergence, at the iteration
limit, or when the error grows (:func:`iteration_decision`). Also the error images and the
convergence plots of paper Fig. 9b/c.
"""

from __future__ import annotations

import numpy as np
from pxr import Sdf

from usdrelight.reflectance.coherence import coherent_albedo
from usdrelight.reflectance.patches import Patches
from usdrelight.scene.scene_mesh import SceneMesh
from usdrelight.optics.image_sampling import resample_image
from usdrelight.stages.context import StageContext
from usdrelight.usd import radiance_variants, tokens
from usdrelight.stages.materials.authoring import MATERIALS_SCOPE, identifier
from usdrelight.stages.materials.clusters import estimated_triangles
from usdrelight.stages.materials.topology_refinement import Lineage


#: A rendered iteration whose error (max over clusters of |E - 1|) exceeds the best one so far by
#: this factor is diverging (E oscillates, or the renders are too noisy for the update).
DIVERGENCE_FACTOR = 1.5  # a judgement, not tuned; not checked across the family


def iteration_decision(score: float, best_score: float, tolerance: float) -> str:
    """What the refinement does after measuring an iterate's error ``score`` (section 5.2.1):

    ``"diverged"`` when it exceeds DIVERGENCE_FACTOR times the best error so far (stop, keep the
    best iterate), ``"converged"`` when it is below ``tolerance`` (stop after this update), else
    ``"continue"``. A NaN score (no triangle could be compared) counts as diverged.
    """
    if not np.isfinite(score) or score > best_score * DIVERGENCE_FACTOR:
        return "diverged"
    if score < tolerance:
        return "converged"
    return "continue"


def iterate(context: StageContext, scene: SceneMesh, observations, assignment, albedo, clusters, weights_of, history,
             lineage: Lineage, measured: dict, patches: Patches):
    """ρ ← E ρ̂ per triangle with E = mean(I_i) / mean(Î_i), Î_i rendered with Mitsuba with the
    albedos ρ̂ (:func:`rendered_albedo`: each triangle's estimate, drawn towards its cluster's
    coherent value as far as its light was guessed; ``measured`` {cluster: (n,) share}, patterned
    clusters absent: their triangles differ by design). The estimation units are ``patches``
    (assignment, albedo, ratio and the clusters' members per patch; a patch's triangles render with
    its albedo and E compares its pixels together).

    Estimated triangles render as diffuse surfaces with their current albedo (those of an estimated
    cluster that no view estimated with the cluster's coherent value); every other triangle
    is a 'black emitter' with its back-projected radiance (section 5.2.1), and the probe's distant
    radiance is the environment. Stops when the clusters' E are all within ``tolerance`` of 1, at
    the iteration limit, or when the error grows (:func:`iteration_decision`): then the best
    iterate is kept -- its per-triangle albedo, its coherent values (``history`` is cut after it),
    its error figures -- and ``stop["reason"]`` says so.
    returns albedo, history, stop {"reason", "status", ...}, errors {view: median error}, previews
    """
    from usdrelight.render import bridge

    parameters = context.parameters
    estimated = assignment >= 0
    estimated_surface = estimated_triangles(context.capture, scene)
    neutral = np.flatnonzero(~estimated_surface)
    iterations = int(parameters["iterations"])
    best = {"albedo": albedo.copy(), "score": np.inf, "index": 0, "errors": {}, "renders": {}}
    stop = {"status": "limit", "reason": f"stopped at the iteration limit ({iterations})"}
    errors: dict = {}
    last_renders: dict = {}
    for iteration in context.track(range(iterations), "rendered iterations"):
        shown = np.clip(rendered_albedo(albedo, clusters, {name: values[-1] for name, values in history.items()},
                                        measured), 0.0, 1.0)
        ratio = np.full((patches.count, 3), np.nan)
        errors, last_renders = {}, {}
        for index, observation in enumerate(observations):
            triangles = np.flatnonzero(assignment == index)
            if not triangles.size:
                continue
            context.progress(f"iteration {iteration + 1}: rendering {observation.view.path}")
            # what the view shows lit by light its probe never captured, and estimated triangles no
            # view estimated (an unobserved cluster), render as measured: emitters of their radiance
            filled = lineage.filled(patches.expand(shown), scene.areas)
            # a triangle of an estimated cluster that no view estimated (outside every frame: most of
            # a scan's) renders with its cluster's coherent value, as the relight stage renders it;
            # as an emitter of its back-projected radiance it lit the estimated ones differently
            # from its modelled triangle, whose framed part carried it
            for name, members in clusters.items():
                if name in history and np.all(np.isfinite(history[name][-1])):
                    triangles_of_cluster = patches.triangles_of(members)
                    missing = triangles_of_cluster[~np.all(np.isfinite(filled[triangles_of_cluster]), axis=1)]
                    filled[missing] = np.clip(history[name][-1], 0.0, 1.0)
            unestimated = np.flatnonzero(estimated_surface & ~np.all(np.isfinite(filled), axis=1))
            emitters = np.union1d(np.union1d(neutral, patches.triangles_of(observation.unexplained)), unestimated)
            rendered, ids, photo, photo_usable = _render_view(context, scene, observation, filled, emitters, bridge)
            ids = np.where(ids >= 0, patches.of_triangle[np.maximum(ids, 0)], -1)  # pixels -> patches
            ratio_view, error = _compare(photo, rendered, ids, triangles, patches.count, photo_usable)
            last_renders[observation.view.path] = (rendered, ids, photo, triangles, photo_usable)
            ratio[triangles] = ratio_view[triangles]
            errors[observation.view.path] = error
        cluster_e = {name: _weighted(ratio[t], weights_of[name][: len(t)]) for name, t in clusters.items()
                     if name in history}
        score = max((float(np.nanmax(np.abs(e - 1.0))) for e in cluster_e.values()), default=0.0)
        decision = iteration_decision(score, best["score"], float(parameters["tolerance"]))
        if decision == "diverged":
            context.logger.warning("materials: rendered iteration %d diverged (max |E - 1| = %.3f, best %.3f at "
                                   "iterate %d): keeping the best iterate -- more render_spp or fewer iterations",
                                   iteration + 1, score, best["score"], best["index"])
            stop = {"status": "diverged", "iteration": iteration + 1, "score": score, "best_score": best["score"],
                    "best_iterate": best["index"],
                    "reason": f"stopped because the error diverged at iteration {iteration + 1} (max |E - 1| = "
                              f"{score:.3f} > {DIVERGENCE_FACTOR} x {best['score']:.3f}), kept iterate {best['index']}"}
            albedo, errors, last_renders = best["albedo"], best["errors"], best["renders"]
            for name in history:
                del history[name][best["index"] + 1:]
            break
        if score < best["score"]:
            best = {"albedo": albedo.copy(), "score": score, "index": iteration, "errors": errors,
                    "renders": last_renders}
        # E compares the photo with the render of ρ̂, so E ρ̂ is the albedo that matches it
        compared = np.isfinite(ratio) & estimated[:, None]
        albedo = np.clip(np.where(compared, shown * np.where(compared, ratio, 1.0), albedo), 0.0, 1.0)
        for name, triangles in clusters.items():
            if name in history:
                usable = triangles[np.all(np.isfinite(albedo[triangles]), axis=1)]
                value, _ = coherent_albedo(albedo[usable], weights_of[name][np.isin(triangles, usable)])
                history[name].append(value)
        context.progress(f"iteration {iteration + 1}: max |E - 1| over clusters = {score:.4f}")
        if decision == "converged":
            stop = {"status": "converged", "iteration": iteration + 1, "score": score,
                    "reason": f"converged (max |E - 1| = {score:.4f} < tolerance {float(parameters['tolerance'])})"}
            break
    previews = _error_images(context, last_renders) if parameters["preview"] else []
    return albedo, history, stop, errors, previews


def rendered_albedo(albedo: np.ndarray, clusters: dict, coherent: dict, measured: dict) -> np.ndarray:
    """(T, 3) albedos the rendered iterations show: ρ̂_t = s_t ρ_t + (1 − s_t) ρ_c for the triangles
    of an unpatterned cluster c (s_t = ``measured[c]``, :func:`usdrelight.reflectance.coherence.measured_light_share`), ρ_t elsewhere.

    Why (not in the paper, which renders each triangle's own estimate): a triangle whose light was
    mostly guessed has a wrong estimate, and in the renders of *other* views it lights the surfaces
    beside it with that error. Its cluster's coherent value is the better guess of its albedo there."""
    shown = albedo.copy()
    for name, share in measured.items():
        triangles = clusters[name]
        value = coherent.get(name)
        if value is None or not np.all(np.isfinite(value)):
            continue
        own = np.all(np.isfinite(albedo[triangles]), axis=1)
        blend = share[:, None] * albedo[triangles] + (1.0 - share[:, None]) * np.asarray(value)[None]
        shown[triangles[own]] = blend[own]
    return shown


def _error_images(context: StageContext, renders: dict) -> list:
    """|I_i − Î_i| / I_i per view on the estimated surfaces (false colour, 0-10 %), per triangle:
    per pixel both images are path-traced noise (the photo too), which would hide the estimate's error."""
    from usdrelight.io import preview

    paths = []
    for view_path, (rendered, ids, photo, triangles, usable) in renders.items():
        mask = np.isin(ids, triangles) & usable
        count = max(int(ids.max()) + 1, 1)
        flat = np.where(mask, ids, 0).ravel()
        photo_sum = np.bincount(flat, (photo.sum(axis=-1) * mask).ravel(), count)
        render_sum = np.bincount(flat, (rendered.sum(axis=-1) * mask).ravel(), count)
        per_triangle = np.abs(render_sum - photo_sum) / np.maximum(photo_sum, 1e-6)
        relative = per_triangle[flat].reshape(ids.shape)
        path, asset_path = context.asset(f"error_{Sdf.Path(view_path).name}.png")
        preview.write_false_color_png(path, np.where(mask, relative, 0.0), vmin=0.0, vmax=0.1, mask=mask)
        context.stage.GetPrimAtPath(view_path).CreateAttribute(
            tokens.ESTIMATE_ERROR_IMAGE, Sdf.ValueTypeNames.Asset, custom=False).Set(Sdf.AssetPath(asset_path))
        paths.append(context.asset_dir / path.name)
    return paths


def _weighted(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    finite = np.all(np.isfinite(values), axis=1)
    if not finite.any():
        return np.full(3, np.nan)
    return (weights[finite, None] * values[finite]).sum(axis=0) / weights[finite].sum()


def _render_view(context: StageContext, scene: SceneMesh, observation, albedo, neutral, bridge):
    """(rendered (h, w, 3), triangle ids (h, w), photo at the same resolution (h, w, 3), usable (h, w) bool:
    the photo's pixels that measure radiance -- not saturated, invalid or black)."""
    view = observation.view
    width, height = view.image_size
    scale = float(context.parameters["render_scale"])
    render_width, render_height = max(8, int(round(width * scale))), max(8, int(round(height * scale)))
    per_mesh = {}
    for mesh_index, mesh_path in enumerate(scene.mesh_paths):
        ids = np.arange(scene.mesh_offsets[mesh_index], scene.mesh_offsets[mesh_index + 1])
        if np.isin(ids, neutral).all():
            continue  # neutral meshes render as emitters
        per_mesh[mesh_path] = np.where(np.isfinite(albedo[ids]), albedo[ids], 0.5)  # unestimated: grey
    spp = int(context.parameters["render_spp"])
    distant = observation.field.distant
    # the unseen sky as eq. 2 reads it: fitted (materials._fit_unseen_skies) or the nearest seen
    environment = None if distant is None or distant.unseen is None else \
        np.where(distant.valid[..., None], distant.radiance, distant.unseen).astype(np.float32)
    scene_dict = bridge.build_scene(context.stage, camera=view.path, width=render_width, height=render_height,
                                    spp=spp, lights=observation.probe.path, albedo=per_mesh,
                                    emitter_triangles=neutral, fill_unseen_sky=True, environment=environment)
    if environment is not None and distant.source_direction is not None:
        scene_dict["unseen_sky_source"] = bridge.directional_light(distant.source_direction, distant.source_irradiance)
    rendered = bridge.render(scene_dict, spp, int(context.parameters["seed"]))
    ids = bridge.render_triangle_ids(scene_dict)
    photo = observation.field.view.radiance
    usable = observation.usable
    if (render_width, render_height) != (width, height):
        photo = resample_image(photo, render_width, render_height)
        # a resampled pixel is usable only if every source pixel it blends is
        usable = resample_image(usable[..., None].astype(np.float32), render_width, render_height)[..., 0] > 0.999
    return rendered, ids, photo, usable


def _compare(photo, rendered, ids, triangles, triangle_count, usable=None):
    """E per triangle (T, 3) = mean photo / mean render over its pixels (the ``usable`` ones: a
    saturated or black photo pixel measures nothing); and the median relative error."""
    flat_ids = ids.ravel()
    mask = np.isin(flat_ids, triangles)
    if usable is not None:
        mask &= usable.ravel()
    pixel_ids = flat_ids[mask]
    count = np.bincount(pixel_ids, minlength=triangle_count)
    ratio = np.full((triangle_count, 3), np.nan)
    photo_flat, render_flat = photo.reshape(-1, 3)[mask], rendered.reshape(-1, 3)[mask]
    for channel in range(3):
        photo_sum = np.bincount(pixel_ids, photo_flat[:, channel], triangle_count)
        render_sum = np.bincount(pixel_ids, render_flat[:, channel], triangle_count)
        with np.errstate(invalid="ignore", divide="ignore"):
            ratio[:, channel] = np.where((count > 0) & (render_sum > 0), photo_sum / render_sum, np.nan)
    # per triangle (path-tracing noise averages out over its pixels): |ΣI - ΣÎ| / ΣI, median
    photo_total = np.bincount(pixel_ids, photo_flat.sum(axis=1), triangle_count)
    render_total = np.bincount(pixel_ids, render_flat.sum(axis=1), triangle_count)
    seen = (count >= 8) & (photo_total > 0)
    error = float(np.median(np.abs(render_total[seen] - photo_total[seen]) / photo_total[seen])) if seen.any() else float("nan")
    return ratio, error


def convergence_plots(context: StageContext, history: dict) -> list:
    """One PNG per cluster: R, G, B of the coherent estimate against the iteration (paper Fig. 9b/c)."""
    from usdrelight.io import draw, ldr

    paths = []
    for name, values in history.items():
        values = np.asarray(values, dtype=np.float64)
        width, height, margin = 320, 200, 20
        canvas = np.full((height, width, 3), 255, dtype=np.uint8)
        draw.draw_polyline(canvas, np.array([[margin, margin], [margin, height - margin], [width - margin, height - margin]]),
                           (0, 0, 0))
        steps = max(len(values) - 1, 1)
        for level in (0.25, 0.5, 0.75, 1.0):
            y = height - margin - level * (height - 2 * margin)
            draw.draw_polyline(canvas, np.array([[margin, y], [width - margin, y]]), (220, 220, 220))
        for channel, color in enumerate(((220, 30, 30), (30, 160, 30), (30, 60, 220))):
            xs = margin + np.arange(len(values)) / steps * (width - 2 * margin)
            ys = height - margin - np.clip(values[:, channel], 0, 1) * (height - 2 * margin)
            points = np.stack([xs, ys], axis=1)
            draw.draw_polyline(canvas, points, color)
            draw.draw_markers(canvas, points, color, size=3, shape="square")
        path, asset_path = context.asset(f"convergence_{identifier(name)}.png")
        ldr.write_png(path, canvas)
        material = context.stage.GetPrimAtPath(
            radiance_variants.variant_prim(context.stage).GetPath().AppendChild(MATERIALS_SCOPE).AppendChild(identifier(name)))
        if material:
            material.CreateAttribute(tokens.ESTIMATE_CONVERGENCE_PLOT, Sdf.ValueTypeNames.Asset, custom=False).Set(
                Sdf.AssetPath(asset_path))
        paths.append(context.asset_dir / path.name)
    return paths
