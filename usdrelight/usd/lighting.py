"""Lightings for relit renders (paper section 5.4) and the ``lighting`` VariantSet that holds them.

A *lighting* is what lights the estimated scene in a relit render. Three kinds of novel or captured
illumination, two ways to render them:

* ``probe`` -- a RelightLightProbe: a capture condition (``relight:usage = "estimate"``: the model
  re-renders its own inputs) or a relighting probe (``"relight"``: the novel light of section 5.4).
  Neutral surfaces emit the probe's back-projected radiance, the probe's distant radiance is the
  environment, estimated surfaces reflect it with their estimated albedo.
* ``rig`` -- a prim with ``RelightLightingRigAPI`` grouping UsdLux lights authored by the user
  (RectLight, DomeLight with a latlong HDRI, ...). Only that rig's lights shine; neutral surfaces
  reflect with their authored UsdPreviewSurface, or the bridge's default diffuse.

A lighting is named after its source prim (names must be unique). The relight stage authors, on the
default prim, the VariantSet ``lighting`` with one variant per lighting. Everything that varies per
lighting is authored *inside* the variants only, because a local opinion (even in a weaker layer)
beats a variant opinion (USD's strength ordering: local before variants):

* ``/<default>/RelightLighting`` (Scope, RelightLightingAPI): ``relight:lighting:kind`` and
  ``relight:lighting:source``; for a probe, its distant radiance with the unseen sky filled
  (``relight:lighting:distantRadiance``, an EXR; ``relight:lighting:unseenSky``) and the compact
  source the sphere did not see as the UsdLux DistantLight ``RelightLighting/UnseenSource``
  (:class:`DistantLighting`);
* ``/<default>/RelightLighting/Renders/<view>`` (Scope, RelightRenderAPI): the rendered input views
  and their scores;
* ``visibility = "invisible"`` on every rig that is not the variant's (so usdview shows only the
  selected rig's lights).

Readers select a lighting in the session layer with :func:`lighting_selected` (nothing is authored).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Iterator

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux

from usdrelight.errors import InputError, StageOrderError
from usdrelight.usd import tokens
from usdrelight.usd.radiance_variants import variant_prim, variant_selected


@dataclass(frozen=True)
class Lighting:
    name: str  # the variant name = the source prim's name
    kind: str  # tokens.LIGHTING_KIND_PROBE or tokens.LIGHTING_KIND_RIG
    source: str  # path of the RelightLightProbe or of the rig prim
    input_view: str | None = None  # a camera photographed under this lighting (scored against)
    usage: str | None = None  # a probe's relight:usage


def _target(prim: Usd.Prim, name: str) -> str | None:
    relationship = prim.GetRelationship(name)
    targets = relationship.GetTargets() if relationship else []
    return str(targets[0]) if targets else None


def find_lightings(stage: Usd.Stage) -> list[Lighting]:
    """Every lighting the stage defines: its probes (stage order), then its rigs."""
    probes, rigs = [], []
    for prim in Usd.PrimRange(stage.GetPseudoRoot()):
        if prim.GetTypeName() == tokens.LIGHT_PROBE:
            usage = prim.GetAttribute(tokens.USAGE).Get() if prim.GetAttribute(tokens.USAGE) else tokens.USAGE_ESTIMATE
            probes.append(Lighting(prim.GetName(), tokens.LIGHTING_KIND_PROBE, str(prim.GetPath()),
                                   _target(prim, tokens.INPUT_VIEW_REL), str(usage)))
        elif prim.HasAPI(tokens.LIGHTING_RIG_API):
            rigs.append(Lighting(prim.GetName(), tokens.LIGHTING_KIND_RIG, str(prim.GetPath()),
                                 _target(prim, tokens.INPUT_VIEW_REL)))
    lightings = probes + rigs
    seen: dict[str, str] = {}
    for lighting in lightings:
        if lighting.name in seen:
            raise InputError(f"two lightings are named '{lighting.name}' ({seen[lighting.name]} and "
                             f"{lighting.source}): the 'lighting' variants are named after the probe or rig prim",
                             where=lighting.source, fix="rename one of the prims")
        seen[lighting.name] = lighting.source
    return lightings


def authored_lightings(stage: Usd.Stage) -> list[str]:
    """Names of the ``lighting`` variants on the default prim (empty before the relight stage)."""
    variant_set = variant_prim(stage).GetVariantSets().GetVariantSet(tokens.LIGHTING_VARIANT_SET)
    return list(variant_set.GetVariantNames()) if variant_set else []


def lighting_scope(stage: Usd.Stage) -> Sdf.Path:
    return variant_prim(stage).GetPath().AppendChild(tokens.LIGHTING_SCOPE)


def renders_scope(stage: Usd.Stage) -> Sdf.Path:
    return lighting_scope(stage).AppendChild(tokens.LIGHTING_RENDERS_SCOPE)


@contextlib.contextmanager
def lighting_selected(stage: Usd.Stage, name: str) -> Iterator[Lighting]:
    """Select the ``lighting`` variant ``name`` in the session layer for the block; yields it.

    Raises InputError (naming the valid lightings) when there is no such variant.
    """
    names = authored_lightings(stage)
    if name not in names:
        where = stage.GetRootLayer().identifier
        if not names:
            raise InputError("the stage has no 'lighting' variants", where=where,
                             fix="run 'usdrelight process' (relight stage) and open its result.usda")
        raise InputError(f"unknown lighting '{name}'", where=where, fix=f"choose one of: {', '.join(names)}")
    with variant_selected(stage, tokens.LIGHTING_VARIANT_SET, name):
        yield read_selected_lighting(stage, name)


def read_selected_lighting(stage: Usd.Stage, name: str) -> Lighting:
    """The lighting the current ``lighting`` variant describes (its RelightLighting scope)."""
    scope = stage.GetPrimAtPath(lighting_scope(stage))
    kind = scope.GetAttribute(tokens.LIGHTING_KIND).Get() if scope and scope.GetAttribute(tokens.LIGHTING_KIND) else None
    source = _target(scope, tokens.LIGHTING_SOURCE) if scope else None
    if kind not in (tokens.LIGHTING_KIND_PROBE, tokens.LIGHTING_KIND_RIG) or source is None:
        raise InputError(f"the lighting variant '{name}' does not say what lights it ({tokens.LIGHTING_KIND} / "
                         f"{tokens.LIGHTING_SOURCE} missing on {lighting_scope(stage)})",
                         where=stage.GetRootLayer().identifier, fix="rerun 'usdrelight process --force --stages relight'")
    source_prim = stage.GetPrimAtPath(source)
    if not source_prim:
        raise InputError(f"lighting '{name}': its source {source} is not on the stage",
                         where=stage.GetRootLayer().identifier, fix="rerun the relight stage")
    usage = source_prim.GetAttribute(tokens.USAGE).Get() if source_prim.GetAttribute(tokens.USAGE) else None
    return Lighting(name, str(kind), source, _target(source_prim, tokens.INPUT_VIEW_REL), usage)


# ------------------------------------------------------------------------------------------------
# a probe lighting's distant radiance, as the relight stage authors it in the variant
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class DistantLighting:
    """A probe lighting's distant radiance in every direction: what the relight stage estimates once
    per lighting, authors in the lighting's variant (:func:`author_distant_lighting`), and every
    render under the lighting reads (:func:`read_distant_lighting`).

    radiance : (H, 2H, 3) float32 lat-long radiance (stage axes, the probe's convention,
        render/bridge.distant_environment): the directions the sphere saw as distant as it saw
        them, the others filled by ``method``
    method : ``"fit"`` (fitted to the estimated surfaces the sphere saw lit) or ``"nearest"`` (the
        nearest seen radiance)
    source_direction : (3,) unit world direction towards a compact source the sphere did not see
        (a sun), None where there is none; source_irradiance : (3,) its RGB irradiance on a plane
        facing it (radiance integrated over its solid angle)
    """

    radiance: np.ndarray
    method: str
    source_direction: np.ndarray | None = None
    source_irradiance: np.ndarray | None = None


def author_distant_lighting(stage: Usd.Stage, scope: Usd.Prim, lighting: DistantLighting, asset: str) -> None:
    """Author ``lighting`` on a variant's RelightLighting ``scope`` (call inside the variant's edit
    context): ``relight:lighting:distantRadiance`` (the EXR at ``asset``, written by the caller),
    ``relight:lighting:unseenSky`` (the method), and the compact source as the UsdLux DistantLight
    ``<scope>/UnseenSource``: ``normalize = 1`` (intensity × color is the irradiance on a plane
    facing it, whatever the angle), angle 0 (a point-like source), its local -Z along the light's
    travel (its +Z towards the source) in the scope's frame."""
    scope.CreateAttribute(tokens.LIGHTING_DISTANT_RADIANCE, Sdf.ValueTypeNames.Asset, custom=False).Set(
        Sdf.AssetPath(asset))
    scope.CreateAttribute(tokens.LIGHTING_UNSEEN_SKY, Sdf.ValueTypeNames.Token, custom=False,
                          variability=Sdf.VariabilityUniform).Set(lighting.method)
    if lighting.source_direction is None or not np.any(np.asarray(lighting.source_irradiance) > 0):
        return
    light = UsdLux.DistantLight.Define(stage, scope.GetPath().AppendChild(tokens.LIGHTING_UNSEEN_SOURCE))
    irradiance = np.asarray(lighting.source_irradiance, dtype=np.float64)
    peak = float(irradiance.max())
    light.CreateIntensityAttr().Set(peak)
    light.CreateColorAttr().Set(Gf.Vec3f(*(irradiance / peak).tolist()))
    light.CreateNormalizeAttr().Set(True)
    light.CreateAngleAttr().Set(0.0)
    parent = _world_rotation_scale(scope)
    local_z = np.linalg.solve(parent, np.asarray(lighting.source_direction, dtype=np.float64))
    local_z /= np.linalg.norm(local_z)
    helper = np.array([1.0, 0.0, 0.0]) if abs(local_z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    local_x = np.cross(helper, local_z)
    local_x /= np.linalg.norm(local_x)
    matrix = np.eye(4)
    matrix[:3, 0], matrix[:3, 1], matrix[:3, 2] = local_x, np.cross(local_z, local_x), local_z
    light.MakeMatrixXform().Set(Gf.Matrix4d(matrix.T.tolist()))  # Gf is row-vector: the transpose


def read_distant_lighting(stage: Usd.Stage, lighting: Lighting) -> DistantLighting | None:
    """The distant radiance the relight stage authored for the selected probe ``lighting`` (its
    RelightLighting scope, :func:`author_distant_lighting`); None for a rig.

    Raises StageOrderError where a probe lighting has none (a stage relit by an older version),
    InputError where its EXR is missing.
    """
    from usdrelight.io.exr import read_exr

    if lighting.kind != tokens.LIGHTING_KIND_PROBE:
        return None
    scope = stage.GetPrimAtPath(lighting_scope(stage))
    attribute = scope.GetAttribute(tokens.LIGHTING_DISTANT_RADIANCE) if scope else None
    asset = attribute.Get() if attribute else None
    if asset is None or not asset.path:
        raise StageOrderError(f"lighting '{lighting.name}' has no {tokens.LIGHTING_DISTANT_RADIANCE}: the stage "
                              "was relit by an older usdrelight", where=str(lighting_scope(stage)),
                              fix="run 'usdrelight process --force' on the capture (the relight stage estimates it)")
    if not asset.resolvedPath:
        raise InputError(f"the distant radiance {asset.path} was not found", where=str(lighting_scope(stage)),
                         fix="keep the relight stage's output folder beside its layer, or run 'usdrelight process'")
    radiance = read_exr(asset.resolvedPath).rgb().astype(np.float32)
    method = scope.GetAttribute(tokens.LIGHTING_UNSEEN_SKY).Get() or "fit"
    prim = stage.GetPrimAtPath(scope.GetPath().AppendChild(tokens.LIGHTING_UNSEEN_SOURCE))
    if not prim or not prim.IsA(UsdLux.DistantLight):
        return DistantLighting(radiance, str(method))
    light = UsdLux.DistantLight(prim)
    towards = _world_rotation_scale(prim) @ np.array([0.0, 0.0, 1.0])
    irradiance = (float(light.GetIntensityAttr().Get()) * 2.0 ** float(light.GetExposureAttr().Get() or 0.0)
                  * np.asarray(light.GetColorAttr().Get(), dtype=np.float64))
    return DistantLighting(radiance, str(method), towards / np.linalg.norm(towards), irradiance)


def _world_rotation_scale(prim: Usd.Prim) -> np.ndarray:
    """(3, 3) the linear part of the prim's local-to-world transform (column vectors)."""
    matrix = UsdGeom.Imageable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default())
    return np.array(matrix, dtype=np.float64).T[:3, :3]
