"""mrcal's corners.vnl, as mrcal-calibrate-cameras reads it.

`# filename x y level`: width_n*height_n rows per image, or one row with x = '-' for an
image without the board; level '-' or < 0 marks a missing corner.  The board frame is
mrcal's: point (i, j) at (i * spacing, j * spacing, 0), i along the width, points in
row-major order (index j * width_n + i).
"""
from __future__ import annotations

import fnmatch
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np

from rigcal.errors import FileFormatError, InputError


class MrcalCorners(NamedTuple):
    """Board observations per camera.

    pixels       (C, M, P, 2), NaN = missing; M = the most images any camera has
    image_names  C lists of file names, sorted: position j of camera c is image_names[c][j]
    """

    pixels: np.ndarray
    image_names: list[list[str]]


def board_points(*, spacing: float, width_n: int, height_n: int) -> np.ndarray:
    """(width_n * height_n, 3) mrcal board points, metres."""
    i, j = np.meshgrid(np.arange(width_n), np.arange(height_n))
    count = width_n * height_n
    return np.stack([i.ravel() * spacing, j.ravel() * spacing, np.zeros(count)], axis=1)


def _rows_per_image(path: Path) -> dict[str, list[tuple[float, float]]]:
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror}", source=str(path)) from None
    per_image: dict[str, list[tuple[float, float]]] = {}
    for number, line in enumerate(lines, 1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) not in (3, 4):
            raise FileFormatError("expected 'filename x y [level]'", source=str(path),
                                  line=number)
        rows = per_image.setdefault(fields[0], [])
        try:
            missing = fields[1] == "-" or (len(fields) == 4 and (fields[3] == "-" or
                                                                 float(fields[3]) < 0))
            rows.append((np.nan, np.nan) if missing else (float(fields[1]), float(fields[2])))
        except ValueError:
            raise FileFormatError(f"not numbers: {' '.join(fields[1:])}", source=str(path),
                                  line=number) from None
    return per_image


def read_mrcal_corners(path: str | Path, *, globs: Sequence[str], width_n: int,
                       height_n: int) -> MrcalCorners:
    """The boards of corners.vnl; one glob per camera selects its images (positions are
    matched across cameras by the order of the sorted file names)."""
    path = Path(path)
    per_image = _rows_per_image(path)
    count = width_n * height_n
    cameras = [sorted(name for name in per_image if fnmatch.fnmatch(name, g)) for g in globs]
    for glob, names in zip(globs, cameras):
        if not names:
            raise InputError(f"matches no image of {path}", source=f"glob {glob!r}")
    pixels = np.full((len(globs), max(len(n) for n in cameras), count, 2), np.nan)
    for c, names in enumerate(cameras):
        for j, name in enumerate(names):
            rows = per_image[name]
            if len(rows) == count:
                pixels[c, j] = rows
            elif len(rows) != 1:
                raise FileFormatError(f"image {name} has {len(rows)} rows; the board has "
                                      f"{count} ({width_n}x{height_n})", source=str(path))
    return MrcalCorners(pixels, cameras)
