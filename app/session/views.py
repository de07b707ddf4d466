"""results/perview/views.json (rigcal-views v1): the per-view stage's results as a session
keeps them, every view by camera and position name, floats written exactly (JSON uses
repr), so that INITIAL from the file equals INITIAL from the calibrations themselves."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from rigcal.app.session.config import FORMAT_VERSION, SessionConfig
from rigcal.calib.models import model_info
from rigcal.calib.poses import is_rotation
from rigcal.fileio import Fields, read_json
from rigcal.rig.observations import RigObservations
from rigcal.rig.per_view import PerViewCalibrations, ViewCalibration

VIEWS_FORMAT = "rigcal-views"


def views_path(config: SessionConfig) -> Path:
    return config.folder / "results" / "perview" / "views.json"


def views_document(data: RigObservations, per_view: PerViewCalibrations) -> dict:
    """The views.json document of `per_view`, the per-view results of `data`."""
    return {"format": VIEWS_FORMAT, "version": FORMAT_VERSION,
            "warnings": list(per_view.warnings),
            "views": [{"camera": data.camera_names[v.camera],
                       "position": data.position_names[v.position],
                       "params": np.asarray(v.params).tolist(),
                       "R_cam_from_target": np.asarray(v.R_cam_from_target).tolist(),
                       "t_cam_from_target": np.asarray(v.t_cam_from_target).tolist(),
                       "rms_px": float(v.rms_px)} for v in per_view.views]}


def read_views(config: SessionConfig, data: RigObservations) -> PerViewCalibrations:
    """The session's views.json, of the observations `data`: a view names a camera and a
    position of them, params of the camera's model and a finite pose (FileFormatError
    naming the file and field otherwise)."""
    path = views_path(config)
    fields = Fields(path)
    document = fields.header(read_json(path, what="per-view results file"), VIEWS_FORMAT,
                             FORMAT_VERSION)
    cameras = {n: c for c, n in enumerate(data.camera_names)}
    positions = {n: j for j, n in enumerate(data.position_names)}
    views = [_read_view(fields, view, f"views[{k}]", data, cameras, positions)
             for k, view in enumerate(fields.get(document, "views", "views", list))]
    warnings = fields.get(document, "warnings", "warnings", list, [])
    if not all(isinstance(w, str) for w in warnings):
        fields.fail("warnings", "must be a list of strings")
    return PerViewCalibrations(tuple(views), tuple(warnings))


def _read_view(fields: Fields, view, where: str, data: RigObservations,
               cameras: dict[str, int], positions: dict[str, int]) -> ViewCalibration:
    """One ViewCalibration of views.json: camera and position by name, params (N,) of the
    camera's model, R (3, 3) a rotation, t (3,), rms_px >= 0."""
    view = fields.mapping(view, where)
    indices = []
    for key, by_name in (("camera", cameras), ("position", positions)):
        name = fields.get(view, key, f"{where}.{key}", str)
        if name not in by_name:
            fields.fail(f"{where}.{key}", f"{name!r} is not a {key} of the session's "
                        "observations; rerun the session")
        indices.append(by_name[name])
    camera, position = indices
    params = fields.numbers(fields.get(view, "params", f"{where}.params", list),
                            f"{where}.params", (model_info(data.models[camera]).num_params,))
    R = fields.numbers(fields.get(view, "R_cam_from_target", f"{where}.R_cam_from_target",
                                  list), f"{where}.R_cam_from_target", (3, 3))
    if not is_rotation(R, tolerance=1e-6):
        fields.fail(f"{where}.R_cam_from_target", "is not a rotation matrix")
    t = fields.numbers(fields.get(view, "t_cam_from_target", f"{where}.t_cam_from_target",
                                  list), f"{where}.t_cam_from_target", (3,))
    rms = fields.get(view, "rms_px", f"{where}.rms_px", float)
    if not rms >= 0:
        fields.fail(f"{where}.rms_px", f"must be a finite number >= 0, got {rms!r}")
    return ViewCalibration(camera, position, params, R, t, rms)
