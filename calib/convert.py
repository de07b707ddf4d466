"""Comparing and converting camera models by what they do to pixels.

Two models are compared by their projection difference over the imager, never
by their parameter vectors (DESIGN "Camera models").  A model without an exact
equivalent in another tool is converted by fitting the other tool's model over
the imager, and the worst projection difference is reported with the result.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from rigcal.calib.models import model_info, project, unproject
from rigcal.errors import InputError


def imager_grid(image_size: tuple[int, int], *, step_px: float = 16.0) -> np.ndarray:
    """(K, 2) pixel grid covering the imager (w, h) corner to corner, about `step_px` apart."""
    width, height = image_size
    nx = max(2, int(round((width - 1) / step_px)) + 1)
    ny = max(2, int(round((height - 1) / step_px)) + 1)
    u, v = np.meshgrid(np.linspace(0, width - 1, nx), np.linspace(0, height - 1, ny))
    return np.stack([u.ravel(), v.ravel()], axis=1)


@dataclasses.dataclass(frozen=True)
class ProjectionDifference:
    """How far model B moves the pixels of model A over an imager grid.

    pixels   (K, 2) grid pixels of model A
    distance (K,) px: |project_B(unproject_A(pixel)) - pixel|; NaN where either model fails
    worst_px, rms_px, valid_fraction: summaries over the grid
    """

    pixels: np.ndarray
    distance: np.ndarray
    worst_px: float
    rms_px: float
    valid_fraction: float


def projection_difference(model_a: str, params_a, model_b: str, params_b,
                          image_size: tuple[int, int], *,
                          step_px: float = 16.0) -> ProjectionDifference:
    """Projection difference between two intrinsics (same camera frame) over the imager."""
    pixels = imager_grid(image_size, step_px=step_px)
    rays = unproject(pixels, model_a, params_a)
    distance = np.linalg.norm(project(rays, model_b, params_b) - pixels, axis=1)
    valid = np.isfinite(distance)
    if not np.any(valid):
        raise InputError("the models share no valid pixel on this imager", source="model_b")
    return ProjectionDifference(pixels, distance, float(np.max(distance[valid])),
                                float(np.sqrt(np.mean(distance[valid] ** 2))),
                                float(np.mean(valid)))


@dataclasses.dataclass(frozen=True)
class ModelFit:
    """A model fitted to another over the imager.

    model, params  the fitted model and its (N,) parameters
    difference     ProjectionDifference of the fit against the source model
    exact          True when the fit reproduces the source to round-off (< 1e-6 px)
    """

    model: str
    params: np.ndarray
    difference: ProjectionDifference

    @property
    def exact(self) -> bool:
        return self.difference.worst_px < 1e-6


def _fit_start(source_model: str, source_params: np.ndarray, target_model: str) -> np.ndarray:
    """The target's start: the source's fx, fy, cx, cy and no distortion; a wide-angle
    target at neutral parameters (calib.wide_start) with the source's paraxial focal
    lengths instead, which images the source's rays at and beyond 90 degrees (zeros make
    Mei, EUCM and the double sphere pinholes)."""
    from rigcal.calib.wide_start import NEUTRAL_PARAMS, neutral_params, paraxial_focal

    target = model_info(target_model)
    if target.wide_angle:
        return neutral_params(target_model, paraxial_focal(source_model, source_params),
                              source_params[2:4], NEUTRAL_PARAMS[0])
    start = np.zeros(target.num_params)
    start[:4] = source_params[:4]
    return start


def fit_model(source_model: str, source_params, target_model: str,
              image_size: tuple[int, int], *, step_px: float = 16.0) -> ModelFit:
    """Fits `target_model` to reproduce `source_model` over the imager.

    Rays are the source model's unprojections of an imager grid; the target's
    parameters minimize the squared pixel differences (Levenberg–Marquardt with
    exact Jacobians), starting from the source's fx, fy, cx, cy and no distortion (a
    wide-angle target: _fit_start).
    """
    source_params = np.asarray(source_params, dtype=np.float64)
    target = model_info(target_model)
    pixels = imager_grid(image_size, step_px=step_px)
    rays = unproject(pixels, source_model, source_params)
    start = _fit_start(source_model, source_params, target_model)
    # Rays the target model can project from the start (in front of the camera, finite):
    # a source whose distortion folds rays behind the camera cannot be fitted there.
    with np.errstate(all="ignore"):
        usable = np.all(np.isfinite(rays), axis=1) & np.all(
            np.isfinite(project(np.nan_to_num(rays), target_model, start)), axis=1)
    if usable.sum() < target.num_params:
        raise InputError(f"model {source_model!r} is invertible at too few imager pixels to fit "
                         f"{target_model!r}: its parameters describe no usable lens",
                         source="source_params")
    rays, pixels_used = rays[usable], pixels[usable]

    def residuals(p):
        return (project(rays, target_model, p) - pixels_used).ravel()

    def jacobian(p):
        return project(rays, target_model, p, get_gradients=True).dpixels_dparams.reshape(
            -1, target.num_params)

    import scipy.optimize  # 0.1-0.2 s of start-up, only when a model must be fitted
    solution = scipy.optimize.least_squares(residuals, start, jac=jacobian, method="lm",
                                            xtol=1e-15, ftol=1e-15, gtol=1e-15)
    difference = projection_difference(source_model, source_params, target_model,
                                       solution.x, image_size, step_px=step_px)
    return ModelFit(target_model, solution.x, difference)
