"""Fisheye calibration on real corners (../shared/data/opencv-omnidir-corners; skipped
when absent): rigcal's Mei solution is cv2.omnidir's on the same corners, and the
omnidirectional stereo pair calibrates through `rigcal rig --models mei` with no focal
length given (numbers in docs/camera-models.md, from bench/fisheye.py)."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from bench.fisheye import DATA, held_out, load_omnidir, omnidir_solve, rigcal_solve
from rigcal.calib.camera import read_rig
from rigcal.calib.convert import projection_difference

pytestmark = pytest.mark.skipif(not DATA.exists(), reason=f"{DATA} is absent")

# Both solvers reach the same least-squares minimum of the same model (measured:
# 0.001 px apart at worst over the imager, RMS equal to 1e-4 px).
SAME_MINIMUM_PX = 0.01


def test_mei_on_the_omnidir_tutorial_corners_is_cv2_omnidir_solution():
    points, pixels, size = load_omnidir()
    ours, our_rms = rigcal_solve("mei", points, pixels, size)
    theirs, their_rms, kept = omnidir_solve(points, pixels, size)
    assert kept == len(pixels)
    assert abs(our_rms - their_rms) < 1e-3
    difference = projection_difference("mei", ours, "mei", theirs, size)
    assert difference.valid_fraction == 1.0
    assert difference.worst_px < SAME_MINIMUM_PX


def test_held_out_error_of_mei_is_cv2_omnidirs():
    """Each half's views posed with the other half's intrinsics (issue #22's held-out
    target, <= 1.0x the peer): the same minimum gives the same held-out error, to the
    solvers' stopping tolerance (measured 0.8720 px both)."""
    points, pixels, size = load_omnidir()
    ours = held_out(lambda p, q, s: rigcal_solve("mei", p, q, s), "mei", points, pixels, size)
    theirs = held_out(omnidir_solve, "mei", points, pixels, size)
    assert np.isfinite(ours) and ours <= theirs * (1 + 1e-3)


def test_omnidir_stereo_pair_through_rigcal_rig(tmp_path):
    from bench.model_comparison import omnidir_corners
    board = omnidir_corners(tmp_path / "corners.vnl")          # its corners, as a corners.vnl
    # the board: 8 x 6 corners, 80 mm, y fastest (a 6-wide board in mrcal's order)
    result = subprocess.run(
        [sys.executable, "-m", "rigcal", "rig", *map(str, board), "--models", "mei",
         "--no-outlier-rejection", "--flat-target", "-o", str(tmp_path / "rig")],
        capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    rig = read_rig(tmp_path / "rig" / "rig.json")
    assert [c.model for c in rig.cameras] == ["mei", "mei"]
    # cv2.omnidir.stereoCalibrate on the same corners: |T| = 160.71 mm, 0.494 px
    assert np.linalg.norm(rig.cameras[1].cam_from_rig.t) == pytest.approx(0.16071, abs=5e-5)
    assert "SLM: RMS 0.47" in result.stdout
