"""Weak calibration of a stereo rig: the fundamental matrix, robustly, with its
uncertainty, and the projective camera pair it defines.

Convention: x1^T F x0 = 0 for a match (x0 in camera 0, x1 in camera 1), pixels
with (0, 0) the centre of the top-left pixel.

Pipeline (Devernay & Faugeras 1995 §2 rely on it through their ref. [1],
Deriche-Zhang-Luong-Faugeras 1994; Faugeras et al. 1995 §2.2-2.4.1, seed 000):

1. `eight_point`: Hartley-normalized linear estimate, rank 2 forced by SVD.
2. `robust_fundamental`: recon.robust's search over subsamples of 8 matches
   drawn from different image buckets (seed 000 §2.4.1, "bucketing"), the number
   of subsamples from seed 000 eq. 6, scored by least median of squares (eq. 5)
   or by a RANSAC inlier count; outliers are then rejected.
3. `refine_fundamental`: non-linear least squares on the inliers over a minimal
   rank-2 parameterization F = U diag(1, s, 0) V^T (U, V rotations updated by
   angle-axis increments: 3 + 3 + 1 = 7 parameters, no singularity), minimizing
   the Sampson or the symmetric epipolar distance, with the covariance of the 7
   parameters and of F (seed 000 §2.3: "parameterize with the minimum number of
   parameters, namely 7, and compute the covariance").
4. `projective_cameras`: the projective camera pair of F expressed in a chosen
   projective basis (seed 001 §2: five real or virtual point matches; seed 000
   eq. 3: the basis E1..E5).
"""
from __future__ import annotations

import math
from typing import Callable, NamedTuple

import numpy as np

from rigcal.calib import _validation as check
from rigcal.calib.linear import normalizing_transform
from rigcal.calib.poses import matrix_from_rotvec
from rigcal.errors import InputError
from rigcal.recon import least_squares, robust

#: The linear estimate needs 8 matches (F has 8 homogeneous unknowns).
MIN_MATCHES = 8
#: 7 degrees of freedom of a rank-2 F up to scale.
NUM_PARAMS = 7


class FundamentalEstimate(NamedTuple):
    """A fundamental matrix estimate, x1^T F x0 = 0.

    F                  (3, 3) rank 2, unit Frobenius norm, sign with F[argmax |F|] > 0
    inliers            (N,) bool, the matches used by the final estimate
    rms_px             RMS over inliers of the Sampson distance (px)
    sigma_px           estimated image noise per coordinate (px) from the residuals
    covariance         (9, 9) covariance of F.ravel() (rank 7: scale and rank fixed)
    params_covariance  (7, 7) covariance of the rank-2 parameters at F (see module doc)
    method             "linear" | "lmeds" | "ransac" (the robust step used)
    """

    F: np.ndarray
    inliers: np.ndarray
    rms_px: float
    sigma_px: float
    covariance: np.ndarray
    params_covariance: np.ndarray
    method: str


# ----------------------------------------------------------------- helpers --

def _homogeneous(points: np.ndarray) -> np.ndarray:
    """(..., N, 3) of points (..., N, 2)."""
    return np.concatenate([points, np.ones(points.shape[:-1] + (1,))], axis=-1)


def _normalized_sign(F: np.ndarray) -> np.ndarray:
    """F / |F| with the sign fixed by its largest entry (a unique representative);
    F (3, 3) or a stack (D, 3, 3)."""
    if F.ndim == 3:
        return np.array([_normalized_sign(one) for one in F]).reshape(F.shape)
    F = F / np.linalg.norm(F)
    return F * np.sign(F.flat[np.argmax(np.abs(F))])


def _matches(x0, x1, *, min_rows: int = MIN_MATCHES) -> tuple[np.ndarray, np.ndarray]:
    x0 = check.rows(x0, "x0", 2, min_rows=min_rows)
    x1 = check.rows(x1, "x1", 2, min_rows=min_rows)
    check.same_count(x0, "x0", x1, "x1")
    reason = degeneracy(x0, x1, needed=min_rows)
    if reason is not None:
        raise InputError(reason, source="x0")
    return x0, x1


#: Points whose RMS distance from their centroid is below this (px) are one point.
_COINCIDENT_PX = 1e-6
#: Points whose spread across their principal direction is below this fraction of the
#: spread along it lie on one line.
_COLLINEAR_RATIO = 1e-6


def degeneracy(x0, x1, *, needed: int = MIN_MATCHES) -> str | None:
    """Why the matches x0, x1 (N, 2) (finite) cannot determine an epipolar geometry, or
    None: fewer than `needed` matches or distinct points in an image, or the points of
    one image all at one point or on one line (the 8-point system is then rank
    deficient: any F "fits")."""
    x0, x1 = np.asarray(x0, dtype=float), np.asarray(x1, dtype=float)
    if len(x0) < needed:
        return f"only {len(x0)} matches (need {needed})"
    for image, x in (("first", x0), ("second", x1)):
        distinct = len(np.unique(x, axis=0))
        if distinct < needed:
            return (f"only {distinct} distinct points in the {image} image "
                    f"(x{image == 'second':d}) of {len(x)} matches (need {needed})")
        spread = _spread(x)
        if spread[0] < _COINCIDENT_PX:
            return f"all points of the {image} image (x{image == 'second':d}) coincide"
        if spread[1] < _COLLINEAR_RATIO * spread[0]:
            return f"all points of the {image} image (x{image == 'second':d}) lie on one line"
    return None


def _spread(x: np.ndarray) -> np.ndarray:
    """RMS extent (..., 2) of points (..., n, 2) along their principal directions (px)."""
    return np.linalg.svd(x - x.mean(axis=-2, keepdims=True),
                         compute_uv=False) / math.sqrt(x.shape[-2])


def _degenerate_samples(x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
    """(D,) bool: degeneracy(...) is not None for each minimal sample x0, x1
    (D, MIN_MATCHES, 2), without its messages (robust_fundamental's batch)."""
    degenerate = np.zeros(len(x0), bool)
    for x in (x0, x1):
        repeated = np.all(x[:, :, None] == x[:, None, :], axis=-1).sum(axis=(1, 2)) > x.shape[1]
        spread = _spread(x)
        degenerate |= (repeated | (spread[:, 0] < _COINCIDENT_PX)
                       | (spread[:, 1] < _COLLINEAR_RATIO * spread[:, 0]))
    return degenerate


def epipoles(F) -> tuple[np.ndarray, np.ndarray]:
    """Homogeneous unit epipoles (e0 (3,), e1 (3,)): F e0 = 0, F^T e1 = 0."""
    F = check.shaped(F, "F", (3, 3))
    U, _, Vt = np.linalg.svd(F)
    return Vt[-1], U[:, -1]


def sampson_distance(F, x0, x1) -> np.ndarray:
    """First-order geometric distance of each match to the epipolar variety (px).

    F (3, 3) or a stack (M, 3, 3), x0 (N, 2), x1 (N, 2) -> (N,) or (M, N) signed:
    x1^T F x0 / |J| with J the gradient of the constraint w.r.t. the four
    coordinates (HZ eq. 11.9).
    """
    h0, h1 = _homogeneous(x0), _homogeneous(x1)
    F_x0, Ft_x1 = h0 @ np.swapaxes(F, -1, -2), h1 @ F
    algebraic = np.sum(h1 * F_x0, axis=-1)
    gradient = np.sqrt(F_x0[..., 0]**2 + F_x0[..., 1]**2 + Ft_x1[..., 0]**2 + Ft_x1[..., 1]**2)
    return algebraic / gradient


def symmetric_epipolar_distance(F, x0, x1) -> np.ndarray:
    """Distances of x1 to the line F x0 and of x0 to F^T x1, (N, 2) signed (px)."""
    h0, h1 = _homogeneous(x0), _homogeneous(x1)
    F_x0, Ft_x1 = h0 @ F.T, h1 @ F
    algebraic = np.sum(h1 * F_x0, axis=1)
    return np.column_stack([algebraic / np.hypot(F_x0[:, 0], F_x0[:, 1]),
                            algebraic / np.hypot(Ft_x1[:, 0], Ft_x1[:, 1])])


def _sampson_squared(F, x0, x1) -> np.ndarray:
    return sampson_distance(F, x0, x1)**2


#: The distances refine_fundamental can minimize: name -> residuals (N, k).
DISTANCES: dict[str, Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]] = {
    "sampson": lambda F, x0, x1: sampson_distance(F, x0, x1)[:, None],
    "symmetric": symmetric_epipolar_distance,
}


# --------------------------------------------------------------- 8-point --

def _hartley_normalizations(points: np.ndarray) -> np.ndarray:
    """calib.linear.normalizing_transform of each of a stack of point sets (D, n, 2)
    -> T (D, 3, 3): centroid to the origin, mean distance sqrt(2)."""
    centroid = points.mean(axis=1)
    mean_distance = np.linalg.norm(points - centroid[:, None], axis=2).mean(axis=1)
    if not np.all(np.isfinite(mean_distance) & (mean_distance > 0)):   # else T is singular
        raise InputError(f"the {points.shape[1]} points all coincide: no normalizing "
                         "transform", source="points")
    scale = math.sqrt(2) / mean_distance
    T = np.zeros((len(points), 3, 3))
    T[:, 0, 0] = T[:, 1, 1] = scale
    T[:, :2, 2] = -scale[:, None] * centroid
    T[:, 2, 2] = 1.0
    return T


def _eight_point_batch(x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
    """Hartley's normalized 8-point F (D, 3, 3) of each of D match sets x0, x1 (D, n, 2)."""
    T0, T1 = _hartley_normalizations(x0), _hartley_normalizations(x1)
    n0 = _homogeneous(x0) @ np.swapaxes(T0, 1, 2)
    n1 = _homogeneous(x1) @ np.swapaxes(T1, 1, 2)
    A = (n1[..., :, None] * n0[..., None, :]).reshape(len(x0), -1, 9)  # rows of x1^T F x0 = 0
    F = np.linalg.svd(A)[2][:, -1].reshape(-1, 3, 3)
    U, s, Vt = np.linalg.svd(F)
    s[:, 2] = 0.0                                           # nearest rank 2 (Frobenius)
    F = (U * s[:, None, :]) @ Vt
    return _normalized_sign(np.swapaxes(T1, 1, 2) @ F @ T0)


def _eight_point_unchecked(x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
    return _eight_point_batch(x0[None], x1[None])[0]


def eight_point(x0, x1) -> np.ndarray:
    """Hartley's normalized 8-point algorithm (HZ Alg. 11.1).

    x0, x1 (N, 2), N >= 8 matches -> F (3, 3) rank 2, unit norm.
    """
    x0, x1 = _matches(x0, x1)
    return _eight_point_unchecked(x0, x1)


# --------------------------------------------------------------- robust --

class _FundamentalModel:
    """F from 8 matches as a robust.BatchEstimator: squared Sampson distances (px^2)."""

    sample_size = MIN_MATCHES

    def __init__(self, x0: np.ndarray, x1: np.ndarray):
        self.x0, self.x1 = x0, x1

    def fit(self, sample: np.ndarray) -> list[np.ndarray]:
        return self.fit_batch(sample[None])[1]

    def squared_errors(self, F: np.ndarray) -> np.ndarray:
        return _sampson_squared(F, self.x0, self.x1)

    def fit_batch(self, samples: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        x0, x1 = self.x0[samples], self.x1[samples]
        # Repeated or collinear points: no F (and no normalization).
        valid = ~_degenerate_samples(x0, x1)
        return valid, (list(_eight_point_batch(x0[valid], x1[valid])) if valid.any() else [])

    def squared_errors_batch(self, models: list[np.ndarray]) -> np.ndarray:
        return _sampson_squared(np.array(models), self.x0, self.x1)


def robust_fundamental(x0, x1, *, method: str = "lmeds", threshold_px: float = 1.0,
                       outlier_fraction: float = 0.4, confidence: float = 0.99,
                       buckets: int = 8, max_subsamples: int = 5000,
                       distance: str = "sampson", seed: int = 0) -> FundamentalEstimate:
    """Robust F from matches with outliers, then refined on the inliers.

    x0, x1            (N, 2) matched pixels, N >= 8
    method            "lmeds" (seed 000 eq. 5) or "ransac" (threshold_px)
    threshold_px      RANSAC inlier distance (Sampson, px); unused by LMedS
    outlier_fraction  assumed outlier rate eps of seed 000 eq. 6 (0 <= eps < 1)
    confidence        P of seed 000 eq. 6, probability that one subsample is clean
    buckets           the image is cut into buckets x buckets cells for sampling
    max_subsamples    cap on the number m of eq. 6
    distance          the refinement's cost (DISTANCES)
    seed              the sampler's seed (results are reproducible)
    Returns FundamentalEstimate (method = `method`).
    """
    x0, x1 = _matches(x0, x1)
    if method not in robust.METHODS:
        raise InputError(f"unknown method {method!r}; known: {', '.join(robust.METHODS)}",
                         source="method")
    if not 0.0 <= outlier_fraction < 1.0:
        raise InputError(f"must be in [0, 1), got {outlier_fraction}", source="outlier_fraction")
    if not 0.0 < confidence < 1.0:
        raise InputError(f"must be in (0, 1), got {confidence}", source="confidence")
    if not threshold_px > 0:
        raise InputError(f"must be positive, got {threshold_px}", source="threshold_px")
    method_of = robust.METHODS[method]
    count = min(max_subsamples, robust.subsample_count(sample_size=MIN_MATCHES,
                                                       outlier_fraction=outlier_fraction,
                                                       confidence=confidence))
    found = robust.search(_FundamentalModel(x0, x1), robust.bucket_indices(x0, buckets=buckets),
                          draws=count, rng=np.random.default_rng(seed),
                          score=lambda squared: method_of.score(squared, threshold_px))
    if found.best is None:
        raise InputError(f"every one of {count} samples of {MIN_MATCHES} matches was "
                         "degenerate (repeated or collinear points)", source="x0")
    best_squared = found.best.squared
    inliers = method_of.inliers(best_squared, threshold_px, NUM_PARAMS)
    if np.sum(inliers) < MIN_MATCHES:
        raise InputError(f"only {int(np.sum(inliers))} of {len(x0)} matches agree with any "
                         f"epipolar geometry (need {MIN_MATCHES}): too many outliers",
                         source="x0")
    F = _eight_point_unchecked(x0[inliers], x1[inliers])
    # One more pass: the refined F may admit inliers the sampled one missed.
    refined = refine_fundamental(F, x0[inliers], x1[inliers], distance=distance)
    inliers = method_of.inliers(_sampson_squared(refined.F, x0, x1), threshold_px, NUM_PARAMS)
    if np.sum(inliers) < MIN_MATCHES:
        inliers = best_squared <= np.sort(best_squared)[MIN_MATCHES - 1]
    refined = refine_fundamental(refined.F, x0[inliers], x1[inliers], distance=distance)
    return refined._replace(inliers=inliers, method=method)


# -------------------------------------------------------- refinement --

class RankTwoParameterization(NamedTuple):
    """F = U diag(1, s, 0) V^T around (U0, V0): params (7,) = (du (3), dv (3), s)."""

    U0: np.ndarray
    V0: np.ndarray

    @staticmethod
    def at(F: np.ndarray) -> tuple["RankTwoParameterization", np.ndarray]:
        """The parameterization centred at F (3, 3) and F's parameters (7,)."""
        U, s, Vt = np.linalg.svd(F)
        U = U * np.sign(np.linalg.det(U))        # rotations: flip the null columns
        V = Vt.T * np.sign(np.linalg.det(Vt))
        return RankTwoParameterization(U, V), np.array([0, 0, 0, 0, 0, 0, s[1] / s[0]])

    def matrix(self, params: np.ndarray) -> np.ndarray:
        U = self.U0 @ matrix_from_rotvec(params[:3])
        V = self.V0 @ matrix_from_rotvec(params[3:6])
        return (U * [1.0, params[6], 0.0]) @ V.T


def _numeric_jacobian(function: Callable[[np.ndarray], np.ndarray], params: np.ndarray,
                      *, step: float = 1e-7) -> np.ndarray:
    """Central differences of function (M,) w.r.t. params (P,) -> (M, P)."""
    columns = []
    for k in range(len(params)):
        delta = np.zeros_like(params)
        delta[k] = step
        columns.append((function(params + delta) - function(params - delta)) / (2 * step))
    return np.column_stack(columns)


def refine_fundamental(F, x0, x1, *, distance: str = "sampson") -> FundamentalEstimate:
    """Levenberg-Marquardt over the 7 rank-2 parameters (module doc, step 3; Ceres,
    recon.least_squares.rank2_fundamental).

    F (3, 3) initial rank-2 estimate; x0, x1 (N, 2) inlier matches, N >= 8;
    distance "sampson" (one residual per match) or "symmetric" (two).

    The rank-2 parameterization acts on F in Hartley-normalized coordinates
    (F = T1^T F_n T0, HZ §4.4.4), the residuals stay in pixels.  In raw pixels the
    Jacobian's condition number reaches ~4e6 for a nearly parallel rig (epipoles
    ~1e4 px away): LM then stopped on its step tolerance along the flat valley of
    the epipole, a different point for each start, and the Monte Carlo spread of F
    was ~6x the predicted covariance (issue 10).

    The covariance assumes independent isotropic pixel noise: sigma^2 (J^T J)^-1 in
    the parameters, sigma^2 = sum r^2 / (N r - 7) (r residuals per match; the
    symmetric distance counts each error twice, so divided by r), propagated to
    F.ravel() through F(p) / |F(p)|, which removes the scale gauge (F's own
    direction carries no variance).  First order: valid while the spread is small
    against the curvature of F's manifold, i.e. while the epipoles are well
    determined (test_weak_fundamental::test_covariance_predicts_scatter).
    Returns FundamentalEstimate (inliers all True, method "linear").
    """
    x0, x1 = _matches(x0, x1)
    F = check.shaped(F, "F", (3, 3))
    if distance not in DISTANCES:
        raise InputError(f"unknown distance {distance!r}; known: {', '.join(DISTANCES)}",
                         source="distance")
    T0, T1 = normalizing_transform(x0), normalizing_transform(x1)
    F_n = np.linalg.solve(T1.T, F) @ np.linalg.inv(T0)
    parameterization, start = RankTwoParameterization.at(F_n / np.linalg.norm(F_n))

    def pixel_matrix(params):
        return T1.T @ parameterization.matrix(params) @ T0

    params, solved = least_squares.rank2_fundamental(
        start, parameterization.U0, parameterization.V0, T0, T1, x0, x1, distance=distance)
    F_opt = pixel_matrix(params)
    final = solved.residuals
    per_match = final.reshape(len(x0), -1)
    dof = max(final.size - NUM_PARAMS, 1)
    sigma = math.sqrt(np.sum(final**2) / dof / per_match.shape[1])
    J = solved.jacobian.toarray()
    params_covariance = sigma**2 * np.linalg.pinv(J.T @ J)
    F_out = _normalized_sign(F_opt)
    sign = np.sign(np.sum(F_out * F_opt))

    def normalized(p):
        F_p = pixel_matrix(p)
        return (sign * F_p / np.linalg.norm(F_p)).ravel()

    G = _numeric_jacobian(normalized, params)
    sampson = sampson_distance(F_opt, x0, x1)
    return FundamentalEstimate(F_out, np.ones(len(x0), bool),
                               float(np.sqrt(np.mean(sampson**2))), sigma,
                               G @ params_covariance @ G.T, params_covariance, "linear")


def estimate_fundamental(x0, x1, *, method: str = "lmeds", **options) -> FundamentalEstimate:
    """Weak calibration from matches: `method` "linear" (all matches trusted: 8-point +
    refinement) or one of robust.METHODS (options as robust_fundamental).

    x0, x1 (N, 2).  Returns FundamentalEstimate.
    """
    if method == "linear":
        x0, x1 = _matches(x0, x1)
        return refine_fundamental(_eight_point_unchecked(x0, x1), x0, x1,
                                  distance=options.get("distance", "sampson"))
    return robust_fundamental(x0, x1, method=method, **options)


# ------------------------------------------------ projective camera pair --

def _cross_matrix(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def canonical_cameras(F) -> tuple[np.ndarray, np.ndarray]:
    """The canonical projective pair of F (HZ Result 9.14; Faugeras 1992, seed 001 ref. [2]):
    P0 = [I | 0], P1 = [[e1]x F | e1], e1 the epipole in image 1 (F^T e1 = 0).

    F (3, 3) -> (P0 (3, 4), P1 (3, 4)); x1^T F x0 = 0 for the images of any point.
    Better conditioned in normalized image coordinates: see projective_cameras.
    """
    F = check.shaped(F, "F", (3, 3))
    _, e1 = epipoles(F)
    return (np.hstack([np.eye(3), np.zeros((3, 1))]),
            np.hstack([_cross_matrix(e1) @ F, e1[:, None]]))


#: The canonical projective basis of seed 000 eq. 3: E1..E5 as columns (4, 5).
CANONICAL_BASIS = np.array([[0, 0, 0, 1], [0, 0, 1, 0], [0, 1, 0, 0], [1, 0, 0, 0],
                            [1, 1, 1, 1]], dtype=float).T


class ProjectiveBasis(NamedTuple):
    """Five point matches chosen as the projective basis E1..E5 (seed 001 §2).

    kind     "real" (matches of scene points), "virtual" (chosen points and a
             correspondent on their epipolar line) or "canonical" (no 5-point
             basis: HZ's canonical pair in Hartley-normalized coordinates)
    points0  (5, 2) pixels in image 0 (empty (0, 2) for "canonical")
    points1  (5, 2) pixels in image 1
    """

    kind: str
    points0: np.ndarray
    points1: np.ndarray


def _triangulate_homogeneous(P0, P1, x0, x1) -> np.ndarray:
    """Linear two-view triangulation (HZ §12.2): x (N, 2) each -> unit points (N, 4)."""
    rows = np.stack([x0[:, 0:1] * P0[2] - P0[0], x0[:, 1:2] * P0[2] - P0[1],
                     x1[:, 0:1] * P1[2] - P1[0], x1[:, 1:2] * P1[2] - P1[1]], axis=1)
    return np.linalg.svd(rows)[2][:, -1, :]


def _basis_collineation(X: np.ndarray) -> np.ndarray:
    """T (4, 4) with T E_i ~ X_i for the canonical basis: X (5, 4) points.

    Columns of T are lambda_i X_i (i = 1..4, in E's order) with X_5 = sum lambda_i X_i.
    """
    columns = X[[3, 2, 1, 0]].T           # E1 = e4, E2 = e3, E3 = e2, E4 = e1
    lambdas = np.linalg.solve(columns, X[4])
    return columns * lambdas


def _basis_condition(P0, P1, points0, points1) -> float:
    X = _triangulate_homogeneous(P0, P1, points0, points1)
    columns = X[[3, 2, 1, 0]].T
    try:
        lambdas = np.linalg.solve(columns, X[4])
    except np.linalg.LinAlgError:
        return math.inf
    if np.min(np.abs(lambdas)) < 1e-9 * np.max(np.abs(lambdas)):
        return math.inf                    # 4 of the 5 points coplanar
    return float(np.linalg.cond(columns * lambdas))


def virtual_basis(F, image_size0, image_size1) -> ProjectiveBasis:
    """Five virtual matches (seed 001 §2): points spread over image 0 and, for each,
    a point on its epipolar line in image 1 (the foot of the perpendicular from a
    point shifted by a different disparity, so that the 3-D basis points are in
    general position).  image_size (width, height) of each camera."""
    F = check.shaped(F, "F", (3, 3))
    w, h = (float(v) for v in image_size0)
    w1 = float(image_size1[0])
    points0 = np.array([[0.25 * w, 0.25 * h], [0.75 * w, 0.25 * h], [0.75 * w, 0.75 * h],
                        [0.25 * w, 0.75 * h], [0.5 * w, 0.55 * h]])
    disparities = np.array([0.0, 0.08, 0.02, 0.12, 0.05]) * w1
    lines = _homogeneous(points0) @ F.T
    targets = points0 - np.column_stack([disparities, np.zeros(5)])
    normal = lines[:, :2] / np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    offset = (np.sum(lines[:, :2] * targets, axis=1) + lines[:, 2]) / np.linalg.norm(
        lines[:, :2], axis=1)
    points1 = targets - offset[:, None] * normal
    return ProjectiveBasis("virtual", points0, points1)


def real_basis(F, x0, x1, *, tries: int = 300, seed: int = 0) -> ProjectiveBasis:
    """Five of the matches (N >= 5) as the basis: the best conditioned of `tries`
    random bucketed choices (seed 001 §2 "real points"; seed 000 §2.4.1 bucketing)."""
    F = check.shaped(F, "F", (3, 3))
    x0, x1 = _matches(x0, x1, min_rows=5)
    P0, P1 = canonical_cameras(F)
    rng = np.random.default_rng(seed)
    groups = robust.bucket_indices(x0, buckets=4)
    best, best_condition = None, math.inf
    for _ in range(tries):
        sample = robust.draw_bucketed(groups, 5, rng)
        condition = _basis_condition(P0, P1, x0[sample], x1[sample])
        if condition < best_condition:
            best, best_condition = sample, condition
    if best is None:
        raise InputError("no 5 matches in general position (4 of them always coplanar)",
                         source="x0")
    return ProjectiveBasis("real", x0[best], x1[best])


def canonical_basis() -> ProjectiveBasis:
    """No 5-point basis: HZ's canonical pair in Hartley-normalized coordinates."""
    return ProjectiveBasis("canonical", np.zeros((0, 2)), np.zeros((0, 2)))


def _image_normalization(image_size) -> np.ndarray:
    """Similarity (3, 3) taking the imager to about [-1, 1]^2 (conditioning only)."""
    w, h = (float(v) for v in image_size)
    scale = 2.0 / max(w, h)
    return np.array([[scale, 0, -scale * (w - 1) / 2], [0, scale, -scale * (h - 1) / 2],
                     [0, 0, 1.0]])


def projective_cameras(F, basis: ProjectiveBasis, *, image_size0, image_size1
                       ) -> tuple[np.ndarray, np.ndarray]:
    """The rig's projective cameras (P0 (3, 4), P1 (3, 4)) in `basis` (seed 001 §2).

    Built from the canonical pair of F in image coordinates normalized by the
    imager sizes (for conditioning), then, for a 5-point basis, changed by the
    collineation T taking E1..E5 (seed 000 eq. 3) to the triangulated basis
    points: P_j E_i ~ m_ij exactly for the five matches.  x1^T F x0 = 0 holds
    for the images P0 X, P1 X of every X.
    """
    F = check.shaped(F, "F", (3, 3))
    N0, N1 = _image_normalization(image_size0), _image_normalization(image_size1)
    Q0, Q1 = canonical_cameras(np.linalg.inv(N1).T @ F @ np.linalg.inv(N0))
    P0, P1 = np.linalg.inv(N0) @ Q0, np.linalg.inv(N1) @ Q1
    if basis.kind == "canonical":
        return P0 / np.linalg.norm(P0), P1 / np.linalg.norm(P1)
    points0 = check.shaped(basis.points0, "basis.points0", (5, 2))
    points1 = check.shaped(basis.points1, "basis.points1", (5, 2))
    if not math.isfinite(_basis_condition(P0, P1, points0, points1)):
        raise InputError("four of the five basis points are coplanar (or two coincide): "
                         "not a projective basis", source="basis")
    T = _basis_collineation(_triangulate_homogeneous(P0, P1, points0, points1))
    P0, P1 = P0 @ T, P1 @ T
    return P0 / np.linalg.norm(P0), P1 / np.linalg.norm(P1)
