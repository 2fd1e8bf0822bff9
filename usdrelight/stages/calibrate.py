"""Placeholder until the calibration stage lands (replaced in the same session)."""
NAME = "calibrate"
LAYER = "calibration.usda"
REQUIRES = ()
DEFAULTS = {"seed": 0, "preview": False}


def run(context):
    raise NotImplementedError("calibrate stage is not implemented yet")
