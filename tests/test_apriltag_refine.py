"""Blurred-step edge fits of AprilTag corners (targets/native/apriltag_refine.cc): no sub-pixel
phase bias on sharp axis-aligned edges, the blur recovered, noise averaged, bad inputs; and the
AprilGrid's staged passes (tags_missing_in_view)."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from rigcal.targets import _apriltag
from rigcal.targets.aprilgrid_completion import tags_missing_in_view
from rigcal.targets.aprilgrid_layout import kalibr_aprilgrid_corners
from rigcal.targets.apriltag_passes import TagDetections
from rigcal.targets.apriltag_refine import refine_tag_edges

SUPERSAMPLE = 16   # samples per pixel side: edge positions exact to ~1/32 px per row, and
#                    averaged over the many rows of a side
BLACK, WHITE = 40.0, 210.0
SIZE = 96


def square_image(corners: np.ndarray, *, blur_px: float, noise: float, rng) -> np.ndarray:
    """(SIZE, SIZE) uint8: a black quad (corners (4, 2), pixel centres at integers) on white,
    each pixel the mean of SUPERSAMPLE^2 samples over its area, blurred (Gaussian, sigma
    blur_px, applied at the sample resolution, i.e. before the pixel integration as optics
    do), plus Gaussian noise of sigma noise * 255."""
    s = SUPERSAMPLE
    # sample (i, j) of the fine grid sits at pixel coordinate ((j + 0.5) / s - 0.5, ...)
    axis = (np.arange(SIZE * s) + 0.5) / s - 0.5
    x, y = np.meshgrid(axis, axis)
    inside = np.ones(x.shape, bool)
    for a, b in zip(corners, np.roll(corners, -1, axis=0)):   # clockwise on screen: inside
        inside &= (b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0]) >= 0   # is right
    fine = np.where(inside, BLACK, WHITE).astype(np.float32)
    if blur_px > 0:
        fine = cv2.GaussianBlur(fine, (0, 0), blur_px * s)
    image = fine.reshape(SIZE, s, SIZE, s).mean(axis=(1, 3))
    image = image + rng.normal(0.0, noise * 255.0, image.shape)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def exact_square_image(corners: np.ndarray) -> np.ndarray:
    """(SIZE, SIZE) uint8 of an axis-aligned black square (corners (4, 2)): exact pixel-area
    coverage (a supersampled render quantises an axis-aligned edge to 1/SUPERSAMPLE px)."""
    (x0, y0), (x1, y1) = corners.min(axis=0), corners.max(axis=0)
    centres = np.arange(SIZE, dtype=float)

    def coverage(lo, hi):
        return np.clip(np.minimum(hi, centres + 0.5) - np.maximum(lo, centres - 0.5), 0, 1)

    image = WHITE - (WHITE - BLACK) * np.outer(coverage(y0, y1), coverage(x0, x1))
    return np.rint(image).astype(np.uint8)


def tag_quad(*, side: float, angle_deg: float, centre) -> np.ndarray:
    """(4, 2) corners of a square, clockwise on screen."""
    a = np.radians(angle_deg)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    unit = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) * side / 2
    return unit @ R.T + np.asarray(centre, float)


def refine(image, quad, *, start_error_px=0.0, rng=None):
    start = quad
    if start_error_px:
        start = quad + rng.uniform(-start_error_px, start_error_px, quad.shape)
    # A plain black square of "8 cells" with a 4-cell border: the band never leaves it.
    return refine_tag_edges(image, start[None], black_border_bits=4, cells_across=8,
                            initial_error_px=max(1.0, 1.5 * start_error_px))


# Sharp edges (no blur), axis-aligned or nearly: every row of a side has the same sub-pixel
# phase, so an interpolating edge finder's phase error (~0.1 px) would not average out.
# Axis-aligned squares are rendered exactly (8-bit rounding: 1/340 px), the others supersampled
# (averaged along the side).  Measured: <= 0.004 px; tolerance 0.01 px.
SHARP_CORNER_TOLERANCE_PX = 0.01
SHARP_CASES = [(0.0, (47.3, 48.1)), (0.0, (47.5, 48.25)), (0.0, (47.0, 48.0)),
               (0.0, (47.1, 48.4)), (0.0, (47.2, 48.2)),
               (0.4, (47.1, 47.8)), (12.0, (48.2, 47.6))]


@pytest.mark.parametrize("angle,centre", SHARP_CASES)
def test_sharp_edges_have_no_phase_bias(rng, angle, centre):
    quad = tag_quad(side=40.0, angle_deg=angle, centre=centre)
    image = (exact_square_image(quad) if angle == 0 else
             square_image(quad, blur_px=0.0, noise=0.0, rng=rng))
    result = refine(image, quad, start_error_px=1.0, rng=rng)
    assert result.ok.all()
    error = np.linalg.norm(result.corners[0] - quad, axis=-1)
    assert error.max() < SHARP_CORNER_TOLERANCE_PX, error


# Blurred edges: the fitted sigma is the optical blur (the pixel footprint is modelled apart);
# tolerance 0.1 px (the 16x16 supersampled pixel and 8-bit quantisation), corners 0.01 px.
@pytest.mark.parametrize("blur", [0.4, 0.55, 0.7, 1.5, 2.5])   # both sides of the box/Gaussian switch (0.5)
def test_blur_is_recovered_and_corners_stay_unbiased(rng, blur):
    quad = tag_quad(side=44.0, angle_deg=7.0, centre=(47.6, 48.3))
    image = square_image(quad, blur_px=blur, noise=0.0, rng=rng)
    result = refine(image, quad, start_error_px=1.0, rng=rng)
    assert result.ok.all()
    np.testing.assert_allclose(result.sigma, blur, atol=0.1)
    np.testing.assert_allclose(result.contrast, WHITE - BLACK, atol=2.0)
    assert np.linalg.norm(result.corners[0] - quad, axis=-1).max() < 0.01


# Noise 2 % of full scale (5 grey levels) at 1 px blur on a 40 px square: the corner RMS over
# 12 seeds must stay below 0.05 px (issue 4's target; measured ~0.02 px) with no bias above
# 0.02 px (4 sigma of the mean of 48 corners).
NOISY_RMS_TOLERANCE_PX = 0.05
NOISY_BIAS_TOLERANCE_PX = 0.02


def test_noise_is_averaged_along_the_sides(rng):
    errors = []
    for _ in range(12):
        quad = tag_quad(side=40.0, angle_deg=rng.uniform(-45, 45),
                        centre=rng.uniform(46, 50, 2))
        image = square_image(quad, blur_px=1.0, noise=0.02, rng=rng)
        result = refine(image, quad, start_error_px=1.0, rng=rng)
        assert result.ok.all()
        errors.append(result.corners[0] - quad)
    e = np.concatenate(errors)
    assert np.sqrt(np.mean(np.sum(e ** 2, axis=1))) < NOISY_RMS_TOLERANCE_PX
    assert np.linalg.norm(e.mean(axis=0)) < NOISY_BIAS_TOLERANCE_PX


def test_winding_and_per_side_results_follow_the_callers_order(rng):
    quad = tag_quad(side=40.0, angle_deg=5.0, centre=(48.0, 47.5))
    image = square_image(quad, blur_px=1.0, noise=0.0, rng=rng)
    clockwise = refine(image, quad)
    anti = refine(image, quad[::-1].copy())
    np.testing.assert_allclose(anti.corners[0], clockwise.corners[0][::-1], atol=1e-9)
    # side k of the reversed quad is side 2 - k of the original
    np.testing.assert_allclose(anti.sigma[0], clockwise.sigma[0][[2, 1, 0, 3]], atol=1e-9)


def test_a_blank_image_refines_nothing(rng):
    blank = np.full((SIZE, SIZE), 128, np.uint8)
    quad = tag_quad(side=40.0, angle_deg=0.0, centre=(48.0, 48.0))
    result = refine(blank, quad)
    assert not result.ok.any()
    np.testing.assert_array_equal(result.corners[0], quad)   # input kept where not ok


BAD_REFINE_INPUTS = [
    (dict(corners=np.zeros((2, 3, 2))), ValueError, r"corners must have shape \(N, 4, 2\)"),
    (dict(corners=np.zeros((4, 2))), ValueError, r"corners must have shape \(N, 4, 2\)"),
    (dict(image=np.zeros((4, 4), np.uint8)), ValueError, "at least 8x8"),
    (dict(iterations=0), ValueError, "iterations must be >= 1"),
    (dict(initial_error_px=-1.0), ValueError, "initial_error_px must be >= 0"),
]


@pytest.mark.parametrize("kwargs,error,message", BAD_REFINE_INPUTS)
def test_bad_refine_inputs(kwargs, error, message):
    args = {"image": np.full((SIZE, SIZE), 128, np.uint8),
            "corners": tag_quad(side=40.0, angle_deg=0.0, centre=(48, 48))[None],
            "black_border_bits": 2, "cells_across": 10, **kwargs}
    with pytest.raises(error, match=message):
        refine_tag_edges(args.pop("image"), args.pop("corners"), **args)


def test_native_refinement_checks_shapes():
    image = np.zeros((32, 32), np.uint8)
    with pytest.raises(ValueError, match=r"inner, outer and end_margin must have shape"):
        _apriltag.refine_quads_by_edge_model(image, np.zeros((1, 4, 2)), np.ones(1), np.ones(1),
                                             np.ones(1), 1.0, 2)


# ------------------------------------------------------------------ staged AprilGrid passes
GRID_CORNERS = kalibr_aprilgrid_corners(rows=6, cols=6, tag_size=0.088, tag_spacing=0.3)


def _grid_tags(ids, H):
    board = GRID_CORNERS[ids][..., :2].reshape(1, -1, 2)
    corners = cv2.perspectiveTransform(board, H).reshape(-1, 4, 2)
    n = len(ids)
    return TagDetections(np.asarray(ids), corners, np.zeros(n, int), np.full(n, 50.0),
                         np.ones(n, bool), np.full((n, 4, 2, 2), np.nan), np.full(n, np.nan))


def test_missing_tags_are_those_predicted_in_view():
    # 1 px per mm: the 0.788 m grid is ~790 px wide; shifted so that column 0 and the top
    # row fall outside a 600 x 700 image (x = 1000 X - 120, y = 650 - 1000 Y).
    H = np.array([[1000.0, 0, -120], [0, -1000.0, 650], [0, 0, 1]])
    image_shape = (700, 600)
    found = _grid_tags([1, 2, 7, 8, 13, 14], H)
    missing = tags_missing_in_view(found, GRID_CORNERS, image_shape)
    x = GRID_CORNERS[:, :, 0] * 1000 - 120
    y = 650 - GRID_CORNERS[:, :, 1] * 1000
    margin = 1.0
    in_view = np.flatnonzero(np.all((x >= margin) & (x <= image_shape[1] - 1 - margin)
                                    & (y >= margin) & (y <= image_shape[0] - 1 - margin),
                                    axis=1))
    expected = np.setdiff1d(in_view, found.ids)
    np.testing.assert_array_equal(missing, expected)
    assert 0 not in missing and 30 not in missing and 3 in missing
    everything = _grid_tags(list(in_view), H)
    assert len(tags_missing_in_view(everything, GRID_CORNERS, image_shape)) == 0


def test_without_two_found_tags_every_tag_counts_as_missing():
    H = np.array([[1000.0, 0, 10], [0, -1000.0, 650], [0, 0, 1]])
    one = _grid_tags([7], H)
    assert len(tags_missing_in_view(one, GRID_CORNERS, (700, 900))) == 35


# One blur for a tag's four sides: on a foreshortened tag (44 x 13 px, 2-bit border of ~1.3 px
# cells, so the long sides' bands reach only ~1.3 px inside under 1.5 px blur) the short,
# well-sampled sides fix the blur that the long sides cannot separate from their levels.
# Measured over 12 seeded quads with 2 % noise: corner RMS 0.149 px shared vs 0.188 px per
# side; required: shared below 0.9 x per side, and the one blur within 0.1 px of the truth.
SHARED_BLUR_GAIN = 0.9
THIN_BLUR_PX = 1.5


def test_shared_blur_helps_foreshortened_tags():
    rng = np.random.default_rng(7)
    errors = {True: [], False: []}
    for _ in range(12):
        centre = rng.uniform(46, 50, 2)
        a = np.radians(rng.uniform(-30, 30))
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        quad = np.array([[-22, -7], [22, -6], [21, 7], [-21, 6]], float) @ R.T + centre
        image = square_image(quad, blur_px=THIN_BLUR_PX, noise=0.02, rng=rng)
        start = quad + rng.uniform(-1, 1, quad.shape)
        for shared in (True, False):
            result = refine_tag_edges(image, start[None], black_border_bits=2, cells_across=10,
                                      shared_blur=shared)
            assert result.ok.all()
            errors[shared].append(result.corners[0] - quad)
            if shared:
                assert np.ptp(result.sigma) == 0.0   # one blur for the four sides
                assert abs(result.sigma[0, 0] - THIN_BLUR_PX) < 0.1
    rms = {k: np.sqrt(np.mean(np.sum(np.concatenate(v) ** 2, axis=-1)))
           for k, v in errors.items()}
    assert rms[True] < SHARED_BLUR_GAIN * rms[False], rms
