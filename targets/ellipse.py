"""Ellipses: the 5-parameter form, conics, and sub-pixel fits (CamCal manual §3 c).

Ellipse parameters, array (..., 5): (cx, cy, a, b, theta)
  cx, cy  centre, pixels (rigcal convention: (0, 0) = centre of the top-left pixel)
  a >= b  semi-major and semi-minor axis lengths, pixels
  theta   angle of the major axis from +x towards +y (image y is down), radians in
          [-pi/2, pi/2)
Conics (..., 3, 3) symmetric: x^T C x = 0 for homogeneous points x = (x, y, 1).

Fits
  fit_direct        Fitzgibbon, Pilu & Fisher's direct least-squares ellipse fit (in the
                    numerically stable form of Halir & Flusser), on normalised points.
  refine_geometric  Gauss–Newton on the Sampson (first-order geometric) distance of the
                    edge points, in the 5 parameters; gives their covariance.
  fit_dual          Ouellet & Hebert's dual-conic fit on image gradients: every pixel of
                    the edge zone gives the line through it orthogonal to its gradient
                    (a tangent of the level curve), and the dual conic C* with
                    l^T C* l = 0 is solved linearly; centre = (C*13, C*23) / C*33.
  fit_intensity_*   least squares of the grey levels themselves: a step edge along the
                    ellipse through a Gaussian blur, under a linear shading gain
                    (10 unknowns, Gauss–Newton from the edge fit). With independent pixel
                    noise it is the maximum-likelihood fit, and the least noisy of the
                    three (rig.bench_disks); the C++ kernel rigcal.targets._edges runs it.
All fits are exactly centred for a centrally symmetric input (any ellipse seen through
a blur that is the same everywhere), which is why their centres carry no bias of their
own; the perspective bias is a separate matter (targets.disks.perspective_bias).

Batched forms (*_batch, ring_pixels) fit every chain of an image at once: K point sets
stored one after the other, set k owning rows starts[k]:starts[k+1].
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from rigcal.errors import InputError

try:
    from rigcal.targets import _edges as _native   # C++ kernels (targets/native/edges)
except ImportError:                                 # not built: the numpy forms serve
    _native = None


class EllipseFit(NamedTuple):
    """A fitted ellipse: params (5,) as in the module docstring, covariance (5, 5) of the
    params (pixels^2 / radians), rms (pixels) of the residual distances, count of data."""

    params: np.ndarray
    covariance: np.ndarray
    rms: float
    count: int


def _rotation(theta: np.ndarray) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def conic_from_params(params: np.ndarray) -> np.ndarray:
    """Conic matrices (..., 3, 3) of ellipses (..., 5), normalised to C33 = c^T M c - 1."""
    params = np.asarray(params, float)
    centre, a, b, theta = params[..., :2], params[..., 2], params[..., 3], params[..., 4]
    R = _rotation(theta)
    inv_axes = np.stack([1 / a ** 2, 1 / b ** 2], -1)
    M = (R * inv_axes[..., None, :]) @ np.swapaxes(R, -1, -2)
    Mc = np.einsum("...ij,...j->...i", M, centre)
    conic = np.zeros(params.shape[:-1] + (3, 3))
    conic[..., :2, :2] = M
    conic[..., :2, 2] = conic[..., 2, :2] = -Mc
    conic[..., 2, 2] = np.einsum("...i,...i->...", centre, Mc) - 1
    return conic


def params_from_conic(conic: np.ndarray) -> np.ndarray:
    """Ellipse params (..., 5) of conics (..., 3, 3); NaN where a conic is no real ellipse."""
    conic = np.asarray(conic, float)
    conic = 0.5 * (conic + np.swapaxes(conic, -1, -2))
    M, v = conic[..., :2, :2], conic[..., :2, 2]
    with np.errstate(all="ignore"):
        det = M[..., 0, 0] * M[..., 1, 1] - M[..., 0, 1] ** 2
        safe = np.where(det[..., None, None] > 0, M, np.eye(2))
        centre = -np.linalg.solve(safe, v[..., None])[..., 0]
        scale = np.einsum("...i,...ij,...j->...", centre, M, centre) - conic[..., 2, 2]
        eigenvalues, vectors = np.linalg.eigh(safe / np.where(scale == 0, 1, scale)[..., None, None])
        a = 1 / np.sqrt(eigenvalues[..., 0])           # smallest eigenvalue: major axis
        b = 1 / np.sqrt(eigenvalues[..., 1])
        major = vectors[..., :, 0]
        theta = np.arctan2(major[..., 1], major[..., 0])
    theta = (theta + np.pi / 2) % np.pi - np.pi / 2
    out = np.concatenate([centre, np.stack([a, b, theta], -1)], -1)
    bad = ~((det > 0) & (scale * M[..., 0, 0] > 0) & np.all(np.isfinite(out), -1))
    return np.where(bad[..., None], np.nan, out)


def _normaliser(points: np.ndarray) -> tuple[np.ndarray, float]:
    centre = points.mean(axis=0)
    scale = np.sqrt(2) / max(np.mean(np.linalg.norm(points - centre, axis=1)), 1e-12)
    return centre, scale


def _check_points(points: np.ndarray, name: str, minimum: int) -> np.ndarray:
    points = np.asarray(points, float)
    if points.ndim != 2 or points.shape[1] != 2:
        raise InputError(f"must have shape (P, 2), got {points.shape}", field=name)
    if len(points) < minimum:
        raise InputError(f"needs at least {minimum} points, got {len(points)}", field=name)
    if not np.all(np.isfinite(points)):
        raise InputError("has NaN or infinite values", field=name)
    return points


def fit_direct(points: np.ndarray) -> np.ndarray:
    """Fitzgibbon's direct ellipse fit (Halir–Flusser form) of points (P, 2), P >= 6.

    Returns ellipse params (5,), NaN if the points admit no ellipse.
    """
    points = _check_points(points, "points", 6)
    centre, scale = _normaliser(points)
    x, y = ((points - centre) * scale).T
    D1 = np.column_stack([x * x, x * y, y * y])
    D2 = np.column_stack([x, y, np.ones_like(x)])
    S1, S2, S3 = D1.T @ D1, D1.T @ D2, D2.T @ D2
    try:
        T = -np.linalg.solve(S3, S2.T)
    except np.linalg.LinAlgError:
        return np.full(5, np.nan)
    M = S1 + S2 @ T
    # premultiply by the inverse of the ellipse constraint 4ac - b^2 = 1
    M = np.array([M[2] / 2, -M[1], M[0] / 2])
    eigenvalues, vectors = np.linalg.eig(M)
    vectors = np.real(vectors)
    condition = 4 * vectors[0] * vectors[2] - vectors[1] ** 2
    choice = np.nonzero(condition > 0)[0]
    if len(choice) == 0:
        return np.full(5, np.nan)
    a1 = vectors[:, choice[0]]
    A, B, C, D, E, F = np.concatenate([a1, T @ a1])
    normalised = np.array([[A, B / 2, D / 2], [B / 2, C, E / 2], [D / 2, E / 2, F]])
    Tn = np.array([[scale, 0, -scale * centre[0]], [0, scale, -scale * centre[1]], [0, 0, 1]])
    return params_from_conic(Tn.T @ normalised @ Tn)


def sampson_distances(points: np.ndarray, params: np.ndarray) -> np.ndarray:
    """Signed first-order geometric distances (P,) of points (P, 2) to the ellipse (5,),
    positive outside; exact on the axes, O(d^2) elsewhere."""
    return _sampson(points, params, jacobian=False)[0]


def _sampson(points: np.ndarray, params: np.ndarray, *, jacobian: bool,
             seg: np.ndarray | None = None):
    """(r (P,), dr/dparams (P, 5) or None): r = f / |grad f|, f = (u/a)^2 + (v/b)^2 - 1 in
    the ellipse frame (u, v) = R(-theta) (p - c); derivatives analytic. params (5,) or one
    ellipse per point (P, 5), or per set (K, 5) with seg (P,) the set of each point."""
    params = np.asarray(params, float)
    c, s = np.cos(params[..., 4]), np.sin(params[..., 4])
    if seg is not None:
        params, c, s = params[seg], c[seg], s[seg]
    cx, cy, a, b, theta = np.moveaxis(params, -1, 0)
    dx, dy = points[:, 0] - cx, points[:, 1] - cy
    u, v = c * dx + s * dy, -s * dx + c * dy
    f = (u / a) ** 2 + (v / b) ** 2 - 1
    root_h = np.maximum(np.hypot(u / a ** 2, v / b ** 2), 1e-12)
    g = 2 * root_h
    r = f / g
    if not jacobian:
        return r, None
    # partials of f and g in (u, v, a, b); then the chain rule through u, v
    f_u, f_v, f_a, f_b = 2 * u / a ** 2, 2 * v / b ** 2, -2 * u ** 2 / a ** 3, -2 * v ** 2 / b ** 3
    g_u, g_v = 2 * u / (a ** 4 * root_h), 2 * v / (b ** 4 * root_h)
    g_a, g_b = -4 * u ** 2 / (a ** 5 * root_h), -4 * v ** 2 / (b ** 5 * root_h)
    r_u, r_v = (f_u - r * g_u) / g, (f_v - r * g_v) / g
    r_a, r_b = (f_a - r * g_a) / g, (f_b - r * g_b) / g
    # du/dcx = -c, du/dcy = -s, dv/dcx = s, dv/dcy = -c, du/dtheta = v, dv/dtheta = -u
    J = np.column_stack([-c * r_u + s * r_v, -s * r_u - c * r_v, r_a, r_b, v * r_u - u * r_v])
    return r, J


def refine_geometric(points: np.ndarray, initial: np.ndarray, *, iterations: int = 8,
                     weights: np.ndarray | None = None) -> EllipseFit:
    """Gauss–Newton on the Sampson distances of points (P, 2), from params (5,).

    weights (P,) optional (e.g. edge strength); the covariance (5, 5) is
    s^2 (J^T W J)^-1 with s^2 the weighted residual variance — it assumes independent
    points, so it is optimistic for the correlated points of a smoothed image.
    """
    points = _check_points(points, "points", 6)
    params = np.array(initial, float)
    w = np.ones(len(points)) if weights is None else np.asarray(weights, float)
    for _ in range(iterations):
        r, J = _sampson(points, params, jacobian=True)
        Jw = J * w[:, None]
        try:
            step = np.linalg.solve(Jw.T @ J, -(Jw.T @ r))
        except np.linalg.LinAlgError:
            break
        params = params + step
        if np.max(np.abs(step[:4])) < 1e-7:      # pixels
            break
    return _finish(params, points, w)


def _finish(params, points, w) -> EllipseFit:
    params = _canonical(params)
    r, J = _sampson(points, params, jacobian=True)
    dof = max(len(points) - 5, 1)
    variance = float(np.sum(w * r ** 2) / dof / (np.sum(w) / len(points)))
    try:
        covariance = variance * np.linalg.inv((J * w[:, None]).T @ J / (np.sum(w) / len(points)))
    except np.linalg.LinAlgError:
        covariance = np.full((5, 5), np.nan)
    return EllipseFit(params, covariance, float(np.sqrt(np.mean(r ** 2))), len(points))


def _canonical(params: np.ndarray) -> np.ndarray:
    """Swap a/b if needed so that a >= b, and wrap theta to [-pi/2, pi/2)."""
    cx, cy, a, b, theta = params
    a, b = abs(a), abs(b)
    if b > a:
        a, b, theta = b, a, theta + np.pi / 2
    theta = (theta + np.pi / 2) % np.pi - np.pi / 2
    return np.array([cx, cy, a, b, theta])


def fit_dual(pixels: np.ndarray, gradients: np.ndarray, *, initial: np.ndarray) -> EllipseFit:
    """Ouellet–Hebert dual-conic fit: pixels (P, 2) with image gradients (P, 2).

    Each pixel p with gradient g gives the line l = (g, -g.p) (normalised, weighted by
    |g|^2). Coordinates are normalised about `initial` (5,) params (centre, mean radius).
    The covariance (5, 5) holds only the centre block, propagated from the linear solve;
    the residuals include the systematic misfit of pixels off the edge (their lines are
    tangent to nearby level curves, not to the edge), so it overstates the noise: the
    detector reports the edge fit's covariance instead.
    """
    pixels = _check_points(pixels, "pixels", 6)
    gradients = np.asarray(gradients, float)
    if gradients.shape != pixels.shape:
        raise InputError(f"must have the shape of pixels {pixels.shape}, got {gradients.shape}",
                         field="gradients")
    centre = np.asarray(initial[:2], float)
    scale = 1.0 / max(np.sqrt(initial[2] * initial[3]), 1e-9)
    p = (pixels - centre) * scale
    norm = np.linalg.norm(gradients, axis=1)
    ok = norm > 0
    p, g, weight = p[ok], gradients[ok] / norm[ok, None], norm[ok] ** 2
    a, b = g[:, 0], g[:, 1]
    c = -(a * p[:, 0] + b * p[:, 1])
    X = np.column_stack([a * a, a * b, b * b, a * c, b * c])
    sw = np.sqrt(weight / weight.mean())
    Xw = X * (sw * sw)[:, None]
    normal = Xw.T @ X
    try:
        theta = np.linalg.solve(normal, -(Xw.T @ (c * c)))
    except np.linalg.LinAlgError:
        return EllipseFit(np.full(5, np.nan), np.full((5, 5), np.nan), np.nan, len(p))
    A, B, C, D, E = theta
    dual = np.array([[A, B / 2, D / 2], [B / 2, C, E / 2], [D / 2, E / 2, 1.0]])
    try:
        conic_n = np.linalg.inv(dual)
    except np.linalg.LinAlgError:
        return EllipseFit(np.full(5, np.nan), np.full((5, 5), np.nan), np.nan, len(p))
    Tn = np.array([[scale, 0, -scale * centre[0]], [0, scale, -scale * centre[1]], [0, 0, 1]])
    params = params_from_conic(Tn.T @ conic_n @ Tn)
    if not np.all(np.isfinite(params)):
        return EllipseFit(params, np.full((5, 5), np.nan), np.nan, len(p))
    params = _canonical(params)
    residual = (X @ theta + c * c) * sw
    dof = max(len(p) - 5, 1)
    cov_theta = float(residual @ residual / dof) * np.linalg.inv(normal)
    covariance = np.full((5, 5), np.nan)
    # centre = (D/2, E/2) / scale + initial centre: only the centre block is propagated
    covariance[:2, :2] = cov_theta[3:5, 3:5] / 4 / scale ** 2
    # rms of the line-to-ellipse distances, in pixels: |l^T C* l| / (2 |C* l|) to first order
    rms = float(np.sqrt(np.mean(residual ** 2)) / (2 * scale))
    return EllipseFit(params, covariance, rms, len(p))


# ----------------------------------------------------------------------------- batched fits
# The detector fits every chain of an image at once: the points of K chains are stored one
# after the other, chain k owning rows starts[k]:starts[k+1] (starts (K+1,) int, sorted).
# Sums over a chain's rows become np.add.reduceat, and the small solves one batched LAPACK
# call, which is what makes a 1280x1024 image cheaper than cv2.findCirclesGrid (per-chain
# numpy calls cost ~50 us each of pure overhead). The results equal the one-chain fits.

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


class _Padding(NamedTuple):
    """Where each row of a segmented array goes in a (K, longest, ...) zero-padded array."""

    seg: np.ndarray
    position: np.ndarray
    shape: tuple[int, int]


def _padding(counts: np.ndarray) -> _Padding:
    seg = _segment_ids(counts)
    position = np.arange(len(seg)) - np.repeat(np.cumsum(counts) - counts, counts)
    return _Padding(seg, position, (len(counts), int(counts.max()) if len(counts) else 0))


def segment_normal_equations(D: np.ndarray, r: np.ndarray | None, padding: _Padding,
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


def _segment_ids(counts: np.ndarray) -> np.ndarray:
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


def _check_segments(points: np.ndarray, starts: np.ndarray, minimum: int):
    points = _check_points(points, "points", 0)
    starts = np.asarray(starts)
    if starts.ndim != 1 or len(starts) < 1 or starts[0] != 0 or starts[-1] != len(points) \
            or np.any(np.diff(starts) < minimum):
        raise InputError(f"must run from 0 to {len(points)} with runs of at least {minimum} "
                         "points", field="starts")
    return points, np.diff(starts).astype(int)


def _normalisers(points, counts):
    """Per-segment Hartley normalisation: centres (K, 2), scales (K,)."""
    seg = _segment_ids(counts)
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
    points, counts = _check_segments(points, starts, 6)
    K = len(counts)
    centres, scales = _normalisers(points, counts)
    x, y = ((points - centres[_segment_ids(counts)]) * scales[_segment_ids(counts)][:, None]).T
    D = np.column_stack([x * x, x * y, y * y, x, y, np.ones_like(x)])
    S = segment_normal_equations(D, None, _padding(counts))[0]        # (K, 6, 6)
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


def _canonical_batch(params: np.ndarray) -> np.ndarray:
    """_canonical of params (K, 5)."""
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
    points, counts = _check_segments(points, starts, 6)
    seg = _segment_ids(counts)
    params = np.array(initial, float).reshape(len(counts), 5)
    w = np.ones(len(points)) if weights is None else np.asarray(weights, float)
    active = np.all(np.isfinite(params), axis=1)
    for _ in range(iterations):
        if not active.any():
            break
        if active.all():
            r, J = _sampson(points, params, jacobian=True, seg=seg)
            normal, gradient = segment_normal_equations(J, r, _padding(counts), w)
        else:
            rows = active[seg]
            r, J = _sampson(points[rows], params[seg[rows]], jacobian=True)
            normal, gradient = segment_normal_equations(J, r, _padding(counts[active]), w[rows])
        step, ok = batched_solve(normal, -gradient)
        index = np.nonzero(active)[0]
        params[index[ok]] += step[ok]
        done = ~ok | (np.max(np.abs(np.where(ok[:, None], step, 0)[:, :4]), axis=1) < 1e-7)
        active[index[done]] = False
    return _finish_batch(params, points, counts, w)


def _finish_batch(params, points, counts, w) -> EllipseFits:
    """_finish of K sets: canonical params, covariances and rms (NaN where params are)."""
    K = len(counts)
    params = _canonical_batch(params)
    finite = np.all(np.isfinite(params), axis=1)
    covariances = np.full((K, 5, 5), np.nan)
    rms = np.full(K, np.nan)
    if finite.any():
        seg = _segment_ids(counts)
        rows = finite[seg]
        c = counts[finite]
        r, J = _sampson(points[rows], params[finite], jacobian=True,
                        seg=_segment_ids(c))
        wr = w[rows]
        mean_w = segment_sums(wr, c) / c
        dof = np.maximum(c - 5, 1)
        variance = segment_sums(wr * r ** 2, c) / dof / mean_w
        normal = segment_normal_equations(J, None, _padding(c), wr)[0]
        covariances[finite] = variance[:, None, None] * batched_inverse(
            normal / mean_w[:, None, None])
        rms[finite] = np.sqrt(segment_sums(r ** 2, c) / c)
    return EllipseFits(params, covariances, rms, counts)


def fit_dual_batch(pixels: np.ndarray, gradients: np.ndarray, starts: np.ndarray, *,
                   initial: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """fit_dual of K pixel sets at once: pixels (N, 2), gradients (N, 2), starts (K+1,),
    initial (K, 5). Returns (params (K, 5), centre covariances (K, 2, 2)); NaN rows where
    a set gives no ellipse (fewer than 6 usable pixels, singular, or no real ellipse)."""
    pixels, counts = _check_segments(pixels, starts, 0)
    gradients = np.asarray(gradients, float)
    if gradients.shape != pixels.shape:
        raise InputError(f"must have the shape of pixels {pixels.shape}, got {gradients.shape}",
                         field="gradients")
    initial = np.asarray(initial, float).reshape(len(counts), 5)
    seg = _segment_ids(counts)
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
    normal, rhs = segment_normal_equations(X, c * c, _padding(counts), sw2)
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
    params[good] = _canonical_batch(params[good])
    # the centre block of the linear solve's covariance (fit_dual)
    residual = (np.einsum("ni,ni->n", X, theta[seg]) + c * c) * np.sqrt(sw2)
    dof = np.maximum(counts - 5, 1)
    variance = segment_sums(residual ** 2, counts) / dof
    cov_theta = variance[:, None, None] * batched_inverse(np.where(
        good[:, None, None], normal, np.eye(5)))
    covariances = cov_theta[:, 3:5, 3:5] / 4 / scales[:, None, None] ** 2
    covariances[~good] = np.nan
    return params, covariances


def _row_spans(M: np.ndarray, centres: np.ndarray, scale: np.ndarray, shape):
    """Per image row, the pixels inside the ellipses d^T M d <= scale^2 (d = p - centre),
    M (K, 2, 2), centres (K, 2), scale (K,): (ellipse (R,), y (R,), x_first (R,), x_last (R,))
    int, one entry per (ellipse, row) that the ellipse crosses, clipped to the image;
    rows with x_first > x_last are empty."""
    h, w = shape
    A, B, C = M[:, 0, 0], M[:, 0, 1], M[:, 1, 1]
    det = A * C - B * B
    half_height = scale * np.sqrt(A / det)
    y0 = np.clip(np.ceil(centres[:, 1] - half_height), 0, h).astype(int)
    y1 = np.clip(np.floor(centres[:, 1] + half_height), -1, h - 1).astype(int)
    rows = np.maximum(y1 - y0 + 1, 0)
    k = np.repeat(np.arange(len(M)), rows)
    y = y0[k] + np.arange(rows.sum()) - np.repeat(np.cumsum(rows) - rows, rows)
    dy = y - centres[k, 1]
    root = np.sqrt(np.maximum(A[k] * scale[k] ** 2 - det[k] * dy * dy, 0)) / A[k]
    mid = centres[k, 0] - B[k] * dy / A[k]
    first = np.clip(np.ceil(mid - root), 0, w).astype(int)
    last = np.clip(np.floor(mid + root), -1, w - 1).astype(int)
    return k, y, first, last, mid, root


def ring_pixels(params: np.ndarray, half_widths: np.ndarray, shape: tuple[int, int]):
    """Integer pixels of an image of shape (H, W) within half_widths (K,) (Sampson distance)
    of ellipses (K, 5), all at once: (pixels (N, 2) int, counts (K,)), ellipse k's pixels
    consecutive and row-major.

    Candidates come row by row from two concentric ellipses that contain the zone: with
    f = d^T M d - 1 and |M d| <= lambda / b at d = lambda d0 (d0 on the ellipse), Sampson
    distance <= hw implies lambda in [-t + sqrt(t^2 + 1), t + sqrt(t^2 + 1)], t = hw / b
    (one pixel more each way for safety); the Sampson test then picks the zone exactly."""
    M = conic_from_params(params)[:, :2, :2]
    t = (half_widths + 1) / params[:, 3]
    outer, inner = t + np.sqrt(t * t + 1), np.maximum(np.sqrt(t * t + 1) - t, 0)
    k, y, first, last, _, _ = _row_spans(M, params[:, :2], outer, shape)
    # the inner ellipse's span on the same rows is left out
    A, B, C = M[k, 0, 0], M[k, 0, 1], M[k, 1, 1]
    dy = y - params[k, 1]
    hole = np.sqrt(np.maximum(A * inner[k] ** 2 - (A * C - B * B) * dy * dy, 0)) / A
    mid = params[k, 0] - B * dy / A
    cut_first = np.maximum(np.floor(mid - hole).astype(int) + 1, first)
    cut_last = np.minimum(np.ceil(mid + hole).astype(int) - 1, last)
    has_hole = (hole > 0) & (cut_first <= cut_last)
    # spans: [first, last] without [cut_first, cut_last]: a left and a right part
    # (k, y) come sorted by ellipse then row: interleaving the parts keeps it row-major
    starts = np.column_stack([first, np.where(has_hole, cut_last + 1, last + 1)]).ravel()
    ends = np.column_stack([np.where(has_hole, cut_first - 1, last), last]).ravel()
    owners, rows = np.repeat(k, 2), np.repeat(y, 2)
    lengths = np.maximum(ends - starts + 1, 0)
    seg = np.repeat(np.arange(len(lengths)), lengths)
    xs = starts[seg] + np.arange(lengths.sum()) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    ys, ks = rows[seg], owners[seg]
    # Sampson distance f / |grad f| = f / (2 |M d|) (_sampson, without its per-pixel
    # trigonometry)
    dx, dy = xs - params[ks, 0], ys - params[ks, 1]
    A, B, C = M[ks, 0, 0], M[ks, 0, 1], M[ks, 1, 1]
    mx, my = A * dx + B * dy, B * dx + C * dy
    f = dx * mx + dy * my - 1
    near = np.abs(f) <= 2 * half_widths[ks] * np.sqrt(mx * mx + my * my)
    return np.column_stack([xs[near], ys[near]]), np.bincount(ks[near], minlength=len(params))


class IntensityFits(NamedTuple):
    """K ellipses fitted to the grey levels around them (fit_intensity_batch): params
    (K, 5); sigma (K,) edge blur, px; levels (K, 2) grey level inside and outside (before
    shading); rms (K,) grey-level residual at the start of the last step; covariances
    (K, 2, 2) of the centres, px^2 (s^2 (D^T D)^-1 of the last step: exact for independent
    pixel noise); NaN rows where a fit failed."""

    params: np.ndarray
    sigma: np.ndarray
    levels: np.ndarray
    rms: np.ndarray
    covariances: np.ndarray


def _normal_cdf(z: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Standard normal CDF at z from its density phi(z): Zelen & Severo's polynomial
    (Abramowitz & Stegun 26.2.17, |error| < 7.5e-8), as the C++ kernel computes it (it
    reuses the exp the Jacobian needs)."""
    t = 1 / (1 + 0.2316419 * np.abs(z))
    tail = phi * t * (0.319381530 + t * (-0.356563782 + t * (1.781477937
                      + t * (-1.821255978 + t * 1.330274429))))
    return np.where(z >= 0, 1 - tail, tail)


def fit_intensity_batch(pixels: np.ndarray, values: np.ndarray, starts: np.ndarray, *,
                        initial: np.ndarray, sigma: float, iterations: int = 2,
                        native: bool = True) -> IntensityFits:
    """Least-squares fit of a blurred ellipse to the grey levels of K pixel sets at once.

    Model of pixel p of set k: I(p) = (1 + g . (p - c0) / a0) (in + (out - in) Phi(s(p) /
    sigma)), s = signed Sampson distance to ellipse k (positive outside), Phi the standard
    normal CDF: a step edge seen through a Gaussian blur, under a shading gain that is
    linear across the disk (vignetting, uneven light: without it a gain ramp of a few %
    moves the centre by ~0.03 px), c0 and a0 the starting centre and major axis.
    10 unknowns per set (ellipse, sigma, in, out, g) by Gauss–Newton. With independent pixel noise this is the maximum-likelihood edge
    fit (the dual-conic fit works on smoothed gradients, whose noise is correlated and
    weighted far from optimally); the model is centrally symmetric, so like fit_dual its
    centre carries no bias of its own for a centrally symmetric image.

    pixels (N, 2), values (N,) grey levels, starts (K+1,), initial (K, 5) params, sigma
    the starting blur (px), iterations Gauss–Newton steps (from an edge fit within a few
    hundredths of a pixel, 2 converge: more change rig.bench_disks' RMS by < 1e-4 px).
    native: the C++ loop (rigcal.targets._edges, same formulas, ~15x faster) when it is
    built; False forces this numpy form. A set whose fit fails (fewer than 12 pixels,
    singular, sigma <= 0) gets NaN rows.
    """
    pixels, counts = _check_segments(pixels, starts, 0)
    values = np.asarray(values, float)
    if values.shape != (len(pixels),):
        raise InputError(f"must have shape ({len(pixels)},), got {values.shape}", field="values")
    if not (np.isfinite(sigma) and sigma > 0):
        raise InputError(f"must be a positive number of pixels, got {sigma!r}", field="sigma")
    if native and _native is not None:
        return _native_intensity_fits(pixels, values, np.asarray(starts), initial, sigma,
                                      iterations)
    K = len(counts)
    padding = _padding(counts)
    seg = padding.seg
    params = np.array(initial, float).reshape(K, 5)
    s = _sampson(pixels, params, jacobian=False, seg=seg)[0]
    # starting levels: the means of the pixels well inside and well outside the edge
    inside, outside = s < -0.5 * sigma, s > 0.5 * sigma
    levels = np.column_stack([
        segment_sums(values * inside, counts) / np.maximum(segment_sums(inside * 1.0, counts), 1),
        segment_sums(values * outside, counts) / np.maximum(segment_sums(outside * 1.0, counts), 1)])
    # shading: gain 1 + g . (p - c0) / a0 about the starting centre and major axis
    shading_xy = (pixels - params[seg, :2]) / params[seg, 2:3]
    shading = np.zeros((K, 2))
    blur = np.full(K, float(sigma))
    ok = counts >= 12
    residual = np.zeros(len(pixels))
    covariances = np.full((K, 2, 2), np.nan)
    for iteration in range(iterations):
        s, J = _sampson(pixels, params, jacobian=True, seg=seg)
        z = s / blur[seg]
        phi = np.exp(-0.5 * z * z) / np.sqrt(2 * np.pi)
        cdf = _normal_cdf(z, phi)
        contrast = levels[:, 1] - levels[:, 0]
        gain = 1 + np.einsum("ni,ni->n", shading[seg], shading_xy)
        radiance = levels[seg, 0] + contrast[seg] * cdf
        residual = gain * radiance - values
        # Gauss–Newton from the edge fit (within ~0.02 px: no damping needed); the
        # derivatives of I in (ellipse, sigma, in, out, shading)
        slope = gain * contrast[seg] * phi / blur[seg]
        D = np.column_stack([slope[:, None] * J, -slope * z, gain * (1 - cdf), gain * cdf,
                             radiance[:, None] * shading_xy])                 # (N, 10)
        normal, gradient = segment_normal_equations(D, residual, padding)
        variance = segment_sums(residual ** 2, counts) / np.maximum(counts - 10, 1)
        covariances = variance[:, None, None] * batched_inverse(
            np.where(ok[:, None, None], normal, np.eye(10)))[:, :2, :2]
        step, solved = batched_solve(normal, -gradient)
        ok &= solved
        step[~ok] = 0
        params += step[:, :5]
        blur += step[:, 5]
        levels += step[:, 6:8]
        shading += step[:, 8:]
        ok &= blur > 0
        blur[~ok] = sigma
    rms = np.sqrt(segment_sums(residual ** 2, counts) / np.maximum(counts, 1))
    params = _canonical_batch(params)
    for array in (params, levels, covariances):
        array[~ok] = np.nan
    blur[~ok] = np.nan
    rms[~ok] = np.nan
    return IntensityFits(params, blur, levels, rms, covariances)


def _native_intensity_fits(pixels, values, starts, initial, sigma, iterations) -> IntensityFits:
    return _native_result(*_native.fit_intensity(
        pixels, values, starts.astype(np.int64), np.asarray(initial, float).reshape(-1, 5),
        float(sigma), int(iterations)))


def _native_result(params, blur, levels, rms, ok, covariances) -> IntensityFits:
    ok = ok & np.all(np.isfinite(params), axis=1)
    params[ok] = _canonical_batch(params[ok])
    params[~ok], levels[~ok], covariances[~ok] = np.nan, np.nan, np.nan
    blur[~ok], rms[~ok] = np.nan, np.nan
    return IntensityFits(params, blur, levels, rms, covariances)


def fit_intensity_image(grey: np.ndarray, initial: np.ndarray, half_widths: np.ndarray, *,
                        sigma: float, iterations: int = 2, native: bool = True):
    """fit_intensity_batch on the ring_pixels of every ellipse of an image: grey (H, W)
    float, initial (K, 5), half_widths (K,) of the zones (Sampson distance, px). Returns
    (IntensityFits, counts (K,) pixels per zone). The C++ form scans each zone itself."""
    grey = np.asarray(grey)
    if grey.ndim != 2:
        raise InputError(f"must be an (H, W) image, got shape {grey.shape}", field="grey")
    initial = np.asarray(initial, float).reshape(-1, 5)
    half_widths = np.asarray(half_widths, float).reshape(-1)
    if len(half_widths) != len(initial):
        raise InputError(f"must have one zone per ellipse ({len(initial)}), got "
                         f"{len(half_widths)}", field="half_widths")
    if not (np.isfinite(sigma) and sigma > 0):
        raise InputError(f"must be a positive number of pixels, got {sigma!r}", field="sigma")
    if native and _native is not None:
        *fits, counts = _native.fit_intensity_image(
            grey.astype(np.float32, copy=False), initial, half_widths, float(sigma),
            int(iterations))
        return _native_result(*fits), counts
    pixels, counts = ring_pixels(initial, half_widths, grey.shape)
    fits = fit_intensity_batch(pixels.astype(float), grey[pixels[:, 1], pixels[:, 0]],
                               np.concatenate([[0], np.cumsum(counts)]), initial=initial,
                               sigma=sigma, iterations=iterations, native=False)
    return fits, counts
