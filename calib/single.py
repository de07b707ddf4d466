"""Single-camera calibration: linear start, then non-linear refinement of intrinsics,
distortion and every view's pose, for any registered model (CamCal manual §3 e–f, seed 003;
Personnaz & Sturm §3.2.1, seed 002).

Choices, which together cover CamCal's `-m 0…16` (manual §4.5; the table CAMCAL_MODES):

- error space   "pixel": the reprojection error, px (Ceres, calib.bundle);
                "object": CamCal's "mm error", the distance in object space between the
                back-projected ray of the observed pixel and the target point (here the
                perpendicular distance in the camera frame, 2 components per point, metres;
                scipy least_squares with a sparse finite-difference Jacobian, because the
                Ceres engine has pixel residuals only and the ray depends on the
                model's iterative unprojection).
- correspondence "point": the observation is the image of the point;
                "ellipse": the observation is the centre of the ellipse fitted to an imaged
                disk, which is *not* the image of the disk's centre under perspective and
                distortion.  The exact conic of every projected circle (targets.disk_bias.
                perspective_bias) predicts that bias with the current camera and pose; it is
                subtracted from the measurements and the problem re-solved, a few rounds
                (the bias varies slowly with the parameters, so this converges in 2–3).
- fixed centre  cx, cy held at the image centre ((w − 1)/2, (h − 1)/2 in rigcal's pixel
                convention).

Initialisation: a 3-D (non-coplanar) target uses Faugeras–Toscani on the view with the most
points (CamCal §3 e) and PnP for the other views; a planar target uses Zhang over >= 2 views
(zero skew) or >= 3 (with skew).  One view of a plane cannot determine K: `calibrate_single`
refuses it, and calib.planar_view.calibrate_view_planar gives the documented reduced model
(pinhole, fx = fy, principal point at the image centre, no distortion).

The solvers are calib.single_solvers'; the checks of the inputs calib.calibration_inputs';
the linear starts and per-view calibration (Personnaz §3.2.1) calib.view_calibration's.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple, Sequence

import numpy as np

from rigcal.calib import poses
from rigcal.calib.bundle import LOSSES
from rigcal.calib.calibration_inputs import (MIN_PLANAR_VIEWS, MIN_POINTS_3D_VIEW,
                                             check_image_size, check_pixels, check_points,
                                             check_view_geometry, check_weights, image_centre,
                                             spans_3d)
from rigcal.calib.camera import Camera
from rigcal.calib.linear import LinearCalibration, toscani
from rigcal.calib.models import model_info, project
from rigcal.calib.pnp import solve_pnp
from rigcal.calib.regularization import regularization_priors
from rigcal.calib.splined import CORE as SPLINED_CORE
from rigcal.calib.splined import check_name as check_splined_name
from rigcal.calib.splined import is_splined
from rigcal.calib.splined import priors as splined_priors
from rigcal.calib.splined import resolve_name as resolve_splined_name
from rigcal.calib.splined import start_params as splined_start_params
from rigcal.calib.single_solvers import Solved, TargetShape, solve_object, solve_pixel
from rigcal.calib.outliers import OutlierThreshold
from rigcal.calib.target_warp import (target_warp_basis, undetermined_warp_warning,
                                      warp_determined, warped_points)
from rigcal.calib.view_calibration import (cam_from_target_of, params_from_linear,
                                           wide_angle_start, zhang_in_target_frame)
from rigcal.errors import InputError
from rigcal.targets.disk_bias import perspective_bias
from rigcal.targets.specs.base import Circles

ERROR_SPACES = ("pixel", "object")
CORRESPONDENCES = ("point", "ellipse")


@dataclasses.dataclass(frozen=True)
class CamcalMode:
    """One of CamCal's `-m` camera models (manual §4.5) in rigcal's terms."""

    model: str
    error_space: str
    correspondence: str
    fixed_centre: bool


def _camcal_modes() -> dict[int, CamcalMode]:
    """CamCal manual §4.5: #0–#6 without distortion, #3 and #7–#16 with the distortion model
    of the same number (§2.4; #3 uses #7's radial model), mm error except #0 and #4."""
    modes = {
        0: CamcalMode("pinhole", "pixel", "point", False),
        1: CamcalMode("pinhole", "object", "point", False),
        2: CamcalMode("pinhole", "object", "point", True),
        3: CamcalMode("camcal7", "object", "point", False),
        4: CamcalMode("pinhole", "pixel", "ellipse", False),
        5: CamcalMode("pinhole", "object", "ellipse", False),
        6: CamcalMode("pinhole", "object", "ellipse", True),
    }
    modes.update({n: CamcalMode(f"camcal{n}", "object", "ellipse", False) for n in range(7, 17)})
    return modes


#: CamCal's `-m <id>` -> (model, error space, correspondence, fixed centre).
CAMCAL_MODES: dict[int, CamcalMode] = _camcal_modes()
DEFAULT_CAMCAL_MODE = 7


@dataclasses.dataclass(frozen=True)
class SingleOptions:
    """How to refine.

    error_space          "pixel" | "object" (CamCal's mm error; see the module docstring)
    correspondence       "point" | "ellipse" (disk targets: ellipse centres, bias removed)
    fixed_centre         hold cx, cy at the image centre
    fixed                further parameter names held fixed, e.g. ("alpha",)
    loss, loss_scale     "none" | "huber" | "cauchy"; scale in px (pixel) or metres (object)
    outlier_threshold    drop observations whose error exceeds this (px or metres) and
                         re-solve, until none does; None: never, unless reject_outliers
    reject_outliers      pixel error space: reject beyond outlier_threshold, or when it is
                         None beyond calib.outliers.automatic_threshold (`rigcal calibrate`'s
                         default; the library's is the plain problem)
    compute_covariance   parameter covariance and standard deviations
    ellipse_rounds       bias-removal rounds for "ellipse" (each a full re-solve)
    estimate_target_shape  also estimate a planar target's deflection (calib.bundle.
                         target_warp_basis: kx, ky at the centre along the normal, m),
                         as mrcal's calobject_warp; error space "pixel" only.  None: for a
                         planar target in the pixel error space, kept when the views
                         determine it (rig.calibrate's rule, WARP_DETERMINED_FRACTION), else
                         solved flat with a warning
    regularize           mrcal's light priors on the distortion and the principal point
                         (calib.regularization), pixel error space only; `rigcal
                         calibrate`'s default (the library's is the plain problem).  A
                         splined model always has its own (calib.splined.priors)
    """

    error_space: str = "pixel"
    correspondence: str = "point"
    fixed_centre: bool = False
    fixed: Sequence[str] = ()
    loss: str = "none"
    loss_scale: float = 1.0
    outlier_threshold: float | None = None
    reject_outliers: bool = False
    compute_covariance: bool = True
    ellipse_rounds: int = 3
    estimate_target_shape: bool | None = False
    regularize: bool = False

    def __post_init__(self):
        if self.error_space not in ERROR_SPACES:
            raise InputError(f"must be one of {ERROR_SPACES}, got {self.error_space!r}",
                             source="options.error_space")
        if self.correspondence not in CORRESPONDENCES:
            raise InputError(f"must be one of {CORRESPONDENCES}, got {self.correspondence!r}",
                             source="options.correspondence")
        if self.loss not in LOSSES:
            raise InputError(f"must be one of {LOSSES}, got {self.loss!r}", source="options.loss")
        if not (np.isfinite(self.loss_scale) and self.loss_scale > 0):
            raise InputError("must be a finite number > 0", source="options.loss_scale")
        if self.outlier_threshold is not None and not (np.isfinite(self.outlier_threshold)
                                                       and self.outlier_threshold > 0):
            raise InputError("must be None or a finite number > 0",
                             source="options.outlier_threshold")
        if not (isinstance(self.ellipse_rounds, int) and self.ellipse_rounds >= 1):
            raise InputError("must be an integer >= 1", source="options.ellipse_rounds")
        if self.estimate_target_shape not in (True, False, None):
            raise InputError("must be True, False or None (automatic)",
                             source="options.estimate_target_shape")
        if self.reject_outliers and self.error_space != "pixel" and \
                self.outlier_threshold is None:
            raise InputError("the automatic outlier threshold is in pixels; give "
                             "outlier_threshold (metres) for the object error space",
                             source="options.reject_outliers")
        if self.estimate_target_shape and self.error_space != "pixel":
            raise InputError("the target's shape is estimated in the pixel error space only "
                             f"(got error_space {self.error_space!r})",
                             source="options.estimate_target_shape")
        if self.regularize and self.error_space != "pixel":
            raise InputError("the priors are in pixels: regularize in the pixel error space "
                             f"only (got error_space {self.error_space!r})",
                             source="options.regularize")

    @classmethod
    def from_camcal(cls, mode: int, **overrides) -> tuple[str, "SingleOptions"]:
        """(model, options) of CamCal's `-m mode`."""
        if mode not in CAMCAL_MODES:
            raise InputError(f"CamCal camera model id must be 0..16, got {mode!r}", source="-m")
        m = CAMCAL_MODES[mode]
        return m.model, cls(error_space=m.error_space, correspondence=m.correspondence,
                            fixed_centre=m.fixed_centre, **overrides)


@dataclasses.dataclass(frozen=True)
class SingleCalibration:
    """A camera calibrated from V views of a known target.

    model, params (N,), image_size (w, h)
    R_cam_from_target (V, 3, 3), t_cam_from_target (V, 3): every view's pose, metres
    params_std (N,): standard deviations (NaN where fixed or not computed)
    covariance (N, N) of the intrinsics (marginal over the poses; zero rows where fixed), or None
    rms_px: RMS over inlier points of |reprojection error| (per point, like OpenCV),
    unweighted: every point counts once whatever its weight
    view_rms_px (V,) likewise; residuals_px (V, P, 2) projection − observation
    (bias-corrected for "ellipse"), NaN where unseen, unweighted
    weights (V, P) the observations' weights on the squared error (NaN where unseen), None
    when unweighted; weighted_rms_px sqrt(sum w |r|^2 / sum w) over the inliers (= rms_px
    unweighted): the RMS of the problem that was solved
    rms_object_m: RMS object-space distance (error_space "object"), else NaN
    outliers (V, P) bool: observations the outlier loop rejected
    linear: the linear start (Toscani for 3-D targets), None otherwise
    options: the SingleOptions used; reduced: a documented reduced model (one planar view)
    warnings: messages for the user
    target_warp (2,) the target's estimated deflection kx, ky (m; calib.bundle.
    target_warp_basis), None unless options.estimate_target_shape; target_warp_std (2,)
    its std (NaN when the covariance is not computed), None likewise.  residuals_px are
    those of the warped target.
    outlier_threshold: calib.outliers.OutlierThreshold rejected beyond, None without
    """

    model: str
    params: np.ndarray
    image_size: tuple[int, int]
    R_cam_from_target: np.ndarray
    t_cam_from_target: np.ndarray
    params_std: np.ndarray
    covariance: np.ndarray | None
    rms_px: float
    view_rms_px: np.ndarray
    residuals_px: np.ndarray
    rms_object_m: float
    outliers: np.ndarray
    linear: LinearCalibration | None
    options: SingleOptions
    reduced: bool
    warnings: tuple[str, ...]
    target_warp: np.ndarray | None = None
    target_warp_std: np.ndarray | None = None
    outlier_threshold: OutlierThreshold | None = None
    weights: np.ndarray | None = None
    weighted_rms_px: float = float("nan")

    def camera(self, *, name: str = "camera", view: int | None = None) -> Camera:
        """The calibrated camera; with `view`, cam_from_rig = that view's cam_from_target
        (CamCal's .cam holds the pose of its one view)."""
        pose = (poses.Pose(np.eye(3), np.zeros(3)) if view is None else
                poses.Pose(self.R_cam_from_target[view], self.t_cam_from_target[view]))
        return Camera(name, self.model, self.params, self.image_size, pose)


# -------------------------------------------------------------------- initialisation --

class _Start(NamedTuple):
    """Initial intrinsics (N,), poses R (V, 3, 3), t (V, 3) and the linear result."""

    params: np.ndarray
    R: np.ndarray
    t: np.ndarray
    linear: LinearCalibration | None


def _start_3d(points, pixels, model, image_size, fixed_centre) -> _Start:
    """Toscani (CamCal §3 e) on the best-seen view, PnP for every view."""
    seen = np.isfinite(pixels[..., 0])
    best = int(np.argmax(seen.sum(axis=1)))
    info = model_info(model)
    linear = toscani(points[seen[best]], pixels[best, seen[best]], zero_skew=not info.has_skew)
    params = params_from_linear(linear.K, model)
    if fixed_centre:
        params[2:4] = image_centre(image_size)
    R, t = [], []
    for view, mask in zip(pixels, seen):
        pnp = solve_pnp(points[mask], view[mask], model=model, params=params)
        R.append(pnp.R_cam_from_target)
        t.append(pnp.t_cam_from_target)
    return _Start(params, np.array(R), np.array(t), linear)


def _start_planar(points, pixels, model, image_size, fixed_centre) -> _Start:
    """Zhang over every view (zero skew unless the model has skew)."""
    info = model_info(model)
    min_views = MIN_PLANAR_VIEWS if info.has_skew else 2
    if len(pixels) < min_views:
        raise InputError(f"{len(pixels)} view(s) of a planar target cannot determine K "
                         f"(model {model!r} needs {min_views}); for one view use "
                         "calibrate_view_planar (a documented reduced model)", source="pixels")
    linear, R, t = zhang_in_target_frame(points, pixels, zero_skew=not info.has_skew,
                                         image_size=image_size)
    params = params_from_linear(linear.K, model)
    if fixed_centre:
        params[2:4] = image_centre(image_size)
    return _Start(params, np.asarray(R), np.asarray(t), None)


def _start_wide(points, pixels, model, image_size, fixed_centre) -> _Start:
    """A wide-angle model, planar or 3-D target: no pinhole start (wide_angle_start)."""
    result = wide_angle_start(points, pixels, model=model, image_size=image_size)
    params = result.intrinsics[0].copy()
    if fixed_centre:
        params[2:4] = image_centre(image_size)
    pose = cam_from_target_of(result)
    return _Start(params, pose.R, pose.t, None)


def _start_splined(points, pixels, model, image_size, circles, options, weights=None
                   ) -> tuple[str, _Start]:
    """(full name, start) of mrcal's splined model: a stereographic calibration (calib.
    splined) with the same weights, its core and poses, every knot 0; the configuration
    completed from it."""
    stereographic = calibrate_single(
        points, pixels, model="stereographic", image_size=image_size, circles=circles,
        options=dataclasses.replace(options, fixed=(), compute_covariance=False),
        weights=weights)
    name = resolve_splined_name(model, stereographic.params, image_size)
    return name, _Start(splined_start_params(name, stereographic.params),
                        stereographic.R_cam_from_target, stereographic.t_cam_from_target, None)


# ------------------------------------------------------------------------ calibration --

def _fixed_mask(model: str, options: SingleOptions) -> np.ndarray:
    names = model_info(model).param_names
    fixed = list(options.fixed) + (["cx", "cy"] if options.fixed_centre else [])
    unknown = [n for n in fixed if n not in names]
    if unknown:
        raise InputError(f"unknown parameter(s) {unknown} for model {model!r}; known: "
                         f"{', '.join(names)}", source="options.fixed")
    return np.isin(np.array(names), fixed)


def _disk_bias(model, params, R, t, circles, view, point) -> np.ndarray:
    """(K, 2) ellipse centre − image of the disk centre for every observation."""
    bias = np.zeros((len(view), 2))
    for v in np.unique(view):
        rows = np.flatnonzero(view == v)
        subset = Circles(circles.centres[point[rows]], circles.axis_u[point[rows]],
                         circles.axis_v[point[rows]])
        bias[rows] = perspective_bias(lambda x: project(x, model, params), R[v], t[v],
                                      subset).bias
    return bias


def calibrate_single(points, pixels, *, model: str, image_size, circles=None,
                     options: SingleOptions = SingleOptions(),
                     weights=None) -> SingleCalibration:
    """One camera from V views of a known target.

    points (P, 3) target frame, metres; pixels (V, P, 2) or (P, 2), NaN where unseen;
    model: a registered model; image_size (width, height);
    circles: targets.specs.base.Circles of the P disks (needed for correspondence "ellipse");
    weights (V, P) or (P,) > 0 where seen, or None (all 1): each observation's weight on its
    squared error (1/sigma^2 up to a common factor; e.g. mrcal's corner levels,
    calib.corners), in the refinement (pixel or object space), never in the linear start
    (Zhang, Toscani, PnP: a start, refined from).  The residual variance behind params_std
    is the unit-weight one, sum w |r|^2 / dof (calib.bundle).  Outliers are tested on the
    weighted error sqrt(w / max w) |r| (calib.outliers).
    A 3-D target may be seen once; a planar one needs >= 2 views (3 with skew).
    options.estimate_target_shape: the target (planar) is X_i + B_i k with k its
    deflection (calib.target_warp.target_warp_basis), estimated with the camera.
    mrcal's splined stereographic model (calib.splined) starts from a stereographic fit,
    whose core (fx fy cx cy) it then holds fixed; a name without its configuration gets
    one from that fit, and the result's model is the full name.
    Returns SingleCalibration; InputError for bad or insufficient input.
    """
    splined = is_splined(model)
    if splined:
        check_splined_name(model)   # before the stereographic fit it starts from
    info = None if splined else model_info(model)
    points = check_points(points)
    pixels = check_pixels(pixels, len(points))
    weights = check_weights(weights, pixels)
    image_size = check_image_size(image_size)
    seen = np.isfinite(pixels[..., 0])
    per_view = seen.sum(axis=1)
    if np.any(per_view < MIN_POINTS_3D_VIEW):
        bad = int(np.argmin(per_view))
        raise InputError(f"view {bad} has {per_view[bad]} points; calibration needs "
                         f"{MIN_POINTS_3D_VIEW} per view", source="pixels")
    if options.correspondence == "ellipse" and circles is None:
        raise InputError("correspondence 'ellipse' needs the target's circles",
                         source="circles")
    check_view_geometry(points, pixels)
    if splined:  # the start names the model: it is configured from the start's fit
        model, start = _start_splined(points, pixels, model, image_size, circles, options,
                                      weights)
        info = model_info(model)
        if options.error_space != "pixel":   # the object-space solver holds a mask exactly
            options = dataclasses.replace(options, fixed=tuple(options.fixed) + SPLINED_CORE)
        fixed = _fixed_mask(model, options)
    else:
        fixed = _fixed_mask(model, options)
        if info.wide_angle:
            start_of = _start_wide
        else:
            start_of = _start_3d if spans_3d(points[seen.any(axis=0)]) else _start_planar
        start = start_of(points, pixels, model, image_size, options.fixed_centre)
    fixed_arg = ([n for n, f in zip(info.param_names, fixed) if f]
                 if options.error_space == "pixel" else fixed)
    automatic = options.estimate_target_shape is None
    shape = _target_shape(points, options)
    solved_options = dataclasses.replace(options, compute_covariance=True) \
        if automatic and shape is not None else options     # the warp is judged by its std
    view, point = np.nonzero(seen)
    priors = _priors(model, image_size, 2 * points.shape[0] * len(pixels), start, options)
    weight = None if weights is None else weights[view, point]
    solved, observed = _solve(model, start, points, pixels[view, point], view, point,
                              fixed_arg, solved_options, shape, circles, priors, weight)
    if automatic and shape is not None and \
            not warp_determined(points, solved.target_warp_std):
        warning = undetermined_warp_warning(solved.target_warp_std)
        solved, observed = _solve(model, start, points, pixels[view, point], view, point,
                                  fixed_arg, options, None, circles, priors, weight)
        solved, shape = solved._replace(warnings=solved.warnings + (warning,)), None
    result = _result(model, image_size, points, pixels, observed, view, point, solved,
                     start.linear, options, None if shape is None else shape.basis, weights)
    if not splined or priors is None:
        return result
    held = result.params_std.copy()   # the core, held by its prior: no std of its own
    held[:len(SPLINED_CORE)] = np.nan
    return dataclasses.replace(result, params_std=held)


def _priors(model, image_size, num_measurements, start, options) -> list | None:
    """The pixel error space's priors (1,) of calib.regularization, None without: a splined
    model's own (light on its knots, which views may leave unseen; its core held:
    calib.splined.priors), other models' with options.regularize.  num_measurements:
    2 per target point in every view, seen or not (calib.regularization's count)."""
    if options.error_space != "pixel":
        return None
    if is_splined(model):
        return splined_priors(model, image_size, num_measurements, start.params[:4])
    if not options.regularize:
        return None
    prior = regularization_priors([model], [image_size], num_measurements)[0]
    return [prior] if prior.size else None


def _solve(model, start, points, measured, view, point, fixed, options, shape, circles,
           priors=None, weights=None) -> tuple[Solved, np.ndarray]:
    """(Solved, the observations it fitted (K, 2): measured less each disk's bias for
    correspondence "ellipse") of the refinement from `start`, in options' error space;
    priors: calib.regularization's for the pixel error space's bundle, or None;
    weights (K,) on the squared errors, or None."""
    solve = solve_pixel if options.error_space == "pixel" else solve_object
    if priors is not None:
        solve = functools.partial(solve_pixel, priors=priors)
    params, R, t = start.params, start.R, start.t
    bias = np.zeros_like(measured)
    rounds = options.ellipse_rounds if options.correspondence == "ellipse" else 1
    for _ in range(rounds):
        if options.correspondence == "ellipse":
            bias = _disk_bias(model, params, R, t, circles, view, point)
        solved = solve(model, params, R, t, points, measured - bias, view, point, fixed,
                       options, shape, weights=weights)
        params, R, t = solved.params, solved.R, solved.t
        if shape is not None:  # the next ellipse round starts from this warp
            shape = shape._replace(warp=solved.target_warp)
    return solved, measured - bias


def _target_shape(points: np.ndarray, options: SingleOptions) -> TargetShape | None:
    """The warp to estimate (options.estimate_target_shape; None: a planar target's in the
    pixel error space), from a flat start; None without."""
    if options.estimate_target_shape is None:
        if spans_3d(points) or options.error_space != "pixel":
            return None
    elif not options.estimate_target_shape:
        return None
    if spans_3d(points):
        raise InputError("the target's shape (a deflection of a plane) needs a planar "
                         "target; these points are 3-D", source="options.estimate_target_shape")
    basis = target_warp_basis(points)
    return TargetShape(basis, np.zeros(basis.shape[-1]))


def _result(model, image_size, points, pixels, observed, view, point, solved: Solved, linear,
            options, warp_basis: np.ndarray | None = None,
            weights: np.ndarray | None = None) -> SingleCalibration:
    residuals = np.full(pixels.shape, np.nan)
    points = warped_points(points, warp_basis, solved.target_warp)
    in_cam = np.einsum("kij,kj->ki", solved.R[view], points[point]) + solved.t[view]
    residuals[view, point] = project(in_cam, model, solved.params) - observed
    outliers = np.zeros(pixels.shape[:2], bool)
    outliers[view[solved.outliers], point[solved.outliers]] = True
    squared = np.where(outliers, np.nan, np.sum(residuals ** 2, axis=-1))
    weight = np.where(np.isnan(squared), np.nan, 1.0 if weights is None else weights)
    return SingleCalibration(
        model, solved.params, image_size, solved.R, solved.t, solved.std, solved.covariance,
        float(np.sqrt(np.nanmean(squared))), np.sqrt(np.nanmean(squared, axis=1)), residuals,
        solved.rms_object_m, outliers, linear, options, False, solved.warnings,
        solved.target_warp, solved.target_warp_std, solved.outlier_threshold, weights,
        float(np.sqrt(np.nansum(weight * squared) / np.nansum(weight))))
