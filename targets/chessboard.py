"""Chessboard corners via cv2.findChessboardCornersSB, numbered as the spec numbers them.

Ids are row-major (id = row * cols + col, cols x rows INNER corners), in the spec's frame:
the outer square beyond corner 0 is black.  OpenCV may start its list at either end of the
board (a 180-degree turn); when cols + rows is odd the two ends differ in colour and the order
is fixed from the image (the square beyond corner 0 must be the dark one).  When cols + rows
is even the board is symmetric and OpenCV's order is kept (`orientation_known` is False).

findChessboardCornersSB also "finds" cols x rows corners in images of other targets (a disk
grid: corners on the gaps between disks) or on a chessboard larger than the spec (a sub-board,
ids then shifted).  Its result is therefore verified against the chessboard pattern: the
(cols + 1) x (rows + 1) squares around the corners (the border ones extrapolated by one corner
step) must alternate dark / light, and the ring of squares beyond the border squares must not
continue the alternation on any side (a board printed for the spec has a plain margin there).
A result that fails is returned empty with `problem` saying why.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import cv2
import numpy as np

from rigcal.targets.apriltag_passes import as_grey_u8

DETECTOR_VERSION = "2"


#: cv2's RNG seed set before every findChessboardCornersSB search: its result varies with
#: the RNG's state otherwise (on BoofCV's circle grid it "finds" a chessboard, or not,
#: depending on what ran before in the process).
SB_SEED = 0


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
    """Corners of one image: ids (M,) row-major, pixels (M, 2); M = 0 or cols*rows.
    problem: "" when found (or when SB found nothing); else why SB's corners were refused."""

    ids: np.ndarray
    pixels: np.ndarray
    orientation_known: bool
    problem: str = ""


# A found board's squares, dark and light classes split at the midpoint of the medians of
# the two parities' square means; then each square is sampled on a 3 x 3 lattice reaching
# 0.2 of a side from its corners.  Real boards put >= 94% of the samples in their square's
# class (OpenCV's stereo sample and BoofCV's Sony chessboard, blur and border squares
# extrapolated past the board included), SB's corners on disk grids (a disk grid is a
# 45-degree chessboard of round squares: its square means alternate, but not the samples near
# the corners) and on sub-boards <= 78%.
MIN_PATTERN_FRACTION = 0.85
# Dark and light medians closer than this (grey levels of 255) are no pattern at all (real
# boards: >= 140).
MIN_CONTRAST_GREY = 10.0
# A side of the ring beyond the border squares "continues the board" when at least this
# fraction of its (>= MIN_RING_SQUARES in-image) squares alternate in phase with the board
# (real boards' margins and backgrounds, 38 images: <= 0.86 = 6 of 7; a 7x5 spec on a 9x6
# board: 1.0).
CONTINUES_FRACTION = 0.9
MIN_RING_SQUARES = 4
# Where a square is sampled, in units of its sides from its centre (see MIN_PATTERN_FRACTION).
_SAMPLE_OFFSETS = np.array([-0.3, 0.0, 0.3])


def _extend_grid(grid: np.ndarray) -> np.ndarray:
    """(R, C, 2) corner grid -> (R + 2, C + 2, 2): one more corner on every side, by linear
    extrapolation of the neighbouring corner step."""
    rows, cols = grid.shape[:2]
    out = np.empty((rows + 2, cols + 2, 2))
    out[1:-1, 1:-1] = grid
    out[0, 1:-1], out[-1, 1:-1] = 2 * grid[0] - grid[1], 2 * grid[-1] - grid[-2]
    out[:, 0], out[:, -1] = 2 * out[:, 1] - out[:, 2], 2 * out[:, -2] - out[:, -3]
    return out


def _square_samples(grey: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Grey levels on a 3 x 3 lattice (_SAMPLE_OFFSETS) in each square of an (R, C, 2) corner
    grid -> (R - 1, C - 1, 9); NaN for samples outside the image."""
    centres = 0.25 * (corners[:-1, :-1] + corners[1:, :-1] + corners[:-1, 1:] + corners[1:, 1:])
    along_row = 0.5 * (corners[:-1, 1:] - corners[:-1, :-1] + corners[1:, 1:] - corners[1:, :-1])
    down_col = 0.5 * (corners[1:, :-1] - corners[:-1, :-1] + corners[1:, 1:] - corners[:-1, 1:])
    a, b = (g.ravel() for g in np.meshgrid(_SAMPLE_OFFSETS, _SAMPLE_OFFSETS))
    samples = (centres[..., None, :] + a[:, None] * along_row[..., None, :]
               + b[:, None] * down_col[..., None, :])          # (R-1, C-1, 9, 2)
    h, w = grey.shape
    inside = np.all((samples >= 0) & (samples <= [w - 1, h - 1]), axis=-1)
    flat = samples.reshape(-1, 2).astype(np.float32)
    values = cv2.remap(grey.astype(np.float32), flat[:, :1], flat[:, 1:], cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE).reshape(samples.shape[:-1])
    return np.where(inside, values, np.nan)


def _square_means(samples: np.ndarray) -> np.ndarray:
    """(R, C, 9) samples -> (R, C) means; NaN for a square with a sample off the image."""
    return samples.mean(axis=-1)


class _Pattern(NamedTuple):
    """Dark / light classes of a board's squares: threshold grey level, which parity of
    (row + col) is dark, and the fraction of squares in their parity's class."""

    threshold: float
    contrast: float
    dark_parity: int
    fraction: float
    num_squares: int


def _parity(shape: tuple[int, int]) -> np.ndarray:
    rows, cols = np.indices(shape)
    return (rows + cols) % 2


def _in_class(means: np.ndarray, parity: np.ndarray, pattern: _Pattern) -> np.ndarray:
    """Does each value (a square's mean or sample) fall in its parity's class?  (NaN: False.)"""
    dark = means < pattern.threshold
    return np.where(parity == pattern.dark_parity, dark, ~dark & ~np.isnan(means))


def _board_pattern(samples: np.ndarray) -> _Pattern:
    """The dark / light classes of a board's squares from their samples (R, C, 9)."""
    means = _square_means(samples)
    parity, valid = _parity(means.shape), ~np.isnan(means)
    medians = [np.median(means[valid & (parity == k)]) for k in (0, 1)]
    dark_parity = int(medians[1] < medians[0])
    pattern = _Pattern(0.5 * sum(medians), abs(medians[0] - medians[1]), dark_parity, 0.0,
                       int(valid.sum()))
    in_class = _in_class(samples, parity[..., None], pattern)
    fraction = in_class[~np.isnan(samples)].mean()
    return pattern._replace(fraction=float(fraction))


def _continued_sides(grey: np.ndarray, corners: np.ndarray, pattern: _Pattern) -> list[str]:
    """The sides ("top", "bottom", "left", "right", in image-of-the-grid terms) beyond which
    the ring of squares outside the border squares alternates in phase with the board."""
    ring = _square_means(_square_samples(grey, _extend_grid(corners)))  # the board inside
    in_class = _in_class(ring, _parity(ring.shape), pattern)
    valid = ~np.isnan(ring)
    # Each side without its two end squares: those are extrapolated furthest (two corner
    # steps along both grid directions) and straddle the board's corner under perspective.
    sides = {"first row": np.s_[0, 2:-2], "last row": np.s_[-1, 2:-2],
             "first column": np.s_[2:-2, 0], "last column": np.s_[2:-2, -1]}
    return [name for name, side in sides.items()
            if valid[side].sum() >= MIN_RING_SQUARES
            and in_class[side][valid[side]].mean() >= CONTINUES_FRACTION]


def _verify_pattern(grey: np.ndarray, pixels: np.ndarray, cols: int,
                    rows: int) -> tuple[_Pattern, str]:
    """(the board's pattern, "" or why pixels (cols*rows, 2) are not this chessboard)."""
    corners = _extend_grid(pixels.reshape(rows, cols, 2))      # border squares' outer corners
    pattern = _board_pattern(_square_samples(grey, corners))
    found = f"findChessboardCornersSB found {cols}x{rows} corners, but"
    if pattern.contrast < MIN_CONTRAST_GREY or pattern.fraction < MIN_PATTERN_FRACTION:
        return pattern, (f"{found} the {pattern.num_squares} squares around them do not "
                         f"alternate dark/light ({100 * pattern.fraction:.0f}% of their samples "
                         f"do, contrast "
                         f"{pattern.contrast:.0f} grey levels): not a chessboard, or the wrong "
                         "target")
    continued = _continued_sides(grey, corners, pattern)
    if continued:
        return pattern, (f"{found} the board continues beyond its {' and '.join(continued)} "
                         f"of squares: wrong target, the chessboard has more than {cols}x{rows} "
                         "inner corners")
    return pattern, ""


def detect_chessboard(image: np.ndarray, *, cols: int, rows: int,
                      options: ChessboardOptions = ChessboardOptions()) -> ChessboardCorners:
    """All cols x rows inner corners, or none (M = 0): findChessboardCornersSB is all-or-nothing,
    and its result is refused (M = 0, `problem` says why) when the squares around the corners
    are not a cols x rows chessboard (module docstring).

    image (H, W) or (H, W, 3).  Returns ChessboardCorners (pixels: (0, 0) = centre of the
    top-left pixel, OpenCV's convention).
    """
    if not (isinstance(cols, int) and isinstance(rows, int)) or cols < 3 or rows < 3:
        raise ValueError(f"cols and rows must be integers >= 3 (findChessboardCornersSB's "
                         f"minimum), got {cols!r}, {rows!r}")
    grey = as_grey_u8(image)
    cv2.setRNGSeed(SB_SEED)          # SB's search draws from cv2's RNG: one image, one answer
    found, corners = cv2.findChessboardCornersSB(grey, (cols, rows), flags=options.flags())
    if not found or corners is None or len(corners) != cols * rows:
        return ChessboardCorners(np.zeros(0, int), np.zeros((0, 2)), False)
    pixels = corners.reshape(-1, 2).astype(float)
    pattern, problem = _verify_pattern(grey, pixels, cols, rows)
    if problem:
        return ChessboardCorners(np.zeros(0, int), np.zeros((0, 2)), False, problem)
    orientation_known = (cols + rows) % 2 == 1
    # Spec: the outer square beyond corner 0, square (0, 0), is dark, so dark squares have an
    # even row + col.  When cols + rows is odd, OpenCV's turned order flips that parity.
    if orientation_known and pattern.dark_parity != 0:
        pixels = pixels[::-1].copy()   # OpenCV started at the far end: turn the numbering
    return ChessboardCorners(np.arange(cols * rows), pixels, orientation_known)
