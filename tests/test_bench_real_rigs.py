"""The real-rig benchmark's pure parts (bench/rig_peers.py, bench/real_rigs.py) on a small
synthetic stereo rig: the regular grid mrcal sees a target as, detections -> corners.vnl ->
the views mrcal pairs, mrcal-calibrate-cameras' rig read back, OpenCV's rig, the table.
No timing is asserted."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from bench import real_rigs, rig_peers
from rigcal.calib.corners import read_mrcal_corners
from rigcal.calib.models import project
from rigcal.calib.poses import matrix_from_rotvec
from rigcal.errors import InputError
from rigcal.rig.crossval import compare
from rigcal.targets.specs.aprilgrid import AprilGridSpec
from rigcal.targets.specs.chessboard import ChessboardSpec

SIZE = (640, 480)
PARAMS = np.array([530.0, 530.0, 320.0, 240.0, -0.2, 0.05, 0.001, -0.001, 0.0])  # opencv5
BASELINE_M = 0.06
NOISE_PX = 0.1
CAMERAS = ("left", "right")
#: Calibrations of the same noisy synthetic views agree to this (px over the imager, m).
SAME_RIG_PX = 0.5
BASELINE_TOLERANCE_M = 0.002


def synthetic_rig(positions: int = 8, seed: int = 0):
    """(target points (P, 3), pixels (2, M, P, 2)) of a 9x6 chessboard (30 mm) seen by a
    stereo pair; the right camera misses position 1 and half the board at position 2."""
    rng = np.random.default_rng(seed)
    board = ChessboardSpec(cols=9, rows=6, squareSize=0.03).points()
    centred = board - board.mean(axis=0)
    pixels = np.full((2, positions, len(board), 2), np.nan)
    for j in range(positions):
        R = matrix_from_rotvec(rng.normal(0, 0.35, 3))
        t = np.array([0.0, 0.0, 0.45]) + rng.normal(0, [0.03, 0.03, 0.05])
        for c, shift in enumerate((0.0, -BASELINE_M)):
            in_cam = centred @ R.T + t + [shift, 0.0, 0.0]
            pixels[c, j] = project(in_cam, "opencv5", PARAMS) + rng.normal(0, NOISE_PX,
                                                                           (len(board), 2))
    pixels[1, 1] = np.nan
    pixels[1, 2, : len(board) // 2] = np.nan
    return board, pixels


def test_board_grid_of_a_chessboard_is_the_board():
    grid = rig_peers.board_grid(ChessboardSpec(cols=9, rows=6, squareSize=0.03).points())
    assert (grid.width_n, grid.height_n) == (9, 6)
    assert grid.spacing == pytest.approx(0.03)
    np.testing.assert_array_equal(grid.node, np.arange(54))


def test_board_grid_holds_an_aprilgrid_exactly():
    spec = AprilGridSpec(tagCols=6, tagRows=6, tagSize=0.088, tagSpacing=0.3)
    points = spec.points()
    grid = rig_peers.board_grid(points)
    assert grid.spacing == pytest.approx(0.0088)     # tagSize * tagSpacing / 3
    assert (grid.width_n, grid.height_n) == (76, 76)
    j, i = np.divmod(grid.node, grid.width_n)
    nodes = np.column_stack([i, j]) * grid.spacing
    np.testing.assert_allclose(nodes, points[:, :2] - points[:, :2].min(axis=0), atol=1e-12)
    assert len(set(grid.node.tolist())) == len(points)


def test_board_grid_refuses_what_no_grid_holds():
    with pytest.raises(InputError, match="regular grid"):
        rig_peers.board_grid(np.array([[0, 0, 0], [1, 0, 0], [np.pi, 0, 0]], float))
    with pytest.raises(InputError, match="planar"):
        rig_peers.board_grid(np.array([[0, 0, 0], [1, 0, 1.0]]))


def test_corners_vnl_pairs_the_views_as_written(tmp_path):
    board, pixels = synthetic_rig()
    grid = rig_peers.board_grid(board)
    positions = [0, 1, 2, 5, 7]
    path = tmp_path / "corners.vnl"
    path.write_text(rig_peers.corners_vnl(pixels, grid, CAMERAS, positions))
    read = read_mrcal_corners(path, globs=rig_peers.camera_globs(CAMERAS),
                              width_n=grid.width_n, height_n=grid.height_n)
    assert [int(k) for k in read.frame_keys] == positions
    expected = np.full((2, len(positions), grid.width_n * grid.height_n, 2), np.nan)
    expected[:, :, grid.node] = pixels[:, positions]
    np.testing.assert_allclose(read.pixels, expected, atol=1e-6)      # NaN where missing
    assert read.without_board == (rig_peers.image_name("right", 1),)


@pytest.fixture(scope="module")
def peers(tmp_path_factory):
    if shutil.which("mrcal-calibrate-cameras") is None:
        pytest.skip("mrcal-calibrate-cameras is not installed (Debian package mrcal)")
    board, pixels = synthetic_rig()
    grid = rig_peers.board_grid(board)
    everything = range(pixels.shape[1])
    folder = tmp_path_factory.mktemp("mrcal")
    mrcal = rig_peers.run_mrcal(pixels, grid, CAMERAS, everything, SIZE, SIZE[0], folder)
    opencv = rig_peers.calibrate_opencv(board, pixels, [SIZE] * 2, CAMERAS, everything)
    return mrcal, opencv, grid, folder


def test_mrcal_rig_reads_back(peers):
    mrcal, _, grid, folder = peers
    assert mrcal.views == 15 and mrcal.inliers + mrcal.outliers == 15 * 54 - 27
    assert mrcal.rms_px == pytest.approx(NOISE_PX * np.sqrt(2), rel=0.3)
    assert real_rigs._baselines(mrcal.rig)[0] == pytest.approx(BASELINE_M,
                                                               abs=BASELINE_TOLERANCE_M)
    assert rig_peers.mrcal_median_range(folder, grid) == pytest.approx(0.45, abs=0.05)


def test_opencv_and_mrcal_agree_on_the_same_views(peers):
    mrcal, opencv, _, _ = peers
    assert opencv.views == 15 and opencv.outliers == 0
    assert real_rigs._baselines(opencv.rig)[0] == pytest.approx(BASELINE_M,
                                                                abs=BASELINE_TOLERANCE_M)
    differences = compare(real_rigs.Calibrated(mrcal.rig), real_rigs.Calibrated(opencv.rig),
                          0.45)
    assert max(d.median_px for d in differences) < SAME_RIG_PX


def test_table_names_the_best_tool_and_the_failures():
    rig = real_rigs.RIGS[0]
    rows = {tool: real_rigs.ToolRow(tool) for tool in real_rigs.TOOLS}
    rows["rigcal"].median_px, rows["mrcal"].median_px = (0.2, 0.4), (0.3, 0.3)
    rows["OpenCV"].error = "odd/even: too few views"
    run = real_rigs.RigRun(rig, rows, ["a note"], "sq")
    text = real_rigs.table([run], ["absent-rig"])
    assert real_rigs.best_tool(rows) == "mrcal"                  # worst camera 0.3 < 0.4
    assert f"{rig.name}: mrcal" in text and "too few views" in text
    assert "absent-rig: skipped" in text and "- a note" in text
