"""Outlier rejection of weighted observations on their weighted error.

An observation of weight w (calib.bundle.Observations: 1/sigma^2 up to a common factor)
has pixel noise sigma_0 / sqrt(w relative to the best-weighted), so the test that treats
every observation alike is sqrt(w / w_max) |r| <= threshold: a threshold in pixels of the
best-weighted observations (level 0 of mrcal's corners), wider by 1/sqrt(w / w_max) for
the others, as mrcal's own rejection tests its weighted residuals.  calib.bundle's native
loop tests the unweighted |r|; so for weighted observations the loop is run here: solve on
the inliers (no threshold), test every observation at that solution, re-solve from it,
until the inliers stop changing or options.max_outlier_rounds re-solves (rejected
observations are readmitted when the solution explains them, as in the native loop).
Uniform weights give exactly the native loop (bundle_adjust itself is called).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from rigcal.calib.bundle import (BundleOptions, BundleProblem, BundleResult, Observations,
                                 bundle_adjust)
from rigcal.calib.bundle_checks import check_problem, predict_pixels
from rigcal.errors import InputError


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


def _subset(observations: Observations, keep: np.ndarray) -> Observations:
    return Observations(observations.camera[keep], observations.position[keep],
                        observations.point[keep], observations.pixels[keep],
                        None if observations.weights is None
                        else np.asarray(observations.weights)[keep])


def _residuals(problem: BundleProblem, options: BundleOptions) -> np.ndarray:
    """(K, 2) projection - observation of every observation at `problem`'s start (NaN where
    not imageable)."""
    checked = check_problem(problem, options)
    return predict_pixels(checked) - checked.pixels


def bundle_adjust_weighted(problem: BundleProblem, options: BundleOptions) -> BundleResult:
    """bundle_adjust, with options.outlier_threshold_px tested on each observation's
    weighted error (module docstring) when the weights differ; the result covers every
    observation (residuals unweighted, outliers, outlier_round), its RMS, variance and
    covariance those of the final inliers' solve.  When a re-solve would leave some block
    under-determined (a view's every point rejected), the native loop's unweighted test is
    used instead, and the result's warnings say so."""
    scale = error_scale(problem.observations)
    threshold = options.outlier_threshold_px
    if threshold is None or scale is None:
        return bundle_adjust(problem, options)
    plain = dataclasses.replace(options, outlier_threshold_px=None, compute_covariance=False)
    count = len(scale)
    inlier = np.ones(count, bool)
    outlier_round = np.full(count, -1)
    state, iterations, solves = problem, 0, 0
    for round_ in range(options.max_outlier_rounds + 1):
        try:
            result = bundle_adjust(dataclasses.replace(
                state, observations=_subset(problem.observations, inlier)), plain)
        except InputError as exc:   # the weighted test starved a block: the native test
            fallback = bundle_adjust(problem, options)
            return dataclasses.replace(fallback, warnings=fallback.warnings + (
                "outliers tested on the unweighted pixel error: on the weighted one "
                f"{exc.message}",))
        iterations, solves = iterations + result.iterations, solves + 1
        state = restarted(problem, result)
        residuals = _residuals(state, plain)
        kept = scale * np.linalg.norm(residuals, axis=1) <= threshold   # NaN: rejected
        if np.array_equal(kept, inlier) or round_ == options.max_outlier_rounds:
            break
        outlier_round[inlier & ~kept] = round_
        outlier_round[kept] = -1
        inlier = kept
    if options.compute_covariance:   # once, at the final inliers' solution
        result = bundle_adjust(dataclasses.replace(
            state, observations=_subset(problem.observations, inlier)),
            dataclasses.replace(options, outlier_threshold_px=None))
        iterations, solves = iterations + result.iterations, solves + 1
        residuals = _residuals(restarted(problem, result), plain)
    return dataclasses.replace(result, residuals=residuals, outliers=~inlier,
                               outlier_round=outlier_round, iterations=iterations,
                               rounds=solves)
