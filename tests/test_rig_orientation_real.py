"""Issue 20's trinocular rig (../shared/data/boofcv-trinocular-ecocheck: 13x9 inner corners,
180-degree symmetric as a chessboard): detected as a new user would, by OpenCV into mrcal's
corners.vnl and by `rigcal detect`, then `rigcal rig` with its defaults.  No view may stay
mislabelled, and the labelling as detected, taken as it is, must be refused, never exit 0."""
from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest
from conftest import SHARED_DATA

from rigcal.app.cli import main
from rigcal.rig import sources
from rigcal.rig.calibrate import RigOptions, calibrate_rig
from rigcal.rig.plausibility import ImplausibleCalibration

pytestmark = [pytest.mark.realdata, pytest.mark.slow]

CAMERAS = ("left", "middle", "right")
COLS, ROWS = 13, 9
IMAGER = ("1224", "1024")
#: A relabelled rig's per-camera RMS after SLM (measured 0.26-0.28 px on OpenCV's corners,
#: 0.45-0.49 px on rigcal detect's); one view mislabelled puts its camera beyond 10 px.
CAMERA_RMS_PX = 1.0
#: ... and its worst view's (measured 0.5 px): a mislabelled view's is hundreds of pixels.
VIEW_RMS_PX = 2.0
CHESSBOARD = f"""format: rigcal-target
version: 1
kind: chessboard
name: ecocheck_{COLS}x{ROWS}
cols: {COLS}
rows: {ROWS}
squareSize: 1.0
margin: 0.0
"""


@pytest.fixture(scope="module")
def trinocular():
    root = SHARED_DATA / "boofcv-trinocular-ecocheck"
    if not root.is_dir():
        pytest.skip(f"real data not present at {root}")
    return root


@pytest.fixture(scope="module")
def corners_vnl(trinocular, tmp_path_factory):
    """corners.vnl of positions 1-15 (half the rig's; SB takes ~0.4 s an image) by
    cv2.findChessboardCornersSB(grey, (13, 9)), one row per corner, '- -' for an image where
    it finds none (as mrcal-calibrate-cameras reads it)."""
    lines = ["# filename x y level"]
    for camera in CAMERAS:
        for path in (trinocular / camera / f"{camera}{n}.jpg" for n in range(1, 16)):
            grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            found, corners = cv2.findChessboardCornersSB(grey, (COLS, ROWS))
            name = f"{camera}/{path.name}"
            lines += ([f"{name} {x:.4f} {y:.4f} 0" for x, y in corners.reshape(-1, 2)]
                      if found else [f"{name} - -"])
    path = tmp_path_factory.mktemp("trinocular") / "corners.vnl"
    path.write_text("\n".join(lines) + "\n")
    return path


def corners_argv(vnl):
    return (["rig", "--corners", str(vnl)] + [a for c in CAMERAS for a in ("--glob", f"{c}/*")]
            + ["--object-spacing", "1", "--object-width-n", str(COLS), "--object-height-n",
               str(ROWS), "--imagersize", *IMAGER])


def assert_no_view_mislabelled(summary_dir, capsys):
    out = capsys.readouterr().out
    assert "relabelled" in out               # the views as detected disagree
    summary = json.loads((summary_dir / "calibration-SLM.json").read_text())
    assert max(c["rms_px"] for c in summary["cameras"]) < CAMERA_RMS_PX


def worst_view_rms(result) -> float:
    inliers = ~np.isnan(result.residuals[..., 0]) & ~result.outliers
    squared = np.where(inliers, np.sum(np.nan_to_num(result.residuals) ** 2, axis=-1), 0)
    count = inliers.sum(axis=2)
    return float(np.sqrt(squared.sum(axis=2)[count > 0] / count[count > 0]).max())


def test_opencv_corners_vnl_calibrates_with_the_defaults(corners_vnl, tmp_path, capsys):
    assert main(corners_argv(corners_vnl) + ["-o", str(tmp_path / "out")]) == 0
    assert_no_view_mislabelled(tmp_path / "out", capsys)
    data = sources.from_mrcal_corners(corners_vnl, globs=[f"{c}/*" for c in CAMERAS],
                                      spacing=1.0, width_n=COLS, height_n=ROWS,
                                      image_size=(1224, 1024), models=())
    assert worst_view_rms(calibrate_rig(data)) < VIEW_RMS_PX
    # The labels as OpenCV gave them, claimed oriented (no relabelling): refused, naming views
    as_detected = dataclasses.replace(data, orientation_known=np.ones_like(
        data.orientation_known))
    for options in (RigOptions(method="INITIAL"),
                    RigOptions(method="SLM", reject_outliers=False, estimate_target_shape=False)):
        with pytest.raises(ImplausibleCalibration, match="mislabelled board"):
            calibrate_rig(as_detected, options)


def test_rigcal_detect_chains_into_rig_with_the_defaults(trinocular, tmp_path, capsys):
    # positions 1-6 of every camera (a fifth of the images: rigcal detect takes ~2.5 s each)
    spec = tmp_path / "ecocheck.yaml"
    spec.write_text(CHESSBOARD)
    folders = []
    for camera in CAMERAS:
        images = [str(trinocular / camera / f"{camera}{n}.jpg") for n in range(1, 7)]
        folders.append(tmp_path / "det" / camera)
        assert main(["detect", *images, "--target", str(spec), "-o", str(folders[-1]),
                     "--jobs", "2"]) == 0
    capsys.readouterr()
    assert main(["rig", "--detections", *map(str, folders), "--target", str(spec),
                 "--position-key", r"(\d+)\.jpg$", "-o", str(tmp_path / "out")]) == 0
    assert_no_view_mislabelled(tmp_path / "out", capsys)
