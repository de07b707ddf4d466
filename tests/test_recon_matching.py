"""recon.matching: SIFT/ORB + ratio test + the rig's epipolar check, on a rendered
box scene with known geometry."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bench import recon as bench_recon
from rigcal.calib import poses
from rigcal.calib.models import unproject
from rigcal.errors import InputError
from rigcal.recon import synthetic_scene
from rigcal.recon.matching import MatchOptions, match_features, sampson_distance
from rigcal.recon.triangulate import triangulate

IMAGE_SIZE = (320, 240)
# A kept match is a true correspondence when its right pixel is within 3 px of
# the true partner of its left pixel (ORB localizes to ~1 px on its coarse
# pyramid levels; a false match along the epipolar line is off by far more).
CORRESPONDENCE_TOLERANCE_PX = 3.0
# SIFT (sub-pixel, ~0.3 px) triangulates within 5 % of the true depth (disparity
# ~16 px here, so 5 % is ~0.8 px of disparity).
DEPTH_RELATIVE_TOLERANCE = 0.05
MIN_SHARE_CORRECT = 0.9  # box edges and occlusions account for the rest
MIN_MATCHES = 30  # the scene is textured everywhere; fewer means matching broke


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(3)
    rig = bench_recon.synthetic_rig(image_size=IMAGE_SIZE)
    texel = 1.5 * 1.5 / rig.cameras[0].params[0]
    R = poses.matrix_from_rotvec([0.3, 0.5, 0.1])
    # One texture per face, untiled in view: repeated texture would make true
    # mismatches that no epipolar check can see.
    faces = synthetic_scene.box_patches([0.0, 0.0, 1.5], 0.5, R, None, texel_m=texel)
    patches = [dataclasses.replace(face, texture=synthetic_scene.random_texture(rng, size=256))
               for face in faces]
    patches.append(synthetic_scene.fronto_plane(
        3.0, synthetic_scene.random_texture(rng, size=512), half_size_m=5.0, texel_m=2 * texel))
    renders = [synthetic_scene.render(c, patches) for c in rig.cameras]
    return rig, renders


def _true_partner(rig, render, pixels0):
    """Right-camera pixels (M, 2) of the surface point seen at left pixels (M, 2)
    (depth of the nearest pixel centre along the exact ray)."""
    u, v = np.round(pixels0).astype(int).T
    left = rig.cameras[0]
    rays = unproject(pixels0, left.model, left.params)
    in_left = rays * (render.depth[v, u] / rays[:, 2])[:, None]
    in_rig = poses.transform(*poses.invert(*left.cam_from_rig), in_left)
    return rig.cameras[1].project_from_rig(in_rig), render.depth[v, u]


@pytest.mark.parametrize("detector", ["sift", "orb"])
def test_matches_are_true_correspondences(scene, detector):
    rig, renders = scene
    matches = match_features(rig, renders[0].image, renders[1].image,
                             options=MatchOptions(detector=detector))
    assert len(matches.pixels0) >= MIN_MATCHES
    assert np.all(matches.epipolar_px <= 2.0)
    partner, _ = _true_partner(rig, renders[0], matches.pixels0)
    error = np.linalg.norm(matches.pixels1 - partner, axis=1)
    assert np.mean(error < CORRESPONDENCE_TOLERANCE_PX) >= MIN_SHARE_CORRECT


def test_sift_matches_triangulate_onto_the_surface(scene):
    rig, renders = scene
    matches = match_features(rig, renders[0].image, renders[1].image)
    estimate = triangulate(rig, np.stack([matches.pixels0, matches.pixels1]))
    _, truth = _true_partner(rig, renders[0], matches.pixels0)
    relative = np.abs(estimate.points[:, 2] - truth) / truth
    assert np.mean(relative < DEPTH_RELATIVE_TOLERANCE) >= MIN_SHARE_CORRECT


def test_epipolar_check_rejects_matches_of_a_wrong_rig(scene):
    """With the right camera's pose rotated by 1 degree about x, true matches are
    off their epipolar lines by ~3.5 px and the check removes most of them."""
    rig, renders = scene
    right = rig.cameras[1]
    tilted = dataclasses.replace(right, cam_from_rig=poses.Pose(
        poses.matrix_from_rotvec([np.radians(1.0), 0, 0]) @ right.cam_from_rig.R,
        right.cam_from_rig.t))
    wrong = dataclasses.replace(rig, cameras=(rig.cameras[0], tilted))
    good = match_features(rig, renders[0].image, renders[1].image)
    bad = match_features(wrong, renders[0].image, renders[1].image)
    assert bad.num_candidates == good.num_candidates
    assert len(bad.pixels0) < 0.2 * len(good.pixels0)


def test_sampson_distance_is_zero_for_true_projections(scene, rng):
    rig, _ = scene
    truth = np.column_stack([rng.uniform(-0.5, 0.5, (20, 2)), rng.uniform(1, 3, 20)])
    pixels = [c.project_from_rig(truth) for c in rig.cameras]
    # Exact projections: only the unprojection's Newton tolerance remains.
    assert np.max(sampson_distance(rig, (0, 1), *pixels)) < 1e-6


BAD_OPTIONS = [
    (dict(detector="surf"), "detector"),
    (dict(ratio=0.0), "ratio"),
    (dict(ratio=1.5), "ratio"),
    (dict(max_epipolar_px=0.0), "max_epipolar_px"),
    (dict(max_features=0), "max_features"),
]


@pytest.mark.parametrize("options, argument", BAD_OPTIONS)
def test_bad_options(options, argument):
    with pytest.raises(InputError) as info:
        MatchOptions(**options)
    assert info.value.source == argument


def test_bad_images(scene):
    rig, renders = scene
    image = renders[0].image
    with pytest.raises(InputError, match="image size mismatch"):
        match_features(rig, image, image[:100])
    with pytest.raises(InputError, match="8-bit"):
        match_features(rig, image.astype(np.float32), image)
    with pytest.raises(InputError, match="two cameras"):
        match_features(rig, image, image, cameras=(0,))


def test_blank_images_give_no_matches(scene):
    rig, renders = scene
    blank = np.zeros_like(renders[0].image)
    matches = match_features(rig, blank, blank)
    assert len(matches.pixels0) == 0 and matches.num_candidates == 0
