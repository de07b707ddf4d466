"""The documented reduced model from ONE view of a planar target: pinhole with fx = fy,
the principal point at the image centre, no distortion (one homography gives Zhang's two
constraints on K: enough for the focal length alone)."""
from __future__ import annotations

import numpy as np

from rigcal.calib import poses
from rigcal.calib.calibration_inputs import (MIN_POINTS_3D_VIEW, check_image_size,
                                             check_pixels, check_points, image_centre,
                                             spans_3d)
from rigcal.calib.linear import homography
from rigcal.calib.models import project
from rigcal.calib.pnp import solve_pnp
from rigcal.calib.single import SingleCalibration, SingleOptions
from rigcal.calib.view_calibration import plane_frame
from rigcal.errors import InputError

# One view of a plane: below this tilt (plane normal vs optical axis) the focal length of the
# reduced model is unobservable (its std grows as 1/tilt); refuse rather than guess.
MIN_PLANAR_TILT_DEG = 10.0


def _focal_from_homography(H: np.ndarray, centre: np.ndarray) -> float:
    """f of K = [[f, 0, cx], [0, f, cy], [0, 0, 1]] from one plane homography (3, 3) with a
    known principal point: Zhang's two constraints (eq. 3–4) on w = K^-T K^-1 ∝ diag(1, 1, f^2)
    after moving the principal point to the origin, solved for f^2 in least squares."""
    shift = np.array([[1.0, 0.0, -centre[0]], [0.0, 1.0, -centre[1]], [0.0, 0.0, 1.0]])
    (a1, a2), (b1, b2), (c1, c2) = (shift @ H)[:, :2]
    coefficients = np.array([c1 * c2, c1 * c1 - c2 * c2])
    constants = np.array([a1 * a2 + b1 * b2, a1 * a1 + b1 * b1 - a2 * a2 - b2 * b2])
    denominator = coefficients @ coefficients
    f2 = -(coefficients @ constants) / denominator if denominator > 0 else -1.0
    return float(np.sqrt(f2)) if f2 > 0 else float("nan")


def calibrate_view_planar(points, pixels, *, image_size) -> SingleCalibration:
    """The documented reduced model from ONE view of a planar target: pinhole with
    fx = fy = f, the principal point at the image centre, no distortion.  One homography
    gives 2 constraints on K (Zhang §3.1): enough for f alone, not for a full K.

    points (P, 3) coplanar, pixels (P, 2) NaN unseen.  f from the homography, then f and
    the pose refined in pixels (scipy least squares; std of f from its Jacobian).
    Refuses (InputError) a view whose plane is within MIN_PLANAR_TILT_DEG of fronto-parallel,
    where f is unobservable.
    """
    points = check_points(points)
    pixels = check_pixels(pixels, len(points))[0]
    image_size = check_image_size(image_size)
    seen = np.isfinite(pixels[:, 0])
    if seen.sum() < MIN_POINTS_3D_VIEW:
        raise InputError(f"the view has {seen.sum()} points; needs {MIN_POINTS_3D_VIEW}",
                         source="pixels")
    if spans_3d(points[seen]):
        raise InputError("points are not coplanar: use calibrate_view for a 3-D target",
                         source="points")
    plane = plane_frame(points)
    in_plane = poses.transform(*poses.invert(*plane), points[seen])
    H = homography(in_plane[:, :2], pixels[seen])
    centre = image_centre(image_size)
    f = _focal_from_homography(H, centre)
    pose = solve_pnp(points[seen], pixels[seen], model="pinhole",
                     params=np.r_[f, f, centre] if np.isfinite(f) else np.r_[1.0, 1.0, centre])
    normal_in_cam = pose.R_cam_from_target @ plane.R[:, 2]
    tilt = np.degrees(np.arccos(min(1.0, abs(normal_in_cam[2]))))
    if not np.isfinite(f) or tilt < MIN_PLANAR_TILT_DEG:
        raise InputError(f"the planar target is {tilt:.1f} deg from fronto-parallel (needs "
                         f">= {MIN_PLANAR_TILT_DEG}): one such view cannot determine the focal "
                         "length", source="pixels")

    def residuals(x):
        R = poses.matrix_from_rotvec(x[1:4])
        in_cam = points[seen] @ R.T + x[4:]
        return (project(in_cam, "pinhole", np.r_[x[0], x[0], centre]) - pixels[seen]).ravel()

    x0 = np.r_[f, poses.rotvec_from_matrix(pose.R_cam_from_target), pose.t_cam_from_target]
    import scipy.optimize   # here: 0.16 s of every command's start-up
    solution = scipy.optimize.least_squares(residuals, x0, x_scale="jac", method="lm",
                                            xtol=1e-14, ftol=1e-14)
    x = solution.x
    if not (np.all(np.isfinite(solution.fun)) and np.all(np.isfinite(solution.jac))):
        # LM walked the plane behind the camera (or overflowed): these pixels are no view
        raise InputError("the refinement of f and the pose diverged: the pixels do not fit "
                         "an image of the planar target (wrong ids or detections?)",
                         source="pixels")
    dof = solution.fun.size - x.size
    sigma2 = float(solution.fun @ solution.fun) / max(dof, 1)
    covariance_x = sigma2 * np.linalg.pinv(solution.jac.T @ solution.jac)
    params = np.r_[x[0], x[0], centre]
    covariance = np.zeros((4, 4))
    covariance[:2, :2] = covariance_x[0, 0]
    std = np.array([np.sqrt(covariance_x[0, 0])] * 2 + [np.nan, np.nan])
    R = poses.matrix_from_rotvec(x[1:4])
    residual = np.full((1, len(points), 2), np.nan)
    residual[0, seen] = solution.fun.reshape(-1, 2)
    rms = float(np.sqrt(np.mean(np.sum(residual[0, seen] ** 2, axis=1))))
    warning = ("one view of a planar target: reduced model (pinhole, fx = fy, principal point "
               "at the image centre, no distortion)")
    return SingleCalibration("pinhole", params, image_size, R[None], x[4:][None], std, covariance,
                             rms, np.array([rms]), residual, np.nan,
                             np.zeros((1, len(points)), bool), None,
                             SingleOptions(fixed_centre=True), True, (warning,))
