"""BoofCV's stereo calibration (`stereo.yaml`, model `stereo_camera`) as a CameraRig.

BoofCV writes each camera as `pinhole` (fx, fy, cx, cy, skew, width, height)
plus `radial_tangential` (radial k1..kn, t1, t2), the OpenCV/Brown polynomial
in normalized coordinates (x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + tangential
with t1, t2 = OpenCV's p1, p2), and `rightToLeft`: x_left = R x_right + T, R
row-major, T in the calibration target's units (mm for Bumblebee2_Chess).
BoofCV samples pixels at integer coordinates (pixel centres), as rigcal does,
so pixel coordinates need no shift.  The rig frame is the left camera's.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import yaml

from rigcal.calib import poses
from rigcal.calib.camera import Camera, CameraRig, default_provenance
from rigcal.errors import FileFormatError, InputError

#: rigcal model by number of BoofCV radial terms (tangential always included).
_MODEL_BY_RADIAL = {0: "opencv4", 1: "opencv4", 2: "opencv4", 3: "opencv5"}
_ROTATION_TOLERANCE = 1e-6


def _field(document, keys: str, path: str):
    value = document
    for key in keys.split("."):
        if not isinstance(value, dict) or key not in value:
            raise FileFormatError("is missing", source=path, field=keys)
        value = value[key]
    return value


def _number(document, keys: str, path: str) -> float:
    value = _field(document, keys, path)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise FileFormatError(f"must be a finite number, got {value!r}", source=path, field=keys)
    return float(value)


def _camera(document, side: str, path: str) -> Camera:
    names = ("fx", "fy", "cx", "cy")
    pinhole = [_number(document, f"{side}.pinhole.{n}", path) for n in names]
    if _number(document, f"{side}.pinhole.skew", path) != 0.0:
        raise FileFormatError("a non-zero skew with distortion has no rigcal model",
                              source=path, field=f"{side}.pinhole.skew")
    model = _field(document, f"{side}.model", path)
    if model != "pinhole_radial_tangential":
        raise FileFormatError(f"must be pinhole_radial_tangential, got {model!r}",
                              source=path, field=f"{side}.model")
    radial = _field(document, f"{side}.radial_tangential.radial", path) or []
    if not isinstance(radial, list) or len(radial) not in _MODEL_BY_RADIAL:
        raise FileFormatError(f"must list 0..3 radial terms, got {radial!r}", source=path,
                              field=f"{side}.radial_tangential.radial")
    k = list(radial) + [0.0] * (3 - len(radial))
    t1 = _number(document, f"{side}.radial_tangential.t1", path)
    t2 = _number(document, f"{side}.radial_tangential.t2", path)
    name = _MODEL_BY_RADIAL[len(radial)]
    params = pinhole + [k[0], k[1], t1, t2] + ([k[2]] if name == "opencv5" else [])
    size = (int(_number(document, f"{side}.pinhole.width", path)),
            int(_number(document, f"{side}.pinhole.height", path)))
    return Camera(side, name, np.array(params), size)


def read_boofcv_stereo(path: str | os.PathLike, *, unit_m: float = 1e-3) -> CameraRig:
    """Reads BoofCV's stereo.yaml -> CameraRig (cameras "left", "right"; rig frame =
    left).  unit_m: metres per unit of the file's translation (1e-3 for mm)."""
    path = str(path)
    try:
        document = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read: {getattr(exc, 'strerror', None) or exc}",
                         source=path) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        raise FileFormatError(f"not valid YAML: {getattr(exc, 'problem', exc)}", source=path,
                              line=None if mark is None else mark.line + 1) from None
    if not isinstance(document, dict) or document.get("model") != "stereo_camera":
        raise FileFormatError("must be a BoofCV stereo calibration (model: stereo_camera)",
                              source=path, field="model")
    left, right = _camera(document, "left", path), _camera(document, "right", path)
    rotation = _field(document, "rightToLeft.rotation", path)
    R = np.asarray(rotation, dtype=float).reshape(3, 3) if isinstance(rotation, list) and \
        len(rotation) == 9 else None
    if R is None or not poses.is_rotation(R, tolerance=_ROTATION_TOLERANCE):
        raise FileFormatError("must be 9 numbers of a rotation matrix (row-major)",
                              source=path, field="rightToLeft.rotation")
    T = np.array([_number(document, f"rightToLeft.{a}", path) for a in "xyz"]) * unit_m
    right_from_left = poses.invert(R, T)
    right = Camera(right.name, right.model, right.params, right.image_size, right_from_left)
    return CameraRig((left, right), default_provenance(inputs={"boofcv": path},
                                                       options={"unit_m": unit_m}))
