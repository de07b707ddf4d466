"""ChArUco corners: markers from cv2.aruco, each chessboard corner identified by the markers
around it, then located by rigcal's own fit of the board's printed pattern around it.

1. Markers: cv2.aruco.detectMarkers (OpenCV 4.6's API) with the spec's dictionary, without
   OpenCV's corner refinement, correcting all the bits the dictionary can, then
   refineDetectedMarkers with the board's layout; ids not on the board, and ids seen twice in
   one image, are dropped.  First with one adaptive-threshold window (options.first_window);
   where that reads fewer than FEW_MARKERS, or markers whose corners cannot grow (one row),
   and steps 2-5 place little of the board, again with OpenCV's other windows (3 and 23 px),
   merged with the first search's markers.
2. Identification (partial views): a corner is used only when its id is certain: a marker
   whose square touches it and at least one more marker on the 4 x 4 squares around it are
   detected, and one homography (least squares over their corners) maps all their corners
   within `agree_squares` of the local square's side (pixels) onto the image; of three or
   more markers, one off that homography may be left out.  One marker alone (the others occluded or
   cut off by the image's edge) identifies nothing: a misdecoded marker would put its
   corners' ids in the wrong place, and independent markers agreeing exclude that.  (One
   marker's own homography extrapolates OpenCV's unrefined marker corners badly: 0.3 of a
   square two squares away at 60 degrees of tilt.)
3. Sub-pixel: the board's exact pattern (squares, marker gaps and bits, from the spec) over a
   patch of +-patch_half_squares around the corner is warped by a homography, integrated over
   every pixel, blurred and fitted to the raw grey levels (the AprilGrid template fit,
   targets/native/tag_template_fit.cc, whose model takes any cell pattern); the corner is the
   homography's image of the vertex, with the covariance of the fit.  Not cv2.cornerSubPix,
   whose saddle search is biased under tilt and blur (bench/charuco.py measures both).
   A fit that fails, moves more than max_shift_squares from the prediction or explains too
   little of the patch drops its corner.  Near the image's edge the patch shrinks about the
   corner until it lies inside the image (PATCH_FRACTIONS), the smallest cut by the edge.

4. Growth: where markers are too small or blurred to be read (steep tilt), a corner next to
   located ones is predicted by a homography through the located corners around it (an
   affine map through 3 or 4; they are sub-pixel, so a one-square slip is impossible) and
   fitted as in step 3.  The fit checks the id: one square off, the pattern's colours are
   swapped and its marker bits differ, and the fit fails or leaves its prediction.
   Repeated while corners are added; a corner whose fit failed is not fitted again from
   the same prediction.

5. Pattern: a view whose markers identify no corner (none read, or one) is placed by the
   board's whole pattern, the black squares' lattice and every marker's bits at once
   (targets/charuco_pattern.py), refused unless that is decisive.  The squares are
   cv2.aruco's undecoded candidates, else rigcal's own search (charuco_pattern.black_squares:
   at steep tilt blur joins the squares at their corners and cv2.aruco finds too few).  Where
   the markers' corners cannot grow (one row of them: markers read along one edge), the
   pattern's corners are added when it puts the markers' corners where they were found.

A board identified neither way is refused for the view (PointSet.problem says why).  The
markers fix the board's orientation: orientation_known is always True.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import numpy as np

from rigcal.targets.apriltag_passes import as_grey_u8
from rigcal.targets.apriltag_refine import MIN_EXPLAINED_VARIANCE, UNCHECKED_STEP_PX
from rigcal.targets.detections import PointSet
from rigcal.targets.specs.charuco import CharucoSpec

DETECTOR_VERSION = "7"   # 3: region in squares; 4: own squares; 5: lattice; 6: one row; 7: blobs


@dataclasses.dataclass(frozen=True)
class CharucoOptions:
    """How corners are identified and fitted (module docstring); lengths in board squares.

    patch_half_squares  half side of the fitted patch around a corner: 0.5 reaches into the
                        markers' bits (their edges inform the homography), and stays where
                        one homography models the board under lens distortion
    agree_squares       markers' predictions of a corner must agree this well (a wrong id is
                        a whole square off; one marker's extrapolated prediction errs by
                        ~0.1 square with OpenCV's unrefined marker corners)
    max_shift_squares   the fitted corner, and the fitted patch's corners, stay this close to
                        their predictions
    min_explained       the fit explains at least this fraction of the patch's variance
    error_correction_rate  cv2.aruco's: the share of a dictionary's correctable bits it
                        corrects; OpenCV's 0.6 (one bit of DICT_5X5_100's three) lost 5 of 17
                        markers at 1.5 px blur and 3 % noise in bench/charuco.py, 1.0 none;
                        a marker it misreads is left out by the agreement of step 2
    refine_markers      cv2.aruco.refineDetectedMarkers: the board's layout, through the
                        markers found, recovers the rejected candidates where markers belong
    grow                step 4: corners beside located ones, where no marker could be read
    pattern             step 5: a view where the markers identify nothing placed by the whole
                        pattern (targets/charuco_pattern.py)
    first_window        cv2.aruco's adaptive threshold window (px) of the first search; where
                        it reads fewer than FEW_MARKERS and the pattern does not place the
                        board, OpenCV's others of (3, 13, 23) are tried, merged with it
                        (None: only OpenCV's three).  Two agreeing markers and
                        growth need fewer markers than OpenCV finds: on bench/charuco.py's
                        renders 13 alone finds 302 of the 321 markers the three find, in a
                        third of the time (the 3 px window thresholds sensor noise into
                        many contours), and loses no corner
    """

    patch_half_squares: float = 0.5
    agree_squares: float = 0.25
    max_shift_squares: float = 0.25
    min_explained: float = MIN_EXPLAINED_VARIANCE
    initial_blur_px: float = 1.0
    threads: int = 1
    error_correction_rate: float = 1.0
    refine_markers: bool = True
    grow: bool = True
    pattern: bool = True
    first_window: int | None = 13

    def as_json(self) -> dict:
        return dataclasses.asdict(self)


class Markers(NamedTuple):
    """ArUco markers of the board found in one image (K markers): ids (K,) marker ids of the
    spec, corners (K, 4, 2) pixels in OpenCV's order (top-left, top-right, bottom-right,
    bottom-left of the printed marker); twice (D,) the board's ids found more than once,
    left out (two boards of one dictionary in view); candidates (C, 4, 2) the quads
    cv2.aruco found but did not decode (black squares, unread markers)."""

    ids: np.ndarray
    corners: np.ndarray
    twice: np.ndarray = np.zeros(0, int)
    candidates: np.ndarray = np.zeros((0, 4, 2))


class Identified(NamedTuple):
    """Corners whose ids the markers make certain (M corners).

    ids         (M,) spec point ids
    seeds       (M, 2) the agreeing predictions' mean, pixels
    quads       (M, 4, 2) start of the patch fit: images of the patch's corners
                (-h, -h), (h, -h), (h, h), (-h, h) (squares, about the corner)
    square_px   (M,) the shorter side of the corner's local square in the image, pixels
    """

    ids: np.ndarray
    seeds: np.ndarray
    quads: np.ndarray
    square_px: np.ndarray


@functools.lru_cache(maxsize=16)
def _dictionary(name: str):
    import cv2
    return cv2.aruco.Dictionary_get(getattr(cv2.aruco, name))


@functools.lru_cache(maxsize=16)
def _marker_board(spec: CharucoSpec):
    """cv2.aruco.Board of the spec's markers (OpenCV's layout, or the legacy one)."""
    import cv2
    corners = spec.marker_corners()
    points = np.concatenate([corners, np.zeros(corners.shape[:2] + (1,))], -1)
    return cv2.aruco.Board_create(points.astype(np.float32), _dictionary(spec.dictionary),
                                  np.arange(len(corners), dtype=np.int32))


def find_markers(grey: np.ndarray, spec: CharucoSpec,
                 options: CharucoOptions = CharucoOptions(), *,
                 window: int | tuple[int, ...] | None = None) -> Markers:
    """The board's markers in grey (H, W) uint8; ids off the board or seen twice dropped.
    window: cv2.aruco's adaptive threshold with this window (px), or these (evenly
    spaced), not its default three (3, 13, 23)."""
    import cv2
    parameters = cv2.aruco.DetectorParameters_create()
    parameters.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE   # ours refines corners
    parameters.errorCorrectionRate = options.error_correction_rate
    if window is not None:
        sizes = np.atleast_1d(window).astype(int)
        parameters.adaptiveThreshWinSizeMin = int(sizes[0])
        parameters.adaptiveThreshWinSizeMax = int(sizes[-1])
        parameters.adaptiveThreshWinSizeStep = int(sizes[1] - sizes[0]) if len(sizes) > 1 else 10
    corners, ids, rejected = cv2.aruco.detectMarkers(grey, _dictionary(spec.dictionary),
                                                     parameters=parameters)
    if options.refine_markers and ids is not None and len(ids):
        corners, ids, _, _ = cv2.aruco.refineDetectedMarkers(
            grey, _marker_board(spec), corners, ids, rejected, parameters=parameters)
    candidates = np.asarray(rejected, float).reshape(-1, 4, 2)
    if ids is None or len(ids) == 0:
        return Markers(np.zeros(0, int), np.zeros((0, 4, 2)), candidates=candidates)
    ids = np.asarray(ids, int).reshape(-1)
    corners = np.asarray(corners, float).reshape(-1, 4, 2)
    unique, counts = np.unique(ids, return_counts=True)
    twice = unique[(counts > 1) & (unique < spec.num_markers)]
    keep = (ids < spec.num_markers) & ~np.isin(ids, twice)
    return Markers(ids[keep], corners[keep], twice, candidates)


def _apply(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(..., 2) pixels of points xy (..., 2) under homographies H (..., 3, 3)."""
    p = np.einsum("...ij,...j->...i", H, np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], -1))
    return p[..., :2] / p[..., 2:]


def _homographies(board: np.ndarray, pixels: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """(N, 3, 3) least-squares homographies (DLT, pixels normalized) mapping board (N, P, 2)
    to pixels (N, P, 2), each over its points of weight (N, P) 1 (0: left out)."""
    w = weight[..., None]
    count = np.maximum(weight.sum(axis=1), 1)[:, None]
    mean = (pixels * w).sum(axis=1) / count                           # (N, 2)
    spread = np.sqrt((((pixels - mean[:, None]) ** 2).sum(-1) * weight).sum(1) / count[:, 0])
    scale = np.sqrt(2) / np.maximum(spread, 1e-12)                    # Hartley's
    q = (pixels - mean[:, None]) * scale[:, None, None]
    x, y, u, v = board[..., 0], board[..., 1], q[..., 0], q[..., 1]
    one, zero = np.ones_like(x), np.zeros_like(x)
    rows = np.concatenate([np.stack([x, y, one, zero, zero, zero, -u * x, -u * y, -u], -1),
                           np.stack([zero, zero, zero, x, y, one, -v * x, -v * y, -v], -1)],
                          axis=1) * np.concatenate([w, w], axis=1)
    _, vectors = np.linalg.eigh(np.einsum("npi,npj->nij", rows, rows))
    normalized = vectors[:, :, 0].reshape(-1, 3, 3)                  # smallest eigenvalue
    undo = np.zeros_like(normalized)
    undo[:, 0, 0] = undo[:, 1, 1] = 1.0 / scale
    undo[:, :2, 2] = mean
    undo[:, 2, 2] = 1.0
    return undo @ normalized


def _neighbours(spec: CharucoSpec, markers: Markers):
    """For every inner corner id: (rows of the detected markers whose square touches the
    corner, rows of those on the 4 x 4 squares around it)."""
    squares = spec.marker_squares()[markers.ids]                     # (K, 2) col, row
    vertices = (spec.points()[:, :2] / spec.square_size).round().astype(int)
    # Square (i, j) touches vertex (X, Y) when X - 1 <= i <= X and Y - 1 <= j <= Y.
    lag = vertices[:, None, :] - squares[None]                       # (N, K, 2)
    touching = np.all((lag >= 0) & (lag <= 1), axis=-1)
    near = np.all((lag >= -1) & (lag <= 2), axis=-1)
    return touching, near


def identify_corners(spec: CharucoSpec, markers: Markers,
                     options: CharucoOptions = CharucoOptions()) -> Identified:
    """The corners whose ids the markers make certain: a touching marker and at least one
    more on the 4 x 4 squares around the corner, all on one local homography within
    options.agree_squares of the local square's side (of three or more, the one farthest off
    it may be left out)."""
    h = options.patch_half_squares
    empty = Identified(np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 4, 2)), np.zeros(0))
    if len(markers.ids) < 2:
        return empty
    touching, near = _neighbours(spec, markers)
    corners = np.flatnonzero(touching.any(axis=1) & (near.sum(axis=1) >= 2))
    if len(corners) == 0:
        return empty
    # Every corner's markers (at most 8 on the 4 x 4 squares), in board squares about it.
    slots = min(8, near.shape[1])
    rows = np.argsort(~near[corners], axis=1, kind="stable")[:, :slots]     # (N, S)
    used = np.take_along_axis(near[corners], rows, axis=1)
    touches = np.take_along_axis(touching[corners], rows, axis=1)
    vertex = spec.points()[corners, :2] / spec.square_size                 # (N, 2)
    board = spec.marker_corners()[markers.ids][rows] / spec.square_size - vertex[:, None, None]
    pixels = markers.corners[rows]                                          # (N, S, 4, 2)
    n = len(corners)
    # One marker may be left out, and only from three or more: a board read with the wrong
    # layout (a legacy board as a modern one) has markers a square off in alternate rows,
    # and leaving out markers until two agree would find them.
    for dropped in range(2):
        H = _homographies(board.reshape(n, -1, 2), pixels.reshape(n, -1, 2),
                          np.repeat(used, 4, axis=1).astype(float))
        residual = np.linalg.norm(_apply(H[:, None, None], board) - pixels, axis=-1).max(-1)
        residual = np.where(used, residual, 0.0)                           # (N, S)
        ends = _apply(H[:, None], np.array([[0.0, 0.0], [1, 0], [0, 1]]))  # (N, 3, 2)
        square_px = np.linalg.norm(ends[:, 1:] - ends[:, :1], axis=-1).min(axis=1)
        off = residual.max(axis=1) > options.agree_squares * square_px
        if not off.any() or dropped == 1:
            break
        # Leave out the marker farthest off the homography, where one is off.
        worst = np.argmax(residual, axis=1)
        drop = off & (used.sum(axis=1) >= 3)
        used[np.flatnonzero(drop), worst[drop]] = False
    certain = ~off & (used.sum(axis=1) >= 2) & (used & touches).any(axis=1) \
        & np.all(np.isfinite(ends), axis=(1, 2))
    patch = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    return Identified(corners[certain], ends[certain, 0], _apply(H[certain, None], patch),
                      square_px[certain])


@functools.lru_cache(maxsize=8)
def _patch_bounds(spec: CharucoSpec) -> np.ndarray:
    """(B,) where the printed pattern changes along either axis within one square of any
    corner (square units about the corner): square sides, marker sides and bit edges."""
    gap, bit = spec.marker_gap / spec.square_size, spec.marker_size / spec.square_size / \
        spec.marker_bits
    edges = [-1.0, 0.0, 1.0]
    for start in (-1.0, 0.0):
        edges.extend(start + gap + bit * np.arange(spec.marker_bits + 1))
    return np.unique(np.round(np.clip(edges, -1.0, 1.0), 12))


def _patch_values(spec: CharucoSpec, ids: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """(M, B + 1, B + 1) float32 albedo [v][u] of every interval pair around corners ids."""
    return _patch_table(spec, np.asarray(bounds, float).tobytes())[ids]


@functools.lru_cache(maxsize=8)
def _patch_table(spec, bounds: bytes) -> np.ndarray:
    """_patch_values of every corner of the board (bounds: the (B,) float64 array's bytes),
    once per board: the growth loop asks for a few corners at a time."""
    bounds = np.frombuffer(bounds)
    middle = np.concatenate([[bounds[0] - 0.01], 0.5 * (bounds[1:] + bounds[:-1]),
                             [bounds[-1] + 0.01]])
    u, v = np.meshgrid(middle, middle)                      # [v][u]
    vertices = spec.points()[:, :2]
    xy = vertices[:, None, None, :] + spec.square_size * np.stack([u, v], -1)[None]
    table = spec.board_albedo(xy).astype(np.float32)
    table.setflags(write=False)          # shared by the cache
    return table


def _vertex_of_quad(quads: np.ndarray) -> np.ndarray:
    """(..., 2) intersection of the diagonals of quads (..., 4, 2): the image of the patch's
    centre (a homography keeps lines)."""
    a, c, b, d = quads[..., 0, :], quads[..., 2, :], quads[..., 1, :], quads[..., 3, :]
    r, s = c - a, d - b
    cross = r[..., 0] * s[..., 1] - r[..., 1] * s[..., 0]
    w = b - a
    t = (w[..., 0] * s[..., 1] - w[..., 1] * s[..., 0]) / cross
    return a + t[..., None] * r


def _vertex_covariance(quads: np.ndarray, covariance: np.ndarray) -> np.ndarray:
    """(M, 2, 2) covariance of _vertex_of_quad from the quads' (M, 8, 8), by central
    differences of the (smooth, near-linear) intersection."""
    m = len(quads)
    step = 1e-4
    delta = step * np.eye(8)                                          # (8, 8): coordinate k
    moved = quads.reshape(m, 1, 8) + np.concatenate([delta, -delta])[None]   # (M, 16, 8)
    vertex = _vertex_of_quad(moved.reshape(m, 16, 4, 2))              # (M, 16, 2)
    J = np.swapaxes(vertex[:, :8] - vertex[:, 8:], 1, 2) / (2 * step)   # (M, 2, 8)
    return J @ covariance @ np.swapaxes(J, 1, 2)


#: Fractions of the patch tried, largest first, for a corner near the image's edge: a patch
#: cut by the edge leaves a strip that holds the homography loosely and pulls the corner
#: (0.12 px on a strip of a third of the patch), so the patch shrinks about the corner until
#: it lies inside the image.  The smallest is fitted cut by the edge (its pixels inside the
#: image only) when half of it lies inside (CUT_FRACTION): smaller patches (0.15 of the
#: patch, ~3 px about the corner) leave the fit too few pixels and fail; none: the corner is
#: dropped.  bench/charuco.py: 0.01-0.07 px off the truth for cut corners 5-10 px inside.
PATCH_FRACTIONS = (1.0, 0.75, 0.5, 0.3)
CUT_FRACTION = 0.5
CUT_MIN_PX = 4.0


def _reach_inside(shape: tuple[int, int], found: Identified) -> tuple[np.ndarray, np.ndarray]:
    """(reach (M,), cut (M,) bool): the largest PATCH_FRACTIONS whose patch (scaled about
    the corner) lies inside an image of `shape` (H, W) with its pixel centres, or the
    smallest cut by the image's edge (CUT_FRACTION of it inside; cut True); 0 where none is."""
    height, width = shape
    reach, cut = np.zeros(len(found.ids)), np.zeros(len(found.ids), bool)
    # A cut patch only about a corner CUT_MIN_PX inside: closer, too little of the pattern
    # is left to hold the fit (an ECoCheck corner 3.8 px inside went 5 px astray).
    away = np.all((found.seeds >= CUT_MIN_PX)
                  & (found.seeds <= [width - 1 - CUT_MIN_PX, height - 1 - CUT_MIN_PX]), axis=1)
    for fraction, scale in [(PATCH_FRACTIONS[-1], CUT_FRACTION)] + \
            [(f, 1.0) for f in PATCH_FRACTIONS[::-1]]:
        quads = found.seeds[:, None] + scale * fraction * (found.quads - found.seeds[:, None])
        inside = np.all((quads >= 0) & (quads <= [width - 1, height - 1]), axis=(1, 2))
        inside &= away | (scale == 1.0)
        reach = np.where(inside, fraction, reach)
        cut = np.where(inside, scale < 1.0, cut)
    return reach, cut


def _square_to_quads(quads: np.ndarray) -> np.ndarray:
    """(M, 3, 3) homographies taking the unit square (0, 0), (1, 0), (1, 1), (0, 1) to quads
    (M, 4, 2), in closed form (Heckbert 1989, "Fundamentals of texture mapping", 2.2.3)."""
    x, y = quads[..., 0], quads[..., 1]
    dx1, dx2, dx3 = x[:, 1] - x[:, 2], x[:, 3] - x[:, 2], x[:, 0] - x[:, 1] + x[:, 2] - x[:, 3]
    dy1, dy2, dy3 = y[:, 1] - y[:, 2], y[:, 3] - y[:, 2], y[:, 0] - y[:, 1] + y[:, 2] - y[:, 3]
    with np.errstate(all="ignore"):
        det = dx1 * dy2 - dx2 * dy1
        g = (dx3 * dy2 - dx2 * dy3) / det
        h = (dx1 * dy3 - dx3 * dy1) / det
    H = np.empty((len(quads), 3, 3))
    for row, c in ((0, x), (1, y)):
        H[:, row] = np.stack([c[:, 1] - c[:, 0] + g * c[:, 1], c[:, 3] - c[:, 0] + h * c[:, 3],
                              c[:, 0]], -1)
    H[:, 2] = np.stack([g, h, np.ones_like(g)], -1)
    return H


def _region_corners(H: np.ndarray, reach: np.ndarray) -> np.ndarray:
    """(M, 4, 2) images of the patch's corners scaled by reach (M,) about its centre under
    the patch's maps H (M, 3, 3) (_square_to_quads: the patch's corners are the unit
    square's)."""
    corners = 0.5 + 0.5 * reach[:, None, None] * np.array([[-1.0, -1], [1, -1], [1, 1], [-1, 1]])
    return _apply(H[:, None], corners)


#: |J_predicted^-1 J_fitted - I| (spectral norm) of the patch's maps at the vertex, at most:
#: a quarter turn makes it sqrt(2), a half turn 2; a prediction from the markers or the
#: located corners is a few per cent off (<= 0.05 on tests/test_charuco.py's partial view).
MAX_TURN = 0.5


def _turn_at_vertex(fitted: np.ndarray, predicted: np.ndarray) -> np.ndarray:
    """(M,) |J_p^-1 J_f - I|_2 of the Jacobians at the patch's centre of the patch's maps
    fitted and predicted (M, 3, 3) (_square_to_quads)."""
    step = 1e-3
    probe = 0.5 + np.array([[step, 0.0], [-step, 0.0], [0.0, step], [0.0, -step]])
    jacobians = []
    for H in (fitted, predicted):
        p = _apply(H[:, None], probe)                                   # (M, 4, 2)
        jacobians.append(np.stack([p[:, 0] - p[:, 1], p[:, 2] - p[:, 3]], -1) / (2 * step))
    fitted_j, (a, b, c, d) = jacobians[0], np.moveaxis(jacobians[1].reshape(-1, 4), 1, 0)
    det = a * d - b * c                                                  # 2 x 2 inverse
    with np.errstate(all="ignore"):
        inverse = np.stack([np.stack([d, -b], -1), np.stack([-c, a], -1)], 1) / det[:, None, None]
        relative = inverse @ fitted_j - np.eye(2)
    bad = ~np.all(np.isfinite(relative), axis=(1, 2))
    relative[bad] = 0.0
    return np.where(bad, np.inf, np.linalg.norm(relative, ord=2, axis=(1, 2)))


def refine_corners(grey: np.ndarray, spec: CharucoSpec, found: Identified,
                   options: CharucoOptions = CharucoOptions(), *,
                   bounds: np.ndarray | None = None, region_in_squares: bool = False):
    """(pixels (M, 2), covariance (M, 2, 2) px^2, ok (M,)) of the identified corners by the
    patch fit (module docstring, step 3).  Serves any board with square_size, points() and
    board_albedo() (targets/ecocheck.py too) given the bounds (B,) of its pattern around a
    corner, in squares (default: the ChArUco board's, _patch_bounds).  region_in_squares:
    the fitted region's corners stay options.max_shift_squares from their predictions in
    the predicted map's board squares, not in pixels of the local square's shorter side
    (detect_charuco's; at 70 degrees of tilt a square is 3-4 times longer than it is wide
    in the image, and a prediction's perspective error along its length dropped corners
    fitted within 0.1 px of the truth)."""
    if len(found.ids) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros(0, bool)
    bounds = _patch_bounds(spec) if bounds is None else bounds
    reach, cut = _reach_inside(grey.shape, found)
    pixels, covariance, ok = _fit_patches(grey, spec, found, options, bounds, reach, cut,
                                          region_in_squares)
    # A cut patch whose fit failed, once more with a larger region (cut further): the
    # smallest may hold too few pixels of the pattern across a foreshortened square.
    again = np.flatnonzero(~ok & cut)
    if len(again):
        subset = Identified(*(field[again] for field in found))
        more = _fit_patches(grey, spec, subset, options, bounds,
                            np.full(len(again), CUT_RETRY_FRACTION), np.ones(len(again), bool),
                            region_in_squares)
        for whole, part in zip((pixels, covariance, ok), more):
            whole[again] = np.where(more[2].reshape((-1,) + (1,) * (part.ndim - 1)),
                                    part, whole[again])
    return pixels, covariance, ok


#: The region tried again, cut by the image's edge, where the smallest cut one fails.
CUT_RETRY_FRACTION = 0.5


def _fit_patches(grey: np.ndarray, spec, found: Identified, options: CharucoOptions,
                 bounds: np.ndarray, reach: np.ndarray, cut: np.ndarray,
                 region_in_squares: bool):
    """refine_corners' (pixels, covariance, ok) of fits over regions reach (M,) of the
    patch (fractions about the corner), cut (M,) by the image's edge."""
    from rigcal.targets import _apriltag
    h = options.patch_half_squares
    values = _patch_values(spec, found.ids, bounds)
    patch = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    region = h * np.column_stack([-reach, reach])
    fitted, ok, _, contrast, _, explained, covariance, _ = _apriltag.fit_tag_templates(
        grey, found.quads, patch, bounds, values, region,
        initial_sigma=float(options.initial_blur_px), unchecked_step_px=UNCHECKED_STEP_PX,
        threads=int(options.threads))
    pixels = _vertex_of_quad(fitted)
    # The vertex, the fitted region's corners and the fitted map's turn at the vertex stay
    # near their predictions: a patch turned by 90 degrees fits a chessboard corner whose
    # colours are swapped (the corner beside it, on a board of the wrong layout), and a
    # patch over an occluder slides.  Of a region cut by the image's edge, the corners of
    # its inner half (inside the image): beyond, the homography is loose.  (The whole
    # region's otherwise: its inner half let an ECoCheck corner 5 px astray through.)  The
    # turn: a small region's corners move little when turned.
    limit = options.max_shift_squares * found.square_px
    inner = np.where(cut, CUT_FRACTION, 1.0) * reach
    fitted_map, predicted_map = _square_to_quads(fitted), _square_to_quads(found.quads)
    moved = np.linalg.norm(pixels - found.seeds, axis=-1) <= limit
    if region_in_squares:
        moved &= _region_shift_squares(fitted_map, predicted_map, inner, h) \
            <= options.max_shift_squares
    else:
        moved &= np.linalg.norm(_region_corners(fitted_map, inner)
                                - _region_corners(predicted_map, inner),
                                axis=-1).max(axis=1) <= limit
    turn = _turn_at_vertex(fitted_map, predicted_map)
    ok = ok & (reach > 0) & np.all(np.isfinite(pixels), axis=-1) & (contrast > 0) \
        & (explained >= options.min_explained) & moved & (turn <= MAX_TURN)
    return pixels, _vertex_covariance(fitted, covariance), ok


def _region_shift_squares(fitted: np.ndarray, predicted: np.ndarray, reach: np.ndarray,
                          half: float) -> np.ndarray:
    """(M,) how far the fitted region's corners (maps fitted (M, 3, 3), region reach (M,))
    lie from the predicted region's, in the predicted map's board squares (half: the patch's
    half side, squares)."""
    seen = _apply(np.linalg.inv(predicted)[:, None], _region_corners(fitted, reach))
    where = 0.5 + 0.5 * reach[:, None, None] * np.array([[-1.0, -1], [1, -1], [1, 1], [-1, 1]])
    return 2 * half * np.linalg.norm(seen - where, axis=-1).max(axis=1)


def grow_corners(spec: CharucoSpec, ids: np.ndarray, pixels: np.ndarray,
                 options: CharucoOptions = CharucoOptions()) -> Identified:
    """The corners next to located ones (ids (M,), pixels (M, 2)) that the lattice predicts:
    an inner corner not located yet with at least MIN_AFFINE_SUPPORT located corners, in two
    rows and two columns, on the 5 x 5 vertices around it, one of them its neighbour, all on
    one local homography (affine map below MIN_GROWTH_SUPPORT) within options.agree_squares
    (module docstring, step 4)."""
    h = options.patch_half_squares
    empty = Identified(np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 4, 2)), np.zeros(0))
    vertices = (spec.points()[:, :2] / spec.square_size).round().astype(int)
    located = np.zeros(len(vertices), bool)
    located[ids] = True
    where = np.full(len(vertices), -1)
    where[ids] = np.arange(len(ids))
    lag = vertices[None, :, :] - vertices[:, None, :]                 # (N, N, 2): j about i
    distance = np.abs(lag).max(axis=-1)
    support = located[None, :] & (distance <= 2) & (distance > 0)
    candidates = np.flatnonzero(~located & (support & (distance == 1)).any(axis=1)
                                & (support.sum(axis=1) >= MIN_AFFINE_SUPPORT))
    if len(candidates) == 0:
        return empty
    slots = min(24, len(ids))
    rows = np.argsort(~support[candidates], axis=1, kind="stable")[:, :slots]   # (C, S)
    used = np.take_along_axis(support[candidates], rows, axis=1)
    board = lag[candidates[:, None], rows].astype(float)                       # (C, S, 2)
    seen = pixels[np.maximum(where[rows], 0)]
    spread = [np.array([len(np.unique(b[u, k])) for b, u in zip(board, used)]) for k in (0, 1)]
    # Few located corners (a board whose markers are mostly unread) predict by an affine map:
    # one square from its support the perspective it leaves out is below the fit's reach.
    few = used.sum(axis=1) < MIN_GROWTH_SUPPORT
    H = np.where(few[:, None, None], _affine_maps(board, seen, used.astype(float)),
                 _homographies(board, seen, used.astype(float)))
    residual = np.where(used, np.linalg.norm(_apply(H[:, None], board) - seen, axis=-1), 0.0)
    ends = _apply(H[:, None], np.array([[0.0, 0.0], [1, 0], [0, 1]]))
    square_px = np.linalg.norm(ends[:, 1:] - ends[:, :1], axis=-1).min(axis=1)
    certain = (spread[0] >= 2) & (spread[1] >= 2) & np.all(np.isfinite(ends), axis=(1, 2)) \
        & (residual.max(axis=1) <= options.agree_squares * square_px)
    patch = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    return Identified(candidates[certain], ends[certain, 0], _apply(H[certain, None], patch),
                      square_px[certain])


#: Located corners a grown corner's local homography needs (8 unknowns: 4 would fit
#: exactly); with 3 or 4 (in two rows and two columns) an affine map predicts it.
MIN_GROWTH_SUPPORT = 5
MIN_AFFINE_SUPPORT = 3


def _affine_maps(board: np.ndarray, pixels: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """(N, 3, 3) least-squares affine maps board (N, P, 2) -> pixels (N, P, 2) over the
    points of weight (N, P) 1, as homographies."""
    design = np.concatenate([board, np.ones(board.shape[:-1] + (1,))], -1) * weight[..., None]
    normal = np.einsum("npi,npj->nij", design, design) + 1e-12 * np.eye(3)
    rhs = np.einsum("npi,npj->nij", design, pixels * weight[..., None])
    A = np.linalg.solve(normal, rhs)                                  # (N, 3, 2)
    out = np.zeros((len(board), 3, 3))
    out[:, :2] = np.swapaxes(A, 1, 2)
    out[:, 2, 2] = 1.0
    return out


def corners_from_markers(grey: np.ndarray, spec: CharucoSpec, markers: Markers,
                         options: CharucoOptions = CharucoOptions()) -> PointSet:
    """Steps 2-4 of the module docstring on markers found in grey (H, W) uint8."""
    found = identify_corners(spec, markers, options)
    pixels, covariance, ok = refine_corners(grey, spec, found, options, region_in_squares=True)
    if not ok.any():
        return PointSet(np.zeros(0, int), np.zeros((0, 2)), problem=_refusal(markers, found))
    failed = dict(zip(found.ids[~ok], found.seeds[~ok]))
    ids, pixels, covariance = found.ids[ok], pixels[ok], covariance[ok]
    while options.grow:
        grown = _untried(grow_corners(spec, ids, pixels, options), failed)
        more, more_covariance, more_ok = refine_corners(grey, spec, grown, options,
                                                        region_in_squares=True)
        failed.update(zip(grown.ids[~more_ok], grown.seeds[~more_ok]))
        if not more_ok.any():
            break
        ids = np.concatenate([ids, grown.ids[more_ok]])
        pixels = np.concatenate([pixels, more[more_ok]])
        covariance = np.concatenate([covariance, more_covariance[more_ok]])
    order = np.argsort(ids)
    return PointSet(ids[order], pixels[order], refined=np.ones(len(ids), bool),
                    covariances=covariance[order], orientation_known=True)


#: A corner whose fit failed is fitted again only from a prediction this much (of its
#: square) away from the failed one: the same start fails alike (and a large patch, near a
#: fisheye's image circle, costs ~15 ms a fit).
RETRY_MOVE_SQUARES = 0.02


def _untried(grown: Identified, failed: dict) -> Identified:
    """grown (M corners) without those predicted where their fit already failed (failed:
    id -> seed (2,) pixels)."""
    keep = np.array([i not in failed
                     or np.linalg.norm(seed - failed[i]) > RETRY_MOVE_SQUARES * side
                     for i, seed, side in zip(grown.ids, grown.seeds, grown.square_px)], bool)
    return Identified(*(field[keep] for field in grown)) if len(grown.ids) else grown


def detect_charuco(image: np.ndarray, spec: CharucoSpec,
                   options: CharucoOptions = CharucoOptions()) -> PointSet:
    """The board's corners whose ids are certain, sub-pixel (module docstring).

    image (H, W) or (H, W, 3).  Returns PointSet: ids (M,) OpenCV's ChArUco corner ids,
    pixels (M, 2) ((0, 0) = centre of the top-left pixel), covariances (M, 2, 2) px^2,
    refined all True, orientation_known True; M = 0 with `problem` when the board cannot be
    identified in the image.
    """
    grey = as_grey_u8(image)
    markers = find_markers(grey, spec, options, window=options.first_window)
    found = corners_from_markers(grey, spec, markers, options)
    enough = (len(markers.ids) >= FEW_MARKERS and _can_grow(spec, found.ids)) \
        or len(found.ids) >= ENOUGH * len(spec.points())
    if options.first_window is None or (len(found.ids) and enough):
        return _or_pattern(grey, spec, markers, found, options)
    if not len(found.ids):
        placed, _ = _placed_by_pattern(grey, spec, markers, options)
        if len(placed.ids):
            return placed
    # Few markers or none read with one window: OpenCV's three may read more.
    more_markers = _search_again(grey, spec, options, markers)
    more = corners_from_markers(grey, spec, more_markers, options)
    if len(more.ids) > len(found.ids):
        found, markers = more, more_markers
    if len(found.ids) and not _can_grow(spec, found.ids):
        # Corners in one row, or too few to grow from (three markers along an edge): the
        # whole pattern may place the rest, kept only where it puts the markers' corners
        # where they were found.
        placed, _ = _placed_by_pattern(grey, spec, markers, options)
        return _agreeing_union(found, placed)
    if len(found.ids):
        return found
    # The own square search found the same squares before the second: not again.
    return _or_pattern(grey, spec, more_markers, more, options, own_squares=False)


def _can_grow(spec: CharucoSpec, ids: np.ndarray) -> bool:
    """Whether growth (step 4) can spread from the corners ids: MIN_AFFINE_SUPPORT of them,
    in two rows and two columns at least."""
    vertices = (spec.points()[ids, :2] / spec.square_size).round().astype(int)
    return len(ids) >= MIN_AFFINE_SUPPORT and len(np.unique(vertices[:, 0])) >= 2 \
        and len(np.unique(vertices[:, 1])) >= 2


#: A corner found by both the markers and the pattern lies this close in both (px): the
#: same fit of the same corner from two predictions; a placement a square off is 10+ px off.
AGREE_PX = 1.0


def _agreeing_union(found: PointSet, placed: PointSet) -> PointSet:
    """found (its ids certain by the markers) with the corners of placed (by the whole
    pattern) added, where placed puts the found corners it has within AGREE_PX of where they
    were found, at least one, and no other of its corners there; found alone otherwise."""
    if not len(placed.ids) or not np.isin(found.ids, placed.ids).any():
        return found
    position = dict(zip(placed.ids.tolist(), placed.pixels))
    for i, pixel in zip(found.ids.tolist(), found.pixels):
        near = np.linalg.norm(placed.pixels - pixel, axis=-1) <= AGREE_PX
        if (i in position and np.linalg.norm(position[i] - pixel) > AGREE_PX) \
                or np.any(near & (placed.ids != i)):
            return found
    extra = ~np.isin(placed.ids, found.ids)
    ids = np.concatenate([found.ids, placed.ids[extra]])
    order = np.argsort(ids)
    return PointSet(ids[order], np.concatenate([found.pixels, placed.pixels[extra]])[order],
                    refined=np.ones(len(ids), bool),
                    covariances=np.concatenate([found.covariances,
                                                placed.covariances[extra]])[order],
                    orientation_known=True)


#: cv2.aruco.detectMarkers' adaptive threshold windows (px) by default: 3 to 23 in steps of 10.
OPENCV_WINDOWS = (3, 13, 23)


def _search_again(grey: np.ndarray, spec: CharucoSpec, options: CharucoOptions,
                  first: Markers) -> Markers:
    """The markers of OpenCV's windows: those of the first search (options.first_window)
    merged with a search of the others (not the same window twice)."""
    rest = tuple(w for w in OPENCV_WINDOWS if w != options.first_window)
    if len(rest) == len(OPENCV_WINDOWS):
        return find_markers(grey, spec, options)
    return _merged(find_markers(grey, spec, options, window=rest), first)


def _merged(second: Markers, first: Markers) -> Markers:
    """second's markers and candidates, with first's (K1) where second has none alike: its
    ids second did not read, its candidates whose centre is over a pixel from all of
    second's; ids seen twice in either are left out."""
    twice = np.union1d(first.twice, second.twice).astype(int)
    extra = ~np.isin(first.ids, second.ids)
    ids = np.concatenate([second.ids, first.ids[extra]])
    corners = np.concatenate([second.corners, first.corners[extra]])
    keep = ~np.isin(ids, twice)
    candidates = second.candidates
    if len(first.candidates):
        distance = np.linalg.norm(first.candidates.mean(axis=1)[:, None]
                                  - candidates.mean(axis=1)[None], axis=-1)
        new = distance.min(axis=1, initial=np.inf) > 1.0
        candidates = np.concatenate([candidates, first.candidates[new]])
    return Markers(ids[keep], corners[keep], twice, candidates)


#: Markers read in the first search below which OpenCV's three windows are tried too
#: (unless growth reached ENOUGH of the board's corners from them): fewer may place too few
#: corners for growth (3 in two rows and two columns) to spread.
#: (The 3 px window reads foreshortened markers a few pixels across the tilt, and the
#: three's candidates feed the pattern: 3 px alone lost 18 % of the corners at 70 degrees
#: in bench/charuco.py --seed 22.)
FEW_MARKERS = 4
ENOUGH = 0.5


def _or_pattern(grey: np.ndarray, spec: CharucoSpec, markers: Markers, found: PointSet,
                options: CharucoOptions, *, own_squares: bool = True) -> PointSet:
    """found, or where it is empty the board placed by its whole pattern, or the refusal
    with both reasons."""
    if len(found.ids):
        return found
    placed, why = _placed_by_pattern(grey, spec, markers, options, own_squares=own_squares)
    if len(placed.ids):
        return placed
    return dataclasses.replace(found, problem=found.problem + why) if why else found


def _placed_by_pattern(grey: np.ndarray, spec: CharucoSpec, markers: Markers,
                       options: CharucoOptions, *,
                       own_squares: bool = True) -> tuple[PointSet, str]:
    """(corners, "" or "; why not"): step 5, where the markers (K) identify nothing: the
    whole pattern may still place the board (targets/charuco_pattern.py), its black squares
    taken from cv2.aruco's candidates, else (own_squares) from charuco_pattern.black_squares.
    Not with markers seen twice: another board of the dictionary is in view."""
    from rigcal.targets.charuco_pattern import MIN_SQUARES, black_squares, board_from_pattern
    nothing = PointSet(np.zeros(0, int), np.zeros((0, 2)))
    if not options.pattern or len(markers.twice):
        return nothing, ""
    why = ""
    for squares in [markers.candidates] + ([None] if own_squares else []):
        squares = black_squares(grey) if squares is None else squares
        if len(squares) < MIN_SQUARES:
            continue
        ids, corners = board_from_pattern(grey, spec, squares)
        if ids is None:
            why = why or f"; by its whole pattern: {corners}"
            continue
        placed = corners_from_markers(grey, spec, Markers(ids, corners), options)
        if len(placed.ids):
            return placed, ""
        why = why or f"; by its whole pattern: {placed.problem}"
    return nothing, why


def _refusal(markers: Markers, found: Identified) -> str:
    """Why no corner of the board was kept in a view."""
    if len(markers.ids) == 0 and len(markers.twice):
        return (f"the board's markers {_listed(markers.twice)} were each found more than once "
                "(two boards with the same markers in view?): none identifies the board")
    if len(markers.ids) == 0:
        return "no marker of the ChArUco board was found"
    shown = _listed(markers.ids)
    if len(found.ids) == 0:
        return (f"{len(markers.ids)} marker(s) of the board found (ids {shown}), but no corner "
                "is predicted alike by two of them: the board cannot be identified")
    return (f"{len(found.ids)} corner(s) identified by the markers (ids {shown}), but no "
            "sub-pixel fit of the pattern around them succeeded")


def _listed(ids: np.ndarray, most: int = 8) -> str:
    return ", ".join(str(i) for i in ids[:most]) + (", ..." if len(ids) > most else "")
