"""`rigcal rig`: calibrate a rig with ONE / INITIAL / LM / SLM and write its files (the
calibration stages at once, rig.calibrate.calibrate_rig; files: rig.json,
calibration-<METHOD>.json, one mrcal .cameramodel per camera).  A --target of kind multi
(several boards) is solved with the boards' poses (app.pipeline.multi_board; boards.json)."""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from rigcal.app.cli import Command, Output
from rigcal.app.commands.inputs import (add_accept_implausible_argument,
                                        add_position_key_argument, add_robust_fit_arguments,
                                        load_observations, parse_models,
                                        robust_fit_options,
                                        target_length_unit)
from rigcal.app.pipeline.calibration import write_calibration
from rigcal.app.pipeline.model_comparison import compare_rig_and_choose
from rigcal.app.pipeline.multi_board import calibrate_target, in_object_frame, print_boards
from rigcal.app.pipeline.export import write_cameramodels
from rigcal.calib.target_warp import target_warp_summary
from rigcal.errors import InputError
from rigcal.rig.calibrate import METHODS, RigOptions
from rigcal.targets.specs.loader import resolve_spec


def check_options(args: argparse.Namespace) -> None:
    """The options every method reads, checked before any input is: one input (a session,
    --detections or --corners) and finite positive robust-loss scales."""
    given = [name for name, value in (("SESSION", args.session),
                                      ("--detections", args.detections),
                                      ("--corners", args.corners)) if value]
    if len(given) > 1:
        raise InputError(f"give one input, not {' and '.join(given)}", source=given[1])
    if not (math.isfinite(args.loss_scale) and args.loss_scale > 0):
        raise InputError(f"must be a finite number > 0 (px), got {args.loss_scale}",
                         source="--loss-scale")
    threshold = args.outlier_threshold
    if threshold is not None and not (math.isfinite(threshold) and threshold > 0):
        raise InputError(f"must be a finite number > 0 (px), got {threshold}",
                         source="--outlier-threshold")


def add_input_arguments(parser: argparse.ArgumentParser) -> None:
    """What to calibrate: a session, --detections (+ --target) or --corners (+ mrcal's
    board options); shared with `rigcal crossval`."""
    parser.add_argument("session", nargs="?", help="a session folder written by rigcal render")
    parser.add_argument("--detections", nargs="+", metavar="DIR",
                        help="one folder of rigcal-detections files per camera")
    parser.add_argument("--target", help="target spec (name or YAML) for --detections; "
                        "kind multi (several boards): rigcal rig estimates their poses")
    add_position_key_argument(parser)
    parser.add_argument("--corners", help="mrcal corners.vnl (its level column weighs each "
                        "corner as mrcal does: 1/2^level on the residual)")
    parser.add_argument("--glob", action="append", help="(--corners) one image glob per camera")
    parser.add_argument("--object-spacing", type=float, help="(--corners) board spacing, m")
    parser.add_argument("--object-width-n", type=int, help="(--corners) points per row")
    parser.add_argument("--object-height-n", type=int, help="(--corners) points per column")
    parser.add_argument("--imagersize", type=int, nargs=2, metavar=("W", "H"),
                        help="(--corners) image size, px")


def add_solve_arguments(parser: argparse.ArgumentParser) -> None:
    """How to calibrate (models, method, robust fitting, target shape); rig_options reads
    them.  Shared with `rigcal crossval`."""
    parser.add_argument("--models", help="camera model for all cameras, or one per camera, "
                        "comma-separated (default: the session's, else opencv5)")
    parser.add_argument("--method", default="SLM", choices=METHODS,
                        help="Personnaz & Sturm's method (default SLM)")
    parser.add_argument("--one-position", type=int, default=0,
                        help="the position ONE calibrates from (default 0)")
    parser.add_argument("--loss", default="none", choices=("none", "huber", "cauchy"))
    parser.add_argument("--loss-scale", type=float, default=1.0, help="robust loss scale, px")
    add_robust_fit_arguments(parser, scope="LM/SLM: ", threshold_unit="px",
                             automatic=", SLM only")
    add_accept_implausible_argument(parser)


def rig_options(args: argparse.Namespace) -> RigOptions:
    """The RigOptions of add_solve_arguments' options."""
    return RigOptions(method=args.method, one_position=args.one_position, loss=args.loss,
                      loss_scale_px=args.loss_scale, **robust_fit_options(args))


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    add_input_arguments(parser)
    add_solve_arguments(parser)
    parser.add_argument("--compare-models", metavar="A,B,...",
                        help="calibrate the rig with each model for every camera and compare "
                        "them (RMS, held-out, odd/even, against the richest that fits) in "
                        "<output>/model-comparison.json; the recommended one is written "
                        "(e.g. mei,kannala_brandt,double_sphere)")
    parser.add_argument("-o", "--output", required=True, help="folder for the results")


def _compared_models(args: argparse.Namespace) -> list[str] | None:
    """--compare-models' names (registered, distinct, >= 2), None without the option;
    InputError naming it, or --models given beside it."""
    if args.compare_models is None:
        return None
    if args.models:
        raise InputError("give --models (one calibration) or --compare-models, not both",
                         source="--compare-models")
    if getattr(args, "target", None) and resolve_spec(args.target).kind == "multi":
        raise InputError("compares models on one board; a target of several boards "
                         "(kind multi) is calibrated with --models", source="--compare-models")
    try:
        names = parse_models(args.compare_models)
    except InputError as exc:
        raise InputError(exc.message, source="--compare-models") from None
    if len(names) < 2 or len(set(names)) != len(names):
        raise InputError(f"must be two or more distinct models, got {args.compare_models!r}",
                         source="--compare-models")
    return names


def _run(args: argparse.Namespace) -> int:
    check_options(args)
    compared = _compared_models(args)
    data = load_observations(args, several_boards=True)
    print(f"rigcal rig: {data.num_cameras} cameras, {data.num_positions} positions, "
          f"{int(data.seen.sum())} observations; method {args.method}", file=sys.stderr)
    if compared:
        data, result = compare_rig_and_choose(data, compared, rig_options(args),
                                              out=Path(args.output))
        boards = None
    else:
        result, boards = calibrate_target(data, getattr(args, "target", None), rig_options(args))
    out = Path(args.output)
    files = write_calibration(result, out)
    if boards is not None:   # the exports see the object, not boards stacked in their frames
        data = in_object_frame(data, boards.point_board, boards)
    exports = write_cameramodels(data, result, out)
    print(f"{result.method}: RMS {result.rms_px:.4f} px (per point) over "
          f"{result.num_observations} inliers"
          + (" (unweighted; the solve weighted the observations: the corners' levels)"
             if data.weighted and result.bundle is not None else ""))
    if result.outlier_threshold is not None:
        print(f"  outliers: {result.num_outliers} of {int(data.seen.sum())} observations "
              f"rejected, {result.outlier_threshold.describe()}")
    for camera, rms in zip(result.rig.cameras, result.camera_rms_px):
        print(f"  {camera.name}: {camera.model}, RMS {rms:.4f} px")
    if result.target_warp is not None:
        print("  target deflection: " + target_warp_summary(
            result.target_warp, result.target_warp_std, target_length_unit(args)))
    if boards is not None:
        print(f"  wrote {print_boards(boards, out)}")
    for warning in result.warnings:
        print(f"  warning: {warning}")
    print(f"wrote {files.rig}, {files.summary}, {len(exports)} .cameramodel files")
    return 0


COMMANDS = (
    Command("rig", "calibrate a rig (ONE / INITIAL / LM / SLM of Personnaz & Sturm)",
            "rigcal rig /tmp/session --method SLM -o /tmp/session/results", _add_arguments,
            _run, outputs=(Output("output", "-o/--output"),)),
)
