"""Where the radiance stage's back-projection lives in USD, and how readers select a probe's.

The radiance stage authors, on the stage's default prim, a VariantSet ``relightRadiance`` with a
variant ``none`` (the default: the set as modelled) and one variant per probe. A probe's variant
defines its proxy meshes under ``/<defaultPrim>/RelightRadiance/<probe name>`` and hides the source
meshes they re-triangulate (they coincide: usdview would z-fight). The set lives on the default
prim, not on the RelightRadiance scope, because variant opinions can only reach prims below the
prim that holds the set.

Readers (the materials stage, the Mitsuba bridge) select a probe's variant in the stage's session
layer with :func:`probe_selected`, which restores the previous selection afterwards: nothing is
authored into any layer.
"""

from __future__ import annotations

import contextlib
from typing import Iterator

from pxr import Sdf, Usd

from usdrelight.usd import tokens


def variant_prim(stage: Usd.Stage) -> Usd.Prim:
    """The prim that holds the ``relightRadiance`` VariantSet (the default prim)."""
    default = stage.GetDefaultPrim()
    if default:
        return default
    roots = [p for p in stage.GetPseudoRoot().GetChildren() if p.IsDefined()]
    return roots[0] if roots else stage.GetPseudoRoot()


def proxy_root(stage: Usd.Stage) -> Sdf.Path:
    return variant_prim(stage).GetPath().AppendChild(tokens.RADIANCE_SCOPE)


def proxy_group(stage: Usd.Stage, probe_path: str) -> Sdf.Path:
    """Path of a probe's proxy meshes (they exist while its variant is selected)."""
    return proxy_root(stage).AppendChild(Sdf.Path(probe_path).name)


@contextlib.contextmanager
def probe_selected(stage: Usd.Stage, probe_path: str) -> Iterator[bool]:
    """Select the probe's radiance variant in the session layer for the duration of the block.

    Yields False (and changes nothing) when the stage has no such variant.
    """
    with variant_selected(stage, tokens.RADIANCE_VARIANT_SET, Sdf.Path(probe_path).name) as selected:
        yield selected


@contextlib.contextmanager
def variant_selected(stage: Usd.Stage, variant_set_name: str, variant_name: str) -> Iterator[bool]:
    """Select ``variant_name`` of the default prim's ``variant_set_name`` in the session layer for
    the duration of the block, then restore the previous session selection: nothing is authored
    into any layer on disk. Yields False (and changes nothing) when there is no such variant."""
    holder = variant_prim(stage)
    variant_set = holder.GetVariantSets().GetVariantSet(variant_set_name)
    if not variant_set or variant_name not in variant_set.GetVariantNames():
        yield False
        return
    session = stage.GetSessionLayer()
    spec = session.GetPrimAtPath(holder.GetPath())
    previous = spec.variantSelections.get(variant_set_name) if spec else None
    with Usd.EditContext(stage, session):
        variant_set.SetVariantSelection(variant_name)
    try:
        yield True
    finally:
        with Usd.EditContext(stage, session):
            if previous:
                variant_set.SetVariantSelection(previous)
            else:
                variant_set.ClearVariantSelection()
