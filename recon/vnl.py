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
import os
from typing import Sequence

import numpy as np

from rigcal.errors import InputError
from rigcal.fileio import atomic_writer
from rigcal.recon.table import MISSING, Row, Table, read_table
from rigcal.recon.triangulate import PointEstimates, PointStatus

MATCHES_COLUMNS = ("camera", "point", "x", "y")
POINTS_COLUMNS = ("point", "X", "Y", "Z", "sx", "sy", "sz", "status")


@dataclasses.dataclass(frozen=True)
class MatchTable:
    """Matched pixels read from a vnl table.

    cameras      (V,) camera keys as written (names or indices), first-seen order
    points       (N,) point labels, first-seen order
    pixels       (V, N, 2) pixels; NaN where a camera does not observe the point
    source       the file read ("" when not read from a file)
    camera_lines (V,) the line of each camera's first row (for messages; () if unknown)
    """

    cameras: tuple[str, ...]
    points: tuple[str, ...]
    pixels: np.ndarray
    source: str = ""
    camera_lines: tuple[int, ...] = ()


def read_matches(path: str | os.PathLike) -> MatchTable:
    """Reads a `# camera point x y` table (see the module docstring; recon.table reads
    it).  Raises FileFormatError naming the file, line and column on a bad row, a
    duplicate observation or x and y not both given or both missing."""
    table = read_table(path, MATCHES_COLUMNS, what="matches")
    keys = [(table.text(row, "camera"), table.text(row, "point")) for row in table]
    table.check_unique(keys, ("camera", "point"))
    cameras: dict[str, int] = {}
    first_lines: list[int] = []
    points: dict[str, int] = {}
    observations: dict[tuple[int, int], tuple[float, float]] = {}
    for row, (camera, point) in zip(table, keys):
        if not _observed(table, row):
            continue
        if camera not in cameras:
            cameras[camera] = len(cameras)
            first_lines.append(row.line)
        observations[cameras[camera], points.setdefault(point, len(points))] = (
            table.number(row, "x"), table.number(row, "y"))
    if not observations:
        table.fail("every row is '-' (not observed): no matches")
    pixels = np.full((len(cameras), len(points), 2), np.nan)
    for (v, n), pixel in observations.items():
        pixels[v, n] = pixel
    return MatchTable(tuple(cameras), tuple(points), pixels, table.source, tuple(first_lines))


def _observed(table: Table, row: Row) -> bool:
    """False for a row with x and y '-' (vnlog's missing value: not seen)."""
    missing = [table.text(row, c) == MISSING for c in ("x", "y")]
    if any(missing) and not all(missing):
        table.fail("x and y must both be numbers or both '-' (not observed)", line=row.line,
                   column="y" if missing[1] else "x")
    return not missing[0]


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
