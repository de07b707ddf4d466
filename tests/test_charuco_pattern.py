"""ChArUco views cv2.aruco cannot read (targets/charuco_pattern.py: the board placed by its
whole pattern) and corners near the image's edge (cut patches in targets/charuco.py)."""
from __future__ import annotations

import dataclasses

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
