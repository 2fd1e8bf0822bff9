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
  ``relight:lighting:source``;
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

from pxr import Sdf, Usd

from usdrelight.errors import InputError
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
