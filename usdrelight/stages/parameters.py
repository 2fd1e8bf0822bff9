"""A processing stage's parameters, declared once: name, default and what it does.

Each stage module declares ``PARAMETERS = {name: Parameter(default, help)}``; the runner takes
``DEFAULTS`` (:func:`defaults`) and ``--param STAGE.NAME=VALUE`` overrides it; ``usdrelight
params`` prints :func:`describe`'s table. Docstrings and docs name the parameters and point here
instead of repeating their values.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from types import ModuleType
from typing import Any


@dataclass(frozen=True)
class Parameter:
    """One parameter of a stage: its ``default`` value and a one-line ``help`` (units included)."""

    default: Any
    help: str


def defaults(parameters: dict[str, Parameter]) -> dict[str, Any]:
    """{name: default} of a stage's ``PARAMETERS``."""
    return {name: parameter.default for name, parameter in parameters.items()}


def describe(modules: list[ModuleType]) -> list[str]:
    """One line per parameter of the stage ``modules``: ``stage.name=default  help``, aligned, the
    default written as ``--param`` reads it (JSON, a string as it is)."""
    rows = [(f"{module.NAME}.{name}={as_typed(parameter.default)}", parameter.help)
            for module in modules for name, parameter in getattr(module, "PARAMETERS", {}).items()]
    width = max((len(left) for left, _ in rows), default=0)
    return [f"{left:<{width}}  {help_text}" for left, help_text in rows]


def as_typed(value: Any) -> str:
    """``value`` as it is typed after ``--param STAGE.NAME=``: JSON (``true``, ``0.1``), a string as it is."""
    return value if isinstance(value, str) else json.dumps(value)
