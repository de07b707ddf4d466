"""The least-squares engine of recon: every non-linear least-squares problem of the
weakly calibrated reconstructions, solved by Ceres (Levenberg-Marquardt,
automatic derivatives of the functors in recon/native/residuals.h, bound as
rigcal.recon._least_squares).

    transfer            Devernay & Faugeras 1995 §5: L and the displacements
    devernay_bundle     L, the displacements D_0k and the Euclidean points
    rig_bundle          the same with F free: both cameras' intrinsics, camera 1's
                        pose, the motions and the points
    projective_bundle   Faugeras et al. 1995 §2.5.2: projective cameras and points
    epipolar_adjust     §2.5.1: projective cameras, distances to epipolar lines
    rank2_fundamental   F over its 7 rank-2 parameters (Sampson or symmetric distance)
    collineation        H12 between two projective reconstructions, image distance
    orthogonality       Faugeras et al. 1995 §3.3: the affine change making pairs of
                        directions orthogonal (the Euclidean upgrade)
    scaled_rotations    the plane at infinity making normalized cameras scaled
                        rotations (the known-K upgrade, recon/stratified/fountain.py)
    square_pixels       the plane at infinity and absolute conic making cameras'
                        pixels square and unskewed (recon/stratified/self_calibration.py)

Parameter blocks (the native file's header says the same): L as its 8 entries
below the diagonal and on it (L[0,0] = sign = +-1 and L[3,3] = 1 fixed, seed 001
eq. 9), row by row: L10 L11 L20 L21 L22 L30 L31 L32; a displacement as angle-axis
(rad) then translation, x' = R x + t; projective cameras (12, row major) and
points (4) on unit spheres (their scales are gauges); §3.3's affine change as
(log beta, log gamma, lambda, mu, nu) with alpha = 1.

Every input is checked here (shapes, finite values, index ranges, counts) before
Ceres sees it, so that a bad input raises InputError instead of tripping a
Ceres CHECK that would abort the interpreter.  Each problem returns its solution
and a Solved: the residuals at the solution (rows in the order given, constraint
rows last) and, where the caller needs it, the Jacobian there.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.sparse

from rigcal.errors import InputError
from rigcal.recon import _least_squares as native

#: Sizes of the parameter blocks.
LOWER_SIZE, DISPLACEMENT_SIZE = 8, 6
#: Unknowns of §3.3's affine change: log(beta), log(gamma), lambda, mu, nu (alpha = 1).
AFFINE_SIZE = 5
#: Transfer spaces: image (4 residuals per point: both cameras' pixels) or disparity (3).
SPACES = ("image", "disparity")


class Solved(NamedTuple):
    """A solved problem.

    residuals     (R,) at the solution (px, or disparity-space units)
    jacobian      (R, P) scipy.sparse.csr_matrix at the solution (columns: the blocks
                  in the order of the problem's documentation), or None
    iterations    Levenberg-Marquardt iterations (successful or not)
    initial_cost  1/2 sum r^2 at the start
    final_cost    1/2 sum r^2 at the solution
    termination   Ceres' termination type: "CONVERGENCE", "NO_CONVERGENCE" (the
                  iteration cap), "FAILURE", or "NOT_RUN" (max_iterations = 0:
                  evaluated at the start only)
    """

    residuals: np.ndarray
    jacobian: scipy.sparse.csr_matrix | None
    iterations: int
    initial_cost: float
    final_cost: float
    termination: str


def _solved(out: dict, *, evaluation_only: bool = False) -> Solved:
    """Solved of the native result; InputError if a solution could not be evaluated
    (when only evaluating, NaN residuals say so instead)."""
    if not out["evaluated"] and not evaluation_only:
        raise InputError("the residuals cannot be evaluated at the start (a point at "
                         "infinity in a camera?)", source="start")
    jacobian = None
    if "jacobian" in out:
        values, columns, rows, shape = out["jacobian"]
        jacobian = scipy.sparse.csr_matrix((values, columns, rows), shape=tuple(shape))
    return Solved(np.asarray(out["residuals"]), jacobian, int(out["iterations"]),
                  float(out["initial_cost"]), float(out["cost"]), str(out["termination"]))


def _finite(value, name: str, shape: tuple) -> np.ndarray:
    """`value` as a finite float64 array of `shape` (-1: any length >= 1)."""
    array = np.ascontiguousarray(value, dtype=np.float64)
    if array.ndim != len(shape) or any(s != -1 and s != a for s, a in zip(shape, array.shape)):
        raise InputError(f"must have shape {shape} (-1: any), got {array.shape}", source=name)
    if array.size == 0 and -1 in shape:
        raise InputError("is empty", source=name)
    if not np.all(np.isfinite(array)):
        raise InputError("contains NaN or infinite values", source=name)
    return array


def _indices(value, name: str, count: int, upper: int) -> np.ndarray:
    """`value` as (count,) int64 indices in [0, upper)."""
    array = np.ascontiguousarray(value)
    if array.shape != (count,) or not np.issubdtype(array.dtype, np.integer):
        raise InputError(f"must be {count} integer indices, got {array.dtype} {array.shape}",
                         source=name)
    if count and (array.min() < 0 or array.max() >= upper):
        raise InputError(f"indices must be in [0, {upper})", source=name)
    return array.astype(np.int64)


def _sign(sign) -> float:
    if sign not in (1.0, -1.0):
        raise InputError(f"must be +1 or -1, got {sign}", source="sign")
    return float(sign)


def _iterations(max_iterations) -> int:
    if int(max_iterations) != max_iterations or max_iterations < 0:
        raise InputError(f"must be an integer >= 0, got {max_iterations}",
                         source="max_iterations")
    return int(max_iterations)


def _unit_rows(array: np.ndarray, name: str) -> np.ndarray:
    norms = np.linalg.norm(array, axis=1)
    if np.any(norms < 1e-300):
        raise InputError("has a zero row (a homogeneous vector must be non-zero)", source=name)
    return np.ascontiguousarray(array / norms[:, None])


def transfer(lower, sign, displacements, points, targets, pair, *, space: str, cameras,
             skew_weight: float = 0.0, aspect_weight: float = 0.0, max_iterations: int = 100
             ) -> tuple[np.ndarray, np.ndarray, Solved]:
    """Seed 001 §5: least squares over L and the displacements D_{k,k+1}.

    lower (8,), sign +-1; displacements (K, 6); points (R, 4) projective points at
    position k = pair[r]; targets (R, 4): their pixels at k + 1 (camera 0 x, y,
    camera 1 x, y) in "image" space, their projective point at k + 1 in
    "disparity" space; pair (R,) in [0, K); cameras (2, 3, 4); skew_weight > 0
    adds weight x (skew / fy) of both cameras as 2 rows, then aspect_weight > 0
    weight x (fx^2 / fy^2 - 1) (square pixels) as 2 more, last.
    Returns (lower (8,), displacements (K, 6), Solved; jacobian columns: L, D_0..).
    """
    if space not in SPACES:
        raise InputError(f"unknown space {space!r}; known: {', '.join(SPACES)}", source="space")
    displacements = _finite(displacements, "displacements", (-1, DISPLACEMENT_SIZE))
    points = _finite(points, "points", (-1, 4))
    out = native.solve_transfer(
        _finite(lower, "lower", (LOWER_SIZE,)), _sign(sign), displacements, points,
        _finite(targets, "targets", (len(points), 4)),
        _indices(pair, "pair", len(points), len(displacements)), space,
        _finite(cameras, "cameras", (2, 3, 4)), float(skew_weight), float(aspect_weight),
        _iterations(max_iterations))
    return (np.asarray(out["lower"]), np.asarray(out["displacements"]),
            _solved(out, evaluation_only=max_iterations == 0))


def devernay_bundle(lower, sign, motions, points, position, point, pixels, *, cameras,
                    skew_weight: float = 0.0, aspect_weight: float = 0.0,
                    max_iterations: int = 100
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, Solved]:
    """Maximum likelihood over L, the displacements D_0k (k >= 1) and the Euclidean
    points at position 0, every observed pixel (the Devernay bundle).

    lower (8,), sign +-1; motions (n-1, 6) D_0k; points (M, 3); observations:
    position (m,) in [0, n), point (m,) in [0, M), pixels (m, 4) (camera 0 x, y,
    camera 1 x, y); cameras (2, 3, 4); skew_weight, aspect_weight as `transfer`.
    Returns (lower, motions, points, Solved; residuals (4 m [+ 2 + 2],), jacobian
    columns: L, D_01.., the points).
    """
    motions = _finite(motions, "motions", (-1, DISPLACEMENT_SIZE)).reshape(-1, DISPLACEMENT_SIZE)
    points = _finite(points, "points", (-1, 3))
    pixels = _finite(pixels, "pixels", (-1, 4))
    out = native.solve_bundle(
        _finite(lower, "lower", (LOWER_SIZE,)), _sign(sign), motions, points,
        _indices(position, "position", len(pixels), len(motions) + 1),
        _indices(point, "point", len(pixels), len(points)), pixels,
        _finite(cameras, "cameras", (2, 3, 4)), float(skew_weight), float(aspect_weight),
        _iterations(max_iterations))
    return (np.asarray(out["lower"]), np.asarray(out["motions"]), np.asarray(out["points"]),
            _solved(out))


#: The intrinsics block of rig_bundle: per camera fx, fy / fx, cx, cy, skew.
RIG_INTRINSICS = ("fx", "aspect", "cx", "cy", "skew")


def rig_bundle(intrinsics, rotation, baseline, motions, points, position, point, pixels, *,
               fixed=(), max_iterations: int = 100
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, Solved]:
    """The Devernay bundle with F free (beyond seed 001): maximum likelihood over both
    cameras' intrinsics, camera 1's pose and the Euclidean motions and points.

    intrinsics (10,): cameras 0 and 1, each RIG_INTRINSICS (fy = fx * aspect,
    u = fx x/z + skew y/z + cx); rotation (3,) angle-axis of camera 1 from camera 0;
    baseline (3,) its translation, kept on the unit sphere (the scene's scale);
    motions (K, 6) of the positions labelled 1..K (angle-axis, translation: X_k =
    R X_ref + t); points (M, 3) at their reference; observations: position (m,) in
    [0, K] (0: a reference position, no motion), point (m,) in [0, M), pixels (m, 4)
    (camera 0 x, y, camera 1 x, y); fixed: indices into intrinsics held (e.g. the
    skews for zero skew, the aspects for square pixels).
    Returns (intrinsics, rotation, baseline, motions, points, Solved; jacobian columns
    in the tangent spaces: the free intrinsics, rotation (3), baseline (2), the
    motions (6 each), the points (3 each)).
    """
    motions = _finite(motions, "motions", (-1, DISPLACEMENT_SIZE)).reshape(-1, DISPLACEMENT_SIZE)
    points = _finite(points, "points", (-1, 3))
    pixels = _finite(pixels, "pixels", (-1, 4))
    baseline = _finite(baseline, "baseline", (3,))
    if not np.linalg.norm(baseline) > 0:
        raise InputError("must be a non-zero vector", source="baseline")
    fixed = np.unique(np.asarray(fixed, dtype=np.int64).reshape(-1))
    if len(fixed) and (fixed.min() < 0 or fixed.max() > 9 or len(fixed) > 9):
        raise InputError("must be indices into the 10 intrinsics, at least one free",
                         source="fixed")
    out = native.solve_rig_bundle(
        _finite(intrinsics, "intrinsics", (10,)), _finite(rotation, "rotation", (3,)),
        baseline / np.linalg.norm(baseline), motions, points,
        _indices(position, "position", len(pixels), len(motions) + 1),
        _indices(point, "point", len(pixels), len(points)), pixels, fixed,
        _iterations(max_iterations))
    return (np.asarray(out["intrinsics"]), np.asarray(out["rotation"]),
            np.asarray(out["baseline"]), np.asarray(out["motions"]), np.asarray(out["points"]),
            _solved(out))


def projective_bundle(cameras, points, view, track, xn, scale, *, max_iterations: int,
                      function_tolerance: float = 1e-7
                      ) -> tuple[np.ndarray, np.ndarray, Solved]:
    """Projective bundle adjustment (seed 000 §2.5.2): the reprojection error of
    every observation over cameras and points, both over-parameterized as the
    paper's but kept on unit spheres (the scale of each is a gauge), with
    Levenberg's damping mu I, which keeps the projective frame from drifting along
    the flat gauge (the native file says why).

    cameras (V, 3, 4), points (T, 4); observations: view (m,) in [0, V), track (m,)
    in [0, T), xn (m, 2) normalized image coordinates, scale (m,) > 0 their
    normalization scale (residuals xn-error / scale: px).  Stops when a step lowers
    the cost by less than function_tolerance (relative) or after max_iterations.
    Returns (cameras (V, 3, 4), points (T, 4), Solved without Jacobian), unit norms.
    """
    cameras = _finite(cameras, "cameras", (-1, 3, 4))
    points = _unit_rows(_finite(points, "points", (-1, 4)), "points")
    xn = _finite(xn, "xn", (-1, 2))
    scale = _finite(scale, "scale", (len(xn),))
    if np.any(scale <= 0):
        raise InputError("must be positive", source="scale")
    out = native.projective_bundle(
        _unit_rows(cameras.reshape(-1, 12), "cameras"), points,
        _indices(view, "view", len(xn), len(cameras)),
        _indices(track, "track", len(xn), len(points)), xn, scale,
        _iterations(max_iterations), float(function_tolerance))
    return (np.asarray(out["cameras"]).reshape(-1, 3, 4), np.asarray(out["points"]),
            _solved(out))


def epipolar_adjust(cameras, pairs, scales, *, max_iterations: int,
                    function_tolerance: float = 1e-7) -> tuple[np.ndarray, Solved]:
    """Epipolar line adjustment (seed 000 §2.5.1): the cameras only, minimizing every
    point's distance to the epipolar line of its correspondent, over pairs of views;
    cameras on unit spheres, Levenberg's damping as projective_bundle.

    cameras (V, 3, 4); pairs: sequence of (a, b, xa (m, 2), xb (m, 2)), a != b views,
    the normalized coordinates of their m common tracks; scales (V,) > 0 the views'
    normalization scales (distances / scale: px).
    Returns (cameras (V, 3, 4) unit norm, Solved without Jacobian; residuals per
    pair, per track: the distance in view b, then in view a).
    """
    cameras = _finite(cameras, "cameras", (-1, 3, 4))
    scales = _finite(scales, "scales", (len(cameras),))
    if np.any(scales <= 0):
        raise InputError("must be positive", source="scales")
    if not pairs:
        raise InputError("no pair of views to adjust", source="pairs")
    views = np.array([(a, b) for a, b, _, _ in pairs])
    if views.min() < 0 or views.max() >= len(cameras) or np.any(views[:, 0] == views[:, 1]):
        raise InputError(f"views must be two different indices in [0, {len(cameras)})",
                         source="pairs")
    xa = [_finite(x, "pairs: xa", (-1, 2)) for _, _, x, _ in pairs]
    xb = [_finite(x, "pairs: xb", (len(a), 2)) for (_, _, _, x), a in zip(pairs, xa)]
    out = native.epipolar_adjust(
        _unit_rows(cameras.reshape(-1, 12), "cameras"), views.astype(np.int64),
        np.array([len(x) for x in xa], dtype=np.int64), np.vstack(xa), np.vstack(xb), scales,
        _iterations(max_iterations), float(function_tolerance))
    return np.asarray(out["cameras"]).reshape(-1, 3, 4), _solved(out)


def rank2_fundamental(rank2, U0, V0, T0, T1, x0, x1, *, distance: str,
                      max_iterations: int = 200) -> tuple[np.ndarray, Solved]:
    """F over its rank-2 parameters: F = T1^T U0 R(du) diag(1, s, 0) R(dv)^T V0^T T0
    (rank2 (7,) = du, dv, s; U0, V0 rotations and T0, T1 the Hartley normalizations
    (3, 3)), minimizing the "sampson" or the "symmetric" epipolar distance (px) of
    the matches x0, x1 (N, 2).
    Returns (rank2 (7,), Solved; residuals (N,) or (2 N,) per match, Jacobian (., 7)).
    """
    if distance not in ("sampson", "symmetric"):
        raise InputError(f"unknown distance {distance!r}", source="distance")
    x0 = _finite(x0, "x0", (-1, 2))
    out = native.refine_fundamental(
        _finite(rank2, "rank2", (7,)), _finite(U0, "U0", (3, 3)), _finite(V0, "V0", (3, 3)),
        _finite(T0, "T0", (3, 3)), _finite(T1, "T1", (3, 3)), x0,
        _finite(x1, "x1", (len(x0), 2)), distance, _iterations(max_iterations))
    return np.asarray(out["rank2"]), _solved(out)


def collineation(H, points, pixels, *, cameras, max_iterations: int = 100
                 ) -> tuple[np.ndarray, Solved]:
    """H (4, 4), on the unit sphere of its 16 entries, minimizing the image distance
    of H X (X: points (N, 4) at position 1) projected by both cameras (2, 3, 4) to
    the pixels (N, 4) at position 2 (camera 0 x, y, camera 1 x, y).
    Returns (H (4, 4) unit norm, Solved without Jacobian).
    """
    H = _finite(H, "H", (4, 4))
    if not np.linalg.norm(H) > 0:
        raise InputError("is zero", source="H")
    points = _finite(points, "points", (-1, 4))
    out = native.refine_collineation(
        (H / np.linalg.norm(H)).ravel(), points, _finite(pixels, "pixels", (len(points), 4)),
        _finite(cameras, "cameras", (2, 3, 4)), _iterations(max_iterations))
    return np.asarray(out["H"]).reshape(4, 4), _solved(out)


def orthogonality(affine, directions, pairs, *, max_iterations: int = 100
                  ) -> tuple[np.ndarray, Solved]:
    """Seed 000 §3.3: E = sum over orthogonal pairs of cos^2 of their directions after
    the affine change U diag(d) of affine (5,) = (log beta, log gamma, lambda, mu, nu),
    U the unit upper-triangular matrix of the skews, d = U^-1 (1, beta, gamma)
    (recon/stratified/upgrade.py's affine_change with alpha = 1: the cosines do not
    depend on alpha).  directions (D, 3) non-zero, in the base affine frame; pairs
    (Q, 2) indices into them.
    Returns (affine (5,), Solved; residuals (Q,) the cosines, Jacobian (Q, 5)).
    """
    directions = _unit_rows(_finite(directions, "directions", (-1, 3)), "directions")
    pairs = np.asarray(pairs)
    if pairs.ndim != 2 or pairs.shape[1:] != (2,) or len(pairs) == 0:
        raise InputError(f"must have shape (Q, 2), Q >= 1, got {pairs.shape}", source="pairs")
    out = native.fit_orthogonality(
        _finite(affine, "affine", (AFFINE_SIZE,)), directions,
        _indices(pairs.ravel(), "pairs", pairs.size, len(directions)),
        _iterations(max_iterations))
    return np.asarray(out["affine"]), _solved(out)


def scaled_rotations(v, cameras, *, max_iterations: int = 100) -> tuple[np.ndarray, Solved]:
    """The plane at infinity (v, 1) of normalized cameras (V, 3, 4) K^-1 P_j in the
    frame where K^-1 P_0 = [I | 0]: N_j = M_j + m_j v^T must be scaled rotations,
    min_v sum_j |N_j N_j^T / (tr(N_j N_j^T) / 3) - I|^2 over the upper triangles.
    v (3,) the start.
    Returns (v (3,), Solved; residuals (6 V,), per camera the upper triangle row by
    row, Jacobian (6 V, 3)).
    """
    v = _finite(v, "v", (3,))
    cameras = _finite(cameras, "cameras", (-1, 3, 4))
    # Solved for u = v / |v_start| (m_j scaled by |v_start|, the same N_j): v of an
    # arbitrary projective frame may be ~1e6 (fountain-P11), where x - gradient rounds
    # to x and Ceres' gradient test stops at once (2e-6 above the minimum there).
    scale = max(float(np.linalg.norm(v)), 1.0)
    scaled = cameras.copy()
    scaled[:, :, 3] *= scale
    out = native.fit_scaled_rotations(v / scale, scaled, _iterations(max_iterations))
    solved = _solved(out)
    if solved.jacobian is not None:
        solved = solved._replace(jacobian=solved.jacobian / scale)
    return np.asarray(out["v"]) * scale, solved


#: Unknowns of square_pixels: A's a01 a02 a11 a12 a22 (A_00 = 1), then q (3).
SQUARE_PIXELS_SIZE = 8


def square_pixels(x, cameras, *, max_iterations: int = 100) -> tuple[np.ndarray, Solved]:
    """Self-calibration with zero skew and square pixels: the correction
    X_start = [[A, 0], [q^T, 1]] X_new of a start Euclidean frame, x (8,) = (a01, a02,
    a11, a12, a22, q0, q1, q2) with A upper triangular, A_00 = 1, making every camera
    E_j (V, 3, 4) of the start frame, M' = M_j A + m_j q^T ~ K_j R_j, have zero skew
    and fy = fx (K_j read off the DIAC M' M'^T, HZ §19.3).
    Returns (x (8,), Solved; residuals (2 V,), per camera skew / fy and fy / fx - 1,
    Jacobian (2 V, 8)).
    """
    cameras = _finite(cameras, "cameras", (-1, 3, 4))
    if len(cameras) == 0:
        raise InputError("needs cameras", source="cameras")
    out = native.fit_square_pixels(_finite(x, "x", (SQUARE_PIXELS_SIZE,)), cameras,
                                   _iterations(max_iterations))
    return np.asarray(out["x"]), _solved(out)
