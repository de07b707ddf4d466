"""`rigcal render --preset fisheye_stereo`: a stereo head of 190-degree kannala_brandt lenses,
rendered exactly through the lens, detected and calibrated back to the truth."""
import json
import math

import cv2
import numpy as np
import pytest

import rigcal.rig.synthetic as sy
from rigcal.calib import project
from rigcal.targets.images import read_image
from rigcal.targets.render import RenderOptions, render

# Observations of `rigcal render` are the truth + Gaussian noise of this sigma (px, per
# coordinate): a calibration from them must reproduce the lens over its image circle near it.
PIXEL_NOISE_PX = 0.1


@pytest.fixture(scope="module")
def scene():
    return sy.preset_scene("fisheye_stereo", seed=0)


def _angles_deg(points_in_cam):
    return np.degrees(np.arctan2(np.linalg.norm(points_in_cam[..., :2], axis=-1),
                                 points_in_cam[..., 2]))


def test_preset_is_a_stereo_head_of_190_degree_lenses_whose_circle_fits_the_frame(scene):
    assert [c.model for c in scene.cameras] == ["kannala_brandt"] * 2
    assert 0.11 <= np.linalg.norm(scene.cameras[1].t_cam_from_rig) <= 0.13
    for cam in scene.cameras:
        assert cam.fov_deg == 190
        edge = math.radians(95)
        rim = np.array([[np.sin(edge) * np.cos(a), np.sin(edge) * np.sin(a), np.cos(edge)]
                        for a in np.linspace(0, 2 * np.pi, 90)])
        pixels = cam.project(rim)
        assert np.all((pixels > 0) & (pixels < np.array(cam.image_size) - 1))
        corners = cam.unproject(np.array([[0.0, 0.0], [1023.0, 1023.0]]))
        assert np.all(np.isnan(corners))            # the frame's corners see no light
    # The boards reach the image circle's edge: features beyond 90 degrees (z < 0) are seen.
    widest = []
    for c in range(2):
        for j in range(len(scene.R_rig_from_target)):
            R, t = scene.cam_from_target(c, j)
            angles = _angles_deg(scene.spec.points() @ R.T + t)
            assert np.all(angles[scene.visible[c, j]] <= 95 + 1e-9)
            widest.append(angles[scene.visible[c, j]].max())
    assert max(widest) > 92 and min(widest) < 60


def test_outside_the_image_circle_the_render_is_black(scene):
    cam = scene.cameras[0]
    options = RenderOptions(supersample=2)
    result = render(scene.spec, scene.cam_from_target(0, 1), unproject=cam.unproject,
                    project=cam.project, image_size=cam.image_size, options=options)
    lit = np.all(np.isfinite(cam.unproject(np.stack(np.meshgrid(
        np.arange(1024.0), np.arange(1024.0)), -1))), axis=-1)
    assert np.all(result.irradiance[~lit] == options.outside)
    assert np.all(result.irradiance[lit] > options.outside)


@pytest.mark.slow
def test_rendered_fisheye_corners_are_exact_and_calibrate_back_to_the_truth(tmp_path):
    """Renders 6 positions of the AprilGrid, checks its tag corners (X junctions with the
    corner squares) against the truth by a small-window saddle fit (which the lens's
    distortion does not bias), then detect + rig
    --models kannala_brandt against the truth, and rig from the noisy truth alone."""
    from rigcal.app.cli import main
    session = tmp_path / "fisheye"
    # 3 x 3 samples a pixel (the default's 4 x 4 is for users' images): the saddles' and
    # the calibration's bounds below hold with it (saddles: median 0.048, p75 0.080 px;
    # 0.045 and 0.068 with 4 x 4)
    assert main(["render", "--preset", "fisheye_stereo", "--supersample", "3",
                 "--positions", "6", "--jobs", "1", "-o", str(session)]) == 0
    truth = json.loads((session / "truth.json").read_text())
    errors = []
    for view in truth["views"]:
        image = read_image(session / f"images/cam{view['camera']}/pos{view['position']:03d}.png")
        pixels = np.array([[np.nan if v is None else v for v in p] for p in view["pixels"]])
        seen = pixels[np.asarray(view["visible"])].astype(np.float32)
        start = (seen + 0.3).reshape(-1, 1, 2)
        fitted = cv2.cornerSubPix(cv2.GaussianBlur(image.astype(np.float32), (0, 0), 1.0),
                                  start, (4, 4), (-1, -1),
                                  (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4))
        errors.append(np.linalg.norm(fitted.reshape(-1, 2) - seen, axis=-1))
    errors = np.concatenate(errors)
    # Exact through the lens: the saddles sit on calib.project of the truth (a biased render,
    # e.g. a pinhole's mapping, is pixels off at 60 degrees and more).
    # (The board's outer corners are no X junction: the percentile leaves them out.)
    assert np.median(errors) < 0.08 and np.percentile(errors, 75) < 0.15
    for camera in truth["cameras"]:
        cam_truth = sy.CameraTruth(camera["name"], camera["model"], np.array(camera["params"]),
                                   tuple(camera["image_size"]), np.eye(3), np.zeros(3))
        assert np.allclose(cam_truth.project(np.array([0.0, 0, 1])),
                           project(np.array([0.0, 0, 1]), camera["model"], camera["params"]))

    for c in range(2):
        assert main(["detect", str(session / f"images/cam{c}"), "--target",
                     str(session / "target.yaml"), "-o", str(session / f"det{c}")]) == 0
    assert main(["rig", "--detections", str(session / "det0"), str(session / "det1"),
                 "--target", str(session / "target.yaml"), "--models", "kannala_brandt",
                 "-o", str(session / "rig")]) == 0
    assert main(["rig", str(session), "--models", "kannala_brandt",
                 "-o", str(session / "rig_obs")]) == 0
    from bench.fisheye_renders import camera_errors, tally_session
    detected = tally_session(session)
    detector_rms = float(np.sqrt(np.mean(np.concatenate(detected.errors) ** 2)))
    # A few corners at the image circle's edge are fitted pixels off (the detectors' local
    # models of a board hold less well there): the rig's outlier rejection drops them.
    assert detected.wrong <= 0.02 * detected.found
    assert detected.found_expected >= 0.9 * detected.expected
    # Six positions leave parts of the circle unseen (extrapolated): 2 sigma of the noise
    # (measured 0.16 px here; 0.05 px from the preset's 24 positions).
    for rig, tolerance_px in (("rig_obs", 2 * PIXEL_NOISE_PX), ("rig", 2 * detector_rms)):
        for error in camera_errors(session, session / rig / "rig.json"):
            assert np.sqrt(np.mean(error.difference ** 2)) < tolerance_px, rig
            assert abs(error.baseline_error) < 2e-3, rig     # metres, of 0.12 m


def test_tags_beyond_the_image_circle_are_not_missing_in_view(scene):
    """A board cut by the image circle (camera 0, position 3), every fully visible tag
    found: the homographies put tags wholly beyond the circle inside the frame (in the
    black around it); with the image, only those straddling the circle's edge are left."""
    from rigcal.targets.aprilgrid_completion import tags_missing_in_view
    from rigcal.targets.apriltag_passes import TagDetections
    cam, position = scene.cameras[0], 3
    result = render(scene.spec, scene.cam_from_target(0, position), unproject=cam.unproject,
                    project=cam.project, image_size=cam.image_size,
                    options=RenderOptions(supersample=2, blur_sigma_px=0.6))
    corners = scene.pixels[0, position].reshape(-1, 4, 2)
    whole = np.flatnonzero(scene.visible[0, position].reshape(-1, 4).all(axis=1))
    assert 10 <= len(whole) < len(corners)               # the board is cut
    n = len(whole)
    found = TagDetections(whole, corners[whole], np.zeros(n, int), np.full(n, 50.0),
                          np.ones(n, bool), np.full((n, 4, 2, 2), np.nan), np.full(n, np.nan))
    tag_corners = scene.spec.corner_positions().reshape(-1, 4, 3)
    shape = result.image.shape
    R, t = scene.cam_from_target(0, position)
    corners_in_fov = cam.in_field_of_view(tag_corners @ R.T + t).sum(axis=1)   # (T,)
    in_frame = tags_missing_in_view(found, tag_corners, shape)
    assert np.any(corners_in_fov[in_frame] == 0)         # tags wholly beyond the circle
    lit = tags_missing_in_view(found, tag_corners, shape, image=result.image)
    # Left: tags that straddle the circle's edge (one corner a degree or two beyond it).
    assert len(lit) < len(in_frame) and np.all(corners_in_fov[lit] >= 3)
