"""Files of `rigcal stratify`: vnl tables a user can write by hand, and outputs.

Inputs (vnl: a `# name name ...` header line, whitespace-separated rows, `#`
comments; labels are any words without spaces):

    tracks      # view point x y            pixels of point `point` in view `view` (int)
    segments    # view line x0 y0 x1 y1     an image segment of space line `line`
    directions  # line direction            lines sharing a direction are parallel
    orthogonal  # direction_a direction_b   two orthogonal directions
    anchors     # point X Y Z               known coordinates (m), optional

Outputs: `# point X Y Z` points, `# view p11 p12 ... p34` cameras, PLY points,
OBJ points and line segments, PNG top and side views.
"""
from __future__ import annotations

import math
import os
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np

from rigcal.errors import FileFormatError, InputError
from rigcal.fileio import atomic_writer
from rigcal.recon.stratified.upgrade import ImageLines

TRACK_COLUMNS = ("view", "point", "x", "y")
SEGMENT_COLUMNS = ("view", "line", "x0", "y0", "x1", "y1")
DIRECTION_COLUMNS = ("line", "direction")
ORTHOGONAL_COLUMNS = ("direction_a", "direction_b")
ANCHOR_COLUMNS = ("point", "X", "Y", "Z")
CAMERA_COLUMNS = ("view",) + tuple(f"p{r}{c}" for r in range(1, 4) for c in range(1, 5))


def read_table(path: str | os.PathLike, columns: Sequence[str]) -> list[tuple[int, list[str]]]:
    """Rows [(line number, fields in `columns` order)] of a vnl table; errors name the
    file and line."""
    path = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read ({getattr(exc, 'strerror', None) or exc})",
                         source=path) from None
    header, width, rows = None, 0, []
    expected = "# " + " ".join(columns)
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if stripped.startswith("#"):
            if header is None and not stripped.startswith(("##", "#!")):
                names = stripped[1:].split()
                missing = [c for c in columns if c not in names]
                if missing:
                    raise FileFormatError(f"header lacks {' '.join(missing)}; expected "
                                          f"'{expected}'", source=path, line=number)
                header, width = [names.index(c) for c in columns], len(names)
            continue
        stripped = stripped.split("#", 1)[0].strip()
        if not stripped:
            continue
        if header is None:
            raise FileFormatError(f"data before the header '{expected}'", source=path,
                                  line=number)
        fields = stripped.split()
        if len(fields) != width:
            raise FileFormatError(f"has {len(fields)} fields, the header {width}",
                                  source=path, line=number)
        rows.append((number, [fields[k] for k in header]))
    if header is None:
        raise FileFormatError(f"no header; expected '{expected}'", source=path)
    if not rows:
        raise FileFormatError("has no rows", source=path)
    return rows


def _number(text: str, path, number: int, field: str, kind=float):
    try:
        value = kind(text)
    except ValueError:
        raise FileFormatError(f"'{text}' is not {'an integer' if kind is int else 'a number'}",
                              source=str(path), line=number, field=field) from None
    if kind is float and not math.isfinite(value):
        raise FileFormatError("must be finite", source=str(path), line=number, field=field)
    if kind is int and value < 0:
        raise FileFormatError("must be >= 0", source=str(path), line=number, field=field)
    return value


class Tracks(NamedTuple):
    """pixels (V, N, 2) NaN = not seen; labels (N,) point labels in first-seen order."""

    pixels: np.ndarray
    labels: tuple


def read_tracks(path) -> Tracks:
    """`# view point x y` -> Tracks (views 0..max(view))."""
    rows = read_table(path, TRACK_COLUMNS)
    labels: dict[str, int] = {}
    entries = {}
    for number, (view, point, x, y) in rows:
        key = (_number(view, path, number, "view", int), labels.setdefault(point, len(labels)))
        if key in entries:
            raise FileFormatError(f"point {point!r} appears twice in view {key[0]}",
                                  source=str(path), line=number)
        entries[key] = (_number(x, path, number, "x"), _number(y, path, number, "y"))
    views = max(v for v, _ in entries) + 1
    pixels = np.full((views, len(labels), 2), np.nan)
    for (v, n), xy in entries.items():
        pixels[v, n] = xy
    return Tracks(pixels, tuple(labels))


class LineInput(NamedTuple):
    """Segments, directions and orthogonal pairs as index arrays with their labels.

    lines (ImageLines), line_labels (K,), line_direction (K,), direction_labels (D,),
    orthogonal (Q, 2) direction indices.
    """

    lines: ImageLines
    line_labels: tuple
    line_direction: np.ndarray
    direction_labels: tuple
    orthogonal: np.ndarray


def read_lines(segments_path, directions_path, orthogonal_path=None) -> LineInput:
    """The three line tables -> LineInput; every line needs a direction."""
    line_index: dict[str, int] = {}
    views, lines, segments = [], [], []
    for number, (view, line, *ends) in read_table(segments_path, SEGMENT_COLUMNS):
        views.append(_number(view, segments_path, number, "view", int))
        lines.append(line_index.setdefault(line, len(line_index)))
        segments.append([_number(e, segments_path, number, name)
                         for e, name in zip(ends, SEGMENT_COLUMNS[2:])])
    direction_index: dict[str, int] = {}
    assigned = {}
    for number, (line, direction) in read_table(directions_path, DIRECTION_COLUMNS):
        if line not in line_index:
            raise FileFormatError(f"line {line!r} has no segment", source=str(directions_path),
                                  line=number, field="line")
        assigned[line_index[line]] = direction_index.setdefault(direction, len(direction_index))
    missing = [name for name, k in line_index.items() if k not in assigned]
    if missing:
        raise FileFormatError(f"no direction for line(s) {', '.join(missing[:5])}",
                              source=str(directions_path))
    pairs = []
    if orthogonal_path is not None:
        for number, (a, b) in read_table(orthogonal_path, ORTHOGONAL_COLUMNS):
            for name, value in (("direction_a", a), ("direction_b", b)):
                if value not in direction_index:
                    raise FileFormatError(f"unknown direction {value!r}",
                                          source=str(orthogonal_path), line=number, field=name)
            pairs.append((direction_index[a], direction_index[b]))
    return LineInput(ImageLines(np.array(views), np.array(lines), np.array(segments, float)),
                     tuple(line_index), np.array([assigned[k] for k in range(len(line_index))]),
                     tuple(direction_index), np.array(pairs, dtype=int).reshape(-1, 2))


def read_anchors(path, labels: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """`# point X Y Z` -> (track indices (A,), coordinates (A, 3)); labels: track labels."""
    index = {label: k for k, label in enumerate(labels)}
    tracks, xyz = [], []
    for number, (point, *values) in read_table(path, ANCHOR_COLUMNS):
        if point not in index:
            raise FileFormatError(f"point {point!r} is not in the tracks", source=str(path),
                                  line=number, field="point")
        tracks.append(index[point])
        xyz.append([_number(v, path, number, name) for v, name in zip(values, "XYZ")])
    return np.array(tracks, dtype=int), np.array(xyz, dtype=float)


def write_points(path, labels: Sequence[str], points: np.ndarray, *, comment: str) -> None:
    """`# point X Y Z` (rows for finite points only; `## comment`), atomically."""
    with atomic_writer(path) as handle:
        handle.write("# " + " ".join(ANCHOR_COLUMNS) + "\n")
        handle.write(f"## {comment}\n")
        for label, xyz in zip(labels, points):
            if np.all(np.isfinite(xyz)):
                handle.write(f"{label} {xyz[0]:.9g} {xyz[1]:.9g} {xyz[2]:.9g}\n")


COVARIANCE_COLUMNS = ("point", "cXX", "cXY", "cXZ", "cYY", "cYZ", "cZZ")


def write_covariances(path, labels: Sequence[str], covariances: np.ndarray, *,
                      comment: str) -> None:
    """`# point cXX cXY cXZ cYY cYZ cZZ`: the upper triangle of each point's 3x3
    covariance (covariances (N, 3, 3); rows for finite ones only), atomically."""
    upper = np.triu_indices(3)
    with atomic_writer(path) as handle:
        handle.write("# " + " ".join(COVARIANCE_COLUMNS) + "\n")
        handle.write(f"## {comment}\n")
        for label, covariance in zip(labels, covariances):
            if np.all(np.isfinite(covariance)):
                handle.write(f"{label} " + " ".join(f"{v:.9g}" for v in covariance[upper])
                             + "\n")


def write_cameras(path, P: np.ndarray, *, comment: str) -> None:
    """`# view p11 ... p34` one 3x4 matrix per view (row-major), atomically."""
    with atomic_writer(path) as handle:
        handle.write("# " + " ".join(CAMERA_COLUMNS) + "\n")
        handle.write(f"## {comment}\n")
        for view, camera in enumerate(P):
            handle.write(f"{view} " + " ".join(f"{v:.12g}" for v in camera.ravel()) + "\n")


def read_cameras(path) -> np.ndarray:
    """`# view p11 ... p34` -> P (V, 3, 4), views 0..V-1 in any order."""
    rows = read_table(path, CAMERA_COLUMNS)
    cameras = {}
    for number, (view, *values) in rows:
        cameras[_number(view, path, number, "view", int)] = [
            _number(v, path, number, name) for v, name in zip(values, CAMERA_COLUMNS[1:])]
    if sorted(cameras) != list(range(len(cameras))):
        raise FileFormatError("views must be 0..V-1", source=str(path))
    return np.array([cameras[v] for v in range(len(cameras))]).reshape(-1, 3, 4)


def write_obj(path, points: np.ndarray, segments: np.ndarray) -> None:
    """Wavefront OBJ: finite points (N, 3) as vertices, segments (K, 2, 3) as lines."""
    points = points[np.all(np.isfinite(points), axis=1)]
    segments = segments[np.all(np.isfinite(segments), axis=(1, 2))]
    with atomic_writer(path) as handle:
        handle.write("# rigcal stratify: points and line segments\n")
        for xyz in np.vstack([points, segments.reshape(-1, 3)]):
            handle.write(f"v {xyz[0]:.9g} {xyz[1]:.9g} {xyz[2]:.9g}\n")
        for k in range(len(segments)):
            first = len(points) + 2 * k + 1
            handle.write(f"l {first} {first + 1}\n")


def write_views(path, points: np.ndarray, segments: np.ndarray, *, title: str) -> None:
    """PNG with a top view (X-Y) and a side view (X-Z), like seed 000 Figures 8-10."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    finite = points[np.all(np.isfinite(points), axis=1)]
    segments = segments[np.all(np.isfinite(segments), axis=(1, 2))]
    figure, axes = plt.subplots(1, 2, figsize=(11, 5))
    for ax, (a, b), name in zip(axes, [(0, 1), (0, 2)], ["top view (X-Y)", "side view (X-Z)"]):
        ax.plot(finite[:, a], finite[:, b], ".", markersize=3, color="tab:blue")
        for segment in segments:
            ax.plot(segment[:, a], segment[:, b], "-", color="tab:red", linewidth=1)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("XYZ"[a])
        ax.set_ylabel("XYZ"[b])
        ax.set_title(name)
    figure.suptitle(title)
    with atomic_writer(path, "wb") as handle:
        figure.savefig(handle, format="png", dpi=90)
    plt.close(figure)
