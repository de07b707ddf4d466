"""Exports to mrcal, OpenCV, CamCal, Kalibr, and model fitting by projection difference."""
from __future__ import annotations

import cv2
import mrcal
import numpy as np
import pytest
import yaml

from rigcal import calib
from rigcal.calib import poses
from rigcal.calib.camera import Camera, CameraRig
from rigcal.calib.convert import fit_model, imager_grid, projection_difference
from rigcal.errors import InputError
from rigcal.calib import export

SIZE = (1280, 1024)
OPENCV5 = np.array([1200, 1195, 641, 509, -0.21, 0.06, 2e-4, -3e-4, -0.004])
PERSONNAZ = np.array([1190, 1185, 630, 500, 0.6, -1.5e-5, 3e-9, 645, 515])


@pytest.fixture
def rig() -> CameraRig:
    right_from_left = poses.Pose(poses.matrix_from_rotvec([0.01, -0.15, 0.004]),
                                 np.array([-1.0, 0.01, 0.08]))
    third = poses.Pose(poses.matrix_from_rotvec([0.0, 0.2, 0.0]), np.array([0.5, 0.0, 0.0]))
    return CameraRig((Camera("left", "opencv5", OPENCV5, SIZE),
                      Camera("right", "personnaz", PERSONNAZ, SIZE, right_from_left),
                      Camera("third", "opencv4", OPENCV5[:8], SIZE, third)))


def points_in_rig(rng, n=50):
    return np.concatenate([rng.uniform(-0.4, 0.4, (n, 2)), rng.uniform(2.0, 3.0, (n, 1))], 1)


def points_seen_by(camera: Camera, rng, n=50):
    """(n, 3) rig-frame points that project inside `camera`'s imager (fits hold there)."""
    pixels = rng.uniform([0, 0], np.array(camera.image_size) - 1, (n, 2))
    in_cam = calib.unproject(pixels, camera.model, camera.params) * rng.uniform(1, 4, (n, 1))
    return poses.transform(*poses.invert(*camera.cam_from_rig), in_cam)


def test_fitting_a_model_with_an_exact_superset_is_exact():
    fit = fit_model("opencv5", OPENCV5, "opencv8", SIZE)
    # Exact in pixels; the parameters need not match (k1..k3 trade against the
    # rational k4..k6), which is why models are compared by projection difference.
    assert fit.exact, fit.difference.worst_px


def test_fit_reports_the_real_worst_difference():
    fit = fit_model("personnaz", PERSONNAZ, "opencv4", SIZE)
    assert not fit.exact
    # Check the report independently on a denser grid: the worst over a finer
    # grid can only exceed the fit's grid figure by interpolation (here < 20 %).
    dense = imager_grid(SIZE, step_px=4.0)
    rays = calib.unproject(dense, "personnaz", PERSONNAZ)
    measured = np.max(np.linalg.norm(calib.project(rays, "opencv4", fit.params) - dense, axis=1))
    assert fit.difference.worst_px <= measured <= 1.2 * fit.difference.worst_px


def test_projection_difference_of_a_model_with_itself_is_zero():
    diff = projection_difference("opencv5", OPENCV5, "opencv5", OPENCV5, SIZE)
    assert diff.worst_px < 1e-8 and diff.valid_fraction == 1.0


def test_mrcal_models_load_project_like_rigcal_and_rectify(tmp_path, rig, rng):
    reports = export.write_mrcal(rig, tmp_path)
    assert [r.exact for r in reports] == [True, False, True]
    assert reports[1].worst_px > 0
    models = [mrcal.cameramodel(str(r.path)) for r in reports]
    for model, camera, report in zip(models, rig.cameras, reports):
        points = points_seen_by(camera, rng)
        lensmodel, intrinsics = model.intrinsics()
        assert lensmodel == report.model
        in_cam = mrcal.transform_point_rt(model.extrinsics_rt_fromref(), points)
        theirs = mrcal.project(in_cam, lensmodel, intrinsics)
        ours = camera.project_from_rig(points)
        bound = 1e-9 if report.exact else 1.5 * report.worst_px
        assert np.max(np.abs(theirs - ours)) < bound
    # mrcal's stereo tools accept the pair: build the rectified system.
    mrcal.rectified_system(models[:2], az_fov_deg=40, el_fov_deg=30)


def test_opencv_yaml_feeds_stereo_rectify_and_projects_like_rigcal(tmp_path, rig, rng):
    path = tmp_path / "rig.yaml"
    export.write_opencv(rig, path)
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    K0, D0 = storage.getNode("K_0").mat(), storage.getNode("D_0").mat()
    K2, D2 = storage.getNode("K_2").mat(), storage.getNode("D_2").mat()
    R02, T02 = storage.getNode("R_0_2").mat(), storage.getNode("T_0_2").mat()
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(K0, D0, K2, D2, SIZE, R02, T02)
    assert np.isfinite(Q).all()
    points = points_in_rig(rng)
    R_2, T_2 = storage.getNode("R_2").mat(), storage.getNode("T_2").mat()
    projected, _ = cv2.projectPoints(points, cv2.Rodrigues(R_2)[0], T_2, K2, D2)
    assert np.max(np.abs(projected[:, 0] - rig.cameras[2].project_from_rig(points))) < 1e-9
    expected = export._cam_from_cam0(rig, 2)
    assert np.allclose(R02, expected.R) and np.allclose(T02[:, 0], expected.t)
    storage.release()


def test_camcal_cam_shifts_the_origin_and_writes_mm(tmp_path, rig):
    reports = export.write_camcal(rig, tmp_path)
    assert [r.model for r in reports] == ["camcal7", "camcal7", "camcal7"]
    fields = {line.split()[0]: line.split()[1:]
              for line in reports[1].path.read_text().splitlines() if not line.startswith("#")}
    fitted = fit_model("personnaz", PERSONNAZ, "camcal7", SIZE).params
    assert float(fields["u0"][0]) == pytest.approx(fitted[2] + 0.5)
    assert float(fields["model"][0]) == 7
    assert np.allclose([float(v) for v in fields["T"]], 1000 * rig.cameras[1].cam_from_rig.t)


def test_kalibr_camchain_chains_neighbouring_cameras(tmp_path, rig):
    reports = export.write_kalibr(rig, tmp_path / "camchain.yaml")
    chain = yaml.safe_load((tmp_path / "camchain.yaml").read_text())
    assert set(chain) == {"cam0", "cam1", "cam2"}
    assert "T_cn_cnm1" not in chain["cam0"]
    T21 = np.array(chain["cam2"]["T_cn_cnm1"])
    expected = poses.compose(*rig.cameras[2].cam_from_rig,
                             *poses.invert(*rig.cameras[1].cam_from_rig))
    assert np.allclose(T21[:3, :3], expected.R) and np.allclose(T21[:3, 3], expected.t)
    assert reports[2].exact and not reports[0].exact  # opencv5's k3 is not radtan


def test_export_rig_writes_everything_and_rejects_unknown_tools(tmp_path, rig):
    reports = export.export_rig(rig, tmp_path)
    assert {r.tool for r in reports} == {"mrcal", "opencv", "camcal", "kalibr"}
    assert all(r.path.exists() for r in reports)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporaries
    with pytest.raises(InputError, match="unknown export tool"):
        export.export_rig(rig, tmp_path, tools=["colmap"])


def test_export_command(tmp_path, rig):
    import subprocess
    import sys

    from rigcal.calib.camera import write_rig

    write_rig(tmp_path / "rig.json", rig)
    result = subprocess.run([sys.executable, "-m", "rigcal", "export", str(tmp_path / "rig.json"),
                             "-o", str(tmp_path / "out"), "--tools", "mrcal,kalibr"],
                            capture_output=True, text=True, check=False)
    assert result.returncode == 0, result.stderr
    assert "mrcal   right: LENSMODEL_OPENCV5 (fitted, worst difference" in result.stdout
    assert (tmp_path / "out" / "camera-1.cameramodel").exists()
    bad = subprocess.run([sys.executable, "-m", "rigcal", "export", str(tmp_path / "rig.json"),
                          "-o", str(tmp_path / "out"), "--tools", "colmap"],
                         capture_output=True, text=True, check=False)
    assert bad.returncode == 2 and "colmap" in bad.stderr and "Traceback" not in bad.stderr
