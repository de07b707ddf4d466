"""Is a rig calibration believable?  A solve that did not converge, or whose residuals are
beyond any detector's noise, is refused (ImplausibleCalibration) rather than returned: a
wrong calibration with exit code 0 is the worst answer rigcal can give.

The bound comes from the detector's noise: a detected point's error is at most
DETECTOR_NOISE_PX per coordinate, so the squared residuals of n points, over sigma^2, are at
most chi-square with 2 n degrees of freedom (fewer once the fit absorbs some: the bound is
conservative).  A view (camera, position) or the whole solve whose RMS exceeds the chi-square
quantile 1 - FALSE_ALARM is implausible; so is a view the outlier rejection took more than
half the points of.  INITIAL and ONE are no optimum (means of per-view estimates, a
triangulated motion), so their bound is INITIAL_SLACK times larger.

ImplausibleCalibration is an InputError (exit code 2): what makes a calibration implausible
is its input (a mislabelled board, views of different instants paired, a camera model or
target spec that does not fit the images), and the user's next step is to fix that input,
not to report a bug.  RigOptions.accept_implausible keeps the result, with the same message
as a warning.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from rigcal.errors import InputError
from rigcal.rig.observations import RigObservations
from rigcal.rig.orientation import board_symmetry
from rigcal.rig.per_view import MAX_VIEWS_NAMED

#: The largest per-coordinate error (px, one sigma) of a detected point: sub-pixel corner
#: and disk detectors measure 0.05-0.5 px (trinocular chessboard after SLM: 0.19 px), and a
#: lens model that fits a real lens adds up to about 1 px (mrcal's Figueroa overpass with
#: OPENCV8: 0.77 px).  Twice that is no detection noise: a wrong label, pairing or model.
DETECTOR_NOISE_PX = 2.0
#: Probability that a view of points with DETECTOR_NOISE_PX noise is called implausible.
FALSE_ALARM = 1e-6
#: INITIAL's and ONE's bound over LM's / SLM's: on correct data their RMS is within 1.5x of
#: SLM's (trinocular chessboard: 0.32 vs 0.27 px; synthetic rigs: within 1.3x).
INITIAL_SLACK = 4.0
#: A view that lost more than this fraction of its points to outlier rejection is not
#: explained by the rig.
MAX_REJECTED_FRACTION = 0.5


class ImplausibleCalibration(InputError):
    """A calibration whose solve did not converge or whose residuals no detector's noise
    explains; the message names the worst views and the likely causes."""


#: The standard normal quantile of 1 - FALSE_ALARM (scipy.stats.norm.isf(1e-6)): a
#: constant, so that the rig command need not import scipy.stats (0.6 s of start-up).
_Z_FALSE_ALARM = 4.753424308822899


def chi2_quantile(dof: np.ndarray) -> np.ndarray:
    """The chi-square quantile 1 - FALSE_ALARM for `dof` degrees of freedom, by Wilson and
    Hilferty's cube-root approximation (chi2/k ~ normal of mean 1 - 2/(9k), variance
    2/(9k)): within 1.2 % of the exact value from 20 degrees of freedom (a view of 10
    points) and above it below (10 % at 2), so the bound errs on the tolerant side."""
    k = np.asarray(dof, float)
    return k * (1 - 2 / (9 * k) + _Z_FALSE_ALARM * np.sqrt(2 / (9 * k))) ** 3


def rms_bound_px(num_points: np.ndarray | int, *, slack: float = 1.0) -> np.ndarray:
    """The largest plausible per-point RMS (px) over `num_points` points (module docstring):
    DETECTOR_NOISE_PX * sqrt(chi2_quantile(2 n) / n) * slack."""
    n = np.maximum(np.asarray(num_points, float), 1)
    return DETECTOR_NOISE_PX * np.sqrt(chi2_quantile(2 * n) / n) * slack


def implausibility(data: RigObservations, result) -> str | None:
    """Why `result` (a rig.calibrate.RigCalibration of `data`, relabelled as it was solved)
    is implausible, None when it is not: the solver stopped without converging, the RMS over
    the inliers exceeds rms_bound_px, or views do (or lost most points to outlier rejection)."""
    bundle = result.bundle
    slack = INITIAL_SLACK if bundle is None else 1.0
    seen = data.seen
    outliers = getattr(result, "outliers", None)
    inliers = seen & ~outliers if outliers is not None else seen
    squared = np.where(inliers, np.sum(np.nan_to_num(result.residuals) ** 2, axis=-1), 0.0)
    count = inliers.sum(axis=2)                                       # (C, M)
    view_rms = np.sqrt(squared.sum(axis=2) / np.maximum(count, 1))
    rejected = 1 - count / np.maximum(seen.sum(axis=2), 1)
    views = data.usable_views
    bad = views & ((view_rms > rms_bound_px(count, slack=slack))
                   | (rejected > MAX_REJECTED_FRACTION))
    total = int(count.sum())
    rms = float(np.sqrt(squared.sum() / max(total, 1)))
    reasons = []
    if bundle is not None and not bundle.converged:
        reasons.append(f"the solver stopped without converging ({bundle.termination}: "
                       f"{bundle.message})")
    bound = float(rms_bound_px(total, slack=slack))
    if rms > bound:
        reasons.append(f"its RMS is {rms:.3g} px over {total} inliers, beyond the {bound:.3g} "
                       f"px that detector noise of {DETECTOR_NOISE_PX:g} px per coordinate "
                       "allows")
    if bad.any():
        reasons.append(f"{int(bad.sum())} of {int(views.sum())} views are not explained "
                       f"(RMS beyond the bound for their points, or more than "
                       f"{MAX_REJECTED_FRACTION:.0%} of them rejected as outliers)")
    if not reasons:
        return None
    return (f"{result.method} calibration is implausible: {'; '.join(reasons)}. Worst views: "
            f"{_worst_views(data, view_rms, rejected, views)}. Likely cause: "
            f"{_likely_cause(data, bad, views)}")


def _worst_views(data, view_rms, rejected, views) -> str:
    """The MAX_VIEWS_NAMED views of largest RMS (those that lost most points first)."""
    order = sorted(zip(*np.nonzero(views)),
                   key=lambda cj: (-int(rejected[cj] > MAX_REJECTED_FRACTION), -view_rms[cj]))
    return "; ".join(
        f"{data.view_name(c, j)} RMS {view_rms[c, j]:.3g} px"
        + (f", {rejected[c, j]:.0%} rejected" if rejected[c, j] > 0 else "")
        for c, j in order[:MAX_VIEWS_NAMED])


def _likely_cause(data, bad, views) -> str:
    """The likely causes, from the board and where the unexplained views are."""
    causes = []
    if board_symmetry(data.target_points).order > 1:
        causes.append("a mislabelled board (its ids turned in some views: a symmetric board "
                      "whose orientation neither the detector nor the rig decided)")
    if np.any(bad[:, bad.any(axis=0)].sum(axis=0) >= 2):
        causes.append("views of different instants paired as one position (--position-key, "
                      "the globs' frame order)")
    if bad.sum() > 0.5 * views.sum():
        causes.append("a camera model that does not fit the lenses (--models), a wrong "
                      "target spec (size, spacing, corner counts) or the wrong image size")
    else:
        causes.append("misdetected points in those views (drop those images)")
    return "; or ".join(causes)


def checked(data: RigObservations, result, *, accept: bool):
    """`result` when plausible; else ImplausibleCalibration, or with accept the result
    with the message added to its warnings."""
    problem = implausibility(data, result)
    if problem is None:
        return result
    if not accept:
        raise ImplausibleCalibration(problem + " (to keep the result anyway: "
                                     "--accept-implausible)", source="calibration")
    return dataclasses.replace(result, warnings=result.warnings + (problem,))


def camera_implausibility(residuals_px: np.ndarray, outliers: np.ndarray,
                          names) -> str | None:
    """Why one camera's calibration (calib.single) is implausible, None when it is not: its
    RMS over the inliers, or a view's, beyond rms_bound_px (implausibility's rule).

    residuals_px (V, P, 2), NaN where unseen; outliers (V, P) bool; names (V,) the views'."""
    seen = np.isfinite(residuals_px[..., 0])
    inliers = seen & ~outliers
    squared = np.where(inliers, np.sum(np.nan_to_num(residuals_px) ** 2, axis=-1), 0.0)
    count = inliers.sum(axis=1)
    view_rms = np.sqrt(squared.sum(axis=1) / np.maximum(count, 1))
    bad = view_rms > rms_bound_px(count)
    total = int(count.sum())
    rms = float(np.sqrt(squared.sum() / max(total, 1)))
    bound = float(rms_bound_px(total))
    if rms <= bound and not bad.any():
        return None
    worst = np.argsort(-view_rms)[:MAX_VIEWS_NAMED]
    return (f"the calibration is implausible: its RMS is {rms:.3g} px over {total} inliers "
            f"(bound {bound:.3g} px for detector noise of {DETECTOR_NOISE_PX:g} px per "
            f"coordinate), {int(bad.sum())} of {len(bad)} views beyond their bound. Worst "
            "views: " + "; ".join(f"{names[v]} RMS {view_rms[v]:.3g} px" for v in worst)
            + ". Likely cause: a camera model that does not fit the lens (--model; a fisheye "
            "needs kannala_brandt, mei, double_sphere or eucm), a wrong target spec (size, "
            "spacing, corner counts) or misdetected points in those views")
