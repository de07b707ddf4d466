"""Targets of several boards (rig.multi_board, targets.specs.multi, calib bundle's board
blocks): a rig of 4 outward cameras without overlapping views, calibrated through a
3-board object; the same rig without its middle board refused by name."""
from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import pytest

from rigcal.calib import poses
from rigcal.calib.bundle import BundleOptions, BundleProblem, bundle_adjust
from rigcal.calib.bundle_checks import check_problem, predict_pixels
from rigcal.errors import InputError
from rigcal.rig.calibrate import RigOptions
from rigcal.rig.multi_board import calibrate_multi_board
from rigcal.rig.synthetic_boards import board_ring
from rigcal.targets.specs.loader import load_spec, spec_from_fields

SIGMA_PX = 0.3            # pixel noise per coordinate
BOARD_NAMES = ("left", "middle", "right")


@functools.lru_cache(maxsize=1)
def scene():
    board = spec_from_fields({"kind": "charuco", "squares_x": 10, "squares_y": 7,
                              "square_size": 0.05, "marker_size": 0.035,
                              "dictionary": "DICT_5X5_100"})
    return board_ring(board, num_positions=30, seed=3)


@functools.lru_cache(maxsize=1)
def solved():
    truth = scene()
    data = truth.observations(sigma_px=SIGMA_PX, seed=11)
    return data, calibrate_multi_board(data, truth.point_board, BOARD_NAMES)


def tangent_error(R, t, R_true, t_true) -> np.ndarray:
    """(6,) (rotation vector of R R_true^T, t - t_true): the tangent of calib.bundle's stds."""
    return np.concatenate([poses.rotvec_from_matrix(R @ R_true.T), t - t_true])


def test_the_scene_has_no_overlapping_views_and_views_that_see_two_boards():
    views = scene().board_views() > 0                          # (C, M, B)
    assert views.sum(axis=0).max() == 1, "two cameras see one board at one position"
    assert (views.sum(axis=2) >= 2).sum() >= 3, "no view sees two boards: nothing links them"
    assert np.all(views.any(axis=(1, 2))), "a camera sees no board"


def test_rig_and_boards_are_calibrated_to_the_noise_floor():
    truth = scene()
    data, result = solved()
    cal = result.calibration
    # RMS per point of a least-squares fit at the noise floor: E[rms^2] = 2 sigma^2 (1 - F/2K);
    # its relative spread is ~1/sqrt(2K) (chi-square), 5 of them allowed.
    K, F = cal.num_observations, cal.bundle.num_free_parameters
    expected = SIGMA_PX * math.sqrt(2 * (1 - F / (2 * K)))
    assert abs(cal.rms_px - expected) < 5 * expected / math.sqrt(2 * K)
    # every estimate within 5 of its own standard deviations of the truth (36 components:
    # a 5-sigma miss by chance is ~2e-5): wrong derivatives would break the optimum or the
    # covariance
    for c, camera in enumerate(cal.rig.cameras[1:], start=1):
        error = tangent_error(*camera.cam_from_rig, truth.cam_from_rig.R[c],
                              truth.cam_from_rig.t[c])
        assert np.all(np.abs(error) < 5 * cal.cam_from_rig_std[c]), (c, error)
    for b in (1, 2):
        error = tangent_error(result.object_from_board.R[b], result.object_from_board.t[b],
                              truth.object_from_board.R[b], truth.object_from_board.t[b])
        assert np.all(np.abs(error) < 5 * result.object_from_board_std[b]), (b, error)
    assert np.all(np.isnan(result.object_from_board_std[0]))      # board 0: the object frame


def test_the_solution_is_a_minimum_of_the_true_cost_over_the_boards_and_motion():
    """A Gauss-Newton step on the boards' poses and on three positions' (those whose views
    see boards 1 or 2: the composed pose of bundle_boards.h), from central differences of
    the residuals computed in Python (bundle_checks.predict_pixels), must be a tiny fraction
    of their std at the solver's optimum (its stopping rule: relative cost change 1e-10):
    the native Jacobians led Ceres to the true minimum."""
    truth = scene()
    data, result = solved()
    cal = result.calibration
    obs = data.as_bundle_observations()
    inlier = ~cal.bundle.outliers
    motion = cal.bundle.rig_from_target
    base = BundleProblem(list(data.models), cal.bundle.intrinsics, cal.bundle.cam_from_rig,
                         motion, data.target_points, obs,
                         object_from_board=result.object_from_board, point_board=truth.point_board)
    on_boards = np.unique(obs.position[truth.point_board[obs.point] > 0])[:3]
    blocks = [("board", 1), ("board", 2)] + [("position", j) for j in on_boards]

    def residuals(delta):            # delta (6 per block): left rotation vector, translation
        boards = [a.copy() for a in result.object_from_board]
        positions = [a.copy() for a in motion]
        for k, (kind, i) in enumerate(blocks):
            R, t = boards if kind == "board" else positions
            R[i] = poses.matrix_from_rotvec(delta[6 * k:6 * k + 3]) @ R[i]
            t[i] = t[i] + delta[6 * k + 3:6 * k + 6]
        checked = check_problem(dataclasses.replace(base, object_from_board=tuple(boards),
                                                    rig_from_target=tuple(positions)),
                                BundleOptions())
        return (predict_pixels(checked) - obs.pixels)[inlier].ravel()

    step, n = 1e-6, 6 * len(blocks)
    J = np.column_stack([(residuals(step * e) - residuals(-step * e)) / (2 * step)
                         for e in np.eye(n)])
    gauss_newton = np.linalg.lstsq(J, -residuals(np.zeros(n)), rcond=None)[0]
    std = np.concatenate([result.object_from_board_std[i] if kind == "board"
                          else cal.bundle.rig_from_target_std[i] for kind, i in blocks])
    assert np.all(np.abs(gauss_newton) < 0.01 * std), gauss_newton / std


def test_without_the_middle_board_the_cameras_that_cannot_be_linked_are_named():
    truth = scene()
    data = truth.observations(sigma_px=SIGMA_PX, seed=11)
    pixels = data.pixels.copy()
    pixels[:, :, truth.point_board == 1] = np.nan
    with pytest.raises(InputError, match="disconnected") as info:
        calibrate_multi_board(dataclasses.replace(data, pixels=pixels), truth.point_board,
                              BOARD_NAMES)
    message = str(info.value)
    assert "camera(s) 'cam1', 'cam2', 'cam3' and board(s) 'right' cannot be linked" in message
    assert "board(s) 'middle' are seen in no view" in message


def test_bad_options_and_layouts_are_refused():
    truth = scene()
    data = truth.observations(sigma_px=SIGMA_PX, seed=11)
    with pytest.raises(InputError, match="ONE"):
        calibrate_multi_board(data, truth.point_board, BOARD_NAMES, RigOptions(method="ONE"))
    with pytest.raises(InputError, match="point_board"):
        calibrate_multi_board(data, truth.point_board[:-1], BOARD_NAMES)
    with pytest.raises(InputError, match=r"in \[0, 2\)"):
        calibrate_multi_board(data, truth.point_board, BOARD_NAMES[:2])


def test_the_bundle_refuses_bad_boards():
    truth = scene()
    data = truth.observations(sigma_px=SIGMA_PX, seed=11)
    obs = data.as_bundle_observations()
    problem = BundleProblem(["pinhole"] * 4, [truth.params] * 4, truth.cam_from_rig,
                            truth.rig_from_object, truth.board_points, obs,
                            object_from_board=truth.object_from_board,
                            point_board=truth.point_board)
    turned = (truth.object_from_board.R[[1, 1, 2]], truth.object_from_board.t[[1, 1, 2]])
    for bad, match in ((dict(object_from_board=turned), "board 0's pose must be the identity"),
                       (dict(point_board=truth.point_board[:5]), "point_board"),
                       (dict(point_board=None), "needs point_board"),
                       (dict(object_from_board=None), "needs object_from_board"),
                       (dict(target_warp_basis=np.zeros((len(truth.board_points), 3, 2))),
                        "cannot also be warped")):
        with pytest.raises(InputError, match=match):
            bundle_adjust(dataclasses.replace(problem, **bad))


SPEC = """kind: multi
boards:
  - spec: {kind: ecocheck, squares_x: 9, squares_y: 7, square_size: 0.03, marker_id: 0, num_markers: 2}
    name: front
  - spec: back.yaml
"""


def test_a_multi_board_spec_numbers_every_board_apart(tmp_path):
    (tmp_path / "back.yaml").write_text("kind: ecocheck\nsquares_x: 9\nsquares_y: 7\n"
                                        "square_size: 0.03\nmarker_id: 1\nnum_markers: 2\n")
    (tmp_path / "multi.yaml").write_text(SPEC)
    spec = load_spec(tmp_path / "multi.yaml")
    assert spec.board_names == ("front", "board1")
    n = len(spec.boards[0].spec.point_ids())
    assert spec.point_ids().tolist() == list(range(2 * n))
    assert spec.board_of_points().tolist() == [0] * n + [1] * n
    with pytest.raises(InputError, match="no fixed layout"):
        spec.surfaces()


@pytest.mark.parametrize("entries, match", [
    ("  - spec: charuco_7x5\n  - spec: charuco_7x5\n    first_id: 3\n", "overlap: give first_id"),
    ("  - spec: charuco_7x5\n", "at least 2 boards"),
    ("  - spec: charuco_7x5\n  - spec: charuco_7x5\n    colour: red\n", "unknown field"),
    ("  - spec: charuco_7x5\n  - spec: nothing_like_it\n", r"boards\[1\]\.spec"),
    ("  - spec: charuco_7x5\n  - spec: charuco_7x5\n    first_id: -1\n", "first_id"),
    ("  - spec: charuco_7x5\n  - spec: {kind: diskgrid, rows: 3, cols: 3, spacing: 0.02,"
     " radius: 0.005}\n", "corner targets"),
])
def test_bad_multi_board_specs_name_the_file_and_the_board(tmp_path, entries, match):
    path = tmp_path / "multi.yaml"
    path.write_text("kind: multi\nboards:\n" + entries)
    with pytest.raises(InputError, match=match) as info:
        load_spec(path)
    assert str(path) in str(info.value)


def test_rigcal_rig_with_a_multi_target_writes_the_boards_poses(tmp_path, capsys):
    import json

    from rigcal.app import cli
    from rigcal.rig.synthetic_boards import ring_scene, write_ring_detections
    write_ring_detections(tmp_path / "scene")
    cameras = [str(tmp_path / "scene" / f"cam{c}") for c in range(4)]
    code = cli.main(["rig", "--detections", *cameras, "--target",
                     str(tmp_path / "scene" / "three_charuco.yaml"), "--models", "pinhole",
                     "-o", str(tmp_path / "out")])
    assert code == 0, capsys.readouterr().err
    boards = json.loads((tmp_path / "out" / "boards.json").read_text())
    truth = ring_scene(0)
    for b, entry in enumerate(boards["object_from_board"]):
        assert entry["name"] == ("left", "middle", "right")[b]
        if b == 0:
            assert entry["std"] is None
            continue
        # 5 of its std from the truth (one seed; the table in bench.multi_board has 5)
        error = tangent_error(np.array(entry["R"]), np.array(entry["t"]),
                              truth.object_from_board.R[b], truth.object_from_board.t[b])
        assert np.all(np.abs(error) < 5 * np.array(entry["std"])), (b, error)


def _two_boards_image(spec, boards=(0, 2)):
    """(400, 1100) uint8: boards of `spec` drawn side by side, fronto-parallel, 1 px per mm
    (their own albedo: exact squares and markers)."""
    ys, xs = np.mgrid[0:400, 0:1100].astype(float)
    image = np.ones(xs.shape)
    for b, x0 in zip(boards, (20, 560)):
        board = spec.boards[b].spec
        inside = (xs >= x0) & (xs < x0 + 500) & (ys >= 20) & (ys < 370)
        xy = np.stack([(xs - x0) * 1e-3, (ys - 20) * 1e-3], axis=-1)
        image = np.where(inside, board.board_albedo(xy), image)
    return (255 * image).astype(np.uint8)


def test_the_multi_board_detector_finds_each_board_in_its_id_range():
    from rigcal.rig.synthetic_boards import three_charuco
    from rigcal.targets.multi_detect import detect_multi_board
    spec = three_charuco()
    found = detect_multi_board(_two_boards_image(spec), spec)
    board = spec.board_of_points()[np.searchsorted(spec.point_ids(), found.ids)]
    # each board's 9 x 6 inner corners, those on the image of the other board's absent
    assert set(board) == {0, 2} and np.sum(board == 0) >= 50 and np.sum(board == 2) >= 50
    assert found.problem == ""                  # the middle board out of view is no problem
    # the corners where they are: board k's corner (c, r) at x0 + 50 (c + 1) mm, 20 + 50 (r + 1)
    local = spec.points()[np.searchsorted(spec.point_ids(), found.ids)][:, :2] * 1e3
    expected = local + np.where(board[:, None] == 0, [20, 20], [560, 20])
    # pixel (0, 0) is the centre of the top-left pixel: a corner at x mm lies at x - 0.5 px.
    # The drawing is point-sampled (edges quantized to 1 px), so a corner is within ~1 px;
    # a corner given another's id would be 50 px (a square) away.
    assert np.max(np.abs(found.pixels - (expected - 0.5))) < 2.0


def test_boards_a_detector_cannot_tell_apart_are_refused(tmp_path):
    from rigcal.targets.multi_detect import detect_multi_board
    path = tmp_path / "same.yaml"
    path.write_text("kind: multi\nboards:\n  - spec: charuco_7x5\n  - spec: charuco_7x5\n"
                    "    name: twin\n")
    spec = load_spec(path)
    with pytest.raises(InputError, match="'board0' and 'twin' are the same board"):
        detect_multi_board(np.zeros((10, 10), np.uint8), spec)


@pytest.mark.parametrize("command", ["crossval", "calibrate"])
def test_commands_that_cannot_estimate_the_boards_poses_refuse_a_multi_target(
        tmp_path, capsys, command):
    from rigcal.app import cli
    from rigcal.rig.synthetic_boards import write_ring_detections
    write_ring_detections(tmp_path / "scene")
    target = str(tmp_path / "scene" / "three_charuco.yaml")
    cameras = [str(tmp_path / "scene" / f"cam{c}") for c in range(4)]
    args = (["crossval", "--detections", *cameras, "-o"] if command == "crossval"
            else ["calibrate", cameras[0], "--out"]) + [str(tmp_path / "out"), "--target", target]
    assert cli.main(args) == 2
    assert "several boards is calibrated by `rigcal rig`" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_a_board_that_claims_another_boards_corners_is_dropped():
    """A marker of one dictionary misread as another's (seen on renders) makes a board claim
    the corners of the board that is there: the board with fewer points loses its claim."""
    from rigcal.rig.synthetic_boards import three_charuco
    from rigcal.targets.multi_detect import _drop_claims_on_other_boards
    spec = three_charuco()
    corners = np.column_stack([np.arange(20.0) * 25, np.full(20, 100.0)])
    ids = [np.arange(20), np.arange(5) + 54, np.arange(3) + 108]
    pixels = [corners, corners[:5] + 0.3, np.array([[900.0, 50], [925, 50], [950, 50]])]
    notes: list[str] = []
    _drop_claims_on_other_boards(spec, ids, pixels, notes)
    assert [len(i) for i in ids] == [20, 0, 3]          # the right board elsewhere is kept
    assert notes == ["middle: 5 of its 5 points are corners of board 'left' (its markers "
                     "misread): dropped"]


def test_corners_given_another_boards_ids_are_left_out_before_the_solve(monkeypatch):
    """A view's corners of board 0 also reported under board 1's ids (markers misread: the
    true board 1 is thousands of px away) are left out by INITIAL's prediction, with a
    warning; kept, they carry SLM's first solve away."""
    import rigcal.rig.multi_board as multi_board
    truth = scene()
    data = truth.observations(sigma_px=SIGMA_PX, seed=11)
    views = truth.board_views()
    c, j = next(zip(*np.nonzero((views[..., 0] >= 14) & (views[..., 1] == 0))))
    on_0 = np.flatnonzero((truth.point_board == 0) & data.seen[c, j])[:14]
    on_1 = np.flatnonzero(truth.point_board == 1)[:14]
    pixels = data.pixels.copy()
    pixels[c, j, on_1] = pixels[c, j, on_0]
    wrong = dataclasses.replace(data, pixels=pixels)
    result = calibrate_multi_board(wrong, truth.point_board, BOARD_NAMES)
    assert any("14 observation(s) left out before the solve" in w
               for w in result.calibration.warnings)
    assert result.calibration.rms_px < 1.1 * solved()[1].calibration.rms_px
    monkeypatch.setattr(multi_board, "MIN_GROSS_PX", np.inf)     # the filter off
    with pytest.raises(InputError):
        calibrate_multi_board(wrong, truth.point_board, BOARD_NAMES)


def test_rigcal_target_show_lists_the_boards_and_their_id_ranges(tmp_path, capsys):
    from rigcal.app import cli
    (tmp_path / "multi.yaml").write_text("kind: multi\nboards:\n  - spec: charuco_7x5\n"
                                         "  - spec: ecocheck_9x7\n    first_id: 1000\n")
    assert cli.main(["target", "show", str(tmp_path / "multi.yaml")]) == 0
    out = capsys.readouterr().out
    assert "board board0: charuco, point ids 0..23" in out
    assert "board board1: ecocheck, point ids 1000..1047" in out
