"""mrcal's corners.vnl paired into positions exactly as mrcal-calibrate-cameras pairs it:
frame numbers from the names (not the order of the images), '- -' placeholders and boards
of 3 corners or fewer left out, images no glob matches not used.  Checked against
mrcal-calibrate-cameras itself (Debian's mrcal; skipped when absent) on the same file."""
from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from rigcal import calib
from rigcal.app.cli import main
from rigcal.calib import poses
from rigcal.calib.corners import frame_keys, read_mrcal_corners
from rigcal.errors import InputError
from rigcal.rig import sources
from rigcal.rig.calibrate import RigOptions, calibrate_rig

WIDTH_N, HEIGHT_N, SPACING = 10, 7, 0.03
SIZE = (1280, 1024)
PARAMS = [np.array([1100, 1105, 640, 512, -0.2, 0.05, 1e-4, -2e-4, 0.0]),
          np.array([1090, 1092, 630, 500, -0.18, 0.04, -1e-4, 1e-4, 0.0])]
RIGHT_FROM_LEFT = poses.Pose(poses.matrix_from_rotvec([0.0, -0.1, 0.0]), np.array([-0.3, 0, 0]))
MRCAL = shutil.which("mrcal-calibrate-cameras")

# Frames 01..14; left10 and right03 have no image, left07 and right12 are '- -'
# placeholders, right05 keeps 3 corners (mrcal drops such a board), right10 is seen by the
# right camera only.  Ordinal pairing (the k-th board of each camera) would pair left03
# with right04, left08 with right09, ...
MISSING = {("left", 10), ("right", 3)}
PLACEHOLDER = {("left", 7), ("right", 12)}
THREE_CORNERS = {("right", 5)}


def board_points():
    i, j = np.meshgrid(np.arange(WIDTH_N), np.arange(HEIGHT_N))
    return np.stack([i.ravel() * SPACING, j.ravel() * SPACING, np.zeros(i.size)], axis=1)


def write_rig_corners(path: Path, rng, frames=range(1, 15)) -> dict:
    """corners.vnl of a synthetic stereo rig (0.1 px noise) with the gaps above, images in
    a shuffled order, plus an image no glob matches; returns {image name: (P, 2) pixels}
    of the boards mrcal keeps."""
    points = board_points()
    blocks, kept = [], {}
    for frame in frames:
        R = poses.matrix_from_rotvec(rng.normal(scale=0.3, size=3))
        t = np.array([0.03, -0.09, 0.7]) + rng.normal(scale=0.05, size=3)
        for c, side in enumerate(("left", "right")):
            name = f"{side}{frame:02d}.png"
            if (side, frame) in MISSING:
                continue
            if (side, frame) in PLACEHOLDER:
                blocks.append([f"{name} - -"])
                continue
            cam = poses.Pose(np.eye(3), np.zeros(3)) if c == 0 else RIGHT_FROM_LEFT
            pixels = calib.project(poses.transform(*poses.compose(*cam, R, t), points),
                                   "opencv5", PARAMS[c]) + rng.normal(scale=0.1, size=(70, 2))
            levels = ["0"] * len(points)
            if (side, frame) in THREE_CORNERS:
                levels = ["0"] * 3 + ["-"] * (len(points) - 3)
            else:  # mrcal: a corner at x < 0 or y < 0 is missing
                kept[name] = np.where(np.all(pixels >= 0, axis=1)[:, None], pixels, np.nan)
            blocks.append([f"{name} {x!r} {y!r} {level}"
                           for (x, y), level in zip(pixels, levels)])
    blocks.append([f"notes.png {x!r} {y!r} 0" for x, y in 100 + 10 * points[:, :2] / SPACING])
    order = rng.permutation(len(blocks))
    path.write_text("# filename x y level\n"
                    + "".join("\n".join(blocks[k]) + "\n" for k in order))
    return kept


def read(path: Path):
    return sources.from_mrcal_corners(path, globs=["left*.png", "right*.png"],
                                      spacing=SPACING, width_n=WIDTH_N, height_n=HEIGHT_N,
                                      image_size=SIZE, models=["opencv5"])


def test_views_pair_by_frame_number_not_by_order(tmp_path, rng):
    path = tmp_path / "corners.vnl"
    kept = write_rig_corners(path, rng)
    data = read(path)
    # every frame has a board somewhere: 03, 07 and 05 in the left camera only, 10 and
    # 12 in the right camera only
    assert data.position_names == tuple(f"{f:02d}" for f in range(1, 15))
    for c, side in enumerate(("left", "right")):
        for j, key in enumerate(data.position_names):
            name = f"{side}{key}.png"
            if name in kept:
                assert np.array_equal(data.pixels[c, j], kept[name], equal_nan=True), name
                assert data.view_sources[c][j] == f"{path}, image {name}"
            else:
                assert np.all(np.isnan(data.pixels[c, j])), name
                assert data.view_sources[c][j] == ""
    assert data.notes == (
        f"left out 3 image(s) of {path} without a board ('- -' or fewer than 4 corners): "
        "left07.png, right05.png, right12.png",  # sorted, whatever the file's order
        f"1 image(s) of {path} match no glob and are not used: notes.png")


def test_every_message_names_a_real_image(tmp_path, rng):
    """A bad view's error names its frame key and image (was 'pos011', a name of no file)."""
    path = tmp_path / "corners.vnl"
    write_rig_corners(path, rng)
    data = read(path)
    j = data.position_names.index("11")
    assert data.view_name(1, j) == f"camera 'cam1' at position '11' ({path}, image right11.png)"


@pytest.mark.parametrize("names, keys", [
    (["left01.jpg", "left02.jpg", "left14.jpg"], ["01", "02", "14"]),
    (["frame7-cam0.png", "frame8-cam0.png", "frame10-cam0.png"], ["7", "8", "10"]),
    (["a/img100.png", "a/img105.png"], ["100", "105"]),   # digits of the common prefix
    (["x1.png", "x11.png"], None),                        # mrcal refuses this too
    (["left01.jpg", "leftA.jpg"], None),
])
def test_frame_keys_are_mrcals(names, keys):
    if keys is None:
        with pytest.raises(InputError, match="no frame number") as info:
            frame_keys(names, glob="g*")
        assert info.value.source == "glob 'g*'"
        return
    assert frame_keys(names, glob="g*") == keys


def test_pairing_refusals_name_the_glob(tmp_path, rng):
    path = tmp_path / "corners.vnl"
    write_rig_corners(path, rng, frames=[1, 2])
    # right01 is the only right image with a board: no frame number can be read from it
    text = path.read_text().replace("right02.png", "rightB.png")
    (tmp_path / "b.vnl").write_text(text)
    with pytest.raises(InputError, match="no frame number") as info:
        read(tmp_path / "b.vnl")
    assert info.value.source == "glob 'right*.png'"
    lone = "\n".join(line for line in path.read_text().splitlines()
                     if not line.startswith("right02"))
    (tmp_path / "c.vnl").write_text(lone + "\n")
    with pytest.raises(InputError, match="1 image with a board") as info:
        read(tmp_path / "c.vnl")
    assert info.value.source == "glob 'right*.png'"


def test_two_images_of_one_frame_and_a_glob_without_boards_are_refused(tmp_path, rng):
    path = tmp_path / "corners.vnl"
    write_rig_corners(path, rng, frames=[1, 2, 3])
    text = path.read_text()
    (tmp_path / "twice.vnl").write_text(text.replace("left03.png", "left1.png"))
    with pytest.raises(InputError, match="have the same frame number 1") as info:
        read(tmp_path / "twice.vnl")
    assert "left01.png" in info.value.message and "left1.png" in info.value.message
    none = "\n".join(line for line in text.splitlines() if not line.startswith("right"))
    (tmp_path / "none.vnl").write_text(none + "\nright01.png - -\n")
    with pytest.raises(InputError, match="matches no image with a board") as info:
        read(tmp_path / "none.vnl")
    assert info.value.source == "glob 'right*.png'"


def test_a_pairing_refusal_is_bad_input_of_the_command(tmp_path, rng, capsys):
    path = tmp_path / "corners.vnl"
    write_rig_corners(path, rng, frames=[1, 2])
    path.write_text(path.read_text().replace("right02.png", "rightB.png"))
    out = tmp_path / "out"
    argv = ["rig", "--corners", path, "--glob", "left*.png", "--glob", "right*.png",
            "--object-spacing", SPACING, "--object-width-n", WIDTH_N, "--object-height-n",
            HEIGHT_N, "--imagersize", *SIZE, "-o", out]
    assert main([str(a) for a in argv]) == 2
    assert "glob 'right*.png': image " in capsys.readouterr().err
    assert not out.exists()


def test_one_camera_keeps_every_board_like_mrcal(tmp_path, rng):
    """One glob: names without a frame number are taken in the file's order (mrcal's
    fallback); `rigcal calibrate --corners` names the images it leaves out."""
    path = tmp_path / "corners.vnl"
    kept = write_rig_corners(path, rng)
    corners = read_mrcal_corners(path, globs=["*.png"], width_n=WIDTH_N, height_n=HEIGHT_N)
    assert sorted(n for n in corners.image_names[0]) == sorted([*kept, "notes.png"])


SYNTHETIC_ARGS = ["--focal", "1100", "--object-spacing", str(SPACING), "--object-width-n",
                  str(WIDTH_N), "--object-height-n", str(HEIGHT_N), "--imagersize",
                  *map(str, SIZE)]


def mrcal_views(path: Path, out: Path, globs, options=SYNTHETIC_ARGS, *,
                reject_outliers: bool = False):
    """(indices_frame_camintrinsics_camextrinsics (N, 3), observations_board (N, H, W, 3),
    camera 1's extrinsics Rt (4, 3), cam1 from cam0) of mrcal-calibrate-cameras' solve of
    corners.vnl; its outlier rejection (default off here) marks rejected corners as
    missing (weight < 0)."""
    import mrcal
    out.mkdir()
    skip = [] if reject_outliers else ["--skip-outlier-rejection"]
    subprocess.run([MRCAL, "--corners-cache", str(path), "--lensmodel", "LENSMODEL_OPENCV5",
                    *skip, *options, "--outdir", str(out), *globs],
                   check=True, capture_output=True, cwd=path.parent)
    inputs = mrcal.cameramodel(str(out / "camera-0.cameramodel")).optimization_inputs()
    return (inputs["indices_frame_camintrinsics_camextrinsics"], inputs["observations_board"],
            mrcal.cameramodel(str(out / "camera-1.cameramodel")).extrinsics_Rt_fromref())


def assert_same_views(data, indices: np.ndarray, observations: np.ndarray, *,
                      outliers: int = 0) -> None:
    """rigcal's views (camera c at position j, board found) are mrcal's, in mrcal's order
    (by frame, then camera), with the same pixels; mrcal's weights mark `outliers` of them
    missing (its outlier rejection), no more."""
    ours = [(j, c) for j in range(data.num_positions) for c in range(data.num_cameras)
            if data.usable_views[c, j]]
    assert [tuple(row[:2]) for row in indices] == ours
    assert np.array_equal(indices[:, 2], indices[:, 1] - 1)
    rejected = 0
    for (j, c), board in zip(ours, observations):
        seen = board.reshape(-1, 3)[:, 2] > 0
        ours_seen = np.isfinite(data.pixels[c, j, :, 0])
        assert not np.any(seen & ~ours_seen)
        rejected += int(np.sum(ours_seen & ~seen))
        assert np.array_equal(board.reshape(-1, 3)[seen, :2], data.pixels[c, j, seen])
    assert rejected <= outliers


@pytest.mark.skipif(MRCAL is None, reason="mrcal-calibrate-cameras not installed (Debian's "
                    "mrcal package)")
def test_same_views_as_mrcal_calibrate_cameras(tmp_path, rng):
    path = tmp_path / "corners.vnl"
    write_rig_corners(path, rng)
    indices, observations, _ = mrcal_views(path, tmp_path / "mrcal",
                                           ["left*.png", "right*.png"])
    assert_same_views(read(path), indices, observations)


# ------------------------------------------------------------------ real data --

STEREO = Path(__file__).resolve().parents[2] / "shared" / "data" / "opencv-stereo-chessboard"


def opencv_corners_vnl(folder: Path, path: Path) -> None:
    """corners.vnl of OpenCV's stereo sample by cv2.findChessboardCorners (9x6) and
    cornerSubPix, a '- -' row where the board is not found, as mrgingham writes them."""
    import cv2
    lines = ["# filename x y level"]
    for image in sorted(folder.glob("*.jpg")):
        grey = cv2.imread(str(image), cv2.IMREAD_GRAYSCALE)
        found, corners = cv2.findChessboardCorners(grey, (9, 6))
        if not found:
            lines.append(f"{image.name} - -")
            continue
        corners = cv2.cornerSubPix(grey, corners, (11, 11), (-1, -1),
                                   (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.01))
        lines += [f"{image.name} {x:.4f} {y:.4f} 0" for x, y in corners.reshape(-1, 2)]
    path.write_text("\n".join(lines) + "\n")


def damaged(path: Path) -> Path:
    """corners.vnl with frames missing and placeholders, as a user's session has them:
    right03's board replaced by '- -', left05 gone, left11 and right13 with 3 corners.
    Pairing by order would now be wrong from frame 03 on."""
    out = path.with_name("damaged.vnl")
    lines, seen = [], set()
    for line in path.read_text().splitlines():
        name = line.split()[0]
        if name == "right03.jpg":
            if name not in seen:
                lines.append("right03.jpg - -")
        elif name in ("left11.jpg", "right13.jpg") and sum(
                1 for k in lines if k.startswith(name + " ")) >= 3:
            lines.append(" ".join(line.split()[:3]) + " -")
        elif name != "left05.jpg":
            lines.append(line)
        seen.add(name)
    out.write_text("\n".join(lines) + "\n")
    return out


@pytest.fixture(scope="module")
def stereo_corners(tmp_path_factory) -> Path:
    if not STEREO.is_dir():
        pytest.skip(f"{STEREO} not present")
    path = tmp_path_factory.mktemp("stereo") / "corners.vnl"
    opencv_corners_vnl(STEREO, path)
    return damaged(path)


STEREO_ARGS = ["--object-spacing", "1", "--object-width-n", "9", "--object-height-n", "6",
               "--imagersize", "640", "480"]


@pytest.mark.realdata
def test_opencv_stereo_sample_chains_into_rig(stereo_corners, tmp_path, capsys):
    """The OpenCV sample (pairs 01-14 without 10) with frames missing and placeholders:
    `rigcal rig --corners` pairs by frame number, says which images it left out, and
    solves as well as from the whole file."""
    argv = ["rig", "--corners", str(stereo_corners), "--glob", "left*.jpg", "--glob",
            "right*.jpg", *STEREO_ARGS, "-o", str(tmp_path / "out")]
    assert main(argv) == 0
    captured = capsys.readouterr()
    assert ("without a board ('- -' or fewer than 4 corners): left11.jpg, right03.jpg, "
            "right13.jpg") in captured.err
    assert "13 positions" in captured.err
    rms = float(captured.out.split("RMS ")[1].split()[0])
    assert rms < 0.5  # px per point: cornerSubPix corners of a 640x480 sample


@pytest.mark.realdata
@pytest.mark.skipif(MRCAL is None, reason="mrcal-calibrate-cameras not installed")
def test_opencv_stereo_sample_same_views_and_rig_as_mrcal(stereo_corners, tmp_path):
    data = sources.from_mrcal_corners(stereo_corners, globs=["left*.jpg", "right*.jpg"],
                                      spacing=1.0, width_n=9, height_n=6,
                                      image_size=(640, 480), models=["opencv5"])
    indices, observations, Rt = mrcal_views(stereo_corners, tmp_path / "mrcal",
                                            ["left*.jpg", "right*.jpg"],
                                            ["--focal", "500", *STEREO_ARGS],
                                            reject_outliers=True)
    assert_same_views(data, indices, observations, outliers=60)  # 27 of 1188 here
    right = calibrate_rig(data, RigOptions(method="SLM")).rig.cameras[1].cam_from_rig
    # Both with their default outlier rejection.  Baseline 3.33 squares; measured 0.0007
    # squares and 0.03 deg apart.  Swapped views
    # would move it by far more (by order: RMS 50 px, the solve does not converge).
    assert np.linalg.norm(right.t - Rt[3]) < 0.01  # squares
    angle = np.degrees(np.linalg.norm(poses.rotvec_from_matrix(Rt[:3] @ right.R.T)))
    assert angle < 0.1
