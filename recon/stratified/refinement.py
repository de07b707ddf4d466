"""Refinement of a projective structure (Faugeras et al. 1995, seed 000 §2.5).

The outliers found by LMedS are marked and never used.  REFINEMENTS names the
ways: "bundle" (§2.5.2, `bundle_adjust`: projective bundle adjustment,
over-parameterized as the paper's, 12 entries per camera and 4 per point),
"epipolar" (§2.5.1, `epipolar_adjust`: the distances of points to the epipolar
lines of their correspondents over all pairs of views, varying the cameras
only) or "none".  Coordinates are per-view Hartley-normalized (geometry.py);
every residual is divided by its view's scale, so costs are in pixels.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.optimize
import scipy.sparse

from rigcal.calib.triangulation import fundamental_from_projections
from rigcal.recon.stratified import geometry as geo
from rigcal.recon.weak.fundamental import MIN_MATCHES, symmetric_epipolar_distance

#: The bundle adjustment stops when a step lowers the cost by less than this fraction.
_BUNDLE_RELATIVE_DECREASE = 1e-7
#: Weight of the unit-norm gauge residuals of the over-parameterized adjustments
#: (camera and point scales are free; the residual is 0 at the solution, it only
#: keeps the normal equations from drifting along the scale directions).
_GAUGE_WEIGHT = 1.0


class Refinement(NamedTuple):
    """method, iterations, rms_before_px, rms_after_px (reprojection over inliers)."""

    method: str
    iterations: int
    rms_before_px: float
    rms_after_px: float


class Observations(NamedTuple):
    """The observations of the refined tracks, one row per (view, track) seen."""

    view: np.ndarray    # (M,)
    track: np.ndarray   # (M,) index into the refined points
    xn: np.ndarray      # (M, 2)
    scale: np.ndarray   # (M,)


def observations(xn: np.ndarray, scales: np.ndarray, tracks: np.ndarray) -> Observations:
    """Observations of `tracks` (T,) in xn (V, N, 2) (NaN: not seen), scales (V,)."""
    seen = np.all(np.isfinite(xn[:, tracks]), axis=-1)
    view, track = np.nonzero(seen)
    return Observations(view, track, xn[view, tracks[track]], scales[view])


def reprojection(P: np.ndarray, X: np.ndarray, obs: Observations):
    """Residuals (M, 2) px, the homogeneous images h (M, 3)."""
    h = np.einsum("mij,mj->mi", P[obs.view], X[obs.track])
    return (h[:, :2] / h[:, 2:] - obs.xn) / obs.scale[:, None], h


def bundle_blocks(P: np.ndarray, X: np.ndarray, obs: Observations):
    """Residuals r (M, 2) px and their Jacobian blocks d r / d P_v (M, 2, 12)
    (row-major P) and d r / d X_i (M, 2, 4)."""
    r, h = reprojection(P, X, obs)
    w = h[:, 2]
    # d(h0/h2, h1/h2)/dh (M, 2, 3), divided by the pixel scale.
    D = np.zeros((len(w), 2, 3))
    D[:, 0, 0] = D[:, 1, 1] = 1 / w
    D[:, :, 2] = -h[:, :2] / w[:, None]**2
    D /= obs.scale[:, None, None]
    dP = np.einsum("mrk,mj->mrkj", D, X[obs.track]).reshape(len(w), 2, 12)
    dX = np.einsum("mrk,mkj->mrj", D, P[obs.view])
    return r, dP, dX


def _shared_point_pairs(obs: Observations) -> tuple[np.ndarray, np.ndarray]:
    """All ordered pairs (m1, m2) of observations of one point (for the Schur complement)."""
    order = np.argsort(obs.track, kind="stable")
    bounds = np.flatnonzero(np.diff(obs.track[order])) + 1
    first, second = [], []
    for group in np.split(order, bounds):
        first.append(np.repeat(group, len(group)))
        second.append(np.tile(group, len(group)))
    return np.concatenate(first), np.concatenate(second)


def _summing(index: np.ndarray, size: int) -> scipy.sparse.csr_matrix:
    """S (size, len(index)) with (S @ values)[k] = sum of values[index == k] (much
    faster than np.add.at)."""
    return scipy.sparse.csr_matrix((np.ones(len(index)), (index, np.arange(len(index)))),
                                   shape=(size, len(index)))


class _Structure(NamedTuple):
    """The fixed sparsity of a bundle problem: sums by view, by point, by view pair."""

    by_view: scipy.sparse.csr_matrix
    by_point: scipy.sparse.csr_matrix
    by_pair: scipy.sparse.csr_matrix
    pairs: tuple


def _structure(obs: Observations, views: int, points: int) -> _Structure:
    m1, m2 = _shared_point_pairs(obs)
    return _Structure(_summing(obs.view, views), _summing(obs.track, points),
                      _summing(obs.view[m1] * views + obs.view[m2], views * views), (m1, m2))


def _schur_step(P, X, obs, structure: _Structure, damping):
    """One damped Gauss-Newton step (LM, Levenberg damping: the gauge directions
    have no curvature) by the Schur complement on the 4x4 point blocks (Triggs et
    al. 2000 §6.1): (U - W V^-1 W^T) dc = -gc + W V^-1 gp, dp = V^-1 (-gp - W^T dc)."""
    views, points = len(P), len(X)
    r, Jc, Jp = bundle_blocks(P, X, obs)
    U = (structure.by_view @ (Jc.transpose(0, 2, 1) @ Jc).reshape(-1, 144)).reshape(
        views, 12, 12)
    V = (structure.by_point @ (Jp.transpose(0, 2, 1) @ Jp).reshape(-1, 16)).reshape(
        points, 4, 4)
    gc = structure.by_view @ (Jc.transpose(0, 2, 1) @ r[..., None])[..., 0]
    gp = structure.by_point @ (Jp.transpose(0, 2, 1) @ r[..., None])[..., 0]
    W = Jc.transpose(0, 2, 1) @ Jp                                     # (M, 12, 4)
    V_inverse = np.linalg.inv(V + damping * np.eye(4))
    Y = W @ V_inverse[obs.track]                                       # W V^-1
    m1, m2 = structure.pairs
    S = -(structure.by_pair @ (Y[m1] @ W[m2].transpose(0, 2, 1)).reshape(-1, 144))
    S = S.reshape(views, views, 12, 12)
    S[np.arange(views), np.arange(views)] += U + damping * np.eye(12)
    b = -gc + structure.by_view @ (Y @ gp[obs.track][..., None])[..., 0]
    S = S.transpose(0, 2, 1, 3).reshape(12 * views, 12 * views)
    dc = np.linalg.solve(S, b.ravel()).reshape(views, 12)
    rhs = -gp - structure.by_point @ (dc[obs.view][:, None, :] @ W)[:, 0]
    dp = (V_inverse @ rhs[..., None])[..., 0]
    return dc.reshape(views, 3, 4), dp


def bundle_adjust(P: np.ndarray, X: np.ndarray, obs: Observations, *,
                  max_iterations: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Projective bundle adjustment (§2.5.2): P (V, 3, 4), X (T, 4) -> refined
    (P, X, iterations), minimizing the pixel reprojection error of `obs` by
    Levenberg-Marquardt with the Schur complement over the points.  Over-
    parameterized as the paper's (12 + 4 per camera and point; "the minimization
    converges because of the nice properties of LM"): the scale of every P and X
    is reset to 1 after each step, which leaves the residuals unchanged."""
    P, X = geo.unit_rows(P.reshape(len(P), 12)).reshape(P.shape), geo.unit_rows(X)
    structure = _structure(obs, len(P), len(X))
    r, Jc, Jp = bundle_blocks(P, X, obs)
    # Start at 1e-4 of the mean curvature (the diagonal of J^T J).
    damping = 1e-4 * (np.sum(Jc**2) + np.sum(Jp**2)) / (12 * len(P) + 4 * len(X))
    cost = float(np.sum(r**2))
    iterations = 0
    while iterations < max_iterations:
        iterations += 1
        dc, dp = _schur_step(P, X, obs, structure, damping)
        P_new = geo.unit_rows((P + dc).reshape(len(P), 12)).reshape(P.shape)
        X_new = geo.unit_rows(X + dp)
        new_cost = float(np.sum(reprojection(P_new, X_new, obs)[0]**2))
        if new_cost < cost:
            converged = cost - new_cost < _BUNDLE_RELATIVE_DECREASE * cost
            P, X, cost = P_new, X_new, new_cost
            damping /= 3.0
            if converged:
                break
        else:
            damping *= 4.0
            if damping > 1e12:
                break
    return P, X, iterations


def _pairs_with_tracks(seen: np.ndarray) -> list[tuple[int, int, np.ndarray]]:
    views = len(seen)
    pairs = []
    for a in range(views):
        for b in range(a + 1, views):
            common = np.flatnonzero(seen[a] & seen[b])
            if len(common) >= MIN_MATCHES:
                pairs.append((a, b, common))
    return pairs


def epipolar_adjust(P: np.ndarray, xn: np.ndarray, scales: np.ndarray, *,
                    max_iterations: int) -> tuple[np.ndarray, int]:
    """Epipolar line adjustment (§2.5.1): the cameras P (V, 3, 4) minimizing the
    distances (px) of every point to the epipolar line of its correspondent, over
    all pairs of views sharing >= 8 tracks of xn (V, T, 2).  -> (P, evaluations)."""
    views = len(P)
    pairs = _pairs_with_tracks(np.all(np.isfinite(xn), axis=-1))

    def residuals(params):
        cameras = params.reshape(views, 3, 4)
        parts = [_GAUGE_WEIGHT * (np.sum(params.reshape(views, 12)**2, axis=1) - 1)]
        for a, b, common in pairs:
            F = fundamental_from_projections(cameras[a], cameras[b])
            d = symmetric_epipolar_distance(F, xn[a, common], xn[b, common])
            parts.append((d / scales[[b, a]]).ravel())
        return np.concatenate(parts)

    sparsity = [np.kron(np.eye(views), np.ones((1, 12)))]
    for a, b, common in pairs:
        block = np.zeros((2 * len(common), views * 12))
        block[:, a * 12:(a + 1) * 12] = block[:, b * 12:(b + 1) * 12] = 1
        sparsity.append(block)
    solution = scipy.optimize.least_squares(
        residuals, geo.unit_rows(P.reshape(views, 12)).ravel(), method="trf", x_scale="jac",
        jac_sparsity=scipy.sparse.csr_matrix(np.vstack(sparsity)), max_nfev=max_iterations)
    return solution.x.reshape(views, 3, 4), int(solution.nfev)


def reprojection_rms(P: np.ndarray, X: np.ndarray, obs: Observations) -> float:
    """RMS reprojection error (px per point) of cameras P (V, 3, 4), points X (T, 4)."""
    r, _ = reprojection(P, X, obs)
    return float(np.sqrt(np.mean(np.sum(r**2, axis=1))))


def _refine_bundle(P, xn, scales, tracks, max_iterations):
    obs = observations(xn, scales, tracks)
    X = geo.intersect_rays(P, xn[:, tracks])
    before = reprojection_rms(P, X, obs)
    P, X, iterations = bundle_adjust(P, X, obs, max_iterations=max_iterations)
    return P, X, Refinement("bundle", iterations, before, reprojection_rms(P, X, obs))


def _refine_epipolar(P, xn, scales, tracks, max_iterations):
    obs = observations(xn, scales, tracks)
    before = reprojection_rms(P, geo.intersect_rays(P, xn[:, tracks]), obs)
    P, iterations = epipolar_adjust(P, xn[:, tracks], scales,
                                    max_iterations=max_iterations)
    X = geo.intersect_rays(P, xn[:, tracks])
    return P, X, Refinement("epipolar", iterations, before, reprojection_rms(P, X, obs))


def _refine_none(P, xn, scales, tracks, max_iterations):
    obs = observations(xn, scales, tracks)
    X = geo.intersect_rays(P, xn[:, tracks])
    rms = reprojection_rms(P, X, obs)
    return P, X, Refinement("none", 0, rms, rms)


#: §2.5's refinements: name -> (P, xn, scales, tracks, max_iterations) -> (P, X, Refinement).
REFINEMENTS = {"bundle": _refine_bundle, "epipolar": _refine_epipolar, "none": _refine_none}
