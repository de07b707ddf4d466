"""recon.weak.fundamental and projective: weak calibration on synthetic rigs."""
from __future__ import annotations

import numpy as np
import pytest

from rigcal.calib import poses
from rigcal.calib.triangulation import fundamental_from_projections
from rigcal.errors import FileFormatError, InputError
from rigcal.recon.weak import fundamental as fm
from rigcal.recon.weak import projective as pr
from rigcal.recon.weak.synthetic import make_scene, matches_text

#: Exact matches: F satisfies every epipolar constraint to round-off (px).
EXACT_PX = 1e-6
#: 0.5 px noise: the exact projections' Sampson distance to the estimated F stays
#: below ~0.3 px (F is fitted to 180 matches; 3 sigma of its prediction error).
NOISY_TRUE_MATCH_PX = 0.3


def _pooled(scene, pixels):
    return pixels[:, 0].reshape(-1, 2), pixels[:, 1].reshape(-1, 2)


@pytest.fixture(scope="module")
def scene():
    return make_scene(positions=3, points=60, noise_px=0.5, seed=3)


def test_eight_point_exact_recovers_truth():
    scene = make_scene(positions=2, points=30, noise_px=0.0, seed=4)
    x0, x1 = _pooled(scene, scene.pixels_true)
    F = fm.eight_point(x0, x1)
    truth = fm._normalized_sign(fundamental_from_projections(scene.projection(0),
                                                             scene.projection(1)))
    assert np.max(np.abs(fm.sampson_distance(F, x0, x1))) < EXACT_PX
    assert np.linalg.matrix_rank(F, tol=1e-12) == 2
    # Same matrix up to sign and scale: the normalization is a unique representative.
    assert np.allclose(F, truth, atol=1e-8)


@pytest.mark.parametrize("method", ["linear", "lmeds", "ransac"])
def test_noisy_fundamental_fits_true_matches(scene, method):
    x0, x1 = _pooled(scene, scene.pixels)
    estimate = fm.estimate_fundamental(x0, x1, method=method, threshold_px=1.5)
    t0, t1 = _pooled(scene, scene.pixels_true)
    assert np.sqrt(np.mean(fm.sampson_distance(estimate.F, t0, t1)**2)) < NOISY_TRUE_MATCH_PX
    # The residual-based noise estimate is within 30% of the true 0.5 px.
    if method != "ransac":                  # RANSAC's threshold truncates the tails
        assert 0.35 < estimate.sigma_px < 0.65
    assert estimate.covariance.shape == (9, 9)
    # |F| = 1 is fixed: the scale direction F itself carries no variance.
    cov = estimate.covariance
    assert np.allclose(cov, cov.T, atol=1e-12 * np.abs(cov).max())
    assert np.linalg.norm(cov @ estimate.F.ravel()) < 1e-6 * np.linalg.norm(cov)


def test_lmeds_rejects_outliers(scene):
    x0, x1 = _pooled(scene, scene.pixels)
    rng = np.random.default_rng(11)
    bad = rng.random(len(x1)) < 0.25
    x1 = x1.copy()
    x1[bad] += rng.choice([-1, 1], (bad.sum(), 2)) * rng.uniform(10, 60, (bad.sum(), 2))
    estimate = fm.robust_fundamental(x0, x1, method="lmeds", seed=2)
    # At most 3 % of the labels wrong: an outlier moved along its epipolar line passes.
    assert np.mean(estimate.inliers == ~bad) > 0.97
    t0, t1 = _pooled(scene, scene.pixels_true)
    assert np.sqrt(np.mean(fm.sampson_distance(estimate.F, t0, t1)**2)) < NOISY_TRUE_MATCH_PX


def _verging_rig_matches(rng) -> tuple[np.ndarray, np.ndarray]:
    """Exact matches (60, 2) of a rig verging by 15 deg, camera 1 0.6 m behind and
    0.4 m right of camera 0: epipole ~850 px from the image centre, well determined."""
    K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    points = np.array([0, 0, 2.5]) + rng.uniform(-0.6, 0.6, (60, 3))
    R = poses.matrix_from_rotvec(np.radians([0, -15, 0]))
    t = -R @ np.array([0.4, 0.05, 0.6])
    h0, h1 = points @ K.T, (points @ R.T + t) @ K.T
    return h0[:, :2] / h0[:, 2:], h1[:, :2] / h1[:, 2:]


def _tangent_nees(dF: np.ndarray, covariance: np.ndarray) -> float:
    """dF^T C^+ dF on C's 7-dimensional range (C (9, 9) of rank 7)."""
    values, vectors = np.linalg.eigh(covariance)
    return float(np.sum((vectors[:, -7:].T @ dF)**2 / values[-7:]))


#: Monte Carlo of F's covariance: 60 noise draws at 0.5 px.  The normalized error
#: dF^T C^-1 dF of a consistent first-order covariance is chi2(7): mean 7, and the
#: mean of 60 draws has a standard deviation of sqrt(14 / 60) = 0.48, so [5, 9] is
#: about 4 sigma (7.1 observed).  A covariance 2x too small or too large gives 14 or
#: 3.5.  The scatter along the 3 main predicted directions: variance ratio in
#: [0.5, 2] (each estimated from 60 draws: relative sigma 0.18; 0.87-1.23 observed).
COVARIANCE_DRAWS, NEES_RANGE, DIRECTION_RATIO = 60, (5.0, 9.0), (0.5, 2.0)


def test_covariance_predicts_scatter():
    """Predicted first-order covariance of F vs its Monte Carlo scatter, on a rig whose
    epipoles are well determined (the linear regime the covariance describes)."""
    exact0, exact1 = _verging_rig_matches(np.random.default_rng(0))
    truth = fm.eight_point(exact0, exact1)
    nees, errors, covariances = [], [], []
    for draw in range(COVARIANCE_DRAWS):
        noise = np.random.default_rng(100 + draw)
        estimate = fm.estimate_fundamental(exact0 + noise.normal(scale=0.5, size=exact0.shape),
                                           exact1 + noise.normal(scale=0.5, size=exact1.shape),
                                           method="linear")
        dF = (estimate.F * np.sign(estimate.F.ravel() @ truth.ravel()) - truth).ravel()
        nees.append(_tangent_nees(dF, estimate.covariance))
        errors.append(dF)
        covariances.append(estimate.covariance)
    assert NEES_RANGE[0] < np.mean(nees) < NEES_RANGE[1]
    values, vectors = np.linalg.eigh(np.mean(covariances, axis=0))
    ratios = np.var(np.array(errors) @ vectors[:, -3:], axis=0) / values[-3:]
    assert np.all((DIRECTION_RATIO[0] < ratios) & (ratios < DIRECTION_RATIO[1])), ratios


#: Two starts of the refinement reach the same minimum: F to 1e-3 (unit norm; the
#: valley along the far epipole is so flat that 2e-4 apart the cost differs by
#: 1e-9 of itself), and costs (px^2) that no statistic can tell apart: they differ by less
#: than 1e-3 of one noise variance, against the cost's own sampling spread of
#: sqrt(2 * (80 - 7)) ~ 12 variances for the 80 pooled matches.  Where in that flat valley
#: the solver stops depends on the BLAS kernel's rounding (~1e-5 variances apart between
#: OpenBLAS kernels), so no tighter bound is a property of the problem.  Before the
#: refinement worked in Hartley-normalized coordinates, the default nearly parallel rig
#: (epipoles ~1.6e4 px away, Jacobian condition ~4e6) stopped 0.17 apart in F, which made the
#: Monte Carlo spread of F several times its predicted covariance (issue 10).
SAME_MINIMUM_F, SAME_MINIMUM_CHI2 = 1e-3, 1e-3


def test_refinement_converges_from_any_start():
    noise_px = 0.1
    scene = make_scene(positions=2, points=40, noise_px=noise_px, seed=5, noise_seed=200)
    x0, x1 = _pooled(scene, scene.pixels)
    exact = fm.refine_fundamental(fm.eight_point(*_pooled(scene, scene.pixels_true)),
                                  *_pooled(scene, scene.pixels_true)).F
    from_truth = fm.refine_fundamental(exact, x0, x1)
    from_linear = fm.estimate_fundamental(x0, x1, method="linear")
    aligned = from_truth.F * np.sign(np.sum(from_truth.F * from_linear.F))
    assert np.linalg.norm(aligned - from_linear.F) < SAME_MINIMUM_F
    costs = [np.sum(fm.sampson_distance(e.F, x0, x1)**2) for e in (from_truth, from_linear)]
    assert abs(costs[0] - costs[1]) < SAME_MINIMUM_CHI2 * noise_px**2, costs


@pytest.mark.parametrize("kind", ["virtual", "real", "canonical"])
def test_projective_cameras_reproduce_matches(kind):
    scene = make_scene(positions=2, points=30, noise_px=0.0, seed=6)
    x0, x1 = _pooled(scene, scene.pixels_true)
    F = fm.eight_point(x0, x1)
    basis = {"virtual": lambda: fm.virtual_basis(F, scene.image_size, scene.image_size),
             "real": lambda: fm.real_basis(F, x0, x1),
             "canonical": fm.canonical_basis}[kind]()
    P0, P1 = fm.projective_cameras(F, basis, image_size0=scene.image_size,
                                   image_size1=scene.image_size)
    reconstruction = pr.projective_reconstruction(x0, x1, P0, P1)
    assert np.max(np.abs(pr.project_homogeneous(P0, reconstruction.points) - x0)) < EXACT_PX
    assert np.max(np.abs(pr.project_homogeneous(P1, reconstruction.points) - x1)) < EXACT_PX
    if kind != "canonical":            # seed 000 eq. 3: P_j E_i ~ m_ij
        E = fm.CANONICAL_BASIS.T
        assert np.allclose(pr.project_homogeneous(P0, E), basis.points0, atol=1e-6)
        assert np.allclose(pr.project_homogeneous(P1, E), basis.points1, atol=1e-6)


def test_matches_file_round_trip(tmp_path):
    scene = make_scene(positions=2, points=10, seed=7)
    path = tmp_path / "m.vnl"
    path.write_text(matches_text(scene))
    matches = pr.read_matches(path)
    stereo = matches.stereo(1)
    assert np.allclose(stereo.x1, scene.pixels[1, 1], atol=1e-6)
    path.write_text(pr.format_matches(matches))
    assert np.array_equal(pr.read_matches(path).point, matches.point)


BAD_FILES = [
    ("1 0 3 1 2\n", FileFormatError, ":1: data before the header"),
    ("# position camera point x\n0 0 1 2\n", FileFormatError, "lacks column"),
    ("# position camera point x y\n0 2 1 2 3\n", FileFormatError, "field 'camera'"),
    ("# position camera point x y\n0 0 1 2 nan\n", FileFormatError, "field 'y'"),
    ("# position camera point x y\n0 0 1 2 zz\n", FileFormatError, ":2: field 'y'"),
    ("# position camera point x y\n0 0 1 2\n", FileFormatError, "4 fields"),
    ("# position camera point x y\n0 0 1 2 3\n0 0 1 2 3\n", FileFormatError, "twice"),
    ("# position camera point x y\n", FileFormatError, "no matches"),
]


@pytest.mark.parametrize("text, error, message", BAD_FILES)
def test_bad_matches_files(tmp_path, text, error, message):
    path = tmp_path / "bad.vnl"
    path.write_text(text)
    with pytest.raises(error, match=message):
        pr.read_matches(path)


def test_missing_file_names_it(tmp_path):
    with pytest.raises(InputError, match="missing.vnl"):
        pr.read_matches(tmp_path / "missing.vnl")


GOOD = np.random.default_rng(0).uniform(0, 600, (12, 2))
BAD_ARGUMENTS = [
    (lambda: fm.eight_point(GOOD[:7], GOOD[:7]), InputError, "x0: needs at least 8"),
    (lambda: fm.eight_point(GOOD, GOOD[:10]), InputError, "x1: has 10 rows"),
    (lambda: fm.eight_point(GOOD[:, :1], GOOD), InputError, r"x0: must have shape \(N, 2\)"),
    (lambda: fm.eight_point(np.where(GOOD > 300, np.nan, GOOD), GOOD), InputError, "NaN"),
    (lambda: fm.robust_fundamental(GOOD, GOOD, method="mlesac"), InputError, "method"),
    (lambda: fm.robust_fundamental(GOOD, GOOD, outlier_fraction=1.0), InputError,
     "outlier_fraction"),
    (lambda: fm.refine_fundamental(np.eye(3), GOOD, GOOD, distance="l1"), InputError,
     "distance"),
    (lambda: fm.canonical_cameras(np.eye(2)), InputError, "F: must have shape"),
    (lambda: pr.projective_reconstruction(GOOD, GOOD, np.eye(3), np.eye(3, 4)), InputError,
     "P0"),
]


@pytest.mark.parametrize("call, error, message", BAD_ARGUMENTS)
def test_bad_arguments(call, error, message):
    with pytest.raises(error, match=message):
        call()
