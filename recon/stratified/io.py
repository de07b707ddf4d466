"""Files of `rigcal stratify`: vnl tables a user can write by hand, and outputs.

Inputs (vnl: a `# name name ...` header line, whitespace-separated rows, `#`
comments; labels are any words without spaces; read by recon.table.read_table,
re-exported here):

    tracks      # view point x y            pixels of point `point` in view `view` (int)
    segments    # view line x0 y0 x1 y1     an image segment of space line `line`
    directions  # line direction            lines sharing a direction are parallel
    orthogonal  # direction_a direction_b   two orthogonal directions
    anchors     # point X Y Z               known coordinates (m), optional

Outputs: `# point X Y Z` points, `# view p11 p12 ... p34` cameras, PLY points,
OBJ points and line segments, PNG top and side views, `# view point x y error_px
track` the observations judged outliers.
"""
from __future__ import annotations

import itertools
from typing import NamedTuple, Sequence

import numpy as np

from rigcal.fileio import atomic_writer
from rigcal.recon.stratified.upgrade import ImageLines
from rigcal.recon.table import MAX_INTEGER, Table, read_table

TRACK_COLUMNS = ("view", "point", "x", "y")
SEGMENT_COLUMNS = ("view", "line", "x0", "y0", "x1", "y1")
DIRECTION_COLUMNS = ("line", "direction")
ORTHOGONAL_COLUMNS = ("direction_a", "direction_b")
ANCHOR_COLUMNS = ("point", "X", "Y", "Z")
CAMERA_COLUMNS = ("view",) + tuple(f"p{r}{c}" for r in range(1, 4) for c in range(1, 5))


class Tracks(NamedTuple):
    """pixels (V, N, 2) NaN = not seen; labels (N,) point labels in first-seen order."""

    pixels: np.ndarray
    labels: tuple


def read_tracks(path) -> Tracks:
    """`# view point x y` -> Tracks (views 0..V-1, each with a row)."""
    table = read_table(path, TRACK_COLUMNS, what="tracks")
    views = [table.integer(row, "view") for row in table]
    labels = [table.text(row, "point") for row in table]
    table.check_unique(list(zip(views, labels)), ("view", "point"))
    _check_views(table, views)
    index = {label: k for k, label in enumerate(dict.fromkeys(labels))}  # first seen
    pixels = np.full((max(views) + 1, len(index), 2), np.nan)
    for row, view, label in zip(table, views, labels):
        pixels[view, index[label]] = (table.number(row, "x"), table.number(row, "y"))
    return Tracks(pixels, tuple(index))


def _check_views(table: Table, views: list[int]) -> None:
    """Refuses views that are not 0..V-1 each with a row (a gap is a typo, and V sizes
    the arrays)."""
    present, last = set(views), max(views)
    if len(present) == last + 1:
        return
    # The first gaps are below len(present) + 5: no loop up to a huge view number.
    empty = list(itertools.islice((v for v in range(last) if v not in present), 5))
    table.fail(f"view {last} leaves view(s) {', '.join(map(str, empty))} without rows: "
               "views must be 0..V-1", line=table.rows[views.index(last)].line, column="view")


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


def read_lines(segments_path, directions_path, orthogonal_path=None, *,
               views: int | None = None) -> LineInput:
    """The three line tables -> LineInput; every line needs a direction.  views: the
    tracks' view count V (segments must then be in views 0..V-1)."""
    lines, line_index = _read_segments(segments_path, views)
    table = read_table(directions_path, DIRECTION_COLUMNS, what="directions")
    table.check_unique([table.text(row, "line") for row in table], ("line",))
    direction_index: dict[str, int] = {}
    assigned = {}
    for row in table:
        line, direction = row.fields
        if line not in line_index:
            table.fail(f"line {line!r} has no segment", line=row.line, column="line")
        assigned[line_index[line]] = direction_index.setdefault(direction, len(direction_index))
    missing = [name for name, k in line_index.items() if k not in assigned]
    if missing:
        table.fail(f"no direction for line(s) {', '.join(missing[:5])}")
    pairs = [] if orthogonal_path is None else _read_orthogonal(orthogonal_path,
                                                               direction_index)
    return LineInput(lines, tuple(line_index),
                     np.array([assigned[k] for k in range(len(line_index))]),
                     tuple(direction_index), np.array(pairs, dtype=int).reshape(-1, 2))


def _read_segments(path, views: int | None) -> tuple[ImageLines, dict[str, int]]:
    """`# view line x0 y0 x1 y1` -> (ImageLines, {line label: index}, first-seen order)."""
    table = read_table(path, SEGMENT_COLUMNS, what="segments")
    maximum = MAX_INTEGER if views is None else views - 1
    meaning = "" if views is None else f"the tracks have views 0..{views - 1}"
    view = [table.integer(row, "view", maximum=maximum, meaning=meaning) for row in table]
    labels = [table.text(row, "line") for row in table]
    table.check_unique(list(zip(view, labels)), ("view", "line"))
    line_index = {label: k for k, label in enumerate(dict.fromkeys(labels))}
    segments = np.array([[table.number(row, c) for c in SEGMENT_COLUMNS[2:]] for row in table])
    for row, (x0, y0, x1, y1) in zip(table, segments):
        if x0 == x1 and y0 == y1:  # no direction: the line through it is undefined
            table.fail("the segment has zero length (x0 y0 = x1 y1)", line=row.line,
                       column="x1")
    return ImageLines(np.array(view), np.array([line_index[k] for k in labels]),
                      segments), line_index


def _read_orthogonal(path, direction_index: dict[str, int]) -> list[tuple[int, int]]:
    """`# direction_a direction_b` -> direction index pairs (each unordered pair once)."""
    table = read_table(path, ORTHOGONAL_COLUMNS, what="orthogonal pairs")
    pairs = []
    for row in table:
        for column, value in zip(ORTHOGONAL_COLUMNS, row.fields):
            if value not in direction_index:
                table.fail(f"unknown direction {value!r} (the directions file names "
                           f"{', '.join(list(direction_index)[:8])})", line=row.line,
                           column=column)
        a, b = (direction_index[value] for value in row.fields)
        if a == b:
            table.fail(f"direction {row.fields[0]!r} cannot be orthogonal to itself",
                       line=row.line, column="direction_b")
        pairs.append((a, b))
    table.check_unique([tuple(sorted(row.fields)) for row in table], ORTHOGONAL_COLUMNS)
    return pairs


def read_anchors(path, labels: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """`# point X Y Z` -> (track indices (A,), coordinates (A, 3)); labels: track labels."""
    index = {label: k for k, label in enumerate(labels)}
    table = read_table(path, ANCHOR_COLUMNS, what="anchors")
    table.check_unique([table.text(row, "point") for row in table], ("point",))
    tracks, xyz = [], []
    for row in table:
        point = table.text(row, "point")
        if point not in index:
            table.fail(f"point {point!r} is not in the tracks", line=row.line, column="point")
        tracks.append(index[point])
        xyz.append([table.number(row, c) for c in "XYZ"])
    return np.array(tracks, dtype=int), np.array(xyz, dtype=float)


def write_points(path, labels: Sequence[str], points: np.ndarray, *, comment: str) -> None:
    """`# point X Y Z` (rows for finite points only; `## comment`), atomically."""
    with atomic_writer(path) as handle:
        handle.write("# " + " ".join(ANCHOR_COLUMNS) + "\n")
        handle.write(f"## {comment}\n")
        for label, xyz in zip(labels, points):
            if np.all(np.isfinite(xyz)):
                handle.write(f"{label} {xyz[0]:.9g} {xyz[1]:.9g} {xyz[2]:.9g}\n")


OUTLIER_COLUMNS = ("view", "point", "x", "y", "error_px", "track")


def write_outliers(path, labels: Sequence[str], pixels: np.ndarray, used: np.ndarray,
                   error_px: np.ndarray, *, comment: str) -> None:
    """`# view point x y error_px track`: one row per observation left out (pixels
    (V, N, 2) observed but not used (V, N)), its distance to its track's point
    (error_px (V, N); "-" when the track is dropped) and whether the track is
    "kept" (from its other observations) or "dropped", atomically."""
    seen = np.all(np.isfinite(pixels), axis=-1)
    kept_tracks = used.sum(axis=0) >= 2
    with atomic_writer(path) as handle:
        handle.write("# " + " ".join(OUTLIER_COLUMNS) + "\n")
        handle.write(f"## {comment}\n")
        for view, track in zip(*np.nonzero(seen & ~used)):
            error = error_px[view, track]
            x, y = pixels[view, track]
            handle.write(f"{view} {labels[track]} {x:.4f} {y:.4f} "
                         f"{f'{error:.4g}' if np.isfinite(error) else '-'} "
                         f"{'kept' if kept_tracks[track] else 'dropped'}\n")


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
    table = read_table(path, CAMERA_COLUMNS, what="cameras")
    views = [table.integer(row, "view") for row in table]
    table.check_unique(views, ("view",))
    _check_views(table, views)
    P = np.zeros((len(views), 12))
    for row, view in zip(table, views):
        P[view] = [table.number(row, c) for c in CAMERA_COLUMNS[1:]]
    return P.reshape(-1, 3, 4)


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
