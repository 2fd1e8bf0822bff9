"""The ``relight`` stage: the estimated scene under every lighting, as USD variants (paper section 5.4).

Lightings (usdrelight/usd/lighting.py): every probe -- the capture conditions (usage ``estimate``:
the model re-renders its own inputs) and the relighting probes (usage ``relight``: the novel light)
-- and every UsdLux rig marked with ``RelightLightingRigAPI``.

For each lighting and each input view the stage path-traces the view with Mitsuba through the USD
bridge (usdrelight/render/relight.py) and writes the render (EXR + PNG). A probe lighting's sky in
the directions the sphere did not see is fitted once per lighting to the estimated surfaces the
sphere saw lit (parameter ``unseen_sky``: ``fit``, or ``nearest`` for the nearest seen radiance). Where the lighting has a
photograph of that view (a probe's or rig's ``relight:inputView``: for a relighting probe the
comparison photograph I_r of the paper) it renders at ``score_spp`` and scores the render against
the photo: the relative error image (EXR + false-colour PNG), its mean and 95th percentile and the
PSNR, separately over the estimated and the neutral surfaces (usdrelight/io/compare.py), and a
side-by-side PNG photo | render | error.

Authors, in ``relight.usda`` only: the VariantSet ``lighting`` on the default prim, one variant per
lighting, each defining ``RelightLighting`` (what lights it; for a probe its distant radiance with
the unseen sky filled, an EXR, and the compact source the sphere did not see as a UsdLux
DistantLight: ``usdrelight render`` reads them and never fits) and ``RelightLighting/Renders/<view>``
(the renders and scores), and hiding the other rigs; the selection (the first relighting probe, else
the first lighting).
"""

from __future__ import annotations

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom

from usdrelight.io import compare, ldr, preview
from usdrelight.io.exr import write_exr
from usdrelight.io.image_reader import read_image
from usdrelight.optics.image_sampling import resample_image
from usdrelight.errors import InputError
from usdrelight.render import bridge, relight
from usdrelight.stages.context import StageContext, StageReport
from usdrelight.stages.parameters import Parameter, defaults
from usdrelight.usd import lighting as lighting_usd
from usdrelight.usd import radiance_outputs, tokens, triangle_ids
from usdrelight.usd.lighting import DistantLighting, Lighting
from usdrelight.usd.radiance_variants import variant_prim

NAME = "relight"
LAYER = "relight.usda"
REQUIRES = ("calibrate", "radiance", "materials")
PARAMETERS = {
    "spp": Parameter(64, "samples per pixel of the renders of input views without a photograph"),
    "score_spp": Parameter(256, "samples per pixel of renders scored against a photograph (less noise)"),
    "render_scale": Parameter(1.0, "render resolution relative to each input view's photograph"),
    "seed": Parameter(0, "Mitsuba sampler seed of the scored renders (runs are deterministic)"),
    "preview": Parameter(True, "side-by-side photo | render | error PNGs of the scored views"),
    "unseen_sky": Parameter("fit", "a probe's unseen distant radiance: 'fit' (to the surfaces it saw) or 'nearest'"),
}
DEFAULTS = defaults(PARAMETERS)
#: Relative error shown as the top of the false-colour scale.
ERROR_PREVIEW_MAX = 0.2


def run(context: StageContext) -> StageReport:
    report = StageReport()
    stage = context.stage
    lightings = lighting_usd.find_lightings(stage)
    if not lightings:
        report.lines.append("no probe and no lighting rig: nothing to relight")
        return report
    for lighting in lightings:
        relight.check_lighting(stage, lighting)
    if not any(p.HasAPI(tokens.MATERIAL_ESTIMATE_API) for p in Usd.PrimRange(stage.GetPseudoRoot())):
        context.logger.warning("relight: no estimated material on the stage (did the materials stage estimate "
                               "anything?): estimated surfaces render with their authored or default material")
    estimated = triangle_ids.estimated_triangles(stage)
    views = context.capture.views
    renders: dict[str, list[dict]] = {}
    environments: dict[str, tuple[lighting_usd.DistantLighting, str]] = {}  # name: (estimate, its EXR asset)
    step = context.steps(len(lightings) * len(views), "renders")
    for number, lighting in enumerate(lightings, 1):
        renders[lighting.name] = []
        environment, sky = lighting_environment(stage, lighting, method=str(context.parameters["unseen_sky"]),
                                                seed=int(context.parameters["seed"]))
        if sky is not None:
            report.lines.append(_sky_line(lighting, sky, UsdGeom.GetStageUpAxis(stage)))
        if environment is not None:
            path, asset = context.asset(f"{lighting.name}_distant_radiance.exr")
            write_exr(path, environment.radiance)
            environments[lighting.name] = (environment, asset)
        for view in views:
            scored = lighting.input_view == view.path
            spp = int(context.parameters["score_spp" if scored else "spp"])
            width, height = _resolution(view.image_size, float(context.parameters["render_scale"]))
            step(f"lighting {number}/{len(lightings)} '{lighting.name}': {view.path} {width}x{height} @ {spp} spp")
            image, ids, samples_per_second = relight.render_lighting(
                stage, lighting, view.path, width, height, spp, int(context.parameters["seed"]),
                progress=step.detail, environment=environment)
            entry = {"view": view.path, "spp": spp, "resolution": (width, height),
                     "samples_per_second": samples_per_second}
            photo = _photo(view, width, height) if scored else None
            entry.update(_write_render(context, lighting, view.path, image, photo))
            if scored:
                entry.update(_score(context, lighting, view.path, image, photo, ids, estimated))
                report.lines.append(_score_line(lighting, view.path, entry))
                report.previews += [entry["comparison_png"]] if entry.get("comparison_png") else []
            renders[lighting.name].append(entry)
        report.figures[lighting.name] = {"kind": lighting.kind, "source": lighting.source,
                                         "renders": [_figures(entry) for entry in renders[lighting.name]]}
        if sky is not None and sky.source_direction is not None:  # the fitted sun (sky_fit.fit_unseen_sky)
            report.figures[lighting.name]["unseen_sun"] = {"direction": sky.source_direction.tolist(),
                                                           "irradiance": sky.source_irradiance.tolist()}
        rates = [entry["samples_per_second"] for entry in renders[lighting.name]]
        report.lines.append(f"lighting '{lighting.name}' ({lighting.kind} {lighting.source}): {len(views)} view(s), "
                            f"{np.median(rates) / 1e6:.2f} M samples/s")
    step.close()
    _author(context, lightings, renders, environments)
    report.headline = f"{len(lightings)} lighting(s) x {len(views)} view(s) rendered"
    return report


# ------------------------------------------------------------------------------------------------
# the distant radiance of a probe lighting: the sphere's, and the unseen sky fitted (4.4, 5.2.1)
# ------------------------------------------------------------------------------------------------

#: Refits of the unseen sky with the estimated surfaces' unmeasured texels lit by the previous fit
#: (:func:`unseen_sky`).
UNMEASURED_PASSES = 1


def unseen_sky(stage: Usd.Stage, probe_path: str, *, seed: int = 0):
    """``sky_fit.SkyFit``: the probe's distant radiance, the directions it did not see fitted to
    the estimated surfaces it saw lit (sky_fit.fit_unseen_sky; paper sections 4.4, 5.2.1).

    Observations: the patches of estimated triangles (quarters, surface_observations.OBSERVATION_PATCHES;
    on a scan the materials stage's estimation patches, whatever their triangles: per surface area)
    whose radiance the lighting's atlas measured, their albedo as rendered (the materials stage's
    coherent estimate). For a capture probe (``relight:usage = estimate``) that is its input view's
    texels and, where the view did not see the surface, the sphere's (radiance/backprojection.py):
    section 5.2.1 takes a point's radiance "from either I_i (when visible in I_i) or LL_i", and both
    are measurements of the same lighting. A relighting probe's atlas never holds view
    texels (the radiance stage does not fill from the comparison photograph I_r), and they are
    excluded here all the same: I_r must not enter any fit, or the score would measure the photo
    against itself. Surface irradiance: every surface's atlas radiance; a neutral surface's unknown
    texels as filled (they are rendered so), an estimated surface's as the renderer will light them
    -- ρ Ē / π under a first fit, on the side they are seen from -- and the sky fitted again
    (:data:`UNMEASURED_PASSES` refits).
    """
    from usdrelight.radiance.backprojection import SOURCE_PROBE, SOURCE_UNKNOWN, SOURCE_VIEW
    from usdrelight.reflectance.radiance_field import Atlas, DistantRadiance, RadianceField, SidedAtlas
    from usdrelight.scene.raycast import RayCaster
    from usdrelight.scene.scene_mesh import SceneMesh, planes
    from usdrelight.sky.sky_fit import SKY_SOURCE_SUBDIVISION, fit_unseen_sky
    from usdrelight.sky.surface_observations import (OBSERVATION_PATCHES, OBSERVATION_SUBDIVISION,
                                                          subdivision_centroids, surface_observations,
                                                          unmeasured_radiance)
    from usdrelight.io.color import REC709_LUMINANCE
    from usdrelight.usd.capture import read_capture, world_pose

    capture = read_capture(stage)
    scene = SceneMesh.from_capture(capture)
    measured = radiance_outputs.radiance_atlas(stage, probe_path)
    atlas = measured.atlas
    probe = next((p for p in capture.probes if p.path == str(probe_path)), None)
    capture_probe = probe is not None and probe.usage == tokens.USAGE_ESTIMATE and probe.input_view is not None
    observed_sources = (SOURCE_PROBE, SOURCE_VIEW) if capture_probe else (SOURCE_PROBE,)
    measured_only = Atlas(atlas.radiance, np.isin(measured.source, observed_sources), atlas.corner_st)
    estimated = np.flatnonzero(triangle_ids.estimated_triangles(stage))
    quadrature = subdivision_centroids(OBSERVATION_PATCHES * OBSERVATION_SUBDIVISION)  # the fit's points
    # a scan's small triangles are observed patch by patch (the materials stage's estimation patches)
    units = triangle_ids.estimation_patches(stage)
    _, unit_index, unit_size = np.unique(units[estimated], return_inverse=True, return_counts=True)
    in_patch = unit_size[unit_index.reshape(-1)] > 1

    def estimated_share(texels: np.ndarray) -> np.ndarray:
        """(len(estimated),) the share of each estimated triangle's quadrature on ``texels`` (h, w)
        bool; a triangle of a patch (far below a texel) by its centroid."""
        indicator = Atlas(texels.astype(np.float32)[..., None], np.ones(texels.shape, dtype=bool), atlas.corner_st)
        share = np.empty(estimated.size)
        whole = np.flatnonzero(~in_patch)
        values, _ = indicator.lookup(np.repeat(estimated[whole], len(quadrature)), np.tile(quadrature, (whole.size, 1)))
        share[whole] = values[:, 0].reshape(whole.size, len(quadrature)).mean(axis=1)
        small = np.flatnonzero(in_patch)
        values, _ = indicator.lookup(estimated[small], np.full((small.size, 2), 1.0 / 3.0))
        share[small] = values[:, 0]
        return share

    viewpoint = np.tile(world_pose(stage.GetPrimAtPath(probe_path))[1], (estimated.size, 1))
    if capture_probe:
        # a triangle measured mostly by the view was seen from the camera: its normal faces the camera
        # (the sphere may lie behind its plane, e.g. the box's front face with the probe behind it)
        view = next(v for v in capture.views if v.path == probe.input_view)
        mostly_view = estimated_share(measured.source == SOURCE_PROBE) < 0.5
        viewpoint[mostly_view] = view.camera.camera_center
    observations = surface_observations(scene, measured_only, estimated, viewpoint, seed=seed, units=units)
    # the same patches (same seed, same look-ups) on a denser quadrature, for the compact source's
    # sharp window patch (sky_fit.SKY_SOURCE_SUBDIVISION)
    dense = surface_observations(scene, measured_only, estimated, viewpoint, seed=seed,
                                 subdivision=SKY_SOURCE_SUBDIVISION, units=units)
    if not np.array_equal(dense.triangle, observations.triangle):  # the groups must be the same patches
        raise RuntimeError("unseen_sky: the dense quadrature observed other triangles than the fit's")
    power = np.maximum(np.nan_to_num(measured.triangle_filled @ REC709_LUMINANCE) * scene.areas, 0.0)
    caster = RayCaster(scene)
    seen_distant = radiance_outputs.seen_distant_radiance(stage, probe_path)
    fold = planes(scene)[observations.triangle]
    albedo = bridge.diffuse_albedo(stage)

    def fit(surfaces):
        field = RadianceField(scene, caster, None, surfaces, seen_distant)
        return fit_unseen_sky(field, observations.points, observations.normals, observations.group,
                              observations.radiance, albedo[observations.triangle], power, fold=fold, seed=seed,
                              source_quadrature=(dense.points, dense.normals, dense.group))

    sky = fit(atlas)
    # The estimated surfaces' texels nothing measured hold the radiance stage's fill, which copies
    # measured neighbours, wrong on a face turned away from every camera. They are given the
    # radiance the renderer will give them instead -- ρ Ē / π under this fit, on the side they are
    # seen from -- and the sky is fitted again (surface_observations.unmeasured_radiance, SidedAtlas).
    measured_texels = measured.source != SOURCE_UNKNOWN
    unmeasured = estimated[estimated_share(measured_texels) < 1.0]
    surfaces = atlas
    for _ in range(UNMEASURED_PASSES):
        if unmeasured.size == 0:
            break
        lit = DistantRadiance(sky.radiance, np.ones(sky.seen.shape, dtype=bool), seen_distant.up_axis)
        # one triangle per patch carries its patch (a scan's small triangles share their light)
        _, first, share_of = np.unique(units[unmeasured], return_index=True, return_inverse=True)
        carrier = unmeasured[first]
        front, back = unmeasured_radiance(RadianceField(scene, caster, None, surfaces, lit), carrier,
                                          albedo[carrier], power, source_direction=sky.source_direction,
                                          source_irradiance=sky.source_irradiance, seed=seed)
        front_all = np.full((scene.triangle_count, 3), np.nan)
        back_all = np.full((scene.triangle_count, 3), np.nan)
        share_of = share_of.reshape(-1)
        same_side = np.einsum("ij,ij->i", scene.face_normals[unmeasured], scene.face_normals[carrier][share_of]) >= 0
        front_all[unmeasured] = np.where(same_side[:, None], front[share_of], back[share_of])
        back_all[unmeasured] = np.where(same_side[:, None], back[share_of], front[share_of])
        surfaces = SidedAtlas(atlas, measured_texels, front_all, back_all)
        sky = fit(surfaces)
    return sky


#: How a probe lighting's unseen distant radiance is modelled: ``fit`` (:func:`unseen_sky`) or
#: ``nearest`` (the nearest seen radiance, radiance_field.filled_distant_map).
UNSEEN_SKY_METHODS = ("fit", "nearest")


def lighting_environment(stage: Usd.Stage, lighting: Lighting, *, method: str = "fit", seed: int = 0):
    """Estimate a probe lighting's distant radiance: this stage's estimate, authored in the
    lighting's variant (usd/lighting.author_distant_lighting) and read by every later render.

    returns (DistantLighting, SkyFit or None): the environment of render/relight.lighting_scene,
        and with ``method = "fit"`` the fit itself (its residuals, for the stage's report); (None,
        None) for a rig
    """
    if method not in UNSEEN_SKY_METHODS:
        raise InputError(f"unknown unseen-sky method {method!r}", where="relight.unseen_sky",
                         fix="use one of " + ", ".join(repr(m) for m in UNSEEN_SKY_METHODS))
    if lighting.kind != tokens.LIGHTING_KIND_PROBE:
        return None, None
    relight.check_lighting(stage, lighting)
    if method == "nearest":
        return DistantLighting(radiance_outputs.distant_radiance_map(stage, lighting.source, fill_unseen=True), method), None
    sky = unseen_sky(stage, lighting.source, seed=seed)
    kept = sky.source_direction is not None and np.any(sky.source_irradiance > 0)
    return DistantLighting(np.asarray(sky.radiance, dtype=np.float32), method,
                           sky.source_direction if kept else None, sky.source_irradiance if kept else None), sky



# ------------------------------------------------------------------------------------------------
# rendering and scoring
# ------------------------------------------------------------------------------------------------

def _resolution(image_size: tuple[int, int], scale: float) -> tuple[int, int]:
    width, height = image_size
    return max(8, int(round(width * scale))), max(8, int(round(height * scale)))


def _photo(view, width: int, height: int) -> np.ndarray:
    """The view's photograph in working-space radiance (exposure undone), at the render's size."""
    image = read_image(view.image, view.color_space)
    radiance = np.where(image.valid[..., None], image.rgb * np.float32(2.0 ** -view.exposure), np.nan)
    if (image.width, image.height) != (width, height):
        radiance = resample_image(radiance, width, height)
    return radiance.astype(np.float32)


def _stem(lighting, view_path: str) -> str:
    return f"{lighting.name}_{Sdf.Path(view_path).name}"


def _write_render(context: StageContext, lighting, view_path: str, image: np.ndarray, photo) -> dict:
    stem = _stem(lighting, view_path)
    exr_path, exr_asset = context.asset(f"{stem}.exr")
    write_exr(exr_path, image)
    png_path, png_asset = context.asset(f"{stem}.png")
    # A scored render uses its photo's exposure, so that the two PNGs compare by eye.
    reference = photo if photo is not None else image
    exposure = preview.auto_exposure(np.nan_to_num(reference), np.all(np.isfinite(reference), axis=-1))
    preview.write_preview_png(png_path, image, exposure=exposure)
    return {"image": exr_asset, "preview": png_asset, "exposure": exposure,
            "png": context.asset_dir / png_path.name}


def _score(context: StageContext, lighting, view_path: str, image, photo, ids, estimated) -> dict:
    """Relative error image and figures over the estimated and the neutral surfaces."""
    stem = _stem(lighting, view_path)
    capture_ids = np.where(ids >= 0, ids, 0)
    on_scene = (ids >= 0) & (ids < len(estimated))
    masks = {"estimated": on_scene & estimated[capture_ids], "neutral": on_scene & ~estimated[capture_ids]}
    scores = {name: compare.score(image, photo, mask, ids) for name, mask in masks.items()}
    error = compare.relative_error_image(image, photo, on_scene)
    error_path, error_asset = context.asset(f"{stem}_error.exr")
    write_exr(error_path, {"Y": error, "triangle": ids.astype(np.float32)})
    error_png, error_png_asset = context.asset(f"{stem}_error.png")
    preview.write_false_color_png(error_png, error, vmin=0.0, vmax=ERROR_PREVIEW_MAX, mask=on_scene)
    entry = {"scores": scores, "error_image": error_asset, "error_preview": error_png_asset}
    if context.parameters["preview"]:
        entry["comparison_png"] = _comparison_png(context, stem, photo, image, error, on_scene)
    return entry


def _comparison_png(context: StageContext, stem: str, photo, image, error, mask):
    """photo | render | relative error (0 - 20 %), one PNG."""
    finite = np.all(np.isfinite(photo), axis=-1)
    exposure = preview.auto_exposure(np.nan_to_num(photo), finite)
    panels = [preview.display_encode(np.nan_to_num(photo), exposure=exposure),
              preview.display_encode(image, exposure=exposure),
              np.where(mask[..., None], preview.viridis(np.nan_to_num(error) / ERROR_PREVIEW_MAX), 0.15)]
    gap = np.ones((photo.shape[0], 4, 3), dtype=np.float32)
    strip = np.concatenate([panels[0], gap, panels[1], gap, panels[2]], axis=1)
    path, _ = context.asset(f"{stem}_comparison.png")
    ldr.write_png(path, np.clip(np.rint(strip * 255.0), 0, 255).astype(np.uint8))
    return context.asset_dir / path.name


def _figures(entry: dict) -> dict:
    figures = {"view": entry["view"], "spp": entry["spp"], "resolution": list(entry["resolution"]),
               "samples_per_second": entry["samples_per_second"]}
    if "scores" in entry:
        figures["scores"] = {name: score.as_dict() for name, score in entry["scores"].items()}
    return figures


def _sky_line(lighting, sky, up_axis: str) -> str:
    if sky.observations == 0 or not np.isfinite(sky.weights[0]):
        return (f"lighting '{lighting.name}': no estimated surface the probe saw is lit by its unseen sky: the seen "
                "sky is continued smoothly")
    line = (f"lighting '{lighting.name}': unseen sky fitted to {sky.observations} patches of estimated triangles the "
            f"lighting measured (relative RMS irradiance residual {sky.residual:.1%}; nearest-seen extrapolation "
            f"{sky.residual_nearest:.1%}; smoothness {sky.weights[0]:g}, ridge {sky.weights[1]:g})")
    if sky.source_direction is not None:
        up = np.array([0.0, 0.0, 1.0]) if up_axis == "Z" else np.array([0.0, 1.0, 0.0])
        elevation = float(np.degrees(np.arcsin(np.clip(np.dot(sky.source_direction, up), -1.0, 1.0))))
        line += (f"; and a compact source the sphere did not see (a sun) towards {np.round(sky.source_direction, 3).tolist()} "
                 f"(world; {elevation:.1f}° above the horizon), irradiance "
                 f"{np.round(sky.source_irradiance, 3).tolist()} on a plane facing it, rendered as a directional light")
    return line


def _score_line(lighting, view_path: str, entry: dict) -> str:
    parts = []
    for name, score in entry["scores"].items():
        parts.append(f"{name} mean {score.mean_relative_error:.1%}, p95 {score.p95_relative_error:.1%}, "
                     f"PSNR {score.psnr:.1f} dB, per triangle {score.triangle_relative_error:.1%} "
                     f"(mean {score.triangle_mean_relative_error:.1%})")
    return f"lighting '{lighting.name}' vs photo {view_path}: " + "; ".join(parts)


# ------------------------------------------------------------------------------------------------
# authoring: the lighting VariantSet
# ------------------------------------------------------------------------------------------------

def _author(context: StageContext, lightings, renders: dict, environments: dict) -> None:
    stage = context.stage
    holder = variant_prim(stage)
    rigs = [l for l in lightings if l.kind == tokens.LIGHTING_KIND_RIG]
    _warn_local_rig_visibility(context, rigs)
    variant_set = holder.GetVariantSets().AddVariantSet(tokens.LIGHTING_VARIANT_SET)
    for lighting in lightings:
        variant_set.AddVariant(lighting.name)
        variant_set.SetVariantSelection(lighting.name)
        with variant_set.GetVariantEditContext():
            scope = UsdGeom.Scope.Define(stage, lighting_usd.lighting_scope(stage)).GetPrim()
            scope.ApplyAPI(tokens.LIGHTING_API)
            scope.CreateAttribute(tokens.LIGHTING_KIND, Sdf.ValueTypeNames.Token, custom=False,
                                  variability=Sdf.VariabilityUniform).Set(lighting.kind)
            scope.CreateRelationship(tokens.LIGHTING_SOURCE, custom=False).SetTargets([Sdf.Path(lighting.source)])
            if lighting.name in environments:
                lighting_usd.author_distant_lighting(stage, scope, *environments[lighting.name])
            UsdGeom.Scope.Define(stage, lighting_usd.renders_scope(stage))
            for entry in renders[lighting.name]:
                _author_render(stage, entry)
            for rig in rigs:
                if rig.source != lighting.source:
                    UsdGeom.Imageable(stage.GetPrimAtPath(rig.source)).CreateVisibilityAttr().Set(
                        UsdGeom.Tokens.invisible)
    relighting = [l for l in lightings if l.usage == tokens.USAGE_RELIGHT]
    variant_set.SetVariantSelection((relighting or lightings)[0].name)


def _author_render(stage: Usd.Stage, entry: dict) -> None:
    prim = UsdGeom.Scope.Define(stage, lighting_usd.renders_scope(stage).AppendChild(Sdf.Path(entry["view"]).name)).GetPrim()
    prim.ApplyAPI(tokens.RENDER_API)
    prim.CreateRelationship(tokens.RENDER_CAMERA, custom=False).SetTargets([Sdf.Path(entry["view"])])
    asset = Sdf.ValueTypeNames.Asset
    prim.CreateAttribute(tokens.RENDER_IMAGE, asset, custom=False).Set(Sdf.AssetPath(entry["image"]))
    prim.CreateAttribute(tokens.RENDER_PREVIEW, asset, custom=False).Set(Sdf.AssetPath(entry["preview"]))
    prim.CreateAttribute(tokens.RENDER_SPP, Sdf.ValueTypeNames.Int, custom=False).Set(int(entry["spp"]))
    prim.CreateAttribute(tokens.RENDER_RESOLUTION, Sdf.ValueTypeNames.Int2, custom=False).Set(
        Gf.Vec2i(*map(int, entry["resolution"])))
    if "scores" not in entry:
        return
    prim.CreateAttribute(tokens.SCORE_ERROR_IMAGE, asset, custom=False).Set(Sdf.AssetPath(entry["error_image"]))
    prim.CreateAttribute(tokens.SCORE_ERROR_PREVIEW, asset, custom=False).Set(Sdf.AssetPath(entry["error_preview"]))
    for surfaces, score in entry["scores"].items():
        values = {"meanRelativeError": score.mean_relative_error, "p95RelativeError": score.p95_relative_error,
                  "psnr": score.psnr}
        for figure in tokens.SCORE_FIGURES:
            if np.isfinite(values[figure]):
                prim.CreateAttribute(tokens.SCORE_FIGURE.format(surfaces=surfaces, figure=figure),
                                     Sdf.ValueTypeNames.Float, custom=False).Set(float(values[figure]))


def _warn_local_rig_visibility(context: StageContext, rigs) -> None:
    """A rig whose visibility is authored outside the variants cannot be hidden by them."""
    for rig in rigs:
        attribute = UsdGeom.Imageable(context.stage.GetPrimAtPath(rig.source)).GetVisibilityAttr()
        if attribute and attribute.HasAuthoredValue():
            context.logger.warning("relight: %s authors visibility: the 'lighting' variants cannot hide this rig in "
                                   "usdview (a local opinion beats a variant's); renders are not affected", rig.source)
