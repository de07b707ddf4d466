"""Issue 6 benchmark: rigcal's rig calibration (INITIAL + SLM) vs mrcal vs OpenCV.

    .venv/bin/python -m bench rig                    # the full table set
    .venv/bin/python -m bench.rig --quick            # a small subset (~1 min)
    .venv/bin/python -m bench.rig --scaling          # adds C=8, M=1000 (minutes)
    .venv/bin/python -m bench.rig --opencv-max-positions 1000   # OpenCV everywhere

One seeded synthetic scene per case (C cameras x M calibration positions, plus
held-out positions: a quarter of M, at least 3, i.e. 20 % of all positions):
1280x1024 imagers, opencv5 distortion (k1 = -0.25), a 14x10-point planar target
(40 mm spacing), pixel noise 0.3 px per coordinate, partial visibility (points off
the imager are dropped, views with fewer than MIN_VIEW_POINTS points too).  Every
tool solves the same observations of the M calibration positions:

- rigcal:  INITIAL (Personnaz §3.2, multi-view Zhang for the planar target) then
           SLM (§3.3, Ceres with Schur elimination); solve = SLM's `refine` alone,
           pipeline = INITIAL + SLM.
- mrcal:   the sequence of mrcal-calibrate-cameras 2.2 with --skip-regularization
           --skip-outlier-rejection --skip-calobject-warp-solve (see solve_mrcal;
           its seeder `mrcal.seed_stereographic` needs the user's focal guess,
           FOCAL_GUESS_PX); the final solve is plain least squares (no
           regularization, no outlier rejection, flat board), the same problem as
           rigcal's SLM.  solve = the first `mrcal.optimize` of the full opencv5
           model (the final plain solve only polishes it), pipeline = seed + every
           solve.
- OpenCV:  `cv2.calibrateCamera` per camera (its own initialisation, default
           flags = k1 k2 p1 p2 k3 = opencv5), then `cv2.stereoCalibrate` of every
           camera against camera 0 with CALIB_FIX_INTRINSIC; solve = pipeline.
           Cases with more than `opencv_max_positions` positions are skipped (its
           dense solver takes minutes there).

Each (tool, case) runs in its own subprocess, so that its peak memory is its own:
the peak resident set size during the pipeline minus the resident size before it
(Linux /proc/self/clear_refs + VmHWM), MB.  Times are the minimum over up to
`repeats` runs (repeats stop once RUN_BUDGET_S is spent), wall-clock and CPU
(time.process_time: every thread of the process — Ceres uses every core, mrcal
one — the figure to trust when the machine is shared).

Accuracy, each against the scene's truth, the same code for every tool:
- RMS: each tool's own final reprojection RMS, per point, over the calibration
  data (mrcal's from its residual vector over the observed corners: its reported
  figure is per coordinate and counts missing corners as zeros);
  OpenCV's is that of calibrateCamera, pooled over cameras;
- intrinsics: worst projection difference over the imager vs the true model
  (calib.convert.projection_difference), worst camera, px;
- extrinsics: cam_from_rig rotation (mrad) and translation (mm) errors, worst camera;
- held-out: Personnaz eq. 19, δ = mean distance of the held-out positions' points
  triangulated with the calibration (Hartley–Sturm for a pair, N-view otherwise)
  and registered to the target by absolute orientation, mm.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import numpy as np

from bench.timing import Seconds, clock, plus, since
from rigcal.calib import poses
from rigcal.calib.absolute_orientation import absolute_orientation
from rigcal.calib.convert import projection_difference
from rigcal.calib.models import model_info, project
from rigcal.calib.target_warp import target_warp_basis, warped_points
from rigcal.calib.triangulation import triangulate_pair, triangulate_views
from rigcal.errors import InputError
from rigcal.rig.observations import RigObservations, from_arrays

REPO = Path(__file__).resolve().parents[1]  # the repository root
IMAGE_SIZE = (1280, 1024)  # width, height, px
MODEL = "opencv5"
ROWS, COLS, SPACING_M = 14, 10, 0.04  # the target: 14 rows x 10 columns, 40 mm apart
NOISE_PX = 0.3  # std per pixel coordinate
BASELINE_M = 0.12  # between neighbouring cameras
#: A view with fewer points is dropped for every tool (OpenCV's per-view
#: initialisation needs a good part of the board).
MIN_VIEW_POINTS = 20
#: mrcal-calibrate-cameras needs the user's focal-length guess (--focal); a
#: user's round guess, 10 % above the truth.
FOCAL_GUESS_PX = 1000.0
#: Timed repeats stop once this much time was spent on one (tool, case).
RUN_BUDGET_S = 5.0

FULL_CASES = ((2, 10), (2, 50), (2, 200), (4, 10), (4, 50), (4, 200))
QUICK_CASES = ((2, 10), (2, 50), (4, 10))
SCALING_CASE = (8, 1000)
DEFAULT_OPENCV_MAX_POSITIONS = 50

# True intrinsics: camera c gets these scaled a little (focal +-3 %, centre +-8 px).
_BASE_INTRINSICS = np.array([900.0, 905.0, 639.5, 511.5, -0.25, 0.08, 1e-3, -5e-4, -0.01])


# ------------------------------------------------------------------ scene --

@dataclasses.dataclass(frozen=True)
class RigScene:
    """A seeded synthetic rig with truth.

    intrinsics        (C, 9) true opencv5 parameters
    R_cam_from_rig    (C, 3, 3), t_cam_from_rig (C, 3): truth; camera 0 = rig frame
    target_points     (P, 3) in the target frame (mrcal's board: point (row i, col j)
                      at (j, i, 0) * spacing), metres
    R_rig_from_target (M + H, 3, 3), t_rig_from_target (M + H, 3): true motion
    pixels            (C, M + H, P, 2) noisy observations, NaN where unseen
    calibration       (M,) position indices the tools calibrate from
    held_out          (H,) position indices only the evaluation sees
    target_warp       (2,) the true board deflection (kx, ky, m; calib.bundle's
                      target_warp_basis): target_points are the warped truth, the
                      tools are given the flat board_points()
    """

    intrinsics: np.ndarray
    R_cam_from_rig: np.ndarray
    t_cam_from_rig: np.ndarray
    target_points: np.ndarray
    R_rig_from_target: np.ndarray
    t_rig_from_target: np.ndarray
    pixels: np.ndarray
    calibration: np.ndarray
    held_out: np.ndarray
    target_warp: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(2))

    @property
    def num_cameras(self) -> int:
        return self.pixels.shape[0]

    def calibration_data(self) -> RigObservations:
        """The observations of the calibration positions, for rigcal (the nominal,
        flat board: what a user knows of a warped one)."""
        return from_arrays(board_points(), self.pixels[:, self.calibration],
                           models=[MODEL] * self.num_cameras,
                           image_sizes=[IMAGE_SIZE] * self.num_cameras)


def held_out_count(positions: int) -> int:
    """Held-out positions for M calibration positions: M / 4 (20 % of all), at least 3."""
    return max(3, round(positions / 4))


def board_points() -> np.ndarray:
    """(ROWS * COLS, 3) the target, row-major like mrcal's board, metres."""
    i, j = np.mgrid[0:ROWS, 0:COLS].astype(float)
    return np.stack([j.ravel(), i.ravel(), np.zeros(i.size)], -1) * SPACING_M


def _look_at(centres: np.ndarray, aim: np.ndarray) -> np.ndarray:
    """(C, 3, 3) cam_from_rig rotations of cameras at centres (C, 3) looking at aim (3,),
    image rows along the rig's y (down)."""
    z = aim - centres
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _true_rig(rng: np.random.Generator, cameras: int):
    """Cameras on a line BASELINE_M apart in a "mount" frame, toed in at a point 1 m
    ahead of their middle, each rotated by a further ~0.6 deg at random.  Returns
    (intrinsics (C, 9), cam_from_mount Pose(R (C, 3, 3), t (C, 3)))."""
    centres = np.stack([BASELINE_M * np.arange(cameras), rng.uniform(-0.01, 0.01, cameras),
                        np.zeros(cameras)], -1)
    aim = np.array([centres[:, 0].mean(), 0.0, 1.0])
    R = poses.matrix_from_rotvec(rng.normal(0.0, 0.01, (cameras, 3))) @ _look_at(centres, aim)
    t = -(R @ centres[..., None])[..., 0]
    scale = np.ones((cameras, 9))
    scale[:, :2] += rng.uniform(-0.03, 0.03, (cameras, 1))
    intrinsics = _BASE_INTRINSICS * scale
    intrinsics[:, 2:4] += rng.uniform(-8.0, 8.0, (cameras, 2))
    return intrinsics, poses.Pose(R, t)


def _random_position(rng: np.random.Generator, middle_x: float) -> poses.Pose:
    """mount_from_target: the board's centre 0.6-1.3 m ahead, spread +-0.45 m x +-0.35 m
    (so that the views cover the imager's corners, partly off it),
    facing the rig within ~17 deg (std per axis)."""
    R = poses.matrix_from_rotvec(rng.normal(0.0, 0.3, 3)) @ poses.matrix_from_rotvec(
        [np.pi, 0.0, 0.0])
    centre = np.array([middle_x + rng.uniform(-0.45, 0.45), rng.uniform(-0.35, 0.35),
                       rng.uniform(0.6, 1.3)])
    board_centre = board_points().mean(axis=0)
    return poses.Pose(R, centre - R @ board_centre)


def _observe(intrinsics, cam_from_mount: poses.Pose, mount_from_target: poses.Pose,
             points) -> np.ndarray:
    """(C, P, 2) exact pixels of one position, NaN off the imager or in thin views."""
    in_mount = poses.transform(*mount_from_target, points)
    pixels = np.stack([project(poses.transform(R, t, in_mount), MODEL, params)
                       for R, t, params in zip(*cam_from_mount, intrinsics)])
    width, height = IMAGE_SIZE
    inside = (np.isfinite(pixels).all(-1) & (pixels[..., 0] >= 0) & (pixels[..., 1] >= 0)
              & (pixels[..., 0] <= width - 1) & (pixels[..., 1] <= height - 1))
    inside &= inside.sum(axis=1, keepdims=True) >= MIN_VIEW_POINTS
    return np.where(inside[..., None], pixels, np.nan)


def make_scene(*, cameras: int, positions: int, seed: int,
               noise_seed: int | None = None,
               target_warp: Sequence[float] = (0.0, 0.0)) -> RigScene:
    """A seeded RigScene of `cameras` cameras, `positions` calibration positions and
    held_out_count(positions) held-out ones; every position is seen by two cameras
    or more (drawn again otherwise).  Truth and noise come from separate generators
    (the noise's seed is seed + 10000 unless `noise_seed` is given: the same rig with
    other noise).  target_warp (kx, ky), m: the board is really deflected by that much
    at its centre (mrcal-like warp), the tools still get the flat board."""
    if not isinstance(cameras, (int, np.integer)) or cameras < 2:
        raise InputError(f"a rig needs at least 2 cameras, got {cameras!r}", source="cameras")
    if not isinstance(positions, (int, np.integer)) or positions < 3:
        raise InputError(f"a planar target needs at least 3 positions, got {positions!r}",
                         source="positions")
    truth_rng = np.random.default_rng(seed)
    noise_rng = np.random.default_rng(seed + 10_000 if noise_seed is None else noise_seed)
    intrinsics, cam_from_mount = _true_rig(truth_rng, cameras)
    try:
        warp = np.asarray(target_warp, dtype=float)
    except (TypeError, ValueError):
        warp = np.full(1, np.nan)
    if warp.shape != (2,) or not np.all(np.isfinite(warp)):
        raise InputError(f"must be two finite numbers (kx, ky), got {target_warp!r}",
                         source="target_warp")
    points = warped_points(board_points(), target_warp_basis(board_points()), warp)
    middle_x = BASELINE_M * (cameras - 1) / 2
    total, views, motion = positions + held_out_count(positions), [], []
    while len(views) < total:
        mount_from_target = _random_position(truth_rng, middle_x)
        pixels = _observe(intrinsics, cam_from_mount, mount_from_target, points)
        if np.sum(np.isfinite(pixels[:, :, 0]).any(axis=1)) >= 2:
            views.append(pixels)
            motion.append(mount_from_target)
    pixels = np.stack(views, axis=1)
    pixels = pixels + noise_rng.normal(0.0, NOISE_PX, pixels.shape)  # NaN stays NaN
    # The rig frame is camera 0's: cam_from_rig = cam_from_mount * mount_from_cam0.
    cam0_from_mount = poses.Pose(cam_from_mount.R[0], cam_from_mount.t[0])
    R, t = poses.compose(*cam_from_mount, *poses.invert(*cam0_from_mount))
    rig_from_target = poses.compose(*cam0_from_mount, np.array([m.R for m in motion]),
                                    np.array([m.t for m in motion]))
    return RigScene(intrinsics, R, t, points, *rig_from_target, pixels, np.arange(positions),
                    np.arange(positions, total), warp)


# --------------------------------------------------------------- solutions --

@dataclasses.dataclass(frozen=True)
class Solution:
    """One tool's calibration of a RigScene, in rigcal's conventions.

    intrinsics      (C, 9) opencv5
    R_cam_from_rig  (C, 3, 3), t_cam_from_rig (C, 3): camera 0 = rig frame
    rms_px          the tool's final reprojection RMS, per point
    solve           Seconds of the solver alone; pipeline: from observations to calibration
    """

    intrinsics: np.ndarray
    R_cam_from_rig: np.ndarray
    t_cam_from_rig: np.ndarray
    rms_px: float
    solve: Seconds
    pipeline: Seconds


def solve_rigcal(scene: RigScene) -> Solution:
    """INITIAL, then SLM (rig.calibrate), covariance off."""
    from rigcal.rig.calibrate import RigOptions, initial, refine

    data = scene.calibration_data()
    options = RigOptions(method="SLM", compute_covariance=False)
    start_time = clock()
    start = initial(data, options)
    initial_time = since(start_time)
    start_time = clock()
    result = refine(data, start, vary_motion=True, options=options)
    solve_time = since(start_time)
    cameras = result.rig.cameras
    return Solution(np.array([c.params for c in cameras]),
                    np.array([c.cam_from_rig.R for c in cameras]),
                    np.array([c.cam_from_rig.t for c in cameras]),
                    result.rms_px, solve_time, plus(initial_time, solve_time))


def _mrcal_boards(scene: RigScene):
    """mrcal's board observations of the calibration positions, frame-major.
    Returns (indices_frame_camera (N, 2) int32, boards (N, ROWS, COLS, 3) with
    missing corners at weight -1, the same with missing corners NaN (the seeder
    skips only NaN corners in mrcal 2.2))."""
    pixels = scene.pixels[:, scene.calibration]  # (C, M, P, 2)
    seen = np.isfinite(pixels[..., 0])
    camera, frame = np.nonzero(seen.any(axis=2))
    order = np.lexsort((camera, frame))
    camera, frame = camera[order], frame[order]
    xy = pixels[camera, frame].reshape(-1, ROWS, COLS, 2)
    weight = np.where(np.isfinite(xy[..., :1]), 1.0, -1.0)
    with_nan = np.concatenate([xy, np.where(weight > 0, weight, np.nan)], axis=-1)
    boards = np.concatenate([np.nan_to_num(xy, nan=0.0), weight], axis=-1)
    return np.stack([frame, camera], -1).astype(np.int32), boards, with_nan


def _mrcal_optimize(mrcal, intrinsics, extrinsics, frames, boards, indices, lensmodel: str,
                    *, core: bool, distortions: bool, regularization: bool) -> dict:
    """mrcal.optimize in place; never outlier rejection nor board warp (plain least
    squares unless `regularization`)."""
    return mrcal.optimize(intrinsics, extrinsics, frames, None, boards, indices, None, None,
                          lensmodel,
                          imagersizes=np.array([IMAGE_SIZE] * len(intrinsics), np.int32),
                          calibration_object_spacing=SPACING_M,
                          do_optimize_intrinsics_core=core,
                          do_optimize_intrinsics_distortions=distortions,
                          do_optimize_calobject_warp=False,
                          do_apply_regularization=regularization,
                          do_apply_outlier_rejection=False)


def solve_mrcal(scene: RigScene) -> Solution:
    """The solve sequence of mrcal-calibrate-cameras 2.2 (its solve_initial and final
    solves) with --skip-regularization --skip-outlier-rejection
    --skip-calobject-warp-solve, on the benchmark's observations:
    seed_stereographic; geometry-only and geometry + core solves with the
    stereographic model; intrinsics expanded to opencv5 (distortion +-1e-6 at
    random, as the driver does); a regularized solve of everything, repeated (the
    driver's --skip-regularization path); then the final plain least-squares solve.
    `solve` is the first solve of the full opencv5 model: like rigcal's SLM from
    INITIAL it starts from a distortion-free estimate and does the real work (the
    final plain solve only polishes the regularized optimum; it is in the pipeline)."""
    import mrcal  # Debian's python3-mrcal

    indices_frame_camera, boards, boards_nan = _mrcal_boards(scene)
    cameras = scene.num_cameras
    camera = indices_frame_camera[:, 1]
    indices = np.stack([indices_frame_camera[:, 0], camera, camera - 1], -1).astype(np.int32)
    start_time = clock()
    core, extrinsics, frames = mrcal.seed_stereographic(
        imagersizes=np.array([IMAGE_SIZE] * cameras), focal_estimate=FOCAL_GUESS_PX,
        indices_frame_camera=indices_frame_camera, observations=boards_nan,
        object_spacing=SPACING_M)
    core, extrinsics, frames = (np.ascontiguousarray(a, dtype=np.float64)
                                for a in (core, extrinsics, frames))
    solve = functools.partial(_mrcal_optimize, mrcal, extrinsics=extrinsics, frames=frames,
                              boards=boards, indices=indices)
    solve(core, lensmodel="LENSMODEL_STEREOGRAPHIC", core=False, distortions=False,
          regularization=False)
    solve(core, lensmodel="LENSMODEL_STEREOGRAPHIC", core=True, distortions=False,
          regularization=False)
    expansion = np.random.default_rng(0).uniform(-1e-6, 1e-6, (cameras, 5))
    intrinsics = np.ascontiguousarray(np.concatenate([core, expansion], axis=1))
    full_start = clock()
    solve(intrinsics, lensmodel="LENSMODEL_OPENCV5", core=True, distortions=True,
          regularization=True)
    full_time = since(full_start)
    solve(intrinsics, lensmodel="LENSMODEL_OPENCV5", core=True, distortions=True,
          regularization=True)
    stats = solve(intrinsics, lensmodel="LENSMODEL_OPENCV5", core=True, distortions=True,
                  regularization=False)
    pipeline_time = since(start_time)
    R = np.concatenate([np.eye(3)[None], poses.matrix_from_rotvec(extrinsics[:, :3])])
    t = np.concatenate([np.zeros((1, 3)), extrinsics[:, 3:]])
    return Solution(intrinsics, R, t, _mrcal_rms_per_point(stats["x"], boards), full_time,
                    pipeline_time)


def _mrcal_rms_per_point(x: np.ndarray, boards: np.ndarray) -> float:
    """Per-point RMS over the observed corners from mrcal's measurement vector x.
    mrcal's own rms_reproj_error__pixels is per coordinate and also counts the
    missing corners (weight < 0, residual 0), which lowers it on partial boards."""
    corners = boards[..., 2].size
    residuals = x[:2 * corners].reshape(-1, 2)
    seen = boards[..., 2].ravel() > 0
    return float(np.sqrt(np.mean(np.sum(residuals[seen] ** 2, axis=1))))


def _opencv_views(scene: RigScene, c: int):
    """Camera c's views of the calibration positions: {position: (object (n, 3),
    image (n, 2), point indices (n,))}, float32 for OpenCV."""
    views = {}
    for j in scene.calibration:
        seen = np.flatnonzero(np.isfinite(scene.pixels[c, j, :, 0]))
        if seen.size:
            views[int(j)] = (board_points()[seen].astype(np.float32),
                             scene.pixels[c, j, seen].astype(np.float32), seen)
    return views


def _opencv_pair(scene: RigScene, c: int):
    """Points seen by both camera 0 and c, per shared calibration position:
    (object list, image-0 list, image-c list), float32."""
    objects, image0, image_c = [], [], []
    for j in scene.calibration:
        both = np.flatnonzero(np.isfinite(scene.pixels[0, j, :, 0])
                              & np.isfinite(scene.pixels[c, j, :, 0]))
        if both.size >= MIN_VIEW_POINTS:
            objects.append(board_points()[both].astype(np.float32))
            image0.append(scene.pixels[0, j, both].astype(np.float32))
            image_c.append(scene.pixels[c, j, both].astype(np.float32))
    if len(objects) < 1:
        raise InputError(f"camera {c} shares no calibration position with camera 0: "
                         "cv2.stereoCalibrate cannot place it", source="scene")
    return objects, image0, image_c


def solve_opencv(scene: RigScene) -> Solution:
    """cv2.calibrateCamera per camera, cv2.stereoCalibrate against camera 0."""
    import cv2

    cameras = scene.num_cameras
    intrinsics = np.zeros((cameras, 9))
    R, t = np.tile(np.eye(3), (cameras, 1, 1)), np.zeros((cameras, 3))
    squared, counts, K, distortion = 0.0, 0, [], []
    start_time = clock()
    for c in range(cameras):
        views = list(_opencv_views(scene, c).values())
        rms, K_c, d_c, _, _ = cv2.calibrateCamera([v[0] for v in views], [v[1] for v in views],
                                                  IMAGE_SIZE, None, None)
        n = sum(len(v[2]) for v in views)
        squared, counts = squared + rms ** 2 * n, counts + n
        K.append(K_c)
        distortion.append(d_c.ravel())
        intrinsics[c] = [K_c[0, 0], K_c[1, 1], K_c[0, 2], K_c[1, 2], *d_c.ravel()[:5]]
    for c in range(1, cameras):
        objects, image0, image_c = _opencv_pair(scene, c)
        _, _, _, _, _, R_c, t_c, _, _ = cv2.stereoCalibrate(
            objects, image0, image_c, K[0], distortion[0], K[c], distortion[c], IMAGE_SIZE,
            flags=cv2.CALIB_FIX_INTRINSIC)
        R[c], t[c] = R_c, t_c.ravel()  # x_c = R x_0 + t: cam_from_rig
    seconds = since(start_time)
    return Solution(intrinsics, R, t, math.sqrt(squared / counts), seconds, seconds)


#: The tools compared, by name; the first is the reference of the ratios.
SOLVERS: dict[str, Callable[[RigScene], Solution]] = {
    "rigcal": solve_rigcal,
    "mrcal": solve_mrcal,
    "opencv": solve_opencv,
}


# ---------------------------------------------------------------- accuracy --

@dataclasses.dataclass(frozen=True)
class Accuracy:
    """A Solution against the scene's truth (worst camera for each).

    intrinsics_px   worst projection difference over the imager, px
    rotation_mrad   cam_from_rig rotation error, mrad
    translation_mm  cam_from_rig translation error, mm
    held_out_mm     Personnaz eq. 19's δ over the held-out positions, mm
    """

    intrinsics_px: float
    rotation_mrad: float
    translation_mm: float
    held_out_mm: float


def triangulate_position(solution: Solution, pixels: np.ndarray) -> np.ndarray:
    """(P, 3) points in the rig frame from pixels (C, P, 2) (NaN unseen); NaN where
    fewer than two cameras see a point or it fails.  Hartley–Sturm for a pair
    (Personnaz §4.2 [2]), N-view otherwise."""
    C = len(solution.intrinsics)
    if C == 2:
        points = np.full((pixels.shape[1], 3), np.nan)
        both = np.all(np.isfinite(pixels[..., 0]), axis=0)
        if both.any():
            result = triangulate_pair(pixels[0, both], pixels[1, both], model0=MODEL,
                                      params0=solution.intrinsics[0], model1=MODEL,
                                      params1=solution.intrinsics[1],
                                      R_cam1_from_cam0=solution.R_cam_from_rig[1],
                                      t_cam1_from_cam0=solution.t_cam_from_rig[1])
            points[both] = np.where(result.ok[:, None], result.points, np.nan)
        return points
    result = triangulate_views(pixels, models=[MODEL] * C, params=list(solution.intrinsics),
                               R_cam_from_world=solution.R_cam_from_rig,
                               t_cam_from_world=solution.t_cam_from_rig)
    return np.where(result.ok[:, None], result.points, np.nan)


def held_out_distances(scene: RigScene, solution: Solution) -> np.ndarray:
    """(s,) |Q~_l - Q_l| of every held-out point (Personnaz eq. 19), metres: the
    triangulated points of each held-out position registered to the target by
    absolute orientation (one rigid motion per position, no scale)."""
    distances = []
    for j in scene.held_out:
        points = triangulate_position(solution, scene.pixels[:, j])
        good = np.all(np.isfinite(points), axis=1)
        if good.sum() < 6:
            continue
        fit = absolute_orientation(scene.target_points[good], points[good])
        distances.append(np.linalg.norm(fit.residuals, axis=1))
    return np.concatenate(distances) if distances else np.array([np.nan])


def accuracy(scene: RigScene, solution: Solution) -> Accuracy:
    """Accuracy of `solution` against the truth of `scene`."""
    intrinsics = max(projection_difference(MODEL, truth, MODEL, estimate, IMAGE_SIZE).worst_px
                     for truth, estimate in zip(scene.intrinsics, solution.intrinsics))
    R_error = solution.R_cam_from_rig @ np.swapaxes(scene.R_cam_from_rig, -1, -2)
    rotation = np.max(np.linalg.norm(poses.rotvec_from_matrix(R_error), axis=-1))
    translation = np.max(np.linalg.norm(solution.t_cam_from_rig - scene.t_cam_from_rig, axis=-1))
    return Accuracy(float(intrinsics), 1e3 * float(rotation), 1e3 * float(translation),
                    1e3 * float(np.mean(held_out_distances(scene, solution))))


# -------------------------------------------------- covariance consistency --

class CovarianceConsistency(NamedTuple):
    """SLM's reported covariance against its actual errors over noise seeds (one rig).

    nees            (S,) normalized estimation error squared e^T Σ^-1 e per seed, e the
                    error of every free camera parameter (intrinsics, cam_from_rig tangent)
    dof             F, the number of those parameters: E[nees] = F if Σ is right
    z_squared       (F,) mean over seeds of (e_i / σ_i)^2 per parameter (1 if right)
    labels          (F,) "cam<c>.<name>" of each parameter
    """

    nees: np.ndarray
    dof: int
    z_squared: np.ndarray
    labels: tuple[str, ...]

    @property
    def mean_nees_per_dof(self) -> float:
        return float(np.mean(self.nees) / self.dof)


def parameter_errors(scene: RigScene, bundle) -> np.ndarray:
    """(F,) estimate - truth of the bundle's covariance rows (bundle.covariance.labels):
    intrinsics by difference, cam_from_rig in its tangent (w = log(R_est R_true^T), rad,
    the left perturbation of calib.bundle; t_est - t_true, m)."""
    names = {"rx": 0, "ry": 1, "rz": 2, "tx": 3, "ty": 4, "tz": 5}
    errors = []
    for label in bundle.covariance.labels:
        c = label.index
        if label.block == "intrinsics":
            k = model_info(MODEL).param_names.index(label.name)
            errors.append(bundle.intrinsics[c][k] - scene.intrinsics[c, k])
            continue
        R = bundle.cam_from_rig.R[c] @ scene.R_cam_from_rig[c].T
        tangent = np.concatenate([poses.rotvec_from_matrix(R),
                                  bundle.cam_from_rig.t[c] - scene.t_cam_from_rig[c]])
        errors.append(tangent[names[label.name]])
    return np.asarray(errors)


def covariance_consistency(*, cameras: int, positions: int, seeds: int,
                           truth_seed: int = 1) -> CovarianceConsistency:
    """INITIAL + SLM with covariance on the rig of make_scene(truth_seed) under `seeds`
    independent noise draws (noise seeds 0 .. seeds-1): NEES and per-parameter z^2."""
    from rigcal.rig.calibrate import RigOptions, initial, refine

    if not isinstance(seeds, (int, np.integer)) or seeds < 2:
        raise InputError(f"needs at least 2 seeds, got {seeds!r}", source="seeds")
    options = RigOptions(method="SLM", compute_covariance=True)
    nees, z_squared, labels = [], [], None
    for noise_seed in range(seeds):
        scene = make_scene(cameras=cameras, positions=positions, seed=truth_seed,
                           noise_seed=noise_seed)
        data = scene.calibration_data()
        bundle = refine(data, initial(data, options), vary_motion=True, options=options).bundle
        if bundle.covariance is None:
            raise InputError(f"noise seed {noise_seed}: no covariance "
                             f"({bundle.covariance_status})", source="scene")
        error, matrix = parameter_errors(scene, bundle), bundle.covariance.matrix
        nees.append(float(error @ np.linalg.solve(matrix, error)))
        z_squared.append(error ** 2 / np.diag(matrix))
        labels = tuple(f"cam{label.index}.{label.name}" for label in bundle.covariance.labels)
    return CovarianceConsistency(np.array(nees), len(labels), np.mean(z_squared, axis=0), labels)


def consistency_report(result: CovarianceConsistency, *, cameras: int, positions: int) -> str:
    """Markdown: NEES over seeds and the worst per-parameter z^2."""
    worst = np.argsort(result.z_squared)[::-1][:3]
    low, high = np.percentile(result.nees, [5, 95])
    return (f"C={cameras}, M={positions}, {len(result.nees)} noise seeds, F={result.dof} "
            f"camera parameters: mean NEES / F = {result.mean_nees_per_dof:.3f} "
            f"(1 if the covariance is right; 5-95 % of NEES {low:.1f}-{high:.1f}); "
            "largest mean z^2: " + ", ".join(f"{result.labels[k]} {result.z_squared[k]:.2f}"
                                             for k in worst) + "\n")


# ------------------------------------------------------------------- cases --

@dataclasses.dataclass(frozen=True)
class CaseResult:
    """One tool on one case.  Times in seconds (wall; *_cpu_s: CPU of every thread),
    memory in MB; NaN when skipped.

    peak_memory_mb  peak resident size during the pipeline minus the size before it
    skipped         why the tool did not run, "" when it did
    """

    tool: str
    cameras: int
    positions: int
    observations: int
    solve_s: float
    pipeline_s: float
    solve_cpu_s: float
    pipeline_cpu_s: float
    peak_memory_mb: float
    rms_px: float
    intrinsics_px: float
    rotation_mrad: float
    translation_mm: float
    held_out_mm: float
    skipped: str = ""


def _rss_mb(field: str) -> float:
    """This process's VmRSS / VmHWM from /proc/self/status, MB (NaN if unavailable)."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith(field + ":"):
                    return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def _reset_peak_memory() -> bool:
    """Resets VmHWM to the current RSS (Linux >= 4.0); False where not allowed."""
    try:
        with open("/proc/self/clear_refs", "w") as clear_refs:
            clear_refs.write("5")
        return True
    except OSError:
        return False


def run_case(tool: str, *, cameras: int, positions: int, seed: int = 1,
             repeats: int = 3) -> CaseResult:
    """`tool` on the case's scene, in this process: timed (minimum over up to `repeats`
    runs within RUN_BUDGET_S), peak memory of the first run, accuracy vs truth."""
    if tool not in SOLVERS:
        raise InputError(f"must be one of {', '.join(SOLVERS)}, got {tool!r}", source="tool")
    if repeats < 1:
        raise InputError(f"must be >= 1, got {repeats}", source="repeats")
    scene = make_scene(cameras=cameras, positions=positions, seed=seed)
    before_mb = _rss_mb("VmRSS")
    peak_known = _reset_peak_memory()
    solution = SOLVERS[tool](scene)
    peak_mb = _rss_mb("VmHWM") - before_mb if peak_known else float("nan")
    solve, pipeline, spent_s = [solution.solve], [solution.pipeline], solution.pipeline.wall
    for _ in range(repeats - 1):
        if spent_s > RUN_BUDGET_S:
            break
        again = SOLVERS[tool](scene)
        solve.append(again.solve)
        pipeline.append(again.pipeline)
        spent_s += again.pipeline.wall
    errors = accuracy(scene, solution)
    observations = int(np.isfinite(scene.pixels[:, scene.calibration, :, 0]).sum())
    return CaseResult(tool, cameras, positions, observations, min(t.wall for t in solve),
                      min(t.wall for t in pipeline), min(t.cpu for t in solve),
                      min(t.cpu for t in pipeline), peak_mb, solution.rms_px,
                      **dataclasses.asdict(errors))


def skipped_case(tool: str, *, cameras: int, positions: int, reason: str) -> CaseResult:
    """A CaseResult for a tool that was not run."""
    nan = float("nan")
    return CaseResult(tool, cameras, positions, 0, nan, nan, nan, nan, nan, nan, nan, nan,
                      nan, nan, skipped=reason)


def run_case_isolated(tool: str, *, cameras: int, positions: int, seed: int = 1,
                      repeats: int = 3) -> CaseResult:
    """run_case in a fresh interpreter (its memory alone); a failure becomes `skipped`."""
    command = [sys.executable, "-m", "bench.rig", "--worker", tool,
               "--cameras", str(cameras), "--positions", str(positions), "--seed", str(seed),
               "--repeats", str(repeats)]
    # From the repository root, where `bench` is importable whatever this process's cwd.
    done = subprocess.run(command, capture_output=True, text=True, check=False, cwd=REPO)
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["no output"])[-1]
        return skipped_case(tool, cameras=cameras, positions=positions,
                            reason=f"failed: {last[:120]}")
    return CaseResult(**json.loads(done.stdout.strip().splitlines()[-1]))


# ----------------------------------------------------------------- reports --

def growth_exponent(sizes: Sequence[float], seconds: Sequence[float]) -> float:
    """Least-squares slope of log(seconds) against log(sizes) (NaN with < 2 finite points):
    time ~ size ** slope."""
    x, y = np.asarray(sizes, float), np.asarray(seconds, float)
    keep = np.isfinite(x) & np.isfinite(y) & (x > 0) & (y > 0)
    if np.unique(x[keep]).size < 2:
        return float("nan")
    return float(np.polyfit(np.log(x[keep]), np.log(y[keep]), 1)[0])


def joint_growth_exponents(cameras: Sequence[float], positions: Sequence[float],
                           seconds: Sequence[float]) -> tuple[float, float]:
    """(a, b) of time ~ M^a C^b fitted by least squares in log space over every case
    (NaN when the cases do not vary both M and C)."""
    C, M, y = (np.asarray(v, float) for v in (cameras, positions, seconds))
    keep = np.isfinite(y) & (y > 0)
    if np.unique(M[keep]).size < 2 or np.unique(C[keep]).size < 2:
        return float("nan"), float("nan")
    design = np.stack([np.log(M[keep]), np.log(C[keep]), np.ones(keep.sum())], -1)
    (a, b, _), *_ = np.linalg.lstsq(design, np.log(y[keep]), rcond=None)
    return float(a), float(b)


def joint_growth_table(results: Sequence[CaseResult]) -> str:
    """Markdown: each tool's time ~ M^a C^b over all its cases."""
    rows = ["| tool | measure | a (M) | b (C) |", "|---|---|---|---|"]
    for tool in SOLVERS:
        mine = [r for r in results if r.tool == tool and not r.skipped]
        for name in ("solve_s", "pipeline_s", "solve_cpu_s", "pipeline_cpu_s"):
            a, b = joint_growth_exponents([r.cameras for r in mine], [r.positions for r in mine],
                                          [getattr(r, name) for r in mine])
            if np.isfinite(a):
                rows.append(f"| {tool} | {name} | {a:.2f} | {b:.2f} |")
    return "\n".join(rows)


def _number(value: float, digits: int) -> str:
    return "—" if not np.isfinite(value) else f"{value:.{digits}f}"


def _ratio(peer: float, ours: float) -> str:
    return "—" if not (np.isfinite(peer) and np.isfinite(ours) and ours > 0) else \
        f"{peer / ours:.2f}"


def timing_table(results: Sequence[CaseResult]) -> str:
    """Markdown: solve and pipeline times, ratios peer / rigcal, peak memory."""
    rows = ["| C | M | obs | tool | solve s | pipeline s | solve ratio | pipeline ratio | "
            "solve CPU s | pipeline CPU s | CPU solve ratio | CPU pipeline ratio | peak MB | "
            "note |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for case in _cases(results):
        ours = next(r for r in case if r.tool == "rigcal")
        for r in case:
            rows.append(f"| {r.cameras} | {r.positions} | "
                        f"{max(x.observations for x in case)} | {r.tool} | "
                        f"{_number(r.solve_s, 3)} | {_number(r.pipeline_s, 3)} | "
                        f"{_ratio(r.solve_s, ours.solve_s)} | "
                        f"{_ratio(r.pipeline_s, ours.pipeline_s)} | "
                        f"{_number(r.solve_cpu_s, 3)} | {_number(r.pipeline_cpu_s, 3)} | "
                        f"{_ratio(r.solve_cpu_s, ours.solve_cpu_s)} | "
                        f"{_ratio(r.pipeline_cpu_s, ours.pipeline_cpu_s)} | "
                        f"{_number(r.peak_memory_mb, 0)} | {r.skipped} |")
    return "\n".join(rows)


def accuracy_table(results: Sequence[CaseResult]) -> str:
    """Markdown: RMS, intrinsics, extrinsics and held-out errors; held-out ratio to rigcal."""
    rows = ["| C | M | tool | RMS px/point | intrinsics worst px | rotation mrad | "
            "translation mm | held-out δ mm | δ / rigcal δ |",
            "|---|---|---|---|---|---|---|---|---|"]
    for case in _cases(results):
        ours = next(r for r in case if r.tool == "rigcal")
        for r in case:
            rows.append(f"| {r.cameras} | {r.positions} | {r.tool} | {_number(r.rms_px, 3)} | "
                        f"{_number(r.intrinsics_px, 3)} | {_number(r.rotation_mrad, 3)} | "
                        f"{_number(r.translation_mm, 3)} | {_number(r.held_out_mm, 4)} | "
                        f"{_ratio(r.held_out_mm, ours.held_out_mm)} |")
    return "\n".join(rows)


def growth_table(results: Sequence[CaseResult]) -> str:
    """Markdown: rigcal's time ~ M^a at each C, and ~ C^b at each M."""
    ours = [r for r in results if r.tool == "rigcal"]
    rows = ["| fixed | varied | sizes | solve exponent | pipeline exponent | "
            "solve CPU exponent | pipeline CPU exponent |", "|---|---|---|---|---|---|---|"]
    for fixed, varied, key in (("C", "M", lambda r: (r.cameras, r.positions)),
                               ("M", "C", lambda r: (r.positions, r.cameras))):
        for value in sorted({key(r)[0] for r in ours}):
            group = sorted((r for r in ours if key(r)[0] == value), key=lambda r: key(r)[1])
            if len(group) < 2:
                continue
            sizes = [key(r)[1] for r in group]
            exponents = [growth_exponent(sizes, [getattr(r, name) for r in group])
                         for name in ("solve_s", "pipeline_s", "solve_cpu_s", "pipeline_cpu_s")]
            rows.append(f"| {fixed}={value} | {varied} | {', '.join(map(str, sizes))} | "
                        + " | ".join(_number(e, 2) for e in exponents) + " |")
    return "\n".join(rows)


def _cases(results: Sequence[CaseResult]) -> list[list[CaseResult]]:
    """Results grouped by (C, M), in first-seen order."""
    groups: dict[tuple[int, int], list[CaseResult]] = {}
    for r in results:
        groups.setdefault((r.cameras, r.positions), []).append(r)
    return list(groups.values())


def run_cases(cases: Sequence[tuple[int, int]], *, opencv_max_positions: int, seed: int = 1,
              repeats: int = 3, isolate: bool = True,
              progress: Callable[[str], None] | None = None) -> list[CaseResult]:
    """Every tool on every (C, M) case; OpenCV skipped above opencv_max_positions."""
    run = run_case_isolated if isolate else run_case
    results = []
    for cameras, positions in cases:
        for tool in SOLVERS:
            if tool == "opencv" and positions > opencv_max_positions:
                result = skipped_case(tool, cameras=cameras, positions=positions,
                                      reason=f"skipped: M > {opencv_max_positions}")
            else:
                result = run(tool, cameras=cameras, positions=positions, seed=seed,
                             repeats=repeats)
            if progress:
                progress(f"C={cameras} M={positions} {tool}: pipeline "
                         f"{_number(result.pipeline_s, 3)} s {result.skipped}")
            results.append(result)
    return results


def report(results: Sequence[CaseResult]) -> str:
    """The markdown tables of a run."""
    return ("### Rig calibration: rigcal INITIAL+SLM vs mrcal vs OpenCV\n\n"
            f"Synthetic, {IMAGE_SIZE[0]}x{IMAGE_SIZE[1]}, {MODEL}, {ROWS}x{COLS} planar "
            f"target, noise {NOISE_PX} px, held-out positions = max(3, M/4); ratios = "
            "peer / rigcal (> 1: rigcal faster or, for δ, more accurate).\n\n"
            + timing_table(results) + "\n\n" + accuracy_table(results) + "\n\n"
            "rigcal's time growth (time ~ size^exponent, least squares in log-log):\n\n"
            + growth_table(results) + "\n\n"
            "Joint fit over all cases (time ~ M^a C^b, least squares in log-log):\n\n"
            + joint_growth_table(results) + "\n")


def bench_rig(*, quick: bool = False, scaling: bool = False,
              opencv_max_positions: int = DEFAULT_OPENCV_MAX_POSITIONS, seed: int = 1,
              repeats: int = 3) -> str:
    """The issue-6 comparison as markdown tables (see the module docstring).

    quick     only QUICK_CASES; scaling: add SCALING_CASE (C=8, M=1000, minutes)
    """
    cases = list(QUICK_CASES if quick else FULL_CASES) + ([SCALING_CASE] if scaling else [])
    results = run_cases(cases, opencv_max_positions=opencv_max_positions, seed=seed,
                        repeats=repeats, progress=lambda m: print(m, file=sys.stderr, flush=True))
    return report(results)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.rig",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="only C, M in "
                        f"{', '.join(f'{c}x{m}' for c, m in QUICK_CASES)}")
    parser.add_argument("--scaling", action="store_true",
                        help=f"add C={SCALING_CASE[0]}, M={SCALING_CASE[1]}")
    parser.add_argument("--opencv-max-positions", type=int, default=DEFAULT_OPENCV_MAX_POSITIONS,
                        help="skip OpenCV for larger M (default %(default)s)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--consistency", type=int, metavar="SEEDS",
                        help="instead: SLM's covariance vs its errors over SEEDS noise draws "
                        "of one rig (--cameras, --positions; default 2 x 10)")
    parser.add_argument("--worker", choices=sorted(SOLVERS), help=argparse.SUPPRESS)
    parser.add_argument("--cameras", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--positions", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.consistency:
        cameras, positions = args.cameras or 2, args.positions or 10
        print(consistency_report(covariance_consistency(
            cameras=cameras, positions=positions, seeds=args.consistency,
            truth_seed=args.seed), cameras=cameras, positions=positions), end="")
        return 0
    if args.worker:  # one (tool, case), its CaseResult as JSON on the last line
        result = run_case(args.worker, cameras=args.cameras, positions=args.positions,
                          seed=args.seed, repeats=args.repeats)
        print(json.dumps(dataclasses.asdict(result)))
        return 0
    print(bench_rig(quick=args.quick, scaling=args.scaling,
                    opencv_max_positions=args.opencv_max_positions, seed=args.seed,
                    repeats=args.repeats))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
