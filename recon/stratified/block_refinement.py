"""Refining one block of views before it is glued (Faugeras et al. 1995, seed 000
§2.4; projective.py step 4): a locally optimized LMedS.  The best few LMedS bases
of the block are each bundle-adjusted on the observations judged inliers
(observations.judge), judged again and adjusted again, and the block whose
refined residuals are smallest in its worst view is kept.

The LMedS cameras rest on the few tracks seen in all the block's views and on five
noisy basis points: gluing them unrefined left fountain-P11's bundle adjustment in
a wrong minimum, and the best LMedS score of the VGG house's block 5..8 refined
into one (3-5 px in views 7 and 8) for 2 of 3 seeds (bench_stratified).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from rigcal.recon.stratified import observations as ob
from rigcal.recon.stratified.refinement import bundle_adjust, observations

if TYPE_CHECKING:
    from rigcal.recon.stratified.projective import ProjectiveOptions


def masked(xn: np.ndarray, kept: np.ndarray) -> np.ndarray:
    """xn (V, N, 2) with NaN where kept (V, N) is False (the observations left out)."""
    return np.where(kept[..., None], xn, np.nan)


def usable_tracks(verdict: ob.Verdict) -> np.ndarray:
    """(N,) tracks of a verdict with >= 2 kept observations."""
    return verdict.inliers.sum(axis=0) >= 2


#: Bundle adjustments of a block at most, each after judging its observations again
#: (a poor LMedS start took up to 6 on the VGG house's block 5..8 to settle).
_BLOCK_ROUNDS = 6
#: The outlier test's slack (observations.judge) before each adjustment of a block:
#: wide at first, so that a poor start keeps enough of the views it fits badly to
#: correct them (the VGG house's block 5..8 settled in 5-6 rounds without it).
_SLACKS = (16.0, 4.0, 1.0)
#: Adjustments of each of a block's best LMedS bases before the best is chosen (and
#: refined on): the VGG house's block 5..8 told right from wrong minima after 2-3.
_TRIAL_ROUNDS = 3


def refine_block(P: np.ndarray, xn: np.ndarray, scales: np.ndarray,
                 options: ProjectiveOptions, *, rounds: int = _BLOCK_ROUNDS
                 ) -> tuple[np.ndarray, ob.Verdict]:
    """Bundle adjustment of one block before it is glued: P (B, 3, 4) LMedS cameras,
    xn (B, N, 2), scales (B,).  Every observation of the tracks seen >= 2 times in
    the block is judged (observations.judge), the kept ones refine the cameras, and
    the judging and refinement are repeated with the better cameras.  The LMedS
    cameras rest on the few tracks seen in all the block's views and on five noisy
    basis points; gluing them unrefined left fountain-P11's bundle adjustment in a
    wrong minimum (bench_stratified fountain).  Stops when the kept set is stable,
    or after `rounds` adjustments.  -> (P, Verdict of the refined P)."""
    seen = np.all(np.isfinite(xn), axis=-1)
    candidates = seen & (seen.sum(axis=0) >= 2)[None]
    verdict = ob.judge(P, xn, scales, candidates, false_alarm=options.false_alarm,
                       slack=_SLACKS[0])
    for round_ in range(rounds):
        tracks = np.flatnonzero(usable_tracks(verdict))
        if len(tracks) < options.min_block_tracks:
            break
        P, _, _ = bundle_adjust(P, ob.fit(P, xn, scales, verdict.inliers).points[tracks],
                                observations(masked(xn, verdict.inliers), scales, tracks),
                                max_iterations=options.max_iterations)
        P = P / np.linalg.norm(P, axis=(1, 2), keepdims=True)
        slack = _SLACKS[min(round_ + 1, len(_SLACKS) - 1)]
        judged = ob.judge(P, xn, scales, candidates, false_alarm=options.false_alarm,
                          slack=slack)
        stable = slack == 1.0 and np.array_equal(judged.inliers, verdict.inliers)
        verdict = judged
        if stable:
            break
    if slack != 1.0:
        verdict = ob.judge(P, xn, scales, candidates, false_alarm=options.false_alarm)
    return P, verdict


def _block_score(verdict: ob.Verdict, candidates: np.ndarray) -> float:
    """LMedS over observations, view by view: the largest over the block's views of
    the median squared error (px^2) of their candidate (B, N) observations, a
    dropped track's counting as infinite.  A wrong minimum fits a few views and
    fails one (the VGG house's block 5..8 kept 62 of view 8's 168 observations),
    which the median over all observations hides."""
    error = np.where(np.isfinite(verdict.error_px), verdict.error_px, np.inf)**2
    return float(max(np.median(e[c]) for e, c in zip(error, candidates) if c.any()))


def best_refined_block(cameras: list[np.ndarray], xn: np.ndarray, scales: np.ndarray,
                       options: ProjectiveOptions) -> tuple[np.ndarray, ob.Verdict]:
    """refine_block (_TRIAL_ROUNDS) from each of the best LMedS bases' cameras
    (B, 3, 4), then on from the one whose refined block has the least median squared
    observation error (a locally optimized LMedS).  -> (P, Verdict)."""
    seen = np.all(np.isfinite(xn), axis=-1)
    candidates = seen & (seen.sum(axis=0) >= 2)[None]
    best = None
    for P in cameras:
        refined, verdict = refine_block(P, xn, scales, options, rounds=_TRIAL_ROUNDS)
        score = _block_score(verdict, candidates)
        if best is None or score < best[0]:
            best = (score, refined, verdict)
    return refine_block(best[1], xn, scales, options) if len(cameras) > 1 else best[1:]
