"""Square grids (kind `square_grid`): the spec against BoofCV's layout, detection on renders
with exact corners (tilts, noise, the symmetric labelling, partial views and larger boards
refused), and BoofCV's real square-grid images."""
from __future__ import annotations

import dataclasses
import json
import math
import re
import subprocess
import sys

import cv2
import numpy as np
import pytest

from pinhole_views import RAYS, SIZE
from pinhole_views import project as _project
from pinhole_views import unproject as _unproject
from rigcal.rig.orientation import board_symmetry
from rigcal.targets.detections import detector_for
from rigcal.targets.render import RenderOptions, render
from rigcal.targets.specs.loader import load_spec, resolve_spec
from rigcal.targets.specs.square_grid import SquareGridSpec
from rigcal.targets.square_grid import SquareGridOptions, detect_square_grid

# Noise-free renders, 1 px blur: the edge fits place corners to ~0.02 px (the renderer's 8 x 8
# samples per pixel); a wrong id would be a whole square (>= 20 px) off.
RENDER_RMS_PX = 0.05
WORST_PX = 0.15
# Read noise 0.01 of full scale (2.5 grey levels): the fits' covariance predicts the errors
# to within this factor (RMS of the normalised errors, 2 coordinates per corner).
COVARIANCE_FACTOR = 1.5


#: The board seen from its front, upright: its y (up the page) along the image's up, its z
#: (out of the page) towards the camera.
FACING = np.diag([1.0, -1.0, -1.0])


def _view(spec, *, tilt_deg=0.0, roll_deg=0.0, shift=(0.0, 0.0), distance=0.5, noise=0.0,
          seed=0):
    """(image, true pixels (N, 2) of every corner) of spec tilted about its x axis and
    turned by roll_deg about the optical axis, its centre at `shift` (m) in the camera."""
    R = (cv2.Rodrigues(np.array([0.0, 0.0, math.radians(roll_deg)]))[0]
         @ cv2.Rodrigues(np.array([math.radians(tilt_deg), 0.0, 0.0]))[0] @ FACING)
    t = np.array([shift[0], shift[1], distance])
    options = RenderOptions(supersample=8, blur_sigma_px=1.0, read_noise=noise)
    image = render(spec, (R, t), unproject=_unproject, image_size=SIZE, project=_project,
                   rays=RAYS, options=options, noise_rng=np.random.default_rng(seed)).image
    return image, _project(spec.points() @ R.T + t)


@pytest.fixture(scope="module")
def board():
    return SquareGridSpec(rows=4, cols=5, square_size=0.03, spacing=0.015, margin=0.02)


# ----------------------------------------------------------------------------- the spec

def test_points_are_boofcvs_layout():
    """BoofCV's CalibrationDetectorSquareGrid.createLayout, re-derived: centred, y up, rows
    of square tops then bottoms from the top row down, each left to right."""
    rows, cols, s, g = 3, 2, 0.03, 0.01
    width, height = cols * s + (cols - 1) * g, rows * s + (rows - 1) * g
    expected = []
    for i in range(rows - 1, -1, -1):
        top = -height / 2 + i * (s + g) + s
        for y in (top, top - s):
            for j in range(cols):
                x = -width / 2 + j * (s + g)
                expected += [(x, y), (x + s, y)]
    spec = SquareGridSpec(rows=rows, cols=cols, square_size=s, spacing=g)
    np.testing.assert_allclose(spec.points()[:, :2], expected, atol=1e-15)
    corners = spec.points()[spec.square_corner_ids()][..., :2]      # TL, TR, BR, BL
    np.testing.assert_allclose(corners[:, 1] - corners[:, 0], [[s, 0]] * 6, atol=1e-15)
    np.testing.assert_allclose(corners[:, 3] - corners[:, 0], [[0, -s]] * 6, atol=1e-15)


def test_the_board_is_symmetric_by_half_turns_and_quarter_turns_when_square(board):
    assert board_symmetry(board.points()).order == 2
    square = SquareGridSpec(rows=3, cols=3, square_size=0.03, spacing=0.01)
    assert board_symmetry(square.points()).order == 4


def test_albedo_is_black_just_inside_every_corner(board):
    surface = board.surfaces()[0]
    corners = board.points()[board.square_corner_ids()][..., :2]
    inward = 1e-4 * np.array([[1, -1], [-1, -1], [-1, 1], [1, 1]])   # y up the page
    uv = corners + inward - [surface.origin[0], surface.origin[1]]
    uv[..., 1] *= -1                                                   # v down the page
    assert np.all(surface.albedo(uv) == 0)
    assert np.all(surface.albedo(uv - 2 * inward * [1, -1]) == 1)


# ----------------------------------------------------------------------------- renders

@pytest.mark.parametrize("tilt", [0, 30, 50, 65])
def test_render_corners_are_exact_at_every_tilt(board, tilt):
    image, truth = _view(board, tilt_deg=tilt, distance=0.45)
    found = detect_square_grid(image, board)
    assert found.problem == "" and not found.orientation_known
    # at 65 degrees the squares' far sides are ~10 px long: a corner may fail its checks
    assert len(found) >= (len(truth) if tilt < 60 else 0.95 * len(truth))
    errors = np.linalg.norm(found.pixels - truth[found.ids], axis=1)
    assert np.sqrt(np.mean(errors ** 2)) <= RENDER_RMS_PX and errors.max() <= WORST_PX


def test_a_board_upside_down_gets_the_turned_labelling(board):
    """A half turn is invisible to the detector: it labels what it sees upright, which is the
    board's labelling turned (what rig.orientation undoes)."""
    image, truth = _view(board, roll_deg=180.0, tilt_deg=20)
    found = detect_square_grid(image, board)
    # a half turn carries point i onto point turn[i]: the detector calls it turn[i]
    turn = board_symmetry(board.points()).permutation(1)
    assert len(found) == len(truth)
    seen_as = np.empty_like(turn)
    seen_as[turn] = np.arange(len(turn))                     # id j is physical point seen_as[j]
    errors = np.linalg.norm(found.pixels - truth[seen_as[found.ids]], axis=1)
    assert errors.max() <= WORST_PX


def test_covariance_predicts_the_errors_under_noise(board):
    """The noise's part of the error (the noisy corners against the noise-free ones: the
    renderer's own ~0.02 px are no noise) is what the covariance says."""
    options = SquareGridOptions(correct_growth=False)
    clean = detect_square_grid(_view(board, tilt_deg=25)[0], board, options)
    normalised = []
    for seed in range(4):
        image, _ = _view(board, tilt_deg=25, noise=0.01, seed=seed)
        found = detect_square_grid(image, board, options)
        assert np.array_equal(found.ids, clean.ids)
        error = found.pixels - clean.pixels
        whitened = np.linalg.solve(np.linalg.cholesky(found.covariances), error[..., None])
        normalised.append(whitened[..., 0])
    ratio = np.sqrt(np.mean(np.concatenate(normalised) ** 2))
    assert 1 / COVARIANCE_FACTOR <= ratio <= COVARIANCE_FACTOR


def test_growth_correction_leaves_an_exact_render_exact(board):
    image, truth = _view(board, tilt_deg=40)
    plain = detect_square_grid(image, board, SquareGridOptions(correct_growth=False))
    corrected = detect_square_grid(image, board)
    shift = np.linalg.norm(corrected.pixels - plain.pixels, axis=1)
    assert shift.max() <= 0.05


def test_growth_correction_removes_a_response_curves_bias(board):
    """A camera's response curve (gamma 2.2) moves every blurred edge of a dark square by the
    same amount: ~1 px of corner error uncorrected, the exact renders' level corrected."""
    R = cv2.Rodrigues(np.array([math.radians(35), 0.0, 0.0]))[0] @ FACING
    t = np.array([0.0, 0.0, 0.5])
    image = render(board, (R, t), unproject=_unproject, image_size=SIZE, project=_project,
                   rays=RAYS, options=RenderOptions(supersample=8, blur_sigma_px=2.0,
                                                    gamma=2.2)).image
    truth = _project(board.points() @ R.T + t)

    def rms(options):
        found = detect_square_grid(image, board, options)
        assert len(found) == len(truth)
        return np.sqrt(np.mean(np.sum((found.pixels - truth[found.ids]) ** 2, axis=1)))
    assert rms(SquareGridOptions(correct_growth=False)) > 0.5          # measured 1.07 px
    assert rms(SquareGridOptions()) < 2 * RENDER_RMS_PX                  # measured 0.056 px


def test_a_partial_view_is_refused_with_the_count(board):
    image, _ = _view(board, shift=(0.16, 0.0), distance=0.4)        # one column off the image
    found = detect_square_grid(image, board)
    assert len(found) == 0
    assert "of the 20 squares in one grid" in found.problem
    assert "every square is seen" in found.problem


def test_a_larger_board_is_refused(board):
    larger = SquareGridSpec(rows=5, cols=6, square_size=0.03, spacing=0.015, margin=0.02)
    image, _ = _view(larger, distance=0.6)
    found = detect_square_grid(image, board)
    assert len(found) == 0 and "larger than the spec" in found.problem


def test_registered_for_rigcal_detect():
    spec = resolve_spec("square_grid_4x3")
    entry = detector_for(spec)
    assert entry.kind == "square_grid"
    image, truth = _view(spec, tilt_deg=15, distance=0.7)
    found = entry.detect(image, spec)
    assert len(found) == 48 and np.abs(found.pixels - truth[found.ids]).max() <= WORST_PX


# ----------------------------------------------------------------------------- real data

REAL = {   # folder: (images, of which detected at least)
    "boofcv-mono-calibration/Sony_DSC-HX5V_Square": (14, 14),
    "boofcv-mono-calibration/PULNiX_CCD_6mm_Zhang": (5, 5),
    "boofcv-fisheye-calibration/square_grid": (22, 21)}


@pytest.mark.realdata
@pytest.mark.slow
@pytest.mark.parametrize("folder", sorted(REAL))
def test_boofcvs_square_grid_images(shared_data, folder):
    path = shared_data / folder
    if not path.is_dir():
        pytest.skip(f"{path} absent")
    spec = load_spec(path / "calibration_target.yaml")
    images = sorted(path.glob("*.jpg"))
    total, least = REAL[folder]
    assert len(images) == total
    found = [detect_square_grid(cv2.imread(str(f)), spec) for f in images]
    assert sum(len(f) > 0 for f in found) >= least
    full = 4 * spec.rows * spec.cols
    kept = [len(f) for f in found if len(f)]
    assert np.mean(kept) >= 0.95 * full


@pytest.mark.realdata
@pytest.mark.slow
def test_boofcvs_sony_square_grid_calibrates_with_the_defaults(shared_data, tmp_path):
    """`rigcal detect` + `rigcal calibrate` with BoofCV's own calibration_target.yaml: the
    focal length BoofCV found (intrinsic.yaml: fx 703.1) within 1 %, RMS as measured."""
    folder = shared_data / "boofcv-mono-calibration/Sony_DSC-HX5V_Square"
    if not folder.is_dir():
        pytest.skip(f"{folder} absent")
    target = str(folder / "calibration_target.yaml")
    rigcal = [sys.executable, "-m", "rigcal"]
    detect = subprocess.run(rigcal + ["detect", str(folder), "--target", target, "-o",
                                      str(tmp_path / "det")], capture_output=True, text=True)
    assert detect.returncode == 0, detect.stderr
    assert "14 of 14 images with points" in detect.stdout + detect.stderr
    calibrate = subprocess.run(rigcal + ["calibrate", str(tmp_path / "det"), "--target", target,
                                         "--out", str(tmp_path / "cal")],
                               capture_output=True, text=True)
    assert calibrate.returncode == 0, calibrate.stderr
    rms = float(re.search(r"RMS ([0-9.]+) px", calibrate.stdout).group(1))
    fx = float(re.search(r"fx +([0-9.]+)", calibrate.stdout).group(1))
    assert rms < 0.35                                  # measured 0.27 (chessboard set: 0.24)
    assert fx == pytest.approx(703.1, rel=0.01)


# ----------------------------------------------------------------------------- in a rig

@pytest.mark.slow
def test_a_rig_whose_second_camera_is_upside_down_calibrates_from_rendered_views(board):
    """Camera 1 is mounted rolled by 180 degrees: the detector labels every view of it
    upright, i.e. turned from camera 0's.  rig.orientation makes them agree, and the rig is
    the truth (the turned labelling would put camera 1 a half turn about each position's
    board normal away, which no two tilted positions agree on)."""
    from rigcal.calib import poses
    from rigcal.rig.calibrate import RigOptions, calibrate_rig
    from rigcal.rig.observations import from_arrays

    R1 = cv2.Rodrigues(np.array([0.0, 0.0, math.pi]))[0]
    cam_from_rig = [(np.eye(3), np.zeros(3)), (R1, -R1 @ np.array([0.15, 0.0, 0.0]))]
    rng = np.random.default_rng(5)
    pixels = np.full((2, 8, len(board.points()), 2), np.nan)
    for j in range(8):
        tilt = rng.uniform(-35, 35, size=2)
        R = cv2.Rodrigues(np.radians([tilt[0], tilt[1], rng.uniform(-20, 20)]))[0] @ FACING
        t = np.array([0.075 + rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03),
                      rng.uniform(0.55, 0.7)])
        for c, (Rc, tc) in enumerate(cam_from_rig):
            pose = (Rc @ R, Rc @ t + tc)
            image = render(board, pose, unproject=_unproject, image_size=SIZE, project=_project,
                           rays=RAYS, options=RenderOptions(supersample=4, blur_sigma_px=1.0,
                                                            read_noise=0.005),
                           noise_rng=np.random.default_rng([j, c])).image
            found = detect_square_grid(image, board)
            assert len(found) == len(board.points()), (c, j, found.problem)
            pixels[c, j, found.ids] = found.pixels
    data = from_arrays(board.points(), pixels, models=["opencv4"] * 2, image_sizes=[SIZE] * 2)
    # as the detection files say (PointSet.orientation_known)
    data = dataclasses.replace(data, orientation_known=np.zeros((2, 8), bool))
    result = calibrate_rig(data, RigOptions())
    assert np.all(result.view_turns[1] != result.view_turns[0])        # every view of cam1
    truth = poses.Pose(*cam_from_rig[1])
    found_pose = result.rig.cameras[1].cam_from_rig
    assert np.linalg.norm(found_pose.t - truth.t) < 2e-3                # m
    assert poses.rotation_angle(found_pose.R.T @ truth.R) < 2e-3        # rad
    assert result.rms_px < 0.1


@pytest.mark.slow
def test_rigcal_render_sessions_of_the_spec_detect_at_their_truth(tmp_path):
    """`rigcal render` with the built-in spec (the personnaz preset's distorted cameras, its
    noise), `rigcal detect`, and truth.json's exact corners: every view camera 0 sees whole
    is found, its corners within 0.25 px, labelled as seen upright (here: as the truth)."""
    from rigcal.app.cli import main
    from rigcal.targets.detections import read_detections

    session = tmp_path / "s"
    assert main(["render", "--preset", "personnaz", "--target", "square_grid_4x3",
                 "--positions", "3", "-o", str(session), "--jobs", "1"]) == 0
    assert main(["detect", str(session / "images" / "cam0"), "--target",
                 str(session / "target.yaml"), "-o", str(tmp_path / "det")]) == 0
    truth = json.loads((session / "truth.json").read_text())
    views = [v for v in truth["views"] if int(v["camera"]) == 0]
    assert len(views) == 3
    for view in views:
        found = read_detections(next((tmp_path / "det").glob(
            f"pos{int(view['position']):03d}.*.json"))).points
        pixels = np.array(view["pixels"])
        assert len(found) == len(pixels) == 48
        assert np.linalg.norm(found.pixels - pixels[found.ids], axis=1).max() < 0.25


def test_a_chessboard_is_not_a_square_grid():
    """A chessboard's dark squares of every other row are an exact square grid (spacing =
    square_size): refused because their corners touch, not read as a square grid."""
    from rigcal.targets.specs.chessboard import ChessboardSpec
    chessboard = ChessboardSpec(cols=6, rows=6, squareSize=0.025, margin=0.02)   # 7 x 7 squares
    # seen from its front (its z into the board), blurred so that the touching corners part
    # in the threshold (as in real images; sharp, they join the squares into one blob)
    image = render(chessboard, (np.eye(3), np.array([-0.0875, -0.0875, 0.5])),
                   unproject=_unproject, image_size=SIZE, project=_project, rays=RAYS,
                   options=RenderOptions(supersample=4, blur_sigma_px=2.0)).image
    grid = SquareGridSpec(rows=4, cols=4, square_size=0.025, spacing=0.025)
    found = detect_square_grid(image, grid)
    assert len(found) == 0 and "a chessboard, not a square grid" in found.problem


def test_a_spec_whose_spacing_is_not_the_boards_is_refused(board):
    image, _ = _view(board, tilt_deg=20)
    # gaps 0.75 of a square where the board's are 0.5: edges 0.07 of a square off
    wrong = SquareGridSpec(rows=4, cols=5, square_size=0.03, spacing=0.0225, margin=0.02)
    found = detect_square_grid(image, wrong)
    assert len(found) == 0 and "gaps are not 0.75 of a square" in found.problem
