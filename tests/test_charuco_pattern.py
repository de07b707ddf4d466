"""ChArUco views cv2.aruco cannot read (targets/charuco_pattern.py: the board placed by its
whole pattern) and corners near the image's edge (cut patches in targets/charuco.py)."""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from rigcal.targets.charuco import CharucoOptions, detect_charuco, find_markers
from rigcal.targets.specs.loader import resolve_spec
from test_charuco import SIZE, _errors, _view

# 70 degrees of tilt at 0.8 m, 1.5 px blur, 3 % noise: a marker's bit is ~1.3 px across the
# tilt and cv2.aruco reads none.  bench/charuco.py measures the pattern fit's corners there
# at 0.045 px RMS (p95 0.09 px); a corner given a wrong id is a whole square (>= 10 px) off.
STEEP = dict(tilt_deg=70, distance=0.8, blur=1.5, noise=0.03, seed=1)
STEEP_WORST_PX = 0.3


@pytest.fixture(scope="module")
def board():
    return resolve_spec("charuco_7x5")


@pytest.fixture(scope="module")
def steep(board):
    return _view(board, **STEEP)


def test_a_view_with_no_readable_marker_is_placed_by_its_pattern(board, steep):
    image, truth = steep
    assert len(find_markers(image, board).ids) == 0          # OpenCV's three windows
    unread = detect_charuco(image, board, CharucoOptions(pattern=False))
    assert len(unread) == 0 and "no marker" in unread.problem
    found = detect_charuco(image, board)
    inside = np.all((truth > 4) & (truth < np.array(SIZE) - 5), axis=1)
    assert len(found) >= inside.sum() - 1 and set(found.ids) <= set(np.flatnonzero(inside))
    assert _errors(found, truth).max() < STEEP_WORST_PX


@pytest.mark.parametrize("dictionary", ["DICT_ARUCO_ORIGINAL", "DICT_6X6_100", "DICT_4X4_50"])
def test_the_pattern_of_another_dictionary_places_nothing(board, steep, dictionary):
    """The same squares, other markers: no placement's markers match theirs cell by cell,
    and the view is refused with the reason, never read with wrong ids."""
    other = dataclasses.replace(board, dictionary=dictionary)
    found = detect_charuco(steep[0], other)
    assert len(found) == 0
    assert "by its whole pattern: the markers' bits do not decide" in found.problem


def test_corners_a_few_pixels_inside_the_image_edge_are_fitted(board):
    """The view cropped so that a corner lies 5-6.5 px inside the image's left edge (~0.13 of a
    45 px square): their patches are cut by the edge and still fitted, at the noise-free
    renders' accuracy plus the cut patch's pull (~0.1 px on a strip of a third of it)."""
    image, truth = _view(board, tilt_deg=20)
    column = truth[:, 0].reshape(board.squares_y - 1, board.squares_x - 1)[:, 1]
    left = int(np.floor(column.min())) - 5                  # that column 5+ px inside
    cropped = np.ascontiguousarray(image[:, left:])
    shifted = truth - [left, 0]
    near = np.flatnonzero((shifted[:, 0] >= 5) & (shifted[:, 0] <= 6.5))
    assert len(near) >= 1
    found = detect_charuco(cropped, board)
    assert set(near) <= set(found.ids)
    assert _errors(found, shifted).max() < 0.2


def test_few_markers_read_with_one_window_send_the_search_to_smaller_ones(board):
    """70 degrees at 0.5 m: the 13 px threshold window reads 2 markers, too few corners for
    growth to spread from; the smaller windows read more and every corner is found."""
    from rigcal.targets.charuco import FEW_MARKERS, corners_from_markers
    image, truth = _view(board, tilt_deg=70, distance=0.5, blur=1.0, noise=0.02, seed=2)
    first = find_markers(image, board, window=13)
    assert len(first.ids) < FEW_MARKERS
    assert len(corners_from_markers(image, board, first)) < 6
    found = detect_charuco(image, board)
    assert list(found.ids) == list(range(len(truth)))
    assert _errors(found, truth).max() < STEEP_WORST_PX


def _reference_correlations(grey, spec, lattice, cells):
    """marker_correlations in numpy, cell by cell (the native kernel's first version): each
    pixel's SUPERSAMPLE^2 samples binned into the marker's bits, blurred by cv2.GaussianBlur
    at every sigma on the first SIGMA_CELLS cells, Pearson's correlation per marker and turn."""
    import cv2
    from rigcal.targets import charuco_pattern as cp
    bits, data = spec.marker_bits, spec.marker_bits - 2
    values = cp._marker_values(spec)                                    # (M, 4, d*d + 1)
    channels = data * data + 2
    gap, size = spec.marker_gap / spec.square_size, spec.marker_size / spec.square_size
    cell_from_pixel = np.linalg.inv(lattice.pixel_from_cell)
    height, width = grey.shape
    out = np.full((len(cells), len(values), 4), np.nan)
    offsets = (np.arange(cp.SUPERSAMPLE) + 0.5) / cp.SUPERSAMPLE - 0.5
    margin = int(np.ceil(3 * max(cp.SIGMAS_PX)))
    sigma_fit, votes, scored = None, {}, 0
    for c, cell in enumerate(cells):
        corners = cp._apply(lattice.pixel_from_cell, cell + gap + size * cp.UNIT)
        if np.any(corners < 0) or np.any(corners > [width - 1, height - 1]):
            continue
        low = np.maximum(np.floor(corners.min(axis=0)).astype(int) - margin, 0)
        high = np.minimum(np.ceil(corners.max(axis=0)).astype(int) + margin,
                          [width - 1, height - 1])
        xs, ys = np.arange(low[0], high[0] + 1), np.arange(low[1], high[1] + 1)
        px, py = np.meshgrid((xs[:, None] + offsets).ravel(), (ys[:, None] + offsets).ravel())
        uv = cp._apply(cell_from_pixel, np.stack([px, py], -1)) - cell
        b = np.floor((uv - gap) / size * bits).astype(int)
        in_data = np.all((b >= 1) & (b <= data), axis=-1)
        in_marker = np.all((b >= 0) & (b < bits), axis=-1)
        in_square = np.all((uv >= 0) & (uv < 1), axis=-1)
        index = np.where(in_data, (b[..., 1] - 1) * data + b[..., 0] - 1,
                         np.where(in_square & ~in_marker, data * data, data * data + 1))
        h, w, s = len(ys), len(xs), cp.SUPERSAMPLE
        index = index.reshape(h, s, w, s).transpose(0, 2, 1, 3).reshape(h * w, -1)
        flat = (np.arange(h * w)[:, None] * channels + index).ravel()
        share = np.bincount(flat, minlength=h * w * channels).astype(np.float32)
        share = np.ascontiguousarray(share.reshape(h, w, channels)[..., :-1]) / s ** 2
        centre = cp._apply(cell_from_pixel, np.stack(np.meshgrid(xs, ys), -1).astype(float)) - cell
        mask = np.all((centre >= gap) & (centre <= gap + size), axis=-1).ravel()
        if mask.sum() < 8:
            continue
        seen = grey[low[1]:high[1] + 1, low[0]:high[0] + 1].astype(float).ravel()[mask]
        seen = seen - seen.mean()
        tried = cp.SIGMAS_PX if sigma_fit is None else [sigma_fit]
        rhos = []
        for sigma in tried:
            blurred = cv2.GaussianBlur(share, (0, 0), sigma).reshape(h * w, -1)[mask]
            model = values @ blurred.T.astype(float)
            model = model - model.mean(axis=-1, keepdims=True)
            rhos.append((model @ seen) / np.maximum(
                np.linalg.norm(model, axis=-1) * np.linalg.norm(seen), 1e-12))
        if sigma_fit is None:
            for sigma, rho in zip(tried, rhos):
                votes[sigma] = votes.get(sigma, 0.0) + float(rho.max())
            scored += 1
            if scored >= cp.SIGMA_CELLS:
                sigma_fit = max(votes, key=votes.get)
        out[c] = max(rhos, key=lambda r: r.max())
    return out


def test_native_marker_correlations_are_the_numpy_reference(board, steep):
    """The native kernel (targets/native/marker_correlation.cc) computes what the numpy loop
    does: the same bins, blur (cv2.GaussianBlur's kernel and border) and correlation; they
    differ only by float32 rounding (the reference's shares, the kernel's Gram matrix: a few
    1e-6 on bench/charuco.py's views, so 1e-5; the 0.2 that separates a matching marker from
    a wrong one is far above it)."""
    from rigcal.targets import charuco_pattern as cp
    image = steep[0]
    lattice = cp.fit_lattice(image, cp.square_lattice(find_markers(image, board).candidates))
    cells = cp._white_cells(lattice)
    native = cp.marker_correlations(image, board, lattice, cells)
    reference = _reference_correlations(image, board, lattice, cells)
    assert np.array_equal(np.isnan(native), np.isnan(reference))
    assert np.isfinite(native).sum() >= 4 * 17 * 4                   # cells inside the image
    np.testing.assert_allclose(native, reference, atol=1e-5, equal_nan=True)


def test_native_marker_correlations_name_a_bad_argument(board, steep):
    from rigcal.targets import _apriltag
    from rigcal.targets import charuco_pattern as cp
    values = cp._marker_values(board)
    with pytest.raises(ValueError, match="values must have shape"):
        _apriltag.marker_correlations(steep[0], np.eye(3), np.zeros((1, 2)), values[:, :, 1:],
                                      gap=0.125, size=0.75, bits=7, sigmas=[1.0])
    with pytest.raises(ValueError, match="sigmas"):
        _apriltag.marker_correlations(steep[0], np.eye(3), np.zeros((1, 2)), values,
                                      gap=0.125, size=0.75, bits=7, sigmas=[])


def test_the_fitted_region_is_held_to_its_prediction_in_board_squares():
    """At steep tilt a square is long and narrow in the image (here 32 x 8 px): a fit 3 px
    along its length is 0.09 of a square off its prediction and kept, though 3 px is more
    than a quarter of the narrow side; a neighbour's corner, one square (8 px) across, is
    refused (charuco.refine_corners' region_in_squares)."""
    from rigcal.targets.charuco import _region_shift_squares, _square_to_quads
    quad = np.array([[[100.0, 50.0], [132.0, 50.0], [132.0, 58.0], [100.0, 58.0]]])
    predicted = _square_to_quads(quad)
    reach, half = np.ones(1), 0.5
    along = _region_shift_squares(_square_to_quads(quad + [3.0, 0.0]), predicted, reach, half)
    across = _region_shift_squares(_square_to_quads(quad + [0.0, 8.0]), predicted, reach, half)
    np.testing.assert_allclose(along, 3.0 / 32.0, rtol=1e-9)       # exact for a translation
    np.testing.assert_allclose(across, 1.0, rtol=1e-9)
    assert along[0] <= CharucoOptions().max_shift_squares < across[0]


def test_black_squares_place_a_view_where_cv2_finds_too_few(board):
    """70 degrees at 0.85 m, 1.5 px blur: cv2.aruco's contours join the black squares at
    their corners, so its candidates hold no diagonal pair (no lattice); black_squares' own
    search (one pixel eroded) finds enough for the whole pattern to place the board."""
    from rigcal.targets import charuco_pattern as cp
    image, truth = _view(board, tilt_deg=70, distance=0.85, blur=1.5, noise=0.03, seed=1)
    markers = find_markers(image, board)
    assert len(markers.ids) == 0 and cp.square_lattice(markers.candidates) is None
    assert len(cp.square_lattice(cp.black_squares(image)).cells) >= cp.MIN_SQUARES
    found = detect_charuco(image, board)
    inside = np.all((truth > 4) & (truth < np.array(SIZE) - 5), axis=1)
    assert len(found) >= inside.sum() - 1 and set(found.ids) <= set(np.flatnonzero(inside))
    assert _errors(found, truth).max() < STEEP_WORST_PX


def test_moved_out_quads_grow_by_the_distance_on_every_side():
    from rigcal.targets.charuco_pattern import _moved_out
    square = np.array([[[10.0, 10.0], [20.0, 10.0], [20.0, 14.0], [10.0, 14.0]]])
    np.testing.assert_allclose(_moved_out(square, 1.5),
                               [[[8.5, 8.5], [21.5, 8.5], [21.5, 15.5], [8.5, 15.5]]])


def _black_square_quads(tilt_deg: float, roll: float, shrink_px: float):
    """(cells (L, 2), quads (L, 4, 2)) of charuco_7x5's black squares seen at tilt_deg
    (f = 600 px, 0.7 m), each quad's corners moved shrink_px towards its centre (the rounded
    tips of an eroded or blurred square's contour)."""
    from rigcal.targets.charuco_pattern import UNIT
    K = np.array([[600.0, 0, 376], [0, 600, 240], [0, 0, 1]])
    R = cv2.Rodrigues(np.array([np.radians(tilt_deg), 0, roll]))[0]
    cells = np.array([(a, b) for b in range(5) for a in range(7) if (a + b) % 2 == 0])
    corners = (cells[:, None] + UNIT) * 0.04
    xyz = np.concatenate([corners, np.zeros(corners.shape[:2] + (1,))], -1) @ R.T \
        + [-0.14, -0.1, 0.7]
    quads = xyz @ K.T
    quads = quads[..., :2] / quads[..., 2:]
    inward = quads.mean(axis=1, keepdims=True) - quads
    return cells, quads + shrink_px * inward / np.linalg.norm(inward, axis=-1, keepdims=True)


def test_the_lattice_orients_long_thin_squares_by_all_their_corners():
    """75 degrees: squares 5 x 30 px whose tips fall 2 px short.  Extrapolated from one small
    quad, a neighbour's first corner alone lay nearer its opposite corner, and the lattice
    turned half way round there (cells inconsistent); by all four corners every square gets
    its cell: the true cells up to one turn and shift."""
    from rigcal.targets.charuco_pattern import _turn_matrix, square_lattice
    cells, quads = _black_square_quads(75, 1.5, 2.0)
    lattice = square_lattice(quads)
    assert len(lattice.cells) == len(cells)
    which = [int(np.argmin(np.linalg.norm(quads.mean(axis=1) - q.mean(axis=0), axis=1)))
             for q in lattice.quads]
    offsets = [lattice.cells @ _turn_matrix(t).T - cells[which] for t in range(4)]
    assert any(np.all(d == d[0]) for d in offsets)


def test_the_second_search_keeps_the_first_searchs_markers_and_squares():
    """The second search skips the first's window (13 px) and is merged with its result:
    markers it did not read again are kept, a candidate it found again is not doubled, and
    an id either search saw twice is left out (two boards of one dictionary)."""
    from rigcal.targets.charuco import Markers, _merged
    quad = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]])
    first = Markers(np.array([1, 2]), np.stack([quad, quad + 10]), np.array([7]),
                    np.stack([quad + 100, quad + 200]))
    second = Markers(np.array([2, 3, 7]), np.stack([quad + 10.2, quad + 20, quad + 30]),
                     np.zeros(0, int), np.stack([quad + 100.5]))
    merged = _merged(second, first)
    assert list(merged.ids) == [2, 3, 1] and list(merged.twice) == [7]
    np.testing.assert_allclose(merged.corners[0], quad + 10.2)       # the second's reading
    np.testing.assert_allclose(merged.candidates, np.stack([quad + 100.5, quad + 200]))


def test_corners_in_one_row_cannot_grow(board):
    """Three markers read along the board's top edge identify corners of one row only: growth
    needs corners in two rows and two columns (step 4), so the pattern is tried for the rest."""
    from rigcal.targets.charuco import _can_grow
    row = board.squares_x - 1                                   # inner corners a row
    assert not _can_grow(board, np.array([1, 2, 3, 4]))         # one row
    assert not _can_grow(board, np.array([2, row + 1]))         # two corners
    assert _can_grow(board, np.array([1, 2, row + 1]))


def test_the_pattern_adds_corners_only_where_it_agrees_with_the_markers(board):
    """The markers' corners (certain) and the pattern's: united where the pattern puts the
    markers' corners where they were found; a placement a square off, which puts another id
    on a found corner, adds nothing."""
    from rigcal.targets.charuco import _agreeing_union
    from rigcal.targets.detections import PointSet
    pixels = 40.0 * np.arange(12).reshape(6, 2)
    def points(ids, where):
        return PointSet(np.array(ids), where, refined=np.ones(len(ids), bool),
                        covariances=np.tile(np.eye(2), (len(ids), 1, 1)),
                        orientation_known=True)
    found = points([1, 2], pixels[[1, 2]])
    agreeing = points([0, 1, 2, 3], pixels[[0, 1, 2, 3]] + 0.05)
    united = _agreeing_union(found, agreeing)
    assert list(united.ids) == [0, 1, 2, 3]
    np.testing.assert_array_equal(united.pixels[1:3], found.pixels)   # the markers' fits kept
    shifted = points([2, 3, 4, 5], pixels[[1, 2, 3, 4]])              # one square off
    assert list(_agreeing_union(found, shifted).ids) == [1, 2]


def test_black_squares_leaves_out_blobs_far_smaller_than_the_squares():
    """Three 30 px squares and a 9 px blob (noise, or a marker's bits): the blob is a
    quadrilateral too, a ninth of their area, and is left out (SQUARES_MIN_AREA)."""
    from rigcal.targets.charuco_pattern import black_squares
    image = np.full((120, 200), 230, np.uint8)
    for x in (20, 80, 140):
        image[40:70, x:x + 30] = 20
    image[100:109, 100:109] = 20
    quads = black_squares(image)
    assert len(quads) == 3
    np.testing.assert_allclose(np.sort(quads.mean(axis=1)[:, 0]), [34.5, 94.5, 154.5], atol=0.5)
