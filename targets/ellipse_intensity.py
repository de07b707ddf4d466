"""The grey-level ellipse fit: the pixel zone around each ellipse (ring_pixels) and a
blurred ellipse fitted to the grey levels in it (fit_intensity_batch / _image), for every
ellipse of an image at once (targets.ellipse_batch's segmented layout); the C++ kernel
rigcal.targets._edges runs the loop when it is built.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from rigcal.errors import InputError
from rigcal.targets.ellipse import conic_from_params, sampson_residuals
from rigcal.targets.ellipse_batch import (batched_inverse, batched_solve, canonical_batch,
                                          check_segments, segment_normal_equations,
                                          segment_padding, segment_sums)

try:
    from rigcal.targets import _edges as _native   # C++ kernels (targets/native/edges)
except ImportError:                                 # not built: the numpy forms serve
    _native = None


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
    # Sampson distance f / |grad f| = f / (2 |M d|) (sampson_residuals, without its per-pixel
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
    hundredths of a pixel, 2 converge: more change bench/disks.py's RMS by < 1e-4 px).
    native: the C++ loop (rigcal.targets._edges, same formulas, ~15x faster) when it is
    built; False forces this numpy form. A set whose fit fails (fewer than 12 pixels,
    singular, sigma <= 0) gets NaN rows.
    """
    pixels, counts = check_segments(pixels, starts, 0)
    values = np.asarray(values, float)
    if values.shape != (len(pixels),):
        raise InputError(f"must have shape ({len(pixels)},), got {values.shape}", field="values")
    if not (np.isfinite(sigma) and sigma > 0):
        raise InputError(f"must be a positive number of pixels, got {sigma!r}", field="sigma")
    if native and _native is not None:
        return _native_intensity_fits(pixels, values, np.asarray(starts), initial, sigma,
                                      iterations)
    K = len(counts)
    padding = segment_padding(counts)
    seg = padding.seg
    params = np.array(initial, float).reshape(K, 5)
    s = sampson_residuals(pixels, params, jacobian=False, seg=seg)[0]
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
        s, J = sampson_residuals(pixels, params, jacobian=True, seg=seg)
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
    params = canonical_batch(params)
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
    params[ok] = canonical_batch(params[ok])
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
