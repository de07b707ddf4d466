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
refuses it, and `calibrate_view_planar` gives the documented reduced model (pinhole, fx = fy,
principal point at the image centre, no distortion).
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple, Sequence

import numpy as np
import scipy.optimize
import scipy.sparse

from rigcal.calib import _validation as check
from rigcal.calib import poses
from rigcal.calib.bundle import (LOSSES, BundleOptions, BundleProblem, BundleResult,
                                 Observations, bundle_adjust, target_warp_basis, warped_points)
from rigcal.calib.camera import Camera
from rigcal.calib.linear import LinearCalibration, dlt, homography, toscani, zhang
from rigcal.calib.models import model_info, project, unproject
from rigcal.calib.pnp import solve_pnp
from rigcal.errors import InputError

ERROR_SPACES = ("pixel", "object")
CORRESPONDENCES = ("point", "ellipse")
# A 3-D target view needs this many points for DLT + distortion (DLT alone needs 6).
MIN_POINTS_3D_VIEW = 12
# Zhang needs 3 views of a plane for a K with skew, 2 without.
MIN_PLANAR_VIEWS = 3
# One view of a plane: below this tilt (plane normal vs optical axis) the focal length of the
# reduced model is unobservable (its std grows as 1/tilt); refuse rather than guess.
MIN_PLANAR_TILT_DEG = 10.0
# The object-space outlier loop re-solves at most this many times (as calib.bundle's default).
MAX_OUTLIER_ROUNDS = 10
# Relative coplanarity tolerance (smallest / largest singular value of the centred points).
_COPLANAR_TOLERANCE = 1e-6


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
                         re-solve, until none does; None: never
    compute_covariance   parameter covariance and standard deviations
    ellipse_rounds       bias-removal rounds for "ellipse" (each a full re-solve)
    estimate_target_shape  also estimate a planar target's deflection (calib.bundle.
                         target_warp_basis: kx, ky at the centre along the normal, m),
                         as mrcal's calobject_warp; error space "pixel" only
    """

    error_space: str = "pixel"
    correspondence: str = "point"
    fixed_centre: bool = False
    fixed: Sequence[str] = ()
    loss: str = "none"
    loss_scale: float = 1.0
    outlier_threshold: float | None = None
    compute_covariance: bool = True
    ellipse_rounds: int = 3
    estimate_target_shape: bool = False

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
        if not isinstance(self.estimate_target_shape, bool):
            raise InputError("must be True or False", source="options.estimate_target_shape")
        if self.estimate_target_shape and self.error_space != "pixel":
            raise InputError("the target's shape is estimated in the pixel error space only "
                             f"(got error_space {self.error_space!r})",
                             source="options.estimate_target_shape")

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
    rms_px: RMS over inlier points of |reprojection error| (per point, like OpenCV)
    view_rms_px (V,); residuals_px (V, P, 2) projection − observation (bias-corrected for
    "ellipse"), NaN where unseen
    rms_object_m: RMS object-space distance (error_space "object"), else NaN
    outliers (V, P) bool: observations the outlier loop rejected
    linear: the linear start (Toscani for 3-D targets), None otherwise
    options: the SingleOptions used; reduced: a documented reduced model (one planar view)
    warnings: messages for the user
    target_warp (2,) the target's estimated deflection kx, ky (m; calib.bundle.
    target_warp_basis), None unless options.estimate_target_shape; target_warp_std (2,)
    its std (NaN when the covariance is not computed), None likewise.  residuals_px are
    those of the warped target.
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

    def camera(self, *, name: str = "camera", view: int | None = None) -> Camera:
        """The calibrated camera; with `view`, cam_from_rig = that view's cam_from_target
        (CamCal's .cam holds the pose of its one view)."""
        pose = (poses.Pose(np.eye(3), np.zeros(3)) if view is None else
                poses.Pose(self.R_cam_from_target[view], self.t_cam_from_target[view]))
        return Camera(name, self.model, self.params, self.image_size, pose)


# ----------------------------------------------------------------------- validation --

def _check_points(points) -> np.ndarray:
    points = check.float_array(points, "points")
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"must have shape (P, 3), got {points.shape}", source="points")
    if not np.all(np.isfinite(points)):
        raise InputError("contains NaN or infinite values", source="points")
    return check.bounded(points, "points")


def _check_pixels(pixels, num_points: int) -> np.ndarray:
    """(P, 2) or (V, P, 2) -> (V, P, 2); NaN marks unseen, infinities are refused."""
    pixels = check.float_array(pixels, "pixels")
    if pixels.ndim == 2:
        pixels = pixels[None]
    if pixels.ndim != 3 or pixels.shape[1:] != (num_points, 2):
        raise InputError(f"must have shape (V, {num_points}, 2), got {pixels.shape}",
                         source="pixels")
    if np.any(np.isinf(pixels)) or np.any(np.isnan(pixels[..., 0]) != np.isnan(pixels[..., 1])):
        raise InputError("must be finite, or NaN in both coordinates for an unseen point",
                         source="pixels")
    check.bounded(pixels[np.isfinite(pixels)], "pixels")
    return pixels


def _check_image_size(image_size) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in image_size)
    except (TypeError, ValueError):
        raise InputError(f"must be (width, height), got {image_size!r}",
                         source="image_size") from None
    if width <= 0 or height <= 0:
        raise InputError(f"must be positive, got {image_size!r}", source="image_size")
    return width, height


def _check_view_geometry(points: np.ndarray, pixels: np.ndarray) -> None:
    """InputError, before any solver runs, when the target points seen (P, 3) do not span
    a plane, or a view's pixels (V, P, 2), NaN unseen, do not span an area: a degenerate
    target (all points on a line, a zero-size board) or view (all pixels equal)."""
    seen = np.isfinite(pixels[..., 0])
    check.spanning(points[seen.any(axis=0)], "points", 2, what="target points",
                   purpose="a planar target needs points spanning a plane")
    for view, mask in enumerate(seen):
        check.spanning(points[mask], "points", 2, what=f"target points seen in view {view}",
                       purpose="a view needs target points spanning a plane")
        check.spanning(pixels[view, mask], "pixels", 2, what=f"pixels of view {view}",
                       purpose="a view needs pixels spanning an area of the image (the "
                               "target seen edge-on, or wrong detections?)")


def spans_3d(points: np.ndarray) -> bool:
    """True when points (N, 3) are not coplanar (relative tolerance 1e-6)."""
    singular = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    return bool(singular[2] > _COPLANAR_TOLERANCE * singular[0])


def image_centre(image_size: tuple[int, int]) -> np.ndarray:
    """(2,) the image centre in rigcal's pixels (pixel (0, 0)'s centre at the origin)."""
    return (np.asarray(image_size, dtype=np.float64) - 1) / 2


# -------------------------------------------------------------------- initialisation --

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


def _zhang_in_target_frame(points: np.ndarray, pixels: np.ndarray, *, zero_skew: bool):
    """Zhang over all views of a planar target given in any frame: solved in the plane's
    own frame (z = 0), the poses carried back to the target's.

    points (P, 3) coplanar, pixels (V, P, 2) NaN unseen.
    Returns (ZhangCalibration, R_cam_from_target (V, 3, 3), t_cam_from_target (V, 3))."""
    plane = plane_frame(points)
    in_plane = poses.transform(*poses.invert(*plane), points)
    seen = np.isfinite(pixels[..., 0])
    linear = zhang([in_plane[s] for s in seen], [p[s] for p, s in zip(pixels, seen)],
                   zero_skew=zero_skew)
    # cam_from_target = cam_from_plane ∘ plane_from_target
    R, t = poses.compose(linear.R_cam_from_target, linear.t_cam_from_target,
                         *poses.invert(*plane))
    return linear, R, t


def _start_planar(points, pixels, model, image_size, fixed_centre) -> _Start:
    """Zhang over every view (zero skew unless the model has skew)."""
    info = model_info(model)
    min_views = MIN_PLANAR_VIEWS if info.has_skew else 2
    if len(pixels) < min_views:
        raise InputError(f"{len(pixels)} view(s) of a planar target cannot determine K "
                         f"(model {model!r} needs {min_views}); for one view use "
                         "calibrate_view_planar (a documented reduced model)", source="pixels")
    linear, R, t = _zhang_in_target_frame(points, pixels, zero_skew=not info.has_skew)
    params = params_from_linear(linear.K, model)
    if fixed_centre:
        params[2:4] = image_centre(image_size)
    return _Start(params, np.asarray(R), np.asarray(t), None)


# ------------------------------------------------------------------ pixel-error solve --

class _Solved(NamedTuple):
    """One solve: params (N,), R (V, 3, 3), t (V, 3), std (N,), covariance (N, N) | None,
    outliers (K,) over the observations, rms_object_m, warnings; target_warp (2,) and
    target_warp_std (2,) when the target's shape is estimated, else None."""

    params: np.ndarray
    R: np.ndarray
    t: np.ndarray
    std: np.ndarray
    covariance: np.ndarray | None
    outliers: np.ndarray
    rms_object_m: float
    warnings: tuple[str, ...]
    target_warp: np.ndarray | None = None
    target_warp_std: np.ndarray | None = None


class _TargetShape(NamedTuple):
    """The target's warp to estimate: basis (P, 3, 2) (calib.bundle.target_warp_basis)
    and the start warp (2,)."""

    basis: np.ndarray
    warp: np.ndarray


def _intrinsics_covariance(result: BundleResult, names: Sequence[str]) -> np.ndarray | None:
    """(N, N) covariance of the one camera's intrinsics (zero rows where fixed), or None."""
    if result.covariance is None:
        return None
    covariance = np.zeros((len(names), len(names)))
    rows = [k for k, label in enumerate(result.covariance.labels) if label.block == "intrinsics"]
    index = [list(names).index(result.covariance.labels[k].name) for k in rows]
    covariance[np.ix_(index, index)] = result.covariance.matrix[np.ix_(rows, rows)]
    return covariance


def _solve_pixel(model, start_params, R, t, points, observed, view, point, fixed, options,
                 shape: _TargetShape | None = None) -> _Solved:
    problem = BundleProblem([model], [start_params], poses.Pose(np.eye(3)[None], np.zeros((1, 3))),
                            poses.Pose(R, t), points,
                            Observations(np.zeros_like(view), view, point, observed),
                            target_warp_basis=None if shape is None else shape.basis,
                            target_warp=None if shape is None else shape.warp)
    result = bundle_adjust(problem, BundleOptions(
        vary_extrinsics=False, fixed_intrinsics=list(fixed) or None, loss=options.loss,
        loss_scale_px=options.loss_scale, outlier_threshold_px=options.outlier_threshold,
        compute_covariance=options.compute_covariance))
    covariance = _intrinsics_covariance(result, model_info(model).param_names)
    warnings = list(result.warnings)
    if options.compute_covariance and result.covariance_status != "ok":
        warnings.append(f"covariance not available: {result.covariance_status}")
    if not result.converged:
        warnings.append(f"the refinement did not converge ({result.termination})")
    return _Solved(result.intrinsics[0], result.rig_from_target.R, result.rig_from_target.t,
                   result.intrinsics_std[0], covariance, result.outliers, np.nan,
                   tuple(warnings), result.target_warp, result.target_warp_std)


# ----------------------------------------------------------------- object-space solve --

def _ray_basis(rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (K, 3) perpendicular to rays (K, 3), smooth in the ray (the rays
    are near +z, never along y)."""
    d = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    e1 = np.cross(d, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return e1, np.cross(d, e1)


def object_space_residuals(params, R, t, points, observed, view, point, model) -> np.ndarray:
    """CamCal's mm error: (K, 2) components, metres, of the target point's offset from the
    back-projected ray of its observed pixel, in the camera frame (its norm is the
    perpendicular distance from the point to the line of sight).

    params (N,), R (V, 3, 3), t (V, 3), points (P, 3), observed (K, 2), view/point (K,)."""
    rays = unproject(observed, model, params)
    in_cam = np.einsum("kij,kj->ki", R[view], points[point]) + t[view]
    e1, e2 = _ray_basis(rays)
    return np.stack([np.sum(in_cam * e1, axis=1), np.sum(in_cam * e2, axis=1)], axis=1)


class _Packing:
    """x = (free intrinsics, per view rotvec (3) + t (3))."""

    def __init__(self, params, free, num_views):
        self.params, self.free, self.num_views = params.copy(), free, num_views
        self.num_free = int(free.sum())

    def pack(self, params, R, t) -> np.ndarray:
        return np.concatenate([params[self.free],
                               np.hstack([poses.rotvec_from_matrix(R), t]).ravel()])

    def unpack(self, x):
        params = self.params.copy()
        params[self.free] = x[:self.num_free]
        pose = x[self.num_free:].reshape(self.num_views, 6)
        return params, poses.matrix_from_rotvec(pose[:, :3]), pose[:, 3:]


def _object_sparsity(packing: _Packing, view: np.ndarray) -> scipy.sparse.csr_matrix:
    """Residual rows 2k, 2k+1 depend on the free intrinsics and view[k]'s 6 pose values."""
    rows, cols = [], []
    k = np.arange(len(view))
    for component in (0, 1):
        r = 2 * k + component
        rows.append(np.repeat(r, packing.num_free))
        cols.append(np.tile(np.arange(packing.num_free), len(k)))
        rows.append(np.repeat(r, 6))
        cols.append((packing.num_free + 6 * view[:, None] + np.arange(6)).ravel())
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    return scipy.sparse.csr_matrix((np.ones(len(rows)), (rows, cols)),
                                   shape=(2 * len(view), packing.num_free + 6 * packing.num_views))


def _covariance_from_jacobian(jacobian, residuals, packing: _Packing, num_inliers: int):
    """sigma^2 (J^T J)^-1 restricted to the intrinsics (marginal over the poses)."""
    J = jacobian.toarray() if scipy.sparse.issparse(jacobian) else np.asarray(jacobian)
    dof = 2 * num_inliers - J.shape[1]
    if dof <= 0:
        return None, "fewer residuals than parameters"
    sigma2 = float(residuals @ residuals) / dof
    try:
        inverse = np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return None, "rank deficient Jacobian"
    n = len(packing.params)
    covariance = np.zeros((n, n))
    free = np.flatnonzero(packing.free)
    covariance[np.ix_(free, free)] = sigma2 * inverse[:packing.num_free, :packing.num_free]
    return covariance, "ok"


def _solve_object(model, start_params, R, t, points, observed, view, point, fixed_mask,
                  options: SingleOptions, shape: None = None) -> _Solved:
    # shape: always None (SingleOptions refuses estimate_target_shape in object space)
    packing = _Packing(start_params, ~fixed_mask, len(R))
    inlier = np.ones(len(view), bool)
    warnings: list[str] = []
    x = packing.pack(start_params, R, t)
    start = object_space_residuals(start_params, R, t, points, observed, view, point, model)
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(start))):   # least_squares refuses
        raise InputError("the linear start leaves some rays or poses undefined: the pixels "
                         "do not fit a camera (wrong ids or detections?)", source="pixels")
    for _round in range(1 + MAX_OUTLIER_ROUNDS):
        v, p, o = view[inlier], point[inlier], observed[inlier]

        def residuals(x_, v=v, p=p, o=o):
            params, R_, t_ = packing.unpack(x_)
            return object_space_residuals(params, R_, t_, points, o, v, p, model).ravel()

        solution = scipy.optimize.least_squares(
            residuals, x, jac_sparsity=_object_sparsity(packing, v), method="trf",
            x_scale="jac", loss="linear" if options.loss == "none" else options.loss,
            f_scale=options.loss_scale, xtol=1e-10, ftol=1e-8, gtol=1e-10, max_nfev=500)
        x = solution.x
        if not np.all(np.isfinite(solution.fun)):
            raise InputError("object-space refinement left some rays undefined (pixels the "
                             "model cannot unproject)", source="pixels")
        if options.outlier_threshold is None:
            break
        params, R_, t_ = packing.unpack(x)
        errors = np.linalg.norm(object_space_residuals(params, R_, t_, points, observed, view,
                                                       point, model), axis=1)
        new = inlier & (errors > options.outlier_threshold)
        if not new.any():
            break
        inlier &= ~new
    params, R_, t_ = packing.unpack(x)
    final = object_space_residuals(params, R_, t_, points, observed[inlier], view[inlier],
                                   point[inlier], model).ravel()
    rms = float(np.sqrt(np.mean(final.reshape(-1, 2) ** 2) * 2))
    covariance = None
    if options.compute_covariance:
        covariance, status = _covariance_from_jacobian(solution.jac, final, packing,
                                                       int(inlier.sum()))
        if status != "ok":
            warnings.append(f"covariance not available: {status}")
    std = (np.sqrt(np.clip(np.diag(covariance), 0, None)) if covariance is not None
           else np.full(len(params), np.nan))
    std[fixed_mask] = np.nan
    if solution.status <= 0:
        warnings.append(f"the object-space refinement stopped early: {solution.message}")
    return _Solved(params, R_, t_, std, covariance, ~inlier, rms, tuple(warnings))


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
    from rigcal.targets.disk_bias import perspective_bias
    from rigcal.targets.specs.base import Circles
    bias = np.zeros((len(view), 2))
    for v in np.unique(view):
        rows = np.flatnonzero(view == v)
        subset = Circles(circles.centres[point[rows]], circles.axis_u[point[rows]],
                         circles.axis_v[point[rows]])
        bias[rows] = perspective_bias(lambda x: project(x, model, params), R[v], t[v],
                                      subset).bias
    return bias


def calibrate_single(points, pixels, *, model: str, image_size, circles=None,
                     options: SingleOptions = SingleOptions()) -> SingleCalibration:
    """One camera from V views of a known target.

    points (P, 3) target frame, metres; pixels (V, P, 2) or (P, 2), NaN where unseen;
    model: a registered model; image_size (width, height);
    circles: targets.specs.base.Circles of the P disks (needed for correspondence "ellipse").
    A 3-D target may be seen once; a planar one needs >= 2 views (3 with skew).
    options.estimate_target_shape: the target (planar) is X_i + B_i k with k its
    deflection (calib.bundle.target_warp_basis), estimated with the camera.
    Returns SingleCalibration; InputError for bad or insufficient input.
    """
    info = model_info(model)
    points = _check_points(points)
    pixels = _check_pixels(pixels, len(points))
    image_size = _check_image_size(image_size)
    seen = np.isfinite(pixels[..., 0])
    per_view = seen.sum(axis=1)
    if np.any(per_view < MIN_POINTS_3D_VIEW):
        bad = int(np.argmin(per_view))
        raise InputError(f"view {bad} has {per_view[bad]} points; calibration needs "
                         f"{MIN_POINTS_3D_VIEW} per view", source="pixels")
    if options.correspondence == "ellipse" and circles is None:
        raise InputError("correspondence 'ellipse' needs the target's circles",
                         source="circles")
    _check_view_geometry(points, pixels)
    fixed = _fixed_mask(model, options)
    start_of = _start_3d if spans_3d(points[seen.any(axis=0)]) else _start_planar
    start = start_of(points, pixels, model, image_size, options.fixed_centre)
    shape = _target_shape(points, options)
    view, point = np.nonzero(seen)
    measured = pixels[view, point]
    solve = _solve_pixel if options.error_space == "pixel" else _solve_object
    params, R, t = start.params, start.R, start.t
    bias = np.zeros_like(measured)
    rounds = options.ellipse_rounds if options.correspondence == "ellipse" else 1
    for _ in range(rounds):
        if options.correspondence == "ellipse":
            bias = _disk_bias(model, params, R, t, circles, view, point)
        fixed_arg = ([n for n, f in zip(info.param_names, fixed) if f]
                     if solve is _solve_pixel else fixed)
        solved = solve(model, params, R, t, points, measured - bias, view, point, fixed_arg,
                       options, shape)
        params, R, t = solved.params, solved.R, solved.t
        if shape is not None:  # the next ellipse round starts from this warp
            shape = shape._replace(warp=solved.target_warp)
    return _result(model, image_size, points, pixels, measured - bias, view, point, solved,
                   start.linear, options, None if shape is None else shape.basis)


def _target_shape(points: np.ndarray, options: SingleOptions) -> _TargetShape | None:
    """The warp to estimate (options.estimate_target_shape), from a flat start; None without."""
    if not options.estimate_target_shape:
        return None
    if spans_3d(points):
        raise InputError("the target's shape (a deflection of a plane) needs a planar "
                         "target; these points are 3-D", source="options.estimate_target_shape")
    basis = target_warp_basis(points)
    return _TargetShape(basis, np.zeros(basis.shape[-1]))


def _result(model, image_size, points, pixels, observed, view, point, solved: _Solved, linear,
            options, warp_basis: np.ndarray | None = None) -> SingleCalibration:
    residuals = np.full(pixels.shape, np.nan)
    points = warped_points(points, warp_basis, solved.target_warp)
    in_cam = np.einsum("kij,kj->ki", solved.R[view], points[point]) + solved.t[view]
    residuals[view, point] = project(in_cam, model, solved.params) - observed
    outliers = np.zeros(pixels.shape[:2], bool)
    outliers[view[solved.outliers], point[solved.outliers]] = True
    squared = np.where(outliers, np.nan, np.sum(residuals ** 2, axis=-1))
    return SingleCalibration(
        model, solved.params, image_size, solved.R, solved.t, solved.std, solved.covariance,
        float(np.sqrt(np.nanmean(squared))), np.sqrt(np.nanmean(squared, axis=1)), residuals,
        solved.rms_object_m, outliers, linear, options, False, solved.warnings,
        solved.target_warp, solved.target_warp_std)


# --------------------------------------------------------------------- per view --

def calibrate_view(points: np.ndarray, pixels: np.ndarray, *, model: str,
                   image_size: tuple[int, int],
                   fixed: Sequence[str] | None = None) -> tuple[np.ndarray, np.ndarray,
                                                                np.ndarray, float]:
    """Per-view calibration from one image of a 3-D target (Personnaz §3.2.1, CamCal §3 e–f).

    points (P, 3), pixels (P, 2) NaN where unseen.  Normalized DLT, K R t by RQ
    (zero skew when the model has none), then every parameter refined with
    distortion (Ceres).  A small target seen by a long lens makes this cost
    multi-modal: the DLT's principal point, biased by the unmodelled distortion,
    can start the refinement in a wrong basin (measured on the personnaz preset:
    RMS 0.35–0.45 px instead of 0.13 px in 7 of 28 views).  So a second start —
    DLT focal lengths, principal point and distortion centre at the image centre,
    pose by PnP — is refined too, and the lower cost wins.
    Returns (params (N,), R (3, 3), t (3,), rms_px).
    """
    info = model_info(model)
    points = _check_points(points)
    pixels = _check_pixels(pixels, len(points))
    if len(pixels) != 1:
        raise InputError(f"must be one view (P, 2), got {len(pixels)}", source="pixels")
    pixels = pixels[0]
    image_size = _check_image_size(image_size)
    seen = np.isfinite(pixels[:, 0])
    if seen.sum() < MIN_POINTS_3D_VIEW:
        raise InputError(f"a view has {seen.sum()} points; per-view calibration needs "
                         f"{MIN_POINTS_3D_VIEW}", source="pixels")
    _check_view_geometry(points, pixels[None])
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
    return best.intrinsics[0], best.rig_from_target.R[0], best.rig_from_target.t[0], best.rms_px


def single_camera_bundle(model: str, params: np.ndarray, R: np.ndarray, t: np.ndarray,
                         points: np.ndarray, pixels: np.ndarray,
                         fixed: Sequence[str] | None) -> BundleResult:
    """One camera, V views: intrinsics and the V poses refined (pixels (V, P, 2), NaN unseen)."""
    view, point = np.nonzero(np.isfinite(pixels[..., 0]))
    observations = Observations(np.zeros_like(view), view, point, pixels[view, point])
    problem = BundleProblem([model], [params], poses.Pose(np.eye(3)[None], np.zeros((1, 3))),
                            poses.Pose(R, t), points, observations)
    return bundle_adjust(problem, BundleOptions(vary_extrinsics=False,
                                                fixed_intrinsics=fixed))


def calibrate_camera_planar(points: np.ndarray, pixels: np.ndarray, *, model: str,
                            fixed: Sequence[str] | None = None):
    """One camera from V >= 3 views of a planar target: Zhang over all views, then a
    single-camera bundle (the documented multi-view initialisation).

    points (P, 3) coplanar, pixels (V, P, 2) NaN unseen.
    Returns (params (N,), R (V, 3, 3), t (V, 3), per-view rms (V,)).
    """
    info = model_info(model)
    linear, R, t = _zhang_in_target_frame(points, pixels, zero_skew=not info.has_skew)
    result = single_camera_bundle(model, params_from_linear(linear.K, model), R, t, points,
                                  pixels, fixed)
    in_cam = poses.transform(result.rig_from_target.R[:, None], result.rig_from_target.t[:, None],
                             points[None])
    residuals = project(in_cam, model, result.intrinsics[0]) - pixels
    per_view = np.sqrt(np.nanmean(np.sum(residuals ** 2, axis=-1), axis=1))
    return result.intrinsics[0], result.rig_from_target.R, result.rig_from_target.t, per_view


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
    points = _check_points(points)
    pixels = _check_pixels(pixels, len(points))[0]
    image_size = _check_image_size(image_size)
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
