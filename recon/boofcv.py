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
from typing import Sequence

import numpy as np

from rigcal.calib import poses
from rigcal.calib.camera import Camera, CameraRig, default_provenance
from rigcal.errors import FileFormatError, InputError
from rigcal.fileio import read_yaml
from rigcal.recon.table import MAX_MAGNITUDE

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


def _finite(value, path: str, field: str) -> float:
    """A YAML number (not true/false), finite with |value| <= MAX_MAGNITUDE."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or \
            not abs(value) <= MAX_MAGNITUDE:
        raise FileFormatError(f"must be a finite number (|value| <= {MAX_MAGNITUDE:g}), got "
                              f"{value!r}", source=path, field=field)
    return float(value)


def _number(document, keys: str, path: str) -> float:
    return _finite(_field(document, keys, path), path, keys)


def _numbers(document, keys: str, path: str, counts: Sequence[int]) -> list[float]:
    """A YAML list of finite numbers whose length is one of `counts`; an empty or null
    value is [] when 0 is allowed."""
    value = _field(document, keys, path)
    value = [] if value is None and 0 in counts else value
    if not isinstance(value, list) or len(value) not in counts:
        raise FileFormatError(f"must list {' or '.join(map(str, counts))} numbers, got "
                              f"{value!r}", source=path, field=keys)
    return [_finite(v, path, f"{keys}[{i}]") for i, v in enumerate(value)]


def _pixels(document, keys: str, path: str) -> int:
    value = _field(document, keys, path)
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise FileFormatError(f"must be a positive integer (pixels), got {value!r}",
                              source=path, field=keys)
    return value


#: The file's field of each rigcal parameter (for Camera's own checks).
_FIELD_OF_PARAM = {"fx": "pinhole.fx", "fy": "pinhole.fy", "cx": "pinhole.cx",
                   "cy": "pinhole.cy", "k1": "radial_tangential.radial[0]",
                   "k2": "radial_tangential.radial[1]", "k3": "radial_tangential.radial[2]",
                   "p1": "radial_tangential.t1", "p2": "radial_tangential.t2"}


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
    radial = _numbers(document, f"{side}.radial_tangential.radial", path,
                      tuple(_MODEL_BY_RADIAL))
    k = radial + [0.0] * (3 - len(radial))
    t1 = _number(document, f"{side}.radial_tangential.t1", path)
    t2 = _number(document, f"{side}.radial_tangential.t2", path)
    name = _MODEL_BY_RADIAL[len(radial)]
    params = pinhole + [k[0], k[1], t1, t2] + ([k[2]] if name == "opencv5" else [])
    size = (_pixels(document, f"{side}.pinhole.width", path),
            _pixels(document, f"{side}.pinhole.height", path))
    try:
        return Camera(side, name, np.array(params), size)
    except InputError as exc:  # the model's own checks (focal lengths, image size...)
        field = _FIELD_OF_PARAM.get(exc.field, "pinhole") if exc.source == "params" \
            else "pinhole.width"
        raise FileFormatError(exc.message, source=path, field=f"{side}.{field}") from None


def read_boofcv_stereo(path: str | os.PathLike, *, unit_m: float = 1e-3) -> CameraRig:
    """Reads BoofCV's stereo.yaml -> CameraRig (cameras "left", "right"; rig frame =
    left).  unit_m: metres per unit of the file's translation (1e-3 for mm)."""
    path = str(path)
    document = read_yaml(path, what="BoofCV stereo.yaml")
    if not isinstance(document, dict) or document.get("model") != "stereo_camera":
        raise FileFormatError("must be a BoofCV stereo calibration (model: stereo_camera)",
                              source=path, field="model")
    left, right = _camera(document, "left", path), _camera(document, "right", path)
    R = np.array(_numbers(document, "rightToLeft.rotation", path, (9,))).reshape(3, 3)
    if not poses.is_rotation(R, tolerance=_ROTATION_TOLERANCE):
        raise FileFormatError("must be 9 numbers of a rotation matrix (row-major)",
                              source=path, field="rightToLeft.rotation")
    T = np.array([_number(document, f"rightToLeft.{a}", path) for a in "xyz"]) * unit_m
    right_from_left = poses.invert(R, T)
    try:
        right = Camera(right.name, right.model, right.params, right.image_size,
                       right_from_left)
    except InputError as exc:  # e.g. a baseline beyond calib.camera's limit
        raise FileFormatError(exc.message, source=path, field="rightToLeft") from None
    return CameraRig((left, right), default_provenance(inputs={"boofcv": path},
                                                       options={"unit_m": unit_m}))
