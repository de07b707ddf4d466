"""Batched ellipse fits and the intensity-model fit (targets.ellipse, targets.edges,
rigcal.targets._edges): the batched forms equal the one-set forms, the C++ kernel equals
the numpy reference, and the intensity fit is unbiased under shading and less noisy than
the dual conic (synthetic truth, seeded noise)."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from rigcal.errors import InputError
from rigcal.targets import disk_ellipses, edges, ellipse, ellipse_batch, ellipse_intensity

# Batched vs one-set fits: the same arithmetic in another order (sums, LAPACK batch):
# round-off of doubles on ~100 px coordinates.
SAME_FIT_TOL = 1e-9
# C++ vs numpy intensity fit: same formulas, sums in another order, LU vs LAPACK solve.
NATIVE_TOL_PX = 1e-7
# Centre of a synthetic blurred disk (supersampled 8x8, Gaussian blur, no noise): the
# model is exact up to the blur of a curved edge (symmetric) and the supersampling.
NOISE_FREE_CENTRE_TOL_PX = 0.003


def random_ellipses(rng, count, *, size=(640, 480)):
    """(count, 5) ellipses with a in [8, 40] px, b/a in [0.35, 1], inside the image."""
    a = rng.uniform(8, 40, count)
    params = np.column_stack([rng.uniform(60, size[0] - 60, count),
                              rng.uniform(60, size[1] - 60, count), a,
                              a * rng.uniform(0.35, 1.0, count),
                              rng.uniform(-math.pi / 2, math.pi / 2, count)])
    return params


def ellipse_points(params, count, rng, noise):
    angles = np.sort(rng.uniform(0, 2 * math.pi, count))
    c, s = math.cos(params[4]), math.sin(params[4])
    local = np.column_stack([params[2] * np.cos(angles), params[3] * np.sin(angles)])
    return params[:2] + local @ np.array([[c, -s], [s, c]]).T + noise * rng.standard_normal(
        (count, 2))


@pytest.fixture
def point_sets(rng):
    truth = random_ellipses(rng, 12)
    sets = [ellipse_points(p, int(rng.integers(20, 120)), rng, 0.05) for p in truth]
    starts = np.concatenate([[0], np.cumsum([len(s) for s in sets])])
    return sets, np.concatenate(sets), starts


# ----------------------------------------------------------------------------- batched = single

def test_batched_direct_and_geometric_fits_equal_the_one_set_fits(point_sets):
    sets, points, starts = point_sets
    direct = ellipse_batch.fit_direct_batch(points, starts)
    refined = ellipse_batch.refine_geometric_batch(points, starts, direct, iterations=4)
    for k, one in enumerate(sets):
        assert np.allclose(direct[k], ellipse.fit_direct(one), atol=SAME_FIT_TOL)
        fit = ellipse.refine_geometric(one, ellipse.fit_direct(one), iterations=4)
        assert np.allclose(refined.params[k], fit.params, atol=SAME_FIT_TOL)
        assert np.allclose(refined.covariances[k], fit.covariance, rtol=1e-6, atol=1e-15)
        assert refined.rms[k] == pytest.approx(fit.rms, rel=1e-9)


def test_batched_direct_fit_flags_a_set_with_no_ellipse(point_sets):
    sets, _, _ = point_sets
    line = np.column_stack([np.arange(8.0), np.zeros(8)])        # collinear: no ellipse
    points = np.concatenate([sets[0], line, sets[1]])
    starts = np.cumsum([0, len(sets[0]), len(line), len(sets[1])])
    direct = ellipse_batch.fit_direct_batch(points, starts)
    assert np.all(np.isfinite(direct[[0, 2]])) and np.all(np.isnan(direct[1]))


def test_batched_dual_fit_equals_the_one_set_fit(rng):
    params = random_ellipses(rng, 6)
    pixels, counts = ellipse_intensity.ring_pixels(params, np.full(6, 3.0), (480, 640))
    # gradients of a smooth ring profile: along the conic's gradient, with noise
    seg = np.repeat(np.arange(6), counts)
    M = ellipse.conic_from_params(params)[:, :2, :2]
    d = pixels - params[seg, :2]
    g = np.einsum("nij,nj->ni", M[seg], d) + 1e-3 * rng.standard_normal(d.shape)
    starts = np.concatenate([[0], np.cumsum(counts)])
    batch, _ = ellipse_batch.fit_dual_batch(pixels.astype(float), g, starts, initial=params)
    for k in range(6):
        rows = slice(starts[k], starts[k + 1])
        one = ellipse.fit_dual(pixels[rows].astype(float), g[rows], initial=params[k])
        assert np.allclose(batch[k], one.params, atol=SAME_FIT_TOL)


def test_ring_pixels_are_the_zone_of_a_brute_force_scan(rng):
    params = random_ellipses(rng, 30)
    params[:, 3] = np.maximum(params[:, 3], 2.5)                # the detector's minimum b
    half_widths = rng.uniform(0.5, 6.0, 30)
    pixels, counts = ellipse_intensity.ring_pixels(params, half_widths, (480, 640))
    starts = np.concatenate([[0], np.cumsum(counts)])
    xs, ys = np.meshgrid(np.arange(640), np.arange(480))
    every = np.column_stack([xs.ravel(), ys.ravel()]).astype(float)
    for k in range(30):
        near = np.abs(ellipse.sampson_distances(every, params[k])) <= half_widths[k]
        assert np.array_equal(every[near].astype(int), pixels[starts[k]:starts[k + 1]])


def test_chain_set_equals_one_chain_at_a_time():
    image = np.full((200, 260), 200, np.uint8)
    cv2.ellipse(image, (80, 100), (40, 25), 20, 0, 360, 30, -1, cv2.LINE_AA)
    cv2.ellipse(image, (190, 90), (30, 30), 0, 0, 360, 30, -1, cv2.LINE_AA)
    cv2.line(image, (20, 180), (240, 185), 30, 3)                 # an open chain
    options = edges.EdgeOptions()
    grads = edges.gradients(edges.as_grey_float(image), sigma=options.sigma)
    edge_map = edges.edge_map(grads, options)
    chains = edges.closed_chain_set(grads, edge_map, options)
    assert len(chains) == 2                                       # the line is no closed chain
    for chain in chains.chains():
        points, _, _ = edges.subpixel_edges(grads, chain.pixels)
        assert np.array_equal(points, chain.points)
        assert edges._is_closed(points, options.closure_gap)


# ----------------------------------------------------------------------------- intensity fit

def blurred_disk_image(params, *, size=(160, 160), blur=1.2, inside=40.0, outside=210.0,
                       ramp=(0.0, 0.0), supersample=8):
    """(H, W) float32 grey levels of a dark ellipse on a bright ground, box-filtered over
    each pixel (supersampled), Gaussian-blurred, times a linear gain 1 + ramp . (p - c) / a."""
    w, h = size
    n = supersample
    offsets = (np.arange(n) + 0.5) / n - 0.5
    xs = np.arange(w)[None, :, None, None] + offsets[None, None, None, :]
    ys = np.arange(h)[:, None, None, None] + offsets[None, None, :, None]
    c, s = math.cos(params[4]), math.sin(params[4])
    u = c * (xs - params[0]) + s * (ys - params[1])
    v = -s * (xs - params[0]) + c * (ys - params[1])
    inside_mask = (u / params[2]) ** 2 + (v / params[3]) ** 2 <= 1
    cover = inside_mask.mean(axis=(2, 3))
    image = cv2.GaussianBlur((outside + (inside - outside) * cover).astype(np.float32),
                             (0, 0), blur)
    gx, gy = np.meshgrid((np.arange(w) - params[0]) / params[2],
                         (np.arange(h) - params[1]) / params[2])
    return (image * (1 + ramp[0] * gx + ramp[1] * gy)).astype(np.float32)


TRUE = np.array([80.3, 79.6, 30.0, 17.0, 0.4])
START = TRUE + np.array([0.03, -0.02, 0.1, -0.1, 0.01])         # an edge fit's error


@pytest.mark.parametrize("ramp", [(0.0, 0.0), (0.08, -0.05)], ids=["even light", "shaded"])
def test_intensity_fit_finds_the_centre_under_shading(ramp):
    grey = blurred_disk_image(TRUE, ramp=ramp)
    fits, counts = ellipse_intensity.fit_intensity_image(grey, START[None], np.array([6.0]), sigma=1.0)
    assert counts[0] > 500
    assert np.linalg.norm(fits.params[0, :2] - TRUE[:2]) < NOISE_FREE_CENTRE_TOL_PX
    assert fits.sigma[0] == pytest.approx(np.hypot(1.2, 1 / math.sqrt(12)), rel=0.1)
    assert fits.levels[0] == pytest.approx([40.0, 210.0], abs=2.0)


def test_native_intensity_fit_equals_the_numpy_reference(rng):
    assert ellipse_intensity._native is not None, "rigcal.targets._edges is not built (make setup)"
    grey = blurred_disk_image(TRUE, ramp=(0.05, 0.02)) + rng.normal(0, 4, (160, 160))
    starts = np.vstack([START, START + [0.2, 0.1, -0.3, 0.2, -0.02]])
    zones = np.array([6.0, 3.0])
    native, native_counts = ellipse_intensity.fit_intensity_image(grey, starts, zones, sigma=1.0)
    numpy_, numpy_counts = ellipse_intensity.fit_intensity_image(grey, starts, zones, sigma=1.0,
                                                       native=False)
    assert np.array_equal(native_counts, numpy_counts)
    for a, b in zip(native, numpy_):
        assert np.allclose(a, b, atol=NATIVE_TOL_PX)


def test_intensity_fit_is_less_noisy_than_the_dual_conic(rng):
    """Centre scatter over 24 noise draws (3 % of full scale on a 170-level step): the
    least-squares fit of the grey levels against the dual conic of smoothed gradients."""
    clean = blurred_disk_image(TRUE, blur=1.5)
    errors = {"intensity": [], "dual": []}
    for _ in range(24):
        grey = clean + rng.normal(0, 0.03 * 255, clean.shape).astype(np.float32)
        grads = edges.gradients(grey, sigma=1.0)
        for fit in errors:
            zone = np.array([6.0 if fit == "intensity" else 3.0])
            refined, _ = disk_ellipses.FITTERS[fit].refine(START[None], np.eye(2)[None], grads, zone)
            errors[fit].append(np.linalg.norm(refined[0, :2] - TRUE[:2]))
    rms = {fit: float(np.sqrt(np.mean(np.square(e)))) for fit, e in errors.items()}
    # measured 0.81 of the dual conic's scatter on these draws (the benchmark: 0.7 at 60
    # degrees, 1.5 px blur, 3 % noise); 0.9 still fails a fit no better than the dual
    assert rms["intensity"] < 0.9 * rms["dual"], rms


def test_a_failed_intensity_fit_is_nan_and_the_edge_fit_is_kept():
    grey = np.full((60, 60), 128, np.float32)                     # flat: no edge at all
    fits, _ = ellipse_intensity.fit_intensity_image(grey, np.array([[30.0, 30.0, 10.0, 8.0, 0.0]]),
                                          np.array([3.0]), sigma=1.0)
    assert np.all(np.isnan(fits.params))
    grads = edges.gradients(grey, sigma=1.0)
    start = np.array([[30.0, 30.0, 10.0, 8.0, 0.0]])
    refined, covariance = disk_ellipses.FITTERS["intensity"].refine(start, np.eye(2)[None], grads,
                                                            np.array([3.0]))
    assert np.array_equal(refined, start) and np.array_equal(covariance, np.eye(2)[None])


BAD_INPUTS = [
    ("starts not from 0", lambda: ellipse_batch.fit_direct_batch(np.zeros((12, 2)), np.array([1, 12])),
     InputError, "starts"),
    ("run too short", lambda: ellipse_batch.fit_direct_batch(np.zeros((12, 2)),
                                                       np.array([0, 3, 12])), InputError,
     "starts"),
    ("values shape", lambda: ellipse_intensity.fit_intensity_batch(
        np.zeros((12, 2)), np.zeros(11), np.array([0, 12]), initial=START[None], sigma=1.0),
     InputError, "values"),
    ("sigma not positive", lambda: ellipse_intensity.fit_intensity_image(
        np.zeros((20, 20)), START[None], np.array([3.0]), sigma=0.0), InputError, "sigma"),
    ("zones per ellipse", lambda: ellipse_intensity.fit_intensity_image(
        np.zeros((20, 20)), START[None], np.array([3.0, 3.0]), sigma=1.0), InputError,
     "half_widths"),
    ("grey not 2-D", lambda: ellipse_intensity.fit_intensity_image(
        np.zeros((20, 20, 3)), START[None], np.array([3.0]), sigma=1.0), InputError, "grey"),
    ("gradients without image", lambda: disk_ellipses.FITTERS["intensity"].refine(
        START[None], np.eye(2)[None], edges.Gradients(*(np.zeros((20, 20), np.float32),) * 3),
        np.array([3.0])), InputError, "grads"),
]


@pytest.mark.parametrize("label, call, error, words", BAD_INPUTS, ids=[b[0] for b in BAD_INPUTS])
def test_bad_inputs(label, call, error, words):
    with pytest.raises(error, match=words):
        call()


def test_intensity_fit_covariance_predicts_its_scatter(rng):
    """Independent pixel noise: s^2 (D^T D)^-1 is the centre's covariance. 40 draws give
    the empirical sigma to ~8 % (per coordinate, 80 samples), so 0.75..1.33 is ~3.5 sigma."""
    clean = blurred_disk_image(TRUE, blur=1.0)
    centres, predicted = [], []
    for _ in range(40):
        grey = clean + rng.normal(0, 6.0, clean.shape).astype(np.float32)
        fits, _ = ellipse_intensity.fit_intensity_image(grey, START[None], np.array([6.0]), sigma=1.0)
        centres.append(fits.params[0, :2])
        predicted.append(np.trace(fits.covariances[0]) / 2)
    empirical = np.sqrt(np.mean(np.var(np.array(centres), axis=0, ddof=1)))
    assert 0.75 < np.sqrt(np.mean(predicted)) / empirical < 1.33
