"""Inputs of the stratified pipeline from the VGG Model House geometry
(../shared/data/vgg-model-house-geometry: corners, line segments, their n-view
matches, and VGG's reference 3-D points and lines).

The parallel and orthogonal relations a user would state are read off VGG's
reference 3-D lines (directions within PARALLEL_DEG are one direction, pairs of
directions within ORTHOGONAL_DEG of 90 degrees are orthogonal): the
reconstruction itself never sees the reference coordinates.

VGG's world frame is left-handed relative to its cameras (det M < 0 with the
points at positive depth; tests/vgg_house_data.py found it too), and a
Euclidean reconstruction with oriented cameras is right-handed, so the loader
mirrors z of the reference points, lines and cameras (images unchanged).
"""
from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from rigcal.errors import InputError
from rigcal.recon.stratified.upgrade import ImageLines
from rigcal.recon.table import Table, read_array, read_table

VIEWS = 10
#: z mirror making VGG's frame right-handed (module doc).
MIRROR_Z = np.diag([1.0, 1.0, -1.0])
#: Reference lines within this angle are taken as parallel (deg).
PARALLEL_DEG = 10.0
#: Direction pairs within this angle of 90 degrees are taken as orthogonal (deg).
ORTHOGONAL_DEG = 6.0


class HouseInputs(NamedTuple):
    """pixels (10, N, 2) tracks; lines ImageLines; line_direction (K,); orthogonal (Q, 2);
    reference_points (N, 3) VGG's points; reference_P (10, 3, 4); direction_count."""

    pixels: np.ndarray
    lines: ImageLines
    line_direction: np.ndarray
    orthogonal: np.ndarray
    reference_points: np.ndarray
    reference_P: np.ndarray


def _index_table(path: Path) -> Table:
    """VGG's n-view matches (house.nview-*): one row per feature, its index in each of
    the 10 views' files or '*' (not seen)."""
    return read_table(path, [f"view {v}" for v in range(VIEWS)], header=False,
                      what="n-view matches")


def _indices(table: Table, sizes: list[int]) -> np.ndarray:
    """(R, 10) indices of an n-view table (-1: not seen), each within its view's file
    (sizes (10,) rows per view)."""
    return np.array([[-1 if table.text(row, column) == "*" else
                      table.integer(row, column, maximum=size - 1,
                                    meaning=f"view {v}'s file has {size} rows")
                      for v, (column, size) in enumerate(zip(table.columns, sizes))]
                     for row in table])


def _numbers(path: Path, columns: int, *, rows: int | None = None) -> np.ndarray:
    """(R, columns) finite numbers of a headerless VGG table (exactly `rows` rows if
    given)."""
    return read_array(path, [f"column {c + 1}" for c in range(columns)], header=False,
                      rows=rows, what="numbers")


def _directions(segments3d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Greedy clustering of 3-D line directions -> (line_direction (K,), orthogonal (Q, 2))."""
    d = segments3d[:, 3:] - segments3d[:, :3]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    labels = -np.ones(len(d), int)
    centres = []
    for k in range(len(d)):
        for c, centre in enumerate(centres):
            if abs(d[k] @ centre) > np.cos(np.radians(PARALLEL_DEG)):
                labels[k] = c
                break
        else:
            labels[k] = len(centres)
            centres.append(d[k])
    centres = np.array([np.linalg.svd(d[labels == c], full_matrices=False)[2][0]
                        for c in range(len(centres))])
    pairs = [(a, b) for a in range(len(centres)) for b in range(a + 1, len(centres))
             if abs(centres[a] @ centres[b]) < np.sin(np.radians(ORTHOGONAL_DEG))]
    return labels, np.array(pairs, dtype=int).reshape(-1, 2)


def load_house(shared_data: Path) -> HouseInputs:
    """Reads the folder (raises InputError if it is missing)."""
    root = Path(shared_data) / "vgg-model-house-geometry"
    if not root.is_dir():
        raise InputError("not found", source=str(root))
    corner_xy = [_numbers(root / f"2D/house.{v:03d}.corners", 2) for v in range(VIEWS)]
    image_lines = [_numbers(root / f"2D/house.{v:03d}.lines", 6)[:, :4] for v in range(VIEWS)]
    corners = _indices(_index_table(root / "2D/house.nview-corners"), list(map(len, corner_xy)))
    line_index = _indices(_index_table(root / "2D/house.nview-lines"),
                          list(map(len, image_lines)))
    pixels = np.full((VIEWS, len(corners), 2), np.nan)
    views, lines, segments = [], [], []
    for view in range(VIEWS):
        seen = corners[:, view] >= 0
        pixels[view, seen] = corner_xy[view][corners[seen, view]]
        for k in np.flatnonzero(line_index[:, view] >= 0):
            views.append(view)
            lines.append(k)
            segments.append(image_lines[view][line_index[k, view]])
    segments3d = _numbers(root / "3D/house.l3d", 6) @ np.kron(np.eye(2), MIRROR_Z)
    line_direction, orthogonal = _directions(segments3d)
    reference_P = np.stack([_numbers(root / f"3D/house.{v:03d}.P", 4, rows=3)
                            for v in range(VIEWS)])
    reference_P = reference_P @ np.diag([1.0, 1.0, -1.0, 1.0])
    return HouseInputs(pixels, ImageLines(np.array(views), np.array(lines),
                                          np.array(segments)),
                       line_direction, orthogonal,
                       _numbers(root / "3D/house.p3d", 3) @ MIRROR_Z, reference_P)
