"""Detection of a target of several boards (targets.specs.multi): every board's own
detector on the image, its ids moved into the board's range (Board.first_id), the points
of all boards in one PointSet.  Boards that a detector could not tell apart (the same
kind and fields: a ChArUco of the same dictionary, an ECoCheck of the same marker id) are
refused before any image is read.  Two boards that claim the same corners of an image
(a marker of one dictionary misread as another's, seen on renders: DICT_5X5_100 read on a
DICT_4X4_100 board) cannot both be right: the board with fewer points found loses its points
in that image (said in `problem`).
"""
from __future__ import annotations

import numpy as np

from rigcal.errors import InputError
from rigcal.targets.detections import PointSet, detector_for

DETECTOR_VERSION = "2"
#: Points of two boards closer than this (px) are the same image corner claimed twice.
SAME_CORNER_PX = 2.0


def _check_distinct(spec) -> None:
    seen: dict[str, str] = {}
    for board in spec.boards:
        fields = {k: v for k, v in board.spec.fields().items() if k not in ("name", "margin")}
        key = repr(sorted(fields.items()))
        if key in seen:
            raise InputError(f"boards {seen[key]!r} and {board.name!r} are the same board (kind "
                             f"{board.spec.kind}, same codes): a detector cannot tell them "
                             f"apart; give each its own codes (ECoCheck marker_id, another "
                             f"ArUco dictionary or tag family)", source="--target",
                             field="boards")
        seen[key] = board.name


def detect_multi_board(image: np.ndarray, spec) -> PointSet:
    """The points of every board of `spec` (MultiBoardSpec) found in `image` (H, W[, 3]),
    ids in the multi target's numbering; problem: the boards dropped for claiming another's
    corners, and why each board was refused when none was found."""
    _check_distinct(spec)
    ids, pixels, problems, oriented = [], [], [], True
    for board in spec.boards:
        found = detector_for(board.spec).detect(image, board.spec)
        oriented = oriented and (found.orientation_known or len(found) == 0)
        if found.problem:
            problems.append(f"{board.name}: {found.problem}")
        ids.append(np.asarray(found.ids, int) + board.first_id)
        pixels.append(np.asarray(found.pixels, float).reshape(-1, 2))
    dropped: list[str] = []
    _drop_claims_on_other_boards(spec, ids, pixels, dropped)
    ids = np.concatenate(ids)
    # a board out of view is no problem of the view: the reasons are told only when no
    # board was found
    return PointSet(ids, np.concatenate(pixels),
                    problem="; ".join(dropped + ([] if len(ids) else problems)),
                    orientation_known=oriented)


def _drop_claims_on_other_boards(spec, ids: list, pixels: list, problems: list) -> None:
    """Empties (in place) the detections of every board that claims corners another board
    with more points claims too (SAME_CORNER_PX)."""
    order = sorted(range(len(ids)), key=lambda b: -len(ids[b]))
    for rank, b in enumerate(order):
        for a in order[:rank]:
            if not len(ids[a]) or not len(ids[b]):
                continue
            distance = np.linalg.norm(pixels[b][:, None] - pixels[a][None], axis=-1)
            shared = int(np.sum(distance.min(axis=1) < SAME_CORNER_PX))
            if shared:
                problems.append(f"{spec.boards[b].name}: {shared} of its {len(ids[b])} points "
                                f"are corners of board {spec.boards[a].name!r} (its markers "
                                f"misread): dropped")
                ids[b] = ids[b][:0]
                pixels[b] = pixels[b][:0]


def multi_board_options(spec) -> dict:
    """Every board's detector name and options (recorded; part of the cache key)."""
    return {"boards": [{"name": board.name, "detector": detector_for(board.spec).name,
                        "options": detector_for(board.spec).options(board.spec)}
                       for board in spec.boards]}
