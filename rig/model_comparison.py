"""Which lens model do a rig's views support?  `rigcal rig --compare-models A,B,C`: each
model given to every camera, the rig calibrated with the same options (rig.calibrate),
and the models scored as calib.model_comparison scores one camera's, with the rig's own
cross-validation (rig.crossval):

- RMS         the full calibration's, px per point over its inliers
- held-out    each odd/even half's calibration (the cross-validation's) poses the other
              half's views of each camera with that camera's intrinsics held (calib.pnp),
              RMS px per point pooled over cameras and both directions, over the
              observations the best-fitting model's (lowest RMS) full calibration keeps
- odd/even    the projection difference of the two halves' rigs (rig.crossval's halves)
- vs reference  the projection difference of the model's full calibration and the
              reference's

A projection difference is taken at one range for every model (rig.crossval.median_range
of the first calibrated model), over each camera's grid points inside the hull of its
observed pixels (calib.model_comparison.observed_region: outside, the models only
extrapolate), one rigid motion of the whole rig fitted over them (calib.projection_diff,
as rig.crossval); its Spread is over cameras: the median of the worst camera, the worst
of any.  The reference and the recommendation are calib.model_comparison's
(reference_model, recommend).  num_params counts every camera's intrinsics.
"""
from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

import numpy as np

from rigcal.calib.camera import CameraRig
from rigcal.calib.model_comparison import (ModelComparison, ModelScore, Spread,
                                           held_out_residuals, held_out_rms,
                                           observed_region, recommend, reference_model)
from rigcal.calib.models import model_info
from rigcal.calib.projection_diff import implied_transform, reprojection_difference
from rigcal.errors import InputError
from rigcal.rig.calibrate import RigCalibration, RigOptions, calibrate_rig
from rigcal.rig.crossval import cross_validate, median_range
from rigcal.rig.observations import RigObservations


def with_model(data: RigObservations, model: str) -> RigObservations:
    """The observations with `model` for every camera."""
    return dataclasses.replace(data, models=(model,) * data.num_cameras)


def rig_spread(rig_a: CameraRig, rig_b: CameraRig, regions: Sequence[np.ndarray],
               range_m: float) -> Spread:
    """The projection difference of two calibrations of the same rig at range_m over each
    camera's observed region (regions: (K_c, 2) pixels per camera), one rigid motion of
    the rig fitted over those regions (calib.projection_diff); a Spread over cameras."""
    try:
        b_from_a = implied_transform(rig_a.cameras, rig_b.cameras, range_m, regions)
    except InputError:   # fewer than 3 pixels both map
        return Spread(float("nan"), float("nan"), 0.0)
    medians, worst, valid = [], [], []
    for a, b, region in zip(rig_a.cameras, rig_b.cameras, regions):
        distance = reprojection_difference(a, b, range_m, region, b_from_a)
        finite = distance[np.isfinite(distance)]
        valid.append(finite.size / max(len(region), 1))
        if finite.size:
            medians.append(float(np.median(finite)))
            worst.append(float(finite.max()))
    if not medians:
        return Spread(float("nan"), float("nan"), 0.0)
    return Spread(max(medians), max(worst), min(valid))


def _held_out(data: RigObservations, halves, results: Sequence[RigCalibration],
              keep: np.ndarray) -> np.ndarray:
    """(K,) held-out errors px: each half's cameras on the other half's views."""
    errors = []
    for result, other in zip(results, halves[::-1]):
        other = list(other)
        for c, camera in enumerate(result.rig.cameras):
            errors.append(held_out_residuals(camera.model, camera.params, result.target_warp,
                                             data.target_points, data.pixels[c, other],
                                             keep[c, other]))
    return np.concatenate(errors) if errors else np.zeros(0)


def compare_rig_models(data: RigObservations, models: Sequence[str],
                       options: RigOptions = RigOptions(), *,
                       progress: Callable[[str], None] | None = None) -> ModelComparison:
    """Calibrates the rig with each of `models` (>= 2 distinct names) for every camera and
    scores them (module docstring).  A model that cannot be calibrated gets a score with
    its error.  Returns calib.model_comparison.ModelComparison (region_points: 0, the
    differences are over whole imagers); InputError for a bad model list."""
    models = list(models)
    if len(models) < 2 or len(set(models)) != len(models):
        raise InputError(f"give two or more distinct models to compare, got {models}",
                         source="models")
    say = progress or (lambda line: None)
    scores = []
    for model in models:
        say(f"{model}: calibrating the rig")
        try:
            full = calibrate_rig(with_model(data, model), options)
        except InputError as exc:
            scores.append(ModelScore(model, model, 0, None, error=exc.message))
            continue
        count = sum(model_info(c.model).num_params for c in full.rig.cameras)
        scores.append(ModelScore(model, full.rig.cameras[0].model, count, full,
                                 rms_px=full.rms_px))
    fitted = [s for s in scores if s.error is None]
    if not fitted:
        return ModelComparison(tuple(scores), None, None,
                               "no model could be calibrated", 0)
    keep = data.seen.copy()
    best = min(fitted, key=lambda s: s.rms_px).calibration
    if best.outliers is not None:   # the same held-out points for every model
        keep &= ~best.outliers
    range_m = median_range(data, fitted[0].calibration)
    regions = [observed_region(data.pixels[c], data.image_sizes[c])
               for c in range(data.num_cameras)]
    half_options = dataclasses.replace(options, compute_covariance=False)
    for i, s in enumerate(scores):
        if s.error is not None:
            continue
        say(f"{s.requested}: calibrating the odd and the even positions apart")
        try:
            cv = cross_validate(with_model(data, s.requested), half_options, range_m=range_m)
        except InputError as exc:
            scores[i] = dataclasses.replace(s, error=f"cross-validation: {exc.message}")
            continue
        errors = _held_out(data, cv.halves, cv.results, keep)
        scores[i] = dataclasses.replace(s, held_out_px=held_out_rms(errors),
                                        held_out_points=int(errors.size),
                                        crossval=rig_spread(*(r.rig for r in cv.results),
                                                            regions, range_m))
    reference = reference_model(scores)
    if reference is not None:
        scores = [s if s.crossval is None else dataclasses.replace(
            s, vs_reference=rig_spread(s.calibration.rig, reference.calibration.rig, regions,
                                       range_m))
            for s in scores]
    reference_name, recommended, reason = recommend(scores)
    return ModelComparison(tuple(scores), reference_name, recommended, reason, 0)
