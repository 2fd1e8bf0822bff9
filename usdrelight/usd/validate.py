"""``usdrelight validate``: our replacement for the usdchecker that the usd-core wheel lacks.

Runs every validator registered with ``pxr.UsdValidation`` plus usdrelight's own checks of the
capture contract (usdrelight/usd/capture.py) on a composed stage.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from pxr import Usd, UsdValidation

from usdrelight.usd import capture
from usdrelight.usd.layers import open_stage


@dataclass(frozen=True)
class Finding:
    severity: str  # "error", "warning" or "info"
    where: str
    message: str
    source: str  # validator name, or "usdrelight"

    def __str__(self) -> str:
        return f"{self.severity}: {self.where}: {self.message} [{self.source}]"


_SEVERITY = {
    UsdValidation.ValidationErrorType.Error: "error",
    UsdValidation.ValidationErrorType.Warn: "warning",
    UsdValidation.ValidationErrorType.Info: "info",
}


def _usd_findings(stage: Usd.Stage) -> list[Finding]:
    registry = UsdValidation.ValidationRegistry()
    names = [metadata.name for metadata in registry.GetAllValidatorMetadata() if not metadata.isSuite]
    context = UsdValidation.ValidationContext(registry.GetOrLoadValidatorsByName(names))
    findings = []
    for error in context.Validate(stage):
        if error.HasNoError():
            continue
        sites = [str(site.GetPrim().GetPath()) if site.IsPrim() else (str(site.GetProperty().GetPath()) if site.IsProperty() else "")
                 for site in error.GetSites()]
        where = ", ".join(s for s in sites if s) or stage.GetRootLayer().identifier
        validator = error.GetValidator()
        source = validator.GetMetadata().name if validator else error.GetName()
        findings.append(Finding(_SEVERITY.get(error.GetType(), "error"), where, error.GetMessage(), source))
    return findings


def _is_opinion_only(stage: Usd.Stage) -> bool:
    """True for a layer of overs only (e.g. one stage's output layer opened alone)."""
    return not any(True for _ in stage.Traverse())


def validate_stage(stage: Usd.Stage) -> list[Finding]:
    """Findings of USD's validators and of the capture contract for a composed stage."""
    findings = _usd_findings(stage)
    if _is_opinion_only(stage):
        findings.append(Finding("info", stage.GetRootLayer().identifier,
                                "layer holds opinions only; validate result.usda for the composed capture", "usdrelight"))
        return findings
    for problem in capture.find_problems(stage):
        findings.append(Finding(problem.severity, problem.where, f"{problem.message} -- {problem.fix}", "usdrelight"))
    return findings + lighting_findings(stage)


def lighting_findings(stage: Usd.Stage) -> list[Finding]:
    """An error for each ``lighting`` variant that holds no light: with it selected, neither its
    RelightLighting scope nor its rig shows a UsdLux light or an emissive surface
    (usd/lighting_prims.lighting_emitters)."""
    from usdrelight.errors import InputError
    from usdrelight.usd import tokens
    from usdrelight.usd.lighting import authored_lightings, lighting_scope, read_selected_lighting
    from usdrelight.usd.lighting_prims import lighting_emitters
    from usdrelight.usd.radiance_variants import variant_selected

    findings = []
    for name in authored_lightings(stage):
        with variant_selected(stage, tokens.LIGHTING_VARIANT_SET, name):
            scope = lighting_scope(stage)
            try:
                lighting = read_selected_lighting(stage, name)
            except InputError as err:  # an unreadable variant is itself a finding
                findings.append(Finding("error", str(scope), f"lighting variant '{name}': {err}", "usdrelight"))
                continue
            root = lighting.source if lighting.kind == tokens.LIGHTING_KIND_RIG else scope
            if not lighting_emitters(stage, root):
                findings.append(Finding("error", str(root), f"lighting variant '{name}' holds no UsdLux light and no "
                                        "emissive surface: no renderer gets any light from it -- rerun "
                                        "'usdrelight process --force --stages relight'", "usdrelight"))
    return findings


def validate(path: str | os.PathLike) -> list[Finding]:
    """Validate a USD file; raises InputError when it cannot be opened at all."""
    return validate_stage(open_stage(Path(path)))
