"""recon.latlon: latitude–longitude rectification of wide and fisheye pairs.

Exact geometry for every wide-angle registry model (points projected through both
cameras, beyond 90 degrees from the axes included: the same row, range from
disparity = the truth), maps that agree with the geometry, dense SGBM range on a
rendered room seen through the fisheye_stereo preset's lenses, the automatic
choice, `rigcal reconstruct --mode dense` on a fisheye pair, bad options."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from bench import recon as bench_recon
from bench import recon_fisheye
from rigcal.app.cli import main
from rigcal.app.pipeline.reconstruction import write_rectified_cameramodels
from rigcal.calib import poses
from rigcal.calib.camera import Camera, CameraRig, write_rig
from rigcal.calib.models import model_info, models
from rigcal.errors import InputError
from rigcal.recon import synthetic_scene
from rigcal.recon.dense import depth_sigma, source_inside
from rigcal.recon.latlon import (LatlonOptions, azel_from_rays, choose_projection,
                                 field_of_view_deg, rays_from_azel, rectify_latlon,
                                 rectify_pair)
from rigcal.recon.rectify import rectify_pixels
from tests.model_fields import wide_angle_params

WIDE_MODELS = [m.name for m in models() if m.wide_angle]
# Rectified rows of true projections agree to this (px): the only errors are the
# models' unprojection (~1e-10 px; Newton for the iterative ones) and float64 rounding
# through asin/atan2 (~1e-13 rad at f ~ 300 px/rad).
ROW_TOLERANCE_PX = 1e-6
# Range from the disparity of exact projections, relative: the same errors over a
# parallax of > 1e-3 rad (points within 100 baselines) — ~1e-9; 1e-7 leaves room.
RANGE_RELATIVE_TOLERANCE = 1e-7
# The rectified image of these tests is a quarter of the cameras' resolution: the
# geometry does not depend on it, the maps' cost does.
SMALL = LatlonOptions(focal_scale=0.25)


#: tests.model_fields' lenses (fx ~ 300 px) with their focal lengths times this: ~120 px,
#: so that the 640 x 480 imager reaches beyond 90 degrees from the axis.
FOCAL_FACTOR = 0.4


def _lens(model: str, rng) -> np.ndarray:
    params = wide_angle_params(model, rng)
    if not model_info(model).configuration:       # a splined model's knots set its field
        params[:2] *= FOCAL_FACTOR
    return params


def _pair(model: str, rng) -> CameraRig:
    """Two wide-angle cameras of `model` 0.1 m apart, the right one slightly turned."""
    pose = poses.Pose(poses.matrix_from_rotvec([0.01, -0.03, 0.02]),
                      np.array([-0.1, 0.004, 0.003]))
    return CameraRig((Camera("left", model, _lens(model, rng), (640, 480)),
                      Camera("right", model, _lens(model, rng), (640, 480), pose)))


def _seen_by_both(rig: CameraRig, points: np.ndarray):
    """Pixels (2, n, 2) of the points both cameras image inside their imagers."""
    pixels = np.stack([c.project_from_rig(points) for c in rig.cameras])
    width, height = rig.cameras[0].image_size
    with np.errstate(invalid="ignore"):
        inside = np.all(np.isfinite(pixels), axis=(0, 2)) & \
            np.all((pixels >= 0) & (pixels <= [width - 1, height - 1]), axis=(0, 2))
    return pixels[:, inside], points[inside]


def _check_rows_and_range(rig: CameraRig, points: np.ndarray) -> int:
    """Rectified rows agree and ranges from disparity are the truth; returns how many
    of the points seen lie beyond 90 degrees from camera 0's axis."""
    rectification = rectify_latlon(rig, options=SMALL)
    pixels, points = _seen_by_both(rig, points)
    assert len(points) > 50
    rectified = [rectify_pixels(rectification, rig, k, pixels[k]) for k in (0, 1)]
    assert np.max(np.abs(rectified[0][:, 1] - rectified[1][:, 1])) < ROW_TOLERANCE_PX
    in_rect0 = poses.transform(*poses.invert(*rectification.rig_from_rect0), points)
    ranges = rectification.range_from_disparity(rectified[0][:, 0],
                                                rectified[0][:, 0] - rectified[1][:, 0])
    truth = np.linalg.norm(in_rect0, axis=1)
    assert np.allclose(ranges, truth, rtol=RANGE_RELATIVE_TOLERANCE)
    # Back to 3-D: range x the unit ray of the rectified pixel is the point.
    rays = rays_from_azel(rectification.azel_from_pixels(rectified[0]))
    assert np.allclose(ranges[:, None] * rays, in_rect0, atol=RANGE_RELATIVE_TOLERANCE)
    return int(np.sum(poses.transform(*rig.cameras[0].cam_from_rig, points)[:, 2] < 0))


def _points_all_around(rng, count: int = 3000) -> np.ndarray:
    """(count, 3) points 0.3-5 m from the rig in every direction."""
    directions = rng.normal(size=(count, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return directions * rng.uniform(0.3, 5.0, (count, 1))


@pytest.mark.parametrize("model", WIDE_MODELS)
def test_rows_are_epipolar_lines_for_every_wide_model(model, rng):
    behind = _check_rows_and_range(_pair(model, rng), _points_all_around(rng))
    if model in ("kannala_brandt", "mei", "double_sphere", "eucm", "stereographic"):
        # These lenses' parameters (tests.model_fields) image beyond 90 degrees.
        assert behind > 10


def test_rows_are_epipolar_lines_for_the_fisheye_preset(rng):
    rig = recon_fisheye.fisheye_rig(image_side=256)
    assert _check_rows_and_range(rig, _points_all_around(rng)) > 10


def test_azel_round_trip_over_the_sphere(rng):
    azel = np.column_stack([rng.uniform(-1.5, 1.5, 500), rng.uniform(-3.1, 3.1, 500)])
    assert np.allclose(azel_from_rays(rays_from_azel(azel)), azel, atol=1e-12)
    assert np.allclose(np.linalg.norm(rays_from_azel(azel), axis=1), 1.0)


@pytest.fixture(scope="module")
def preset_rectification():
    rig = recon_fisheye.fisheye_rig(image_side=256)
    return rig, rectify_latlon(rig, options=LatlonOptions(fov_deg=190.0))


def test_maps_agree_with_the_geometry(preset_rectification):
    rig, rectification = preset_rectification
    rng = np.random.default_rng(3)
    for which in (0, 1):
        map_x, map_y = rectification.maps[which]
        rows, columns = np.nonzero(source_inside(rectification, rig, which))
        pick = rng.choice(len(rows), 500, replace=False)
        source = np.column_stack([map_x[rows[pick], columns[pick]],
                                  map_y[rows[pick], columns[pick]]]).astype(float)
        back = rectify_pixels(rectification, rig, which, source)
        # float32 maps: ~3e-5 px at 256 px, times the local scale of the remap (< 4).
        assert np.max(np.abs(back - np.column_stack([columns[pick], rows[pick]]))) < 2e-3


def test_field_of_view_limits_the_maps(preset_rectification):
    rig, rectification = preset_rectification
    rays = rectification.pixel_rays() @ rectification.rect_from_cam[0]
    angle = np.degrees(np.arctan2(np.linalg.norm(rays[..., :2], axis=-1), rays[..., 2]))
    inside = source_inside(rectification, rig, 0)
    assert inside.any() and np.all(angle[inside] <= 95.0 + 1e-9)
    assert np.any(inside & (angle > 90.0))       # rays beyond 90 degrees are rectified


def test_range_formula_and_refusals(preset_rectification):
    _, rect = preset_rectification
    u0 = rect.centre_px[0] + rect.focal_px * 0.3
    d = rect.focal_px * 0.05
    expected = rect.baseline_m * np.cos(0.25) / np.sin(0.05)
    assert rect.range_from_disparity(u0, d) == pytest.approx(expected, rel=1e-12)
    assert np.all(np.isnan(rect.range_from_disparity(u0, np.array([0.0, -1.0, np.nan]))))
    sigma = rect.range_sigma(u0, 2.0, disparity_sigma_px=0.25)
    assert sigma == pytest.approx(4.0 * 0.25 / (rect.focal_px * rect.baseline_m * np.cos(0.3)))
    with pytest.raises(InputError, match="range_sigma"):    # the pinhole formula is not it
        depth_sigma(2.0, rect, disparity_sigma_px=0.25)


# ------------------------------------------------------------------ dense

# The room of bench.recon_fisheye through the preset's lenses at 384 px (f ~ 100 px
# per radian): walls 0.7-2.3 m away give disparities of ~6-18 px; SGBM's noise on
# these slanted, resampled walls is ~0.2-0.3 px (bench.recon_fisheye: sigma 1.4 % at
# 1024 px, 2.8 % at 512), i.e. ~2-5 % of the range here.  The median must be within
# 1 % (an SGBM bias of ~0.1 px at 10 px; measured 1024 px: -0.13 %), the robust
# spread under 5 % (measured at 384 px: median +0.2 %, spread 3.3 %), and most imaged
# pixels must get a range (measured 98 %).
DENSE_SIDE = 384
MEDIAN_RELATIVE_TOLERANCE = 0.01
SPREAD_RELATIVE_TOLERANCE = 0.05
MIN_VALID_FRACTION = 0.8


@pytest.fixture(scope="module")
def room():
    return recon_fisheye.fisheye_dense(image_side=DENSE_SIDE)


def test_dense_range_on_a_rendered_room(room):
    every = room.rows[-1]
    assert every.valid_fraction > MIN_VALID_FRACTION
    assert abs(every.median_relative) < MEDIAN_RELATIVE_TOLERANCE
    assert every.robust_sigma_relative < SPREAD_RELATIVE_TOLERANCE
    beyond = room.rows[-2]                          # 90-95 degrees from the axis
    assert beyond.pixels > 0 and beyond.valid_fraction > MIN_VALID_FRACTION / 2
    assert abs(beyond.median_relative) < 2 * MEDIAN_RELATIVE_TOLERANCE


# ------------------------------------------------------------------ choosing

def test_choice_by_field_of_view():
    fisheye = recon_fisheye.fisheye_rig(image_side=256)
    assert field_of_view_deg(fisheye.cameras[0]) > 190
    assert choose_projection(fisheye)[0] == "latlon"
    assert choose_projection(fisheye, fov_deg=100.0)[0] == "pinhole"
    pinhole = bench_recon.synthetic_rig()
    projection, why = choose_projection(pinhole)
    assert projection == "pinhole" and ("left" in why or "right" in why)
    assert 60 < field_of_view_deg(pinhole.cameras[0]) < 120


def test_pinhole_pairs_rectify_alike_in_latlon(rng):
    """A narrow pair through latlon: rows still agree (the geometry is any model's)."""
    rig = bench_recon.synthetic_rig(image_size=(320, 240))
    points = np.column_stack([rng.uniform(-0.5, 0.5, (400, 2)), rng.uniform(1, 4, 400)])
    _check_rows_and_range(rig, points)


def test_forced_pinhole_on_a_fisheye_says_to_use_latlon():
    with pytest.raises(InputError, match="latlon"):
        rectify_pair(recon_fisheye.fisheye_rig(image_side=256), "pinhole")


@pytest.mark.parametrize("options, argument", [
    (dict(fit="some"), "fit"), (dict(focal_scale=0.0), "focal_scale"),
    (dict(fov_deg=-5.0), "fov_deg"), (dict(fov_deg=float("nan")), "fov_deg"),
    (dict(max_azimuth_deg=90.0), "max_azimuth_deg"), (dict(samples=1), "samples"),
    (dict(max_size_factor=float("inf")), "max_size_factor")])
def test_bad_options(options, argument):
    with pytest.raises(InputError) as error:
        LatlonOptions(**options)
    assert error.value.source == argument


@pytest.mark.parametrize("fov_deg", [-3.0, float("nan"), 400.0, 0.0])
def test_a_bad_field_of_view_is_refused_before_choosing(fov_deg):
    with pytest.raises(InputError) as error:
        choose_projection(recon_fisheye.fisheye_rig(image_side=128), fov_deg=fov_deg)
    assert error.value.source == "fov_deg"


def test_bad_projection_is_refused():
    with pytest.raises(InputError) as error:
        rectify_pair(bench_recon.synthetic_rig(), "cylindrical")
    assert error.value.source == "rectification"


# ------------------------------------------------------------------ the command

def test_reconstruct_dense_picks_latlon_for_fisheyes(tmp_path, capsys):
    rig = recon_fisheye.fisheye_rig(image_side=192)
    patches = recon_fisheye.room_scene(np.random.default_rng(4),
                                       texel_m=0.7 * 1.5 / rig.cameras[0].params[0])
    paths = []
    for k, camera in enumerate(rig.cameras):
        paths.append(tmp_path / f"cam{k}.png")
        cv2.imwrite(str(paths[-1]), synthetic_scene.render(camera, patches,
                                                           supersample=1).image)
    write_rig(tmp_path / "rig.json", rig)
    assert main(["reconstruct", str(tmp_path / "rig.json"), "--pairs", *map(str, paths),
                 "--mode", "dense", "--num-disparities", "32", "--fov-deg", "190",
                 "-o", str(tmp_path / "out")]) == 0
    err = capsys.readouterr().err
    assert "rectification: latlon" in err and "190°" in err
    for name in ("rectified0.png", "rectified1.png", "disparity.png", "cloud.ply"):
        assert (tmp_path / "out" / "cam0" / name).is_file()
    assert (tmp_path / "out" / "rectified1.cameramodel").is_file()
    described = json.loads((tmp_path / "out" / "rectification.json").read_text())
    assert described["projection"] == "latlon" and described["focal_px_per_rad"] > 0
    assert main(["reconstruct", str(tmp_path / "rig.json"), "--pairs", *map(str, paths),
                 "--mode", "dense", "--rectification", "pinhole",
                 "-o", str(tmp_path / "pinhole")]) == 2
    assert "latlon" in capsys.readouterr().err
    assert not (tmp_path / "pinhole").exists()


# ------------------------------------------------------------------ mrcal, the peer

#: Same formulas on both sides; the .cameramodel text keeps ~10 significant digits of
#: the parameters and extrinsics (measured 3e-8 px here): agreement to 1e-6 px.  Ranges:
#: mrcal.stereo_range computes the parallax and its sine in float32 (eps 6e-8, measured
#: 7e-8 relative): 1e-6.
MRCAL_PX = 1e-6
MRCAL_RANGE_RELATIVE = 1e-6


def test_rectified_cameramodels_are_mrcals_latlon(preset_rectification, tmp_path, rng):
    """The written rectified models, read by mrcal: mrcal.project of rig points equals
    rectify_pixels of their pixels, and mrcal.stereo_range of the disparities equals
    range_from_disparity."""
    mrcal = pytest.importorskip("mrcal")
    rig, rect = preset_rectification
    paths = write_rectified_cameramodels(tmp_path, rect)
    models_rectified = [mrcal.cameramodel(str(path)) for path in paths]
    assert models_rectified[0].intrinsics()[0] == "LENSMODEL_LATLON"
    pixels, points = _seen_by_both(rig, _points_all_around(rng))
    ours = [rectify_pixels(rect, rig, k, pixels[k]) for k in (0, 1)]
    for k, model in enumerate(models_rectified):
        in_rect = mrcal.transform_point_rt(model.extrinsics_rt_fromref(), points)
        theirs = mrcal.project(in_rect, *model.intrinsics())
        assert np.max(np.abs(theirs - ours[k])) < MRCAL_PX
    disparity = ours[0][:, 0] - ours[1][:, 0]
    theirs = mrcal.stereo_range(disparity, models_rectified, qrect0=ours[0])
    assert np.allclose(rect.range_from_disparity(ours[0][:, 0], disparity), theirs,
                       rtol=MRCAL_RANGE_RELATIVE)


def test_valid_fit_keeps_what_both_cameras_image(preset_rectification):
    """fit="valid" sizes the view to the angles both cameras image: no larger than "all",
    and a larger share of it imaged by both."""
    rig, every = preset_rectification
    both = rectify_latlon(rig, options=LatlonOptions(fit="valid", fov_deg=190.0))
    assert both.image_size[0] <= every.image_size[0]
    assert both.image_size[1] <= every.image_size[1]
    imaged = source_inside(both, rig, 0) & source_inside(both, rig, 1)
    share = [imaged.mean(), (source_inside(every, rig, 0) & source_inside(every, rig, 1)).mean()]
    assert share[0] >= share[1]
