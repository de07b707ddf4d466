"""Odd/even cross-validation of a rig calibration: is it repeatable?

The positions are split into two halves (even and odd indices, so both see the whole
session), each half is calibrated with the same options, and the two rigs are compared
where a user feels it: how far apart they put the image of the same point.  For camera c
and a pixel q of its imager, half A's intrinsics take q to a point at `range_m` from the
camera, A's rig_from_cam into A's rig frame; the implied transform takes it into B's rig
frame, B's cam_from_rig and intrinsics project it: the difference is |q_B - q|.

The rig frame is the reference camera's, which each half estimates: a small rotation of the
whole rig is exchangeable with the reference camera's principal point, and neither half
sees it.  So, as mrcal's projection diff fits the implied rotation of one camera, one rigid
transform of the whole rig (b_from_a) is fitted to every camera's points (3-D absolute
orientation of the points each half puts at range_m for the grid's pixels); what is left
is the cameras' disagreement with each other and with their own lenses.  The halves' noise
makes it about sqrt(2) x one half's error, and each half has half the data: it bounds the
full calibration's error from above, a fair test of the defaults.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from rigcal.calib import poses
from rigcal.calib.absolute_orientation import absolute_orientation
from rigcal.calib.camera import Camera, CameraRig
from rigcal.calib.models import project, unproject
from rigcal.errors import InputError
from rigcal.rig.calibrate import RigCalibration, RigOptions, calibrate_rig
from rigcal.rig.observations import RigObservations

#: Pixels between the grid points the difference is evaluated at.
GRID_STEP_PX = 16


@dataclasses.dataclass(frozen=True)
class CameraDifference:
    """How one camera's two half-calibrations differ.

    camera              its name
    grid_px             (H, W, 2) the imager pixels evaluated
    difference_px       (H, W) |q_B - q|, NaN where a model cannot map the pixel
    median_px, rms_px, p95_px, max_px   over the grid's finite differences
    baseline_change     |t_B| - |t_A| of cam_from_rig (target length units); NaN for the
                        reference camera
    rotation_change_deg angle of R_B R_A^T of cam_from_rig; NaN for the reference camera
    """

    camera: str
    grid_px: np.ndarray
    difference_px: np.ndarray
    median_px: float
    rms_px: float
    p95_px: float
    max_px: float
    baseline_change: float
    rotation_change_deg: float


@dataclasses.dataclass(frozen=True)
class CrossValidation:
    """halves     (positions of A, positions of B): indices into the observations
    results    (RigCalibration of A, of B)
    range_m    the range the pixels' rays were taken to (target length units)
    cameras    CameraDifference per camera"""

    halves: tuple[tuple[int, ...], tuple[int, ...]]
    results: tuple[RigCalibration, RigCalibration]
    range_m: float
    cameras: tuple[CameraDifference, ...]


def odd_even_halves(data: RigObservations) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """(even, odd) indices of the positions some camera sees, alternating in their order."""
    seen = [j for j in range(data.num_positions) if data.usable_views[:, j].any()]
    return tuple(seen[0::2]), tuple(seen[1::2])


def median_range(data: RigObservations, result: RigCalibration) -> float:
    """Median distance of the target's centre from the rig origin over the positions."""
    centre = data.target_points.mean(axis=0)
    in_rig = poses.transform(result.rig_from_target.R, result.rig_from_target.t, centre)
    return float(np.median(np.linalg.norm(in_rig, axis=-1)))


def imager_grid(size: tuple[int, int], step: int = GRID_STEP_PX) -> np.ndarray:
    """(H, W, 2) pixel centres every `step` px across an imager (width, height), edges in."""
    xs = np.linspace(0, size[0] - 1, max(2, round((size[0] - 1) / step) + 1))
    ys = np.linspace(0, size[1] - 1, max(2, round((size[1] - 1) / step) + 1))
    return np.stack(np.meshgrid(xs, ys), axis=-1)


def points_at_range(camera: Camera, grid: np.ndarray, range_m: float) -> np.ndarray:
    """(H, W, 3) rig-frame points at range_m from the camera along the rays of the pixels
    grid (H, W, 2); NaN where the model cannot unproject."""
    rays = unproject(grid, camera.model, camera.params)
    in_cam = range_m * rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    return poses.transform(*poses.invert(*camera.cam_from_rig), in_cam)


def implied_transform(rig_a: CameraRig, rig_b: CameraRig, range_m: float,
                      grids: Sequence[np.ndarray]) -> poses.Pose:
    """b_from_a: the rigid transform taking rig A's frame to rig B's that best aligns the
    points both put at range_m for the same pixels of every camera (grids (H, W, 2))."""
    in_a = np.concatenate([points_at_range(c, g, range_m).reshape(-1, 3)
                           for c, g in zip(rig_a.cameras, grids)])
    in_b = np.concatenate([points_at_range(c, g, range_m).reshape(-1, 3)
                           for c, g in zip(rig_b.cameras, grids)])
    finite = np.isfinite(in_a).all(axis=1) & np.isfinite(in_b).all(axis=1)
    fit = absolute_orientation(in_b[finite], in_a[finite])
    return poses.Pose(fit.R_a_from_b, fit.t_a_from_b)


def reprojection_difference(a: Camera, b: Camera, range_m: float, grid: np.ndarray,
                            b_from_a: poses.Pose) -> np.ndarray:
    """(H, W) |q_B - q| for the pixels q of grid (H, W, 2) (see the module docstring)."""
    in_rig_b = poses.transform(*b_from_a, points_at_range(a, grid, range_m))
    in_cam_b = poses.transform(*b.cam_from_rig, in_rig_b)
    return np.linalg.norm(project(in_cam_b, b.model, b.params) - grid, axis=-1)


def _pose_change(a: Camera, b: Camera) -> tuple[float, float]:
    if np.allclose(a.cam_from_rig.t, 0) and np.allclose(b.cam_from_rig.t, 0):
        return float("nan"), float("nan")
    baseline = float(np.linalg.norm(b.cam_from_rig.t) - np.linalg.norm(a.cam_from_rig.t))
    relative = b.cam_from_rig.R @ a.cam_from_rig.R.T
    angle = np.degrees(np.arccos(np.clip((np.trace(relative) - 1) / 2, -1.0, 1.0)))
    return baseline, float(angle)


def compare(result_a: RigCalibration, result_b: RigCalibration, range_m: float
            ) -> tuple[CameraDifference, ...]:
    """The per-camera differences of two calibrations of the same rig."""
    grids = [imager_grid(c.image_size) for c in result_a.rig.cameras]
    b_from_a = implied_transform(result_a.rig, result_b.rig, range_m, grids)
    out = []
    for a, b, grid in zip(result_a.rig.cameras, result_b.rig.cameras, grids):
        difference = reprojection_difference(a, b, range_m, grid, b_from_a)
        finite = difference[np.isfinite(difference)]
        stats = (float(np.median(finite)), float(np.sqrt(np.mean(finite ** 2))),
                 float(np.percentile(finite, 95)), float(finite.max())) \
            if finite.size else (np.nan,) * 4
        out.append(CameraDifference(a.name, grid, difference, *stats, *_pose_change(a, b)))
    return tuple(out)


def cross_validate(data: RigObservations, options: RigOptions = RigOptions(), *,
                   range_m: float | None = None) -> CrossValidation:
    """Calibrates the even and the odd positions separately with `options` and compares
    the two rigs at range_m (None: the median target distance of the even half)."""
    halves = odd_even_halves(data)
    # Two positions a half at least: with one, a half's rig has nothing to be repeatable
    # against; what else a half needs (3 views of a planar target) its calibration says.
    if min(len(h) for h in halves) < 2:
        raise InputError(f"cross-validation needs at least 2 positions in each half, got "
                         f"{len(halves[0])} and {len(halves[1])} of {data.num_positions}",
                         source="positions")
    results = []
    for name, half in zip(("even", "odd"), halves):
        subset = data.subset(list(half))
        try:
            results.append(calibrate_rig(subset, options))
        except InputError as exc:
            raise InputError(f"the {name} positions alone cannot be calibrated: {exc.message}",
                             source=exc.source, field=exc.field) from None
    if range_m is None:
        range_m = median_range(data.subset(list(halves[0])), results[0])
    if not (np.isfinite(range_m) and range_m > 0):
        raise InputError(f"must be a finite distance > 0, got {range_m}", source="range")
    return CrossValidation(halves, (results[0], results[1]), float(range_m),
                           compare(results[0], results[1], float(range_m)))
