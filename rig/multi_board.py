"""Rig calibration with a target of several boards whose relative poses are unknown
(MC-Calib's calibration object, Rameau et al. 2022): the boards' poses are estimated in the
rig solve, so cameras that never see the same board at the same time — a rig without
overlapping views — are calibrated through the object.

Model: the object frame is board 0's; point i of board b, X_i in b's frame, is
object_from_board[b] X_i in the object frame, and Personnaz's eq. (5) becomes
    x^ = project(intrinsics[c], cam_from_rig[c] rig_from_object[j] object_from_board[b] X_i)
with one more pose block per board (calib.bundle: BundleProblem.object_from_board; the
native view block of bundle_boards.h), shared by every position like a camera's.

Stages (the defaults of RigOptions):
  1. per-view (§3.2.1): every (position, board) pair is a position of its own, each board
     a planar target in its own frame: Zhang + a single-camera bundle per camera
     (rig.per_view), giving the intrinsics and cam_from_board of every view;
  2. INITIAL: intrinsics as the means; cam_from_rig, rig_from_object and
     object_from_board chained through the co-visibility graph (rig.board_links), which
     refuses by name the cameras and boards nothing links;
  3. SLM (or LM: the motion fixed, the boards free) with outlier rejection and mrcal's
     regularization, as rig.calibrate.refine; ImplausibleCalibration as rig.plausibility.
     Observations GROSS_FACTOR times beyond the automatic outlier threshold of INITIAL's
     residuals and MIN_GROSS_PX (a corner given another board's id: thousands of px) are
     left out first,
     with a warning: SLM's first solve keeps every observation, and one such point carries
     it away (seen on renders before the detector dropped misread boards).
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from rigcal.calib import poses
from rigcal.calib.bundle import BundleOptions, BundleProblem
from rigcal.calib.bundle_checks import check_problem, predict_pixels
from rigcal.calib.outliers import automatic_threshold, error_scale
from rigcal.calib.regularization import board_measurements, regularization_priors
from rigcal.errors import InputError
from rigcal.rig.board_links import LinkedPoses, link_poses
from rigcal.rig.calibrate import (RigCalibration, RigOptions, _mean_intrinsics, _result,
                                  solve_rejecting_outliers)
from rigcal.rig.observations import MIN_POINTS_PER_VIEW, RigObservations
from rigcal.rig.per_view import per_view_calibrations
from rigcal.rig.plausibility import checked


@dataclasses.dataclass(frozen=True)
class MultiBoardCalibration:
    """A rig calibrated with a target of several boards.

    calibration        RigCalibration (its rig_from_target is rig_from_object, (M,))
    object_from_board  Pose(R (B, 3, 3), t (B, 3)): every board in the object (board 0's)
                       frame
    object_from_board_std  (B, 6) tangent std (rad, m); NaN for board 0 or not computed
    board_names        (B,)
    point_board        (P,) the board of every target point
    """

    calibration: RigCalibration
    object_from_board: poses.Pose
    object_from_board_std: np.ndarray
    board_names: tuple[str, ...]
    point_board: np.ndarray


def _check_layout(data: RigObservations, point_board, board_names) -> np.ndarray:
    point_board = np.asarray(point_board)
    if point_board.shape != (len(data.target_points),) or \
            not np.issubdtype(point_board.dtype, np.integer):
        raise InputError(f"must be ({len(data.target_points)},) board indices, got "
                         f"{point_board.dtype} {point_board.shape}", source="point_board")
    if point_board.min() < 0 or point_board.max() >= len(board_names):
        raise InputError(f"board indices must be in [0, {len(board_names)})",
                         source="point_board")
    if data.circles is not None:
        raise InputError("a target of several boards is made of corner boards",
                         source="circles")
    return point_board.astype(np.int64)


#: A view initialises (Zhang, the chained poses) when it sees this many points of a board
#: spread over a patch whose second singular value is at least MIN_PLANE_SPREAD of the
#: first: a sliver of a board (one or two rows at an image edge) gives a homography whose
#: pose can put the board behind the camera (seen on the ring scene); it still counts in
#: the bundle.
MIN_INITIAL_POINTS = 12
MIN_PLANE_SPREAD = 0.25


def _spans_plane(points: np.ndarray) -> bool:
    """points (n, 3): MIN_INITIAL_POINTS+ of them, spread in two directions."""
    if len(points) < max(MIN_INITIAL_POINTS, MIN_POINTS_PER_VIEW):
        return False
    singular = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    return bool(singular[1] >= MIN_PLANE_SPREAD * singular[0])


def split_by_board(data: RigObservations, point_board: np.ndarray,
                   board_names: Sequence[str]) -> tuple[RigObservations, list[tuple[int, int]]]:
    """Every (position j, board b) as a position of its own (pixels of the other boards
    NaN), with the views of b that span a plane of it (_spans_plane: a partial view of one
    row gives no homography, it only counts in the bundle), and the (j, b) of each."""
    pairs, columns = [], []
    for j in range(data.num_positions):
        for b in range(len(board_names)):
            on_board = point_board == b
            usable = [c for c in range(data.num_cameras) if _spans_plane(
                data.target_points[on_board & data.seen[c, j]])]
            if usable:
                pairs.append((j, b))
                kept = np.zeros(data.num_cameras, bool)
                kept[usable] = True
                columns.append(np.where(on_board[None, :, None] & kept[:, None, None],
                                        data.pixels[:, j], np.nan))
    if not pairs:
        raise InputError("no view sees a board at 4+ points", source="observations")
    split = dataclasses.replace(
        data, pixels=np.stack(columns, axis=1),
        position_names=tuple(f"{data.position_names[j]}/{board_names[b]}" for j, b in pairs),
        view_sources=tuple(tuple(row[j] for j, _ in pairs) for row in data.view_sources),
        orientation_known=data.orientation_known[:, [j for j, _ in pairs]],
        view_turns=data.view_turns[:, [j for j, _ in pairs]], notes=(),
        weights=None if data.weights is None else data.weights[:, [j for j, _ in pairs]])
    return split, pairs


def initial_multi_board(data: RigObservations, point_board, board_names: Sequence[str],
                        options: RigOptions = RigOptions()
                        ) -> tuple[list[np.ndarray], LinkedPoses, tuple[str, ...]]:
    """(intrinsics (C,), the linked poses, warnings): stages 1-2 of the module docstring."""
    point_board = _check_layout(data, point_board, board_names)
    split, pairs = split_by_board(data, point_board, board_names)
    per_view = per_view_calibrations(split, fixed_intrinsics=options.fixed_intrinsics,
                                     max_views=options.initial_max_views)
    intrinsics = _mean_intrinsics(split, list(per_view.views))
    views = {}
    for v in per_view.views:
        j, b = pairs[v.position]
        views[(v.camera, j, b)] = poses.Pose(v.R_cam_from_target, v.t_cam_from_target)
    linked = link_poses(views, num_cameras=data.num_cameras, num_positions=data.num_positions,
                        num_boards=len(board_names), camera_names=data.camera_names,
                        board_names=board_names, reference=options.reference_camera)
    return intrinsics, linked, per_view.warnings


def calibrate_multi_board(data: RigObservations, point_board, board_names: Sequence[str],
                          options: RigOptions = RigOptions()) -> MultiBoardCalibration:
    """The rig and the boards' poses from observations of a target of several boards.

    data         RigObservations whose target_points (P, 3) are every board's points in
                 its own frame (targets.specs.multi.MultiBoardSpec.points())
    point_board  (P,) int: the board of every point (MultiBoardSpec.board_of_points())
    board_names  (B,) for messages and reports
    options      RigOptions; method INITIAL, LM or SLM (ONE needs one position to calibrate
                 every camera: not with boards no two cameras share)
    InputError naming the cameras/boards that cannot be linked, ImplausibleCalibration as
    rig.calibrate.calibrate_rig."""
    if options.method not in ("INITIAL", "LM", "SLM"):
        raise InputError(f"a target of several boards is calibrated by INITIAL, LM or SLM, "
                         f"not {options.method}", source="method")
    if options.estimate_target_shape:
        raise InputError("the boards' deflection is not estimated with several boards",
                         source="estimate_target_shape")
    point_board = _check_layout(data, point_board, board_names)
    intrinsics, linked, warnings = initial_multi_board(data, point_board, board_names, options)
    data, linked, dropped = _linked_positions(data, linked)
    data, gross = _without_gross_errors(data, point_board, intrinsics, linked)
    dropped = dropped + gross
    unseen = [board_names[b] for b, p in enumerate(linked.object_from_board) if p is None]
    warnings = warnings + dropped + ((f"board(s) {', '.join(map(repr, unseen))} seen in no "
                                      f"usable view: left out, pose unknown (NaN)",)
                                     if unseen else ())
    if options.method == "INITIAL":
        raise InputError("INITIAL alone has no residuals to report for several boards; use "
                         "LM or SLM", source="method")
    bundle, threshold, priors = _solve(data, point_board, intrinsics, linked, options)
    result = _result(options.method, data, bundle.intrinsics,
                     [poses.Pose(R, t) for R, t in zip(*bundle.cam_from_rig)],
                     bundle.rig_from_target, options, (), bundle,
                     warnings + (() if bundle.converged else (
                         f"the solver stopped without converging ({bundle.termination}: "
                         f"{bundle.message})",)))
    result = dataclasses.replace(result, outlier_threshold=threshold,
                                 regularized=priors is not None)
    result = checked(data, result, accept=options.accept_implausible)
    unknown = np.array([p is None for p in linked.object_from_board])
    boards = poses.Pose(np.where(unknown[:, None, None], np.nan, bundle.object_from_board.R),
                        np.where(unknown[:, None], np.nan, bundle.object_from_board.t))
    return MultiBoardCalibration(result, boards, bundle.object_from_board_std,
                                 tuple(board_names), point_board)


def _linked_positions(data: RigObservations, linked: LinkedPoses):
    """The data and poses without the positions no linked view sees (a note each)."""
    keep = [j for j, p in enumerate(linked.rig_from_object) if p is not None]
    if len(keep) == data.num_positions:
        return data, linked, ()
    lost = [data.position_names[j] for j in range(data.num_positions) if j not in keep]
    note = (f"{len(lost)} position(s) left out: no camera sees a board at 4+ points there "
            f"({', '.join(lost[:6])}{' ...' if len(lost) > 6 else ''})",)
    return (data.subset(keep),
            dataclasses.replace(linked, rig_from_object=[linked.rig_from_object[j]
                                                         for j in keep]), note)


#: An observation this many times beyond the automatic threshold of INITIAL's residuals,
#: and at least MIN_GROSS_PX away, is no measurement error (module docstring): at 5 sigma
#: per threshold, 20 sigma; the floor keeps INITIAL's own error (a view's pose chained from
#: others: pixels, tens on a poor chain) from counting as gross.
GROSS_FACTOR = 4.0
MIN_GROSS_PX = 100.0


def _stacked(ps) -> poses.Pose:
    identity = poses.Pose(np.eye(3), np.zeros(3))   # a board no view sees: not in the solve
    return poses.Pose(np.array([(p or identity).R for p in ps]),
                      np.array([(p or identity).t for p in ps]))


def _without_gross_errors(data: RigObservations, point_board, intrinsics,
                          linked: LinkedPoses) -> tuple[RigObservations, tuple[str, ...]]:
    """`data` less the observations GROSS_FACTOR x the automatic threshold from INITIAL's
    prediction (or not imageable by it), and the warning saying so."""
    observations = data.as_bundle_observations()
    problem = BundleProblem(list(data.models), intrinsics, _stacked(linked.cam_from_rig),
                            _stacked(linked.rig_from_object), data.target_points,
                            observations, object_from_board=_stacked(linked.object_from_board),
                            point_board=point_board)
    residuals = predict_pixels(check_problem(problem, BundleOptions())) - observations.pixels
    scale = error_scale(observations)          # weighted observations: the weighted error
    error = np.linalg.norm(residuals, axis=1)  # NaN: not imageable
    if scale is not None:
        error = error * scale
    finite = np.isfinite(error)
    limit = max(MIN_GROSS_PX, GROSS_FACTOR * automatic_threshold(
        residuals[finite], scale=None if scale is None else scale[finite]).threshold_px)
    gross = ~(error <= limit)
    if not gross.any():
        return data, ()
    pixels = data.pixels.copy()
    views = sorted({data.view_name(c, j) for c, j in zip(observations.camera[gross],
                                                         observations.position[gross])})
    pixels[observations.camera[gross], observations.position[gross],
           observations.point[gross]] = np.nan
    return dataclasses.replace(data, pixels=pixels), (
        f"{int(gross.sum())} observation(s) left out before the solve: more than "
        f"{limit:.3g} px from INITIAL's prediction (wrong ids?), in {', '.join(views[:6])}"
        f"{' ...' if len(views) > 6 else ''}",)


def _solve(data, point_board, intrinsics, linked: LinkedPoses, options: RigOptions):
    """Stage 3: the bundle with the boards' poses free, as rig.calibrate._refine."""
    observations = data.as_bundle_observations()
    priors = regularization_priors(data.models, data.image_sizes,
                                   board_measurements(observations, len(data.target_points))) \
        if options.regularize else None
    problem = BundleProblem(list(data.models), intrinsics, _stacked(linked.cam_from_rig),
                            _stacked(linked.rig_from_object), data.target_points, observations,
                            intrinsics_priors=priors,
                            object_from_board=_stacked(linked.object_from_board),
                            point_board=point_board)
    vary_motion = options.method == "SLM"
    bundle_options = BundleOptions(
        vary_motion=vary_motion, reference_camera=options.reference_camera,
        fixed_intrinsics=options.fixed_intrinsics, loss=options.loss,
        loss_scale_px=options.loss_scale_px, outlier_threshold_px=options.outlier_threshold_px,
        compute_covariance=options.compute_covariance)
    bundle, threshold = solve_rejecting_outliers(problem, bundle_options, options,
                                                 vary_motion=vary_motion)
    return bundle, threshold, priors
