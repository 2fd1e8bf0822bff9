"""Register the usdRelight codeless schemas with USD's plugin system.

Must run before USD's schema registry is first built (first typed DefinePrim, first stage opened
with typed prims, or first ``Usd.SchemaRegistry()``): ``usdrelight/__init__.py`` calls
:func:`register_schemas` on import, so importing any part of usdrelight is enough. Readers outside
our Python (a usdview) use ``PXR_PLUGINPATH_NAME=<repo>/schemas`` instead; both ways may be active
at once, registration is idempotent.
"""

from __future__ import annotations

import os
from pathlib import Path

#: The schema folder: a source checkout (or editable install) keeps it at the repository top level;
#: a wheel carries a copy inside the package (see pyproject's package-dir mapping).
_REPO_SCHEMA_DIR = Path(__file__).resolve().parents[2] / "schemas" / "usdRelight"
_PACKAGED_SCHEMA_DIR = Path(__file__).resolve().parents[1] / "_schemas" / "usdRelight"
SCHEMA_DIR = _REPO_SCHEMA_DIR if _REPO_SCHEMA_DIR.is_dir() else _PACKAGED_SCHEMA_DIR

_registered = False


def register_schemas() -> None:
    """Register ``SCHEMA_DIR`` with ``Plug.Registry`` (idempotent)."""
    global _registered
    if _registered:
        return
    from pxr import Plug

    registry = Plug.Registry()
    if registry.GetPluginWithName("usdRelight") is None:
        registry.RegisterPlugins(os.fspath(SCHEMA_DIR))
    _registered = True


def schemas_registered() -> bool:
    """True when USD's schema registry knows RelightLightProbe."""
    from pxr import Usd

    return bool(Usd.SchemaRegistry().FindConcretePrimDefinition("RelightLightProbe"))
