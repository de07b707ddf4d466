"""Outlier rejection with a threshold taken from the data.

A fixed pixel threshold is wrong for most rigs: it depends on the detector's noise, the
image size and how well the lens model fits.  Here the threshold is OUTLIER_SIGMAS times the
per-coordinate residual spread: for a first solve that keeps every point, a robust estimate
of it (1.4826 x the median absolute residual coordinate, blind to up to half the points being
bad); then the RMS of the inliers, so that the lens model's misfit at the imager's edges
(real, and widest there) does not make the edge points outliers.  For an inlier with Gaussian
noise of per-coordinate std sigma, |r|^2 / sigma^2 is chi^2 with 2 degrees of freedom, so
P(|r| > k sigma) = exp(-k^2 / 2): 3.7e-6 for k = 5, so only gross errors go (on
opencv-stereo-chessboard's first 10 pairs with OpenCV's corners, the 26 points
mrcal-calibrate-cameras rejects).  Never below MIN_THRESHOLD_PX: on noise-free (synthetic)
data the solver's stopping rule, not noise, sets the residuals.

Weighted observations (calib.bundle.Observations.weights, e.g. mrcal's corner levels): the
spread and the test are on the weighted error sqrt(w / max w) |r|, in pixels of the
best-weighted observations (error_scale), as mrcal tests its weighted residuals: a corner
of twice the noise (mrcal's level 1) is rejected beyond twice the threshold; calib.bundle's
outlier loop applies the same test (bundle_problem.cc SetErrorScales).  Uniform weights
are the plain pixel error.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from rigcal.calib.bundle import (BundleOptions, BundleProblem, BundleResult, Observations,
                                 bundle_adjust)

OUTLIER_SIGMAS = 5.0
MIN_THRESHOLD_PX = 0.1
#: The passes that decide the outliers stop at this function tolerance (or the options'
#: when looser), the final solve at the options' own: a pass only needs its residuals, and
#: in a splined camera's flat knot valleys every decade of tolerance costs a few
#: iterations (on the cv::omnidir tutorial, `rigcal calibrate` with the defaults took 3.0 s
#: with every pass at 1e-10 and 2.0 s this way, to the same cost to 1e-9).
PASS_FUNCTION_TOLERANCE = 1e-6
_MAD_TO_SIGMA = 1.4826   # std of a Gaussian = 1.4826 x its median absolute deviation


@dataclasses.dataclass(frozen=True)
class OutlierThreshold:
    """threshold_px  observations with |residual| above it are rejected
    sigma_px        the per-coordinate residual spread it came from (NaN if given)
    automatic       True when derived from the data, False when the user gave it"""

    threshold_px: float
    sigma_px: float
    automatic: bool
    weighted: bool = False

    def describe(self) -> str:
        weighted = (" on the weighted error (px at the largest weight)" if self.weighted
                    else "")
        if not self.automatic:
            return f"beyond {self.threshold_px:.3g} px{weighted} (given)"
        return (f"beyond {self.threshold_px:.3g} px{weighted} ({OUTLIER_SIGMAS:g} sigma of "
                f"the inliers, {self.sigma_px:.3g} px per coordinate)")


def error_scale(observations: Observations) -> np.ndarray | None:
    """(K,) sqrt(w / max w): each observation's weighted pixel error per pixel of error (an
    observation of weight w has pixel noise sigma_0 / sqrt(w / w_max)); None when the
    weights are uniform (or absent): then the plain pixel error is the test."""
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


def robust_sigma(residuals: np.ndarray) -> float:
    """Per-coordinate std of residuals (K, 2), px, from their median absolute value: blind
    to up to half of them being gross errors."""
    coordinates = np.abs(np.asarray(residuals, float).ravel())
    coordinates = coordinates[np.isfinite(coordinates)]
    return float(_MAD_TO_SIGMA * np.median(coordinates)) if coordinates.size else float("nan")


def inlier_sigma(residuals: np.ndarray) -> float:
    """Per-coordinate RMS of inlier residuals (K, 2), px: their real spread, tails included
    (a lens model's misfit at the imager's edges widens them; the median would not see it
    and would call the edge points outliers, leaving the model to extrapolate there)."""
    coordinates = np.asarray(residuals, float).ravel()
    coordinates = coordinates[np.isfinite(coordinates)]
    return float(np.sqrt(np.mean(coordinates ** 2))) if coordinates.size else float("nan")


def automatic_threshold(residuals: np.ndarray, *, inliers: bool = False,
                        scale: np.ndarray | None = None) -> OutlierThreshold:
    """The threshold for residuals (K, 2): of a solve that kept every observation
    (robust_sigma), or of the inliers of one that rejected (inliers=True: inlier_sigma);
    scale (K,) or None: each residual's weight on the error (error_scale),
    the spread then that of the weighted errors."""
    if scale is not None:
        residuals = np.asarray(residuals, float) * scale[:, None]
    sigma = inlier_sigma(residuals) if inliers else robust_sigma(residuals)
    threshold = max(OUTLIER_SIGMAS * sigma, MIN_THRESHOLD_PX) if np.isfinite(sigma) \
        else MIN_THRESHOLD_PX
    return OutlierThreshold(threshold, sigma, True, scale is not None)


def adjust_rejecting_outliers(problem: BundleProblem, options: BundleOptions, *,
                              max_passes: int = 4) -> tuple[BundleResult, OutlierThreshold]:
    """bundle_adjust with outlier rejection at options.outlier_threshold_px when given,
    else at automatic_threshold: of a first solve that keeps every observation (the
    median, blind to gross errors), then of the inliers of each solve (their RMS), re-solved
    from it until the outliers stop changing (at most max_passes; each pass starts near
    its optimum), then solved once more to options.function_tolerance from the last pass
    (PASS_FUNCTION_TOLERANCE).  Within a solve, calib.bundle rejects and readmits by the
    threshold until its inliers are stable.  Weighted observations are tested on their
    weighted error (error_scale)."""
    scale = error_scale(problem.observations)
    if options.outlier_threshold_px is not None:
        given = OutlierThreshold(float(options.outlier_threshold_px), float("nan"), False,
                                 scale is not None)
        return bundle_adjust(problem, options), given
    quick = dataclasses.replace(options, compute_covariance=False, function_tolerance=max(
        options.function_tolerance, PASS_FUNCTION_TOLERANCE))
    result = bundle_adjust(problem, quick)
    threshold = automatic_threshold(result.residuals, scale=scale)
    outliers = None
    for _ in range(max_passes):
        problem = restarted(problem, result)
        result = bundle_adjust(problem, dataclasses.replace(
            quick, outlier_threshold_px=threshold.threshold_px))
        if outliers is not None and np.array_equal(result.outliers, outliers):
            break
        outliers = result.outliers
        threshold = automatic_threshold(result.residuals[~outliers], inliers=True,
                                        scale=None if scale is None else scale[~outliers])
    if options.compute_covariance or quick.function_tolerance > options.function_tolerance:
        problem = restarted(problem, result)   # once, from the last pass: a few iterations
        result = bundle_adjust(problem, dataclasses.replace(
            options, outlier_threshold_px=threshold.threshold_px))
    return result, threshold
