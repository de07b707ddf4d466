"""mrcal's corners.vnl, as mrcal-calibrate-cameras reads it.

`# filename x y level`: width_n*height_n rows per image, or one row with x = y = '-' for
an image without the board; level '-' or < 0, or x or y < 0, marks a missing corner.
Anything else must be a finite number (nan, inf: an error naming the line).

The level is the decimation level the corner was found at (mrgingham's; no column = 0).
mrcal.compute_chessboard_corners (weight_column_kind='level', its default) gives the
corner the weight 1/2^int(level), and mrcal multiplies the corner's *residual* by it
(checked with mrcal.optimizer_callback: a weight of 0.5 halves that corner's x entries),
so its squared error is weighted by 1/4^int(level): a level-1 corner is taken to have twice
the pixel noise.  rigcal's weights multiply the squared error (calib.bundle.Observations:
1/sigma^2 up to a common factor), so the reader returns 1/4^int(level) — the same problem
as mrcal's.  The board
frame is mrcal's: point (i, j) at (i * spacing, j * spacing, 0), i along the width, points
in row-major order (index j * width_n + i).

Views are paired into positions as mrcal-calibrate-cameras pairs them
(mrcal.compute_chessboard_corners and mrcal.mapping_file_framenocameraindex, read in
Debian's mrcal 2.2): one glob per camera selects its images; within a camera's images that
have a board, the common prefix and suffix of their names are removed and the rest is the
frame number; the images of one frame number are one position.  Images without a board
take no part in that (they are left out), nor do images no glob matches.
"""
from __future__ import annotations

import fnmatch
import math
import os
import re
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np

from rigcal.errors import FileFormatError, InputError, listed
from rigcal.fileio import read_text


class MrcalCorners(NamedTuple):
    """Board observations per camera, paired into positions by frame number.

    pixels         (C, M, P, 2), NaN = missing; M = the frame numbers any camera has
    weights        (C, M, P) each corner's weight on its squared pixel error, 1/4^int(level)
                   (mrcal's 1/2^level on the residual, squared: see the module docstring);
                   NaN where the pixel is missing
    frame_keys     (M,) each position's frame key, as its first camera's image name writes
                   it ('01' for left01.jpg), sorted by number
    image_names    (C, M) the image of camera c at position j, as corners.vnl names it; ""
                   where camera c has no board at that frame
    without_board  images a glob matches that have no board ('- -' or fewer than
                   MIN_BOARD_CORNERS corners): left out, as mrcal leaves them out
    unmatched      images no glob matches: not used
    """

    pixels: np.ndarray
    frame_keys: tuple[str, ...]
    image_names: tuple[tuple[str, ...], ...]
    weights: np.ndarray
    without_board: tuple[str, ...] = ()
    unmatched: tuple[str, ...] = ()

    def notes(self, path) -> tuple[str, ...]:
        """One line per kind of image left out, for the user (empty when none is)."""
        lines = []
        if self.without_board:
            lines.append(f"left out {len(self.without_board)} image(s) of {path} without a "
                         f"board ('- -' or fewer than {MIN_BOARD_CORNERS} corners): "
                         + listed(self.without_board))
        if self.unmatched:
            lines.append(f"{len(self.unmatched)} image(s) of {path} match no glob and are "
                         "not used: " + listed(self.unmatched))
        return tuple(lines)


#: A view with fewer corners is left out, as mrcal-calibrate-cameras leaves out a board
#: with 3 valid corners or fewer (and rig.observations.MIN_POINTS_PER_VIEW agrees).
MIN_BOARD_CORNERS = 4
#: Largest --object-width-n / --object-height-n taken: mrcal boards have ~10-20 corners a
#: side, and the observations are a dense (C, M, width_n * height_n, 2) array.
MAX_BOARD_CORNERS = 1000
#: Largest --object-spacing taken (m): a larger one is a unit mistake (mm for m).
MAX_SPACING_M = 100.0
#: Largest decimation level taken: mrgingham's are 0..3 or so, and 0.25^MAX_LEVEL is still
#: a normal float (a level of 600 would make a weight of 0).
MAX_LEVEL = 64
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
    board=False for a row 'filename - -' (the one row of an image without the board);
    weight: level_weight of its level (NaN for a missing corner)."""

    line: int
    xy: tuple[float, float]
    board: bool
    weight: float = np.nan


def level_weight(level: float) -> float:
    """The weight on the squared pixel error of a corner found at decimation `level`
    (>= 0): mrcal's 1/2^int(level) on the residual, squared (module docstring)."""
    return 0.25 ** int(level)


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
    board's rows, a missing corner); level '-' or < 0, x < 0 or y < 0 (mrcal's rule) is a
    missing corner."""
    if "-" in fields[1:3]:
        if fields[1] != fields[2]:
            raise FileFormatError("x and y must both be numbers or both '-'", source=source,
                                  line=line)
        return _Row(line, (np.nan, np.nan), False)
    xy = (_number(fields[1], "x", source, line), _number(fields[2], "y", source, line))
    level = fields[3] if len(fields) == 4 else "0"
    if level == "-" or min(xy) < 0:
        return _Row(line, (np.nan, np.nan), True)
    level = _number(level, "level", source, line)
    if level < 0:
        return _Row(line, (np.nan, np.nan), True)
    if level > MAX_LEVEL:
        raise FileFormatError(f"level {fields[3]} is not a decimation level (0..{MAX_LEVEL}; "
                              "'-' or < 0 for a missing corner)", source=source, line=line)
    return _Row(line, xy, True, level_weight(level))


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
    """(count, 3) pixels and weight of one image's rows (a '- -' row among them a missing
    corner), None for an image without the board (its one row '- -')."""
    if len(rows) == 1 and not rows[0].board:
        return None
    if len(rows) != count:
        raise FileFormatError(f"image {name} has {len(rows)} rows; the board has {count} "
                              f"({board})", source=source, line=rows[0].line)
    return np.array([(*r.xy, r.weight) for r in rows])


# ------------------------------------------------------ mrcal's pairing of views --

def _canonical_name(name: str, folder: str) -> str:
    """The path mrcal-calibrate-cameras gives an image of corners.vnl: as written when it
    is absolute or names a file from here, else relative to the corners file's folder."""
    if not folder or os.path.isabs(name) or os.path.isfile(name):
        return os.path.normpath(name)
    return os.path.join(folder, name)


def glob_matches(canonical: str, glob: str) -> bool:
    """mrcal's test of an image against a camera's glob: fnmatch on the image's absolute
    path, a relative glob prefixed by '*/' (so it matches the end of the path, and its
    '*' may span folders)."""
    glob = os.path.normpath(glob)
    return fnmatch.fnmatch(os.path.abspath(canonical),
                           glob if glob.startswith("/") else "*/" + glob)


def _camera_of(canonical: dict[str, str], globs: Sequence[str], path: Path) -> dict[str, int]:
    """Image name -> index of the one glob that matches its canonical path (images no glob
    matches are not there); InputError naming both globs for an image two of them match
    (mrcal would silently take the first)."""
    camera: dict[str, int] = {}
    for name, canonical in canonical.items():
        owners = [c for c, glob in enumerate(globs) if glob_matches(canonical, glob)]
        if len(owners) > 1:
            raise InputError(
                f"image {name} of {path} is matched by globs {globs[owners[0]]!r} and "
                f"{globs[owners[1]]!r} (a relative glob is matched against the end of "
                f"{os.path.abspath(canonical)}): one camera per image",
                source=f"glob {globs[owners[1]]!r}")
        if owners:
            camera[name] = owners[0]
    return camera


def _common_ends(names: Sequence[str]) -> tuple[str, str]:
    """The longest prefix and the longest suffix all names share (they may overlap)."""
    prefix = os.path.commonprefix(list(names))
    suffix = os.path.commonprefix([n[::-1] for n in names])[::-1]
    return prefix, suffix


def frame_keys(names: Sequence[str], *, glob: str) -> list[str]:
    """The frame key of each of one camera's image names, as mrcal reads it: the names'
    common prefix and suffix removed, the rest must be digits; the digits of the prefix's
    end and the suffix's start complete it ('left01.jpg', 'left02.jpg' -> '01', '02').
    Positions pair images whose keys have the same number.  One name: key '0'.
    InputError naming the glob and the image whose rest is not a number."""
    if len(names) == 1:
        return ["0"]
    prefix, suffix = _common_ends(names)
    head = re.search(r"[0-9]*$", prefix).group()
    tail = re.match(r"[0-9]*", suffix).group()
    keys = []
    for name in names:
        middle = name[len(prefix):len(name) - len(suffix)]
        if not re.fullmatch(r"[0-9]+", middle):
            raise InputError(
                f"image {name} has no frame number: the images of this glob share "
                f"{prefix!r} and {suffix!r}, and the rest, {middle!r}, is not a number "
                "(mrcal pairs the cameras' images by that number: give one glob per camera)",
                source=f"glob {glob!r}")
        keys.append(head + middle + tail)
    return keys


def _camera_frames(names: list[str], canonical: dict[str, str], glob: str, *, cameras: int,
                   path: Path) -> dict[int, tuple[str, str]]:
    """Frame number -> (image name, frame key) of one camera's images with a board, keys
    read from their canonical paths (frame_keys).  With several cameras every glob needs
    two such images (a frame number is what varies between them); one camera falls back
    to the order of the file when the names have no frame number, as mrcal does.
    InputError for two images of one frame."""
    if not names:
        raise InputError(f"matches no image with a board in {path}", source=f"glob {glob!r}")
    if cameras > 1 and len(names) < 2:
        raise InputError(f"matches 1 image with a board in {path}; with several cameras "
                         "each glob needs 2 (the frame number is the part of their names "
                         "that varies)", source=f"glob {glob!r}")
    try:
        keys = frame_keys([canonical[n] for n in names], glob=glob)
    except InputError:
        if cameras > 1:
            raise
        keys = [str(k) for k in range(len(names))]
    frames: dict[int, tuple[str, str]] = {}
    for name, key in zip(names, keys):
        if int(key) in frames:
            raise InputError(f"images {frames[int(key)][0]} and {name} of {path} have the "
                             f"same frame number {int(key)}", source=f"glob {glob!r}")
        frames[int(key)] = (name, key)
    return frames


def read_mrcal_corners(path: str | Path, *, globs: Sequence[str], width_n: int,
                       height_n: int) -> MrcalCorners:
    """The boards of corners.vnl, paired into positions as mrcal-calibrate-cameras pairs
    them: each image goes to the camera whose glob matches it (glob_matches), images no
    glob matches are not used, images without a board (a '- -' row, or fewer than
    MIN_BOARD_CORNERS corners) are left out, and the images of one frame number
    (frame_keys) are one position, positions sorted by that number."""
    check_board(width_n=width_n, height_n=height_n)
    path = Path(path)
    per_image = _rows_per_image(path)
    count = width_n * height_n
    canonical = {name: _canonical_name(name, os.path.dirname(str(path))) for name in per_image}
    camera = _camera_of(canonical, globs, path)
    # Every image's rows are checked before the (C, M, P, 2) array is made.
    boards = {name: _board_pixels(name, per_image[name], count, f"{width_n}x{height_n}",
                                  str(path)) for name in camera}
    has_board = {name for name, b in boards.items()
                 if b is not None and np.isfinite(b[:, 0]).sum() >= MIN_BOARD_CORNERS}
    frames = []
    for c, glob in enumerate(globs):
        matched = [n for n in camera if camera[n] == c]
        if not matched:
            raise InputError(f"matches no image of {path}", source=f"glob {glob!r}")
        frames.append(_camera_frames([n for n in matched if n in has_board], canonical, glob,
                                     cameras=len(globs), path=path))
    numbers = sorted(set().union(*frames))
    keys: dict[int, str] = {}
    for frames_c in frames:  # a position is named by its first camera's digits
        for number, (_, key) in frames_c.items():
            keys.setdefault(number, key)
    pixels = np.full((len(globs), len(numbers), count, 3), np.nan)   # x, y, weight
    names = [["" for _ in numbers] for _ in globs]
    for c, frames_c in enumerate(frames):
        for j, number in enumerate(numbers):
            if number in frames_c:
                names[c][j] = frames_c[number][0]
                pixels[c, j] = boards[names[c][j]]
    return MrcalCorners(pixels[..., :2], tuple(keys[n] for n in numbers),
                        tuple(tuple(row) for row in names), pixels[..., 2],
                        tuple(sorted(n for n in camera if n not in has_board)),
                        tuple(sorted(n for n in per_image if n not in camera)))
