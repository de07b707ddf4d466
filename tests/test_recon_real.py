"""recon on real data: the Bumblebee2 scenes of BoofCV-Data rectified with BoofCV's
own stereo calibration (skipped when ../shared/data is absent)."""
from __future__ import annotations

import numpy as np
import pytest

from bench import recon as bench_recon
from rigcal.recon.boofcv import read_boofcv_stereo

# Issue 9: rectified epipolar lines horizontal to <= 0.5 px, measured on matched
# features.  The median |dy| of SIFT matches measures it robustly (the RMS also
# carries each feature's own localization noise, ~0.3 px per image).
MAX_MEDIAN_ABS_DY_PX = 0.5
# A systematic offset of the rows shows as a mean dy.  With BoofCV's calibration
# it is +0.07..+0.48 px depending on the scene (dy grows ~0.0015 px per px of
# height and falls ~0.0007 per px of width: a small vertical-scale / roll error
# of that calibration, not of the rectification, which is exact on synthetic
# rigs to 1e-6 px; OpenCV's stereoCalibrate of the same chessboard pairs gives
# |mean dy| <= 0.14 px, `python -m bench.recon boofcv`).  The budget
# is the 0.5 px.
MAX_ABS_MEAN_DY_PX = 0.5
MIN_MATCHES = 100
# Dense clouds: SGBM finds disparities for most of a 640x480 view's pixels.
MIN_CLOUD_POINTS = 100_000


def test_boofcv_calibration_reads_as_a_120_mm_rig(shared_data):
    rig = read_boofcv_stereo(shared_data / "boofcv-stereo-calibration" / "Bumblebee2_Chess" /
                             "stereo.yaml")
    assert [c.model for c in rig.cameras] == ["opencv4", "opencv4"]
    baseline = np.linalg.norm(rig.cameras[1].cam_from_rig.t)
    assert baseline == pytest.approx(0.120, abs=0.002)   # the Bumblebee2's ~120 mm


@pytest.mark.parametrize("scene", ["chair01", "wall01"])
def test_rectified_epipolar_lines_are_horizontal(shared_data, scene):
    row, = bench_recon.boofcv_epipolar(shared_data, scenes=(scene,))
    assert row.matches >= MIN_MATCHES
    assert row.median_abs_dy_px <= MAX_MEDIAN_ABS_DY_PX
    assert abs(row.mean_dy_px) <= MAX_ABS_MEAN_DY_PX
    assert row.cloud_points >= MIN_CLOUD_POINTS
