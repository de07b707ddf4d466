"""Starts of a wide-angle camera (issue #22) without a pinhole assumption.

Zhang's linear step (calib.linear) models the image as a homography of the plane: true
of a pinhole, false of a fisheye, whose rays reach and pass 90 degrees from the axis.
The start here is generic instead: the model at *neutral* parameters (NEUTRAL_PARAMS:
an equidistant, stereographic or unit-sphere fisheye, no distortion), its focal length
from a guess of the field of view (the image's shorter half-side spanning each of
HALF_FOV_GUESSES_DEG), the principal point at the image centre, and every view's pose by
PnP's linear start with that camera (calib.pnp.start_pose: unit rays, beyond 90 degrees
included; not refined in pixels, which the bundle that follows does with the camera).
No focal length from the user; the caller refines each start and keeps the best
(calib.view_calibration.wide_angle_start).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from rigcal.calib.calibration_inputs import image_centre
from rigcal.calib.models import model_info, project
from rigcal.calib.pnp import start_pose
from rigcal.errors import InputError

#: Half fields of view (deg) across the image's shorter half-side tried as starts: lenses
#: of ~100 to ~190 degrees across the short side (a full-frame fisheye is ~180 across the
#: diagonal, ~110-130 across the short side; a circular one ~180-190).
HALF_FOV_GUESSES_DEG = (50.0, 70.0, 95.0)
#: Parameter values at which the wide-angle models are plain fisheyes over the whole
#: sphere, every other coefficient 0 (Kannala-Brandt: equidistant): Mei at xi = 1 (the
#: unit sphere seen from its pole: stereographic), EUCM at alpha = 1/2, beta = 1
#: (stereographic), double sphere at alpha = 1/2 and xi = 1 or xi = 0 (stereographic).
#: Both xi are tried: from xi = 1 the double sphere's (fx, xi, alpha) valley is long and
#: flat, and its refinement stops short (measured: 0.017 px left on exact data, from
#: xi = 0 1e-13 px); Mei at xi = 0 is a pinhole, a start that simply loses.
NEUTRAL_PARAMS = ({"xi": 1.0, "alpha": 0.5, "beta": 1.0}, {"xi": 0.0, "alpha": 0.5, "beta": 1.0})
#: Below this angle (rad) from the axis every model's image is its paraxial one.
_PARAXIAL_RAD = 1e-4


class WideStart(NamedTuple):
    """One start: params (N,), R_cam_from_target (V, 3, 3), t_cam_from_target (V, 3) m,
    half_fov_deg the field-of-view guess it came from."""

    params: np.ndarray
    R_cam_from_target: np.ndarray
    t_cam_from_target: np.ndarray
    half_fov_deg: float


def paraxial_focal(model: str, params) -> np.ndarray:
    """(2,) px: d(u, v)/d(x/z, y/z) of `model` with params (N,) at the optical axis."""
    params = np.asarray(params, dtype=float)
    e = _PARAXIAL_RAD
    pixels = project([[np.sin(e), 0.0, np.cos(e)], [0.0, np.sin(e), np.cos(e)]], model, params)
    return np.array([pixels[0, 0] - params[2], pixels[1, 1] - params[3]]) / np.tan(e)


def neutral_params(model: str, focal, centre, neutral: dict) -> np.ndarray:
    """(N,) `model` at `neutral` (one of NEUTRAL_PARAMS) with focal lengths making its
    paraxial focal lengths `focal` px (a number, or (fx, fy)); the models scale it
    differently: Mei's is fx/(1 + xi)."""
    names = model_info(model).param_names
    unit = np.array([1.0, 1.0, 0.0, 0.0] + [neutral.get(n, 0.0) for n in names[4:]])
    scale = np.broadcast_to(np.asarray(focal, float), (2,)) / paraxial_focal(model, unit)
    return np.concatenate([scale, np.asarray(centre, float), unit[4:]])


def focal_for_half_fov(model: str, half_fov_deg: float, image_size, neutral: dict) -> float:
    """The paraxial focal length (px) at which `model` at `neutral` images a ray
    half_fov_deg off the axis at the image's shorter half-side."""
    theta = np.radians(half_fov_deg)
    unit = neutral_params(model, 1.0, (0.0, 0.0), neutral)
    radius = project([np.sin(theta), 0.0, np.cos(theta)], model, unit)[0]
    return 0.5 * min(image_size) / radius


def wide_angle_starts(points: np.ndarray, pixels: np.ndarray, *, model: str,
                      image_size) -> list[WideStart]:
    """Every field-of-view guess and neutral camera that explain each view by a pose.

    points (P, 3) target frame (planar or not), pixels (V, P, 2) NaN unseen.
    Returns the WideStarts (possibly none: the caller says why)."""
    if not model_info(model).wide_angle:
        raise InputError(f"model {model!r} is not a wide-angle model", source="model")
    starts = []
    for half_fov, params in _neutral_cameras(model, image_size):
        try:
            R, t = zip(*(_pose(points, view, model, params) for view in pixels))
        except InputError:   # a pixel beyond this guess's field, or no pose: not this lens
            continue
        starts.append(WideStart(params, np.array(R), np.array(t), half_fov))
    return starts


def _neutral_cameras(model: str, image_size):
    """(half_fov_deg, params (N,)) for every guess and distinct neutral camera."""
    tried = []
    for half_fov in HALF_FOV_GUESSES_DEG:
        for neutral in NEUTRAL_PARAMS:
            focal = focal_for_half_fov(model, half_fov, image_size, neutral)
            params = neutral_params(model, focal, image_centre(image_size), neutral)
            if not any(np.array_equal(params, p) for p in tried):  # same without xi: once
                tried.append(params)
                yield half_fov, params


def _pose(points, view, model, params) -> tuple[np.ndarray, np.ndarray]:
    seen = np.isfinite(view[:, 0])
    return start_pose(points[seen], view[seen], model=model, params=params)
