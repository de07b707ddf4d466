"""`rigcal rig`: calibrate a rig with ONE / INITIAL / LM / SLM and write its files."""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from rigcal.calib.camera import write_rig
from rigcal.calib.models import model_info
from rigcal.calib.target_warp import target_warp_document, target_warp_summary
from rigcal.app.cli import Command, Output
from rigcal.errors import InputError
from rigcal.fileio import atomic_write_json
from rigcal.app import session
from rigcal.rig import sources
from rigcal.rig.calibrate import METHODS, RigCalibration, RigOptions, calibrate_rig
from rigcal.rig.export import write_mrcal

CALIBRATION_FORMAT, CALIBRATION_VERSION = "rigcal-calibration", 1


def calibration_document(result: RigCalibration) -> dict:
    """The summary file: method, residuals, every parameter with its std, the motion."""
    cameras = []
    for camera, std, pose_std, rms in zip(result.rig.cameras, result.intrinsics_std,
                                          result.cam_from_rig_std, result.camera_rms_px):
        names = model_info(camera.model).param_names
        cameras.append({
            "name": camera.name, "model": camera.model, "rms_px": float(rms),
            "params": {n: float(v) for n, v in zip(names, camera.params)},
            "params_std": {n: (None if np.isnan(s) else float(s)) for n, s in zip(names, std)},
            "cam_from_rig_std": [None if np.isnan(s) else float(s) for s in pose_std],
        })
    bundle = result.bundle
    return {
        "format": CALIBRATION_FORMAT, "version": CALIBRATION_VERSION, "method": result.method,
        "rms_px": result.rms_px, "cameras": cameras,
        "cam_from_rig_std_units": "rx ry rz (rad), tx ty tz (m)",
        "rig_from_target": [{"R": R.tolist(), "t": t.tolist()}
                            for R, t in zip(*result.rig_from_target)],
        "solver": None if bundle is None else {
            "iterations": bundle.iterations, "termination": bundle.termination,
            "linear_solver": bundle.linear_solver, "outliers": int(bundle.outliers.sum()),
            "covariance": bundle.covariance_status},
        "covariance": covariance_document(result),
        "target_warp": target_warp_document(result.target_warp, result.target_warp_std),
        "warnings": list(result.warnings),
    }


def covariance_document(result: RigCalibration) -> dict | None:
    """The joint covariance of the free rig parameters (intrinsics and cam_from_rig of
    every camera; the motion marginalized out), None when not computed.  `parameters`
    labels the rows (F,) in calib.bundle's order; `matrix` (F, F) is in the units of
    cam_from_rig_std_units for pose rows and the model's units for intrinsics."""
    covariance = None if result.bundle is None else result.bundle.covariance
    if covariance is None:
        return None
    return {"parameters": [{"block": label.block, "camera": int(label.index),
                            "name": label.name} for label in covariance.labels],
            "matrix": covariance.matrix.tolist()}


def _check_options(args: argparse.Namespace) -> None:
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


def _load(args: argparse.Namespace):
    models = sources.parse_models(args.models)
    if args.session:
        return session.from_session(args.session, models=models)
    if args.detections:
        if not args.target:
            raise InputError("--detections needs --target SPEC", source="--target")
        return sources.from_detections(args.detections, target=args.target,
                                       models=models or (), position_key=args.position_key)
    if args.corners:
        needed = {"--glob": args.glob, "--object-spacing": args.object_spacing,
                  "--object-width-n": args.object_width_n,
                  "--object-height-n": args.object_height_n, "--imagersize": args.imagersize}
        missing = [k for k, v in needed.items() if v is None]
        if missing:
            raise InputError(f"--corners needs {', '.join(missing)}", source=missing[0])
        return sources.from_mrcal_corners(args.corners, globs=args.glob,
                                          spacing=args.object_spacing,
                                          width_n=args.object_width_n,
                                          height_n=args.object_height_n,
                                          image_size=tuple(args.imagersize),
                                          models=models or ())
    raise InputError("give a SESSION folder, --detections DIR... or --corners FILE",
                     source="input")


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("session", nargs="?", help="a session folder written by rigcal render")
    parser.add_argument("--detections", nargs="+", metavar="DIR",
                        help="one folder of rigcal-detections files per camera")
    parser.add_argument("--target", help="target spec (name or YAML) for --detections")
    sources.add_position_key_argument(parser)
    parser.add_argument("--corners", help="mrcal corners.vnl")
    parser.add_argument("--glob", action="append", help="(--corners) one image glob per camera")
    parser.add_argument("--object-spacing", type=float, help="(--corners) board spacing, m")
    parser.add_argument("--object-width-n", type=int, help="(--corners) points per row")
    parser.add_argument("--object-height-n", type=int, help="(--corners) points per column")
    parser.add_argument("--imagersize", type=int, nargs=2, metavar=("W", "H"),
                        help="(--corners) image size, px")
    parser.add_argument("--models", help="camera model for all cameras, or one per camera, "
                        "comma-separated (default: the session's, else opencv5)")
    parser.add_argument("--method", default="SLM", choices=METHODS,
                        help="Personnaz & Sturm's method (default SLM)")
    parser.add_argument("--one-position", type=int, default=0,
                        help="the position ONE calibrates from (default 0)")
    parser.add_argument("--loss", default="none", choices=("none", "huber", "cauchy"))
    parser.add_argument("--loss-scale", type=float, default=1.0, help="robust loss scale, px")
    parser.add_argument("--outlier-threshold", type=float, default=None,
                        help="reject observations whose error exceeds this (px) and re-solve")
    parser.add_argument("--estimate-target-shape", action="store_true",
                        help="LM/SLM: also estimate the planar target's deflection (2 "
                        "parameters, metres at its centre) for boards that are not flat")
    parser.add_argument("-o", "--output", required=True, help="folder for the results")


def _run(args: argparse.Namespace) -> int:
    _check_options(args)
    data = _load(args)
    print(f"rigcal rig: {data.num_cameras} cameras, {data.num_positions} positions, "
          f"{int(data.seen.sum())} observations; method {args.method}", file=sys.stderr)
    options = RigOptions(method=args.method, one_position=args.one_position, loss=args.loss,
                         loss_scale_px=args.loss_scale,
                         outlier_threshold_px=args.outlier_threshold,
                         estimate_target_shape=args.estimate_target_shape)
    result = calibrate_rig(data, options)
    out = Path(args.output)
    write_rig(out / "rig.json", result.rig)
    atomic_write_json(out / f"calibration-{result.method}.json", calibration_document(result))
    exports = write_mrcal(result.rig, out)
    print(f"{result.method}: RMS {result.rms_px:.4f} px (per point) over "
          f"{result.num_observations} observations")
    for camera, rms in zip(result.rig.cameras, result.camera_rms_px):
        print(f"  {camera.name}: {camera.model}, RMS {rms:.4f} px")
    if result.target_warp is not None:
        print("  target deflection: "
              + target_warp_summary(result.target_warp, result.target_warp_std))
    for warning in result.warnings:
        print(f"  warning: {warning}")
    print(f"wrote {out / 'rig.json'}, {out / f'calibration-{result.method}.json'}, "
          f"{len(exports)} .cameramodel files")
    return 0


COMMANDS = (
    Command("rig", "calibrate a rig (ONE / INITIAL / LM / SLM of Personnaz & Sturm)",
            "rigcal rig /tmp/session --method SLM -o /tmp/session/results", _add_arguments,
            _run, outputs=(Output("output", "-o/--output"),)),
)
