"""The refinements of calib.single: in pixels (the Ceres engine, calib.bundle) or in
object space (CamCal's "mm error", scipy least squares with a sparse finite-difference
Jacobian); both return a Solved.

"""
from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple, Sequence

import numpy as np
import scipy.sparse

from rigcal.calib import poses
from rigcal.calib.bundle import (BundleOptions, BundleProblem, BundleResult, Observations,
                                 bundle_adjust)
from rigcal.calib.models import model_info, unproject
from rigcal.calib.outliers import OutlierThreshold, adjust_rejecting_outliers
from rigcal.calib.view_calibration import cam_from_target_of
from rigcal.errors import InputError

if TYPE_CHECKING:  # the options' type only: calib.single imports this module
    from rigcal.calib.single import SingleOptions

# The object-space outlier loop re-solves at most this many times (as calib.bundle's default).
MAX_OUTLIER_ROUNDS = 10


# ------------------------------------------------------------------ pixel-error solve --

class Solved(NamedTuple):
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
    outlier_threshold: OutlierThreshold | None = None


class TargetShape(NamedTuple):
    """The target's warp to estimate: basis (P, 3, 2) (calib.target_warp.target_warp_basis)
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


def solve_pixel(model, start_params, R, t, points, observed, view, point, fixed, options,
                shape: TargetShape | None = None, priors=None, weights=None) -> Solved:
    """priors: (1,) calib.regularization.IntrinsicsPrior for the camera, or None;
    weights (K,) on the observations' squared errors (calib.bundle.Observations), or None."""
    problem = BundleProblem([model], [start_params], poses.Pose(np.eye(3)[None], np.zeros((1, 3))),
                            poses.Pose(R, t), points,
                            Observations(np.zeros_like(view), view, point, observed, weights),
                            target_warp_basis=None if shape is None else shape.basis,
                            target_warp=None if shape is None else shape.warp,
                            intrinsics_priors=priors)
    bundle_options = BundleOptions(
        vary_extrinsics=False, fixed_intrinsics=list(fixed) or None, loss=options.loss,
        loss_scale_px=options.loss_scale, outlier_threshold_px=options.outlier_threshold,
        compute_covariance=options.compute_covariance)
    threshold = None
    if options.reject_outliers:
        result, threshold = adjust_rejecting_outliers(problem, bundle_options)
    else:   # a given threshold, or none
        result = bundle_adjust(problem, bundle_options)
    covariance = _intrinsics_covariance(result, model_info(model).param_names)
    warnings = list(result.warnings)
    if options.compute_covariance and result.covariance_status != "ok":
        warnings.append(f"covariance not available: {result.covariance_status}")
    if not result.converged:
        warnings.append(f"the refinement did not converge ({result.termination})")
    cam_from_target = cam_from_target_of(result)
    return Solved(result.intrinsics[0], cam_from_target.R, cam_from_target.t,
                  result.intrinsics_std[0], covariance, result.outliers, np.nan,
                  tuple(warnings), result.target_warp, result.target_warp_std, threshold)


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


def solve_object(model, start_params, R, t, points, observed, view, point, fixed_mask,
                 options: SingleOptions, shape: None = None, weights=None) -> Solved:
    # shape: always None (SingleOptions refuses estimate_target_shape in object space).
    # weights (K,) on the squared errors: each point's two components scaled by sqrt(w),
    # as the pixel solve's; rms_object_m stays unweighted, the outlier test is on the
    # weighted distance in metres at the largest weight (as calib.outliers').
    sqrt_w = np.ones(len(view)) if weights is None else np.sqrt(np.asarray(weights, float))
    relative = sqrt_w / sqrt_w.max() if len(view) else sqrt_w
    packing = _Packing(start_params, ~fixed_mask, len(R))
    inlier = np.ones(len(view), bool)
    warnings: list[str] = []
    x = packing.pack(start_params, R, t)
    start = object_space_residuals(start_params, R, t, points, observed, view, point, model)
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(start))):   # least_squares refuses
        raise InputError("the linear start leaves some rays or poses undefined: the pixels "
                         "do not fit a camera (wrong ids or detections?)", source="pixels")
    for _round in range(1 + MAX_OUTLIER_ROUNDS):
        v, p, o, s = view[inlier], point[inlier], observed[inlier], sqrt_w[inlier]

        def residuals(x_, v=v, p=p, o=o, s=s):
            params, R_, t_ = packing.unpack(x_)
            return (s[:, None] * object_space_residuals(params, R_, t_, points, o, v, p,
                                                        model)).ravel()

        import scipy.optimize   # here: 0.16 s of every command's start-up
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
                                                       point, model), axis=1) * relative
        new = inlier & (errors > options.outlier_threshold)
        if not new.any():
            break
        inlier &= ~new
    params, R_, t_ = packing.unpack(x)
    final = object_space_residuals(params, R_, t_, points, observed[inlier], view[inlier],
                                   point[inlier], model)
    rms = float(np.sqrt(np.mean(final ** 2) * 2))
    covariance = None
    if options.compute_covariance:   # the unit-weight variance: weighted residuals
        weighted = (sqrt_w[inlier, None] * final).ravel()
        covariance, status = _covariance_from_jacobian(solution.jac, weighted, packing,
                                                       int(inlier.sum()))
        if status != "ok":
            warnings.append(f"covariance not available: {status}")
    std = (np.sqrt(np.clip(np.diag(covariance), 0, None)) if covariance is not None
           else np.full(len(params), np.nan))
    std[fixed_mask] = np.nan
    if solution.status <= 0:
        warnings.append(f"the object-space refinement stopped early: {solution.message}")
    return Solved(params, R_, t_, std, covariance, ~inlier, rms, tuple(warnings))
