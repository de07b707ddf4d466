"""The rig solve's defaults: outliers rejected (and readmitted) with a threshold from the
data, counts that add up, and .cameramodel files that carry mrcal's optimization_inputs."""
from __future__ import annotations

import dataclasses
import shutil
import subprocess
import sys

import numpy as np
import pytest

from bench import rig as bench_rig
from rigcal.app.pipeline.export import write_cameramodels
from rigcal.calib.regularization import board_measurements, regularization_priors
from rigcal.calib.mrcal_model import board_lattice, load_mrcal
from rigcal.calib.outliers import MIN_THRESHOLD_PX, OUTLIER_SIGMAS, inlier_sigma
from rigcal.calib import target_warp
from rigcal.rig.calibrate import RigOptions, calibrate_rig
from rigcal.targets.specs.loader import resolve_spec

GROSS_PX = 8.0      # a mis-detected corner: far beyond the scene's 0.3 px noise


@pytest.fixture(scope="module")
def scene():
    return bench_rig.make_scene(cameras=2, positions=12, seed=7)


@pytest.fixture(scope="module")
def corrupted(scene):
    """The calibration data with 25 observations moved by GROSS_PX, and their mask."""
    data = scene.calibration_data()
    rng = np.random.default_rng(3)
    seen = np.argwhere(data.seen)
    chosen = seen[rng.choice(len(seen), 25, replace=False)]
    pixels = data.pixels.copy()
    direction = rng.normal(size=(25, 2))
    pixels[tuple(chosen.T)] += GROSS_PX * direction / np.linalg.norm(direction, axis=1)[:, None]
    bad = np.zeros(data.seen.shape, bool)
    bad[tuple(chosen.T)] = True
    return dataclasses.replace(data, pixels=pixels), bad


def test_default_rejects_the_gross_errors_and_counts_add_up(corrupted):
    data, bad = corrupted
    result = calibrate_rig(data)
    assert result.outlier_threshold is not None and result.outlier_threshold.automatic
    assert np.all(result.outliers[bad]), "every gross error is rejected"
    # 5 sigma: a good point is rejected with probability 3.7e-6 for Gaussian noise; allow
    # a couple of points of the scene's tail.
    assert result.num_outliers - bad.sum() <= 2
    assert result.num_observations + result.num_outliers == int(data.seen.sum())
    inliers = data.seen & ~result.outliers
    errors = np.linalg.norm(result.residuals, axis=-1)
    assert result.rms_px == pytest.approx(np.sqrt(np.mean(errors[inliers] ** 2)), rel=1e-12)


def test_the_outlier_partition_is_consistent_with_the_final_solution(corrupted):
    """Rejection alone never readmits: points rejected while the gross errors still pulled
    the solution would stay out though they fit.  The final partition must be the
    threshold's at the final solution."""
    data, _ = corrupted
    result = calibrate_rig(data)
    errors = np.linalg.norm(result.residuals, axis=-1)
    threshold = result.outlier_threshold.threshold_px
    assert np.all(errors[result.outliers] > threshold)
    assert np.all(errors[data.seen & ~result.outliers] <= threshold)


def test_the_threshold_comes_from_the_inliers_noise(corrupted):
    data, _ = corrupted
    result = calibrate_rig(data)
    inliers = data.seen & ~result.outliers
    sigma = inlier_sigma(result.residuals[inliers])
    # The scene's noise is 0.3 px per coordinate; the inliers' RMS over ~2,000 points is
    # that within a few per cent (less the fit's degrees of freedom, ~5 % here).
    assert result.outlier_threshold.sigma_px == pytest.approx(0.3, rel=0.1)
    assert result.outlier_threshold.threshold_px == pytest.approx(
        max(OUTLIER_SIGMAS * sigma, MIN_THRESHOLD_PX), rel=0.02)


def test_rejecting_gives_the_solution_of_the_clean_data(scene, corrupted):
    """With the gross errors rejected, the solution is that of the uncorrupted data (to a
    fraction of its std: the 25 lost observations are 1 % of the data); keeping them
    moves it by more than its std."""
    data, _ = corrupted
    clean = calibrate_rig(scene.calibration_data())
    assert clean.num_outliers == 0

    def distance(result):   # worst intrinsic's distance from the clean one, in clean's stds
        return max(np.abs((ours.params - theirs.params) / std).max() for ours, theirs, std
                   in zip(result.rig.cameras, clean.rig.cameras, clean.intrinsics_std))

    rejecting = calibrate_rig(data)
    keeping = calibrate_rig(data, RigOptions(reject_outliers=False, accept_implausible=True))
    assert keeping.num_outliers == 0 and keeping.outlier_threshold is None
    assert distance(rejecting) < 0.5
    assert distance(keeping) > 1.0


def test_a_given_threshold_is_used_as_given(corrupted):
    data, _ = corrupted
    result = calibrate_rig(data, RigOptions(outlier_threshold_px=3.0))
    assert not result.outlier_threshold.automatic
    assert result.outlier_threshold.threshold_px == 3.0


def test_the_warp_is_estimated_by_default_for_a_planar_board(corrupted):
    data, _ = corrupted
    result = calibrate_rig(data)
    assert result.target_warp is not None and np.all(np.isfinite(result.target_warp_std))


def test_a_warp_the_views_do_not_determine_falls_back_to_a_flat_board(corrupted,
                                                                    monkeypatch):
    """When the deflection's std is above the bound, the default solves the board flat and
    says so (the bound made unreachable here: synthetic views always determine it)."""
    data, _ = corrupted
    monkeypatch.setattr(target_warp, "WARP_DETERMINED_FRACTION", 1e-12)
    result = calibrate_rig(data)
    assert result.target_warp is None
    assert any("deflection is not determined" in w for w in result.warnings)
    explicit = calibrate_rig(data, RigOptions(estimate_target_shape=True))
    assert explicit.target_warp is not None


# ------------------------------------------------------------ .cameramodel --

def test_lattices_of_the_builtin_planar_targets():
    chess = board_lattice(resolve_spec("chessboard_9x6").points())
    assert (chess.width_n, chess.height_n) == (9, 6)
    grid = resolve_spec("aprilgrid_6x6").points()
    lattice = board_lattice(grid)
    assert lattice is not None
    nodes = np.stack([lattice.node % lattice.width_n, lattice.node // lattice.width_n], 1)
    np.testing.assert_allclose(lattice.origin[:2] + nodes * lattice.spacing, grid[:, :2],
                               atol=1e-12)
    assert board_lattice(resolve_spec("camcal_planes_7x6").points()) is None


def test_cameramodels_carry_the_problem_mrcal_evaluates_to_the_same_residuals(
        corrupted, tmp_path):
    """mrcal's own evaluation of the optimization_inputs written with the .cameramodel
    gives rigcal's inlier residuals: the problem is stated in mrcal's terms exactly."""
    data, _ = corrupted
    result = calibrate_rig(data)
    write_cameramodels(data, result, tmp_path)
    mrcal = load_mrcal()
    model = mrcal.cameramodel(str(tmp_path / "camera-1.cameramodel"))
    inputs = model.optimization_inputs()
    assert inputs is not None
    _, x, _, _ = mrcal.optimizer_callback(**inputs, no_jacobian=True, no_factorization=True)
    boards = x[:mrcal.num_measurements_boards(**inputs)].reshape(-1, 2)  # weight x error
    weights = inputs["observations_board"][..., 2].ravel()
    assert int((weights > 0).sum()) == result.num_observations
    rms = np.sqrt(np.mean(np.sum(boards[weights > 0] ** 2, axis=1)))
    # Same problem, same state: only the .cameramodel's ~10 written digits differ (1e-10
    # relative in the parameters); 1e-6 of the RMS leaves margin for the residuals' gradient.
    assert rms == pytest.approx(result.rms_px, rel=1e-6)
    # the .cameramodel's text keeps about 10 significant digits
    np.testing.assert_allclose(model.intrinsics()[1], result.rig.cameras[1].params,
                               rtol=1e-8)


def test_regularized_solve_is_mrcal_s_optimum(corrupted, tmp_path):
    """With the priors (the default), the written problem says do_apply_regularization and
    rigcal's solution is the optimum of mrcal's regularized problem: mrcal's own priors
    residuals are rigcal's, and a Gauss-Newton step of mrcal's problem from there gains
    nothing."""
    data, _ = corrupted
    result = calibrate_rig(data)
    assert result.regularized
    write_cameramodels(data, result, tmp_path)
    mrcal = load_mrcal()
    inputs = mrcal.cameramodel(str(tmp_path / "camera-0.cameramodel")).optimization_inputs()
    assert inputs["do_apply_regularization"]
    _, x, J, _ = mrcal.optimizer_callback(**inputs, no_factorization=True)
    first = mrcal.measurement_index_regularization(**inputs)
    mrcal_priors = x[first:first + mrcal.num_measurements_regularization(**inputs)]
    observations = data.as_bundle_observations()
    priors = regularization_priors(
        data.models, data.image_sizes, board_measurements(observations, len(data.target_points)))
    terms = [p.scale * (camera.params[p.index] - p.target)
             for p, camera in zip(priors, result.rig.cameras)]
    # mrcal lists every camera's distortion terms first, then every principal point
    centre = [p.index < 4 for p in priors]
    ours = np.concatenate([t[~c] for t, c in zip(terms, centre)] +
                          [t[c] for t, c in zip(terms, centre)])
    np.testing.assert_allclose(mrcal_priors, ours, rtol=1e-7, atol=1e-9)
    J = J.toarray()
    step = np.linalg.lstsq(J, -x, rcond=None)[0]
    gain = (x @ x - np.sum((x + J @ step) ** 2)) / (x @ x)
    # At the optimum only the .cameramodel's ~10 written digits are left to gain (4e-11
    # measured); the unregularized optimum, in this regularized problem, gains 2e-9.
    assert gain < 3e-10


@pytest.mark.skipif(shutil.which("mrcal-show-residuals") is None,
                    reason="mrcal's tools (Debian package mrcal) are not installed")
def test_mrcal_tools_accept_the_written_cameramodels(corrupted, tmp_path):
    data, _ = corrupted
    write_cameramodels(data, calibrate_rig(data), tmp_path)
    model = tmp_path / "camera-0.cameramodel"
    for tool, extra in (("mrcal-show-residuals", ["--histogram"]),
                        ("mrcal-show-projection-uncertainty", [])):
        out = tmp_path / f"{tool}.png"
        run = subprocess.run([tool, *extra, str(model), "--hardcopy", str(out)],
                             capture_output=True, text=True, timeout=120)
        assert run.returncode == 0, run.stderr
        assert out.stat().st_size > 1000


def test_mrcal_is_imported_without_setuptools():
    """The distutils shim of setuptools costs 0.25 s of start-up; it is bypassed."""
    probe = ("import sys, importlib.machinery as m\n"
             "from rigcal.calib.mrcal_model import load_mrcal\n"
             "load_mrcal()\n"
             "print('setuptools' in sys.modules, m.PathFinder.find_spec('distutils') is None)")
    run = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         check=True)
    imported, no_stdlib_distutils = run.stdout.split()
    if no_stdlib_distutils == "True":
        pytest.skip("this Python has no standard-library distutils")
    assert imported == "False"
