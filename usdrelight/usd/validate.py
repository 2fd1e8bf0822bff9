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
    return findings


def validate(path: str | os.PathLike) -> list[Finding]:
    """Validate a USD file; raises InputError when it cannot be opened at all."""
    return validate_stage(open_stage(Path(path)))
