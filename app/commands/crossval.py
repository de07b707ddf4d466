"""`rigcal crossval`: odd/even cross-validation of a rig calibration (rig.crossval): the
even and the odd positions calibrated apart with the same options, and how far apart the
two rigs put the same point, per camera over the imager."""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from rigcal.app.cli import Command, Output
from rigcal.app.commands.inputs import load_observations, target_length_unit
from rigcal.app.commands.rig import (add_input_arguments, add_solve_arguments, check_options,
                                     rig_options)
from rigcal.app.report_figures import crossval_maps
from rigcal.errors import InputError
from rigcal.fileio import atomic_write_bytes, atomic_write_json
from rigcal.rig.crossval import CrossValidation, cross_validate

FORMAT_NAME = "rigcal-crossval"
FORMAT_VERSION = 1


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    add_input_arguments(parser)
    add_solve_arguments(parser)
    parser.add_argument("--range", type=float, default=None, metavar="DISTANCE",
                        help="distance the compared points are at, in the target's length "
                        "unit (default: the median distance of the target)")
    parser.add_argument("-o", "--output", required=True,
                        help="folder for crossval.json and crossval.png")


def document(cv: CrossValidation) -> dict:
    """crossval.json: the halves, each half's RMS, and the per-camera differences."""
    def number(value: float):
        return None if not math.isfinite(value) else round(float(value), 6)

    return {
        "format": FORMAT_NAME, "version": FORMAT_VERSION, "range": cv.range_m,
        "halves": [{"positions": list(map(int, half)), "method": result.method,
                    "rms_px": number(result.rms_px), "inliers": result.num_observations,
                    "outliers": result.num_outliers}
                   for half, result in zip(cv.halves, cv.results)],
        "cameras": [{"camera": d.camera, "median_px": number(d.median_px),
                     "rms_px": number(d.rms_px),
                     "p95_px": number(d.p95_px), "max_px": number(d.max_px),
                     "baseline_change": number(d.baseline_change),
                     "rotation_change_deg": number(d.rotation_change_deg)}
                    for d in cv.cameras],
    }


def table(cv: CrossValidation, unit: str = "m") -> str:
    """The per-camera differences as a text table; baselines in mm (unit "m") or squares."""
    lines = ["camera     median px   RMS px   95% px   max px   baseline change   "
             "rotation change",
             "---------- --------- -------- -------- -------- ----------------- "
             "-----------------"]
    for d in cv.cameras:
        baseline = "reference" if math.isnan(d.baseline_change) else \
            f"{d.baseline_change * 1e3:+.3f} mm" if unit == "m" else \
            f"{d.baseline_change:+.4f} squares"
        rotation = "" if math.isnan(d.rotation_change_deg) else f"{d.rotation_change_deg:.4f} deg"
        lines.append(f"{d.camera:<10} {d.median_px:9.3f} {d.rms_px:8.3f} {d.p95_px:8.3f} "
                     f"{d.max_px:8.3f} "
                     f"{baseline:>17} {rotation:>17}")
    return "\n".join(lines)


def _run(args: argparse.Namespace) -> int:
    check_options(args)
    if args.range is not None and not (math.isfinite(args.range) and args.range > 0):
        raise InputError(f"must be a finite distance > 0, got {args.range}", source="--range")
    data = load_observations(args)
    cv = cross_validate(data, rig_options(args), range_m=args.range)
    print(f"rigcal crossval: {data.num_cameras} cameras; {len(cv.halves[0])} even and "
          f"{len(cv.halves[1])} odd positions calibrated apart ({args.method})",
          file=sys.stderr)
    for name, result in zip(("even", "odd"), cv.results):
        print(f"{name} half: RMS {result.rms_px:.4f} px over {result.num_observations} inliers, "
              f"{result.num_outliers} outliers")
    unit = target_length_unit(args)
    words = "m" if unit == "m" else "squares"
    print(f"reprojection difference of a point at {cv.range_m:.4g} {words} over each imager:")
    print(table(cv, unit))
    out = Path(args.output)
    atomic_write_json(out / "crossval.json", document(cv))
    atomic_write_bytes(out / "crossval.png", crossval_maps(cv.cameras, range_m=cv.range_m,
                                                           unit=words))
    print(f"wrote {out / 'crossval.json'}, {out / 'crossval.png'}")
    return 0


COMMANDS = (
    Command("crossval", "odd/even cross-validation: calibrate two halves of the positions "
            "apart and compare the rigs over the imager",
            "rigcal crossval --detections det/left det/right --target board.yaml -o cv",
            _add_arguments, _run, outputs=(Output("output", "-o/--output"),)),
)
