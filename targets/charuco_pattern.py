"""A ChArUco board identified by its whole pattern where cv2.aruco reads no marker (or one).

At steep tilt with blur (70 degrees, 1.5 px: a marker's bit ~1.3 px across the tilt) no
single marker decodes, but the black squares are still found, as cv2.aruco's rejected
candidates, and the markers' bits, blurred, still differ from one another along the tilt's
long axis.  The board's place in the view is then decided by all its markers at once:

1. Lattice: the candidates (clockwise quads: cv2.aruco's undecoded ones, else those of
   black_squares, which separates the squares blur joins at their corners) that are black
   squares of one board touch diagonally: a square's homography (unit square -> its quad)
   predicts its diagonal neighbours' centres; connected squares get integer cells (a, b)
   about the first, every quad reordered to the first's orientation (by all four corners).
   Where two touch, their shared corner (averaged, then cv2.cornerSubPix) is an inner corner
   of the board at vertex (a + 1, b + 1) or (a + 1, b); one homography `pixel_from_cell`
   (RANSAC over them) maps cells to pixels.
2. Placements: every way of laying the lattice on the board, a turn r (x 90 degrees; a view
   is never mirrored) and an integer shift, that puts every found square on a black square.
3. Evidence: for every white cell beside the lattice, the pattern of each of the board's
   markers, in each of 4 turns, is integrated over every pixel (4 x 4 samples), blurred
   (Gaussian, the sigma of SIGMAS_PX that fits best) and compared with the grey levels by
   Pearson's correlation over the marker (unknown gain and offset: the maximum-likelihood
   match under Gaussian noise).  A placement's score is the sum, over the cells it puts on
   the board, of the correlation of the marker it puts there in the turn it implies.
4. Decision: the best placement is taken only when it beats every other by MIN_MARGIN (in
   summed correlation) and MIN_MARGIN_PER_CELL on average over its cells, and MIN_AGREEING
   of its markers are each their own cell's best match: a blur too strong for the bits to
   tell markers apart, or markers of another board, leave the view refused, never misread.
   Its markers' corners (pixel_from_cell of their printed corners) then go through
   charuco.py's steps 2-4 (the pattern fit, growth) as markers read by cv2.aruco would.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np

from rigcal.targets.specs.charuco import CharucoSpec, marker_cells

#: Blurs tried for the marker patterns (px): the renders' and real lenses' range.
SIGMAS_PX = (0.7, 1.2, 1.8)
#: The best placement beats the next by this much summed correlation (a marker that matches
#: correlates ~0.5-0.9, a wrong one ~0 +- 0.2: two markers' worth), and by this much a cell.
MIN_MARGIN = 1.0
MIN_MARGIN_PER_CELL = 0.1
#: Of the best placement's markers, this share at least are their cell's best match of all
#: the board's markers in all turns (bench/charuco.py's views: 0.77-1 where it is right; a
#: board of another dictionary, or the squares of another board: 0-0.06; the markers'
#: borders and gaps, common to all, correlate alike, so the sum alone can mislead).
MIN_AGREEING = 0.6
#: Black squares of a lattice needed: fewer leave too few markers to decide between placements.
MIN_SQUARES = 3
#: A diagonal neighbour's centre is this close (in the square's shorter side) to its
#: prediction by one square's (unrefined) quad: its errs ~0.3 side at 70 degrees of tilt, and
#: the next black square's centre is a whole side or more away.
NEIGHBOUR_SIDES = 0.45
SUPERSAMPLE = 2
#: Cells whose correlations, over every blur of SIGMAS_PX, choose the blur for the rest.
SIGMA_CELLS = 4
UNIT = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
#: ROLLS[r]: a quad's corners rolled to start at its corner r (np.roll by -r).
ROLLS = (np.arange(4)[None] + np.arange(4)[:, None]) % 4


class Lattice(NamedTuple):
    """Black squares of one board: cells (L, 2) int (a, b) about the first square, quads
    (L, 4, 2) pixels reordered alike, pixel_from_cell (3, 3) homography (cells -> pixels)."""

    cells: np.ndarray
    quads: np.ndarray
    pixel_from_cell: np.ndarray


class Placement(NamedTuple):
    """The lattice laid on the board: board square = floor(turn (cell + 0.5)) + shift;
    score: summed correlation over its `cells` markers in view, `agreeing` of which are
    their cell's best match of all the board's markers in all turns."""

    turn: int
    shift: np.ndarray
    score: float
    cells: int
    agreeing: int


def _apply(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(..., 2) pixels of xy (..., 2) under the homography H (3, 3)."""
    p = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], -1) @ H.T
    return p[..., :2] / p[..., 2:]


def _clockwise(quads: np.ndarray) -> np.ndarray:
    """(K, 4, 2) quads with corners clockwise on the image (y down: positive shoelace area),
    the orientation of OpenCV's marker corners on the page."""
    x, y = quads[..., 0], quads[..., 1]
    area = (x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y).sum(axis=1)
    return np.where((area < 0)[:, None, None], quads[:, ::-1], quads)


#: The own search for black squares (black_squares): cv2.adaptiveThreshold's window (px)
#: and offset (cv2.aruco's default constant), the share of a contour's perimeter that
#: approxPolyDP may cut, and the shortest contour (points) taken for a square.
SQUARES_WINDOW_PX = 23
SQUARES_OFFSET = 7
SQUARES_APPROX = 0.05
SQUARES_MIN_POINTS = 12


def black_squares(grey: np.ndarray) -> np.ndarray:
    """(K, 4, 2) clockwise quads of the dark convex quadrilaterals in grey (H, W) uint8: the
    black squares where cv2.aruco's candidates miss them.  Its contours join the black
    squares that touch at a corner (blur fills the corner's white), so that none is a quad at
    steep tilt (bench/charuco.py's 70 degree partial view of seed 23: 4 candidates, no
    lattice); here the dark regions are eroded by one pixel first, which cuts those joins,
    and each side of the quad found is moved back out by the erosion and the contour's half
    pixel (its points are the region's boundary pixel centres)."""
    import cv2
    dark = cv2.adaptiveThreshold(grey, 255, cv2.ADAPTIVE_THRESH_MEAN_C, cv2.THRESH_BINARY_INV,
                                 SQUARES_WINDOW_PX, SQUARES_OFFSET)
    dark = cv2.erode(dark, np.ones((3, 3), np.uint8))
    # Outer boundaries only: a large square's uniform inside falls below the adaptive
    # threshold, and its hole's boundary is the same square again.
    contours, hierarchy = cv2.findContours(dark, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    quads = []
    for contour, (_, _, _, parent) in zip(contours, hierarchy[0] if len(contours) else []):
        if parent >= 0 or len(contour) < SQUARES_MIN_POINTS:
            continue
        approx = cv2.approxPolyDP(contour, SQUARES_APPROX * cv2.arcLength(contour, True), True)
        if len(approx) == 4 and cv2.isContourConvex(approx):
            quads.append(approx.reshape(4, 2))
    if not quads:
        return np.zeros((0, 4, 2))
    quads = _moved_out(_clockwise(np.array(quads, float)), 1.5)
    # Blobs far smaller than the squares (noise, a marker's bits) are no squares: one in the
    # lattice shifted its cells (a lattice a row too tall for the board).
    area = _area(quads)
    return quads[area >= SQUARES_MIN_AREA * np.median(area)]


#: black_squares' quads have at least this share of their median area (perspective changes
#: a square's area across the board by well under 4x in bench/charuco.py's views).
SQUARES_MIN_AREA = 0.25


def _area(quads: np.ndarray) -> np.ndarray:
    """(K,) areas of quads (K, 4, 2) (shoelace)."""
    x, y = quads[..., 0], quads[..., 1]
    return 0.5 * np.abs((x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y).sum(axis=1))


def _moved_out(quads: np.ndarray, distance: float) -> np.ndarray:
    """(K, 4, 2) clockwise quads (K, 4, 2) with every side moved outward by distance (px):
    each corner the intersection of its two sides' moved lines."""
    side = np.roll(quads, -1, axis=1) - quads                          # side k: corner k -> k+1
    normal = np.stack([side[..., 1], -side[..., 0]], -1)               # outward (y down)
    normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)
    offset = (normal * quads).sum(-1) + distance                       # n . x = offset
    before, before_offset = np.roll(normal, 1, axis=1), np.roll(offset, 1, axis=1)
    det = before[..., 0] * normal[..., 1] - before[..., 1] * normal[..., 0]
    with np.errstate(all="ignore"):
        x = (before_offset * normal[..., 1] - offset * before[..., 1]) / det
        y = (before[..., 0] * offset - normal[..., 0] * before_offset) / det
    moved = np.stack([x, y], -1)
    return moved[np.all(np.isfinite(moved), axis=(1, 2))]


def square_lattice(candidates: np.ndarray) -> Lattice | None:
    """The largest set of candidate quads (K, 4, 2) that touch diagonally as black squares
    (module docstring, step 1); None below MIN_SQUARES."""
    if len(candidates) < MIN_SQUARES:
        return None
    quads = _clockwise(np.asarray(candidates, float))
    links = _diagonal_links(quads)
    best = None
    unvisited = set(range(len(quads)))
    while unvisited:
        start = min(unvisited)
        cells, turn = {start: (0, 0)}, {start: 0}
        queue = [start]
        while queue:
            k = queue.pop()
            for (da, db), j, roll in links[k][turn[k]]:
                if j not in cells:
                    turn[j] = roll
                    cells[j] = (cells[k][0] + da, cells[k][1] + db)
                    queue.append(j)
        unvisited -= set(cells)
        if best is None or len(cells) > len(best[0]):
            best = (cells, turn)
    cells, turn = best
    if len(cells) < MIN_SQUARES:
        return None
    keys = sorted(cells)
    return Lattice(np.array([cells[k] for k in keys]),
                   np.array([quads[k][ROLLS[turn[k]]] for k in keys]), np.eye(3))


#: The diagonal neighbours' directions (da, db), in the order they are followed.
DIAGONALS = np.array([(-1, -1), (-1, 1), (1, -1), (1, 1)])


def _diagonal_links(quads: np.ndarray) -> list:
    """links[k][r]: for quad k (of quads (K, 4, 2), clockwise) with its corners rolled by r
    (ROLLS), the list of ((da, db), j, roll j) of the quads j that are its diagonal
    neighbours: centre within NEIGHBOUR_SIDES of where k's homography (unit square -> k)
    predicts it, and corners turned to lie where that frame predicts them, all four (its
    first corner alone, extrapolated from a small quad at steep tilt, is nearer the opposite
    corner of a long thin square)."""
    from rigcal.targets.charuco import _square_to_quads
    count = len(quads)
    centres = quads.mean(axis=1)
    sides = np.linalg.norm(quads - np.roll(quads, -1, axis=1), axis=-1).min(axis=1)
    rolled = quads[:, ROLLS]                                            # (K, 4, 4, 2)
    H = _square_to_quads(rolled.reshape(-1, 4, 2)).reshape(count, 4, 1, 3, 3)
    predicted_centre = _apply_each(H, 0.5 + DIAGONALS[:, None])[..., 0, :]       # (K, 4, 4, 2)
    nearest = np.empty((count, 4, 4), int)
    missed = np.empty((count, 4, 4))
    for r in range(4):                    # (K, K) at a time: a cluttered view has many quads
        for d in range(4):
            distance = np.linalg.norm(predicted_centre[:, r, d, None] - centres, axis=-1)
            nearest[:, r, d] = np.argmin(distance, axis=1)
            missed[:, r, d] = distance[np.arange(count), nearest[:, r, d]]
    near = missed <= NEIGHBOUR_SIDES * np.minimum(sides[:, None, None], sides[nearest])
    predicted = _apply_each(H, UNIT + DIAGONALS[:, None])                         # (K, 4, 4, 4, 2)
    mismatch = np.linalg.norm(rolled[nearest] - predicted[..., None, :, :], axis=-1).sum(-1)
    roll = np.argmin(mismatch, axis=-1)                                           # (K, 4, 4)
    return [[[(tuple(DIAGONALS[d]), int(nearest[k, r, d]), int(roll[k, r, d]))
              for d in range(4) if near[k, r, d]] for r in range(4)] for k in range(count)]


def _apply_each(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(..., P, 2) points xy (D, P, 2) under homographies H (..., 1, 3, 3), broadcast."""
    p = np.einsum("...ij,...pj->...pi", H, np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], -1))
    with np.errstate(all="ignore"):        # a degenerate quad's map: inf, never near
        return p[..., :2] / p[..., 2:]


def _shared_corners(grey: np.ndarray, lattice: Lattice):
    """(vertices (V, 2) cell coordinates, pixels (V, 2)) of the inner corners where two
    squares of the lattice touch: their corners averaged, then cv2.cornerSubPix."""
    import cv2
    index = {tuple(c): k for k, c in enumerate(lattice.cells)}
    vertices, pixels = [], []
    for k, (a, b) in enumerate(lattice.cells):
        # (a+1, b+1): this one's bottom-right and the next's top-left; (a+1, b): top-right
        # and bottom-left of the square up and right.
        for other, mine, theirs, vertex in (((a + 1, b + 1), 2, 0, (a + 1, b + 1)),
                                            ((a + 1, b - 1), 1, 3, (a + 1, b))):
            j = index.get(other)
            if j is not None:
                vertices.append(vertex)
                pixels.append(0.5 * (lattice.quads[k, mine] + lattice.quads[j, theirs]))
    if not pixels:
        return np.zeros((0, 2)), np.zeros((0, 2))
    pixels = np.array(pixels, np.float32)
    side = np.linalg.norm(lattice.quads - np.roll(lattice.quads, -1, axis=1), axis=-1).min()
    half = int(np.clip(round(0.2 * side), 2, 5))   # inside the squares around the corner
    inside = np.all((pixels >= half + 1) & (pixels < np.array(grey.shape[::-1]) - half - 1), 1)
    if inside.any():
        criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 0.01)
        pixels[inside] = cv2.cornerSubPix(grey, pixels[inside].reshape(-1, 1, 2), (half, half),
                                          (-1, -1), criteria).reshape(-1, 2)
    return np.array(vertices, float), pixels.astype(float)


def fit_lattice(grey: np.ndarray, lattice: Lattice) -> Lattice:
    """The lattice with pixel_from_cell fitted to its shared corners, RANSAC within
    RANSAC_PX (a square taken for its neighbour's, or a corner pulled by an unread
    marker's blob, is left out); least squares with the quads' corners too where fewer than
    6 corners are shared."""
    import cv2
    vertices, pixels = _shared_corners(grey, lattice)
    method = (cv2.RANSAC, RANSAC_PX)
    if len(vertices) < 6:
        vertices = np.concatenate([vertices, (lattice.cells[:, None] + UNIT).reshape(-1, 2)])
        pixels = np.concatenate([pixels, lattice.quads.reshape(-1, 2)])
        method = (0,)
    H, _ = cv2.findHomography(vertices.astype(np.float32), pixels.astype(np.float32), *method)
    return lattice._replace(pixel_from_cell=H if H is not None else np.eye(3))


#: Shared corners (cv2.cornerSubPix) farther than this from the lattice's homography are
#: left out of it.
RANSAC_PX = 2.0


def _white_cells(lattice: Lattice) -> np.ndarray:
    """(C, 2) cells of opposite colour to the lattice's, one beyond its bounding box."""
    low, high = lattice.cells.min(axis=0) - 1, lattice.cells.max(axis=0) + 1
    a, b = np.meshgrid(np.arange(low[0], high[0] + 1), np.arange(low[1], high[1] + 1))
    cells = np.column_stack([a.ravel(), b.ravel()])
    return cells[(cells.sum(axis=1) - lattice.cells[0].sum()) % 2 == 1]


def _turned(cells: np.ndarray, turn: int) -> np.ndarray:
    """(..., n, n) marker cells (row 0 at the top) as seen in a frame turned `turn` x 90
    degrees from the board's: the pattern a cell of the lattice shows."""
    return np.rot90(cells, k=turn, axes=(-2, -1))


def marker_correlations(grey: np.ndarray, spec: CharucoSpec, lattice: Lattice,
                        cells: np.ndarray) -> np.ndarray:
    """(C, M, 4) Pearson correlation, over the marker's pixels, of the grey levels in each
    lattice cell (C, 2) with marker m of the board printed turned by 0-3 quarter turns in the
    lattice's frame, integrated over the pixels (SUPERSAMPLE^2 samples) and blurred (module
    docstring, step 3; targets/native/marker_correlation.cc); nan where the cell's marker is
    not wholly inside the image."""
    from rigcal.targets import _apriltag
    return _apriltag.marker_correlations(
        grey, lattice.pixel_from_cell, np.asarray(cells, float), _marker_values(spec),
        gap=spec.marker_gap / spec.square_size, size=spec.marker_size / spec.square_size,
        bits=spec.marker_bits, sigmas=list(SIGMAS_PX), supersample=SUPERSAMPLE,
        sigma_cells=SIGMA_CELLS)


@functools.lru_cache(maxsize=8)
def _marker_values(spec: CharucoSpec) -> np.ndarray:
    """(M, 4, d*d + 1) the board's markers' model values in each turn (_turned): their d x d
    data bits (row-major), then the white gap; the black border and squares add nothing
    (albedo 0)."""
    patterns = marker_cells(spec.dictionary, spec.num_markers)          # (M, n, n)
    values = np.stack([np.concatenate([_turned(patterns[:, 1:-1, 1:-1], t).reshape(
        len(patterns), -1), np.ones((len(patterns), 1))], axis=1)
        for t in range(4)], axis=1)
    values.setflags(write=False)          # shared by the cache
    return values


def _turn_matrix(turn: int) -> np.ndarray:
    """Board from lattice, `turn` quarter turns (y down: (x, y) -> (-y, x) each)."""
    return np.linalg.matrix_power(np.array([[0, -1], [1, 0]]), turn)


def placements(spec: CharucoSpec, lattice: Lattice, cells: np.ndarray,
               correlations: np.ndarray) -> list[Placement]:
    """Every placement of the lattice on the board (module docstring, step 2) with its score
    over the white cells (C, 2) of correlations (C, M, 4), best first."""
    black = spec._black_squares()                                       # (rows, cols)
    rows, cols = black.shape
    index = np.full(black.shape, -1)
    squares = spec.marker_squares()
    index[squares[:, 1], squares[:, 0]] = np.arange(len(squares))
    flat = np.where(np.isfinite(correlations), correlations, -np.inf).reshape(len(cells), -1)
    best = np.argmax(flat, axis=1)                                      # marker * 4 + turn
    targets = np.column_stack(np.nonzero(black)[::-1])                  # (T, 2) col, row
    found = []
    for turn in range(4):
        R = _turn_matrix(turn)
        turned = np.floor((lattice.cells + 0.5) @ R.T).astype(int)      # shift 0
        shifts = targets - turned[0]                                    # (T, 2): first on each
        on_board = turned[None] + shifts[:, None]                       # (T, L, 2)
        inside = np.all((on_board >= 0) & (on_board < [cols, rows]), axis=-1).all(axis=1)
        clipped = np.clip(on_board, 0, [cols - 1, rows - 1])
        fits = inside & black[clipped[..., 1], clipped[..., 0]].all(axis=1)
        white = np.floor((cells + 0.5) @ R.T).astype(int)[None] + shifts[fits, None]  # (F, C, 2)
        in_board = np.all((white >= 0) & (white < [cols, rows]), axis=-1)
        white = np.clip(white, 0, [cols - 1, rows - 1])
        marker = np.where(in_board, index[white[..., 1], white[..., 0]], -1)          # (F, C)
        # The lattice sees the board's upright markers turned by `turn` (_turned's sense).
        rho = correlations[np.arange(len(cells))[None], np.maximum(marker, 0), turn]
        use = (marker >= 0) & np.isfinite(rho)
        agreeing = use & (best[None] == marker * 4 + turn)
        scores = np.where(use, rho, 0.0).sum(axis=1)
        for shift, score, used, agree in zip(shifts[fits], scores, use.sum(axis=1),
                                             agreeing.sum(axis=1)):
            found.append(Placement(turn, shift, float(score), int(used), int(agree)))
    return sorted(found, key=lambda p: -p.score)


def board_from_pattern(grey: np.ndarray, spec: CharucoSpec, candidates: np.ndarray):
    """(ids (K,), corners (K, 4, 2) OpenCV's order) of the board's markers in view placed by
    the whole pattern (module docstring), or (None, reason) when it cannot be decided."""
    lattice = square_lattice(candidates)
    if lattice is None:
        return None, f"fewer than {MIN_SQUARES} of the board's squares found together"
    lattice = fit_lattice(grey, lattice)
    cells = _white_cells(lattice)
    correlations = marker_correlations(grey, spec, lattice, cells)
    ranked = placements(spec, lattice, cells, correlations)
    if not ranked or ranked[0].cells < 2:
        return None, "the squares found fit no place on the board"
    best = ranked[0]
    margin = best.score - (ranked[1].score if len(ranked) > 1 else 0.0)
    if margin < MIN_MARGIN or margin < MIN_MARGIN_PER_CELL * best.cells \
            or best.agreeing < MIN_AGREEING * best.cells:
        return None, (f"the markers' bits do not decide where the board is (best placement "
                      f"{margin:.2f} above the next over {best.cells} markers, "
                      f"{best.agreeing} of them their cell's best match)")
    # Board squares -> lattice cells: cell = turn^-1 (square + 0.5 - shift) - 0.5.
    R_inv = _turn_matrix(-best.turn % 4)
    board = spec.marker_corners() / spec.square_size                    # (M, 4, 2) squares
    in_cells = (board - best.shift) @ R_inv.T
    corners = _apply(lattice.pixel_from_cell, in_cells)
    height, width = grey.shape
    inside = np.all((corners >= 0) & (corners <= [width - 1, height - 1]), axis=(1, 2))
    ids = np.flatnonzero(inside)
    return ids, corners[ids]
