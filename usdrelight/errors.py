"""Exceptions of usdrelight.

One root exception; the library raises, the console tool catches and maps the class to an exit code:
``InputError`` (the user's data is wrong: exit 2) and everything else (a bug or an environment
problem: exit 1).
"""

from __future__ import annotations


class UsdRelightError(Exception):
    """Root of every error usdrelight raises on purpose."""

    exit_code = 1


class InputError(UsdRelightError):
    """The input is invalid: a prim, attribute or file is missing or wrong.

    The message names what (prim path, attribute or file), what is wrong and what to do.
    """

    exit_code = 2

    def __init__(self, message: str, *, where: str | None = None, fix: str | None = None):
        self.where = where
        self.fix = fix
        text = message
        if where:
            text = f"{where}: {text}"
        if fix:
            text = f"{text} -- {fix}"
        super().__init__(text)


class ImageError(InputError):
    """An image file is missing, unreadable, or has the wrong channels or colour space."""


class CaptureError(InputError):
    """The capture contract (probes, cameras, meshes) is violated."""


class CalibrationError(InputError):
    """A probe cannot be calibrated from its data (too few or degenerate correspondences...)."""


class StageOrderError(InputError):
    """A processing stage needs the output of an earlier stage that has not run."""


class EnvironmentProblem(UsdRelightError):
    """The environment cannot do what was asked (e.g. no usable LLVM for Mitsuba)."""


class UnsupportedShading(UsdRelightError):
    """A shading network the renderer cannot translate; callers fall back to a documented default."""
