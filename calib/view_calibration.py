"""Per-view calibration (Personnaz & Sturm §3.2.1, CamCal §3 e–f): a camera calibrated
alone from one image of a 3-D target (calibrate_view), or from all its views of a planar
target (calibrate_camera_planar: Zhang, then one bundle), and the linear starts they and
calib.single share.

Poses are named by frame: every result gives each view's cam_from_target.  The bundle
behind them (single_camera_bundle) has one camera, held at the rig frame (cam_from_rig the
identity), so its rig_from_target is each view's cam_from_target (cam_from_target_of).
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

from rigcal.calib import poses
from rigcal.calib.bundle import (BundleOptions, BundleProblem, BundleResult, Observations,
                                 bundle_adjust)
from rigcal.calib.calibration_inputs import (MIN_POINTS_3D_VIEW, check_image_size,
                                             check_pixels, check_points, check_view_geometry,
                                             image_centre)
from rigcal.calib.linear import CriticalViews, dlt, zhang, zhang_known_centre
from rigcal.calib.models import model_info, project
from rigcal.calib.pnp import solve_pnp
from rigcal.calib.wide_start import wide_angle_starts
from rigcal.errors import InputError


class ViewEstimate(NamedTuple):
    """One camera calibrated from one view (calibrate_view).

    params (N,) in the model's order; R_cam_from_target (3, 3), t_cam_from_target (3,) m;
    rms_px the RMS over the view's points of |reprojection error| (per point)."""

    params: np.ndarray
    R_cam_from_target: np.ndarray
    t_cam_from_target: np.ndarray
    rms_px: float


class PlanarCameraEstimate(NamedTuple):
    """One camera calibrated from V views of a planar target (calibrate_camera_planar).

    params (N,); R_cam_from_target (V, 3, 3), t_cam_from_target (V, 3) m;
    view_rms_px (V,) the RMS of |reprojection error| over each view's points."""

    params: np.ndarray
    R_cam_from_target: np.ndarray
    t_cam_from_target: np.ndarray
    view_rms_px: np.ndarray


def params_from_linear(K: np.ndarray, model: str) -> np.ndarray:
    """A model's parameters from a linear K (3, 3): fx, fy, cx, cy, skew and the
    distortion centre from K; every distortion coefficient 0."""
    from_K = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "s": K[0, 1],
              "xc": K[0, 2], "yc": K[1, 2]}
    return np.array([from_K.get(name, 0.0) for name in model_info(model).param_names])


def plane_frame(points: np.ndarray) -> poses.Pose:
    """target_from_plane for coplanar points (P, 3): the plane's own frame has z = 0."""
    centre = points.mean(axis=0)
    _, _, Vt = np.linalg.svd(points - centre)
    R = Vt.T if np.linalg.det(Vt) > 0 else Vt.T @ np.diag([1.0, 1.0, -1.0])
    return poses.Pose(R, centre)


def zhang_in_target_frame(points: np.ndarray, pixels: np.ndarray, *, zero_skew: bool,
                          image_size: tuple[int, int] | None = None):
    """Zhang over all views of a planar target given in any frame: solved in the plane's
    own frame (z = 0), the poses carried back to the target's.  When the views cannot
    determine all of K (Zhang fails or puts the principal point off the image) and
    image_size is given, the start takes the principal point at the image centre
    (calib.linear.zhang_known_centre): the bundle after it frees it again.

    points (P, 3) coplanar, pixels (V, P, 2) NaN unseen.
    Returns (ZhangCalibration, R_cam_from_target (V, 3, 3), t_cam_from_target (V, 3))."""
    plane = plane_frame(points)
    in_plane = poses.transform(*poses.invert(*plane), points)
    seen = np.isfinite(pixels[..., 0])
    planes, images = [in_plane[s] for s in seen], [p[s] for p, s in zip(pixels, seen)]
    try:
        linear = zhang(planes, images, zero_skew=zero_skew)
    except CriticalViews:
        raise
    except InputError:   # B not positive definite: full rank, but noise outweighs the views
        if image_size is None:
            raise
        linear = None
    if image_size is not None and (linear is None or not _inside(linear.K[:2, 2], image_size)):
        # A principal point off the image is no camera's: Zhang's five unknowns were not
        # determined by these views (real data: EuRoC's 30 near-equal poses of a strongly
        # distorted lens put it at (-290, 1005) in a 752 x 480 image, and the bundle from
        # there stays in a wrong minimum; from the image centre it reaches fx 478 px).
        linear = zhang_known_centre(planes, images, centre=image_centre(image_size))
    # cam_from_target = cam_from_plane ∘ plane_from_target
    R, t = poses.compose(linear.R_cam_from_target, linear.t_cam_from_target,
                         *poses.invert(*plane))
    return linear, R, t


def _inside(point: np.ndarray, image_size: tuple[int, int]) -> bool:
    return bool(0 <= point[0] <= image_size[0] and 0 <= point[1] <= image_size[1])


def cam_from_target_of(result: BundleResult) -> poses.Pose:
    """Pose(R (V, 3, 3), t (V, 3)): every view's cam_from_target, from a bundle of one camera
    held at the rig frame (its rig_from_target, since cam_from_rig is the identity)."""
    return result.rig_from_target


def calibrate_view(points: np.ndarray, pixels: np.ndarray, *, model: str,
                   image_size: tuple[int, int],
                   fixed: Sequence[str] | None = None) -> ViewEstimate:
    """Per-view calibration from one image of a 3-D target (Personnaz §3.2.1, CamCal §3 e–f).

    points (P, 3), pixels (P, 2) NaN where unseen.  Normalized DLT, K R t by RQ
    (zero skew when the model has none), then every parameter refined with
    distortion (Ceres).  A small target seen by a long lens makes this cost
    multi-modal: the DLT's principal point, biased by the unmodelled distortion,
    can start the refinement in a wrong basin (measured on the personnaz preset:
    RMS 0.35–0.45 px instead of 0.13 px in 7 of 28 views).  So a second start —
    DLT focal lengths, principal point and distortion centre at the image centre,
    pose by PnP — is refined too, and the lower cost wins.
    Returns a ViewEstimate (params, R_cam_from_target, t_cam_from_target, rms_px).
    """
    info = model_info(model)
    points = check_points(points)
    pixels = check_pixels(pixels, len(points))
    if len(pixels) != 1:
        raise InputError(f"must be one view (P, 2), got {len(pixels)}", source="pixels")
    pixels = pixels[0]
    image_size = check_image_size(image_size)
    seen = np.isfinite(pixels[:, 0])
    if seen.sum() < MIN_POINTS_3D_VIEW:
        raise InputError(f"a view has {seen.sum()} points; per-view calibration needs "
                         f"{MIN_POINTS_3D_VIEW}", source="pixels")
    check_view_geometry(points, pixels[None])
    linear = dlt(points[seen], pixels[seen], zero_skew=not info.has_skew)
    starts = [(params_from_linear(linear.K, model), linear.R_cam_from_target,
               linear.t_cam_from_target)]
    centred = linear.K.copy()
    centred[:2, 2] = image_centre(image_size)
    centred[0, 1] = 0.0
    centre_start = params_from_linear(centred, model)
    pnp = solve_pnp(points[seen], pixels[seen], model=model, params=centre_start)
    starts.append((centre_start, pnp.R_cam_from_target, pnp.t_cam_from_target))
    results = [single_camera_bundle(model, params, R[None], t[None], points, pixels[None], fixed)
               for params, R, t in starts]
    best = min(results, key=lambda r: r.rms_px)
    cam_from_target = cam_from_target_of(best)
    return ViewEstimate(best.intrinsics[0], cam_from_target.R[0], cam_from_target.t[0],
                        best.rms_px)


def single_camera_bundle(model: str, params: np.ndarray, R: np.ndarray, t: np.ndarray,
                         points: np.ndarray, pixels: np.ndarray,
                         fixed: Sequence[str] | None) -> BundleResult:
    """One camera, V views: intrinsics and the V poses refined (pixels (V, P, 2), NaN
    unseen; R (V, 3, 3), t (V, 3) the start's cam_from_target, read the result's with
    cam_from_target_of)."""
    view, point = np.nonzero(np.isfinite(pixels[..., 0]))
    observations = Observations(np.zeros_like(view), view, point, pixels[view, point])
    problem = BundleProblem([model], [params], poses.Pose(np.eye(3)[None], np.zeros((1, 3))),
                            poses.Pose(R, t), points, observations)
    return bundle_adjust(problem, BundleOptions(vary_extrinsics=False,
                                                fixed_intrinsics=fixed))


def wide_angle_start(points: np.ndarray, pixels: np.ndarray, *, model: str,
                     image_size: tuple[int, int] | None,
                     fixed: Sequence[str] | None = None) -> BundleResult:
    """A wide-angle camera from V views of a target without a pinhole assumption: every
    field-of-view start of calib.wide_start refined by the single-camera bundle, the
    lowest RMS kept.  points (P, 3), pixels (V, P, 2) NaN unseen.
    Returns the BundleResult (read its poses with cam_from_target_of)."""
    if image_size is None:
        raise InputError(f"model {model!r} starts from the image size (its field of view "
                         "is guessed from it); give image_size", source="image_size")
    starts = wide_angle_starts(points, pixels, model=model, image_size=image_size)
    if not starts:
        raise InputError(f"no field of view makes a {model} camera see these views: no "
                         "pose puts every view's points in front of the lens", source="pixels")
    results = [single_camera_bundle(model, s.params, s.R_cam_from_target, s.t_cam_from_target,
                                    points, pixels, fixed) for s in starts]
    return min(results, key=lambda r: r.rms_px)


def calibrate_camera_planar(points: np.ndarray, pixels: np.ndarray, *, model: str,
                            fixed: Sequence[str] | None = None,
                            image_size: tuple[int, int] | None = None) -> PlanarCameraEstimate:
    """One camera from V >= 3 views of a planar target: Zhang over all views, then a
    single-camera bundle (the documented multi-view initialisation); a wide-angle model
    starts without Zhang's pinhole instead (wide_angle_start; image_size needed).

    points (P, 3) coplanar, pixels (V, P, 2) NaN unseen.
    Returns a PlanarCameraEstimate (params, R_cam_from_target, t_cam_from_target,
    view_rms_px).
    """
    info = model_info(model)
    if info.wide_angle:
        result = wide_angle_start(points, pixels, model=model, image_size=image_size,
                                  fixed=fixed)
    else:
        linear, R, t = zhang_in_target_frame(points, pixels, zero_skew=not info.has_skew,
                                             image_size=image_size)
        result = single_camera_bundle(model, params_from_linear(linear.K, model), R, t,
                                      points, pixels, fixed)
    cam_from_target = cam_from_target_of(result)
    in_cam = poses.transform(cam_from_target.R[:, None], cam_from_target.t[:, None],
                             points[None])
    residuals = project(in_cam, model, result.intrinsics[0]) - pixels
    per_view = np.sqrt(np.nanmean(np.sum(residuals ** 2, axis=-1), axis=1))
    return PlanarCameraEstimate(result.intrinsics[0], cam_from_target.R, cam_from_target.t,
                                per_view)
