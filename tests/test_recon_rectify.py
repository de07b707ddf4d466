"""recon.rectify: rows are epipolar lines for every registered model; maps agree
with rendering the rectified pinhole cameras directly; bad inputs."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bench import recon as bench_recon
from rigcal.calib import poses
from rigcal.calib.camera import Camera, CameraRig
from rigcal.calib.models import model_info, models
from rigcal.errors import InputError
from rigcal.recon import synthetic_scene
from rigcal.recon.rectify import (RectifyOptions, common_rotation, rectify, rectify_pixels,
                                  remap_pair)

IMAGE_SIZE = (320, 240)
# Rectified rows of true projections agree to this (px): the only error is the
# models' Newton unprojection (~1e-10 px) and float64 rounding.
ROW_TOLERANCE_PX = 1e-6
# Depth from the rectified disparity of exact projections (relative): the same.
DEPTH_RELATIVE_TOLERANCE = 1e-8


def _params(model: str) -> np.ndarray:
    """Generic parameters: f = 250 px, centre of the imager, no distortion except a
    few models' own centre parameters (pixels), set to the image centre."""
    width, height = IMAGE_SIZE
    by_name = {"fx": 250.0, "fy": 252.0, "cx": (width - 1) / 2, "cy": (height - 1) / 2,
               "xc": (width - 1) / 2, "yc": (height - 1) / 2}
    return np.array([by_name.get(n, 0.0) for n in model_info(model).param_names])


def _stereo(model: str, params=None) -> CameraRig:
    params = _params(model) if params is None else params
    pose = poses.Pose(poses.matrix_from_rotvec([0.01, -0.03, 0.02]),
                      np.array([-0.1, 0.004, 0.003]))
    return CameraRig((Camera("left", model, params, IMAGE_SIZE),
                      Camera("right", model, params, IMAGE_SIZE, pose)))


def _check_rows_and_depth(rig: CameraRig, rng) -> None:
    rectification = rectify(rig)
    truth = np.column_stack([rng.uniform(-0.3, 0.3, (200, 2)) * 2.0, rng.uniform(1, 3, 200)])
    pixels = [c.project_from_rig(truth) for c in rig.cameras]
    inside = np.all([np.all(np.isfinite(p), axis=1) for p in pixels], axis=0)
    rectified = [rectify_pixels(rectification, rig, k, p[inside]) for k, p in enumerate(pixels)]
    assert np.max(np.abs(rectified[0][:, 1] - rectified[1][:, 1])) < ROW_TOLERANCE_PX
    disparity = rectified[0][:, 0] - rectified[1][:, 0]
    depth = rectification.focal_px * rectification.baseline_m / disparity
    in_rect0 = poses.transform(*poses.invert(*rectification.rig_from_rect0), truth[inside])
    assert np.allclose(depth, in_rect0[:, 2], rtol=DEPTH_RELATIVE_TOLERANCE)


@pytest.mark.parametrize("model", [m.name for m in models()])
def test_rows_are_epipolar_lines_for_every_model(model, rng):
    _check_rows_and_depth(_stereo(model), rng)


@pytest.mark.parametrize("model, distortion", [
    ("opencv4", [-0.3, 0.1, 1e-3, -5e-4]),
    ("opencv8", [-0.2, 0.05, 1e-3, -5e-4, 0.0, 0.02, 0.0, 0.01]),
])
def test_rows_are_epipolar_lines_with_strong_distortion(model, distortion, rng):
    _check_rows_and_depth(_stereo(model, np.concatenate([_params(model)[:4], distortion])), rng)


def test_common_rotation_puts_the_baseline_on_x():
    cam1_from_cam0 = poses.Pose(poses.matrix_from_rotvec([0.02, 0.1, -0.05]),
                                np.array([-0.2, 0.03, 0.01]))
    R0, R1 = common_rotation(cam1_from_cam0)
    centre1 = R0 @ (-cam1_from_cam0.R.T @ cam1_from_cam0.t)
    assert np.allclose(centre1[1:], 0, atol=1e-15) and centre1[0] > 0
    assert np.allclose(R1, R0 @ cam1_from_cam0.R.T)
    assert poses.is_rotation(R0)


@pytest.mark.parametrize("fit", ["all", "valid"])
def test_fit_keeps_the_field_of_view(fit):
    rig = bench_recon.synthetic_rig(image_size=IMAGE_SIZE)
    rectification = rectify(rig, options=RectifyOptions(fit=fit))
    width, height = rectification.image_size
    inside = []
    for k, camera in enumerate(rig.cameras):
        map_x, map_y = rectification.maps[k]
        w, h = camera.image_size
        inside.append((map_x >= -0.5) & (map_x <= w - 0.5) & (map_y >= -0.5) & (map_y <= h - 0.5))
    if fit == "valid":
        # Every rectified pixel comes from inside both imagers, up to the boundary
        # sampling (64 samples per edge): allow one pixel of border.
        assert np.all(inside[0][1:-1, 1:-1]) and np.all(inside[1][1:-1, 1:-1])
    else:
        # Every source pixel lands in the rectified image: the source corners do.
        w, h = rig.cameras[0].image_size
        corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], float)
        for k in (0, 1):
            moved = rectify_pixels(rectification, rig, k, corners)
            assert np.all((moved >= -0.5) & (moved <= [width - 0.5, height - 0.5]))


def test_maps_equal_rendering_the_rectified_pinhole_camera(rng):
    """Remapping a render of camera k equals rendering the rectified camera k."""
    rig = bench_recon.synthetic_rig(image_size=IMAGE_SIZE)
    texture = synthetic_scene.random_texture(rng, size=256)
    # Coarse texels (4 px) so that interpolating the remap is nearly exact.
    plane = [synthetic_scene.fronto_plane(2.0, texture, half_size_m=6.0,
                                          texel_m=4 * 2.0 / rig.cameras[0].params[0])]
    rectification = rectify(rig, options=RectifyOptions(fit="valid"))
    images = [synthetic_scene.render(c, plane).image for c in rig.cameras]
    rectified = remap_pair(rectification, rig, *images)
    K = rectification.K
    for k in (0, 1):
        rig_from_rect = poses.compose(*rectification.rig_from_rect0,
                                      np.eye(3), np.array([rectification.baseline_m * k, 0, 0]))
        camera = Camera("rect", "pinhole", np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]]),
                        rectification.image_size, poses.invert(*rig_from_rect))
        direct = synthetic_scene.render(camera, plane).image.astype(float)
        difference = np.abs(rectified[k].astype(float) - direct)[2:-2, 2:-2]
        # Grey levels (of ~40..220): bilinear interpolation of an already
        # area-sampled image blurs it slightly (median 1, mean ~0.8 levels);
        # maps off by one pixel give median 4, mean ~4.7, and fail.
        assert np.median(difference) <= 1.0
        assert np.mean(difference) < 1.5


def test_rig_with_one_camera_is_refused():
    rig = CameraRig(_stereo("pinhole").cameras[:1])
    with pytest.raises(InputError, match="one camera") as info:
        rectify(rig)
    assert info.value.source == "rig"
    with pytest.raises(InputError) as info:
        rectify(_stereo("pinhole"), cameras=(0, 0))
    assert info.value.source == "cameras"


BAD_RIGS = [
    ("same centre", poses.Pose(np.eye(3), np.zeros(3)), "one centre"),
    ("forward baseline", poses.Pose(np.eye(3), np.array([0.0, 0.0, -0.1])), "optical axes"),
]


@pytest.mark.parametrize("case, pose, message", BAD_RIGS, ids=[c[0] for c in BAD_RIGS])
def test_degenerate_rigs(case, pose, message):
    left = Camera("left", "pinhole", _params("pinhole"), IMAGE_SIZE)
    rig = CameraRig((left, dataclasses.replace(left, name="right", cam_from_rig=pose)))
    with pytest.raises(InputError, match=message):
        rectify(rig)


BAD_OPTIONS = [
    (dict(fit="some"), "fit"),
    (dict(focal_scale=0.0), "focal_scale"),
    (dict(max_size_factor=np.nan), "max_size_factor"),
    (dict(boundary_samples=1), "boundary_samples"),
]


@pytest.mark.parametrize("options, argument", BAD_OPTIONS)
def test_bad_options(options, argument):
    with pytest.raises(InputError) as info:
        RectifyOptions(**options)
    assert info.value.source == argument


def test_image_size_mismatch_is_refused():
    rig = _stereo("pinhole")
    rectification = rectify(rig)
    good = np.zeros(IMAGE_SIZE[::-1], np.uint8)
    with pytest.raises(InputError, match="image size mismatch") as info:
        remap_pair(rectification, rig, good, np.zeros((10, 10), np.uint8))
    assert info.value.source == "image1"
    with pytest.raises(InputError) as info:
        remap_pair(rectification, rig, np.zeros((2, 2, 2, 2)), good)
    assert info.value.source == "image0"
    with pytest.raises(InputError):
        rectify_pixels(rectification, rig, 2, np.zeros((1, 2)))
