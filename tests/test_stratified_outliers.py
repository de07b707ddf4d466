"""Outliers per observation in the stratified pipeline (observations.py): a wrong
image point is left out and its track kept from its other views."""
from __future__ import annotations

import numpy as np
import pytest

from bench import stratified as bench_stratified
from rigcal.errors import InputError
from rigcal.recon.stratified import geometry as geo
from rigcal.recon.stratified import observations as ob
from rigcal.recon.stratified import projective as pj
from rigcal.recon.stratified import synthetic

#: Issue 23's targets on the urban scene with 10 % of the observations wrong: share
#: of the points reconstructed, and the median 3-D error over the outlier-free twin's.
MIN_RECONSTRUCTED = 0.95
MAX_ERROR_RATIO = 1.5
#: Clean observations the 1e-3 false-alarm test may leave out of ~950 (~1 expected).
MAX_CLEAN_FLAGGED = 4


def _scene(seed: int, wrong: float = 0.1):
    return synthetic.urban_scene(synthetic.SceneOptions(
        views=6, seed=seed, outlier_fraction=0.0, wrong_observations=wrong))


def test_wrong_observations_are_what_the_scene_says():
    wrong, clean = _scene(0), _scene(0, wrong=0.0)
    moved = np.linalg.norm(wrong.pixels - clean.pixels, axis=-1) > 0
    assert np.array_equal(moved, wrong.outlier_observations)
    assert 0.07 < wrong.outlier_observations.mean() < 0.13
    assert np.array_equal(wrong.outlier_tracks, moved.any(axis=0))


@pytest.mark.parametrize("seed", [0, 1])
def test_judge_finds_every_wrong_observation_with_the_true_cameras(seed):
    scene = _scene(seed)
    norm = geo.normalization(scene.pixels)
    seen = np.isfinite(scene.pixels[..., 0])
    verdict = ob.judge(norm.to_normalized(scene.P), norm.apply(scene.pixels), norm.scales, seen)
    assert not np.any(verdict.inliers & scene.outlier_observations)
    assert np.sum(seen & ~verdict.inliers & ~scene.outlier_observations) <= MAX_CLEAN_FLAGGED
    # Several wrong in one track (11 % of them here) still leave the track.
    assert np.all(verdict.inliers.sum(axis=0) >= 2)
    assert verdict.sigma_px == pytest.approx(0.5, rel=0.1)


def test_studentized_residuals_are_chi2_with_the_true_cameras():
    scene = _scene(2, wrong=0.0)
    norm = geo.normalization(scene.pixels)
    seen = np.isfinite(scene.pixels[..., 0])
    fitted = ob.fit(norm.to_normalized(scene.P), norm.apply(scene.pixels), norm.scales, seen)
    q = fitted.q[seen] / 0.5**2
    assert np.all(fitted.dof[seen] == 2)
    assert np.median(q) == pytest.approx(2 * np.log(2), rel=0.15)   # chi^2(2)'s median
    assert np.mean(q > -2 * np.log(1e-3)) < 5e-3


@pytest.mark.slow
def test_ten_percent_wrong_observations_meet_the_targets():
    case = bench_stratified.outlier_case(0)
    assert case.reconstructed >= MIN_RECONSTRUCTED * case.points
    assert case.flagged == case.wrong and case.clean_flagged <= MAX_CLEAN_FLAGGED
    assert case.median_error <= MAX_ERROR_RATIO * case.clean_median_error


def test_a_view_whose_observations_are_mostly_left_out_is_refused():
    kept = np.ones((3, 20), bool)
    kept[2, :12] = False
    with pytest.raises(InputError, match="view 2: 40%"):
        pj._checked_views(kept, np.ones((3, 20), bool), pj.ProjectiveOptions())


@pytest.mark.slow
@pytest.mark.parametrize("min_block_tracks", [5, 12, 25, 40, 60])
def test_every_block_size_glues_or_is_refused(min_block_tracks):
    # Building A in views 0-4, B in 2-7: the block size decides how many blocks.
    scene = synthetic.urban_scene(synthetic.SceneOptions(
        views=8, facade_points=30, visibility="two-groups", overlap=3, seed=5))
    options = pj.ProjectiveOptions(max_draws=80, max_iterations=80, rejection_rounds=2,
                                   min_block_tracks=min_block_tracks)
    try:
        result = pj.projective_structure(scene.pixels, options=options)
    except InputError as error:
        assert "block" in str(error) or "views" in str(error)
        return
    inliers = result.inliers
    from rigcal.recon.stratified import upgrade
    H = upgrade.euclidean_from_anchors(result.points[inliers], scene.points[inliers])
    X = upgrade.to_inhomogeneous((H @ result.points[inliers].T).T)
    radius = np.sqrt(np.mean(np.sum((scene.points - scene.points.mean(0))**2, axis=1)))
    assert np.sqrt(np.mean(np.sum((X - scene.points[inliers])**2, axis=1))) < 0.01 * radius


def test_studentized_residuals_are_the_pseudo_inverse_form():
    """observations._studentized's closed form against a batched eigh: full-rank,
    rank-1 (a kept observation its own track fixes) and zero covariances."""
    from rigcal.recon.stratified.observations import _RANK_TOLERANCE, _studentized
    rng = np.random.default_rng(0)
    A = rng.normal(size=(400, 2, 2))
    M = A @ A.transpose(0, 2, 1)
    v = rng.normal(size=(100, 2))
    M[:100] = v[:, :, None] * v[:, None, :]
    M[100:120], M[120:140] = 0.0, np.diag([2.0, 0.0])
    r = rng.normal(size=(400, 2))
    values, vectors = np.linalg.eigh(M)
    rank = values > _RANK_TOLERANCE
    along = np.matmul(vectors.transpose(0, 2, 1), r[..., None])[..., 0]
    expected = np.sum(np.where(rank, along**2 / np.where(rank, values, 1.0), 0.0), axis=1)
    q, dof = _studentized(M, r)
    np.testing.assert_array_equal(dof, rank.sum(axis=1))
    # rounding of the two eigen-solutions, relative to q's scale
    np.testing.assert_allclose(q, expected, rtol=1e-8, atol=1e-8)
