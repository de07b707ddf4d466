"""The calibration stages' app side: where the per-view tasks run, and the files of a
calibration.  The stages themselves are the library's (rig.per_view, rig.calibrate):

    per_view(data, options)             -> PerViewCalibrations   (§3.2.1)
    rig.calibrate.initial_from_views    -> RigCalibration INITIAL (§3.2)
    rig.calibrate.refine_rig            -> RigCalibration LM / SLM (§3.3, disk bias)
    rig.calibrate.calibrate_rig         -> all of them at once, or ONE (§4.1)
    write_calibration(result, folder)   -> CalibrationFiles

The calibration summary (rigcal-calibration v1, calibration-<METHOD>.json): method, RMS,
every camera's parameters with their standard deviations, the motion, the solver's
report, the joint covariance of the rig parameters and the warnings;
recon.rig_input.rig_covariance_from_calibration reads it back.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np

from rigcal.app.distributed import Execution, run_tasks
from rigcal.calib.camera import write_rig
from rigcal.calib.models import model_info
from rigcal.calib.target_warp import target_warp_document
from rigcal.fileio import atomic_write_json
from rigcal.rig.calibrate import RigCalibration, RigOptions
from rigcal.rig.observations import RigObservations
from rigcal.rig.per_view import PerViewCalibrations, per_view_calibrations

CALIBRATION_FORMAT, CALIBRATION_VERSION = "rigcal-calibration", 1


def per_view(data: RigObservations, options: RigOptions = RigOptions(), *,
             execution: Execution = Execution(),
             progress: Callable[[int, int], None] | None = None) -> PerViewCalibrations:
    """The per-view stage (rig.per_view.per_view_calibrations with the options INITIAL
    uses: fixed intrinsics, initial_max_views), its tasks run where `execution` says;
    progress(done, total) counts the tasks."""
    def run(function, tasks):
        return run_tasks(function, tasks, execution=execution, progress=progress)
    return per_view_calibrations(data, fixed_intrinsics=options.fixed_intrinsics,
                                 max_views=options.initial_max_views, run_tasks=run)


class CalibrationFiles(NamedTuple):
    """The files of one calibration: rig (rigcal-rig, calib.camera) and summary
    (rigcal-calibration, calibration_document)."""

    rig: Path
    summary: Path


def write_calibration(result: RigCalibration, folder: Path) -> CalibrationFiles:
    """Writes `folder`/rig.json and calibration-<METHOD>.json, each atomically."""
    files = CalibrationFiles(folder / "rig.json", folder / f"calibration-{result.method}.json")
    write_rig(files.rig, result.rig)
    atomic_write_json(files.summary, calibration_document(result))
    return files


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
