"""Kalibr's AprilGrid (aslam_cameras_april GridCalibrationTargetAprilgrid.cpp and
kalibr_create_target_pdf), kind `aprilgrid`.

Fields tagCols, tagRows, tagSize [m, edge of a tag's black square], tagSpacing [gap /
tagSize], family 36h11; ours: borderBits (2, as Kalibr prints; 1 for libapriltag-3-style
tags), cornerSquares (Kalibr's black squares of side tagSpacing*tagSize touching each tag
corner), margin.
Frame: origin at the outer bottom-left corner of tag 0's black square, x right, y UP on
the printed page, z out of the page (towards the viewer). Tags are numbered row by row
from the bottom-left: tag (col i, row j) has id j*tagCols + i, its lower-left corner at
((1+tagSpacing)*tagSize*i, (1+tagSpacing)*tagSize*j).
Point id = 4*tag_id + corner, corner 0 (x0,y0), 1 (x0+s,y0), 2 (x0+s,y0+s), 3 (x0,y0+s):
the counter-clockwise order of libapriltag's p[0..3] that Kalibr's computeObservation
maps to its grid points (`kalibr_point_index` converts).
Each tag is printed upright: bit row 0 (MSB first) at the top (largest y).
"""
from __future__ import annotations

import dataclasses
from typing import ClassVar

import numpy as np

from rigcal.errors import InputError
from rigcal.targets.specs.base import Surface, TargetSpec, board
from rigcal.targets.specs.fields import (Field, parse_boolean, parse_family,
                                         parse_non_negative_float, parse_positive_float,
                                         parse_positive_int, parse_text)


@dataclasses.dataclass(frozen=True)
class AprilGridSpec(TargetSpec):
    """Kalibr AprilGrid (see the module docstring for frame, numbering and corner order)."""

    tagCols: int = 6
    tagRows: int = 6
    tagSize: float = 0.088
    tagSpacing: float = 0.3
    family: str = "36h11"
    borderBits: int = 2
    cornerSquares: bool = True
    margin: float = 0.02
    name: str = "aprilgrid"

    kind: ClassVar[str] = "aprilgrid"
    feature_type: ClassVar[str] = "corner"
    FIELDS: ClassVar[tuple[Field, ...]] = (
        Field("tagCols", parse_positive_int(), 6, kalibr=True),
        Field("tagRows", parse_positive_int(), 6, kalibr=True),
        Field("tagSize", parse_positive_float, 0.088, is_length=True, kalibr=True),
        Field("tagSpacing", parse_positive_float, 0.3, kalibr=True),
        Field("family", parse_family, "36h11", aliases=("tagFamily",)),
        Field("borderBits", parse_positive_int(), 2),
        Field("cornerSquares", parse_boolean, True),
        Field("margin", parse_non_negative_float, 0.02, is_length=True),
        Field("name", parse_text, "aprilgrid"))

    def __post_init__(self):
        from rigcal.targets import tag36h11
        if self.tagCols * self.tagRows > tag36h11.num_tags():
            raise InputError(f"{self.tagCols}x{self.tagRows} tags exceed the "
                             f"{tag36h11.num_tags()} codes of tag36h11", field="tagCols")
        if self.tagSpacing > 1.0:
            raise InputError(f"must be in (0, 1] (a fraction of tagSize), got {self.tagSpacing}",
                             field="tagSpacing")
        if self.borderBits > 2:
            raise InputError(f"must be 1 or 2, got {self.borderBits}", field="borderBits")

    @property
    def num_tags(self) -> int:
        return self.tagCols * self.tagRows

    @property
    def pitch(self) -> float:
        """Distance between the lower-left corners of neighbouring tags, metres."""
        return (1.0 + self.tagSpacing) * self.tagSize

    def tag_origins(self) -> np.ndarray:
        """(T, 2) lower-left corner (x, y) of every tag's black square, by tag id."""
        ids = np.arange(self.num_tags)
        return np.stack([ids % self.tagCols, ids // self.tagCols], axis=-1) * self.pitch

    def corner_positions(self) -> np.ndarray:
        """(4T, 3) tag corners; row 4*tag_id + corner (corner order in the module doc)."""
        offsets = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float) * self.tagSize
        xy = (self.tag_origins()[:, None, :] + offsets[None]).reshape(-1, 2)
        return np.column_stack([xy, np.zeros(len(xy))])

    def points(self) -> np.ndarray:
        return self.corner_positions()

    def page_down(self) -> np.ndarray:
        return np.array([0.0, -1.0, 0.0])          # Kalibr's y points up the page

    def kalibr_point_index(self, point_ids) -> np.ndarray:
        """Kalibr's grid-point index (row-major over 2*tagRows x 2*tagCols) of our point ids."""
        point_ids = np.asarray(point_ids, int)
        tag, corner = point_ids // 4, point_ids % 4
        cols = 2 * self.tagCols
        base = (tag // self.tagCols) * 2 * cols + (tag % self.tagCols) * 2
        return base + np.array([0, 1, cols + 1, cols])[corner]

    def _tag_cells(self) -> np.ndarray:
        """(T, 6+2*borderBits, same) uint8 tag images, 1 white; row 0 = top of the tag."""
        from rigcal.targets import tag36h11
        codes = tag36h11.all_tag_bits(self.num_tags)[:, 1:7, 1:7]   # the 6x6 data bits
        b = self.borderBits
        cells = np.zeros((self.num_tags, 6 + 2 * b, 6 + 2 * b), np.uint8)
        cells[:, b:b + 6, b:b + 6] = codes
        return cells

    def _extent(self) -> tuple[float, float, float]:
        """(low, width, height): board corner offset from the origin and board size."""
        pad = (self.tagSpacing * self.tagSize if self.cornerSquares else 0.0) + self.margin
        width = (self.tagCols - 1) * self.pitch + self.tagSize + 2 * pad
        height = (self.tagRows - 1) * self.pitch + self.tagSize + 2 * pad
        return -pad, width, height

    def surfaces(self) -> tuple[Surface, ...]:
        low, width, height = self._extent()
        cells, origins = self._tag_cells(), self.tag_origins()
        n_cells = cells.shape[1]
        bit = self.tagSize / n_cells
        square = self.tagSpacing * self.tagSize

        def albedo(uv):
            x, y = uv[..., 0] + low, uv[..., 1] + low
            col = np.floor(x / self.pitch).astype(int)
            row = np.floor(y / self.pitch).astype(int)
            lx, ly = x - col * self.pitch, y - row * self.pitch
            in_grid = (col >= 0) & (col < self.tagCols) & (row >= 0) & (row < self.tagRows)
            in_tag = in_grid & (lx < self.tagSize) & (ly < self.tagSize)
            tag = np.clip(row, 0, self.tagRows - 1) * self.tagCols + np.clip(col, 0, self.tagCols - 1)
            cx = np.clip((lx / bit).astype(int), 0, n_cells - 1)
            cy = np.clip(n_cells - 1 - (ly / bit).astype(int), 0, n_cells - 1)
            value = np.where(in_tag, cells[tag, cy, cx], 1).astype(float)
            if self.cornerSquares:
                value = np.where(self._in_corner_square(x, y), 0.0, value)
            return value

        rects = [self._tag_rects(cells[t], origins[t], bit, low) for t in range(self.num_tags)]
        if self.cornerSquares:
            rects.append(self._corner_square_rects(low, square))
        return (board([low, low, 0], [1, 0, 0], [0, 1, 0], (width, height), [0, 0, 1], albedo,
                       rects=np.concatenate(rects)),)

    def _in_corner_square(self, x, y) -> np.ndarray:
        """True inside Kalibr's corner squares (in the gaps at every tag corner)."""
        square = self.tagSpacing * self.tagSize
        # gap index g: the gap between tag g-1 and tag g starts at g*pitch - square.
        gx = np.floor((x + square) / self.pitch).astype(int)
        gy = np.floor((y + square) / self.pitch).astype(int)
        in_gap_x = (x + square - gx * self.pitch) < square
        in_gap_y = (y + square - gy * self.pitch) < square
        ok_x = (gx >= 0) & (gx <= self.tagCols)
        ok_y = (gy >= 0) & (gy <= self.tagRows)
        return in_gap_x & in_gap_y & ok_x & ok_y

    def _corner_square_rects(self, low, square) -> np.ndarray:
        g = np.arange(self.tagCols + 1) * self.pitch - square
        h = np.arange(self.tagRows + 1) * self.pitch - square
        gx, gy = np.meshgrid(g, h)
        n = gx.size
        return np.column_stack([gx.ravel() - low, gy.ravel() - low,
                                np.full(n, square), np.full(n, square)])

    @staticmethod
    def _tag_rects(cells, origin, bit, low) -> np.ndarray:
        """Black cells of one tag as (u, v, w, h) rectangles, merged along rows."""
        rects = []
        n = cells.shape[0]
        for r in range(n):
            y = origin[1] + (n - 1 - r) * bit - low
            c = 0
            while c < n:
                if cells[r, c]:
                    c += 1
                    continue
                start = c
                while c < n and not cells[r, c]:
                    c += 1
                rects.append([origin[0] + start * bit - low, y, (c - start) * bit, bit])
        return np.array(rects).reshape(-1, 4)


def aprilgrid_corner_positions(spec: AprilGridSpec) -> np.ndarray:
    """(4T, 3) AprilGrid corners, row = 4*tag_id + corner; see AprilGridSpec."""
    return spec.corner_positions()
