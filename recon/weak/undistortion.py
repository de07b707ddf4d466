"""Lens distortion of a weakly calibrated rig, handled as one stated assumption.

The Devernay upgrade models pinhole cameras.  Real lenses distort (EuRoC's rig:
k1 = -0.28), and a weak calibration cannot estimate that distortion, so it is
taken as given: each matched pixel is undistorted with its camera's lens model
(`calib.models.unproject`) and re-projected by one common pinhole of both
cameras, square pixels and zero skew, focal length the mean of the lens models'
fx and fy, principal point the image centre.  The upgrade's intrinsics are then
those of that pinhole (the truth it should recover, by construction), its rig
(rotation, baseline direction) that of the lenses' extrinsics.

The lens models come from the files `recon.rig_input.load_rig` reads (a
rigcal-rig file, BoofCV's stereo.yaml, or one mrcal .cameramodel per camera); only
their distortion and the pinhole that normalizes it are used, never their
extrinsics.
"""
from __future__ import annotations

import dataclasses
import os
from typing import Sequence

import numpy as np

from rigcal.calib.camera import Camera
from rigcal.calib.models import model_info, unproject
from rigcal.errors import InputError


@dataclasses.dataclass(frozen=True)
class Undistortion:
    """The lens models of cameras 0 and 1 and the common pinhole they map to.

    cameras   (Camera, Camera): their models and parameters (extrinsics unused)
    focal_px  f of the common pinhole K = [[f, 0, cx], [0, f, cy], [0, 0, 1]]
    centre    (2,) (cx, cy) px
    sources   the files the models were read from
    """

    cameras: tuple[Camera, Camera]
    focal_px: float
    centre: np.ndarray
    sources: tuple[str, ...]

    @property
    def K(self) -> np.ndarray:
        """(3, 3) the common pinhole of the undistorted pixels."""
        return np.array([[self.focal_px, 0.0, self.centre[0]],
                         [0.0, self.focal_px, self.centre[1]], [0.0, 0.0, 1.0]])

    def pixels(self, camera: int, pixels) -> np.ndarray:
        """Distorted pixels (N, 2) of `camera` (0 or 1) -> undistorted pinhole pixels
        (N, 2); NaN rows where the lens model cannot be inverted."""
        pixels = np.asarray(pixels, dtype=float).reshape(-1, 2)
        lens = self.cameras[camera]
        rays = unproject(pixels, lens.model, lens.params)
        with np.errstate(invalid="ignore", divide="ignore"):
            normalized = rays[:, :2] / rays[:, 2:]
        normalized[~(rays[:, 2] > 0)] = np.nan          # behind the camera: no pinhole pixel
        return normalized * self.focal_px + self.centre

    def describe(self) -> str:
        """One sentence stating the assumption (printed by the commands)."""
        models = ", ".join(f"{c.model} {' '.join(f'{v:.6g}' for v in c.params)}"
                           for c in self.cameras)
        return (f"points undistorted with the lens models of {', '.join(self.sources)} "
                f"({models}) into one pinhole of both cameras, f = {self.focal_px:.3f} px, "
                f"c = ({self.centre[0]:.2f}, {self.centre[1]:.2f}) px: the lens distortion "
                "is assumed, not estimated")

    def record(self) -> dict:
        """The assumption as written in the weak rig file (pinhole and sources)."""
        return {"pinhole": [self.focal_px, *map(float, self.centre)],
                "sources": list(self.sources)}


def common_pinhole(cameras: Sequence[Camera]) -> tuple[float, np.ndarray]:
    """(f, (cx, cy)): mean focal length of the models (fx, fy of both) and the image
    centre ((W - 1) / 2, (H - 1) / 2, pixel centres at integers) of camera 0."""
    focal = []
    for camera in cameras:
        names = model_info(camera.model).param_names
        focal += [camera.params[names.index("fx")], camera.params[names.index("fy")]]
    width, height = cameras[0].image_size
    return float(np.mean(focal)), np.array([(width - 1) / 2.0, (height - 1) / 2.0])


def undistortion_from(paths: Sequence[str | os.PathLike], *,
                      source: str = "--undistort") -> Undistortion:
    """Undistortion of the first two cameras of the rig in `paths` (rig_input.load_rig);
    InputError naming `source` for fewer than two cameras, differing image sizes or a
    model without fx, fy."""
    from rigcal.recon.rig_input import load_rig
    rig = load_rig([str(p) for p in paths])
    if len(rig.cameras) < 2:
        raise InputError(f"needs the lens models of both cameras, got {len(rig.cameras)}",
                         source=source)
    cameras = (rig.cameras[0], rig.cameras[1])
    if cameras[0].image_size != cameras[1].image_size:
        raise InputError(f"cameras of {cameras[0].image_size} and {cameras[1].image_size} px: "
                         "both need one image size", source=source)
    for camera in cameras:
        names = model_info(camera.model).param_names
        if "fx" not in names or "fy" not in names:
            raise InputError(f"camera {camera.name!r}: model {camera.model} has no fx, fy",
                             source=source)
    focal, centre = common_pinhole(cameras)
    return Undistortion(cameras, focal, centre, tuple(str(p) for p in paths))
