"""Linear single-camera calibration: DLT, Faugeras–Toscani, Zhang, and P -> K, R, t.

These give the closed-form starting points that the non-linear calibration
refines (CamCal manual §3 e, seed 003; Personnaz & Sturm §3.2.1, seed 002).

Conventions: pixels (0, 0) = centre of the top-left pixel; a projection matrix P
(3, 4) maps target points to pixels, x ~ P [X; 1], and decomposes as
P ~ K [R | t] with (R, t) = cam_from_target, K upper triangular with a positive
diagonal and K[2, 2] = 1, det R = +1.  Pinhole only: distortion is ignored here.

    >>> result = dlt(points_in_target, pixels)        # non-coplanar 3-D target
    >>> result.K, result.R_cam_from_target, result.rms_px
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

from rigcal.calib import _validation as check
from rigcal.calib.poses import nearest_rotation
from rigcal.errors import InputError

#: Fewest point correspondences for a 3-D target: P has 11 degrees of freedom
#: and each point gives two equations.
MIN_POINTS_3D = 6
#: Fewest points per view of a plane: a homography has 8 degrees of freedom.
MIN_POINTS_PLANE = 4


class CriticalViews(InputError):
    """The views leave Zhang's constraints rank-deficient (identical or parallel planes, a
    critical configuration): no start, however chosen, makes them determine K."""


class LinearCalibration(NamedTuple):
    """A closed-form calibration from one view of a known target.

    P                  (3, 4) projection matrix as estimated (scale as the method fixes it)
    K                  (3, 3) intrinsics, K[2, 2] = 1 (zero skew if asked for)
    R_cam_from_target  (3, 3) rotation, det +1
    t_cam_from_target  (3,)   translation, target units
    rms_px             float  RMS over points of |K [R|t] X - x| (px, per point, not per coordinate)
    """

    P: np.ndarray
    K: np.ndarray
    R_cam_from_target: np.ndarray
    t_cam_from_target: np.ndarray
    rms_px: float


class Decomposition(NamedTuple):
    """P ~ K [R | t]: K (3, 3) with K[2, 2] = 1, R (3, 3) det +1, t (3,)."""

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray


class ZhangCalibration(NamedTuple):
    """Zhang's closed-form calibration from M >= 3 (2 with zero skew) views of a plane.

    K                  (3, 3)    intrinsics, K[2, 2] = 1
    R_cam_from_target  (M, 3, 3) per-view rotations (orthonormalized, Zhang App. C)
    t_cam_from_target  (M, 3)    per-view translations, target units
    homographies       (M, 3, 3) pixel_from_plane homographies, unit Frobenius norm
    rms_px             (M,)      per-view RMS over points of the reprojection error (px)
    """

    K: np.ndarray
    R_cam_from_target: np.ndarray
    t_cam_from_target: np.ndarray
    homographies: np.ndarray
    rms_px: np.ndarray


# ----------------------------------------------------------------------------- helpers

def normalizing_transform(points: np.ndarray) -> np.ndarray:
    """Hartley's similarity (HZ §4.4.4): centroid to origin, mean distance sqrt(d).

    points (N, d) -> T (d+1, d+1) acting on homogeneous points.
    """
    dim = points.shape[1]
    centroid = points.mean(axis=0)
    mean_distance = np.linalg.norm(points - centroid, axis=1).mean()
    if not (np.isfinite(mean_distance) and mean_distance > 0):   # else T is singular
        raise InputError(f"the {len(points)} points all coincide: no normalizing transform",
                         source="points")
    scale = np.sqrt(dim) / mean_distance
    T = np.eye(dim + 1)
    T[:dim, :dim] *= scale
    T[:dim, dim] = -scale * centroid
    return T


def _apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Applies a homogeneous transform T (d+1, d+1) to points (N, d) -> (N, d)."""
    mapped = points @ T[:-1, :-1].T + T[:-1, -1]
    return mapped / (points @ T[-1, :-1] + T[-1, -1])[:, None]


def _homogeneous(points: np.ndarray) -> np.ndarray:
    """(N, d) -> (N, d+1) with a trailing 1."""
    return np.hstack([points, np.ones((points.shape[0], 1))])


def _null_vector(A: np.ndarray) -> np.ndarray:
    """Unit vector minimizing |A v| (the last right singular vector).  A (m, n) -> (n,)."""
    # Thin SVD when A is tall (a full U of (m, m) costs O(m²)); a wide A needs the full Vt.
    return np.linalg.svd(A, full_matrices=A.shape[0] < A.shape[1])[2][-1]


def reprojection_rms(P: np.ndarray, points: np.ndarray, pixels: np.ndarray) -> float:
    """RMS over points of |project(P, X) - x| in px.  P (3, 4), points (N, 3), pixels (N, 2)."""
    projected = _homogeneous(points) @ P.T
    residual = projected[:, :2] / projected[:, 2:] - pixels
    return float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))


def _check_correspondences(points_in_target, pixels, *, min_points: int):
    """Finite, bounded (N, 3) target points spanning space and (N, 2) pixels spanning the
    image plane, N >= min_points: what DLT and Toscani need to give a finite camera."""
    points = check.bounded(check.rows(points_in_target, "points_in_target", 3,
                                      min_rows=min_points), "points_in_target")
    pixels = check.bounded(check.rows(pixels, "pixels", 2, min_rows=min_points), "pixels")
    check.same_count(points, "points_in_target", pixels, "pixels")
    check.spanning(points, "points_in_target", 3, what="target points",
                   purpose="a projection matrix needs a non-coplanar target: use zhang() for "
                           "a plane")
    check.spanning(pixels, "pixels", 2, what="pixels",
                   purpose="a projection matrix needs pixels spanning an area of the image "
                           "(wrong detections?)")
    return points, pixels


# ----------------------------------------------------------------------------- P -> K R t

def decompose_projection(P, *, zero_skew: bool = False) -> Decomposition:
    """K, R, t of a finite projective camera P (3, 4) ~ K [R | t].

    zero_skew=False: RQ decomposition of the left 3x3 block M = K R (Personnaz
    §3.2.1, its ref. [6] = HZ §6.2.4), signs fixed so that diag(K) > 0 and
    det R = +1.  P's overall sign is chosen so that det M > 0, which for a real
    camera is the sign that puts the points it sees at positive depth.

    zero_skew=True: Faugeras–Toscani's analytic extraction for orthogonal pixel
    axes (Faugeras 1993 §3.4; Faugeras & Toscani 1986): with P scaled so that
    |m3| = 1, u0 = m1.m3, v0 = m2.m3, alpha_u = |m1 x m3|, alpha_v = |m2 x m3|,
    r1 = (m1 - u0 m3) / alpha_u, r2 = (m2 - v0 m3) / alpha_v, r3 = m3,
    t = ((p14 - u0 p34) / alpha_u, (p24 - v0 p34) / alpha_v, p34).  With noise
    r1, r2 are not exactly orthogonal; R is the nearest rotation (SVD).

    Returns Decomposition(K (3, 3), R (3, 3), t (3,)).
    """
    P = check.shaped(P, "P", (3, 4))
    M = P[:, :3]
    det = np.linalg.det(M)
    if not abs(det) > 1e-300 or np.linalg.cond(M) > 1e12:
        raise InputError("left 3x3 block is singular: not a finite camera", source="P")
    P = P * np.sign(det)
    if zero_skew:
        return _decompose_zero_skew(P)
    return _decompose_rq(P)


def _rq(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """M (3, 3) = upper @ Q, upper triangular, Q orthogonal: numpy's QR of the row-reversed
    transpose, reversed back (numpy's, not scipy's: scipy.linalg is 45 ms of start-up)."""
    reverse = np.eye(3)[::-1]
    q, r = np.linalg.qr((reverse @ M).T)
    return reverse @ r.T @ reverse, reverse @ q.T


def _decompose_rq(P: np.ndarray) -> Decomposition:
    upper, Q = _rq(P[:, :3])
    signs = np.sign(np.diag(upper))
    K_scaled, R = upper * signs, signs[:, None] * Q  # (upper D)(D Q), D = D^-1
    t = np.linalg.solve(K_scaled, P[:, 3])
    return Decomposition(K_scaled / K_scaled[2, 2], R, t)


def _decompose_zero_skew(P: np.ndarray) -> Decomposition:
    P = P / np.linalg.norm(P[2, :3])  # the Faugeras–Toscani constraint |m3| = 1
    m1, m2, m3 = P[:, :3]
    u0, v0 = m1 @ m3, m2 @ m3
    alpha_u, alpha_v = np.linalg.norm(np.cross(m1, m3)), np.linalg.norm(np.cross(m2, m3))
    rows = np.array([(m1 - u0 * m3) / alpha_u, (m2 - v0 * m3) / alpha_v, m3])
    t = np.array([(P[0, 3] - u0 * P[2, 3]) / alpha_u, (P[1, 3] - v0 * P[2, 3]) / alpha_v,
                  P[2, 3]])
    K = np.array([[alpha_u, 0.0, u0], [0.0, alpha_v, v0], [0.0, 0.0, 1.0]])
    return Decomposition(K, nearest_rotation(rows), t)


def _calibration(P: np.ndarray, points: np.ndarray, pixels: np.ndarray,
                 zero_skew: bool) -> LinearCalibration:
    K, R, t = decompose_projection(P, zero_skew=zero_skew)
    rms = reprojection_rms(K @ np.column_stack([R, t]), points, pixels)
    return LinearCalibration(P, K, R, t, rms)


# ----------------------------------------------------------------------------- DLT

def dlt(points_in_target, pixels, *, zero_skew: bool = False) -> LinearCalibration:
    """Normalized DLT (HZ Algorithm 7.1) for a non-coplanar 3-D target.

    points_in_target (N, 3), pixels (N, 2), N >= 6, points not coplanar.
    Both sets are Hartley-normalized; P minimizes the algebraic error with
    |P_normalized| = 1, then is denormalized.  zero_skew: see decompose_projection.
    Returns LinearCalibration (P has unit Frobenius norm).
    """
    points, pixels = _check_correspondences(points_in_target, pixels,
                                            min_points=MIN_POINTS_3D)
    T_world, T_image = normalizing_transform(points), normalizing_transform(pixels)
    X = _homogeneous(_apply(T_world, points))
    uv = _apply(T_image, pixels)
    zeros = np.zeros_like(X)
    A = np.vstack([np.hstack([X, zeros, -uv[:, :1] * X]),
                   np.hstack([zeros, X, -uv[:, 1:] * X])])
    P_normalized = _null_vector(A).reshape(3, 4)
    P = np.linalg.solve(T_image, P_normalized) @ T_world
    return _calibration(P / np.linalg.norm(P), points, pixels, zero_skew)


# ----------------------------------------------------------------------------- Toscani

def toscani(points_in_target, pixels, *, zero_skew: bool = True) -> LinearCalibration:
    """Faugeras–Toscani linear calibration with the constraint |m3| = 1 (CamCal §3 e).

    points_in_target (N, 3), pixels (N, 2), N >= 6, points not coplanar.

    Rows of P are (m_i^T, p_i4).  Each point gives m1.X + p14 - u (m3.X + p34) = 0
    and the same with m2, v: A x = B m3 + C y = 0 with y = (m1, p14, m2, p24, p34).
    Minimizing |B m3 + C y|^2 subject to |m3| = 1 (Faugeras & Toscani 1986;
    Faugeras 1993 §3.4): y = -(C^T C)^-1 C^T B m3, and m3 is the eigenvector of
    D = B^T (I - C (C^T C)^-1 C^T) B of the smallest eigenvalue (here: the last
    right singular vector of the projected B, which is better conditioned).
    Unlike |P| = 1, this constraint is invariant under rigid motions of the
    target, and similarities of either coordinate frame only rescale the
    criterion, so Hartley normalization changes the conditioning, not the answer.

    zero_skew=True (default, the Faugeras–Toscani model with orthogonal pixel
    axes) uses the analytic extraction; False uses RQ (K with skew).
    Returns LinearCalibration with P scaled so that |m3| = 1 and det M > 0.
    """
    points, pixels = _check_correspondences(points_in_target, pixels,
                                            min_points=MIN_POINTS_3D)
    T_world, T_image = normalizing_transform(points), normalizing_transform(pixels)
    X = _apply(T_world, points)
    u, v = _apply(T_image, pixels).T
    n = len(X)
    ones, zeros3, zeros1 = np.ones((n, 1)), np.zeros((n, 3)), np.zeros((n, 1))
    B = np.vstack([-u[:, None] * X, -v[:, None] * X])
    C = np.vstack([np.hstack([X, ones, zeros3, zeros1, -u[:, None]]),
                   np.hstack([zeros3, zeros1, X, ones, -v[:, None]])])
    Q_C = np.linalg.qr(C)[0]
    B_projected = B - Q_C @ (Q_C.T @ B)  # (I - C (C^T C)^-1 C^T) B
    m3 = _null_vector(B_projected)
    y = -np.linalg.lstsq(C, B @ m3, rcond=None)[0]
    P_normalized = np.array([np.r_[y[0:3], y[3]], np.r_[y[4:7], y[7]], np.r_[m3, y[8]]])
    P = np.linalg.solve(T_image, P_normalized) @ T_world
    P = P * np.sign(np.linalg.det(P[:, :3])) / np.linalg.norm(P[2, :3])
    return _calibration(P, points, pixels, zero_skew)


# ----------------------------------------------------------------------------- Zhang

def _plane_points(value, argument: str) -> np.ndarray:
    """Target points on the plane z = 0, given as (N, 2) or (N, 3) -> (N, 2)."""
    array = check.float_array(value, argument)
    if array.ndim == 2 and array.shape[1] == 3:
        check.bounded(check.finite(array, argument), argument)
        extent = max(np.abs(array[:, :2]).max(), 1e-300)
        if np.abs(array[:, 2]).max() > 1e-9 * extent:
            raise InputError("planar target points must have z = 0", source=argument)
        array = array[:, :2]
    return check.bounded(check.rows(array, argument, 2, min_rows=MIN_POINTS_PLANE), argument)


def homography(points_on_plane, pixels) -> np.ndarray:
    """Normalized DLT homography (HZ Algorithm 4.2): pixels ~ H [x; y; 1].

    points_on_plane (N, 2) (or (N, 3) with z = 0), pixels (N, 2), N >= 4, not
    collinear.  Returns H (3, 3) with unit Frobenius norm.
    """
    plane = _plane_points(points_on_plane, "points_on_plane")
    pixels = check.bounded(check.rows(pixels, "pixels", 2, min_rows=MIN_POINTS_PLANE), "pixels")
    check.same_count(plane, "points_on_plane", pixels, "pixels")
    _check_plane_view(plane, pixels)
    T_plane, T_image = normalizing_transform(plane), normalizing_transform(pixels)
    X = _homogeneous(_apply(T_plane, plane))
    uv = _apply(T_image, pixels)
    zeros = np.zeros_like(X)
    A = np.vstack([np.hstack([X, zeros, -uv[:, :1] * X]),
                   np.hstack([zeros, X, -uv[:, 1:] * X])])
    H = np.linalg.solve(T_image, _null_vector(A).reshape(3, 3)) @ T_plane
    return H / np.linalg.norm(H)


def _check_plane_view(plane: np.ndarray, pixels: np.ndarray,
                      plane_argument: str = "points_on_plane") -> None:
    """InputError unless the plane points (N, 2) and their pixels (N, 2) both span an area
    (a homography maps an area to an area; collinear pixels: the plane seen edge-on)."""
    check.spanning(plane, plane_argument, 2, what="target points",
                   purpose="a homography needs 4 points in general position (a planar "
                           "target needs points spanning a plane)")
    check.spanning(pixels, "pixels", 2, what="pixels",
                   purpose="a homography needs pixels spanning an area of the image (the "
                           "plane seen edge-on, or wrong detections?)")


def _zhang_v(H: np.ndarray, i: int, j: int) -> np.ndarray:
    """Zhang eq. (8) v_ij: h_i^T B h_j = v_ij^T b, b = (B11, B12, B22, B13, B23, B33)."""
    hi, hj = H[:, i], H[:, j]
    return np.array([hi[0] * hj[0], hi[0] * hj[1] + hi[1] * hj[0], hi[1] * hj[1],
                     hi[2] * hj[0] + hi[0] * hj[2], hi[2] * hj[1] + hi[1] * hj[2],
                     hi[2] * hj[2]])


def _intrinsics_from_b(b: np.ndarray) -> np.ndarray:
    """Closed-form K from b (6,) (Zhang App. B); InputError if B is not positive definite."""
    B11, B12, B22, B13, B23, B33 = b if b[0] > 0 else -b  # B ~ K^-T K^-1 is pos. definite
    denominator = B11 * B22 - B12**2
    if not (B11 > 0 and denominator > 0):
        raise InputError("B = K^-T K^-1 is not positive definite: the views are degenerate "
                         "(planes (nearly) parallel, or pure translation)", source="views")
    v0 = (B12 * B13 - B11 * B23) / denominator
    lam = B33 - (B13**2 + v0 * (B12 * B13 - B11 * B23)) / B11
    if not lam / B11 > 0:
        raise InputError("B = K^-T K^-1 is not positive definite: the views are degenerate",
                         source="views")
    alpha = np.sqrt(lam / B11)
    beta = np.sqrt(lam * B11 / denominator)
    gamma = -B12 * alpha**2 * beta / lam
    u0 = gamma * v0 / beta - B13 * alpha**2 / lam
    return np.array([[alpha, gamma, u0], [0.0, beta, v0], [0.0, 0.0, 1.0]])


def _pose_from_homography(K: np.ndarray, H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Zhang §3.1: r1 = l K^-1 h1, r2 = l K^-1 h2, r3 = r1 x r2, t = l K^-1 h3,
    l = 1 / |K^-1 h1| with its sign putting the target in front (t_z > 0);
    R orthonormalized by SVD (App. C).  Returns R (3, 3), t (3,)."""
    G = np.linalg.solve(K, H)
    scale = 1.0 / np.linalg.norm(G[:, 0])
    scale *= np.sign(G[2, 2]) if G[2, 2] != 0 else 1.0
    r1, r2, t = scale * G[:, 0], scale * G[:, 1], scale * G[:, 2]
    return nearest_rotation(np.column_stack([r1, r2, np.cross(r1, r2)])), t


def _with_poses(K: np.ndarray, homographies: np.ndarray, views) -> ZhangCalibration:
    """The ZhangCalibration of K (3, 3): each view's pose from its homography (§3.1) and
    the RMS of reprojecting its points with it."""
    poses = [_pose_from_homography(K, H) for H in homographies]
    R = np.array([pose[0] for pose in poses])
    t = np.array([pose[1] for pose in poses])
    rms = np.array([reprojection_rms(K @ np.column_stack([R[j], t[j]]),
                                     np.column_stack([plane, np.zeros(len(plane))]), image)
                    for j, (plane, image) in enumerate(views)])
    return ZhangCalibration(K, R, t, homographies, rms)


def _check_views(points_in_target, pixels, min_views: int):
    if len(points_in_target) != len(pixels):
        raise InputError(f"has {len(pixels)} views but points_in_target has "
                         f"{len(points_in_target)}", source="pixels")
    if len(pixels) < min_views:
        raise InputError(f"needs at least {min_views} views, got {len(pixels)}",
                         source="pixels")
    views = []
    for j, (plane, image) in enumerate(zip(points_in_target, pixels)):
        try:
            plane = _plane_points(plane, "points_in_target")
            image = check.rows(image, "pixels", 2, min_rows=MIN_POINTS_PLANE)
            check.same_count(plane, "points_in_target", image, "pixels")
            _check_plane_view(plane, image, "points_in_target")
        except InputError as exc:
            raise InputError(exc.message, source=exc.source, field=f"[{j}]") from None
        views.append((plane, image))
    return views


def zhang(points_in_target: Sequence, pixels: Sequence, *,
          zero_skew: bool = False) -> ZhangCalibration:
    """Zhang's planar calibration (Zhang 2000, §3.1 and Appendices A–C).

    points_in_target  sequence of M arrays (N_j, 2) or (N_j, 3) with z = 0 (target plane)
    pixels            sequence of M arrays (N_j, 2)
    M >= 3 views for a full K (5 unknowns, 2 constraints per view); with
    zero_skew=True, B12 = 0 is imposed exactly (b has 5 unknowns) and M >= 2.

    Homographies by normalized DLT; each gives v12^T b = 0 and
    (v11 - v22)^T b = 0 (eq. 9).  The homographies are expressed in
    Hartley-normalized pixels H' = T H (so K' = T K stays upper triangular),
    which conditions V far better; K = T^-1 K'.  Then closed-form K, and per
    view R, t (orthonormalized).  Returns ZhangCalibration.
    """
    views = _check_views(points_in_target, pixels, 2 if zero_skew else 3)
    T = normalizing_transform(np.vstack([image for _, image in views]))
    homographies = np.array([homography(plane, image) for plane, image in views])
    normalized = T @ homographies
    V = np.vstack([np.stack([_zhang_v(H, 0, 1), _zhang_v(H, 0, 0) - _zhang_v(H, 1, 1)])
                   for H in normalized])
    columns = [0, 2, 3, 4, 5] if zero_skew else list(range(6))
    _check_rank(V[:, columns])
    b = np.zeros(6)
    b[columns] = _null_vector(V[:, columns])
    K = np.linalg.solve(T, _intrinsics_from_b(b))
    K /= K[2, 2]
    return _with_poses(K, homographies, views)


def zhang_known_centre(points_in_target: Sequence, pixels: Sequence, *,
                       centre: Sequence[float]) -> ZhangCalibration:
    """Zhang's constraints (eq. 9) with the principal point known and zero skew: K =
    [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], so that B = K^-T K^-1 has two unknowns,
    1 / fx^2 and 1 / fy^2, found by linear least squares from the M >= 1 views' 2 M
    equations (the pixels taken relative to the centre and scaled to about 1); when that
    gives a non-positive one, square pixels (fx = fy: one unknown); when that too, the
    focal length of a GUESSED_FIELD_OF_VIEW_DEG view.  The start
    for views too close to one another for Zhang's five unknowns (B not positive definite:
    e.g. a slow motion of a strongly distorted camera), as OpenCV's initial intrinsics
    assume the image centre.  Same arguments and result as zhang."""
    views = _check_views(points_in_target, pixels, 1)
    cx, cy = (float(v) for v in centre)
    scale = float(np.max(np.abs(np.vstack([image for _, image in views])
                                - [cx, cy]))) or 1.0
    T = np.array([[1 / scale, 0, -cx / scale], [0, 1 / scale, -cy / scale], [0, 0, 1]])
    homographies = np.array([homography(plane, image) for plane, image in views])
    rows, rhs = [], []
    for H in T @ homographies:
        h1, h2 = H[:, 0], H[:, 1]
        rows += [[h1[0] * h2[0], h1[1] * h2[1]],
                 [h1[0] ** 2 - h2[0] ** 2, h1[1] ** 2 - h2[1] ** 2]]
        rhs += [-h1[2] * h2[2], -(h1[2] ** 2 - h2[2] ** 2)]
    A, y = np.array(rows), np.array(rhs)
    inverse_squares, *_ = np.linalg.lstsq(A, y, rcond=None)
    if not _plausible(inverse_squares):     # then square pixels: one unknown, 1 / f^2
        inverse_squares = np.full(2, np.linalg.lstsq(A.sum(axis=1, keepdims=True), y,
                                                     rcond=None)[0][0])
    if _plausible(inverse_squares):
        fx, fy = scale / np.sqrt(inverse_squares)
    else:   # (nearly) fronto-parallel views: no linear constraint on f is left
        fx = fy = _guessed_focal((cx, cy))
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return _with_poses(K, homographies, views)


def _plausible(inverse_squares: np.ndarray) -> bool:
    """True when 1 / f^2 (in units of the pixels' extent) gives a focal length between 1/100
    and 100 times that extent: exactly fronto-parallel views leave rows and right side at
    rounding level, and their ratio (any sign, any size) is no focal length."""
    return bool(np.all((inverse_squares > 1e-4) & (inverse_squares < 1e4)))


#: The field of view assumed when the views determine no focal length: the middle of common
#: lenses (a 60 degree horizontal view); the bundle that follows corrects it.
GUESSED_FIELD_OF_VIEW_DEG = 60.0


def _guessed_focal(centre: tuple[float, float]) -> float:
    """f (px) of a GUESSED_FIELD_OF_VIEW_DEG view across an image whose centre is `centre`."""
    return float(centre[0] / np.tan(np.radians(GUESSED_FIELD_OF_VIEW_DEG) / 2))


def _check_rank(V: np.ndarray) -> None:
    """CriticalViews when V b = 0 has more than a one-dimensional solution space."""
    singular = np.linalg.svd(V, compute_uv=False)
    rank = int(np.sum(singular > 1e-9 * singular[0]))
    if rank < V.shape[1] - 1:
        raise CriticalViews("the views do not determine K (planes parallel or in a critical "
                         "configuration)", source="views")
