"""Synthetic captures with exact ground truth, in the usdrelight capture contract.

``SAMPLES`` maps a sample name to its generator ``generate(out_dir, *, seed=0, scale=1.0, spp=None,
quick=False, progress=None) -> Path`` (the path of the generated ``stage.usda``). ``room`` is the
committed sample (:func:`generate_room`, a fixed layout: the seed moves only the spheres and
cameras); the other names are the family of variants of :mod:`usdrelight.samplegen.family`
(``chrome``, ``closed``, ``locked-off``, ``daylight``, ``hidden-surface``, ``curved``), whose seed also draws
the room's size, box, window and probe framing, and whose generators take ``locked_off`` (one
input-view pose for every condition; None: the variant's default). Every generator, ``room``'s
included, takes the capture options ``units`` ("m" | "cm"), ``up_axis`` ("Y" | "Z") and
``ldr_views`` (False | True | "png" | "jpeg"): the same room authored in centimetres, Z-up, or with
8-bit input views (:func:`generate_room`). ``VARIANTS`` describes each name in one line
(``usdrelight sample --list``).
"""

from __future__ import annotations

from usdrelight.samplegen.family import VARIANTS, variant_generators
from usdrelight.samplegen.room import generate_room

SAMPLES = {"room": generate_room, **variant_generators()}

__all__ = ["SAMPLES", "VARIANTS", "generate_room"]
