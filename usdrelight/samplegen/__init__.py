"""Synthetic captures with exact ground truth, in the usdrelight capture contract.

``SAMPLES`` maps a sample name to its generator ``generate(out_dir, *, seed=0, scale=1.0, spp=None,
quick=False, progress=None) -> Path`` (the path of the generated ``stage.usda``).
"""

from __future__ import annotations

from usdrelight.samplegen.room import generate_room

SAMPLES = {"room": generate_room}

__all__ = ["SAMPLES", "generate_room"]
