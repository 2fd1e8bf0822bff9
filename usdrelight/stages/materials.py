"""The ``materials`` stage: coherent diffuse reflectance estimation (paper section 5.1-5.3).

For every surface marked ``relight:role = "estimate"``:

1. **Illumination clusters** (5.1): each estimated triangle is assigned to the input view I_i (and
   so to the probe LP_i shot under the same light) that sees it with the most pixels; a material
   cluster's triangles seen by the same view form an illumination cluster. Triangles whose radiance
   varies strongly inside them (relative standard deviation above ``patterned_threshold``) are
   reported as *patterned*.
2. **Initial estimate** (eq. 2): ρ = π L_r / ∫ L_i cos θ dω at the triangle's centroid (eq. 2 gives
   the BRDF ρ/π: the paper's ρ_d; we store the albedo), L_r the
   triangle's mean radiance in I_i, the incoming radiance gathered over the hemisphere with Embree
   from I_i where it sees the hit point, else from the back-projected probe radiance (the radiance
   stage's atlas), else -- for rays that leave the scene -- the probe's distant radiance.
3. **Iteration** (5.2.1): ρ ← E ρ with E = mean(I_i) / mean(Î_i) per triangle, Î_i rendered with
   Mitsuba through the USD bridge (neutral geometry as textured emitters) -- when the bridge is
   available (``iterations`` > 0); see usdrelight/render/bridge.py.
4. **Coherence** (5.2.2): one albedo per material cluster, the weighted mean of its triangles with
   w_t ∝ 1/d_t (d_t: distance to the probe that lit it), optionally times 1/(1 + cv_t²) (cv_t:
   the triangle's relative radiance variation, the variance term the paper suggests); ``equal``
   weights are the baseline (tests/bench/bench_weighting.py compares them).

Bad input (section 7): pixels of an input view that are saturated, non-finite or black (below
:data:`BLACK_RELATIVE` of the view's bright pixels) are not used -- a triangle a view shows only
through such pixels is not estimated from that view, with a warning naming the view and the
cluster; a rendered iteration that makes the error grow stops the refinement (the best iterate is
kept and the report says so). Conflicting or unknown roles are rejected by the capture contract
(usdrelight/usd/capture.py) before any stage runs.

Authors one UsdShade Material per estimated cluster (UsdPreviewSurface ``diffuseColor`` = the
coherent estimate) bound to its meshes, per-face estimates as the uniform primvar
``primvars:relight:albedo``, and on each Material ``relight:materialCluster`` and the history
``relight:estimate:history`` (initial estimate first).
"""

from __future__ import annotations

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, Vt

from usdrelight.errors import InputError, StageOrderError
from usdrelight.geometry.backprojection import ViewImage
from usdrelight.geometry.radiance_field import Atlas, DistantRadiance, RadianceField, irradiance_importance
from usdrelight.geometry.raycast import RayCaster
from usdrelight.geometry.scene_mesh import SceneMesh
from usdrelight.images.exr import read_exr
from usdrelight.images.io import read_image
from usdrelight.optics.camera import pixel_rays_world
from usdrelight.optics.probe_sampling import resample_image
from usdrelight.stages.context import StageContext, StageReport
from usdrelight.usd import radiance_variants, tokens
from usdrelight.usd.capture import ProbeData, read_calibration

NAME = "materials"
LAYER = "materials.usda"
REQUIRES = ("calibrate", "radiance")
DEFAULTS = {
    "initial_albedo": "eq2",  # "eq2" (paper eq. 2) or a grey level such as 0.5
    "hemisphere_samples": 2048,  # importance samples per triangle for eq. 2
    "min_pixels": 8,  # pixels of a view a triangle needs to be estimated from it
    "patterned_threshold": 0.35,  # relative radiance std above which a triangle is "patterned"
    "weighting": "distance",  # "distance" (paper), "distance+variance" or "equal" (baseline)
    "iterations": 3,  # rendered refinement passes (section 5.2.1); 0 = initial estimate only
    "tolerance": 0.005,  # stop when max over clusters of |E - 1| is below this
    "render_spp": 64,  # Mitsuba samples per pixel of the re-rendered input views
    "render_scale": 1.0,  # re-render resolution relative to the input views
    "preview": True,  # convergence plots and error images (PNG)
    "seed": 0,
}
MATERIALS_SCOPE = "RelightMaterials"
#: Coherence weightings (section 5.2.2): the paper's 1/d, 1/d with the variance term it suggests,
#: and equal weights (the baseline of the comparison).
WEIGHTINGS = ("distance", "distance+variance", "equal")
#: A view pixel darker than this fraction of the view's 99th-percentile luminance is "black": at the
#: noise floor of any camera (a 14-bit raw file spans ~1e4 over its noise), no radiance measurement.
BLACK_RELATIVE = 1e-4
#: Rec. 709 luminance weights (the working space is linear Rec. 709).
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])


def run(context: StageContext) -> StageReport:
    report = StageReport()
    _check_parameters(context.parameters)
    capture = context.capture
    scene = SceneMesh.from_capture(capture)
    caster = RayCaster(scene)
    estimated = _estimated_triangles(capture, scene)
    if not estimated.any():
        report.lines.append("no surface has relight:role = estimate: nothing to estimate")
        return report

    pairs = [(probe, view) for probe in capture.probes if probe.usage == tokens.USAGE_ESTIMATE
             for view in capture.views if view.path == probe.input_view]
    if not pairs:
        report.lines.append("no 'estimate' probe has an input view: nothing to estimate")
        return report
    observations = [_observe(context, scene, caster, probe, view) for probe, view in pairs]
    min_pixels = int(context.parameters["min_pixels"])
    assignment = _assign(observations, estimated, min_pixels)
    clusters = _clusters(capture, scene, estimated)
    unusable = unusable_observations(observations, clusters, assignment, min_pixels)
    for entry in unusable:
        message = (f"input view {entry['view']} ({entry['image']}) shows {entry['triangles']} triangle(s) of "
                   f"cluster '{entry['cluster']}' only through unusable pixels ({entry['saturated_pixels']} "
                   f"saturated or invalid, {entry['black_pixels']} black): not estimated from this view "
                   f"({entry['elsewhere']} estimated from another view, {entry['triangles'] - entry['elsewhere']} "
                   f"left unestimated)")
        context.logger.warning("materials: %s -- check the photograph's exposure (%s) or reshoot it",
                               message, tokens.EXPOSURE)
        report.lines.append(message)
    report.figures["unusable_views"] = unusable

    # ---- initial estimate per triangle (eq. 2) --------------------------------------------------
    albedo = np.full((scene.triangle_count, 3), np.nan)
    variation = np.full(scene.triangle_count, np.nan)
    distance = np.full(scene.triangle_count, np.nan)
    extrapolated = np.zeros(scene.triangle_count)
    for index, observation in enumerate(observations):
        triangles = np.flatnonzero(assignment == index)
        if not triangles.size:
            continue
        context.progress(f"initial estimate of {triangles.size} triangles seen by {observation['view'].path}")
        albedo[triangles] = _initial_estimate(context, scene, observation, triangles)
        extrapolated[triangles] = observation["extrapolated"][triangles]
        variation[triangles] = observation["variation"][triangles]
        distance[triangles] = np.linalg.norm(scene.centroids[triangles] - observation["sphere_center"], axis=1)

    patterned = variation > float(context.parameters["patterned_threshold"])
    coherent, weights_used = {}, {}
    for name, triangles in clusters.items():
        usable = triangles[np.all(np.isfinite(albedo[triangles]), axis=1)]
        if not usable.size:
            context.logger.warning("materials: cluster '%s' has no triangle visible in any input view: left "
                                   "unestimated", name)
            continue
        weights = coherence_weights(context.parameters["weighting"], distance[usable], extrapolated[usable],
                                    variation[usable])
        coherent[name], kept = coherent_albedo(albedo[usable], weights)
        weights_used[name] = int(kept.sum())
        report.lines.append(f"cluster {name}: albedo {np.round(coherent[name], 4).tolist()} from {int(kept.sum())} "
                            f"of {usable.size} triangles ({usable.size - int(kept.sum())} rejected as outliers, "
                            f"{int(patterned[usable].sum())} patterned)")
        report.figures[name] = {"albedo": coherent[name].tolist(), "triangles": int(usable.size),
                                "history": [coherent[name].tolist()]}
    # the same weighting in the rendered iterations as in the initial coherent estimate
    weights_of = {name: coherence_weights(context.parameters["weighting"], distance[triangles],
                                          extrapolated[triangles], variation[triangles])
                  for name, triangles in clusters.items()}
    history = {name: [value] for name, value in coherent.items()}
    iterations = int(context.parameters["iterations"])
    if iterations > 0 and coherent:
        albedo, history, stop, errors, error_previews = _iterate(
            context, scene, observations, assignment, albedo, clusters, weights_of, history)
        report.previews += error_previews
        coherent = {name: values[-1] for name, values in history.items()}
        report.lines.append(f"{len(history[next(iter(history))]) - 1} rendered iteration(s) kept, {stop['reason']}"
                            + "; median relative error per estimated triangle of the re-rendered views: "
                            + ", ".join(f"{Sdf.Path(path).name} {value:.3f}" for path, value in errors.items()))
        report.figures["rerender_error"] = errors
        report.figures["iteration_stop"] = stop
    for name, values in history.items():
        report.figures.setdefault(name, {})["history"] = [np.asarray(v).tolist() for v in values]
        report.figures[name]["albedo"] = np.asarray(values[-1]).tolist()
        report.lines.append(f"cluster {name}: " + " -> ".join(str(np.round(v, 4).tolist()) for v in values))
    _author(context, scene, clusters, coherent, albedo, history)
    if context.parameters["preview"]:
        report.previews += _convergence_plots(context, history)
    return report


# ------------------------------------------------------------------------------------------------
# iteration (5.2.1): render, compare, rescale
# ------------------------------------------------------------------------------------------------

#: A rendered iteration whose error (max over clusters of |E - 1|) exceeds the best one so far by
#: this factor is diverging (E oscillates, or the renders are too noisy for the update).
DIVERGENCE_FACTOR = 1.5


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


def _iterate(context: StageContext, scene: SceneMesh, observations, assignment, albedo, clusters, weights_of, history):
    """ρ ← E ρ per triangle with E = mean(I_i) / mean(Î_i), Î_i rendered with Mitsuba.

    Estimated triangles render as diffuse surfaces with their current albedo; every other triangle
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
    neutral = np.flatnonzero(~_estimated_triangles(context.capture, scene))
    iterations = int(parameters["iterations"])
    best = {"albedo": albedo.copy(), "score": np.inf, "index": 0, "errors": {}, "renders": {}}
    stop = {"status": "limit", "reason": f"stopped at the iteration limit ({iterations})"}
    errors: dict = {}
    last_renders: dict = {}
    for iteration in range(iterations):
        ratio = np.full((scene.triangle_count, 3), np.nan)
        errors, last_renders = {}, {}
        for index, observation in enumerate(observations):
            triangles = np.flatnonzero(assignment == index)
            if not triangles.size:
                continue
            context.progress(f"iteration {iteration + 1}: rendering {observation['view'].path}")
            rendered, ids, photo, photo_usable = _render_view(context, scene, observation, albedo, neutral, bridge)
            ratio_view, error = _compare(photo, rendered, ids, triangles, scene.triangle_count, photo_usable)
            last_renders[observation["view"].path] = (rendered, ids, photo, triangles, photo_usable)
            ratio[triangles] = ratio_view[triangles]
            errors[observation["view"].path] = error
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
        update = np.where(np.isfinite(ratio) & estimated[:, None], ratio, 1.0)
        albedo = np.clip(albedo * update, 0.0, 1.0)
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


def _error_images(context: StageContext, renders: dict) -> list:
    """|I_i − Î_i| / I_i per view on the estimated surfaces (false colour, 0-10 %), per triangle:
    per pixel both images are path-traced noise (the photo too), which would hide the estimate's error."""
    from usdrelight.images import preview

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
    view = observation["view"]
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
    scene_dict = bridge.build_scene(context.stage, camera=view.path, width=render_width, height=render_height,
                                    spp=spp, lights=observation["probe"].path, albedo=per_mesh,
                                    emitter_triangles=neutral, fill_unseen_sky=True)
    rendered = bridge.render(scene_dict, spp, int(context.parameters["seed"]))
    ids = bridge.render_triangle_ids(scene_dict)
    photo = observation["field"].view.radiance
    usable = observation["usable"]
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


def _convergence_plots(context: StageContext, history: dict) -> list:
    """One PNG per cluster: R, G, B of the coherent estimate against the iteration (paper Fig. 9b/c)."""
    from usdrelight.images import draw, ldr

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
        path, asset_path = context.asset(f"convergence_{_identifier(name)}.png")
        ldr.write_png(path, canvas)
        material = context.stage.GetPrimAtPath(
            radiance_variants.variant_prim(context.stage).GetPath().AppendChild(MATERIALS_SCOPE).AppendChild(_identifier(name)))
        if material:
            material.CreateAttribute(tokens.ESTIMATE_CONVERGENCE_PLOT, Sdf.ValueTypeNames.Asset, custom=False).Set(
                Sdf.AssetPath(asset_path))
        paths.append(context.asset_dir / path.name)
    return paths


# ------------------------------------------------------------------------------------------------
# scene modelling (5.1)
# ------------------------------------------------------------------------------------------------

def _estimated_triangles(capture, scene: SceneMesh) -> np.ndarray:
    estimated = np.zeros(scene.triangle_count, dtype=bool)
    for index, mesh in enumerate(capture.meshes):
        if mesh.role == tokens.ROLE_ESTIMATE:
            estimated[scene.mesh_offsets[index]:scene.mesh_offsets[index + 1]] = True
    return estimated


def _clusters(capture, scene: SceneMesh, estimated: np.ndarray) -> dict[str, np.ndarray]:
    clusters: dict[str, list[np.ndarray]] = {}
    for index, mesh in enumerate(capture.meshes):
        if mesh.role != tokens.ROLE_ESTIMATE:
            continue
        name = mesh.material_cluster or Sdf.Path(mesh.path).name
        clusters.setdefault(name, []).append(np.arange(scene.mesh_offsets[index], scene.mesh_offsets[index + 1]))
    return {name: np.concatenate(parts) for name, parts in clusters.items()}


def _observe(context: StageContext, scene: SceneMesh, caster: RayCaster, probe: ProbeData, view) -> dict:
    """Per-triangle statistics of one input view, and the radiance field of its lighting."""
    calibration = read_calibration(context.stage, probe)
    if calibration is None:
        raise StageOrderError("probe is not calibrated", where=probe.path, fix="run the calibrate stage first")
    image = read_image(view.image, view.color_space)
    radiance = image.rgb * np.float32(2.0 ** -view.exposure)
    width, height = view.image_size
    intrinsics = view.camera.intrinsics(width, height)
    ys, xs = np.mgrid[0:height, 0:width]
    pixels = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], axis=1)
    origins, directions = pixel_rays_world(pixels, intrinsics, view.camera.camera_rotation, view.camera.camera_center)
    hits = caster.intersect(origins, directions)
    # pixels that measure radiance (section 7): the reader masks saturated (8-bit clipped),
    # non-finite and transparent ones; a triangle whose remaining pixels are black on average
    # (below BLACK_RELATIVE of the view's bright end: a lens cap, a wrong exposure setting, a
    # blacked-out region) is masked here -- per triangle, not per pixel: single zero pixels are
    # noise, and dropping them would bias the mean up. Masked pixels are used neither for the
    # estimate, nor for the comparison with the renders, nor as light in eq. 2.
    hit_valid = hits.hit & image.valid.ravel()
    seen = np.bincount(hits.triangle[hits.hit], minlength=scene.triangle_count)
    saturated = seen - np.bincount(hits.triangle[hit_valid], minlength=scene.triangle_count)
    black_triangle = black_triangles(radiance.reshape(-1, 3)[hit_valid], hits.triangle[hit_valid],
                                     scene.triangle_count, radiance[image.valid])
    dark = np.where(black_triangle, seen - saturated, 0)
    valid = hit_valid & ~black_triangle[np.where(hits.hit, hits.triangle, 0)]
    usable = valid.reshape(image.valid.shape) | (image.valid & ~hits.hit.reshape(image.valid.shape))
    triangle = hits.triangle[valid]
    values = radiance.reshape(-1, 3)[valid].astype(np.float64)
    count = np.bincount(triangle, minlength=scene.triangle_count)
    total = np.stack([np.bincount(triangle, values[:, c], scene.triangle_count) for c in range(3)], axis=1)
    luminance = values @ LUMINANCE
    mean = total / np.maximum(count, 1)[:, None]
    mean_luminance = np.bincount(triangle, luminance, scene.triangle_count) / np.maximum(count, 1)
    square = np.bincount(triangle, luminance**2, scene.triangle_count) / np.maximum(count, 1)
    std = np.sqrt(np.maximum(square - mean_luminance**2, 0.0))
    variation = np.where(mean_luminance > 0, std / np.maximum(mean_luminance, 1e-12), np.inf)
    field = RadianceField(scene, caster, ViewImage(radiance, usable, intrinsics, view.camera.camera_rotation,
                                                   view.camera.camera_center),
                          _atlas(context, scene, probe), _distant(context, probe, context.capture.up_axis))
    # power of each triangle (mean radiance x area) for importance sampling: the view's mean where
    # it sees the triangle, else the probe's back-projected mean (the proxies' per-face primvar)
    radiance_mean = np.where((count >= 1)[:, None], mean, _proxy_triangle_radiance(context, scene, probe))
    power = np.nan_to_num(radiance_mean @ LUMINANCE) * scene.areas
    return {"probe": probe, "view": view, "count": count, "mean": mean, "variation": variation, "field": field,
            "sphere_center": calibration.sphere_center, "power": np.maximum(power, 0.0), "usable": usable,
            "seen": seen, "saturated": saturated, "black": dark}


def black_triangles(values: np.ndarray, triangle: np.ndarray, triangle_count: int,
                    view_values: np.ndarray) -> np.ndarray:
    """(T,) bool: triangles whose mean luminance over their (valid) pixels ``values`` (n, 3) is at
    most BLACK_RELATIVE of the 99th percentile of the view's valid pixels ``view_values`` (m, 3) --
    in an all-black view, every triangle it sees."""
    view_luminance = view_values @ LUMINANCE.astype(view_values.dtype)
    bright = max(float(np.percentile(view_luminance, 99)), 0.0) if view_luminance.size else 0.0
    count = np.bincount(triangle, minlength=triangle_count)
    mean = np.bincount(triangle, values @ LUMINANCE, triangle_count) / np.maximum(count, 1)
    return (count > 0) & (mean <= BLACK_RELATIVE * bright)


def unusable_observations(observations: list[dict], clusters: dict, assignment: np.ndarray,
                          min_pixels: int) -> list[dict]:
    """Per (view, cluster): the estimated triangles the view shows with at least ``min_pixels``
    pixels, but with fewer than ``min_pixels`` usable ones, mostly because the others are
    saturated, invalid or black: the view cannot estimate them. ``elsewhere``: how many of them
    another view estimates."""
    found = []
    for observation in observations:
        seen, usable = observation["seen"], observation["count"]
        unusable = observation["saturated"] + observation["black"]
        for name, triangles in clusters.items():
            lost = triangles[(seen[triangles] >= min_pixels) & (usable[triangles] < min_pixels)
                             & (unusable[triangles] >= 0.5 * seen[triangles])]
            if not lost.size:
                continue
            found.append({"view": observation["view"].path, "image": str(observation["view"].image), "cluster": name,
                          "triangles": int(lost.size), "elsewhere": int(np.sum(assignment[lost] >= 0)),
                          "saturated_pixels": int(observation["saturated"][lost].sum()),
                          "black_pixels": int(observation["black"][lost].sum())})
    return found


def _assign(observations: list[dict], estimated: np.ndarray, min_pixels: int) -> np.ndarray:
    """Index of the observation (view) each estimated triangle is estimated from, or -1."""
    counts = np.stack([o["count"] for o in observations])  # (views, T)
    best = np.argmax(counts, axis=0)
    enough = counts.max(axis=0) >= min_pixels
    return np.where(estimated & enough, best, -1)


# ------------------------------------------------------------------------------------------------
# radiance stage outputs, read back through USD
# ------------------------------------------------------------------------------------------------

def _atlas(context: StageContext, scene: SceneMesh, probe: ProbeData) -> Atlas | None:
    prim = context.stage.GetPrimAtPath(probe.path)
    attribute = prim.GetAttribute(tokens.RADIANCE_ATLAS)
    if not attribute or not attribute.Get():
        raise StageOrderError("probe has no back-projected radiance", where=probe.path, fix="run the radiance stage")
    image = read_exr(attribute.Get().resolvedPath)
    corner_st = _proxy_corner_st(context, scene, probe)
    return Atlas(np.ascontiguousarray(image.rgb()), image.channels["A"] > 0.5, corner_st)


def _proxy_triangle_radiance(context: StageContext, scene: SceneMesh, probe: ProbeData) -> np.ndarray:
    """(T, 3) mean back-projected radiance per triangle (NaN where unknown)."""
    values = np.full((scene.triangle_count, 3), np.nan)
    for index, proxy in _proxies(context, scene, probe):
        radiance = proxy.primvar("relight:radiance")
        if radiance is not None:
            values[scene.mesh_offsets[index]:scene.mesh_offsets[index + 1]] = np.asarray(radiance)
    return values


def _proxy_corner_st(context: StageContext, scene: SceneMesh, probe: ProbeData) -> np.ndarray:
    """(T, 3, 2) st of every triangle's corners from the probe's proxy meshes."""
    corner_st = np.full((scene.triangle_count, 3, 2), np.nan)
    for index, proxy in _proxies(context, scene, probe):
        st = proxy.primvar("st")
        if st is not None:
            corner_st[scene.mesh_offsets[index]:scene.mesh_offsets[index + 1]] = np.asarray(st).reshape(-1, 3, 2)
    return corner_st


def _proxies(context: StageContext, scene: SceneMesh, probe: ProbeData) -> list:
    """(mesh index, proxy prim) of the probe's radiance variant, read on a separate stage whose
    session layer selects the variant (nothing is authored into this stage's layer)."""
    reader = Usd.Stage.Open(context.stage.GetRootLayer())
    found = []
    with radiance_variants.probe_selected(reader, probe.path):
        group = radiance_variants.proxy_group(reader, probe.path)
        for index, mesh_path in enumerate(scene.mesh_paths):
            proxy = reader.GetPrimAtPath(group.AppendChild(Sdf.Path(mesh_path).name))
            if proxy:
                found.append((index, proxy))
        # primvar values are read while the variant is selected
        found = [(index, _Snapshot(proxy)) for index, proxy in found]
    return found


class _Snapshot:
    """The primvars of a proxy read while its variant was selected (usable after deselection)."""

    def __init__(self, prim):
        api = UsdGeom.PrimvarsAPI(prim)
        self._values = {name: api.GetPrimvar(name).Get() for name in ("st", "relight:radiance")
                        if api.GetPrimvar(name)}

    def primvar(self, name):
        return self._values.get(name)


def _distant(context: StageContext, probe: ProbeData, up_axis: str) -> DistantRadiance | None:
    prim = context.stage.GetPrimAtPath(probe.path)
    latlong_map = read_exr(prim.GetAttribute(tokens.RADIANCE_LATLONG).Get().resolvedPath)
    position = read_exr(prim.GetAttribute(tokens.RADIANCE_POSITION_MAP).Get().resolvedPath)
    valid = (latlong_map.channels["A"] > 0.5) & (position.channels["distant"] > 0.5)
    return DistantRadiance(np.ascontiguousarray(latlong_map.rgb()), valid, up_axis)


# ------------------------------------------------------------------------------------------------
# estimation (5.2)
# ------------------------------------------------------------------------------------------------

def _facing_normals(scene: SceneMesh, observation: dict, triangles: np.ndarray) -> np.ndarray:
    normals = scene.face_normals[triangles].copy()
    towards_view = observation["view"].camera.camera_center - scene.centroids[triangles]
    normals[np.einsum("ij,ij->i", normals, towards_view) < 0] *= -1.0  # the side the camera sees
    return normals


def _initial_estimate(context: StageContext, scene: SceneMesh, observation: dict, triangles: np.ndarray) -> np.ndarray:
    """ρ_d = L_r / E per triangle (eq. 2), or the configured constant."""
    initial = context.parameters["initial_albedo"]
    if initial != "eq2":
        # the extrapolated-sky share is still needed for the coherence weights
        _, _, extrapolated = irradiance_importance(observation["field"], scene.centroids[triangles],
                                                   _facing_normals(scene, observation, triangles), observation["power"],
                                                   samples=64, seed=int(context.parameters["seed"]))
        observation.setdefault("extrapolated", np.zeros(scene.triangle_count))[triangles] = extrapolated
        return np.full((triangles.size, 3), float(initial))
    normals = _facing_normals(scene, observation, triangles)
    offset = 1e-4 * max(scene.scale, 1.0)
    points = scene.centroids[triangles] + offset * normals
    incoming, known, extrapolated = irradiance_importance(observation["field"], points, normals, observation["power"],
                                                          samples=int(context.parameters["hemisphere_samples"]),
                                                          seed=int(context.parameters["seed"]))
    observation.setdefault("extrapolated", np.zeros(scene.triangle_count))[triangles] = extrapolated
    # Lambertian: L_r = (ρ / π) E. The paper's eq. 2 gives the BRDF value ρ_d = L_r / E; the
    # albedo (UsdPreviewSurface diffuseColor, Mitsuba's diffuse reflectance) is π times that.
    with np.errstate(invalid="ignore", divide="ignore"):
        estimate = np.pi * observation["mean"][triangles] / incoming
    estimate[known < 0.5] = np.nan  # less than half the hemisphere known: no estimate
    return estimate


def _check_parameters(parameters: dict) -> None:
    if parameters["weighting"] not in WEIGHTINGS:
        raise InputError(f"unknown weighting {parameters['weighting']!r}", where="materials.weighting",
                         fix="use one of " + ", ".join(repr(w) for w in WEIGHTINGS))


def coherence_weights(weighting: str, distance: np.ndarray, extrapolated: np.ndarray,
                      variation: np.ndarray) -> np.ndarray:
    """Per-triangle weights of the coherent estimate (section 5.2.2) for one of WEIGHTINGS.

    ``distance``: the paper's w_t ∝ 1/d_t times the extrapolated-sky factor (:func:`_weights`);
    ``distance+variance``: also 1/(1 + cv_t²), cv_t the triangle's relative radiance variation (the
    paper: "the per triangle BRDF estimate is less accurate for triangles with a large texture
    variance"); ``equal``: 1 (the plain mean, the baseline).
    """
    if weighting == "equal":
        return np.ones(len(distance))
    weights = _weights(distance, extrapolated)
    if weighting == "distance+variance":
        spread = np.clip(np.nan_to_num(variation, nan=0.0, posinf=1e3), 0.0, 1e3)
        weights = weights / (1.0 + spread**2)
    return weights


def _weights(distance: np.ndarray, extrapolated: np.ndarray) -> np.ndarray:
    """Coherence weights: the paper's w_t ∝ 1/d_t (section 5.2.2), times (1 − x_t)² where x_t is
    the share of the triangle's irradiance that comes from sky directions its probe did not see
    (extrapolated): the estimate is only as good as the light it was computed from."""
    return (1.0 / np.maximum(np.nan_to_num(distance, nan=np.inf), 1e-6)) * (1.0 - np.clip(extrapolated, 0, 1)) ** 2 + 1e-12


#: Triangles whose estimate lies further than this many robust standard deviations (1.4826 MAD)
#: from the cluster's weighted median are left out of the coherent estimate.
OUTLIER_SIGMAS = 3.0


def weighted_median(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Per column weighted median of (n, c) values."""
    order = np.argsort(values, axis=0)
    sorted_values = np.take_along_axis(values, order, axis=0)
    cumulative = np.cumsum(weights[order], axis=0)
    index = np.argmax(cumulative >= 0.5 * cumulative[-1], axis=0)
    return sorted_values[index, np.arange(values.shape[1])]


def coherent_albedo(albedo: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Coherent cluster albedo (section 5.2.2): Σ w_t ρ_t / Σ w_t over the triangles that agree.

    The paper's weighted mean, made robust: a triangle lit by something its probe did not see (a
    sun patch the sphere was not in) has an impossible estimate; one far from the cluster's
    weighted median (OUTLIER_SIGMAS robust sigmas, any channel) is left out.
    returns : albedo (3,), kept (n,) bool
    """
    median = weighted_median(albedo, weights)
    spread = 1.4826 * weighted_median(np.abs(albedo - median), weights)
    spread = np.maximum(spread, 0.01 * np.abs(median) + 1e-6)
    kept = np.all(np.abs(albedo - median) <= OUTLIER_SIGMAS * spread, axis=1)
    if kept.sum() == 0:
        kept[:] = True
    return (weights[kept, None] * albedo[kept]).sum(axis=0) / weights[kept].sum(), kept


# ------------------------------------------------------------------------------------------------
# authoring
# ------------------------------------------------------------------------------------------------

def _author(context: StageContext, scene: SceneMesh, clusters: dict, coherent: dict, albedo: np.ndarray,
            history: dict) -> None:
    stage = context.stage
    default = stage.GetDefaultPrim()
    scope_path = (default.GetPath() if default else Sdf.Path.absoluteRootPath).AppendChild(MATERIALS_SCOPE)
    UsdGeom.Scope.Define(stage, scope_path)
    capture = context.capture
    for name, value in coherent.items():
        material = UsdShade.Material.Define(stage, scope_path.AppendChild(_identifier(name)))
        surface = UsdShade.Shader.Define(stage, material.GetPath().AppendChild("PreviewSurface"))
        surface.CreateIdAttr("UsdPreviewSurface")
        surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*map(float, value)))
        surface.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(1.0)
        surface.CreateInput("specularColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(0, 0, 0))
        surface.CreateInput("useSpecularWorkflow", Sdf.ValueTypeNames.Int).Set(1)
        material.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
        prim = material.GetPrim()
        prim.ApplyAPI(tokens.MATERIAL_ESTIMATE_API)
        prim.CreateAttribute(tokens.MATERIAL_CLUSTER, Sdf.ValueTypeNames.Token, custom=False).Set(name)
        prim.CreateAttribute(tokens.ESTIMATE_TRIANGLES, Sdf.ValueTypeNames.Int, custom=False).Set(
            int(np.sum(np.all(np.isfinite(albedo[clusters[name]]), axis=1))))
        prim.CreateAttribute(tokens.ESTIMATE_HISTORY, Sdf.ValueTypeNames.Color3fArray, custom=False).Set(
            Vt.Vec3fArray([Gf.Vec3f(*map(float, step)) for step in history.get(name, [value])]))
        for index, mesh in enumerate(capture.meshes):
            if mesh.role == tokens.ROLE_ESTIMATE and (mesh.material_cluster or Sdf.Path(mesh.path).name) == name:
                mesh_prim = stage.GetPrimAtPath(mesh.path)
                UsdShade.MaterialBindingAPI.Apply(mesh_prim).Bind(material)
                ids = np.arange(scene.mesh_offsets[index], scene.mesh_offsets[index + 1])
                _author_face_albedo(mesh_prim, mesh, albedo[ids])


def _identifier(name: str) -> str:
    import re

    identifier = re.sub(r"\W", "_", name)
    return identifier if identifier and not identifier[0].isdigit() else f"_{identifier}"


def _author_face_albedo(prim, mesh, triangle_albedo: np.ndarray) -> None:
    """Per authored face: the mean of its triangles' estimates (NaN where none)."""
    faces = mesh.triangle_faces
    face_count = int(faces.max()) + 1 if faces.size else 0
    finite = np.all(np.isfinite(triangle_albedo), axis=1)
    sums = np.zeros((face_count, 3))
    np.add.at(sums, faces[finite], triangle_albedo[finite])
    counts = np.bincount(faces[finite], minlength=face_count)
    with np.errstate(invalid="ignore", divide="ignore"):
        face_albedo = np.where(counts[:, None] > 0, sums / np.maximum(counts, 1)[:, None], np.nan)
    primvar = UsdGeom.PrimvarsAPI(prim).CreatePrimvar("relight:albedo", Sdf.ValueTypeNames.Color3fArray,
                                                       UsdGeom.Tokens.uniform)
    primvar.Set(Vt.Vec3fArray.FromNumpy(face_albedo.astype(np.float32)))
