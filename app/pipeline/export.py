"""The export stage: a rig file as other tools' files (calib.export: mrcal .cameramodel,
OpenCV YAML, CamCal .cam, Kalibr camchain)."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from rigcal.calib.camera import read_rig
from rigcal.calib.export import EXPORTERS, ExportReport, export_rig, write_mrcal
from rigcal.calib.mrcal_model import board_lattice, optimization_inputs
from rigcal.errors import InputError
from rigcal.rig.calibrate import RigCalibration
from rigcal.rig.observations import RigObservations
from rigcal.rig.orientation import with_turns


def export(rig_file: Path, folder: Path, tools: Sequence[str] = tuple(EXPORTERS)
           ) -> list[ExportReport]:
    """The rig of `rig_file` (rigcal-rig) as each of `tools`' files in `folder`; an error
    about one camera names the rig file."""
    rig = read_rig(rig_file)
    try:
        return export_rig(rig, folder, tools=tools)
    except InputError as exc:
        if exc.source is not None:
            raise
        raise InputError(exc.message, source=str(rig_file), field=exc.field) from None


def rig_optimization_inputs(data: RigObservations, result: RigCalibration) -> dict | None:
    """mrcal's optimization_inputs of `result` solved from `data`, or None when mrcal cannot
    state that problem (a non-planar or irregular target, cameras of different models or
    models mrcal lacks).  The views carry the labels the solve used (a symmetric board's
    relabelled views, result.view_turns), so that mrcal's residuals are rigcal's."""
    lattice = board_lattice(data.target_points)
    if lattice is None:
        return None
    data = with_turns(data, result.view_turns)
    outliers = result.outliers if result.outliers is not None else \
        np.zeros(data.seen.shape, bool)
    return optimization_inputs(
        lattice=lattice, pixels=data.pixels, outliers=outliers, models=data.models,
        intrinsics=[c.params for c in result.rig.cameras], image_sizes=data.image_sizes,
        cam_from_rig=[c.cam_from_rig for c in result.rig.cameras],
        rig_from_target=result.rig_from_target, target_warp=result.target_warp,
        regularized=result.regularized, weights=data.weights)


def write_cameramodels(data: RigObservations, result: RigCalibration, folder: Path, *,
                       prefix: str = "camera-") -> list[ExportReport]:
    """FOLDER/<prefix><i>.cameramodel of every camera of `result`, carrying the problem
    (optimization_inputs) where mrcal can state it, so that mrcal-show-residuals and
    mrcal-show-projection-uncertainty work on them."""
    inputs = rig_optimization_inputs(data, result)
    note = f"{result.method}, RMS {result.rms_px:.4f} px per point over " \
        f"{result.num_observations} inliers"
    if inputs is None:
        note += "; no optimization_inputs (mrcal cannot state this target or these models)"
    return write_mrcal(result.rig, folder, prefix=prefix, optimization_inputs=inputs, note=note)
