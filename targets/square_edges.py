"""Corners of dark quadrilaterals from their fitted edges: each side's grey levels fitted with
a blurred step edge, each corner the intersection of its two sides, with its covariance.

Side model (the blurred-step model of targets.ellipse_intensity's disk fit, with a straight
edge bent by a curvature term): in the side's frame (origin m at the rough side's midpoint,
unit tangent u, unit normal n pointing out of the quad, tau = u . (p - m) / h with h the
half length), the edge is the curve  s = a + b tau + c tau^2  (s = n . (p - m)), and pixel p
has the grey level  lo + (hi - lo) Phi((n . (p - m) - a - b tau - c tau^2) / sigma).
Unknowns per side: a, b, c (px), sigma (blur, px), lo, hi; Gauss-Newton over every side of
an image at once (targets.ellipse_batch's segmented solves).  The curvature c follows lens
distortion: a straight side imaged through a fisheye bends by a pixel or more over a square,
and a straight line fitted to it would put the corner where the chord goes (0.1-0.2 px off).

Pixels used: within `half_width` of the rough edge across it and `end_gap` short of either
end along it (there the other side's blur reaches in); the two end gaps are what the corner
is extrapolated across.  The covariance of (a, b, c) is s^2 (D^T D)^-1 of the last step
(independent pixel noise: s^2 the residuals' variance), propagated to the corner through the
intersection (its Jacobian by central differences).

Pixel convention: (0, 0) is the centre of the top-left pixel, x right, y down.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from rigcal.targets.ellipse_batch import (batched_inverse, batched_solve, segment_normal_equations,
                                          segment_padding, segment_sums)
from rigcal.targets.ellipse_intensity import _normal_cdf

#: Shortest fitted span (px along the side) whose curvature is fitted; shorter sides are
#: fitted straight.
MIN_CURVED_SPAN_PX = 16.0
#: Gauss-Newton steps per side fit (from the rough edge: the first steps move it by up to
#: a pixel or two, then it converges quadratically).
ITERATIONS = 6
#: Fewest pixels a side's fit takes (6 unknowns).
MIN_SIDE_PIXELS = 24
#: The blur of a step edge integrated over a pixel is at least a square pixel's: its width
#: across the edge has the variance 1/12 px^2 of a unit box.  Sharper fits (JPEG
#: sharpening, an edge along a pixel row) are held at it: below, an edge between two pixel
#: centres fits equally well anywhere between them.
MIN_SIGMA_PX = 12 ** -0.5
#: A fit's blur above this (px) is no edge (a shadow, the neighbour's edge).
MAX_SIGMA_PX = 8.0


class SideFits(NamedTuple):
    """K fitted sides (module docstring): frames m, u, n (K, 2), half lengths h (K,), curve
    (K, 3) = (a, b, c) px, its covariance (K, 3, 3) px^2, sigma (K,) px, levels (K, 2) (lo,
    hi), rms (K,) grey levels, counts (K,) pixels, ok (K,) bool."""

    m: np.ndarray
    u: np.ndarray
    n: np.ndarray
    h: np.ndarray
    curve: np.ndarray
    covariance: np.ndarray
    sigma: np.ndarray
    levels: np.ndarray
    rms: np.ndarray
    counts: np.ndarray
    ok: np.ndarray


def side_frames(quads: np.ndarray) -> tuple[np.ndarray, ...]:
    """Frames of the 4 sides of Q quads (Q, 4, 2) whose corners go clockwise on the image
    (y down): side k runs from corner k to corner k + 1.  Returns m, u, n (Q * 4, 2) and
    h (Q * 4,), side 4 q + k of quad q; n points out of the quad."""
    start, end = quads, np.roll(quads, -1, axis=1)
    m = 0.5 * (start + end)
    d = end - start
    h = 0.5 * np.linalg.norm(d, axis=-1)
    u = d / np.maximum(2 * h, 1e-12)[..., None]
    n = np.stack([u[..., 1], -u[..., 0]], axis=-1)      # clockwise corners (y down): out
    return m.reshape(-1, 2), u.reshape(-1, 2), n.reshape(-1, 2), h.reshape(-1)


def _band_pixels(shape, m, u, n, h, half_width, end_gap):
    """Integer pixels (N, 2) of every side's band |s| <= half_width, |t| <= h - end_gap, in
    the image, side after side (each row-major), with each side's counts (K,): every side's
    bounding box scanned at once, padded to the largest."""
    height, width = shape
    reach_t = np.maximum(h - end_gap, 0.0)
    extent = np.abs(reach_t[:, None] * u) + np.abs(half_width[:, None] * n)     # (K, 2)
    low = np.maximum(np.floor(m - extent).astype(int), 0)
    high = np.minimum(np.ceil(m + extent).astype(int), [width - 1, height - 1])
    span = np.maximum(high - low + 1, 0)                                        # (K, 2)
    if len(m) == 0 or span.max(initial=0) == 0:
        return np.zeros((0, 2), int), np.zeros(len(m), int)
    ys, xs = np.mgrid[0:span[:, 1].max(), 0:span[:, 0].max()]
    x = low[:, 0, None, None] + xs                                              # (K, H, W)
    y = low[:, 1, None, None] + ys
    inside = (xs < span[:, 0, None, None]) & (ys < span[:, 1, None, None])
    dx, dy = x - m[:, 0, None, None], y - m[:, 1, None, None]
    along = dx * u[:, 0, None, None] + dy * u[:, 1, None, None]
    across = dx * n[:, 0, None, None] + dy * n[:, 1, None, None]
    inside &= (np.abs(along) <= reach_t[:, None, None]) \
        & (np.abs(across) <= half_width[:, None, None]) & (reach_t[:, None, None] > 0)
    return np.column_stack([x[inside], y[inside]]), inside.sum(axis=(1, 2))


def fit_sides(grey: np.ndarray, m: np.ndarray, u: np.ndarray, n: np.ndarray, h: np.ndarray, *,
              half_width: np.ndarray, end_gap: np.ndarray, sigma: float = 1.0,
              curved: bool = True, iterations: int = ITERATIONS) -> SideFits:
    """The blurred-edge fit (module docstring) of K sides: grey (H, W) float grey levels;
    frames m, u, n (K, 2), h (K,) (side_frames); half_width, end_gap (K,) px; sigma the
    starting blur, px; curved False fixes c = 0 (straight edges), as it is on every side
    whose fitted span is shorter than MIN_CURVED_SPAN_PX."""
    K = len(m)
    pixels, counts = _band_pixels(grey.shape, m, u, n, h, half_width, end_gap)
    padding = segment_padding(counts)
    seg = padding.seg
    values = grey[pixels[:, 1], pixels[:, 0]].astype(float)
    rel = pixels - m[seg]
    s = np.einsum("ni,ni->n", rel, n[seg])
    tau = np.einsum("ni,ni->n", rel, u[seg]) / np.maximum(h[seg], 1e-12)
    inner, outer = s < -1.5 * sigma, s > 1.5 * sigma
    levels = np.column_stack([
        segment_sums(values * inner, counts) / np.maximum(segment_sums(inner * 1.0, counts), 1),
        segment_sums(values * outer, counts) / np.maximum(segment_sums(outer * 1.0, counts), 1)])
    curve, blur = np.zeros((K, 3)), np.full(K, float(sigma))
    ok = counts >= MIN_SIDE_PIXELS
    covariance = np.full((K, 3, 3), np.nan)
    residual = np.zeros(len(values))
    # the curvature only where the fitted span is long enough to measure it (on a short
    # side it is extrapolated across both end gaps with a standard deviation of pixels)
    bends = curved & (2 * (h - end_gap) >= MIN_CURVED_SPAN_PX)
    free = 3
    for _ in range(iterations):
        z = (s - curve[seg, 0] - curve[seg, 1] * tau - curve[seg, 2] * tau * tau) / blur[seg]
        phi = np.exp(-0.5 * z * z) / np.sqrt(2 * np.pi)
        cdf = _normal_cdf(z, phi)
        contrast = levels[:, 1] - levels[:, 0]
        residual = levels[seg, 0] + contrast[seg] * cdf - values
        slope = -contrast[seg] * phi / blur[seg]                  # dI / d(edge offset)
        D = np.column_stack([slope, slope * tau, slope * tau * tau * bends[seg], slope * z,
                             1 - cdf, cdf])
        normal, gradient = segment_normal_equations(D, residual, padding)
        normal[~bends, 2, 2] = 1.0                  # c stays 0 on straight sides
        normal[~ok] = np.eye(normal.shape[1])
        step, solved = batched_solve(normal, -gradient)
        ok &= solved
        step[~ok] = 0
        variance = segment_sums(residual ** 2, counts) / np.maximum(counts - D.shape[1], 1)
        inverse = batched_inverse(normal)[:, :free, :free]
        covariance = np.zeros((K, 3, 3))
        covariance[:, :free, :free] = variance[:, None, None] * inverse
        covariance[~bends, 2, :] = covariance[~bends, :, 2] = 0.0
        # steps bounded to 1 px of the edge and half the blur: a sharp edge (blur ~0.3 px,
        # about the pixels' own width) would otherwise overshoot to a negative blur
        with np.errstate(divide="ignore", invalid="ignore"):
            bound = np.minimum(1.0 / np.abs(step[:, :free]).max(axis=1),
                               0.5 * blur / np.abs(step[:, free]))
        step *= np.minimum(np.nan_to_num(bound, nan=1.0, posinf=1.0), 1.0)[:, None]
        curve[:, :free] += step[:, :free]
        blur = np.maximum(blur + step[:, free], MIN_SIGMA_PX)
        levels += step[:, free + 1:]
    ok &= blur < MAX_SIGMA_PX
    rms = np.sqrt(segment_sums(residual ** 2, counts) / np.maximum(counts, 1))
    ok &= np.all(np.isfinite(curve), axis=1) & np.all(np.isfinite(covariance), axis=(1, 2))
    return SideFits(m, u, n, h, curve, covariance, blur, levels, rms, counts, ok)


def _curve_points(m, u, n, h, curve, tau):
    """Image points (..., 2) of side curves at tau (...,) and their derivatives d/dtau."""
    a, b, c = curve[..., 0], curve[..., 1], curve[..., 2]
    offset = a + b * tau + c * tau * tau
    point = m + (h * tau)[..., None] * u + offset[..., None] * n
    return point, h[..., None] * u + (b + 2 * c * tau)[..., None] * n


def _intersections(first, second, curve_1, curve_2) -> np.ndarray:
    """(N, 2) intersections of the curve of side `first` near its end (tau = +1) with the
    curve of `second` near its start (tau = -1): Newton from the ends.  first, second:
    tuples (m, u, n, h) of (N, ...) arrays."""
    tau = np.column_stack([np.ones(len(curve_1)), -np.ones(len(curve_2))])
    for _ in range(6):
        p1, d1 = _curve_points(*first, curve_1, tau[:, 0])
        p2, d2 = _curve_points(*second, curve_2, tau[:, 1])
        # [d1, -d2] step = p2 - p1, by Cramer's rule (one 2 x 2 system per corner)
        rhs = p2 - p1
        det = d2[:, 0] * d1[:, 1] - d1[:, 0] * d2[:, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            step = np.column_stack([(d2[:, 0] * rhs[:, 1] - d2[:, 1] * rhs[:, 0]) / det,
                                    (d1[:, 0] * rhs[:, 1] - d1[:, 1] * rhs[:, 0]) / det])
        tau = tau + step                                        # NaN where det = 0
    return _curve_points(*first, curve_1, tau[:, 0])[0]


def corners_of_quads(fits: SideFits, *, grow: float = 0.0
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(corners (Q, 4, 2), covariances (Q, 4, 2, 2) px^2, ok (Q, 4)) of the quads whose 4
    sides each are `fits` (Q * 4 sides, side_frames' order): corner k is where side k - 1
    meets side k, every side first moved out of its quad by `grow` px; ok when both sides'
    fits are."""
    Q = len(fits.m) // 4
    q = np.repeat(np.arange(Q), 4)
    k = np.tile(np.arange(4), Q)
    first, second = 4 * q + (k - 1) % 4, 4 * q + k          # side ending / starting at k
    frames = [tuple(a[index] for a in (fits.m, fits.u, fits.n, fits.h))
              for index in (first, second)]
    curve = fits.curve + np.array([grow, 0.0, 0.0])
    curve_1, curve_2 = curve[first], curve[second]
    corners = _intersections(*frames, curve_1, curve_2)
    # Jacobian of the corner in the 6 curve parameters, by central differences (0.01 px
    # steps: the intersection is smooth, and it is exact to ~1e-12 px)
    step = 1e-2
    jacobian = np.zeros((len(corners), 2, 6))
    for j in range(6):
        delta = np.zeros((len(corners), 6))
        delta[:, j] = step
        plus = _intersections(*frames, curve_1 + delta[:, :3], curve_2 + delta[:, 3:])
        minus = _intersections(*frames, curve_1 - delta[:, :3], curve_2 - delta[:, 3:])
        jacobian[:, :, j] = (plus - minus) / (2 * step)
    blocks = np.zeros((len(corners), 6, 6))
    blocks[:, :3, :3] = fits.covariance[first]
    blocks[:, 3:, 3:] = fits.covariance[second]
    covariance = jacobian @ blocks @ np.swapaxes(jacobian, 1, 2)
    ok = fits.ok[first] & fits.ok[second] & np.all(np.isfinite(corners), axis=1) \
        & np.all(np.isfinite(covariance), axis=(1, 2))
    return corners.reshape(Q, 4, 2), covariance.reshape(Q, 4, 2, 2), ok.reshape(Q, 4)
