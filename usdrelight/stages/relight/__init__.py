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
lighting, each defining ``RelightLighting``: what lights it as plain USD that any renderer reads
(usd/lighting_prims.py; for a probe the DomeLight of its distant radiance with the unseen sky
filled, the DistantLight of a sun the sphere did not see, the neutral surfaces as an emissive mesh
textured with the back-projected atlas and their source meshes hidden, an inactive ProbeDome), and
``RelightLighting/Renders/<view>`` (the renders and scores); every other rig and light hidden; the
selection (the first relighting probe, else the first lighting). Each variant's lighting is authored
first and its views are rendered from it through the bridge's generic UsdLux path, as
``usdrelight render`` and any other renderer see it.

This module orchestrates; each step is one module of this package: :mod:`.sky_estimate` (a probe
lighting's distant radiance, the unseen sky fitted), :mod:`.scoring` (renders on disk, scores
against the photographs) and :mod:`.authoring` (the ``lighting`` VariantSet). The renders
themselves are usdrelight/render/relight.py's.
"""

from __future__ import annotations

import numpy as np
from pxr import Usd, UsdGeom

from usdrelight.render import relight
from usdrelight.stages.context import StageContext, StageReport
from usdrelight.stages.parameters import Parameter, defaults
from usdrelight.usd import lighting as lighting_usd
from usdrelight.usd import tokens, triangle_ids
from usdrelight.stages.relight.authoring import author_lighting, author_renders, lighting_variants, select_default
from usdrelight.stages.relight.scoring import (read_photo, render_figures, render_resolution, score_line, score_render,
                                               write_render)
from usdrelight.stages.relight.sky_estimate import lighting_environment
from usdrelight.stages.unseen_sky import sky_line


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
    rigs = [lighting for lighting in lightings if lighting.kind == tokens.LIGHTING_KIND_RIG]
    variant_set = lighting_variants(context, lightings)
    step = context.steps(len(lightings) * len(views), "renders")
    for number, lighting in enumerate(lightings, 1):
        environment, sky = lighting_environment(stage, lighting, method=str(context.parameters["unseen_sky"]),
                                                seed=int(context.parameters["seed"]))
        if sky is not None:
            report.lines.append(sky_line(lighting, sky, UsdGeom.GetStageUpAxis(stage)))
        author_lighting(context, variant_set, lighting, environment, estimated, rigs)
        entries = []
        with lighting_usd.lighting_selected(stage, lighting.name):
            for view in views:
                scored = lighting.input_view == view.path
                spp = int(context.parameters["score_spp" if scored else "spp"])
                width, height = render_resolution(view.image_size, float(context.parameters["render_scale"]))
                step(f"lighting {number}/{len(lightings)} '{lighting.name}': {view.path} {width}x{height} @ {spp} spp")
                image, ids, samples_per_second = relight.render_lighting(
                    stage, lighting, view.path, width, height, spp, int(context.parameters["seed"]),
                    progress=step.detail, asset_resolver=context.staged_file)
                entry = {"view": view.path, "spp": spp, "resolution": (width, height),
                         "samples_per_second": samples_per_second}
                photo = read_photo(view, width, height) if scored else None
                entry.update(write_render(context, lighting, view.path, image, photo))
                if scored:
                    entry.update(score_render(context, lighting, view.path, image, photo, ids, estimated))
                    report.lines.append(score_line(lighting, view.path, entry))
                    report.previews += [entry["comparison_png"]] if entry.get("comparison_png") else []
                entries.append(entry)
        author_renders(context, variant_set, lighting, entries)
        report.figures[lighting.name] = {"kind": lighting.kind, "source": lighting.source,
                                         "renders": [render_figures(entry) for entry in entries]}
        if sky is not None and sky.source_direction is not None:  # the fitted sun (sky_fit.fit_unseen_sky)
            report.figures[lighting.name]["unseen_sun"] = {"direction": sky.source_direction.tolist(),
                                                           "irradiance": sky.source_irradiance.tolist()}
        rates = [entry["samples_per_second"] for entry in entries]
        report.lines.append(f"lighting '{lighting.name}' ({lighting.kind} {lighting.source}): {len(views)} view(s), "
                            f"{np.median(rates) / 1e6:.2f} M samples/s")
    step.close()
    select_default(variant_set, lightings)
    report.headline = f"{len(lightings)} lighting(s) x {len(views)} view(s) rendered"
    return report
