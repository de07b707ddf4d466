"""Whether a Devernay upgrade is determined and plausible (seed 001 §4-5 and beyond).

- observability: `unobserved` (the smallest relative singular value of the image
  Jacobian) and `check_observed`, which refuses an image distance flat along one
  direction (parallel rotation axes leave the absolute conic free) with
  DegenerateMotionError;
- plausibility: `upgrade_checks` (UpgradeChecks: residual ratio, points in front,
  skew, aspect, focal length against the bounds below); a failed check makes
  `upgrade` raise ImplausibleUpgradeError.
"""
from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import numpy as np
import scipy.sparse
import scipy.sparse.linalg

from rigcal.errors import InputError
from rigcal.recon.weak.devernay.parameters import NUM_D_PARAMS, NUM_L_PARAMS


#: Relative singular value of the column-scaled Jacobian under which a direction is
#: taken as unobserved.  An exact symmetry of the problem (the absolute-conic family
#: with parallel axes) gives ~1e-8 without noise and 3e-6-4e-6 at 0.3 px (the
#: noise lets the free motions leave the parallel-axes family slightly); determined
#: problems give 1.6e-4 at 0.3 px and above 3e-5 on every 0.5 px, 4-position seed
#: 0-49 of bench_weak.failure_rate; bench_weak's 1 px, 5-position seeds 0-1 give
#: 2.8e-5 and 1.1e-5 and are refused here: with 7e-6 they were returned wrong (focal
#: 78 % off) or refused as implausible, so refusing them is the honest answer.
UNOBSERVED = 3e-5
#: The zero-skew rows fix the weakest direction when their relative derivative along it
#: exceeds this (a direction they do not see gives ~0).
CONSTRAINT_FIXES = 1e-3
#: Plausibility of the upgraded rig (UpgradeChecks); beyond these it is refused.
#: Residual ratio: the noise implied by the final image distance against the noise
#: implied by the projective reconstructions' epipolar corrections (1 for a right
#: solution; the wrong solutions of bench_weak give 3-10).
MAX_RESIDUAL_RATIO = 1.5
#: Points in front of both cameras at every position (a few outliers allowed).
MIN_FRONT_FRACTION = 0.95
#: |skew| / fy of a real camera: ~0 (a wrong solution reached 0.14).
MAX_SKEW = 0.05
#: fy / fx of a real camera (wrong solutions reached 2.75).
MAX_ASPECT = 3.0
#: Smallest focal length, as a fraction of the extent of the observed pixels: less
#: would be a pinhole of more than ~170 degrees field of view.
MIN_FOCAL_FRACTION = 0.05
#: Medians of chi-square with 1 and 2 degrees of freedom (robust noise estimates).
_CHI2_MEDIAN_1, _CHI2_MEDIAN_2 = 0.454936, 2 * math.log(2)


class DegenerateMotionError(InputError):
    """The rig's motions do not determine the Euclidean upgrade; the message names
    the motion that is missing."""


class ImplausibleUpgradeError(InputError):
    """The upgrade converged to a rig that fails a sanity check (UpgradeChecks): the
    message names the checks; `upgrade(..., refuse_implausible=False)` returns it anyway."""


class UpgradeChecks(NamedTuple):
    """Sanity checks of an upgraded rig (bounds: this module's MAX_*/MIN_* constants).

    residual_ratio   robust noise estimate of the final image distance over that of
                     the projective reconstructions (~1 when right; NaN without the
                     bundle, whose §5 transfer distance is not comparable)
    front_fraction   fraction of the observed points in front of both cameras
    skew             (2,) |skew| / fy of cameras 0 and 1
    aspect           (2,) fy / fx
    focal_fraction   (2,) min(fx, fy) over the extent of the observed pixels
    failures         messages of the failed checks (empty: plausible)
    """

    residual_ratio: float
    front_fraction: float
    skew: np.ndarray
    aspect: np.ndarray
    focal_fraction: np.ndarray
    failures: tuple[str, ...]


def upgrade_checks(K, euclidean, motions, tracks, points, extent, residual_ratio,
                   use_skew) -> UpgradeChecks:
    """UpgradeChecks of a result: K (2, 3, 3), euclidean (2, 3, 4) cameras, motions
    (n, 4, 4) of the positions, tracks (bundle.Tracks) and their points (M, 3), extent
    (px) of the observed pixels."""
    skew = np.abs(K[:, 0, 1] / K[:, 1, 1])
    aspect = K[:, 1, 1] / K[:, 0, 0]
    focal = np.minimum(K[:, 0, 0], K[:, 1, 1]) / max(extent, 1e-9)
    front = front_fraction(euclidean, motions, tracks, points)
    failures = []
    if residual_ratio > MAX_RESIDUAL_RATIO:
        failures.append(f"image residuals {residual_ratio:.2f}x the noise of the projective "
                        f"reconstructions (> {MAX_RESIDUAL_RATIO})")
    if front < MIN_FRONT_FRACTION:
        failures.append(f"only {100 * front:.0f} % of the points in front of both cameras")
    failures += intrinsic_failures(K, extent, use_skew)
    return UpgradeChecks(float(residual_ratio), front, skew, aspect, focal, tuple(failures))


def intrinsic_failures(K: np.ndarray, extent: float, use_skew: bool) -> list[str]:
    """Messages for implausible intrinsics K (2, 3, 3); extent: the pixels' (px)."""
    skew = np.abs(K[:, 0, 1] / K[:, 1, 1])
    aspect = K[:, 1, 1] / K[:, 0, 0]
    focal = np.minimum(K[:, 0, 0], K[:, 1, 1]) / max(extent, 1e-9)
    failures = []
    if not use_skew and np.max(skew) > MAX_SKEW:
        failures.append(f"skew/fy {np.max(skew):.3f} > {MAX_SKEW}")
    if np.any(aspect > MAX_ASPECT) or np.any(aspect < 1 / MAX_ASPECT):
        failures.append(f"aspect fy/fx {', '.join(f'{a:.3g}' for a in aspect)} beyond "
                        f"1/{MAX_ASPECT:g}..{MAX_ASPECT:g}")
    if np.any(focal < MIN_FOCAL_FRACTION):
        failures.append(f"focal length {np.min(focal) * extent:.3g} px, under "
                        f"{MIN_FOCAL_FRACTION:g} of the pixels' extent")
    return failures


def front_fraction(euclidean, motions, tracks, points) -> float:
    """Fraction of the observations (bundle.Tracks) in front of both cameras;
    points (M, 3) at their group's reference, motions (n, 4, 4) X_k = M_k X_ref."""
    M = motions[tracks.position]
    X = np.einsum("mij,mj->mi", M[:, :3, :3], points[tracks.track]) + M[:, :3, 3]
    depths = np.stack([X @ P[2, :3] + P[2, 3] for P in euclidean])
    return float(np.mean(np.all(depths > 0, axis=0))) if len(X) else 0.0


def front_fraction_projective(cameras, L, pairs) -> float:
    """Fraction of the pairs' points (both positions) in front of both Euclidean
    cameras P_c L^-1 (each scaled so that det of its 3x3 block > 0)."""
    L_inverse = np.linalg.inv(L)
    euclidean = [P @ L_inverse for P in cameras]
    euclidean = [P * np.sign(np.linalg.det(P[:, :3])) for P in euclidean]
    X = np.vstack([np.vstack([pair.X, pair.X2]) for pair in pairs]) @ L.T
    X = X * np.sign(X[:, 3:])
    depths = np.stack([X @ P[2] for P in euclidean])
    return float(np.mean(np.all(depths > 0, axis=0)))


def pixel_extent(pixels: Sequence[np.ndarray]) -> float:
    """Largest extent (px) of the observed pixels, sequence of (m, 2)."""
    stacked = np.vstack(pixels)
    return float(np.max(np.ptp(stacked, axis=0))) if len(stacked) else 1.0


def residual_ratio(image: np.ndarray, reconstructions, num_points: int, n: int) -> float:
    """Robust noise of the bundle's residuals over that of the projective
    reconstructions (UpgradeChecks.residual_ratio).

    Each match's optimal epipolar correction is sigma^2 chi2(1); each bundle
    point-camera distance is sigma^2 (dof / measurements) chi2(2).  Medians keep
    outlier matches from deciding.  image: the bundle's residuals (4 m,).
    """
    squared = np.sum(image.reshape(-1, 2)**2, axis=1)
    measurements = 2 * len(squared)
    dof = measurements - 3 * num_points - NUM_L_PARAMS - NUM_D_PARAMS * (n - 1)
    corrections = np.concatenate([r.correction_px**2 for r in reconstructions])
    sigma_projective = math.sqrt(np.median(corrections) / _CHI2_MEDIAN_1)
    sigma_bundle = math.sqrt(np.median(squared) / _CHI2_MEDIAN_2
                             / max(dof / measurements, 1e-9))
    return sigma_bundle / max(sigma_projective, 1e-6)


def unobserved(jacobian, *, constraint_rows: int = 0) -> float:
    """How well the image residuals determine the unknowns: the smallest relative
    singular value of the column-normalized image Jacobian, or, when the last
    `constraint_rows` rows (zero skew) fix its weakest direction, 1.

    jacobian (rows, unknowns), dense or sparse.  The singular values are those of
    its normal matrix's eigenvalues (unknowns^2 work, not rows x unknowns^2): their
    square roots are exact to ~1e-8 of the largest, far below UNOBSERVED.
    """
    J = scipy.sparse.csr_matrix(jacobian)
    image, constraint = J[:J.shape[0] - constraint_rows], J[J.shape[0] - constraint_rows:]
    norms = np.maximum(np.sqrt(np.asarray(image.multiply(image).sum(axis=0))).ravel(), 1e-300)
    scaled = image @ scipy.sparse.diags(1.0 / norms)
    smallest, largest, weakest = _extreme_eigen((scaled.T @ scaled).tocsc())
    ratio = float(np.sqrt(max(smallest, 0.0) / largest))
    if ratio < UNOBSERVED and constraint_rows:
        weakest = weakest / norms                   # back to the unknowns' units
        fixed = np.linalg.norm(constraint @ weakest) / (
            scipy.sparse.linalg.norm(constraint) * np.linalg.norm(weakest))
        return 1.0 if fixed > CONSTRAINT_FIXES else ratio
    return ratio


#: Unknowns above which `_extreme_eigen` leaves the dense eigh (O(n^3): 19 of the 24 s
#: of EuRoC's upgrade, 2700 unknowns) for sparse shift-invert Lanczos.
_DENSE_UNKNOWNS = 400


def _extreme_eigen(N) -> tuple[float, float, np.ndarray]:
    """(smallest eigenvalue, largest, the smallest's unit vector) of a symmetric
    positive semi-definite sparse N (n, n).  The normal matrix of a bundle is a
    block arrow (the points meet only the rig), so its sparse LU is cheap and
    shift-invert about 0 finds the smallest eigenvalue in a few solves; a singular N
    (an exact symmetry), where the LU fails, goes to the dense eigh."""
    n = N.shape[0]
    if n > _DENSE_UNKNOWNS:
        try:
            largest = scipy.sparse.linalg.eigsh(N, k=1, which="LA",
                                                return_eigenvectors=False)[0]
            values, vectors = scipy.sparse.linalg.eigsh(N, k=1, sigma=0.0, which="LM")
            return float(values[0]), float(largest), vectors[:, 0]
        except (RuntimeError, scipy.sparse.linalg.ArpackError):
            pass
    values, vectors = np.linalg.eigh(N.toarray())
    return float(values[0]), float(values[-1]), vectors[:, 0]


def check_observed(ratio: float, use_skew: bool) -> None:
    """Refuses an image distance flat along a direction (the absolute conic: `ratio`
    of `unobserved` below UNOBSERVED), unless a constraint (zero skew, square pixels)
    was asked for to fix it."""
    if ratio >= UNOBSERVED or use_skew:
        return
    # The image distance is flat along one direction: the absolute conic is free.
    hint = ("" if use_skew else ", or assume zero skew (zero_skew=True, --zero-skew)")
    raise DegenerateMotionError(
        "all rotations of the rig are about parallel axes: the absolute conic (one "
        "parameter, Theorem 3) is undetermined; add a position rotated about a "
        f"non-parallel axis{hint}", source="stereo")
