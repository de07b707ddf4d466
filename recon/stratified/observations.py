"""Outliers per observation: a wrong image point is removed, its track kept when its
other observations agree (the robust stages of projective.py use it).

Each track's point is fitted to its kept observations (`fit`: linear
intersection, then Gauss-Newton on the pixel reprojection error).  Each
observation j is then tested by its studentized residual

    q_j = r_j^T (I - H_jj)^+ r_j,    H_jj = J_j (J^T J)^-1 J_j^T,

r_j (2,) its residual (px), J (2n, 3) the track's Jacobian in the tangent space
of its point: q_j / sigma^2 is chi^2 with rank(I - H_jj) degrees of freedom for
a clean observation (2; 1 for a 2-view track, whose views share one), whatever
the geometry.  An observation left out is tested by its prediction error from
the kept ones, e^T (I + J_j (J^T J)^-1 J_j^T)^-1 e, the same statistic (for a
linear model the two are equal): a point whose depth the kept views fix poorly
(two close views) predicts the others with a wide margin.  The plain residual
test it replaces dropped the third view of the VGG house's 3-view tracks whose
other two were close, and the 2-view points left were 10-13 % of the house's
radius off.  sigma is robust and per view (`view_sigmas`): the median of q over
its 2-dof observations, over chi^2(2)'s median 2 ln 2; residuals are weighed by
it.

A track fails when some kept observation's q exceeds sigma^2 times chi^2's
quantile 1 - FALSE_ALARM.  It then loses, one at a time, the observation whose
removal leaves the smallest worst excess of the others (leave-one-out: the wrong
point pulls the fit, so its own residual is not always the largest); a track of
>= 4 views first keeps the largest set agreeing with the point of one pair of
its views (`_consensus`: several wrong in one track); a track left with two
views that still disagree, or seen once, is dropped whole (which of two is wrong
cannot be told).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from scipy.stats import chi2

from rigcal.recon.stratified import geometry as geo

#: Probability that a clean observation fails the test.
FALSE_ALARM = 1e-3
#: A 2-view point's prediction of another view may be this much worse (in q) and
#: still join the consensus of `_consensus` (the final test is the usual one).
CONSENSUS_SLACK = 4.0
#: chi^2(2)'s median: 2 ln 2.
_CHI2_2_MEDIAN = 2.0 * math.log(2.0)
#: Gauss-Newton steps polishing a linear intersection (`fit`).
_POINT_STEPS = 3
#: A view's own noise estimate needs this many observations (view_sigmas).
MIN_VIEW_SAMPLES = 30
#: Eigenvalues of I - H_jj below this carry no degree of freedom.
_RANK_TOLERANCE = 1e-6


class Verdict(NamedTuple):
    """inliers (V, N) bool: observations kept (a track with < 2 is dropped whole);
    error_px (V, N) distance of every observation to its track's point fitted to
    the kept ones (NaN where unobserved or the track is dropped); sigma_px the
    robust image noise the test used (median over views); false_alarm its tail
    probability; view_sigma_px (V,) each view's noise (view_sigmas)."""

    inliers: np.ndarray
    error_px: np.ndarray
    sigma_px: float
    false_alarm: float
    view_sigma_px: np.ndarray


class Fit(NamedTuple):
    """points (T, 4) unit; q (V, T) studentized squared residuals (px^2; NaN where
    unobserved); dof (V, T) their degrees of freedom (0, 1 or 2)."""

    points: np.ndarray
    q: np.ndarray
    dof: np.ndarray


def _tangent(X: np.ndarray) -> np.ndarray:
    """(T, 4, 3) orthonormal bases of the complements of unit rows X (T, 4): the last
    three columns of the Householder reflection taking X to a multiple of e_0."""
    w = X.copy()
    w[:, 0] += np.where(X[:, 0] >= 0, 1.0, -1.0)
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    return np.eye(4)[None, :, 1:] - 2.0 * w[:, :, None] * w[:, None, 1:]


def _linearized(P, X, x, scales):
    """Residuals r (T, V, 2) px of points X (T, 4) against x (T, V, 2) (normalized),
    their Jacobians J (T, V, 2, 3) in the tangent space, and the tangent (T, 4, 3)."""
    tangent = _tangent(X)
    h = np.matmul(P[None], X[:, None, :, None])[..., 0]              # (T, V, 3)
    w = np.where(np.abs(h[..., 2]) > 1e-12, h[..., 2], 1e-12)
    u = h[..., :2] / w[..., None]
    r = (u - x) / scales[None, :, None]
    J = (P[None, :, :2, :] - u[..., None] * P[None, :, 2:3, :]) / \
        (w * scales[None])[..., None, None]                           # (T, V, 2, 4)
    return r, np.matmul(J, tangent[:, None]), tangent


def _normal(J, r, kept):
    """Normal matrix (T, 3, 3), damped (Levenberg: a track seen once, or at
    infinity, does not move) and gradient (T, 3) of the kept (T, V) rows."""
    finite = kept & np.all(np.isfinite(r), axis=2) & np.all(np.isfinite(J), axis=(2, 3))
    J = np.where(finite[..., None, None], J, 0.0).reshape(len(J), -1, 3)
    r = np.where(finite[..., None], r, 0.0).reshape(len(r), -1)
    A = np.matmul(J.transpose(0, 2, 1), J)
    A += (1e-9 * np.trace(A, axis1=1, axis2=2) + 1e-12)[:, None, None] * np.eye(3)
    return A, np.matmul(J.transpose(0, 2, 1), r[..., None])[..., 0]


def fit(P, xn, scales, kept, *, steps: int = _POINT_STEPS) -> Fit:
    """Points of the tracks xn (V, T, 2) (normalized, NaN = unobserved) from their
    kept (V, T) observations under cameras P (V, 3, 4), scales (V,), and every
    observation's studentized residual (module doc) -> Fit."""
    X = geo.intersect_rays(P, np.where(kept[..., None], xn, np.nan))
    if X.shape[0] == 0:
        empty = np.zeros(kept.shape)
        return Fit(X, empty, empty.astype(int))
    x = np.where(np.isfinite(xn), xn, 0.0).transpose(1, 0, 2)        # (T, V, 2)
    used = kept.T
    for _ in range(steps):
        r, J, tangent = _linearized(P, X, x, scales)
        A, g = _normal(J, r, used)
        X = geo.unit_rows(X + np.matmul(tangent, np.linalg.solve(A, -g[..., None]))[..., 0])
    r, J, _ = _linearized(P, X, x, scales)
    A, _ = _normal(J, r, used)
    leverage = np.matmul(np.matmul(J, np.linalg.inv(A)[:, None]), J.transpose(0, 1, 3, 2))
    # Kept: the fitted residual's covariance I - H; left out: the prediction's I + H.
    sign = np.where(used, -1.0, 1.0)[..., None, None]
    q, dof = _studentized(np.eye(2) + sign * leverage, r)
    seen = np.all(np.isfinite(xn), axis=-1).T
    return Fit(X, np.where(seen, q, np.nan).T, (dof * seen).T)


def _studentized(M: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(q, dof) of residuals r (..., 2) against their covariances M (..., 2, 2) (symmetric,
    PSD): q = r^T M^+ r over the eigen-directions above _RANK_TOLERANCE, dof their count.
    Closed form for 2 x 2 (eigenvalues m +- d), ~10x faster than a batched eigh."""
    a, b, c = M[..., 0, 0], M[..., 0, 1], M[..., 1, 1]
    m, d = 0.5 * (a + c), np.hypot(0.5 * (a - c), b)
    large, small = m + d, m - d
    both = small > _RANK_TOLERANCE
    one = (large > _RANK_TOLERANCE) & ~both
    with np.errstate(divide="ignore", invalid="ignore"):
        full = (c * r[..., 0]**2 - 2 * b * r[..., 0] * r[..., 1] + a * r[..., 1]**2) / \
            (large * small)
        # The large eigenvalue's direction: (b, large - a) or (large - c, b), the longer.
        u = np.stack([b, large - a], -1)
        w = np.stack([large - c, b], -1)
        v = np.where((np.sum(u**2, -1) >= np.sum(w**2, -1))[..., None], u, w)
        v = v / np.linalg.norm(v, axis=-1, keepdims=True)
        single = np.sum(v * r, -1)**2 / large
    q = np.where(both, full, np.where(one, single, 0.0))
    return q, both * 2 + one * 1


def _bounds(dof: np.ndarray, false_alarm: float) -> np.ndarray:
    """chi^2(dof)'s quantile 1 - false_alarm (inf for dof 0: nothing to test)."""
    return np.where(dof == 2, -2.0 * math.log(false_alarm),
                    np.where(dof == 1, chi2.isf(false_alarm, 1), np.inf))


def _excess(fitted: Fit, kept, sigma_px: float, false_alarm: float) -> np.ndarray:
    """(T,) the largest q / bound over each track's kept observations (> 1: fails)."""
    ratio = fitted.q / (sigma_px**2 * _bounds(fitted.dof, false_alarm))
    return np.max(np.where(kept & np.isfinite(ratio), ratio, 0.0), axis=0)


def robust_sigma(P, xn, scales, candidates) -> float:
    """Image noise (px per coordinate): the median q of the candidate (V, N)
    observations with 2 degrees of freedom over chi^2(2)'s median (those with 1
    when there are none; NaN when no track has 2 candidates)."""
    return float(np.median(view_sigmas(P, xn, scales, candidates, min_count=0)))


def view_sigmas(P, xn, scales, candidates, *, min_count: int = MIN_VIEW_SAMPLES
                ) -> np.ndarray:
    """(V,) image noise of each view (px per coordinate): the median q of its
    candidate (V, N) observations with 2 degrees of freedom over chi^2(2)'s median;
    a view with fewer than min_count of them takes the median over all views (those
    with 1 degree of freedom when no view has any with 2; NaN when no track has 2
    candidates).  Real views differ: the VGG house's last three are noisier, and
    one sigma for all dropped good points there."""
    tracks = np.flatnonzero(candidates.sum(axis=0) >= 2)
    if len(tracks) == 0:
        return np.full(len(P), math.nan)
    kept = candidates[:, tracks]
    fitted = fit(P, xn[:, tracks], scales, kept)
    for dof, median in ((2, _CHI2_2_MEDIAN), (1, chi2.median(1))):
        chosen = kept & (fitted.dof == dof)
        if chosen.any():
            overall = np.sqrt(np.median(fitted.q[chosen]) / median)
            counts = chosen.sum(axis=1)
            return np.array([np.sqrt(np.median(q[c]) / median) if n >= max(min_count, 1)
                             else overall for q, c, n in zip(fitted.q, chosen, counts)])
    return np.full(len(P), math.nan)


def prune(P, xn, scales, candidates, *, sigma_px: float,
          false_alarm: float = FALSE_ALARM) -> np.ndarray:
    """(V, N) bool: `candidates` less the outlier observations (module doc), tracks
    still failing with 2 views dropped.  P (V, 3, 4), xn (V, N, 2), scales (V,)
    (normalized coordinates, geometry.py)."""
    kept = candidates & (candidates.sum(axis=0) >= 2)[None]
    columns = np.flatnonzero(kept.sum(axis=0) >= 4)
    excess = _excess(fit(P, xn[:, columns], scales, kept[:, columns]), kept[:, columns],
                     sigma_px, false_alarm)
    failing = columns[excess > 1.0]
    limit = -2.0 * math.log(false_alarm) * sigma_px**2
    kept[:, failing] = _consensus(P, xn[:, failing], scales, kept[:, failing], limit)
    while True:
        columns = np.flatnonzero(kept.sum(axis=0) >= 2)
        excess = _excess(fit(P, xn[:, columns], scales, kept[:, columns]),
                         kept[:, columns], sigma_px, false_alarm)
        failing = columns[excess > 1.0]
        n = kept[:, failing].sum(axis=0)
        kept[:, failing[n <= 2]] = False                 # two views that disagree
        failing = failing[n > 2]
        if len(failing) == 0:
            return kept
        view = _best_removal(P, xn[:, failing], scales, kept[:, failing], sigma_px,
                             false_alarm)
        kept[view, failing] = False


def _consensus(P, xn, scales, kept, limit: float) -> np.ndarray:
    """(V, T) the largest set of kept (V, T) observations within CONSENSUS_SLACK x
    limit (px^2) of the linear point of one pair of them (the pair itself too): for
    tracks where several observations are wrong and leaving one out at a time goes
    astray (a synthetic track kept its 2 wrong of 6 that way).  Ties: the smaller
    sum of the clipped squared distances.  Tracks no pair agrees with are unchanged.
    Every pair of every track in one batch."""
    V = len(kept)
    a, b = np.triu_indices(V, 1)
    pair_index, track = np.nonzero(kept[a] & kept[b])
    pair = np.zeros((V, len(track)), bool)
    pair[a[pair_index], np.arange(len(track))] = True
    pair[b[pair_index], np.arange(len(track))] = True
    points = geo.intersect_rays(P, np.where(pair[..., None], xn[:, track], np.nan))
    d2 = np.nan_to_num((geo.distances(P, points, xn[:, track]) / scales[:, None])**2,
                       nan=np.inf)
    bound = CONSENSUS_SLACK * limit
    own = np.all(~pair | (d2 <= bound), axis=0)
    observed = kept[:, track]
    agree = observed & (d2 <= bound) & own[None]
    count = agree.sum(axis=0)
    cost = np.sum(np.where(observed, np.minimum(d2, bound), 0.0), axis=0)
    order = np.lexsort((cost, -count, track))
    tracks, first = np.unique(track[order], return_index=True)
    chosen = order[first]
    best = kept.copy()
    good = count[chosen] >= 2
    best[:, tracks[good]] = agree[:, chosen[good]]
    return best


def _best_removal(P, xn, scales, kept, sigma_px: float, false_alarm: float) -> np.ndarray:
    """(T,) the view to remove from each failing track: the one leaving the smallest
    worst excess of the others (every removal of every track in one batch)."""
    view, track = np.nonzero(kept)
    without = kept[:, track].copy()
    without[view, np.arange(len(track))] = False
    cost = np.full(kept.shape, np.inf)
    cost[view, track] = _excess(fit(P, xn[:, track], scales, without), without, sigma_px,
                                false_alarm)
    return np.argmin(cost, axis=0)


def judge(P, xn, scales, candidates, *, false_alarm: float = FALSE_ALARM,
          rounds: int = 2, slack: float = 1.0) -> Verdict:
    """Per-observation outliers of the tracks xn (V, N, 2) (normalized, NaN = not
    seen) under cameras P (V, 3, 4), scales (V,): the candidate (V, N) observations
    are judged (module doc), each view's residuals in units of its own noise
    (view_sigmas, estimated from the candidates and then again from the kept ones,
    `rounds` times in all; the first estimate is inflated by the outliers, which
    makes it cautious).  slack multiplies the bounds (a refinement from a poor start
    keeps more observations at first).  Returns Verdict."""
    candidates = candidates & np.all(np.isfinite(xn), axis=-1)
    sigmas = view_sigmas(P, xn, scales, candidates)
    kept = candidates
    for round_ in range(rounds):
        if not np.all(np.isfinite(sigmas) & (sigmas > 0)):
            break
        # Residuals in sigmas: scales are per view (px = normalized / scale).
        kept = prune(P, xn, scales * sigmas, candidates, sigma_px=math.sqrt(slack),
                     false_alarm=false_alarm)
        if round_ + 1 < rounds:
            sigmas = view_sigmas(P, xn, scales, kept)
    return Verdict(kept, errors(P, xn, scales, kept), float(np.median(sigmas)), false_alarm,
                   sigmas)


def errors(P, xn, scales, kept) -> np.ndarray:
    """(V, N) distance (px) of every observation of xn (V, N, 2) to its track's point
    fitted to the kept (V, N) ones; NaN where unobserved or fewer than two are kept
    (the track is dropped)."""
    alive = kept.sum(axis=0) >= 2
    error = np.full(kept.shape, np.nan)
    points = fit(P, xn[:, alive], scales, kept[:, alive], steps=_POINT_STEPS).points
    error[:, alive] = geo.distances(P, points, xn[:, alive]) / scales[:, None]
    return error
