"""Inputs of rig calibration: mrcal corners.vnl, detection folders, sessions."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from rigcal import calib
from rigcal.app.commands.inputs import add_position_key_argument
from rigcal.app.session.config import from_session
from rigcal.calib import poses
from rigcal.errors import FileFormatError, InputError
from rigcal.rig import sources
from rigcal.rig.calibrate import RigOptions, calibrate_rig
from rigcal.targets.detections import (Detections, DetectorInfo, PointSet, target_info,
                                       write_detections)
from rigcal.targets.specs.loader import resolve_spec

WIDTH_N, HEIGHT_N, SPACING = 10, 7, 0.03
SIZE = (1280, 1024)
PARAMS = [np.array([1100, 1105, 640, 512, -0.2, 0.05, 1e-4, -2e-4, 0.0]),
          np.array([1090, 1092, 630, 500, -0.18, 0.04, -1e-4, 1e-4, 0.0])]
RIGHT_FROM_LEFT = poses.Pose(poses.matrix_from_rotvec([0.0, -0.1, 0.0]), np.array([-0.3, 0, 0]))


def board_points():
    i, j = np.meshgrid(np.arange(WIDTH_N), np.arange(HEIGHT_N))
    return np.stack([i.ravel() * SPACING, j.ravel() * SPACING, np.zeros(i.size)], axis=1)


def write_corners(path, rng, positions=12, sigma_px=0.2):
    """A corners.vnl as mrcal-calibrate-cameras reads it, with one image lacking the
    board and one point missing; returns the pixels it holds (C, M, P, 2)."""
    points = board_points()
    lines = ["# filename x y level"]
    truth = np.full((2, positions, len(points), 2), np.nan)
    for j in range(positions):
        R = poses.matrix_from_rotvec(rng.normal(scale=0.3, size=3))
        t = np.array([0.03, -0.09, 0.7]) + rng.normal(scale=0.05, size=3)  # between the two
        for c, cam in enumerate([poses.Pose(np.eye(3), np.zeros(3)), RIGHT_FROM_LEFT]):
            name = f"{'left' if c == 0 else 'right'}-{j:03d}.png"
            if (c, j) == (1, 5):
                lines.append(f"{name} - -")
                continue
            in_cam = poses.transform(*poses.compose(*cam, R, t), points)
            pixels = calib.project(in_cam, "opencv5", PARAMS[c]) + \
                rng.normal(scale=sigma_px, size=(len(points), 2))
            for k, (x, y) in enumerate(pixels):
                if (c, j, k) == (0, 3, 7):
                    lines.append(f"{name} {x!r} {y!r} -")
                    continue
                if min(x, y) >= 0:  # mrcal: a corner at x < 0 or y < 0 is missing
                    truth[c, j, k] = (x, y)
                lines.append(f"{name} {x!r} {y!r} 0")
    path.write_text("\n".join(lines) + "\n")
    return truth


def read(path):
    return sources.from_mrcal_corners(path, globs=["left*", "right*"], spacing=SPACING,
                                      width_n=WIDTH_N, height_n=HEIGHT_N, image_size=SIZE,
                                      models=["opencv5"])


def test_corners_vnl_reads_exactly_and_calibrates(tmp_path, rng):
    path = tmp_path / "corners.vnl"
    truth = write_corners(path, rng)
    data = read(path)
    assert data.pixels.shape == truth.shape
    assert np.array_equal(np.isnan(data.pixels), np.isnan(truth))
    assert np.array_equal(data.pixels[~np.isnan(truth)], truth[~np.isnan(truth)])
    result = calibrate_rig(data, RigOptions(method="SLM"))
    right = result.rig.cameras[1]
    assert np.linalg.norm(right.cam_from_rig.t - RIGHT_FROM_LEFT.t) < 2e-3  # m, 0.2 px noise
    assert abs(right.params[0] - PARAMS[1][0]) < 5.0  # px


def test_corners_vnl_bad_inputs(tmp_path, rng):
    path = tmp_path / "corners.vnl"
    write_corners(path, rng, positions=4)
    with pytest.raises(InputError, match="matches no image"):
        sources.from_mrcal_corners(path, globs=["left*", "center*"], spacing=SPACING,
                                   width_n=WIDTH_N, height_n=HEIGHT_N, image_size=SIZE,
                                   models=["opencv5"])
    with pytest.raises(FileFormatError, match="rows"):
        sources.from_mrcal_corners(path, globs=["left*"], spacing=SPACING, width_n=WIDTH_N + 1,
                                   height_n=HEIGHT_N, image_size=SIZE, models=["opencv5"])
    broken = tmp_path / "broken.vnl"
    broken.write_text("# filename x y level\nleft-000.png 1.0 abc 0\n")
    with pytest.raises(FileFormatError) as info:
        read(broken)
    assert info.value.line == 2
    with pytest.raises(InputError, match="one per camera"):
        sources.from_mrcal_corners(path, globs=["left*", "right*"], spacing=SPACING,
                                   width_n=WIDTH_N, height_n=HEIGHT_N, image_size=SIZE,
                                   models=["opencv5", "opencv5", "opencv4"])


def test_session_reader_rejects_a_folder_without_session(tmp_path):
    with pytest.raises(InputError, match="session.yaml"):
        from_session(tmp_path)


def test_robust_rig_calibration_rejects_and_reports_outliers(tmp_path, rng):
    path = tmp_path / "corners.vnl"
    write_corners(path, rng)
    data = read(path)
    pixels = data.pixels.copy()
    pixels[0, 2, 10] += [25.0, -30.0]   # two gross errors
    pixels[1, 7, 33] += [-40.0, 12.0]
    corrupted = sources.RigObservations(data.target_points, pixels, data.models,
                                        data.image_sizes, data.camera_names, data.position_names)
    result = calibrate_rig(corrupted, RigOptions(method="SLM", loss="huber", loss_scale_px=1.0,
                                                 outlier_threshold_px=3.0))
    outliers = result.bundle.outliers
    assert outliers.sum() == 2
    # Inlier RMS back at the noise level (0.2 px per coordinate -> ~0.28 px per point).
    assert result.bundle.rms_px < 0.35


# ------------------------------------------------ detection folders, position keys --

def write_detection_folders(tmp_path, names_per_camera):
    """One folder per camera of synthetic chessboard_9x6 detections (exact pixels of a
    fronto-parallel board, shifted per camera and per image), named as given; returns
    the folders and the pixels written {(camera, image name): (P, 2)}."""
    spec = resolve_spec("chessboard_9x6")
    written, folders = {}, []
    for c, names in enumerate(names_per_camera):
        folder = tmp_path / f"cam{c}"
        folder.mkdir()
        for k, name in enumerate(names):
            pixels = 100.0 + 1000.0 * spec.points()[:, :2] + [7.0 * c, 3.0 * k]
            written[c, name] = pixels
            write_detections(folder / f"{Path(name).stem}.json", Detections(
                name, "0" * 64, SIZE, target_info(spec), DetectorInfo("synthetic", "1", {}),
                PointSet(spec.point_ids(), pixels)))
        folders.append(folder)
    return folders, written


def test_detection_folders_pair_by_stem_by_default(tmp_path):
    folders, written = write_detection_folders(
        tmp_path, [["pos01.png", "pos02.png"], ["pos02.png", "pos01.png", "pos03.png"]])
    data = sources.from_detections(folders, target="chessboard_9x6", models=["opencv5"])
    assert data.position_names == ("pos01", "pos02", "pos03")
    assert np.array_equal(data.pixels[1, 0], written[1, "pos01.png"])
    assert np.all(np.isnan(data.pixels[0, 2]))  # camera 0 did not see pos03


def test_position_key_pairs_left01_with_right01(tmp_path):
    folders, written = write_detection_folders(
        tmp_path, [["left01.png", "left02.png"], ["right02.png", "right01.png"]])
    # No stem is shared, so the default pairs by frame number as mrcal does; the explicit
    # key gives the same pairing.
    for key in (None, r"(\d+)\.png$"):
        data = sources.from_detections(folders, target="chessboard_9x6", models=["opencv5"],
                                       position_key=key)
        assert data.position_names == ("01", "02")
        for c, side in enumerate(("left", "right")):
            for j, position in enumerate(("01", "02")):
                assert np.array_equal(data.pixels[c, j], written[c, f"{side}{position}.png"])


def test_names_without_frame_numbers_pair_by_stem_and_say_how_to_pair(tmp_path):
    """Stems shared by no camera and no frame numbers: an undetermined rig, and the
    error says how to pair the images."""
    folders, _ = write_detection_folders(tmp_path, [["left-a.png", "left-b.png"],
                                                    ["right-c.png", "right-d.png"]])
    with pytest.raises(InputError, match="no position is seen by two cameras") as info:
        sources.from_detections(folders, target="chessboard_9x6", models=["opencv5"])
    assert info.value.source == "--position-key"


@pytest.mark.parametrize("names, key, message, source", [
    ([["left01.png"], ["right01.png", "right-extra.png"]], r"(\d+)\.png$",
     "'right-extra.png' does not match the position key", "cam1/right-extra.json"),
    ([["left01.png"], ["right01.png"]], r"\d+", "has no group", "--position-key"),
    ([["left01.png"], ["right01.png"]], r"(\d+", "not a regular expression", "--position-key"),
    ([["a1.png", "b1.png"], ["right01.png"]], r"(\d)\.png$",
     "must tell a camera's images apart", "cam0/b1.json"),
])
def test_position_key_bad_inputs_name_the_file_or_option(tmp_path, names, key, message,
                                                         source):
    folders, _ = write_detection_folders(tmp_path, names)
    with pytest.raises(InputError, match=message) as info:
        sources.from_detections(folders, target="chessboard_9x6", models=["opencv5"],
                                position_key=key)
    assert info.value.source == (source if source.startswith("--") else str(tmp_path / source))


def test_position_key_option_reaches_the_parser():
    parser = argparse.ArgumentParser()
    add_position_key_argument(parser)
    assert parser.parse_args(["--position-key", r"(\d+)"]).position_key == r"(\d+)"
    assert parser.parse_args([]).position_key is None


@pytest.mark.parametrize("command", ["rig", "evaluate"])
def test_position_key_reaches_the_commands(tmp_path, capsys, command):
    """`rigcal rig|evaluate --position-key` is forwarded to from_detections: a file the key
    does not match is a user error (exit 2) naming that file."""
    from rigcal.app.cli import main
    folders, _ = write_detection_folders(tmp_path, [["left01.png"], ["right-x.png"]])
    argv = [command, "--detections", *map(str, folders), "--target", "chessboard_9x6",
            "--position-key", r"(\d+)\.png$", "-o", str(tmp_path / "out")]
    assert main(argv) == 2
    assert "right-x.png' does not match the position key" in capsys.readouterr().err


# ---------------------------------------- detection folders as `rigcal detect` leaves them --

CHESS = "chessboard_9x6"


def write_rig_detections(tmp_path, rng, *, frames=range(1, 15), empty=(), missing=()):
    """left/ and right/ folders of CHESS detections of a synthetic stereo rig (0.1 px
    noise), images leftNN.png / rightNN.png; an (side, frame) in `empty` gets a file with
    no point (an image without the target, as `rigcal detect` writes it), one in `missing`
    no file.  Returns the two folders."""
    spec = resolve_spec(CHESS)
    points = spec.points()
    folders = [tmp_path / "left", tmp_path / "right"]
    for folder in folders:
        folder.mkdir()
    for frame in frames:
        R = poses.matrix_from_rotvec(rng.normal(scale=0.3, size=3))
        t = np.array([0.03, -0.07, 0.6]) + rng.normal(scale=0.04, size=3)
        for c, (side, folder) in enumerate(zip(("left", "right"), folders)):
            if (side, frame) in missing:
                continue
            cam = poses.Pose(np.eye(3), np.zeros(3)) if c == 0 else RIGHT_FROM_LEFT
            pixels = calib.project(poses.transform(*poses.compose(*cam, R, t), points),
                                   "opencv5", PARAMS[c]) + rng.normal(scale=0.1,
                                                                      size=(len(points), 2))
            inside = np.all((pixels >= 0) & (pixels <= np.array(SIZE) - 1), axis=1)
            ids, pixels = spec.point_ids()[inside], pixels[inside]  # a partial view
            if (side, frame) in empty:
                ids, pixels = ids[:0], pixels[:0]
            name = f"{side}{frame:02d}.png"
            write_detections(folder / f"{side}{frame:02d}.1234abcd.json", Detections(
                name, "0" * 64, SIZE, target_info(spec), DetectorInfo("synthetic", "1", {}),
                PointSet(ids, pixels)))
    return folders


KEY = r"(\d+)\.png$"
#: Frame 10: no camera found the target (the user's "position '10' is seen by no camera");
#: 03: the right camera's image has no target; 05: the right camera has no image; 07:
#: the left camera has none (07 and 03 are seen by one camera only).
GAPS = dict(empty={("left", 10), ("right", 10), ("right", 3)},
            missing={("right", 5), ("left", 7)})


def test_views_without_the_target_and_unseen_positions_are_left_out(tmp_path, rng):
    folders = write_rig_detections(tmp_path, rng, **GAPS)
    data = sources.from_detections(folders, target=CHESS, models=["opencv5"],
                                   position_key=KEY)
    assert "10" not in data.position_names and len(data.position_names) == 13
    assert data.notes == (
        "left out 1 position(s) where no camera found the target: 10 ("
        f"{folders[0] / 'left10.1234abcd.json'}, {folders[1] / 'right10.1234abcd.json'})",
        "left out 1 detection file(s) without the target (fewer than 4 points), their "
        f"positions seen by other cameras: {folders[1] / 'right03.1234abcd.json'}")
    seen_by = {name: tuple(data.usable_views[:, j]) for j, name in
               enumerate(data.position_names)}
    assert seen_by["03"] == seen_by["05"] == (True, False)
    assert seen_by["07"] == (False, True)
    result = calibrate_rig(data, RigOptions(method="SLM"))
    right = result.rig.cameras[1]
    assert np.linalg.norm(right.cam_from_rig.t - RIGHT_FROM_LEFT.t) < 2e-3  # m, 0.1 px noise
    assert result.rms_px < 0.2  # px per point: 0.1 px per coordinate


def test_a_view_of_three_points_is_left_out(tmp_path, rng):
    """Fewer than MIN_POINTS_PER_VIEW points is no view (as mrcal drops a board of 3)."""
    folders = write_rig_detections(tmp_path, rng, frames=range(1, 6))
    path = folders[1] / "right02.1234abcd.json"
    from rigcal.targets.detections import read_detections
    d = read_detections(path)
    write_detections(path, Detections(d.image, d.image_sha256, d.image_size, d.target,
                                      d.detector, PointSet(d.points.ids[:3],
                                                           d.points.pixels[:3])))
    data = sources.from_detections(folders, target=CHESS, models=["opencv5"],
                                   position_key=KEY)
    assert np.all(np.isnan(data.pixels[1, data.position_names.index("02")]))
    assert str(path) in data.notes[0]


@pytest.mark.parametrize("gaps, message, source", [
    (dict(empty={("right", f) for f in range(1, 6)}),
     "none of its 5 detection file", "right"),
    (dict(missing={("right", f) for f in range(1, 4)} | {("left", f) for f in range(4, 6)}),
     "no position is seen by two cameras", "--position-key"),
])
def test_what_leaves_the_rig_undetermined_is_named(tmp_path, rng, gaps, message, source):
    folders = write_rig_detections(tmp_path, rng, frames=range(1, 6), **gaps)
    with pytest.raises(InputError, match=message) as info:
        sources.from_detections(folders, target=CHESS, models=["opencv5"], position_key=KEY)
    assert info.value.source == (source if source.startswith("--") else str(tmp_path / source))


@pytest.mark.slow
@pytest.mark.parametrize("command", ["rig", "evaluate", "report", "calibrate"])
def test_detect_output_chains_into_every_command(tmp_path, rng, capsys, command):
    """Folders as `rigcal detect` writes them, gaps included: every command runs, and says
    in one line per kind what it left out."""
    from rigcal.app.cli import main
    folders = write_rig_detections(tmp_path, rng, **GAPS)
    out = tmp_path / "out"
    inputs = ["--detections", *map(str, folders), "--target", CHESS, "--position-key", KEY]
    sweep = ["--methods", "SLM"]                       # the chain, not the comparison
    argv = {"rig": ["rig", *inputs, "-o", out],
            "evaluate": ["evaluate", *inputs, *sweep, "-o", out / "evaluation.json"],
            "report": ["report", *inputs, *sweep, "-o", out],
            "calibrate": ["calibrate", folders[1], "--target", CHESS, "--out", out]}[command]
    assert main([str(a) for a in argv]) == 0
    captured = capsys.readouterr()
    if command == "calibrate":  # one camera: its images without the target
        assert ("2 view(s) with fewer than 12 points skipped: right03.1234abcd.json, "
                "right10.1234abcd.json") in captured.out
        return
    assert f"rigcal {command}: left out 1 position(s) where no camera found the target: " \
           f"10 ({folders[0] / 'left10.1234abcd.json'}" in captured.err
    assert "right03.1234abcd.json" in captured.err


@pytest.mark.slow
def test_a_session_leaves_out_a_position_no_camera_sees(tmp_path):
    """`rigcal session run`: images without the target at one position (every camera) are
    detected as empty files; the calibration leaves that position out and says so once."""
    import cv2
    from rigcal.app.cli import main
    from rigcal.app.session import runner, stages
    folder = tmp_path / "s"
    assert main(["render", "--preset", "personnaz", "--positions", "5", "--supersample", "2",
                 "-o", str(folder)]) == 0
    for camera in ("cam0", "cam1"):
        cv2.imwrite(str(folder / "images" / camera / "pos002.png"),
                    np.full((576, 768), 128, np.uint8))
    messages = []
    runner.run_session(folder, stages.RunOptions(progress=False, stop_after="SLM"),
                       say=messages.append)
    notes = [m for m in messages if m.startswith("left out")]
    assert len(notes) == 1 and "1 position(s) where no camera found the target: pos002 (" \
        in notes[0] and "detections/cam1/pos002." in notes[0]
    summary = json.loads((folder / "results" / "SLM" / "calibration-SLM.json").read_text())
    assert len(summary["rig_from_target"]) == 4
