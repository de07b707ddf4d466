"""Benchmark: a rig without overlapping views calibrated through a target of several boards
(rig.multi_board), against the truth; the same rig without its middle board refused.

    .venv/bin/python -m bench.multi_board                       # the table (a few seconds)
    .venv/bin/python -m bench.multi_board --write-detections DIR # one scene as files
    .venv/bin/python -m bench.multi_board --render               # rendered and detected

Scene (rig.synthetic_boards.board_ring): 4 pinhole cameras (640 x 480, 50 degree field of
view) at the rig's centre, pointing outward 90 degrees apart; 3 ChArUco boards (10 x 7
squares of 50 mm, one ArUco dictionary each: DICT_4X4/5X5/6X6_100) on an arc 1.5 m away,
50 degrees apart and pitched +-20 degrees; 40 positions of the rig turning and swaying in
the middle.  No two cameras see one board at one position (checked); a camera between two
boards sees both, which links the boards.  Noise: SIGMA_PX per coordinate, 5 seeds of truth
and noise each.  Columns:
  RMS / floor       the solve's RMS per point over the noise floor sigma sqrt(2 (1 - F / 2K))
                    (K inliers, F free parameters): 1 = as good as the noise allows
  cam rot, cam t    the worst camera's rotation (deg) and translation (mm) error vs truth
  board rot, t      the same for the boards' poses in the object (board 0's) frame
  max |err| / std   the largest error of any pose coordinate over its reported std
The refusal row: the same scene with the middle board's points removed.

--render: seed 0's views rendered (targets.render: blur 0.7 px, read noise 1 % of full
scale), every board found by the multi-board detector (targets.multi_detect: rigcal's
ChArUco detector per board), then calibrated with the defaults (opencv5): detection RMS and
wrong ids (> 3 px from their id's exact image) against the exact pixels, and the same pose
errors as above.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path

import numpy as np

from rigcal.calib import poses
from rigcal.errors import InputError
from rigcal.rig.multi_board import calibrate_multi_board
from rigcal.calib import project, unproject
from rigcal.rig.synthetic_boards import (BOARD_NAMES, SIGMA_PX, BoardRing, ring_scene,
                                         three_charuco, write_ring_detections)
from rigcal.targets.multi_detect import detect_multi_board
from rigcal.targets.render import RenderOptions, render
from rigcal.targets.specs.base import Surface

SEEDS = range(5)


def scene(seed: int) -> BoardRing:
    return ring_scene(seed)


def _pose_errors(R, t, R_true, t_true, std) -> tuple[float, float, float]:
    """(rotation error deg, translation error mm, max |tangent error| / std)."""
    error = np.concatenate([poses.rotvec_from_matrix(R @ R_true.T), t - t_true])
    return (math.degrees(np.linalg.norm(error[:3])), 1e3 * np.linalg.norm(error[3:]),
            float(np.max(np.abs(error) / std)))


def _solution_errors(result, truth) -> tuple[list, list]:
    """_pose_errors of cameras 1.. and of boards 1, 2 against the truth."""
    cal = result.calibration
    cams = [_pose_errors(*camera.cam_from_rig, truth.cam_from_rig.R[c], truth.cam_from_rig.t[c],
                         cal.cam_from_rig_std[c]) for c, camera in enumerate(cal.rig.cameras)
            if c > 0]
    boards = [_pose_errors(result.object_from_board.R[b], result.object_from_board.t[b],
                           truth.object_from_board.R[b], truth.object_from_board.t[b],
                           result.object_from_board_std[b]) for b in (1, 2)]
    return cams, boards


def run_seed(seed: int) -> dict:
    truth = scene(seed)
    views = truth.board_views() > 0
    assert views.sum(axis=0).max() == 1, "two cameras share a view of one board"
    data = truth.observations(sigma_px=SIGMA_PX, seed=1000 + seed)   # as ring_observations
    result = calibrate_multi_board(data, truth.point_board, BOARD_NAMES)
    cal = result.calibration
    K, F = cal.num_observations, cal.bundle.num_free_parameters
    cams, boards = _solution_errors(result, truth)
    return {"seed": seed, "two_boards": int((views.sum(axis=2) >= 2).sum()),
            "rms_ratio": cal.rms_px / (SIGMA_PX * math.sqrt(2 * (1 - F / (2 * K)))),
            "cam_rot": max(e[0] for e in cams), "cam_t": max(e[1] for e in cams),
            "board_rot": max(e[0] for e in boards), "board_t": max(e[1] for e in boards),
            "normalized": max(e[2] for e in cams + boards)}


def refusal(seed: int = 0) -> str:
    """The message for the scene without its middle board."""
    truth = scene(seed)
    data = truth.observations(sigma_px=SIGMA_PX, seed=1000 + seed)
    pixels = data.pixels.copy()
    pixels[:, :, truth.point_board == 1] = np.nan
    try:
        calibrate_multi_board(dataclasses.replace(data, pixels=pixels), truth.point_board,
                              BOARD_NAMES)
    except InputError as exc:
        return str(exc)
    raise AssertionError("the rig without its middle board was calibrated")


def bench_multi_board() -> str:
    rows = [run_seed(seed) for seed in SEEDS]
    lines = ["### Several boards: 4 outward cameras without overlap, 3-board object",
             "", f"sigma {SIGMA_PX} px per coordinate, 40 positions; errors vs truth", "",
             "| seed | views seeing 2 boards | RMS / floor | cam rot (deg) | cam t (mm) | "
             "board rot (deg) | board t (mm) | max abs(err) / std |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['seed']} | {r['two_boards']} | {r['rms_ratio']:.3f} | "
                     f"{r['cam_rot']:.3f} | {r['cam_t']:.2f} | {r['board_rot']:.3f} | "
                     f"{r['board_t']:.2f} | {r['normalized']:.2f} |")
    lines += ["", f"Without the middle board: `{refusal()}`"]
    return "\n".join(lines)


def object_surfaces(spec, object_from_board: poses.Pose) -> list[Surface]:
    """Every board's printed surfaces moved into the object frame."""
    moved = []
    for board, R, t in zip(spec.boards, *object_from_board):
        for s in board.spec.surfaces():
            moved.append(dataclasses.replace(
                s, origin=R @ s.origin + t, axis_u=R @ s.axis_u, axis_v=R @ s.axis_v,
                front_normal=R @ s.front_normal))
    return moved


def exact_pixels(truth: BoardRing) -> np.ndarray:
    """(C, M, P, 2) the exact image of every point in every view, visible or not."""
    C, M = truth.pixels.shape[:2]
    out = np.empty(truth.pixels.shape)
    board = truth.point_board
    for c in range(C):
        for j in range(M):
            R, t = poses.compose(
                truth.cam_from_rig.R[c], truth.cam_from_rig.t[c],
                *poses.compose(truth.rig_from_object.R[j], truth.rig_from_object.t[j],
                               truth.object_from_board.R[board], truth.object_from_board.t[board]))
            out[c, j] = project(poses.transform(R, t, truth.board_points), truth.model,
                                truth.params)
    return out


def render_check(seed: int = 0) -> str:
    """The --render table (module docstring)."""
    spec, truth = three_charuco(), scene(seed)
    surfaces = object_surfaces(spec, truth.object_from_board)
    options = RenderOptions(blur_sigma_px=0.7, read_noise=0.01)
    rng = np.random.default_rng(2000 + seed)
    C, M = truth.pixels.shape[:2]
    detected = np.full(truth.pixels.shape, np.nan)
    column = {int(i): k for k, i in enumerate(spec.point_ids())}
    cam = lambda x: unproject(x, truth.model, truth.params)
    for c in range(C):
        for j in np.flatnonzero(np.isfinite(truth.pixels[c, :, :, 0]).any(axis=1)):
            pose = poses.compose(truth.cam_from_rig.R[c], truth.cam_from_rig.t[c],
                                 truth.rig_from_object.R[j], truth.rig_from_object.t[j])
            # a printed board is opaque: its back shows no pattern (the renderer draws both)
            centre = -pose.R.T @ pose.t               # the camera centre, object frame
            facing = [s for s in surfaces if s.front_normal @ (centre - s.origin) > 0]
            image = render(facing, pose, unproject=cam, image_size=truth.image_size,
                           options=options,
                           project=lambda x: project(x, truth.model, truth.params),
                           noise_rng=rng).image
            points = detect_multi_board(image, spec)
            for i, pixel in zip(points.ids, points.pixels):
                detected[c, j, column[int(i)]] = pixel
    exact = np.isfinite(truth.pixels[..., 0])       # the scene's visible corners
    found = np.isfinite(detected[..., 0])
    error = np.linalg.norm(detected - exact_pixels(truth), axis=-1)[found]
    wrong = int(np.sum(~(error <= 3.0)))
    data = dataclasses.replace(truth.observations(sigma_px=0.0, seed=0), pixels=detected,
                               models=("opencv5",) * C)
    result = calibrate_multi_board(data, truth.point_board, BOARD_NAMES)
    cal = result.calibration
    cams, boards = _solution_errors(result, truth)
    good = error[error <= 3.0]
    return "\n".join([
        "### Several boards, rendered: detection and calibration (seed 0)", "",
        "| corners in view | detected | wrong (> 3 px) | detection RMS (px) | SLM RMS (px) | "
        "cam rot (deg) | cam t (mm) | board rot (deg) | board t (mm) |",
        "|---|---|---|---|---|---|---|---|---|",
        f"| {int(exact.sum())} | {int(found.sum())} | {wrong} | "
        f"{np.sqrt(np.mean(good ** 2)):.3f} | {cal.rms_px:.3f} | "
        f"{max(e[0] for e in cams):.3f} | {max(e[1] for e in cams):.2f} | "
        f"{max(e[0] for e in boards):.3f} | {max(e[1] for e in boards):.2f} |"])


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write-detections", metavar="DIR", type=Path,
                        help="write one scene (seed 0) as a target spec and detection files")
    parser.add_argument("--render", action="store_true",
                        help="render seed 0's views, detect the boards, calibrate")
    args = parser.parse_args(argv)
    if args.render:
        print(render_check())
        return
    if args.write_detections:
        write_ring_detections(args.write_detections)
        print(f"wrote {args.write_detections}/three_charuco.yaml and cam0..cam3/")
        return
    print(bench_multi_board())


if __name__ == "__main__":
    main()
