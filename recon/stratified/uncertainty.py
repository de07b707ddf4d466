"""First-order uncertainty of the stratified reconstruction (seed 000 §2.3).

Seed 000 §2.3 propagates the uncertainty of the image points (0.1 to 1 px) to the
fundamental matrices: the estimate has no closed form, so the implicit function
theorem gives its Jacobian with respect to the measurements, and Sigma = J Sigma_x
J^T (details in its ref. [7]).  The pairwise version (7 parameters of F) is
recon.weak.fundamental.refine_fundamental's `covariance`.  Here the same
first-order propagation is applied to the final estimate of the N views, the
projective bundle adjustment (§2.5.2), and carried to what the paper computes
from it: the fundamental matrices of consecutive views, the cameras and the
reconstructed points, in the Euclidean frame.

At the minimum of the bundle cost sum |r(theta, x)|^2 (theta: 12 entries per
camera, 4 per point), the implicit function theorem gives
d theta / d x = -(J^T J)^+ J^T, so that for image noise of covariance sigma^2 I
    Sigma_theta = sigma^2 (J^T J)^+
(Gauss-Newton form, the one of ref. [7]).  J^T J is singular along the scale of
every camera and point and along the 15-dimensional projective gauge; the
quantities reported (F, Euclidean points and centres) are invariant under all of
them, so any generalized inverse gives the same first-order covariance.  It is
computed by the Schur complement on the 4x4 point blocks (Triggs et al. 2000
§6.1): S = U - sum_i W_i V_i^+ W_i^T, Sigma_cc = sigma^2 S^+, and each point's
parameters are p_i = A_i c + e_i with A_i = -V_i^+ W_i^T and independent e_i of
covariance sigma^2 V_i^+ (the null directions of known count are dropped
explicitly).  The Euclidean frame's collineation H is a function of the
estimate (e.g. the DLT of anchor points with known coordinates), differentiated
numerically, so the frame's own uncertainty is included.  Not included: the
noise of line segments (the orthogonality route's H is not covered here).
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np

from rigcal.calib.triangulation import fundamental_from_projections
from rigcal.errors import InputError
from rigcal.recon.stratified import geometry as geo
from rigcal.recon.stratified import projective as pj
from rigcal.recon.stratified import refinement
from rigcal.recon.stratified import upgrade

#: Central-difference step on the unit-norm camera and point vectors.
_STEP = 1e-6
#: Null directions of the reduced camera system: one scale per camera + the
#: 15-dimensional projective gauge (Hartley & Zisserman §18.1 counts the same).
_PROJECTIVE_GAUGE = 15


class Uncertainty(NamedTuple):
    """First-order covariances for image noise of sigma_px per coordinate.

    sigma_px      the noise used: given, or estimated from the bundle residuals
    fundamental   (V-1, 3, 3) F of consecutive views (pixels, unit norm, x1^T F x0 = 0)
    F_covariance  (V-1, 9, 9) covariance of F.ravel() (F scaled to unit norm, sign as given)
    points        (N, 3, 3) covariance of each Euclidean point (frame units^2), NaN
                  for outliers
    centres       (V, 3, 3) covariance of each Euclidean camera centre
    """

    sigma_px: float
    fundamental: np.ndarray
    F_covariance: np.ndarray
    points: np.ndarray
    centres: np.ndarray


class _Reduced(NamedTuple):
    """Sigma_cc (12V, 12V); A (T, 4, 12V); V_pinv (T, 4, 4) (without sigma^2)."""

    camera_covariance: np.ndarray
    A: np.ndarray
    V_pinv: np.ndarray


def _pinv_dropping(matrices: np.ndarray, null: int) -> np.ndarray:
    """Pseudo-inverse of symmetric (..., n, n) with its `null` smallest eigenvalues dropped."""
    values, vectors = np.linalg.eigh(matrices)
    inverse = np.zeros_like(values)
    inverse[..., null:] = 1.0 / values[..., null:]
    return np.einsum("...ik,...k,...jk->...ij", vectors, inverse, vectors)


def reduced_covariance(P: np.ndarray, X: np.ndarray, obs) -> _Reduced:
    """Schur-complement form of (J^T J)^+ (module doc) for normalized cameras P (V, 3, 4),
    points X (T, 4) and their observations (projective._Observations)."""
    views, points = len(P), len(X)
    _, Jc, Jp = refinement.bundle_blocks(P, X, obs)
    U = np.zeros((views, 12, 12))
    np.add.at(U, obs.view, Jc.transpose(0, 2, 1) @ Jc)
    V = np.zeros((points, 4, 4))
    np.add.at(V, obs.track, Jp.transpose(0, 2, 1) @ Jp)
    W = np.zeros((points, views, 12, 4))
    np.add.at(W, (obs.track, obs.view), Jc.transpose(0, 2, 1) @ Jp)
    W = W.reshape(points, 12 * views, 4)
    V_pinv = _pinv_dropping(V, 1)                       # the scale of each point
    Y = W @ V_pinv
    S = -np.einsum("nai,nbi->ab", Y, W)
    for v in range(views):
        S[12 * v:12 * v + 12, 12 * v:12 * v + 12] += U[v]
    S = 0.5 * (S + S.T)
    camera_covariance = _pinv_dropping(S, views + _PROJECTIVE_GAUGE)
    return _Reduced(camera_covariance, -Y.transpose(0, 2, 1), V_pinv)


def _numeric(function: Callable[[np.ndarray], np.ndarray], x: np.ndarray) -> np.ndarray:
    """Central differences (M, K) of function (M,) at x (K,)."""
    columns = []
    for k in range(len(x)):
        delta = np.zeros_like(x)
        delta[k] = _STEP
        columns.append((function(x + delta) - function(x - delta)) / (2 * _STEP))
    return np.column_stack(columns)


def _dehomogenized_jacobian(Y: np.ndarray) -> np.ndarray:
    """d pi(Y) / dY (N, 3, 4) for Y (N, 4), pi(Y) = Y[:3] / Y[3]."""
    D = np.zeros((len(Y), 3, 4))
    D[:, [0, 1, 2], [0, 1, 2]] = 1.0 / Y[:, 3:4]
    D[:, :, 3] = -Y[:, :3] / Y[:, 3:4]**2
    return D


def _frame_jacobians(H_of, cameras: np.ndarray, selected_X: np.ndarray):
    """dH/dc (16, 12V) and dH/dX_s (S, 16, 4) of the frame's collineation."""
    V12 = cameras.size

    def of_cameras(c):
        return H_of(c.reshape(cameras.shape), selected_X).ravel()

    def of_points(flat):
        return H_of(cameras, flat.reshape(selected_X.shape)).ravel()

    dH_dc = _numeric(of_cameras, cameras.ravel())
    dH_dX = _numeric(of_points, selected_X.ravel()).reshape(16, len(selected_X), 4)
    return dH_dc.reshape(16, V12), dH_dX.transpose(1, 0, 2)


def _euclidean_point_covariance(H, dH_dc, dH_dX, selected, X, reduced: _Reduced,
                                sigma2: float) -> np.ndarray:
    """(T, 3, 3) covariance of pi(H X_i) for every refined point (module doc)."""
    Y = X @ H.T
    d_pi = _dehomogenized_jacobian(Y)                           # (T, 3, 4)
    d_point = d_pi @ H                                          # d Xe_i / d X_i
    # d Xe_i / d vec(H) (T, 3, 16): d pi (T,3,4) times d(H X)/d vec(H) = I (x) X^T.
    d_H = np.einsum("tij,tk->tijk", d_pi, X).reshape(len(X), 3, 16)
    # Total camera direction: H through the cameras and through the selected points.
    D = dH_dc + np.einsum("sij,sjc->ic", dH_dX, reduced.A[selected])    # (16, 12V)
    G = d_H @ D + d_point @ reduced.A                          # (T, 3, 12V)
    covariance = G @ reduced.camera_covariance @ G.transpose(0, 2, 1)
    own = d_point.copy()
    through_frame = np.einsum("tij,sjk->stik", d_H, dH_dX)     # (S, T, 3, 4)
    for k, track in enumerate(selected):
        through_frame[k, track] += own[track]
        own[track] = 0.0
    covariance += own @ reduced.V_pinv @ own.transpose(0, 2, 1)
    for k, track in enumerate(selected):
        B = through_frame[k]
        covariance += B @ reduced.V_pinv[track] @ B.transpose(0, 2, 1)
    return sigma2 * covariance


def _centre(camera: np.ndarray, H: np.ndarray) -> np.ndarray:
    centre = np.linalg.svd(camera)[2][-1]
    Y = H @ centre
    return Y[:3] / Y[3]


def _centre_covariance(cameras, H, dH_dc, dH_dX, selected, reduced, sigma2) -> np.ndarray:
    """(V, 3, 3) covariance of each Euclidean camera centre pi(H null(P_v))."""
    views = len(cameras)
    D = dH_dc + np.einsum("sij,sjc->ic", dH_dX, reduced.A[selected])
    result = np.empty((views, 3, 3))
    for v in range(views):
        d_camera = _numeric(lambda p: _centre(p.reshape(3, 4), H), cameras[v].ravel())
        d_H = _numeric(lambda h: _centre(cameras[v], h.reshape(4, 4)), H.ravel())
        G = d_H @ D
        G[:, 12 * v:12 * v + 12] += d_camera
        covariance = G @ reduced.camera_covariance @ G.T
        for k in range(len(selected)):
            B = d_H @ dH_dX[k]
            covariance += B @ reduced.V_pinv[selected[k]] @ B.T
        result[v] = sigma2 * covariance
    return result


def _fundamental_covariance(cameras: np.ndarray, to_pixels: np.ndarray,
                            reduced: _Reduced, sigma2: float):
    """F (V-1, 3, 3) in pixels of consecutive views of the normalized cameras (V, 3, 4)
    and the covariance (V-1, 9, 9) of F.ravel()."""
    Fs, covariances = [], []
    for v in range(len(cameras) - 1):
        F0 = fundamental_from_projections(to_pixels[v] @ cameras[v],
                                          to_pixels[v + 1] @ cameras[v + 1])
        F0 = F0 / np.linalg.norm(F0)

        def unit_F(c, v=v, F0=F0):
            Pa = to_pixels[v] @ c[:12].reshape(3, 4)
            Pb = to_pixels[v + 1] @ c[12:].reshape(3, 4)
            F = fundamental_from_projections(Pa, Pb).ravel()
            F = F / np.linalg.norm(F)
            return F * np.sign(F @ F0.ravel())

        c = np.concatenate([cameras[v].ravel(), cameras[v + 1].ravel()])
        J = _numeric(unit_F, c)
        block = reduced.camera_covariance[12 * v:12 * v + 24, 12 * v:12 * v + 24]
        Fs.append(unit_F(c).reshape(3, 3))
        covariances.append(sigma2 * J @ block @ J.T)
    return np.array(Fs), np.array(covariances)


def _conditioned(cameras: np.ndarray, X: np.ndarray, frame: FrameFunction, local: np.ndarray):
    """The same estimate in the Euclidean frame, centred and scaled to unit RMS radius
    (G = T H), and the frame function in it: H'(P', X') = H(P' G, G^-1 X') G^-1, so
    that every reported quantity is unchanged.  Only for conditioning: in the LMedS
    basis, points near its plane at infinity leave J^T J's smallest non-gauge
    eigenvalue at ~1e-8 of its largest (~1e-3 here), too close to the gauge's ~1e-17
    for a safe separation."""
    H = frame(cameras, X[local])
    euclidean = upgrade.to_inhomogeneous(X @ H.T)
    centre = euclidean.mean(axis=0)
    radius = np.sqrt(np.mean(np.sum((euclidean - centre)**2, axis=1)))
    T = np.diag([1 / radius] * 3 + [1.0])
    T[:3, 3] = -centre / radius
    G = T @ H
    G_inverse = np.linalg.inv(G)

    def conditioned_frame(P, points):
        return frame(P @ G, points @ G_inverse.T) @ G_inverse

    P_new = cameras @ G_inverse
    P_new = P_new / np.linalg.norm(P_new, axis=(1, 2), keepdims=True)
    return P_new, geo.unit_rows(X @ G.T), conditioned_frame


def bundle_sigma(P: np.ndarray, X: np.ndarray, obs) -> float:
    """sigma (px) from the bundle residuals: RSS / (2M - (11V + 3T - 15))."""
    r, _ = refinement.reprojection(P, X, obs)
    dof = r.size - (11 * len(P) + 3 * len(X) - _PROJECTIVE_GAUGE)
    if dof <= 0:
        raise InputError(f"{r.size} residuals do not exceed the {r.size - dof} unknowns; "
                         f"give sigma_px", source="sigma_px")
    return float(np.sqrt(np.sum(r**2) / dof))


#: Collineation of the Euclidean frame as a function of the estimate:
#: (normalized cameras (V, 3, 4), selected points (S, 4)) -> H (4, 4).
FrameFunction = Callable[[np.ndarray, np.ndarray], np.ndarray]


def anchor_frame(anchor_xyz: np.ndarray, *, mirror: np.ndarray = np.eye(4)) -> FrameFunction:
    """The anchors route (upgrade.euclidean_from_anchors, then the chosen mirror): H from
    the selected points (the anchors, in order) alone."""
    return lambda cameras, points: mirror @ upgrade.euclidean_from_anchors(points, anchor_xyz)


def propagate(pixels, structure: pj.ProjectiveStructure, frame: FrameFunction,
              selected: np.ndarray, *, sigma_px: float | None = None) -> Uncertainty:
    """First-order covariances (module doc) of a projective structure's estimates.

    pixels     (V, N, 2) the tracks given to projective_structure
    structure  its result (the bundle-adjusted cameras and inlier points)
    frame      H of the Euclidean frame as a function of the estimate (anchor_frame)
    selected   (S,) tracks (inliers) whose points `frame` takes, in its order
    sigma_px   image noise per coordinate; None: estimated from the residuals
    Returns Uncertainty.
    """
    pixels = np.asarray(pixels, dtype=float)
    selected = np.asarray(selected, dtype=int)
    if not np.all(structure.inliers[selected]):
        raise InputError("every selected track must be an inlier", source="selected")
    norm = geo.normalization(pixels)
    # Only the observations the structure rests on (outliers per observation left out).
    xn = np.where(structure.used(pixels)[..., None], norm.apply(pixels), np.nan)
    tracks = np.flatnonzero(structure.inliers)
    position = np.full(len(structure.inliers), -1)
    position[tracks] = np.arange(len(tracks))
    obs = refinement.observations(xn, norm.scales, tracks)
    cameras = geo.unit_rows(norm.to_normalized(structure.P).reshape(len(structure.P), 12)
                            ).reshape(structure.P.shape)
    X = geo.unit_rows(structure.points[tracks])
    sigma = bundle_sigma(cameras, X, obs) if sigma_px is None else float(sigma_px)
    local = position[selected]
    cameras, X, frame = _conditioned(cameras, X, frame, local)
    reduced = reduced_covariance(cameras, X, obs)
    to_pixels = np.linalg.inv(norm.matrices)
    H = frame(cameras, X[local])
    dH_dc, dH_dX = _frame_jacobians(frame, cameras, X[local])
    points = np.full((len(structure.inliers), 3, 3), np.nan)
    points[tracks] = _euclidean_point_covariance(H, dH_dc, dH_dX, local, X, reduced,
                                                 sigma**2)
    centres = _centre_covariance(cameras, H, dH_dc, dH_dX, local, reduced, sigma**2)
    F, F_covariance = _fundamental_covariance(cameras, to_pixels, reduced,
                                              sigma**2)
    return Uncertainty(sigma, F, F_covariance, points, centres)
