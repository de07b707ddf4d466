"""One robust estimator for every model of recon: LMedS or RANSAC over minimal
subsamples drawn from image buckets (Faugeras et al. 1995, seed 000 §2.4.1, eq. 5-6).

The model is an argument, as in COLMAP's one templated RANSAC
(src/colmap/optim/ransac.h): anything with

    sample_size                    p of eq. 6, the data of a minimal subsample
    fit(sample (p,) int)           the models of that subsample: a list, empty when
                                   it is degenerate (counted, never scored)
    squared_errors(model)          (N,) squared residual of every datum

is searched by `search`, which draws `draws` bucketed subsamples and keeps the
model of least score: the median of the squared errors (LMedS, eq. 5) or a
RANSAC inlier count (`ransac_score`).  A BatchEstimator, which also fits and
scores a stack of subsamples at once, is evaluated by chunks: the same draws,
faster.  Then `lmeds_inlier_bound` gives Rousseeuw's
robust bound on the residuals (LMedS), or the caller's threshold does (RANSAC).

Users: the fundamental matrix (recon.weak.fundamental, 8 matches), the collineation
between two projective reconstructions (recon.weak.devernay.collineation, 5 points)
and the projective basis of a block of views (recon.stratified.projective, 5 tracks).
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable, NamedTuple, Protocol, Sequence

import numpy as np

#: Rousseeuw's consistency factor: median |r| of N(0, 1) is 1/1.4826.
MAD_TO_SIGMA = 1.4826
#: Inliers of LMedS: |r| below 2.5 robust sigmas (Rousseeuw & Leroy; Zhang 1998 §4).
LMEDS_INLIER_SIGMAS = 2.5


class Estimator(Protocol):
    """A model for `search` (module doc)."""

    sample_size: int

    def fit(self, sample: np.ndarray) -> Sequence[object]:
        """Models of the minimal subsample `sample` (p,) of data indices; [] if degenerate."""

    def squared_errors(self, model: object) -> np.ndarray:
        """(N,) squared residual of every datum under `model`."""


class BatchEstimator(Estimator, Protocol):
    """An Estimator that also fits and scores many subsamples at once (for speed:
    the same models and errors as fit / squared_errors, row by row)."""

    def fit_batch(self, samples: np.ndarray) -> tuple[np.ndarray, list]:
        """valid (D,) bool for subsamples (D, p), and one model per valid row, in order."""

    def squared_errors_batch(self, models: list) -> np.ndarray:
        """(M, N) squared residuals of every datum under each of M models."""


#: Subsamples a BatchEstimator fits and scores at once (bounds the (chunk, N) errors).
_BATCH = 256


class Hypothesis(NamedTuple):
    """The best model of a search: model, sample (p,) it was fitted to, squared
    (N,) its squared errors, score (the search's, lower is better)."""

    model: object
    sample: np.ndarray
    squared: np.ndarray
    score: float


class Search(NamedTuple):
    """Result of `search`: best Hypothesis (None if every subsample was degenerate),
    draws (subsamples drawn), degenerate (of them, with no model), seconds (wall
    clock of the loop, for throughput benchmarks), ranked (the `keep` best
    Hypotheses, best first; ranked[0] is best)."""

    best: Hypothesis | None
    draws: int
    degenerate: int
    seconds: float
    ranked: tuple = ()


def lmeds_score(squared: np.ndarray) -> float:
    """Seed 000 eq. 5: the median of the squared residuals (N,)."""
    return float(np.median(squared))


def ransac_score(squared: np.ndarray, threshold: float) -> float:
    """Minus the inliers (squared (N,) below threshold^2); among ties, the smaller
    inlier residual wins (an MSAC-like tie-break that keeps the score in (-n-1, -n])."""
    inside = squared < threshold**2
    return -float(np.sum(inside)) + float(np.sum(squared[inside])) / (
        threshold**2 * (len(squared) + 1))


def subsample_count(*, sample_size: int, outlier_fraction: float, confidence: float) -> int:
    """Seed 000 eq. 6 with N = 2 images: m such that P = 1 - (1 - (1-eps)^p)^m.

    sample_size p (a subsample across N images is (N - 1) p 2-view matches: pass
    that), outlier_fraction eps in [0, 1), confidence P in (0, 1).
    """
    good = (1.0 - outlier_fraction)**sample_size
    if good >= 1.0:
        return 1
    return max(1, math.ceil(math.log(1.0 - confidence) / math.log(1.0 - good)))


def bucket_indices(points: np.ndarray, *, buckets: int) -> list[np.ndarray]:
    """Indices of points (N, 2) in each non-empty cell of a buckets x buckets grid
    over their bounding box (seed 000 §2.4.1)."""
    low, high = points.min(axis=0), points.max(axis=0)
    cell = np.floor((points - low) / np.maximum(high - low, 1e-12) * buckets)
    cell = np.clip(cell, 0, buckets - 1).astype(int)
    keys = cell[:, 1] * buckets + cell[:, 0]
    return [np.flatnonzero(keys == key) for key in np.unique(keys)]


def draw_bucketed(groups: list[np.ndarray], sample_size: int,
                  rng: np.random.Generator) -> np.ndarray:
    """`sample_size` indices from as many different buckets, each bucket chosen with
    probability proportional to its population (Zhang et al. 1995 §3.4); plain
    uniform draws when there are too few non-empty buckets."""
    if len(groups) < sample_size:
        return rng.choice(np.concatenate(groups), sample_size, replace=False)
    sizes = np.array([len(g) for g in groups], dtype=float)
    chosen = rng.choice(len(groups), sample_size, replace=False, p=sizes / sizes.sum())
    # groups[c][rng.integers(0, len)] is the draw of rng.choice(groups[c]) (numpy's
    # Generator.choice of one element), at a quarter of its cost.
    return np.array([groups[c][rng.integers(0, len(groups[c]))] for c in chosen])


def search(estimator: Estimator, groups: list[np.ndarray], *, draws: int,
           rng: np.random.Generator,
           score: Callable[[np.ndarray], float] = lmeds_score, keep: int = 1) -> Search:
    """The model of least `score` over `draws` subsamples drawn from `groups` (lists
    of data indices, e.g. bucket_indices) by draw_bucketed with `rng`; a
    BatchEstimator is fitted and scored by chunks of subsamples.  keep: how many of
    the best models Search.ranked holds (for a caller that refines a few before
    choosing, as a locally optimized LMedS does: the best minimal-sample score is
    not always the best refined model).

    A later model displaces a kept one only with a strictly lower score, so the same
    rng state gives the same result.  Returns Search.
    """
    ranked: list[Hypothesis] = []
    degenerate = 0
    start = time.perf_counter()
    samples = [draw_bucketed(groups, estimator.sample_size, rng) for _ in range(draws)]
    for sample, fitted in _hypotheses(estimator, samples):
        if not fitted:
            degenerate += 1
            continue
        for model, squared in fitted:
            value = score(squared)
            if len(ranked) < keep or value < ranked[-1].score:
                # Insert after every equal score: earlier models win ties.
                at = sum(1 for h in ranked if h.score <= value)
                ranked.insert(at, Hypothesis(model, sample, squared, value))
                del ranked[keep:]
    return Search(ranked[0] if ranked else None, draws, degenerate,
                  time.perf_counter() - start, tuple(ranked))


def _hypotheses(estimator: Estimator, samples: list[np.ndarray]):
    """(sample, [(model, squared errors (N,))]) of each subsample, in order."""
    if not hasattr(estimator, "fit_batch"):
        for sample in samples:
            yield sample, [(model, estimator.squared_errors(model))
                           for model in estimator.fit(sample)]
        return
    for first in range(0, len(samples), _BATCH):
        chunk = np.array(samples[first:first + _BATCH])
        valid, models = estimator.fit_batch(chunk)
        rows = iter(zip(models, estimator.squared_errors_batch(models) if models else []))
        for sample, fitted in zip(chunk, valid):
            yield sample, [next(rows)] if fitted else []


def lmeds_inlier_bound(median_squared: float, *, count: int, num_params: int,
                       sigmas: float = LMEDS_INLIER_SIGMAS) -> float:
    """The largest inlier residual of LMedS: `sigmas` robust standard deviations,
    Rousseeuw's 1.4826 sqrt(median r^2) with its small-sample correction
    1 + 5 / (count - num_params) (same units as the residuals)."""
    sigma = MAD_TO_SIGMA * (1 + 5 / max(count - num_params, 1)) * math.sqrt(median_squared)
    return sigmas * max(sigma, 1e-12)


def lmeds_inliers(squared: np.ndarray, *, num_params: int,
                  sigmas: float = LMEDS_INLIER_SIGMAS) -> np.ndarray:
    """(N,) bool: squared residuals (N,) within lmeds_inlier_bound of their own median."""
    bound = lmeds_inlier_bound(float(np.median(squared)), count=len(squared),
                               num_params=num_params, sigmas=sigmas)
    return squared <= bound**2


@dataclasses.dataclass(frozen=True)
class Method:
    """A robust estimator by name (METHODS): how `search` scores a model and how the
    inliers of the best one are then chosen.

    score(squared (N,), threshold) -> float, lower is better
    inliers(squared (N,), threshold, num_params) -> (N,) bool
    (threshold: RANSAC's inlier distance, in the residuals' units; unused by LMedS)
    """

    score: Callable[[np.ndarray, float], float]
    inliers: Callable[[np.ndarray, float, int], np.ndarray]


#: The robust estimators: LMedS (seed 000 eq. 5) and RANSAC (inlier count).
METHODS: dict[str, Method] = {
    "lmeds": Method(score=lambda squared, _: lmeds_score(squared),
                    inliers=lambda squared, _, num_params: lmeds_inliers(
                        squared, num_params=num_params)),
    "ransac": Method(score=ransac_score,
                     inliers=lambda squared, threshold, _: squared < threshold**2),
}
