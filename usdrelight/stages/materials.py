"""The ``materials`` stage: coherent diffuse reflectance estimation (paper section 5.1-5.3).

For every surface marked ``relight:role = "estimate"``:

0. **Refinement** (5.1: "the original triangles are further triangulated based on a variance and
   area constraint"): each estimated triangle is split (conforming longest-edge bisection,
   usdrelight/reflectance/refinement.py) until its area is at most ``refine_max_area`` m² and the
   relative standard deviation of the radiance over it -- the luminance of the pixels of the input
   view that shows it best, with the photo's pixel noise removed (von Neumann's estimate from
   adjacent pixels: noise cannot be split away) -- is at most ``refine_variance``, for at most
   ``refine_max_depth`` levels. A triangle is split for its variance only while its children can
   expect ``refine_min_pixels`` pixels each: radiance cannot be made homogeneous below the photo's
   pixel footprint (what still varies there is *patterned*, below). A refined triangle that no
   view shows with ``min_pixels`` takes the estimate of the rest of its source triangle for
   rendering and for the per-face primvar (as the source triangle had one), not for the coherent
   estimate. Defaults: 0.1 m², 0.15, 24
   pixels, 2 levels.
   ``refine_max_depth = 0`` turns it off.
0b. **Estimation patches** (the reverse of the refinement, for scanned sets): an estimated triangle
   that every view can expect fewer than ``min_pixels`` pixels of is grouped with its small
   neighbours of the same cluster and normal into a *patch* at the views' pixel footprint
   (usdrelight/reflectance/patches.py). Below, "triangle" reads "patch": patches get the eq. 2
   estimate, the E update, the outlier tests and the coherence weights, and their triangles take
   their value (renders, ``primvars:relight:albedo``); a modelled set's triangles are their own
   patches. ``primvars:relight:estimatePatch`` records the grouping for the relight stage.
1. **Illumination clusters** (5.1): each estimated triangle is assigned to an input view I_i (and
   so to the probe LP_i shot under the same light) whose captured light explains its eq. 2
   estimate (:func:`explained_estimates`: light the capture never measured only makes it too
   high), among those the one that sees it with the most pixels, ties to the least guessed light
   (:func:`choose_views`); a material cluster's triangles seen by the same view form an
   illumination cluster. A cluster with no estimate is ``unobserved`` or ``unexplained``
   (:func:`cluster_status`): its Material carries the status and no diffuseColor. A triangle whose radiance
   still varies strongly after refinement (relative standard deviation above ``patterned_threshold``,
   with the photo's pixel noise removed as in the refinement: path-tracing or sensor noise alone does
   not make a uniform wall patterned) is *patterned*; a cluster is patterned when more than
   :data:`PATTERNED_CLUSTER_SHARE` of the area of its estimated triangles is (5.1: "parts of the
   scene that have a large variance in radiance values are automatically set as being patterned").
2. **Initial estimate** (eq. 2): ρ = π L_r / ∫ L_i cos θ dω at the triangle's centroid (eq. 2 gives
   the BRDF ρ/π: the paper's ρ_d; we store the albedo), L_r the
   triangle's mean radiance in I_i, the incoming radiance gathered over the hemisphere with Embree
   from I_i where it sees the hit point, else from the back-projected probe radiance (the radiance
   stage's atlas), else -- for rays that leave the scene -- the probe's distant radiance.
3. **Iteration** (5.2.1): ρ ← E ρ̂ with E = mean(I_i) / mean(Î_i) per triangle, Î_i rendered with
   Mitsuba through the USD bridge (neutral geometry as textured emitters) -- when the bridge is
   available (``iterations`` > 0); see usdrelight/render/bridge.py. The renders show ρ̂: each
   triangle's estimate drawn towards its cluster's coherent value as far as its light was guessed
   (:func:`rendered_albedo`; the paper renders ρ, and a badly lit triangle then lights its
   neighbours in other views with its error).
4. **Patterned clusters** (5.2.1, "a per pixel estimate ... stored in a diffuse map"): per estimated
   triangle a cell of texels at its view's pixel footprint, ρ_texel = ρ_t · L_texel / L̄_t with ρ_t
   the triangle's estimate after the iterations (E stays per triangle) -- see
   usdrelight/reflectance/texel_albedo.py; texels its view does not see take ρ_t.
5. **Coherence** (5.2.2): one albedo per material cluster, the weighted mean of its triangles with
   w_t ∝ 1/d_t (d_t: distance to the probe that lit it) times its usable pixels (per surface
   shown, not per triangle: a cluster tessellated finer does not weigh more) times a factor for the share of its light
   that was guessed, each illumination cluster's total weight set by the guess it shares
   (:func:`illumination_cluster_weights`), optionally times 1/(1 + cv_t²) (cv_t:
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
``relight:estimate:history`` (initial estimate first). A patterned cluster's ``diffuseColor`` is
also connected to a ``UsdUVTexture`` (the diffuse map, ``albedo_<cluster>.exr`` in the stage's
asset folder, ``sourceColorSpace = raw``) read through a ``UsdPrimvarReader_float2`` of the
faceVarying ``primvars:relight:albedoSt`` authored on its meshes (a user ``st`` is left alone); the
coherent value stays as the input's value (the fallback of renderers without textures).

**The refined topology is authored over the mesh's own** in this stage's layer, so muting
materials.usda shows the mesh as modelled (see usd/refined_mesh.author_refined_mesh): ``points`` (the
authored ones first, unchanged, then the new edge midpoints), ``faceVertexCounts`` (all 3) and
``faceVertexIndices``; primvars, ``normals``, ``velocities`` and GeomSubsets carried over (uniform
data exactly through the parent face, vertex and faceVarying data interpolated); and
``RelightRefinedMeshAPI`` with ``primvars:relight:parentFace``, ``:parentTriangle`` and
``:parentBarycentric`` (the lineage of every refined face). Meshes that need no split are not
touched. **Triangle numbering**: the global triangle id (SceneMesh: meshes in stage order, fan
triangles) is a function of the composed stage. Every reader computes it from the stage it
reads -- this stage from the refined topology it authored (read back and checked), the relight
stage and the bridge from result.usda -- so ids agree above the materials layer, and differ from
the ids below it (the radiance stage's position-map triangle channel, the proxies): the proxies are
read through the lineage (a refined triangle's atlas st interpolates its parent's corners; its
back-projected mean radiance is its parent's). Refined triangles follow their parent's order, so a
mesh's ids stay a contiguous range; the meshes after a refined one shift by its added triangles.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, Vt

from usdrelight.io.color import REC709_LUMINANCE
from usdrelight.errors import InputError, StageOrderError
from usdrelight.radiance import texel_atlas
from usdrelight.reflectance import texel_albedo
from usdrelight.radiance.backprojection import ViewImage
from usdrelight.reflectance.coherence import (OUTLIER_SIGMAS, choose_views, coherence_weights, coherent_albedo,
                                          explained_estimates, measured_light_share)
from usdrelight.reflectance.patches import Patches, estimation_patches, pixel_footprint_areas
from usdrelight.reflectance.radiance_field import DistantRadiance, RadianceField, irradiance_importance
from usdrelight.scene.raycast import RayCaster
from usdrelight.reflectance.refinement import (SPLIT_SAMPLE_FACTOR, Refinement, pixel_noise_variance, radiance_variation,
                                            refine)
from usdrelight.scene.scene_mesh import SceneMesh
from usdrelight.io.exr import write_exr
from usdrelight.io.image_reader import read_image
from usdrelight.optics.camera import pixel_rays_world, project_points
from usdrelight.optics.image_sampling import bilinear_sample, resample_image
from usdrelight.stages.context import StageContext, StageReport
from usdrelight.usd import radiance_outputs, radiance_variants, refined_mesh, tokens
from usdrelight.usd.capture import InputView, ProbeData, read_calibration, read_capture, triangle_corner_indices

NAME = "materials"
LAYER = "materials.usda"
REQUIRES = ("calibrate", "radiance")
DEFAULTS = {
    "initial_albedo": "eq2",  # "eq2" (paper eq. 2) or a grey level such as 0.5
    "hemisphere_samples": 2048,  # importance samples per triangle for eq. 2
    "refine_max_area": 0.1,  # m²: split estimated triangles larger than this (0: no area bound)
    "refine_variance": 0.15,  # split where the radiance's relative std (noise removed) exceeds this (0: off)
    "refine_min_pixels": 24,  # pixels a child must expect for a split by variance (the photo's footprint)
    "refine_max_depth": 2,  # refinement levels (a triangle is cut at most twice per level); 0: no refinement
    "min_pixels": 8,  # pixels of a view a triangle needs to be estimated from it
    "patterned_threshold": 0.35,  # relative radiance std (noise removed) above which a triangle is "patterned"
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
#: A cluster is patterned when more than this share of its estimated area is in patterned triangles:
#: a shadow edge or a sun patch makes a few triangles vary (lighting, not a pattern), and a pattern
#: at the triangles' scale leaves uniform the triangles inside one of its parts.
PATTERNED_CLUSTER_SHARE = 0.25
#: The faceVarying texture coordinates of the diffuse maps (the materials layer's own: a user ``st``
#: stays as authored) and the shaders that read them.
ALBEDO_ST_PRIMVAR = "relight:albedoSt"
ALBEDO_TEXTURE = "AlbedoTexture"
ALBEDO_ST_READER = "AlbedoStReader"
#: A texel is visible from its view when nothing lies on the segment to it before this fraction of
#: its distance (its own surface is at the end of the segment).
VISIBILITY_MARGIN = 1e-4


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
    # ---- refinement of the estimated surfaces (5.1), authored over their topology ---------------
    photos = {view.path: _photo(view) for _, view in pairs}
    lineage = _refine(context, scene, caster, estimated, pairs, photos, report)
    if lineage.refined:
        # the numbering every later reader (bridge, relight) computes from the composed stage
        capture = context.capture = read_capture(context.stage)
        scene = lineage.check(SceneMesh.from_capture(capture))
        caster = RayCaster(scene)
        estimated = _estimated_triangles(capture, scene)
    min_pixels = int(context.parameters["min_pixels"])
    clusters = _clusters(capture, scene, estimated)
    # ---- estimation units: a scan's small triangles grouped at the views' pixel footprint -------
    patches = _patches(capture, scene, clusters, [view for _, view in pairs], min_pixels)
    if not patches.is_identity:
        line = (f"estimation patches: {int(estimated.sum())} estimated triangles in {int(patches.of(np.flatnonzero(estimated)).size)} "
                f"patches (triangles a view can expect fewer than {min_pixels} pixels of grouped at its pixel footprint)")
        context.progress(line)
        report.lines.append(line)
    report.figures["patches"] = {"triangles": int(estimated.sum()),
                                 "patches": int(patches.of(np.flatnonzero(estimated)).size)}
    observations = [_observe(context, scene, caster, probe, view, photos[view.path], lineage, patches)
                    for probe, view in pairs]
    # below, arrays of length P and the clusters' members are patches; clusters_t: their triangles
    clusters_t, clusters = clusters, {name: patches.of(members) for name, members in clusters.items()}
    estimated_t, estimated = estimated, np.bincount(patches.of_triangle, estimated, patches.count) > 0
    unit_count = patches.count

    # ---- initial estimate (eq. 2) from every view that shows a triangle, then the view it is
    # estimated from: one whose captured light explains it (section 5.1's illumination clusters) ----
    counts = np.stack([o.count for o in observations])  # (views, T) usable pixels
    candidates = estimated[None, :] & (counts >= min_pixels)
    per_view = np.full((len(observations), unit_count, 3), np.nan)
    per_view_extrapolated = np.ones((len(observations), unit_count))
    for index, observation in enumerate(observations):
        triangles = np.flatnonzero(candidates[index])
        if observation.extrapolated is None:
            observation.extrapolated = np.zeros(unit_count)
        if not triangles.size:
            continue
        context.progress(f"initial estimate (eq. 2) of {triangles.size} patches seen by {observation.view.path}")
        per_view[index, triangles] = _initial_estimate(context, scene, observation, triangles, patches)
        per_view_extrapolated[index, triangles] = observation.extrapolated[triangles]
    explained, spread = explained_estimates(per_view, candidates, per_view_extrapolated)
    assignment = choose_views(counts, per_view_extrapolated, explained)
    for index, observation in enumerate(observations):
        # triangles this view shows lit by light its probe never captured: rendered as what the view
        # measured (emitters) in this view's renders, never estimated from it
        observation.unexplained = np.flatnonzero(candidates[index] & ~explained[index])
    report.figures["explained_spread"] = spread
    report.figures["unexplained_triangles"] = {observation.view.path:
                                               patches.triangles_of(observation.unexplained).tolist()
                                               for observation in observations}
    report.figures["views"] = {
        observation.view.path: {
            "candidates": int(candidates[index].sum()), "explained": int(explained[index].sum()),
            "estimated": int(np.sum(assignment == index)),
            "median_estimate": np.nanmedian(per_view[index, candidates[index]], axis=0).tolist()
            if candidates[index].any() else None,
            "median_guessed_share": float(np.median(per_view_extrapolated[index, candidates[index]]))
            if candidates[index].any() else None}
        for index, observation in enumerate(observations)}
    for index, observation in enumerate(observations):
        lost = observation.unexplained
        if lost.size:
            names = sorted({name for name, members in clusters.items() if np.isin(members, lost).any()})
            line = (f"input view {observation.view.path}: {lost.size} estimated patch(es) ({', '.join(names)}) "
                    f"lit by light its probe {observation.probe.path} did not capture (eq. 2 above the "
                    f"physical bound or {OUTLIER_SIGMAS:g} robust sigmas above another view's): not estimated "
                    f"from this view")
            context.progress(line)
            report.lines.append(line)

    albedo = np.full((unit_count, 3), np.nan)
    variation = np.full(unit_count, np.nan)
    pattern_variation = np.full(unit_count, np.nan)
    distance = np.full(unit_count, np.nan)
    extrapolated = np.zeros(unit_count)
    for index, observation in enumerate(observations):
        triangles = np.flatnonzero(assignment == index)
        if not triangles.size:
            continue
        context.progress(f"{triangles.size} patches estimated from {observation.view.path}")
        start = context.parameters["initial_albedo"]
        albedo[triangles] = per_view[index, triangles] if start == "eq2" else float(start)
        extrapolated[triangles] = observation.extrapolated[triangles]
        variation[triangles] = observation.variation[triangles]
        pattern_variation[triangles] = observation.pattern_variation[triangles]
        distance[triangles] = np.linalg.norm(scene.centroids[patches.representative[triangles]]
                                             - observation.sphere_center, axis=1)
    # a refined triangle that no view shows well enough takes the estimate of the rest of its source
    # triangle (as the source triangle would have had): rendering and the per-face primvar use it,
    # the coherent estimate does not (it is no measurement of its own)
    covered = np.bincount(patches.of_triangle, np.all(np.isfinite(lineage.filled(patches.expand(albedo), scene.areas)),
                                                         axis=1), unit_count) > 0
    unusable = unusable_observations(observations, clusters, assignment, min_pixels, covered)
    for entry in unusable:
        through = (f", {entry['from_source_triangle']} of them through the rest of their modelled triangle"
                   if entry["from_source_triangle"] else "")
        message = (f"input view {entry['view']} ({entry['image']}) shows {entry['triangles']} triangle(s) of "
                   f"cluster '{entry['cluster']}' only through unusable pixels ({entry['saturated_pixels']} "
                   f"saturated or invalid, {entry['black_pixels']} black): not estimated from this view "
                   f"({entry['elsewhere']} estimated from another view{through}, "
                   f"{entry['triangles'] - entry['elsewhere']} left unestimated)")
        context.logger.warning("materials: %s -- check the photograph's exposure (%s) or reshoot it",
                               message, tokens.EXPOSURE)
        report.lines.append(message)
    report.figures["unusable_views"] = unusable

    # each unit's usable pixels in the view it is estimated from: the coherence weights' area measure
    pixels = np.where(assignment >= 0, counts[np.maximum(assignment, 0), np.arange(unit_count)], 0)
    patterned = pattern_variation > float(context.parameters["patterned_threshold"])
    coherent, weights_used = {}, {}
    status = cluster_status(clusters, np.isfinite(albedo).all(axis=1), candidates.any(axis=0))
    report.figures["cluster_status"] = status
    for name, triangles in clusters.items():
        usable = triangles[np.all(np.isfinite(albedo[triangles]), axis=1)]
        if status[name] != tokens.ESTIMATE_STATUS_ESTIMATED:
            line = f"cluster {name}: {status[name]}: {STATUS_REASONS[status[name]]}"
            context.logger.warning("materials: %s", line)
            report.lines.append(line)
            continue
        weights = coherence_weights(context.parameters["weighting"], distance[usable], extrapolated[usable],
                                    variation[usable], assignment[usable], pixels[usable])
        coherent[name], kept = coherent_albedo(albedo[usable], weights)
        weights_used[name] = int(kept.sum())
        report.lines.append(f"cluster {name}: albedo {np.round(coherent[name], 4).tolist()} from {int(kept.sum())} "
                            f"of {usable.size} triangles ({usable.size - int(kept.sum())} rejected as outliers, "
                            f"{int(patterned[usable].sum())} patterned)")
        share = patterned_share(patterned[usable], patches.areas[usable])
        report.figures[name] = {"albedo": coherent[name].tolist(), "patches": int(usable.size),
                                "triangles": int(patches.triangles_of(usable).size),
                                "history": [coherent[name].tolist()], "patterned_share": share,
                                "patterned": share > PATTERNED_CLUSTER_SHARE}
        if share > PATTERNED_CLUSTER_SHARE:
            report.lines.append(f"cluster {name}: patterned ({share:.0%} of its estimated area varies by more than "
                                f"{context.parameters['patterned_threshold']} after refinement, noise removed): "
                                f"a per-texel diffuse map")
    # the same weighting in the rendered iterations as in the initial coherent estimate
    weights_of = {name: coherence_weights(context.parameters["weighting"], distance[triangles],
                                          extrapolated[triangles], variation[triangles], assignment[triangles],
                                          pixels[triangles])
                  for name, triangles in clusters.items()}
    history = {name: [value] for name, value in coherent.items()}
    iterations = int(context.parameters["iterations"])
    if iterations > 0 and coherent:
        measured = {name: measured_light_share(extrapolated[triangles])
                    for name, triangles in clusters.items() if not report.figures.get(name, {}).get("patterned")}
        albedo, history, stop, errors, error_previews = _iterate(
            context, scene, observations, assignment, albedo, clusters, weights_of, history, lineage, measured, patches)
        report.previews += error_previews
        coherent = {name: values[-1] for name, values in history.items()}
        report.lines.append(f"{len(history[next(iter(history))]) - 1} rendered iteration(s) kept, {stop['reason']}"
                            + "; fit residual (median |ΣÎ − ΣI| / ΣI per estimated triangle of the last renders, "
                            "per-triangle albedos fitted to those pixels, so near 0 by construction; the "
                            "coherent albedos' re-render is the relight stage's capture-condition score): "
                            + ", ".join(f"{Sdf.Path(path).name} {value:.4f}" for path, value in errors.items()))
        # Named for what it is: the last iteration renders the *per-triangle* albedos that E = ΣI / ΣÎ
        # fitted to these very pixels, so this measures convergence, not the model. The re-render of
        # the input views with the coherent (per-material) albedos, issue 5's "< 3 %", is what the
        # relight stage scores for each capture condition (relight:score:*).
        report.figures["fit_residual"] = errors
        report.figures["iteration_stop"] = stop
    for name, values in history.items():
        report.figures.setdefault(name, {})["history"] = [np.asarray(v).tolist() for v in values]
        report.figures[name]["albedo"] = np.asarray(values[-1]).tolist()
        report.lines.append(f"cluster {name}: " + " -> ".join(str(np.round(v, 4).tolist()) for v in values))
    maps = {}
    for name in [n for n in coherent if report.figures[n]["patterned"]]:
        context.progress(f"diffuse map of the patterned cluster '{name}'")
        maps[name] = _diffuse_map(scene, caster, observations, patches.expand(assignment),
                                  lineage.filled(patches.expand(albedo), scene.areas), clusters_t[name], coherent[name],
                                  patches)
        report.figures[name]["diffuse_map"] = maps[name].summary
        report.lines.append(f"cluster {name}: diffuse map {maps[name].summary['size']} texels, "
                            f"{maps[name].summary['measured_share']:.0%} of its texels measured in the views")
    _author(context, scene, clusters_t, coherent, patches.expand(albedo), history, lineage, maps, status, patches)
    if context.parameters["preview"]:
        report.previews += _convergence_plots(context, history)
    report.headline = (f"{len(coherent)} material cluster(s) estimated"
                       + (f", {report.figures['iteration_stop']['reason']}" if "iteration_stop" in report.figures else ""))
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


def _iterate(context: StageContext, scene: SceneMesh, observations, assignment, albedo, clusters, weights_of, history,
             lineage: _Lineage, measured: dict, patches: Patches):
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
    estimated_surface = _estimated_triangles(context.capture, scene)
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
    of an unpatterned cluster c (s_t = ``measured[c]``, :func:`measured_light_share`), ρ_t elsewhere.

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
    scene_dict = bridge.build_scene(context.stage, camera=view.path, width=render_width, height=render_height,
                                    spp=spp, lights=observation.probe.path, albedo=per_mesh,
                                    emitter_triangles=neutral, fill_unseen_sky=True)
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


def _convergence_plots(context: StageContext, history: dict) -> list:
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


def _patches(capture, scene: SceneMesh, clusters: dict, views, min_pixels: int) -> Patches:
    """The estimation units (usdrelight/reflectance/patches.py): every estimated triangle its own patch
    unless the finest view can expect fewer than ``min_pixels`` pixels of it; neutral triangles
    stay single."""
    group = np.full(scene.triangle_count, -1, dtype=np.int64)
    for index, members in enumerate(clusters.values()):
        group[members] = index
    cameras = [(view.camera.intrinsics(*view.image_size), view.camera.camera_rotation, view.camera.camera_center)
               for view in {view.path: view for view in views}.values()]
    return estimation_patches(scene, group, pixel_footprint_areas(scene, cameras), min_pixels)


def _photo(view):
    """(image, radiance (h, w, 3) float32: the photograph with its exposure undone)."""
    image = read_image(view.image, view.color_space)
    return image, image.rgb * np.float32(2.0 ** -view.exposure)


def _pixel_hits(caster: RayCaster, view):
    """The scene point seen through each pixel centre of the view's photograph (RayHits, row-major)."""
    width, height = view.image_size
    intrinsics = view.camera.intrinsics(width, height)
    ys, xs = np.mgrid[0:height, 0:width]
    pixels = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], axis=1)
    origins, directions = pixel_rays_world(pixels, intrinsics, view.camera.camera_rotation, view.camera.camera_center)
    return caster.intersect(origins, directions)


@dataclass
class Observation:
    """What one input view and its probe measure of the estimated patches (:func:`_observe`).

    Arrays of length P are per estimation patch (reflectance/patches.py); (H, W) are the view's pixels.
    """

    probe: ProbeData  # the condition's probe
    view: InputView  # its input view
    count: np.ndarray  # (P,) usable pixels showing each patch
    mean: np.ndarray  # (P, 3) their mean radiance
    variation: np.ndarray  # (P,) relative std of their luminance
    pattern_variation: np.ndarray  # (P,) the same with the photo's pixel noise removed
    pixel_unit: np.ndarray  # (H, W) int the patch each usable pixel shows (-1: none)
    field: RadianceField  # the condition's radiance: view, then atlas, then distant
    sphere_center: np.ndarray  # (3,) the probe's calibrated sphere centre (world)
    power: np.ndarray  # (T,) mean radiance x area of each triangle (importance sampling)
    usable: np.ndarray  # (H, W) bool pixels that measure radiance
    seen: np.ndarray  # (P,) pixels showing each patch, usable or not
    saturated: np.ndarray  # (P,) of them saturated
    black: np.ndarray  # (P,) of them on a patch that is black on average
    sample_points: np.ndarray  # (P, q, 3) world points of sampled pixels per patch (NaN: none)
    sample_triangles: np.ndarray  # (P, q) their triangles (-1: none)
    extrapolated: np.ndarray | None = None  # (P,) share of eq. 2's irradiance from extrapolated sky
    unexplained: np.ndarray | None = None  # patches whose eq. 2 estimate its light cannot explain


def _observe(context: StageContext, scene: SceneMesh, caster: RayCaster, probe: ProbeData, view, photo,
             lineage: _Lineage, patches: Patches) -> Observation:
    """Per-patch statistics of one input view (``patches``: the estimation units; arrays of length P,
    ``pixel_unit`` the patch each pixel shows), and the radiance field of its lighting."""
    calibration = read_calibration(context.stage, probe)
    if calibration is None:
        raise StageOrderError("probe is not calibrated", where=probe.path, fix="run the calibrate stage first")
    image, radiance = photo
    width, height = view.image_size
    intrinsics = view.camera.intrinsics(width, height)
    hits = _pixel_hits(caster, view)
    # pixels that measure radiance (section 7): the reader masks saturated (8-bit clipped),
    # non-finite and transparent ones; a triangle whose remaining pixels are black on average
    # (below BLACK_RELATIVE of the view's bright end: a lens cap, a wrong exposure setting, a
    # blacked-out region) is masked here -- per triangle, not per pixel: single zero pixels are
    # noise, and dropping them would bias the mean up. Masked pixels are used neither for the
    # estimate, nor for the comparison with the renders, nor as light in eq. 2.
    hit_valid = hits.hit & image.valid.ravel()
    units = patches.count
    unit = np.where(hits.hit, patches.of_triangle[np.where(hits.hit, hits.triangle, 0)], -1)  # patch per pixel
    seen = np.bincount(unit[hits.hit], minlength=units)
    saturated = seen - np.bincount(unit[hit_valid], minlength=units)
    black_unit = black_triangles(radiance.reshape(-1, 3)[hit_valid], unit[hit_valid], units, radiance[image.valid])
    dark = np.where(black_unit, seen - saturated, 0)
    valid = hit_valid & ~black_unit[np.maximum(unit, 0)]
    usable = valid.reshape(image.valid.shape) | (image.valid & ~hits.hit.reshape(image.valid.shape))
    triangle = unit[valid]
    values = radiance.reshape(-1, 3)[valid].astype(np.float64)
    total = np.stack([np.bincount(triangle, values[:, c], units) for c in range(3)], axis=1)
    count, variation = radiance_variation(triangle, values @ REC709_LUMINANCE, units)
    # the same statistic with the photo's pixel noise removed (as the refinement measures it): what
    # labels a patch patterned
    label = np.where(valid, unit, -1).reshape(image.valid.shape)
    luminance = radiance.reshape(-1, 3).astype(np.float64) @ REC709_LUMINANCE
    noise = pixel_noise_variance(luminance.reshape(label.shape), label).ravel()
    _, pattern_variation = radiance_variation(triangle, luminance[valid], units, noise[valid])
    mean = total / np.maximum(count, 1)[:, None]
    sample_pixels = _sample_pixels(triangle, np.flatnonzero(valid), units, int(context.parameters["seed"]))
    measured, distant = _radiance_outputs(context, probe)
    atlas = measured.atlas
    field = RadianceField(scene, caster, ViewImage(radiance, usable, intrinsics, view.camera.camera_rotation,
                                                   view.camera.camera_center),
                          atlas, distant)
    # power of each triangle (mean radiance x area) for importance sampling: the view's mean where
    # it sees the triangle, else the probe's back-projected mean (the proxies' per-face primvar; a
    # refined triangle takes its parent's), else the atlas's fill for a triangle nothing saw
    radiance_mean = np.where((count >= 1)[patches.of_triangle, None], patches.expand(mean),
                             measured.triangle_filled)
    power = np.nan_to_num(radiance_mean @ REC709_LUMINANCE) * scene.areas
    return Observation(
        probe=probe, view=view, count=count, mean=mean, variation=variation, pattern_variation=pattern_variation,
        pixel_unit=label, field=field, sphere_center=calibration.sphere_center, power=np.maximum(power, 0.0),
        usable=usable, seen=seen, saturated=saturated, black=dark,
        sample_points=np.where(sample_pixels[..., None] >= 0, hits.points[np.maximum(sample_pixels, 0)], np.nan),
        sample_triangles=np.where(sample_pixels >= 0, hits.triangle[np.maximum(sample_pixels, 0)], -1))


#: Pixels per unit (triangle or patch) at whose surface points eq. 2's irradiance is gathered
#: (:func:`_initial_estimate`), the hemisphere samples shared among them.
IRRADIANCE_POINTS = 4  # not tuned (same sample budget, spread); checked on closed seed 2 only, not across the family


def _sample_pixels(unit: np.ndarray, pixel: np.ndarray, units: int, seed: int) -> np.ndarray:
    """(units, IRRADIANCE_POINTS) pixel indices: per unit, that many of its usable pixels drawn at
    random without repetition (seeded), repeated cyclically where it has fewer; -1 without any.

    unit : (n,) the unit each usable pixel shows; pixel : (n,) those pixels' flat indices"""
    rng = np.random.default_rng([seed, 23])
    order = rng.permutation(len(unit))
    order = order[np.argsort(unit[order], kind="stable")]  # per unit, its pixels in random order
    counts = np.bincount(unit, minlength=units)
    chosen = np.full((units, IRRADIANCE_POINTS), -1, dtype=np.int64)
    seen = counts > 0
    starts = (np.cumsum(counts) - counts)[seen]
    slot = np.arange(IRRADIANCE_POINTS)[None, :] % counts[seen][:, None]  # cyclic where fewer pixels
    chosen[seen] = pixel[order][starts[:, None] + slot]
    return chosen


def black_triangles(values: np.ndarray, triangle: np.ndarray, triangle_count: int,
                    view_values: np.ndarray) -> np.ndarray:
    """(T,) bool: triangles whose mean luminance over their (valid) pixels ``values`` (n, 3) is at
    most BLACK_RELATIVE of the 99th percentile of the view's valid pixels ``view_values`` (m, 3) --
    in an all-black view, every triangle it sees."""
    view_luminance = view_values @ REC709_LUMINANCE.astype(view_values.dtype)
    bright = max(float(np.percentile(view_luminance, 99)), 0.0) if view_luminance.size else 0.0
    count = np.bincount(triangle, minlength=triangle_count)
    mean = np.bincount(triangle, values @ REC709_LUMINANCE, triangle_count) / np.maximum(count, 1)
    return (count > 0) & (mean <= BLACK_RELATIVE * bright)


def unusable_observations(observations: list[Observation], clusters: dict, assignment: np.ndarray,
                          min_pixels: int, covered: np.ndarray | None = None) -> list[dict]:
    """Per (view, cluster): the estimated triangles the view shows with at least ``min_pixels``
    pixels, but with fewer than ``min_pixels`` usable ones, mostly because the others are
    saturated, invalid or black: the view cannot estimate them. ``elsewhere``: how many of them
    have an estimate all the same (``covered`` (T,) bool; default: another view estimates them,
    ``assignment >= 0``), ``from_source_triangle``: how many of those only through the rest of
    their source triangle (refined triangles)."""
    covered = assignment >= 0 if covered is None else covered
    found = []
    for observation in observations:
        seen, usable = observation.seen, observation.count
        unusable = observation.saturated + observation.black
        for name, triangles in clusters.items():
            lost = triangles[(seen[triangles] >= min_pixels) & (usable[triangles] < min_pixels)
                             & (unusable[triangles] >= 0.5 * seen[triangles])]
            if not lost.size:
                continue
            found.append({"view": observation.view.path, "image": str(observation.view.image), "cluster": name,
                          "triangles": int(lost.size), "elsewhere": int(np.sum(covered[lost])),
                          "from_source_triangle": int(np.sum(covered[lost] & (assignment[lost] < 0))),
                          "saturated_pixels": int(observation.saturated[lost].sum()),
                          "black_pixels": int(observation.black[lost].sum())})
    return found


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
    probe did not capture, :func:`explained_estimates`, or too little of its light is known)."""
    status = {}
    for name, triangles in clusters.items():
        if estimated[triangles].any():
            status[name] = tokens.ESTIMATE_STATUS_ESTIMATED
        elif not shown[triangles].any():
            status[name] = tokens.ESTIMATE_STATUS_UNOBSERVED
        else:
            status[name] = tokens.ESTIMATE_STATUS_UNEXPLAINED
    return status


# ------------------------------------------------------------------------------------------------
# refinement of the estimated surfaces (5.1), authored over their topology
# ------------------------------------------------------------------------------------------------

#: Most refinement levels accepted (each level can cut a triangle into 4).
MAX_REFINE_DEPTH = 8
#: A refined mesh read back must match the refinement to this fraction of the scene's size (the
#: points are authored as float32).
READ_BACK_TOLERANCE = 1e-5


@dataclass
class _Lineage:
    """Where each triangle of the scene the stage computes on comes from in the capture's own
    triangulation (``source``: the numbering of the radiance stage's proxies)."""

    source: SceneMesh
    parent: np.ndarray  # (T,) int64 source triangle of each triangle
    corner_barycentric: np.ndarray  # (T, 3, 3) weights of the source triangle's corners at each corner
    refined: bool = False

    @classmethod
    def identity(cls, source: SceneMesh) -> _Lineage:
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


def _refine(context: StageContext, scene: SceneMesh, caster: RayCaster, estimated: np.ndarray, pairs, photos,
            report: StageReport) -> _Lineage:
    """Refine the estimated meshes (paper 5.1: "further triangulated based on a variance and area
    constraint") and author the refined topology over theirs in this stage's layer.

    Each source triangle is refined with the pixels of the input view that shows it with the most
    usable pixels (the view it is estimated from, unless a child is better seen elsewhere), their
    luminance as the radiance statistic and the photo's pixel noise removed from its variance
    (reflectance/refinement.py). Meshes that need no split keep their authored topology.
    returns the lineage of the triangles (identity when nothing was refined)
    """
    parameters = context.parameters
    lineage = _Lineage.identity(scene)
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
        hits = _pixel_hits(caster, view)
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
    return _Lineage(scene, np.concatenate(parents), np.concatenate(barycentrics), refined=True)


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


# ------------------------------------------------------------------------------------------------
# radiance stage outputs, read back through USD
# ------------------------------------------------------------------------------------------------

def _radiance_outputs(context: StageContext, probe: ProbeData) -> tuple[radiance_outputs.RadianceAtlas, DistantRadiance]:
    """The probe's atlas on the (refined) triangles of the composed stage and its seen distant
    radiance (usd/radiance_outputs.py), read on a separate stage over the same layers: the
    variant selection the reader makes in its session layer is not seen by ``context.stage``."""
    reader = Usd.Stage.Open(context.stage.GetRootLayer())
    return (radiance_outputs.radiance_atlas(reader, probe.path),
            radiance_outputs.seen_distant_radiance(reader, probe.path))


# ------------------------------------------------------------------------------------------------
# estimation (5.2)
# ------------------------------------------------------------------------------------------------

def _initial_estimate(context: StageContext, scene: SceneMesh, observation: Observation, triangles: np.ndarray,
                      patches: Patches) -> np.ndarray:
    """(n, 3) albedo π L_r / E per patch (eq. 2) from one view, NaN where less than half the
    hemisphere's light is known. ``triangles``: the patches (of ``patches``); L_r is the mean over
    a patch's usable pixels and E the mean irradiance at the surface points of
    :data:`IRRADIANCE_POINTS` of those very pixels (the hemisphere samples shared among them): with
    L = ρ E / π at every point, ρ = π ΣL / ΣE over what the view shows -- not E at the centroid,
    which a large triangle seen in part, or lit unevenly by a near lamp, does not represent.

    Computed whatever ``initial_albedo`` says: the estimate decides which views explain a triangle
    (:func:`explained_estimates`), and its extrapolated-sky share (stored in
    ``observation.extrapolated``) sets the coherence weights (coherence.distance_weights); a constant start
    replaces the values only afterwards.
    """
    surface = observation.sample_triangles[triangles].ravel()  # (n · q,) the sampled pixels' triangles
    normals = scene.face_normals[surface].copy()
    towards_view = observation.view.camera.camera_center - observation.sample_points[triangles].reshape(-1, 3)
    normals[np.einsum("ij,ij->i", normals, towards_view) < 0] *= -1.0  # the side the camera sees
    offset = 1e-4 * max(scene.scale, 1.0)
    points = observation.sample_points[triangles].reshape(-1, 3) + offset * normals
    per_point = max(1, int(context.parameters["hemisphere_samples"]) // IRRADIANCE_POINTS)
    incoming, known, extrapolated = irradiance_importance(observation.field, points, normals, observation.power,
                                                          samples=per_point, seed=int(context.parameters["seed"]))
    point_luminance = (incoming @ REC709_LUMINANCE).reshape(len(triangles), IRRADIANCE_POINTS)
    incoming = incoming.reshape(len(triangles), IRRADIANCE_POINTS, 3).mean(axis=1)
    known = known.reshape(len(triangles), IRRADIANCE_POINTS).mean(axis=1)
    # the guessed share of the summed irradiance: Σ x_i E_i / Σ E_i over the points
    guessed = extrapolated.reshape(len(triangles), IRRADIANCE_POINTS) * point_luminance
    with np.errstate(invalid="ignore", divide="ignore"):
        extrapolated = np.nan_to_num(guessed.sum(axis=1) / point_luminance.sum(axis=1))
    if observation.extrapolated is None:
        observation.extrapolated = np.zeros(patches.count)
    observation.extrapolated[triangles] = extrapolated
    # Lambertian: L_r = (ρ / π) E. The paper's eq. 2 gives the BRDF value ρ_d = L_r / E; the
    # albedo (UsdPreviewSurface diffuseColor, Mitsuba's diffuse reflectance) is π times that.
    with np.errstate(invalid="ignore", divide="ignore"):
        estimate = np.pi * observation.mean[triangles] / incoming
    estimate[known < 0.5] = np.nan  # less than half the hemisphere known: no estimate
    return estimate


def _check_parameters(parameters: dict) -> None:
    if parameters["weighting"] not in WEIGHTINGS:
        raise InputError(f"unknown weighting {parameters['weighting']!r}", where="materials.weighting",
                         fix="use one of " + ", ".join(repr(w) for w in WEIGHTINGS))
    bounds = {"refine_max_area": ("a number >= 0 (square metres; 0: no area bound)", 0, np.inf, False),
              "refine_variance": ("a number >= 0 (0: no variance bound)", 0, np.inf, False),
              "refine_min_pixels": ("an integer >= 1", 1, np.inf, True),
              "refine_max_depth": (f"an integer from 0 (no refinement) to {MAX_REFINE_DEPTH}", 0, MAX_REFINE_DEPTH,
                                   True)}
    for name, (wanted, low, high, integer) in bounds.items():
        value = parameters[name]
        number = value if isinstance(value, (int, float)) and not isinstance(value, bool) else None
        if (number is None or not np.isfinite(number) or not low <= number <= high
                or (integer and number != int(number))):
            raise InputError(f"{name} = {value!r} is not {wanted}", where=f"materials.{name}",
                             fix=f"pass --param materials.{name}=VALUE with {wanted}")


# ------------------------------------------------------------------------------------------------
# patterned surfaces (5.1, 5.2.1): per-texel diffuse maps
# ------------------------------------------------------------------------------------------------

def patterned_share(patterned: np.ndarray, areas: np.ndarray) -> float:
    """Σ A_t [t patterned] / Σ A_t over a cluster's estimated triangles (0 without any)."""
    total = float(np.sum(areas))
    return float(np.sum(areas[patterned]) / total) if total > 0 else 0.0


@dataclass
class _DiffuseMap:
    """A patterned cluster's diffuse map and where its triangles are in it."""

    image: np.ndarray  # (h, w, 3) float32 albedo per texel
    triangles: np.ndarray  # (n,) int64 global ids of the cluster's triangles, in atlas order
    corner_st: np.ndarray  # (n, 3, 2) float32 USD st of their corners
    summary: dict


def _diffuse_map(scene: SceneMesh, caster: RayCaster, observations: list[Observation],
                 assignment: np.ndarray, albedo: np.ndarray, triangles: np.ndarray, fallback: np.ndarray,
                 patches: Patches) -> _DiffuseMap:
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
    return _DiffuseMap(image, triangles, atlas.corner_uvs(), summary)


def _texturable(context: StageContext, name: str, mesh_paths: list[str]) -> bool:
    """A per-triangle atlas is a faceVarying st only where every face is a triangle (a polygon's fan
    triangles share corners): else the cluster keeps its constant, with a warning."""
    polygons = [path for path in mesh_paths
                if np.any(np.asarray(UsdGeom.Mesh(context.stage.GetPrimAtPath(path)).GetFaceVertexCountsAttr().Get()) != 3)]
    if polygons:
        context.logger.warning("materials: patterned cluster '%s': %s has faces of more than 3 vertices: no diffuse "
                               "map (the constant estimate is kept) -- triangulate the mesh, or let the refinement "
                               "split it (refine_max_area)", name, ", ".join(polygons))
    return not polygons


def _author_diffuse_map(context: StageContext, material: UsdShade.Material, surface: UsdShade.Shader, name: str,
                        value: np.ndarray, diffuse_map: _DiffuseMap) -> None:
    """diffuseColor <- UsdUVTexture (the map, raw) <- UsdPrimvarReader_float2 (primvars:relight:albedoSt);
    the coherent value stays authored on diffuseColor and as the texture's fallback."""
    path, asset_path = context.asset(f"albedo_{_identifier(name)}.exr")
    write_exr(path, {"RGB": np.ascontiguousarray(diffuse_map.image, dtype=np.float32)})
    stage = context.stage
    reader = UsdShade.Shader.Define(stage, material.GetPath().AppendChild(ALBEDO_ST_READER))
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set(ALBEDO_ST_PRIMVAR)
    texture = UsdShade.Shader.Define(stage, material.GetPath().AppendChild(ALBEDO_TEXTURE))
    texture.CreateIdAttr("UsdUVTexture")
    texture.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(asset_path))
    texture.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("raw")
    for wrap in ("wrapS", "wrapT"):
        texture.CreateInput(wrap, Sdf.ValueTypeNames.Token).Set("clamp")
    texture.CreateInput("fallback", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(*map(float, value), 1.0))
    texture.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(
        reader.CreateOutput("result", Sdf.ValueTypeNames.Float2))
    surface.GetInput("diffuseColor").ConnectToSource(texture.CreateOutput("rgb", Sdf.ValueTypeNames.Float3))


def _author_albedo_st(prim: Usd.Prim, global_ids: np.ndarray, diffuse_map: _DiffuseMap) -> None:
    """primvars:relight:albedoSt (faceVarying texCoord2f): each corner's st in the diffuse map."""
    geom = UsdGeom.Mesh(prim)
    corners = triangle_corner_indices(geom)
    position = np.full(int(max(global_ids.max(), diffuse_map.triangles.max())) + 1, -1, dtype=np.int64)
    position[diffuse_map.triangles] = np.arange(diffuse_map.triangles.size)
    st = np.zeros((int(corners.max()) + 1, 2), dtype=np.float32)
    st[corners.ravel()] = diffuse_map.corner_st[position[global_ids]].reshape(-1, 2)
    UsdGeom.PrimvarsAPI(prim).CreatePrimvar(ALBEDO_ST_PRIMVAR, Sdf.ValueTypeNames.TexCoord2fArray,
                                            UsdGeom.Tokens.faceVarying).Set(Vt.Vec2fArray.FromNumpy(st))


# ------------------------------------------------------------------------------------------------
# authoring
# ------------------------------------------------------------------------------------------------

def _author(context: StageContext, scene: SceneMesh, clusters: dict, coherent: dict, albedo: np.ndarray,
            history: dict, lineage: _Lineage, maps: dict | None = None, status: dict | None = None,
            patches: Patches | None = None) -> None:
    stage = context.stage
    if patches is not None and not patches.is_identity:
        _author_patches(context, scene, patches)
    face_albedo = np.clip(lineage.filled(albedo, scene.areas), 0.0, 1.0)
    default = stage.GetDefaultPrim()
    scope_path = (default.GetPath() if default else Sdf.Path.absoluteRootPath).AppendChild(MATERIALS_SCOPE)
    UsdGeom.Scope.Define(stage, scope_path)
    capture = context.capture
    for name in [n for n in clusters if n not in coherent]:
        # a cluster with no estimate: its Material says why, carries no diffuseColor and is bound to
        # nothing (its meshes keep whatever material they had)
        material = UsdShade.Material.Define(stage, scope_path.AppendChild(_identifier(name)))
        prim = material.GetPrim()
        prim.ApplyAPI(tokens.MATERIAL_ESTIMATE_API)
        prim.CreateAttribute(tokens.MATERIAL_CLUSTER, Sdf.ValueTypeNames.Token, custom=False).Set(name)
        prim.CreateAttribute(tokens.ESTIMATE_STATUS, Sdf.ValueTypeNames.Token, custom=False).Set(
            (status or {}).get(name, tokens.ESTIMATE_STATUS_UNOBSERVED))
        prim.CreateAttribute(tokens.ESTIMATE_TRIANGLES, Sdf.ValueTypeNames.Int, custom=False).Set(0)
    for name, value in coherent.items():
        material = UsdShade.Material.Define(stage, scope_path.AppendChild(_identifier(name)))
        material.GetPrim().CreateAttribute(tokens.ESTIMATE_STATUS, Sdf.ValueTypeNames.Token, custom=False).Set(
            tokens.ESTIMATE_STATUS_ESTIMATED)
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
        members = [index for index, mesh in enumerate(capture.meshes)
                   if mesh.role == tokens.ROLE_ESTIMATE and (mesh.material_cluster or Sdf.Path(mesh.path).name) == name]
        diffuse_map = (maps or {}).get(name)
        if diffuse_map is not None and not _texturable(context, name, [capture.meshes[i].path for i in members]):
            diffuse_map = None
        if diffuse_map is not None:
            _author_diffuse_map(context, material, surface, name, value, diffuse_map)
        for index in members:
            mesh = capture.meshes[index]
            mesh_prim = stage.GetPrimAtPath(mesh.path)
            UsdShade.MaterialBindingAPI.Apply(mesh_prim).Bind(material)
            ids = np.arange(scene.mesh_offsets[index], scene.mesh_offsets[index + 1])
            _author_face_albedo(mesh_prim, mesh, face_albedo[ids], value)
            if diffuse_map is not None:
                _author_albedo_st(mesh_prim, ids, diffuse_map)


def _author_patches(context: StageContext, scene: SceneMesh, patches: Patches) -> None:
    """``primvars:relight:estimatePatch`` (uniform int, the global patch id of each authored face's
    first triangle) on every estimated mesh whose triangles are not each their own patch: the
    relight stage's sky fit observes the surfaces patch by patch (render/relight.py)."""
    alone = np.bincount(patches.of_triangle, minlength=patches.count)[patches.of_triangle] == 1
    for index, mesh in enumerate(context.capture.meshes):
        start, end = scene.mesh_offsets[index], scene.mesh_offsets[index + 1]
        if mesh.role != tokens.ROLE_ESTIMATE or alone[start:end].all():
            continue
        faces = mesh.triangle_faces
        first = np.full(int(faces.max()) + 1, -1, dtype=np.int64)
        first[faces[::-1]] = np.arange(end - start)[::-1]  # each face's first triangle
        UsdGeom.PrimvarsAPI(context.stage.GetPrimAtPath(mesh.path)).CreatePrimvar(
            tokens.ESTIMATE_PATCH_PRIMVAR.removeprefix("primvars:"), Sdf.ValueTypeNames.IntArray,
            UsdGeom.Tokens.uniform).Set(Vt.IntArray.FromNumpy(patches.of_triangle[start + first].astype(np.int32)))


def _identifier(name: str) -> str:
    import re

    identifier = re.sub(r"\W", "_", name)
    return identifier if identifier and not identifier[0].isdigit() else f"_{identifier}"


def _author_face_albedo(prim, mesh, triangle_albedo: np.ndarray, coherent: np.ndarray) -> None:
    """Per authored face: the mean of its triangles' estimates; a face with none (no view estimated
    it) takes its cluster's ``coherent`` value (3,), so the primvar holds no NaN."""
    faces = mesh.triangle_faces
    face_count = int(faces.max()) + 1 if faces.size else 0
    finite = np.all(np.isfinite(triangle_albedo), axis=1)
    sums = np.zeros((face_count, 3))
    np.add.at(sums, faces[finite], triangle_albedo[finite])
    counts = np.bincount(faces[finite], minlength=face_count)
    with np.errstate(invalid="ignore", divide="ignore"):
        face_albedo = np.where(counts[:, None] > 0, sums / np.maximum(counts, 1)[:, None],
                               np.asarray(coherent, dtype=np.float64)[None])
    primvar = UsdGeom.PrimvarsAPI(prim).CreatePrimvar("relight:albedo", Sdf.ValueTypeNames.Color3fArray,
                                                       UsdGeom.Tokens.uniform)
    primvar.Set(Vt.Vec3fArray.FromNumpy(face_albedo.astype(np.float32)))
