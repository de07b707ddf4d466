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
is the cameras' disagreement with each other and with their own lenses.  The difference is
calib.projection_diff's (one implementation, shared with `rigcal diff`).  The halves' noise
makes it about sqrt(2) x one half's error, and each half has half the data: it bounds the
full calibration's error from above, a fair test of the defaults.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from rigcal.calib import poses
from rigcal.calib.projection_diff import (GRID_STEP_PX, CameraDifference,  # noqa: F401
                                          compare_rigs, imager_grid)
from rigcal.errors import InputError
from rigcal.rig.calibrate import RigCalibration, RigOptions, calibrate_rig
from rigcal.rig.observations import RigObservations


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


def compare(result_a: RigCalibration, result_b: RigCalibration, range_m: float
            ) -> tuple[CameraDifference, ...]:
    """The per-camera differences of two calibrations of the same rig (one rigid motion of
    the whole rig fitted in closed form, calib.projection_diff's "points" fit, as the
    published cross-validation tables were measured)."""
    return compare_rigs(result_a.rig, result_b.rig, range_m, fit="points")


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
