"""The layered stage runner: layers, provenance, skip-if-unchanged, --force, atomicity, relocation."""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from pxr import Sdf, Usd

import usdrelight
from usdrelight import cli
from usdrelight.pipeline import KILL_BEFORE_PUBLISH_ENV, process
from usdrelight.usd import tokens
from usdrelight.usd.layers import get_provenance, layer_content_digest
from usdrelight.usd.validate import validate


def _tree_digest(folder: Path) -> dict[str, str]:
    return {os.fspath(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _layer_digest(path: Path) -> str:
    return layer_content_digest(Sdf.Layer.OpenAsAnonymous(os.fspath(path)))


def test_process_writes_stage_layers_and_result_without_touching_the_stage(sample_copy):
    before = _tree_digest(sample_copy.parent)
    out = sample_copy.parent / "out"
    result = process(sample_copy, out)
    # the user's files are unchanged; everything new is inside OUTDIR
    after = {k: v for k, v in _tree_digest(sample_copy.parent).items() if not k.startswith("out")}
    assert after == before
    assert result.result_path == out / "result.usda"
    result_layer = Sdf.Layer.FindOrOpen(os.fspath(result.result_path))
    assert list(result_layer.subLayerPaths) == ["./relight.usda", "./materials.usda", "./radiance.usdc",
                                                 "./calibration.usda", "../stage.usda"]
    assert result_layer.pseudoRoot.GetInfo("upAxis") == "Y"
    provenance = get_provenance(out / "calibration.usda")
    assert provenance["stage"] == "calibrate" and provenance["toolVersion"] == usdrelight.__version__
    assert len(provenance["inputHash"]) == 64 and "seed" in provenance["parameters"]
    layer = Sdf.Layer.FindOrOpen(os.fspath(out / "calibration.usda"))
    assert layer.customLayerData[tokens.WORKING_COLOR_SPACE_KEY] == "lin_rec709"
    # the composed result has calibrated probes; muting the stage layer shows the state before it
    stage = Usd.Stage.Open(os.fspath(result.result_path))
    probe = next(p for p in stage.Traverse() if p.GetTypeName() == tokens.LIGHT_PROBE)
    assert probe.GetAttribute(tokens.CAMERA_DISTANCE).HasAuthoredValue()
    stage.MuteLayer(os.fspath(out / "calibration.usda"))
    assert not stage.GetPrimAtPath(probe.GetPath()).GetAttribute(tokens.CAMERA_DISTANCE).HasAuthoredValue()


def test_skip_if_unchanged_force_and_changed_inputs(sample_copy, caplog):
    out = sample_copy.parent / "out"

    def statuses(**options):
        return {o.name: o.status for o in process(sample_copy, out, **options).outcomes}

    assert statuses() == {"calibrate": "ran", "radiance": "ran", "materials": "ran", "relight": "ran"}
    with caplog.at_level(logging.INFO, logger="usdrelight"):
        assert statuses() == {"calibrate": "skipped", "radiance": "skipped", "materials": "skipped",
                              "relight": "skipped"}
    assert "up to date" in caplog.text
    assert statuses(stages=["calibrate"], force=True) == {"calibrate": "ran"}
    # a changed parameter reruns its stage; the next stage reruns when the layer it reads changed
    assert statuses(stages=["calibrate"], parameters={"calibrate.ransac_threshold_px": 4.0}) == {"calibrate": "ran"}
    assert statuses(stages=["calibrate"], parameters={"calibrate.ransac_threshold_px": 4.0}) == {"calibrate": "skipped"}
    assert statuses(stages=["radiance"], parameters={"radiance.texel_scale": 2.0}) == {"radiance": "ran"}
    # an edited photograph (same layers) reruns the stage that reads it
    probe_image = sorted((sample_copy.parent / "images").glob("*probe*.exr"))[0]
    from usdrelight.io.exr import read_exr, write_exr

    image = read_exr(probe_image)
    write_exr(probe_image, image.rgb() * 1.01)
    assert statuses(stages=["calibrate"], parameters={"calibrate.ransac_threshold_px": 4.0}) == {"calibrate": "ran"}


def test_runs_are_deterministic(sample_copy):
    first = process(sample_copy, sample_copy.parent / "out1")
    second = process(sample_copy, sample_copy.parent / "out2")
    for layer in ("calibration.usda", "radiance.usdc", "materials.usda", "relight.usda", "result.usda"):
        assert _layer_digest(first.out_dir / layer) == _layer_digest(second.out_dir / layer), layer
    for assets in ("calibrate", "radiance", "relight"):
        assert _tree_digest(first.out_dir / assets) == _tree_digest(second.out_dir / assets), assets


def test_a_killed_stage_leaves_the_previous_layer_and_a_rerun_completes(sample_copy, capsys):
    out = sample_copy.parent / "out"
    process(sample_copy, out, stages=["calibrate"], parameters={"calibrate.preview": True})
    published = (out / "calibration.usda").read_bytes()
    assets_before = _tree_digest(out / "calibrate")
    env = dict(os.environ, **{KILL_BEFORE_PUBLISH_ENV: "calibrate"})
    killed = subprocess.run([sys.executable, "-m", "usdrelight.cli", "process", os.fspath(sample_copy), "-o", os.fspath(out),
                             "--stages", "calibrate", "--force", "--param", "calibrate.seed=9"], env=env,
                            capture_output=True, text=True)
    assert killed.returncode == -9, killed.stderr
    assert (out / "calibration.usda").read_bytes() == published
    assert {k: v for k, v in _tree_digest(out / "calibrate").items() if k in assets_before} == assets_before
    assert any(out.glob(".calibration-*.usda")), "the kill happened after the temporary layer was written"
    capsys.readouterr()
    assert cli.main(["process", os.fspath(sample_copy), "-o", os.fspath(out), "-q", "--stages", "calibrate",
                     "--param", "calibrate.seed=9", "--preview"]) == 0
    assert get_provenance(out / "calibration.usda")["parameters"]["seed"] == "9"
    assert not any(out.glob(".calibration-*.usda")) and not any(out.glob(".calibrate-staging-*"))
    # the end of the output: a summary line per stage and one contact sheet, not every preview
    printed = capsys.readouterr().out
    assert "summary:" in printed and "calibrate" in printed and "probe(s) calibrated" in printed
    assert f"previews:   {out / 'previews.html'} (" in printed and "preview (" not in printed
    _check_contact_sheet(out / "previews.html", expected=sorted((out / "calibrate").glob("*/*.png")))
    # a rerun that skips the stage still shows its previews
    assert cli.main(["process", os.fspath(sample_copy), "-o", os.fspath(out), "-q", "--stages", "calibrate",
                     "--param", "calibrate.seed=9", "--preview"]) == 0
    assert "skipped" in capsys.readouterr().out
    _check_contact_sheet(out / "previews.html", expected=sorted((out / "calibrate").glob("*/*.png")))


def _check_contact_sheet(sheet: Path, expected: list[Path]) -> None:
    """The sheet links (relative to itself) every expected preview, and each link is a file."""
    import re

    assert expected, "the stage wrote previews"
    links = re.findall(r'<img src="([^"]+)"', sheet.read_text())
    assert all(not Path(link).is_absolute() for link in links)
    assert sorted((sheet.parent / link).resolve() for link in links) == sorted(p.resolve() for p in expected)


def test_written_layers_validate_clean_and_outdir_is_relocatable(sample_copy, tmp_path):
    out = sample_copy.parent / "out"
    result = process(sample_copy, out, parameters={"calibrate.preview": True})
    assert result.contact_sheet == out / "previews.html" and result.previews
    for layer in ("calibration.usda", "radiance.usdc", "materials.usda", "relight.usda", "result.usda"):
        errors = [f for f in validate(out / layer) if f.severity == "error"]
        assert errors == [], errors
    moved = tmp_path / "elsewhere" / "project"
    shutil.move(os.fspath(sample_copy.parent), os.fspath(moved))
    stage = Usd.Stage.Open(os.fspath(moved / "out" / "result.usda"))
    for prim in stage.Traverse():
        for attribute in prim.GetAttributes():
            if attribute.GetTypeName() == Sdf.ValueTypeNames.Asset and attribute.Get() is not None:
                assert attribute.Get().resolvedPath.startswith(os.fspath(moved)), attribute.GetPath()
    assert [f for f in validate(moved / "out" / "result.usda") if f.severity == "error"] == []
    # the contact sheet's relative links still find the previews
    _check_contact_sheet(moved / "out" / "previews.html", [moved / "out" / p.relative_to(out) for p in result.previews])


def test_unknown_stage_and_parameter_are_input_errors(sample_copy, capsys):
    assert cli.main(["process", os.fspath(sample_copy), "--stages", "nonsense"]) == 2
    assert "valid stages: calibrate, radiance, materials, relight" in capsys.readouterr().err
    assert cli.main(["process", os.fspath(sample_copy), "--param", "calibrate.bogus=1"]) == 2
    assert "known parameters" in capsys.readouterr().err
    assert not (sample_copy.parent / "stage.usdrelight").exists()


def test_params_lists_every_stage_parameter_as_param_reads_it(capsys):
    """``usdrelight params``: one line per parameter of every stage, in pipeline order, whose value
    ``--param`` parses back to the stage's default; an unknown stage is invalid input (exit 2)."""
    from usdrelight.pipeline import load_stage_modules

    assert cli.main(["params"]) == 0
    lines = capsys.readouterr().out.splitlines()
    expected = [(module.NAME, name, default) for module in load_stage_modules()
                for name, default in module.DEFAULTS.items()]
    assert len(lines) == len(expected)
    for line, (stage, name, default) in zip(lines, expected):
        assignment, _, help_text = line.partition("  ")
        key, value = cli._parse_param(assignment)
        assert key == f"{stage}.{name}" and value == default and type(value) is type(default)
        assert help_text.strip(), line
    assert cli.main(["params", "materials"]) == 0
    assert all(line.startswith("materials.") for line in capsys.readouterr().out.splitlines())
    assert cli.main(["params", "material"]) == 2
    assert "valid stages: calibrate, radiance, materials, relight" in capsys.readouterr().err
