"""OpenCV's chessboard, kind `chessboard` (Kalibr's `checkerboard` reads as one).

cols x rows inner corners, square size; origin at inner corner 0, x along a row, y down
the page, z into the board; id = row*cols + col; the outer square at the top-left is black.
"""
from __future__ import annotations

import dataclasses
from typing import ClassVar

import numpy as np

from rigcal.targets.specs.base import Surface, TargetSpec, board
from rigcal.targets.specs.fields import (Field, parse_non_negative_float, parse_positive_float,
                                         parse_positive_int, parse_text)


@dataclasses.dataclass(frozen=True)
class ChessboardSpec(TargetSpec):
    """Chessboard, OpenCV's frame (module docstring); cols x rows INNER corners."""

    cols: int = 9
    rows: int = 6
    squareSize: float = 0.03
    margin: float = 0.03
    name: str = "chessboard"

    kind: ClassVar[str] = "chessboard"
    feature_type: ClassVar[str] = "corner"
    FIELDS: ClassVar[tuple[Field, ...]] = (
        Field("cols", parse_positive_int(3), 9, aliases=("targetCols",), kalibr=True),
        Field("rows", parse_positive_int(3), 6, aliases=("targetRows",), kalibr=True),
        Field("squareSize", parse_positive_float, 0.03, aliases=("rowSpacingMeters",), is_length=True,
              kalibr=True),
        Field("margin", parse_non_negative_float, 0.03, is_length=True),
        Field("name", parse_text, "chessboard"))

    def points(self) -> np.ndarray:
        r, c = np.divmod(np.arange(self.rows * self.cols), self.cols)
        return np.column_stack([c * self.squareSize, r * self.squareSize, np.zeros(r.size)])

    def surfaces(self) -> tuple[Surface, ...]:
        s, m = self.squareSize, self.margin
        low = -s - m
        width, height = (self.cols + 1) * s + 2 * m, (self.rows + 1) * s + 2 * m

        def albedo(uv):
            # square (i, j) spans [(i-1)s, is) x [(j-1)s, js); (0, 0) is black.
            i = np.floor((uv[..., 0] + low) / s).astype(int) + 1
            j = np.floor((uv[..., 1] + low) / s).astype(int) + 1
            inside = (i >= 0) & (i <= self.cols) & (j >= 0) & (j <= self.rows)
            return np.where(inside & ((i + j) % 2 == 0), 0.0, 1.0)

        j, i = np.divmod(np.arange((self.rows + 1) * (self.cols + 1)), self.cols + 1)
        black = (i + j) % 2 == 0
        rects = np.column_stack([(i[black] - 1) * s - low, (j[black] - 1) * s - low,
                                 np.full(black.sum(), s), np.full(black.sum(), s)])
        return (board([low, low, 0], [1, 0, 0], [0, 1, 0], (width, height), [0, 0, -1],
                       albedo, rects=rects),)
