"""ECoCheck corners: the chessboard's X-corners as a grid, the dots of its white squares
decoded, every corner named by the squares that decode alike, then located by rigcal's fit
of the board's printed pattern (squares and dots) around it.

1. Grid: cv2.findChessboardCornersSBWithMeta with CALIB_CB_LARGER finds the largest
   connected grid of X-corners, of any size from 3 x 3 up (SB_SEARCHES): a board cut by
   the image's edge or partly hidden is a smaller grid.  The grid is numbered right-handed in
   the image (its column axis turned clockwise gives its row axis, as the board's x and y
   are), so that only the 4 rotations of the board remain open.  Several boards: the found
   board is painted over and the search repeated, up to the spec's num_markers boards.
2. Decoding: every square of the grid with its 4 corners, whose quiet zone is light, is
   read through the homography of its corners: the dot grid's cells sampled at 5 points
   each and thresholded by Otsu's split of the square's samples (dots a few pixels wide blur
   to a light grey), a cell black when 3 of its samples are; targets/ecocheck_codec.decode
   names its (marker, cell) and how it is turned.  A decoded cell fixes the map from the
   grid's (row, col) to the board's corners.
3. Identification: the map that most decoded squares of the spec's marker give is the
   board's, when at least min_agreeing squares give it and it has at least
   DISAGREEMENT_MARGIN times the votes of any other map (misread squares).  Then every
   corner of the grid on the board gets its id; a grid the dots do not identify is refused
   for the view (PointSet.problem says why).  The dots fix the board's orientation:
   orientation_known is always True.
4. Sub-pixel: as for ChArUco (targets/charuco.py, step 3), the board's exact pattern over
   +-patch_half_squares around the corner — here squares and dots — warped by a homography
   (through the corner's 3 x 3 neighbours) and fitted to the grey levels, with the
   covariance of the fit; not cv2.cornerSubPix.  A fit that fails, moves more than
   max_shift_squares or explains too little drops its corner.
5. Growth: board corners beside located ones that the grid search left out (it often stops
   short of a partial view's edge) are predicted through their located neighbours and
   fitted as in step 4, while corners are added (`grow`).
"""
from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import numpy as np

from rigcal.targets import charuco
from rigcal.targets.apriltag_passes import as_grey_u8
from rigcal.targets.apriltag_refine import MIN_EXPLAINED_VARIANCE
from rigcal.targets.charuco import Identified, _apply, _homographies
from rigcal.targets.chessboard import SB_SEED
from rigcal.targets.detections import PointSet
from rigcal.targets.ecocheck_codec import decode
from rigcal.targets.specs.ecocheck import DOT_FRACTION, QUIET_FRACTION, ECoCheckSpec

DETECTOR_VERSION = "3"   # 3: charuco.refine_corners fits corners at the image edge
#: The winning map needs this many times the votes of any other (a misread square).
DISAGREEMENT_MARGIN = 4
#: A square is read only when its quiet zone is this much lighter than the black squares
#: beside it, in grey levels of 255.
MIN_CONTRAST_GREY = 20.0
#: The dots' threshold (Otsu's, per square: small dots blur to a light grey, 0.3 of the way
#: from white to black on the real trinocular rig) lies at least this fraction of the way.
MIN_DOT_DEPTH = 0.1


@dataclasses.dataclass(frozen=True)
class ECoCheckOptions:
    """How corners are found, identified and fitted (module docstring); lengths in squares.

    min_agreeing       decoded squares that must give the board's map
    patch_half_squares, max_shift_squares, min_explained, initial_blur_px, threads: the
                       sub-pixel fit's, as targets.charuco.CharucoOptions
    """

    min_agreeing: int = 2
    patch_half_squares: float = 0.5
    max_shift_squares: float = 0.25
    min_explained: float = MIN_EXPLAINED_VARIANCE
    initial_blur_px: float = 1.0
    threads: int = 1

    def as_json(self) -> dict:
        return dataclasses.asdict(self)


class Grid(NamedTuple):
    """A grid of X-corners: pixels (R, C, 2), row r + 1 below row r and column c + 1 right
    of column c in the board's sense (right-handed in the image)."""

    pixels: np.ndarray


class BoardMap(NamedTuple):
    """Grid (row, col) -> board corner (col, row) = offset + A @ (row, col): A (2, 2) int,
    offset (2,) int; marker the board's marker id; votes the squares that gave it."""

    A: np.ndarray
    offset: np.ndarray
    marker: int
    votes: int


# ----------------------------------------------------------------------------- 1. grids

#: findChessboardCornersSB's searches tried, in order, while the grid is smaller than the
#: board: (smallest grid, flags).  Each stops early at times (4 x 4 where another finds the
#: whole 13 x 9 of the real trinocular rig; 3 x 3 where another finds 6 x 6 on a render).
SB_SEARCHES = ((5, "LARGER EXHAUSTIVE NORMALIZE_IMAGE"),
               (5, "LARGER EXHAUSTIVE NORMALIZE_IMAGE ACCURACY"),
               (3, "LARGER EXHAUSTIVE NORMALIZE_IMAGE ACCURACY"),
               (3, "LARGER EXHAUSTIVE NORMALIZE_IMAGE"))


def _largest_grid(grey: np.ndarray, spec_corners: int):
    """(R, C, 2) pixels of the largest grid SB_SEARCHES find (the next search is tried
    while the grid is smaller than the board's spec_corners), or None."""
    import cv2
    best = None
    for smallest, names in SB_SEARCHES:
        flags = 0
        for name in names.split():
            flags |= getattr(cv2, f"CALIB_CB_{name}")
        cv2.setRNGSeed(SB_SEED)    # SB's search draws from cv2's RNG (3x3 to 6x6 else)
        found, corners, meta = cv2.findChessboardCornersSBWithMeta(
            grey, (smallest, smallest), flags)
        if found and corners is not None and meta is not None and len(corners) == meta.size \
                and (best is None or meta.size > best.shape[0] * best.shape[1]):
            best = corners.reshape(meta.shape[0], meta.shape[1], 2).astype(float)
        if best is not None and best.shape[0] * best.shape[1] >= spec_corners:
            break
    return best


def find_grids(grey: np.ndarray, spec: ECoCheckSpec, options: ECoCheckOptions) -> list[Grid]:
    """Up to spec.num_markers corner grids in grey (H, W) uint8 (module docstring, step 1)."""
    import cv2
    work = grey.copy()
    grids = []
    for _ in range(spec.num_markers):
        pixels = _largest_grid(work, len(spec.points()))
        if pixels is None:
            break
        grids.append(Grid(_right_handed(pixels)))
        hull = cv2.convexHull(_extend(pixels).reshape(-1, 1, 2).astype(np.float32))
        cv2.fillConvexPoly(work, hull.astype(np.int32), int(np.median(grey)))
    return grids


def _right_handed(pixels: np.ndarray) -> np.ndarray:
    """(R, C, 2) the grid with its rows reversed when its column axis turned clockwise is
    not its row axis (a mirrored numbering; the board is seen from its printed side)."""
    along, down = pixels[0, 1] - pixels[0, 0], pixels[1, 0] - pixels[0, 0]
    return pixels[::-1].copy() if along[0] * down[1] - along[1] * down[0] < 0 else pixels


def _extend(pixels: np.ndarray) -> np.ndarray:
    """(R + 2, C + 2, 2): one more corner on every side, by linear extrapolation."""
    out = np.pad(pixels, ((1, 1), (1, 1), (0, 0)))
    out[0, 1:-1], out[-1, 1:-1] = 2 * pixels[0] - pixels[1], 2 * pixels[-1] - pixels[-2]
    out[:, 0], out[:, -1] = 2 * out[:, 1] - out[:, 2], 2 * out[:, -2] - out[:, -3]
    return out


# ----------------------------------------------------------------------------- 2. decoding

def _square_homographies(pixels: np.ndarray) -> np.ndarray:
    """(R - 1, C - 1, 3, 3) maps from a square's unit coordinates (u right, v down) to the
    image, through its 4 corners."""
    quads = np.stack([pixels[:-1, :-1], pixels[:-1, 1:], pixels[1:, 1:], pixels[1:, :-1]], 2)
    unit = np.array([[0.0, 0.0], [1, 0], [1, 1], [0, 1]])
    flat = quads.reshape(-1, 4, 2)
    H = _homographies(np.broadcast_to(unit, flat.shape), flat, np.ones(flat.shape[:2]))
    return H.reshape(quads.shape[:2] + (3, 3))


def _sample(grey: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(...) bilinear grey levels at pixels (..., 2); NaN off the image."""
    import cv2
    h, w = grey.shape
    flat = points.reshape(-1, 2).astype(np.float32)
    values = cv2.remap(grey, flat[:, :1], flat[:, 1:], cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE).reshape(points.shape[:-1])
    inside = np.all((points >= 0) & (points <= [w - 1, h - 1]), axis=-1)
    return np.where(inside, values, np.nan)


def _quiet_levels(grey: np.ndarray, H: np.ndarray) -> np.ndarray:
    """(R - 1, C - 1) median grey level of each square's quiet zone (a ring at half its
    width from the sides, away from the corners)."""
    t = np.linspace(0.25, 0.75, 5)
    m = 0.5 * QUIET_FRACTION
    ring = np.concatenate([np.column_stack([t, np.full(5, m)]),
                           np.column_stack([t, np.full(5, 1 - m)]),
                           np.column_stack([np.full(5, m), t]),
                           np.column_stack([np.full(5, 1 - m), t])])
    return np.nanmedian(_sample(grey, _apply(H[:, :, None], ring)), axis=-1)


def _dot_samples(n: int) -> np.ndarray:
    """(n, n, 5, 2) unit-square points sampled in every dot cell: its centre and four
    points a quarter of the dot's side from it."""
    cell = (1.0 - 2 * QUIET_FRACTION) / n
    centres = QUIET_FRACTION + cell * (np.arange(n) + 0.5)
    u, v = np.meshgrid(centres, centres)                                   # [row][col]
    reach = 0.25 * DOT_FRACTION * cell
    offsets = np.array([[0, 0], [-reach, -reach], [reach, -reach], [reach, reach],
                        [-reach, reach]])
    return np.stack([u, v], -1)[:, :, None, :] + offsets


def _dot_width_px(grid: Grid, spec: ECoCheckSpec) -> float:
    """A dot's width in pixels in the grid's squares (median side, the shorter way), to tell
    dots too small to read from a board without dots."""
    along = np.linalg.norm(np.diff(grid.pixels, axis=1), axis=-1)
    down = np.linalg.norm(np.diff(grid.pixels, axis=0), axis=-1)
    cell = (1.0 - 2 * QUIET_FRACTION) / spec.codec.grid_side
    return float(min(np.median(along), np.median(down)) * DOT_FRACTION * cell)


def _otsu(values: np.ndarray) -> float | None:
    """The split of values (K,) that maximises the between-class variance (Otsu), midway
    between the two values it falls between; None when all are equal."""
    v = np.sort(values)
    k = np.arange(1, len(v))
    low = np.cumsum(v)[:-1] / k
    high = (v.sum() - np.cumsum(v)[:-1]) / (len(v) - k)
    score = k * (len(v) - k) * (high - low) ** 2
    best = int(np.argmax(score))
    return None if score[best] <= 0 else 0.5 * (v[best] + v[best + 1])


def read_squares(grey: np.ndarray, grid: Grid, spec: ECoCheckSpec):
    """Decode every light square of the grid: list of (row, col, Reading) of the squares
    read (row, col: the square's top-left corner in the grid)."""
    H = _square_homographies(grid.pixels)
    quiet = _quiet_levels(grey, H)
    parity = np.add.outer(np.arange(quiet.shape[0]), np.arange(quiet.shape[1])) % 2
    levels = [np.nanmedian(quiet[parity == k]) if (parity == k).any() else np.nan
              for k in (0, 1)]
    if not np.all(np.isfinite(levels)):
        return []
    light = int(levels[1] > levels[0])
    dark_level = levels[1 - light]
    n = spec.codec.grid_side
    samples = _dot_samples(n)
    readings = []
    for r, c in zip(*np.nonzero((parity == light) & (quiet - dark_level > MIN_CONTRAST_GREY))):
        values = _sample(grey, _apply(H[r, c], samples))
        if np.isnan(values).any():
            continue                                  # cut by the image's edge
        threshold = _otsu(values.ravel())
        if threshold is None or quiet[r, c] - threshold < MIN_DOT_DEPTH * (quiet[r, c]
                                                                           - dark_level):
            continue                                  # no dots dark enough to read
        dots = ((values < threshold).sum(axis=-1) >= 3).astype(np.uint8)
        readings.append((int(r), int(c), decode(spec.codec, dots)))
    return readings


def _map_of(spec: ECoCheckSpec, row: int, col: int, reading) -> tuple:
    """(A, offset) of the grid -> board map a decoded square at grid (row, col) gives."""
    # The grid's corners of the square, [[top-left, top-right], [bottom-left, bottom-right]]
    # as the read grid saw them; turned as the read grid was to match, [0, 0] is the
    # printed top-left corner, [0, 1] the printed top-right, [1, 0] the bottom-left.
    corners = np.array([[[row, col], [row, col + 1]], [[row + 1, col], [row + 1, col + 1]]])
    printed = np.rot90(corners, reading.turns, axes=(0, 1))
    along = printed[0, 1] - printed[0, 0]          # grid step of the board's +x
    down = printed[1, 0] - printed[0, 0]           # grid step of the board's +y
    A = np.round(np.linalg.inv(np.column_stack([along, down]).astype(float))).astype(int)
    i, j = spec.encoded_squares()[reading.cell]
    top_left = np.array([i - 1, j - 1])            # board corner (col, row) of the square
    return A, top_left - A @ printed[0, 0]


# ----------------------------------------------------------------------------- 3. identification

def identify(spec: ECoCheckSpec, readings, options: ECoCheckOptions) -> tuple[BoardMap | None,
                                                                                str]:
    """(the board's map, "") or (None, why the grid is not identified) from its readings."""
    votes: dict[tuple, int] = {}
    mine = [(r, c, x) for r, c, x in readings
            if x.marker == spec.marker_id and 0 <= x.cell < len(spec.encoded_squares())]
    for r, c, reading in mine:
        A, offset = _map_of(spec, r, c, reading)
        key = (tuple(A.ravel()), tuple(offset))
        votes[key] = votes.get(key, 0) + 1
    decoded = sum(x.marker >= 0 for _, _, x in readings)
    if not votes:
        others = sorted({x.marker for _, _, x in readings if x.marker >= 0})
        if others:
            return None, (f"{decoded} square(s) decoded, all of other markers ({others}) "
                          f"than the spec's marker {spec.marker_id}")
        return None, (f"{len(readings)} light square(s) read, none decoded: not this "
                      "ECoCheck board, or its dots are too small or blurred")
    ranked = sorted(votes.items(), key=lambda kv: -kv[1])
    (key, best), runner = ranked[0], (ranked[1][1] if len(ranked) > 1 else 0)
    if best < options.min_agreeing:
        return None, (f"only {best} decoded square(s) place the board (at least "
                      f"{options.min_agreeing} must agree): not identified")
    if best < DISAGREEMENT_MARGIN * runner:
        return None, (f"decoded squares disagree on where the board is ({best} vs {runner}): "
                      "not identified")
    return BoardMap(np.array(key[0]).reshape(2, 2), np.array(key[1]), spec.marker_id, best), ""


def corner_ids(spec: ECoCheckSpec, grid: Grid, board_map: BoardMap) -> np.ndarray:
    """(R, C) int the board corner id of every grid corner, -1 off the board."""
    rows, cols = grid.pixels.shape[:2]
    rc = np.stack(np.indices((rows, cols)), -1)
    col_row = rc @ board_map.A.T + board_map.offset
    inside = np.all((col_row >= 0) & (col_row <= [spec.squares_x - 2, spec.squares_y - 2]), -1)
    return np.where(inside, col_row[..., 1] * (spec.squares_x - 1) + col_row[..., 0], -1)


# ----------------------------------------------------------------------------- 4. sub-pixel

def _vertices(spec: ECoCheckSpec) -> np.ndarray:
    """(N, 2) int board corner (col, row) of every point id."""
    return np.column_stack(np.divmod(spec.point_ids(), spec.squares_x - 1)[::-1])


def local_frames(spec: ECoCheckSpec, known_ids: np.ndarray, known_pixels: np.ndarray,
                 targets: np.ndarray, options: ECoCheckOptions, *, reach: int = 1) -> Identified:
    """The corners `targets` (T,) with their patch quads: a homography (board squares about
    the corner -> pixels) through the known corners (ids (M,), pixels (M, 2)) of its
    (2 reach + 1)^2 neighbourhood (itself included when known); corners whose known
    neighbours do not span two rows and two columns, or are fewer than 4, are left out."""
    h = options.patch_half_squares
    vertices = _vertices(spec)
    where = np.full(len(vertices), -1)
    where[known_ids] = np.arange(len(known_ids))
    pad = reach
    lattice = np.full((spec.squares_y - 1 + 2 * pad, spec.squares_x - 1 + 2 * pad), -1)
    lattice[vertices[:, 1] + pad, vertices[:, 0] + pad] = spec.point_ids()
    steps = range(-reach, reach + 1)
    offsets = np.array([[dc, dr] for dr in steps for dc in steps])
    at = vertices[targets][:, None, :] + offsets[None] + pad               # (T, S, 2) padded
    neighbour = lattice[at[..., 1], at[..., 0]]
    row = np.where(neighbour >= 0, where[np.maximum(neighbour, 0)], -1)   # into known
    weight = (row >= 0).astype(float)
    board = np.broadcast_to(offsets.astype(float), weight.shape + (2,))
    pixels = known_pixels[np.maximum(row, 0)] if len(known_ids) else np.zeros(board.shape)
    H = _homographies(board, pixels, weight)
    ends = _apply(H[:, None], np.array([[0.0, 0.0], [1, 0], [0, 1]]))
    square_px = np.linalg.norm(ends[:, 1:] - ends[:, :1], axis=-1).min(axis=1)
    patch = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    spans = np.array([len(np.unique(b[w > 0, 0])) >= 2 and len(np.unique(b[w > 0, 1])) >= 2
                      for b, w in zip(board, weight)], bool).reshape(len(targets))
    ok = spans & (weight.sum(axis=1) >= 4) & np.all(np.isfinite(ends), axis=(1, 2))
    return Identified(targets[ok], ends[ok, 0], _apply(H[ok, None], patch), square_px[ok])


#: Growth predicts a corner through the located ones up to this many corners away: a corner
#: beside a straight edge of located ones has them in two rows only within 2.
GROWTH_REACH = 2


def grow(grey: np.ndarray, spec: ECoCheckSpec, ids: np.ndarray, pixels: np.ndarray,
         covariance: np.ndarray, options: ECoCheckOptions):
    """(ids, pixels, covariance) with the board corners beside located ones that the grid
    search left out (an edge of a partial view, a corner it skipped), predicted through
    their located neighbours and fitted; repeated while corners are added.  The fit checks
    the id: one square off, the squares' colours and the dots differ."""
    while True:
        located = np.zeros(len(spec.points()), bool)
        located[ids] = True
        near = np.zeros_like(located)
        vertices = _vertices(spec)
        for dc, dr in np.ndindex(3, 3):
            shifted = vertices[ids] + [dc - 1, dr - 1]
            inside = np.all((shifted >= 0) & (shifted <= [spec.squares_x - 2,
                                                          spec.squares_y - 2]), axis=1)
            near[shifted[inside, 1] * (spec.squares_x - 1) + shifted[inside, 0]] = True
        candidates = np.flatnonzero(near & ~located)
        if len(candidates) == 0:
            return ids, pixels, covariance
        found = local_frames(spec, ids, pixels, candidates, options, reach=GROWTH_REACH)
        more, more_covariance, ok = refine_corners(grey, spec, found, options)
        if not ok.any():
            return ids, pixels, covariance
        ids = np.concatenate([ids, found.ids[ok]])
        pixels = np.concatenate([pixels, more[ok]])
        covariance = np.concatenate([covariance, more_covariance[ok]])


@functools.lru_cache(maxsize=8)
def _patch_bounds(spec: ECoCheckSpec) -> np.ndarray:
    """(B,) where the printed pattern changes along either axis within one square of an
    inner corner (squares about the corner): square sides, the board's edge, dot sides."""
    n = spec.codec.grid_side
    cell = (1.0 - 2 * QUIET_FRACTION) / n
    starts = QUIET_FRACTION + cell * ((1.0 - DOT_FRACTION) / 2 + np.arange(n))
    dots = np.concatenate([starts, starts + DOT_FRACTION * cell])
    edges = np.concatenate([[-1.0, -0.5, 0.0, 0.5, 1.0], dots - 1.0, dots])
    return np.unique(np.round(np.clip(edges, -1.0, 1.0), 12))


def refine_corners(grey: np.ndarray, spec: ECoCheckSpec, found: Identified,
                   options: ECoCheckOptions):
    """(pixels (M, 2), covariance (M, 2, 2) px^2, ok (M,)) of the identified corners by
    ChArUco's pattern fit with this board's squares and dots (module docstring, step 4)."""
    return charuco.refine_corners(grey, spec, found, options, bounds=_patch_bounds(spec))


# ----------------------------------------------------------------------------- entry point

def detect_ecocheck(image: np.ndarray, spec: ECoCheckSpec,
                    options: ECoCheckOptions = ECoCheckOptions()) -> PointSet:
    """The board's corners whose ids the dots make certain, sub-pixel (module docstring).

    image (H, W) or (H, W, 3).  Returns PointSet: ids (M,) BoofCV's corner ids, pixels (M, 2)
    ((0, 0) = centre of the top-left pixel), covariances (M, 2, 2) px^2, refined all True,
    orientation_known True; M = 0 with `problem` when the board cannot be identified.
    """
    grey = as_grey_u8(image)
    grids = find_grids(grey, spec, options)
    if not grids:
        return _refused("no chessboard grid of at least 3x3 corners found")
    problems = []
    for grid in grids:
        readings = read_squares(grey.astype(np.float32), grid, spec)
        if not readings:
            rows, cols = grid.pixels.shape[:2]
            problems.append(f"a {cols}x{rows} grid of X-corners found, but none of its light "
                            f"squares shows dots: dots of {_dot_width_px(grid, spec):.1f} px, "
                            "too small or blurred to read, or not an ECoCheck board")
            continue
        board_map, problem = identify(spec, readings, options)
        if board_map is None:
            problems.append(problem)
            continue
        on_board = corner_ids(spec, grid, board_map)
        grid_ids = on_board[on_board >= 0]
        found = local_frames(spec, grid_ids, grid.pixels[on_board >= 0], grid_ids, options)
        pixels, covariance, ok = refine_corners(grey, spec, found, options)
        if not ok.any():
            problems.append(f"{len(found.ids)} corner(s) identified, but no sub-pixel fit of "
                            "the pattern around them succeeded")
            continue
        ids, pixels, covariance = grow(grey, spec, found.ids[ok], pixels[ok], covariance[ok],
                                       options)
        order = np.argsort(ids)
        return PointSet(ids[order], pixels[order], refined=np.ones(len(ids), bool),
                        covariances=covariance[order], orientation_known=True)
    return _refused("; ".join(problems))


def _refused(problem: str) -> PointSet:
    return PointSet(np.zeros(0, int), np.zeros((0, 2)), problem=problem)
