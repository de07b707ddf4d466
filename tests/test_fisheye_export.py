"""Exports of wide-angle cameras (calib/export.py): exact where the tool has the model
(mrcal LENSMODEL_STEREOGRAPHIC, cv2.fisheye, cv2.omnidir, Kalibr pinhole-equi /
omni-radtan / ds / eucm), checked by projecting with the tool or with the written
numbers re-read; otherwise fitted, with the worst difference reported."""
from __future__ import annotations

import cv2
import mrcal
import numpy as np
import pytest
import yaml

import model_fields
from rigcal import calib
from rigcal.calib import export, poses
from rigcal.calib.camera import Camera, CameraRig

SIZE = (640, 480)
PEER_PX = 1e-9
# mrcal's .cameramodel text keeps 10 significant digits: ~1e-10 relative per parameter,
# ~1e-7 px at these pixels (measured 7e-8).
MRCAL_FILE_PX = 1e-6


def fisheye_rig(rng) -> CameraRig:
    cams = []
    for index, model in enumerate(model_fields.WIDE_ANGLE_PARAMS):
        cam_from_rig = poses.Pose(poses.matrix_from_rotvec([0.0, 0.05 * index, 0.0]),
                                  np.array([-0.1 * index, 0.0, 0.0]))
        cams.append(Camera(model, model, model_fields.wide_angle_params(model, rng), SIZE,
                           cam_from_rig))
    return CameraRig(tuple(cams))


def points_in_front(rng, n=200) -> np.ndarray:
    """(n, 3) camera-frame points up to 80 degrees off the axis (cv2.fisheye's x/z)."""
    theta = np.radians(80) * np.sqrt(rng.random(n))
    return model_fields.directions(theta, rng.uniform(0, 2 * np.pi, n)) * 2.0


def test_mrcal_export_is_exact_for_stereographic_and_reported_otherwise(tmp_path, rng):
    rig = fisheye_rig(rng)
    reports = {r.camera: r for r in export.write_mrcal(rig, tmp_path)}
    assert reports["stereographic"].exact and reports["stereographic"].worst_px == 0.0
    written = mrcal.cameramodel(str(reports["stereographic"].path))
    camera = rig.cameras[list(model_fields.WIDE_ANGLE_PARAMS).index("stereographic")]
    points = points_in_front(rng)
    assert np.max(np.abs(mrcal.project(points, *written.intrinsics())
                         - calib.project(points, "stereographic", camera.params))) < MRCAL_FILE_PX
    for name in ("kannala_brandt", "mei", "double_sphere", "eucm"):
        assert not reports[name].exact
        assert reports[name].model == "LENSMODEL_STEREOGRAPHIC"
        assert np.isfinite(reports[name].worst_px) and reports[name].worst_px > 0


def test_opencv_export_writes_fisheye_and_omnidir_exactly(tmp_path, rng):
    rig = fisheye_rig(rng)
    path = tmp_path / "rig.yaml"
    reports = export.write_opencv(rig, path)
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    points = points_in_front(rng)
    for index, camera in enumerate(rig.cameras):
        node = lambda key: storage.getNode(f"{key}_{index}")  # noqa: E731
        K, D, module = node("K").mat(), node("D").mat(), node("model").string()
        if camera.model == "kannala_brandt":
            assert module == "fisheye" and reports[index].exact
            theirs, _ = cv2.fisheye.projectPoints(points.reshape(-1, 1, 3), np.zeros(3),
                                                  np.zeros(3), K, D)
        elif camera.model == "mei":
            assert module == "omnidir" and reports[index].exact
            theirs, _ = cv2.omnidir.projectPoints(points.reshape(-1, 1, 3), np.zeros(3),
                                                  np.zeros(3), K, node("xi").real(), D)
        else:   # fitted with cv2.fisheye's model, the worst difference reported
            assert module == "fisheye" and not reports[index].exact
            assert np.isfinite(reports[index].worst_px)
            continue
        assert np.max(np.abs(theirs[:, 0] - calib.project(points, camera.model,
                                                          camera.params))) < PEER_PX
    storage.release()


def kalibr_project(entry: dict, points: np.ndarray) -> np.ndarray:
    """Kalibr's camera models from the camchain numbers, written out again here."""
    x, y, z = points.T
    model = f"{entry['camera_model']}-{entry['distortion_model']}"
    intrinsics, d = entry["intrinsics"], entry["distortion_coeffs"]
    fu, fv, pu, pv = intrinsics[-4:]
    norm = np.linalg.norm(points, axis=1)
    if model == "pinhole-equi":
        r = np.hypot(x, y)
        theta = np.arctan2(r, z)
        theta_d = theta * (1 + d[0] * theta**2 + d[1] * theta**4 + d[2] * theta**6
                           + d[3] * theta**8)
        mx, my = theta_d * x / r, theta_d * y / r
    elif model == "omni-radtan":
        xi = intrinsics[0]
        u, v = x / (z + xi * norm), y / (z + xi * norm)
        r2 = u * u + v * v
        radial = 1 + d[0] * r2 + d[1] * r2**2
        mx = u * radial + 2 * d[2] * u * v + d[3] * (r2 + 2 * u * u)
        my = v * radial + d[2] * (r2 + 2 * v * v) + 2 * d[3] * u * v
    elif model == "ds-none":
        xi, alpha = intrinsics[:2]
        d2 = np.sqrt(x**2 + y**2 + (xi * norm + z) ** 2)
        denominator = alpha * d2 + (1 - alpha) * (xi * norm + z)
        mx, my = x / denominator, y / denominator
    elif model == "eucm-none":
        alpha, beta = intrinsics[:2]
        denominator = alpha * np.sqrt(beta * (x**2 + y**2) + z**2) + (1 - alpha) * z
        mx, my = x / denominator, y / denominator
    else:
        raise KeyError(model)
    return np.stack([fu * mx + pu, fv * my + pv], axis=1)


def test_kalibr_camchain_writes_each_fisheye_model_exactly(tmp_path, rng):
    rig = fisheye_rig(rng)
    reports = export.write_kalibr(rig, tmp_path / "camchain.yaml")
    chain = yaml.safe_load((tmp_path / "camchain.yaml").read_text())
    expected = {"kannala_brandt": "pinhole-equi", "mei": "omni-radtan",
                "double_sphere": "ds-none", "eucm": "eucm-none",
                "stereographic": "pinhole-equi",   # no Kalibr stereographic: fitted
                "splined_stereographic": "pinhole-equi"}
    points = points_in_front(rng)
    for index, (camera, report) in enumerate(zip(rig.cameras, reports)):
        family = calib.model_info(camera.model).family
        assert report.model == expected[family]
        entry = chain[f"cam{index}"]
        assert f"{entry['camera_model']}-{entry['distortion_model']}" == report.model
        if family in ("stereographic", "splined_stereographic"):
            assert not report.exact and np.isfinite(report.worst_px)
            continue
        assert report.exact
        ours = calib.project(points, camera.model, camera.params)
        assert np.max(np.abs(kalibr_project(entry, points) - ours)) < PEER_PX


@pytest.mark.parametrize("model", ["kannala_brandt", "double_sphere"])
def test_calibrate_command_runs_a_fisheye_and_writes_its_files(tmp_path, model, rng):
    """`rigcal calibrate --model kannala_brandt` on synthetic fisheye corners (mrcal
    corners.vnl): no focal length given; the .cameramodel is the stereographic fit."""
    import subprocess
    import sys

    from test_fisheye_calibration import IMAGE_SIZE, fisheye_views, truth_params

    truth = truth_params(model)
    points, pixels = fisheye_views(model, truth, rng)
    lines = ["# filename x y level"]
    for view, image in enumerate(pixels):
        for (u, v) in image:
            lines.append(f"v{view:02d}.png {u} {v} 0" if np.isfinite(u) else
                         f"v{view:02d}.png - - -")
    (tmp_path / "corners.vnl").write_text("\n".join(lines) + "\n")
    spacing = float(points[1, 0] - points[0, 0])
    result = subprocess.run(
        [sys.executable, "-m", "rigcal", "calibrate", "--corners",
         str(tmp_path / "corners.vnl"), "--object-spacing", str(spacing), "--object-width-n",
         "9", "--object-height-n", "6", "--imagersize", *map(str, IMAGE_SIZE),
         "--model", model, "--no-outlier-rejection", "--flat-target",
         "--no-regularization",   # noise-free corners: the plain problem's optimum is the truth
         "--out", str(tmp_path / "out")], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert f"model {model}: RMS" in result.stdout
    assert (tmp_path / "out" / "camera-0.cameramodel").exists()
    from rigcal.calib.camera import read_rig
    camera = read_rig(tmp_path / "out" / "camera.json").cameras[0]
    assert camera.model == model
    assert np.allclose(camera.params, truth, rtol=1e-6, atol=1e-8)


# Fitting one fisheye model to another over a 185-degree 640x480 imager (models differ,
# so not exact): measured worst 1.7 (double sphere), 10.2 (EUCM), 5.8 px (Mei) from the
# neutral start; from the zero start (Mei, EUCM, DS as pinholes) 52, 676 (over 58 % of
# the imager), 25 px.
FIT_WORST_PX = {"double_sphere": 3.0, "eucm": 20.0, "mei": 12.0}


@pytest.mark.parametrize("target", list(FIT_WORST_PX))
def test_fits_into_a_wide_angle_model_start_from_its_neutral_fisheye(target):
    from test_fisheye_calibration import IMAGE_SIZE, truth_params

    from rigcal.calib.convert import fit_model

    fit = fit_model("kannala_brandt", truth_params("kannala_brandt"), target, IMAGE_SIZE)
    assert fit.difference.valid_fraction == 1.0
    assert fit.difference.worst_px < FIT_WORST_PX[target]
