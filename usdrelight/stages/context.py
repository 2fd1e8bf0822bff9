"""What the runner hands a processing stage, and what the stage hands back."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pxr import Sdf, Usd

from usdrelight.usd.capture import Capture
from usdrelight.usd.layers import relative_asset_path


@dataclass
class StageReport:
    """A stage's summary: one line per item for the console, numbers for the API."""

    lines: list[str] = field(default_factory=list)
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

    def asset(self, file_name: str) -> tuple[Path, str]:
        """(path to write now, asset path to author in the layer) for an output file."""
        self.staging_dir.mkdir(parents=True, exist_ok=True)
        return self.staging_dir / file_name, relative_asset_path(self.asset_dir / file_name, self.layer_path)

    def progress(self, message: str) -> None:
        self.logger.info("%s: %s", self.name, message)
