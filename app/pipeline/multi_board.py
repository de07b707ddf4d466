"""The calibration of a rig from a target of several boards (rig.multi_board) for the
front ends: which solve a target spec needs, and the boards' file.

    calibrate_target(data, target, options) -> (RigCalibration, MultiBoardCalibration | None)
    write_boards(boards, folder)            -> folder/boards.json

boards.json (format "rigcal-boards", version 1): the object frame (board 0's) and every
board's object_from_board (R 3x3, t in metres) with its tangent std (rx ry rz in rad,
tx ty tz in m; null where not estimated: board 0, or a board no view saw).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from rigcal.calib import poses
from rigcal.fileio import atomic_write_json
from rigcal.rig.calibrate import RigCalibration, RigOptions, calibrate_rig
from rigcal.rig.multi_board import MultiBoardCalibration, calibrate_multi_board
from rigcal.rig.observations import RigObservations
from rigcal.targets.specs.loader import resolve_spec
from rigcal.targets.specs.multi import MultiBoardSpec

BOARDS_FORMAT, BOARDS_VERSION = "rigcal-boards", 1


def calibrate_target(data: RigObservations, target: str | None, options: RigOptions
                     ) -> tuple[RigCalibration, MultiBoardCalibration | None]:
    """rig.calibrate.calibrate_rig, or for a `target` spec of kind multi the solve with the
    boards' poses (rig.multi_board.calibrate_multi_board)."""
    spec = resolve_spec(target) if target else None
    if not isinstance(spec, MultiBoardSpec):
        return calibrate_rig(data, options), None
    boards = calibrate_multi_board(data, spec.board_of_points(), spec.board_names, options)
    return boards.calibration, boards


def in_object_frame(data: RigObservations, point_board: np.ndarray,
                    boards: MultiBoardCalibration) -> RigObservations:
    """`data` with its target points moved from their boards' frames into the object's
    (a board no view saw keeps NaN-free placeholder coordinates: its own frame's)."""
    R, t = boards.object_from_board
    known = np.all(np.isfinite(t), axis=1)[point_board]
    moved = poses.transform(np.nan_to_num(R[point_board]), np.nan_to_num(t[point_board]),
                            data.target_points)
    return dataclasses.replace(data, target_points=np.where(known[:, None], moved,
                                                            data.target_points))


def boards_document(boards: MultiBoardCalibration) -> dict:
    entries = []
    for name, R, t, std in zip(boards.board_names, *boards.object_from_board,
                               boards.object_from_board_std):
        finite = bool(np.all(np.isfinite(t)))
        entries.append({"name": name, "R": R.tolist() if finite else None,
                        "t": t.tolist() if finite else None,
                        "std": None if np.all(np.isnan(std)) else
                        [None if np.isnan(s) else float(s) for s in std]})
    return {"format": BOARDS_FORMAT, "version": BOARDS_VERSION,
            "object_frame": f"board {boards.board_names[0]!r}",
            "std_units": "rx ry rz (rad), tx ty tz (m)", "object_from_board": entries}


def write_boards(boards: MultiBoardCalibration, folder: Path) -> Path:
    path = Path(folder) / "boards.json"
    atomic_write_json(path, boards_document(boards))
    return path


def print_boards(boards: MultiBoardCalibration, folder: Path) -> Path:
    """write_boards, and one line per board on stdout: its pose and std."""
    for b, (name, R, t, std) in enumerate(zip(boards.board_names, *boards.object_from_board,
                                              boards.object_from_board_std)):
        if b == 0:
            print(f"  board {name}: the object frame")
        elif not np.all(np.isfinite(t)):
            print(f"  board {name}: not seen, pose unknown")
        else:
            angle = np.degrees(poses.rotation_angle(R))
            known = np.all(np.isfinite(std))
            print(f"  board {name}: t = [{t[0]:.4f}, {t[1]:.4f}, {t[2]:.4f}] m"
                  + (f" (std {1e3 * np.linalg.norm(std[3:]):.2g} mm)" if known else "")
                  + f", rotated {angle:.2f} deg"
                  + (f" (std {np.degrees(np.linalg.norm(std[:3])):.2g} deg)" if known
                     else " (std not computed)"))
    return write_boards(boards, folder)
