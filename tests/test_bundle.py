"""Bundle adjuster (calib/bundle.py, calib/native/bundle.cc) on synthetic truth."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rigcal.calib import _bundle, model_info, models, project, unproject
from bench.bundle import IMAGE_SIZE, make_synthetic_rig
from rigcal.calib.bundle import (BundleOptions, BundleProblem, Observations, bundle_adjust)
from rigcal.calib.poses import matrix_from_pose, rotvec_from_matrix
from rigcal.errors import InputError

# Exact data: the solution is limited only by Ceres' stopping tolerances and
# round-off; these bounds are ~100x above what is reached (measured 1e-7 px,
# 1e-10 m / rad), and far below any error a wrong model or pose would leave.
EXACT_PROJECTION_PX = 1e-5      # max projection difference over the imager
EXACT_POSE_M = 1e-8             # translation error, metres
EXACT_POSE_RAD = 1e-8           # rotation error, radians
EXACT_RMS_PX = 1e-6             # final reprojection RMS
# Exactly-held blocks only go through R -> quaternion -> R (a few ulp).
HELD_FIXED = 1e-14

SLM = BundleOptions()
LM = BundleOptions(vary_motion=False)


def imager_grid(step_px: float = 40.0) -> np.ndarray:
    """(G, 2) pixels covering the imager."""
    width, height = IMAGE_SIZE
    u, v = np.meshgrid(np.arange(0, width, step_px), np.arange(0, height, step_px))
    return np.stack([u.ravel(), v.ravel()], -1)


def projection_difference_px(model: str, estimate, truth, pixels=None) -> float:
    """Max over `pixels` (G, 2) (default: the whole imager) of
    |project_estimate(ray) - pixel| for the true rays."""
    pixels = imager_grid() if pixels is None else pixels
    rays = unproject(pixels, model, truth)
    return float(np.nanmax(np.linalg.norm(project(rays, model, estimate) - pixels, axis=1)))


def rotation_errors_rad(R_estimate, R_truth) -> np.ndarray:
    """(n, 3) left-perturbation rotation vectors w with R_est = Exp(w) R_true."""
    return rotvec_from_matrix(R_estimate @ np.swapaxes(R_truth, -1, -2))


def assert_recovers_truth(result, rig):
    assert result.converged, result.report
    assert result.rms_px < EXACT_RMS_PX
    for c, model in enumerate(rig.problem.models):
        assert projection_difference_px(model, result.intrinsics[c],
                                        rig.intrinsics[c]) < EXACT_PROJECTION_PX
    for estimate, truth in ((result.cam_from_rig, rig.cam_from_rig),
                            (result.rig_from_target, rig.rig_from_target)):
        assert np.abs(estimate.t - truth.t).max() < EXACT_POSE_M
        assert np.abs(rotation_errors_rad(estimate.R, truth.R)).max() < EXACT_POSE_RAD


# ----------------------------------------------------------- exact data --

@pytest.mark.parametrize("model", ["opencv5", "personnaz"])
def test_single_camera_recovers_truth(model):
    rig = make_synthetic_rig(models=[model], num_positions=12, seed=11)
    result = bundle_adjust(rig.problem, SLM)
    assert_recovers_truth(result, rig)
    assert result.linear_solver == "DENSE_SCHUR"  # positions eliminated first
    assert not result.outliers.any()


@pytest.mark.parametrize("models", [["opencv5", "opencv5"],
                                    ["opencv5", "personnaz", "opencv4", "pinhole"]])
def test_rig_recovers_truth_jointly(models):
    rig = make_synthetic_rig(models=models, num_positions=10, seed=12)
    result = bundle_adjust(rig.problem, SLM)
    assert_recovers_truth(result, rig)
    # The reference camera is the rig frame: held at identity.
    np.testing.assert_allclose(result.cam_from_rig.R[0], np.eye(3), atol=HELD_FIXED)
    np.testing.assert_allclose(result.cam_from_rig.t[0], 0.0, atol=HELD_FIXED)


def test_motion_fixed_lm_recovers_rig_and_keeps_motion():
    rig = make_synthetic_rig(models=["opencv5"] * 3, num_positions=8, seed=13,
                             perturb_motion=False)
    result = bundle_adjust(rig.problem, LM)
    assert_recovers_truth(result, rig)
    assert "SCHUR" not in result.linear_solver
    np.testing.assert_allclose(result.rig_from_target.R, rig.rig_from_target.R, atol=HELD_FIXED)
    np.testing.assert_allclose(result.rig_from_target.t, rig.rig_from_target.t, atol=HELD_FIXED)


def test_lm_then_slm_on_perturbed_motion():
    """Personnaz §4.1: LM with a wrong motion cannot reach the truth; SLM then does."""
    rig = make_synthetic_rig(models=["opencv5"] * 2, num_positions=8, seed=14)
    lm = bundle_adjust(rig.problem, LM)
    assert lm.rms_px > 0.1  # the motion error (~1 cm, 0.02 rad) shows in the pixels
    slm = bundle_adjust(dataclasses.replace(rig.problem, intrinsics=lm.intrinsics,
                                            cam_from_rig=lm.cam_from_rig), SLM)
    assert_recovers_truth(slm, rig)


def test_fixed_blocks_and_masks_are_held():
    rig = make_synthetic_rig(models=["opencv5", "personnaz"], num_positions=8, seed=15)
    start = rig.problem
    held = bundle_adjust(start, BundleOptions(vary_intrinsics=False))
    for c in range(2):
        np.testing.assert_array_equal(held.intrinsics[c], start.intrinsics[c])
    masked = bundle_adjust(start, BundleOptions(fixed_intrinsics=[("cx", "cy"), ("xc", "yc")]))
    np.testing.assert_array_equal(masked.intrinsics[0][2:4], start.intrinsics[0][2:4])
    np.testing.assert_array_equal(masked.intrinsics[1][7:9], start.intrinsics[1][7:9])
    assert np.all(masked.intrinsics[0][[0, 1, 4]] != start.intrinsics[0][[0, 1, 4]])
    no_extrinsics = bundle_adjust(start, BundleOptions(vary_extrinsics=False))
    np.testing.assert_allclose(no_extrinsics.cam_from_rig.t, start.cam_from_rig.t,
                               atol=HELD_FIXED)


@pytest.mark.parametrize("solver", ["SPARSE_SCHUR", "ITERATIVE_SCHUR"])
def test_forced_linear_solvers_agree(solver):
    rig = make_synthetic_rig(models=["opencv5"] * 2, num_positions=8, seed=16)
    # One thread: ITERATIVE_SCHUR's inexact steps follow the threads' summation order, and
    # under a loaded full suite it stopped 4.4e-5 px from the truth instead of < 1e-5 (its
    # stopping rule bounds the relative step, not the distance to an exact minimum).
    result = bundle_adjust(rig.problem, BundleOptions(linear_solver=solver,
                                                      max_iterations=200, num_threads=1))
    assert result.linear_solver == solver
    assert_recovers_truth(result, rig)


# ------------------------------------------------------- noise, covariance --

NOISE_PX = 0.5
SEEDS = tuple(range(21, 29))
# mean of z^2 for z ~ N(0, 1) is 1; over ~400 (correlated within a seed) values its
# spread is ~0.15-0.3.  A std wrong by 2x gives 4 or 0.25: outside.
Z2_BOUNDS = (0.5, 2.0)
Z_MAX = 5.0  # no single normalized error beyond 5 sigma


def normalized_errors(seed: int):
    """(z of intrinsics and cam_from_rig translations, z of all rotations) for one seed."""
    rig = make_synthetic_rig(models=["opencv5", "personnaz"], num_positions=10, seed=seed,
                             rows=9, cols=7, spacing_m=0.06, noise_px=NOISE_PX)
    result = bundle_adjust(rig.problem, BundleOptions(compute_covariance=True))
    assert result.covariance_status == "ok"
    z = [(result.intrinsics[c] - rig.intrinsics[c]) / result.intrinsics_std[c]
         for c in range(2)]
    z.append((result.cam_from_rig.t[1] - rig.cam_from_rig.t[1]) / result.cam_from_rig_std[1, 3:])
    z.append((result.rig_from_target.t - rig.rig_from_target.t).ravel()
             / result.rig_from_target_std[:, 3:].ravel())
    z_rotation = [
        rotation_errors_rad(result.cam_from_rig.R[1:], rig.cam_from_rig.R[1:]).ravel()
        / result.cam_from_rig_std[1:, :3].ravel(),
        rotation_errors_rad(result.rig_from_target.R, rig.rig_from_target.R).ravel()
        / result.rig_from_target_std[:, :3].ravel()]
    return np.concatenate(z), np.concatenate(z_rotation), result


def test_normalized_errors_are_standard_normal():
    zs, zr = [], []
    for seed in SEEDS:
        z, z_rotation, result = normalized_errors(seed)
        # the residual variance estimates the true per-coordinate noise
        assert 0.8 * NOISE_PX ** 2 < result.residual_variance < 1.2 * NOISE_PX ** 2
        zs.append(z)
        zr.append(z_rotation)
    zs, zr = np.concatenate(zs), np.concatenate(zr)
    for values in (zs, zr):
        assert Z2_BOUNDS[0] < np.mean(values ** 2) < Z2_BOUNDS[1], np.mean(values ** 2)
        assert np.abs(values).max() < Z_MAX


def test_covariance_labels_and_symmetry():
    rig = make_synthetic_rig(models=["opencv5", "opencv5"], num_positions=6, seed=25,
                             noise_px=NOISE_PX)
    result = bundle_adjust(rig.problem, BundleOptions(compute_covariance=True,
                                                      fixed_intrinsics=("cx", "cy")))
    cov = result.covariance
    assert cov.matrix.shape == (len(cov.labels),) * 2 == (2 * 7 + 6,) * 2
    np.testing.assert_allclose(cov.matrix, cov.matrix.T, rtol=0, atol=0)
    assert np.all(np.linalg.eigvalsh(cov.matrix) > 0)
    assert [label.name for label in cov.labels[:7]] == ["fx", "fy", "k1", "k2", "p1", "p2",
                                                        "k3"]
    assert cov.labels[-1] == ("cam_from_rig", 1, "tz")
    assert np.all(np.isnan(result.intrinsics_std[0][2:4]))
    assert np.all(np.isnan(result.cam_from_rig_std[0]))  # the reference camera
    assert result.rig_from_target_covariance.shape == (6, 6, 6)


def test_uniform_weights_change_nothing():
    """Scaling every weight scales chi and the residual variance, not the solution or std."""
    rig = make_synthetic_rig(models=["opencv5"], num_positions=6, seed=26, noise_px=NOISE_PX)
    options = BundleOptions(compute_covariance=True)
    plain = bundle_adjust(rig.problem, options)
    obs = dataclasses.replace(rig.problem.observations,
                              weights=np.full(rig.problem.observations.camera.size, 4.0))
    weighted = bundle_adjust(dataclasses.replace(rig.problem, observations=obs), options)
    np.testing.assert_allclose(weighted.intrinsics[0], plain.intrinsics[0], rtol=1e-9)
    np.testing.assert_allclose(weighted.intrinsics_std[0], plain.intrinsics_std[0], rtol=1e-6)
    np.testing.assert_allclose(weighted.residual_variance, 4 * plain.residual_variance,
                               rtol=1e-9)


def test_rank_deficient_covariance_is_a_status_not_a_crash():
    """Personnaz with k1 = k2 = 0 held fixed: the distortion centre has no effect
    (d pixel / d xc = 1 - L = 0), so the Jacobian has zero columns."""
    truth = [900.0, 905.0, 640.0, 480.0, 0.5, 0.0, 0.0, 650.0, 470.0]
    rig = make_synthetic_rig(models=["personnaz"], num_positions=6, seed=27,
                             intrinsics=[truth])
    start = list(rig.problem.intrinsics)
    start[0] = np.where(np.isin(np.arange(9), [5, 6]), 0.0, start[0])
    problem = dataclasses.replace(rig.problem, intrinsics=start)
    result = bundle_adjust(problem, BundleOptions(compute_covariance=True,
                                                  fixed_intrinsics=("k1", "k2")))
    assert result.covariance_status.startswith("failed")
    assert result.covariance is None and np.all(np.isnan(result.intrinsics_std[0]))
    assert result.rms_px < EXACT_RMS_PX  # the solve itself is fine


# -------------------------------------------------------------- outliers --

OUTLIER_NOISE_PX = 0.2
OUTLIER_THRESHOLD_PX = 3.0  # 15 sigma of the noise; the injected errors are 25 px
# RMS of (predicted - true) pixels over the data: the noise averaged over
# ~3000 observations for ~70 parameters leaves ~0.03 px; a fit pulled by the
# 25 px outliers is off by several tenths.
PREDICTION_RMS_PX = 0.1
# Once the outliers are gone, every inlier error is < 1 px (5 sigma), where
# Huber is exactly quadratic: the result is the least-squares fit of the inliers,
# up to where each solve stopped (function_tolerance): a small fraction of a std.
SAME_FIT_STD = 0.01


def prediction_rms_px(result, rig) -> float:
    predicted = result.residuals + rig.problem.observations.pixels
    return float(np.sqrt(np.mean(np.sum((predicted - rig.clean_pixels) ** 2, axis=1))))


def test_robust_loss_rejects_and_reports_injected_outliers():
    rig = make_synthetic_rig(models=["opencv5", "opencv5"], num_positions=8, seed=31,
                             noise_px=OUTLIER_NOISE_PX, outlier_fraction=0.03)
    assert rig.injected_outliers.sum() > 20
    result = bundle_adjust(rig.problem, BundleOptions(
        loss="huber", loss_scale_px=1.0, outlier_threshold_px=OUTLIER_THRESHOLD_PX))
    np.testing.assert_array_equal(result.outliers, rig.injected_outliers)
    assert np.all(result.outlier_round[result.outliers] >= 0)
    assert result.rounds >= 2 and result.warnings == ()
    assert result.rms_px < 2 * OUTLIER_NOISE_PX
    assert np.all(result.rms_px_per_camera < 2 * OUTLIER_NOISE_PX)
    assert prediction_rms_px(result, rig) < PREDICTION_RMS_PX

    keep = ~rig.injected_outliers
    obs = rig.problem.observations
    inliers_only = dataclasses.replace(rig.problem, observations=Observations(
        obs.camera[keep], obs.position[keep], obs.point[keep], obs.pixels[keep]))
    reference = bundle_adjust(inliers_only, BundleOptions(compute_covariance=True))
    for c in range(2):
        difference = np.abs(result.intrinsics[c] - reference.intrinsics[c])
        assert np.all(difference < SAME_FIT_STD * reference.intrinsics_std[c])


def test_without_threshold_nothing_is_rejected():
    rig = make_synthetic_rig(models=["opencv5"], num_positions=8, seed=32,
                             noise_px=OUTLIER_NOISE_PX, outlier_fraction=0.03)
    plain = bundle_adjust(rig.problem)
    assert prediction_rms_px(plain, rig) > 2 * PREDICTION_RMS_PX  # the outliers do harm
    result = bundle_adjust(rig.problem, BundleOptions(loss="cauchy", loss_scale_px=1.0))
    assert not result.outliers.any() and result.rounds == 1
    assert prediction_rms_px(result, rig) < PREDICTION_RMS_PX


# ------------------------------------------------------------ bad inputs --

@pytest.fixture(scope="module")
def small_problem() -> BundleProblem:
    return make_synthetic_rig(models=["opencv5", "opencv5"], num_positions=4, seed=41,
                              rows=6, cols=5).problem


def _replace_obs(problem, **changes):
    return dataclasses.replace(problem, observations=dataclasses.replace(problem.observations,
                                                                         **changes))


def _set(array, index, value):
    array = np.array(array, copy=True)
    array[index] = value
    return array


def _bad_rotation(pose, index, R):
    return (_set(pose.R, index, R), pose.t)


BAD_PROBLEMS = {
    "nan pixel": (lambda p: _replace_obs(p, pixels=_set(p.observations.pixels, (3, 0), np.nan)),
                  "observations.pixels"),
    "camera out of range": (lambda p: _replace_obs(p, camera=_set(p.observations.camera, 0, 2)),
                            "observations.camera"),
    "position out of range": (lambda p: _replace_obs(
        p, position=_set(p.observations.position, 0, 4)), "observations.position"),
    "negative point index": (lambda p: _replace_obs(p, point=_set(p.observations.point, 5, -1)),
                             "observations.point"),
    "float indices": (lambda p: _replace_obs(p, camera=p.observations.camera.astype(float)),
                      "observations.camera"),
    "indices wrong length": (lambda p: _replace_obs(p, point=p.observations.point[:-1]),
                             "observations.point"),
    "zero weight": (lambda p: _replace_obs(
        p, weights=_set(np.ones(p.observations.camera.size), 0, 0.0)), "observations.weights"),
    "wrong params length": (lambda p: dataclasses.replace(
        p, intrinsics=[p.intrinsics[0][:8], p.intrinsics[1]]), "intrinsics[0]"),
    "nan intrinsics": (lambda p: dataclasses.replace(
        p, intrinsics=[p.intrinsics[0], _set(p.intrinsics[1], 0, np.nan)]), "intrinsics[1]"),
    "missing intrinsics": (lambda p: dataclasses.replace(p, intrinsics=p.intrinsics[:1]),
                           "intrinsics"),
    "unknown model": (lambda p: dataclasses.replace(p, models=["opencv5", "fisheye9"]),
                      "models[1]"),
    "non-rotation R": (lambda p: dataclasses.replace(
        p, rig_from_target=_bad_rotation(p.rig_from_target, 2, 1.01 * np.eye(3))),
        "rig_from_target.R"),
    "reflection R": (lambda p: dataclasses.replace(
        p, cam_from_rig=_bad_rotation(p.cam_from_rig, 1, np.diag([1.0, 1.0, -1.0]))),
        "cam_from_rig.R"),
    "4x4 bad last row": (lambda p: dataclasses.replace(
        p, rig_from_target=_set(matrix_from_pose(*p.rig_from_target), (0, 3, 0), 1.0)),
        "rig_from_target"),
    "pose count": (lambda p: dataclasses.replace(
        p, cam_from_rig=(p.cam_from_rig.R[:1], p.cam_from_rig.t[:1])), "cam_from_rig"),
    "target points shape": (lambda p: dataclasses.replace(p, target_points=p.target_points[:, :2]),
                            "target_points"),
    "too few observations of a position": (lambda p: _replace_obs(
        p, **{f: getattr(p.observations, f)[(p.observations.position != 3)
                                             | (np.arange(p.observations.camera.size) < 50)]
              for f in ("camera", "position", "point", "pixels")}), "observations.position"),
    "point behind the camera": (lambda p: dataclasses.replace(
        p, rig_from_target=(p.rig_from_target.R,
                            _set(p.rig_from_target.t, (1, 2), -1.0))), "rig_from_target"),
}


@pytest.mark.parametrize("case", sorted(BAD_PROBLEMS))
def test_bad_problems_raise_input_error_naming_the_argument(small_problem, case):
    make_bad, argument = BAD_PROBLEMS[case]
    bad = make_bad(small_problem)
    with pytest.raises(InputError) as error:
        bundle_adjust(bad)
    assert error.value.source == argument, str(error.value)


BAD_OPTIONS = {
    "unknown loss": (dict(loss="l1"), "options.loss"),
    "zero loss scale": (dict(loss="huber", loss_scale_px=0.0), "options.loss_scale_px"),
    "negative threshold": (dict(outlier_threshold_px=-1.0), "options.outlier_threshold_px"),
    "zero iterations": (dict(max_iterations=0), "options.max_iterations"),
    "nan tolerance": (dict(function_tolerance=np.nan), "options.function_tolerance"),
    "unknown solver": (dict(linear_solver="CHOLMOD"), "options.linear_solver"),
    "schur with fixed motion": (dict(linear_solver="DENSE_SCHUR", vary_motion=False),
                                "options.linear_solver"),
    "free gauge": (dict(reference_camera=None), "options.reference_camera"),
    "reference out of range": (dict(reference_camera=2), "options.reference_camera"),
    "unknown fixed parameter": (dict(fixed_intrinsics=("cx", "k9")),
                                "options.fixed_intrinsics[0]"),
    "wrong mask length": (dict(fixed_intrinsics=[np.zeros(4, bool), None]),
                          "options.fixed_intrinsics[0]"),
    "fixed per camera count": (dict(fixed_intrinsics=[("cx",)] * 3),
                               "options.fixed_intrinsics"),
    "zero threads": (dict(num_threads=0), "options.num_threads"),
    "zero trust region": (dict(initial_trust_region=0.0), "options.initial_trust_region"),
    "nan trust region": (dict(initial_trust_region=np.nan), "options.initial_trust_region"),
}


@pytest.mark.parametrize("case", sorted(BAD_OPTIONS))
def test_bad_options_raise_input_error_naming_the_option(small_problem, case):
    changes, argument = BAD_OPTIONS[case]
    with pytest.raises(InputError) as error:
        bundle_adjust(small_problem, BundleOptions(**changes))
    assert error.value.source == argument, str(error.value)


def test_wrong_types_raise_type_error(small_problem):
    with pytest.raises(TypeError):
        bundle_adjust("problem.yaml")
    with pytest.raises(TypeError):
        bundle_adjust(small_problem, {"loss": "huber"})


def test_no_convergence_is_reported_not_raised(small_problem):
    result = bundle_adjust(small_problem, BundleOptions(max_iterations=1))
    assert result.termination == "NO_CONVERGENCE" and not result.converged
    assert result.iterations == 1


# ------------------------------------------------------------------ peer --

# Both solve the same least-squares problem from the same start; each stops at
# its own tolerances, a tiny fraction of the parameters' standard deviations.
MRCAL_AGREEMENT_STD = 0.01


def test_agrees_with_mrcal_on_the_same_problem():
    pytest.importorskip("mrcal")
    from bench.bundle import solve_with_mrcal
    rig = make_synthetic_rig(models=["opencv5"] * 2, num_positions=10, seed=51,
                             noise_px=NOISE_PX)
    ours = bundle_adjust(rig.problem, BundleOptions(compute_covariance=True))
    peer = solve_with_mrcal(rig)
    for c in range(2):
        difference = np.abs(ours.intrinsics[c] - peer.intrinsics[c])
        assert np.all(difference < MRCAL_AGREEMENT_STD * ours.intrinsics_std[c])
    difference = np.abs(ours.cam_from_rig.t[1] - peer.cam_from_rig.t[1])
    assert np.all(difference < MRCAL_AGREEMENT_STD * ours.cam_from_rig_std[1, 3:])


@pytest.mark.parametrize("threshold_px, status", [(0.05, "failed"),
                                                   (0.001, "no free parameter is observed")])
def test_rejecting_almost_everything_is_reported_not_a_crash(threshold_px, status):
    """A threshold far below the noise empties blocks: Ceres must neither abort
    nor report a covariance of unobserved parameters."""
    rig = make_synthetic_rig(models=["opencv5"] * 2, num_positions=6, seed=3, noise_px=0.3)
    result = bundle_adjust(rig.problem, BundleOptions(outlier_threshold_px=threshold_px,
                                                      compute_covariance=True))
    assert result.covariance_status.startswith(status)
    assert result.outliers.mean() > 0.9
    assert result.warnings and all("inlier observations" in w for w in result.warnings)


# ------------------------------------------------- residual blocks, Jacobians --

def residual_blocks(result) -> int:
    """The number of Ceres residual blocks, from its full report."""
    line = next(line for line in result.report.splitlines()
                if line.startswith("Residual blocks"))
    return int(line.split()[2])


# Both groupings are the same least-squares problem (the same normal equations
# in another row order), so from the same start Ceres takes the same steps and
# the solutions agree to round-off: measured ~1e-12 relative / px / m.  (Pushed
# to tolerances ~0 both instead wander along the flattest direction to ~1e-7:
# that floor is the problem's conditioning, not a difference between them.)
SAME_SOLUTION_REL = 1e-9
SAME_SOLUTION_PX = 1e-9
SAME_SOLUTION_POSE = 1e-9  # m and rad


def test_view_blocks_and_observation_blocks_give_the_same_solution():
    rig = make_synthetic_rig(models=["opencv5", "personnaz"], num_positions=6, seed=61,
                             rows=9, cols=7, noise_px=NOISE_PX)
    views = bundle_adjust(rig.problem, BundleOptions())
    points = bundle_adjust(rig.problem, BundleOptions(group_views=False))
    obs = rig.problem.observations
    assert residual_blocks(points) == obs.camera.size
    assert residual_blocks(views) == np.unique(np.stack([obs.camera, obs.position]), axis=1).shape[1]
    assert views.converged and points.converged and views.iterations == points.iterations
    for a, b in zip(views.intrinsics, points.intrinsics):
        np.testing.assert_allclose(a, b, rtol=SAME_SOLUTION_REL, atol=0)
    np.testing.assert_allclose(views.residuals, points.residuals, rtol=0, atol=SAME_SOLUTION_PX)
    for a, b in ((views.cam_from_rig, points.cam_from_rig),
                 (views.rig_from_target, points.rig_from_target)):
        assert np.abs(a.t - b.t).max() < SAME_SOLUTION_POSE
        assert np.abs(rotation_errors_rad(a.R, b.R)).max() < SAME_SOLUTION_POSE
    np.testing.assert_allclose(views.final_cost, points.final_cost, rtol=SAME_SOLUTION_REL)


def test_robust_loss_uses_one_block_per_observation():
    rig = make_synthetic_rig(models=["opencv5"], num_positions=3, seed=62, rows=5, cols=4)
    result = bundle_adjust(rig.problem, BundleOptions(loss="huber"))
    assert residual_blocks(result) == rig.problem.observations.camera.size


def _unit_quaternion(rng, angle_rad):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return np.r_[np.cos(angle_rad / 2), np.sin(angle_rad / 2) * axis]


def _model_intrinsics(name: str) -> np.ndarray:
    """Intrinsics with every distortion term active, small enough to stay monotonic."""
    info = model_info(name)
    values = np.array([900.0, 905.0, 640.0, 480.0] + [0.0] * (info.num_params - 4))
    extras = {"s": 0.5, "k1": -4e-5 if name == "personnaz" else -0.2,
              "k2": -5e-8 if name == "personnaz" else 0.05, "xc": 650.0, "yc": 470.0}
    for i, param in enumerate(info.param_names[4:], start=4):
        values[i] = extras.get(param, 0.01 * (-1) ** i)
    return values


# Analytic and autodiff Jacobians are the same derivatives in a different
# order of floating-point operations: measured <= 2e-14 of each block's largest
# entry over the registry; a wrong term is O(1).
JACOBIAN_REL = 1e-11


@pytest.mark.parametrize("model", [info.name for info in models()])
def test_analytic_view_jacobians_match_autodiff(model):
    rng = np.random.default_rng(63)
    count = 5  # 10 rows <= N + 7: the uncompressed view block
    cam_pose = np.r_[_unit_quaternion(rng, 0.1), 0.1, -0.02, 0.01]
    pos_pose = np.r_[_unit_quaternion(rng, 0.3), 0.05, 0.02, 1.2]
    points = np.c_[rng.uniform(-0.3, 0.3, (count, 2)), np.zeros(count)]
    pixels = rng.uniform(0, 1000, (count, 2))
    sqrt_weights = rng.uniform(0.5, 2.0, count)
    args = (model, _model_intrinsics(model), cam_pose, pos_pose, points, pixels, sqrt_weights)
    ok, residuals, jacobians = _bundle.evaluate_view(*args, False)
    ok_ref, residuals_ref, jacobians_ref = _bundle.evaluate_view(*args, True)
    assert ok and ok_ref
    np.testing.assert_allclose(residuals, residuals_ref, rtol=0,
                               atol=JACOBIAN_REL * np.abs(residuals_ref).max())
    for block, (J, J_ref) in enumerate(zip(jacobians, jacobians_ref)):
        assert np.abs(J_ref).max() > 0, block
        np.testing.assert_allclose(J, J_ref, rtol=0, atol=JACOBIAN_REL * np.abs(J_ref).max(),
                                   err_msg=f"block {block}")


def test_ceres_warnings_do_not_reach_stderr(capfd):
    """A rank-deficient covariance is a status in the result, not glog noise."""
    truth = [900.0, 905.0, 640.0, 480.0, 0.5, 0.0, 0.0, 650.0, 470.0]
    rig = make_synthetic_rig(models=["personnaz"], num_positions=4, seed=64,
                             intrinsics=[truth], rows=6, cols=5)
    start = [np.where(np.isin(np.arange(9), [5, 6]), 0.0, rig.problem.intrinsics[0])]
    result = bundle_adjust(dataclasses.replace(rig.problem, intrinsics=start),
                           BundleOptions(compute_covariance=True, fixed_intrinsics=("k1", "k2")))
    assert result.covariance_status.startswith("failed")
    assert capfd.readouterr().err == ""


# A view of many points is handed to Ceres as R of the QR of [J r] (bundle.cc
# CompressedViewCost) in the poses' tangent spaces: N + 7 rows (N + 9 with a warp)
# with the same J^T J, J^T r and ||r||^2 as the per-observation blocks, once the
# ambient Jacobians are multiplied by the manifolds' PlusJacobian (that product is
# all Ceres uses).  Householder QR is backward stable: measured ~1e-15 of the
# largest entry.
NORMAL_EQUATIONS_REL = 1e-11


def _quaternion_plus_jacobian(q: np.ndarray) -> np.ndarray:
    """(4, 3) Ceres' QuaternionManifold PlusJacobian at q: columns [0, e_i] * q."""
    w, x, y, z = q
    return np.array([[-x, -y, -z], [w, z, -y], [-z, w, x], [y, -x, w]])


def _pose_plus_jacobian(pose: np.ndarray) -> np.ndarray:
    """(7, 6) blockdiag(quaternion PlusJacobian, I3) of a (qw, qx, qy, qz, t) block."""
    P = np.zeros((7, 6))
    P[:4, :3] = _quaternion_plus_jacobian(pose[:4])
    P[4:, 3:] = np.eye(3)
    return P


# A configured model's view block (bundle_configured.h: hundreds of knots) is never
# compressed: its N + 7 rows would outnumber a view's.
@pytest.mark.parametrize("model", [info.name for info in models() if not info.configuration])
def test_compressed_view_block_keeps_the_normal_equations(model):
    rng = np.random.default_rng(65)
    count = 40  # 80 rows > N + 9: compressed
    cam_pose = np.r_[_unit_quaternion(rng, 0.1), 0.1, -0.02, 0.01]
    pos_pose = np.r_[_unit_quaternion(rng, 0.3), 0.05, 0.02, 1.2]
    points = np.c_[rng.uniform(-0.3, 0.3, (count, 2)), np.zeros(count)]
    pixels = rng.uniform(0, 1000, (count, 2))
    args = (model, _model_intrinsics(model), cam_pose, pos_pose, points, pixels,
            rng.uniform(0.5, 2.0, count))
    ok, r, jacobians = _bundle.evaluate_view(*args, False)
    ok_ref, r_ref, jacobians_ref = _bundle.evaluate_view(*args, True)
    assert ok and ok_ref
    n = model_info(model).num_params
    plus = np.zeros((n + 14, n + 12))  # ambient -> tangent, as Ceres applies it
    plus[:n, :n] = np.eye(n)
    plus[n:n + 7, n:n + 6] = _pose_plus_jacobian(cam_pose)
    plus[n + 7:, n + 6:] = _pose_plus_jacobian(pos_pose)
    J, J_ref = np.hstack(jacobians) @ plus, np.hstack(jacobians_ref) @ plus
    assert J.shape[0] == n + 7 < J_ref.shape[0]
    information = J_ref.T @ J_ref
    np.testing.assert_allclose(J.T @ J, information, rtol=0,
                               atol=NORMAL_EQUATIONS_REL * np.abs(information).max())
    gradient = J_ref.T @ r_ref
    np.testing.assert_allclose(J.T @ r, gradient, rtol=0,
                               atol=NORMAL_EQUATIONS_REL * np.abs(J_ref).max() * np.abs(r_ref).max()
                               * len(r_ref))
    np.testing.assert_allclose(r @ r, r_ref @ r_ref, rtol=NORMAL_EQUATIONS_REL)


# The compressed block forms its own tangent-space rows (camera pose from the
# target pose's columns, the warp's columns); the uncompressed view block is the
# independent reference: the same minimum, to round-off (measured ~1e-13).
COMPRESSED_SOLUTION_ABS = 1e-9  # px for intrinsics, m for translations and the warp


@pytest.mark.parametrize("vary_motion", [True, False])
def test_compressed_and_plain_view_blocks_reach_the_same_minimum(vary_motion):
    from rigcal.calib.target_warp import target_warp_basis
    rig = make_synthetic_rig(models=["opencv5", "opencv4"], num_positions=6, seed=66,
                             noise_px=0.3, perturb_motion=vary_motion)
    # the board is flat; the warp starts 2 mm off, so its Jacobian has work to do
    problem = dataclasses.replace(rig.problem,
                                  target_warp_basis=target_warp_basis(rig.problem.target_points),
                                  target_warp=np.array([2e-3, -1.5e-3]))
    results = [bundle_adjust(problem, BundleOptions(compress_views=compress,
                                                    vary_motion=vary_motion))
               for compress in (True, False)]
    compressed, plain = results
    assert compressed.converged and plain.converged
    assert np.abs(plain.target_warp).max() < 0.2e-3  # back to flat (0.3 px noise)
    for a, b in zip(compressed.intrinsics, plain.intrinsics):
        np.testing.assert_allclose(a, b, rtol=0, atol=COMPRESSED_SOLUTION_ABS)
    np.testing.assert_allclose(compressed.cam_from_rig.t, plain.cam_from_rig.t, rtol=0,
                               atol=COMPRESSED_SOLUTION_ABS)
    np.testing.assert_allclose(compressed.rig_from_target.t, plain.rig_from_target.t, rtol=0,
                               atol=COMPRESSED_SOLUTION_ABS)
    np.testing.assert_allclose(compressed.target_warp, plain.target_warp, rtol=0,
                               atol=COMPRESSED_SOLUTION_ABS)


def test_the_same_problem_gives_the_same_bits_every_run():
    """Ceres orders a group's blocks by address; rigcal gives each camera-side block its
    own group and Ceres one thread, so heap layout and scheduling change nothing: the
    same problem solved again (other allocations in between) gives identical numbers."""
    rig = make_synthetic_rig(models=["opencv5", "personnaz", "opencv4"], num_positions=60,
                             seed=5, noise_px=0.3)
    results, ballast = [], []
    for run in range(4):
        ballast.append([np.empty(int(n)) for n in 1 + np.arange(run * 7) * 13])
        result = bundle_adjust(rig.problem, SLM)
        results.append(np.concatenate([*result.intrinsics, result.cam_from_rig.t.ravel()]))
    for other in results[1:]:
        np.testing.assert_array_equal(other, results[0])
