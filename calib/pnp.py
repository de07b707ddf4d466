"""Camera pose from known intrinsics (PnP), for any registered camera model.

1. Undistort: rigcal.calib.unproject turns pixels into normalized rays (x, y, 1),
   so the linear step sees an ideal pinhole camera with K = I.
2. Global start (calib/native/pnp.h): the rotation minimizing the algebraic
   object-space error on the normalized coordinates, found by Newton descents on SO(3)
   from the nearest rotations of the cost matrix's eigenvectors (SQPnP's idea,
   Terzakis & Lourakis 2020); it handles planar and non-planar targets alike.
3. Gauss–Newton (Levenberg-damped) on the reprojection error in pixels, with the
   model's exact Jacobian from rigcal.calib.project(..., get_gradients=True).

    >>> result = solve_pnp(points_in_target, pixels, model="opencv8", params=params)
    >>> result.R_cam_from_target, result.t_cam_from_target, result.rms_px
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from rigcal.calib import _native
from rigcal.calib import _validation as check
from rigcal.calib.models import model_info, project, unproject
from rigcal.calib.poses import matrix_from_rotvec
from rigcal.errors import InputError

#: Fewest points: 3 give up to four poses; a fourth point makes the pose unique.
MIN_POINTS = 4


class PnPResult(NamedTuple):
    """Pose of a target in a camera with known intrinsics.

    R_cam_from_target  (3, 3)  rotation, det +1
    t_cam_from_target  (3,)    translation, target units
    rms_px             float   RMS over points of the pixel residual norm (per point)
    residuals_px       (N, 2)  project(R X + t) - pixels
    iterations         int     Gauss–Newton iterations taken
    converged          bool    the last step changed the pose by less than the tolerance
    """

    R_cam_from_target: np.ndarray
    t_cam_from_target: np.ndarray
    rms_px: float
    residuals_px: np.ndarray
    iterations: int
    converged: bool


def _check_inputs(points_in_target, pixels, model, params):
    info = model_info(model)
    points = check.bounded(check.rows(points_in_target, "points_in_target", 3,
                                      min_rows=MIN_POINTS), "points_in_target")
    pixels = check.bounded(check.rows(pixels, "pixels", 2, min_rows=MIN_POINTS), "pixels")
    check.same_count(points, "points_in_target", pixels, "pixels")
    params = check.float_array(params, "params")
    if params.shape != (info.num_params,):
        raise InputError(f"model {info.name!r} takes {info.num_params} parameters, got "
                         f"shape {params.shape}", source="params")
    check.finite(params, "params")
    check.spanning(points, "points_in_target", 2, what="target points",
                   purpose="a pose needs target points spanning a plane (about a line, "
                           "the rotation is undetermined)")
    check.spanning(pixels, "pixels", 2, what="pixels",
                   purpose="a pose needs pixels spanning an area of the image (the target "
                           "seen edge-on, or wrong detections?)")
    return info, points, pixels, params


def _initial_pose(points: np.ndarray, normalized: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Global start on normalized image coordinates (K = I, no distortion) -> R (3, 3), t (3,).

    Solved for the target centred and scaled to unit RMS radius, X' = (X - c) / s, so
    that the native search's tolerances are relative: the rays are the same, and
    R X' + t' = (R X + s t' - R c) / s gives t = s t' - R c.  InputError when no pose
    puts most of the points in front of the camera.
    """
    centre = points.mean(axis=0)
    scale = float(np.sqrt(np.mean(np.sum((points - centre) ** 2, axis=1))))
    start = _native.pnp_start(np.ascontiguousarray((points - centre) / scale),
                              np.ascontiguousarray(normalized))
    if start is None:
        raise InputError("no pose explains these correspondences", source="pixels")
    R, t = start
    return R, scale * t - R @ centre


def start_pose(points_in_target, pixels, *, model: str, params) -> tuple[np.ndarray, np.ndarray]:
    """solve_pnp's linear start alone (no refinement in pixels): R (3, 3), t (3,)
    cam_from_target, for a caller that refines the pose itself (calib.wide_start).
    Inputs as solve_pnp; InputError for pixels the model cannot unproject."""
    info, points, pixels, params = _check_inputs(points_in_target, pixels, model, params)
    return _linear_start(points, pixels, info, params)


def _linear_start(points, pixels, info, params) -> tuple[np.ndarray, np.ndarray]:
    rays = unproject(pixels, info.name, params)
    bad = ~np.all(np.isfinite(rays), axis=1)
    if bad.any():
        raise InputError(f"model {info.name!r} cannot unproject pixel rows "
                         f"{np.flatnonzero(bad)[:10].tolist()}", source="pixels")
    return _start_from_rays(points, rays, wide_angle=info.wide_angle)


def _start_from_rays(points: np.ndarray, rays: np.ndarray, *,
                     wide_angle: bool) -> tuple[np.ndarray, np.ndarray]:
    """_initial_pose from rays (N, 3) -> R (3, 3), t (3,) (cam_from_target).

    Perspective models give rays (x, y, 1): their normalized points as they are.  A
    wide-angle model's unit rays may be at or beyond 90 degrees from the axis, where
    x/z does not exist: the start is solved in the frame cam' whose axis is the rays'
    mean direction (cam'_from_cam = R0), then cam_from_target = R0^T cam'_from_target."""
    if not wide_angle:
        return _initial_pose(points, rays[:, :2])
    R0 = _rotation_to_axis(rays.mean(axis=0))
    turned = rays @ R0.T
    if not np.all(turned[:, 2] > 1e-6):
        raise InputError("the target spans more than a hemisphere of rays: no pose start",
                         source="pixels")
    R, t = _initial_pose(points, turned[:, :2] / turned[:, 2:])
    return R0.T @ R, R0.T @ t


def _rotation_to_axis(direction: np.ndarray) -> np.ndarray:
    """(3, 3) the smallest rotation taking `direction` (3,) to +z."""
    d = direction / np.linalg.norm(direction)
    axis = np.cross(d, [0.0, 0.0, 1.0])
    sin, cos = np.linalg.norm(axis), d[2]
    if sin < 1e-12:
        return np.eye(3) if cos > 0 else np.diag([1.0, -1.0, -1.0])
    return matrix_from_rotvec(axis / sin * np.arctan2(sin, cos))


def _cross_matrix(v: np.ndarray) -> np.ndarray:
    """(N, 3) -> (N, 3, 3) with [v]x w = v x w."""
    zero = np.zeros(len(v))
    x, y, z = v.T
    return np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1),
                     np.stack([-y, x, zero], -1)], -2)


def _residuals(R, t, points, pixels, model, params, *, gradients: bool):
    """Pixel residuals (N, 2) and, if asked, their Jacobian (N, 2, 6) w.r.t. a
    left perturbation (omega, delta_t): R <- exp(omega) R, t <- t + delta_t."""
    in_cam = points @ R.T + t
    if not gradients:
        return project(in_cam, model, params) - pixels, None
    projection = project(in_cam, model, params, get_gradients=True)
    # d(exp(w) R X + t)/dw at w = 0 is -[R X]x; d/dt = I.
    dpoint = np.concatenate([-_cross_matrix(in_cam - t),
                             np.broadcast_to(np.eye(3), in_cam.shape + (3,))], axis=-1)
    return projection.pixels - pixels, projection.dpixels_dpoints @ dpoint


def _cost(residuals: np.ndarray) -> float:
    return float(np.sum(residuals**2)) if np.all(np.isfinite(residuals)) else np.inf


def solve_pnp(points_in_target, pixels, *, model: str, params,
              max_iterations: int = 50, step_tolerance: float = 1e-12) -> PnPResult:
    """Pose of a known target from its image, for a calibrated camera of any model.

    points_in_target (N, 3) target frame, N >= 4, not collinear
    pixels           (N, 2) observed pixels
    model, params    a registered camera model and its (num_params,) parameters
    max_iterations   Gauss–Newton iterations at most
    step_tolerance   stop when the step's norm (rad + target units, relative to
                     |t|) falls below this
    Returns PnPResult; InputError for bad inputs or pixels the model cannot unproject.
    """
    info, points, pixels, params = _check_inputs(points_in_target, pixels, model, params)
    R, t = _linear_start(points, pixels, info, params)
    unseen = ~np.all(np.isfinite(_residuals(R, t, points, pixels, info.name, params,
                                            gradients=False)[0]), axis=1)
    if unseen.any():   # Gauss–Newton needs every residual; no pose fits these pixels
        raise InputError(f"the best pose puts {unseen.sum()} of the {len(points)} target "
                         "points behind the camera: the pixels do not match the target "
                         "points (wrong ids or detections?)", source="pixels")
    R, t, iterations, converged = _gauss_newton(R, t, points, pixels, info.name, params,
                                                max_iterations, step_tolerance)
    residuals = _residuals(R, t, points, pixels, info.name, params, gradients=False)[0]
    rms = float(np.sqrt(np.mean(np.sum(residuals**2, axis=1))))
    return PnPResult(R, t, rms, residuals, iterations, converged)


def _gauss_newton(R, t, points, pixels, model, params, max_iterations, step_tolerance):
    """Levenberg-damped Gauss–Newton on the pose; returns R, t, iterations, converged."""
    damping = 1e-6
    residuals, jacobian = _residuals(R, t, points, pixels, model, params, gradients=True)
    cost = _cost(residuals)
    for iteration in range(1, max_iterations + 1):
        J = jacobian.reshape(-1, 6)
        r = residuals.reshape(-1)
        normal = J.T @ J
        gradient = J.T @ r
        while True:
            try:
                step = -np.linalg.solve(normal + damping * np.diag(np.diag(normal)), gradient)
            except np.linalg.LinAlgError:   # a pose direction no residual sees: stop here
                return R, t, iteration, False
            R_new, t_new = matrix_from_rotvec(step[:3]) @ R, t + step[3:]
            new_residuals, new_jacobian = _residuals(R_new, t_new, points, pixels, model,
                                                     params, gradients=True)
            new_cost = _cost(new_residuals)
            if np.isfinite(new_cost) and new_cost <= cost or damping > 1e8:
                break
            damping *= 10.0
        if not new_cost <= cost:  # no damping helps: at the minimum to rounding (or NaN)
            return R, t, iteration, True
        R, t, residuals, jacobian, cost = R_new, t_new, new_residuals, new_jacobian, new_cost
        damping = max(damping / 10.0, 1e-9)
        size = np.linalg.norm(step[:3]) + np.linalg.norm(step[3:]) / max(np.linalg.norm(t), 1e-300)
        if size < step_tolerance:
            return R, t, iteration, True
    return R, t, max_iterations, False
