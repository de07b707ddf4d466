"""From projective to Euclidean reconstruction with a moving weakly calibrated rig
(Devernay & Faugeras 1995, seed 001).

Two projective reconstructions of the same rigid scene, made with the rig's fixed
projective cameras from two positions, differ by a collineation
H12 ~ L^-1 D12 L (seed 001 eq. 1, 9): L (4, 4) takes the projective basis to a
Euclidean frame, D12 is the rig's rigid displacement.  This module provides

- `collineation_linear` / `collineation`: H12 from matched projective points
  (linear 4x4 DLT, LMedS over 5-point subsamples with the image residual of
  seed 000 eq. 4-5, then non-linear refinement of the image distance);
- `eigen_structure`: Proposition 1 (eigenvalues alpha, alpha, alpha e^{+-i theta},
  alpha = det^(1/4)), which also gives the rotation angle theta;
- `decompose_displacement_lower`: a collineation H ~ D L (D a displacement, L
  lower triangular) by either method of §3 (QL, eq. 2-4; constraints, eq. 5-8);
- `decompose_collineation`: Theorem 3 (eq. 11-17) with Lemma 2, H12 = L^-1 D12 L
  for a given value of the free parameter (the choice of the absolute conic);
- `upgrade`: with n >= 2 positions, L (8 unknowns: lower triangular, L[3,3] = 1,
  L[0,0] = +-1 fixing the scale and the handedness, §4) and the n - 1 displacements
  (6 each) by least squares of the image distance of §5; with one displacement
  (or when asked) the free parameter is fixed by zero skew (§4, ref. [8]).
  Degenerate motions are refused (DegenerateMotionError) naming the motion to add.
"""
from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple, Sequence

import numpy as np
import scipy.linalg
import scipy.optimize
import scipy.sparse

from rigcal.calib import _validation as check
from rigcal.calib import poses
from rigcal.calib.linear import decompose_projection
from rigcal.errors import InputError
from rigcal.recon import robust
from rigcal.recon.weak.projective import (StereoMatches, disparity_cameras,
                                          disparity_coordinates, disparity_origin,
                                          disparity_reconstruction, project_homogeneous,
                                          projective_reconstruction)

#: A collineation is fixed by 5 points in general position (15 degrees of freedom, 3 each).
MIN_POINTS = 5
#: Parameters of L (seed 001 §5: "8 unknowns for the matrix L").
NUM_L_PARAMS = 8
#: Parameters of a displacement: angle-axis + translation.
NUM_D_PARAMS = 6
#: Relative singular value of the column-scaled Jacobian under which a direction is
#: taken as unobserved.  An exact symmetry of the problem (the absolute-conic family
#: with parallel axes) gives ~1e-8 without noise and 3e-6-4e-6 at 0.3 px (the
#: noise lets the free motions leave the parallel-axes family slightly); determined
#: problems give 1.6e-4 at 0.3 px and above 3e-5 on every 0.5 px, 4-position seed
#: 0-49 of bench_weak.failure_rate; bench_weak's 1 px, 5-position seeds 0-1 give
#: 2.8e-5 and 1.1e-5 and are refused here: with 7e-6 they were returned wrong (focal
#: 78 % off) or refused as implausible, so refusing them is the honest answer.
_UNOBSERVED = 3e-5
#: The zero-skew rows fix the weakest direction when their relative derivative along it
#: exceeds this (a direction they do not see gives ~0).
_CONSTRAINT_FIXES = 1e-3
#: Iteration caps: §5's transfer cost only initializes the bundle, which converges
#: in ~10 iterations from it on our synthetic rigs.
_INITIAL_EVALUATIONS, _BUNDLE_EVALUATIONS = 30, 100
#: Starts of §5 solved (of least transfer distance): the right one is among the
#: best 4 on every seed of bench_weak.failure_rate at 0.5 px.
_SOLVED_STARTS = 4
#: Bundles run from the best ranked §5 solutions (see _best_bundle).
_BUNDLED_STARTS = 2


#: Plausibility of the upgraded rig (UpgradeChecks); beyond these it is refused.
#: Residual ratio: the noise implied by the final image distance against the noise
#: implied by the projective reconstructions' epipolar corrections (1 for a right
#: solution; the wrong solutions of bench_weak give 3-10).
_MAX_RESIDUAL_RATIO = 1.5
#: Points in front of both cameras at every position (a few outliers allowed).
_MIN_FRONT_FRACTION = 0.95
#: |skew| / fy of a real camera: ~0 (a wrong solution reached 0.14).
_MAX_SKEW = 0.05
#: fy / fx of a real camera (wrong solutions reached 2.75).
_MAX_ASPECT = 3.0
#: Smallest focal length, as a fraction of the extent of the observed pixels: less
#: would be a pinhole of more than ~170 degrees field of view.
_MIN_FOCAL_FRACTION = 0.05
#: Medians of chi-square with 1 and 2 degrees of freedom (robust noise estimates).
_CHI2_MEDIAN_1, _CHI2_MEDIAN_2 = 0.454936, 2 * math.log(2)


class DegenerateMotionError(InputError):
    """The rig's motions do not determine the Euclidean upgrade; the message names
    the motion that is missing."""


class ImplausibleUpgradeError(InputError):
    """The upgrade converged to a rig that fails a sanity check (UpgradeChecks): the
    message names the checks; `upgrade(..., refuse_implausible=False)` returns it anyway."""


# ------------------------------------------------------------ collineation --

class Collineation(NamedTuple):
    """X2 ~ H X1 between two projective reconstructions.

    H        (4, 4) unit Frobenius norm
    inliers  (N,) bool, the matches used
    rms_px   RMS over inliers (and both cameras) of the image distance (px per point)
    """

    H: np.ndarray
    inliers: np.ndarray
    rms_px: float


def _whitening(X: np.ndarray) -> np.ndarray:
    """T (4, 4) with X T^T of unit singular values (conditioning of the 4x4 DLT)."""
    _, s, Vt = np.linalg.svd(X, full_matrices=False)
    return (Vt.T / s).T * math.sqrt(len(X))


def _collineation_dlt(X1: np.ndarray, X2: np.ndarray) -> np.ndarray:
    T1, T2 = _whitening(X1), _whitening(X2)
    Y1, Y2 = X1 @ T1.T, X2 @ T2.T
    rows = []
    for a in range(4):            # the 2x2 minors of [Y2, H Y1] vanish
        for b in range(a + 1, 4):
            row = np.zeros((len(Y1), 4, 4))
            row[:, b] = Y2[:, a:a + 1] * Y1
            row[:, a] = -Y2[:, b:b + 1] * Y1
            rows.append(row.reshape(-1, 16))
    H = np.linalg.svd(np.vstack(rows))[2][-1].reshape(4, 4)
    H = np.linalg.solve(T2, H @ T1)
    return H / np.linalg.norm(H)


def collineation_linear(X1, X2) -> np.ndarray:
    """Linear (DLT) collineation X2 ~ H X1 from homogeneous points X1, X2 (N, 4), N >= 5.

    Returns H (4, 4), unit norm.
    """
    X1 = check.rows(X1, "X1", 4, min_rows=MIN_POINTS)
    X2 = check.rows(X2, "X2", 4, min_rows=MIN_POINTS)
    check.same_count(X1, "X1", X2, "X2")
    return _collineation_dlt(X1, X2)


def _image_residuals(H: np.ndarray, X1: np.ndarray, cameras: np.ndarray,
                     pixels2: np.ndarray) -> np.ndarray:
    """(2, N, 2) image distance of H X1 to the observed pixels2 (2, N, 2) at position 2."""
    Y = X1 @ H.T
    return np.stack([project_homogeneous(P, Y) for P in cameras]) - pixels2


def _squared_image_error(H, X1, cameras, pixels2) -> np.ndarray:
    """Seed 000 eq. 4: r_i = sum over cameras of the image distance; returns r_i^2."""
    residuals = _image_residuals(H, X1, cameras, pixels2)
    r = np.sum(np.linalg.norm(residuals, axis=2), axis=0)
    return np.where(np.isfinite(r), r, np.inf)**2


def refine_collineation(H, X1, cameras, pixels2) -> np.ndarray:
    """Levenberg-Marquardt on the 16 entries of H (the scale gauge is left to LM's
    damping) minimizing the image distance at position 2.  Returns H (4, 4) unit norm."""
    def residuals(h):
        return _image_residuals(h.reshape(4, 4), X1, cameras, pixels2).ravel()
    solution = scipy.optimize.least_squares(residuals, (H / np.linalg.norm(H)).ravel(),
                                            method="lm")
    H = solution.x.reshape(4, 4)
    return H / np.linalg.norm(H)


def collineation(X1, X2, pixels2, cameras, *, robust: bool = True,
                 outlier_fraction: float = 0.3, confidence: float = 0.99,
                 max_subsamples: int = 2000, seed: int = 0) -> Collineation:
    """Robust collineation between two projective reconstructions of the same points.

    X1, X2    (N, 4) the points reconstructed at positions 1 and 2, N >= 5
    pixels2   (2, N, 2) their pixels at position 2 (cameras 0 and 1)
    cameras   (2, 3, 4) the rig's projective cameras P0, P1
    robust    LMedS over 5-point subsamples (seed 000 §2.4.1, eq. 5-6), buckets in
              image 0; else all points are trusted
    Then the linear estimate on the inliers is refined (image distance, px).
    Returns Collineation.
    """
    X1 = check.rows(X1, "X1", 4, min_rows=MIN_POINTS)
    X2 = check.rows(X2, "X2", 4, min_rows=MIN_POINTS)
    check.same_count(X1, "X1", X2, "X2")
    pixels2 = check.shaped(pixels2, "pixels2", (2, len(X1), 2))
    cameras = check.shaped(cameras, "cameras", (2, 3, 4))
    inliers = np.ones(len(X1), bool)
    if robust and len(X1) > MIN_POINTS:
        inliers = _lmeds_inliers(X1, X2, pixels2, cameras, outlier_fraction, confidence,
                                 max_subsamples, seed)
    H = _collineation_dlt(X1[inliers], X2[inliers])
    H = refine_collineation(H, X1[inliers], cameras, pixels2[:, inliers])
    rms = math.sqrt(np.mean(np.sum(_image_residuals(H, X1[inliers], cameras,
                                                    pixels2[:, inliers])**2, axis=2)))
    return Collineation(H, inliers, rms)


class _CollineationModel:
    """H from 5 point pairs as a robust.Estimator: squared image error (seed 000
    eq. 4, px^2) at position 2."""

    sample_size = MIN_POINTS

    def __init__(self, X1, X2, pixels2, cameras):
        self.X1, self.X2, self.pixels2, self.cameras = X1, X2, pixels2, cameras

    def fit(self, sample: np.ndarray) -> list[np.ndarray]:
        return [_collineation_dlt(self.X1[sample], self.X2[sample])]

    def squared_errors(self, H: np.ndarray) -> np.ndarray:
        return _squared_image_error(H, self.X1, self.cameras, self.pixels2)


def _lmeds_inliers(X1, X2, pixels2, cameras, outlier_fraction, confidence, max_subsamples,
                   seed) -> np.ndarray:
    count = min(max_subsamples, robust.subsample_count(sample_size=MIN_POINTS,
                                                       outlier_fraction=outlier_fraction,
                                                       confidence=confidence))
    found = robust.search(_CollineationModel(X1, X2, pixels2, cameras),
                          robust.bucket_indices(pixels2[0], buckets=4), draws=count,
                          rng=np.random.default_rng(seed))
    inliers = np.zeros(len(X1), bool)
    if found.best is not None:
        inliers = robust.lmeds_inliers(found.best.squared, num_params=MIN_POINTS)
    if np.sum(inliers) < MIN_POINTS:
        raise InputError(f"only {int(np.sum(inliers))} of {len(X1)} matched points agree "
                         "with one collineation (need 5)", source="X1")
    return inliers


# ---------------------------------------------------- Proposition 1 --

class EigenStructure(NamedTuple):
    """Proposition 1 for a collineation H12 between two reconstructions.

    normalized   (4, 4) H12 / det(H12)^(1/4), sign making its real eigenvalues ~ +1
    eigenvalues  (4,) complex eigenvalues of `normalized`, the two nearest 1 first
    angle_rad    theta, the rotation angle of D12 (from e^{+-i theta})
    deviation    largest distance of an eigenvalue from the expected
                 {1, 1, e^{i theta}, e^{-i theta}} (0 for a conjugate of a displacement)
    """

    normalized: np.ndarray
    eigenvalues: np.ndarray
    angle_rad: float
    deviation: float


def eigen_structure(H12) -> EigenStructure:
    """Proposition 1 (seed 001 §4): eigenvalues of H12 / det^(1/4).  H12 (4, 4)."""
    H = check.shaped(H12, "H12", (4, 4))
    det = np.linalg.det(H)
    if not det > 0:
        raise InputError(f"det H12 = {det:.3g} <= 0: not conjugate to a displacement "
                         "(Proposition 1 needs det > 0)", source="H12")
    H = H / det**0.25
    if np.trace(H) < 0:          # H and -H are the same collineation
        H = -H
    values = np.linalg.eigvals(H)
    order = np.argsort(np.abs(values - 1.0))
    values = values[order]
    pair = values[2:]
    angle = float(np.mean(np.abs(np.angle(pair))))
    expected = np.array([1, 1, np.exp(1j * angle), np.exp(-1j * angle)])
    candidates = [np.abs(values - expected), np.abs(values - expected[[0, 1, 3, 2]])]
    deviation = float(min(np.max(c) for c in candidates))
    return EigenStructure(H, values, angle, deviation)


# ------------------------------------------------------------ §3 ------

def ql(A) -> tuple[np.ndarray, np.ndarray]:
    """QL decomposition A = Q L (Q orthogonal, L lower triangular, diag(L) > 0).

    A (n, n) invertible.  From the QR of the row- and column-reversed matrix.
    """
    A = np.asarray(A, dtype=float)
    J = np.eye(len(A))[::-1]
    Q, R = np.linalg.qr(J @ A @ J)
    Q, L = J @ Q @ J, J @ R @ J
    signs = np.sign(np.diag(L))
    signs[signs == 0] = 1.0
    return Q * signs, signs[:, None] * L


class DisplacementLower(NamedTuple):
    """H = scale * [R t; 0 1] L, L lower triangular, L[3,3] = 1, L[1,1], L[2,2] > 0.

    R (3, 3) rotation, t (3,), L (4, 4), scale float (= h44)
    """

    R: np.ndarray
    t: np.ndarray
    L: np.ndarray
    scale: float


def _by_ql(H: np.ndarray) -> DisplacementLower:
    """§3.1, eq. 2-4: t from the last column, A = top-left - t l^T, then QL of A."""
    h44 = H[3, 3]
    Hn = H / h44
    t, l = Hn[:3, 3], Hn[3, :3]
    Q, L3 = ql(Hn[:3, :3] - np.outer(t, l))
    if np.linalg.det(Q) < 0:         # a plane symmetry: move the sign to L's first element
        Q[:, 0] *= -1
        L3[0, :] *= -1
    L = np.eye(4)
    L[:3, :3], L[3, :3] = L3, l
    return DisplacementLower(Q, t, L, float(h44))


def _by_constraints(H: np.ndarray) -> DisplacementLower:
    """§3.2, eq. 5-8: the displacement D such that D^-1 H keeps the origin, the z
    axis, and puts the y axis into the yz plane with d > 0 (eq. 8; the sign of b is
    also fixed positive, and f = h42 is left as H gives it: a displacement does not
    change H's last row)."""
    h44 = H[3, 3]
    Hn = H / h44
    origin = Hn[:3, 3]                                   # image of the origin (eq. 5)
    z_dir = Hn[:3, 2] - origin * Hn[3, 2]                # eq. 6
    y_dir = Hn[:3, 1] - origin * Hn[3, 1]                # eq. 7
    r3 = z_dir / np.linalg.norm(z_dir)
    r2 = y_dir - (y_dir @ r3) * r3
    r2 /= np.linalg.norm(r2)
    R_inverse = np.array([np.cross(r2, r3), r2, r3])     # rows: D^-1's rotation
    D_inverse = poses.matrix_from_pose(R_inverse, -R_inverse @ origin)
    L = D_inverse @ Hn
    L[np.triu_indices(4, 1)] = 0.0                       # exact zeros of eq. 8
    return DisplacementLower(R_inverse.T, origin, L, float(h44))


#: The two representatives of SL(4)/E(3) of seed 001 §3.
DECOMPOSITIONS = {"ql": _by_ql, "constraints": _by_constraints}


def decompose_displacement_lower(H, *, method: str = "ql") -> DisplacementLower:
    """A collineation H (4, 4), h44 != 0, as scale * D L (seed 001 §3).

    method "ql" (§3.1) or "constraints" (§3.2); both give the same unique result.
    Returns DisplacementLower.
    """
    H = check.shaped(H, "H", (4, 4))
    if method not in DECOMPOSITIONS:
        raise InputError(f"unknown method {method!r}; known: {', '.join(DECOMPOSITIONS)}",
                         source="method")
    if abs(H[3, 3]) < 1e-12 * np.linalg.norm(H) or abs(np.linalg.det(H)) < 1e-300:
        raise InputError("needs h44 != 0 and det H != 0 (the projective origin must be a "
                         "finite point)", source="H")
    return DECOMPOSITIONS[method](H)


class CollineationDecomposition(NamedTuple):
    """Theorem 3: H12 / det^(1/4) = L^-1 [R t; 0 1] L (seed 001 eq. 17).

    L                  (4, 4) lower triangular, L[0,0] = 1, L[3,3] = 1
    R, t               (3, 3), (3,) the displacement D12 in L's Euclidean frame
    plane_at_infinity  (4,) (l, 1): the eigenvector of H12^T for eigenvalue 1 (eq. 11)
    """

    L: np.ndarray
    R: np.ndarray
    t: np.ndarray
    plane_at_infinity: np.ndarray


def plane_at_infinity(normalized: Sequence[np.ndarray]) -> np.ndarray:
    """(l, 1) (4,): the plane fixed by every normalized H_k^T, least squares (eq. 11).

    normalized: sequence of (4, 4) collineations with eigenvalue 1 (EigenStructure).
    """
    stacked = np.vstack([H.T - np.eye(4) for H in normalized])
    plane = np.linalg.svd(stacked)[2][-1]
    if abs(plane[3]) < 1e-9 * np.linalg.norm(plane):
        raise InputError("the plane at infinity passes through the projective origin: "
                         "choose another projective basis", source="H12")
    return plane / plane[3]


def decompose_collineation(H12, *, ratio: float = 1.0, plane=None) -> CollineationDecomposition:
    """Theorem 3 with Lemma 2 (seed 001 eq. 11-17) for one collineation H12 (4, 4).

    ratio   the free parameter of the solution manifold (the absolute conic): the
            relative scale of the rotation plane's basis against the axis in Lemma 2
            (any positive value gives an exact decomposition)
    plane   optional (4,) plane at infinity (l, 1) to use instead of H12's own
    Returns CollineationDecomposition.
    """
    structure = eigen_structure(H12)
    if structure.angle_rad < 1e-6:
        raise DegenerateMotionError("the displacement is a pure translation: its rotation "
                                    "angle is 0; add a rotation", source="H12")
    H = structure.normalized
    pi = plane_at_infinity([H]) if plane is None else np.asarray(plane, float) / plane[3]
    M = np.eye(4)
    M[3, :3] = pi[:3]
    G = M @ H @ np.linalg.inv(M)                          # eq. 11: [A b; 0 1]
    G /= G[3, 3]
    A, b = G[:3, :3], G[:3, 3]
    values, vectors = np.linalg.eig(A)
    complex_index = int(np.argmax(values.imag))
    distance = np.abs(values.imag) + np.abs(values - 1.0)
    axis_index = int(np.argmin(np.where(np.arange(3) == complex_index, np.inf, distance)))
    if not values[complex_index].imag > 1e-9:
        raise DegenerateMotionError("the affine part of the displacement has no complex "
                                    "eigenvalues: no rotation (or a wrong plane at infinity)",
                                    source="H12")
    axis = np.real(vectors[:, axis_index])
    plane_vector = vectors[:, complex_index] / np.linalg.norm(vectors[:, complex_index])
    c, s = values[complex_index].real, values[complex_index].imag
    norm = math.hypot(c, s)
    c, s = c / norm, s / norm
    # Lemma 2: A = P D P^-1, D quasi-diagonal; then P^-1 = Q' L (QL).
    P = np.column_stack([axis / np.linalg.norm(axis), ratio * plane_vector.real,
                         ratio * plane_vector.imag])
    D = np.array([[1.0, 0, 0], [0, c, s], [0, -s, c]])
    Q_prime, L3 = ql(np.linalg.inv(P))
    if not abs(L3[0, 0]) > 1e-12 * np.abs(L3).max():
        raise np.linalg.LinAlgError("Lemma 2's basis is singular at this ratio")
    R = Q_prime.T @ D @ Q_prime                           # eq. 14
    L3 = L3 / L3[0, 0]                                    # the scale of Euclidean space
    t = L3 @ b                                            # eq. 15
    L = np.eye(4)
    L[:3, :3], L[3, :3] = L3, pi[:3]
    return CollineationDecomposition(L, poses.nearest_rotation(R), t, pi)


# ------------------------------------------------------------ §5 -------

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
    checks: "UpgradeChecks"


class UpgradeChecks(NamedTuple):
    """Sanity checks of an upgraded rig (bounds: the module's _MAX_*/_MIN_* constants).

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


class _Pair(NamedTuple):
    """Successive positions k -> k+1: their common points."""

    X: np.ndarray          # (m, 4) projective points at position k
    pixels: np.ndarray     # (2, m, 2) their observed pixels at position k+1
    X2: np.ndarray         # (m, 4) the same points reconstructed at position k+1
    space: str = "image"   # key of SPACES: where §5 measures the transfer distance


def _image_transfer(H, pair, cameras) -> np.ndarray:
    """§5 in image space: H X_k projected by both cameras vs the pixels at k+1 (4 m,)."""
    return _image_residuals(H, pair.X, cameras, pair.pixels).ravel()


def _disparity_transfer(H, pair, cameras) -> np.ndarray:
    """§5 in disparity space (seed 001 §5, "the minimization is done in image and
    disparity space"): (x, y, d) of H X_k vs those of X_{k+1} (3 m,)."""
    return (disparity_coordinates(pair.X @ H.T) - disparity_coordinates(pair.X2)).ravel()


class _Space(NamedTuple):
    """A reconstruction space: its reconstruction of one position's matches, its
    §5 transfer residuals and how many residuals / distances each point gives."""

    reconstruct: object         # (x0, x1, cameras) -> ProjectiveReconstruction
    transfer: object            # (H, _Pair, cameras) -> residuals
    residuals_per_point: int
    distances_per_point: int    # the unit of rms_px: point-camera (2) or point (1)


#: Where the positions are reconstructed and §5 measures: "image" (any weakly
#: calibrated pair, the cameras of fundamental.projective_cameras) or "disparity"
#: (a rectified pair, (x, y, d, 1) - origin with projective.disparity_cameras).
SPACES: dict[str, _Space] = {
    "image": _Space(lambda x0, x1, cameras: projective_reconstruction(x0, x1, *cameras),
                    _image_transfer, 4, 2),
    "disparity": _Space(lambda x0, x1, cameras: disparity_reconstruction(
        x0, x1, origin=disparity_origin(cameras)), _disparity_transfer, 3, 1),
}


def _lower_from_params(params: np.ndarray, sign: float) -> np.ndarray:
    L = np.eye(4)
    L[0, 0] = sign
    L[1, 0], L[1, 1] = params[0], params[1]
    L[2, 0], L[2, 1], L[2, 2] = params[2], params[3], params[4]
    L[3, 0], L[3, 1], L[3, 2] = params[5], params[6], params[7]
    return L


def _params_from_lower(L: np.ndarray) -> np.ndarray:
    return np.array([L[1, 0], L[1, 1], L[2, 0], L[2, 1], L[2, 2], L[3, 0], L[3, 1], L[3, 2]])


def _displacement(params: np.ndarray) -> np.ndarray:
    return poses.matrix_from_pose(poses.matrix_from_rotvec(params[:3]), params[3:])


def _intrinsics(cameras: np.ndarray, L: np.ndarray) -> np.ndarray:
    """K (2, 3, 3) of the Euclidean cameras P_c L^-1."""
    L_inverse = np.linalg.inv(L)
    Ks = []
    for P in cameras:
        upper = scipy.linalg.rq((P @ L_inverse)[:, :3])[0]
        upper = upper * np.sign(np.diag(upper))
        Ks.append(upper / upper[2, 2])
    return np.stack(Ks)


def _skews(cameras: np.ndarray, L: np.ndarray) -> np.ndarray:
    """Skew of each Euclidean camera relative to its vertical focal length (2,)."""
    K = _intrinsics(cameras, L)
    return K[:, 0, 1] / K[:, 1, 1]


def _residuals(params, sign, pairs, cameras, skew_weight) -> np.ndarray:
    L = _lower_from_params(params[:NUM_L_PARAMS], sign)
    L_inverse = np.linalg.inv(L)
    blocks = []
    for k, pair in enumerate(pairs):
        start = NUM_L_PARAMS + NUM_D_PARAMS * k
        H = L_inverse @ _displacement(params[start:start + NUM_D_PARAMS]) @ L
        blocks.append(SPACES[pair.space].transfer(H, pair, cameras))
    if skew_weight > 0:
        blocks.append(skew_weight * _skews(cameras, L))
    return np.concatenate(blocks)


def _sparsity(pairs: Sequence[_Pair], with_skew: bool) -> scipy.sparse.csr_matrix:
    """Each pair's residuals depend on L and its own displacement only (§5)."""
    rows = sum(SPACES[p.space].residuals_per_point * len(p.X) for p in pairs) + (
        2 if with_skew else 0)
    structure = scipy.sparse.lil_matrix((rows, NUM_L_PARAMS + NUM_D_PARAMS * len(pairs)),
                                        dtype=int)
    row = 0
    for k, pair in enumerate(pairs):
        count = SPACES[pair.space].residuals_per_point * len(pair.X)
        start = NUM_L_PARAMS + NUM_D_PARAMS * k
        structure[row:row + count, :NUM_L_PARAMS] = 1
        structure[row:row + count, start:start + NUM_D_PARAMS] = 1
        row += count
    if with_skew:
        structure[row:, :NUM_L_PARAMS] = 1
    return structure.tocsr()


def _column_groups(structure: scipy.sparse.csr_matrix) -> list[np.ndarray]:
    """Columns that share no row, greedily: perturbed together in finite differences."""
    columns = structure.tocsc()
    groups: list[tuple[list[int], np.ndarray]] = []
    for column in range(columns.shape[1]):
        rows = columns.indices[columns.indptr[column]:columns.indptr[column + 1]]
        for members, used in groups:
            if not used[rows].any():
                members.append(column)
                used[rows] = True
                break
        else:
            used = np.zeros(columns.shape[0], bool)
            used[rows] = True
            groups.append(([column], used))
    return [np.array(members) for members, _ in groups]


def _least_squares(function, start: np.ndarray, structure: scipy.sparse.csr_matrix, *,
                   max_evaluations: int):
    """scipy's trust-region least squares with a dense Jacobian by grouped central
    differences over the known sparsity (few groups: L, displacements, point axes)."""
    groups = _column_groups(structure)
    mask = structure.toarray().astype(bool)

    def jacobian(x):
        J = np.zeros(mask.shape)
        for members in groups:
            step = 1e-6 * np.maximum(np.abs(x[members]), 1.0)
            delta = np.zeros_like(x)
            delta[members] = step
            difference = function(x + delta) - function(x - delta)
            for column, h in zip(members, step):
                rows = mask[:, column]
                J[rows, column] = difference[rows] / (2 * h)
        return J

    return scipy.optimize.least_squares(function, start, jac=jacobian, method="trf",
                                        x_scale="jac", tr_solver="exact",
                                        max_nfev=max_evaluations)


def _unobserved(jacobian, *, constraint_rows: int = 0) -> float:
    """How well the image residuals determine the unknowns: the smallest relative
    singular value of the column-normalized image Jacobian, or, when the last
    `constraint_rows` rows (zero skew) fix its weakest direction, 1.

    jacobian (rows, unknowns), dense or sparse.
    """
    J = jacobian.toarray() if scipy.sparse.issparse(jacobian) else np.array(jacobian)
    image, constraint = J[:len(J) - constraint_rows], J[len(J) - constraint_rows:]
    norms = np.maximum(np.linalg.norm(image, axis=0), 1e-300)
    _, s, Vt = np.linalg.svd(image / norms, full_matrices=False)
    ratio = float(s[-1] / s[0])
    if ratio < _UNOBSERVED and constraint_rows:
        weakest = Vt[-1] / norms                    # back to the unknowns' units
        fixed = np.linalg.norm(constraint @ weakest) / (
            np.linalg.norm(constraint) * np.linalg.norm(weakest))
        return 1.0 if fixed > _CONSTRAINT_FIXES else ratio
    return ratio


def _zero_skew_ratio(H: np.ndarray, cameras: np.ndarray, plane: np.ndarray) -> float:
    """The free parameter of Theorem 3 at which both cameras have zero skew (§4)."""
    def cost(log_ratio):
        try:
            L = decompose_collineation(H, ratio=math.exp(log_ratio), plane=plane).L
        except np.linalg.LinAlgError:
            return math.inf
        if not np.all(np.isfinite(L)):
            return math.inf          # an extreme ratio: P of Lemma 2 numerically singular
        return float(np.sum(_skews(cameras, L)**2))
    grid = np.linspace(-9, 9, 73)
    values = [cost(g) for g in grid]
    best = int(np.argmin(values))
    low, high = grid[max(best - 1, 0)], grid[min(best + 1, len(grid) - 1)]
    return math.exp(scipy.optimize.minimize_scalar(cost, bounds=(low, high),
                                                   method="bounded").x)


def _handed(L: np.ndarray, displacements: list[np.ndarray], cameras: np.ndarray,
            X: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """L (and the displacements) of the handedness that puts the points in front of
    camera 0 (§3.1: the sign of L's first element is free)."""
    K, R, t = decompose_projection(cameras[0] @ np.linalg.inv(L))
    Xe = X @ L.T
    depth = (Xe[:, :3] / Xe[:, 3:]) @ R[2] + t[2]
    if np.median(depth) > 0:
        return L, displacements
    S = np.diag([-1.0, 1, 1, 1])
    return S @ L, [S @ D @ S for D in displacements]


def _rigid_part(H: np.ndarray, L: np.ndarray) -> np.ndarray:
    """The displacement nearest to L H L^-1 (H normalized by Proposition 1)."""
    M = L @ H @ np.linalg.inv(L)
    M /= M[3, 3]
    return poses.matrix_from_pose(poses.nearest_rotation(M[:3, :3]), M[:3, 3])


def _pairs(reconstructions, stereo: Sequence[StereoMatches]):
    pairs, common_ids = [], []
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
        common_ids.append(common)
    return pairs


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
    pairs = [_Pair(X1[c.inliers], pixels[:, c.inliers], X2[c.inliers], space)
             for (X1, X2, pixels), c in zip(data, collineations)]
    solutions = _ranked_solutions(_starts(structures, cameras, pairs, min_rotation_deg),
                                  pairs, cameras, use_skew)
    solution = solutions[0]
    if bundle:
        solution = _best_bundle(solutions[:_BUNDLED_STARTS], stereo, reconstructions,
                                cameras, use_skew)
    else:
        _check_observed(_unobserved(solution.jacobian, constraint_rows=2 if use_skew else 0),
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


class _Start(NamedTuple):
    """A start of §5's least squares: L (4, 4), the displacements D_{k,k+1} (4, 4)
    in L's frame, its median transfer distance (px) and how it was made."""

    L: np.ndarray
    displacements: list[np.ndarray]
    transfer_px: float
    origin: str


def _candidate_lowers(structures, cameras, min_rotation_deg):
    """(origin, L (4, 4)) candidates for L.

    Theorem 3 on each rotating displacement, with its own plane at infinity and with
    the plane shared by all (eq. 11, least squares), its free parameter at zero skew;
    and, with two or more rotating displacements, the absolute conic fixed by all of
    them at once (`absolute_conic_lower`) on each plane.  The plane of one noisy
    collineation is badly conditioned (its eigenvalue 1 is double), so no single
    candidate is reliable at 0.5 px: seed 10 of bench_weak starts 6x above the true
    transfer cost from the most rotated displacement alone."""
    rotating = [s.normalized for s in structures if np.degrees(s.angle_rad) >= min_rotation_deg]
    planes = [(f"own plane of displacement {k}", [H]) for k, H in enumerate(rotating)]
    if len(rotating) > 1:
        planes.append(("shared plane", rotating))
    for plane_name, planes_from in planes:
        try:
            plane = plane_at_infinity(planes_from)
        except InputError:
            continue
        for k, H in enumerate(rotating):
            if len(planes_from) == 1 and planes_from[0] is not H:
                continue
            yield f"Theorem 3 on displacement {k}, {plane_name}", lambda H=H, plane=plane: (
                decompose_collineation(H, ratio=_zero_skew_ratio(H, cameras, plane),
                                       plane=plane).L)
        if len(rotating) > 1:
            yield f"absolute conic, {plane_name}", lambda plane=plane: absolute_conic_lower(
                rotating, plane)


def _starts(structures, cameras, pairs, min_rotation_deg) -> list[_Start]:
    """Every candidate L with its displacements by absolute orientation of the
    Euclidean points (calib.absolute_orientation) and the handedness that puts the
    points in front of camera 0; sorted by transfer distance."""
    starts = []
    for origin, make in _candidate_lowers(structures, cameras, min_rotation_deg):
        try:
            L = make()
        except (DegenerateMotionError, np.linalg.LinAlgError):
            continue
        if L is None or not np.all(np.isfinite(L)):
            continue
        displacements = [_aligned_displacement(L, pair.X, pair.X2) for pair in pairs]
        L, displacements = _handed(L, displacements, cameras, pairs[0].X)
        cost = _transfer_cost(L, displacements, pairs, cameras)
        if np.isfinite(cost):
            starts.append(_Start(L, displacements, cost, origin))
    if not starts:
        raise DegenerateMotionError("no displacement could be decomposed (Theorem 3): "
                                    "add a position rotated about another axis",
                                    source="stereo")
    return sorted(starts, key=lambda start: start.transfer_px)


def absolute_conic_lower(normalized: Sequence[np.ndarray], plane) -> np.ndarray | None:
    """L (4, 4) from the absolute conic shared by several displacements, linearly.

    normalized  (4, 4) collineations H_k (Proposition 1 scale), >= 2 rotating about
                non-parallel axes
    plane       (4,) plane at infinity (l, 1)
    With M = [I 0; l^T 1], M H_k M^-1 = [A_k b_k; 0 1] and A_k = C^-1 R_k C, so
    A_k W A_k^T = W for W = C^-1 C^-T (the dual of the absolute conic's image in
    the projective frame; seed 001 §4: Theorem 3's free parameter is this conic).
    One rotation leaves a pencil of W; two non-parallel ones fix it (up to scale).
    C is then the lower-triangular factor with W^-1 = C^T C (L's top-left block,
    the form of eq. 9).  Returns None when W is not positive definite (noise, or a
    wrong plane) or is not fixed (parallel axes).
    """
    plane = np.asarray(plane, float) / plane[3]
    M = np.eye(4)
    M[3, :3] = plane[:3]
    upper = [(a, b) for a in range(3) for b in range(a, 3)]
    basis = []
    for a, b in upper:
        E = np.zeros((3, 3))
        E[a, b] = E[b, a] = 1.0
        basis.append(E)
    rows = []
    for H in normalized:
        G = M @ H @ np.linalg.inv(M)
        A = G[:3, :3] / G[3, 3]
        A = A / np.cbrt(np.linalg.det(A))
        # Each symmetric basis element's image under W -> A W A^T - W, upper part.
        rows.append(np.stack([(A @ E @ A.T - E)[tuple(zip(*upper))] for E in basis], axis=1))
    _, s, Vt = np.linalg.svd(np.vstack(rows))
    if s[-2] < 1e-6 * s[0]:
        return None
    W = sum(w * E for w, E in zip(Vt[-1], basis))
    W = W * np.sign(np.trace(W))
    if np.linalg.eigvalsh(W).min() <= 0:
        return None
    # W^-1 = C^T C with C lower triangular: the Cholesky of the reversed matrix.
    J = np.eye(3)[::-1]
    C = (J @ np.linalg.cholesky(J @ np.linalg.inv(W) @ J) @ J).T
    L = np.eye(4)
    L[:3, :3], L[3, :3] = C / C[0, 0], plane[:3]
    return L


def _transferred_targets(pairs):
    return [pair.X2 for pair in pairs]


def _aligned_displacement(L: np.ndarray, X1: np.ndarray, X2: np.ndarray) -> np.ndarray:
    """Rigid D with L X2 ~ D L X1 (Umeyama, no scale) for projective points (m, 4)."""
    from rigcal.calib.absolute_orientation import absolute_orientation
    Y1, Y2 = X1 @ L.T, X2 @ L.T
    fit = absolute_orientation(Y2[:, :3] / Y2[:, 3:], Y1[:, :3] / Y1[:, 3:])
    return poses.matrix_from_pose(fit.R_a_from_b, fit.t_a_from_b)


def _transfer_cost(L, displacements, pairs, cameras) -> float:
    sign = float(np.sign(L[0, 0]))
    L = L / abs(L[0, 0])
    params = np.concatenate([_params_from_lower(L)] + [
        np.concatenate([poses.rotvec_from_matrix(D[:3, :3]), D[:3, 3]]) for D in displacements])
    residuals = _residuals(params, sign, pairs, cameras, 0.0)
    return float(np.median(np.where(np.isfinite(residuals), np.abs(residuals), np.inf)))


class _Solution(NamedTuple):
    L: np.ndarray
    displacements: list[np.ndarray]     # D_{k,k+1}, L's Euclidean frame
    rms_px: float
    jacobian: object
    points: dict | None = None          # id -> (3,) at position 0, L's frame (bundle)
    residual_ratio: float = math.nan    # see UpgradeChecks (bundle only)


def _solve(L, displacements, pairs, cameras, use_skew) -> _Solution:
    """§5: least squares over L (8) and the displacements (6 each), image distance."""
    sign = float(np.sign(L[0, 0]))
    L = L / abs(L[0, 0])
    start = np.concatenate([_params_from_lower(L)] + [
        np.concatenate([poses.rotvec_from_matrix(D[:3, :3]), D[:3, 3]])
        for D in displacements])
    # Skew residual in pixels per unit focal: weight so that 1e-3 skew costs ~1 px.
    skew_weight = 1e3 if use_skew else 0.0
    solution = _least_squares(
        lambda p: _residuals(p, sign, pairs, cameras, skew_weight), start,
        _sparsity(pairs, use_skew), max_evaluations=_INITIAL_EVALUATIONS)
    params = solution.x
    transfer = _residuals(params, sign, pairs, cameras, 0.0)
    L = _lower_from_params(params[:NUM_L_PARAMS], sign)
    displacements = [_displacement(params[NUM_L_PARAMS + NUM_D_PARAMS * k:
                                          NUM_L_PARAMS + NUM_D_PARAMS * (k + 1)])
                     for k in range(len(pairs))]
    distances = sum(SPACES[p.space].distances_per_point * len(p.X) for p in pairs)
    rms = math.sqrt(np.sum(transfer**2) / distances)
    return _Solution(L, displacements, rms, solution.jac)


def _best_bundle(solutions: Sequence[_Solution], stereo, reconstructions, cameras,
                 use_skew) -> _Solution:
    """The bundle from each of the best §5 solutions; the least image distance wins
    (bench_weak seed 43: the best §5 solution's bundle stopped in a local minimum,
    focal lengths 12 % off at 0.67 px, the second's reached the right rig).  The
    first's observability check decides degeneracy."""
    bundled = [_bundle(solutions[0], stereo, reconstructions, cameras, use_skew)]
    for solution in solutions[1:]:
        try:
            bundled.append(_bundle(solution, stereo, reconstructions, cameras, use_skew))
        except DegenerateMotionError:
            continue
    return min(bundled, key=lambda solution: solution.rms_px)


def _ranked_solutions(starts: Sequence[_Start], pairs, cameras, use_skew) -> list[_Solution]:
    """§5 from the `_SOLVED_STARTS` starts of least transfer distance, ranked: the
    plausible ones first, then by §5 image distance (a single start converged to a
    wrong rig on about 1 seed in 6 at 0.5 px, see bench_weak.failure_rate)."""
    solutions = [_solve(start.L, start.displacements, pairs, cameras, use_skew)
                 for start in starts[:_SOLVED_STARTS]]
    extent = _pixel_extent([pair.pixels.reshape(-1, 2) for pair in pairs])

    def implausibility(solution):
        K = _intrinsics(cameras, solution.L)
        failures = _intrinsic_failures(K, extent, use_skew)
        front = _front_fraction_projective(cameras, solution.L, pairs)
        return len(failures) + (front < _MIN_FRONT_FRACTION)
    # A plausible rig first (a wrong branch of a degenerate family may have a lower
    # §5 cost, the bundle's observability check then sees the family), then §5 cost.
    return sorted(solutions, key=lambda solution: (implausibility(solution), solution.rms_px))


def _pixel_extent(pixels: Sequence[np.ndarray]) -> float:
    """Largest extent (px) of the observed pixels, sequence of (m, 2)."""
    stacked = np.vstack(pixels)
    return float(np.max(np.ptp(stacked, axis=0))) if len(stacked) else 1.0


def _front_fraction_projective(cameras, L, pairs) -> float:
    """Fraction of the pairs' points (both positions) in front of both Euclidean
    cameras P_c L^-1 (each scaled so that det of its 3x3 block > 0)."""
    L_inverse = np.linalg.inv(L)
    euclidean = [P @ L_inverse for P in cameras]
    euclidean = [P * np.sign(np.linalg.det(P[:, :3])) for P in euclidean]
    X = np.vstack([np.vstack([pair.X, pair.X2]) for pair in pairs]) @ L.T
    X = X * np.sign(X[:, 3:])
    depths = np.stack([X @ P[2] for P in euclidean])
    return float(np.mean(np.all(depths > 0, axis=0)))


def _check_observed(unobserved: float, use_skew: bool) -> None:
    """Refuses an image distance flat along a direction (the absolute conic), unless
    the zero-skew constraint was asked for to fix it."""
    if unobserved >= _UNOBSERVED or use_skew:
        return
    # The image distance is flat along one direction: the absolute conic is free.
    hint = ("" if use_skew else ", or assume zero skew (zero_skew=True, --zero-skew)")
    raise DegenerateMotionError(
        "all rotations of the rig are about parallel axes: the absolute conic (one "
        "parameter, Theorem 3) is undetermined; add a position rotated about a "
        f"non-parallel axis{hint}", source="stereo")


def _result(solution, stereo, reconstructions, cameras, angles, use_skew, length):
    L = solution.L
    K0, R0, t0 = decompose_projection(cameras[0] @ np.linalg.inv(L))
    cam0_from_e = poses.matrix_from_pose(R0, t0)
    e_from_cam0 = np.linalg.inv(cam0_from_e)
    displacements = np.stack([cam0_from_e @ D @ e_from_cam0 for D in solution.displacements])
    if solution.points is None:
        ids, points = _points_at_first_position(stereo, reconstructions, L, cam0_from_e,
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
    checks = _sanity(K, euclidean, displacements, ids, points, stereo,
                     solution.residual_ratio, use_skew)
    return EuclideanUpgrade(L, K, poses.Pose(R1, t1), displacements, ids, points,
                            scale_kind, solution.rms_px, angles, use_skew, euclidean, checks)


def _front_fraction(euclidean, displacements, ids, points, stereo) -> float:
    """Fraction of the observed (position, point) pairs in front of both cameras."""
    lookup = {int(i): k for k, i in enumerate(ids)}
    motion, front, total = np.eye(4), 0, 0
    for k, s in enumerate(stereo):
        if k > 0:
            motion = displacements[k - 1] @ motion
        X = points[[lookup[int(i)] for i in s.point]] @ motion[:3, :3].T + motion[:3, 3]
        depths = np.stack([X @ P[2, :3] + P[2, 3] for P in euclidean])
        front += int(np.sum(np.all(depths > 0, axis=0)))
        total += len(X)
    return front / max(total, 1)


def _sanity(K, euclidean, displacements, ids, points, stereo, residual_ratio,
            use_skew) -> UpgradeChecks:
    """UpgradeChecks of a result (K (2, 3, 3), euclidean (2, 3, 4) cameras)."""
    extent = _pixel_extent([np.vstack([s.x0, s.x1]) for s in stereo])
    skew = np.abs(K[:, 0, 1] / K[:, 1, 1])
    aspect = K[:, 1, 1] / K[:, 0, 0]
    focal = np.minimum(K[:, 0, 0], K[:, 1, 1]) / max(extent, 1e-9)
    front = _front_fraction(euclidean, displacements, ids, points, stereo)
    failures = []
    if residual_ratio > _MAX_RESIDUAL_RATIO:
        failures.append(f"image residuals {residual_ratio:.2f}x the noise of the projective "
                        f"reconstructions (> {_MAX_RESIDUAL_RATIO})")
    if front < _MIN_FRONT_FRACTION:
        failures.append(f"only {100 * front:.0f} % of the points in front of both cameras")
    failures += _intrinsic_failures(K, extent, use_skew)
    return UpgradeChecks(float(residual_ratio), front, skew, aspect, focal, tuple(failures))


def _intrinsic_failures(K: np.ndarray, extent: float, use_skew: bool) -> list[str]:
    """Messages for implausible intrinsics K (2, 3, 3); extent: the pixels' (px)."""
    skew = np.abs(K[:, 0, 1] / K[:, 1, 1])
    aspect = K[:, 1, 1] / K[:, 0, 0]
    focal = np.minimum(K[:, 0, 0], K[:, 1, 1]) / max(extent, 1e-9)
    failures = []
    if not use_skew and np.max(skew) > _MAX_SKEW:
        failures.append(f"skew/fy {np.max(skew):.3f} > {_MAX_SKEW}")
    if np.any(aspect > _MAX_ASPECT) or np.any(aspect < 1 / _MAX_ASPECT):
        failures.append(f"aspect fy/fx {', '.join(f'{a:.3g}' for a in aspect)} beyond "
                        f"1/{_MAX_ASPECT:g}..{_MAX_ASPECT:g}")
    if np.any(focal < _MIN_FOCAL_FRACTION):
        failures.append(f"focal length {np.min(focal) * extent:.3g} px, under "
                        f"{_MIN_FOCAL_FRACTION:g} of the pixels' extent")
    return failures


def _points_at_first_position(stereo, reconstructions, L, cam0_from_e, displacements):
    """Every point, from the first position that sees it, carried back to position 0."""
    to_first = np.eye(4)
    seen: dict[int, np.ndarray] = {}
    for k, (s, r) in enumerate(zip(stereo, reconstructions)):
        if k > 0:
            to_first = to_first @ np.linalg.inv(displacements[k - 1])
        X = (r.points @ L.T) @ cam0_from_e.T @ to_first.T
        for point_id, x in zip(s.point, X):
            seen.setdefault(int(point_id), x[:3] / x[3])
    ids = np.array(sorted(seen), dtype=int)
    return ids, np.array([seen[i] for i in ids]).reshape(-1, 3)


def _length_factor(ids: np.ndarray, points: np.ndarray, length) -> float:
    p, q, metres = length
    lookup = {int(i): k for k, i in enumerate(ids)}
    for point_id in (p, q):
        if int(point_id) not in lookup:
            raise InputError(f"point {point_id} is not reconstructed", source="length")
    if not metres > 0 or int(p) == int(q):
        raise InputError("needs two different points and a positive length", source="length")
    distance = np.linalg.norm(points[lookup[int(p)]] - points[lookup[int(q)]])
    return float(metres) / distance


# ------------------------------------------------- maximum likelihood --

class _Observations(NamedTuple):
    """Every stereo observation: position (m,), point index (m,), pixels (2, m, 2)."""

    position: np.ndarray
    point: np.ndarray
    pixels: np.ndarray


def _observations(stereo, ids: np.ndarray) -> _Observations:
    index = {int(i): k for k, i in enumerate(ids)}
    positions, points, pixels = [], [], []
    for k, s in enumerate(stereo):
        positions.append(np.full(len(s.point), k))
        points.append(np.array([index[int(i)] for i in s.point], dtype=int))
        pixels.append(np.stack([s.x0, s.x1]))
    return _Observations(np.concatenate(positions), np.concatenate(points),
                         np.concatenate(pixels, axis=1))


def _bundle_unpack(params, sign, n, M):
    L = _lower_from_params(params[:NUM_L_PARAMS], sign)
    motions = [np.eye(4)] + [
        _displacement(params[NUM_L_PARAMS + NUM_D_PARAMS * k:
                             NUM_L_PARAMS + NUM_D_PARAMS * (k + 1)]) for k in range(n - 1)]
    points = params[NUM_L_PARAMS + NUM_D_PARAMS * (n - 1):].reshape(M, 3)
    return L, motions, points


def _bundle_residuals(params, sign, n, M, observations, cameras, skew_weight):
    L, motions, points = _bundle_unpack(params, sign, n, M)
    L_inverse = np.linalg.inv(L)
    # Projective cameras of each position acting on Euclidean points at position 0:
    # P_c L^-1 D_0k (seed 001 eq. 1 read from the Euclidean side).
    per_position = np.stack([[P @ L_inverse @ D for P in cameras] for D in motions])
    X = np.hstack([points[observations.point], np.ones((len(observations.point), 1))])
    P = per_position[observations.position]                    # (m, 2, 3, 4)
    h = np.einsum("mcij,mj->cmi", P, X)
    residuals = (h[..., :2] / h[..., 2:] - observations.pixels).ravel()
    if skew_weight > 0:
        residuals = np.concatenate([residuals, skew_weight * _skews(cameras, L)])
    return residuals


def _bundle_sparsity(n, M, observations, with_skew) -> scipy.sparse.csr_matrix:
    m = len(observations.point)
    columns = NUM_L_PARAMS + NUM_D_PARAMS * (n - 1) + 3 * M
    structure = scipy.sparse.lil_matrix((4 * m + (2 if with_skew else 0), columns), dtype=int)
    for camera in range(2):
        for coordinate in range(2):
            rows = (camera * m + np.arange(m)) * 2 + coordinate
            structure[rows, :NUM_L_PARAMS] = 1
            for k in range(1, n):
                at_k = rows[observations.position == k]
                start = NUM_L_PARAMS + NUM_D_PARAMS * (k - 1)
                structure[at_k, start:start + NUM_D_PARAMS] = 1
            point_start = NUM_L_PARAMS + NUM_D_PARAMS * (n - 1) + 3 * observations.point
            for axis in range(3):
                structure[rows, point_start + axis] = 1
    if with_skew:
        structure[4 * m:, :NUM_L_PARAMS] = 1
    return structure.tocsr()


def _bundle(solution: _Solution, stereo, reconstructions, cameras, use_skew) -> _Solution:
    """Maximum likelihood over L, D_0k and the points (see upgrade's `bundle`)."""
    n = len(stereo)
    sign = float(np.sign(solution.L[0, 0]))
    L = solution.L
    ids, first = _points_at_first_position(stereo, reconstructions, L, np.eye(4),
                                           np.stack(solution.displacements))
    motions = [np.eye(4)]
    for D in solution.displacements:
        motions.append(D @ motions[-1])
    start = np.concatenate([_params_from_lower(L)] + [
        np.concatenate([poses.rotvec_from_matrix(D[:3, :3]), D[:3, 3]])
        for D in motions[1:]] + [first.ravel()])
    observations = _observations(stereo, ids)
    skew_weight = 1e3 if use_skew else 0.0
    result = _least_squares(
        lambda p: _bundle_residuals(p, sign, n, len(ids), observations, cameras, skew_weight),
        start, _bundle_sparsity(n, len(ids), observations, use_skew),
        max_evaluations=_BUNDLE_EVALUATIONS)
    _check_observed(_unobserved(result.jac, constraint_rows=2 if use_skew else 0), use_skew)
    L, motions, points = _bundle_unpack(result.x, sign, n, len(ids))
    image = _bundle_residuals(result.x, sign, n, len(ids), observations, cameras, 0.0)
    successive = [motions[k + 1] @ np.linalg.inv(motions[k]) for k in range(n - 1)]
    rms = math.sqrt(np.mean(image.reshape(-1, 2)**2) * 2)
    ratio = _residual_ratio(image, reconstructions, len(ids), n)
    return _Solution(L, successive, rms, result.jac, dict(zip(ids.tolist(), points)), ratio)


def _residual_ratio(image: np.ndarray, reconstructions, num_points: int, n: int) -> float:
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
