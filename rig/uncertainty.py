"""Projection uncertainty of a calibrated rig (calib.uncertainty, mrcal's definition) over
each camera's imager at chosen ranges.

    covariance = rig_state_covariance(data, result, options)    # LM / SLM result
    maps = uncertainty_maps(covariance, result.rig, ranges=(1.0, 5.0, None))  # None: infinity
    maps[0].worst_px, maps[0].std_px                               # (H, W) px, 1 sigma

The covariance is of the very least-squares problem the result solved
(rig.calibrate.bundle_problem: its observations relabelled as solved, its priors, its
target warp, its inliers), evaluated at the result's state.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np

from rigcal.calib.camera import CameraRig
from rigcal.calib.models import unproject
from rigcal.calib.uncertainty import StateCovariance, projection_uncertainty, state_covariance
from rigcal.errors import InputError
from rigcal.rig.calibrate import RigCalibration, RigOptions, bundle_problem
from rigcal.calib.projection_diff import imager_grid
from rigcal.rig.observations import RigObservations
from rigcal.rig.orientation import with_turns


def rig_problem(data: RigObservations, result: RigCalibration, options: RigOptions):
    """(BundleProblem, BundleOptions) of the LM / SLM solve that produced `result`, its
    start at the result's state."""
    if result.bundle is None or result.method not in ("LM", "SLM"):
        raise InputError(f"the projection uncertainty is of an LM or SLM solve, not "
                         f"{result.method}", source="method")
    if options.loss != "none":
        raise InputError(f"the uncertainty propagates Gaussian pixel noise through a "
                         f"least-squares solve; a {options.loss!r} loss reweights it",
                         source="loss")
    return bundle_problem(with_turns(data, result.view_turns), result, options,
                          vary_motion=result.method == "SLM",
                          warp=result.target_warp is not None)


def rig_state_covariance(data: RigObservations, result: RigCalibration,
                         options: RigOptions = RigOptions(), *,
                         observed_pixel_uncertainty: float | None = None) -> StateCovariance:
    """calib.uncertainty.state_covariance of `result`'s solve from `data` with `options`
    (those it was calibrated with).  observed_pixel_uncertainty: px; None: the solve's."""
    problem, bundle_options = rig_problem(data, result, options)
    if result.bundle.outliers.shape != problem.observations.camera.shape:
        raise InputError("the result was not solved from these observations",
                         source="result")
    return state_covariance(problem, result.bundle, bundle_options,
                            observed_pixel_uncertainty=observed_pixel_uncertainty)


@dataclasses.dataclass(frozen=True)
class UncertaintyMap:
    """One camera's projection uncertainty over its imager at one range.

    camera        its name;  camera_index its index
    range_m       distance from the camera (m, target units), math.inf: at infinity
    grid_px       (H, W, 2) the pixels evaluated
    std_px        (H, W) worst-direction 1-sigma, px (NaN where the model cannot unproject)
    median_px, worst_px, centre_px   over the grid; centre: the pixel nearest the middle
    """

    camera: str
    camera_index: int
    range_m: float
    grid_px: np.ndarray
    std_px: np.ndarray
    median_px: float
    worst_px: float
    centre_px: float


def parse_ranges(text: str, *, source: str = "--range") -> tuple[float, ...]:
    """'1,5,20,inf' -> (1.0, 5.0, 20.0, inf): finite distances > 0, or inf / infinity."""
    ranges = []
    for item in text.split(","):
        word = item.strip().lower()
        try:
            value = math.inf if word in ("inf", "infinity") else float(word)
        except ValueError:
            raise InputError(f"must be distances separated by commas (or inf), got {item!r}",
                             source=source) from None
        if not (value > 0 and (math.isfinite(value) or value == math.inf)):
            raise InputError(f"must be > 0 (or inf), got {item!r}", source=source)
        ranges.append(value)
    return tuple(ranges)


def camera_uncertainty(covariance: StateCovariance, rig: CameraRig, camera: int,
                       range_m: float, *, step_px: int = 32) -> UncertaintyMap:
    """The UncertaintyMap of camera `camera` of `rig` (the solution's) at range_m."""
    cam = rig.cameras[camera]
    grid = imager_grid(cam.image_size, step_px)
    rays = unproject(grid, cam.model, cam.params)
    finite = np.all(np.isfinite(rays), axis=-1)
    std = np.full(grid.shape[:-1], np.nan)
    if finite.any():
        unit = rays[finite] / np.linalg.norm(rays[finite], axis=-1, keepdims=True)
        at_infinity = math.isinf(range_m)
        std[finite] = projection_uncertainty(unit if at_infinity else range_m * unit,
                                             covariance, camera, at_infinity=at_infinity,
                                             what="worstdirection-stdev")
    middle = np.unravel_index(np.argmin(np.linalg.norm(
        grid - (np.array(cam.image_size) - 1) / 2, axis=-1)), grid.shape[:-1])
    values = std[np.isfinite(std)]
    return UncertaintyMap(cam.name, camera, float(range_m), grid, std,
                          float(np.median(values)) if values.size else math.nan,
                          float(values.max()) if values.size else math.nan, float(std[middle]))


def uncertainty_maps(covariance: StateCovariance, rig: CameraRig, ranges: Sequence[float], *,
                     cameras: Sequence[int] | None = None, step_px: int = 32
                     ) -> tuple[UncertaintyMap, ...]:
    """UncertaintyMap of every camera in `cameras` (None: all) at every range (m; inf)."""
    indices = range(len(rig.cameras)) if cameras is None else cameras
    for c in indices:
        if not 0 <= c < len(rig.cameras):
            raise InputError(f"must be a camera index in [0, {len(rig.cameras)}), got {c}",
                             source="camera")
    return tuple(camera_uncertainty(covariance, rig, c, r, step_px=step_px)
                 for c in indices for r in ranges)
