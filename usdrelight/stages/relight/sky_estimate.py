"""A probe lighting's distant radiance in every direction: the sphere's, and the unseen sky fitted
(paper sections 4.4, 5.2.1) -- the relight stage's estimate, authored in the lighting's variant.

:func:`lighting_environment` makes it (``unseen_sky``: ``fit`` or ``nearest``); the fit is
stages/unseen_sky.unseen_sky, which the materials stage's ``unseen_sky`` option fits too.
"""

from __future__ import annotations

import numpy as np
from pxr import Usd

from usdrelight.errors import InputError
from usdrelight.render import relight
from usdrelight.stages.unseen_sky import unseen_sky
from usdrelight.usd import radiance_outputs, tokens
from usdrelight.usd.lighting import DistantLighting, Lighting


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
