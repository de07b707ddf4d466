"""Capture guidance (rig.capture_guidance, calib.uncertainty.with_added_view): a view added
to first order is exactly the augmented problem's information; the candidates are where
they say; following the guidance reaches a target uncertainty with fewer views than the
preset's random poses, and the re-solved calibration does reach it."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from bench import capture_guidance as bench_guidance
from rigcal.calib import poses
from rigcal.calib.bundle import Observations
from rigcal.calib.models import project
from rigcal.calib.models import unproject
from rigcal.calib.uncertainty import (covariance_from_information, projection_uncertainty,
                                      state_information, with_added_view)
from rigcal.errors import InputError
from rigcal.rig import synthetic
from rigcal.rig.calibrate import RigOptions, calibrate_rig
from rigcal.rig.capture_guidance import (GuidanceOptions, add_view, candidate_views,
                                         capture_guidance, observed_by, observed_fields_deg,
                                         rank_views, reduced, rig_state_information, score,
                                         score_grid, uncertainty_over)
from rigcal.rig.crossval import median_range
from rigcal.rig.uncertainty import rig_problem

SEED = 0
#: A smaller grid than the default (2 distances, 3 x 3 regions, 5 tilts), a coarser score
#: grid: the same algorithm, fast enough for the suite.
QUICK = GuidanceOptions(distances=(0.6, 1.0), step_px=192)


@pytest.fixture(scope="module")
def session():
    """The personnaz preset's first START views (bench.capture_guidance), SLM-calibrated."""
    scene = synthetic.preset_scene(bench_guidance.PRESET, seed=SEED,
                                   num_positions=bench_guidance.START + 30)
    R, t = scene.R_rig_from_target, scene.t_rig_from_target
    data = bench_guidance.observations(scene, R[:bench_guidance.START],
                                       t[:bench_guidance.START], seed=SEED)
    result = calibrate_rig(data, RigOptions())
    return scene, data, result, rig_state_information(data, result)


def test_added_view_is_the_augmented_problems_information(session):
    # The first order adds J_v^T J_v and a pose block: the same matrix state_information
    # builds for the problem with that view's observations appended at the same state
    # (both sum the same products: round-off, 1e-9 relative).
    scene, data, result, information = session
    problem, options = rig_problem(data, result, RigOptions())
    view = candidate_views(result.rig, scene.spec, median_range(data, result), QUICK)[0]
    added = with_added_view(information, view.rig_from_target, view.observed_camera,
                            view.observed_point)
    o, k = problem.observations, view.observed_camera.size
    position = result.rig_from_target.R.shape[0]
    augmented = dataclasses.replace(
        problem, rig_from_target=poses.Pose(
            np.concatenate([problem.rig_from_target.R, view.rig_from_target.R[None]]),
            np.concatenate([problem.rig_from_target.t, view.rig_from_target.t[None]])),
        observations=Observations(
            np.concatenate([o.camera, view.observed_camera]),
            np.concatenate([o.position, np.full(k, position)]),
            np.concatenate([o.point, view.observed_point]),
            np.concatenate([o.pixels, np.zeros((k, 2))]),
            None if o.weights is None else np.concatenate([o.weights, np.ones(k)])))
    bundle = result.bundle
    solved = dataclasses.replace(
        bundle, rig_from_target=augmented.rig_from_target,
        outliers=np.concatenate([bundle.outliers, np.zeros(k, bool)]))
    expected = state_information(augmented, solved, options,
                                 observed_pixel_uncertainty=information.sigma_px)
    scale = np.abs(expected.observed).max()
    np.testing.assert_allclose(added.observed, expected.observed, atol=1e-9 * scale)
    np.testing.assert_array_equal(added.rig_from_target_columns,
                                  expected.rig_from_target_columns)
    assert added.solution.frames.tolist() == expected.solution.frames.tolist()


@pytest.mark.parametrize("method", ["SLM", "LM"])
def test_reduced_state_gives_the_full_projection_uncertainty(session, method):
    # calib.reduced_uncertainty eliminates the motion exactly (Schur complement, the
    # frames' mean as one 6-vector): the worst-direction std it gives, before and after a
    # view is added, is projection_uncertainty's through the full covariance to round-off
    # (1e-7 relative: two inversions of a matrix of condition ~1e8).
    scene, data, result, information = session
    if method == "LM":
        result = calibrate_rig(data, RigOptions(method="LM"))
        information = rig_state_information(data, result, RigOptions(method="LM"))
    distance = median_range(data, result)
    views = candidate_views(result.rig, scene.spec, distance, QUICK)
    full = with_added_view(information, views[7].rig_from_target, views[7].observed_camera,
                           views[7].observed_point)
    small = add_view(information, views[7])
    grid = score_grid(information, result.rig, (distance, math.inf), QUICK.step_px)
    for state, reduced_state in ((information, reduced(information)), (full, small)):
        covariance = covariance_from_information(state)
        ours = uncertainty_over(reduced_state, grid)
        for c in range(2):
            rays = unproject(grid.pixels[c], result.rig.cameras[c].model,
                             result.rig.cameras[c].params)
            rays /= np.linalg.norm(rays, axis=1, keepdims=True)
            for k, r in enumerate(grid.ranges):
                expected = projection_uncertainty(rays if math.isinf(r) else r * rays,
                                                  covariance, c, at_infinity=math.isinf(r),
                                                  what="worstdirection-stdev")
                np.testing.assert_allclose(ours[c][k], expected, rtol=1e-7)


def test_candidates_are_where_they_say(session):
    # Each candidate's board centre projects into its region of its camera, at its
    # distance; "left nearer" puts the board's left half nearer than its right.
    scene, data, result, _ = session
    views = candidate_views(result.rig, scene.spec, median_range(data, result), QUICK)
    assert {v.camera for v in views} == {0, 1}
    centroid = scene.spec.points().mean(axis=0)
    points = scene.spec.points()
    for v in views:
        camera = result.rig.cameras[v.camera]
        R = camera.cam_from_rig.R @ v.rig_from_target.R
        t = camera.cam_from_rig.R @ v.rig_from_target.t + camera.cam_from_rig.t
        centre = R @ centroid + t
        assert np.linalg.norm(centre) == pytest.approx(v.distance_m, rel=1e-9)
        q = project(centre, camera.model, camera.params)
        cell = (np.array(camera.image_size) / QUICK.regions)
        assert (int((q[1] + 0.5) // cell[1]), int((q[0] + 0.5) // cell[0])) == v.region
        if v.tilt == "left nearer":
            in_cam = points @ R.T + t
            left = in_cam[:, 0] < centre[0]
            assert in_cam[left, 2].mean() < in_cam[~left, 2].mean()


def test_following_the_guidance_takes_fewer_views_than_random_poses(session):
    # The claim of item 4, on the synthetic session: views added until the predicted
    # worst-case uncertainty is a quarter of today's.  bench.capture_guidance measures
    # guided / random 0.15-0.19 over 5 seeds (this seed: 3 guided views, 16 random);
    # the bound is the target, 30 % fewer.  Taking the worst-ranked pose each
    # time instead must not reach the target in as many views (the ranking matters).
    scene, data, result, information = session
    distance = median_range(data, result)
    grid = score_grid(information, result.rig, (distance, math.inf), QUICK.step_px)
    target = bench_guidance.TARGET_FRACTION * score(information, grid)
    views = candidate_views(result.rig, scene.spec, distance, QUICK)
    guided, chosen = bench_guidance.guided_views(information, views, grid, target)
    assert guided[-1] <= target

    R, t = scene.R_rig_from_target, scene.t_rig_from_target
    random_views = []
    for j in range(bench_guidance.START, R.shape[0]):
        camera, point = observed_by(result.rig, scene.spec, poses.Pose(R[j], t[j]))
        random_views.append(dataclasses.replace(views[0], rig_from_target=poses.Pose(R[j], t[j]),
                                                observed_camera=camera, observed_point=point))
    random = bench_guidance.sequence_scores(information, random_views, grid, target)
    needed_random = bench_guidance.views_to_reach(random, target)
    assert len(guided) <= 0.7 * needed_random, (len(guided), needed_random)

    worst_first = information
    for _ in guided:
        worst_first = add_view(worst_first, rank_views(worst_first, views, grid)[-1].view)
    assert score(worst_first, grid) > target

    # Re-solved: the guided views rendered by the truth plus fresh noise, calibrated again
    # from scratch.  Its own uncertainty differs from the first-order prediction by the
    # new sigma estimate (~2500 residuals: ~1.5 % std) and the moved linearization point
    # (the bench measures the re-solved U at 0.87-0.99 of U*): 10 % above U* fails.
    R_all = np.concatenate([R[:bench_guidance.START], [v.rig_from_target.R for v in chosen]])
    t_all = np.concatenate([t[:bench_guidance.START], [v.rig_from_target.t for v in chosen]])
    data_all = bench_guidance.observations(scene, R_all, t_all, seed=SEED + 1000)
    result_all = calibrate_rig(data_all, RigOptions())
    information_all = rig_state_information(data_all, result_all)
    grid_all = score_grid(information_all, result_all.rig,
                          (median_range(data_all, result_all), math.inf), QUICK.step_px)
    resolved = score(information_all, grid_all)
    assert resolved <= 1.1 * target, (resolved, target)


def test_guidance_reports_where_it_is_worst(session):
    scene, data, result, information = session
    distance = median_range(data, result)
    guidance = capture_guidance(information, result.rig, scene.spec,
                                ranges=(distance, math.inf), median_distance_m=distance,
                                options=QUICK)
    assert len(guidance.worst_regions) == 2 * 2            # cameras x ranges
    assert max(w.std_px for w in guidance.worst_regions) == pytest.approx(guidance.current_px)
    scores = [r.score_px for r in guidance.ranked]
    assert scores == sorted(scores) and scores[0] < guidance.current_px


def test_a_view_of_one_row_is_left_out_of_the_ranking(session):
    # Seven points on one row of the board (collinear) leave the view's roll about that
    # row undetermined under SLM: such a candidate cannot be scored and is dropped.
    scene, data, result, information = session
    distance = median_range(data, result)
    views = candidate_views(result.rig, scene.spec, distance, QUICK)[:2]
    row = np.flatnonzero(np.isclose(scene.spec.points()[:, 1], 0.04)
                         & np.isclose(scene.spec.points()[:, 2], 0.0))
    assert row.size == 7
    one_row = dataclasses.replace(views[0], observed_camera=np.zeros(row.size, int),
                                  observed_point=row)
    grid = score_grid(information, result.rig, (distance,), QUICK.step_px)
    ranked = rank_views(information, [one_row, views[1]], grid)
    assert [r.view for r in ranked] == [views[1]]


@pytest.mark.parametrize("make, source", [
    (lambda: GuidanceOptions(metric="median"), "metric"),
    (lambda: GuidanceOptions(regions=0), "regions"),
    (lambda: GuidanceOptions(distances=(1.0, -2.0)), "distances"),
    (lambda: GuidanceOptions(tilt_deg=85.0), "tilt_deg"),
])
def test_bad_options_are_named(make, source):
    with pytest.raises(InputError) as info:
        make()
    assert info.value.source == source


def test_bad_inputs_are_named(session):
    scene, data, result, information = session
    view = candidate_views(result.rig, scene.spec, median_range(data, result), QUICK)[0]
    with pytest.raises(InputError) as info:
        with_added_view(information, view.rig_from_target, [0, 1], [0])
    assert info.value.source == "camera"
    with pytest.raises(InputError) as info:
        with_added_view(information, poses.Pose(np.eye(3)[None], np.zeros((1, 3))), [0], [0])
    assert info.value.source == "rig_from_target"
    with pytest.raises(InputError) as info:
        score_grid(information, result.rig, (), 64)
    assert info.value.source == "ranges"
    with pytest.raises(InputError) as info:
        candidate_views(result.rig, scene.spec, math.nan)
    assert info.value.source == "median_distance_m"


def test_report_section_tables_the_guidance(session):
    from rigcal.app.report import guidance_section
    scene, data, result, _ = session
    tables, lines, omitted = guidance_section(data, result, scene.spec, "m")
    assert lines[0].startswith("Capture guidance: the view that would reduce")
    assert not omitted and [t.title for t in tables] == [
        "Capture guidance: where the uncertainty is worst",
        "Capture guidance: the next view, best first"]
    assert len(tables[0].rows) == 2 * 2 and len(tables[1].rows) == 5
    tables, lines, omitted = guidance_section(data, result, None, "m")
    assert not tables and not lines and "spec" in omitted[0][1]


def test_session_status_prints_the_guidance(tmp_path, capsys):
    # A 4-position synthetic session: status before SLM says to run it; after, the worst
    # regions and 5 ranked poses, best first.
    from rigcal.app import cli
    folder = tmp_path / "g"
    assert cli.main(["render", "--preset", "personnaz", "--positions", "4", "--no-images",
                     "-o", str(folder)]) == 0
    assert cli.main(["session", "status", str(folder)]) == 0
    assert "capture guidance: after the SLM stage" in capsys.readouterr().out
    assert cli.main(["session", "run", str(folder), "--until", "SLM", "--no-progress"]) == 0
    capsys.readouterr()
    assert cli.main(["session", "status", str(folder)]) == 0
    out = capsys.readouterr().out.splitlines()
    start = out.index("  next view, best first (predicted worst once added, first order):")
    ranked = out[start + 1:start + 6]
    scores = [float(line.split(": ")[-1].split(" px")[0]) for line in ranked]
    now = float(next(line for line in out if line.startswith("capture guidance"))
                .split("now ")[1].split(" px")[0])
    assert scores == sorted(scores) and scores[0] < now
    assert cli.main(["session", "status", str(folder), "--no-guidance"]) == 0
    assert "capture guidance" not in capsys.readouterr().out


def test_a_fisheye_is_guided_within_the_field_its_views_covered():
    # fisheye_stereo: 190-degree lenses whose image circle lies inside the frame.  The
    # frame's corners see nothing; the guidance keeps to the cone of rays the views
    # covered (at most the lens's 190 degrees, +1 for the calibration's error of an angle).
    scene = synthetic.preset_scene("fisheye_stereo", seed=0, num_positions=6)
    data = bench_guidance.observations(scene, scene.R_rig_from_target,
                                       scene.t_rig_from_target, seed=0)
    result = calibrate_rig(data, RigOptions())
    fields = observed_fields_deg(data, result.rig)
    assert all(f is not None and 150 < f <= 191 for f in fields), fields
    information = rig_state_information(data, result)
    distance = median_range(data, result)
    whole = score_grid(information, result.rig, (distance,), QUICK.step_px)
    within = score_grid(information, result.rig, (distance,), QUICK.step_px, fields_deg=fields)
    views = candidate_views(result.rig, scene.spec, distance, QUICK, fields_deg=fields)
    assert views
    for c, camera in enumerate(result.rig.cameras):
        assert within.pixels[c].shape[0] < whole.pixels[c].shape[0]   # the corners go
        rays = unproject(within.pixels[c], camera.model, camera.params)
        angles = np.degrees(np.arctan2(np.linalg.norm(rays[:, :2], axis=1), rays[:, 2]))
        assert angles.max() <= fields[c] / 2 + 1e-9
    for v in views:
        camera = result.rig.cameras[v.camera]
        centre = camera.cam_from_rig.R @ (v.rig_from_target.R @ scene.spec.points().mean(axis=0)
                                          + v.rig_from_target.t) + camera.cam_from_rig.t
        angle = np.degrees(np.arctan2(np.linalg.norm(centre[:2]), centre[2]))
        assert angle <= fields[v.camera] / 2 + 1e-6
