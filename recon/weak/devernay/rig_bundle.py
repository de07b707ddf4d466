"""The last refinement of the upgrade: the Devernay bundle with F free (beyond seed 001).

The Devernay bundle (bundle.py) keeps the weak calibration's projective cameras, so
the epipolar geometry F is that of the stereo matches alone and its error is not in
the bundle's covariance: on EuRoC the baseline direction lives in F's epipole, whose
own 1 sigma (0.1 deg) is a thousand times the bundle's.  Here the same observations
are refined over the Euclidean rig itself, K0, K1 (fx, fy / fx, cx, cy, skew each),
camera 1's rotation and baseline direction, the motions and the points
(least_squares.rig_bundle): the 8 unknowns of L and F's 7 are these 15, and every
position's tracks now inform F.  Zero skew and square pixels hold their parameters
(skew 0, aspect 1) instead of weighted rows.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from rigcal.calib import poses
from rigcal.calib.linear import decompose_projection
from rigcal.recon import least_squares
from rigcal.recon.weak.devernay.bundle import BundleSolution, Tracks
from rigcal.recon.weak.devernay.checks import residual_ratio, unobserved
from rigcal.recon.weak.devernay.collineation import pixel_rows
from rigcal.recon.weak.devernay.parameters import displacement_from_params
from rigcal.recon.weak.devernay.positions import Groups

#: Iteration cap (it starts at the Devernay bundle's optimum).
_ITERATIONS = 100
#: Indices of the skews and the aspects in the intrinsics block (least_squares.rig_bundle).
SKEWS, ASPECTS = (4, 9), (1, 6)


class RigSolution(NamedTuple):
    """The Euclidean rig, in camera 0's frame, baseline 1.

    K               (2, 3, 3)
    cam1_from_cam0  Pose (|t| = 1)
    motions         (n, 4, 4) X_k = M_k X_ref (identity at references, NaN outside groups)
    points          (M, 3) at their group's reference
    rms_px, residual_ratio, observed   as bundle.BundleSolution
    jacobian        sparse, columns: the free intrinsics (`free`), rotation (3),
                    baseline (2, the sphere's tangent), the moving positions (6 each),
                    the points (3 each); None when not refined
    residuals       (4 m,) image residuals at the solution
    free            indices (into the 10 intrinsics) of the free ones
    """

    K: np.ndarray
    cam1_from_cam0: poses.Pose
    motions: np.ndarray
    points: np.ndarray
    rms_px: float
    residual_ratio: float
    observed: float
    jacobian: object
    residuals: np.ndarray
    free: tuple[int, ...]


def euclidean_rig(solved: BundleSolution, cameras: np.ndarray) -> RigSolution:
    """The rig of L (the Devernay bundle's or §5's solution), unrefined."""
    L_inverse = np.linalg.inv(solved.L)
    K0, R0, t0 = decompose_projection(cameras[0] @ L_inverse)
    cam0_from_e = poses.matrix_from_pose(R0, t0)
    e_from_cam0 = np.linalg.inv(cam0_from_e)
    K1, R1, t1 = decompose_projection(cameras[1] @ L_inverse @ e_from_cam0)
    factor = 1.0 / np.linalg.norm(t1)
    motions = np.stack([cam0_from_e @ M @ e_from_cam0 for M in solved.motions])
    motions[:, :3, 3] *= factor
    points = poses.transform(R0, t0, solved.points) * factor
    return RigSolution(np.stack([K0, K1]), poses.Pose(R1, t1 * factor), motions, points,
                       solved.rms_px, solved.residual_ratio, solved.observed, None,
                       np.zeros(0), tuple(range(10)))


def _intrinsics(K: np.ndarray, use_skew: bool, square_pixels: bool) -> np.ndarray:
    """(10,) least_squares.rig_bundle's intrinsics of K (2, 3, 3), the assumed values set."""
    values = np.concatenate([[k[0, 0], k[1, 1] / k[0, 0], k[0, 2], k[1, 2], k[0, 1]]
                             for k in K])
    if use_skew:
        values[list(SKEWS)] = 0.0
    if square_pixels:
        values[list(ASPECTS)] = 1.0
    return values


def _K(values: np.ndarray) -> np.ndarray:
    """(2, 3, 3) of the 10 intrinsics."""
    return np.stack([[[v[0], v[4], v[2]], [0.0, v[0] * v[1], v[3]], [0.0, 0.0, 1.0]]
                     for v in values.reshape(2, 5)])


def refine_rig(start: RigSolution, tracks: Tracks, groups: Groups, reconstructions,
               use_skew: bool, square_pixels: bool) -> RigSolution:
    """Maximum likelihood over the Euclidean rig (module doc) from `start`."""
    moving = [k for k in range(len(groups.of)) if groups.of[k] >= 0
              and k not in groups.references]
    label = np.zeros(len(groups.of), int)
    label[moving] = np.arange(1, len(moving) + 1)
    fixed = (SKEWS if use_skew else ()) + (ASPECTS if square_pixels else ())
    R, t = start.cam1_from_cam0
    intrinsics, rotation, baseline, motions, points, solved = least_squares.rig_bundle(
        _intrinsics(start.K, use_skew, square_pixels), poses.rotvec_from_matrix(R), t,
        np.array([np.concatenate([poses.rotvec_from_matrix(start.motions[k][:3, :3]),
                                  start.motions[k][:3, 3]]) for k in moving]).reshape(-1, 6),
        start.points, label[tracks.position], tracks.track, pixel_rows(tracks.pixels),
        fixed=fixed, max_iterations=_ITERATIONS)
    solved_motions = np.array(start.motions, dtype=float)
    for k, params in zip(moving, motions):
        solved_motions[k] = displacement_from_params(params)
    image = solved.residuals
    rms = math.sqrt(np.mean(image.reshape(-1, 2)**2) * 2)
    used = sorted(set(tracks.position.tolist()))
    ratio = residual_ratio(image, [reconstructions[k] for k in used], len(tracks.ids),
                           len(moving) + 1)
    return RigSolution(_K(intrinsics), poses.Pose(poses.matrix_from_rotvec(rotation), baseline),
                       solved_motions, points, rms, ratio, unobserved(solved.jacobian),
                       solved.jacobian, image, tuple(i for i in range(10) if i not in fixed))
