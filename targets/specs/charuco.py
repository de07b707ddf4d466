"""OpenCV's ChArUco board, kind `charuco` (cv2.aruco.CharucoBoard of OpenCV 4.6 and later).

squares_x x squares_y squares of side square_size; an ArUco marker (marker_size, 1-bit black
border, `dictionary` as OpenCV names it, e.g. DICT_5X5_100) centred in every white square.
Frame (OpenCV's): origin at the board's outer top-left corner, x along the top row, y down the
page, z into the board.  Square (col i, row j) spans [i s, (i+1) s) x [j s, (j+1) s); it is
black when i + j is even (OpenCV >= 4.6: the top-left square is black).  `legacy_pattern`
(boards printed by OpenCV < 4.6): with an even squares_y the top-left square is white (black
when i + j is odd); with an odd squares_y both patterns are the same.
Markers: ids 0, 1, ... of the dictionary, in the white squares row by row from the top-left;
each is printed upright (its bit row 0 at the top, smallest y).
Point id = OpenCV's ChArUco corner id: inner corner (col c, row r) at ((c+1) s, (r+1) s),
id = r (squares_x - 1) + c.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import ClassVar

import numpy as np

from rigcal.errors import InputError
from rigcal.targets.specs.base import Surface, TargetSpec, board
from rigcal.targets.specs.fields import (REQUIRED, Field, parse_boolean,
                                         parse_non_negative_float, parse_positive_float,
                                         parse_positive_int, parse_text, shown)

#: OpenCV's predefined dictionaries: name -> (bits across the data, number of markers).
DICTIONARIES: dict[str, tuple[int, int]] = {
    **{f"DICT_{n}X{n}_{count}": (n, count) for n in (4, 5, 6, 7) for count in (50, 100, 250, 1000)},
    "DICT_ARUCO_ORIGINAL": (5, 1024),
    "DICT_APRILTAG_16h5": (4, 30), "DICT_APRILTAG_25h9": (5, 35),
    "DICT_APRILTAG_36h10": (6, 2320), "DICT_APRILTAG_36h11": (6, 587)}
#: ArUco's black border, in bits (OpenCV's default, which CharucoBoard.draw prints).
MARKER_BORDER_BITS = 1


def parse_dictionary(value, name):
    """An OpenCV dictionary name (case-insensitive in the tag families' suffix)."""
    by_upper = {key.upper(): key for key in DICTIONARIES}
    if not isinstance(value, str) or value.upper() not in by_upper:
        raise InputError(f"must be one of OpenCV's dictionaries ({', '.join(DICTIONARIES)}), "
                         f"got {shown(value)}", field=name)
    return by_upper[value.upper()]


@functools.lru_cache(maxsize=16)
def marker_cells(dictionary: str, count: int) -> np.ndarray:
    """(count, n + 2, n + 2) float albedo (1 white) of markers 0..count-1, border included,
    row 0 at the top: cv2.aruco.drawMarker at one pixel per bit."""
    import cv2   # here: only drawing or detecting a ChArUco board pays for cv2
    d = cv2.aruco.Dictionary_get(getattr(cv2.aruco, dictionary))
    side = d.markerSize + 2 * MARKER_BORDER_BITS
    cells = np.stack([cv2.aruco.drawMarker(d, k, side, borderBits=MARKER_BORDER_BITS)
                      for k in range(count)]).astype(float) / 255.0
    cells.setflags(write=False)          # shared by the cache
    return cells


@dataclasses.dataclass(frozen=True)
class CharucoSpec(TargetSpec):
    """ChArUco board, OpenCV's frame and numbering (module docstring)."""

    squares_x: int
    squares_y: int
    square_size: float
    marker_size: float
    dictionary: str
    legacy_pattern: bool = False
    margin: float = 0.01
    name: str = "charuco"

    kind: ClassVar[str] = "charuco"
    feature_type: ClassVar[str] = "corner"
    FIELDS: ClassVar[tuple[Field, ...]] = (
        Field("squares_x", parse_positive_int(2), REQUIRED),
        Field("squares_y", parse_positive_int(2), REQUIRED),
        Field("square_size", parse_positive_float, REQUIRED, is_length=True),
        Field("marker_size", parse_positive_float, REQUIRED, is_length=True),
        Field("dictionary", parse_dictionary, REQUIRED),
        Field("legacy_pattern", parse_boolean, False),
        Field("margin", parse_non_negative_float, 0.01, is_length=True),
        Field("name", parse_text, "charuco"))

    def __post_init__(self):
        if not self.marker_size < self.square_size:
            raise InputError(f"must be smaller than square_size ({self.square_size:g}), got "
                             f"{self.marker_size:g}", field="marker_size")
        available = DICTIONARIES[self.dictionary][1]
        if self.num_markers > available:
            raise InputError(f"{self.squares_x}x{self.squares_y} squares need "
                             f"{self.num_markers} markers, {self.dictionary} has {available}",
                             field="dictionary")

    # ------------------------------------------------------------------ layout

    @property
    def num_markers(self) -> int:
        return int((~self._black_squares()).sum())

    @property
    def marker_bits(self) -> int:
        """Bits across a marker, its border included."""
        return DICTIONARIES[self.dictionary][0] + 2 * MARKER_BORDER_BITS

    @property
    def marker_gap(self) -> float:
        """White paper between a marker and its square's sides, metres."""
        return 0.5 * (self.square_size - self.marker_size)

    def _black_squares(self) -> np.ndarray:
        """(squares_y, squares_x) bool, True for a black square."""
        j, i = np.indices((self.squares_y, self.squares_x))
        odd_start = self.legacy_pattern and self.squares_y % 2 == 0
        return (i + j) % 2 == (1 if odd_start else 0)

    def marker_squares(self) -> np.ndarray:
        """(M, 2) square (col i, row j) of markers 0..M-1."""
        j, i = np.nonzero(~self._black_squares())        # row-major: OpenCV's marker order
        return np.column_stack([i, j])

    def marker_corners(self) -> np.ndarray:
        """(M, 4, 2) board-frame (x, y) corners of every marker, OpenCV's order: top-left,
        top-right, bottom-right, bottom-left (clockwise on the page, y down)."""
        low = self.marker_squares() * self.square_size + self.marker_gap
        unit = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]) * self.marker_size
        return low[:, None, :] + unit[None]

    def points(self) -> np.ndarray:
        r, c = np.divmod(np.arange((self.squares_y - 1) * (self.squares_x - 1)),
                         self.squares_x - 1)
        return np.column_stack([(c + 1) * self.square_size, (r + 1) * self.square_size,
                                np.zeros(r.size)])

    def board_albedo(self, xy: np.ndarray) -> np.ndarray:
        """(...) albedo (1 white, 0 black) at board-frame points xy (..., 2), metres; white
        off the board."""
        xy = np.asarray(xy, float)
        s = self.square_size
        i = np.floor(xy[..., 0] / s).astype(int)
        j = np.floor(xy[..., 1] / s).astype(int)
        inside = (i >= 0) & (i < self.squares_x) & (j >= 0) & (j < self.squares_y)
        ic, jc = np.clip(i, 0, self.squares_x - 1), np.clip(j, 0, self.squares_y - 1)
        black = inside & self._black_squares()[jc, ic]
        index = np.full((self.squares_y, self.squares_x), -1)
        squares = self.marker_squares()
        index[squares[:, 1], squares[:, 0]] = np.arange(len(squares))
        marker = np.where(inside, index[jc, ic], -1)
        bit = self.marker_size / self.marker_bits
        bx = np.floor((xy[..., 0] - ic * s - self.marker_gap) / bit).astype(int)
        by = np.floor((xy[..., 1] - jc * s - self.marker_gap) / bit).astype(int)
        n = self.marker_bits
        in_marker = (marker >= 0) & (bx >= 0) & (bx < n) & (by >= 0) & (by < n)
        cells = marker_cells(self.dictionary, self.num_markers)
        value = cells[np.maximum(marker, 0), np.clip(by, 0, n - 1), np.clip(bx, 0, n - 1)]
        return np.where(black, 0.0, np.where(in_marker, value, 1.0))

    def surfaces(self) -> tuple[Surface, ...]:
        s, m = self.square_size, self.margin
        size = (self.squares_x * s + 2 * m, self.squares_y * s + 2 * m)

        def albedo(uv):
            return self.board_albedo(np.asarray(uv, float) - m)

        j, i = np.nonzero(self._black_squares())
        squares = np.column_stack([i * s + m, j * s + m, np.full(i.size, s), np.full(i.size, s)])
        rects = np.concatenate([squares, self._marker_rects() + [m, m, 0, 0]])
        return (board([-m, -m, 0], [1, 0, 0], [0, 1, 0], size, [0, 0, -1], albedo,
                      rects=rects),)

    def _marker_rects(self) -> np.ndarray:
        """Black cells of every marker as (x, y, w, h) board-frame rectangles, merged along
        each bit row."""
        cells = marker_cells(self.dictionary, self.num_markers)
        bit = self.marker_size / self.marker_bits
        rects = []
        for k, (x0, y0) in enumerate(self.marker_corners()[:, 0]):
            for r, row in enumerate(cells[k]):
                black = np.flatnonzero(np.diff(np.concatenate([[1.0], row, [1.0]]) < 0.5))
                for start, stop in zip(black[::2], black[1::2]):
                    rects.append([x0 + start * bit, y0 + r * bit, (stop - start) * bit, bit])
        return np.array(rects).reshape(-1, 4)
