"""Plain vnl tables (mrcal's vnlog: a `# name name ...` header, then whitespace-
separated rows; `#` lines are comments) for sparse reconstruction.

Input, matched pixels, one observation per row (pixels, rigcal convention):
    # camera point x y
    left  p0 312.25 240.5
    right p0 280.75 240.1
`camera` is a rig camera's name or index; `point` any label without spaces;
x or y `-` (vnlog's missing value) means the camera does not see the point.

Output, one 3-D point per row (rig frame, metres; standard deviations, metres):
    # point X Y Z sx sy sz status
"""
from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from rigcal.errors import FileFormatError, InputError
from rigcal.fileio import atomic_writer
from rigcal.recon.triangulate import PointEstimates, PointStatus

MATCHES_COLUMNS = ("camera", "point", "x", "y")
POINTS_COLUMNS = ("point", "X", "Y", "Z", "sx", "sy", "sz", "status")


@dataclasses.dataclass(frozen=True)
class MatchTable:
    """Matched pixels read from a vnl table.

    cameras  (V,) camera keys as written (names or indices), first-seen order
    points   (N,) point labels, first-seen order
    pixels   (V, N, 2) pixels; NaN where a camera does not observe the point
    """

    cameras: tuple[str, ...]
    points: tuple[str, ...]
    pixels: np.ndarray


def _header(line: str, path: str, number: int, expected: Sequence[str]) -> list[int]:
    names = line.lstrip("#").split()
    missing = [c for c in expected if c not in names]
    if missing:
        raise FileFormatError(f"the header must name the columns {' '.join(expected)}; "
                              f"missing {' '.join(missing)}", source=path, line=number)
    return [names.index(c) for c in expected]


def _rows(path: str) -> tuple[list[int], list[tuple[int, list[str]]]]:
    try:
        lines = Path(path).read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read the table: {getattr(exc, 'strerror', None) or exc}",
                         source=path) from None
    columns, rows = None, []
    for number, line in enumerate(lines, start=1):
        stripped = line.strip()
        if not stripped or (stripped.startswith("#!") and columns is None):
            continue
        if stripped.startswith("#"):
            if columns is None and not stripped.startswith("##"):
                columns = (number, _header(stripped, path, number, MATCHES_COLUMNS),
                           len(stripped.lstrip("#").split()))
            continue
        if columns is None:
            raise FileFormatError("data before the '# camera point x y' header",
                                  source=path, line=number)
        fields = stripped.split()
        if len(fields) != columns[2]:
            raise FileFormatError(f"has {len(fields)} fields, the header {columns[2]}",
                                  source=path, line=number)
        rows.append((number, [fields[i] for i in columns[1]]))
    if columns is None:
        raise FileFormatError("no '# camera point x y' header", source=path)
    return columns[1], rows


def read_matches(path: str | os.PathLike) -> MatchTable:
    """Reads a `# camera point x y` table (see the module docstring).  Raises
    FileFormatError naming the file and line on a bad row or duplicate observation."""
    path = str(path)
    _, rows = _rows(path)
    cameras: dict[str, int] = {}
    points: dict[str, int] = {}
    observations: dict[tuple[int, int], tuple[float, float]] = {}
    for number, (camera, point, x, y) in rows:
        if "-" in (x, y):  # vnlog's missing value: this camera does not see the point
            continue
        try:
            pixel = (float(x), float(y))
        except ValueError:
            raise FileFormatError(f"x and y must be numbers, got {x!r} {y!r}",
                                  source=path, line=number) from None
        if not all(math.isfinite(v) for v in pixel):
            raise FileFormatError("x and y must be finite", source=path, line=number)
        key = (cameras.setdefault(camera, len(cameras)), points.setdefault(point, len(points)))
        if key in observations:
            raise FileFormatError(f"point {point!r} is given twice for camera {camera!r}",
                                  source=path, line=number)
        observations[key] = pixel
    if not observations:
        raise FileFormatError("the table has no rows", source=path)
    pixels = np.full((len(cameras), len(points), 2), np.nan)
    for (v, n), pixel in observations.items():
        pixels[v, n] = pixel
    return MatchTable(tuple(cameras), tuple(points), pixels)


def write_matches(path: str | os.PathLike, cameras: Sequence[str], points: Sequence[str],
                  pixels: np.ndarray) -> None:
    """Writes pixels (V, N, 2) (NaN = not observed) as a `# camera point x y` table."""
    with atomic_writer(path) as handle:
        handle.write("# " + " ".join(MATCHES_COLUMNS) + "\n")
        for v, camera in enumerate(cameras):
            for n, point in enumerate(points):
                if np.all(np.isfinite(pixels[v, n])):
                    handle.write(f"{camera} {point} {pixels[v, n, 0]:.6f} "
                                 f"{pixels[v, n, 1]:.6f}\n")


def write_points(path: str | os.PathLike, points: Sequence[str],
                 estimates: PointEstimates) -> None:
    """Writes `# point X Y Z sx sy sz status` (metres; `-` for undetermined values,
    vnlog's missing value; status as PointStatus labels), atomically."""
    if len(points) != len(estimates.points):
        raise InputError(f"has {len(points)} labels for {len(estimates.points)} points",
                         source="points")
    std = estimates.std

    def number(value: float) -> str:
        return f"{value:.6f}" if np.isfinite(value) else "-"

    def small(value: float) -> str:
        return f"{value:.3e}" if np.isfinite(value) else "-"

    with atomic_writer(path) as handle:
        handle.write("# " + " ".join(POINTS_COLUMNS) + "\n")
        handle.write("## rig frame, metres; sx sy sz: standard deviations (metres)\n")
        for n, label in enumerate(points):
            values = [number(v) for v in estimates.points[n]] + [small(v) for v in std[n]]
            handle.write(f"{label} {' '.join(values)} "
                         f"{PointStatus(estimates.status[n]).label}\n")
