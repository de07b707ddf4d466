"""Odd/even cross-validation (rig.crossval, `rigcal crossval`)."""
from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from bench import rig as bench_rig
from rigcal.calib import poses
from rigcal.calib.camera import CameraRig
from rigcal.errors import InputError
from rigcal.rig.calibrate import calibrate_rig
from rigcal.rig.crossval import (compare, cross_validate, imager_grid, odd_even_halves)


@pytest.fixture(scope="module")
def scene():
    return bench_rig.make_scene(cameras=3, positions=16, seed=11)


@pytest.fixture(scope="module")
def solved(scene):
    return calibrate_rig(scene.calibration_data())


def _moved(result, b_from_a: poses.Pose, camera: int | None = None,
           turn: poses.Pose | None = None):
    """result with its whole rig moved by b_from_a (cam_from_rig_b = cam_from_rig_a
    a_from_b), and optionally one camera turned by `turn` on top."""
    a_from_b = poses.invert(*b_from_a)
    cameras = []
    for c, cam in enumerate(result.rig.cameras):
        pose = poses.compose(*cam.cam_from_rig, *a_from_b)
        if c == camera:
            pose = poses.compose(*turn, *pose)
        cameras.append(dataclasses.replace(cam, cam_from_rig=poses.Pose(*pose)))
    return dataclasses.replace(result, rig=CameraRig(tuple(cameras)))


def test_a_calibration_agrees_with_itself(solved):
    for d in compare(solved, solved, 1.0):
        assert d.max_px < 1e-6


def test_a_motion_of_the_whole_rig_is_no_difference(solved):
    """The rig frame is a gauge each half chooses: the implied transform absorbs it."""
    shift = poses.Pose(poses.matrix_from_rotvec(np.array([0.01, -0.02, 0.005])),
                       np.array([0.003, 0.001, -0.002]))
    for d in compare(solved, _moved(solved, shift), 1.0):
        assert d.max_px < 1e-3


def test_one_turned_camera_shows_by_the_angle_times_its_focal_length(solved):
    """A camera turned by 1 mrad relative to the others: f x 1 mrad px in that camera,
    shared with the others by the fit (3 cameras: 1/3 of it leaks to the others)."""
    turn = poses.Pose(poses.matrix_from_rotvec(np.array([0.0, 1e-3, 0.0])), np.zeros(3))
    differences = compare(solved, _moved(solved, poses.Pose(np.eye(3), np.zeros(3)), 2, turn),
                          2.0)
    focal = solved.rig.cameras[2].params[0]
    assert differences[2].median_px == pytest.approx(focal * 1e-3 * 2 / 3, rel=0.15)
    assert differences[2].rotation_change_deg == pytest.approx(np.degrees(1e-3), rel=1e-6)
    assert all(d.median_px < differences[2].median_px for d in differences[:2])


def test_halves_alternate_over_the_seen_positions(scene):
    even, odd = odd_even_halves(scene.calibration_data())
    assert even == tuple(range(0, 16, 2)) and odd == tuple(range(1, 16, 2))


def test_the_halves_of_a_synthetic_rig_agree_to_its_noise(scene):
    """0.3 px noise, 8 positions a half: the halves put the same point within a fraction
    of a pixel of each other in the imager's middle (measured ~0.1-0.2 px medians)."""
    cv = cross_validate(scene.calibration_data())
    for d in cv.cameras:
        assert d.median_px < 0.5
    assert np.isfinite(cv.range_m) and cv.range_m > 0


def test_too_few_positions_are_refused(scene):
    data = scene.calibration_data().subset([0, 1, 2])
    with pytest.raises(InputError, match="at least 2 positions in each half"):
        cross_validate(data)
    planar = scene.calibration_data().subset([0, 1, 2, 3])
    with pytest.raises(InputError, match="the even positions alone cannot be calibrated"):
        cross_validate(planar)


def test_grid_reaches_the_imager_edges():
    grid = imager_grid((640, 480))
    assert grid[0, 0].tolist() == [0, 0] and grid[-1, -1].tolist() == [639, 479]


def test_the_command_writes_json_and_plot(tmp_path, scene):
    """`rigcal crossval` on a corners.vnl of the synthetic rig, defaults only."""
    data = scene.calibration_data()
    lines = ["# filename x y level"]
    for c in range(data.num_cameras):
        for j in range(data.num_positions):
            for x, y in data.pixels[c, j]:
                lines.append(f"cam{c}-{j:03d}.png " + ("- - -" if np.isnan(x)
                                                       else f"{x:.4f} {y:.4f} 0"))
    (tmp_path / "corners.vnl").write_text("\n".join(lines) + "\n")
    width, height = data.image_sizes[0]
    rows, cols = bench_rig.ROWS, bench_rig.COLS
    spacing = float(np.ptp(data.target_points[:, 0]) / (cols - 1))
    run = subprocess.run(
        [sys.executable, "-m", "rigcal", "crossval", "--corners", str(tmp_path / "corners.vnl"),
         *[a for c in range(data.num_cameras) for a in ("--glob", f"cam{c}-*")],
         "--object-spacing", str(spacing), "--object-width-n", str(cols),
         "--object-height-n", str(rows), "--imagersize", str(width), str(height),
         "-o", str(tmp_path / "cv")], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    document = json.loads((tmp_path / "cv" / "crossval.json").read_text())
    assert [c["camera"] for c in document["cameras"]] == ["cam0", "cam1", "cam2"]
    assert all(c["median_px"] < 0.5 for c in document["cameras"])
    assert (tmp_path / "cv" / "crossval.png").stat().st_size > 10_000
    assert "median px" in run.stdout
