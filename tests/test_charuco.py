"""ChArUco boards: the spec against OpenCV's board, printing, and detection on renders with
exact corners (partial views: cropped by the image's edge, occluded), refusals, bad specs."""
from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest

from rigcal.errors import InputError
from rigcal.targets.charuco import detect_charuco
from rigcal.targets.detections import detector_for
from rigcal.targets.printing import svg_text
from rigcal.targets.render import RenderOptions, ray_grids, render
from rigcal.targets.specs.charuco import DICTIONARIES, CharucoSpec
from rigcal.targets.specs.loader import load_spec, resolve_spec

GEOMETRY_TOL_M = 1e-7          # OpenCV keeps its board's points in float32
# Noise-free renders (1 px blur): the pattern fit's corners are exact to ~0.01 px (the
# renderer's 8 x 8 edge samples); a wrong id would be a whole square (>= 20 px) off.
RENDER_RMS_PX = 0.03
WORST_PX = 0.1
SIZE = (640, 480)
K = np.array([[560.0, 0, 319.5], [0, 560.0, 239.5], [0, 0, 1]])


def _project(points):
    q = points @ K.T
    return q[..., :2] / q[..., 2:]


def _unproject(pixels):
    return np.concatenate([pixels, np.ones(pixels.shape[:-1] + (1,))], -1) @ np.linalg.inv(K).T


RAYS = ray_grids(_unproject, SIZE)


def _view(spec, *, tilt_deg, shift=(0.0, 0.0), distance=0.5, blur=1.0, noise=0.0, seed=0):
    """(image, true pixels (N, 2) of every corner) of spec tilted about the x axis, its centre
    shifted by `shift` metres in the camera frame."""
    R = cv2.Rodrigues(np.array([math.radians(tilt_deg), 0.0, 0.1]))[0]
    centre = np.array([spec.squares_x, spec.squares_y, 0.0]) * spec.square_size / 2
    t = np.array([shift[0], shift[1], distance]) - R @ centre
    options = RenderOptions(supersample=8, blur_sigma_px=blur, read_noise=noise)
    image = render(spec, (R, t), unproject=_unproject, image_size=SIZE, project=_project,
                   rays=RAYS, options=options, noise_rng=np.random.default_rng(seed)).image
    return image, _project(spec.points() @ R.T + t)


def _errors(found, truth):
    return np.linalg.norm(found.pixels - truth[found.ids], axis=-1)


@pytest.fixture(scope="module")
def board():
    return resolve_spec("charuco_7x5")


# ----------------------------------------------------------------------------- the spec

@pytest.mark.parametrize("squares", [(7, 5), (5, 4), (6, 6)])
def test_points_and_markers_are_opencvs(squares):
    spec = CharucoSpec(squares_x=squares[0], squares_y=squares[1], square_size=0.04,
                       marker_size=0.03, dictionary="DICT_5X5_100")
    ours = cv2.aruco.CharucoBoard_create(*squares, 0.04, 0.03,
                                         cv2.aruco.Dictionary_get(cv2.aruco.DICT_5X5_100))
    np.testing.assert_allclose(spec.points(), np.asarray(ours.chessboardCorners),
                               atol=GEOMETRY_TOL_M)
    assert spec.num_markers == len(np.asarray(ours.ids).ravel())
    np.testing.assert_allclose(spec.marker_corners(), np.asarray(ours.objPoints)[..., :2],
                               atol=GEOMETRY_TOL_M)


def _raster(spec, px_per_m):
    """The board's albedo sampled at pixel centres, one pixel = 1 / px_per_m metres."""
    width = round(spec.squares_x * spec.square_size * px_per_m)
    height = round(spec.squares_y * spec.square_size * px_per_m)
    ys, xs = np.mgrid[0:height, 0:width]
    xy = np.stack([(xs + 0.5) / px_per_m, (ys + 0.5) / px_per_m], -1)
    return (spec.board_albedo(xy) * 255).astype(np.uint8)


@pytest.mark.parametrize("legacy", [False, True])
def test_opencv_decodes_every_marker_where_the_spec_puts_it(legacy):
    spec = CharucoSpec(squares_x=5, squares_y=4, square_size=0.04, marker_size=0.028,
                       dictionary="DICT_4X4_50", legacy_pattern=legacy)
    image = np.pad(_raster(spec, 2000.0), 40, constant_values=255)
    dictionary = cv2.aruco.Dictionary_get(cv2.aruco.DICT_4X4_50)
    corners, ids, _ = cv2.aruco.detectMarkers(image, dictionary)
    assert sorted(np.asarray(ids).ravel()) == list(range(spec.num_markers))
    for marker, quad in zip(np.asarray(ids).ravel(), corners):
        expected = spec.marker_corners()[marker] * 2000.0 + 40 - 0.5
        assert np.abs(quad.reshape(4, 2) - expected).max() < 1.5
    # OpenCV >= 4.6 starts with a black square; its legacy boards (an even squares_y) with a
    # white one.
    assert (image[45, 45] == 255) == legacy


def test_legacy_pattern_changes_only_boards_of_even_rows():
    common = dict(squares_x=6, square_size=0.04, marker_size=0.03, dictionary="DICT_4X4_50")
    odd = [_raster(CharucoSpec(squares_y=5, legacy_pattern=flag, **common), 500.0)
           for flag in (False, True)]
    np.testing.assert_array_equal(odd[0], odd[1])
    even = [_raster(CharucoSpec(squares_y=4, legacy_pattern=flag, **common), 500.0)
            for flag in (False, True)]
    assert (even[0] != even[1]).mean() > 0.3


def test_dictionary_table_is_opencvs():
    for name, (bits, count) in DICTIONARIES.items():
        d = cv2.aruco.Dictionary_get(getattr(cv2.aruco, name))
        assert (d.markerSize, len(d.bytesList)) == (bits, count), name


def test_the_printed_page_is_the_rendered_board(board):
    """The SVG's black rectangles, rasterised, are the albedo the renderer uses."""
    svg = svg_text(board)
    rects = np.array([[float(v) for v in line.split('"')[1:8:2]]
                      for line in svg.splitlines() if line.startswith("<rect x=")][1:])
    assert len(rects) == len(board.surfaces()[0].rects)
    rng = np.random.default_rng(3)
    surface = board.surfaces()[0]
    uv = rng.uniform([0, 0], surface.size, size=(20000, 2))
    mm = uv * 1000.0
    black = np.zeros(len(uv), bool)
    for x, y, w, h in rects:
        black |= (mm[:, 0] >= x) & (mm[:, 0] < x + w) & (mm[:, 1] >= y) & (mm[:, 1] < y + h)
    assert np.sum(black != (surface.albedo(uv) == 0)) <= 3    # samples on a rounded edge


def _spec_file(tmp_path, text):
    path = tmp_path / "board.yaml"
    path.write_text("kind: charuco\nsquares_x: 5\nsquares_y: 4\nsquare_size: 0.04\n" + text)
    return path


def test_a_spec_file_in_mm_reads_in_metres(tmp_path):
    path = tmp_path / "mm.yaml"
    path.write_text("kind: charuco\nunits: mm\nsquares_x: 5\nsquares_y: 4\nsquare_size: 40\n"
                    "marker_size: 30\ndictionary: DICT_6x6_250\nlegacy_pattern: true\n")
    spec = load_spec(path)
    assert (spec.dictionary, spec.square_size, spec.marker_size, spec.legacy_pattern) == (
        "DICT_6X6_250", 0.04, 0.03, True)


@pytest.mark.parametrize("text, message", [
    ("marker_size: 0.05\ndictionary: DICT_4X4_50\n", "board.yaml:5: field 'marker_size': "
     "must be smaller than square_size"),
    ("marker_size: 0.03\ndictionary: DICT_9X9_50\n", "board.yaml:6: field 'dictionary': "
     "must be one of OpenCV's dictionaries"),
    ("marker_size: 0.03\n", "field 'dictionary': required field is missing"),
    ("marker_size: 0.03\ndictionary: DICT_APRILTAG_16h5\nsquares_x: 9\n",
     "given twice"),
    ("marker_size: 0.03\ndictionary: DICT_4X4_50\nlegacy_pattern: 1\n",
     "board.yaml:7: field 'legacy_pattern': must be true or false"),
])
def test_bad_specs_name_file_line_and_field(tmp_path, text, message):
    with pytest.raises(InputError, match=message.replace("(", r"\(").replace(")", r"\)")):
        load_spec(_spec_file(tmp_path, text))


def test_a_board_larger_than_its_dictionary_is_refused(tmp_path):
    path = tmp_path / "big.yaml"
    path.write_text("kind: charuco\nsquares_x: 12\nsquares_y: 10\nsquare_size: 0.02\n"
                    "marker_size: 0.015\ndictionary: DICT_4X4_50\n")
    with pytest.raises(InputError, match="big.yaml:6: field 'dictionary': 12x10 squares need "
                                         "60 markers, DICT_4X4_50 has 50"):
        load_spec(path)


# ----------------------------------------------------------------------------- detection

@pytest.mark.parametrize("tilt_deg", [0, 35, 55])
def test_every_corner_of_a_whole_board_to_a_hundredth_of_a_pixel(board, tilt_deg):
    image, truth = _view(board, tilt_deg=tilt_deg)
    found = detect_charuco(image, board)
    # At 55 degrees OpenCV misses two of the far row's markers (8 px high), which leaves
    # corner 21 without a marker touching it.
    assert len(found) >= len(truth) - (1 if tilt_deg > 50 else 0), found.problem
    errors = _errors(found, truth)
    assert np.sqrt(np.mean(errors ** 2)) < RENDER_RMS_PX and errors.max() < WORST_PX
    assert found.orientation_known and found.refined.all()
    eigen = np.linalg.eigvalsh(found.covariances)
    assert np.all(eigen > 0) and np.all(eigen < 0.01)   # px^2: a noise-free fit is tight


def test_partial_views_keep_only_corners_with_certain_ids(board):
    """The board cut by the image's left edge and a grey blob over its middle: the corners
    the detector keeps are the right ones, and those it may still identify are kept."""
    image, truth = _view(board, tilt_deg=30, shift=(-0.2, 0.0))
    image = image.copy()
    cv2.circle(image, tuple(int(v) for v in truth[10]), 28, 128, -1)     # hides corner 10
    found = detect_charuco(image, board)
    errors = _errors(found, truth)
    assert errors.max() < WORST_PX                      # no corner with a wrong id
    assert 10 not in found.ids
    inside = np.all((truth > 30) & (truth < np.array(SIZE) - 30), axis=1)   # whole patches
    assert not inside.all() and inside.sum() >= 8
    unoccluded = np.linalg.norm(truth - truth[10], axis=-1) > 28 + 0.6 * 50
    expected = set(np.flatnonzero(inside & unoccluded))
    assert expected <= set(found.ids)


def test_one_marker_identifies_nothing_and_the_view_is_refused(board):
    image, truth = _view(board, tilt_deg=0)
    mask = np.zeros(image.shape, bool)
    marker = np.round(_project_marker(board, 0)).astype(int)       # marker 0 alone
    x0, y0 = marker.min(axis=0) - 6
    x1, y1 = marker.max(axis=0) + 6
    mask[y0:y1, x0:x1] = True
    alone = np.where(mask, image, 200).astype(np.uint8)
    found = detect_charuco(alone, board)
    assert len(found) == 0
    assert "1 marker(s) of the board found (ids 0)" in found.problem
    assert "cannot be identified" in found.problem
    blank = detect_charuco(np.full_like(image, 200), board)
    assert len(blank) == 0 and blank.problem == "no marker of the ChArUco board was found"


def _project_marker(spec, marker):
    R = cv2.Rodrigues(np.array([0.0, 0.0, 0.1]))[0]
    centre = np.array([spec.squares_x, spec.squares_y, 0.0]) * spec.square_size / 2
    t = np.array([0.0, 0.0, 0.5]) - R @ centre
    xy = spec.marker_corners()[marker]
    return _project(np.column_stack([xy, np.zeros(4)]) @ R.T + t)


def test_a_board_of_another_dictionary_is_not_read(board):
    image, _ = _view(board, tilt_deg=20)
    other = CharucoSpec(squares_x=7, squares_y=5, square_size=0.04, marker_size=0.03,
                        dictionary="DICT_6X6_100")
    found = detect_charuco(image, other)
    assert len(found) == 0 and found.problem


def test_covariance_predicts_the_scatter_under_noise(board):
    """With sensor noise, the fits' covariances explain their errors: mean squared
    Mahalanobis distance near its expectation 2 (two coordinates)."""
    distances = []
    for seed in range(3):
        image, truth = _view(board, tilt_deg=40, noise=0.02, seed=seed)
        found = detect_charuco(image, board)
        assert len(found) >= 20
        e = found.pixels - truth[found.ids]
        distances.extend(np.einsum("ni,nij,nj->n", e, np.linalg.inv(found.covariances), e))
    assert 0.7 < np.mean(distances) < 3.0


def test_detect_dispatches_charuco_boards(board):
    image, truth = _view(board, tilt_deg=10)
    entry = detector_for(board)
    found = entry.detect(image, board)
    assert len(found) == len(truth) and entry.options(board)["patch_half_squares"] == 0.5


@pytest.mark.slow
def test_rigcal_render_of_a_charuco_session_has_exact_corners(tmp_path):
    """`rigcal render --target`: the preset's rig sees the ChArUco board (its distances
    scaled to the board), and the detector finds the truth's corners in its images."""
    import json

    from rigcal.app.cli import main
    from rigcal.targets.images import read_image
    session = tmp_path / "session"
    assert main(["render", "--preset", "rig8", "--target", "charuco_7x5", "--positions", "1",
                 "--jobs", "1", "-o", str(session)]) == 0
    spec = load_spec(session / "target.yaml")
    assert spec == resolve_spec("charuco_7x5")
    truth = json.loads((session / "truth.json").read_text())
    seen = 0
    for view in truth["views"]:
        if sum(view["visible"]) < 8:
            continue
        image = read_image(session / f"images/cam{view['camera']}/pos{view['position']:03d}.png")
        found = detect_charuco(image, spec)
        pixels = np.array([[np.nan if v is None else v for v in p] for p in view["pixels"]])
        assert np.all(np.asarray(view["visible"])[found.ids])
        assert _errors(found, pixels).max() < WORST_PX
        seen += len(found)
    assert seen >= 20


def test_legacy_boards_are_read_with_their_flag_and_never_misread_without():
    legacy = CharucoSpec(squares_x=6, squares_y=4, square_size=0.045, marker_size=0.033,
                         dictionary="DICT_4X4_50", legacy_pattern=True)
    image, truth = _view(legacy, tilt_deg=30)
    found = detect_charuco(image, legacy)
    assert len(found) == len(truth) and _errors(found, truth).max() < WORST_PX
    # Read as a board of OpenCV >= 4.6, the markers sit one square off in alternate rows
    # and the squares' colours are swapped: no corner may come out with a wrong id.
    modern = dataclasses.replace(legacy, legacy_pattern=False)
    misread = detect_charuco(image, modern)
    assert len(misread) == 0 or _errors(misread, truth).max() < WORST_PX


def test_corners_whose_markers_are_unread_grow_from_located_ones(board):
    """Markers of the top two rows only (as when the far ones are too small to read): the
    lattice carries the ids to every corner, each at its own truth."""
    from rigcal.targets.charuco import CharucoOptions, Markers, corners_from_markers, find_markers
    image, truth = _view(board, tilt_deg=40)
    markers = find_markers(image, board)
    top = board.marker_squares()[markers.ids][:, 1] <= 1
    kept = Markers(markers.ids[top], markers.corners[top])
    alone = corners_from_markers(image, board, kept, CharucoOptions(grow=False))
    grown = corners_from_markers(image, board, kept)
    assert 0 < len(alone) < len(truth) - 6
    assert list(grown.ids) == list(range(len(truth)))
    errors = _errors(grown, truth)
    assert errors.max() < WORST_PX and np.sqrt(np.mean(errors ** 2)) < RENDER_RMS_PX


def test_render_refuses_an_unknown_target_before_writing(tmp_path, capsys):
    from rigcal.app.cli import main
    session = tmp_path / "session"
    assert main(["render", "--preset", "rig8", "--target", str(tmp_path / "missing.yaml"),
                 "-o", str(session)]) == 2
    assert "missing.yaml: no such target spec file" in capsys.readouterr().err
    assert not session.exists()


def test_two_boards_of_one_dictionary_give_no_wrong_corner(board):
    """A 5 x 4 board beside the 7 x 5 one repeats its markers 0-9: those are left out, the
    7 x 5 board's corners are all right, the 5 x 4 one (all its markers repeated) is refused."""
    small = CharucoSpec(squares_x=5, squares_y=4, square_size=0.04, marker_size=0.03,
                        dictionary="DICT_5X5_100")
    image_a, truth_a = _view(board, tilt_deg=20, shift=(-0.17, 0.0), distance=0.7)
    image_b, _ = _view(small, tilt_deg=20, shift=(0.2, 0.05), distance=0.7)
    background = round(RenderOptions().background * 255)
    image = np.where(np.abs(image_b.astype(int) - background) > 3, image_b, image_a)
    found = detect_charuco(image.astype(np.uint8), board)
    assert len(found) >= 20 and _errors(found, truth_a).max() < WORST_PX
    other = detect_charuco(image.astype(np.uint8), small)
    assert len(other) == 0 and "found more than once" in other.problem
