"""Triangulation with a calibrated rig: 3-D points, their covariance, a status each.

This is the recon face of rigcal.calib.triangulation (which it reuses, never
re-implements): two cameras go through Hartley–Sturm optimal triangulation
(Hartley & Sturm 1997, HZ Alg. 12.1, in undistorted pinhole coordinates) then
Gauss–Newton on the true pixel error; three or more through the linear N-view
DLT (HZ §12.2) then Gauss–Newton.  On top of it, this module adds:

- per-point 3x3 covariance by first-order propagation at the solution X*
  (HZ §5.2.3 / Result 5.10), with J = d pixels / d X stacked over the observing
  views and J_p = d pixels / d (rig parameters):
      Sigma_X = sigma_px^2 (J^T J)^-1                       pixel noise
              + A J_p Sigma_p J_p^T A^T,  A = (J^T J)^-1 J^T  rig uncertainty
  (the second term only when a rig covariance is given, e.g. BundleResult.covariance);
- observations outside the imager or where the model cannot be inverted are
  dropped, and the point's status says so when that leaves it undetermined;
- an optional residual gate (LARGE_RESIDUAL) for mismatches.

Geometric failures never raise; bad arguments raise InputError.
"""
from __future__ import annotations

import dataclasses
import enum
from typing import Sequence

import numpy as np

from rigcal.calib import poses
from rigcal.calib import triangulation as calib_triangulation
from rigcal.calib.bundle import POSE_TANGENT_NAMES, ParameterCovariance
from rigcal.calib.camera import Camera, CameraRig
from rigcal.calib.models import model_info, project, unproject
from rigcal.calib.triangulation import DEFAULT_MIN_PARALLAX_RAD
from rigcal.errors import InputError

#: Default pixel noise (px, per coordinate) for the covariance: a typical matched
#: feature.  Callers who know their detector's noise should pass theirs.
DEFAULT_PIXEL_SIGMA_PX = 0.5

#: An observation more than this far (px) outside the imager is rejected
#: (half a pixel: the imager's outer edge in the pixel-centre convention).
_IMAGER_MARGIN_PX = 0.5

#: Condition number of J^T J above which a point's covariance is undetermined (NaN).
_MAX_CONDITION = 1e12


class PointStatus(enum.IntEnum):
    """Outcome per point.  Values 0-3 are calib.triangulation's TriangulationStatus."""

    OK = 0
    BEHIND_CAMERA = 1    # the point lies at depth <= 0 in an observing camera
    PARALLEL_RAYS = 2    # rays (nearly) parallel: depth undetermined; point NaN
    TOO_FEW_VIEWS = 3    # fewer than two views were given; point NaN
    OUTSIDE_IMAGE = 4    # observations outside the imager / model domain left < 2 views
    LARGE_RESIDUAL = 5   # RMS reprojection error above the caller's gate (a mismatch?)

    @property
    def label(self) -> str:
        """Lower-case name, as written in points.vnl."""
        return self.name.lower()


@dataclasses.dataclass(frozen=True)
class PointEstimates:
    """Triangulated points in the rig frame.

    points               (N, 3) metres; NaN where the status leaves them undetermined
    covariance           (N, 3, 3) m^2; NaN where points are NaN
    status               (N,) int8 values of PointStatus
    reprojection_error   (N,) RMS over used views of |projection - observation|, px
    num_views            (N,) observations used (inside the imager, invertible)
    """

    points: np.ndarray
    covariance: np.ndarray
    status: np.ndarray
    reprojection_error: np.ndarray
    num_views: np.ndarray

    @property
    def std(self) -> np.ndarray:
        """(N, 3) standard deviations of X, Y, Z in metres."""
        return np.sqrt(np.diagonal(self.covariance, axis1=1, axis2=2))

    @property
    def ok(self) -> np.ndarray:
        """(N,) bool: status is OK."""
        return self.status == PointStatus.OK


# ------------------------------------------------------------------ validation

def select_cameras(rig: CameraRig, cameras: Sequence[int | str] | None) -> list[int]:
    """Indices of `cameras` (indices or names) in `rig`; all cameras when None."""
    if not isinstance(rig, CameraRig):
        raise InputError(f"must be a CameraRig, got {type(rig).__name__}", source="rig")
    if cameras is None:
        return list(range(len(rig.cameras)))
    names = [c.name for c in rig.cameras]
    indices = []
    for camera in cameras:
        if isinstance(camera, str):
            if camera not in names:
                raise InputError(f"no camera named {camera!r} in the rig ({', '.join(names)})",
                                 source="cameras")
            indices.append(names.index(camera))
        elif isinstance(camera, (int, np.integer)) and 0 <= camera < len(names):
            indices.append(int(camera))
        else:
            raise InputError(f"{camera!r} is not a camera of the rig (0..{len(names) - 1} or "
                             f"a name)", source="cameras")
    if len(set(indices)) != len(indices):
        raise InputError(f"lists a camera twice: {list(cameras)}", source="cameras")
    return indices


def _pixels(value, num_views: int) -> np.ndarray:
    try:
        x = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"must be an array of numbers ({exc})", source="pixels") from None
    if x.ndim != 3 or x.shape[0] != num_views or x.shape[2] != 2:
        raise InputError(f"must have shape ({num_views}, N, 2), got {x.shape}",
                         source="pixels")
    if np.any(np.isinf(x)):
        raise InputError("contains infinite values (use NaN for 'not observed')",
                         source="pixels")
    return x


def _positive(value, argument: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise InputError(f"must be a number, got {value!r}", source=argument) from None
    if not number > 0 or not np.isfinite(number):
        raise InputError(f"must be a positive finite number, got {value!r}", source=argument)
    return number


# ------------------------------------------------------------------ usable observations

def usable_observations(camera: Camera, pixels: np.ndarray) -> np.ndarray:
    """(N,) bool: pixels (N, 2) are finite, inside the imager and invertible by the model."""
    width, height = camera.image_size
    finite = np.all(np.isfinite(pixels), axis=1)
    safe = np.where(finite[:, None], pixels, 0.0)
    inside = ((safe[:, 0] >= -_IMAGER_MARGIN_PX) & (safe[:, 0] <= width - 1 + _IMAGER_MARGIN_PX)
              & (safe[:, 1] >= -_IMAGER_MARGIN_PX)
              & (safe[:, 1] <= height - 1 + _IMAGER_MARGIN_PX))
    rays = unproject(safe, camera.model, camera.params)
    return finite & inside & np.all(np.isfinite(rays), axis=1)


# ------------------------------------------------------------------ covariance

def _cross_matrices(v: np.ndarray) -> np.ndarray:
    """(N, 3) -> (N, 3, 3) cross-product matrices [v]x."""
    out = np.zeros(v.shape + (3,))
    out[:, 0, 1], out[:, 0, 2], out[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    out[:, 1, 0], out[:, 2, 0], out[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return out


def _view_jacobians(camera: Camera, points_in_rig: np.ndarray):
    """d pixels / d X_rig (N, 2, 3), d pixels / d intrinsics (N, 2, P) and
    d pixels / d cam_from_rig tangent (N, 2, 6), the tangent being bundle's
    (rx, ry, rz, tx, ty, tz) with R <- Exp(w) R, t <- t + dt."""
    R, t = camera.cam_from_rig
    in_cam = points_in_rig @ R.T + t
    projection = project(in_cam, camera.model, camera.params, get_gradients=True)
    d_point = projection.dpixels_dpoints                       # (N, 2, 3) wrt X_cam
    # d X_cam / d w = -[R X_rig]x  (left perturbation), d X_cam / d t = I.
    rotated = in_cam - t
    d_pose = np.concatenate([d_point @ -_cross_matrices(rotated), d_point], axis=2)
    return d_point @ R, projection.dpixels_dparams, d_pose


def _rig_parameter_jacobian(rig: CameraRig, indices: list[int], rig_covariance,
                            point_jacobians, observed) -> np.ndarray:
    """J_p (N, 2V, F): pixels of the used views wrt the covariance's parameters."""
    labels = rig_covariance.labels
    count = len(point_jacobians[0][0])
    J = np.zeros((count, 2 * len(indices), len(labels)))
    for row, label in enumerate(labels):
        if label.index not in indices:
            continue
        view = indices.index(label.index)
        _, d_intrinsics, d_pose = point_jacobians[view]
        camera = rig.cameras[label.index]
        if label.block == "intrinsics":
            column = d_intrinsics[:, :, model_info(camera.model).param_names.index(label.name)]
        else:
            column = d_pose[:, :, POSE_TANGENT_NAMES.index(label.name)]
        J[:, 2 * view:2 * view + 2, row] = np.where(observed[view][:, None], column, 0.0)
    return J


def _check_rig_covariance(rig: CameraRig, rig_covariance) -> None:
    if not isinstance(rig_covariance, ParameterCovariance):
        raise InputError("must be a rigcal.calib.bundle.ParameterCovariance (e.g. "
                         "BundleResult.covariance)", source="rig_covariance")
    matrix = np.asarray(rig_covariance.matrix, dtype=np.float64)
    size = len(rig_covariance.labels)
    if matrix.shape != (size, size) or not np.all(np.isfinite(matrix)):
        raise InputError(f"matrix must be finite with shape ({size}, {size}) for its "
                         f"{size} labels, got {matrix.shape}", source="rig_covariance")
    for label in rig_covariance.labels:
        if not 0 <= label.index < len(rig.cameras):
            raise InputError(f"label {label} names camera {label.index}, the rig has "
                             f"{len(rig.cameras)}", source="rig_covariance")
        names = (model_info(rig.cameras[label.index].model).param_names
                 if label.block == "intrinsics" else POSE_TANGENT_NAMES)
        if label.block not in ("intrinsics", "cam_from_rig") or label.name not in names:
            raise InputError(f"label {label} is not a parameter of camera {label.index}",
                             source="rig_covariance")


def point_covariance(rig: CameraRig, indices: list[int], points: np.ndarray,
                     observed: np.ndarray, *, pixel_sigma_px: float,
                     rig_covariance: ParameterCovariance | None = None) -> np.ndarray:
    """First-order covariance (N, 3, 3) of points (N, 3) triangulated from the views
    `indices` where observed (V, N) — see the module docstring for the formula."""
    jacobians = [_view_jacobians(rig.cameras[i], np.where(np.isfinite(points), points, 0.0))
                 for i in indices]
    J = np.concatenate([np.where(observed[v][:, None, None], jacobians[v][0], 0.0)
                        for v in range(len(indices))], axis=1)       # (N, 2V, 3)
    normal = np.einsum("nki,nkj->nij", J, J)
    finite = np.all(np.isfinite(normal), axis=(1, 2)) & np.all(np.isfinite(points), axis=1)
    # A (near-)singular J^T J means a direction the views do not constrain.
    determined = finite & (np.linalg.cond(np.where(finite[:, None, None], normal, np.eye(3)))
                           < _MAX_CONDITION)
    safe = np.where(determined[:, None, None], normal, np.eye(3))
    inverse = np.linalg.inv(safe)
    covariance = pixel_sigma_px**2 * inverse
    if rig_covariance is not None:
        J_p = _rig_parameter_jacobian(rig, indices, rig_covariance, jacobians, observed)
        A = inverse @ np.swapaxes(J, 1, 2)                             # (N, 3, 2V)
        AJ = A @ J_p                                                   # (N, 3, F)
        covariance = covariance + AJ @ np.asarray(rig_covariance.matrix) @ np.swapaxes(AJ, 1, 2)
    return np.where(determined[:, None, None], covariance, np.nan)


# ------------------------------------------------------------------ triangulation

def _pair(rig: CameraRig, indices: list[int], x: np.ndarray, *, refine_iterations: int,
          min_parallax_rad: float):
    """Hartley–Sturm for two cameras on rows observed by both; points in the rig frame."""
    first, second = (rig.cameras[i] for i in indices)
    cam1_from_cam0 = poses.compose(*second.cam_from_rig, *poses.invert(*first.cam_from_rig))
    result = calib_triangulation.triangulate_pair(
        x[0], x[1], model0=first.model, params0=first.params, model1=second.model,
        params1=second.params, R_cam1_from_cam0=cam1_from_cam0.R,
        t_cam1_from_cam0=cam1_from_cam0.t, refine_iterations=refine_iterations,
        min_parallax_rad=min_parallax_rad)
    in_rig = poses.transform(*poses.invert(*first.cam_from_rig), result.points)
    return in_rig, result.status


def _in_rig_frame(triangulate, rig: CameraRig, indices: list[int], x: np.ndarray, *,
                  refine_iterations: int, min_parallax_rad: float):
    """(points (N, 3) in the rig frame, status (N,)) of calib.triangulation's N-view
    `triangulate` (triangulate_views or triangulate_rays) over rig cameras `indices`."""
    cameras = [rig.cameras[i] for i in indices]
    result = triangulate(
        x, models=[c.model for c in cameras], params=[c.params for c in cameras],
        R_cam_from_world=np.stack([c.cam_from_rig.R for c in cameras]),
        t_cam_from_world=np.stack([c.cam_from_rig.t for c in cameras]),
        refine_iterations=refine_iterations, min_parallax_rad=min_parallax_rad)
    return result.points, result.status


def _rays(rig: CameraRig, indices: list[int], x: np.ndarray, **kwargs):
    return _in_rig_frame(calib_triangulation.triangulate_rays, rig, indices, x, **kwargs)


def _in_front(rig: CameraRig, indices: list[int], x: np.ndarray) -> np.ndarray:
    """(N,) bool: every observation of a point (x (V, N, 2), NaN = none) unprojects to a
    ray in front of its camera (z > 0)."""
    front = np.ones(x.shape[1], dtype=bool)
    for v, i in enumerate(indices):
        camera = rig.cameras[i]
        seen = np.all(np.isfinite(x[v]), axis=1)
        rays = unproject(np.where(seen[:, None], x[v], 0.0), camera.model, camera.params)
        with np.errstate(invalid="ignore"):
            front &= ~seen | (rays[:, 2] > 0)
    return front


def _views(rig: CameraRig, indices: list[int], x: np.ndarray, **kwargs):
    return _in_rig_frame(calib_triangulation.triangulate_views, rig, indices, x, **kwargs)


def _reprojection_rms(rig: CameraRig, indices: list[int], points: np.ndarray,
                      x: np.ndarray, observed: np.ndarray) -> np.ndarray:
    squared = np.zeros(len(points))
    for v, index in enumerate(indices):
        residual = rig.cameras[index].project_from_rig(np.where(np.isfinite(points), points, 0))
        squared += np.where(observed[v], np.sum((residual - x[v])**2, axis=1), 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(squared / np.maximum(observed.sum(axis=0), 1))
    return np.where(np.all(np.isfinite(points), axis=1), rms, np.nan)


def triangulate(rig: CameraRig, pixels, *, cameras: Sequence[int | str] | None = None,
                pixel_sigma_px: float = DEFAULT_PIXEL_SIGMA_PX,
                rig_covariance: ParameterCovariance | None = None,
                max_reprojection_px: float | None = None,
                min_parallax_rad: float = DEFAULT_MIN_PARALLAX_RAD,
                refine_iterations: int = 10) -> PointEstimates:
    """3-D points from matched pixels of any number of rig cameras.

    rig                  CameraRig (calibrated)
    pixels               (V, N, 2) pixels of point n in view v; NaN = not observed
    cameras              V camera indices or names (default: all rig cameras, in order)
    pixel_sigma_px       pixel noise per coordinate (px) for the covariance
    rig_covariance       optional ParameterCovariance of the rig (labels: intrinsics /
                         cam_from_rig per camera, tangent as calib.bundle) — its
                         uncertainty is added to the covariance
    max_reprojection_px  optional gate: RMS error above it -> LARGE_RESIDUAL
    Two used views: Hartley–Sturm; more: linear + Gauss–Newton; a point seen at or
    beyond 90 degrees from an axis (wide-angle models): nearest to the unit rays +
    Gauss–Newton (calib.triangulation).
    Returns PointEstimates over N, in the rig frame (metres).
    """
    indices = select_cameras(rig, cameras)
    if len(indices) < 2:
        raise InputError(f"needs at least two cameras, got {len(indices)} (a rig with one "
                         f"camera cannot triangulate)", source="cameras")
    x = _pixels(pixels, len(indices))
    sigma = _positive(pixel_sigma_px, "pixel_sigma_px")
    gate = None if max_reprojection_px is None else _positive(max_reprojection_px,
                                                              "max_reprojection_px")
    if rig_covariance is not None:
        _check_rig_covariance(rig, rig_covariance)
    given = np.all(np.isfinite(x), axis=2)                              # (V, N)
    used = np.stack([usable_observations(rig.cameras[i], x[v]) for v, i in enumerate(indices)])
    x_used = np.where(used[..., None], x, np.nan)
    count = x.shape[1]
    points = np.full((count, 3), np.nan)
    status = np.full(count, PointStatus.TOO_FEW_VIEWS, dtype=np.int8)
    status[(given.sum(axis=0) >= 2) & (used.sum(axis=0) < 2)] = PointStatus.OUTSIDE_IMAGE
    solvable = used.sum(axis=0) >= 2
    options = dict(refine_iterations=refine_iterations, min_parallax_rad=min_parallax_rad)
    # Hartley–Sturm and the DLT work in pinhole coordinates: points seen at or beyond
    # 90 degrees from an axis (wide-angle models) have none, and go through unit rays.
    front = solvable & _in_front(rig, indices, x_used)
    for rows, solve in ((front, _pair if len(indices) == 2 else _views),
                        (solvable & ~front, _rays)):
        if np.any(rows):
            points[rows], status[rows] = solve(rig, indices, x_used[:, rows], **options)
    error = _reprojection_rms(rig, indices, points, x_used, used)
    if gate is not None:
        status[(status == PointStatus.OK) & (error > gate)] = PointStatus.LARGE_RESIDUAL
    covariance = point_covariance(rig, indices, points, used, pixel_sigma_px=sigma,
                                  rig_covariance=rig_covariance)
    return PointEstimates(points, covariance, status, error, used.sum(axis=0))
