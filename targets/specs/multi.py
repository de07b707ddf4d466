"""A target made of several boards, kind `multi` (MC-Calib's calibration object): boards
rigidly fixed to each other at relative poses nobody measured; the rig solve estimates
them (rig.multi_board).

    kind: multi
    boards:
      - spec: charuco_7x5            # a built-in spec name, a spec file (relative to
        name: front                  #   this file), or the spec's fields inline
      - spec: {kind: ecocheck, squares_x: 9, squares_y: 7, square_size: 0.03, marker_id: 1}
        first_id: 1000               # optional: where this board's point ids start

Point ids: board k's own ids plus its `first_id` (default: one past the previous board's
largest id), so every board has its own id range and a detection file names points of
every board at once.  points() are each board's points in that board's own frame (metres),
stacked in board order: they are not one rigid layout until the boards' poses are known,
and board_of_points() says which board each point lies on.  The target ("object") frame is
board 0's.  The boards must be told apart by their codes (ECoCheck marker ids, different
ArUco dictionaries or tag families): the detector runs each board's detector on the image.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Callable, ClassVar

import numpy as np

from rigcal.errors import InputError
from rigcal.targets.specs.base import FORMAT_NAME, FORMAT_VERSION, Surface, TargetSpec
from rigcal.targets.specs.fields import REQUIRED, Field, parse_text, shown

#: Most boards one object may hold.
MAX_BOARDS = 64


@dataclasses.dataclass(frozen=True)
class Board:
    """One board of a multi-board target: its name, spec and first point id."""

    name: str
    spec: TargetSpec
    first_id: int

    def point_ids(self) -> np.ndarray:
        """(N,) the board's ids in the multi target's numbering."""
        return np.asarray(self.spec.point_ids(), int) + self.first_id


def _parse_board_list(value, name):
    """The raw `boards` list (each entry resolved by boards_from_document)."""
    if not isinstance(value, list) or not value:
        raise InputError(f"must be a non-empty list of boards, got {shown(value)}", field=name)
    if len(value) > MAX_BOARDS:
        raise InputError(f"at most {MAX_BOARDS} boards, got {len(value)}", field=name)
    return tuple(value)


@dataclasses.dataclass(frozen=True)
class MultiBoardSpec(TargetSpec):
    """Several boards with unknown relative poses (module docstring)."""

    boards: tuple[Board, ...]
    name: str = "multi"

    kind: ClassVar[str] = "multi"
    feature_type: ClassVar[str] = "corner"
    FIELDS: ClassVar[tuple[Field, ...]] = (
        Field("boards", _parse_board_list, REQUIRED),
        Field("name", parse_text, "multi"))

    def __post_init__(self):
        if not all(isinstance(b, Board) for b in self.boards):
            raise InputError("boards must be resolved (targets.specs.loader)", field="boards")
        if len(self.boards) < 2:
            raise InputError("a multi-board target needs at least 2 boards (one board is "
                             "its own spec)", field="boards")
        names = [b.name for b in self.boards]
        if len(set(names)) != len(names):
            raise InputError(f"board names must differ, got {names}", field="boards")
        ranges = [(int(ids.min()), int(ids.max()), b.name)
                  for b in self.boards for ids in [b.point_ids()]]
        for (low, high, name), (low2, high2, name2) in zip(
                sorted(ranges)[:-1], sorted(ranges)[1:]):
            if low2 <= high:
                raise InputError(f"the point ids of boards {name!r} ({low}..{high}) and "
                                 f"{name2!r} ({low2}..{high2}) overlap: give first_id",
                                 field="boards")
        kinds = {b.spec.feature_type for b in self.boards}
        if kinds != {"corner"}:
            raise InputError(f"the boards must be corner targets (ChArUco, ECoCheck, "
                             f"AprilGrid, chessboard, square grid), got {sorted(kinds)}",
                             field="boards")

    def points(self) -> np.ndarray:
        """(N, 3) every board's points in its own frame, stacked (not one rigid layout)."""
        return np.concatenate([b.spec.points() for b in self.boards])

    def point_ids(self) -> np.ndarray:
        return np.concatenate([b.point_ids() for b in self.boards])

    def board_of_points(self) -> np.ndarray:
        """(N,) int: the board (index into boards) of every point, in points() order."""
        return np.concatenate([np.full(len(b.spec.points()), k)
                               for k, b in enumerate(self.boards)])

    @property
    def board_names(self) -> tuple[str, ...]:
        return tuple(b.name for b in self.boards)

    def surfaces(self) -> tuple[Surface, ...]:
        raise InputError("a target of several boards has no fixed layout (their poses are "
                         "estimated): print or render each board from its own spec",
                         field="boards")

    def front_normal(self) -> np.ndarray:
        return self.boards[0].spec.front_normal()

    def fields(self) -> dict[str, Any]:
        return {"format": FORMAT_NAME, "version": FORMAT_VERSION, "kind": self.kind,
                "name": self.name,
                "boards": [{"name": b.name, "first_id": b.first_id, "spec": b.spec.fields()}
                           for b in self.boards]}


SpecBuilder = Callable[..., TargetSpec]


def boards_from_document(entries: tuple, *, base_dir: Path, source: str,
                         build: SpecBuilder, resolve: Callable[[Path | str], TargetSpec]
                         ) -> tuple[Board, ...]:
    """The Board of every `boards` entry: {spec: NAME | FILE | {fields}, name?, first_id?}
    (a bare string is the spec alone).  build(document, source=, base_dir=) builds an
    inline spec, resolve(name or path) a named one.  InputError naming boards[k]."""
    boards, next_id = [], 0
    for k, entry in enumerate(entries):
        where = f"boards[{k}]"
        entry = {"spec": entry} if isinstance(entry, str) else entry
        if not isinstance(entry, dict) or "spec" not in entry:
            raise InputError(f"must be a mapping with 'spec' (a spec name, file or the "
                             f"fields inline), got {shown(entry)}", field=where)
        unknown = sorted(set(entry) - {"spec", "name", "first_id"})
        if unknown:
            raise InputError(f"unknown field(s) {', '.join(unknown)} (known: spec, name, "
                             f"first_id)", field=where)
        spec = _board_spec(entry["spec"], where, base_dir=base_dir, source=source,
                           build=build, resolve=resolve)
        if isinstance(spec, MultiBoardSpec):
            raise InputError("a board cannot itself be a multi-board target", field=where)
        first_id = entry.get("first_id", next_id)
        if isinstance(first_id, bool) or not isinstance(first_id, int) or first_id < 0:
            raise InputError(f"must be an integer >= 0, got {shown(first_id)}",
                             field=f"{where}.first_id")
        name = entry.get("name", f"board{k}")
        if not isinstance(name, str) or not name:
            raise InputError(f"must be a non-empty text, got {shown(name)}",
                             field=f"{where}.name")
        board = Board(name, spec, first_id)
        boards.append(board)
        next_id = int(board.point_ids().max()) + 1
    return tuple(boards)


def _board_spec(value, where: str, *, base_dir: Path, source: str, build: SpecBuilder,
                resolve) -> TargetSpec:
    if isinstance(value, dict):       # its errors name boards[k].spec and the field
        try:
            return build(value, source=f"{where}.spec", base_dir=base_dir)
        except InputError as exc:
            raise InputError(str(exc), field="boards") from None
    if isinstance(value, str):        # its errors name the board's own file
        path = base_dir / value
        try:
            return resolve(path if path.exists() else value)
        except InputError as exc:
            raise InputError(f"{where}.spec: {exc}", field="boards") from None
    raise InputError(f"must be a spec name, a spec file or the spec's fields, got "
                     f"{shown(value)}", field=f"{where}.spec")
