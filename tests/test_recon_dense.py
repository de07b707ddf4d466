"""recon.dense and recon.ply: SGBM depth on rendered planes against truth, the
cloud in the rig frame, PLY round trips, bad inputs."""
from __future__ import annotations

import numpy as np
import pytest

from bench import recon as bench_recon
from rigcal.errors import InputError
from rigcal.recon import synthetic_scene
from rigcal.recon.dense import (SgbmParameters, depth_from_disparity, depth_sigma, disparity,
                                point_cloud, reconstruct_dense)
from rigcal.recon.ply import read_ply, write_ply

IMAGE_SIZE = (320, 240)
PLANE_DEPTH_M = 1.5
# SGBM on a well-textured plane: robust disparity noise ~0.1-0.2 px (bench table
# "dense"); at f ~ 200 px, B = 0.12 m, Z = 1.5 m that is ~10-20 mm of depth.  The
# median depth must be within 0.5 % (measured 0.08 %), the robust spread within
# 2 % (measured 0.9 %).
MEDIAN_RELATIVE_TOLERANCE = 0.005
SPREAD_RELATIVE_TOLERANCE = 0.02
MIN_VALID_FRACTION = 0.6  # a fronto plane fills the view; borders and SGBM holes aside


@pytest.fixture(scope="module")
def plane_result():
    rng = np.random.default_rng(11)
    rig = bench_recon.synthetic_rig(image_size=IMAGE_SIZE)
    texture = synthetic_scene.random_texture(rng, size=256)
    texel = 0.7 * PLANE_DEPTH_M / rig.cameras[0].params[0]
    plane = [synthetic_scene.fronto_plane(PLANE_DEPTH_M, texture, half_size_m=3.0,
                                          texel_m=texel)]
    images = [synthetic_scene.render(c, plane).image for c in rig.cameras]
    colour = [np.dstack([image, image // 2, 255 - image]) for image in images]
    return rig, reconstruct_dense(rig, *colour, parameters=SgbmParameters(num_disparities=48))


def test_plane_depth_matches_truth(plane_result):
    rig, result = plane_result
    points = result.cloud.points          # rig frame = left camera: plane z = depth
    assert len(points) > MIN_VALID_FRACTION * np.prod(result.rectification.image_size)
    error = points[:, 2] - PLANE_DEPTH_M
    assert abs(np.median(error)) < MEDIAN_RELATIVE_TOLERANCE * PLANE_DEPTH_M
    assert 1.4826 * np.median(np.abs(error - np.median(error))) < \
        SPREAD_RELATIVE_TOLERANCE * PLANE_DEPTH_M


def test_cloud_colours_come_from_the_colour_image(plane_result):
    _, result = plane_result
    colours = result.cloud.colours
    assert colours is not None and colours.dtype == np.uint8
    u, v = result.cloud.pixels[:100].astype(int).T
    bgr = result.rectified[0][v, u]
    assert np.array_equal(colours[:100], bgr[:, ::-1])


def test_depth_and_sigma_formulas(plane_result):
    _, result = plane_result
    rect = result.rectification
    d = np.array([[10.0, 0.0, np.nan, -1.0]])
    depth = depth_from_disparity(d, rect)
    assert depth[0, 0] == pytest.approx(rect.focal_px * rect.baseline_m / 10.0)
    assert np.all(np.isnan(depth[0, 1:]))
    sigma = depth_sigma(2.0, rect, disparity_sigma_px=0.25)
    assert sigma == pytest.approx(4.0 * 0.25 / (rect.focal_px * rect.baseline_m))


def test_grey_images_give_a_cloud_without_colour(plane_result):
    _, result = plane_result
    cloud = point_cloud(result.depth, result.rectification, result.rectified[0][..., 0])
    assert cloud.colours is None and len(cloud.points) == len(result.cloud.points)


BAD_SGBM = [
    (dict(num_disparities=40), "num_disparities"),
    (dict(num_disparities=0), "num_disparities"),
    (dict(block_size=4), "block_size"),
    (dict(mode="fast"), "mode"),
    (dict(p1=100, p2=10), "p1"),
]


@pytest.mark.parametrize("options, argument", BAD_SGBM)
def test_bad_sgbm_parameters(options, argument):
    with pytest.raises(InputError) as info:
        SgbmParameters(**options)
    assert info.value.source == argument


def test_disparity_refuses_mismatched_or_16_bit_images():
    with pytest.raises(InputError) as info:
        disparity(np.zeros((20, 30), np.uint8), np.zeros((20, 31), np.uint8))
    assert info.value.source == "rectified1"
    with pytest.raises(InputError) as info:
        disparity(np.zeros((20, 30), np.uint16), np.zeros((20, 30), np.uint16))
    assert info.value.source == "rectified0"


def test_reconstruct_refuses_an_image_size_mismatch(plane_result):
    rig, _ = plane_result
    good = np.zeros(IMAGE_SIZE[::-1], np.uint8)
    with pytest.raises(InputError, match="image size mismatch"):
        reconstruct_dense(rig, good, np.zeros((480, 640), np.uint8))


# ------------------------------------------------------------------ PLY

@pytest.mark.parametrize("binary", [True, False], ids=["binary", "ascii"])
@pytest.mark.parametrize("coloured", [True, False], ids=["colour", "grey"])
def test_ply_round_trip(tmp_path, rng, binary, coloured):
    points = rng.normal(size=(50, 3))
    colours = rng.integers(0, 256, (50, 3)).astype(np.uint8) if coloured else None
    path = tmp_path / "cloud.ply"
    write_ply(path, points, colours=colours, binary=binary)
    back, back_colours = read_ply(path)
    # float32 storage (binary) / 7 significant digits (ASCII): ~1e-7 relative.
    assert np.allclose(back, points, rtol=1e-6, atol=1e-6)
    if coloured:
        assert np.array_equal(back_colours, colours)
    else:
        assert back_colours is None
    header = path.read_bytes().split(b"end_header")[0].decode()
    assert ("binary_little_endian" in header) == binary
    assert "element vertex 50" in header


def test_ply_empty_cloud(tmp_path):
    write_ply(tmp_path / "empty.ply", np.zeros((0, 3)), binary=False)
    points, _ = read_ply(tmp_path / "empty.ply")
    assert points.shape == (0, 3)


BAD_PLY = [
    (dict(points=np.zeros((3, 2))), "points"),
    (dict(points=np.full((1, 3), np.nan)), "points"),
    (dict(points=[["x", 1, 2]]), "points"),
    (dict(points=np.zeros((2, 3)), colours=np.zeros((3, 3))), "colours"),
    (dict(points=np.zeros((1, 3)), colours=np.full((1, 3), 300.0)), "colours"),
]


@pytest.mark.parametrize("arguments, argument", BAD_PLY)
def test_ply_bad_inputs_leave_no_file(tmp_path, arguments, argument):
    path = tmp_path / "bad.ply"
    with pytest.raises(InputError) as info:
        write_ply(path, **arguments)
    assert info.value.source == argument
    assert not path.exists()
