"""The held-out evaluation protocol (Personnaz & Sturm §4.2) on synthetic truth."""
from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from partial_rigs import partial_trinocular
from rigcal.app.cli import main
from rigcal.calib import poses
from rigcal.calib.camera import Camera, CameraRig
from rigcal.errors import InputError
from rigcal.rig import synthetic
from rigcal.rig.evaluate import (EVALUATION_FORMAT, EvaluationOptions, delta_sigma, evaluate,
                                 held_out_accuracy, split_observations, split_positions,
                                 triangulate_in_rig)
from rigcal.rig.evaluation_output import evaluation_document, markdown_tables
from rigcal.rig.calibrate import initial
from rigcal.rig.observations import from_arrays
from rigcal.targets.specs.loader import resolve_spec

SIGMA_PX = 0.25          # per coordinate; SLM then reprojects to ~0.3 px like the paper's
NOISE_SEED = 11


def truth_rig(scene) -> CameraRig:
    return CameraRig(tuple(Camera(c.name, c.model, c.params, c.image_size,
                                  poses.Pose(c.R_cam_from_rig, c.t_cam_from_rig))
                           for c in scene.cameras))


def observations(scene, *, sigma_px, exact_positions=()):
    """Noisy visible pixels; positions in `exact_positions` keep their exact pixels."""
    pixels = synthetic.noisy_pixels(scene, sigma_px=sigma_px, seed=NOISE_SEED)
    pixels[:, list(exact_positions)] = scene.pixels[:, list(exact_positions)]
    pixels = np.where(scene.visible[..., None], pixels, np.nan)
    return from_arrays(scene.spec.points(), pixels, models=[c.model for c in scene.cameras],
                       image_sizes=[c.image_size for c in scene.cameras])


@pytest.fixture(scope="module")
def scene():
    return synthetic.preset_scene("personnaz", seed=3, num_positions=7)


# ------------------------------------------------------------- eqs. 19, 20 --

def test_delta_sigma_are_eq_19_and_the_std_of_the_mean_of_eq_20():
    # d = 1, 2, 3, 4: δ = 2.5; σ² = (2.25 + .25 + .25 + 2.25) / (4 · 3) = 5/12 (not /3).
    delta, sigma = delta_sigma([1.0, 2.0, 3.0, 4.0])
    assert delta == pytest.approx(2.5, abs=1e-15)
    assert sigma == pytest.approx(np.sqrt(5 / 12), abs=1e-15)
    assert np.isnan(delta_sigma([1.0])[1]) and np.isnan(delta_sigma([])[0])


def test_sigma_shrinks_like_one_over_root_s_for_iid_distances(rng):
    # For i.i.d. distances σ of eq. 20 estimates std(d)/√s: 4× the points, ½ the σ.
    d = np.abs(rng.normal(size=40000))
    _, sigma_all = delta_sigma(d)
    _, sigma_quarter = delta_sigma(d[:10000])
    assert sigma_all == pytest.approx(d.std() / np.sqrt(d.size), rel=1e-3)
    assert sigma_quarter / sigma_all == pytest.approx(2.0, rel=0.05)  # 5 %: sampling noise


# ------------------------------------------------------------------- split --

def test_split_is_seeded_disjoint_and_complete():
    a = split_positions(12, seed=4)
    assert a == split_positions(12, seed=4)
    assert a != split_positions(12, seed=5)
    assert sorted(a.calibration + a.held_out) == list(range(12))
    assert len(a.held_out) == round(0.4 * 12)


def test_split_honours_explicit_held_out_positions():
    split = split_positions(8, held_out=[5, 3, 4], seed=1)
    assert split.held_out == (3, 4, 5)
    assert sorted(split.calibration) == [0, 1, 2, 6, 7]


@pytest.mark.parametrize("kwargs, argument", [
    ({"num_positions": 1}, "num_positions"),
    ({"num_positions": 5, "held_out": [5]}, "held_out"),
    ({"num_positions": 5, "held_out": [-1]}, "held_out"),
    ({"num_positions": 3, "held_out": [0, 1, 2]}, "held_out"),
    ({"num_positions": 5, "held_out": []}, "held_out"),
    ({"num_positions": 5, "held_out_fraction": 0.0}, "held_out_fraction"),
    ({"num_positions": 5, "held_out_fraction": 1.0}, "held_out_fraction"),
])
def test_bad_splits(kwargs, argument):
    with pytest.raises(InputError) as info:
        split_positions(**kwargs)
    assert info.value.source == argument


# --------------------------------------------------------- reconstruction --

def test_truth_rig_on_exact_pixels_reconstructs_the_target_exactly(scene):
    data = observations(scene, sigma_px=0.0)
    accuracy = held_out_accuracy(truth_rig(scene), data, range(7))
    assert accuracy.delta_m < 1e-9          # m: exact pixels, exact rig: rounding only
    assert accuracy.reprojection_ave_px < 1e-6
    assert accuracy.num_points == int((data.seen.sum(axis=0) >= 2).sum())


def test_a_wrong_baseline_shows_as_held_out_error(scene):
    # A 1 % longer baseline scales depth by ~1 %: at 2.5 m the target's depth extent
    # (~0.2 m) is stretched by ~2 mm; registration without scale cannot hide it.
    data = observations(scene, sigma_px=0.0)
    rig = truth_rig(scene)
    cam1 = rig.cameras[1]
    stretched = dataclasses.replace(cam1, cam_from_rig=poses.Pose(cam1.cam_from_rig.R,
                                                                  1.01 * cam1.cam_from_rig.t))
    wrong = CameraRig((rig.cameras[0], stretched))
    assert held_out_accuracy(wrong, data, range(7)).delta_m > 2e-4  # m, >> 1e-9 above


def test_three_camera_rig_triangulates_with_the_n_view_method():
    pair = synthetic.personnaz_cameras(np.random.default_rng(2))[0]
    # a third viewpoint: the second camera with its centre moved 0.3 m along its y axis
    third = dataclasses.replace(pair[1], name="cam2",
                                t_cam_from_rig=pair[1].t_cam_from_rig + [0, 0.3, 0])
    scene = synthetic.make_scene(resolve_spec("camcal_planes_7x6"), pair + (third,),
                                 num_positions=1, min_visible_cameras=3,
                                 placement=synthetic.PlacementOptions(distance=(2.4, 2.6),
                                                                      lateral=0.05,
                                                                      aim=(0.2, 0, 1)))
    pixels = np.where(scene.visible[..., None], scene.pixels, np.nan)[:, 0]
    points = triangulate_in_rig(truth_rig(scene), pixels)
    truth = poses.transform(scene.R_rig_from_target[0], scene.t_rig_from_target[0],
                            scene.spec.points())
    seen = (scene.visible[:, 0].sum(axis=0) >= 2)
    assert seen.sum() > 20
    assert np.nanmax(np.linalg.norm(points[seen] - truth[seen], axis=1)) < 1e-7  # m, exact data
    assert np.all(np.isnan(points[~seen]))


def test_triangulate_in_rig_rejects_a_wrong_shape(scene):
    with pytest.raises(InputError) as info:
        triangulate_in_rig(truth_rig(scene), np.zeros((3, 5, 2)))
    assert info.value.source == "pixels"


# ---------------------------------------------------------------- the sweep --

@pytest.fixture(scope="module")
def calibration_limited(scene):
    """Noisy calibration positions, exact held-out pixels: δ then measures the
    calibration's own error, not the held-out noise."""
    split = split_positions(7, held_out=[4, 5, 6], seed=0)
    data = observations(scene, sigma_px=SIGMA_PX, exact_positions=split.held_out)
    return data, split, evaluate(data, split, EvaluationOptions(max_positions=4))


def test_sweep_has_one_row_for_one_and_k_rows_for_the_others(calibration_limited):
    _, split, evaluation = calibration_limited
    assert evaluation.ks == (1, 2, 3, 4)
    assert [r.method for r in evaluation.rows].count("ONE") == 1
    for method in ("INITIAL", "LM", "SLM"):
        rows = [r for r in evaluation.rows if r.method == method]
        assert [r.positions for r in rows] == [split.calibration[:k] for k in (1, 2, 3, 4)]
    assert all(r.ok for r in evaluation.rows)


def test_more_positions_and_slm_beat_one(calibration_limited):
    # The paper's claim, on its own protocol: SLM from 4 positions is more accurate
    # on unseen positions than ONE (a single position).
    _, _, evaluation = calibration_limited
    one, slm = evaluation.row("ONE", 1), evaluation.row("SLM", 4)
    assert slm.accuracy.delta_m < one.accuracy.delta_m
    # and its reprojection error is at the noise level: E|r| = σ √(π/2) = 0.31 px,
    # a little less on the data it was fitted to (20 % margin for the fit's dofs).
    assert 0.8 * SIGMA_PX * np.sqrt(np.pi / 2) < slm.reprojection_ave_px \
        < 1.1 * SIGMA_PX * np.sqrt(np.pi / 2)


def test_document_is_versioned_strict_json_with_mm_tables(calibration_limited):
    data, _, evaluation = calibration_limited
    document = evaluation_document(evaluation, source="test")
    text = json.dumps(document, allow_nan=False)
    assert json.loads(text)["format"] == EVALUATION_FORMAT and document["version"] == 1
    slm4 = next(r for r in document["rows"] if r["method"] == "SLM" and r["num_positions"] == 4)
    tables = markdown_tables(evaluation)
    assert f"{slm4['delta_m'] * 1e3:.3f}" in tables
    assert f"{slm4['reprojection_ave_px']:.3f}" in tables


def planar_pair(num_positions=5):
    scene = synthetic.make_scene(resolve_spec("chessboard_9x6"),
                                 synthetic.personnaz_cameras(np.random.default_rng(0))[0],
                                 num_positions=num_positions, min_visible_cameras=2,
                                 placement=synthetic.PlacementOptions(distance=(2.0, 2.5),
                                                                      lateral=0.1,
                                                                      tilt_deg=(10, 35),
                                                                      aim=(0.2, 0, 1)))
    return observations(scene, sigma_px=0.1)


def test_a_method_that_cannot_calibrate_is_recorded_not_raised():
    data = planar_pair(9)
    split = split_positions(9, held_out=[8], seed=0)
    evaluation = evaluate(data, split, EvaluationOptions(max_positions=6,
                                                         methods=("ONE", "INITIAL")))
    assert not evaluation.row("ONE", 1).ok and "planar" in evaluation.row("ONE", 1).error
    # Zhang needs 3 views of a plane: k = 1, 2 are not run, each with its own reason
    assert evaluation.ks == (3, 4, 5, 6)
    assert any(evaluation.row("INITIAL", k).ok for k in evaluation.ks)
    assert [k for k, _ in evaluation.not_run] == [1, 2]
    assert all(f"at {k} position(s)" in reason for k, reason in evaluation.not_run)
    assert json.dumps(evaluation_document(evaluation), allow_nan=False)
    tables = markdown_tables(evaluation)
    assert "- k = 1: not run" in tables and "- k = 2: not run" in tables and "- ONE: " in tables
    assert "| ONE |" not in tables  # a method that never calibrated has no row of dashes


def test_nothing_to_evaluate_is_an_input_error_naming_each_k():
    data = planar_pair(5)
    with pytest.raises(InputError) as info:   # K = 2 < the 3 views a plane needs
        evaluate(data, split_positions(5, held_out=[4], seed=0),
                 EvaluationOptions(max_positions=2, methods=("ONE", "SLM")))
    assert info.value.source == "observations"
    assert "nothing could be evaluated" in info.value.message
    for line in ("k = 1: not run", "k = 2: not run", "ONE: "):
        assert line in info.value.message


# ------------------------------------------------------- partial visibility --

@pytest.fixture(scope="module")
def partial():
    data = partial_trinocular()
    split = split_observations(data, seed=0)
    return data, split, evaluate(data, split, EvaluationOptions(max_positions=8,
                                                                methods=("INITIAL", "SLM")))


def test_partial_visibility_held_out_positions_are_registrable_and_spared(partial):
    data, split, _ = partial
    assert data.usable_views[2].sum() < data.num_positions / 2      # the scene is partial
    seen_by_two = (data.seen.sum(axis=0) >= 2).sum(axis=1)
    assert all(seen_by_two[j] >= 6 for j in split.held_out)
    # every camera keeps the 3 views of the plane it needs among the calibration positions
    assert np.all(data.usable_views[:, list(split.calibration)].sum(axis=1) >= 3)


def test_partial_visibility_ks_start_where_the_rig_can_be_calibrated(partial):
    data, split, evaluation = partial
    first = evaluation.ks[0]
    assert first > 3 and evaluation.row("SLM", first).ok and evaluation.row("INITIAL", first).ok
    assert [k for k, _ in evaluation.not_run] == list(range(1, first))
    for k, reason in evaluation.not_run:   # each reason is INITIAL's own at that k
        with pytest.raises(InputError) as info:
            initial(data.subset(split.calibration[:k]))
        assert info.value.message == reason
    assert evaluation.counts.startswith(f"k = {first}..8: from k = {first}, the first count")


def test_split_observations_leaves_out_positions_no_camera_sees(scene):
    data = observations(scene, sigma_px=0.1)
    assert split_observations(data, seed=3) == split_positions(7, seed=3)  # all seen
    pixels = np.array(data.pixels)
    pixels[:, 2] = np.nan
    blind = dataclasses.replace(data, pixels=pixels)
    split = split_observations(blind, seed=3)
    assert 2 not in split.calibration + split.held_out
    assert sorted(split.calibration + split.held_out) == [0, 1, 3, 4, 5, 6]


def test_tables_are_in_squares_for_a_board_of_unknown_size(calibration_limited):
    data, split, _ = calibration_limited
    evaluation = evaluate(data, split, EvaluationOptions(max_positions=2, methods=("SLM",)),
                          length_unit="square")
    tables = markdown_tables(evaluation)
    assert "held-out positions, squares" in tables and "mm" not in tables
    slm = evaluation.row("SLM", 2)
    assert f"{slm.accuracy.delta_m:.4f}" in tables    # a length of 1 shown as 1, not 1000
    assert evaluation_document(evaluation)["units"]["delta_m"] == "square"


@pytest.mark.parametrize("options, argument", [
    (EvaluationOptions(methods=("FOO",)), "methods"),
    (EvaluationOptions(methods=()), "methods"),
    (EvaluationOptions(max_positions=0), "max_positions"),
    (EvaluationOptions(max_positions=2.5), "max_positions"),
])
def test_bad_options(calibration_limited, options, argument):
    data, split, _ = calibration_limited
    with pytest.raises(InputError) as info:
        evaluate(data, split, options)
    assert info.value.source == argument


def test_split_beyond_the_observations_is_refused(calibration_limited):
    data, _, _ = calibration_limited
    with pytest.raises(InputError) as info:
        evaluate(data, split_positions(9, held_out=[8], seed=0))
    assert info.value.source == "split"


# --------------------------------------------------------------- command --

def rigcal(*args, **kwargs):
    return subprocess.run([sys.executable, "-m", "rigcal", *map(str, args)],
                          capture_output=True, text=True, **kwargs)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    folder = tmp_path_factory.mktemp("evaluate") / "session"
    run = rigcal("render", "--preset", "personnaz", "--positions", "5", "--no-images",
                 "--pixel-noise", SIGMA_PX, "-o", folder)
    assert run.returncode == 0, run.stderr
    return folder


def test_evaluate_command_writes_json_and_markdown(session, tmp_path):
    out = tmp_path / "evaluation.json"
    run = rigcal("evaluate", session, "--held-out", "3,4", "--max-positions", "2",
                 "--methods", "ONE,SLM", "-o", out)
    assert run.returncode == 0, run.stderr
    document = json.loads(out.read_text())
    assert document["split"]["held_out"] == ["pos003", "pos004"]
    assert {r["method"] for r in document["rows"]} == {"ONE", "SLM"}
    assert "Reprojection error" in out.with_suffix(".md").read_text()


@pytest.mark.parametrize("args, named", [
    (("--held-out", "a,b"), "--held-out"),
    (("--methods", "ONE,FOO"), "--methods"),
    (("--held-out", "0,1,2,3,4"), "held_out"),
    (("--detections", "x"), "not both"),
])
def test_evaluate_command_bad_arguments_exit_2(session, capsys, args, named):
    assert main(["evaluate", str(session), *args]) == 2
    assert named in capsys.readouterr().err


def test_evaluate_command_without_input_exits_2(capsys):
    assert main(["evaluate", "--max-positions", "1"]) == 2
    assert "SESSION" in capsys.readouterr().err
