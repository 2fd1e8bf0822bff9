"""The README's minimal capture example is a valid capture (documentation that cannot rot)."""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
from pxr import Usd

from usdrelight.io.exr import write_exr
from usdrelight.usd.capture import read_capture
from usdrelight.usd.validate import validate

README = Path(__file__).resolve().parents[1] / "README.md"


def _example_layers() -> dict[str, str]:
    blocks = re.findall(r"```usda\n(.*?)```", README.read_text(), flags=re.S)
    layers = {}
    for block in blocks:
        name = re.search(r'doc = "([\w.]+\.usda):', block)
        assert name, "each README usda block names its file in its doc string"
        layers[name.group(1)] = block
    return layers


def test_readme_minimal_capture_is_valid(tmp_path):
    layers = _example_layers()
    assert set(layers) == {"stage.usda", "geometry.usda", "capture.usda"}
    for name, text in layers.items():
        (tmp_path / name).write_text(text)
    (tmp_path / "images").mkdir()
    write_exr(tmp_path / "images" / "view.exr", np.full((32, 48, 3), 0.5, np.float32))
    write_exr(tmp_path / "images" / "probe.exr", np.full((400, 400, 3), 0.5, np.float32))
    capture = read_capture(Usd.Stage.Open(os.fspath(tmp_path / "stage.usda")))
    assert len(capture.probes) == 1 and len(capture.views) == 1 and len(capture.meshes) == 1
    assert capture.probes[0].scene_points.shape == (6, 3)
    assert [f for f in validate(tmp_path / "stage.usda") if f.severity == "error"] == []
