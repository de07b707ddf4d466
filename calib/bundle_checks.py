"""A BundleProblem checked before Ceres sees it: every input validated (InputError naming
the argument) into the native layout (CheckedProblem), the problem refused when some block
has fewer residuals than unknowns, and every observed point imageable at the start."""
from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from rigcal.calib.models import model_info, project
from rigcal.calib.poses import Pose, is_rotation, transform
from rigcal.calib.target_warp import TARGET_WARP_NAMES, warped_points
from rigcal.errors import InputError

if TYPE_CHECKING:  # the types only: calib.bundle imports this module
    from rigcal.calib.bundle import BundleOptions, BundleProblem

#: Tangent dimension of a pose (3 rotation, 3 translation).
POSE_DOF = 6
# Rotation matrices at the boundary must be orthonormal to this (max |R^T R - I|).
_ROTATION_TOLERANCE = 1e-6


class CheckedProblem(NamedTuple):
    """Validated inputs, in the native layout."""

    models: list[str]
    intrinsics: list[np.ndarray]
    cam_from_rig: Pose
    rig_from_target: Pose
    points: np.ndarray
    camera: np.ndarray
    position: np.ndarray
    point: np.ndarray
    pixels: np.ndarray
    weights: np.ndarray
    fixed: list[np.ndarray]  # per camera (N_c,) bool
    warp_basis: np.ndarray | None  # (P, 3, 2)
    warp: np.ndarray               # (2,), zeros without a basis
    priors: list | None = None     # (C,) IntrinsicsPrior, or None
    object_from_board: Pose | None = None  # (B,) boards' poses in the target frame
    point_board: np.ndarray | None = None  # (P,) int64


def _float_array(value, argument: str) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"must be an array of numbers ({exc})", source=argument) from None
    if not np.all(np.isfinite(array)):
        raise InputError("contains NaN or infinite values", source=argument)
    return array


def _shaped(value, argument: str, shape: tuple) -> np.ndarray:
    """A finite float array whose shape matches `shape` (None = any length)."""
    array = _float_array(value, argument)
    if array.ndim != len(shape) or any(s is not None and s != a
                                       for s, a in zip(shape, array.shape)):
        wanted = ", ".join("n" if s is None else str(s) for s in shape)
        raise InputError(f"must have shape ({wanted}), got {array.shape}", source=argument)
    return array


def _poses(value, argument: str) -> Pose:
    """Pose / (R, t) / (n, 4, 4) -> Pose(R (n, 3, 3), t (n, 3)), R checked to be rotations."""
    if isinstance(value, tuple) and len(value) == 2:
        R = _shaped(value[0], f"{argument}.R", (None, 3, 3))
        t = _shaped(value[1], f"{argument}.t", (R.shape[0], 3))
    else:
        T = _shaped(value, argument, (None, 4, 4))
        if np.any(np.abs(T[:, 3] - [0, 0, 0, 1]) > 0):
            raise InputError("4x4 matrices must have a last row (0, 0, 0, 1)", source=argument)
        R, t = T[:, :3, :3], T[:, :3, 3]
    if R.shape[0] == 0:
        raise InputError("needs at least one pose", source=argument)
    bad = np.flatnonzero(~is_rotation(R, tolerance=_ROTATION_TOLERANCE))
    if bad.size:
        raise InputError(f"R[{bad[0]}] is not a rotation (orthonormal within "
                         f"{_ROTATION_TOLERANCE}, det +1)", source=f"{argument}.R")
    return Pose(np.ascontiguousarray(R), np.ascontiguousarray(t))


def _indices(value, argument: str, count: int, upper: int) -> np.ndarray:
    array = np.asarray(value)
    if array.shape != (count,):
        raise InputError(f"must have shape ({count},), got {array.shape}", source=argument)
    if not np.issubdtype(array.dtype, np.integer):
        raise InputError(f"must be integers, got dtype {array.dtype}", source=argument)
    bad = np.flatnonzero((array < 0) | (array >= upper))
    if bad.size:
        raise InputError(f"entry {bad[0]} = {array[bad[0]]} is out of range [0, {upper})",
                         source=argument)
    return array.astype(np.int64)


def _fixed_masks(spec, models: list[str]) -> list[np.ndarray]:
    """BundleOptions.fixed_intrinsics -> per camera (N_c,) bool."""
    infos = [model_info(m) for m in models]
    if spec is None:
        return [np.zeros(info.num_params, bool) for info in infos]
    spec = list(spec)
    if all(isinstance(s, str) for s in spec):  # names for every camera
        spec = [spec] * len(models)
    if len(spec) != len(models):
        raise InputError(f"needs one entry per camera ({len(models)}), got {len(spec)}",
                         source="options.fixed_intrinsics")
    return [_fixed_mask(s, info, f"options.fixed_intrinsics[{c}]")
            for c, (s, info) in enumerate(zip(spec, infos))]


def _fixed_mask(spec, info, argument: str) -> np.ndarray:
    if spec is None:
        return np.zeros(info.num_params, bool)
    items = list(spec) if not isinstance(spec, np.ndarray) else spec
    if isinstance(items, np.ndarray) or (items and not isinstance(items[0], str)):
        mask = np.asarray(items)
        if mask.dtype != bool or mask.shape != (info.num_params,):
            raise InputError(f"must be parameter names or a ({info.num_params},) bool mask "
                             f"for model {info.name!r}", source=argument)
        return mask.copy()
    unknown = [name for name in items if name not in info.param_names]
    if unknown:
        raise InputError(f"unknown parameter(s) {unknown} for model {info.name!r}; "
                         f"known: {', '.join(info.param_names)}", source=argument)
    return np.isin(np.array(info.param_names), items)


def check_problem(problem: BundleProblem, options: BundleOptions) -> CheckedProblem:
    models = list(problem.models)
    if not models:
        raise InputError("needs at least one camera", source="models")
    infos = []
    for c, name in enumerate(models):
        try:
            infos.append(model_info(name))
        except InputError as exc:
            raise InputError(exc.message, source=f"models[{c}]") from None
    if len(problem.intrinsics) != len(models):
        raise InputError(f"has {len(problem.intrinsics)} entries for {len(models)} cameras",
                         source="intrinsics")
    intrinsics = [_shaped(p, f"intrinsics[{c}]", (info.num_params,)).copy()
                  for c, (p, info) in enumerate(zip(problem.intrinsics, infos))]
    cam_from_rig = _poses(problem.cam_from_rig, "cam_from_rig")
    if cam_from_rig.R.shape[0] != len(models):
        raise InputError(f"has {cam_from_rig.R.shape[0]} poses for {len(models)} cameras",
                         source="cam_from_rig")
    rig_from_target = _poses(problem.rig_from_target, "rig_from_target")
    points = _shaped(problem.target_points, "target_points", (None, 3))
    obs = problem.observations
    pixels = _shaped(obs.pixels, "observations.pixels", (None, 2))
    count = pixels.shape[0]
    if count == 0:
        raise InputError("needs at least one observation", source="observations.pixels")
    camera = _indices(obs.camera, "observations.camera", count, len(models))
    position = _indices(obs.position, "observations.position", count, rig_from_target.R.shape[0])
    point = _indices(obs.point, "observations.point", count, points.shape[0])
    weights = (np.ones(count) if obs.weights is None
               else _shaped(obs.weights, "observations.weights", (count,)))
    if np.any(weights <= 0):
        raise InputError("must be > 0", source="observations.weights")
    fixed = _fixed_masks(options.fixed_intrinsics, models)
    basis, warp = None, np.zeros(len(TARGET_WARP_NAMES))
    if problem.target_warp_basis is not None:
        basis = np.ascontiguousarray(_shaped(problem.target_warp_basis, "target_warp_basis",
                                             (points.shape[0], 3, len(TARGET_WARP_NAMES))))
        if problem.target_warp is not None:
            warp = _shaped(problem.target_warp, "target_warp", (len(TARGET_WARP_NAMES),))
    elif problem.target_warp is not None:
        raise InputError("needs target_warp_basis (what the warp moves)", source="target_warp")
    boards, point_board = _boards(problem, points.shape[0])
    return CheckedProblem(models, intrinsics, cam_from_rig, rig_from_target, points,
                    camera, position, point, np.ascontiguousarray(pixels), weights, fixed,
                    basis, warp, _priors(problem.intrinsics_priors, intrinsics),
                    boards, point_board)


def _boards(problem: BundleProblem, num_points: int):
    """(object_from_board Pose (B,), point_board (P,) int64), or (None, None)."""
    if problem.object_from_board is None:
        if problem.point_board is not None:
            raise InputError("needs object_from_board (the boards' poses)",
                             source="point_board")
        return None, None
    if problem.target_warp_basis is not None:
        raise InputError("a target of several boards cannot also be warped",
                         source="target_warp_basis")
    boards = _poses(problem.object_from_board, "object_from_board")
    if not (np.allclose(boards.R[0], np.eye(3), atol=1e-12) and np.allclose(boards.t[0], 0)):
        raise InputError("board 0's pose must be the identity (its frame is the target's)",
                         source="object_from_board")
    if problem.point_board is None:
        raise InputError("needs point_board (the board of every target point)",
                         source="point_board")
    point_board = _indices(problem.point_board, "point_board", num_points, boards.R.shape[0])
    return boards, np.ascontiguousarray(point_board)


def _priors(priors, intrinsics: list[np.ndarray]) -> list | None:
    """The intrinsics priors checked against the cameras' parameter counts."""
    if priors is None:
        return None
    priors = list(priors)
    if len(priors) != len(intrinsics):
        raise InputError(f"has {len(priors)} entries for {len(intrinsics)} cameras",
                         source="intrinsics_priors")
    for c, (prior, params) in enumerate(zip(priors, intrinsics)):
        source = f"intrinsics_priors[{c}]"
        index = np.asarray(prior.index)
        if index.ndim != 1 or (index.size and (index.dtype.kind not in "iu" or index.min() < 0
                                               or index.max() >= params.size)):
            raise InputError(f"index must be parameter indices in [0, {params.size})",
                             source=source)
        _shaped(prior.target, f"{source}.target", (index.size,))
        scale = _shaped(prior.scale, f"{source}.scale", (index.size,))
        if np.any(scale <= 0):
            raise InputError("scale must be > 0", source=f"{source}.scale")
        if prior.partner is not None:
            partner = np.asarray(_shaped(prior.partner, f"{source}.partner", (index.size,)))
            _shaped(prior.cross, f"{source}.cross", (index.size,))
            paired = partner >= 0
            if np.any(partner[paired] == index[paired]) or not np.all(
                    (partner == -1) | np.isin(partner, index)):
                raise InputError("partner must be -1 or another of the prior's parameters",
                                 source=f"{source}.partner")
    return priors


def free_counts(checked: CheckedProblem, options: BundleOptions):
    """Free tangent parameters per camera (C,) and per position (M,)."""
    per_camera = np.zeros(len(checked.models), int)
    for c, mask in enumerate(checked.fixed):
        if options.vary_intrinsics:
            per_camera[c] += int(np.sum(~mask))
        if options.vary_extrinsics and c != options.reference_camera:
            per_camera[c] += POSE_DOF
    per_position = np.full(checked.rig_from_target.R.shape[0],
                           POSE_DOF if options.vary_motion else 0)
    return per_camera, per_position


def board_count(checked: CheckedProblem) -> int:
    """Free board-pose parameters: 6 per board observed beyond board 0."""
    if checked.object_from_board is None:
        return 0
    observed = np.unique(checked.point_board[checked.point])
    return POSE_DOF * int(np.sum(observed > 0))


def check_observability(checked: CheckedProblem, options: BundleOptions) -> None:
    """Refuse a problem with fewer residuals than unknowns (per block and in total)."""
    per_camera, per_position = free_counts(checked, options)
    camera_obs = np.bincount(checked.camera, minlength=per_camera.size)
    position_obs = np.bincount(checked.position, minlength=per_position.size)
    for c in np.flatnonzero(2 * camera_obs < per_camera):
        raise InputError(f"camera {c} has {camera_obs[c]} observations (2 residuals each) "
                         f"for {per_camera[c]} free parameters", source="observations.camera")
    for j in np.flatnonzero((2 * position_obs < per_position)):
        raise InputError(f"position {j} has {position_obs[j]} observations, needs >= 3 "
                         f"for its 6 free pose parameters", source="observations.position")
    observed = position_obs > 0
    total = int(per_camera.sum() + per_position[observed].sum()) + warp_count(checked) \
        + board_count(checked)
    if 2 * checked.pixels.shape[0] < total:
        raise InputError(f"{checked.pixels.shape[0]} observations give "
                         f"{2 * checked.pixels.shape[0]} residuals for {total} free parameters",
                         source="observations")


def warp_count(checked: CheckedProblem) -> int:
    """Free warp parameters: 2 with a basis, else 0."""
    return 0 if checked.warp_basis is None else len(TARGET_WARP_NAMES)


def predict_pixels(checked: CheckedProblem) -> np.ndarray:
    """Projected pixels (K, 2) at the given parameters (NaN where not imageable)."""
    R_pos, t_pos = checked.rig_from_target
    R_cam, t_cam = checked.cam_from_rig
    points = warped_points(checked.points, checked.warp_basis, checked.warp)[checked.point]
    if checked.object_from_board is not None:   # board frames -> the target frame
        board = checked.point_board[checked.point]
        points = transform(checked.object_from_board.R[board], checked.object_from_board.t[board],
                           points)
    in_rig = transform(R_pos[checked.position], t_pos[checked.position], points)
    in_cam = transform(R_cam[checked.camera], t_cam[checked.camera], in_rig)
    pixels = np.full((checked.camera.size, 2), np.nan)
    for c, name in enumerate(checked.models):
        rows = checked.camera == c
        pixels[rows] = project(in_cam[rows], name, checked.intrinsics[c])
    return pixels


def check_start(checked: CheckedProblem) -> None:
    """Every observed point must be imageable at the start (Ceres cannot start otherwise)."""
    bad = np.flatnonzero(~np.all(np.isfinite(predict_pixels(checked)), axis=1))
    if bad.size:
        k = bad[0]
        raise InputError(f"{bad.size} observed points cannot be projected at the start "
                         f"(e.g. observation {k}: point {checked.point[k]} at position "
                         f"{checked.position[k]} is behind camera {checked.camera[k]}); "
                         f"check the initial poses", source="rig_from_target")
