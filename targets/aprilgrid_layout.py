"""The AprilGrid as printed: its board plane and pitch, the pattern around each tag (the
template fit's `TagLayout`: the gap, Kalibr's corner squares, the neighbours' borders), Kalibr's
corner coordinates, and tag detections assembled into target points."""
from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np

from rigcal.targets.apriltag_passes import TagDetections
from rigcal.targets.apriltag_refine import PLAIN_TAG_MARGIN_CELLS, TagLayout, family_codes

# An AprilGrid's tags: half the gap (the other half belongs to the neighbour's fit), at most 2
# cells (the blur's reach; more surround adds pixels but no information).
GRID_MARGIN_GAP_FRACTION = 0.5
GRID_MAX_MARGIN_CELLS = 2.0


def board_plane(tag_corners: np.ndarray) -> np.ndarray | None:
    """(T, 4, 2) in-plane board coordinates of a planar grid at z = const, else None."""
    z = tag_corners[..., 2]
    if np.ptp(z) > 1e-9 * max(1.0, np.abs(tag_corners).max()):
        return None
    return tag_corners[..., :2]


def aprilgrid_layout(tag_corners: np.ndarray, *, family: str, black_border_bits: int,
                     corner_squares: bool = True) -> TagLayout | None:
    """The grid around each of its tags (values indexed by tag id), None if not planar.

    tag_corners (T, 4, 3) as for detect_aprilgrid.  Each tag's surround is painted from the
    grid itself: the gap, Kalibr's corner squares (squares of the gap's side at every tag
    corner, if corner_squares) and the neighbours' black borders.
    """
    tag_corners = np.asarray(tag_corners, float)
    return _aprilgrid_layout(tag_corners.tobytes(), tag_corners.shape, family,
                             black_border_bits, bool(corner_squares))


@functools.lru_cache(maxsize=8)
def _aprilgrid_layout(key: bytes, shape, family: str, black_border_bits: int,
                      corner_squares: bool) -> TagLayout | None:
    board = board_plane(np.frombuffer(key).reshape(shape))
    if board is None:
        return None
    codes = family_codes(family, black_border_bits)[:len(board)]
    cells = codes.shape[1]
    # Tag t's frame: top-left corner (libapriltag corner 3), one cell along u and along v.
    origin = board[:, 3]
    axes = np.stack([board[:, 2] - board[:, 3], board[:, 0] - board[:, 3]], axis=-1) / cells
    cell = np.linalg.norm(axes[:, :, 0], axis=1).mean()
    gap = _gap_cells(board, cells, cell)
    b = black_border_bits
    bounds = (np.concatenate([[-gap - b, -gap], np.arange(cells + 1.0),
                              [cells + gap, cells + gap + b]])
              if np.isfinite(gap) else np.arange(cells + 1.0))
    mids = np.concatenate([[bounds[0] - 0.5], 0.5 * (bounds[1:] + bounds[:-1]), [bounds[-1] + 0.5]])
    u, v = np.meshgrid(mids, mids)                                    # [v][u]
    samples = origin[:, None, None] + u[None, ..., None] * axes[:, None, None, :, 0] \
        + v[None, ..., None] * axes[:, None, None, :, 1]                # (T, I, I, 2) board
    values = _paint_grid(samples.reshape(-1, 2), origin, axes, codes, gap, corner_squares)
    margin = min(GRID_MARGIN_GAP_FRACTION * gap, GRID_MAX_MARGIN_CELLS) if np.isfinite(gap) \
        else PLAIN_TAG_MARGIN_CELLS
    return TagLayout(bounds, values.reshape(len(board), len(mids), len(mids)).astype(np.float32),
                     float(margin), cells)


def grid_pitch(board: np.ndarray) -> float:
    """Distance between neighbouring tags' centres on the board (T, 4, 2); a tag's side if
    the grid has one tag."""
    if len(board) < 2:
        return float(np.linalg.norm(board[:, 1] - board[:, 0], axis=1).mean())
    centres = board.mean(axis=1)
    spacing = np.linalg.norm(centres[:, None] - centres[None], axis=2)
    np.fill_diagonal(spacing, np.inf)
    return float(spacing.min())


def _gap_cells(board: np.ndarray, cells: int, cell: float) -> float:
    """The white gap between neighbouring tags, in cells (inf for a single tag)."""
    gap = grid_pitch(board) / cell - cells
    return gap if gap > 0 else np.inf


def _paint_grid(points: np.ndarray, origin: np.ndarray, axes: np.ndarray, codes: np.ndarray,
                gap: float, corner_squares: bool) -> np.ndarray:
    """Albedo (P,) of the grid at board points (P, 2): tag cells, corner squares, white."""
    cells = codes.shape[1]
    local = np.einsum("tij,ptj->pti", np.linalg.inv(axes), points[:, None] - origin[None])
    u, v = local[..., 0], local[..., 1]                               # (P, T) tag cells
    inside = (u >= 0) & (u < cells) & (v >= 0) & (v < cells)
    which = np.argmax(inside, axis=1)
    rows = np.arange(len(points))
    iu = np.clip(np.floor(u[rows, which]).astype(int), 0, cells - 1)
    iv = np.clip(np.floor(v[rows, which]).astype(int), 0, cells - 1)
    in_tag = inside.any(axis=1)
    value = np.where(in_tag, codes[which, iv, iu], 1.0)
    if corner_squares and np.isfinite(gap):
        beside_u = ((u >= -gap) & (u < 0)) | ((u >= cells) & (u < cells + gap))
        beside_v = ((v >= -gap) & (v < 0)) | ((v >= cells) & (v < cells + gap))
        value = np.where((beside_u & beside_v).any(axis=1) & ~in_tag, 0.0, value)
    return value


class GridPoints(NamedTuple):
    """Target points seen in one image (M points).

    ids        (M,) point ids, 4 * tag_id + corner
    pixels     (M, 2)
    points     (M, 3) target-frame coordinates (metres)
    """

    ids: np.ndarray
    pixels: np.ndarray
    points: np.ndarray


def assemble_aprilgrid(tags: TagDetections, tag_corners: np.ndarray) -> GridPoints:
    """Tag detections -> grid points, for a grid whose tag t has 3-D corners tag_corners[t].

    tag_corners (T, 4, 3): corner k of tag t in the target frame, k in libapriltag/Kalibr order.
    Tags with ids >= T (not on this grid) are ignored, so partial and mixed views work.
    """
    tag_corners = np.asarray(tag_corners, float)
    if tag_corners.ndim != 3 or tag_corners.shape[1:] != (4, 3):
        raise ValueError(f"tag_corners must have shape (T, 4, 3), got {tag_corners.shape}")
    on_grid = tags.ids < tag_corners.shape[0]
    ids = tags.ids[on_grid]
    point_ids = (4 * ids[:, None] + np.arange(4)[None, :]).reshape(-1)
    return GridPoints(point_ids, tags.corners[on_grid].reshape(-1, 2),
                      tag_corners[ids].reshape(-1, 3))


def kalibr_aprilgrid_corners(*, rows: int, cols: int, tag_size: float,
                             tag_spacing: float) -> np.ndarray:
    """(rows*cols, 4, 3) corners of Kalibr's AprilGrid (metres, z = 0).

    Kalibr's convention: tag id = row * cols + col, row 0 at the bottom; tag id 0's corner 0
    (bottom-left) is the origin, x to the right, y up; gap = tag_spacing * tag_size.
    A private stand-in for rigcal.targets.spec's AprilGrid until the two are reconciled.
    """
    pitch = tag_size * (1.0 + tag_spacing)
    row, col = np.divmod(np.arange(rows * cols), cols)
    origin = np.stack([col * pitch, row * pitch, np.zeros_like(col, float)], axis=-1)
    unit = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float) * tag_size
    return origin[:, None, :] + unit[None, :, :]
