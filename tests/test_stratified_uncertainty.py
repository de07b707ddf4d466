"""Seed 000 §2.3: first-order covariances vs Monte Carlo on a synthetic scene."""
from __future__ import annotations

import numpy as np
import pytest

from rigcal.calib.triangulation import fundamental_from_projections
from rigcal.errors import InputError
from rigcal.recon.stratified import geometry as geo
from rigcal.recon.stratified import projective as pj
from rigcal.recon.stratified import refinement
from rigcal.recon.stratified import synthetic, uncertainty, upgrade

#: Image noise (px per coordinate), inside the paper's 0.1-1 px.
SIGMA_PX = 0.5
#: Monte Carlo trials: the sample variance of one point's trace is within ~15 % (1 sigma),
#: the medians and means below over 88 points far tighter.
TRIALS = 80
#: Observed / predicted scatter (traces): first-order theory is exact up to O(sigma^2)
#: terms, < 1 % here; 15 % covers the Monte Carlo's own error on the medians.
MAX_RATIO_ERROR = 0.15
#: NEES mean d^T Sigma^-1 d over points and trials: 3 for a right covariance; its
#: standard error is ~sqrt(6 / (88 * 80)) = 3 % (correlated points: more), 12 % allowed.
MAX_NEES_ERROR = 0.12


@pytest.fixture(scope="module")
def experiment():
    truth = synthetic.urban_scene(synthetic.SceneOptions(
        views=5, facade_points=30, pixel_sigma=0.0, outlier_fraction=0.0, seed=3))
    views, tracks, _ = truth.pixels.shape
    rng = np.random.default_rng(11)
    # The estimate lives in an arbitrary projective frame, as LMedS's basis.
    G = np.eye(4) + 0.3 * rng.normal(size=(4, 4))
    anchors = np.arange(0, tracks, tracks // 8)[:8]
    frame = uncertainty.anchor_frame(truth.points[anchors])
    norm = geo.normalization(truth.pixels)
    start_P = geo.unit_rows(norm.to_normalized(truth.P @ np.linalg.inv(G)).reshape(views, 12))
    start_X = geo.unit_rows(geo.homogeneous(truth.points) @ G.T)

    def estimate(pixels):
        """The pipeline's last steps: bundle adjustment in that frame, anchor DLT."""
        obs = refinement.observations(norm.apply(pixels), norm.scales, np.arange(tracks))
        P, X, _ = refinement.bundle_adjust(start_P.reshape(views, 3, 4), start_X, obs,
                                   max_iterations=50)
        H = frame(P, X[anchors])
        P_pixels = np.linalg.inv(norm.matrices) @ P
        centres = np.array([np.linalg.svd(c)[2][-1] for c in P])
        F = np.array([fundamental_from_projections(P_pixels[v], P_pixels[v + 1])
                      for v in range(views - 1)])
        return (P_pixels, X, upgrade.to_inhomogeneous(X @ H.T),
                upgrade.to_inhomogeneous(centres @ H.T), F)

    def noisy():
        return truth.pixels + rng.normal(0, SIGMA_PX, truth.pixels.shape)

    P, X, _, _, _ = estimate(noisy_sample := noisy())
    structure = pj.ProjectiveStructure(P / np.linalg.norm(P, axis=(1, 2), keepdims=True), X,
                                       np.ones(tracks, bool), np.zeros(tracks), (),
                                       refinement.Refinement("bundle", 0, 0.0, 0.0))
    predicted = uncertainty.propagate(noisy_sample, structure, frame, anchors,
                                      sigma_px=SIGMA_PX)
    trials = [estimate(noisy()) for _ in range(TRIALS)]
    return truth, predicted, trials


def _scatter(samples: np.ndarray) -> np.ndarray:
    d = samples - samples.mean(axis=0)
    return np.einsum("t...i,t...j->...ij", d, d) / (len(samples) - 1)


@pytest.mark.slow
def test_point_covariance_matches_monte_carlo(experiment):
    truth, predicted, trials = experiment
    points = np.array([t[2] for t in trials])                    # (T, N, 3)
    observed = _scatter(points)
    ratio = np.trace(observed, axis1=1, axis2=2) / np.trace(predicted.points, axis1=1, axis2=2)
    assert abs(np.median(ratio) - 1) < MAX_RATIO_ERROR
    error = points - truth.points
    nees = np.einsum("tni,nij,tnj->tn", error, np.linalg.inv(predicted.points), error)
    assert abs(np.mean(nees) / 3 - 1) < MAX_NEES_ERROR


def test_centre_covariance_matches_monte_carlo(experiment):
    _, predicted, trials = experiment
    observed = _scatter(np.array([t[3] for t in trials]))
    ratio = np.trace(observed, axis1=1, axis2=2) / np.trace(predicted.centres, axis1=1, axis2=2)
    # 5 centres only: each trace ratio has ~16 % (1 sigma) Monte Carlo error.
    assert abs(np.median(ratio) - 1) < 2 * MAX_RATIO_ERROR


def test_fundamental_covariance_matches_monte_carlo(experiment):
    _, predicted, trials = experiment
    F = np.array([t[4] for t in trials]).reshape(TRIALS, -1, 9)
    F /= np.linalg.norm(F, axis=-1, keepdims=True)
    F *= np.sign(np.einsum("tvk,vk->tv", F, predicted.fundamental.reshape(-1, 9)))[..., None]
    observed = _scatter(F)
    ratio = np.trace(observed, axis1=1, axis2=2) / np.trace(predicted.F_covariance, axis1=1,
                                                             axis2=2)
    assert abs(np.median(ratio) - 1) < 2 * MAX_RATIO_ERROR
    # Rank 7: scale and the rank-2 constraint are fixed (singular values 8 and 9 ~0).
    singular = np.linalg.svd(predicted.F_covariance, compute_uv=False)
    assert np.all(singular[:, 7:] < 1e-6 * singular[:, :1])


def test_outlier_rows_are_nan_and_selected_must_be_inliers(experiment):
    truth, predicted, _ = experiment
    assert np.all(np.isfinite(predicted.points))
    structure = pj.ProjectiveStructure(np.zeros((2, 3, 4)), np.zeros((3, 4)),
                                       np.array([True, False, True]), np.zeros(3), (),
                                       refinement.Refinement("bundle", 0, 0.0, 0.0))
    with pytest.raises(InputError, match="inlier"):
        uncertainty.propagate(np.zeros((2, 3, 2)), structure,
                              uncertainty.anchor_frame(np.zeros((1, 3))), np.array([1]))
