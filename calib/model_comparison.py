"""Which lens model do a camera's views support?  Several models fitted to the same
views, side by side (issue #22 item 3).

For each model, with the options of the single-camera calibration (calib.single):
- RMS         the full fit's RMS over its own inliers, px per point
- held-out    each half of the views (odd and even, alternating, as rig.crossval) gives
              intrinsics; the other half's views are posed with them (calib.pnp, intrinsics
              held) and their reprojection RMS taken, px per point, pooled over both
              directions, over the observations that the best-fitting model (the lowest
              full-fit RMS) keeps: the same points for every model, and the outliers the
              tightest threshold found (a model that fits badly rejects many points, or
              none, and would choose the others' held-out points)
- odd/even    the projection difference between the odd and the even halves' intrinsics
              (a cross-validation difference: how much the data determine the model)
- vs reference  the projection difference between the model's full fit and the reference's:
              the richest model (the most parameters) among those the data fit, i.e. whose
              held-out RMS is within 2 standard errors of the lowest (an RMS of n residuals
              has a relative std of about 1/sqrt(2n)), and whose full-fit RMS is not 2
              standard errors above that of another such model with fewer parameters (a
              richer model fitting its own views worse did not reach its optimum, or
              represents the lens worse); a model with more parameters that cannot
              represent the lens (opencv8 on a 180-degree fisheye) is no reference.
              What is left is the bias a simpler model leaves

A projection difference is taken over the imager grid points inside the convex hull of
every observed pixel (where the data are: outside it a model only extrapolates), after
the rotation of the camera frame that best maps one model's rays onto the other's over
that region (calib.projection_diff at infinite range, mrcal's "implied rotation": a small
rotation trades against the principal point, and no view fixes the camera frame), and
summarized by its median and worst value.  DESIGN "Camera models": models are compared by their projections, never by
their parameters.

Recommendation: the simplest model (fewest parameters) that the data cannot tell apart
from the reference:
- its vs-reference median within the reference's odd/even median, the noise floor (two
  half-data fits differ by about twice a full fit's error: a ~2 sigma test of the full
  fits' difference);
- its held-out RMS within 2 standard errors of the reference's;
- its odd/even median within CROSSVAL_RATIO x the reference's: the odd/even median is a
  single draw of a difference set by the noise, and another split of the same views
  draws one about as large again, so only a model at least that much less repeatable is
  told apart (a mis-specified model usually fails the two tests above first).
With none, the reference.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np

from rigcal.calib.camera import Camera
from rigcal.calib.convert import imager_grid
from rigcal.calib.models import model_info, project, unproject
from rigcal.calib.pnp import solve_pnp
from rigcal.calib.projection_diff import implied_transform, reprojection_difference
from rigcal.calib.single import SingleCalibration, SingleOptions, calibrate_single
from rigcal.calib.target_warp import target_warp_basis, warped_points
from rigcal.errors import InputError

#: Pixels between the grid points a projection difference is evaluated at.
GRID_STEP_PX = 8.0
#: Standard errors of its RMS a model's held-out RMS may exceed another's by.
HELD_OUT_STANDARD_ERRORS = 2.0
#: A model's odd/even median may exceed the reference's by this factor (module docstring).
CROSSVAL_RATIO = 2.0
#: Kept points a held-out view needs to be posed (PnP's 4, and some to spare).
MIN_HELD_OUT_POINTS = 6
#: Views a half needs (a planar target's Zhang start needs 2, pose and intrinsics more).
MIN_HALF_VIEWS = 3


@dataclasses.dataclass(frozen=True)
class Spread:
    """A projection difference over the observed region: median_px, worst_px over its
    finite values; valid_fraction of the region's grid points both models map."""

    median_px: float
    worst_px: float
    valid_fraction: float


@dataclasses.dataclass(frozen=True)
class ModelScore:
    """One model's fit and scores (see the module docstring).

    requested      the name asked for; model the full name (a splined configuration completed)
    num_params     its parameter count
    calibration    the full fit (SingleCalibration), None when it failed
    rms_px, held_out_px   px per point; NaN when not computed
    held_out_points       observations the held-out RMS pooled
    crossval, vs_reference  Spread, None when not computed
    error          why the model could not be fitted or scored, None when it was
    """

    requested: str
    model: str
    num_params: int
    calibration: SingleCalibration | None
    rms_px: float = float("nan")
    held_out_px: float = float("nan")
    held_out_points: int = 0
    crossval: Spread | None = None
    vs_reference: Spread | None = None
    error: str | None = None


@dataclasses.dataclass(frozen=True)
class ModelComparison:
    """scores (ModelScore per requested model, in the order asked), reference and
    recommended (model names; None when no model could be scored), reason (one sentence:
    why that one), region_points: grid points inside the observed hull."""

    scores: tuple[ModelScore, ...]
    reference: str | None
    recommended: str | None
    reason: str
    region_points: int

    def score(self, model: str) -> ModelScore:
        """The score of a model by its full or requested name."""
        for s in self.scores:
            if model in (s.model, s.requested):
                return s
        raise InputError(f"not compared: {model!r}", source="model")


# ----------------------------------------------------------- projection difference --

def observed_region(pixels: np.ndarray, image_size: tuple[int, int],
                    step_px: float = GRID_STEP_PX) -> np.ndarray:
    """(K, 2) imager grid points inside the convex hull of the observed pixels (V, P, 2);
    none when the pixels span no area (fewer than 3, or on one line)."""
    from scipy.spatial import Delaunay, QhullError

    seen = pixels[np.isfinite(pixels[..., 0])]
    grid = imager_grid(image_size, step_px=step_px)
    try:
        return grid[Delaunay(seen).find_simplex(grid) >= 0]
    except (QhullError, ValueError):   # no 2-D hull: no region to compare models over
        return grid[:0]


def projection_spread(model_a: str, params_a, model_b: str, params_b,
                      region: np.ndarray, image_size: tuple[int, int]) -> Spread:
    """|project_B(R unproject_A(q)) - q| over the region's pixels q (K, 2) of an imager
    (w, h), R the implied rotation at infinity (calib.projection_diff, fitted over the
    region); median and worst over the pixels both models map."""
    a = Camera("a", model_a, params_a, image_size)
    b = Camera("b", model_b, params_b, image_size)
    try:
        b_from_a = implied_transform([a], [b], math.inf, [region])
    except InputError:   # fewer than 3 pixels both map
        return Spread(float("nan"), float("nan"), 0.0)
    distance = reprojection_difference(a, b, math.inf, region, b_from_a)
    finite = distance[np.isfinite(distance)]
    if not finite.size:
        return Spread(float("nan"), float("nan"), 0.0)
    return Spread(float(np.median(finite)), float(finite.max()), finite.size / len(region))


# ----------------------------------------------------------------------- held out --

def held_out_residuals(model: str, params, target_warp, points: np.ndarray,
                       pixels: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """(K,) |reprojection error| px of the held-out views pixels (V, P, 2) at the kept
    observations keep (V, P), each view posed by calib.pnp with the intrinsics (model,
    params (N,)) held, on the target deflected by target_warp ((2,) or None); a view no
    pose fits counts its points as NaN, one with fewer than MIN_HELD_OUT_POINTS kept is
    left out."""
    basis = None if target_warp is None else target_warp_basis(points)
    target = warped_points(points, basis, target_warp)
    errors = []
    for view, kept in zip(pixels, keep):
        if kept.sum() < MIN_HELD_OUT_POINTS:
            continue
        try:
            pose = solve_pnp(target[kept], view[kept], model=model, params=params)
        except InputError:   # e.g. a view beyond the model's field of view
            errors.append(np.full(int(kept.sum()), np.nan))
            continue
        errors.append(np.linalg.norm(pose.residuals_px, axis=1))
    return np.concatenate(errors) if errors else np.zeros(0)


def held_out_rms(errors: np.ndarray) -> float:
    """RMS of held-out errors (K,) px; inf when some view could not be posed (the model
    does not hold there), NaN with none."""
    if not errors.size:
        return float("nan")
    if not np.all(np.isfinite(errors)):
        return float("inf")
    return float(np.sqrt(np.mean(errors ** 2)))


# ---------------------------------------------------------------------- comparison --

def odd_even_views(num_views: int) -> tuple[np.ndarray, np.ndarray]:
    """(even, odd) view indices, alternating, so that both halves see the whole session."""
    views = np.arange(num_views)
    return views[0::2], views[1::2]


def _fit(points, pixels, model, image_size, circles, options, weights=None
         ) -> SingleCalibration:
    return calibrate_single(points, pixels, model=model, image_size=image_size,
                            circles=circles, options=options, weights=weights)


def _full_fits(points, pixels, models, image_size, circles, options, weights=None
               ) -> list[ModelScore]:
    scores = []
    for requested in models:
        try:
            fit = _fit(points, pixels, requested, image_size, circles, options, weights)
        except InputError as exc:
            scores.append(ModelScore(requested, requested, 0, None, error=exc.message))
            continue
        scores.append(ModelScore(requested, fit.model, model_info(fit.model).num_params, fit,
                                 rms_px=fit.rms_px))
    return scores


def _half_scores(score: ModelScore, points, pixels, halves, image_size, circles, options,
                 keep, region, weights=None) -> ModelScore:
    """The score with its odd/even difference and held-out RMS (the halves' fits, each
    with its views' weights; the held-out RMS is unweighted)."""
    half_options = dataclasses.replace(options, compute_covariance=False)
    try:
        fits = [_fit(points, pixels[h], score.model, image_size, circles, half_options,
                     None if weights is None else weights[h]) for h in halves]
    except InputError as exc:
        return dataclasses.replace(score, error=f"a half of the views: {exc.message}")
    errors = np.concatenate([held_out_residuals(fit.model, fit.params, fit.target_warp,
                                                points, pixels[other], keep[other])
                             for fit, other in zip(fits, halves[::-1])])
    held_out = held_out_rms(errors)
    crossval = projection_spread(score.model, fits[0].params, score.model, fits[1].params,
                                 region, image_size)
    return dataclasses.replace(score, held_out_px=held_out, held_out_points=int(errors.size),
                               crossval=crossval)


def _slack(reference: ModelScore) -> float:
    """Relative tolerance of a held-out RMS: HELD_OUT_STANDARD_ERRORS standard errors."""
    return HELD_OUT_STANDARD_ERRORS / np.sqrt(2 * max(reference.held_out_points, 1))


def reference_model(scores: Sequence[ModelScore]) -> ModelScore | None:
    """The richest scored model among those whose held-out RMS is within noise of the
    lowest (the module docstring); None when no model was scored."""
    scored = [s for s in scores if s.error is None and s.crossval is not None]
    if not scored:
        return None
    best = min(scored, key=lambda s: s.held_out_px)
    fitting = [s for s in scored if s.held_out_px <= best.held_out_px * (1 + _slack(best))]
    converged = [s for s in fitting if not any(
        o.num_params < s.num_params and s.rms_px > o.rms_px * (1 + _slack(o))
        for o in fitting)]
    return max(converged or fitting, key=lambda s: s.num_params)   # first of equals: as asked


def _supported(score: ModelScore, reference: ModelScore) -> bool:
    """Within the reference's noise (the module docstring's rule)."""
    noise = reference.crossval.median_px
    return (score.crossval is not None and score.vs_reference is not None
            and score.crossval.median_px <= CROSSVAL_RATIO * noise
            and score.vs_reference.median_px <= noise
            and score.held_out_px <= reference.held_out_px * (1 + _slack(reference)))


def recommend(scores: Sequence[ModelScore]) -> tuple[str | None, str | None, str]:
    """(reference, recommended, reason) of scored models (the module docstring's rule)."""
    reference = reference_model(scores)
    if reference is None:
        return None, None, "no model could be fitted and scored"
    if not np.isfinite(reference.crossval.median_px):
        return reference.model, reference.model, \
            f"{reference.model}, the reference, has no odd/even difference to compare with"
    scored = [s for s in scores if s.error is None and s.crossval is not None]
    for score in sorted(scored, key=lambda s: s.num_params):   # stable: ties as asked
        if score is reference:
            break
        if _supported(score, reference):
            return reference.model, score.model, (
                f"{score.model} ({score.num_params} parameters) is the simplest within the "
                f"noise of {reference.model}: a median {score.vs_reference.median_px:.3g} px "
                f"from it, within its odd/even median {reference.crossval.median_px:.3g} px; "
                f"odd/even {score.crossval.median_px:.3g} px; held-out "
                f"{score.held_out_px:.4g} px against {reference.held_out_px:.4g} px")
    simpler = [s for s in scored if s.num_params < reference.num_params]
    richer = [s.model for s in scored if s.num_params > reference.num_params]
    why = (f"no simpler model is within the noise of {reference.model}" if simpler else
           f"{reference.model} is the simplest model scored")
    if richer:
        why += (f"; richer ({', '.join(richer)}) predict the held-out views worse or fit "
                "their own views worse")
    return reference.model, reference.model, (
        f"{why} (its odd/even median {reference.crossval.median_px:.3g} px, held-out "
        f"{reference.held_out_px:.4g} px)")


def compare_models(points: np.ndarray, pixels: np.ndarray, models: Sequence[str], *,
                   image_size: tuple[int, int], circles=None,
                   options: SingleOptions = SingleOptions(),
                   progress=None, weights=None) -> ModelComparison:
    """Fits every model of `models` (names, >= 2, distinct) to the views and scores them.

    points (P, 3) target frame; pixels (V, P, 2) NaN where unseen, V >= 2 MIN_HALF_VIEWS;
    image_size (w, h); circles, options, weights (V, P) or None as
    calib.single.calibrate_single.  A model that
    cannot be fitted gets a score with its error, and the others are still compared.
    progress: called with one line of text per stage, or None.
    Returns ModelComparison; InputError when the views cannot be split in two halves.
    """
    models = list(models)
    if len(models) < 2 or len(set(models)) != len(models):
        raise InputError(f"give two or more distinct models to compare, got {models}",
                         source="models")
    pixels = np.asarray(pixels, float)
    halves = odd_even_views(len(pixels))
    if min(map(len, halves)) < MIN_HALF_VIEWS:
        raise InputError(f"comparing models needs {2 * MIN_HALF_VIEWS}+ views (two halves "
                         f"of {MIN_HALF_VIEWS}), got {len(pixels)}", source="pixels")
    say = progress or (lambda line: None)
    region = observed_region(pixels, image_size)
    say(f"fitting {len(models)} models to all {len(pixels)} views")
    scores = _full_fits(points, pixels, models, image_size, circles, options, weights)
    fitted = [s for s in scores if s.error is None]
    keep = np.isfinite(pixels[..., 0])
    if fitted:   # the same held-out points for every model: the best fit's inliers
        keep &= ~min(fitted, key=lambda s: s.rms_px).calibration.outliers
    for i, s in enumerate(scores):
        if s.error is None:
            say(f"{s.model}: fitting the odd and the even views apart")
            scores[i] = _half_scores(s, points, pixels, halves, image_size, circles, options,
                                     keep, region, weights)
    reference = reference_model(scores)
    if reference is not None:
        scores = [s if s.error is not None else dataclasses.replace(
            s, vs_reference=projection_spread(s.model, s.calibration.params, reference.model,
                                              reference.calibration.params, region,
                                              image_size))
            for s in scores]
    reference, recommended, reason = recommend(scores)
    return ModelComparison(tuple(scores), reference, recommended, reason, len(region))
