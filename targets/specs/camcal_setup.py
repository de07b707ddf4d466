"""CamCal setup files (manual §4.4) and the kind `camcal_setup` that reads one.

camcal_setup: a CamCal setup file (`file`, relative to the YAML; `units`, default mm):
type 0 = points, type 1 = circles (centre + two semi-axes); see read_camcal_setup.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from rigcal.errors import FileFormatError, InputError
from rigcal.fileio import read_text
from rigcal.targets.specs.base import (UNITS, Circles, Surface, TargetSpec, board,
                                       ellipse_albedo)
from rigcal.targets.specs.fields import (MAX_GRID_SIDE, MAX_LENGTH_M, REQUIRED, Field,
                                         parse_text, shown)


@dataclasses.dataclass(frozen=True)
class CamcalSetup:
    """A parsed CamCal setup file (manual §4.4), lengths converted to metres.

    setup_type 0 (points) or 1 (circles); grid_cols, grid_rows, num_grids from the
    header; points (N, 3); axis_u, axis_v (N, 3) semi-axes (None for type 0).
    """

    setup_type: int
    grid_cols: int
    grid_rows: int
    num_grids: int
    points: np.ndarray
    axis_u: np.ndarray | None
    axis_v: np.ndarray | None


def _numbers(line: str, count: int, source: str, line_no: int, what: str) -> list[float]:
    parts = line.split()
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise FileFormatError(f"{what}: expected {count} numbers, got {shown(line.strip())}",
                              source=source, line=line_no) from None
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise FileFormatError(f"{what}: expected {count} finite numbers, got "
                              f"{shown(line.strip())}", source=source, line=line_no)
    return values


def _setup_header(header: str, source: str, line_no: int) -> tuple[int, int, int, int]:
    """(type, grid cols, grid rows, number of grids) of a setup file's first line."""
    values = _numbers(header, 4, source, line_no, "header <type> <cols> <rows> <grids>")
    if values[0] not in (0, 1) or any(v != int(v) or not 0 <= v <= MAX_GRID_SIDE
                                      for v in values):
        raise FileFormatError(f"header: type must be 0 or 1 and the sizes integers in "
                              f"0..{MAX_GRID_SIDE}, got {shown(header.strip())}", source=source,
                              line=line_no)
    setup_type, cols, rows, grids = (int(v) for v in values)
    return setup_type, cols, rows, grids


def _check_features(data: np.ndarray, feature_lines: list[int], source: str) -> None:
    """Feature vectors (K, V, 3) in metres: within MAX_LENGTH_M of the origin, no two
    features at the same place (a copied record would be matched twice)."""
    far = np.abs(data).max(axis=(1, 2)) > MAX_LENGTH_M
    if far.any():
        k = int(np.argmax(far))
        raise FileFormatError(f"feature {k + 1}: a coordinate beyond {MAX_LENGTH_M:g} m (check "
                              "the units)", source=source, line=feature_lines[k])
    _, first, counts = np.unique(data[:, 0], axis=0, return_index=True, return_counts=True)
    if np.any(counts > 1):
        k = int(np.sort(first[counts > 1])[0])
        again = int(np.flatnonzero(np.all(data[:, 0] == data[k, 0], axis=1))[1])
        raise FileFormatError(f"feature {again + 1} is at the same place as feature {k + 1} "
                              f"(line {feature_lines[k]})", source=source,
                              line=feature_lines[again])


def parse_camcal_setup(text: str, *, source: str = "<setup>", unit: float = 1e-3) -> CamcalSetup:
    """Parses a CamCal setup file's text (manual §4.4). `unit`: metres per file unit (mm).

    Layout: a header `<type> <grid cols> <grid rows> <number of grids>`, then per feature
    a label line `<circle #i>` / `<point #i>` (any single token, e.g. its index) followed
    by one line of 3 numbers (type 0: the point) or three (type 1: centre, first axis,
    second axis; the axes are read as semi-axis vectors). Blank lines are ignored.
    FileFormatError naming `source` and the line for anything else, for coordinates beyond
    MAX_LENGTH_M and for two features at the same place.
    """
    lines = [(i + 1, raw) for i, raw in enumerate(text.splitlines()) if raw.strip()]
    if not lines:
        raise FileFormatError("empty CamCal setup file", source=source)
    line_no, header = lines[0]
    setup_type, cols, rows, grids = _setup_header(header, source, line_no)
    vectors_per_feature = 1 if setup_type == 0 else 3
    record = 1 + vectors_per_feature
    body = lines[1:]
    if len(body) % record:
        raise FileFormatError(f"{len(body)} lines after the header are not whole records of "
                              f"{record} lines (label + {vectors_per_feature} vectors)",
                              source=source, line=body[-1][0] if body else line_no)
    data = np.array([[_numbers(raw, 3, source, n, f"feature {k // record + 1}")
                      for n, raw in body[k + 1:k + record]] for k in range(0, len(body), record)],
                    float).reshape(-1, vectors_per_feature, 3) * unit
    if len(data) == 0:
        raise FileFormatError("no features after the header", source=source, line=line_no)
    if cols * rows * grids not in (0, len(data)):
        raise FileFormatError(f"header announces {cols}x{rows}x{grids} features, the file has "
                              f"{len(data)}", source=source, line=line_no)
    _check_features(data, [body[k + 1][0] for k in range(0, len(body), record)], source)
    if setup_type == 0:
        return CamcalSetup(0, cols, rows, grids, data[:, 0], None, None)
    degenerate = np.linalg.norm(np.cross(data[:, 1], data[:, 2]), axis=-1) <= 0
    if np.any(degenerate):
        bad = int(np.argmax(degenerate))
        raise FileFormatError(f"circle {bad + 1}: its two axes are parallel or zero",
                              source=source, line=body[bad * record][0])
    return CamcalSetup(1, cols, rows, grids, data[:, 0], data[:, 1], data[:, 2])


def read_camcal_setup(path: str | Path, *, unit: float = 1e-3) -> CamcalSetup:
    """Reads a CamCal setup file (mm by default) into metres (rigcal.fileio.read_text:
    InputError naming the file when it cannot be read or is not UTF-8)."""
    return parse_camcal_setup(read_text(path, what="CamCal setup file"), source=str(path),
                              unit=unit)


def format_camcal_setup(spec: TargetSpec, *, unit: float = 1e-3) -> str:
    """CamCal setup-file text (type 1 for disk targets, type 0 otherwise), in mm by default."""
    points, circles = spec.points() / unit, spec.circles()
    cols, rows = getattr(spec, "cols", len(points)), getattr(spec, "rows", 1)
    grids = len(points) // (cols * rows) if len(points) % (cols * rows) == 0 else 1
    if cols * rows * grids != len(points):
        cols, rows, grids = len(points), 1, 1
    setup_type = 1 if circles is not None else 0
    out = [f"{setup_type} {cols} {rows} {grids}"]
    for i, p in enumerate(points):
        out.append(str(i + 1))
        vectors = [p] if circles is None else [p, circles.axis_u[i] / unit, circles.axis_v[i] / unit]
        out.extend(" ".join(f"{x:.6f}" for x in vec) for vec in vectors)
    return "\n".join(out) + "\n"


def _coplanar_groups(circles: Circles, tolerance: float) -> list[np.ndarray]:
    """Indices of circles grouped by their supporting plane (normal up to sign, offset)."""
    normals = circles.normals
    groups: list[list[int]] = []
    keys: list[tuple[np.ndarray, float]] = []
    for i, (n, c) in enumerate(zip(normals, circles.centres)):
        for key, group in zip(keys, groups):
            if abs(abs(key[0] @ n) - 1) < 1e-6 and abs(key[0] @ c - key[1]) < tolerance:
                group.append(i)
                break
        else:
            keys.append((n, float(n @ c)))
            groups.append([i])
    return [np.array(g) for g in groups]


@dataclasses.dataclass(frozen=True)
class CamcalSetupSpec(TargetSpec):
    """A target given by a CamCal setup file; `file` is relative to the YAML."""

    file: str = "setup.ex"
    units: str = "mm"
    name: str = "camcal_setup"
    base_dir: str = "."

    kind: ClassVar[str] = "camcal_setup"
    feature_type: ClassVar[str] = "disk"
    FIELDS: ClassVar[tuple[Field, ...]] = (Field("file", parse_text, REQUIRED), Field("name", parse_text, "camcal_setup"))

    def setup(self) -> CamcalSetup:
        path = Path(self.base_dir) / self.file
        if not path.is_file():
            raise InputError(f"CamCal setup file not found: {path}", field="file")
        return read_camcal_setup(path, unit=UNITS[self.units])

    def points(self) -> np.ndarray:
        return self.setup().points

    def circles(self) -> Circles | None:
        setup = self.setup()
        return None if setup.setup_type == 0 else Circles(setup.points, setup.axis_u, setup.axis_v)

    def fields(self) -> dict[str, Any]:
        return {**super().fields(), "units": self.units}

    def surfaces(self) -> tuple[Surface, ...]:
        """One surface per plane of circles (type-0 setups have nothing to draw)."""
        circles = self.circles()
        if circles is None:
            raise InputError("a type-0 CamCal setup (points only) has no drawable features",
                             field="file")
        result = []
        margin = float(np.max(circles.radii)) * 1.5
        for group in _coplanar_groups(circles, tolerance=1e-6 + 1e-3 * margin):
            result.append(self._plane_surface(circles, group, margin))
        return tuple(result)

    @staticmethod
    def _plane_surface(circles: Circles, group: np.ndarray, margin: float) -> Surface:
        u = circles.axis_u[group[0]] / np.linalg.norm(circles.axis_u[group[0]])
        normal = circles.normals[group[0]]
        v = np.cross(normal, u)
        centres = circles.centres[group]
        uv = np.column_stack([centres @ u, centres @ v])
        low = uv.min(axis=0) - margin
        size = uv.max(axis=0) + margin - low
        origin = low[0] * u + low[1] * v + (normal @ centres[0]) * normal
        # each circle (or ellipse) in surface coordinates: centre and semi-axes
        au = np.column_stack([circles.axis_u[group] @ u, circles.axis_u[group] @ v])
        av = np.column_stack([circles.axis_v[group] @ u, circles.axis_v[group] @ v])
        local = uv - low
        albedo = ellipse_albedo(local, au, av)
        disks = np.column_stack([local, circles.radii[group]])
        return board(origin, u, v, size, -normal, albedo, circles=disks)
