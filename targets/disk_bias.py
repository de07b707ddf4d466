"""The perspective/distortion bias of imaged disks: the centre of the imaged ellipse is not
the image of the disk centre.

`perspective_bias(project, R, t, circles)` projects every exact circle boundary through
the camera, fits its ellipse as the detector would, and returns ellipse centre - projected
disk centre; `corrected_centres` subtracts it. A calibration uses it iteratively: bias at
the current camera and pose, corrected centres, re-solve, repeat (the bias depends on the
parameters only weakly, so 2–3 rounds converge). targets/ imports nothing of calib/: the
camera is passed as a `project` callable (points (..., 3) camera frame -> pixels (..., 2)),
e.g. functools.partial of rigcal.calib.project with the model and params.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np

from rigcal.errors import InputError
from rigcal.targets import ellipse
from rigcal.targets.specs.base import Circles

ProjectFn = Callable[[np.ndarray], np.ndarray]


class ProjectedDisks(NamedTuple):
    """Per disk (N): centres (N, 2) image of the disk centre; ellipse_centres (N, 2) centre
    of the ellipse fitted to the imaged boundary; bias (N, 2) = ellipse_centres - centres;
    ellipses (N, 5) the fitted ellipses. Pixels."""

    centres: np.ndarray
    ellipse_centres: np.ndarray
    bias: np.ndarray
    ellipses: np.ndarray


def _check_pose(R, t) -> tuple[np.ndarray, np.ndarray]:
    R, t = np.asarray(R, float), np.asarray(t, float)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise InputError(f"must be a finite (3, 3) rotation, got shape {R.shape}", field="R")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) <= 0:
        raise InputError("is not a rotation matrix", field="R")
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise InputError(f"must be a finite (3,) vector, got shape {t.shape}", field="t")
    return R, t


def perspective_bias(project: ProjectFn, R: np.ndarray, t: np.ndarray, circles: Circles, *,
                     samples: int = 128) -> ProjectedDisks:
    """How far each imaged disk's ellipse centre is from the image of its centre.

    project  points (..., 3) in the camera frame -> pixels (..., 2) (any lens model)
    R, t     cam_from_target (3, 3), (3,)
    circles  the disks (targets.specs.base.Circles, target frame, metres)
    samples  boundary points per disk (the fit is exact for a pinhole camera, where the
             imaged circle is an exact conic; with distortion it is the ellipse the
             detector's fit would find)
    """
    R, t = _check_pose(R, t)
    if not isinstance(circles, Circles):
        raise TypeError(f"circles must be a targets.specs.base.Circles, got {type(circles).__name__}")
    if not (isinstance(samples, int) and samples >= 16):
        raise InputError(f"must be an int >= 16, got {samples!r}", field="samples")
    centres_cam = circles.centres @ R.T + t
    boundary_cam = circles.boundary(samples) @ R.T + t
    if np.any(centres_cam[:, 2] <= 0) or np.any(boundary_cam[..., 2] <= 0):
        raise InputError("some disks are not in front of the camera", field="t")
    centres = np.asarray(project(centres_cam), float)
    boundary = np.asarray(project(boundary_cam), float)
    if centres.shape != (len(circles.centres), 2) or boundary.shape != boundary_cam.shape[:-1] + (2,):
        raise InputError("project must map (..., 3) points to (..., 2) pixels", field="project")
    ellipses = _boundary_ellipses(boundary)
    return ProjectedDisks(centres, ellipses[:, :2], ellipses[:, :2] - centres, ellipses)


def _boundary_ellipses(boundary: np.ndarray) -> np.ndarray:
    """(N, 5) ellipses through projected boundaries (N, S, 2), all disks at once.

    Least-squares conic of each boundary (batched SVD on Hartley-normalized points):
    exact when the boundary is a conic (any undistorted model); with distortion the
    boundary departs from a conic only at second order over one disk, far below the
    detector's noise.  Rows with a non-finite point, or no ellipse, are NaN.
    """
    ellipses = np.full((len(boundary), 5), np.nan)
    finite = np.all(np.isfinite(boundary), axis=(1, 2))
    if not finite.any():
        return ellipses
    points = boundary[finite]
    centre = points.mean(axis=1, keepdims=True)
    scale = np.sqrt(2) / np.sqrt(np.mean(np.sum((points - centre) ** 2, axis=-1), axis=1))
    x, y = np.moveaxis((points - centre) * scale[:, None, None], -1, 0)
    design = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], axis=-1)  # (N, S, 6)
    A, B, C, D, E, F = np.moveaxis(np.linalg.svd(design)[2][:, -1], -1, 0)
    normalized = np.stack([np.stack([A, B / 2, D / 2], -1), np.stack([B / 2, C, E / 2], -1),
                           np.stack([D / 2, E / 2, F], -1)], -2)
    T = np.zeros((len(points), 3, 3))
    T[:, 0, 0] = T[:, 1, 1] = scale
    T[:, :2, 2] = -scale[:, None] * centre[:, 0]
    T[:, 2, 2] = 1.0
    conics = np.swapaxes(T, 1, 2) @ normalized @ T
    ellipses[finite] = [ellipse.params_from_conic(conic) for conic in conics]
    return ellipses


def corrected_centres(measured: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """Measured ellipse centres (N, 2) minus the perspective bias (N, 2): estimates of the
    images of the disk centres."""
    measured, bias = np.asarray(measured, float), np.asarray(bias, float)
    if measured.shape != bias.shape or measured.ndim != 2 or measured.shape[1] != 2:
        raise InputError(f"measured {measured.shape} and bias {bias.shape} must both be (N, 2)",
                         field="measured")
    return measured - bias
