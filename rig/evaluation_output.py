"""The evaluation's files: the JSON document (rigcal-evaluation v1) and the paper's
markdown tables, with lengths in the target's unit (LengthUnits: mm and m, or squares
for a board of unknown size)."""
from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from rigcal.rig.evaluate import (EVALUATION_FORMAT, EVALUATION_VERSION, Evaluation,
                                 MethodEvaluation, failure_lines)
from rigcal.targets.specs.base import SQUARE_UNIT


@dataclasses.dataclass(frozen=True)
class LengthUnits:
    """How an evaluation shows the target's lengths: δ and σ in `accuracy` (value =
    length × accuracy_scale, `digits` decimals), positions and baselines in `length`."""

    accuracy: str
    accuracy_scale: float
    digits: int
    length: str


def length_units(length_unit: str) -> LengthUnits:
    """Millimetres (δ) and metres for a metric target; squares for a board of unknown
    size (targets.specs.base.SQUARE_UNIT)."""
    if length_unit == SQUARE_UNIT:
        return LengthUnits("squares", 1.0, 4, "squares")
    return LengthUnits("mm", 1e3, 3, "m")


def _number(value) -> float | None:
    """JSON has no NaN: non-finite numbers become null."""
    return float(value) if value is not None and np.isfinite(value) else None


def _row_document(row: MethodEvaluation, names: Sequence[str]) -> dict:
    accuracy = row.accuracy
    return {
        "method": row.method, "num_positions": row.num_positions,
        "positions": [names[j] for j in row.positions],
        "status": "ok" if row.ok else "failed", "error": row.error,
        "delta_m": _number(accuracy.delta_m) if accuracy else None,
        "sigma_m": _number(accuracy.sigma_m) if accuracy else None,
        "num_points": accuracy.num_points if accuracy else 0,
        "num_unregistered_positions": accuracy.num_unregistered if accuracy else None,
        "position_delta_m": [_number(v) for v in accuracy.position_delta_m] if accuracy else None,
        "reprojection_ave_px": _number(row.reprojection_ave_px),
        "reprojection_std_px": _number(row.reprojection_std_px),
        "rms_px": _number(row.rms_px),
        "held_out_reprojection_ave_px": _number(accuracy.reprojection_ave_px) if accuracy else None,
        "held_out_reprojection_std_px": _number(accuracy.reprojection_std_px) if accuracy else None,
    }


def evaluation_document(evaluation: Evaluation, *, source: str | None = None) -> dict:
    """The versioned JSON document (format rigcal-evaluation, version 1).  The *_m
    lengths are in the target's unit, `units` says which ("m", or "square")."""
    names = evaluation.position_names
    unit = evaluation.length_unit
    return {
        "format": EVALUATION_FORMAT, "version": EVALUATION_VERSION, "source": source,
        "protocol": "Personnaz & Sturm 2002 §4.2: delta = eq. 19 (mean distance), sigma = "
                    "eq. 20 (std of the mean); reprojection |x^ - x| per point on the "
                    "calibration data",
        "units": {"delta_m": unit, "sigma_m": unit, "reprojection": "px"},
        "cameras": list(evaluation.camera_names),
        "split": {"seed": evaluation.split.seed,
                  "calibration": [names[j] for j in evaluation.split.calibration],
                  "held_out": [names[j] for j in evaluation.split.held_out]},
        "num_held_out_points": evaluation.num_held_out_points,
        "counts": evaluation.counts,
        "not_run": [{"num_positions": k, "reason": reason} for k, reason in evaluation.not_run],
        "rows": [_row_document(r, names) for r in evaluation.rows],
    }


def _cell(value: float | None, scale: float, digits: int) -> str:
    return "–" if value is None or not np.isfinite(value) else f"{value * scale:.{digits}f}"


def _table(evaluation: Evaluation, columns, title: str) -> str:
    """A markdown table in the paper's layout: one row per method, per k two cells."""
    ks = evaluation.ks
    names = [name for name, _, _, _ in columns]
    header = "| Number of positions | " + " | ".join(
        " | ".join(f"{k}: {n}" for n in names) for k in ks) + " |"
    rule = "|---|" + "---:|" * (len(ks) * len(columns))
    lines = [f"**{title}**", "", header, rule]
    for method in evaluated_methods(evaluation):
        cells = []
        for k in ks:
            row = evaluation.row(method, k)
            show = row is not None and (row.num_positions == k)
            cells += [_cell(get(row), scale, digits) if show else "–"
                      for _, get, scale, digits in columns]
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def evaluated_methods(evaluation: Evaluation) -> tuple[str, ...]:
    """The methods with at least one calibration (a table's rows; failure_lines says
    why the others have none)."""
    return tuple(m for m in evaluation.methods
                 if any(r.ok for r in evaluation.rows if r.method == m))


def _accuracy_field(name: str):
    return lambda row: getattr(row.accuracy, name) if row.accuracy else None


def accuracy_columns(units: LengthUnits):
    """(name, getter, scale, digits) of the δ and σ cells."""
    return (("δ", _accuracy_field("delta_m"), units.accuracy_scale, units.digits),
            ("σ", _accuracy_field("sigma_m"), units.accuracy_scale, units.digits + 1))


REPROJECTION_COLUMNS = (("ave.", lambda r: r.reprojection_ave_px, 1.0, 3),
                        ("std.", lambda r: r.reprojection_std_px, 1.0, 3))


def markdown_tables(evaluation: Evaluation) -> str:
    """The paper's tables: accuracy δ, σ (the target's unit) and reprojection ave., std.
    (px) vs k; the counts chosen and, one line per k, why a k was not evaluated."""
    units = length_units(evaluation.length_unit)
    failures = [f"- {line}" for line in failure_lines(evaluation)]
    held = len(evaluation.split.held_out)
    one = evaluation.row("ONE", 1)
    shown_one = " ONE always calibrates from one position (shown under 1)." \
        if one is not None and one.ok else ""
    parts = [
        f"Held out: {held} position(s), {evaluation.num_held_out_points} points seen by two "
        f"or more cameras.{shown_one}" + (f" Counts: {evaluation.counts}"
                                          if evaluation.counts else ""),
        _table(evaluation, accuracy_columns(units),
               f"Reconstruction accuracy on the held-out positions, {units.accuracy} "
               f"(δ eq. 19, σ eq. 20)"),
        _table(evaluation, REPROJECTION_COLUMNS,
               "Reprojection error on the calibration positions, px (|x^ − x| per point)"),
    ]
    if failures:
        parts.append("Not evaluated:\n" + "\n".join(failures))
    return "\n\n".join(parts) + "\n"
