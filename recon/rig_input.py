"""Rigs for reconstruction from whatever calibration the user has: a native
rigcal-rig file, mrcal .cameramodel files (one per camera), or BoofCV's
stereo.yaml.  The rig frame of the result is the first camera's."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np

from rigcal.calib import poses
from rigcal.calib.camera import Camera, CameraRig, default_provenance, read_rig
from rigcal.calib.models import models
from rigcal.errors import InputError
from rigcal.recon.boofcv import read_boofcv_stereo

#: mrcal lens model -> rigcal model with the same formula and parameter order.
MODEL_BY_MRCAL_LENSMODEL = {m.mrcal_lensmodel: m.name for m in models() if m.mrcal_lensmodel}


def _cameramodel_camera(path: str) -> tuple[Camera, poses.Pose]:
    import mrcal

    try:
        model = mrcal.cameramodel(path)
    except Exception as exc:  # noqa: BLE001 - mrcal raises many types for a bad file
        raise InputError(f"not a readable mrcal .cameramodel: {exc}", source=path) from None
    lensmodel, params = model.intrinsics()
    if lensmodel not in MODEL_BY_MRCAL_LENSMODEL:
        raise InputError(f"lens model {lensmodel} has no rigcal equivalent (supported: "
                         f"{', '.join(MODEL_BY_MRCAL_LENSMODEL)})", source=path)
    Rt = model.extrinsics_Rt_fromref()
    camera = Camera(Path(path).stem, MODEL_BY_MRCAL_LENSMODEL[lensmodel], np.asarray(params),
                    tuple(int(v) for v in model.imagersize()))
    return camera, poses.Pose(Rt[:3], Rt[3])


def rig_from_cameramodels(paths: Sequence[str | os.PathLike]) -> CameraRig:
    """mrcal .cameramodel files -> CameraRig; cam_from_rig re-expressed relative to
    the first camera (cam_k_from_cam0 = cam_k_from_ref ∘ ref_from_cam0)."""
    loaded = [_cameramodel_camera(str(p)) for p in paths]
    names = [c.name for c, _ in loaded]
    if len(set(names)) != len(names):  # same stem in two folders
        names = [f"{name}-{i}" for i, name in enumerate(names)]
    ref_from_cam0 = poses.invert(*loaded[0][1])
    cameras = tuple(Camera(name, c.model, c.params, c.image_size,
                           poses.compose(*cam_from_ref, *ref_from_cam0))
                    for name, (c, cam_from_ref) in zip(names, loaded))
    return CameraRig(cameras, default_provenance(inputs={"mrcal": [str(p) for p in paths]}))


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
