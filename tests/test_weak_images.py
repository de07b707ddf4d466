"""recon.weak.images: matches and tracks of a weakly calibrated rig from rendered
images of a textured, non-planar scene moved rigidly (truth from the renderer)."""
from __future__ import annotations

import numpy as np
import pytest

from rigcal.calib import poses
from rigcal.calib.camera import Camera
from rigcal.errors import InputError
from rigcal.recon import synthetic_scene as ss
from rigcal.recon.weak import images

SIZE, INTRINSICS = (400, 300), [420.0, 415.0, 200.0, 150.0]
#: A match or a track link is wrong when the rendered 3-D points under its two pixels
#: (nearest pixel: ~3 mm apart at 2 m for a right one) are more than 2 cm apart.
WRONG_M = 0.02
#: At most 5 % wrong (0-2 % seen): SIFT + ratio test + the robust F's 2 px gate.
MAX_WRONG = 0.05
#: Enough matches for a weak calibration and a collineation (~480 and ~90 seen).
MIN_STEREO, MIN_TRACKS = 150, 30


def _scene_patches():
    rng = np.random.default_rng(3)
    texture = ss.random_texture(rng, size=256)
    return (ss.box_patches([0.0, 0.0, 1.6], 0.6, poses.matrix_from_rotvec([0.5, 0.6, 0.2]),
                           texture, texel_m=0.004)
            + ss.box_patches([-0.45, 0.25, 2.1], 0.45,
                             poses.matrix_from_rotvec([0.2, -0.7, 0.4]), texture,
                             texel_m=0.003)
            + ss.box_patches([0.45, -0.2, 2.0], 0.45,
                             poses.matrix_from_rotvec([-0.4, 0.3, 0.6]), texture,
                             texel_m=0.003))


@pytest.fixture(scope="module")
def rendered():
    """Two positions of a rig (0.15 m baseline) looking at three textured cubes, the
    second position rotated by 10 deg about a tilted axis through the scene."""
    R1 = poses.matrix_from_rotvec(np.radians([0.5, -4.0, 1.0]))
    rig = [poses.Pose(np.eye(3), np.zeros(3)), poses.Pose(R1, -R1 @ np.array([0.15, 0.005, 0.01]))]
    centre = np.array([0.0, 0.0, 1.8])
    R = poses.matrix_from_rotvec(np.radians(10) * np.array([0.3, 0.9, 0.3]) / np.linalg.norm(
        [0.3, 0.9, 0.3]))
    motions = [np.eye(4), poses.matrix_from_pose(R, centre - R @ centre)]
    patches = _scene_patches()
    pairs, points = [], []
    for D in motions:
        renders = []
        for pose in rig:
            R_c, t_c = poses.compose(pose.R, pose.t, D[:3, :3], D[:3, 3])
            camera = Camera("c", "pinhole", INTRINSICS, SIZE, poses.Pose(R_c, t_c))
            renders.append(ss.render(camera, patches, supersample=1))
        pairs.append(tuple(r.image for r in renders))
        points.append([r.points for r in renders])     # scene frame (position 0)
    return pairs, points


def _truth(points_map, pixels):
    ij = np.clip(np.round(pixels).astype(int), 0, [SIZE[0] - 1, SIZE[1] - 1])
    return points_map[ij[:, 1], ij[:, 0]]


def test_matches_and_tracks_agree_with_the_rendered_scene(rendered):
    pairs, points = rendered
    matches = images.match_positions(pairs)
    stereo = [matches.stereo(k) for k in range(2)]
    for k, s in enumerate(stereo):
        assert len(s.point) >= MIN_STEREO
        gap = np.linalg.norm(_truth(points[k][0], s.x0) - _truth(points[k][1], s.x1), axis=1)
        assert np.mean(~(gap < WRONG_M)) <= MAX_WRONG
    common, a, b = np.intersect1d(stereo[0].point, stereo[1].point, return_indices=True)
    assert len(common) >= MIN_TRACKS
    gap = np.linalg.norm(_truth(points[0][0], stereo[0].x0[a])
                         - _truth(points[1][0], stereo[1].x0[b]), axis=1)
    assert np.mean(~(gap < WRONG_M)) <= MAX_WRONG


def test_image_folder_round_trip(tmp_path, rendered):
    import cv2
    pairs, _ = rendered
    for camera in (0, 1):
        (tmp_path / f"cam{camera}").mkdir()
        for k, pair in enumerate(pairs):
            cv2.imwrite(str(tmp_path / f"cam{camera}" / f"pos{k:03d}.png"), pair[camera])
    read, names = images.read_image_pairs(tmp_path)
    assert names == ["pos000", "pos001"]
    assert np.array_equal(read[1][1], pairs[1][1])


BAD_INPUTS = [
    (lambda tmp: images.read_image_pairs(tmp), InputError, "cam0"),
    (lambda tmp: images.match_positions([(np.zeros((30, 40), np.uint8),) * 2]), InputError,
     "1 image pair"),
    (lambda tmp: images.match_positions([(np.zeros((30, 40), np.uint8),) * 2] * 2),
     InputError, "left-right matches at position 0"),
]


@pytest.mark.parametrize("call, error, message", BAD_INPUTS)
def test_bad_inputs(tmp_path, call, error, message):
    with pytest.raises(error, match=message):
        call(tmp_path)


def test_weak_calibrate_reads_an_image_folder(tmp_path, rendered):
    """`rigcal weak-calibrate FOLDER`: the matches come from the images."""
    import argparse
    import cv2
    import json
    from rigcal.app.commands import weak as cli
    pairs, _ = rendered
    for camera in (0, 1):
        (tmp_path / f"cam{camera}").mkdir()
        for k, pair in enumerate(pairs):
            cv2.imwrite(str(tmp_path / f"cam{camera}" / f"pos{k:03d}.png"), pair[camera])
    command = next(c for c in cli.COMMANDS if c.name == "weak-calibrate")
    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    out = tmp_path / "weak.json"
    assert command.run(parser.parse_args([str(tmp_path), "-o", str(out), "--image-size",
                                          "400", "300"])) == 0
    document = json.loads(out.read_text())
    # The keypoints' noise (~0.1 px seen), well below the 2 px gate.
    assert document["sigma_px"] < 0.5 and document["inliers"] >= 2 * MIN_STEREO


@pytest.fixture(scope="module")
def unrelated():
    """A stereo pair of another textured scene (no overlap with `rendered`)."""
    rng = np.random.default_rng(9)
    texture = ss.random_texture(rng, size=256)
    patches = ss.box_patches([0.1, -0.1, 1.7], 0.8, poses.matrix_from_rotvec([0.9, -0.3, 0.5]),
                             texture, texel_m=0.004)
    R1 = poses.matrix_from_rotvec(np.radians([0.5, -4.0, 1.0]))
    rig = [poses.Pose(np.eye(3), np.zeros(3)), poses.Pose(R1, -R1 @ np.array([0.15, 0.005, 0.01]))]
    return tuple(ss.render(Camera("c", "pinhole", INTRINSICS, SIZE, pose), patches,
                           supersample=1).image for pose in rig)


def test_positions_link_wherever_they_overlap(rendered, unrelated):
    """Positions 0 and 2 overlap, 1 overlaps neither: tracks link 0 and 2 (not only
    successive positions); without links (the weak calibration) every stereo match is
    its own point, and an unrelated position is no error."""
    pairs, _ = rendered
    matches = images.match_positions([pairs[0], unrelated, pairs[1]], min_positions=2)
    assert set(matches.positions) == {0, 2}
    assert len(np.intersect1d(matches.stereo(0).point, matches.stereo(2).point)) >= MIN_TRACKS
    alone = images.match_positions([pairs[0], unrelated, pairs[1]], link=False)
    assert set(alone.positions) == {0, 1, 2}
    seen = [set(alone.stereo(k).point) for k in range(3)]
    assert not (seen[0] & seen[1] or seen[0] & seen[2] or seen[1] & seen[2])
    with pytest.raises(InputError, match="no two positions overlap"):
        images.match_positions([pairs[0], unrelated], min_positions=2)
