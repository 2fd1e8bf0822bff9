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
   estimate. ``refine_max_depth = 0`` turns it off (defaults: ``PARAMETERS``, ``usdrelight params``).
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

This module orchestrates; each step is one module of this package: :mod:`.clusters` (the estimated
triangles, their material clusters and estimation patches, a cluster's status),
:mod:`.topology_refinement` (step 0), :mod:`.observation` (what a view measures; eq. 2),
:mod:`.render_compare` (step 3), :mod:`.diffuse_map` (step 4) and :mod:`.authoring` (the Materials
and primvars). The math they call is in :mod:`usdrelight.reflectance`.
"""

from __future__ import annotations

import numpy as np
from pxr import Sdf

from usdrelight.errors import InputError
from usdrelight.reflectance.coherence import (OUTLIER_SIGMAS, choose_views, coherence_weights, coherent_albedo,
                                              explained_estimates, measured_light_share)
from usdrelight.scene.raycast import RayCaster
from usdrelight.scene.scene_mesh import SceneMesh
from usdrelight.stages.context import StageContext, StageReport
from usdrelight.stages.parameters import Parameter, defaults
from usdrelight.usd import tokens
from usdrelight.usd.capture import read_capture
from usdrelight.stages.materials.authoring import author_materials
from usdrelight.stages.materials.clusters import (PATTERNED_CLUSTER_SHARE, STATUS_REASONS, cluster_status,
                                                  estimated_triangles, estimation_units, material_clusters,
                                                  patterned_share)
from usdrelight.stages.materials.diffuse_map import patterned_diffuse_map
from usdrelight.stages.materials.observation import (back_facing_pixels, initial_estimate, observe, read_photo,
                                                     unusable_observations)
from usdrelight.stages.materials.render_compare import convergence_plots, iterate
from usdrelight.stages.materials.topology_refinement import MAX_REFINE_DEPTH, refine_estimated_meshes


NAME = "materials"
LAYER = "materials.usda"
REQUIRES = ("calibrate", "radiance")
PARAMETERS = {
    "initial_albedo": Parameter("eq2", '"eq2" (paper eq. 2) or a grey level such as 0.5'),
    "hemisphere_samples": Parameter(2048, "importance samples per triangle for eq. 2"),
    "refine_max_area": Parameter(0.1, "m²: split estimated triangles larger than this (0: no area bound)"),
    "refine_variance": Parameter(0.15, "split where the radiance's relative std (noise removed) exceeds this (0: off)"),
    "refine_min_pixels": Parameter(24, "pixels a child must expect for a split by variance (the photo's footprint)"),
    "refine_max_depth": Parameter(2, "refinement levels (a triangle is cut at most twice per level); 0: no refinement"),
    "min_pixels": Parameter(8, "pixels of a view a triangle needs to be estimated from it"),
    "patterned_threshold": Parameter(0.35, 'relative radiance std (noise removed) above which a triangle is "patterned"'),
    "weighting": Parameter("distance", '"distance" (paper), "distance+variance" or "equal" (baseline)'),
    "iterations": Parameter(3, "rendered refinement passes (section 5.2.1); 0 = initial estimate only"),
    "tolerance": Parameter(0.005, "stop when max over clusters of |E - 1| is below this"),
    "render_spp": Parameter(64, "Mitsuba samples per pixel of the re-rendered input views"),
    "render_scale": Parameter(1.0, "re-render resolution relative to the input views"),
    "preview": Parameter(True, "convergence plots and error images (PNG)"),
    "seed": Parameter(0, "seed of the hemisphere and pixel sampling (runs are deterministic)"),
    "unseen_sky": Parameter("nearest", '"nearest": the nearest seen sky; "fit" / "fit+source": the sky the spheres '
                            'did not see fitted to a first estimate (+ a sun), then everything estimated again '
                            'with it (experimental: see docs/notes/2026-12-22-capture-family.md)'),
}
DEFAULTS = defaults(PARAMETERS)
#: The unseen sky of eq. 2 and the rendered iterations: the nearest seen sky, or fitted to a first
#: estimate (without or with a compact source, a sun) and everything estimated again with it.
UNSEEN_SKY = ("nearest", "fit", "fit+source")
#: Coherence weightings (section 5.2.2): the paper's 1/d, 1/d with the variance term it suggests,
#: and equal weights (the baseline of the comparison).
WEIGHTINGS = ("distance", "distance+variance", "equal")


def run(context: StageContext) -> StageReport:
    report = StageReport()
    _check_parameters(context.parameters)
    capture = context.capture
    scene = SceneMesh.from_capture(capture)
    caster = RayCaster(scene)
    estimated = estimated_triangles(capture, scene)
    if not estimated.any():
        report.lines.append("no surface has relight:role = estimate: nothing to estimate")
        return report

    pairs = [(probe, view) for probe in capture.probes if probe.usage == tokens.USAGE_ESTIMATE
             for view in capture.views if view.path == probe.input_view]
    if not pairs:
        report.lines.append("no 'estimate' probe has an input view: nothing to estimate")
        return report
    # ---- refinement of the estimated surfaces (5.1), authored over their topology ---------------
    photos = {view.path: read_photo(view) for _, view in pairs}
    lineage = refine_estimated_meshes(context, scene, caster, estimated, pairs, photos, report)
    if lineage.refined:
        # the numbering every later reader (bridge, relight) computes from the composed stage
        capture = context.capture = read_capture(context.stage)
        scene = lineage.check(SceneMesh.from_capture(capture))
        caster = RayCaster(scene)
        estimated = estimated_triangles(capture, scene)
    min_pixels = int(context.parameters["min_pixels"])
    clusters = material_clusters(capture, scene, estimated)
    # ---- estimation units: a scan's small triangles grouped at the views' pixel footprint -------
    patches = estimation_units(capture, scene, clusters, [view for _, view in pairs], min_pixels)
    if not patches.is_identity:
        line = (f"estimation patches: {int(estimated.sum())} estimated triangles in {int(patches.of(np.flatnonzero(estimated)).size)} "
                f"patches (triangles a view can expect fewer than {min_pixels} pixels of grouped at its pixel footprint)")
        context.progress(line)
        report.lines.append(line)
    report.figures["patches"] = {"triangles": int(estimated.sum()),
                                 "patches": int(patches.of(np.flatnonzero(estimated)).size)}
    observations = [observe(context, scene, caster, probe, view, photos[view.path], patches)
                    for probe, view in pairs]
    report.lines += _reversed_meshes(context, scene, caster, [view for _, view in pairs], min_pixels)
    # below, arrays of length P and the clusters' members are patches; clusters_t: their triangles
    clusters_t, clusters = clusters, {name: patches.of(members) for name, members in clusters.items()}
    estimated = np.bincount(patches.of_triangle, estimated, patches.count) > 0

    distant = [o.field.distant for o in observations]
    refit = context.parameters["unseen_sky"] != "nearest" and any(d is not None and d.valid.any() for d in distant)
    # a first estimate with the nearest-seen sky (eq. 2 only: the rendered iterations are the second
    # pass's), whose albedos the unseen sky is then fitted to
    coherent = _estimate(context, scene, observations, patches, clusters, clusters_t, estimated, lineage,
                         min_pixels, StageReport() if refit else report, caster,
                         0 if refit else int(context.parameters["iterations"]))
    if refit:
        lines = _fit_unseen_skies(context, observations)
        for line in lines:
            context.progress(line)
        report.lines += lines
        coherent = _estimate(context, scene, observations, patches, clusters, clusters_t, estimated, lineage,
                             min_pixels, report, caster, int(context.parameters["iterations"]))
    report.headline = (f"{len(coherent)} material cluster(s) estimated"
                       + (f", {report.figures['iteration_stop']['reason']}" if "iteration_stop" in report.figures else ""))
    return report


def _estimate(context: StageContext, scene: SceneMesh, observations: list, patches, clusters: dict, clusters_t: dict,
              estimated: np.ndarray, lineage, min_pixels: int, report: StageReport, caster: RayCaster,
              iterations: int) -> dict:
    """Steps 1-5 of the module docstring on the observations (patches): eq. 2 from every view, the
    explained-light tests and the view each patch is estimated from, the rendered iterations, the
    patterned clusters' maps and the coherent albedos, authored; the report's lines and figures
    filled. ``iterations``: rendered passes (0: eq. 2 only). returns {cluster: coherent albedo}."""
    unit_count = patches.count
    for observation in observations:
        observation.extrapolated, observation.unexplained = None, None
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
        per_view[index, triangles] = initial_estimate(context, scene, observation, triangles, patches)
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
    if iterations > 0 and coherent:
        measured = {name: measured_light_share(extrapolated[triangles])
                    for name, triangles in clusters.items() if not report.figures.get(name, {}).get("patterned")}
        albedo, history, stop, errors, error_previews = iterate(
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
        maps[name] = patterned_diffuse_map(scene, caster, observations, patches.expand(assignment),
                                  lineage.filled(patches.expand(albedo), scene.areas), clusters_t[name], coherent[name],
                                  patches)
        report.figures[name]["diffuse_map"] = maps[name].summary
        report.lines.append(f"cluster {name}: diffuse map {maps[name].summary['size']} texels, "
                            f"{maps[name].summary['measured_share']:.0%} of its texels measured in the views")
    author_materials(context, scene, clusters_t, coherent, patches.expand(albedo), history, lineage, maps, status, patches)
    if context.parameters["preview"]:
        report.previews += convergence_plots(context, history)
    return coherent


def _reversed_meshes(context: StageContext, scene: SceneMesh, caster: RayCaster, views: list,
                     min_pixels: int) -> list[str]:
    """Warnings (the report's lines, also logged) for single-sided meshes that the input views see
    mostly from behind their winding's normal (observation.back_facing_pixels): a camera sees a
    surface's front, so their winding or ``orientation`` is reversed, and eq. 2, the one-sided
    emitters and the renders would light the side that faces away (docs/limits.md). The rule is
    the majority of the pixels, at least ``min_pixels`` of them. Warned, not corrected."""
    from pxr import UsdGeom

    shown = np.zeros(len(scene.mesh_paths), dtype=np.int64)
    back = np.zeros_like(shown)
    for view in views:
        seen, behind = back_facing_pixels(scene, caster, view)
        shown += seen
        back += behind
    lines = []
    # a majority of the pixels (a rule, not tuned), at least min_pixels (the stage's own "seen")
    for index in np.flatnonzero((shown >= min_pixels) & (2 * back > shown)):
        path = scene.mesh_paths[index]
        prim = context.stage.GetPrimAtPath(path)
        if prim.IsA(UsdGeom.Mesh) and UsdGeom.Mesh(prim).GetDoubleSidedAttr().Get():
            continue  # both sides are its surface, as authored
        line = (f"materials: {path}: {back[index] / shown[index]:.0%} of the {int(shown[index])} pixels the input "
                "views show of it see the back of its triangles (the winding's normal points away from the "
                "cameras): its winding or orientation is reversed, and its light is gathered and rendered on the "
                "wrong side -- reverse its faceVertexIndices, author the other orientation (rightHanded <-> "
                "leftHanded), or doubleSided = true")
        context.logger.warning("%s", line)
        lines.append(line)
    return lines


def _fit_unseen_skies(context: StageContext, observations: list) -> list[str]:
    """Each condition's sky in the directions its sphere did not see, fitted to the estimated surfaces
    it saw lit with the albedos just authored (sky/sky_fit.fit_unseen_sky, as the relight stage fits
    it: usdrelight/stages/unseen_sky.unseen_sky); the observations' radiance fields then
    read it instead of the nearest-seen extrapolation (radiance_field.DistantRadiance.unseen), in
    eq. 2 and in the rendered iterations. returns the report's lines."""
    from types import SimpleNamespace

    from pxr import Usd

    from usdrelight.reflectance.radiance_field import DistantRadiance
    from usdrelight.stages.unseen_sky import sky_line, unseen_sky

    lines, fitted = [], {}
    reader = Usd.Stage.Open(context.stage.GetRootLayer())  # radiance_outputs_of: the readers select variants
    for observation in observations:
        seen = observation.field.distant
        if seen is None or not seen.valid.any():
            continue
        path = observation.probe.path
        if path not in fitted:
            fitted[path] = unseen_sky(reader, path, seed=int(context.parameters["seed"]),
                                      compact_source=context.parameters["unseen_sky"] == "fit+source")
        sky = fitted[path]
        lines.append("materials: " + sky_line(SimpleNamespace(name=Sdf.Path(path).name), sky,
                                              seen.up_axis))
        if sky.observations == 0 or not np.isfinite(sky.weights[0]):
            continue  # nothing constrains it: the nearest-seen extrapolation stays
        kept = sky.source_direction is not None and np.any(sky.source_irradiance > 0)
        observation.field.distant = DistantRadiance(seen.radiance, seen.valid, seen.up_axis,
                                                    unseen=np.asarray(sky.radiance, dtype=np.float32),
                                                    source_direction=sky.source_direction if kept else None,
                                                    source_irradiance=sky.source_irradiance if kept else None)
    return lines


def _check_parameters(parameters: dict) -> None:
    if parameters["unseen_sky"] not in UNSEEN_SKY:
        raise InputError(f"unknown unseen_sky {parameters['unseen_sky']!r}", where="materials.unseen_sky",
                         fix="use one of " + ", ".join(repr(m) for m in UNSEEN_SKY))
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
