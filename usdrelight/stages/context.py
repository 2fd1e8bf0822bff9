"""What the runner hands a processing stage, and what the stage hands back."""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, TypeVar

from pxr import Sdf, Usd

from usdrelight import progress as console_progress
from usdrelight.usd.capture import Capture
from usdrelight.usd.layers import relative_asset_path

T = TypeVar("T")


@dataclass
class StageReport:
    """A stage's summary: one line per item for the console, numbers for the API."""

    lines: list[str] = field(default_factory=list)
    headline: str = ""  # one line for the end-of-run summary (default: the first of ``lines``)
    figures: dict[str, Any] = field(default_factory=dict)
    previews: list[Path] = field(default_factory=list)  # final paths of PNG previews


@dataclass
class StageContext:
    """Inputs and outputs of one stage run.

    ``stage`` composes this stage's (still empty) output layer over the layers of the earlier
    stages and the user's stage; its edit target is ``layer``, so the Usd API authors into the
    output layer while reads see everything composed. Asset files are written into
    ``staging_dir`` and referenced from the layer as if they were already in ``asset_dir``; the
    runner moves them there when it publishes the layer.
    """

    name: str
    stage: Usd.Stage
    capture: Capture
    layer: Sdf.Layer
    layer_path: Path  # where the layer will be published
    asset_dir: Path  # where its assets will be published
    staging_dir: Path  # where the stage writes its assets now
    parameters: dict[str, Any]
    logger: logging.Logger
    _counted: list[console_progress.Steps] = field(default_factory=list, repr=False)  # open steps(), innermost last

    def asset(self, file_name: str) -> tuple[Path, str]:
        """(path to write now, asset path to author in the layer) for an output file."""
        self.staging_dir.mkdir(parents=True, exist_ok=True)
        return self.staging_dir / file_name, relative_asset_path(self.asset_dir / file_name, self.layer_path)

    def staged_file(self, asset) -> str | None:
        """The file an asset path authored in this stage's layer (by :meth:`asset`) names while the
        stage runs (it lies in ``staging_dir`` until publication); None for any other asset path
        (render/conversion.assets_resolved_by takes this as its resolver)."""
        path = getattr(asset, "path", asset)
        if not path or os.path.isabs(path):
            return None
        try:
            relative = (self.layer_path.parent / path).resolve().relative_to(self.asset_dir.resolve())
        except ValueError:
            return None
        staged = self.staging_dir / relative
        return os.fspath(staged) if staged.is_file() else None

    def progress(self, message: str) -> None:
        """Free text about the work in hand: a note on the innermost open :meth:`steps` (shown on its
        bar, or logged as a line), else an INFO line."""
        if self._counted:
            self._counted[-1].note(message)
        else:
            self.logger.info("%s: %s", self.name, message)

    def steps(self, total: int, description: str) -> console_progress.Steps:
        """Counted work: ``step = context.steps(len(probes), "probes")``, then ``step(probe.path)``
        as each item starts. A bar on a terminal, plain lines otherwise
        (:func:`usdrelight.progress.start`). While it is open, :meth:`progress` messages are notes
        on its current item. Closed by ``step.close()``, by leaving a ``with`` block, or when the
        stage ends; closing it closes the work opened inside it too."""
        counter = console_progress.start(total, description, logger=self.logger, prefix=f"{self.name}: ")
        depth = len(self._counted)
        self._counted.append(counter)
        counter.on_close(lambda: self._close_from(depth))  # runs first: the work inside it, then its bar
        return counter

    def track(self, items: Iterable[T], description: str, label: Callable[[T], str] | None = None) -> Iterator[T]:
        """``items`` (a sized iterable), counted as :meth:`steps`; ``label(item)`` names each one.
        The count ends when the loop does (exhausted, left by ``break``, or by an exception)."""
        items = items if hasattr(items, "__len__") else list(items)
        with self.steps(len(items), description) as step:
            for item in items:
                step(label(item) if label is not None else "")
                yield item

    def close_progress(self) -> None:
        """Close every open :meth:`steps` (the runner calls it when the stage ends)."""
        self._close_from(0)

    def _close_from(self, depth: int) -> None:
        while len(self._counted) > depth:
            self._counted.pop().close()
