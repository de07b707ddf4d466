"""Euclidean reconstruction with a moving weakly calibrated rig (Devernay &
Faugeras 1995, seed 001): `upgrade`, from the matches of n >= 2 positions.

Each position is reconstructed projectively with the rig's fixed cameras; every
two positions that overlap make a pair (positions.py: groups of positions that do
not overlap each other share the rig, hence L), whose collineation H ~ L^-1 D L is
estimated robustly (collineation.py), checked by Proposition 1 and decomposed by
Theorem 3 or the absolute conic into starts (starts.py); §5's least squares over L
and the pairs' displacements (solve.py) runs from the best starts, then the bundle
over every pixel of the tracks the collineations accepted (bundle.py), and again
over the observations consistent with that bundle's rig (the outliers out), and
last over the Euclidean rig with F free (rig_bundle.py); the result
is checked (checks.py) and its covariance says what the motions determine
(uncertainty.py).  Degenerate motions are refused (DegenerateMotionError) naming
the motion to add, or the assumption (zero skew, square pixels) that fixes them.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from rigcal.calib import _validation as check
from rigcal.calib import poses
from rigcal.calib.linear import decompose_projection
from rigcal.errors import InputError
from rigcal.recon.weak.devernay.bundle import (BundleSolution, Tracks, best_bundle, bundle,
                                               consistent, reference_points, selected,
                                               tracks_of)
from rigcal.recon.weak.devernay.checks import (MIN_FRONT_FRACTION, UNOBSERVED,
                                               DegenerateMotionError, ImplausibleUpgradeError,
                                               UpgradeChecks, check_observed,
                                               front_fraction_projective, intrinsic_failures,
                                               pixel_extent, unobserved, upgrade_checks)
from rigcal.recon.weak.devernay.collineation import collineation
from rigcal.recon.weak.devernay.decomposition import eigen_structure
from rigcal.recon.weak.devernay.parameters import NUM_CONSTRAINT_ROWS, intrinsics
from rigcal.recon.weak.devernay.positions import (Groups, PositionPair, axes_angle_deg,
                                                  groups_of, motions_from, overlapping_pairs)
from rigcal.recon.weak.devernay.solve import SPACES, Pair, Solution, solve
from rigcal.recon.weak.devernay.starts import Start, candidate_starts
from rigcal.recon.weak.devernay.rig_bundle import RigSolution, euclidean_rig, refine_rig
from rigcal.recon.weak.devernay.uncertainty import RigUncertainty, rig_uncertainty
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
                    lower triangular, L[0,0] = +-1 (scale, handedness), L[3,3] = 1; the
                    Devernay bundle's (the final refinement also refines F, so K and
                    the rig below are not exactly those of L)
    K               (2, 3, 3) intrinsics of cameras 0 and 1 (K[2,2] = 1, skew kept)
    cam1_from_cam0  Pose, extrinsics (units of the scale, below)
    motions         (n, 4, 4) X_k = M_k X_ref in camera 0's frame: each position from
                    its group's reference (identity there; NaN for a position in no pair)
    groups          positions.Groups: the groups of overlapping positions
    pairs           ((a, b), ...) the pairs of positions used (a collineation each)
    point_ids       (M,) ids of the points in `points`, increasing
    point_groups    (M,) the group of each point
    points          (M, 3) points in camera 0's frame at their group's reference
    scale           "baseline" (|t| of cam1_from_cam0 = 1) or "length" (the known length)
    rms_px          RMS image distance of the final refinement (rig_bundle.py) or §5
                    (px per point per camera)
    angles_deg      (pairs,) rotation angle of each pair's displacement (Proposition 1)
    axes_angle_deg  smallest angle between the pairs' rotation axes (NaN with one)
    zero_skew       whether the zero-skew constraint was used
    square_pixels   whether the square-pixel constraint was used
    outliers        observations left out of the final bundle: inconsistent with the
                    rig of a first bundle over the tracks the collineations accepted
                    (without the bundle: the tracks the collineations rejected)
    cameras         (2, 3, 4) the Euclidean cameras K [R | t] in camera 0's frame
    checks          UpgradeChecks, the sanity checks of the result
    uncertainty     RigUncertainty from the final refinement's covariance (None
                    without bundle)
    """

    L: np.ndarray
    K: np.ndarray
    cam1_from_cam0: poses.Pose
    motions: np.ndarray
    groups: Groups
    pairs: tuple
    point_ids: np.ndarray
    point_groups: np.ndarray
    points: np.ndarray
    scale: str
    rms_px: float
    angles_deg: np.ndarray
    axes_angle_deg: float
    zero_skew: bool
    square_pixels: bool
    outliers: int
    cameras: np.ndarray
    checks: UpgradeChecks
    uncertainty: RigUncertainty | None

    @property
    def displacements(self) -> np.ndarray:
        """(n-1, 4, 4) D_{k,k+1} = M_{k+1} M_k^-1 (NaN across groups)."""
        return np.stack([self.motions[k + 1] @ np.linalg.inv(self.motions[k])
                         if self.groups.of[k] == self.groups.of[k + 1] >= 0
                         else np.full((4, 4), np.nan) for k in range(len(self.motions) - 1)])


def upgrade(stereo: Sequence[StereoMatches], cameras, *, zero_skew: bool | None = None,
            square_pixels: bool = False, robust: bool = True, min_rotation_deg: float = 2.0,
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
    square_pixels  assume fx = fy for both cameras (with zero skew, what nearly
               parallel rotation axes leave undetermined)
    robust     LMedS for each collineation (outlier matches between positions; the
               tracks it rejects are left out of the bundle)
    min_rotation_deg      a displacement rotating less is a pure translation
    max_eigen_deviation   Proposition 1 tolerance on the normalized eigenvalues
    length     (point id p, point id q, metres): scale from one known length (p and
               q in one group); default: the baseline is 1
    bundle     after §5's least squares (which transfers the noisy reconstruction of
               one position to another), refine by maximum likelihood: L, the
               motions and the points, over every observed pixel (beyond the
               paper; the same unknowns plus the points)
    space      key of SPACES: "image", or "disparity" for a rectified pair (matches
               on equal rows; each position reconstructed as (x, y, d, 1), §5's
               distance in (x, y, d); the bundle stays in the rectified images)
    refuse_implausible  refuse (ImplausibleUpgradeError) a result failing
               UpgradeChecks, and (DegenerateMotionError) one whose covariance leaves
               a quantity undetermined (uncertainty.DETERMINED); with False it is
               returned, its `checks.failures` and `uncertainty.undetermined` saying so
    Every two positions sharing >= 5 points are paired (positions.py).  Several starts
    of §5 are solved (Theorem 3 on each displacement, the absolute conic of all of
    them, each with its own and the shared plane at infinity) and the one of least
    §5 image distance is kept.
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
    position_pairs = overlapping_pairs(reconstructions, stereo)
    groups = groups_of(position_pairs, len(stereo))
    collineations = [collineation(p.X1, p.X2, p.pixels, cameras, robust=robust, seed=seed)
                     for p in position_pairs]
    structures = [eigen_structure(c.H) for c in collineations]
    _check_structures(structures, position_pairs, min_rotation_deg, max_eigen_deviation)
    angles = np.degrees([s.angle_rad for s in structures])
    use_skew = (len(position_pairs) == 1) if zero_skew is None else bool(zero_skew)
    if len(position_pairs) == 1 and not (use_skew or square_pixels):
        raise DegenerateMotionError(
            "one displacement leaves one parameter free (the absolute conic, Theorem 3): "
            "add a third position rotated about another axis, or assume zero skew",
            source="stereo")
    pairs = [Pair(p.X1[c.inliers], p.pixels[:, c.inliers], p.X2[c.inliers], space)
             for p, c in zip(position_pairs, collineations)]
    excluded = {int(i) for p, c in zip(position_pairs, collineations)
                for i in p.point[~c.inliers]}
    solutions = _ranked_solutions(candidate_starts(structures, cameras, pairs,
                                                   min_rotation_deg), pairs, cameras, use_skew,
                                  square_pixels)
    tracks = tracks_of(stereo, groups, excluded)
    axes = axes_angle_deg(solutions[0].displacements, min_rotation_deg)
    constraint_rows = NUM_CONSTRAINT_ROWS * (int(use_skew) + int(square_pixels))
    uncertainty, rejected = None, len(excluded)
    if bundle:
        solved = best_bundle([(s.L, motions_from(position_pairs, s.displacements, groups))
                              for s in solutions[:_BUNDLED_STARTS]], tracks, groups,
                             reconstructions, cameras, use_skew, square_pixels)
        tracks, solved, rejected = _without_outliers(solved, stereo, groups, reconstructions,
                                                     cameras, use_skew, square_pixels)
        rig = refine_rig(euclidean_rig(solved, cameras), tracks, groups, reconstructions,
                         use_skew, square_pixels)
        moving = int(np.sum(groups.of >= 0)) - len(groups.references)
        uncertainty = rig_uncertainty(rig, moving)
        if refuse_implausible:
            _check_determined(rig.observed, uncertainty, axes, use_skew, square_pixels)
    else:
        check_observed(unobserved(solutions[0].jacobian, constraint_rows=constraint_rows),
                       use_skew or square_pixels)
        solved = _unbundled(solutions[0], position_pairs, groups, tracks, reconstructions)
        rig = euclidean_rig(solved, cameras)
    result = _result(rig, solved.L, tracks, groups, length, _Summary(
        tuple((p.a, p.b) for p in position_pairs), angles, axes, use_skew, square_pixels,
        rejected, uncertainty))
    if refuse_implausible and result.checks.failures:
        raise ImplausibleUpgradeError(
            "the upgrade converged to an implausible rig (" + "; ".join(result.checks.failures)
            + "): check the matches across positions, add positions rotated about other "
            "axes, or pass refuse_implausible=False (--no-check) to keep it", source="stereo")
    return result


def _check_determined(observed: float, uncertainty: RigUncertainty, axes: float,
                      use_skew: bool, square_pixels: bool) -> None:
    """Refuses (DegenerateMotionError) an upgrade whose final image distance is flat
    along a direction (checks.unobserved of the rig bundle, F free) or whose covariance
    leaves an intrinsic beyond uncertainty.DETERMINED, stating the numbers and the
    assumptions that help.  (With F fixed the Devernay bundle of EuRoC is flatter,
    2e-7, than with F free, 5e-4: the final model decides.)"""
    flat = observed < UNOBSERVED and not (use_skew or square_pixels)
    if not flat and not uncertainty.undetermined:
        return
    motion = (f"the rotations of the rig are about (nearly) parallel axes ({axes:.1f} deg "
              "apart)" if np.isfinite(axes) else "one rotation of the rig (one axis)")
    missing = [flag for flag, used in (("--zero-skew", use_skew),
                                       ("--square-pixels", square_pixels)) if not used]
    hint = (f", or assume {' and '.join(missing)} (zero_skew=True, square_pixels=True)"
            if missing else "")
    named = ", ".join(f"{name} {uncertainty.std[name]:.3g}"
                      for name in uncertainty.undetermined) or "none beyond the bounds"
    raise DegenerateMotionError(
        f"{motion}: the data do not determine the absolute conic (smallest relative "
        f"singular value "
        f"{observed:.2g}); predicted 1 sigma of what is not determined: {named}; of "
        f"everything: {uncertainty.describe()}; add a position rotated about a "
        f"non-parallel axis{hint}", source="stereo")


def _without_outliers(solved: BundleSolution, stereo, groups: Groups, reconstructions,
                      cameras, use_skew: bool, square_pixels: bool):
    """(tracks, the final bundle, observations rejected): every observation of every
    track (also those the collineations rejected) judged against the rig of the first
    bundle (bundle.consistent), the outliers left out of the final bundle."""
    everything = tracks_of(stereo, groups, set())
    keep = consistent(solved, everything, cameras)
    tracks = selected(everything, keep)
    final = bundle(solved.L, solved.motions, tracks, groups, reconstructions, cameras,
                   use_skew, square_pixels)
    return tracks, final, int(np.sum(~keep))


def _unbundled(solution: Solution, position_pairs: Sequence[PositionPair], groups: Groups,
               tracks: Tracks, reconstructions) -> BundleSolution:
    """§5's solution in the bundle's form (its points from the reconstructions)."""
    motions = motions_from(position_pairs, solution.displacements, groups)
    points = reference_points(tracks, reconstructions, solution.L, motions)
    return BundleSolution(solution.L, motions, points, solution.rms_px, solution.jacobian,
                          np.zeros(0), 0, np.nan, np.nan)


def _mean_disparity_point(stereo: Sequence[StereoMatches]) -> np.ndarray:
    """Mean (x0, y, x0 - x1) (3,) of every rectified match (the disparity origin)."""
    x0 = np.vstack([s.x0 for s in stereo])
    x1 = np.vstack([s.x1 for s in stereo])
    return np.array([x0[:, 0].mean(), 0.5 * (x0[:, 1] + x1[:, 1]).mean(),
                     (x0[:, 0] - x1[:, 0]).mean()])


def _check_structures(structures, position_pairs, min_rotation_deg,
                      max_eigen_deviation) -> None:
    """Refuses a collineation failing Proposition 1, and motions without a rotation."""
    for s, p in zip(structures, position_pairs):
        if s.deviation > max_eigen_deviation:
            raise InputError(
                f"the collineation between positions {p.a} and {p.b} is not conjugate to a "
                f"displacement (Proposition 1: eigenvalue deviation {s.deviation:.3g} > "
                f"{max_eigen_deviation}): the scene moved non-rigidly, matches are wrong, "
                "or F is wrong", source="stereo")
    angles = np.degrees([s.angle_rad for s in structures])
    if np.all(angles < min_rotation_deg):
        raise DegenerateMotionError(
            f"every displacement is a pure translation (largest rotation {angles.max():.2f} "
            f"deg < {min_rotation_deg} deg): the Euclidean upgrade needs a rotation of the "
            "rig; add a position rotated about an axis", source="stereo")


@dataclasses.dataclass(frozen=True)
class _Summary:
    """What `upgrade` decided on the way, carried into the result."""

    pairs: tuple
    angles_deg: np.ndarray
    axes_angle_deg: float
    zero_skew: bool
    square_pixels: bool
    outliers: int
    uncertainty: RigUncertainty | None


def _result(rig: RigSolution, L: np.ndarray, tracks: Tracks, groups: Groups, length,
            summary: _Summary) -> EuclideanUpgrade:
    """The EuclideanUpgrade of the final rig (camera 0's frame, baseline 1), scaled."""
    factor, scale_kind = 1.0, "baseline"
    if length is not None:
        factor, scale_kind = _length_factor(tracks, rig.points, length), "length"
    points = rig.points * factor
    motions = np.array(rig.motions)
    motions[:, :3, 3] *= factor
    R1, t1 = rig.cam1_from_cam0.R, rig.cam1_from_cam0.t * factor
    K = rig.K
    euclidean = np.stack([K[0] @ np.eye(3, 4), K[1] @ np.column_stack([R1, t1])])
    extent = pixel_extent([tracks.pixels.reshape(-1, 2)])
    checks = upgrade_checks(K, euclidean, motions, tracks, points, extent,
                            rig.residual_ratio, summary.zero_skew)
    order = np.argsort(tracks.ids, kind="stable")            # the points by id
    return EuclideanUpgrade(L, K, poses.Pose(R1, t1), motions, groups, summary.pairs,
                            tracks.ids[order], tracks.group[order], points[order],
                            scale_kind, rig.rms_px,
                            summary.angles_deg, summary.axes_angle_deg, summary.zero_skew,
                            summary.square_pixels, summary.outliers, euclidean, checks,
                            summary.uncertainty)


def _length_factor(tracks: Tracks, points: np.ndarray, length) -> float:
    """Scale factor making |points[p] - points[q]| the known length (p, q, metres)."""
    p, q, metres = length
    lookup = {int(i): k for k, i in enumerate(tracks.ids)}
    for point_id in (p, q):
        if int(point_id) not in lookup:
            raise InputError(f"point {point_id} is not reconstructed", source="length")
    if not metres > 0 or int(p) == int(q):
        raise InputError("needs two different points and a positive length", source="length")
    if tracks.group[lookup[int(p)]] != tracks.group[lookup[int(q)]]:
        raise InputError(f"points {p} and {q} are in groups of positions that share no "
                         "points: their distance is unknown", source="length")
    distance = np.linalg.norm(points[lookup[int(p)]] - points[lookup[int(q)]])
    return float(metres) / distance


def _ranked_solutions(starts: Sequence[Start], pairs, cameras, use_skew,
                      square_pixels) -> list[Solution]:
    """§5 from the `_SOLVED_STARTS` starts of least transfer distance, ranked: the
    plausible ones first, then by §5 image distance (a single start converged to a
    wrong rig on about 1 seed in 6 at 0.5 px, see bench_weak.failure_rate)."""
    solutions = [solve(start.L, start.displacements, pairs, cameras, use_skew, square_pixels)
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
