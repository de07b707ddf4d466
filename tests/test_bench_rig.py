"""Smoke tests of the rig benchmark's machinery (bench/rig.py) on tiny cases.

No timing is asserted: only that the scene holds its truth, that the three tools
run and are scored by the same code, that rigcal and mrcal reach the same least-
squares optimum, and that the report and the subprocess plumbing work.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from bench import rig as bench_rig
from rigcal.calib import poses
from rigcal.calib.models import project
from rigcal.errors import InputError

NO_TIME = bench_rig.Seconds(0.0, 0.0)
TINY = dict(cameras=2, positions=4, seed=3)  # 4 calibration + 3 held-out positions


@pytest.fixture(scope="module")
def scene() -> bench_rig.RigScene:
    return bench_rig.make_scene(**TINY)


@pytest.fixture(scope="module")
def results() -> dict[str, bench_rig.CaseResult]:
    return {tool: bench_rig.run_case(tool, repeats=1, **TINY) for tool in bench_rig.SOLVERS}


def test_scene_shapes_and_split(scene):
    C, M, H = TINY["cameras"], TINY["positions"], bench_rig.held_out_count(TINY["positions"])
    assert scene.pixels.shape == (C, M + H, bench_rig.ROWS * bench_rig.COLS, 2)
    assert list(scene.calibration) == list(range(M))
    assert list(scene.held_out) == list(range(M, M + H))
    np.testing.assert_allclose(scene.R_cam_from_rig[0], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(scene.t_cam_from_rig[0], 0.0, atol=1e-12)


def test_scene_pixels_are_truth_plus_the_stated_noise(scene):
    """Observed - exact projection of the truth has the stated std per coordinate."""
    in_rig = poses.transform(scene.R_rig_from_target[:, None], scene.t_rig_from_target[:, None],
                             scene.target_points[None])
    errors = []
    for c in range(scene.num_cameras):
        in_cam = poses.transform(scene.R_cam_from_rig[c], scene.t_cam_from_rig[c], in_rig)
        errors.append(scene.pixels[c] - project(in_cam, bench_rig.MODEL, scene.intrinsics[c]))
    errors = np.concatenate(errors).reshape(-1, 2)
    errors = errors[np.isfinite(errors[:, 0])]
    # ~4000 samples: the sample std is within 5 % of the truth with > 99.9 % probability.
    NOISE_STD_RELATIVE_TOLERANCE = 0.05
    assert abs(errors.std() / bench_rig.NOISE_PX - 1) < NOISE_STD_RELATIVE_TOLERANCE


def test_scene_is_reproducible(scene):
    again = bench_rig.make_scene(**TINY)
    np.testing.assert_array_equal(again.pixels, scene.pixels)


def test_every_tool_runs_and_is_accurate(results):
    # 4 positions of a 0.3 px-noise scene: errors of a correct calibration are a few px
    # at the imager's unobserved corners, a few mrad, a few mm; held-out δ is dominated
    # by the held-out points' own triangulation noise (~3 mm at 1 m, 0.12 m baseline).
    WORST_INTRINSICS_PX, ROTATION_MRAD, TRANSLATION_MM, HELD_OUT_MM = 30.0, 20.0, 10.0, 8.0
    for tool, r in results.items():
        assert r.skipped == "", tool
        assert r.intrinsics_px < WORST_INTRINSICS_PX, tool
        assert r.rotation_mrad < ROTATION_MRAD, tool
        assert r.translation_mm < TRANSLATION_MM, tool
        assert 0 < r.held_out_mm < HELD_OUT_MM, tool
        # RMS per point of a good fit: ~ sqrt(2) * noise, a little less (fitted dofs).
        assert 0.8 * math.sqrt(2) * bench_rig.NOISE_PX < r.rms_px < 1.1 * math.sqrt(2) * \
            bench_rig.NOISE_PX, tool
        assert r.pipeline_s >= r.solve_s > 0 and r.pipeline_cpu_s >= r.solve_cpu_s > 0, tool


def test_rigcal_and_mrcal_reach_the_same_optimum(results):
    """Same least-squares problem (plain LS, same data): the same minimum, so the same
    RMS (mrcal's recomputed per point over the observed corners) and accuracy."""
    ours, theirs = results["rigcal"], results["mrcal"]
    RELATIVE = 1e-4  # both solvers stop at their own tolerances near the same minimum
    assert theirs.rms_px == pytest.approx(ours.rms_px, rel=RELATIVE)
    assert theirs.held_out_mm == pytest.approx(ours.held_out_mm, rel=1e-3)
    assert theirs.intrinsics_px == pytest.approx(ours.intrinsics_px, rel=1e-2)


def _true_solution(scene) -> bench_rig.Solution:
    return bench_rig.Solution(scene.intrinsics, scene.R_cam_from_rig, scene.t_cam_from_rig,
                              float("nan"), NO_TIME, NO_TIME)


def test_the_truth_scores_zero_except_the_held_out_noise(scene):
    """The true calibration: no intrinsics or extrinsics error; its δ is the held-out
    triangulation noise alone, which every calibration's δ includes."""
    errors = bench_rig.accuracy(scene, _true_solution(scene))
    assert errors.intrinsics_px < 1e-6  # unproject/project round trip, px
    assert errors.rotation_mrad < 1e-9 and errors.translation_mm < 1e-9
    # Depth noise at 0.6-1.3 m: z^2 / (f b) * 0.3 px ~ 1-5 mm; lateral ~0.3 mm.
    assert 0.5 < errors.held_out_mm < 6.0


def test_held_out_uses_most_held_out_points(scene):
    distances = bench_rig.held_out_distances(scene, _true_solution(scene))
    seen_by_both = np.isfinite(scene.pixels[:, scene.held_out, :, 0]).all(axis=0).sum()
    assert distances.size >= 0.95 * seen_by_both  # a few may fail the parallax check


def test_a_wrong_baseline_shows_in_every_error(scene):
    wrong = _true_solution(scene)
    wrong = bench_rig.Solution(wrong.intrinsics, wrong.R_cam_from_rig,
                               wrong.t_cam_from_rig * 1.05, float("nan"), NO_TIME, NO_TIME)
    truth, errors = (bench_rig.accuracy(scene, s) for s in (_true_solution(scene), wrong))
    assert errors.translation_mm == pytest.approx(0.05 * 1e3 * np.linalg.norm(
        scene.t_cam_from_rig[1]), rel=1e-9)
    assert errors.held_out_mm > truth.held_out_mm  # a 5 % scale error on ~0.4 m boards


def test_growth_exponent_recovers_a_power_law():
    sizes = np.array([10, 50, 200, 1000])
    assert bench_rig.growth_exponent(sizes, 0.01 * sizes ** 1.3) == pytest.approx(1.3)
    assert math.isnan(bench_rig.growth_exponent([10, 10], [1.0, 2.0]))
    assert math.isnan(bench_rig.growth_exponent([10, 50], [1.0, float("nan")]))


def test_joint_growth_exponents_recover_a_power_law_in_m_and_c():
    cameras, positions = np.array([2, 2, 4, 4, 8]), np.array([10, 200, 10, 200, 1000])
    seconds = 1e-3 * positions ** 0.9 * cameras ** 1.4
    a, b = bench_rig.joint_growth_exponents(cameras, positions, seconds)
    assert (a, b) == (pytest.approx(0.9), pytest.approx(1.4))
    assert all(math.isnan(v) for v in bench_rig.joint_growth_exponents([2, 2], [10, 50],
                                                                       [1.0, 2.0]))


def _fake(tool, C, M, seconds, delta, skipped=""):
    return bench_rig.CaseResult(tool, C, M, 100, seconds, 2 * seconds, 3 * seconds,
                                6 * seconds, 10.0, 0.42, 1.0, 0.1, 0.05, delta, skipped)


def test_report_ratios_growth_and_skips():
    results = [_fake("rigcal", 2, 10, 1.0, 3.0), _fake("mrcal", 2, 10, 4.0, 3.3),
               bench_rig.skipped_case("opencv", cameras=2, positions=10, reason="skipped: M"),
               _fake("rigcal", 2, 40, 4.0, 3.0), _fake("mrcal", 2, 40, 8.0, 3.0)]
    text = bench_rig.report(results)
    assert ("| 2 | 10 | 100 | mrcal | 4.000 | 8.000 | 4.00 | 4.00 | 12.000 | 24.000 | 4.00 | "
            "4.00 | 10 |  |") in text
    assert "| 2 | 10 | mrcal | 0.420 | 1.000 | 0.100 | 0.050 | 3.3000 | 1.10 |" in text
    assert "skipped: M" in text
    assert "| C=2 | M | 10, 40 | 1.00 | 1.00 | 1.00 | 1.00 |" in text  # 4x the time for 4x M


BAD_INPUTS = [
    (dict(tool="rigcal", cameras=1, positions=10), InputError, "cameras"),
    (dict(tool="rigcal", cameras=2, positions=2), InputError, "positions"),
    (dict(tool="rigcal", cameras=2.5, positions=10), InputError, "cameras"),
    (dict(tool="colmap", cameras=2, positions=10), InputError, "tool"),
    (dict(tool="rigcal", cameras=2, positions=10, repeats=0), InputError, "repeats"),
]


@pytest.mark.parametrize("arguments, error, named", BAD_INPUTS)
def test_bad_inputs(arguments, error, named):
    with pytest.raises(error, match=named):
        bench_rig.run_case(**arguments)


def test_isolated_run_round_trips_and_reports_failures():
    isolated = bench_rig.run_case_isolated("rigcal", repeats=1, **TINY)
    in_process = bench_rig.run_case("rigcal", repeats=1, **TINY)
    assert isolated.skipped == ""
    # Same scene and solver; Ceres' threaded sums differ in the last bits (~1e-9).
    assert isolated.held_out_mm == pytest.approx(in_process.held_out_mm, rel=1e-6)
    failed = bench_rig.run_case_isolated("rigcal", cameras=1, positions=4, repeats=1)
    assert failed.skipped.startswith("failed:") and "cameras" in failed.skipped
    assert math.isnan(failed.pipeline_s)
