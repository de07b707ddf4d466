"""Outlier tests of weighted observations on their weighted error.

An observation of weight w (calib.bundle.Observations: 1/sigma^2 up to a common factor)
has pixel noise sigma_0 / sqrt(w relative to the best-weighted), so the test that treats
every observation alike is sqrt(w / w_max) |r| <= threshold: a threshold in pixels of the
best-weighted observations (level 0 of mrcal's corners), wider by 1/sqrt(w / w_max) for
the others, as mrcal's own rejection tests its weighted residuals.  calib.bundle's outlier
loop applies it (bundle_problem.cc SetErrorScales); the thresholds that rejection uses
(calib.outliers) and the other gross-error filters scale the residuals here the same way.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from rigcal.calib.bundle import BundleProblem, BundleResult, Observations


def error_scale(observations: Observations) -> np.ndarray | None:
    """(K,) sqrt(w / max w): each observation's weighted pixel error per pixel of error,
    None when the weights are uniform (or absent): then the plain pixel error is the test."""
    weights = observations.weights
    if weights is None:
        return None
    weights = np.asarray(weights, float)
    if weights.size == 0 or np.ptp(weights) == 0:
        return None
    return np.sqrt(weights / weights.max())


def restarted(problem: BundleProblem, result: BundleResult) -> BundleProblem:
    """`problem` started from `result`'s solution."""
    return dataclasses.replace(problem, intrinsics=result.intrinsics,
                               cam_from_rig=result.cam_from_rig,
                               rig_from_target=result.rig_from_target,
                               target_warp=result.target_warp,
                               **({} if result.object_from_board is None else
                                  {"object_from_board": result.object_from_board}))
