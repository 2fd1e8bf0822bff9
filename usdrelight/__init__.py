"""usdrelight: relightable assets from photographs and mirror-sphere lightprobes, in USD.

Importing the package registers the usdRelight USD schemas (before any stage is opened).
The pipeline API mirrors the command line: :func:`process`, :func:`validate`.
"""

from usdrelight.usd.plugin import register_schemas as _register_schemas

__version__ = "0.1.0"

_register_schemas()

__all__ = ["__version__", "process", "validate"]


def __getattr__(name: str):
    # Lazy: ``import usdrelight.optics`` must stay cheap and free of the pipeline's imports.
    if name == "process":
        from usdrelight.pipeline import process

        return process
    if name == "validate":
        from usdrelight.usd.validate import validate

        return validate
    raise AttributeError(f"module 'usdrelight' has no attribute {name!r}")
