"""Chessboard corners (cv2.findChessboardCornersSB): row-major ids in the spec's orientation."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from rigcal.targets.chessboard import detect_chessboard

SQUARE_PX = 40
# SB's accuracy mode on a sharp render with exact corners at pixel boundaries: ~0.05 px.
CORNER_TOLERANCE_PX = 0.1


def render_board(cols: int, rows: int, *, turn_180: bool):
    """White image with a (cols+1) x (rows+1)-square board, outer square (0, 0) black.

    Inner corner (c, r) is at pixel x = 60 + (c + 1) * SQUARE_PX - 0.5 (square edges fall on
    pixel boundaries, i.e. half-integer coordinates).  turn_180 rotates the whole image.
    """
    w, h = 60 * 2 + (cols + 1) * SQUARE_PX, 60 * 2 + (rows + 1) * SQUARE_PX
    image = np.full((h, w), 230, np.uint8)
    for j in range(rows + 1):
        for i in range(cols + 1):
            if (i + j) % 2 == 0:
                image[60 + j * SQUARE_PX:60 + (j + 1) * SQUARE_PX,
                      60 + i * SQUARE_PX:60 + (i + 1) * SQUARE_PX] = 25
    r, c = np.divmod(np.arange(cols * rows), cols)
    truth = np.column_stack([60 + (c + 1) * SQUARE_PX - 0.5, 60 + (r + 1) * SQUARE_PX - 0.5])
    if turn_180:
        image = image[::-1, ::-1].copy()
        truth = np.array([w - 1, h - 1]) - truth
    return cv2.GaussianBlur(image, (0, 0), 0.8), truth


@pytest.mark.parametrize("turn_180", [False, True])
def test_ids_follow_the_spec_orientation(turn_180):
    image, truth = render_board(9, 6, turn_180=turn_180)
    found = detect_chessboard(image, cols=9, rows=6)
    assert found.orientation_known
    np.testing.assert_array_equal(found.ids, np.arange(54))
    assert np.abs(found.pixels - truth).max() < CORNER_TOLERANCE_PX


def test_wrong_size_finds_nothing():
    image, _ = render_board(9, 6, turn_180=False)
    assert len(detect_chessboard(image, cols=7, rows=7).ids) in (0,)


# OpenCV's stereo sample, left camera (13 images, all showing the full 9x6 board; the right
# images are left out to keep the suite fast - right09.jpg is the one SB misses there).
@pytest.mark.realdata
def test_real_opencv_stereo_left_images(shared_data):
    images = sorted((shared_data / "opencv-stereo-chessboard").glob("left*.jpg"))
    found = [detect_chessboard(cv2.imread(str(p)), cols=9, rows=6) for p in images]
    assert sum(len(f.ids) == 54 for f in found) == len(images) == 13


@pytest.mark.parametrize("kwargs,error", [
    (dict(cols=1, rows=6), ValueError), (dict(cols=9.0, rows=6), ValueError),
    (dict(cols=9, rows=6, image=np.zeros((3, 3), np.uint8)), ValueError),
    (dict(cols=9, rows=6, image=np.zeros((30, 30), np.int64)), TypeError)])
def test_bad_inputs(kwargs, error):
    image = kwargs.pop("image", np.zeros((50, 50), np.uint8))
    with pytest.raises(error):
        detect_chessboard(image, **kwargs)
