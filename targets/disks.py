"""Disk targets: ellipse detection, grid matching and the perspective bias (CamCal §3 a–d).

Pipeline of `detect_disks(image, spec)`:
  a) sub-pixel Canny–Deriche edges, b) closed chains (targets.edges, CamCal's options
     `-b -l -c -s -S` with its defaults, manual §4.5);
  c) one ellipse per closed chain (targets.ellipse): Fitzgibbon's direct fit, Gauss–Newton
     on the Sampson distances, then — by default — Ouellet's dual-conic fit on the image
     gradients of the chain's blur zone (`DiskOptions.fit`: "dual" or "edges"; the choice
     is measured by rig.bench_disks). Chains that are no ellipse (fit rms), too small,
     or closer than `-l` pixels to another ellipse are dropped;
  d) matching to the spec: a lattice is grown from the most regular disk (four neighbours
     in two opposite pairs), neighbour by neighbour with a linear prediction; the
     orientation dot (a disk of half radius in the cell between disks 0, 1, cols, cols+1)
     and the lattice's extent decide the ids. CamCal's two planes: the face with the dot
     is the left face (ids 0..cols*rows-1); the other lattice is the right face, its rows
     running the way the left face's do and its first column next to the fold.
Partial views: with the dot seen, any part of a face whose placement in the grid is
unique gets ids; otherwise (no dot, or several placements fit) the face is refused and
`DiskDetection.messages` says why. A spec without a dot (orientationMarker: false) needs
the whole grid and its ids follow the image: disk 0 is the corner nearest the image's
top-left.

Per point the detector gives: id, centre (the fitted ellipse's centre), the ellipse
(5 parameters, targets.ellipse) and the 2x2 centre covariance (px^2).

Perspective/distortion bias: the centre of the imaged ellipse is not the image of the
disk centre. `perspective_bias(project, R, t, circles)` projects every exact circle
boundary through the camera, fits its ellipse as the detector would, and returns
ellipse centre - projected disk centre; `corrected_centres` subtracts it. A calibration
uses it iteratively: bias at the current camera and pose, corrected centres, re-solve,
repeat (the bias depends on the parameters only weakly, so 2–3 rounds converge).
targets/ imports nothing of calib/: the camera is passed as a `project` callable
(points (..., 3) camera frame -> pixels (..., 2)), e.g. functools.partial of
rigcal.calib.project with the model and params.
"""
from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple, Sequence

import numpy as np
from scipy.spatial import cKDTree

from rigcal.errors import InputError
from rigcal.targets import edges as edge_lib
from rigcal.targets import ellipse as ellipse_lib
from rigcal.targets.spec import Circles, TargetSpec

DETECTOR_VERSION = "1"
ProjectFn = Callable[[np.ndarray], np.ndarray]


# ----------------------------------------------------------------------------- options, results

@dataclasses.dataclass(frozen=True)
class DiskOptions:
    """Disk detector options.

    edges           CamCal's edge/chain options (targets.edges.EdgeOptions)
    fit             "dual" (gradient dual conic, default) or "edges" (edge points only)
    max_fit_rms     chains whose edge points are farther (rms, pixels) from their ellipse
                    are no ellipse
    min_semi_minor  smallest semi-minor axis kept, pixels
    match_tolerance neighbour search radius when growing a lattice, fraction of the step
    """

    edges: edge_lib.EdgeOptions = edge_lib.EdgeOptions()
    fit: str = "dual"
    max_fit_rms: float = 0.5
    min_semi_minor: float = 2.5
    match_tolerance: float = 0.3

    def __post_init__(self):
        if self.fit not in FITTERS:
            raise InputError(f"must be one of {', '.join(FITTERS)}, got {self.fit!r}", field="fit")
        for name in ("max_fit_rms", "min_semi_minor", "match_tolerance"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise InputError(f"must be a positive number, got {value!r}", field=name)

    def as_json(self) -> dict:
        return {"blur_size": self.edges.blur_size, "min_distance": self.edges.min_distance,
                "closure_gap": self.edges.closure_gap, "low_threshold": self.edges.low_threshold,
                "high_threshold": self.edges.high_threshold, "fit": self.fit,
                "max_fit_rms": self.max_fit_rms, "min_semi_minor": self.min_semi_minor,
                "match_tolerance": self.match_tolerance}


class Ellipses(NamedTuple):
    """K ellipses found in an image: params (K, 5) (targets.ellipse), covariances (K, 2, 2)
    of the centres (px^2), rms (K,) edge-point distance to the ellipse (px)."""

    params: np.ndarray
    covariances: np.ndarray
    rms: np.ndarray

    def __len__(self) -> int:
        return len(self.params)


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


# ----------------------------------------------------------------------------- ellipse fitting

def _ring_pixels(params: np.ndarray, half_width: float, shape: tuple[int, int]):
    """Integer pixels (P, 2) within `half_width` (Sampson distance) of the ellipse (5,)."""
    cx, cy, a = params[0], params[1], params[2]
    reach = a + half_width + 1
    x0, x1 = int(max(np.floor(cx - reach), 0)), int(min(np.ceil(cx + reach), shape[1] - 1))
    y0, y1 = int(max(np.floor(cy - reach), 0)), int(min(np.ceil(cy + reach), shape[0] - 1))
    xs, ys = np.meshgrid(np.arange(x0, x1 + 1), np.arange(y0, y1 + 1))
    pixels = np.column_stack([xs.ravel(), ys.ravel()])
    near = np.abs(ellipse_lib.sampson_distances(pixels.astype(float), params)) <= half_width
    return pixels[near]


def _fit_edges(chain: edge_lib.Chain, initial: ellipse_lib.EllipseFit, grads, half_width):
    return initial


def _fit_dual(chain: edge_lib.Chain, initial: ellipse_lib.EllipseFit, grads, half_width):
    """Dual-conic fit on the gradients of the blur zone (CamCal's `-b`) around the edge
    (the zone is centred on the edge fit, within ~0.02 px of the truth: symmetric enough)."""
    pixels = _ring_pixels(initial.params, half_width, grads.magnitude.shape)
    if len(pixels) < 12:
        return initial
    g = np.column_stack([grads.gx[pixels[:, 1], pixels[:, 0]],
                         grads.gy[pixels[:, 1], pixels[:, 0]]])
    fit = ellipse_lib.fit_dual(pixels.astype(float), g, initial=initial.params)
    if not np.all(np.isfinite(fit.params)) or \
            np.linalg.norm(fit.params[:2] - initial.params[:2]) > 1.0:
        return initial                                 # the gradients disagree with the edges
    # the edge fit's covariance: the dual fit's residuals are not noise (fit_dual)
    return ellipse_lib.EllipseFit(fit.params, initial.covariance, initial.rms, fit.count)


FITTERS = {"edges": _fit_edges, "dual": _fit_dual}


def _fit_chain(chain: edge_lib.Chain, options: DiskOptions):
    """Edge-point EllipseFit of one chain, or None if it is no ellipse."""
    direct = ellipse_lib.fit_direct(chain.points)
    if not np.all(np.isfinite(direct)):
        return None
    fit = ellipse_lib.refine_geometric(chain.points, direct, iterations=4)
    if not (np.all(np.isfinite(fit.params)) and fit.rms <= options.max_fit_rms
            and fit.params[3] >= options.min_semi_minor):
        return None
    return fit


def _radius_towards(params: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """(K,) distance from the centre to the ellipse along +-direction: params (K, 5),
    unit directions (K, 2)."""
    c, s = np.cos(params[:, 4]), np.sin(params[:, 4])
    u = c * directions[:, 0] + s * directions[:, 1]
    v = -s * directions[:, 0] + c * directions[:, 1]
    return 1.0 / np.sqrt((u / params[:, 2]) ** 2 + (v / params[:, 3]) ** 2)


def _edge_gaps(params: np.ndarray, *, similar_size_only: bool = False) -> np.ndarray:
    """(K,) smallest distance from each ellipse's edge to another ellipse's edge, pixels,
    along the lines joining their centres (inf when alone). similar_size_only: only
    neighbours within 3/4..4/3 of its size count (CamCal's `-l` test; the orientation dot,
    half a disk, sits closer to its four disks by design and is exempt)."""
    if len(params) < 2:
        return np.full(len(params), np.inf)
    k = min(7, len(params))
    dist, idx = cKDTree(params[:, :2]).query(params[:, :2], k=k)
    i = np.repeat(np.arange(len(params)), k - 1)
    j = idx[:, 1:].ravel()
    d = np.maximum(dist[:, 1:].ravel(), 1e-12)
    direction = (params[j, :2] - params[i, :2]) / d[:, None]
    gap = d - _radius_towards(params[i], direction) - _radius_towards(params[j], direction)
    if similar_size_only:
        sizes = np.sqrt(params[:, 2] * params[:, 3])
        gap = np.where(np.abs(np.log(sizes[i] / sizes[j])) <= np.log(4 / 3), gap, np.inf)
    gaps = np.full(len(params), np.inf)
    np.minimum.at(gaps, i, gap)
    np.minimum.at(gaps, j, gap)
    return gaps


def find_ellipses(image: np.ndarray, *, options: DiskOptions = DiskOptions()) -> Ellipses:
    """All ellipses of closed edge chains in image (H, W) or (H, W, 3) (CamCal §3 a–c)."""
    grey = edge_lib.as_grey_float(image)
    grads = edge_lib.gradients(grey, sigma=options.edges.sigma)
    chains = edge_lib.closed_chains(grads, edge_lib.edge_map(grads, options.edges), options.edges)
    fitted = [(c, f) for c, f in ((c, _fit_chain(c, options)) for c in chains) if f is not None]
    if not fitted:
        return Ellipses(np.zeros((0, 5)), np.zeros((0, 2, 2)), np.zeros(0))
    params = np.array([f.params for _, f in fitted])
    keep = _edge_gaps(params, similar_size_only=True) >= options.edges.min_distance
    # the gradient zone never reaches halfway to a neighbour (the dot included)
    zones = np.minimum(options.edges.blur_size, 0.5 * _edge_gaps(params))
    refit = [FITTERS[options.fit](c, f, grads, zone)
             for (c, f), zone, k in zip(fitted, zones, keep) if k]
    if not refit:
        return Ellipses(np.zeros((0, 5)), np.zeros((0, 2, 2)), np.zeros(0))
    return Ellipses(np.array([f.params for f in refit]),
                    np.array([f.covariance[:2, :2] for f in refit]),
                    np.array([f.rms for f in refit]))


# ----------------------------------------------------------------------------- lattices

class Lattice(NamedTuple):
    """Disks of one grid seen in the image: index (L,) into the ellipses, coords (L, 2) int
    lattice coordinates (i along the first image axis u, j along v), with det[u v] > 0."""

    index: np.ndarray
    coords: np.ndarray


def _opposite_pairs(vectors: np.ndarray) -> list[tuple[int, int, float]]:
    """Pairs (a, b, residual) of neighbour vectors (4, 2) that point opposite ways."""
    pairs = []
    for a in range(len(vectors)):
        for b in range(a + 1, len(vectors)):
            scale = 0.5 * (np.linalg.norm(vectors[a]) + np.linalg.norm(vectors[b]))
            residual = np.linalg.norm(vectors[a] + vectors[b]) / scale
            if residual < 0.25:
                pairs.append((a, b, residual))
    return pairs


def _seed_basis(centres: np.ndarray, sizes: np.ndarray, free: np.ndarray):
    """(seed index, u (2,), v (2,)) of the most regular free disk, or None."""
    candidates = np.nonzero(free)[0]
    if len(candidates) < 5:
        return None
    tree = cKDTree(centres[candidates])
    _, near = tree.query(centres[candidates], k=5)
    best = None
    for row, i in enumerate(candidates):
        neighbours = candidates[near[row, 1:]]
        if np.any(np.abs(np.log(sizes[neighbours] / sizes[i])) > 0.5):
            continue
        vectors = centres[neighbours] - centres[i]
        pairs = _opposite_pairs(vectors)
        for p in range(len(pairs)):
            for q in range(p + 1, len(pairs)):
                (a, b, r1), (c, d, r2) = pairs[p], pairs[q]
                if len({a, b, c, d}) < 4:
                    continue
                u, v = vectors[a], vectors[c]
                sine = abs(u[0] * v[1] - u[1] * v[0]) / (np.linalg.norm(u) * np.linalg.norm(v))
                score = r1 + r2 + (1 - sine)
                if sine > 0.3 and (best is None or score < best[0]):
                    best = (score, i, u, v)
    if best is None:
        return None
    _, seed, u, v = best
    if u[0] * v[1] - u[1] * v[0] < 0:               # right-handed in the image (y down)
        v = -v
    return seed, u, v


_STEPS = ((1, 0), (-1, 0), (0, 1), (0, -1))


def _grow(centres, sizes, free, seed, u, v, tolerance) -> Lattice:
    """Breadth-first growth of a lattice from `seed`, predicting each neighbour linearly."""
    tree = cKDTree(centres)
    at = {(0, 0): seed}
    taken = {seed}
    queue = [(0, 0)]
    basis = {(1, 0): u, (0, 1): v}
    while queue:
        i, j = queue.pop(0)
        here = centres[at[(i, j)]]
        for di, dj in _STEPS:
            node = (i + di, j + dj)
            if node in at:
                continue
            behind = at.get((i - di, j - dj))
            if behind is not None:
                step = here - centres[behind]
            else:
                step = basis[(abs(di), abs(dj))] * (di + dj)
            predicted = here + step
            radius = tolerance * np.linalg.norm(step)
            hits = [k for k in tree.query_ball_point(predicted, radius)
                    if free[k] and k not in taken
                    and abs(np.log(sizes[k] / sizes[at[(i, j)]])) < 0.5]
            if not hits:
                continue
            k = min(hits, key=lambda k: np.linalg.norm(centres[k] - predicted))
            at[node] = k
            taken.add(k)
            queue.append(node)
    coords = np.array(list(at.keys()))
    return Lattice(np.array(list(at.values())), coords - coords.min(axis=0))


def find_lattices(centres: np.ndarray, sizes: np.ndarray, *, max_lattices: int,
                  eligible: np.ndarray | None = None, tolerance: float = 0.3,
                  min_disks: int = 6) -> list[Lattice]:
    """Up to max_lattices disjoint lattices among disks at centres (K, 2) of sizes (K,)
    (only `eligible` (K,) bool ones; the orientation dots are not)."""
    free = np.ones(len(centres), bool) if eligible is None else np.array(eligible, bool)
    lattices = []
    while len(lattices) < max_lattices:
        seeded = _seed_basis(centres, sizes, free)
        if seeded is None:
            break
        lattice = _grow(centres, sizes, free, *seeded, tolerance)
        free[lattice.index] = False
        if len(lattice.index) >= min_disks:
            lattices.append(lattice)
    return lattices


# ----------------------------------------------------------------------------- faces and ids

@dataclasses.dataclass(frozen=True)
class Face:
    """One planar grid of a target: cols x rows disks, ids first_id + row*cols + col,
    with or without the orientation dot in the cell of disks (0,0)-(1,1)."""

    cols: int
    rows: int
    first_id: int
    has_marker: bool


def _diskgrid_faces(spec) -> tuple[Face, ...]:
    return (Face(spec.cols, spec.rows, 0, spec.orientationMarker),)


def _camcal_faces(spec) -> tuple[Face, ...]:
    n = spec.cols * spec.rows
    return (Face(spec.cols, spec.rows, 0, spec.orientationMarker),
            Face(spec.cols, spec.rows, n, False))


FACE_LAYOUTS: dict[str, Callable[[TargetSpec], tuple[Face, ...]]] = {
    "diskgrid": _diskgrid_faces,
    "camcal_planes": _camcal_faces,
}

# The four in-plane rotations of lattice coordinates (handedness kept).
_ROTATIONS = (np.array([[1, 0], [0, 1]]), np.array([[0, -1], [1, 0]]),
              np.array([[-1, 0], [0, -1]]), np.array([[0, 1], [-1, 0]]))


def _marker_cell(lattice: Lattice, centres, sizes, marker_candidates) -> np.ndarray | None:
    """Lattice coords (2,) of the lower corner of the cell holding the dot, or None."""
    at = {tuple(c): k for c, k in zip(lattice.coords, lattice.index)}
    for (i, j), k in at.items():
        corners = [at.get((i + a, j + b)) for a, b in ((1, 0), (0, 1), (1, 1))]
        if any(c is None for c in corners):
            continue
        quad = centres[[k, *corners]]
        middle = quad.mean(axis=0)
        cell = np.linalg.norm(quad[3] - quad[0])
        for m in marker_candidates:
            if np.linalg.norm(centres[m] - middle) < 0.15 * cell \
                    and 0.3 < sizes[m] / np.mean(sizes[[k, *corners]]) < 0.7:
                return np.array([i, j])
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
    """The grids of placements that fit the face entirely (a face without its dot must be
    whole)."""
    full = [grid for grid, inside in placements if inside.all()]
    return full if marker is not None else [g for g in full if len(g) == face.cols * face.rows]


def _top_left_first(placements, lattice: Lattice, centres) -> np.ndarray:
    """Of several placements, the one whose disk (0, 0) is nearest the image's top-left."""
    def corner_score(grid):
        k = lattice.index[np.all(grid == 0, axis=1)][0]
        return centres[k].sum()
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
                                              " (a grid without a dot must be fully in view)"))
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


def _row_direction(lattice, ids, face: Face, centres) -> np.ndarray:
    """Mean image vector (2,) from one row to the next (row = (id - first) // cols)."""
    rows = (ids - face.first_id) // face.cols
    cols = (ids - face.first_id) % face.cols
    lookup = {(c, r): k for c, r, k in zip(cols, rows, lattice.index)}
    steps = [centres[lookup[(c, r + 1)]] - centres[k] for (c, r), k in lookup.items()
             if (c, r + 1) in lookup]
    return np.mean(steps, axis=0)


def _assign_right_face(lattice, face: Face, left_ids, left_lattice, left_face, centres, messages):
    """Ids of CamCal's right face: rows run as on the left face, column 0 by the fold."""
    placements = _fitting(_placements(lattice.coords, face, None), face, None)
    if not placements:
        messages.append(f"right face: {len(lattice.index)} disks do not fill the {face.cols}x"
                        f"{face.rows} grid (it must be fully in view)")
        return None
    left_rows = _row_direction(left_lattice, left_ids, left_face, centres)
    left_last_col = centres[left_lattice.index[(left_ids % left_face.cols) == left_face.cols - 1]]
    fold = left_last_col.mean(axis=0)
    best, best_score = None, np.inf
    for grid in placements:
        ids = face.first_id + grid[:, 1] * face.cols + grid[:, 0]
        if _row_direction(lattice, ids, face, centres) @ left_rows <= 0:
            continue
        first = centres[lattice.index[grid[:, 0] == 0]].mean(axis=0)
        last = centres[lattice.index[grid[:, 0] == face.cols - 1]].mean(axis=0)
        score = np.linalg.norm(first - fold) - np.linalg.norm(last - fold)
        if score < best_score:
            best, best_score = ids, score
    if best is None or best_score >= 0:
        messages.append("right face: its orientation relative to the left face is unclear")
        return None
    return best


def _split_markers(sizes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(disk mask, marker-candidate indices): dots are about half the median disk's size."""
    median = np.median(sizes)
    small = sizes < 0.75 * median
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
        disks, markers = _split_markers(sizes)
        lattices = find_lattices(centres, sizes, eligible=disks, max_lattices=len(faces) + 2,
                                 tolerance=options.match_tolerance)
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
            right = _assign_right_face(others[0], faces[1], ids, left, first_face, centres,
                                       messages)
            if right is not None:
                chosen.append((others[0].index, right))
    return chosen


def _empty_detection(messages, num_ellipses) -> DiskDetection:
    return DiskDetection(np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 5)),
                         np.zeros((0, 2, 2)), tuple(messages), num_ellipses)


def detect_disks(image: np.ndarray, spec: TargetSpec, *,
                 options: DiskOptions = DiskOptions()) -> DiskDetection:
    """Disk centres with spec ids in image (H, W) or (H, W, 3) (CamCal §3 a–d)."""
    if not isinstance(spec, TargetSpec):
        raise TypeError(f"spec must be a TargetSpec, got {type(spec).__name__}")
    if spec.kind not in FACE_LAYOUTS:
        raise InputError(f"the disk detector serves {', '.join(FACE_LAYOUTS)} targets, not "
                         f"{spec.kind!r}", field="spec")
    return match_to_spec(find_ellipses(image, options=options), spec, options=options)


# ----------------------------------------------------------------------------- perspective bias

class ProjectedDisks(NamedTuple):
    """Per disk (N): centres (N, 2) image of the disk centre; ellipse_centres (N, 2) centre
    of the ellipse fitted to the imaged boundary; bias (N, 2) = ellipse_centres - centres;
    ellipses (N, 5) the fitted ellipses. Pixels."""

    centres: np.ndarray
    ellipse_centres: np.ndarray
    bias: np.ndarray
    ellipses: np.ndarray


def _check_pose(R, t) -> tuple[np.ndarray, np.ndarray]:
    R, t = np.asarray(R, float), np.asarray(t, float)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise InputError(f"must be a finite (3, 3) rotation, got shape {R.shape}", field="R")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) <= 0:
        raise InputError("is not a rotation matrix", field="R")
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise InputError(f"must be a finite (3,) vector, got shape {t.shape}", field="t")
    return R, t


def perspective_bias(project: ProjectFn, R: np.ndarray, t: np.ndarray, circles: Circles, *,
                     samples: int = 128) -> ProjectedDisks:
    """How far each imaged disk's ellipse centre is from the image of its centre.

    project  points (..., 3) in the camera frame -> pixels (..., 2) (any lens model)
    R, t     cam_from_target (3, 3), (3,)
    circles  the disks (targets.spec.Circles, target frame, metres)
    samples  boundary points per disk (the fit is exact for a pinhole camera, where the
             imaged circle is an exact conic; with distortion it is the ellipse the
             detector's fit would find)
    """
    R, t = _check_pose(R, t)
    if not isinstance(circles, Circles):
        raise TypeError(f"circles must be a targets.spec.Circles, got {type(circles).__name__}")
    if not (isinstance(samples, int) and samples >= 16):
        raise InputError(f"must be an int >= 16, got {samples!r}", field="samples")
    centres_cam = circles.centres @ R.T + t
    boundary_cam = circles.boundary(samples) @ R.T + t
    if np.any(centres_cam[:, 2] <= 0) or np.any(boundary_cam[..., 2] <= 0):
        raise InputError("some disks are not in front of the camera", field="t")
    centres = np.asarray(project(centres_cam), float)
    boundary = np.asarray(project(boundary_cam), float)
    if centres.shape != (len(circles.centres), 2) or boundary.shape != boundary_cam.shape[:-1] + (2,):
        raise InputError("project must map (..., 3) points to (..., 2) pixels", field="project")
    ellipses = np.array([_exact_ellipse(b) for b in boundary])
    return ProjectedDisks(centres, ellipses[:, :2], ellipses[:, :2] - centres, ellipses)


def _exact_ellipse(points: np.ndarray) -> np.ndarray:
    if not np.all(np.isfinite(points)):
        return np.full(5, np.nan)
    return ellipse_lib.refine_geometric(points, ellipse_lib.fit_direct(points),
                                        iterations=10).params


def corrected_centres(measured: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """Measured ellipse centres (N, 2) minus the perspective bias (N, 2): estimates of the
    images of the disk centres."""
    measured, bias = np.asarray(measured, float), np.asarray(bias, float)
    if measured.shape != bias.shape or measured.ndim != 2 or measured.shape[1] != 2:
        raise InputError(f"measured {measured.shape} and bias {bias.shape} must both be (N, 2)",
                         field="measured")
    return measured - bias


# ----------------------------------------------------------------------------- detector registry

def detect_points(image: np.ndarray, spec: TargetSpec, *, options: DiskOptions = DiskOptions()):
    """The registry's form (targets.detections.PointSet) of detect_disks."""
    from rigcal.targets.detections import PointSet
    found = detect_disks(image, spec, options=options)
    return PointSet(found.ids, found.centres, ellipses=found.ellipses,
                    covariances=found.covariances)


def register(kinds: Sequence[str] = tuple(FACE_LAYOUTS)) -> None:
    """Registers the disk detector for its target kinds in targets.detections.DETECTORS."""
    from rigcal.targets.detections import DetectorEntry, register_detector
    for kind in kinds:
        register_detector(DetectorEntry(kind, "rigcal-disks", DETECTOR_VERSION,
                                        lambda image, spec: detect_points(image, spec),
                                        lambda spec: DiskOptions().as_json()))
