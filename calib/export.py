"""Export a rig to other tools: mrcal .cameramodel, OpenCV FileStorage YAML,
CamCal .cam, Kalibr camchain YAML.

A camera whose model has an exact equivalent in the tool is written exactly.
Otherwise the tool's richest compatible model is fitted over the imager
(rigcal.calib.convert.fit_model) and the worst projection difference is
reported in the returned ExportReport — never silently.
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from rigcal.calib import poses
from rigcal.calib.camera import Camera, CameraRig
from rigcal.calib.convert import fit_model
from rigcal.calib.models import model_info, models
from rigcal.calib.mrcal_model import load_mrcal
from rigcal.errors import InputError
from rigcal.fileio import atomic_path, atomic_write_text


@dataclasses.dataclass(frozen=True)
class ExportReport:
    """What one export wrote for one camera.

    camera     camera name
    path       file written
    tool       "mrcal" | "opencv" | "camcal" | "kalibr"
    model      the tool's model name as written
    exact      True when the written model reproduces rigcal's exactly
    worst_px   worst projection difference over the imager (0 when exact)
    """

    camera: str
    path: Path
    tool: str
    model: str
    exact: bool
    worst_px: float


def _intrinsics_for(camera: Camera, accepted: Sequence[str], fallback: str):
    """(model, params, exact, worst_px): the camera's own model if `accepted`, else a fit."""
    if camera.model in accepted:
        return camera.model, camera.params, True, 0.0
    try:
        fit = fit_model(camera.model, camera.params, fallback, camera.image_size)
    except InputError as exc:
        raise InputError(f"camera {camera.name!r} ({camera.model}) cannot be exported as "
                         f"{fallback}: {exc.message}", field=f"{camera.name}.params") from None
    return fit.model, fit.params, fit.exact, fit.difference.worst_px


def _cam_from_cam0(rig: CameraRig, index: int) -> poses.Pose:
    """cam_i_from_cam_0 = cam_i_from_rig ∘ rig_from_cam_0."""
    rig_from_cam0 = poses.invert(*rig.cameras[0].cam_from_rig)
    return poses.compose(*rig.cameras[index].cam_from_rig, *rig_from_cam0)


# -------------------------------------------------------------------- mrcal --

def _mrcal_exact(model: str) -> tuple[str, ...]:
    """(model,) when mrcal has `model` exactly (configured models too: their lens model
    names carry the configuration), else ()."""
    return (model,) if model_info(model).mrcal_lensmodel else ()


def _mrcal_fallback(model: str) -> str:
    return "stereographic" if model_info(model).wide_angle else "opencv5"


def write_mrcal(rig: CameraRig, folder: str | os.PathLike, *, prefix: str = "camera-",
                optimization_inputs: dict | None = None,
                note: str = "") -> list[ExportReport]:
    """One mrcal .cameramodel per camera, FOLDER/<prefix><i>.cameramodel, extrinsics
    included (mrcal's rt_cam_ref = our cam_from_rig).  With `optimization_inputs`
    (calib.mrcal_model.optimization_inputs of the solve that made `rig`) every file carries
    them, so that mrcal's tools can judge the calibration; the models are then exact.
    Without, models that have no mrcal equivalent are fitted with LENSMODEL_OPENCV5
    (opencv8's rational terms are degenerate in such fits: numerator and denominator run
    away together), wide-angle ones with LENSMODEL_STEREOGRAPHIC (the mrcal model that
    images their whole field; the worst difference is reported).  `note` is added to
    each file's comment."""
    mrcal = load_mrcal()
    reports = []
    for index, camera in enumerate(rig.cameras):
        if optimization_inputs is not None:
            cameramodel = mrcal.cameramodel(optimization_inputs=optimization_inputs,
                                            icam_intrinsics=index)
            model, exact, worst = camera.model, True, 0.0
            lensmodel = optimization_inputs["lensmodel"]
        else:
            model, params, exact, worst = _intrinsics_for(camera, _mrcal_exact(camera.model),
                                                          _mrcal_fallback(camera.model))
            lensmodel = model_info(model).mrcal_lensmodel
            rt = np.concatenate([poses.rotvec_from_matrix(camera.cam_from_rig.R),
                                 camera.cam_from_rig.t])
            cameramodel = mrcal.cameramodel(intrinsics=(lensmodel, np.asarray(params)),
                                            imagersize=np.array(camera.image_size),
                                            extrinsics_rt_fromref=rt)
        path = Path(folder) / f"{prefix}{index}.cameramodel"
        comment = (f"rigcal camera '{camera.name}' ({camera.model})"
                   + ("" if exact else f"; fitted as {lensmodel}, worst difference "
                      f"{worst:.3g} px") + (f"; {note}" if note else ""))
        with atomic_path(path) as tmp:
            cameramodel.write(str(tmp), note=comment)
        reports.append(ExportReport(camera.name, path, "mrcal", lensmodel, exact, worst))
    return reports


# ------------------------------------------------------------------- OpenCV --

_OPENCV_EXACT = tuple(m.name for m in models()
                      if m.opencv_num_distortion >= 0 or m.opencv_module)
#: Parameters of each cv2 lens module between fx fy cx cy and its distortion vector D:
#: cv2.omnidir's xi.
_OPENCV_MODULE_EXTRAS = {"": (), "fisheye": (), "omnidir": ("xi",)}


def _wide_or(model: str, perspective: str) -> str:
    """The fallback model of an export: kannala_brandt (cv2.fisheye, Kalibr pinhole-equi:
    images the whole field) for a wide-angle camera, else `perspective`."""
    return "kannala_brandt" if model_info(model).wide_angle else perspective


def _camera_matrix(params: np.ndarray) -> np.ndarray:
    fx, fy, cx, cy = params[:4]
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def write_opencv(rig: CameraRig, path: str | os.PathLike) -> list[ExportReport]:
    """OpenCV FileStorage YAML: per camera i `model_i` (the cv2 module whose functions take
    it: "pinhole" = cv2 core, "fisheye" = cv2.fisheye, "omnidir" = cv2.omnidir, which also
    takes `xi_i`), `K_i`, `D_i`, `R_i`, `T_i` (cam_i_from_rig), `image_size_i`; and for
    every i > 0 the stereo pair (0, i) exactly as cv2.stereoRectify takes it: `R_0_i`,
    `T_0_i` = cam_i_from_cam_0 (metres).  Models without an OpenCV equivalent are fitted
    with opencv5, wide-angle ones with kannala_brandt (cv2.fisheye)."""
    import cv2

    path = Path(path)
    reports = []
    with atomic_path(path) as tmp:
        storage = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
        storage.write("camera_count", len(rig.cameras))
        for index, camera in enumerate(rig.cameras):
            model, params, exact, worst = _intrinsics_for(camera, _OPENCV_EXACT,
                                                          _wide_or(camera.model, "opencv5"))
            module = model_info(model).opencv_module
            extras = _OPENCV_MODULE_EXTRAS[module]
            storage.write(f"name_{index}", camera.name)
            storage.write(f"model_{index}", module or "pinhole")
            storage.write(f"image_size_{index}", np.array(camera.image_size, dtype=np.int32))
            storage.write(f"K_{index}", _camera_matrix(params))
            for offset, name in enumerate(extras):
                storage.write(f"{name}_{index}", float(params[4 + offset]))
            storage.write(f"D_{index}", np.asarray(params[4 + len(extras):],
                                                   dtype=np.float64).reshape(1, -1))
            storage.write(f"R_{index}", camera.cam_from_rig.R)
            storage.write(f"T_{index}", camera.cam_from_rig.t.reshape(3, 1))
            if index > 0:
                pair = _cam_from_cam0(rig, index)
                storage.write(f"R_0_{index}", pair.R)
                storage.write(f"T_0_{index}", pair.t.reshape(3, 1))
            reports.append(ExportReport(camera.name, path, "opencv", model, exact, worst))
        storage.release()
    return reports


# ------------------------------------------------------------------- CamCal --

_CAMCAL_EXACT = tuple(m.name for m in models()
                      if m.camcal_model_id >= 0) + ("pinhole",)


def camcal_cam_text(camera: Camera, *, model: str, params: np.ndarray) -> str:
    """rigcal's CamCal .cam text (the manual §5 names the file but not its layout;
    this layout is rigcal's, documented in the README).  CamCal's image origin is
    the corner of the top-left pixel (manual §2.2), so u0 = cx + 0.5, v0 = cy + 0.5;
    T is in millimetres, as CamCal's set-up files."""
    info = model_info(model)
    model_id = info.camcal_model_id if info.camcal_model_id >= 0 else 0
    R, t = camera.cam_from_rig
    lines = [
        "# CamCal camera, written by rigcal (origin: corner of the top-left pixel; T in mm)",
        f"model {model_id}",
        f"size {camera.image_size[0]} {camera.image_size[1]}",
        f"au {params[0]!r}", f"av {params[1]!r}",
        f"u0 {params[2] + 0.5!r}", f"v0 {params[3] + 0.5!r}",
        "distortion " + " ".join(repr(float(v)) for v in params[4:]),
        *(f"R{i} {R[i, 0]!r} {R[i, 1]!r} {R[i, 2]!r}" for i in range(3)),
        "T " + " ".join(repr(float(v)) for v in 1000.0 * t),
    ]
    return "\n".join(lines) + "\n"


def write_camcal(rig: CameraRig, folder: str | os.PathLike, *,
                 prefix: str = "camera-") -> list[ExportReport]:
    """One CamCal .cam per camera; non-CamCal models are fitted with model #7 (radial)."""
    reports = []
    for index, camera in enumerate(rig.cameras):
        model, params, exact, worst = _intrinsics_for(camera, _CAMCAL_EXACT, "camcal7")
        path = Path(folder) / f"{prefix}{index}.cam"
        atomic_write_text(path, camcal_cam_text(camera, model=model, params=np.asarray(params)))
        reports.append(ExportReport(camera.name, path, "camcal", model, exact, worst))
    return reports


# ------------------------------------------------------------------- Kalibr --

_KALIBR_EXACT = tuple(m.name for m in models() if m.kalibr_model)
#: Kalibr's intrinsics vector per camera_model: these of rigcal's parameters after
#: fx fy cx cy come first, then fu fv pu pv (Kalibr's order); the rest is the distortion.
_KALIBR_PROJECTION_EXTRAS = {"pinhole": 0, "omni": 1, "ds": 2, "eucm": 2}


def _kalibr_lines(camera: Camera, model: str, params: np.ndarray) -> list[str]:
    """The camera_model ... distortion_coeffs lines of one camchain entry."""
    camera_model, distortion_model = model_info(model).kalibr_model.split("-")
    extras = _KALIBR_PROJECTION_EXTRAS[camera_model]
    intrinsics = [*params[4:4 + extras], *params[:4]]
    return [f"  camera_model: {camera_model}",
            f"  intrinsics: [{', '.join(repr(float(v)) for v in intrinsics)}]",
            f"  distortion_model: {distortion_model}",
            f"  distortion_coeffs: [{', '.join(repr(float(v)) for v in params[4 + extras:])}]"]


def kalibr_camchain_text(rig: CameraRig) -> tuple[str, list[tuple[str, str, bool, float]]]:
    """Kalibr camchain YAML and, per camera, (name, Kalibr model, exact, worst_px).  A model
    Kalibr has (pinhole-radtan = opencv4, pinhole-equi, omni-radtan, ds-none, eucm-none) is
    written exactly; others are fitted with radtan (opencv4), wide-angle ones with
    pinhole-equi.  T_cn_cnm1 is cam_n_from_cam_{n-1} (Kalibr's convention), metres."""
    lines, fits = [], []
    previous: poses.Pose | None = None
    for index, camera in enumerate(rig.cameras):
        model, params, exact, worst = _intrinsics_for(camera, _KALIBR_EXACT,
                                                      _wide_or(camera.model, "opencv4"))
        fits.append((camera.name, model_info(model).kalibr_model, exact, worst))
        lines += [f"cam{index}:", *_kalibr_lines(camera, model, np.asarray(params)),
                  f"  resolution: [{camera.image_size[0]}, {camera.image_size[1]}]",
                  f"  rostopic: /cam{index}/image_raw"]
        if previous is not None:
            T = poses.matrix_from_pose(*poses.compose(*camera.cam_from_rig,
                                                       *poses.invert(*previous)))
            lines.append("  T_cn_cnm1:")
            lines += [f"  - [{', '.join(repr(float(v)) for v in row)}]" for row in T]
        previous = camera.cam_from_rig
    return "\n".join(lines) + "\n", fits


def write_kalibr(rig: CameraRig, path: str | os.PathLike) -> list[ExportReport]:
    """Kalibr camchain YAML (kalibr_camchain_text)."""
    text, fits = kalibr_camchain_text(rig)
    atomic_write_text(path, text)
    return [ExportReport(name, Path(path), "kalibr", model, exact, worst)
            for name, model, exact, worst in fits]


EXPORTERS = {
    "mrcal": lambda rig, out: write_mrcal(rig, out),
    "opencv": lambda rig, out: write_opencv(rig, Path(out) / "rig-opencv.yaml"),
    "camcal": lambda rig, out: write_camcal(rig, out),
    "kalibr": lambda rig, out: write_kalibr(rig, Path(out) / "camchain.yaml"),
}


def export_rig(rig: CameraRig, folder: str | os.PathLike, *,
               tools: Sequence[str] = tuple(EXPORTERS)) -> list[ExportReport]:
    """Writes every requested tool's files into `folder`; returns all reports."""
    unknown = [t for t in tools if t not in EXPORTERS]
    if unknown:
        raise InputError(f"unknown export tool(s) {unknown}; known: {', '.join(EXPORTERS)}",
                         source="tools")
    reports: list[ExportReport] = []
    for tool in tools:
        reports += EXPORTERS[tool](rig, folder)
    return reports
