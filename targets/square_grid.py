"""Square-grid corners (kind `square_grid`): dark quadrilaterals, ordered into the grid, their
corners from their fitted edges (targets.square_edges), numbered as the spec numbers them.

1. Squares: the image thresholded (adaptive mean over a few window sizes, then Otsu: the
   first threshold whose squares make the grid wins), outer contours simplified to convex
   quadrilaterals that fill their contour; a quad touching the image's border is a square cut
   off and is left out.
2. Grid: two squares are neighbours when each lies along the other's row or column (the
   direction of the two edges beside the facing side, within MAX_LINK_ANGLE), the facing
   sides are about as long and parallel, their centres as far apart as the spec's pitch /
   square_size times the mean of their half sizes along the link (within
   `neighbour_tolerance`), and each is the other's best such square.  Neighbours are
   walked from a seed square, each square getting a cell (col, row) and the side that faces
   each grid direction.  The walked squares must hold exactly one rows x cols block of cells
   (either way round; squares of the background linked on are left out): a square grid
   carries no code, so a partial view cannot be identified and is refused (PointSet.problem
   says how many squares were found), as is a larger board (two blocks or more).
3. Ids: the board is symmetric under a half turn (a quarter turn when rows == cols), so the
   image decides its labelling only up to that turn.  Of the labellings the symmetry allows
   (those that keep the board's handedness: seen from the front, x right and y down the page
   go clockwise on the image), the one seen most nearly upright (the board's x axis along
   the image's x, its page-down along the image's y) is taken, and orientation_known is
   False: rig.orientation relabels the views so that the rig's cameras agree.
4. Corners: every square's 4 sides fitted twice with straight blurred edges (the second
   time from the first fit's corners, the band sized by its blur), each corner where its
   two sides meet (targets.square_edges).  Then every edge is moved by the image's
   edge_growth: a dark square on white looks smaller or larger than it is by a fraction of
   a pixel (the camera's bloom and response curve, the print's ink), the same for every
   edge, which the ratio of the squares to the gaps between them shows (BoofCV's Sony and
   Zhang's boards: 0.1-0.4 px smaller, its fisheye set 0.4-0.7 px; the calibration RMS drops
   from 0.40 to 0.27 and from 0.37 to 0.21 px).  A corner whose sides do not fit, that moves
   more than `max_shift_px` from the quad's vertex, or whose standard deviation exceeds
   `max_sd_px` is dropped (its id is certain, its position is not).
5. Wrong targets: a chessboard's dark squares are an exact square grid (spacing =
   square_size, every other row shifted), so the gaps beyond the inner corners must look
   white (_diagonals_light); and an edge growth beyond MAX_GROWTH of a square's side means
   the spec's spacing / square_size is not the board's.  Both refuse the view.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import cv2
import numpy as np

from rigcal.targets.apriltag_passes import as_grey_u8
from rigcal.targets.detections import PointSet
from rigcal.targets.specs.square_grid import SquareGridSpec
from rigcal.targets.square_edges import corners_of_quads, fit_sides, side_frames

DETECTOR_VERSION = "1"
#: Unit grid directions (col, row) faced by a quad's sides when its side 0 faces up.
_DIRECTIONS = np.array([[0, -1], [1, 0], [0, 1], [-1, 0]])
#: A neighbour's centre lies within this angle (rad) of the row (column) its square's edges
#: point along, and facing sides are this parallel (a fisheye's rim bends its rows by ~15
#: degrees a square: half of it between a square's edges and the chord to the next).
MAX_LINK_ANGLE = np.radians(20.0)
#: Neighbouring squares' sizes (across and along their link) within this factor (a fisheye's
#: rim squeezes a square to ~0.6 of its neighbour's height).
MAX_SIZE_RATIO = 2.0
#: The edge growth a view may show, as a fraction of its squares' side (real views: 0.002 -
#: 0.022, the fisheye's rim the most; a spec whose gaps are 20 % off: ~0.03-0.05).
MAX_GROWTH = 0.03
#: Of the gaps beyond the inner corners, at least this fraction must look white.
MIN_LIGHT_DIAGONALS = 0.8


@dataclasses.dataclass(frozen=True)
class SquareGridOptions:
    """Detection options (module docstring).

    min_side_px          smallest square side kept, px
    fill_ratio           a quad's area within this factor of its contour's
    neighbour_tolerance  a neighbour's centre within this fraction of the pitch of where its
                         square predicts it (perspective and lens distortion stretch it)
    threshold_windows    adaptive-threshold windows, as fractions of the image's smaller side
    curved_edges         fit each side with a curvature term (lens distortion; on BoofCV's
                         fisheye squares, 20-50 px, its noise outweighs the chord's bias:
                         calibration RMS 0.41 px curved, 0.40 straight)
    correct_growth       move every edge by edge_growth's estimate (module docstring)
    max_shift_px         a fitted corner this far from its quad's vertex is dropped
    max_sd_px            so is one whose standard deviation (largest axis) exceeds this (a
                         side too short, or blurred into its neighbour: good corners have
                         0.02-0.2 px)
    """

    min_side_px: float = 6.0
    fill_ratio: float = 0.8
    neighbour_tolerance: float = 0.35
    threshold_windows: tuple[float, ...] = (0.1, 0.25)
    curved_edges: bool = False
    max_shift_px: float = 4.0
    max_sd_px: float = 0.5
    correct_growth: bool = True

    def as_json(self) -> dict:
        return {**dataclasses.asdict(self), "threshold_windows": list(self.threshold_windows)}


class Grid(NamedTuple):
    """Q = rows * cols quads in the spec's order: quads (Q, 4, 2) corners in the order of
    SquareGridSpec.square_corner_ids (top-left, top-right, bottom-right, bottom-left on the
    page), or a problem (quads None)."""

    quads: np.ndarray | None
    problem: str = ""


# ----------------------------------------------------------------------------- 1. squares

def _binaries(grey: np.ndarray, options: SquareGridOptions):
    """Dark-as-255 binary images, one per threshold (module docstring, step 1)."""
    side = min(grey.shape)
    for fraction in options.threshold_windows:
        window = max(3, int(fraction * side) | 1)
        yield cv2.adaptiveThreshold(grey, 255, cv2.ADAPTIVE_THRESH_MEAN_C, cv2.THRESH_BINARY_INV,
                                    window, 10)
    yield cv2.threshold(grey, 0, 255, cv2.THRESH_BINARY_INV | cv2.THRESH_OTSU)[1]


def find_quads(binary: np.ndarray, options: SquareGridOptions) -> np.ndarray:
    """(Q, 4, 2) convex quads of the binary image's dark blobs, corners clockwise on the
    image (y down), corner 0 the one nearest the image's top-left."""
    contours, _ = cv2.findContours(binary, cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE)
    h, w = binary.shape
    quads = []
    for contour in contours:
        area = cv2.contourArea(contour)
        if area < options.min_side_px ** 2:
            continue
        xy = contour[:, 0]
        if xy[:, 0].min() <= 1 or xy[:, 1].min() <= 1 or xy[:, 0].max() >= w - 2 \
                or xy[:, 1].max() >= h - 2:
            continue                                   # cut off by the image's border
        approx = cv2.approxPolyDP(contour, 0.06 * cv2.arcLength(contour, True), True)
        if len(approx) != 4 or not cv2.isContourConvex(approx):
            continue
        quad = approx[:, 0].astype(float)
        quad_area = cv2.contourArea(approx.astype(np.float32))
        if not options.fill_ratio <= area / max(quad_area, 1e-9) <= 1 / options.fill_ratio:
            continue
        if _signed_area(quad) < 0:
            quad = quad[::-1]
        quads.append(np.roll(quad, -int(np.argmin(quad.sum(axis=1))), axis=0))
    return np.array(quads).reshape(-1, 4, 2)


def _signed_area(quad: np.ndarray) -> float:
    """Positive for corners clockwise on the image (y down)."""
    x, y = quad[:, 0], quad[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _dedupe(quads: np.ndarray) -> np.ndarray:
    """The quads without repeats (RETR_LIST gives a hollow blob's inner outline too)."""
    if len(quads) == 0:
        return quads
    centres = quads.mean(axis=1)
    sides = np.sqrt(np.abs([_signed_area(q) for q in quads]))
    keep = []
    for i in np.argsort(-sides):           # the outer outline first: the square's own edge
        if all(np.linalg.norm(centres[i] - centres[j]) > 0.25 * sides[j]
               or sides[i] < 0.5 * sides[j] for j in keep):
            keep.append(i)
    return quads[np.sort(keep)]


# ----------------------------------------------------------------------------- 2. grid

def _neighbours(quads: np.ndarray, pitch_ratio: float, tolerance: float) -> dict:
    """{(a, side of a): (b, side of b)} for every pair of mutual neighbours.  The neighbour
    across side k lies along the two sides next to it (a row continues along its squares'
    top and bottom edges, also under perspective, where the side's own normal leans), within
    MAX_LINK_ANGLE; the sides that face each other are about as long and parallel; the
    centres are as far apart as the two squares' half sizes along the link times
    pitch_ratio, within `tolerance` (under perspective or a fisheye a square's own size
    predicts its neighbour's distance badly, the mean of the two far better).  Of several,
    the one nearest in angle and distance; kept when the other way round agrees."""
    centres = quads.mean(axis=1)
    edges = np.roll(quads, -1, axis=1) - quads                              # side k: k -> k+1
    length = np.linalg.norm(edges, axis=-1)                                  # (Q, 4)
    along = edges / np.maximum(length, 1e-12)[..., None]
    heading = np.roll(along, 1, axis=1) - np.roll(along, -1, axis=1)         # u_{k-1} - u_{k+1}
    heading /= np.maximum(np.linalg.norm(heading, axis=-1), 1e-12)[..., None]
    mids = quads + 0.5 * edges
    half = np.abs(np.einsum("qkx,qkx->qk", mids - centres[:, None], heading))   # (Q, 4)
    link = centres[None] - centres[:, None]                                  # (Q, Q, 2) a->b
    distance = np.linalg.norm(link, axis=-1)
    np.fill_diagonal(distance, np.inf)
    direction = link / np.maximum(distance, 1e-12)[..., None]
    cosine = np.einsum("akx,abx->abk", heading, direction)                   # (Q, Q, 4)
    side_ab = np.argmax(cosine, axis=2)                                      # a's side to b
    side_ba = side_ab.T                                                      # b's side to a
    q = np.arange(len(quads))
    angle_ab = np.arccos(np.clip(cosine.max(axis=2), -1, 1))
    half_a, half_b = half[q[:, None], side_ab], half[q[None, :], side_ba]
    expected = pitch_ratio * (half_a + half_b)
    error = np.abs(distance - expected) / np.maximum(expected, 1e-12)
    length_a, length_b = length[q[:, None], side_ab], length[q[None, :], side_ba]
    parallel = -np.einsum("abx,abx->ab", along[q[:, None], side_ab], along[q[None, :], side_ba])
    fits = (angle_ab <= MAX_LINK_ANGLE) & (angle_ab.T <= MAX_LINK_ANGLE) & (error <= tolerance) \
        & (parallel >= np.cos(MAX_LINK_ANGLE)) \
        & (np.maximum(length_a, length_b) <= MAX_SIZE_RATIO * np.minimum(length_a, length_b)) \
        & (np.maximum(half_a, half_b) <= MAX_SIZE_RATIO * np.minimum(half_a, half_b))
    score = np.where(fits, angle_ab + angle_ab.T + error, np.inf)
    best = {}                                              # (a, side) -> best b
    for a, b in zip(*np.nonzero(fits)):
        key = (int(a), int(side_ab[a, b]))
        if key not in best or score[a, b] < score[a, best[key]]:
            best[key] = int(b)
    return {(a, side): (b, int(side_ab[b, a])) for (a, side), b in best.items()
            if best.get((b, int(side_ab[b, a]))) == a}


def _walk(seed: int, links: dict) -> tuple[dict[int, tuple[int, int]], dict[int, int]]:
    """Cells {quad: (col, row)} and turns {quad: k} (side j faces _DIRECTIONS[(j + k) % 4])
    of the squares connected to `seed`; a link that would put a second square in a cell (a
    square of the background linked in) is not followed."""
    cells, turns, queue = {seed: (0, 0)}, {seed: 0}, [seed]
    occupied = {(0, 0)}
    while queue:
        a = queue.pop(0)                                     # breadth first: the seed's
        for side in range(4):                                # neighbourhood wins a conflict
            if (a, side) not in links:
                continue
            b, back = links[a, side]
            step = _DIRECTIONS[(side + turns[a]) % 4]
            cell = (cells[a][0] + int(step[0]), cells[a][1] + int(step[1]))
            if b in cells or cell in occupied:
                continue
            cells[b] = cell
            turns[b] = (int(np.flatnonzero((_DIRECTIONS == -step).all(axis=1))[0]) - back) % 4
            occupied.add(cell)
            queue.append(b)
    return cells, turns


def _windows(cells, turns, spec: SquareGridSpec):
    """Every placement of the spec's cols x rows cells, under each quarter turn of the walked
    grid, that the walked squares fill: a list of (quads (Q,) in the spec's order, turns
    {quad: k})."""
    quads = sorted(cells)
    xy = np.array([cells[q] for q in quads])
    found = []
    for quarter in range(4):
        turned = xy.copy()
        for _ in range(quarter):                   # a clockwise quarter turn: (x, y) -> (-y, x)
            turned = np.column_stack([-turned[:, 1], turned[:, 0]])
        at = {tuple(c): q for c, q in zip(turned.tolist(), quads)}
        low, high = turned.min(axis=0), turned.max(axis=0)
        for x0 in range(low[0], high[0] - spec.cols + 2):
            for y0 in range(low[1], high[1] - spec.rows + 2):
                members = [at.get((x0 + c, y0 + r)) for r in range(spec.rows)
                           for c in range(spec.cols)]
                if None not in members:
                    found.append((members, {q: (turns[q] + quarter) % 4 for q in members}))
    return found


def _ordered(quads: np.ndarray, members, turns) -> np.ndarray:
    """(rows * cols, 4, 2) quads in spec order, corners top-left, top-right, bottom-right,
    bottom-left (spec.square_corner_ids' order)."""
    # corner j starts side j, which faces _DIRECTIONS[(j + k) % 4]: the corner starting the
    # up-facing side, j = -k, is the top-left one
    return np.stack([np.roll(quads[q], turns[q], axis=0) for q in members])


def _uprightness(ordered: np.ndarray) -> float:
    """How upright a labelled grid looks: its x axis along the image's x and its page-down
    along the image's y (sum of the cosines)."""
    right = (ordered[:, 1] + ordered[:, 2] - ordered[:, 0] - ordered[:, 3]).sum(axis=0)
    down = (ordered[:, 3] + ordered[:, 2] - ordered[:, 0] - ordered[:, 1]).sum(axis=0)
    return float(right[0] / np.linalg.norm(right) + down[1] / np.linalg.norm(down))


def assemble_grid(quads: np.ndarray, spec: SquareGridSpec,
                  options: SquareGridOptions = SquareGridOptions()) -> Grid:
    """The spec's grid among the quads (Q, 4, 2) (module docstring, steps 2 and 3): the
    connected squares must hold exactly one cols x rows block of cells (one block, under
    the 2 or 4 labellings its symmetry allows); a block among squares linked from the
    background is taken, two blocks (a larger board) refuse the view."""
    if len(quads) == 0:
        return Grid(None, "no dark squares found")
    links = _neighbours(quads, spec.pitch / spec.square_size, options.neighbour_tolerance)
    largest, seen = 0, set()
    for seed in range(len(quads)):
        if seed in seen:
            continue
        cells, turns = _walk(seed, links)
        seen.update(cells)
        largest = max(largest, len(cells))
        windows = _windows(cells, turns, spec) if len(cells) >= spec.rows * spec.cols else []
        blocks = {frozenset(members) for members, _ in windows}
        if len(blocks) > 1:
            return Grid(None, f"found {len(cells)} squares in one grid holding "
                        f"{len(blocks)} blocks of the spec's {spec.cols}x{spec.rows}: the board "
                        "is larger than the spec (wrong target)")
        if blocks:
            labelled = [_ordered(quads, members, turned) for members, turned in windows]
            return Grid(max(labelled, key=_uprightness))
    if largest > spec.rows * spec.cols:
        return Grid(None, f"found {largest} squares in one grid, but no complete block of the "
                    f"spec's {spec.cols}x{spec.rows}: wrong target, or squares not found")
    return Grid(None, f"found {largest} of the {spec.rows * spec.cols} squares in one grid: a "
                "square grid is identified only when every square is seen (partial view, "
                "or squares not found)")


# ----------------------------------------------------------------------------- 4. corners

def edge_growth(corners: np.ndarray, spec: SquareGridSpec) -> float:
    """How far (px) every edge of the squares in corners (rows * cols, 4, 2) (spec order)
    lies outside where the spec puts it, judged by the ratio of square to gap along the rows
    and columns: with every edge moved out by g, a gap of t' px between squares of mean side
    s' px were t' + 2 g and s' - 2 g, in the spec's ratio spacing / square_size = r, so
    g = (r s' - t') / (2 (1 + r)); the median over the grid (0 for a single square)."""
    lattice = corners[:, [0, 1, 3, 2]].reshape(spec.rows, spec.cols, 2, 2, 2)
    lattice = lattice.transpose(0, 2, 1, 3, 4).reshape(2 * spec.rows, 2 * spec.cols, 2)
    r = spec.spacing / spec.square_size
    estimates = []
    for grid in (lattice, lattice.transpose(1, 0, 2)):          # along rows, along columns
        sides = np.linalg.norm(grid[:, 1::2] - grid[:, 0::2], axis=-1)
        square = 0.5 * (sides[:, :-1] + sides[:, 1:])      # the squares on either side of
        gap = np.linalg.norm(grid[:, 2::2] - grid[:, 1:-1:2], axis=-1)   # the gap: the
        # foreshortening of a tilted board grows along the row as fast as the gap does
        estimates.append(((r * square - gap) / (2 * (1 + r))).ravel())
    values = np.concatenate(estimates)
    values = values[np.isfinite(values)]
    return float(np.median(values)) if len(values) else 0.0


class Refined(NamedTuple):
    """refine_quads' result: corners (Q, 4, 2), covariances (Q, 4, 2, 2) px^2, ok (Q, 4),
    growth_px the edge growth corrected (edge_growth; 0 when not corrected), side_px the
    squares' median side."""

    corners: np.ndarray
    covariances: np.ndarray
    ok: np.ndarray
    growth_px: float
    side_px: float


def refine_quads(grey: np.ndarray, quads: np.ndarray, spec: SquareGridSpec,
                 options: SquareGridOptions = SquareGridOptions()) -> Refined:
    """The corners of quads (Q, 4, 2) (spec order, clockwise) from their sides' edge fits
    (targets.square_edges), twice, then moved by the edge growth (module docstring)."""
    grey = np.asarray(grey, float)
    gap = spec.spacing / spec.square_size
    corners, sigma = quads, 1.0
    for _ in range(2):
        m, u, n, h = side_frames(corners)
        reach = np.clip(3.0 * sigma + 1.5, 2.5, np.maximum(0.45 * gap * 2 * h, 2.5))
        fits = fit_sides(grey, m, u, n, h, half_width=reach, end_gap=reach, sigma=sigma,
                         curved=options.curved_edges)
        found, covariance, ok = corners_of_quads(fits)
        sigma = float(np.median(fits.sigma[fits.ok])) if fits.ok.any() else sigma
        corners = np.where(ok[..., None], found, corners)
    growth = edge_growth(corners, spec) if options.correct_growth else 0.0
    if growth:
        corners, covariance, ok = corners_of_quads(fits, grow=-growth)
    ok &= np.linalg.norm(corners - quads, axis=-1) <= options.max_shift_px
    ok &= np.linalg.eigvalsh(np.nan_to_num(covariance, nan=np.inf)).max(axis=-1) \
        <= options.max_sd_px ** 2
    side = float(np.median(2 * h))
    return Refined(corners, covariance, ok, growth, side)


def _diagonals_light(grey: np.ndarray, quads: np.ndarray, spec: SquareGridSpec) -> bool:
    """Do the gaps beyond the squares' inner corners look white?  Sampled half way along
    the diagonal to the next square's corner, against the squares' own centres and the
    gaps between row neighbours: a chessboard's dark squares (an exact square grid with
    spacing = square_size, every other row shifted) touch there."""
    if spec.rows < 2 or spec.cols < 2:
        return True
    grid = quads.reshape(spec.rows, spec.cols, 4, 2)
    centres = grid.mean(axis=2)
    # bottom-right corner of square (r, c) towards the top-left corner of (r + 1, c + 1)
    diagonal = 0.5 * (grid[:-1, :-1, 2] + grid[1:, 1:, 0])
    between_rows = 0.5 * (grid[:, :-1, 1] + grid[:, 1:, 0])     # mid-gap of row neighbours
    dark, light, probe = (cv2.remap(grey.astype(np.float32),
                                    xy.reshape(-1, 1, 2)[..., 0].astype(np.float32),
                                    xy.reshape(-1, 1, 2)[..., 1].astype(np.float32),
                                    cv2.INTER_LINEAR).ravel()
                          for xy in (centres, between_rows, diagonal))
    threshold = 0.5 * (np.median(dark) + np.median(light))
    return bool(np.mean(probe > threshold) >= MIN_LIGHT_DIAGONALS)


def detect_square_grid(image: np.ndarray, spec: SquareGridSpec,
                       options: SquareGridOptions = SquareGridOptions()) -> PointSet:
    """The spec's corners in one image (module docstring): ids (M,) spec point ids, pixels
    (M, 2), covariances (M, 2, 2) px^2; M = 0 with `problem` when the grid is refused.
    orientation_known is False (the board is symmetric)."""
    grey = as_grey_u8(image)
    grid, problems = Grid(None), []
    for binary in _binaries(grey, options):
        grid = assemble_grid(_dedupe(find_quads(binary, options)), spec, options)
        if grid.quads is not None:
            break
        problems.append(grid.problem)
    if grid.quads is None:
        return _refused(max(problems, key=_found))
    if not _diagonals_light(grey, grid.quads, spec):
        return _refused(f"found {spec.cols}x{spec.rows} dark squares whose corners touch their "
                        "diagonal neighbours: a chessboard, not a square grid (wrong target)")
    found = refine_quads(grey, grid.quads, spec, options)
    if abs(found.growth_px) > MAX_GROWTH * found.side_px:
        return _refused(f"found {spec.cols}x{spec.rows} squares, but their gaps are not "
                        f"{spec.spacing / spec.square_size:.3g} of a square as the spec says "
                        f"(every edge {found.growth_px:+.2f} px off on {found.side_px:.0f} px "
                        "squares): wrong spacing or square_size, or the wrong target")
    ids = spec.square_corner_ids()
    ok = found.ok
    order = np.argsort(ids[ok])
    return PointSet(ids[ok][order], found.corners[ok][order],
                    refined=np.ones(int(ok.sum()), bool),
                    covariances=found.covariances[ok][order], orientation_known=False)


def _refused(problem: str) -> PointSet:
    return PointSet(np.zeros(0, int), np.zeros((0, 2)), problem=problem, orientation_known=False)


def _found(problem: str) -> int:
    """The number of squares a refusal found (to report the threshold that came closest)."""
    words = problem.split()
    return int(words[1]) if len(words) > 1 and words[0] == "found" and words[1].isdigit() else 0
