"""The report stage: the HTML report of a calibration and its evaluation (rigcal.app.report
builds it, rigcal.app.report_html writes it)."""
from __future__ import annotations

from pathlib import Path

from rigcal.app.report import Report, build_report
from rigcal.app.report_html import write_report
from rigcal.rig.evaluate import Evaluation
from rigcal.rig.observations import RigObservations
from rigcal.targets.specs.base import TargetSpec


def report(data: RigObservations, evaluation: Evaluation, folder: Path, *,
           source: str, spec: TargetSpec | None = None) -> Report:
    """Calibrates the final rig (with covariance), draws every figure and writes the
    report folder (replaced whole, atomically); `source` names what was evaluated;
    the target's `spec` adds the capture guidance."""
    built = build_report(data, evaluation, source=source, spec=spec)
    write_report(built, folder)
    return built
