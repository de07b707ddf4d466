"""Ids for the ellipses of a disk target (CamCal §3 d): lattices placed on the spec's faces
by the orientation dot and their extent (CamCal's two planes: the face with the dot is the
left face, the other continues its rows across the fold), then the disks a first pass
missed looked for again where their identified neighbours put them (targets.disks'
docstring gives the rules for partial views).
"""
from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple, Sequence

import cv2
import numpy as np
from scipy.spatial import cKDTree

from rigcal.errors import InputError
from rigcal.targets import edges as edge_lib
from rigcal.targets.disk_ellipses import FITTERS, DiskOptions, Ellipses, fit_chain_set
from rigcal.targets.disk_lattices import (SHAPE_TOLERANCE, Lattice, cut_at_fold,
                                          ellipse_shapes, find_lattices)
from rigcal.targets.specs.base import TargetSpec


class DiskDetection(NamedTuple):
    """Disks matched to a target spec (M points, sorted by id).

    ids (M,) int spec point ids; centres (M, 2) ellipse centres, pixels; ellipses (M, 5);
    covariances (M, 2, 2) px^2; messages: why faces or disks were refused (empty if none);
    num_ellipses: how many ellipses the image gave before matching.
    """

    ids: np.ndarray
    centres: np.ndarray
    ellipses: np.ndarray
    covariances: np.ndarray
    messages: tuple[str, ...]
    num_ellipses: int


# ----------------------------------------------------------------------------- faces and ids

@dataclasses.dataclass(frozen=True)
class Face:
    """One planar grid of a target: cols x rows disks, ids first_id + row*cols + col,
    with or without the orientation dot in the cell of disks (0,0)-(1,1)."""

    cols: int
    rows: int
    first_id: int
    has_marker: bool
    fold_cells: float = 0.0       # CamCal's right face: fold to column 0, in grid steps


def _diskgrid_faces(spec) -> tuple[Face, ...]:
    return (Face(spec.cols, spec.rows, 0, spec.orientationMarker),)


def _camcal_faces(spec) -> tuple[Face, ...]:
    n = spec.cols * spec.rows
    fold = spec.margin / spec.spacing               # both faces: margin from the fold
    return (Face(spec.cols, spec.rows, 0, spec.orientationMarker, fold),
            Face(spec.cols, spec.rows, n, False, fold))


FACE_LAYOUTS: dict[str, Callable[[TargetSpec], tuple[Face, ...]]] = {
    "diskgrid": _diskgrid_faces,
    "camcal_planes": _camcal_faces,
}

# The four in-plane rotations of lattice coordinates (handedness kept).
_ROTATIONS = (np.array([[1, 0], [0, 1]]), np.array([[0, -1], [1, 0]]),
              np.array([[-1, 0], [0, -1]]), np.array([[0, 1], [-1, 0]]))


def homography(src: np.ndarray, dst: np.ndarray) -> np.ndarray | None:
    """Least-squares homography (3, 3) mapping points src (N, 2) to dst (N, 2), N >= 4,
    or None when they are degenerate (e.g. all on one line)."""
    if len(src) < 4 or np.linalg.matrix_rank(src - src.mean(axis=0), tol=1e-6) < 2:
        return None
    H, _ = cv2.findHomography(src.astype(np.float64), dst.astype(np.float64), 0)
    return H


def apply_homography(H: np.ndarray, points: np.ndarray) -> np.ndarray:
    """points (N, 2) mapped by the homography H (3, 3)."""
    mapped = np.column_stack([points, np.ones(len(points))]) @ H.T
    return mapped[:, :2] / mapped[:, 2:]


def _marker_cell(lattice: Lattice, centres, sizes, marker_candidates) -> np.ndarray | None:
    """Lattice coords (2,) of the lower corner of the cell holding the dot, or None.

    The dot is the disk whose position, mapped into lattice coordinates by a homography of
    its nearest lattice disks, is a cell centre (a homography maps the cell's centre to
    the intersection of its diagonals: exact under perspective, unlike the mean of the
    four corners), and whose size is about half theirs. The cell's corner disks need
    not all be seen (a view cut through the first column keeps its dot)."""
    if len(marker_candidates) == 0 or len(lattice.index) < 4:
        return None
    image_points = centres[lattice.index]
    tree = cKDTree(image_points)
    for m in marker_candidates:
        _, near = tree.query(centres[m], k=min(9, len(lattice.index)))
        H = homography(image_points[near], lattice.coords[near].astype(float))
        if H is None:
            continue
        q = apply_homography(H, centres[m][None])[0]
        cell = np.floor(q)
        ratio = sizes[m] / np.median(sizes[lattice.index[near[:4]]])
        if np.all(np.abs(q - cell - 0.5) < 0.15) and 0.3 < ratio < 0.7 \
                and np.all(cell >= lattice.coords.min(axis=0) - 1) \
                and np.all(cell <= lattice.coords.max(axis=0)):
            return cell.astype(int)
    return None


def _placements(coords: np.ndarray, face: Face, marker: np.ndarray | None):
    """[(grid (L, 2) (col, row) coords, inside (L,) bool)] for every rotation that puts the
    dot's cell at the face's first cell (with a dot) or the lattice's corner at (0, 0)."""
    found = []
    for R in _ROTATIONS:
        rotated = coords @ R.T
        if marker is not None:
            cell = np.array([marker, marker + [1, 0], marker + [0, 1], marker + [1, 1]]) @ R.T
            grid = rotated - cell.min(axis=0)
        else:
            grid = rotated - rotated.min(axis=0)
        found.append((grid, np.all((grid >= 0) & (grid < [face.cols, face.rows]), axis=1)))
    return found


def _fitting(placements, face: Face, marker) -> list[np.ndarray]:
    """The grids of placements that fit the face entirely. Without the dot, the lattice
    must span the whole face (every row and every column seen): only then is its place in
    the grid fixed; disks missing inside it (glare, a broken edge chain) just get no id."""
    full = [grid for grid, inside in placements if inside.all()]
    if marker is not None:
        return full
    return [g for g in full if np.array_equal(g.max(axis=0) + 1, [face.cols, face.rows])]


def _top_left_first(placements, lattice: Lattice, centres) -> np.ndarray:
    """Of several placements, the one whose disk (0, 0) is nearest the image's top-left."""
    def corner_score(grid):
        # where disk (0, 0) is (or would be, if it is missing): a homography of the others
        H = homography(grid.astype(float), centres[lattice.index])
        return apply_homography(H, np.zeros((1, 2)))[0].sum()
    return min(placements, key=corner_score)


def _assign_face(lattice, face: Face, centres, sizes, markers, messages, name, *,
                 split: bool = False):
    """(ids (L',), rest Lattice or None) of a lattice as `face`, or None with the reason
    appended to messages. split: the lattice may run on into another face (CamCal's two
    planes meet edge to edge): the placement of the dot that keeps most disks on the face
    wins, the disks beyond it are returned as `rest`."""
    marker = _marker_cell(lattice, centres, sizes, markers) if face.has_marker else None
    if face.has_marker and marker is None:
        messages.append(f"{name}: orientation dot not found; {len(lattice.index)} disks left "
                        "without ids (the dot must be in view)")
        return None
    placements = _placements(lattice.coords, face, marker)
    if split and marker is not None:
        counts = [int(inside.sum()) for _, inside in placements]
        best = int(np.argmax(counts))
        if counts.count(counts[best]) == 1 and not placements[best][1].all():
            grid, inside = placements[best]
            rest = Lattice(lattice.index[~inside], lattice.coords[~inside]
                           - lattice.coords[~inside].min(axis=0))
            ids = face.first_id + grid[inside, 1] * face.cols + grid[inside, 0]
            return ids, Lattice(lattice.index[inside], lattice.coords[inside]), rest
    fitting = _fitting(placements, face, marker)
    if not fitting:
        messages.append(f"{name}: {len(lattice.index)} disks do not fit the {face.cols}x"
                        f"{face.rows} grid" + ("" if marker is not None else
                                              " (without a dot, every row and column of "
                                              "the grid must be in view)"))
        return None
    if len(fitting) > 1:
        if marker is not None:
            messages.append(f"{name}: partial view fits the grid in {len(fitting)} ways; "
                            "ids refused")
            return None
        grid = _top_left_first(fitting, lattice, centres)
    else:
        grid = fitting[0]
    return face.first_id + grid[:, 1] * face.cols + grid[:, 0], lattice, None


def _fold_images(left_ids, left_lattice, left_face: Face, centres) -> np.ndarray | None:
    """(rows, 2) images of the fold points of the left face's rows, or None.

    In the target, left row r (z = 0, y = y_r) and right row r (x = W, y = y_r) meet on
    the fold at (W, y_r, 0), which is left grid column cols - 1 + fold_cells: a
    homography of the left face's disks carries it into the image."""
    grid = np.column_stack([(left_ids - left_face.first_id) % left_face.cols,
                            (left_ids - left_face.first_id) // left_face.cols]).astype(float)
    H = homography(grid, centres[left_lattice.index])
    if H is None:
        return None
    fold_col = left_face.cols - 1 + left_face.fold_cells
    rows = np.arange(left_face.rows, dtype=float)
    return apply_homography(H, np.column_stack([np.full(len(rows), fold_col), rows]))


_GRID_SLACK = 0.3      # fold points must land this close (grid steps) to where they belong


def _right_grid(lattice: Lattice, face: Face, fold: np.ndarray, centres):
    """(col, row) grid coords (L, 2) of a right-face lattice, or None: of the four
    rotations of its coordinates, the one in which the left rows' fold points (rows, 2)
    line up as its column -fold_cells, rows 0, 1, ... (via a homography of the lattice)."""
    best, best_misfit = None, np.inf
    for R in _ROTATIONS:
        coords = (lattice.coords @ R.T).astype(float)
        H = homography(centres[lattice.index], coords)
        if H is None:
            return None
        q = apply_homography(H, fold)                               # fold points in lattice coords
        col0 = q[:, 0].mean() + face.fold_cells           # lattice coord of column 0
        row0 = np.mean(q[:, 1] - np.arange(len(q)))       # lattice coord of row 0
        misfit = max(np.abs(q[:, 0] - q[:, 0].mean()).max(),
                     np.abs(q[:, 1] - np.arange(len(q)) - row0).max(),
                     abs(col0 - round(col0)), abs(row0 - round(row0)))
        if misfit < best_misfit:
            best_misfit = misfit
            best = np.rint(coords - [col0, row0]).astype(int)
    return best if best_misfit < _GRID_SLACK else None


def _assign_right_face(lattices, face: Face, left_ids, left_lattice, left_face, centres,
                       messages):
    """(index, ids) of CamCal's right face, or None: rows continue the left face's rows
    across the fold, column 0 is the one next to the fold (spec numbering); any part of
    the face whose place is fixed this way gets ids."""
    fold = _fold_images(left_ids, left_lattice, left_face, centres)
    if fold is None:
        messages.append("right face: the left face is too small to place the fold")
        return None
    for lattice in lattices:
        grid = _right_grid(lattice, face, fold, centres)
        if grid is None:
            continue
        inside = np.all((grid >= 0) & (grid < [face.cols, face.rows]), axis=1)
        if inside.all():
            return lattice.index, face.first_id + grid[:, 1] * face.cols + grid[:, 0]
    messages.append(f"right face: no lattice of {', '.join(str(len(l.index)) for l in lattices)}"
                    " disks lines up with the left face's rows at the fold")
    return None


def _split_markers(centres: np.ndarray, sizes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(disk mask, marker-candidate indices): a dot is about half the size of its nearest
    neighbours (compared locally: a steep view's far disks are much smaller than its near
    ones, so a global median would call them dots)."""
    if len(sizes) < 5:
        return np.ones(len(sizes), bool), np.zeros(0, int)
    _, near = cKDTree(centres).query(centres, k=5)
    local = np.median(sizes[near[:, 1:]], axis=1)
    small = sizes < 0.7 * local
    return ~small, np.nonzero(small)[0]


def match_to_spec(ellipses: Ellipses, spec: TargetSpec, *,
                  options: DiskOptions = DiskOptions()) -> DiskDetection:
    """Ids for the ellipses of an image of `spec` (CamCal §3 d); see the module docstring."""
    if spec.kind not in FACE_LAYOUTS:
        raise InputError(f"the disk detector serves {', '.join(FACE_LAYOUTS)} targets, not "
                         f"{spec.kind!r}", field="spec")
    faces = FACE_LAYOUTS[spec.kind](spec)
    messages: list[str] = []
    centres = ellipses.params[:, :2]
    sizes = np.sqrt(ellipses.params[:, 2] * ellipses.params[:, 3])
    chosen: list[tuple[np.ndarray, np.ndarray]] = []
    if len(ellipses) >= 5:
        disks, markers = _split_markers(centres, sizes)
        lattices = find_lattices(centres, sizes, eligible=disks, max_lattices=len(faces) + 2,
                                 shapes=ellipse_shapes(ellipses.params),
                                 tolerance=options.match_tolerance)
        if len(faces) > 1:
            lattices = [part for lattice in lattices
                        for part in cut_at_fold(lattice, centres, jump=2 * faces[1].fold_cells)]
        chosen = _assign_lattices(lattices, faces, centres, sizes, markers, messages)
    else:
        messages.append(f"only {len(ellipses)} ellipses found: no grid")
    if not chosen:
        if not messages:
            messages.append("no grid of disks found")
        return _empty_detection(messages, len(ellipses))
    index = np.concatenate([c[0] for c in chosen])
    ids = np.concatenate([c[1] for c in chosen])
    order = np.argsort(ids)
    index, ids = index[order], ids[order]
    return DiskDetection(ids.astype(int), centres[index], ellipses.params[index],
                         ellipses.covariances[index], tuple(messages), len(ellipses))


def _assign_lattices(lattices, faces, centres, sizes, markers, messages):
    """[(ellipse index, ids)] per face that got ids."""
    if not lattices:
        messages.append("no grid of disks found")
        return []
    lattices = sorted(lattices, key=lambda l: -len(l.index))
    first_face = faces[0]
    name = "grid" if len(faces) == 1 else "left face"
    for n, lattice in enumerate(lattices):
        # the left face is the one with the dot; try the largest lattices first
        assigned = _assign_face(lattice, first_face, centres, sizes, markers,
                                [] if n < len(lattices) - 1 else messages, name,
                                split=len(faces) > 1)
        if assigned is not None:
            break
    else:
        return []
    ids, left, rest = assigned
    chosen = [(left.index, ids)]
    if len(faces) > 1:
        others = [l for l in lattices if l is not lattice]
        if rest is not None and len(rest.index) >= 6:
            others.insert(0, rest)
        if not others:
            messages.append("right face not found")
        else:
            right = _assign_right_face(others, faces[1], ids, left, first_face, centres,
                                       messages)
            if right is not None:
                chosen.append(right)
    return chosen


def _empty_detection(messages, num_ellipses) -> DiskDetection:
    return DiskDetection(np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 5)),
                         np.zeros((0, 2, 2)), tuple(messages), num_ellipses)


# ----------------------------------------------------------------------------- completion

# A disk looked for again must be this close to where its neighbours put it (grid steps).
_COMPLETION_SLACK = 0.25
# Local hysteresis thresholds, as fractions of the window's strongest gradient (CamCal's
# -s/-S ratio of 1/2 kept): glare or shade can leave a disk's whole edge below -S 40.
_LOCAL_HIGH, _LOCAL_LOW = 0.5, 0.25


def _grid_of(ids: np.ndarray, face: Face) -> np.ndarray:
    return np.column_stack([(ids - face.first_id) % face.cols,
                            (ids - face.first_id) // face.cols]).astype(float)


def _local_prediction(grid_known, image_known, cell):
    """(image position (2,), image step (float)) of grid cell (2,) from the 8 nearest
    known disks (a local homography: lens distortion bends the grid), or None."""
    k = min(8, len(grid_known))
    near = np.argsort(np.linalg.norm(grid_known - cell, axis=1))[:k]
    if np.linalg.norm(grid_known[near[0]] - cell) > 1.5:
        return None
    H = homography(grid_known[near], image_known[near])
    if H is None:
        return None
    p, px, py = apply_homography(H, np.array([cell, cell + [1, 0], cell + [0, 1]]))
    return p, min(np.linalg.norm(px - p), np.linalg.norm(py - p))


def _find_one(grads, position, step, reference, options: DiskOptions):
    """Ellipse params (5,) and covariance (2, 2) of the disk near position (2,) found with
    local hysteresis thresholds, or None. reference (5,): a neighbour's ellipse (its
    size and shape must match)."""
    h, w = grads.magnitude.shape
    half = int(np.ceil(0.75 * step))
    x, y = int(round(position[0])), int(round(position[1]))
    if not (0 <= x < w and 0 <= y < h):
        return None
    # clipped to the image: a disk cut by the border gives no closed chain
    window = (slice(max(y - half, 0), min(y + half + 1, h)),
              slice(max(x - half, 0), min(x + half + 1, w)))
    peak = float(grads.magnitude[window].max())
    if peak < 1.0:
        return None
    local = dataclasses.replace(options.edges, low_threshold=_LOCAL_LOW * peak,
                                high_threshold=_LOCAL_HIGH * peak)
    sub = edge_lib.Gradients(grads.gx[window], grads.gy[window], grads.magnitude[window],
                             None if grads.grey is None else grads.grey[window])
    chains = edge_lib.closed_chain_set(sub, edge_lib.edge_map(sub, local), local)
    _, fits = fit_chain_set(chains, options)
    if fits is None:
        return None
    size = np.sqrt(reference[2] * reference[3])
    offset = np.array([window[1].start, window[0].start], float)
    for params, covariance in zip(fits.params, fits.covariances):
        params = np.concatenate([params[:2] + offset, params[2:]])     # window -> image
        if np.linalg.norm(params[:2] - position) > _COMPLETION_SLACK * step:
            continue
        if abs(np.log(np.sqrt(params[2] * params[3]) / size)) > 0.4 or \
                np.linalg.norm(np.diff(ellipse_shapes(np.array([params, reference])),
                                       axis=0)) > SHAPE_TOLERANCE:
            continue
        fitter = FITTERS[options.fit]
        zone = min(fitter.zone_factor * options.edges.blur_size, 0.25 * step)
        refined, refined_covariance = fitter.refine(params[None], covariance[None, :2, :2],
                                                    grads, np.array([zone]))
        return refined[0], refined_covariance[0]
    return None


def complete_faces(found: DiskDetection, grads: edge_lib.Gradients, faces: Sequence[Face], *,
                   options: DiskOptions = DiskOptions(), rounds: int = 4) -> DiskDetection:
    """found plus the disks of its faces that the first pass missed, looked for again where
    their identified neighbours put them, with hysteresis thresholds set by the local
    contrast (CamCal's fixed -s/-S miss edges dimmed by glare or shade). Only cells of a
    face that already has ids are searched, so a found disk's id is never in doubt; up to
    `rounds` passes."""
    ids, centres = list(found.ids), list(found.centres)
    ellipses, covariances = list(found.ellipses), list(found.covariances)
    for face in faces:
        on_face = (found.ids >= face.first_id) & (found.ids < face.first_id + face.cols * face.rows)
        if on_face.sum() < 6:
            continue
        grid_known = _grid_of(found.ids[on_face], face)
        image_known = found.centres[on_face]
        known = set(found.ids[on_face])
        for missing in range(face.first_id, face.first_id + face.cols * face.rows):
            if missing in known:
                continue
            cell = _grid_of(np.array([missing]), face)[0]
            predicted = _local_prediction(grid_known, image_known, cell)
            if predicted is None:
                continue
            nearest = np.argmin(np.linalg.norm(grid_known - cell, axis=1))
            result = _find_one(grads, *predicted, found.ellipses[on_face][nearest], options)
            if result is not None:
                ids.append(missing)
                centres.append(result[0][:2])
                ellipses.append(result[0])
                covariances.append(result[1])
    if len(ids) == len(found.ids):
        return found
    order = np.argsort(ids)
    grown = found._replace(ids=np.array(ids)[order], centres=np.array(centres)[order],
                           ellipses=np.array(ellipses)[order],
                           covariances=np.array(covariances)[order])
    # each pass predicts from the disks found so far: a missing block is filled from its rim
    return complete_faces(grown, grads, faces, options=options, rounds=rounds - 1) \
        if rounds > 1 else grown
