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
    variant_set = variant_prim(stage).GetVariantSets().GetVariantSet(tokens.RADIANCE_VARIANT_SET)
    name = Sdf.Path(probe_path).name
    if not variant_set or name not in variant_set.GetVariantNames():
        yield False
        return
    session = stage.GetSessionLayer()
    spec = session.GetPrimAtPath(variant_prim(stage).GetPath())
    previous = spec.variantSelections.get(tokens.RADIANCE_VARIANT_SET) if spec else None
    with Usd.EditContext(stage, session):
        variant_set.SetVariantSelection(name)
    try:
        yield True
    finally:
        with Usd.EditContext(stage, session):
            if previous:
                variant_set.SetVariantSelection(previous)
            else:
                variant_set.ClearVariantSelection()
