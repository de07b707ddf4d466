"""Per-view calibration (Personnaz & Sturm 2002 §3.2.1), the first step of INITIAL:
every camera calibrated alone at every target position it sees, each view independent
of the others (so a lab session runs them in parallel, rigcal.app.distributed).

A 3-D target: one view at a time (DLT / Toscani + refinement, calib.view_calibration);
a view with too few points or a single plane of the target is skipped, with a warning.
A planar target makes per-view intrinsics ill-posed from one view: each camera is
calibrated over its views at once (Zhang + a single-camera bundle,
calib.view_calibration.calibrate_camera_planar), so its "per-view" intrinsics are one estimate.
"""
from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import os
from typing import Callable, Iterator, NamedTuple, Sequence

import numpy as np

from rigcal.calib.calibration_inputs import MIN_PLANAR_VIEWS, MIN_POINTS_3D_VIEW, spans_3d
from rigcal.calib.view_calibration import calibrate_camera_planar, calibrate_view
from rigcal.errors import InputError
from rigcal.rig.observations import RigObservations


@dataclasses.dataclass(frozen=True)
class ViewCalibration:
    """Camera `camera` calibrated alone at position `position` (§3.2.1).

    params (N,), R_cam_from_target (3, 3), t_cam_from_target (3,), rms_px (per point)
    """

    camera: int
    position: int
    params: np.ndarray
    R_cam_from_target: np.ndarray
    t_cam_from_target: np.ndarray
    rms_px: float


def views_calibrated_alone(data: RigObservations) -> tuple[list[tuple[int, int]], list[str]]:
    """For a 3-D target: the (camera, position) of every view that per-view calibration
    can use, and the names ("cam/pos") of the seen views it cannot (too few points, or
    a single plane of the target)."""
    usable, skipped = [], []
    for c, j in zip(*np.nonzero(data.seen.any(axis=2))):
        seen = data.seen[c, j]
        if seen.sum() < MIN_POINTS_3D_VIEW or not spans_3d(data.target_points[seen]):
            skipped.append(f"{data.camera_names[c]}/{data.position_names[j]}")
        else:
            usable.append((int(c), int(j)))
    return usable, skipped


def skipped_views_warning(skipped: Sequence[str]) -> list[str]:
    """The warning listing views that were not calibrated alone (empty when none)."""
    if not skipped:
        return []
    return [f"{len(skipped)} view(s) see too few points or a single plane of the target "
            f"and are not calibrated alone (they still count in LM/SLM): {', '.join(skipped)}"]


def covisibility_tree(data: RigObservations, views: Sequence[ViewCalibration],
                      reference: int) -> list[tuple[int, int]]:
    """Maximum spanning tree of the co-visibility graph from `reference` (Prim): edge
    weight = number of positions two cameras were both calibrated at (`views`).  Returns
    (parent, child) edges in an order where parents come first; InputError naming the
    cameras that share no position with the others."""
    calibrated = np.zeros((data.num_cameras, data.num_positions), bool)
    for v in views:
        calibrated[v.camera, v.position] = True
    shared = calibrated.astype(int) @ calibrated.T.astype(int)
    in_tree, edges = {reference}, []
    while len(in_tree) < data.num_cameras:
        candidates = [(shared[a, b], a, b) for a in in_tree for b in range(data.num_cameras)
                      if b not in in_tree and shared[a, b] > 0]
        if not candidates:
            lonely = [data.camera_names[b] for b in range(data.num_cameras) if b not in in_tree]
            raise InputError(f"camera(s) {', '.join(lonely)} share no target position with "
                             f"the other cameras: their pose in the rig is undetermined",
                             source="observations")
        _, parent, child = max(candidates)
        in_tree.add(child)
        edges.append((parent, child))
    return edges


@contextlib.contextmanager
def naming_the_view(data: RigObservations, camera: int, position: int) -> Iterator[None]:
    """Re-raises an InputError about one view's pixels with the view and its file named:
    the user must learn which image or detection file is wrong."""
    with _named(data.view_name(camera, position)):
        yield


#: Views an error message lists before it says "and N more".
MAX_VIEWS_NAMED = 6


@contextlib.contextmanager
def naming_the_views(data: RigObservations, cameras: Sequence[int],
                     positions: Sequence[int]) -> Iterator[None]:
    """naming_the_view for a step over several views at once (e.g. the triangulation of a
    group of positions): the error names every view and file it used."""
    views = [data.view_name(c, j) for j in positions for c in cameras]
    shown = ", ".join(views[:MAX_VIEWS_NAMED])
    more = len(views) - MAX_VIEWS_NAMED
    with _named(f"in the views {shown}" + (f" and {more} more" if more > 0 else "")):
        yield


@contextlib.contextmanager
def _named(view_name: str) -> Iterator[None]:
    try:
        yield
    except InputError as exc:
        raise InputError(f"{view_name}: {exc}") from None


def initial_subset(usable_views: np.ndarray, max_views: int | None) -> np.ndarray:
    """(M,) bool: the positions INITIAL calibrates each camera from (planar target).
    Positions seen by more cameras come first (they also give the relative poses);
    one is taken while a camera that sees it has fewer than max_views taken, so every
    camera gets min(its views, max_views) or a few more.  usable_views (C, M) bool."""
    cameras, positions = usable_views.shape
    if max_views is None or usable_views.sum(axis=1).max() <= max_views:
        return usable_views.any(axis=0)
    taken, counts = np.zeros(positions, bool), np.zeros(cameras, int)
    # stable: ties keep position order, so the choice is deterministic
    for j in np.argsort(-usable_views.sum(axis=0), kind="stable"):
        seen = usable_views[:, j]
        if np.any(counts[seen] < max_views):
            taken[j] = True
            counts += seen
    return taken


def _planar_positions(data: RigObservations, max_views: int | None) -> list[np.ndarray]:
    """Per camera: the positions (indices) INITIAL calibrates it from (planar target),
    those of initial_subset; InputError when a camera keeps fewer than MIN_PLANAR_VIEWS."""
    if max_views is not None and (not isinstance(max_views, (int, np.integer))
                                  or max_views < MIN_PLANAR_VIEWS):
        raise InputError(f"must be None or an integer >= {MIN_PLANAR_VIEWS}, got "
                         f"{max_views!r}", source="initial_max_views")
    subset = initial_subset(data.usable_views, max_views)
    positions = [np.flatnonzero(data.usable_views[c] & subset) for c in range(data.num_cameras)]
    for c, seen in enumerate(positions):
        if len(seen) < MIN_PLANAR_VIEWS:
            raise InputError(f"camera {data.camera_names[c]!r} sees the planar target at "
                             f"{len(seen)} position(s); a planar target needs "
                             f"{MIN_PLANAR_VIEWS} (intrinsics are ill-posed from fewer)",
                             source="observations")
    return positions


@dataclasses.dataclass(frozen=True)
class ViewTask:
    """One per-view calibration (§3.2.1), independent of all others, so that a process
    pool or a cluster may run it (it pickles): camera `camera` at `positions`, one
    position for a 3-D target, or for a planar one every position INITIAL calibrates the
    camera from (Zhang + a single-camera bundle over them: one estimate for all).

    points (P, 3) m; pixels (V, P, 2) px, NaN where unseen, V = len(positions);
    image_size (w, h) px; fixed: parameter names held fixed (RigOptions.fixed_intrinsics);
    view_name names a 3-D view in error messages ("cam0/pos003 (file)")
    """

    camera: int
    positions: tuple[int, ...]
    points: np.ndarray
    pixels: np.ndarray
    model: str
    image_size: tuple[int, int]
    planar: bool
    fixed: Sequence[str] | None = None
    view_name: str = ""


def view_tasks(data: RigObservations, *, fixed_intrinsics: Sequence[str] | None = None,
               max_views: int | None = None) -> tuple[list[ViewTask], list[str]]:
    """The per-view tasks of `data` (planar: one per camera, at most about max_views
    positions each, initial_subset's; 3-D: one per usable view, in views_calibrated_alone's
    order), and the names ("cam/pos") of the seen views that cannot be calibrated alone
    (3-D only).  fixed_intrinsics: parameter names held fixed."""
    fixed = fixed_intrinsics
    if data.planar:
        positions = _planar_positions(data, max_views)
        return [ViewTask(c, tuple(int(j) for j in positions[c]), data.target_points,
                         data.pixels[c, positions[c]], data.models[c], data.image_sizes[c],
                         True, fixed) for c in range(data.num_cameras)], []
    usable, skipped = views_calibrated_alone(data)
    return [ViewTask(c, (j,), data.target_points, data.pixels[c, j][None], data.models[c],
                     data.image_sizes[c], False, fixed, data.view_name(c, j))
            for c, j in usable], skipped


def calibrate_view_task(task: ViewTask) -> list[ViewCalibration]:
    """The ViewCalibration of each of the task's positions (a planar task's share the one
    multi-view estimate of the camera's intrinsics)."""
    if task.planar:
        camera = calibrate_camera_planar(task.points, task.pixels, model=task.model,
                                         fixed=task.fixed, image_size=task.image_size)
        return [ViewCalibration(task.camera, j, camera.params, camera.R_cam_from_target[k],
                                camera.t_cam_from_target[k], float(camera.view_rms_px[k]))
                for k, j in enumerate(task.positions)]
    with _named(task.view_name):
        view = calibrate_view(task.points, task.pixels[0], model=task.model,
                              image_size=task.image_size, fixed=task.fixed)
    return [ViewCalibration(task.camera, task.positions[0], view.params,
                            view.R_cam_from_target, view.t_cam_from_target, view.rms_px)]


#: Runs independent tasks: run(function, tasks) -> [function(task) for task in tasks], in
#: the tasks' order, wherever it likes (rigcal.app.distributed.run_tasks is one).
TaskRunner = Callable[[Callable, Sequence], list]


def _in_order(function: Callable, tasks: Sequence) -> list:
    return [function(task) for task in tasks]


def _in_threads(function: Callable, tasks: Sequence) -> list:
    """The tasks in threads (the bundle and LAPACK release the GIL)."""
    with concurrent.futures.ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
        return list(pool.map(function, tasks))


class PerViewCalibrations(NamedTuple):
    """The per-view stage's outcome: every ViewCalibration, and the warnings (views that
    could not be calibrated alone)."""

    views: tuple[ViewCalibration, ...]
    warnings: tuple[str, ...]


def per_view_calibrations(data: RigObservations, *, fixed_intrinsics: Sequence[str] | None = None,
                          max_views: int | None = None,
                          run_tasks: TaskRunner | None = None) -> PerViewCalibrations:
    """The per-view stage (§3.2.1): every camera calibrated alone at every usable position
    (a planar target: Zhang + bundle over its views of at most about max_views positions,
    initial_subset's); the arguments as view_tasks'.  run_tasks runs the independent
    ViewTasks (default: a planar target's cameras in threads, a 3-D target's views in
    order)."""
    tasks, skipped = view_tasks(data, fixed_intrinsics=fixed_intrinsics, max_views=max_views)
    run = run_tasks or (_in_threads if data.planar else _in_order)
    views = [view for result in run(calibrate_view_task, tasks) for view in result]
    return PerViewCalibrations(tuple(views), tuple(skipped_views_warning(skipped)))
