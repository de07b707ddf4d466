"""Cameras and the native rig file (format "rigcal-rig", version 1).

A `Camera` is a registered model with its parameters, its imager size and its
pose in the rig, `cam_from_rig`.  A `CameraRig` is an ordered set of cameras
plus provenance (what produced the file).  The file is JSON:

    {
      "format": "rigcal-rig", "version": 1,
      "cameras": [
        {"name": "left", "model": "opencv5", "image_size": [1280, 1024],
         "params": {"fx": 1200.0, "fy": 1199.5, "cx": 639.5, ..., "k3": 0.0},
         "cam_from_rig": {"R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "t": [0, 0, 0]}},
        ...
      ],
      "provenance": {"producer": "rigcal 0.1.0", "created": "...", "inputs": {...},
                     "options": {...}}
    }

Parameters are stored by name, in the model's order, so a file says what each
number is; `t` is in metres; R is a rotation matrix (checked orthonormal).  The
reader rejects a bad file naming the file and the field; the writer is atomic.
"""
from __future__ import annotations

import dataclasses
import datetime
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

import rigcal
from rigcal.calib import poses
from rigcal.calib.models import model_info, param_problems, project
from rigcal.errors import InputError
from rigcal.fileio import Fields, atomic_write_json, parse_json, read_text
from rigcal.targets.images import check_image_size

RIG_FORMAT = "rigcal-rig"
RIG_VERSION = 1
_ROTATION_TOLERANCE = 1e-6  # max |R^T R - I| accepted in a file (files keep ~1e-15)
#: Largest |t| component (m) of a camera in its rig: 1000 km is no rig, a damaged file.
MAX_TRANSLATION_M = 1e6


@dataclasses.dataclass(frozen=True)
class Camera:
    """One camera of a rig.

    name          unique within the rig
    model         registry name (rigcal.calib.models())
    params        (N,) model parameters in registry order
    image_size    (width, height) in pixels
    cam_from_rig  Pose: x_cam = R @ x_rig + t (t in metres)
    """

    name: str
    model: str
    params: np.ndarray
    image_size: tuple[int, int]
    cam_from_rig: poses.Pose = poses.Pose(np.eye(3), np.zeros(3))

    def __post_init__(self):
        info = model_info(self.model)
        params = np.asarray(self.params, dtype=np.float64)
        if params.shape != (info.num_params,) or not np.all(np.isfinite(params)):
            raise InputError(f"model {self.model!r} needs {info.num_params} finite numbers "
                             f"({' '.join(info.param_names)}), got shape {params.shape}",
                             source="params")
        width, height = (int(v) for v in self.image_size)
        if width <= 0 or height <= 0:
            raise InputError(f"must be positive (width, height), got {self.image_size}",
                             source="image_size")
        check_image_size(width, height, source="image_size")
        # Only what makes a camera unusable (non-finite, focal <= 0): a solver's result
        # may be implausible, which its caller judges; read_rig also refuses damaged files.
        problems = param_problems(self.model, params)
        if problems:
            name, problem = problems[0]
            raise InputError(f"camera {self.name!r}: {problem}", source="params", field=name)
        R, t = (np.asarray(v, dtype=np.float64) for v in self.cam_from_rig)
        if R.shape != (3, 3) or t.shape != (3,) or not np.all(np.abs(t) <= MAX_TRANSLATION_M) \
                or not poses.is_rotation(R, tolerance=_ROTATION_TOLERANCE):
            raise InputError("must be a rotation matrix R (3, 3) and a translation t (3,)",
                             source="cam_from_rig")
        object.__setattr__(self, "params", params)
        object.__setattr__(self, "image_size", (width, height))
        object.__setattr__(self, "cam_from_rig", poses.Pose(R, t))

    def project_from_rig(self, points_in_rig) -> np.ndarray:
        """Points in the rig frame (..., 3) -> pixels (..., 2) of this camera."""
        points_in_cam = poses.transform(*self.cam_from_rig, points_in_rig)
        return project(points_in_cam, self.model, self.params)


@dataclasses.dataclass(frozen=True)
class CameraRig:
    """Cameras rigidly mounted together; the rig frame is camera 0's unless stated.

    cameras     tuple of Camera, names unique
    provenance  what produced this rig: producer, created, inputs (hashes), options
    """

    cameras: tuple[Camera, ...]
    provenance: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        cameras = tuple(self.cameras)
        if not cameras:
            raise InputError("a rig needs at least one camera", source="cameras")
        names = [c.name for c in cameras]
        if len(set(names)) != len(names):
            raise InputError(f"camera names must be unique, got {names}", source="cameras")
        object.__setattr__(self, "cameras", cameras)

    def camera(self, name: str) -> Camera:
        for camera in self.cameras:
            if camera.name == name:
                return camera
        raise InputError(f"no camera named {name!r} in the rig "
                         f"({', '.join(c.name for c in self.cameras)})", source="camera")


# ------------------------------------------------------------------ writing --

def _camera_document(camera: Camera) -> dict:
    names = model_info(camera.model).param_names
    return {
        "name": camera.name,
        "model": camera.model,
        "image_size": list(camera.image_size),
        "params": {n: float(v) for n, v in zip(names, camera.params)},
        "cam_from_rig": {"R": camera.cam_from_rig.R.tolist(),
                         "t": camera.cam_from_rig.t.tolist()},
    }


def default_provenance(*, inputs: Mapping[str, str] | None = None,
                       options: Mapping[str, Any] | None = None) -> dict:
    """Provenance block: producer and version, UTC time, input hashes, options."""
    return {
        "producer": f"rigcal {rigcal.__version__}",
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "inputs": dict(inputs or {}),
        "options": dict(options or {}),
    }


def write_rig(path: str | os.PathLike, rig: CameraRig) -> None:
    """Writes `rig` as a rigcal-rig JSON file, atomically (temporary file, then rename)."""
    provenance = dict(rig.provenance) or default_provenance()
    document = {"format": RIG_FORMAT, "version": RIG_VERSION,
                "cameras": [_camera_document(c) for c in rig.cameras],
                "provenance": provenance}
    atomic_write_json(path, document)


# ------------------------------------------------------------------ reading --

def _read_camera(fields: Fields, document: Any, field: str) -> Camera:
    name = fields.get(document, "name", f"{field}.name", str)
    model = fields.get(document, "model", f"{field}.model", str)
    try:
        info = model_info(model)
    except InputError as exc:
        fields.fail(f"{field}.model", exc.message)
    size = fields.numbers(fields.get(document, "image_size", f"{field}.image_size", list),
                          f"{field}.image_size", (2,))
    if np.any(size <= 0) or np.any(size != np.round(size)):
        fields.fail(f"{field}.image_size", f"must be two positive integers, got {size.tolist()}")
    try:
        check_image_size(*(int(v) for v in size), source=fields.source)
    except InputError as exc:
        fields.fail(f"{field}.image_size", exc.message)
    params = fields.get(document, "params", f"{field}.params", dict)
    if list(params) != list(info.param_names):
        fields.fail(f"{field}.params", f"model {model!r} has parameters "
                    f"{' '.join(info.param_names)} (in that order), got {' '.join(params)}")
    values = fields.numbers(list(params.values()), f"{field}.params", (info.num_params,))
    problems = param_problems(model, values, tuple(size))
    if problems:
        param, problem = problems[0]
        fields.fail(f"{field}.params.{param}", problem)
    pose = fields.get(document, "cam_from_rig", f"{field}.cam_from_rig", dict)
    R = fields.numbers(fields.get(pose, "R", f"{field}.cam_from_rig.R", list),
                       f"{field}.cam_from_rig.R", (3, 3))
    t = fields.numbers(fields.get(pose, "t", f"{field}.cam_from_rig.t", list),
                       f"{field}.cam_from_rig.t", (3,))
    if np.any(np.abs(t) > MAX_TRANSLATION_M):
        fields.fail(f"{field}.cam_from_rig.t", f"must be within {MAX_TRANSLATION_M:g} m, got "
                    f"{t.tolist()}")
    # |entries| <= 1 first: R^T R of a damaged file's 1e300 would overflow
    if np.abs(R).max() > 1 + _ROTATION_TOLERANCE or \
            not poses.is_rotation(R, tolerance=_ROTATION_TOLERANCE):
        fields.fail(f"{field}.cam_from_rig.R", "is not a rotation matrix (orthonormal, det +1)")
    return Camera(name, model, values, (int(size[0]), int(size[1])), poses.Pose(R, t))


def read_rig(path: str | os.PathLike) -> CameraRig:
    """Reads a rigcal-rig file.  Raises FileFormatError naming the file and field
    (or line, for JSON syntax) on any problem, InputError if it cannot be opened."""
    path = Path(path)
    document = parse_json(read_text(path, what="rig file"), source=str(path))
    fields = Fields(path)
    fields.header(document, RIG_FORMAT, RIG_VERSION)
    cameras_doc = fields.get(document, "cameras", "cameras", list)
    if not cameras_doc:
        fields.fail("cameras", "must list at least one camera")
    cameras = [_read_camera(fields, c, f"cameras[{i}]") for i, c in enumerate(cameras_doc)]
    names = [c.name for c in cameras]
    if len(set(names)) != len(names):
        fields.fail("cameras", f"camera names must be unique, got {names}")
    provenance = document.get("provenance", {})
    fields.mapping(provenance, "provenance")
    return CameraRig(tuple(cameras), provenance)


def cameras_from_sequence(models: Sequence[str], params: Sequence[np.ndarray],
                          image_sizes: Sequence[tuple[int, int]],
                          cam_from_rig: Sequence[poses.Pose] | None = None,
                          names: Sequence[str] | None = None) -> CameraRig:
    """Convenience: a CameraRig from parallel sequences (names default to cam0, cam1...)."""
    count = len(models)
    names = list(names) if names is not None else [f"cam{i}" for i in range(count)]
    extrinsics = list(cam_from_rig) if cam_from_rig is not None else \
        [poses.Pose(np.eye(3), np.zeros(3))] * count
    if not (len(params) == len(image_sizes) == len(names) == len(extrinsics) == count):
        raise InputError("models, params, image_sizes, cam_from_rig and names must have the "
                         "same length", source="cameras")
    return CameraRig(tuple(Camera(n, m, p, s, e) for n, m, p, s, e in
                           zip(names, models, params, image_sizes, extrinsics)))
