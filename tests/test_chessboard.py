"""Chessboard corners (cv2.findChessboardCornersSB): row-major ids in the spec's orientation."""
from __future__ import annotations

import functools

import cv2
import numpy as np
import pytest

from rigcal import calib
from rigcal.calib.poses import matrix_from_rotvec
from rigcal.targets import chessboard, render
from rigcal.targets.chessboard import detect_chessboard
from rigcal.targets.specs.loader import resolve_spec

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
@pytest.mark.slow
def test_real_opencv_stereo_left_images(shared_data):
    images = sorted((shared_data / "opencv-stereo-chessboard").glob("left*.jpg"))
    found = [detect_chessboard(cv2.imread(str(p)), cols=9, rows=6) for p in images]
    assert sum(len(f.ids) == 54 for f in found) == len(images) == 13


@pytest.mark.parametrize("kwargs,error", [
    (dict(cols=1, rows=6), ValueError), (dict(cols=9.0, rows=6), ValueError),
    (dict(cols=9, rows=2), ValueError),  # SB itself would raise cv2.error
    (dict(cols=9, rows=6, image=np.zeros((3, 3), np.uint8)), ValueError),
    (dict(cols=9, rows=6, image=np.zeros((30, 30), np.int64)), TypeError)])
def test_bad_inputs(kwargs, error):
    image = kwargs.pop("image", np.zeros((50, 50), np.uint8))
    with pytest.raises(error):
        detect_chessboard(image, **kwargs)


# ------------------------------------------- results that are not this chessboard --

def sb_finds(image, cols, rows) -> bool:
    """Does cv2.findChessboardCornersSB alone report cols x rows corners?  (The
    precondition that makes a refusal test meaningful.)"""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    cv2.setRNGSeed(chessboard.SB_SEED)                  # as detect_chessboard's search
    found, _ = cv2.findChessboardCornersSB(grey, (cols, rows),
                                           flags=chessboard.ChessboardOptions().flags())
    return bool(found)


def rendered_disk_grid():
    """diskgrid_7x6 (12 mm disks, 40 mm pitch) seen 0.35 m away, tilted by (0.3, 0.2) rad;
    SB 'finds' a 3x3 chessboard on the gaps between its disks."""
    spec = resolve_spec("diskgrid_7x6")
    params = np.array([700.0, 700.0, 319.5, 239.5])
    R = matrix_from_rotvec(np.array([0.3, 0.2, 0.0]))
    t = np.array([0.0, 0.0, 0.35]) - R @ spec.points().mean(axis=0)
    return render.render(spec, (R, t), image_size=(640, 480),
                         unproject=functools.partial(calib.unproject, model="pinhole",
                                                     params=params),
                         project=functools.partial(calib.project, model="pinhole", params=params),
                         options=render.RenderOptions(blur_sigma_px=1.0, read_noise=0.01),
                         noise_rng=np.random.default_rng(0)).image


def test_rendered_disk_grid_is_refused_as_not_a_chessboard():
    image = rendered_disk_grid()
    assert sb_finds(image, 3, 3)
    found = detect_chessboard(image, cols=3, rows=3)
    assert len(found.ids) == 0 and len(found.pixels) == 0
    assert "not a chessboard, or the wrong target" in found.problem


def test_smaller_spec_on_a_larger_board_is_refused():
    image, _ = render_board(9, 6, turn_180=False)
    assert sb_finds(image, 5, 4)
    found = detect_chessboard(image, cols=5, rows=4)
    assert len(found.ids) == 0 and "wrong target" in found.problem


def test_a_sub_board_is_seen_to_continue_beyond_its_edge():
    """The exact corners of a 7x5 block inside a 9x6 board alternate perfectly (they are a
    chessboard): only the ring beyond the border squares tells that the board goes on."""
    image, truth = render_board(9, 6, turn_180=False)
    block = truth.reshape(6, 9, 2)[1:6, 1:8].reshape(-1, 2)    # rows 1-5, cols 1-7
    pattern, problem = chessboard._verify_pattern(image, block, 7, 5)
    assert pattern.fraction > chessboard.MIN_PATTERN_FRACTION
    assert "continues beyond its first row" in problem and "first column" in problem
    assert "last column" in problem and "last row" not in problem   # row 5 is the last one
    _, whole = chessboard._verify_pattern(image, truth, 9, 6)
    assert whole == ""


def test_found_boards_carry_no_problem():
    image, _ = render_board(9, 6, turn_180=True)
    found = detect_chessboard(image, cols=9, rows=6)
    assert len(found.ids) == 54 and found.problem == ""
    nothing = detect_chessboard(np.full((200, 200), 128, np.uint8), cols=9, rows=6)
    assert len(nothing.ids) == 0 and nothing.problem == ""   # nothing found, nothing refused


# BoofCV's Sony DSC-HX5V sets: SB "finds" chessboards on the regular circle grid (a disk
# grid is a 45-degree chessboard of round squares; image00000 with 6x4, image00001 with
# 9x6) and 4x3 sub-boards on the real 6x4 chessboard; the real 6x4 boards must be kept.
BOOFCV = "boofcv-mono-calibration"


@pytest.mark.realdata
@pytest.mark.parametrize("image, cols, rows", [
    ("Sony_DSC-HX5V_CircleRegular/image00000.jpg", 6, 4),
    ("Sony_DSC-HX5V_CircleRegular/image00001.jpg", 9, 6),
    ("Sony_DSC-HX5V_Chess/frame01.jpg", 4, 3),
])
def test_real_circle_grid_and_wrong_size_are_refused(shared_data, image, cols, rows):
    pixels = cv2.imread(str(shared_data / BOOFCV / image))
    assert sb_finds(pixels, cols, rows)
    found = detect_chessboard(pixels, cols=cols, rows=rows)
    assert len(found.ids) == 0 and "wrong target" in found.problem


@pytest.mark.realdata
def test_real_boofcv_chessboards_are_kept(shared_data):
    images = sorted((shared_data / BOOFCV / "Sony_DSC-HX5V_Chess").glob("frame*.jpg"))[:3]
    found = [detect_chessboard(cv2.imread(str(p)), cols=6, rows=4) for p in images]
    assert len(images) == 3 and all(len(f.ids) == 24 and f.problem == "" for f in found)
