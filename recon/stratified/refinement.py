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

from rigcal.recon import least_squares
from rigcal.recon.stratified import geometry as geo
from rigcal.recon.weak.fundamental import MIN_MATCHES

#: The adjustments stop when a step lowers the cost by less than this fraction.
_BUNDLE_RELATIVE_DECREASE = 1e-7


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


def bundle_adjust(P: np.ndarray, X: np.ndarray, obs: Observations, *,
                  max_iterations: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Projective bundle adjustment (§2.5.2): P (V, 3, 4), X (T, 4) -> refined
    (P, X, iterations), minimizing the pixel reprojection error of `obs` by
    Levenberg-Marquardt with the Schur complement over the points (Ceres,
    recon.least_squares.projective_bundle).  Over-parameterized as the paper's (12
    + 4 per camera and point; "the minimization converges because of the nice
    properties of LM"), each kept of unit norm (its scale leaves the residuals
    unchanged).  Stops when a step lowers the cost by less than
    _BUNDLE_RELATIVE_DECREASE of it."""
    P, X, solved = least_squares.projective_bundle(
        P, X, obs.view, obs.track, obs.xn, obs.scale, max_iterations=max_iterations,
        function_tolerance=_BUNDLE_RELATIVE_DECREASE)
    return P, X, solved.iterations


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
    all pairs of views sharing >= 8 tracks of xn (V, T, 2) (Ceres,
    recon.least_squares.epipolar_adjust; each camera kept of unit norm, its scale
    being a gauge).  -> (P, iterations)."""
    pairs = [(a, b, xn[a, common], xn[b, common])
             for a, b, common in _pairs_with_tracks(np.all(np.isfinite(xn), axis=-1))]
    P, solved = least_squares.epipolar_adjust(P, pairs, scales, max_iterations=max_iterations,
                                              function_tolerance=_BUNDLE_RELATIVE_DECREASE)
    return P, solved.iterations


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
