"""Rigs for reconstruction from whatever calibration the user has: a native
rigcal-rig file, mrcal .cameramodel files (one per camera), or BoofCV's
stereo.yaml.  The rig frame of the result is the first camera's."""
from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from rigcal.calib import poses
from rigcal.calib.bundle import POSE_TANGENT_NAMES, ParameterCovariance, ParameterLabel
from rigcal.calib.camera import Camera, CameraRig, default_provenance, read_rig
from rigcal.calib.models import model_info, models
from rigcal.calib.mrcal_model import load_mrcal
from rigcal.errors import FileFormatError, InputError
from rigcal.fileio import read_json, read_text
from rigcal.recon.boofcv import read_boofcv_stereo
from rigcal.recon.table import MAX_MAGNITUDE

#: mrcal lens model -> rigcal model with the same formula and parameter order.
MODEL_BY_MRCAL_LENSMODEL = {m.mrcal_lensmodel: m.name for m in models() if m.mrcal_lensmodel}


def _cameramodel_camera(path: str) -> tuple[Camera, poses.Pose]:
    mrcal = load_mrcal()
    # Decoded here (fileio) so that a bad byte is named by its line, not mrcal's offset.
    text = read_text(path, what="mrcal .cameramodel")
    try:
        model = mrcal.cameramodel(io.StringIO(text))
    except Exception as exc:  # noqa: BLE001 - mrcal raises many types for a bad file
        raise InputError(f"not a readable mrcal .cameramodel: {exc}", source=path) from None
    lensmodel, params = model.intrinsics()
    if lensmodel not in MODEL_BY_MRCAL_LENSMODEL:
        raise InputError(f"lens model {lensmodel} has no rigcal equivalent (supported: "
                         f"{', '.join(MODEL_BY_MRCAL_LENSMODEL)})", source=path)
    for k, value in enumerate(params):
        if not abs(value) <= MAX_MAGNITUDE:
            raise FileFormatError(f"must be finite with |value| <= {MAX_MAGNITUDE:g}, got "
                                  f"{value}", source=path, field=f"intrinsics[{k}]")
    Rt = model.extrinsics_Rt_fromref()
    try:
        camera = Camera(Path(path).stem, MODEL_BY_MRCAL_LENSMODEL[lensmodel],
                        np.asarray(params), tuple(int(v) for v in model.imagersize()),
                        poses.Pose(Rt[:3], Rt[3]))
    except InputError as exc:  # the model's own checks, naming the file's field
        names = model_info(MODEL_BY_MRCAL_LENSMODEL[lensmodel]).param_names
        field = {"params": f"intrinsics[{names.index(exc.field)}]" if exc.field in names
                 else "intrinsics", "image_size": "imagersize"}.get(exc.source, "extrinsics")
        raise FileFormatError(exc.message, source=path, field=field) from None
    return camera, camera.cam_from_rig


def rig_from_cameramodels(paths: Sequence[str | os.PathLike]) -> CameraRig:
    """mrcal .cameramodel files -> CameraRig; cam_from_rig re-expressed relative to
    the first camera (cam_k_from_cam0 = cam_k_from_ref ∘ ref_from_cam0)."""
    loaded = [_cameramodel_camera(str(p)) for p in paths]
    names = [c.name for c, _ in loaded]
    if len(set(names)) != len(names):  # same stem in two folders
        names = [f"{name}-{i}" for i, name in enumerate(names)]
    ref_from_cam0 = poses.invert(*loaded[0][1])
    cameras = []
    for path, name, (c, cam_from_ref) in zip(paths, names, loaded):
        try:
            cameras.append(Camera(name, c.model, c.params, c.image_size,
                                  poses.compose(*cam_from_ref, *ref_from_cam0)))
        except InputError as exc:  # e.g. too far from the first camera
            raise FileFormatError(f"relative to {paths[0]}: {exc.message}", source=str(path),
                                  field="extrinsics") from None
    return CameraRig(tuple(cameras),
                     default_provenance(inputs={"mrcal": [str(p) for p in paths]}))


def load_rig(paths: Sequence[str | os.PathLike]) -> CameraRig:
    """A rig from one native rig file or BoofCV stereo.yaml, or from .cameramodel files."""
    paths = [str(p) for p in paths]
    if not paths:
        raise InputError("give a rig file or mrcal .cameramodel files", source="RIG")
    if all(p.endswith(".cameramodel") for p in paths):
        return rig_from_cameramodels(paths)
    if len(paths) != 1:
        raise InputError(f"give one rig file, or .cameramodel files only; got {paths}",
                         source="RIG")
    if paths[0].endswith((".yaml", ".yml")):
        return read_boofcv_stereo(paths[0])
    return read_rig(paths[0])


def rig_covariance_from_calibration(path: str | os.PathLike,
                                    rig: CameraRig) -> ParameterCovariance:
    """The rig's parameter uncertainty from a rigcal-calibration summary, as a
    ParameterCovariance in calib.bundle's labels and tangent convention: the full
    joint matrix of its `covariance` field when present (`rigcal rig` writes it with
    LM/SLM), otherwise a diagonal from params_std and cam_from_rig_std per camera
    (older files: the correlations between parameters are then lost)."""
    path = str(path)
    document = read_json(path)
    if not isinstance(document, dict) or document.get("format") != "rigcal-calibration":
        raise FileFormatError("must be a rigcal-calibration file (written by rigcal rig)",
                              source=path, field="format")
    cameras = document.get("cameras")
    if not isinstance(cameras, list) or len(cameras) != len(rig.cameras):
        raise FileFormatError(f"must list the rig's {len(rig.cameras)} cameras",
                              source=path, field="cameras")
    labels, variances = [], []
    for index, (entry, camera) in enumerate(zip(cameras, rig.cameras)):
        field = f"cameras[{index}]"
        if not isinstance(entry, dict) or entry.get("name") != camera.name:
            raise FileFormatError(f"must describe camera {camera.name!r}", source=path,
                                  field=f"{field}.name")
        blocks = (("intrinsics", model_info(camera.model).param_names,
                   _std_values(entry, "params_std", path, field, dict)),
                  ("cam_from_rig", POSE_TANGENT_NAMES,
                   _std_values(entry, "cam_from_rig_std", path, field, list)))
        for block, names, values in blocks:
            for name, value in zip(names, values):
                if value is not None:
                    labels.append(ParameterLabel(block, index, name))
                    variances.append(float(value)**2)
    if document.get("covariance") is not None:  # after the per-camera checks above
        return _full_covariance(document["covariance"], rig, path)
    return ParameterCovariance(np.diag(variances).reshape(len(labels), len(labels)),
                               tuple(labels))


def _std_values(entry: dict, key: str, path: str, field: str, kind: type) -> list:
    """Standard deviations (None = fixed) of one block, in the block's order."""
    value = entry.get(key)
    if not isinstance(value, kind):
        raise FileFormatError(f"must be {'an object' if kind is dict else 'a list'}",
                              source=path, field=f"{field}.{key}")
    values = list(value.values()) if kind is dict else value
    for v in values:
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))
                              or not 0 <= v <= MAX_MAGNITUDE):
            raise FileFormatError(f"must hold numbers in [0, {MAX_MAGNITUDE:g}] or null, got "
                                  f"{v!r}", source=path, field=f"{field}.{key}")
    return values


def _full_covariance(value, rig: CameraRig, path: str) -> ParameterCovariance:
    """The `covariance` field {parameters: [{block, camera, name}] (F,), matrix (F, F)}
    checked against the rig (labels, shape, symmetry, non-negative diagonal)."""
    if not isinstance(value, dict):
        raise FileFormatError("must be an object {parameters, matrix}", source=path,
                              field="covariance")
    labels = _covariance_labels(value.get("parameters"), rig, path)
    try:
        matrix = np.asarray(value.get("matrix"), dtype=float)
    except (TypeError, ValueError, OverflowError):  # OverflowError: an integer beyond 1e308
        raise FileFormatError("must be a square matrix of numbers", source=path,
                              field="covariance.matrix") from None
    size = len(labels)
    # Variances of standard deviations up to MAX_MAGNITUDE: products stay finite.
    if matrix.shape != (size, size) or not np.all(np.abs(matrix) <= MAX_MAGNITUDE**2):
        raise FileFormatError(f"must be a finite {size}x{size} matrix (one row per "
                              f"parameter, |entries| <= {MAX_MAGNITUDE**2:g}), got shape "
                              f"{matrix.shape}", source=path, field="covariance.matrix")
    scale = max(float(np.max(np.abs(matrix))), np.finfo(float).tiny) if size else 1.0
    # JSON round-trips doubles exactly; 1e-9 relative allows other writers' rounding.
    if np.max(np.abs(matrix - matrix.T), initial=0.0) > 1e-9 * scale or np.any(np.diag(matrix) < 0):
        raise FileFormatError("must be symmetric with a non-negative diagonal", source=path,
                              field="covariance.matrix")
    return ParameterCovariance(matrix, tuple(labels))


_BLOCK_NAMES = {"intrinsics": lambda camera: model_info(camera.model).param_names,
                "cam_from_rig": lambda camera: POSE_TANGENT_NAMES}


def _covariance_labels(value, rig: CameraRig, path: str) -> list[ParameterLabel]:
    """ParameterLabel per row from [{block, camera, name}], each checked against the rig."""
    if not isinstance(value, list):
        raise FileFormatError("must be a list of {block, camera, name}", source=path,
                              field="covariance.parameters")
    labels = []
    for row, entry in enumerate(value):
        field = f"covariance.parameters[{row}]"
        if not isinstance(entry, dict):
            raise FileFormatError("must be an object {block, camera, name}", source=path,
                                  field=field)
        block, camera, name = entry.get("block"), entry.get("camera"), entry.get("name")
        if block not in _BLOCK_NAMES:
            raise FileFormatError(f"block must be one of {', '.join(_BLOCK_NAMES)}, got "
                                  f"{block!r}", source=path, field=f"{field}.block")
        if isinstance(camera, bool) or not isinstance(camera, int) or not \
                0 <= camera < len(rig.cameras):
            raise FileFormatError(f"camera must be an index in [0, {len(rig.cameras)}), got "
                                  f"{camera!r}", source=path, field=f"{field}.camera")
        if name not in _BLOCK_NAMES[block](rig.cameras[camera]):
            raise FileFormatError(f"{name!r} is not a {block} parameter of camera "
                                  f"{rig.cameras[camera].name!r}", source=path,
                                  field=f"{field}.name")
        labels.append(ParameterLabel(block, camera, name))
    if len(set(labels)) != len(labels):
        raise FileFormatError("lists a parameter twice", source=path,
                              field="covariance.parameters")
    return labels
