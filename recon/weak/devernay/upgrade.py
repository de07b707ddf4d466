"""Euclidean reconstruction with a moving weakly calibrated rig (Devernay &
Faugeras 1995, seed 001): `upgrade`, from the matches of n >= 2 positions.

Each position is reconstructed projectively with the rig's fixed cameras; the
collineation H12 ~ L^-1 D12 L between successive positions is estimated
robustly (collineation.py), checked by Proposition 1 and decomposed by Theorem 3
or the absolute conic into starts (starts.py); §5's least squares over L and
the displacements (solve.py) runs from the best starts, then the bundle over
every pixel (bundle.py); the result is checked (checks.py).  Degenerate motions
are refused (DegenerateMotionError) naming the motion to add.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from rigcal.calib import _validation as check
from rigcal.calib import poses
from rigcal.calib.linear import decompose_projection
from rigcal.errors import InputError
from rigcal.recon.weak.devernay.bundle import best_bundle, points_at_first_position
from rigcal.recon.weak.devernay.checks import (MIN_FRONT_FRACTION, DegenerateMotionError,
                                               ImplausibleUpgradeError, UpgradeChecks,
                                               check_observed, front_fraction_projective,
                                               intrinsic_failures, pixel_extent,
                                               unobserved, upgrade_checks)
from rigcal.recon.weak.devernay.collineation import MIN_POINTS, collineation
from rigcal.recon.weak.devernay.decomposition import eigen_structure
from rigcal.recon.weak.devernay.parameters import intrinsics
from rigcal.recon.weak.devernay.solve import SPACES, Pair, Solution, solve
from rigcal.recon.weak.devernay.starts import Start, candidate_starts
from rigcal.recon.weak.projective import StereoMatches, disparity_cameras


#: Bundles run from the best ranked §5 solutions (see best_bundle).
_BUNDLED_STARTS = 2
#: Starts of §5 solved (of least transfer distance): the right one is among the
#: best 4 on every seed of bench_weak.failure_rate at 0.5 px.
_SOLVED_STARTS = 4


@dataclasses.dataclass(frozen=True)
class EuclideanUpgrade:
    """The Euclidean rig and scene recovered from a weakly calibrated rig.

    L               (4, 4) Euclidean-from-projective collineation of seed 001 eq. 9:
                    lower triangular, L[0,0] = +-1 (scale, handedness), L[3,3] = 1
    K               (2, 3, 3) intrinsics of cameras 0 and 1 (K[2,2] = 1, skew kept)
    cam1_from_cam0  Pose, extrinsics (units of the scale, below)
    displacements   (n-1, 4, 4) D_{k,k+1} in camera 0's frame: X_{k+1} = D X_k
    point_ids       (M,) ids of the points in `points`
    points          (M, 3) points in camera 0's frame at the first position
    scale           "baseline" (|t| of cam1_from_cam0 = 1) or "length" (the known length)
    rms_px          RMS image distance of §5 over all pairs (px per point per camera)
    angles_deg      (n-1,) rotation angle of each displacement (Proposition 1)
    zero_skew       whether the zero-skew constraint was used
    cameras         (2, 3, 4) the Euclidean cameras K [R | t] in camera 0's frame
    checks          UpgradeChecks, the sanity checks of the result
    """

    L: np.ndarray
    K: np.ndarray
    cam1_from_cam0: poses.Pose
    displacements: np.ndarray
    point_ids: np.ndarray
    points: np.ndarray
    scale: str
    rms_px: float
    angles_deg: np.ndarray
    zero_skew: bool
    cameras: np.ndarray
    checks: UpgradeChecks


def upgrade(stereo: Sequence[StereoMatches], cameras, *, zero_skew: bool | None = None,
            robust: bool = True, min_rotation_deg: float = 2.0,
            max_eigen_deviation: float = 0.25, length: tuple[int, int, float] | None = None,
            bundle: bool = True, refuse_implausible: bool = True, space: str = "image",
            seed: int = 0) -> EuclideanUpgrade:
    """Euclidean reconstruction from a weakly calibrated rig at n >= 2 positions (§4-5).

    stereo     n StereoMatches, one per position (point ids shared across positions)
    cameras    (2, 3, 4) the rig's projective cameras (fundamental.projective_cameras);
               None with space="disparity": projective.disparity_cameras about the
               mean (x, y, d) of all matches
    zero_skew  None: assume zero skew only with a single displacement (Theorem 3's
               free parameter); True: always (also resolves parallel rotation axes);
               False: never (one displacement is then refused)
    robust     LMedS for each collineation (outlier matches between positions)
    min_rotation_deg      a displacement rotating less is a pure translation
    max_eigen_deviation   Proposition 1 tolerance on the normalized eigenvalues
    length     (point id p, point id q, metres): scale from one known length;
               default: the baseline is 1
    bundle     after §5's least squares (which transfers the noisy reconstruction of
               position k to position k+1), refine by maximum likelihood: L, the
               displacements and the points, over every observed pixel (beyond the
               paper; the same unknowns plus the points)
    space      key of SPACES: "image", or "disparity" for a rectified pair (matches
               on equal rows; each position reconstructed as (x, y, d, 1), §5's
               distance in (x, y, d); the bundle stays in the rectified images)
    refuse_implausible  refuse (ImplausibleUpgradeError) a result failing
               UpgradeChecks; with False it is returned, its `checks.failures` saying what failed
    Several starts of §5 are solved (Theorem 3 on each displacement, the absolute
    conic of all of them, each with its own and the shared plane at infinity) and the
    one of least §5 image distance is kept.
    Raises DegenerateMotionError for pure translations and parallel rotation axes.
    Returns EuclideanUpgrade.
    """
    if space not in SPACES:
        raise InputError(f"unknown space {space!r}; known: {', '.join(SPACES)}",
                         source="space")
    if space == "disparity" and cameras is None:
        cameras = disparity_cameras(_mean_disparity_point(stereo))
    cameras = check.shaped(cameras, "cameras", (2, 3, 4))
    if len(stereo) < 2:
        raise DegenerateMotionError(f"got {len(stereo)} rig position(s); the upgrade needs "
                                    "a second position, rotated", source="stereo")
    reconstructions = [SPACES[space].reconstruct(s.x0, s.x1, cameras) for s in stereo]
    data = _pairs(reconstructions, stereo)
    collineations = [collineation(X1, X2, pixels, cameras, robust=robust, seed=seed)
                     for X1, X2, pixels in data]
    structures = [eigen_structure(c.H) for c in collineations]
    _check_structures(structures, min_rotation_deg, max_eigen_deviation)
    angles = np.degrees([s.angle_rad for s in structures])
    use_skew = (len(data) == 1) if zero_skew is None else bool(zero_skew)
    if len(data) == 1 and not use_skew:
        raise DegenerateMotionError(
            "one displacement leaves one parameter free (the absolute conic, Theorem 3): "
            "add a third position rotated about another axis, or assume zero skew",
            source="stereo")
    pairs = [Pair(X1[c.inliers], pixels[:, c.inliers], X2[c.inliers], space)
             for (X1, X2, pixels), c in zip(data, collineations)]
    solutions = _ranked_solutions(candidate_starts(structures, cameras, pairs,
                                                   min_rotation_deg), pairs, cameras, use_skew)
    solution = solutions[0]
    if bundle:
        solution = best_bundle(solutions[:_BUNDLED_STARTS], stereo, reconstructions,
                               cameras, use_skew)
    else:
        check_observed(unobserved(solution.jacobian, constraint_rows=2 if use_skew else 0),
                       use_skew)
    result = _result(solution, stereo, reconstructions, cameras, angles, use_skew, length)
    if refuse_implausible and result.checks.failures:
        raise ImplausibleUpgradeError(
            "the upgrade converged to an implausible rig (" + "; ".join(result.checks.failures)
            + "): check the matches across positions, add positions rotated about other "
            "axes, or pass refuse_implausible=False (--no-check) to keep it", source="stereo")
    return result


def _mean_disparity_point(stereo: Sequence[StereoMatches]) -> np.ndarray:
    """Mean (x0, y, x0 - x1) (3,) of every rectified match (the disparity origin)."""
    x0 = np.vstack([s.x0 for s in stereo])
    x1 = np.vstack([s.x1 for s in stereo])
    return np.array([x0[:, 0].mean(), 0.5 * (x0[:, 1] + x1[:, 1]).mean(),
                     (x0[:, 0] - x1[:, 0]).mean()])


def _check_structures(structures, min_rotation_deg, max_eigen_deviation) -> None:
    """Refuses a collineation failing Proposition 1, and motions without a rotation."""
    for k, s in enumerate(structures):
        if s.deviation > max_eigen_deviation:
            raise InputError(
                f"the collineation between positions {k} and {k + 1} is not conjugate to a "
                f"displacement (Proposition 1: eigenvalue deviation {s.deviation:.3g} > "
                f"{max_eigen_deviation}): the scene moved non-rigidly, matches are wrong, "
                "or F is wrong", source="stereo")
    angles = np.degrees([s.angle_rad for s in structures])
    if np.all(angles < min_rotation_deg):
        raise DegenerateMotionError(
            f"every displacement is a pure translation (largest rotation {angles.max():.2f} "
            f"deg < {min_rotation_deg} deg): the Euclidean upgrade needs a rotation of the "
            "rig; add a position rotated about an axis", source="stereo")


def _pairs(reconstructions, stereo: Sequence[StereoMatches]):
    """(X_k (m, 4), X_{k+1} (m, 4), pixels at k+1 (2, m, 2)) of the points common to
    each two successive positions."""
    pairs = []
    for k in range(len(stereo) - 1):
        common, a, b = np.intersect1d(stereo[k].point, stereo[k + 1].point,
                                      return_indices=True)
        if len(common) < MIN_POINTS:
            raise InputError(f"positions {k} and {k + 1} share {len(common)} points "
                             f"seen by both cameras; a collineation needs {MIN_POINTS}",
                             source="matches")
        pixels = np.stack([stereo[k + 1].x0[b], stereo[k + 1].x1[b]])
        pairs.append((reconstructions[k].points[a], reconstructions[k + 1].points[b],
                      pixels))
    return pairs


def _result(solution, stereo, reconstructions, cameras, angles, use_skew, length):
    """The EuclideanUpgrade of a Solution, in camera 0's frame, scaled."""
    L = solution.L
    K0, R0, t0 = decompose_projection(cameras[0] @ np.linalg.inv(L))
    cam0_from_e = poses.matrix_from_pose(R0, t0)
    e_from_cam0 = np.linalg.inv(cam0_from_e)
    displacements = np.stack([cam0_from_e @ D @ e_from_cam0 for D in solution.displacements])
    if solution.points is None:
        ids, points = points_at_first_position(stereo, reconstructions, L, cam0_from_e,
                                               displacements)
    else:
        ids = np.array(sorted(solution.points), dtype=int)
        points = poses.transform(R0, t0, np.array([solution.points[i] for i in ids]))
    P1_cam0 = cameras[1] @ np.linalg.inv(L) @ e_from_cam0
    K1, R1, t1 = decompose_projection(P1_cam0)
    factor, scale_kind = 1.0 / np.linalg.norm(t1), "baseline"
    if length is not None:
        factor, scale_kind = _length_factor(ids, points, length), "length"
    points = points * factor
    displacements[:, :3, 3] *= factor
    t1 = t1 * factor
    K = np.stack([K0, K1])
    euclidean = np.stack([K0 @ np.eye(3, 4), K1 @ np.column_stack([R1, t1])])
    checks = upgrade_checks(K, euclidean, displacements, ids, points, stereo,
                            solution.residual_ratio, use_skew)
    return EuclideanUpgrade(L, K, poses.Pose(R1, t1), displacements, ids, points,
                            scale_kind, solution.rms_px, angles, use_skew, euclidean, checks)


def _length_factor(ids: np.ndarray, points: np.ndarray, length) -> float:
    """Scale factor making |points[p] - points[q]| the known length (p, q, metres)."""
    p, q, metres = length
    lookup = {int(i): k for k, i in enumerate(ids)}
    for point_id in (p, q):
        if int(point_id) not in lookup:
            raise InputError(f"point {point_id} is not reconstructed", source="length")
    if not metres > 0 or int(p) == int(q):
        raise InputError("needs two different points and a positive length", source="length")
    distance = np.linalg.norm(points[lookup[int(p)]] - points[lookup[int(q)]])
    return float(metres) / distance


def _ranked_solutions(starts: Sequence[Start], pairs, cameras, use_skew) -> list[Solution]:
    """§5 from the `_SOLVED_STARTS` starts of least transfer distance, ranked: the
    plausible ones first, then by §5 image distance (a single start converged to a
    wrong rig on about 1 seed in 6 at 0.5 px, see bench_weak.failure_rate)."""
    solutions = [solve(start.L, start.displacements, pairs, cameras, use_skew)
                 for start in starts[:_SOLVED_STARTS]]
    extent = pixel_extent([pair.pixels.reshape(-1, 2) for pair in pairs])

    def implausibility(solution):
        K = intrinsics(cameras, solution.L)
        failures = intrinsic_failures(K, extent, use_skew)
        front = front_fraction_projective(cameras, solution.L, pairs)
        return len(failures) + (front < MIN_FRONT_FRACTION)
    # A plausible rig first (a wrong branch of a degenerate family may have a lower
    # §5 cost, the bundle's observability check then sees the family), then §5 cost.
    return sorted(solutions, key=lambda solution: (implausibility(solution), solution.rms_px))
