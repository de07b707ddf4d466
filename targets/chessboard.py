"""Chessboard corners via cv2.findChessboardCornersSB, numbered as the spec numbers them.

Ids are row-major (id = row * cols + col, cols x rows INNER corners), in the spec's frame:
the outer square beyond corner 0 is black.  OpenCV may start its list at either end of the
board (a 180-degree turn); when cols + rows is odd the two ends differ in colour and the order
is fixed from the image (the square beyond corner 0 must be the dark one).  When cols + rows
is even the board is symmetric and OpenCV's order is kept (`orientation_known` is False).
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import cv2
import numpy as np

from rigcal.targets.apriltag import as_grey_u8

DETECTOR_VERSION = "1"


@dataclasses.dataclass(frozen=True)
class ChessboardOptions:
    """findChessboardCornersSB flags: normalize, exhaustive search, accuracy (upsampled)."""

    normalize_image: bool = True
    exhaustive: bool = True
    accuracy: bool = True

    def flags(self) -> int:
        return ((cv2.CALIB_CB_NORMALIZE_IMAGE if self.normalize_image else 0)
                | (cv2.CALIB_CB_EXHAUSTIVE if self.exhaustive else 0)
                | (cv2.CALIB_CB_ACCURACY if self.accuracy else 0))

    def as_json(self) -> dict:
        return dataclasses.asdict(self)


class ChessboardCorners(NamedTuple):
    """Corners of one image: ids (M,) row-major, pixels (M, 2); M = 0 or cols*rows."""

    ids: np.ndarray
    pixels: np.ndarray
    orientation_known: bool


def _corner_0_square_is_dark(grey: np.ndarray, pixels: np.ndarray, cols: int) -> bool:
    """Are the squares on corner 0's diagonal (outer (0, 0) and (1, 1)) darker than the two
    on its other diagonal?  Spec: outer square (0, 0) is black."""
    u, v = pixels[1] - pixels[0], pixels[cols] - pixels[0]   # along a row, down a column
    centres = pixels[0] + 0.5 * np.array([[-1, -1], [1, 1], [1, -1], [-1, 1]]) @ np.stack([u, v])
    h, w = grey.shape
    xy = np.rint(centres).astype(int)
    values = grey[np.clip(xy[:, 1], 0, h - 1), np.clip(xy[:, 0], 0, w - 1)].astype(float)
    return values[0] + values[1] < values[2] + values[3]


def detect_chessboard(image: np.ndarray, *, cols: int, rows: int,
                      options: ChessboardOptions = ChessboardOptions()) -> ChessboardCorners:
    """All cols x rows inner corners, or none (M = 0): findChessboardCornersSB is all-or-nothing.

    image (H, W) or (H, W, 3).  Returns ChessboardCorners (pixels: (0, 0) = centre of the
    top-left pixel, OpenCV's convention).
    """
    if not (isinstance(cols, int) and isinstance(rows, int)) or cols < 2 or rows < 2:
        raise ValueError(f"cols and rows must be integers >= 2, got {cols!r}, {rows!r}")
    grey = as_grey_u8(image)
    found, corners = cv2.findChessboardCornersSB(grey, (cols, rows), flags=options.flags())
    if not found or corners is None or len(corners) != cols * rows:
        return ChessboardCorners(np.zeros(0, int), np.zeros((0, 2)), False)
    pixels = corners.reshape(-1, 2).astype(float)
    orientation_known = (cols + rows) % 2 == 1
    if orientation_known and not _corner_0_square_is_dark(grey, pixels, cols):
        pixels = pixels[::-1].copy()   # OpenCV started at the far end: turn the numbering
    return ChessboardCorners(np.arange(cols * rows), pixels, orientation_known)
