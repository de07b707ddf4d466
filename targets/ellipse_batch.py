"""Batched ellipse fits: the direct, geometric and dual-conic fits of targets.ellipse for
every chain of an image at once.

The points of K chains are stored one after the other, chain k owning rows
starts[k]:starts[k+1] (starts (K+1,) int, sorted). Sums over a chain's rows become
np.add.reduceat, and the small solves one batched LAPACK call, which is what makes a
1280x1024 image cheaper than cv2.findCirclesGrid (per-chain numpy calls cost ~50 us each
of pure overhead). The results equal the one-chain fits.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from rigcal.errors import InputError
from rigcal.targets.ellipse import check_points, params_from_conic, sampson_residuals


class EllipseFits(NamedTuple):
    """K fitted ellipses: params (K, 5), covariances (K, 5, 5), rms (K,) px, counts (K,)."""

    params: np.ndarray
    covariances: np.ndarray
    rms: np.ndarray
    counts: np.ndarray


def segment_sums(values: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Sums (K, ...) of consecutive runs of rows of values (N, ...), counts (K,) >= 0 long
    (an empty run sums to 0)."""
    counts = np.asarray(counts, int)
    out = np.zeros((len(counts),) + values.shape[1:], values.dtype if values.dtype.kind == "f"
                   else float)
    nonempty = counts > 0
    if nonempty.any():
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])[nonempty]
        out[nonempty] = np.add.reduceat(values, starts, axis=0)
    return out


class SegmentPadding(NamedTuple):
    """Where each row of a segmented array goes in a (K, longest, ...) zero-padded array."""

    seg: np.ndarray
    position: np.ndarray
    shape: tuple[int, int]


def segment_padding(counts: np.ndarray) -> SegmentPadding:
    seg = segment_ids(counts)
    position = np.arange(len(seg)) - np.repeat(np.cumsum(counts) - counts, counts)
    return SegmentPadding(seg, position, (len(counts), int(counts.max()) if len(counts) else 0))


def segment_normal_equations(D: np.ndarray, r: np.ndarray | None, padding: SegmentPadding,
                             weights: np.ndarray | None = None):
    """(sum w D D^T (K, m, m), sum w D r (K, m) or None) over every segment of rows D (N, m),
    r (N,), weights (N,) (default 1): one batched matrix product on zero-padded copies (far
    cheaper than summing N outer products with reduceat), unless one long segment (a
    target's border) would make the padding far larger than the data."""
    m = D.shape[1]
    if padding.shape[0] * padding.shape[1] > 3 * len(D):
        counts = np.bincount(padding.seg, minlength=padding.shape[0])
        w = D if weights is None else D * weights[:, None]
        normal = segment_sums(w[:, :, None] * D[:, None, :], counts)
        return normal, (segment_sums(w * r[:, None], counts) if r is not None else None)
    right = np.zeros(padding.shape + (m + (r is not None),))
    right[padding.seg, padding.position, :m] = D
    if r is not None:
        right[padding.seg, padding.position, m] = r
    if weights is None:
        left = right[..., :m]
    else:
        left = np.zeros(padding.shape + (m,))
        left[padding.seg, padding.position] = D * weights[:, None]
    gram = np.swapaxes(left, 1, 2) @ right
    return gram[..., :m], (gram[..., m] if r is not None else None)


def segment_ids(counts: np.ndarray) -> np.ndarray:
    return np.repeat(np.arange(len(counts)), counts)


def batched_solve(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(x (K, n), ok (K,) bool) solving A (K, n, n) x = b (K, n); x is NaN where A is
    singular (np.linalg.solve would fail the whole batch for one singular matrix)."""
    x = np.full(b.shape, np.nan)
    ok = np.all(np.isfinite(A), axis=(1, 2)) & np.all(np.isfinite(b), axis=1)
    try:
        x[ok] = np.linalg.solve(A[ok], b[ok][..., None])[..., 0]
    except np.linalg.LinAlgError:
        for k in np.nonzero(ok)[0]:
            try:
                x[k] = np.linalg.solve(A[k], b[k])
            except np.linalg.LinAlgError:
                ok[k] = False
    return x, ok & np.all(np.isfinite(x), axis=1)


def batched_inverse(A: np.ndarray) -> np.ndarray:
    """Inverses (K, n, n) of A (K, n, n); NaN where singular."""
    n = A.shape[-1]
    x, ok = batched_solve(np.repeat(A, n, axis=0),
                          np.tile(np.eye(n), (len(A), 1)))
    inverse = np.swapaxes(x.reshape(len(A), n, n), 1, 2)
    inverse[~ok.reshape(len(A), n).all(axis=1)] = np.nan
    return inverse


def check_segments(points: np.ndarray, starts: np.ndarray, minimum: int):
    points = check_points(points, "points", 0)
    starts = np.asarray(starts)
    if starts.ndim != 1 or len(starts) < 1 or starts[0] != 0 or starts[-1] != len(points) \
            or np.any(np.diff(starts) < minimum):
        raise InputError(f"must run from 0 to {len(points)} with runs of at least {minimum} "
                         "points", field="starts")
    return points, np.diff(starts).astype(int)


def _normalisers(points, counts):
    """Per-segment Hartley normalisation: centres (K, 2), scales (K,)."""
    seg = segment_ids(counts)
    centres = segment_sums(points, counts) / counts[:, None]
    radii = segment_sums(np.linalg.norm(points - centres[seg], axis=1), counts) / counts
    return centres, np.sqrt(2) / np.maximum(radii, 1e-12)


def _denormalise(conics_n: np.ndarray, centres: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """Conics (K, 3, 3) in pixels of conics in coordinates (p - centre) * scale."""
    T = np.zeros((len(scales), 3, 3))
    T[:, 0, 0] = T[:, 1, 1] = scales
    T[:, :2, 2] = -scales[:, None] * centres
    T[:, 2, 2] = 1.0
    return np.swapaxes(T, 1, 2) @ conics_n @ T


def fit_direct_batch(points: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """fit_direct of K point sets at once: points (N, 2), starts (K+1,), runs >= 6 points.
    Returns params (K, 5), NaN rows where a set admits no ellipse."""
    points, counts = check_segments(points, starts, 6)
    K = len(counts)
    centres, scales = _normalisers(points, counts)
    x, y = ((points - centres[segment_ids(counts)]) * scales[segment_ids(counts)][:, None]).T
    D = np.column_stack([x * x, x * y, y * y, x, y, np.ones_like(x)])
    S = segment_normal_equations(D, None, segment_padding(counts))[0]        # (K, 6, 6)
    S1, S2, S3 = S[:, :3, :3], S[:, :3, 3:], S[:, 3:, 3:]
    T = np.full((K, 3, 3), np.nan)
    for column in range(3):                          # T = -S3^-1 S2^T, column by column
        T[:, :, column] = -batched_solve(S3, S2[:, column, :])[0]
    good = np.all(np.isfinite(T), axis=(1, 2))
    M = S1 + S2 @ np.where(good[:, None, None], T, 0)
    M = np.stack([M[:, 2] / 2, -M[:, 1], M[:, 0] / 2], axis=1)       # C^-1 of 4ac - b^2 = 1
    vectors = np.real(np.linalg.eig(np.where(good[:, None, None], M, np.eye(3)))[1])
    condition = 4 * vectors[:, 0] * vectors[:, 2] - vectors[:, 1] ** 2  # (K, 3)
    positive = condition > 0
    good &= positive.any(axis=1)
    a1 = np.take_along_axis(vectors, np.argmax(positive, axis=1)[:, None, None], axis=2)[..., 0]
    A, B, C = a1.T
    Dc, E, F = np.einsum("kij,kj->ki", np.where(good[:, None, None], T, 0), a1).T
    normalised = np.stack([np.stack([A, B / 2, Dc / 2], -1), np.stack([B / 2, C, E / 2], -1),
                           np.stack([Dc / 2, E / 2, F], -1)], -2)
    params = params_from_conic(_denormalise(normalised, centres, scales))
    params[~good] = np.nan
    return params


def canonical_batch(params: np.ndarray) -> np.ndarray:
    """The canonical form of params (K, 5): a >= b, theta in [-pi/2, pi/2) (as targets.ellipse
    gives one ellipse)."""
    out = np.array(params, float)
    out[:, 2:4] = np.abs(out[:, 2:4])
    swap = out[:, 3] > out[:, 2]
    out[swap, 2], out[swap, 3] = out[swap, 3], out[swap, 2].copy()
    out[swap, 4] += np.pi / 2
    out[:, 4] = (out[:, 4] + np.pi / 2) % np.pi - np.pi / 2
    return out


def refine_geometric_batch(points: np.ndarray, starts: np.ndarray, initial: np.ndarray, *,
                           iterations: int = 8, weights: np.ndarray | None = None) -> EllipseFits:
    """refine_geometric of K point sets at once: points (N, 2), starts (K+1,), initial
    (K, 5) params, weights (N,) optional. A set stops when its step is below 1e-7 px, or
    when its normal equations are singular (as the one-set fit)."""
    points, counts = check_segments(points, starts, 6)
    seg = segment_ids(counts)
    params = np.array(initial, float).reshape(len(counts), 5)
    w = np.ones(len(points)) if weights is None else np.asarray(weights, float)
    active = np.all(np.isfinite(params), axis=1)
    for _ in range(iterations):
        if not active.any():
            break
        if active.all():
            r, J = sampson_residuals(points, params, jacobian=True, seg=seg)
            normal, gradient = segment_normal_equations(J, r, segment_padding(counts), w)
        else:
            rows = active[seg]
            r, J = sampson_residuals(points[rows], params[seg[rows]], jacobian=True)
            normal, gradient = segment_normal_equations(J, r, segment_padding(counts[active]), w[rows])
        step, ok = batched_solve(normal, -gradient)
        index = np.nonzero(active)[0]
        params[index[ok]] += step[ok]
        done = ~ok | (np.max(np.abs(np.where(ok[:, None], step, 0)[:, :4]), axis=1) < 1e-7)
        active[index[done]] = False
    return _finish_batch(params, points, counts, w)


def _finish_batch(params, points, counts, w) -> EllipseFits:
    """refine_geometric's finish of K sets: canonical params, covariances and rms (NaN where params are)."""
    K = len(counts)
    params = canonical_batch(params)
    finite = np.all(np.isfinite(params), axis=1)
    covariances = np.full((K, 5, 5), np.nan)
    rms = np.full(K, np.nan)
    if finite.any():
        seg = segment_ids(counts)
        rows = finite[seg]
        c = counts[finite]
        r, J = sampson_residuals(points[rows], params[finite], jacobian=True,
                        seg=segment_ids(c))
        wr = w[rows]
        mean_w = segment_sums(wr, c) / c
        dof = np.maximum(c - 5, 1)
        variance = segment_sums(wr * r ** 2, c) / dof / mean_w
        normal = segment_normal_equations(J, None, segment_padding(c), wr)[0]
        covariances[finite] = variance[:, None, None] * batched_inverse(
            normal / mean_w[:, None, None])
        rms[finite] = np.sqrt(segment_sums(r ** 2, c) / c)
    return EllipseFits(params, covariances, rms, counts)


def fit_dual_batch(pixels: np.ndarray, gradients: np.ndarray, starts: np.ndarray, *,
                   initial: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """fit_dual of K pixel sets at once: pixels (N, 2), gradients (N, 2), starts (K+1,),
    initial (K, 5). Returns (params (K, 5), centre covariances (K, 2, 2)); NaN rows where
    a set gives no ellipse (fewer than 6 usable pixels, singular, or no real ellipse)."""
    pixels, counts = check_segments(pixels, starts, 0)
    gradients = np.asarray(gradients, float)
    if gradients.shape != pixels.shape:
        raise InputError(f"must have the shape of pixels {pixels.shape}, got {gradients.shape}",
                         field="gradients")
    initial = np.asarray(initial, float).reshape(len(counts), 5)
    seg = segment_ids(counts)
    centres = initial[:, :2]
    scales = 1.0 / np.maximum(np.sqrt(initial[:, 2] * initial[:, 3]), 1e-9)
    p = (pixels - centres[seg]) * scales[seg][:, None]
    norm = np.linalg.norm(gradients, axis=1)
    ok = norm > 0
    counts = segment_sums(ok.astype(float), counts).astype(int)
    p, g, weight, seg = p[ok], gradients[ok] / norm[ok, None], norm[ok] ** 2, seg[ok]
    # the line through p orthogonal to g, l = (a, b, c); l^T C* l = 0 with C*33 = 1 is
    # linear in (A, B, C, D, E) of C* (Ouellet & Hebert); weights |g|^2 as fit_dual
    a, b = g[:, 0], g[:, 1]
    c = -(a * p[:, 0] + b * p[:, 1])
    X = np.column_stack([a * a, a * b, b * b, a * c, b * c])
    mean_weight = segment_sums(weight, counts) / np.maximum(counts, 1)
    sw2 = weight / np.where(mean_weight[seg] > 0, mean_weight[seg], 1)
    normal, rhs = segment_normal_equations(X, c * c, segment_padding(counts), sw2)
    theta, solved = batched_solve(normal, -rhs)
    solved &= counts >= 6
    theta[~solved] = 0
    A, B, C, D, E = theta.T
    dual = np.stack([np.stack([A, B / 2, D / 2], -1), np.stack([B / 2, C, E / 2], -1),
                     np.stack([D / 2, E / 2, np.ones_like(A)], -1)], -2)
    dual[~solved] = np.eye(3)
    conic_n = batched_inverse(dual)
    params = params_from_conic(_denormalise(conic_n, centres, scales))
    good = solved & np.all(np.isfinite(params), axis=1)
    params[~good] = np.nan
    params[good] = canonical_batch(params[good])
    # the centre block of the linear solve's covariance (fit_dual)
    residual = (np.einsum("ni,ni->n", X, theta[seg]) + c * c) * np.sqrt(sw2)
    dof = np.maximum(counts - 5, 1)
    variance = segment_sums(residual ** 2, counts) / dof
    cov_theta = variance[:, None, None] * batched_inverse(np.where(
        good[:, None, None], normal, np.eye(5)))
    covariances = cov_theta[:, 3:5, 3:5] / 4 / scales[:, None, None] ** 2
    covariances[~good] = np.nan
    return params, covariances
