"""recon.robust: the one LMedS / RANSAC search, on a model small enough to check by hand
(a 2-D line through two points, with gross outliers)."""
from __future__ import annotations

import numpy as np
import pytest

from rigcal.recon import robust

#: Inlier noise of the line's points (units of y) and the error allowed on its slope.
NOISE, SLOPE_TOLERANCE = 0.01, 0.01
#: Share of the true inliers kept (2.5 robust sigmas or 3 sigmas keep ~99 %).
MIN_RECALL = 0.95


class LineModel:
    """y = a x + b from 2 points; squared vertical residuals."""

    sample_size = 2

    def __init__(self, points: np.ndarray):
        self.points = points

    def fit(self, sample):
        (x0, y0), (x1, y1) = self.points[sample]
        if abs(x1 - x0) < 1e-12:
            return []                          # a vertical pair: degenerate
        a = (y1 - y0) / (x1 - x0)
        return [(a, y0 - a * x0)]

    def squared_errors(self, model):
        a, b = model
        return (self.points[:, 1] - (a * self.points[:, 0] + b))**2


def _points(seed: int, outliers: int = 30):
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, 1, 100)
    y = 2.0 * x + 0.5 + rng.normal(scale=NOISE, size=100)
    y[:outliers] = rng.uniform(-3, 3, outliers)
    return np.column_stack([x, y]), np.arange(100) >= outliers


@pytest.mark.parametrize("method", list(robust.METHODS))
def test_search_finds_the_line_and_its_inliers(method):
    points, truth = _points(1)
    chosen = robust.METHODS[method]
    found = robust.search(LineModel(points), robust.bucket_indices(points, buckets=4),
                          draws=200, rng=np.random.default_rng(0),
                          score=lambda squared: chosen.score(squared, 3 * NOISE))
    a, _ = found.best.model
    assert abs(a - 2.0) < SLOPE_TOLERANCE
    inliers = chosen.inliers(found.best.squared, 3 * NOISE, 2)
    assert np.mean(inliers[truth]) > MIN_RECALL
    assert np.sum(inliers & ~truth) <= 1       # an outlier may fall on the line
    assert found.draws == 200 and found.degenerate == 0


def test_same_rng_same_result_and_degenerate_samples_are_counted():
    points, _ = _points(2)
    points[:, 0] = np.round(points[:, 0] * 4) / 4      # many equal x: vertical pairs
    runs = [robust.search(LineModel(points), [np.arange(100)], draws=50,
                          rng=np.random.default_rng(5)) for _ in range(2)]
    assert runs[0].best.model == runs[1].best.model
    assert np.array_equal(runs[0].best.sample, runs[1].best.sample)
    assert 0 < runs[0].degenerate < 50


def test_all_degenerate_gives_no_model():
    points = np.column_stack([np.ones(10), np.arange(10.0)])
    found = robust.search(LineModel(points), [np.arange(10)], draws=5,
                          rng=np.random.default_rng(0))
    assert found.best is None and found.degenerate == 5


def test_subsample_count_is_eq_6():
    # Seed 000 §2.4.1: eps 15 %, P 0.99, p = 5 points over N = 10 images -> m = 6907.
    assert robust.subsample_count(sample_size=9 * 5, outlier_fraction=0.15,
                                  confidence=0.99) == 6907
    assert robust.subsample_count(sample_size=8, outlier_fraction=0.0, confidence=0.99) == 1


def test_bucketed_draws_come_from_different_buckets():
    points = np.random.default_rng(3).uniform(0, 1, (400, 2))
    groups = robust.bucket_indices(points, buckets=4)
    assert len(groups) == 16
    bucket_of = np.empty(400, int)
    for k, group in enumerate(groups):
        bucket_of[group] = k
    rng = np.random.default_rng(0)
    for _ in range(20):
        sample = robust.draw_bucketed(groups, 8, rng)
        assert len(set(bucket_of[sample])) == 8


def test_bucketed_draws_are_those_of_generator_choice():
    """draw_bucketed's element draws equal rng.choice(group): the subsamples (so every
    LMedS result) stay those of the seeds' earlier runs."""
    points = np.random.default_rng(4).uniform(0, 1, (300, 2))
    groups = robust.bucket_indices(points, buckets=4)
    fast, reference = np.random.default_rng(9), np.random.default_rng(9)
    sizes = np.array([len(g) for g in groups], dtype=float)
    for _ in range(50):
        chosen = reference.choice(len(groups), 5, replace=False, p=sizes / sizes.sum())
        expected = np.array([reference.choice(groups[c]) for c in chosen])
        assert np.array_equal(robust.draw_bucketed(groups, 5, fast), expected)


def test_lmeds_inliers_use_rousseeuws_bound():
    squared = np.r_[np.full(50, 1.0), np.full(10, 100.0)]
    bound = robust.lmeds_inlier_bound(1.0, count=60, num_params=2)
    assert bound == pytest.approx(2.5 * 1.4826 * (1 + 5 / 58))
    assert np.array_equal(robust.lmeds_inliers(squared, num_params=2), squared < 50)
