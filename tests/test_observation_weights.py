"""Per-observation weights (issue #22): mrcal's corner levels read from corners.vnl, carried
by RigObservations through every subset and relabelling, and used by the single-camera
solve, where down-weighting the noisier corners brings the estimate closer to the truth."""
from __future__ import annotations

import numpy as np
import pytest

from rigcal import calib
from rigcal.calib import poses
from rigcal.calib.corners import board_points, level_weight, read_mrcal_corners
from rigcal.calib.mrcal_model import board_lattice, optimization_inputs
from rigcal.calib.single import SingleOptions, calibrate_single
from rigcal.errors import FileFormatError, InputError
from rigcal.rig import sources
from rigcal.rig.observations import RigObservations
from rigcal.rig.orientation import board_symmetry, with_turns

WIDTH_N, HEIGHT_N, SPACING = 4, 3, 0.05   # 12 corners a board: rows stay readable


# ---------------------------------------------------------------------- the reader --

def _board_rows(name: str, levels) -> list[str]:
    """One image's WIDTH_N * HEIGHT_N rows 'name x y level', corner k at (100 + k, 200 + k)."""
    return [f"{name} {100 + k} {200 + k} {level}" for k, level in enumerate(levels)]


def test_levels_become_mrcals_weights_squared_and_dash_is_missing(tmp_path):
    # mrcal: weight 1/2^int(level) on the residual; '-' or < 0 missing.  rigcal's weight is
    # on the squared error: 1/4^int(level).  Level 1.5 -> int 1, as mrcal's 1 << int(w).
    levels = ["0", "1", "2", "-", "-1", "1.5", "3", "0", "0", "0", "0", "0"]
    path = tmp_path / "corners.vnl"
    path.write_text("\n".join(["# filename x y level", *_board_rows("a.png", levels),
                               *_board_rows("b.png", ["0"] * 12)]) + "\n")
    corners = read_mrcal_corners(path, globs=["*"], width_n=WIDTH_N, height_n=HEIGHT_N)
    weights = corners.weights[0, 0]
    expected = [1, 1 / 4, 1 / 16, np.nan, np.nan, 1 / 4, 1 / 64, 1, 1, 1, 1, 1]
    np.testing.assert_array_equal(weights, expected)
    np.testing.assert_array_equal(np.isnan(weights), np.isnan(corners.pixels[0, 0, :, 0]))
    np.testing.assert_array_equal(corners.weights[0, 1], np.ones(12))
    assert level_weight(2) == (0.5 ** 2) ** 2


def test_a_file_without_levels_weighs_every_corner_one(tmp_path):
    path = tmp_path / "corners.vnl"
    path.write_text("\n".join(f"{n}.png {100 + k} {200 + k}" for n in "ab"
                              for k in range(12)) + "\n")
    corners = read_mrcal_corners(path, globs=["*"], width_n=WIDTH_N, height_n=HEIGHT_N)
    np.testing.assert_array_equal(corners.weights, np.ones((1, 2, 12)))


@pytest.mark.parametrize("level, message", [("abc", "level is not a number"),
                                            ("nan", "not finite"),
                                            ("1000", "not a decimation level")])
def test_a_bad_level_names_its_line(tmp_path, level, message):
    rows = _board_rows("a.png", ["0"] * 12)
    rows[4] = f"a.png 104 204 {level}"
    path = tmp_path / "corners.vnl"
    path.write_text("# filename x y level\n" + "\n".join(rows) + "\n")
    with pytest.raises(FileFormatError, match=message) as info:
        read_mrcal_corners(path, globs=["*"], width_n=WIDTH_N, height_n=HEIGHT_N)
    assert info.value.line == 6     # the header, then the fifth corner


def test_the_rig_reader_carries_the_weights(tmp_path):
    levels = ["0", "1"] * 6
    path = tmp_path / "corners.vnl"
    path.write_text("\n".join([*_board_rows("a1.png", levels), *_board_rows("a2.png", levels),
                               *_board_rows("b1.png", ["2"] * 12),
                               *_board_rows("b2.png", ["0"] * 12)]) + "\n")
    data = sources.from_mrcal_corners(path, globs=["a*", "b*"], spacing=SPACING,
                                      width_n=WIDTH_N, height_n=HEIGHT_N,
                                      image_size=(640, 480), models=["pinhole"])
    np.testing.assert_array_equal(data.weights[0, 0], [1, 0.25] * 6)
    np.testing.assert_array_equal(data.weights[1, 0], np.full(12, 1 / 16))
    assert data.weighted


# ------------------------------------------------------------- RigObservations --

def _observations(rng, weights="random") -> RigObservations:
    """2 cameras, 3 positions of a 4x3 board; camera 1 misses position 2's first corner."""
    points = board_points(spacing=SPACING, width_n=WIDTH_N, height_n=HEIGHT_N)
    pixels = rng.uniform(50, 400, (2, 3, len(points), 2))
    pixels[1, 2, 0] = np.nan
    w = rng.uniform(0.1, 1.0, pixels.shape[:3]) if isinstance(weights, str) else weights
    return RigObservations(points, pixels, ("pinhole",) * 2, ((640, 480),) * 2,
                           ("cam0", "cam1"), ("p0", "p1", "p2"), weights=w)


def test_weights_follow_the_views_through_subset_and_bundle(rng):
    data = _observations(rng)
    assert np.isnan(data.weights[1, 2, 0])           # unseen: its weight is not kept
    part = data.subset([2, 0])
    np.testing.assert_array_equal(part.weights, data.weights[:, [2, 0]])
    observations = part.as_bundle_observations()
    assert len(observations.camera) == 2 * 2 * 12 - 1
    original = np.array([2, 0])[observations.position]    # part's position -> data's
    np.testing.assert_array_equal(observations.pixels, data.pixels[
        observations.camera, original, observations.point])
    np.testing.assert_array_equal(observations.weights, data.weights[
        observations.camera, original, observations.point])
    assert _observations(rng, weights=None).as_bundle_observations().weights is None


def test_a_turned_view_turns_its_weights_with_its_pixels(rng):
    data = _observations(rng)
    symmetry = board_symmetry(data.target_points)
    assert symmetry.order == 2                          # a 4x3 board: a half turn
    turns = np.zeros((2, 3), int)
    turns[0, 1] = 1
    turned = with_turns(data, turns)
    moved = symmetry.permutation(1)
    np.testing.assert_array_equal(turned.weights[0, 1, moved], data.weights[0, 1])
    np.testing.assert_array_equal(turned.pixels[0, 1, moved], data.pixels[0, 1])
    np.testing.assert_array_equal(turned.weights[1], data.weights[1])


@pytest.mark.parametrize("change, message", [
    (lambda w: w[:, :2], r"shape \(2, 3, 12\)"),
    (lambda w: np.where(np.arange(12) == 5, 0.0, w), "camera 0, position 0, point 5"),
    (lambda w: np.where(np.arange(12) == 3, np.inf, w), "point 3"),
])
def test_bad_weights_are_refused_naming_the_argument(rng, change, message):
    good = rng.uniform(0.1, 1.0, (2, 3, 12))
    with pytest.raises(InputError, match=message) as info:
        _observations(rng, weights=change(good))
    assert info.value.source == "weights"


# -------------------------------------------------------- the weighted estimate --

MODEL = "opencv5"
TRUTH = np.array([900.0, 905.0, 330.0, 245.0, -0.25, 0.08, 1e-3, -5e-4, 0.0])
IMAGE = (640, 480)
SIGMA_PX = 0.2          # a level-0 corner's noise per coordinate
NOISY_LEVEL = 2         # mrcal's weight 1/4 on the residual: sigma x4, variance x16
NOISY_FRACTION = 0.3
SEEDS = 6


def _scene(truth_rng):
    """(points (P, 3), exact pixels (V, P, 2)) of a 9x6 board at 12 poses over the
    imager (the board's centre anywhere in its middle 60 %)."""
    points = board_points(spacing=0.03, width_n=9, height_n=6)
    views = []
    for _ in range(12):
        R = poses.matrix_from_rotvec(truth_rng.normal(scale=0.35, size=3))
        centre = np.array([*truth_rng.uniform(-0.3, 0.3, 2) * [0.35, 0.27], 0.5])
        t = centre - R @ points.mean(axis=0)
        views.append(calib.project(poses.transform(R, t, points), MODEL, TRUTH))
    return points, np.array(views)


def test_down_weighting_the_noisy_corners_brings_the_estimate_closer_to_the_truth():
    # 30 % of the corners at level 2 have 4x the noise (mrcal's rule: weight 1/2^level on
    # the residual).  Weighting by 1/sigma^2 is the best linear unbiased estimate, whose
    # covariance C_w the weighted solve reports (unit-weight variance ~ SIGMA_PX^2).  The
    # estimation error e = params - truth measured by e^T C_w^-1 e is chi^2 with N = 9
    # degrees of freedom for the weighted fit; the unweighted fit's error covariance is
    # ~ (0.7 + 0.3 * 16) * (0.7 + 0.3 / 16) ~ 4x larger, so its sum is ~4x.  Summed over
    # SEEDS draws the weighted sum is chi^2(54): mean 54, sd 10; it must be below half
    # the unweighted (expected a quarter): a failure needs ~5 sd.  Truth and noise are
    # seeded apart.
    points, exact = _scene(np.random.default_rng(1))
    chi2 = {"weighted": 0.0, "unweighted": 0.0}
    for seed in range(SEEDS):
        noise_rng = np.random.default_rng(100 + seed)
        noisy = noise_rng.random(exact.shape[:2]) < NOISY_FRACTION
        weights = np.where(noisy, level_weight(NOISY_LEVEL), 1.0)
        sigma = SIGMA_PX / np.sqrt(weights)
        pixels = exact + noise_rng.normal(size=exact.shape) * sigma[..., None]
        weighted = calibrate_single(points, pixels, model=MODEL, image_size=IMAGE,
                                    weights=weights)
        unweighted = calibrate_single(points, pixels, model=MODEL, image_size=IMAGE,
                                      options=SingleOptions(compute_covariance=False))
        for kind, fit in (("weighted", weighted), ("unweighted", unweighted)):
            error = fit.params - TRUTH
            chi2[kind] += float(error @ np.linalg.solve(weighted.covariance, error))
    assert chi2["weighted"] < 0.5 * chi2["unweighted"], chi2
    assert chi2["weighted"] < 54 + 5 * 10, chi2      # and the weighted fit is as good as said


def test_the_weighted_rms_and_the_unit_weight_variance_are_the_solved_problems(rng):
    # Exactly: with noise of sigma/sqrt(w) the unit-weight residual variance is ~sigma^2,
    # while the plain RMS sees the noisy corners' larger errors.
    points, exact = _scene(np.random.default_rng(2))
    noisy = rng.random(exact.shape[:2]) < NOISY_FRACTION
    weights = np.where(noisy, level_weight(NOISY_LEVEL), 1.0)
    pixels = exact + rng.normal(size=exact.shape) * (SIGMA_PX / np.sqrt(weights))[..., None]
    fit = calibrate_single(points, pixels, model=MODEL, image_size=IMAGE, weights=weights,
                           options=SingleOptions(compute_covariance=False))
    squared = np.sum(fit.residuals_px ** 2, axis=-1)
    np.testing.assert_allclose(fit.weighted_rms_px,
                               np.sqrt(np.sum(weights * squared) / weights.sum()), rtol=1e-12)
    np.testing.assert_allclose(fit.rms_px, np.sqrt(squared.mean()), rtol=1e-12)
    # per point |r|^2 ~ 2 sigma^2 (two coordinates) for the unit-weight problem; 540 points
    # estimate it within ~6 % (1 / sqrt(270) per the chi^2 spread, 3 sigma: 18 %) less the
    # 9 + 60 fitted parameters' share of 1080 measurements (6 %)
    assert fit.weighted_rms_px == pytest.approx(np.sqrt(2) * SIGMA_PX, rel=0.25)
    assert fit.rms_px > 1.5 * fit.weighted_rms_px    # the 30 % at 4x noise dominate it


def test_single_weights_are_checked_against_the_pixels():
    points, exact = _scene(np.random.default_rng(3))
    with pytest.raises(InputError, match=r"\(12, 54\)") as info:
        calibrate_single(points, exact, model=MODEL, image_size=IMAGE,
                         weights=np.ones((12, 5)))
    assert info.value.source == "weights"
    bad = np.ones(exact.shape[:2])
    bad[3, 7] = -1.0
    with pytest.raises(InputError, match="view 3, point 7"):
        calibrate_single(points, exact, model=MODEL, image_size=IMAGE, weights=bad)


def test_mrcals_optimization_inputs_carry_mrcals_weights():
    # mrcal weights the residual: the square root of rigcal's weight on the squared error.
    points = board_points(spacing=SPACING, width_n=WIDTH_N, height_n=HEIGHT_N)
    pixels = np.tile(np.linspace(10, 300, 24).reshape(12, 2), (1, 1, 1, 1))
    weights = np.full((1, 1, 12), 1.0)
    weights[0, 0, 3] = level_weight(2)
    inputs = optimization_inputs(
        lattice=board_lattice(points), pixels=pixels, outliers=np.zeros((1, 1, 12), bool),
        models=["pinhole"], intrinsics=[np.array([500.0, 500, 320, 240])],
        image_sizes=[(640, 480)], cam_from_rig=[poses.Pose(np.eye(3), np.zeros(3))],
        rig_from_target=poses.Pose(np.eye(3)[None], np.array([[0, 0, 1.0]])),
        target_warp=None, weights=weights)
    board = inputs["observations_board"][0].reshape(-1, 3)
    assert sorted(board[:, 2]) == [0.25] + [1.0] * 11


def _mrcal_cost(mrcal, inputs: dict) -> float:
    x = mrcal.optimizer_callback(**inputs, no_jacobian=True)[1]
    return float(x @ x)


def test_rigcal_calibrate_solves_mrcals_weighted_problem(tmp_path, capsys):
    # `rigcal calibrate` on a corners.vnl with levels: its .cameramodel states the problem
    # with mrcal's weights (1/2^level on the residual), and mrcal.optimize from rigcal's
    # solution finds nothing to gain (the same weighted optimum, to the solvers' stopping
    # rules: function tolerances ~1e-10 of the cost); with every weight set to 1 it does
    # (the unweighted optimum is elsewhere), so the test sees the weights.
    mrcal = pytest.importorskip("mrcal")
    points, exact = _scene(np.random.default_rng(1))
    noise_rng = np.random.default_rng(5)
    level = np.where(noise_rng.random(exact.shape[:2]) < NOISY_FRACTION, NOISY_LEVEL, 0)
    sigma = SIGMA_PX / np.sqrt(np.where(level > 0, level_weight(NOISY_LEVEL), 1.0))
    pixels = exact + noise_rng.normal(size=exact.shape) * sigma[..., None]
    (tmp_path / "corners.vnl").write_text("\n".join(
        ["# filename x y level"] + [f"view{v:02d}.png {x!r} {y!r} {level[v, i]}"
                                    for v in range(len(pixels))
                                    for i, (x, y) in enumerate(pixels[v])]) + "\n")
    from rigcal.app.cli import main
    assert main(["calibrate", "--corners", str(tmp_path / "corners.vnl"), "--object-spacing",
                 "0.03", "--object-width-n", "9", "--object-height-n", "6", "--imagersize",
                 "640", "480", "--model", MODEL, "--no-outlier-rejection",
                 "--out", str(tmp_path)]) == 0
    assert "(unweighted; weighted by the corners' levels" in capsys.readouterr().out
    inputs = mrcal.cameramodel(str(tmp_path / "camera-0.cameramodel")).optimization_inputs()
    board = inputs["observations_board"][..., 2]
    assert set(np.unique(board[board > 0])) == {0.25, 1.0}   # 1/2^2 and 1/2^0
    start = _mrcal_cost(mrcal, inputs)
    mrcal.optimize(**inputs)
    assert _mrcal_cost(mrcal, inputs) > start * (1 - 1e-8)
    board[board > 0] = 1.0
    start = _mrcal_cost(mrcal, inputs)
    mrcal.optimize(**inputs)
    assert _mrcal_cost(mrcal, inputs) < start * (1 - 1e-3)    # 5.5 % lower here


def test_outliers_are_judged_on_the_weighted_error():
    # 30 % of the corners at level 2 (4x the noise) and 6 gross errors of 25 px, half of
    # them on level-2 corners.  On the weighted error sqrt(w / max w) |r| every good corner
    # has spread SIGMA_PX, and the automatic threshold (5 sigma) rejects a good one with
    # probability exp(-25 / 2) = 4e-6 (chi^2, 2 dof): none of these 648; a gross error of
    # 25 px is >= 25 / 4 / (5 * SIGMA_PX) = 6x beyond it even at level 2.  On the
    # unweighted error the threshold is 5x the mixture's spread (sqrt(0.7 + 0.3 * 16) =
    # 2.3 SIGMA_PX), 2.9 sigma of a level-2 corner: exp(-2.9^2 / 2) = 1.4 % of the ~190
    # rejected, ~3 good corners (3 with this seed), which the last assertion catches.
    points, exact = _scene(np.random.default_rng(1))
    noise_rng = np.random.default_rng(7)
    noisy = noise_rng.random(exact.shape[:2]) < NOISY_FRACTION
    weights = np.where(noisy, level_weight(NOISY_LEVEL), 1.0)
    pixels = exact + noise_rng.normal(size=exact.shape) * (SIGMA_PX / np.sqrt(weights))[..., None]
    gross = np.zeros(exact.shape[:2], bool)
    for view, level in zip(range(6), (0, 2) * 3):   # one gross error in each of 6 views
        point = int(np.flatnonzero(noisy[view] == (level > 0))[0])
        gross[view, point] = True
        pixels[view, point] += 25.0
    fit = calibrate_single(points, pixels, model=MODEL, image_size=IMAGE, weights=weights,
                           options=SingleOptions(compute_covariance=False,
                                                 reject_outliers=True))
    assert fit.outlier_threshold.weighted
    seen = np.isfinite(pixels[..., 0])
    assert np.all(fit.outliers[gross])
    assert not np.any(fit.outliers[seen & ~gross]), np.argwhere(fit.outliers & ~gross)


def test_uniform_weights_reject_as_no_weights():
    # A common factor on every weight changes neither the solution nor the test (the
    # weighted error is relative to the largest weight): the same outliers, the same fit.
    points, exact = _scene(np.random.default_rng(1))
    pixels = exact + np.random.default_rng(8).normal(0, SIGMA_PX, exact.shape)
    pixels[2, 10] += 25.0
    options = SingleOptions(compute_covariance=False, reject_outliers=True)
    plain = calibrate_single(points, pixels, model=MODEL, image_size=IMAGE, options=options)
    uniform = calibrate_single(points, pixels, model=MODEL, image_size=IMAGE, options=options,
                               weights=np.full(exact.shape[:2], 4.0))
    assert plain.outliers[2, 10] and not uniform.outlier_threshold.weighted
    np.testing.assert_array_equal(uniform.outliers, plain.outliers)
    # the same problem scaled by 4: the same minimum to the solver's relative tolerances
    np.testing.assert_allclose(uniform.params, plain.params, rtol=1e-6)
