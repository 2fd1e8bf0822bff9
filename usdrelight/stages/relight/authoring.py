"""Authoring the relight stage's results: the VariantSet ``lighting`` on the default prim, one
variant per lighting (usd/lighting.py) holding what lights it as plain USD (usd/lighting_prims.py),
its renders and scores, and every other light hidden.

A variant's lighting is authored before its views are rendered (:func:`author_lighting`), and the
renders read it back through the bridge like any USD renderer (render/relight.py); the renders and
scores follow (:func:`author_renders`).
"""

from __future__ import annotations

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom

from usdrelight.io.exr import write_exr
from usdrelight.stages.context import StageContext
from usdrelight.usd import lighting as lighting_usd
from usdrelight.usd import lighting_prims, radiance_outputs, tokens
from usdrelight.usd.capture import world_pose
from usdrelight.usd.radiance_variants import variant_prim


def lighting_variants(context: StageContext, lightings) -> Usd.VariantSet:
    """The ``lighting`` VariantSet on the default prim with one (empty) variant per lighting."""
    _warn_local_light_visibility(context, lightings)
    variant_set = variant_prim(context.stage).GetVariantSets().AddVariantSet(tokens.LIGHTING_VARIANT_SET)
    for lighting in lightings:
        variant_set.AddVariant(lighting.name)
    return variant_set


def author_lighting(context: StageContext, variant_set: Usd.VariantSet, lighting, environment, estimated,
                    rigs) -> None:
    """Author, inside ``lighting``'s variant, what lights the scene (the module docstring of
    usd/lighting_prims.py): the RelightLighting scope (kind, source); for a probe its distant
    radiance (``environment``, a DistantLighting: EXR + DomeLight, the sun as a DistantLight), its
    neutral surfaces (``estimated`` (T,) bool: the others) as one emissive mesh textured with the
    filled atlas, their source meshes hidden, and its inactive ProbeDome; the other ``rigs`` and
    every light not under the lighting's own root hidden. Writes the textures as the stage's assets."""
    stage = context.stage
    variant_set.SetVariantSelection(lighting.name)
    with variant_set.GetVariantEditContext():
        lighting_prims.keep_mesh_order(stage)
        scope_path = lighting_usd.lighting_scope(stage)
        scope = UsdGeom.Scope.Define(stage, scope_path).GetPrim()
        scope.ApplyAPI(tokens.LIGHTING_API)
        scope.CreateAttribute(tokens.LIGHTING_KIND, Sdf.ValueTypeNames.Token, custom=False,
                              variability=Sdf.VariabilityUniform).Set(lighting.kind)
        scope.CreateRelationship(tokens.LIGHTING_SOURCE, custom=False).SetTargets([Sdf.Path(lighting.source)])
        own_root = lighting.source if lighting.kind == tokens.LIGHTING_KIND_RIG else str(scope_path)
        others = [rig.source for rig in rigs if rig.source != lighting.source]
        for rig in others:
            UsdGeom.Imageable(stage.GetPrimAtPath(rig)).CreateVisibilityAttr().Set(UsdGeom.Tokens.invisible)
        lighting_prims.hide_other_lights(stage, [own_root, *others])
        if lighting.kind == tokens.LIGHTING_KIND_PROBE:
            _author_probe_lighting(context, lighting, environment, estimated)
    variant_set.ClearVariantSelection()  # later lightings' estimates read the stage without this variant


def _author_probe_lighting(context: StageContext, lighting, environment, estimated) -> None:
    """A probe lighting's DomeLight, sun, NeutralRadiance and ProbeDome (inside its variant)."""
    stage = context.stage
    scope_path = lighting_usd.lighting_scope(stage)
    scope = stage.GetPrimAtPath(scope_path)
    path, asset = context.asset(f"{lighting.name}_distant_radiance.exr")
    write_exr(path, environment.radiance)
    lighting_usd.author_distant_lighting(stage, scope, environment, asset)
    if float(np.max(environment.radiance, initial=0.0)) > 0.0:  # a closed room has no sky: no dome
        lighting_prims.author_dome(stage, scope_path.AppendChild(tokens.LIGHTING_DISTANT_LIGHT), asset,
                                   tokens.LIGHTING_ROLE_DISTANT)
    unseen = stage.GetPrimAtPath(scope_path.AppendChild(tokens.LIGHTING_UNSEEN_SOURCE))
    if unseen:
        lighting_prims.apply_role(unseen, tokens.LIGHTING_ROLE_UNSEEN_SOURCE)
    probe = radiance_outputs.probe_prim(stage, lighting.source)
    neutral = ~np.asarray(estimated, dtype=bool)
    if neutral.any():
        ids, corners, st = radiance_outputs.proxy_triangles(stage, lighting.source, np.flatnonzero(neutral))
        path, atlas_asset = context.asset(f"{lighting.name}_neutral_radiance.exr")
        write_exr(path, radiance_outputs.filled_atlas_radiance(probe))
        lighting_prims.author_neutral_radiance(stage, scope_path.AppendChild(tokens.LIGHTING_NEUTRAL_RADIANCE),
                                               lighting_prims.NeutralSurfaces(ids, corners, st), atlas_asset)
        shown = np.zeros_like(neutral)
        shown[ids] = True
        lighting_prims.hide_neutral_sources(stage, shown)
    path, probe_asset = context.asset(f"{lighting.name}_probe_latlong.exr")
    write_exr(path, radiance_outputs.probe_latlong(stage, lighting.source))
    lighting_prims.author_dome(stage, scope_path.AppendChild(tokens.LIGHTING_PROBE_DOME), probe_asset,
                               tokens.LIGHTING_ROLE_PROBE_DOME, active=False, translation=world_pose(probe)[1])


def author_renders(context: StageContext, variant_set: Usd.VariantSet, lighting, entries: list[dict]) -> None:
    """The renders and scores of ``lighting``'s views, inside its variant."""
    stage = context.stage
    variant_set.SetVariantSelection(lighting.name)
    with variant_set.GetVariantEditContext():
        UsdGeom.Scope.Define(stage, lighting_usd.renders_scope(stage))
        for entry in entries:
            _author_render(stage, entry)
    variant_set.ClearVariantSelection()


def select_default(variant_set: Usd.VariantSet, lightings) -> None:
    """The selection: the first relighting probe, else the first lighting."""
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


def _warn_local_light_visibility(context: StageContext, lightings) -> None:
    """A light whose visibility is authored outside the variants cannot be hidden by them."""
    from pxr import UsdLux

    from usdrelight.usd.capture import scene_prims

    for prim in scene_prims(context.stage.GetPseudoRoot()):
        if not (prim.HasAPI(UsdLux.LightAPI) or prim.HasAPI(tokens.LIGHTING_RIG_API)):
            continue
        attribute = UsdGeom.Imageable(prim).GetVisibilityAttr()
        if attribute and attribute.HasAuthoredValue():
            context.logger.warning("relight: %s authors visibility: the 'lighting' variants cannot hide it (a local "
                                   "opinion beats a variant's), so it shines in every lighting", prim.GetPath())
