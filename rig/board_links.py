"""Initial poses for a target of several boards: cameras, positions and boards linked
through the co-visibility graph (the initialisation of rig.multi_board).

Unknowns: cam_from_rig[c] (rig = camera `reference`), rig_from_object[j] (the motion),
object_from_board[b] (object = board 0).  Every per-view calibration gives one product
    cam_from_board[c, j, b] = cam_from_rig[c] rig_from_object[j] object_from_board[b].
Starting from the reference camera and board 0, the poses are chained until nothing more
can be linked (MC-Calib's initialisation, as a fixed point):
  - a position is linked when a linked camera sees a linked board there;
  - a board when a linked camera sees it at a linked position, or one view sees it with a
    linked board (board_from_board = board_from_cam cam_from_board: the view that sees
    two boards at once);
  - a camera when it sees a linked board at a linked position.
Each pose is the mean of every chain that reaches it in the sweep that links it (Pennec
mean rotation, eq. 9 of Personnaz & Sturm; mean translation), over the chains that agree
(rig.calibrate's median rule: a partial view of a few points can have a wild pose).
Cameras or boards that nothing links are refused by name: their poses are undetermined
(a board no usable view sees is only left out).
"""
from __future__ import annotations

import dataclasses
from typing import Mapping, Sequence

import numpy as np

from rigcal.calib import poses
from rigcal.errors import InputError, listed
from rigcal.rig.calibrate import _agreeing
from rigcal.rig.mean_rotation import mean_rotation

#: (camera, position, board) -> cam_from_board of that view.
ViewPoses = Mapping[tuple[int, int, int], poses.Pose]


@dataclasses.dataclass(frozen=True)
class LinkedPoses:
    """cam_from_rig (C,), rig_from_object (M,) and object_from_board (B,) as Pose lists;
    None for a position no linked view sees and a board no usable view sees."""

    cam_from_rig: list[poses.Pose]
    rig_from_object: list[poses.Pose | None]
    object_from_board: list[poses.Pose | None]


def _mean(candidates: list[poses.Pose]) -> poses.Pose:
    """The mean of the poses that agree (rig.calibrate._agreeing): Pennec's mean rotation
    and the mean translation."""
    R = np.array([p.R for p in candidates])
    t = np.array([p.t for p in candidates])
    keep = _agreeing(R, t)
    return poses.Pose(mean_rotation(R[keep]).R, np.mean(t[keep], axis=0))


def _inv(p: poses.Pose) -> poses.Pose:
    return poses.invert(*p)


def _mul(*chain: poses.Pose) -> poses.Pose:
    out = chain[0]
    for p in chain[1:]:
        out = poses.compose(*out, *p)
    return out


def link_poses(views: ViewPoses, *, num_cameras: int, num_positions: int, num_boards: int,
               camera_names: Sequence[str], board_names: Sequence[str],
               reference: int = 0) -> LinkedPoses:
    """The initial poses (module docstring); InputError naming the cameras and boards that
    cannot be linked to the reference camera and board 0."""
    identity = poses.Pose(np.eye(3), np.zeros(3))
    cams: dict[int, poses.Pose] = {reference: identity}
    boards: dict[int, poses.Pose] = {0: identity}
    positions: dict[int, poses.Pose] = {}
    by_view: dict[tuple[int, int], list[int]] = {}
    for c, j, b in views:
        by_view.setdefault((c, j), []).append(b)
    while True:
        found = _link_positions(views, cams, boards, positions)
        found += _link_boards(views, by_view, cams, boards, positions)
        found += _link_cameras(views, cams, boards, positions)
        if not found:
            break
    _refuse_unlinked(cams, boards, {c for c, _, _ in views}, {b for _, _, b in views},
                     camera_names, board_names, reference)
    return LinkedPoses([cams[c] for c in range(num_cameras)],
                       [positions.get(j) for j in range(num_positions)],
                       [boards.get(b) for b in range(num_boards)])


def _link_positions(views, cams, boards, positions) -> int:
    candidates: dict[int, list[poses.Pose]] = {}
    for (c, j, b), cam_from_board in views.items():
        if j not in positions and c in cams and b in boards:
            candidates.setdefault(j, []).append(
                _mul(_inv(cams[c]), cam_from_board, _inv(boards[b])))
    positions.update({j: _mean(found) for j, found in candidates.items()})
    return len(candidates)


def _link_boards(views, by_view, cams, boards, positions) -> int:
    candidates: dict[int, list[poses.Pose]] = {}
    for (c, j, b), cam_from_board in views.items():
        if b in boards:
            continue
        if c in cams and j in positions:
            candidates.setdefault(b, []).append(
                _mul(_inv(positions[j]), _inv(cams[c]), cam_from_board))
        for a in by_view[(c, j)]:    # a view that sees a linked board too
            if a in boards and a != b:
                candidates.setdefault(b, []).append(
                    _mul(boards[a], _inv(views[(c, j, a)]), cam_from_board))
    boards.update({b: _mean(found) for b, found in candidates.items()})
    return len(candidates)


def _link_cameras(views, cams, boards, positions) -> int:
    candidates: dict[int, list[poses.Pose]] = {}
    for (c, j, b), cam_from_board in views.items():
        if c not in cams and j in positions and b in boards:
            candidates.setdefault(c, []).append(
                _mul(cam_from_board, _inv(boards[b]), _inv(positions[j])))
    cams.update({c: _mean(found) for c, found in candidates.items()})
    return len(candidates)


def _refuse_unlinked(cams, boards, seen_cams, seen_boards, camera_names, board_names,
                     reference) -> None:
    """InputError naming the cameras and boards not linked (those never seen apart)."""
    def quoted(names, indices):
        return listed(repr(names[i]) for i in indices)
    lost_cams = [c for c in range(len(camera_names)) if c not in cams]
    lost_boards = [b for b in range(len(board_names)) if b not in boards]
    if not lost_cams and all(b not in seen_boards for b in lost_boards):
        return          # a board seen nowhere is only left out (multi_board warns)
    unlinked, unseen = [], []
    for kind, names, lost, seen in (("camera", camera_names, lost_cams, seen_cams),
                                    ("board", board_names, lost_boards, seen_boards)):
        linkable = [i for i in lost if i in seen]
        never = [i for i in lost if i not in seen]
        if linkable:
            unlinked.append(f"{kind}(s) {quoted(names, linkable)}")
        if never:
            unseen.append(f"{kind}(s) {quoted(names, never)}")
    message = "the co-visibility graph is disconnected: "
    if unlinked:
        message += (f"{' and '.join(unlinked)} cannot be linked to camera "
                    f"{camera_names[reference]!r} and board {board_names[0]!r}")
    if unseen:
        message += ("; " if unlinked else "") + (
            f"{' and '.join(unseen)} are seen in no view that could start a chain (enough "
            f"points spread over a board)")
    raise InputError(
        message + ", so their poses are undetermined.  Boards are linked by a view that sees "
        "two of them at once, cameras by a position at which each sees a linked board; add "
        "such views (or a board that bridges the others)", source="observations")
