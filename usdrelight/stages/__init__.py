"""Processing stages, one module each, in pipeline order.

Each stage module defines ``NAME``, ``LAYER`` (file name of the layer it authors), ``REQUIRES``
(names of stages whose layers it reads), ``DEFAULTS`` (its parameters) and one entry point
``run(context: StageContext) -> StageReport``. Stages never import each other: they communicate
through the USD attributes named in ``usdrelight/usd/tokens.py``.
"""

#: Pipeline order (foundation -> calibration -> radiance -> reflectance -> relight).
STAGE_MODULES = (
    "usdrelight.stages.calibrate",
    "usdrelight.stages.radiance",
    "usdrelight.stages.materials",
    "usdrelight.stages.relight",
)
