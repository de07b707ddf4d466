"""Triangulation: Hartley–Sturm optimal two-view, N-view linear + Gauss–Newton.

Geometric failures are not exceptions: every point carries a status
(TriangulationStatus: OK, BEHIND_CAMERA, PARALLEL_RAYS, TOO_FEW_VIEWS), as
GTSAM's TriangulationResult does; bad arguments still raise InputError.
Everything broadcasts over many points (leading dimensions "...").

Two families of entry points:
- on image coordinates of projective cameras P (3, 4) = K [R | t] (pixels of a
  pinhole camera, or normalized coordinates with K = I): hartley_sturm_correction,
  triangulate_two_view (optimal), triangulate_linear (N-view DLT),
  triangulate_midpoint (a baseline);
- on pixels of any registered camera model with cam_from_world poses:
  triangulate_pair (Hartley–Sturm) and triangulate_views (N-view), both
  refined by Gauss–Newton on the pixel reprojection error, and
  triangulate_rays (N-view on unit rays: rays at and beyond 90 degrees).
"""
from __future__ import annotations

import enum
from typing import NamedTuple, Sequence

import numpy as np

from rigcal.calib import _validation as check
from rigcal.calib.models import model_info, project, unproject
from rigcal.errors import InputError

#: Default smallest angle (rad) between two viewing rays for a determined depth.
#: Below it the point is (numerically) at infinity; callers who know their noise
#: should pass a larger value (relative depth error ~ (pixel noise / f) / angle).
DEFAULT_MIN_PARALLAX_RAD = 1e-6


class TriangulationStatus(enum.IntEnum):
    """Per-point outcome of a triangulation."""

    OK = 0
    BEHIND_CAMERA = 1   # the point found lies at depth <= 0 in an observing camera
    PARALLEL_RAYS = 2   # rays (nearly) parallel: depth undetermined; point is NaN
    TOO_FEW_VIEWS = 3   # fewer than two views observe the point; point is NaN


class Triangulation(NamedTuple):
    """Triangulated points with a status each.

    points               (..., 3)  in the cameras' common (world) frame; NaN where
                                   status is PARALLEL_RAYS or TOO_FEW_VIEWS (kept, for
                                   inspection, where it is BEHIND_CAMERA)
    status               (...)     int8 values of TriangulationStatus
    reprojection_error   (...)     RMS over observing views of |projection - observation|,
                                   in the observations' units (px for pixels)
    """

    points: np.ndarray
    status: np.ndarray
    reprojection_error: np.ndarray

    @property
    def ok(self) -> np.ndarray:
        """(...) bool: status is OK."""
        return self.status == TriangulationStatus.OK


# ------------------------------------------------------------------ validation

def _projections(value, argument: str, count: int | None = None) -> np.ndarray:
    P = check.float_array(value, argument)
    if P.ndim != 3 or P.shape[1:] != (3, 4) or (count is not None and P.shape[0] != count):
        expected = f"({count}, 3, 4)" if count is not None else "(V, 3, 4)"
        raise InputError(f"must have shape {expected}, got {P.shape}", source=argument)
    check.finite(P, argument)
    if np.any(np.abs(np.linalg.det(P[:, :, :3])) < 1e-300):
        raise InputError("a left 3x3 block is singular: not a finite camera", source=argument)
    return P


def _observations(value, argument: str, *, allow_nan: bool) -> np.ndarray:
    x = check.float_array(value, argument)
    if x.ndim < 1 or x.shape[-1] != 2:
        raise InputError(f"must have shape (..., 2), got {x.shape}", source=argument)
    if not allow_nan:
        check.finite(x, argument)
    elif np.any(np.isinf(x)):
        raise InputError("contains infinite values (use NaN for 'not observed')",
                         source=argument)
    return x


def _same_shape(a: np.ndarray, a_name: str, b: np.ndarray, b_name: str) -> None:
    if a.shape != b.shape:
        raise InputError(f"has shape {b.shape} but {a_name} has {a.shape}", source=b_name)


# ------------------------------------------------------------------ geometry helpers

def _homogeneous(x: np.ndarray) -> np.ndarray:
    return np.concatenate([x, np.ones(x.shape[:-1] + (1,))], axis=-1)


def _cross_matrix(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def fundamental_from_projections(P0, P1) -> np.ndarray:
    """F (3, 3) with x1^T F x0 = 0 for cameras P0, P1 (3, 4) (HZ §9.2.2, eq. 9.1):
    F = [e1]x P1 P0^+, e1 = P1 C0, C0 the centre of camera 0.  Unit Frobenius norm."""
    P0 = check.shaped(P0, "P0", (3, 4))
    P1 = check.shaped(P1, "P1", (3, 4))
    centre0 = np.linalg.svd(P0)[2][-1]
    F = _cross_matrix(P1 @ centre0) @ P1 @ np.linalg.pinv(P0)
    return F / np.linalg.norm(F)


def _centres_and_directions(P: np.ndarray, x: np.ndarray):
    """Centres (V, 3) and unit forward ray directions (V, ..., 3) of observations
    x (V, ..., 2) for finite cameras P (V, 3, 4): d ~ sign(det M) M^-1 [x; 1]."""
    M = P[:, :, :3]
    inverse = np.linalg.inv(M)
    centres = -np.einsum("vij,vj->vi", inverse, P[:, :, 3])
    signs = np.sign(np.linalg.det(M))
    extra = (None,) * (x.ndim - 2)
    directions = np.einsum("v...ij,v...j->v...i", inverse[(slice(None),) + extra],
                           _homogeneous(x)) * signs[(slice(None),) + extra + (None,)]
    return centres, directions / np.linalg.norm(directions, axis=-1, keepdims=True)


def _max_parallax(directions: np.ndarray) -> np.ndarray:
    """Largest angle (rad) between observing rays, directions (V, ..., 3) with NaN
    rows for unobserved views -> (...); NaN where fewer than two views observe."""
    cosines = np.einsum("a...i,b...i->ab...", directions, directions)
    with np.errstate(invalid="ignore"):
        smallest = np.nanmin(np.where(np.isnan(cosines), np.inf, cosines), axis=(0, 1))
    smallest = np.where(np.isinf(smallest), np.nan, smallest)
    # arccos is ill-conditioned near 1; atan2 of |cross| and dot would be better per
    # pair, but the threshold is tiny and compared once, so clip suffices.
    return np.arccos(np.clip(smallest, -1.0, 1.0))


def _depths(P: np.ndarray, points_h: np.ndarray) -> np.ndarray:
    """Signed depths (V, ...) of homogeneous points (..., 4) in cameras P (V, 3, 4)."""
    w = np.einsum("vj,...j->v...", P[:, 2, :], points_h)
    signs = np.sign(np.linalg.det(P[:, :, :3]))
    return w * points_h[..., 3] * signs.reshape((-1,) + (1,) * (points_h.ndim - 1))


def _reproject(P: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Projections (V, ..., 2) of points (..., 3) by cameras P (V, 3, 4)."""
    image = np.einsum("vij,...j->v...i", P, _homogeneous(points))
    with np.errstate(divide="ignore", invalid="ignore"):
        return image[..., :2] / image[..., 2:]


def _rms_over_views(residuals: np.ndarray) -> np.ndarray:
    """residuals (V, ..., 2) with NaN for unobserved views -> RMS norm (...)."""
    squared = np.sum(residuals**2, axis=-1)
    counted = np.isfinite(squared)
    count = np.sum(counted, axis=0)
    total = np.sum(np.where(counted, squared, 0.0), axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(count > 0, np.sqrt(total / np.maximum(count, 1)), np.nan)


# ------------------------------------------------------------------ linear N-view

def _linear_homogeneous(P: np.ndarray, x: np.ndarray) -> np.ndarray:
    """HZ §12.2 homogeneous DLT.  P (V, 3, 4), x (V, ..., 2) NaN = unobserved
    -> homogeneous points (..., 4), unit norm.  Each view's two rows are scaled to
    unit norm so that no camera dominates by the scale of its P."""
    observed = np.all(np.isfinite(x), axis=-1)
    x = np.where(observed[..., None], x, 0.0)
    extra = (None,) * (x.ndim - 2)
    rows_u = x[..., :1] * P[(slice(None),) + extra + (2,)] - P[(slice(None),) + extra + (0,)]
    rows_v = x[..., 1:] * P[(slice(None),) + extra + (2,)] - P[(slice(None),) + extra + (1,)]
    rows = np.concatenate([rows_u, rows_v], axis=0)              # (2V, ..., 4)
    rows = rows / np.linalg.norm(rows, axis=-1, keepdims=True)
    rows = rows * np.concatenate([observed, observed], axis=0)[..., None]
    A = np.moveaxis(rows, 0, -2)                                 # (..., 2V, 4)
    return np.linalg.svd(A, full_matrices=False)[2][..., -1, :]


def _finish(P, x, points_h, min_parallax_rad) -> Triangulation:
    """Points, statuses and reprojection errors from homogeneous solutions (..., 4)."""
    observed = np.all(np.isfinite(x), axis=-1)
    _, directions = _centres_and_directions(P, np.where(observed[..., None], x, 0.0))
    directions = np.where(observed[..., None], directions, np.nan)
    parallax = _max_parallax(directions)
    depths = _depths(P, points_h)
    status = np.full(parallax.shape, TriangulationStatus.OK, dtype=np.int8)
    behind = np.any(observed & ~(depths > 0), axis=0)
    status[behind] = TriangulationStatus.BEHIND_CAMERA
    status[~(parallax >= min_parallax_rad)] = TriangulationStatus.PARALLEL_RAYS
    status[np.sum(observed, axis=0) < 2] = TriangulationStatus.TOO_FEW_VIEWS
    with np.errstate(divide="ignore", invalid="ignore"):
        points = points_h[..., :3] / points_h[..., 3:]
    undetermined = status >= TriangulationStatus.PARALLEL_RAYS
    points = np.where(undetermined[..., None], np.nan, points)
    error = _rms_over_views(_reproject(P, points) - x)
    return Triangulation(points, status, error)


def triangulate_linear(observations, P, *,
                       min_parallax_rad: float = DEFAULT_MIN_PARALLAX_RAD) -> Triangulation:
    """N-view linear triangulation (HZ §12.2, homogeneous DLT).

    observations  (V, ..., 2)  image coordinates in view v; NaN = not observed there
    P             (V, 3, 4)    finite cameras K [R | t] mapping world to those coordinates
    Returns Triangulation over (...).  Status PARALLEL_RAYS uses the ray angle,
    which is metric only when P = K [R | t] with a Euclidean world frame.
    """
    x = _observations(observations, "observations", allow_nan=True)
    if x.ndim < 2:
        raise InputError(f"must have shape (V, ..., 2), got {x.shape}", source="observations")
    P = _projections(P, "P", x.shape[0])
    return _finish(P, x, _linear_homogeneous(P, x), min_parallax_rad)


def triangulate_midpoint(observations0, observations1, P0, P1) -> np.ndarray:
    """Midpoint of the common perpendicular of the two rays (a baseline method).

    observations0/1 (..., 2), P0/P1 (3, 4) finite metric cameras.  Returns (..., 3),
    NaN for parallel rays.
    """
    x0 = _observations(observations0, "observations0", allow_nan=False)
    x1 = _observations(observations1, "observations1", allow_nan=False)
    _same_shape(x0, "observations0", x1, "observations1")
    P = _projections(np.stack([check.shaped(P0, "P0", (3, 4)),
                               check.shaped(P1, "P1", (3, 4))]), "P")
    centres, d = _centres_and_directions(P, np.stack([x0, x1]))
    baseline = centres[1] - centres[0]
    # Minimize |c0 + s d0 - c1 - u d1|^2 over s, u: a 2x2 system per point.
    b = np.sum(d[0] * d[1], axis=-1)
    p, q = baseline @ np.moveaxis(d[0], -1, 0), baseline @ np.moveaxis(d[1], -1, 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        denominator = 1.0 - b**2
        s = np.where(denominator > 1e-15, (p - b * q) / denominator, np.nan)
        u = np.where(denominator > 1e-15, (b * p - q) / denominator, np.nan)
    return 0.5 * (centres[0] + s[..., None] * d[0] + centres[1] + u[..., None] * d[1])


# ------------------------------------------------------------------ Hartley–Sturm

def _polymul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched polynomial product; coefficients (n, i) and (n, j) lowest order first."""
    out = np.zeros((a.shape[0], a.shape[1] + b.shape[1] - 1))
    for i in range(a.shape[1]):
        out[:, i:i + b.shape[1]] += a[:, i:i + 1] * b
    return out


def _real_roots(coefficients: np.ndarray) -> np.ndarray:
    """Real parts of the roots of each row's polynomial (n, 7), lowest order first,
    grouped by effective degree for batched companion-matrix eigenvalues.
    Returns (n, 6) with NaN where a row has fewer roots."""
    n, size = coefficients.shape
    roots = np.full((n, size - 1), np.nan)
    scale = np.abs(coefficients).max(axis=1, keepdims=True)
    # A negligible leading coefficient only carries a huge root, which the
    # t -> infinity candidate of _best_parameter stands for: drop it.
    significant = np.abs(coefficients) > 1e-13 * np.where(scale > 0, scale, 1.0)
    highest = size - 1 - np.argmax(significant[:, ::-1], axis=1)
    degree = np.where(significant.any(axis=1), highest, 0)
    for d in range(1, size):
        rows = np.flatnonzero(degree == d)
        if rows.size == 0:
            continue
        monic = coefficients[rows, :d] / coefficients[rows, d:d + 1]
        companion = np.zeros((rows.size, d, d))
        companion[:, 1:, :-1] = np.eye(d - 1)
        companion[:, :, -1] = -monic
        roots[rows, :d] = np.linalg.eigvals(companion).real
    return roots


def _epipole_frame(x: np.ndarray, epipole: np.ndarray):
    """HZ Alg. 12.1 steps (i)-(iii) for one image: translation T taking x (n, 2) to the
    origin, rotation R taking the epipole to (1, 0, f).  Returns T, R (n, 3, 3), f (n,),
    and a mask of points at the epipole (direction undefined)."""
    n = x.shape[0]
    T = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    T[:, :2, 2] = -x
    e = T @ epipole
    norm = np.hypot(e[:, 0], e[:, 1])
    at_epipole = norm <= 1e-12 * np.maximum(np.abs(e[:, 2]), 1e-300)
    norm = np.where(at_epipole, 1.0, norm)
    c, s, f = e[:, 0] / norm, e[:, 1] / norm, e[:, 2] / norm
    R = np.zeros((n, 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, s, -s, c, 1.0
    return T, R, f, at_epipole


def _closest_to_origin(line: np.ndarray) -> np.ndarray:
    """Point (n, 3) of each line (n, 3) (lambda, mu, nu) nearest the origin:
    (-lambda nu, -mu nu, lambda^2 + mu^2) (HZ Alg. 12.1 step (x))."""
    lam, mu, nu = line.T
    return np.stack([-lam * nu, -mu * nu, lam**2 + mu**2], axis=-1)


def _hartley_sturm_rows(x0: np.ndarray, x1: np.ndarray, F: np.ndarray):
    """HZ Algorithm 12.1 on rows x0, x1 (n, 2) -> corrected (n, 2), (n, 2), at_epipole (n,)."""
    _, _, Vt = np.linalg.svd(F)
    epipole0 = Vt[-1]                       # F e0 = 0
    epipole1 = np.linalg.svd(F.T)[2][-1]    # F^T e1 = 0
    T0, R0, f0, at0 = _epipole_frame(x0, epipole0)
    T1, R1, f1, at1 = _epipole_frame(x1, epipole1)
    # Step (iv): F <- R1 T1^-T F T0^-1 R0^T, of the form of HZ eq. (12.3).
    Fn = R1 @ np.swapaxes(np.linalg.inv(T1), 1, 2) @ F @ np.linalg.inv(T0) @ np.swapaxes(R0, 1, 2)
    a, b, c, d = Fn[:, 1, 1], Fn[:, 1, 2], Fn[:, 2, 1], Fn[:, 2, 2]
    roots = _real_roots(_sextic(a, b, c, d, f0, f1))
    t = _best_parameter(roots, a, b, c, d, f0, f1)
    finite = np.isfinite(t)
    tf = np.where(finite, t, 0.0)
    # Step (x): epipolar lines for t (or t -> infinity), then their points nearest the origin.
    line0 = np.where(finite[:, None], np.stack([tf * f0, np.ones_like(tf), -tf], -1),
                     np.stack([f0, np.zeros_like(tf), -np.ones_like(tf)], -1))
    line1 = np.where(finite[:, None],
                     np.stack([-f1 * (c * tf + d), a * tf + b, c * tf + d], -1),
                     np.stack([-f1 * c, a, c], -1))
    corrected0 = _back(T0, R0, _closest_to_origin(line0))
    corrected1 = _back(T1, R1, _closest_to_origin(line1))
    return corrected0, corrected1, at0 | at1


def _sextic(a, b, c, d, f0, f1) -> np.ndarray:
    """HZ eq. (12.7): g(t) = t((at+b)^2 + f1^2(ct+d)^2)^2 - (ad-bc)(1+f0^2 t^2)^2 (at+b)(ct+d).
    Returns (n, 7) coefficients, lowest order first."""
    p1, p2 = np.stack([b, a], -1), np.stack([d, c], -1)
    q = _polymul(p1, p1) + (f1**2)[:, None] * _polymul(p2, p2)
    term1 = _polymul(np.tile([0.0, 1.0], (len(a), 1)), _polymul(q, q))        # degree 5
    one_plus = np.stack([np.ones_like(f0), np.zeros_like(f0), f0**2], -1)
    term2 = (a * d - b * c)[:, None] * _polymul(_polymul(one_plus, one_plus), _polymul(p1, p2))
    return np.concatenate([term1, np.zeros((len(a), 1))], axis=1) - term2


def _best_parameter(roots, a, b, c, d, f0, f1) -> np.ndarray:
    """The root (n,) of least cost s(t) (HZ eq. 12.5), or inf when t -> infinity wins."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = roots
        a_, b_, c_, d_ = a[:, None], b[:, None], c[:, None], d[:, None]
        lines = (a_ * t + b_)**2 + (f1**2)[:, None] * (c_ * t + d_)**2
        cost = t**2 / (1 + (f0**2)[:, None] * t**2) + (c_ * t + d_)**2 / lines
        cost = np.where(np.isfinite(cost), cost, np.inf)
        cost_infinity = 1.0 / f0**2 + c**2 / (a**2 + f1**2 * c**2)
        cost_infinity = np.where(np.isfinite(cost_infinity), cost_infinity, np.inf)
    best = np.argmin(cost, axis=1)
    rows = np.arange(len(a))
    at_infinity = cost_infinity < cost[rows, best]
    return np.where(at_infinity, np.inf, t[rows, best])


def _back(T: np.ndarray, R: np.ndarray, point_h: np.ndarray) -> np.ndarray:
    """x = T^-1 R^T x'' (HZ Alg. 12.1 step (xi)); (n, 3, 3), (n, 3) -> (n, 2)."""
    x = np.einsum("nij,nj->ni", np.linalg.inv(T) @ np.swapaxes(R, 1, 2), point_h)
    with np.errstate(divide="ignore", invalid="ignore"):
        return x[:, :2] / x[:, 2:]


def hartley_sturm_correction(observations0, observations1, F):
    """Optimal correction (HZ Algorithm 12.1; Hartley & Sturm 1997, Personnaz ref. [2]).

    observations0/1 (..., 2) in images 0 and 1, F (3, 3) with x1^T F x0 = 0.
    Returns (corrected0, corrected1), each (..., 2): the pair satisfying the
    epipolar constraint exactly that minimizes the sum of squared image distances
    |x0 - corrected0|^2 + |x1 - corrected1|^2 (global minimum over the real roots
    of the degree-6 polynomial, and t -> infinity).  An observation exactly at
    its epipole has no defined epipolar line; triangulate_two_view reports such
    points as PARALLEL_RAYS.
    """
    x0 = _observations(observations0, "observations0", allow_nan=False)
    x1 = _observations(observations1, "observations1", allow_nan=False)
    _same_shape(x0, "observations0", x1, "observations1")
    F = check.shaped(F, "F", (3, 3))
    corrected0, corrected1, _ = _hartley_sturm_rows(x0.reshape(-1, 2), x1.reshape(-1, 2), F)
    return corrected0.reshape(x0.shape), corrected1.reshape(x1.shape)


def triangulate_two_view(observations0, observations1, P0, P1, *,
                         min_parallax_rad: float = DEFAULT_MIN_PARALLAX_RAD) -> Triangulation:
    """Optimal two-view triangulation (Hartley & Sturm 1997; HZ §12.5).

    observations0/1 (..., 2)  image coordinates (pixels of pinhole cameras, or
                              normalized coordinates with P = [R | t])
    P0, P1          (3, 4)    finite cameras K [R | t] (world -> those coordinates)
    The observations are corrected by hartley_sturm_correction with F of the
    pair, then the corrected rays (which meet exactly) are intersected by DLT.
    The result minimizes the reprojection error in the observations' units.
    Returns Triangulation over (...).
    """
    x0 = _observations(observations0, "observations0", allow_nan=False)
    x1 = _observations(observations1, "observations1", allow_nan=False)
    _same_shape(x0, "observations0", x1, "observations1")
    P = _projections(np.stack([check.shaped(P0, "P0", (3, 4)),
                               check.shaped(P1, "P1", (3, 4))]), "P")
    F = fundamental_from_projections(P[0], P[1])
    c0, c1, at_epipole = _hartley_sturm_rows(x0.reshape(-1, 2), x1.reshape(-1, 2), F)
    points_h = _linear_homogeneous(P, np.stack([c0, c1]))
    result = _finish(P, np.stack([x0.reshape(-1, 2), x1.reshape(-1, 2)]), points_h,
                     min_parallax_rad)
    status = result.status.copy()
    status[at_epipole] = TriangulationStatus.PARALLEL_RAYS
    points = np.where(at_epipole[:, None], np.nan, result.points)
    return Triangulation(points.reshape(x0.shape[:-1] + (3,)),
                         status.reshape(x0.shape[:-1]),
                         result.reprojection_error.reshape(x0.shape[:-1]))


# ------------------------------------------------------------------ any camera model

class _Camera(NamedTuple):
    model: str
    params: np.ndarray
    R: np.ndarray   # cam_from_world
    t: np.ndarray


def _cameras(models: Sequence[str], params: Sequence, R_cam_from_world,
             t_cam_from_world) -> list[_Camera]:
    count = len(models)
    if len(params) != count:
        raise InputError(f"has {len(params)} entries for {count} models", source="params")
    R = check.float_array(R_cam_from_world, "R_cam_from_world")
    t = check.float_array(t_cam_from_world, "t_cam_from_world")
    if R.shape != (count, 3, 3):
        raise InputError(f"must have shape ({count}, 3, 3), got {R.shape}",
                         source="R_cam_from_world")
    if t.shape != (count, 3):
        raise InputError(f"must have shape ({count}, 3), got {t.shape}",
                         source="t_cam_from_world")
    check.finite(t, "t_cam_from_world")
    cameras = []
    for v, (model, values) in enumerate(zip(models, params)):
        info = model_info(model)
        values = check.float_array(values, "params")
        if values.shape != (info.num_params,):
            raise InputError(f"model {info.name!r} takes {info.num_params} parameters, got "
                             f"shape {values.shape}", source="params", field=f"[{v}]")
        check.finite(values, "params")
        cameras.append(_Camera(info.name, values, check.rotation(R[v], "R_cam_from_world"), t[v]))
    return cameras


def _pinhole_part(camera: _Camera) -> np.ndarray:
    """K (3, 3) from the first four parameters (always fx, fy, cx, cy)."""
    fx, fy, cx, cy = camera.params[:4]
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _undistorted(camera: _Camera, pixels: np.ndarray) -> np.ndarray:
    """Pixels (n, 2) -> 'undistorted pixels' K_pinhole (x, y, 1) (n, 2); NaN stays NaN,
    and so do rays at or beyond 90 degrees (a wide-angle model's), which have none."""
    rays = unproject(np.where(np.isfinite(pixels), pixels, 0.0), camera.model, camera.params)
    with np.errstate(all="ignore"):  # unit rays of the wide-angle models: to (x, y, 1)
        rays = np.where(rays[:, 2:] > 0, rays / rays[:, 2:], np.nan)
    rays = np.where(np.isfinite(pixels).all(axis=1)[:, None], rays, np.nan)
    return (rays @ _pinhole_part(camera).T)[:, :2]


def _pinhole_projection(camera: _Camera) -> np.ndarray:
    return _pinhole_part(camera) @ np.column_stack([camera.R, camera.t])


def _refine(points: np.ndarray, pixels: np.ndarray, cameras: list[_Camera],
            iterations: int) -> np.ndarray:
    """Per-point Levenberg-damped Gauss–Newton on the pixel reprojection error.
    points (n, 3) world, pixels (V, n, 2) NaN = unobserved.  Returns (n, 3)."""
    observed = np.all(np.isfinite(pixels), axis=-1)
    damping = np.full(len(points), 1e-6)

    def evaluate(X, gradients):
        cost = np.zeros(len(X))
        normal, gradient = np.zeros((len(X), 3, 3)), np.zeros((len(X), 3))
        for v, camera in enumerate(cameras):
            in_cam = X @ camera.R.T + camera.t
            if gradients:
                projection = project(in_cam, camera.model, camera.params, get_gradients=True)
                J = projection.dpixels_dpoints @ camera.R           # (n, 2, 3)
                residual = projection.pixels - pixels[v]
            else:
                residual = project(in_cam, camera.model, camera.params) - pixels[v]
            weight = observed[v]
            residual = np.where(weight[:, None], residual, 0.0)
            cost += np.where(weight, np.sum(residual**2, axis=1), 0.0)
            if gradients:
                J = np.where(weight[:, None, None], J, 0.0)
                normal += np.einsum("nki,nkj->nij", J, J)
                gradient += np.einsum("nki,nk->ni", J, residual)
        return np.where(np.isfinite(cost), cost, np.inf), normal, gradient

    usable = np.all(np.isfinite(points), axis=1)
    X = np.where(usable[:, None], points, 0.0)
    cost, normal, gradient = evaluate(X, True)
    for _ in range(iterations):
        # Marquardt: scale the diagonal; the 1e-12 keeps unobserved directions solvable.
        diagonal = np.diagonal(normal, axis1=1, axis2=2)[:, None, :] * np.eye(3) + 1e-12 * np.eye(3)
        system = normal + damping[:, None, None] * diagonal
        step = -np.linalg.solve(system, gradient[..., None])[..., 0]
        candidate = X + step
        new_cost, new_normal, new_gradient = evaluate(candidate, True)
        better = (new_cost < cost) & usable
        X = np.where(better[:, None], candidate, X)
        cost = np.where(better, new_cost, cost)
        normal = np.where(better[:, None, None], new_normal, normal)
        gradient = np.where(better[:, None], new_gradient, gradient)
        damping = np.where(better, np.maximum(damping / 10, 1e-12), damping * 10)
    return np.where(usable[:, None], X, np.nan)


def _finish_models(points, pixels, cameras, rays_status) -> Triangulation:
    """Status from depths in each camera (after refinement) and pixel RMS."""
    observed = np.all(np.isfinite(pixels), axis=-1)
    status = rays_status.copy()
    residuals, depths = [], []
    for v, camera in enumerate(cameras):
        in_cam = points @ camera.R.T + camera.t
        depths.append(in_cam[:, 2])
        residuals.append(np.where(observed[v][:, None],
                                  project(in_cam, camera.model, camera.params) - pixels[v],
                                  np.nan))
    behind = np.any(observed & ~(np.array(depths) > 0), axis=0)
    status[(status == TriangulationStatus.OK) & behind] = TriangulationStatus.BEHIND_CAMERA
    error = _rms_over_views(np.array(residuals))
    return Triangulation(points, status, error)


def _views_input(pixels, models, params, R_cam_from_world, t_cam_from_world):
    """(cameras, pixels (V, n, 2), the points' shape (...)) of an N-view triangulation's
    arguments (triangulate_views'), checked."""
    x = _observations(pixels, "pixels", allow_nan=True)
    if x.ndim < 2 or x.shape[0] != len(models):
        raise InputError(f"must have shape ({len(models)}, ..., 2), got {x.shape}",
                         source="pixels")
    cameras = _cameras(models, params, R_cam_from_world, t_cam_from_world)
    return cameras, x.reshape(len(cameras), -1, 2), x.shape[1:-1]


def triangulate_views(pixels, *, models: Sequence[str], params: Sequence,
                      R_cam_from_world, t_cam_from_world, refine_iterations: int = 10,
                      min_parallax_rad: float = DEFAULT_MIN_PARALLAX_RAD) -> Triangulation:
    """N-view triangulation for cameras of any registered model.

    pixels            (V, ..., 2)  observations; NaN = not observed in that view
    models, params    V model names and V parameter vectors
    R_cam_from_world  (V, 3, 3), t_cam_from_world (V, 3)
    Pixels are unprojected to undistorted pinhole coordinates, triangulated
    linearly (HZ §12.2), then refined per point by Gauss–Newton on the true
    pixel reprojection error (refine_iterations steps; 0 = linear only).
    Returns Triangulation over (...), points in the world frame, error in px.
    """
    cameras, flat, shape = _views_input(pixels, models, params, R_cam_from_world,
                                        t_cam_from_world)
    undistorted = np.stack([_undistorted(c, flat[v]) for v, c in enumerate(cameras)])
    P = np.stack([_pinhole_projection(c) for c in cameras])
    linear = _finish(P, undistorted, _linear_homogeneous(P, undistorted), min_parallax_rad)
    result = _models_result(linear, flat, cameras, refine_iterations, (flat.shape[1],))
    wide = _without_pinhole_coordinates(flat, undistorted)
    if wide.any():
        result = _merged(result, wide, triangulate_rays(
            flat[:, wide], models=models, params=params, R_cam_from_world=R_cam_from_world,
            t_cam_from_world=t_cam_from_world, refine_iterations=refine_iterations,
            min_parallax_rad=min_parallax_rad))
    return _reshaped(result, shape)


def _without_pinhole_coordinates(flat: np.ndarray, undistorted: np.ndarray) -> np.ndarray:
    """(n,) bool: points observed in some view (flat (V, n, 2) finite) whose pixel has no
    pinhole coordinates there (undistorted (V, n, 2) NaN: a ray at or beyond 90 degrees
    from the axis, which only a wide-angle model images)."""
    return np.any(np.isfinite(flat).all(axis=-1) & ~np.isfinite(undistorted).all(axis=-1),
                  axis=0)


def _merged(result: Triangulation, where: np.ndarray, rays: Triangulation) -> Triangulation:
    """result (n,) with its points `where` (n,) replaced by triangulate_rays' (where.sum(),)."""
    points, status = result.points.copy(), result.status.copy()
    error = result.reprojection_error.copy()
    points[where], status[where], error[where] = rays.points, rays.status, \
        rays.reprojection_error
    return Triangulation(points, status, error)


def _reshaped(result: Triangulation, shape: tuple) -> Triangulation:
    return Triangulation(result.points.reshape(shape + (3,)), result.status.reshape(shape),
                         result.reprojection_error.reshape(shape))


def _unit_rays_in_world(camera: _Camera, pixels: np.ndarray) -> np.ndarray:
    """Pixels (n, 2) -> unit rays (n, 3) in the world frame; NaN rows where a pixel is
    NaN or the model cannot invert it.  Any direction, z <= 0 included."""
    rays = unproject(np.where(np.isfinite(pixels), pixels, 0.0), camera.model, camera.params)
    rays = np.where(np.isfinite(pixels).all(axis=1)[:, None], rays, np.nan)
    return (rays / np.linalg.norm(rays, axis=1, keepdims=True)) @ camera.R


def _nearest_to_rays(centres: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """The point (n, 3) nearest, in the least-squares sense, to the rays of centres
    (V, 3) and unit directions (V, n, 3) (NaN = unobserved): sum_v (I - d d^T)(X - c_v) = 0
    (the N-view midpoint); NaN where the system is singular (parallel rays)."""
    observed = np.all(np.isfinite(directions), axis=-1)
    d = np.where(observed[..., None], directions, 0.0)
    projector = observed[..., None, None] * np.eye(3) - np.einsum("vni,vnj->vnij", d, d)
    A = projector.sum(axis=0)                                   # (n, 3, 3)
    b = np.einsum("vnij,vj->ni", projector, centres)
    solvable = np.linalg.cond(A) < 1e12
    safe = np.where(solvable[:, None, None], A, np.eye(3))
    return np.where(solvable[:, None], np.linalg.solve(safe, b[..., None])[..., 0], np.nan)


def triangulate_rays(pixels, *, models: Sequence[str], params: Sequence, R_cam_from_world,
                     t_cam_from_world, refine_iterations: int = 10,
                     min_parallax_rad: float = DEFAULT_MIN_PARALLAX_RAD) -> Triangulation:
    """N-view triangulation on the cameras' unit rays, for rays at and beyond 90 degrees
    from an axis (wide-angle models), which have no pinhole coordinates.

    pixels            (V, ..., 2)  observations; NaN = not observed in that view
    models, params    V model names and V parameter vectors
    R_cam_from_world  (V, 3, 3), t_cam_from_world (V, 3)
    The point nearest to the rays (least squares over their perpendicular distances),
    then Gauss–Newton on the true pixel error (as triangulate_views).  BEHIND_CAMERA
    means the point lies on the far side of an observing camera's ray (not z <= 0).
    Returns Triangulation over (...), points in the world frame, error in px.
    """
    cameras, flat, shape = _views_input(pixels, models, params, R_cam_from_world,
                                        t_cam_from_world)
    directions = np.stack([_unit_rays_in_world(c, flat[v]) for v, c in enumerate(cameras)])
    centres = np.stack([-c.R.T @ c.t for c in cameras])
    observed = np.all(np.isfinite(directions), axis=-1)
    status = np.full(flat.shape[1], TriangulationStatus.OK, dtype=np.int8)
    status[~(_max_parallax(directions) >= min_parallax_rad)] = TriangulationStatus.PARALLEL_RAYS
    status[observed.sum(axis=0) < 2] = TriangulationStatus.TOO_FEW_VIEWS
    points = _nearest_to_rays(centres, directions)
    points[status != TriangulationStatus.OK] = np.nan
    if refine_iterations > 0:
        points = _refine(points, flat, cameras, refine_iterations)
    along = np.einsum("vni,vni->vn", directions, points[None] - centres[:, None])
    behind = np.any(observed & ~(np.where(observed, along, 1.0) > 0), axis=0)
    status[(status == TriangulationStatus.OK) & behind] = TriangulationStatus.BEHIND_CAMERA
    residuals = np.stack([np.where(observed[v][:, None],
                                   project(points @ c.R.T + c.t, c.model, c.params) - flat[v],
                                   np.nan) for v, c in enumerate(cameras)])
    return Triangulation(points.reshape(shape + (3,)), status.reshape(shape),
                         _rms_over_views(residuals).reshape(shape))


def _models_result(linear: Triangulation, flat_pixels, cameras, refine_iterations, shape):
    points = linear.points
    if refine_iterations > 0:
        points = _refine(points, flat_pixels, cameras, refine_iterations)
    rays_status = np.where(linear.status == TriangulationStatus.BEHIND_CAMERA,
                           TriangulationStatus.OK, linear.status).astype(np.int8)
    result = _finish_models(points, flat_pixels, cameras, rays_status)
    return Triangulation(result.points.reshape(shape + (3,)), result.status.reshape(shape),
                         result.reprojection_error.reshape(shape))


def triangulate_pair(pixels0, pixels1, *, model0: str, params0, model1: str, params1,
                     R_cam1_from_cam0, t_cam1_from_cam0, refine_iterations: int = 5,
                     min_parallax_rad: float = DEFAULT_MIN_PARALLAX_RAD) -> Triangulation:
    """Two-view triangulation for cameras of any registered model (a stereo rig).

    pixels0, pixels1  (..., 2)  matched pixels in cameras 0 and 1
    R_cam1_from_cam0 (3, 3), t_cam1_from_cam0 (3,)
    Pixels are unprojected and mapped through each camera's pinhole part
    K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], where Hartley–Sturm is exactly
    optimal for pinhole cameras; for distorted models a few Gauss–Newton steps
    on the true pixel error follow.  Returns Triangulation over (...), points in
    camera 0's frame, error in px.
    """
    x0 = _observations(pixels0, "pixels0", allow_nan=False)
    x1 = _observations(pixels1, "pixels1", allow_nan=False)
    _same_shape(x0, "pixels0", x1, "pixels1")
    cameras = _cameras([model0, model1], [params0, params1],
                       np.stack([np.eye(3), check.shaped(R_cam1_from_cam0, "R_cam1_from_cam0",
                                                         (3, 3))]),
                       np.stack([np.zeros(3), check.shaped(t_cam1_from_cam0, "t_cam1_from_cam0",
                                                           (3,))]))
    if not np.linalg.norm(cameras[1].t) > 0:
        raise InputError("baseline is zero: a pair with one centre cannot triangulate",
                         source="t_cam1_from_cam0")
    flat = np.stack([x0.reshape(-1, 2), x1.reshape(-1, 2)])
    for v, c in enumerate(cameras):   # any direction, beyond 90 degrees included
        if not np.all(np.isfinite(_unit_rays_in_world(c, flat[v]))):
            raise InputError("some pixels cannot be unprojected by their model",
                             source=f"pixels{v}")
    undistorted = np.stack([_undistorted(c, flat[v]) for v, c in enumerate(cameras)])
    wide = _without_pinhole_coordinates(flat, undistorted)
    P = np.stack([_pinhole_projection(c) for c in cameras])
    optimal = triangulate_two_view(undistorted[0, ~wide], undistorted[1, ~wide], P[0], P[1],
                                   min_parallax_rad=min_parallax_rad)
    result = _models_result(optimal, flat[:, ~wide], cameras, refine_iterations,
                            (int((~wide).sum()),))
    if wide.any():   # Hartley-Sturm needs pinhole coordinates: these go by their rays
        n = flat.shape[1]
        full = Triangulation(np.full((n, 3), np.nan), np.zeros(n, np.int8), np.full(n, np.nan))
        result = _merged(_merged(full, ~wide, result), wide, triangulate_rays(
            flat[:, wide], models=[model0, model1], params=[params0, params1],
            R_cam_from_world=np.stack([c.R for c in cameras]),
            t_cam_from_world=np.stack([c.t for c in cameras]),
            refine_iterations=refine_iterations, min_parallax_rad=min_parallax_rad))
    return _reshaped(result, x0.shape[:-1])
