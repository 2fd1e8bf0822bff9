"""The layered stage runner: ``usdrelight process STAGE.usda``.

Stages run in a fixed order (``usdrelight.stages.STAGE_MODULES``). Each one reads the composed
stage (the user's stage under the layers of the stages before it), authors only its own layer
``OUTDIR/<layer>``, records provenance, and is published atomically. ``OUTDIR/result.usda``
sublayers the stage layers (strongest = latest stage first) over the user's stage, which is never
modified. A stage whose inputs (composed layers, asset files, parameters, tool version) are
unchanged is skipped.
"""

from __future__ import annotations

import filecmp
import functools
import hashlib
import importlib
import logging
import os
import shutil
import signal
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any, Iterable

from pxr import Sdf, Usd

import usdrelight
from usdrelight.errors import InputError, StageOrderError
from usdrelight.run_lock import exclusive_run
from usdrelight.stages import STAGE_MODULES
from usdrelight.stages.context import StageContext, StageReport
from usdrelight.usd import capture as capture_contract
from usdrelight.usd import layers

logger = logging.getLogger("usdrelight")

RESULT_LAYER = "result.usda"
#: The contact sheet of every stage's previews, beside the result layer.
CONTACT_SHEET = "previews.html"
#: Provenance key of a stage layer: its previews, as asset paths relative to the layer.
PREVIEWS_KEY = "previews"
#: A stage's headline in the end-of-run summary is cut to this many characters (the log has it whole).
SUMMARY_HEADLINE_CHARS = 100
#: Development hook for the atomicity test: the named stage kills its own process (SIGKILL) after
#: writing everything to temporary files and before publishing, like a crash or a farm preemption.
KILL_BEFORE_PUBLISH_ENV = "USDRELIGHT_TEST_KILL_BEFORE_PUBLISH"


@dataclass
class StageOutcome:
    name: str
    status: str  # "ran" or "skipped"
    layer_path: Path
    report: StageReport = field(default_factory=StageReport)
    seconds: float = 0.0


@dataclass
class ProcessResult:
    out_dir: Path
    result_path: Path
    outcomes: list[StageOutcome]
    contact_sheet: Path | None = None  # OUTDIR/previews.html; None when no published stage has previews
    previews: list[Path] = field(default_factory=list)  # on the sheet: every published stage's, pipeline order

    def summary(self) -> list[str]:
        """Lines for the end of a run, one per stage run or skipped: its name, time and headline
        (``StageReport.headline``, else its first report line; cut to :data:`SUMMARY_HEADLINE_CHARS`)."""
        width = max((len(o.name) for o in self.outcomes), default=0)
        lines = []
        for outcome in self.outcomes:
            if outcome.status == "skipped":
                lines.append(f"{outcome.name:<{width}}  skipped   up to date")
                continue
            headline = outcome.report.headline or next(iter(outcome.report.lines), "")
            if len(headline) > SUMMARY_HEADLINE_CHARS:
                headline = headline[: SUMMARY_HEADLINE_CHARS - 1] + "…"
            lines.append(f"{outcome.name:<{width}}  {outcome.seconds:6.1f} s  {headline}".rstrip())
        return lines


def load_stage_modules() -> list[ModuleType]:
    return [importlib.import_module(name) for name in STAGE_MODULES]


def stage_names() -> list[str]:
    return [module.NAME for module in load_stage_modules()]


def default_out_dir(stage_path: Path) -> Path:
    """``<folder of the stage>/<stage stem>.usdrelight``."""
    stage_path = Path(stage_path)
    return stage_path.parent / f"{stage_path.stem}.usdrelight"


def open_user_stage(stage_path: Path) -> Usd.Stage:
    stage = layers.open_stage(stage_path, what="capture stage")
    _reload_changed(stage)
    return stage


@functools.lru_cache(maxsize=1)
def _code_digest() -> str:
    """SHA-256 of usdrelight's own source: a changed implementation reruns the stages it may affect."""
    digest = hashlib.sha256()
    package = Path(usdrelight.__file__).resolve().parent
    for path in sorted(package.rglob("*.py")):
        digest.update(os.fspath(path.relative_to(package)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def _reload_changed(stage: Usd.Stage) -> None:
    """Re-read file layers changed on disk since USD cached them (a long-running process that calls
    ``process`` repeatedly -- a farm worker, a DCC session -- must not see stale layers)."""
    for layer in stage.GetUsedLayers():
        if not layer.anonymous and not layer.dirty:
            layer.Reload()


def _compose(user_stage_path: Path, earlier_layers: list[Path], output_layer: Sdf.Layer | None) -> Usd.Stage:
    """A stage whose root sublayers [output, earlier (strongest first), user stage]."""
    root = Sdf.Layer.CreateAnonymous("compose.usda")
    user_root = Sdf.Layer.FindOrOpen(os.fspath(user_stage_path))
    layers.copy_stage_metadata(user_root, root)
    sublayers = [] if output_layer is None else [output_layer.identifier]
    sublayers += [os.fspath(path.resolve()) for path in earlier_layers] + [os.fspath(Path(user_stage_path).resolve())]
    root.subLayerPaths = sublayers
    stage = Usd.Stage.Open(root)
    _reload_changed(stage)
    if output_layer is not None:
        stage.SetEditTarget(Usd.EditTarget(output_layer))
    return stage


def _parse_parameters(modules: list[ModuleType], parameters: dict[str, Any] | None) -> dict[str, dict[str, Any]]:
    """Defaults per stage, overridden by ``{"stage.key": value}`` or ``{"stage": {key: value}}``."""
    by_stage = {module.NAME: dict(getattr(module, "DEFAULTS", {})) for module in modules}
    for key, value in (parameters or {}).items():
        if isinstance(value, dict):
            items = [(f"{key}.{k}", v) for k, v in value.items()]
        else:
            items = [(key, value)]
        for dotted, item in items:
            stage_name, _, name = dotted.partition(".")
            if stage_name not in by_stage or name not in by_stage[stage_name]:
                known = ", ".join(f"{s}.{k}" for s, d in by_stage.items() for k in d) or "none"
                raise InputError(f"unknown parameter '{dotted}'", where="--param", fix=f"known parameters: {known}")
            by_stage[stage_name][name] = item
    return by_stage


def _select(modules: list[ModuleType], stages: Iterable[str] | None) -> list[ModuleType]:
    if stages is None:
        return modules
    wanted = [s.strip() for s in stages if s.strip()]
    names = [m.NAME for m in modules]
    unknown = [s for s in wanted if s not in names]
    if unknown:
        raise InputError(f"unknown stage(s) {', '.join(unknown)}", where="--stages", fix=f"valid stages: {', '.join(names)}")
    return [m for m in modules if m.NAME in wanted]


def _asset_folder_for(out_dir: Path, stage_name: str, digest: str, staging: Path) -> Path:
    """A folder name for the published assets that no current layer uses with other content."""
    base = out_dir / stage_name / digest[:16]
    candidate, index = base, 1
    while candidate.exists():
        if _same_tree(candidate, staging):
            return candidate
        index += 1
        candidate = base.with_name(f"{base.name}-{index}")
    return candidate


def _same_tree(left: Path, right: Path) -> bool:
    if not right.exists():
        return not any(left.iterdir())
    comparison = filecmp.dircmp(left, right)
    if comparison.left_only or comparison.right_only or comparison.diff_files or comparison.funny_files:
        return False
    return all(filecmp.cmp(left / name, right / name, shallow=False) for name in comparison.common_files)


def _referenced_asset_folders(layer_path: Path, stage_name: str) -> set[Path]:
    """Asset folders OUTDIR/<stage>/<x> referenced by a published layer (by scanning its text)."""
    if not layer_path.is_file():
        return set()
    layer = Sdf.Layer.FindOrOpen(os.fspath(layer_path))
    text = "\n".join(_layer_strings(layer))
    root = layer_path.parent / stage_name
    return {folder for folder in root.glob("*") if folder.is_dir() and f"./{stage_name}/{folder.name}/" in text}


#: Attribute value types whose values can name an asset folder (the others, e.g. a proxy mesh's
#: millions of points, are never decoded: exporting a scanned set's layer as text took 7 s).
_TEXT_VALUE_TYPES = {str(t) for t in (Sdf.ValueTypeNames.Asset, Sdf.ValueTypeNames.AssetArray, Sdf.ValueTypeNames.String,
                                      Sdf.ValueTypeNames.StringArray, Sdf.ValueTypeNames.Token,
                                      Sdf.ValueTypeNames.TokenArray)}


def _layer_strings(layer: Sdf.Layer) -> list[str]:
    """Every string a layer holds where an asset path can be: sublayers, references and payloads,
    text-valued attributes (defaults and time samples), and metadata dictionaries."""
    found = list(layer.subLayerPaths)

    def add(value) -> None:
        if value is None:
            return
        if isinstance(value, (str, Sdf.AssetPath)):
            found.append(value.path if isinstance(value, Sdf.AssetPath) else value)
        elif isinstance(value, dict):
            for item in value.values():
                add(item)
        elif isinstance(value, (list, tuple)) or hasattr(value, "__len__") and not hasattr(value, "shape"):
            try:
                for item in value:
                    add(item)
            except TypeError:
                pass

    def visit(path: Sdf.Path) -> None:
        spec = layer.GetObjectAtPath(path)
        if spec is None:
            return
        for key in ("customData", "assetInfo"):
            if spec.HasInfo(key):
                add(dict(spec.GetInfo(key)))
        if isinstance(spec, Sdf.PrimSpec):
            for arcs in (spec.referenceList, spec.payloadList):
                for item in arcs.GetAddedOrExplicitItems():
                    found.append(item.assetPath)
        elif isinstance(spec, Sdf.AttributeSpec) and str(spec.typeName) in _TEXT_VALUE_TYPES:
            add(spec.default)
            for time in layer.ListTimeSamplesForPath(path):
                add(layer.QueryTimeSample(path, time))

    add(dict(layer.customLayerData))
    layer.Traverse(Sdf.Path.absoluteRootPath, visit)
    return found


def write_result_layer(out_dir: Path, user_stage_path: Path, stage_layers: list[Path]) -> Path:
    """(Re)write ``OUTDIR/result.usda``: stage layers, strongest first, over the user's stage."""
    result_path = out_dir / RESULT_LAYER
    layer = layers.new_layer("result")
    user_root = Sdf.Layer.FindOrOpen(os.fspath(user_stage_path))
    layers.copy_stage_metadata(user_root, layer)
    layer.subLayerPaths = [layers.relative_asset_path(p, result_path) for p in reversed(stage_layers)] + [
        layers.relative_asset_path(user_stage_path, result_path)
    ]
    layer.comment = "usdrelight result: muting a stage layer shows the state before that stage"
    data = dict(layer.customLayerData)
    from usdrelight.io.color import WORKING_COLOR_SPACE

    data["relight:workingColorSpace"] = WORKING_COLOR_SPACE
    data["relight:toolVersion"] = usdrelight.__version__
    layer.customLayerData = data
    layers.atomic_export(layer, result_path)
    return result_path


def _run_stage(module: ModuleType, user_stage_path: Path, out_dir: Path, earlier: list[Path],
               parameters: dict[str, Any], force: bool) -> StageOutcome:
    import time

    from usdrelight.io.color import WORKING_COLOR_SPACE

    name = module.NAME
    layer_path = out_dir / module.LAYER
    layer_of = {m.NAME: m.LAYER for m in load_stage_modules()}
    missing = [req for req in getattr(module, "REQUIRES", ()) if (out_dir / layer_of[req]) not in earlier]
    if missing:
        raise StageOrderError(f"stage '{name}' needs the output of {', '.join(missing)}", where=str(out_dir),
                              fix=f"run 'usdrelight process --stages {','.join(missing)},{name}' first")

    reading = _compose(user_stage_path, earlier, None)
    digest = layers.inputs_digest(reading, parameters, extra=(name, usdrelight.__version__, _code_digest()))
    provenance = layers.get_provenance(layer_path)
    if not force and provenance is not None and provenance.get("inputHash") == digest:
        logger.info("%s: up to date (inputs and parameters unchanged), skipped; --force reruns it", name)
        return StageOutcome(name, "skipped", layer_path)

    started = time.perf_counter()
    capture = capture_contract.read_capture(reading)
    output_layer = layers.new_layer(name)
    layers.copy_stage_metadata(reading.GetRootLayer(), output_layer)
    stage = _compose(user_stage_path, earlier, output_layer)
    out_dir.mkdir(parents=True, exist_ok=True)
    staging_dir = Path(tempfile.mkdtemp(prefix=f".{name}-staging-", dir=out_dir))
    try:
        provisional_assets = out_dir / name / digest[:16]
        context = StageContext(name=name, stage=stage, capture=capture, layer=output_layer, layer_path=layer_path,
                               asset_dir=provisional_assets, staging_dir=staging_dir, parameters=dict(parameters),
                               logger=logger)
        try:
            report = module.run(context) or StageReport()
        finally:
            context.close_progress()
        layers.write_fallback_types(output_layer)
        layers.set_provenance(output_layer, {
            "tool": "usdrelight", "toolVersion": usdrelight.__version__, "stage": name,
            "parameters": {k: str(v) for k, v in sorted(parameters.items())}, "inputHash": digest,
            "inputs": [layers.relative_asset_path(p, layer_path) for p in layers.stage_asset_paths(reading)],
            # the contact sheet lists them for a later run that skips this stage
            PREVIEWS_KEY: [layers.relative_asset_path(p, layer_path) for p in report.previews],
        }, WORKING_COLOR_SPACE)
        _publish(output_layer, layer_path, out_dir, name, digest, staging_dir, provisional_assets, report)
    finally:
        shutil.rmtree(staging_dir, ignore_errors=True)
    seconds = time.perf_counter() - started
    logger.info("%s: done in %.2f s -> %s", name, seconds, layer_path)
    for line in report.lines:
        logger.info("%s:   %s", name, line)
    return StageOutcome(name, "ran", layer_path, report, seconds)


def _publish(layer: Sdf.Layer, layer_path: Path, out_dir: Path, name: str, digest: str, staging_dir: Path,
             provisional_assets: Path, report: StageReport) -> None:
    """Move assets into a fresh folder, then publish the layer with one rename (the commit point)."""
    has_assets = staging_dir.exists() and any(staging_dir.iterdir())
    if has_assets:
        final_assets = _asset_folder_for(out_dir, name, digest, staging_dir)
        if final_assets != provisional_assets:
            old = f"./{name}/{provisional_assets.name}/"
            new = f"./{name}/{final_assets.name}/"
            text = layer.ExportToString().replace(old, new)
            layer.ImportFromString(text)
            report.previews = [final_assets / p.name if p.parent == provisional_assets else p for p in report.previews]
        if not final_assets.exists():
            final_assets.parent.mkdir(parents=True, exist_ok=True)
            os.replace(staging_dir, final_assets)
    if os.environ.get(KILL_BEFORE_PUBLISH_ENV) == name:
        handle, temporary = tempfile.mkstemp(prefix=f".{layer_path.stem}-", suffix=layer_path.suffix, dir=out_dir)
        os.close(handle)
        layer.Export(temporary)
        os.kill(os.getpid(), signal.SIGKILL)
    layers.atomic_export(layer, layer_path)
    # Asset folders the new layer does not reference belong to the replaced layer or to killed runs.
    referenced = _referenced_asset_folders(layer_path, name) | {Path(p).parent for p in report.previews}
    stage_assets = out_dir / name
    if stage_assets.exists():
        for folder in stage_assets.iterdir():
            if folder.is_dir() and folder not in referenced:
                shutil.rmtree(folder, ignore_errors=True)
    _remove_leftovers(out_dir, name, layer_path, keep=staging_dir)


def _remove_leftovers(out_dir: Path, name: str, layer_path: Path, keep: Path) -> None:
    """Temporary layers and staging folders of killed runs of this stage (one run per OUTDIR at a time)."""
    for stale in list(out_dir.glob(f".{layer_path.stem}-*{layer_path.suffix}")) + list(out_dir.glob(f".{layer_path.name}.*")):
        stale.unlink(missing_ok=True)
    for stale in out_dir.glob(f".{name}-staging-*"):
        if stale != keep:
            shutil.rmtree(stale, ignore_errors=True)


def process(stage_path: str | os.PathLike, out_dir: str | os.PathLike | None = None, *,
            stages: Iterable[str] | None = None, force: bool = False,
            parameters: dict[str, Any] | None = None) -> ProcessResult:
    """Run the processing stages on a capture stage (the Python API of ``usdrelight process``).

    stage_path : the user's root layer (never modified)
    out_dir : output folder (default: ``<stage folder>/<stage stem>.usdrelight``)
    stages : names of the stages to run (default: all, in pipeline order)
    force : rerun stages even when their inputs are unchanged
    parameters : ``{"calibrate.seed": 1}`` or ``{"calibrate": {"seed": 1}}``
    Raises InputError (nothing written) for invalid input, run_lock.OutputLocked (nothing written)
    when another run holds ``out_dir``.
    """
    stage_path = Path(stage_path).resolve()
    out_dir = Path(out_dir).resolve() if out_dir is not None else default_out_dir(stage_path).resolve()
    modules = load_stage_modules()
    selected = _select(modules, stages)
    by_stage = _parse_parameters(modules, parameters)

    # Pre-flight: the whole capture contract is checked before anything is written.
    capture_contract.read_capture(open_user_stage(stage_path))

    outcomes: list[StageOutcome] = []
    with exclusive_run(out_dir):  # one run per OUTDIR (run_lock.py): _remove_leftovers relies on it
        for module in modules:
            earlier = [out_dir / m.LAYER for m in modules[: modules.index(module)] if (out_dir / m.LAYER).is_file()]
            if module not in selected:
                continue
            outcomes.append(_run_stage(module, stage_path, out_dir, earlier, by_stage[module.NAME], force))
        published = [out_dir / m.LAYER for m in modules if (out_dir / m.LAYER).is_file()]
        result_path = write_result_layer(out_dir, stage_path, published)
        sections = [(m.NAME, published_previews(out_dir / m.LAYER)) for m in modules]
        sheet = write_preview_sheet(out_dir, stage_path, sections)
    return ProcessResult(out_dir, result_path, outcomes, sheet, [p for _, previews in sections for p in previews])


def published_previews(layer_path: Path) -> list[Path]:
    """The previews a published stage layer lists in its provenance that exist on disk."""
    provenance = layers.get_provenance(layer_path) or {}
    previews = [(layer_path.parent / p).resolve() for p in provenance.get(PREVIEWS_KEY, ())]
    return [p for p in previews if p.is_file()]


def write_preview_sheet(out_dir: Path, stage_path: Path, sections: list[tuple[str, list[Path]]]) -> Path | None:
    """(Re)write ``OUTDIR/previews.html`` from ``(stage, previews)`` sections, in pipeline order,
    leaving out the empty ones; with no previews at all, remove a stale sheet and return None."""
    from usdrelight.io.contact_sheet import write_contact_sheet

    sheet = out_dir / CONTACT_SHEET
    sections = [(name, previews) for name, previews in sections if previews]
    if not sections:
        sheet.unlink(missing_ok=True)
        return None
    return write_contact_sheet(sheet, f"usdrelight previews: {stage_path.name}", sections)
