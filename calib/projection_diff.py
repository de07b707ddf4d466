"""The projection difference of two calibrations of the same cameras, the implied
transform fitted (as mrcal-show-projection-diff does): the one implementation used by
`rigcal diff`, the cross-validation (rig.crossval) and the benchmarks.

For camera c and a pixel q of a grid over its imager, calibration A's intrinsics take q to
a ray, at `range_m` from the camera a point (at infinity: the ray's direction), A's
rig_from_cam into A's rig frame; the implied transform b_from_a takes it into B's rig
frame, B's cam_from_rig and intrinsics project it: the difference is |q_B - q|.

Each calibration fixes its own frame (the reference camera's, itself estimated), and a
small rotation of a camera trades against its principal point: no calibration sees it.
So, as mrcal does, the transform between the two frames is fitted over the grid's pixels,
a rotation only at infinity (where translations do not act), jointly over the cameras of a
rig (one rigid motion of the whole rig: the cameras' disagreement with each other stays), or
per camera (per_camera=True: each lens alone, mrcal-show-projection-diff on each pair).  Two
fits (`fit`):
- "pixels" (the default of `rigcal diff`): least squares of the very difference reported,
  sum |q_B - q|^2 (mrcal.implied_Rt10__from_unprojections states the same aim; it
  minimizes a function of the rays' angles), started from the closed form below;
- "points": the closed form, 3-D absolute orientation (Umeyama) of the points both put at
  range_m (at infinity: Kabsch on the unit rays), which also weighs differences along the
  rays that no projection sees (rig.crossval's, as its published tables were measured).
The fit covers the whole grid; mrcal's default fits only within a radius of the centre.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np

from rigcal.calib import poses
from rigcal.calib.absolute_orientation import absolute_orientation
from rigcal.calib.camera import Camera, CameraRig
from rigcal.calib.models import project, unproject
from rigcal.errors import InputError

#: Pixels between the grid points the difference is evaluated at.
GRID_STEP_PX = 16
#: The implied transform's fits (module docstring).
FITS = ("pixels", "points")


@dataclasses.dataclass(frozen=True)
class CameraDifference:
    """How one camera's two calibrations differ.

    camera              its name
    grid_px             (H, W, 2) the imager pixels evaluated
    difference_px       (H, W) |q_B - q|, NaN where a model cannot map the pixel
    median_px, rms_px, p95_px, max_px   over the grid's finite differences
    baseline_change     |t_B| - |t_A| of cam_from_rig (target length units); NaN for a
                        camera at its rig's origin in both
    rotation_change_deg angle of R_B R_A^T of cam_from_rig; NaN likewise
    """

    camera: str
    grid_px: np.ndarray
    difference_px: np.ndarray
    median_px: float
    rms_px: float
    p95_px: float
    max_px: float
    baseline_change: float
    rotation_change_deg: float


def imager_grid(size: tuple[int, int], step: int = GRID_STEP_PX) -> np.ndarray:
    """(H, W, 2) pixel centres every `step` px across an imager (width, height), edges in."""
    xs = np.linspace(0, size[0] - 1, max(2, round((size[0] - 1) / step) + 1))
    ys = np.linspace(0, size[1] - 1, max(2, round((size[1] - 1) / step) + 1))
    return np.stack(np.meshgrid(xs, ys), axis=-1)


def points_at_range(camera: Camera, grid: np.ndarray, range_m: float) -> np.ndarray:
    """(H, W, 3) rig-frame points at range_m from the camera along the rays of the pixels
    grid (H, W, 2); at range_m = inf the rays' unit directions in the rig frame; NaN where
    the model cannot unproject."""
    rays = unproject(grid, camera.model, camera.params)
    unit = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    rig_from_cam = poses.invert(*camera.cam_from_rig)
    if math.isinf(range_m):
        return unit @ rig_from_cam.R.T
    return poses.transform(*rig_from_cam, range_m * unit)


def _rotation_fit(directions_a: np.ndarray, directions_b: np.ndarray) -> np.ndarray:
    """R (3, 3) minimizing sum |b - R a|^2 over unit directions (N, 3) (Kabsch, no
    centring: at infinity only rotations act)."""
    U, _, Vt = np.linalg.svd(directions_b.T @ directions_a)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def implied_transform(cameras_a: Sequence[Camera], cameras_b: Sequence[Camera],
                      range_m: float, grids: Sequence[np.ndarray], *,
                      fit: str = "points") -> poses.Pose:
    """b_from_a: the rigid transform taking frame A to frame B (a rotation at range_m =
    inf) fitted over the same pixels of every camera (grids (H, W, 2) each) by `fit`
    (module docstring): "points" the closed form, "pixels" the reprojection's least
    squares from it."""
    start = _closed_form_transform(cameras_a, cameras_b, range_m, grids)
    if fit == "points":
        return start
    if fit != "pixels":
        raise InputError(f"must be one of {', '.join(FITS)}, got {fit!r}", source="fit")
    return _pixel_fit(cameras_a, cameras_b, range_m, grids, start)


def _pixel_fit(cameras_a, cameras_b, range_m: float, grids, start: poses.Pose) -> poses.Pose:
    """start refined to minimize sum |q_B - q|^2 over the grids (Exp(w) on the left of its
    rotation, dt on its translation; no translation at infinity)."""
    at_infinity = math.isinf(range_m)
    in_a = [points_at_range(a, g, range_m) for a, g in zip(cameras_a, grids)]
    kept = [np.isfinite(reprojection_difference(a, b, range_m, g, start))
            for a, b, g in zip(cameras_a, cameras_b, grids)]

    def transform(x: np.ndarray) -> poses.Pose:
        R = poses.matrix_from_rotvec(x[:3]) @ start.R
        t = np.zeros(3) if at_infinity else poses.matrix_from_rotvec(x[:3]) @ start.t + x[3:]
        return poses.Pose(R, t)

    def residuals(x: np.ndarray) -> np.ndarray:
        b_from_a = transform(x)
        out = []
        for points, b, g, k in zip(in_a, cameras_b, grids, kept):
            q = _project_in_b(points[k], b, range_m, b_from_a)
            out.append(np.nan_to_num(q - g[k], nan=0.0).ravel())
        return np.concatenate(out)

    x0 = np.zeros(3 if at_infinity else 6)
    import scipy.optimize   # here: 0.16 s of every command's start-up otherwise
    solution = scipy.optimize.least_squares(residuals, x0, method="lm", xtol=1e-12,
                                            ftol=1e-12)
    return transform(solution.x)


def _closed_form_transform(cameras_a, cameras_b, range_m: float, grids) -> poses.Pose:
    """The "points" fit: Umeyama on the points at range_m, Kabsch on the rays at inf."""
    in_a = np.concatenate([points_at_range(c, g, range_m).reshape(-1, 3)
                           for c, g in zip(cameras_a, grids)])
    in_b = np.concatenate([points_at_range(c, g, range_m).reshape(-1, 3)
                           for c, g in zip(cameras_b, grids)])
    finite = np.isfinite(in_a).all(axis=1) & np.isfinite(in_b).all(axis=1)
    if finite.sum() < 3:
        raise InputError("the two calibrations share fewer than 3 pixels both can unproject",
                         source="calibrations")
    if math.isinf(range_m):
        return poses.Pose(_rotation_fit(in_a[finite], in_b[finite]), np.zeros(3))
    fit = absolute_orientation(in_b[finite], in_a[finite])
    return poses.Pose(fit.R_a_from_b, fit.t_a_from_b)


def _project_in_b(in_a: np.ndarray, b: Camera, range_m: float,
                  b_from_a: poses.Pose) -> np.ndarray:
    """(..., 2) B's pixels of A's rig-frame points (..., 3) (directions at infinity)."""
    if math.isinf(range_m):
        in_cam_b = in_a @ (b.cam_from_rig.R @ b_from_a.R).T
    else:
        in_cam_b = poses.transform(*b.cam_from_rig, poses.transform(*b_from_a, in_a))
    return project(in_cam_b, b.model, b.params)


def reprojection_difference(a: Camera, b: Camera, range_m: float, grid: np.ndarray,
                            b_from_a: poses.Pose) -> np.ndarray:
    """(H, W) |q_B - q| for the pixels q of grid (H, W, 2) (see the module docstring)."""
    q = _project_in_b(points_at_range(a, grid, range_m), b, range_m, b_from_a)
    return np.linalg.norm(q - grid, axis=-1)


def _pose_change(a: Camera, b: Camera) -> tuple[float, float]:
    if np.allclose(a.cam_from_rig.t, 0) and np.allclose(b.cam_from_rig.t, 0):
        return float("nan"), float("nan")
    baseline = float(np.linalg.norm(b.cam_from_rig.t) - np.linalg.norm(a.cam_from_rig.t))
    relative = b.cam_from_rig.R @ a.cam_from_rig.R.T
    angle = np.degrees(np.arccos(np.clip((np.trace(relative) - 1) / 2, -1.0, 1.0)))
    return baseline, float(angle)


def _summary(difference: np.ndarray) -> tuple[float, float, float, float]:
    finite = difference[np.isfinite(difference)]
    if not finite.size:
        return (math.nan,) * 4
    return (float(np.median(finite)), float(np.sqrt(np.mean(finite ** 2))),
            float(np.percentile(finite, 95)), float(finite.max()))


def _check_same_cameras(rig_a: CameraRig, rig_b: CameraRig) -> None:
    if len(rig_a.cameras) != len(rig_b.cameras):
        raise InputError(f"the calibrations have {len(rig_a.cameras)} and "
                         f"{len(rig_b.cameras)} cameras", source="calibrations")
    for c, (a, b) in enumerate(zip(rig_a.cameras, rig_b.cameras)):
        if tuple(a.image_size) != tuple(b.image_size):
            raise InputError(f"camera {c} ({a.name}, {b.name}) has imagers {a.image_size} "
                             f"and {b.image_size}: not the same camera", source="calibrations")


@dataclasses.dataclass(frozen=True)
class RigDifference:
    """Two calibrations compared (diff_rigs).

    range_m     the range compared at, inf: at infinity
    per_camera  each camera's own transform fitted (else one for the whole rig)
    b_from_a    (C,) Pose: the implied transform used for each camera (all equal when joint)
    cameras     (C,) CameraDifference
    """

    range_m: float
    per_camera: bool
    b_from_a: tuple[poses.Pose, ...]
    cameras: tuple[CameraDifference, ...]


def diff_rigs(rig_a: CameraRig, rig_b: CameraRig, range_m: float = math.inf, *,
              per_camera: bool = False, step_px: int = GRID_STEP_PX,
              fit: str = "pixels") -> RigDifference:
    """The per-camera projection differences of two calibrations of the same cameras (in
    the same order) at range_m (inf: at infinity), the implied transform fitted (`fit`,
    module docstring) jointly over the rig (or per camera), over grids every step_px px."""
    if not (range_m > 0):
        raise InputError(f"must be a distance > 0 (or inf), got {range_m}", source="range")
    if not (isinstance(step_px, (int, np.integer)) and step_px >= 1):
        raise InputError(f"must be a whole number of px >= 1, got {step_px!r}", source="step")
    _check_same_cameras(rig_a, rig_b)
    grids = [imager_grid(c.image_size, step_px) for c in rig_a.cameras]
    joint = None if per_camera else implied_transform(rig_a.cameras, rig_b.cameras, range_m,
                                                      grids, fit=fit)
    transforms, out = [], []
    for a, b, grid in zip(rig_a.cameras, rig_b.cameras, grids):
        b_from_a = joint if joint is not None else implied_transform([a], [b], range_m, [grid],
                                                                     fit=fit)
        difference = reprojection_difference(a, b, range_m, grid, b_from_a)
        transforms.append(b_from_a)
        out.append(CameraDifference(a.name, grid, difference, *_summary(difference),
                                    *_pose_change(a, b)))
    return RigDifference(float(range_m), bool(per_camera), tuple(transforms), tuple(out))


def compare_rigs(rig_a: CameraRig, rig_b: CameraRig, range_m: float = math.inf, *,
                 per_camera: bool = False, step_px: int = GRID_STEP_PX,
                 fit: str = "pixels") -> tuple[CameraDifference, ...]:
    """diff_rigs(...).cameras."""
    return diff_rigs(rig_a, rig_b, range_m, per_camera=per_camera, step_px=step_px,
                     fit=fit).cameras
