"""Synthetic scenes: presets, exact projections, determinism, session folder."""
from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from rigcal.app.cli import main
from rigcal.calib import project
from rigcal.errors import InputError
from rigcal.rig import synthetic as sy

GEOMETRY_TOL = 1e-9      # rotations / metres: exact constructions in double precision
PIXEL_TOL_PX = 1e-9      # truth pixels are recomputed with the same projection


def test_personnaz_preset_geometry():
    scene = sy.preset_scene("personnaz", seed=4)
    assert len(scene.cameras) == 2 and len(scene.R_rig_from_target) >= 7
    cam1 = scene.cameras[1]
    baseline = np.linalg.norm(-cam1.R_cam_from_rig.T @ cam1.t_cam_from_rig)
    assert 0.9 <= baseline <= 1.1                       # Personnaz §4.1: 1 ± 0.1 m
    for c in range(2):
        for j in range(len(scene.R_rig_from_target)):
            R, t = scene.cam_from_target(c, j)
            centre = scene.spec.points().mean(axis=0) @ R.T + t
            assert 2.0 - 0.15 <= np.linalg.norm(centre) <= 3.0 + 0.15   # 2.5 ± 0.5 m
    assert scene.visible.sum(axis=2).min() >= 4
    assert scene.ellipse_centres is not None and scene.spec.kind == "camcal_planes"


def test_rig8_preset_has_partial_visibility():
    scene = sy.preset_scene("rig8", seed=2, num_positions=60)
    assert len(scene.cameras) == 8 and scene.pixels.shape == (8, 60, 144, 2)
    seen = scene.visible.sum(axis=2)
    assert np.any((seen > 0) & (seen < 144))            # partial views exist
    assert np.all((seen >= 4).sum(axis=0) >= 2)         # every position in >= 2 cameras
    assert scene.ellipse_centres is None                # AprilGrid: corner features


def test_truth_is_consistent_and_deterministic():
    a = sy.preset_scene("personnaz", seed=9)
    b = sy.preset_scene("personnaz", seed=9)
    np.testing.assert_array_equal(a.pixels, b.pixels)
    assert not np.allclose(a.pixels, sy.preset_scene("personnaz", seed=10).pixels, equal_nan=True)
    for c, cam in enumerate(a.cameras):
        assert np.allclose(cam.R_cam_from_rig @ cam.R_cam_from_rig.T, np.eye(3), atol=GEOMETRY_TOL)
        R, t = a.cam_from_target(c, 3)
        expected = project(a.spec.points() @ R.T + t, cam.model, cam.params)
        np.testing.assert_allclose(a.pixels[c, 3], expected, atol=PIXEL_TOL_PX)
    np.testing.assert_allclose(a.cameras[0].R_cam_from_rig, np.eye(3), atol=1e-12)   # rig = camera 0


def test_noise_is_seeded_apart_from_truth():
    scene = sy.preset_scene("personnaz", seed=1, num_positions=7)
    n1 = sy.noisy_pixels(scene, sigma_px=0.5, seed=3)
    np.testing.assert_array_equal(n1, sy.noisy_pixels(scene, sigma_px=0.5, seed=3))
    residual = (n1 - scene.pixels)[scene.visible]
    # ~2300 samples: the sample std of N(0, 0.5) is within 5 % (about 3.4 sigma)
    assert abs(residual.std() - 0.5) < 0.025
    again = sy.preset_scene("personnaz", seed=1, num_positions=7)
    np.testing.assert_array_equal(again.pixels, scene.pixels)      # noise left truth alone


def test_distorted_ellipse_centres_match_region_centroids():
    scene = sy.preset_scene("personnaz", seed=0, num_positions=7)
    ok = scene.visible
    gap = np.linalg.norm(scene.ellipse_centres - scene.region_centroids, axis=-1)[ok]
    bias = np.linalg.norm(scene.ellipse_centres - scene.pixels, axis=-1)[ok]
    # the distortion of these lenses barely bends a 30 px ellipse: the fitted conic's
    # centre and the area centroid agree to 1e-3 px, while the perspective bias is
    # up to tenths of a pixel
    assert gap.max() < 1e-3
    assert bias.max() > 0.05


def test_canonical_rotation_shows_targets_upright():
    for name in ("aprilgrid_6x6", "chessboard_9x6", "camcal_planes_7x6"):
        spec = sy.resolve_spec(name)
        R = sy.canonical_rotation(spec)
        assert np.allclose(R @ spec.front_normal(), [0, 0, -1], atol=GEOMETRY_TOL)
        assert (R @ spec.page_down())[1] > 0.7
        assert np.isclose(np.linalg.det(R), 1.0)


@pytest.mark.parametrize("call, error", [
    (lambda: sy.preset_scene("nope"), InputError),
    (lambda: sy.make_scene(sy.resolve_spec("diskgrid_7x6"), [], num_positions=2), InputError),
    (lambda: sy.preset_scene("personnaz", num_positions=0), InputError),
    (lambda: sy.noisy_pixels(sy.preset_scene("personnaz", num_positions=1), sigma_px=-1, seed=0),
     InputError),
    (lambda: sy.rig8_cameras(np.random.default_rng(0), num_cameras=1), InputError),
])
def test_bad_scene_arguments(call, error):
    with pytest.raises(error):
        call()


def test_unreachable_visibility_is_reported():
    camera = sy.CameraTruth("tiny", "pinhole", np.array([10.0, 10, 2, 2]), (4, 4), np.eye(3),
                            np.zeros(3))
    with pytest.raises(InputError, match="seen by"):
        sy.make_scene(sy.resolve_spec("diskgrid_7x6"), [camera], num_positions=2, max_attempts=2)


@pytest.mark.slow
def test_render_command_writes_a_session(tmp_path):
    folder = tmp_path / "s"
    assert main(["render", "--preset", "personnaz", "-o", str(folder), "--positions", "2",
                 "--seed", "5"]) == 0
    session = yaml.safe_load((folder / "session.yaml").read_text())
    assert session["format"] == "rigcal-session" and session["num_positions"] == 2
    truth = json.loads((folder / "truth.json").read_text())
    assert truth["format"] == "rigcal-truth" and truth["version"] == 1
    assert len(truth["views"]) == 4 and "ellipse_centres" in truth["views"][0]
    import cv2
    image = cv2.imread(str(folder / "images/cam1/pos001.png"), cv2.IMREAD_UNCHANGED)
    assert image.shape == (576, 768) and image.dtype == np.uint8
    from rigcal.targets.specs.loader import load_spec
    assert load_spec(folder / "target.yaml").kind == "camcal_planes"
    first = (folder / "images/cam0/pos000.png").read_bytes()
    assert main(["render", "--preset", "personnaz", "-o", str(tmp_path / "t"), "--positions",
                 "2", "--seed", "5"]) == 0
    assert (tmp_path / "t/images/cam0/pos000.png").read_bytes() == first      # deterministic
    assert (tmp_path / "t/truth.json").read_text() == (folder / "truth.json").read_text()
