"""Ellipses: the 5-parameter form, conics, and sub-pixel fits of one ellipse (CamCal
manual §3 c).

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
  fit_intensity_*   least squares of the grey levels themselves (targets.ellipse_intensity):
                    a step edge along the ellipse through a Gaussian blur, under a linear
                    shading gain (10 unknowns, Gauss–Newton from the edge fit). With
                    independent pixel noise it is the maximum-likelihood fit, and the least
                    noisy of the three (bench/disks.py); the C++ kernel rigcal.targets._edges
                    runs it.
All fits are exactly centred for a centrally symmetric input (any ellipse seen through
a blur that is the same everywhere), which is why their centres carry no bias of their
own; the perspective bias is a separate matter (targets.disk_bias.perspective_bias).

Batched forms fit every chain of an image at once (targets.ellipse_batch: *_batch;
targets.ellipse_intensity: ring_pixels and the grey-level fits).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from rigcal.errors import InputError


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


def check_points(points: np.ndarray, name: str, minimum: int) -> np.ndarray:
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
    points = check_points(points, "points", 6)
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
    return sampson_residuals(points, params, jacobian=False)[0]


def sampson_residuals(points: np.ndarray, params: np.ndarray, *, jacobian: bool,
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
    points = check_points(points, "points", 6)
    params = np.array(initial, float)
    w = np.ones(len(points)) if weights is None else np.asarray(weights, float)
    for _ in range(iterations):
        r, J = sampson_residuals(points, params, jacobian=True)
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
    r, J = sampson_residuals(points, params, jacobian=True)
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
    pixels = check_points(pixels, "pixels", 6)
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
