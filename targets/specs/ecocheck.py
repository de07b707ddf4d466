"""BoofCV's ECoCheck board ("error correcting checkerboard"), kind `ecocheck`.

squares_x x squares_y squares (BoofCV's numCols x numRows); the squares along the board's
outside are half as wide (BoofCV prints them so), so the board is (squares_x - 1) s by
(squares_y - 1) s, s = square_size.  The top-left square is black.  Every white square
that does not touch the outside carries a grid of black dots that encodes its marker and
cell number (targets/ecocheck_codec.py): error_correction (BoofCV's errorCorrectionLevel,
0-9, default 3), checksum_bits (default 6), num_markers (BoofCV's number of markers of the
set, which sets the bits of the marker id) and marker_id (this board in that set).
Frame: origin at the board's outer top-left corner, x along the top row, y down the page,
z into the board.  Square (col i, row j) spans [(i - 1/2) s, (i + 1/2) s) x [(j - 1/2) s,
(j + 1/2) s) clipped to the board; black when i + j is even.  Cells: the encoded squares
row by row from the top, left to right.  In a square whose top-left corner is (x0, y0),
the dot of bit-grid (row, col) of N x N is the square [x0 + (b + col w + g) s, + 0.7 w s] x
[y0 + (b + row w + g) s, + 0.7 w s], b = 0.15 (the quiet zone), w = (1 - 2 b) / N,
g = 0.15 w (BoofCV's dataBorderFraction and dataBitWidthFraction).
Point id = BoofCV's corner id: inner corner (col c, row r) at ((c + 1/2) s, (r + 1/2) s),
id = r (squares_x - 1) + c.  `margin` is white paper printed around the board (0: half a
square, BoofCV's quiet zone).
"""
from __future__ import annotations

import dataclasses
import functools
from typing import ClassVar

import numpy as np

from rigcal.errors import InputError
from rigcal.targets.ecocheck_codec import MAX_CHECKSUM_BITS, MAX_ERROR_CORRECTION, Codec
from rigcal.targets.specs.base import Surface, TargetSpec, board
from rigcal.targets.specs.fields import (REQUIRED, Field, parse_non_negative_float,
                                         parse_positive_float, parse_positive_int, parse_text,
                                         shown)

#: BoofCV's dot layout, in fractions of a square / of a bit cell (module docstring).
QUIET_FRACTION = 0.15
DOT_FRACTION = 0.7
#: Largest number of markers in one set (BoofCV allows any; ids beyond are never printed).
MAX_MARKERS = 4096


def _parse_int_range(low: int, high: int):
    def parse(value, name):
        if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
            raise InputError(f"must be an integer in {low}..{high}, got {shown(value)}",
                             field=name)
        return value
    return parse


@dataclasses.dataclass(frozen=True)
class ECoCheckSpec(TargetSpec):
    """ECoCheck board, BoofCV's layout and corner numbering (module docstring)."""

    squares_x: int
    squares_y: int
    square_size: float
    error_correction: int = 3
    checksum_bits: int = 6
    num_markers: int = 1
    marker_id: int = 0
    margin: float = 0.0
    name: str = "ecocheck"

    kind: ClassVar[str] = "ecocheck"
    feature_type: ClassVar[str] = "corner"
    FIELDS: ClassVar[tuple[Field, ...]] = (
        Field("squares_x", parse_positive_int(4), REQUIRED),
        Field("squares_y", parse_positive_int(4), REQUIRED),
        Field("square_size", parse_positive_float, REQUIRED, is_length=True),
        Field("error_correction", _parse_int_range(0, MAX_ERROR_CORRECTION), 3),
        Field("checksum_bits", _parse_int_range(0, MAX_CHECKSUM_BITS), 6),
        Field("num_markers", _parse_int_range(1, MAX_MARKERS), 1),
        Field("marker_id", _parse_int_range(0, MAX_MARKERS - 1), 0),
        Field("margin", parse_non_negative_float, 0.0, is_length=True),
        Field("name", parse_text, "ecocheck"))

    def __post_init__(self):
        if self.marker_id >= self.num_markers:
            raise InputError(f"must be below num_markers ({self.num_markers}), got "
                             f"{self.marker_id}", field="marker_id")

    # ------------------------------------------------------------------ layout

    @property
    def codec(self) -> Codec:
        return _codec(self.num_markers, self.codec_cells, self.error_correction,
                      self.checksum_bits)

    @property
    def codec_cells(self) -> int:
        """The cell count BoofCV sizes the cell id by (its findMaxEncodedSquares)."""
        rows, cols = self.squares_y - 2, self.squares_x - 2
        return (rows // 2) * cols + (rows % 2) * (cols // 2)

    def encoded_squares(self) -> np.ndarray:
        """(K, 2) square (col i, row j) of cells 0..K-1: the white squares off the outside,
        row by row."""
        j, i = np.indices((self.squares_y, self.squares_x)).reshape(2, -1)
        inner = (i >= 1) & (i <= self.squares_x - 2) & (j >= 1) & (j <= self.squares_y - 2)
        keep = inner & ((i + j) % 2 == 1)
        return np.column_stack([i[keep], j[keep]])

    @property
    def size(self) -> tuple[float, float]:
        """(width, height) of the printed squares, metres."""
        return ((self.squares_x - 1) * self.square_size, (self.squares_y - 1) * self.square_size)

    @property
    def quiet_zone(self) -> float:
        return self.margin if self.margin > 0 else 0.5 * self.square_size

    def points(self) -> np.ndarray:
        r, c = np.divmod(np.arange((self.squares_y - 1) * (self.squares_x - 1)),
                         self.squares_x - 1)
        return np.column_stack([(c + 0.5) * self.square_size, (r + 0.5) * self.square_size,
                                np.zeros(r.size)])

    def dot_rects(self) -> np.ndarray:
        """(D, 4) board-frame (x, y, w, h) of every black dot of this board's cells."""
        n = self.codec.grid_side
        cell = (1.0 - 2 * QUIET_FRACTION) / n
        start = QUIET_FRACTION + cell * (1.0 - DOT_FRACTION) / 2 + cell * np.arange(n)
        side = DOT_FRACTION * cell * self.square_size
        rects = []
        for k, (i, j) in enumerate(self.encoded_squares()):
            dots = self.codec.grid(self.marker_id, k)
            rows, cols = np.nonzero(dots)
            x0, y0 = (i - 0.5) * self.square_size, (j - 0.5) * self.square_size
            rects.extend([x0 + start[c] * self.square_size, y0 + start[r] * self.square_size,
                          side, side] for r, c in zip(rows, cols))
        return np.array(rects, float).reshape(-1, 4)

    def square_rects(self) -> np.ndarray:
        """(B, 4) board-frame (x, y, w, h) of the black squares (outside ones halved)."""
        s = self.square_size
        width, height = self.size
        j, i = np.nonzero((np.add.outer(np.arange(self.squares_y), np.arange(self.squares_x))
                           % 2) == 0)
        x0, y0 = np.maximum((i - 0.5) * s, 0.0), np.maximum((j - 0.5) * s, 0.0)
        x1, y1 = np.minimum((i + 0.5) * s, width), np.minimum((j + 0.5) * s, height)
        return np.column_stack([x0, y0, x1 - x0, y1 - y0])

    def board_albedo(self, xy: np.ndarray) -> np.ndarray:
        """(...) albedo (1 white, 0 black) at board-frame points xy (..., 2), metres; white
        off the board."""
        xy = np.asarray(xy, float) / self.square_size           # squares
        width, height = np.array(self.size) / self.square_size
        on_board = (xy[..., 0] >= 0) & (xy[..., 0] < width) & (xy[..., 1] >= 0) \
            & (xy[..., 1] < height)
        i = np.clip(np.floor(xy[..., 0] + 0.5).astype(int), 0, self.squares_x - 1)
        j = np.clip(np.floor(xy[..., 1] + 0.5).astype(int), 0, self.squares_y - 1)
        black_square = on_board & ((i + j) % 2 == 0)
        # Inside a white square: which dot cell, and whether the point is on its dot.
        n = self.codec.grid_side
        cell_width = (1.0 - 2 * QUIET_FRACTION) / n
        local = (xy - np.stack([i - 0.5, j - 0.5], -1) - QUIET_FRACTION) / cell_width
        bit = np.floor(local).astype(int)
        within = local - bit
        gap = (1.0 - DOT_FRACTION) / 2
        on_dot = np.all((bit >= 0) & (bit < n) & (within >= gap) & (within < gap + DOT_FRACTION),
                        axis=-1)
        cells = _cell_of_square(self)[j, i]
        grids = _dot_grids(self)
        value = grids[np.maximum(cells, 0), np.clip(bit[..., 1], 0, n - 1),
                      np.clip(bit[..., 0], 0, n - 1)]
        black_dot = on_board & (cells >= 0) & on_dot & (value == 1)
        return np.where(black_square | black_dot, 0.0, 1.0)

    def surfaces(self) -> tuple[Surface, ...]:
        m = self.quiet_zone
        width, height = self.size
        rects = _black_rects(self)

        def albedo(uv):
            return self.board_albedo(np.asarray(uv, float) - m)

        return (board([-m, -m, 0], [1, 0, 0], [0, 1, 0], (width + 2 * m, height + 2 * m),
                      [0, 0, -1], albedo, rects=rects + [m, m, 0, 0]),)


@functools.lru_cache(maxsize=16)
def _codec(num_markers: int, num_cells: int, error_correction: int, checksum_bits: int) -> Codec:
    return Codec(num_markers, num_cells, error_correction, checksum_bits)


@functools.lru_cache(maxsize=8)
def _black_rects(spec: ECoCheckSpec) -> np.ndarray:
    """(B + D, 4) every black rectangle of the board, squares then dots (the printer's)."""
    return np.concatenate([spec.square_rects(), spec.dot_rects()])


@functools.lru_cache(maxsize=8)
def _cell_of_square(spec: ECoCheckSpec) -> np.ndarray:
    """(squares_y, squares_x) int: the cell of every encoded square, -1 elsewhere."""
    table = np.full((spec.squares_y, spec.squares_x), -1)
    squares = spec.encoded_squares()
    table[squares[:, 1], squares[:, 0]] = np.arange(len(squares))
    table.setflags(write=False)
    return table


@functools.lru_cache(maxsize=8)
def _dot_grids(spec: ECoCheckSpec) -> np.ndarray:
    """(K, N, N) uint8 dots of this board's cells 0..K-1 (1 black)."""
    grids = np.stack([spec.codec.grid(spec.marker_id, k)
                      for k in range(max(len(spec.encoded_squares()), 1))])
    grids.setflags(write=False)
    return grids
