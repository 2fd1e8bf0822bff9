"""Authoring the relight stage's results: the VariantSet ``lighting`` on the default prim, one
variant per lighting (usd/lighting.py), its renders and scores, the other rigs hidden.
"""

from __future__ import annotations

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom

from usdrelight.stages.context import StageContext
from usdrelight.usd import lighting as lighting_usd
from usdrelight.usd import tokens
from usdrelight.usd.radiance_variants import variant_prim


def author_lightings(context: StageContext, lightings, renders: dict, environments: dict) -> None:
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
