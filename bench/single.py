"""Single-camera benchmark: the same synthetic chessboard views through rigcal
(calib.single, pixel error, Ceres), cv2.calibrateCamera and mrcal.optimize (one camera),
all fitting the OpenCV-5 model (k1 k2 p1 p2 k3, the same parameters in all three).

Per seed: a 640x480 opencv5 camera, a 10x7 board (30 mm), `views` calibration views and
`held_out` further views, Gaussian pixel noise.  Reported, averaged over seeds:
- focal error      max(|fx − fx*|, |fy − fy*|), px
- imager error     RMS over a 16x12 grid of the imager of |project_est(unproject_true(q)) − q|,
                   px (the models compared by projection, not parameters; no frame fit)
- held-out RMS     held-out views: pose by PnP with the estimated camera from the noisy
                   corners, then RMS of the reprojection against the noise-free corners, px
- time             the calibration call alone, min of 3 runs, ms

    .venv/bin/python -m bench single
"""
from __future__ import annotations

import dataclasses

import numpy as np

from bench.timing import best_time
from rigcal.calib import poses
from rigcal.calib.models import project, unproject
from rigcal.calib.pnp import solve_pnp

IMAGE_SIZE = (640, 480)
COLS, ROWS, SPACING_M = 10, 7, 0.03
TRUTH = np.array([520.0, 515.0, 322.0, 236.0, -0.28, 0.09, 0.0008, -0.0006, -0.01])
MODEL = "opencv5"


@dataclasses.dataclass(frozen=True)
class Scene:
    """points (P, 3); pixels (V, P, 2) noisy; held_out (H, P, 2) noisy and held_out_true."""

    points: np.ndarray
    pixels: np.ndarray
    held_out: np.ndarray
    held_out_true: np.ndarray


def board_points() -> np.ndarray:
    """(ROWS*COLS, 3): point (i, j) at (i, j, 0) * SPACING_M, i along the width (mrcal's)."""
    i, j = np.meshgrid(np.arange(COLS), np.arange(ROWS))
    return np.stack([i.ravel() * SPACING_M, j.ravel() * SPACING_M, np.zeros(i.size)], 1)


def _random_view(rng, points) -> np.ndarray | None:
    """Noise-free pixels (P, 2) of the board at a random pose, or None if it leaves the image."""
    R = poses.matrix_from_rotvec(rng.normal(0, 0.35, 3))
    centre = np.array([rng.uniform(-0.08, 0.08), rng.uniform(-0.06, 0.06), rng.uniform(0.35, 0.6)])
    t = centre - R @ points.mean(axis=0)
    pixels = project(points @ R.T + t, MODEL, TRUTH)
    inside = np.all(np.isfinite(pixels)) and np.all((pixels > 5) & (pixels < np.array(IMAGE_SIZE) - 5))
    return pixels if inside else None


def make_scene(*, views: int, held_out: int, noise_px: float, seed: int) -> Scene:
    rng = np.random.default_rng(seed)
    points = board_points()
    clean = []
    while len(clean) < views + held_out:
        pixels = _random_view(rng, points)
        if pixels is not None:
            clean.append(pixels)
    clean = np.array(clean)
    noisy = clean + rng.normal(0, noise_px, clean.shape)
    return Scene(points, noisy[:views], noisy[views:], clean[views:])


def solve_rigcal(scene: Scene) -> np.ndarray:
    from rigcal.calib.single import SingleOptions, calibrate_single
    return calibrate_single(scene.points, scene.pixels, model=MODEL, image_size=IMAGE_SIZE,
                            options=SingleOptions(compute_covariance=False)).params


def solve_opencv(scene: Scene) -> np.ndarray:
    import cv2
    objects = [scene.points.astype(np.float32)] * len(scene.pixels)
    images = [p.astype(np.float32) for p in scene.pixels]
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    _, K, dist, _, _ = cv2.calibrateCamera(objects, images, IMAGE_SIZE, None, None,
                                           criteria=criteria)
    return np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2], dist.ravel()[:5]]


def solve_mrcal(scene: Scene) -> np.ndarray:
    """mrcal 2.2, one camera: seed_stereographic, a stereographic core solve, then the full
    opencv5 solve (no regularization, outlier rejection or board warp: plain least squares,
    as rigcal and OpenCV)."""
    import mrcal
    boards = np.concatenate([scene.pixels.reshape(-1, ROWS, COLS, 2),
                             np.ones((len(scene.pixels), ROWS, COLS, 1))], axis=-1)
    frames_cameras = np.stack([np.arange(len(boards)), np.zeros(len(boards), int)], -1)
    indices = np.c_[frames_cameras, -np.ones(len(boards), int)].astype(np.int32)
    core, _, frames = mrcal.seed_stereographic(
        imagersizes=np.array([IMAGE_SIZE]), focal_estimate=500.0,
        indices_frame_camera=frames_cameras.astype(np.int32), observations=boards,
        object_spacing=SPACING_M)
    frames = np.ascontiguousarray(frames, dtype=np.float64)
    extrinsics = np.zeros((0, 6))

    def solve(intrinsics, lensmodel, *, core_free, distortions):
        mrcal.optimize(intrinsics, extrinsics, frames, None, boards, indices, None, None,
                       lensmodel, imagersizes=np.array([IMAGE_SIZE], np.int32),
                       calibration_object_spacing=SPACING_M,
                       do_optimize_intrinsics_core=core_free,
                       do_optimize_intrinsics_distortions=distortions,
                       do_optimize_calobject_warp=False, do_apply_regularization=False,
                       do_apply_outlier_rejection=False)

    core = np.ascontiguousarray(core, dtype=np.float64)
    solve(core, "LENSMODEL_STEREOGRAPHIC", core_free=False, distortions=False)
    solve(core, "LENSMODEL_STEREOGRAPHIC", core_free=True, distortions=False)
    intrinsics = np.ascontiguousarray(np.c_[core, np.zeros((1, 5))])
    solve(intrinsics, "LENSMODEL_OPENCV5", core_free=True, distortions=True)
    return intrinsics[0]


SOLVERS = {"rigcal": solve_rigcal, "OpenCV": solve_opencv, "mrcal": solve_mrcal}


def imager_error(params: np.ndarray) -> float:
    """RMS px over a 16x12 grid of |project_est(unproject_true(q)) − q|."""
    u, v = np.meshgrid(np.linspace(0, IMAGE_SIZE[0] - 1, 16), np.linspace(0, IMAGE_SIZE[1] - 1, 12))
    grid = np.stack([u.ravel(), v.ravel()], 1)
    back = project(unproject(grid, MODEL, TRUTH), MODEL, params)
    return float(np.sqrt(np.nanmean(np.sum((back - grid) ** 2, axis=1))))


def held_out_rms(scene: Scene, params: np.ndarray) -> float:
    squared = []
    for noisy, clean in zip(scene.held_out, scene.held_out_true):
        pose = solve_pnp(scene.points, noisy, model=MODEL, params=params)
        predicted = project(scene.points @ pose.R_cam_from_target.T + pose.t_cam_from_target,
                            MODEL, params)
        squared.append(np.sum((predicted - clean) ** 2, axis=1))
    return float(np.sqrt(np.mean(squared)))


def bench_single(*, quick: bool = False, seeds: int = 5, views: int = 12, held_out: int = 8,
                 noise_px: float = 0.3) -> str:
    """Markdown table: rigcal vs OpenCV vs mrcal on the same single-camera data."""
    seeds = 2 if quick else seeds
    totals = {name: np.zeros(4) for name in SOLVERS}
    for seed in range(seeds):
        scene = make_scene(views=views, held_out=held_out, noise_px=noise_px, seed=seed)
        for name, solver in SOLVERS.items():
            params = solver(scene)
            focal = float(np.max(np.abs(params[:2] - TRUTH[:2])))
            seconds = best_time(lambda: solver(scene), repeats=3)
            totals[name] += [focal, imager_error(params), held_out_rms(scene, params),
                             1e3 * seconds]
    rows = ["| tool | focal error (px) | imager error (px) | held-out RMS vs truth (px) | "
            "time (ms) |", "|---|---|---|---|---|"]
    for name, total in totals.items():
        focal, imager, held, ms = total / seeds
        rows.append(f"| {name} | {focal:.3f} | {imager:.3f} | {held:.4f} | {ms:.1f} |")
    return (f"### Single camera, opencv5, {views} views + {held_out} held out, 10x7 board, "
            f"{noise_px} px noise, mean over {seeds} seeds\n\n" + "\n".join(rows) + "\n")


if __name__ == "__main__":
    print(bench_single())
