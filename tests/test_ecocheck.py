"""ECoCheck boards: the bit code (Reed-Solomon, snake layout, decoding), the spec, and detection
on renders with exact corners and ids (partial views, 180-degree turns, refusals), and on
BoofCV's real trinocular images when present."""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from rigcal.errors import InputError
from rigcal.targets.detections import detector_for
from rigcal.targets.ecocheck import detect_ecocheck
from rigcal.targets.ecocheck_codec import Codec, decode, rs_remainder, snake_order
from rigcal.targets.printing import svg_text
from rigcal.targets.render import RenderOptions, ray_grids, render
from rigcal.targets.specs.ecocheck import ECoCheckSpec
from rigcal.targets.specs.loader import load_spec, spec_from_fields

# Noise-free renders (1 px blur): the pattern fit's corners are exact to ~0.01 px; a wrong
# id would be a whole square (>= 30 px) off, a 180-degree turn of the ids many squares.
RENDER_RMS_PX = 0.03
WORST_PX = 0.1
SIZE = (640, 480)
K = np.array([[560.0, 0, 319.5], [0, 560.0, 239.5], [0, 0, 1]])
DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "boofcv-trinocular-ecocheck"


def _project(points):
    q = points @ K.T
    return q[..., :2] / q[..., 2:]


def _unproject(pixels):
    return np.concatenate([pixels, np.ones(pixels.shape[:-1] + (1,))], -1) @ np.linalg.inv(K).T


RAYS = ray_grids(_unproject, SIZE)


@pytest.fixture(scope="module")
def board():
    return ECoCheckSpec(squares_x=9, squares_y=7, square_size=0.04)


def _view(spec, *, tilt_deg=0.0, turn_deg=0.0, shift=(0.0, 0.0), distance=0.5, blur=1.0):
    """(image, true pixels (N, 2) of every corner) of spec turned by turn_deg in its plane,
    tilted about the camera's x axis, its centre shifted by `shift` metres."""
    R = cv2.Rodrigues(np.array([math.radians(tilt_deg), 0.0, 0.0]))[0] @ \
        cv2.Rodrigues(np.array([0.0, 0.0, math.radians(turn_deg) + 0.05]))[0]
    centre = np.array([*spec.size, 0.0]) / 2
    t = np.array([shift[0], shift[1], distance]) - R @ centre
    options = RenderOptions(supersample=8, blur_sigma_px=blur)
    image = render(spec, (R, t), unproject=_unproject, image_size=SIZE, project=_project,
                   rays=RAYS, options=options).image
    return image, _project(spec.points() @ R.T + t)


def _visible(truth, margin_px=12.0):
    inside = np.all((truth > margin_px) & (truth < np.array(SIZE) - 1 - margin_px), axis=1)
    return np.flatnonzero(inside)


def _errors(found, truth):
    return np.linalg.norm(found.pixels - truth[found.ids], axis=-1)


# ----------------------------------------------------------------------------- the code

def test_reed_solomon_is_qr_codes():
    # ISO 18004's worked example (version 1-M "HELLO WORLD"): its 10 error-correction bytes.
    data = [32, 91, 11, 120, 209, 114, 220, 77, 67, 64, 236, 17, 236, 17, 236, 17]
    assert rs_remainder(data, 10) == [196, 35, 39, 119, 235, 215, 231, 226, 93, 23]


@pytest.mark.parametrize("n", [3, 4, 6, 7, 9])
def test_snake_visits_every_cell_once_in_bands_of_four_rows(n):
    order = snake_order(n)
    assert sorted(order.ravel()) == list(range(n * n))
    steps = np.argwhere(np.ones((n, n)))[np.argsort(order.ravel())]
    band = steps[:, 0] // 4
    assert np.all(np.diff(band) >= 0)                                   # band after band
    inside = np.diff(band) == 0
    assert np.all(np.abs(np.diff(steps, axis=0)).sum(axis=1)[inside] == 1)  # cell by cell


def test_layout_of_boofcvs_14x10_board():
    # 48 cells, 12 message bits (6 cell + 6 checksum), 2 data + 2 ECC bytes: a 6 x 6 grid.
    codec = load_spec(_boofcv_yaml()).codec if DATA.exists() else Codec(1, 48)
    assert (codec.cell_bits, codec.data_words, codec.ecc_words, codec.grid_side) == (6, 2, 2, 6)
    assert codec.correctable_words == 1


@pytest.mark.parametrize("levels", [(1, 48, 3, 6), (4, 30, 0, 6), (3, 100, 9, 8), (2, 48, 5, 4)])
def test_every_packet_decodes_in_every_rotation(levels):
    # Without error correction a turned packet may be another valid one: such reads are
    # refused as ambiguous, never given the wrong cell.
    codec = Codec(*levels)
    refused = 0
    for index, grid in enumerate(codec.all_grids):
        for turns in range(4):
            reading = decode(codec, np.rot90(grid, -turns))
            if reading.marker < 0 and codec.error_correction == 0:
                refused += 1
                continue
            assert (reading.marker * codec.num_cells + reading.cell, reading.turns,
                    reading.repaired) == (index, turns % 4, 0)
    assert refused < 0.15 * 4 * len(codec.all_grids)          # 12 % of 4 x 30 x 4 reads


def test_one_damaged_byte_is_repaired_and_an_unknown_pattern_refused():
    codec = Codec(1, 48)
    words = codec.word_of_cell()
    rng = np.random.default_rng(3)
    for cell in range(48):
        grid = codec.grid(0, cell).copy()
        grid[words == rng.integers(4)] ^= 1                     # every bit of one byte
        assert decode(codec, grid)[:2] == (0, cell)
    assert decode(codec, np.zeros((6, 6), np.uint8)).marker == -1
    assert decode(codec, np.ones((6, 6), np.uint8)).problem


# ----------------------------------------------------------------------------- the spec

def _boofcv_yaml():
    return DATA / "left" / "calibration_target.yaml"


def test_spec_fields_and_geometry(board):
    assert len(board.points()) == 8 * 6
    np.testing.assert_allclose(board.points()[[0, 1, 8]], [[0.02, 0.02, 0], [0.06, 0.02, 0],
                                                           [0.02, 0.06, 0]])
    assert board.size == pytest.approx((0.32, 0.24))
    assert len(board.encoded_squares()) == board.codec_cells == 17   # white inner squares
    spec = spec_from_fields({"kind": "ecocheck", "units": "mm", "squares_x": 9, "squares_y": 7,
                             "square_size": 40, "error_correction": 2})
    assert spec.square_size == pytest.approx(0.04) and spec.error_correction == 2


@pytest.mark.parametrize("fields, field", [
    ({"squares_x": 3}, "squares_x"), ({"error_correction": 10}, "error_correction"),
    ({"checksum_bits": -1}, "checksum_bits"), ({"num_markers": 2, "marker_id": 2}, "marker_id"),
    ({"square_size": 0}, "square_size")])
def test_bad_fields_are_refused_by_name(fields, field):
    document = {"kind": "ecocheck", "squares_x": 9, "squares_y": 7, "square_size": 0.04,
                **fields}
    with pytest.raises(InputError) as caught:
        spec_from_fields(document, source="board.yaml")
    assert caught.value.field == field


def test_albedo_is_the_printed_rectangles(board):
    # The renderer's albedo and the printer's rectangles are the same marks.
    rects = np.concatenate([board.square_rects(), board.dot_rects()])
    centres = rects[:, :2] + rects[:, 2:] / 2
    assert np.all(board.board_albedo(centres) == 0.0)
    dots = board.dot_rects()
    assert np.all(board.board_albedo(dots[:, :2] - 1e-4) == 1.0)    # just outside a dot
    assert "<rect" in svg_text(board)


def test_detector_is_registered(board):
    assert detector_for(board).name == "ecocheck"


# ----------------------------------------------------------------------------- detection

@pytest.mark.parametrize("tilt_deg, turn_deg", [(0, 0), (40, 0), (0, 180), (30, 180), (20, 90)])
def test_renders_give_every_corner_with_its_true_id(board, tilt_deg, turn_deg):
    image, truth = _view(board, tilt_deg=tilt_deg, turn_deg=turn_deg)
    found = detect_ecocheck(image, board)
    assert found.problem == "" and found.orientation_known
    assert set(found.ids) == set(range(len(truth)))
    errors = _errors(found, truth)
    assert np.sqrt(np.mean(errors ** 2)) < RENDER_RMS_PX and errors.max() < WORST_PX
    assert found.covariances.shape == (len(found), 2, 2)
    assert np.all(np.linalg.eigvalsh(found.covariances) > 0)


@pytest.mark.parametrize("shift, turn_deg", [((0.2, 0.0), 0), ((-0.15, 0.1), 180),
                                             ((0.0, -0.14), 180)])
def test_a_board_cut_by_the_image_edge_gives_its_visible_corners(board, shift, turn_deg):
    image, truth = _view(board, shift=shift, turn_deg=turn_deg)
    visible = _visible(truth)
    assert 8 <= len(visible) < len(truth)                  # the view is partial
    found = detect_ecocheck(image, board)
    assert found.problem == ""
    assert set(found.ids) <= set(np.flatnonzero(np.all((truth > 0) & (truth < SIZE), 1)))
    assert len(set(visible) - set(found.ids)) <= len(visible) // 5
    assert _errors(found, truth).max() < WORST_PX


def test_corners_the_grid_search_left_out_grow_back_with_their_ids(board):
    # As when findChessboardCornersSB stops two rows short of a partial view's edge.
    from rigcal.targets.ecocheck import ECoCheckOptions, grow
    from rigcal.targets.apriltag_passes import as_grey_u8
    image, truth = _view(board, tilt_deg=30, turn_deg=180)
    found = detect_ecocheck(image, board)
    keep = found.ids // (board.squares_x - 1) >= 2                 # rows 0 and 1 left out
    ids, pixels, covariance = grow(as_grey_u8(image), board, found.ids[keep],
                                   found.pixels[keep], found.covariances[keep],
                                   ECoCheckOptions())
    assert sorted(ids) == sorted(found.ids) and len(covariance) == len(ids)
    assert np.linalg.norm(pixels - truth[ids], axis=-1).max() < WORST_PX


def test_another_board_of_the_same_shape_is_refused(board):
    image, _ = _view(board)
    other = ECoCheckSpec(squares_x=9, squares_y=7, square_size=0.04, num_markers=2,
                         marker_id=1)
    found = detect_ecocheck(image, other)
    assert len(found) == 0 and "decoded" in found.problem


def test_no_board_is_refused_with_the_reason(board):
    found = detect_ecocheck(np.full(SIZE[::-1], 128, np.uint8), board)
    assert len(found) == 0 and "no chessboard grid" in found.problem


def test_dots_blurred_away_are_refused_as_too_small_not_as_another_target(board):
    # 14 px squares, 2 px blur: the grid is found, its 1.1 px dots are not readable.
    image, _ = _view(board, distance=1.6, blur=2.0)
    found = detect_ecocheck(image, board)
    assert len(found) == 0 and "dots of 1.1 px, too small or blurred" in found.problem


def test_two_boards_in_one_image_each_found_by_its_spec():
    # Two 6 x 5 boards of one set side by side in one plane, seen together.
    specs = [ECoCheckSpec(squares_x=6, squares_y=5, square_size=0.03, num_markers=2,
                          marker_id=k) for k in (0, 1)]
    offsets = [np.array([0.0, 0, 0]), np.array([0.22, 0, 0])]
    surfaces = [dataclasses.replace(surface, origin=surface.origin + offset)
                for spec, offset in zip(specs, offsets) for surface in spec.surfaces()]
    R = cv2.Rodrigues(np.array([0.3, 0.2, 0.05]))[0]
    t = np.array([0.0, 0.0, 0.5]) - R @ np.array([0.18, 0.06, 0.0])
    image = render(surfaces, (R, t), unproject=_unproject, image_size=SIZE, rays=RAYS,
                   options=RenderOptions(supersample=8, blur_sigma_px=1.0)).image
    for spec, offset in zip(specs, offsets):
        truth = _project((spec.points() + offset) @ R.T + t)
        found = detect_ecocheck(image, spec)
        assert found.problem == "" and len(found) == 20
        assert _errors(found, truth).max() < WORST_PX


# ----------------------------------------------------------------------------- real data

@pytest.mark.skipif(not DATA.exists(), reason="boofcv-trinocular-ecocheck not present")
@pytest.mark.parametrize("image, count", [("left/left1.jpg", 117), ("right/right25.jpg", 99)])
def test_boofcvs_real_board(image, count):
    spec = load_spec(_boofcv_yaml())
    assert (spec.kind, spec.squares_x, spec.squares_y, spec.length_unit) == \
        ("ecocheck", 10, 14, "square")
    grey = cv2.imread(str(DATA / image), cv2.IMREAD_GRAYSCALE)
    found = detect_ecocheck(grey, spec)
    assert found.problem == "" and len(found) == count
    # The image turned by 180 degrees: the same corners, the same ids (the dots decide; as a
    # chessboard the 14 x 10 board is symmetric), at the turned pixels.
    turned = detect_ecocheck(np.ascontiguousarray(grey[::-1, ::-1]), spec)
    assert np.array_equal(turned.ids, found.ids)
    size = np.array(grey.shape[::-1]) - 1
    assert np.abs(size - turned.pixels - found.pixels).max() < 0.05


@pytest.mark.slow
def test_rigcal_render_of_an_ecocheck_session_has_exact_corners(tmp_path):
    """`rigcal render --target ecocheck_9x7`: the detector finds the truth's corners, with
    their ids, in the session's images, and refuses the others with the reason."""
    import json

    from rigcal.app.cli import main
    from rigcal.targets.images import read_image
    from rigcal.targets.specs.loader import resolve_spec
    session = tmp_path / "session"
    assert main(["render", "--preset", "rig8", "--target", "ecocheck_9x7", "--positions", "1",
                 "--jobs", "1", "-o", str(session)]) == 0
    spec = load_spec(session / "target.yaml")
    assert spec == resolve_spec("ecocheck_9x7")
    truth = json.loads((session / "truth.json").read_text())
    seen = 0
    for view in truth["views"]:
        image = read_image(session / f"images/cam{view['camera']}/pos{view['position']:03d}.png")
        found = detect_ecocheck(image, spec)
        if len(found) == 0:                 # out of view, or squares of ~12 px: dots unread
            assert found.problem
            continue
        pixels = np.array([[np.nan if v is None else v for v in p] for p in view["pixels"]])
        assert np.all(np.asarray(view["visible"])[found.ids])
        assert _errors(found, pixels).max() < WORST_PX
        seen += len(found)
    assert seen >= 48                        # a whole board at least


@pytest.mark.slow
@pytest.mark.skipif(not DATA.exists(), reason="boofcv-trinocular-ecocheck not present")
def test_boofcvs_trinocular_rig_calibrates_from_its_corners(tmp_path, capsys):
    """5 positions of the real rig: `rigcal detect` per camera, then `rigcal rig` with the
    defaults.  A view whose ids were wrong (a 180-degree turn, a square off) would leave
    residuals of many pixels; the three cameras' corners agree to a tenth of a pixel."""
    from rigcal.app.cli import main
    target = str(_boofcv_yaml())
    folders = []
    for camera in ("left", "middle", "right"):
        images = [str(DATA / camera / f"{camera}{k}.jpg") for k in (1, 8, 16, 20, 28)]
        assert main(["detect", *images, "--target", target, "-o",
                     str(tmp_path / camera)]) == 0
        folders.append(str(tmp_path / camera))
    capsys.readouterr()
    assert main(["rig", "--detections", *folders, "--target", target, "-o",
                 str(tmp_path / "rig")]) == 0
    report = capsys.readouterr().out
    rms = float(report.split("SLM: RMS ")[1].split(" px")[0])
    assert rms < 0.15 and "0 of" in report.split("outliers:")[1]
