"""A grid of black squares on white, kind `square_grid` (BoofCV's SQUARE_GRID, Zhang's and
CamCal-style boards).

rows x cols black squares of side square_size, `spacing` of white between neighbouring
squares' sides (BoofCV's shapeDistance: the gap, not the pitch); margin: white paper beyond
the outer squares.  Frame (BoofCV's, CalibrationDetectorSquareGrid.createLayout): origin at
the centre of the grid, x right, y UP the printed page, z out of the page (towards the
viewer).  Points: the 4 corners of every square, on a (2 rows) x (2 cols) lattice numbered
row by row from the top-left of the page, each lattice row left to right (BoofCV's order):
corner k (0 left, 1 right) of the top (e = 0) or bottom (e = 1) side of square (col c,
row r from the top) has id (2 r + e) * 2 cols + 2 c + k.

The board is symmetric: turned by 180 degrees (by 90 too when rows == cols) its corners land
on its corners, so no detector can tell its orientation from one image
(targets.square_grid labels it upright and rig.orientation makes the rig agree).
"""
from __future__ import annotations

import dataclasses
from typing import ClassVar

import numpy as np

from rigcal.targets.specs.base import Surface, TargetSpec, board
from rigcal.targets.specs.fields import (REQUIRED, Field, parse_non_negative_float,
                                         parse_positive_float, parse_positive_int, parse_text)


@dataclasses.dataclass(frozen=True)
class SquareGridSpec(TargetSpec):
    """Grid of black squares, BoofCV's frame and corner order (module docstring)."""

    rows: int
    cols: int
    square_size: float
    spacing: float
    margin: float = 0.01
    name: str = "square_grid"

    kind: ClassVar[str] = "square_grid"
    feature_type: ClassVar[str] = "corner"
    FIELDS: ClassVar[tuple[Field, ...]] = (
        Field("rows", parse_positive_int(1), REQUIRED),
        Field("cols", parse_positive_int(1), REQUIRED),
        Field("square_size", parse_positive_float, REQUIRED, is_length=True),
        Field("spacing", parse_positive_float, REQUIRED, is_length=True),
        Field("margin", parse_non_negative_float, 0.01, is_length=True),
        Field("name", parse_text, "square_grid"))

    @property
    def pitch(self) -> float:
        """Distance between neighbouring squares' left sides (square_size + spacing)."""
        return self.square_size + self.spacing

    @property
    def extent(self) -> tuple[float, float]:
        """(width, height) of the grid of squares, margin excluded."""
        return (self.cols * self.square_size + (self.cols - 1) * self.spacing,
                self.rows * self.square_size + (self.rows - 1) * self.spacing)

    def lattice_xy(self) -> tuple[np.ndarray, np.ndarray]:
        """(x (2 cols,), y (2 rows,)): the corner lattice's column and row coordinates in
        the target frame, left to right and top to bottom (y decreasing)."""
        width, height = self.extent
        u, v = np.arange(2 * self.cols), np.arange(2 * self.rows)
        x = -width / 2 + (u // 2) * self.pitch + (u % 2) * self.square_size
        y = height / 2 - (v // 2) * self.pitch - (v % 2) * self.square_size
        return x, y

    def points(self) -> np.ndarray:
        x, y = self.lattice_xy()
        yy, xx = np.meshgrid(y, x, indexing="ij")
        return np.column_stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)])

    def square_corner_ids(self) -> np.ndarray:
        """(rows * cols, 4) point ids of every square's corners, squares row by row from the
        top-left; corners top-left, top-right, bottom-right, bottom-left (clockwise on the
        page)."""
        r, c = np.divmod(np.arange(self.rows * self.cols), self.cols)
        top_left = 2 * r * 2 * self.cols + 2 * c
        below = 2 * self.cols
        return np.column_stack([top_left, top_left + 1, top_left + below + 1, top_left + below])

    def page_down(self) -> np.ndarray:
        return np.array([0.0, -1.0, 0.0])          # BoofCV's y points up the page

    def surfaces(self) -> tuple[Surface, ...]:
        s, p, m = self.square_size, self.pitch, self.margin
        width, height = self.extent

        def albedo(uv):
            # uv from the board's top-left corner, v down the page
            x, y = uv[..., 0] - m, uv[..., 1] - m
            c, r = np.floor(x / p), np.floor(y / p)
            black = ((c >= 0) & (c < self.cols) & (r >= 0) & (r < self.rows)
                     & (x - c * p < s) & (y - r * p < s))
            return np.where(black, 0.0, 1.0)

        r, c = np.divmod(np.arange(self.rows * self.cols), self.cols)
        rects = np.column_stack([m + c * p, m + r * p, np.full(r.size, s), np.full(r.size, s)])
        return (board([-width / 2 - m, height / 2 + m, 0], [1, 0, 0], [0, -1, 0],
                      (width + 2 * m, height + 2 * m), [0, 0, 1], albedo, rects=rects),)
