"""mrcal's corners.vnl, as mrcal-calibrate-cameras reads it.

`# filename x y level`: width_n*height_n rows per image, or one row with x = y = '-' for
an image without the board; level '-' or < 0 marks a missing corner.  Anything else must be
a finite number (nan, inf: an error naming the line).  The board frame is
mrcal's: point (i, j) at (i * spacing, j * spacing, 0), i along the width, points in
row-major order (index j * width_n + i).
"""
from __future__ import annotations

import fnmatch
import math
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np

from rigcal.errors import FileFormatError, InputError
from rigcal.fileio import read_text


class MrcalCorners(NamedTuple):
    """Board observations per camera.

    pixels       (C, M, P, 2), NaN = missing; M = the most images any camera has
    image_names  C lists of file names, sorted: position j of camera c is image_names[c][j]
    """

    pixels: np.ndarray
    image_names: list[list[str]]


#: Largest --object-width-n / --object-height-n taken: mrcal boards have ~10-20 corners a
#: side, and the observations are a dense (C, M, width_n * height_n, 2) array.
MAX_BOARD_CORNERS = 1000
#: Largest --object-spacing taken (m): a larger one is a unit mistake (mm for m).
MAX_SPACING_M = 100.0
#: Largest --imagersize side taken (px).
MAX_IMAGER_SIDE_PX = 1 << 16


def check_board(*, width_n, height_n, spacing=None) -> None:
    """InputError naming the mrcal-calibrate-cameras option that is wrong: width_n and
    height_n integers in 2..MAX_BOARD_CORNERS, spacing (when given) a finite length in
    (0, MAX_SPACING_M] m.  A board of one row is a line: no calibration comes from it."""
    for argument, value in (("--object-width-n", width_n), ("--object-height-n", height_n)):
        if (isinstance(value, bool) or not isinstance(value, (int, np.integer))
                or not 2 <= value <= MAX_BOARD_CORNERS):
            raise InputError(f"must be a whole number of corners in 2..{MAX_BOARD_CORNERS}, "
                             f"got {value!r}", source=argument)
    if spacing is not None and not (isinstance(spacing, (int, float, np.floating))
                                    and math.isfinite(spacing) and 0 < spacing <= MAX_SPACING_M):
        raise InputError(f"must be the corner spacing in metres, > 0 and <= {MAX_SPACING_M:g}, "
                         f"got {spacing!r}", source="--object-spacing")


def check_imager_size(size) -> tuple[int, int]:
    """--imagersize W H as (width, height): positive integers up to MAX_IMAGER_SIDE_PX."""
    values = tuple(size)
    if len(values) != 2 or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool)
                                   and 0 < v <= MAX_IMAGER_SIDE_PX for v in values):
        raise InputError(f"must be W H in pixels (integers in 1..{MAX_IMAGER_SIDE_PX}), got "
                         f"{' '.join(map(str, values))}", source="--imagersize")
    return int(values[0]), int(values[1])


def board_points(*, spacing: float, width_n: int, height_n: int) -> np.ndarray:
    """(width_n * height_n, 3) mrcal board points, metres (options checked: check_board)."""
    check_board(width_n=width_n, height_n=height_n, spacing=spacing)
    i, j = np.meshgrid(np.arange(width_n), np.arange(height_n))
    count = width_n * height_n
    return np.stack([i.ravel() * spacing, j.ravel() * spacing, np.zeros(count)], axis=1)


class _Row(NamedTuple):
    """One row of corners.vnl: its line number, x, y (NaN for a missing corner), and
    board=False for a row 'filename - -' (the one row of an image without the board)."""

    line: int
    xy: tuple[float, float]
    board: bool


def _number(text: str, what: str, source: str, line: int) -> float:
    """A finite number; FileFormatError naming the line otherwise (mrcal marks a missing
    corner with '-', never with nan or inf)."""
    try:
        value = float(text)
    except ValueError:
        raise FileFormatError(f"{what} is not a number: {text!r}", source=source,
                              line=line) from None
    if not math.isfinite(value):
        raise FileFormatError(f"{what} {text!r} is not finite (mrcal marks a missing corner "
                              "with '-')", source=source, line=line)
    return value


def _parse_row(fields: list[str], source: str, line: int) -> _Row:
    """`filename x y [level]`: x = y = '-' is an image without the board (or, among a
    board's rows, a missing corner); level '-' or < 0 is a missing corner."""
    if "-" in fields[1:3]:
        if fields[1] != fields[2]:
            raise FileFormatError("x and y must both be numbers or both '-'", source=source,
                                  line=line)
        return _Row(line, (np.nan, np.nan), False)
    xy = (_number(fields[1], "x", source, line), _number(fields[2], "y", source, line))
    level = fields[3] if len(fields) == 4 else "0"
    if level == "-" or _number(level, "level", source, line) < 0:
        return _Row(line, (np.nan, np.nan), True)
    return _Row(line, xy, True)


def _rows_per_image(path: Path) -> dict[str, list[_Row]]:
    source = str(path)
    per_image: dict[str, list[_Row]] = {}
    for number, line in enumerate(read_text(path, what="mrcal corners.vnl").splitlines(), 1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) not in (3, 4):
            raise FileFormatError("expected 'filename x y [level]'", source=source, line=number)
        per_image.setdefault(fields[0], []).append(_parse_row(fields, source, number))
    return per_image


def _board_pixels(name: str, rows: list[_Row], count: int, board: str,
                  source: str) -> np.ndarray | None:
    """(count, 2) pixels of one image's rows (a '- -' row among them a missing corner),
    None for an image without the board (its one row '- -')."""
    if len(rows) == 1 and not rows[0].board:
        return None
    if len(rows) != count:
        raise FileFormatError(f"image {name} has {len(rows)} rows; the board has {count} "
                              f"({board})", source=source, line=rows[0].line)
    return np.array([r.xy for r in rows])


def _images_per_camera(per_image: dict, globs: Sequence[str], path: Path) -> list[list[str]]:
    """Sorted image names per camera glob; each glob matches some image, no image two globs."""
    cameras = [sorted(name for name in per_image if fnmatch.fnmatch(name, g)) for g in globs]
    owner: dict[str, str] = {}
    for glob, names in zip(globs, cameras):
        if not names:
            raise InputError(f"matches no image of {path}", source=f"glob {glob!r}")
        for name in names:
            if name in owner:
                raise InputError(f"image {name} of {path} is matched by globs {owner[name]!r} "
                                 f"and {glob!r}: one camera per image", source=f"glob {glob!r}")
            owner[name] = glob
    return cameras


def read_mrcal_corners(path: str | Path, *, globs: Sequence[str], width_n: int,
                       height_n: int) -> MrcalCorners:
    """The boards of corners.vnl; one glob per camera selects its images (positions are
    matched across cameras by the order of the sorted file names)."""
    check_board(width_n=width_n, height_n=height_n)
    path = Path(path)
    per_image = _rows_per_image(path)
    count = width_n * height_n
    cameras = _images_per_camera(per_image, globs, path)
    # Every image's rows are checked before the (C, M, P, 2) array is made.
    boards = [[_board_pixels(name, per_image[name], count, f"{width_n}x{height_n}", str(path))
               for name in names] for names in cameras]
    pixels = np.full((len(globs), max(len(n) for n in cameras), count, 2), np.nan)
    for c, images in enumerate(boards):
        for j, board in enumerate(images):
            if board is not None:
                pixels[c, j] = board
    return MrcalCorners(pixels, cameras)
