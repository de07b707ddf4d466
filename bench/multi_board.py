"""Benchmark: a rig without overlapping views calibrated through a target of several boards
(rig.multi_board), against the truth; the same rig without its middle board refused.

    .venv/bin/python -m bench.multi_board                       # the table (a few seconds)
    .venv/bin/python -m bench.multi_board --write-detections DIR # one scene as files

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
from rigcal.rig.synthetic_boards import BoardRing, board_ring
from rigcal.targets.detections import (DetectorInfo, Detections, PointSet, target_info,
                                       write_detections)
from rigcal.targets.specs.loader import format_spec, spec_from_fields

SIGMA_PX = 0.3
SEEDS = range(5)
DICTIONARIES = ("DICT_4X4_100", "DICT_5X5_100", "DICT_6X6_100")
BOARD_NAMES = ("left", "middle", "right")


def multi_spec():
    """The scene's target: three ChArUco boards told apart by their dictionaries."""
    board = {"kind": "charuco", "squares_x": 10, "squares_y": 7, "square_size": 0.05,
             "marker_size": 0.035}
    return spec_from_fields({"kind": "multi", "name": "three_charuco", "boards": [
        {"name": name, "spec": {**board, "dictionary": d}}
        for name, d in zip(BOARD_NAMES, DICTIONARIES)]})


def scene(seed: int) -> BoardRing:
    return board_ring(multi_spec().boards[0].spec, num_positions=40, seed=seed)


def _pose_errors(R, t, R_true, t_true, std) -> tuple[float, float, float]:
    """(rotation error deg, translation error mm, max |tangent error| / std)."""
    error = np.concatenate([poses.rotvec_from_matrix(R @ R_true.T), t - t_true])
    return (math.degrees(np.linalg.norm(error[:3])), 1e3 * np.linalg.norm(error[3:]),
            float(np.max(np.abs(error) / std)))


def run_seed(seed: int) -> dict:
    truth = scene(seed)
    views = truth.board_views() > 0
    assert views.sum(axis=0).max() == 1, "two cameras share a view of one board"
    data = truth.observations(sigma_px=SIGMA_PX, seed=1000 + seed)
    result = calibrate_multi_board(data, truth.point_board, BOARD_NAMES)
    cal = result.calibration
    K, F = cal.num_observations, cal.bundle.num_free_parameters
    cams = [_pose_errors(*camera.cam_from_rig, truth.cam_from_rig.R[c], truth.cam_from_rig.t[c],
                         cal.cam_from_rig_std[c]) for c, camera in enumerate(cal.rig.cameras)
            if c > 0]
    boards = [_pose_errors(result.object_from_board.R[b], result.object_from_board.t[b],
                           truth.object_from_board.R[b], truth.object_from_board.t[b],
                           result.object_from_board_std[b]) for b in (1, 2)]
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


def write_scene(folder: Path, seed: int = 0) -> None:
    """The scene of `seed` as files: folder/three_charuco.yaml and one rigcal-detections
    file per seen view in folder/cam<c>/ (ids of the multi spec; no image behind them)."""
    spec = multi_spec()
    truth = scene(seed)
    data = truth.observations(sigma_px=SIGMA_PX, seed=1000 + seed)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "three_charuco.yaml").write_text(format_spec(spec))
    ids = spec.point_ids()
    for c in range(data.num_cameras):
        (folder / f"cam{c}").mkdir(exist_ok=True)
        for j in range(data.num_positions):
            seen = data.seen[c, j]
            if not seen.any():
                continue
            image = f"cam{c}/{data.position_names[j]}.png"
            write_detections(folder / f"cam{c}" / f"{data.position_names[j]}.json", Detections(
                image, "0" * 64, truth.image_size, target_info(spec),
                DetectorInfo("synthetic", "1", {"sigma_px": SIGMA_PX}),
                PointSet(ids[seen], data.pixels[c, j, seen])))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write-detections", metavar="DIR", type=Path,
                        help="write one scene (seed 0) as a target spec and detection files")
    args = parser.parse_args(argv)
    if args.write_detections:
        write_scene(args.write_detections)
        print(f"wrote {args.write_detections}/three_charuco.yaml and cam0..cam3/")
        return
    print(bench_multi_board())


if __name__ == "__main__":
    main()
