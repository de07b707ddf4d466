"""The model-comparison stage of `rigcal calibrate --model A,B,C` and `rigcal rig
--compare-models A,B,C`: several lens models fitted to the same views (calib.
model_comparison; rig.model_comparison for a rig), the table printed, the table written
as model-comparison.json (rigcal-model-comparison v1), and the recommended model's
calibration handed back for the command to write as its usual files.

model-comparison.json: format, version, views, region_points (grid points inside the
observed hull the differences are taken over), reference, recommended, reason, and per
model (in the order asked): requested, model, num_params, rms_px, held_out_px (null
when some held-out view could not be posed with the model: it does not hold there),
held_out_points, crossval {median_px, worst_px, valid_fraction} (odd vs even halves),
vs_reference {...} (full fit vs the reference's), error (null when fitted), params (a
rig's: one list per camera).
"""
from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from rigcal.calib.model_comparison import (GRID_STEP_PX, ModelComparison, Spread,
                                           compare_models)
from rigcal.calib.single import SingleCalibration, SingleOptions
from rigcal.rig.calibrate import RigCalibration, RigOptions
from rigcal.rig.model_comparison import compare_rig_models, with_model
from rigcal.rig.observations import RigObservations
from rigcal.errors import InputError
from rigcal.fileio import atomic_write_json, check_output_file

FORMAT_NAME, FORMAT_VERSION = "rigcal-model-comparison", 1
FILE_NAME = "model-comparison.json"
#: A failed model's reason is cut to this many characters in the printed table.
ERROR_CHARS = 160


def _number(value: float, digits: int = 6):
    return None if not math.isfinite(value) else round(float(value), digits)


def _spread(spread: Spread | None) -> dict | None:
    if spread is None:
        return None
    return {"median_px": _number(spread.median_px), "worst_px": _number(spread.worst_px),
            "valid_fraction": _number(spread.valid_fraction, 4)}


def comparison_document(comparison: ModelComparison, num_views: int) -> dict:
    """model-comparison.json's content (the module docstring)."""
    return {
        "format": FORMAT_NAME, "version": FORMAT_VERSION, "views": int(num_views),
        "region_points": comparison.region_points, "reference": comparison.reference,
        "recommended": comparison.recommended, "reason": comparison.reason,
        "models": [{
            "requested": s.requested, "model": s.model, "num_params": s.num_params,
            "rms_px": _number(s.rms_px), "held_out_px": _number(s.held_out_px),
            "held_out_points": s.held_out_points, "crossval": _spread(s.crossval),
            "vs_reference": _spread(s.vs_reference), "error": s.error,
            "params": _params(s.calibration)} for s in comparison.scores],
    }


def _params(calibration) -> list | None:
    """A single camera's parameters, or a rig's per camera; None without a fit."""
    if calibration is None:
        return None
    if isinstance(calibration, RigCalibration):
        return [[float(v) for v in c.params] for c in calibration.rig.cameras]
    return [float(v) for v in calibration.params]


def _pair(spread: Spread | None) -> str:
    if spread is None or not math.isfinite(spread.median_px):
        return "—"
    return f"{spread.median_px:.3f} / {spread.worst_px:.3f}"


def comparison_table(comparison: ModelComparison) -> str:
    """The comparison as a text table, a line per model, marks on the reference (R) and
    the recommended model (*)."""
    width = max(len(s.model) for s in comparison.scores) + 2
    head = (f"{'model':<{width}} params   RMS px  held-out px  odd/even median / worst px  "
            "vs reference median / worst px")
    lines = [head, "-" * len(head)]
    for s in comparison.scores:
        mark = ("*" if s.model == comparison.recommended else " ") + \
            ("R" if s.model == comparison.reference else " ")
        name = f"{s.model:<{width - 2}}{mark}"
        if s.error is not None and s.crossval is None:
            error = s.error if len(s.error) <= ERROR_CHARS else \
                s.error[:ERROR_CHARS - 1] + "…"   # in full in the JSON
            lines.append(f"{name} failed: {error}")
            continue
        lines.append(f"{name} {s.num_params:6d} {s.rms_px:8.4f} {s.held_out_px:12.4f}  "
                     f"{_pair(s.crossval):>26}  {_pair(s.vs_reference):>30}")
    return "\n".join(lines)


def _report(comparison: ModelComparison, path: Path, views: int, header: str) -> None:
    """Prints the header, the table and the recommendation; writes the table to path."""
    print(header)
    print(comparison_table(comparison))
    print(f"R = reference (the richest model the data fit), * = recommended: "
          f"{comparison.reason}")
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, comparison_document(comparison, views))
    print(f"wrote {path}; the files below are {comparison.recommended}'s")


def _failed(comparison: ModelComparison, source: str) -> InputError:
    return InputError("no model could be fitted to the views of " + source + ": " +
                      "; ".join(f"{s.requested}: {s.error}" for s in comparison.scores),
                      source="models")


def compare_and_choose(points: np.ndarray, pixels: np.ndarray, models: Sequence[str], *,
                       image_size: tuple[int, int], circles, options: SingleOptions,
                       out: Path, source: str, weights=None) -> SingleCalibration:
    """Compares the models on the views pixels (V, P, 2) of points (P, 3), prints the
    table and the recommendation, writes <out>/model-comparison.json and returns the
    recommended model's full calibration.  InputError (naming `source`) when no model
    can be fitted or the views cannot be split in halves; nothing is written then.
    weights (V, P) or None: the observations' weights (calib.single.calibrate_single)."""
    path = check_output_file(out / FILE_NAME, argument="--out")
    try:
        comparison = compare_models(points, pixels, models, image_size=image_size,
                                    circles=circles, options=options, weights=weights,
                                    progress=lambda line: print(line, file=sys.stderr))
    except InputError as exc:
        raise InputError(f"the {len(pixels)} views of {source}: {exc.message}",
                         source="--model") from None
    if comparison.recommended is None:
        raise _failed(comparison, source)
    _report(comparison, path, len(pixels),
            f"{len(models)} models on the same {len(pixels)} views; differences over the "
            f"{comparison.region_points} grid points ({GRID_STEP_PX:g} px apart) inside the "
            "observed corners' hull, an implied rotation fitted:")
    return comparison.score(comparison.recommended).calibration


def compare_rig_and_choose(data: RigObservations, models: Sequence[str],
                           options: RigOptions, *, out: Path
                           ) -> tuple[RigObservations, RigCalibration]:
    """`rigcal rig --compare-models`: rig.model_comparison on the observations, the table
    printed and written as <out>/model-comparison.json; returns the observations with the
    recommended model for every camera and its calibration.  InputError when no model
    can be calibrated; nothing is written then."""
    path = check_output_file(out / FILE_NAME, argument="-o/--output")
    comparison = compare_rig_models(data, models, options,
                                    progress=lambda line: print(line, file=sys.stderr))
    if comparison.recommended is None:
        raise _failed(comparison, "the rig")
    _report(comparison, path, int(data.usable_views.sum()),
            f"{len(models)} models for every camera of the same rig ({data.num_positions} "
            "positions); differences inside each camera's observed corners' hull (the "
            "worst camera's median), one rigid motion of the rig fitted:")
    chosen = comparison.score(comparison.recommended)
    return with_model(data, chosen.requested), chosen.calibration
