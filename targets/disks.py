"""Disk targets: ellipse detection, grid matching and the perspective bias (CamCal §3 a–d).

Pipeline of `detect_disks(image, spec)`:
  a) sub-pixel Canny–Deriche edges, b) closed chains (targets.edges, CamCal's options
     `-b -l -c -s -S` with its defaults, manual §4.5);
  c) one ellipse per closed chain (targets.ellipse): Fitzgibbon's direct fit, Gauss–Newton
     on the Sampson distances, then — by default — a least-squares fit of a blurred
     ellipse (step edge through a Gaussian) to the unsmoothed grey levels of the chain's
     blur zone (`DiskOptions.fit`: "intensity", "dual" for Ouellet's dual conic on the
     gradients, or "edges"; rig.bench_disks measures them). Chains that are no ellipse
     (fit rms), too small, or closer than `-l` pixels to another ellipse are dropped.
     All chains of an image are fitted at once (batched numpy, the intensity fit in C++,
     rigcal.targets._edges);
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
(5 parameters, targets.ellipse) and the 2x2 centre covariance (px^2): the intensity
fit's s^2 (D^T D)^-1 (it predicts the centres' scatter under independent pixel noise to
a few %), or the edge-point fit's for the other fits.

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
import math
from typing import Callable, NamedTuple, Sequence

import cv2
import numpy as np
from scipy.spatial import cKDTree

from rigcal.errors import InputError
from rigcal.targets import edges as edge_lib
from rigcal.targets import ellipse as ellipse_lib
from rigcal.targets.specs.base import Circles, TargetSpec

DETECTOR_VERSION = "2"     # 2: intensity-model fit by default
ProjectFn = Callable[[np.ndarray], np.ndarray]


# ----------------------------------------------------------------------------- options, results

@dataclasses.dataclass(frozen=True)
class DiskOptions:
    """Disk detector options.

    edges           CamCal's edge/chain options (targets.edges.EdgeOptions)
    fit             "intensity" (blurred-ellipse model fitted to the grey levels, default),
                    "dual" (gradient dual conic) or "edges" (edge points only); each
                    refines the edge-point fit, and rig.bench_disks measures all three
    max_fit_rms     chains whose edge points are farther (rms, pixels) from their ellipse
                    are no ellipse
    min_semi_minor  smallest semi-minor axis kept, pixels
    match_tolerance neighbour search radius when growing a lattice, fraction of the step
    """

    edges: edge_lib.EdgeOptions = edge_lib.EdgeOptions()
    fit: str = "intensity"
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

def _fit_edges(params: np.ndarray, covariances: np.ndarray, grads, half_widths):
    return params, covariances


def _fit_dual(params: np.ndarray, covariances: np.ndarray, grads, half_widths):
    """Dual-conic fits (K, 5) on the gradients of the blur zones (CamCal's `-b`, half widths
    (K,)) around the edge fits params (K, 5) (each zone is centred on its edge fit, within
    ~0.02 px of the truth: symmetric enough). An edge fit is kept where its zone has fewer
    than 12 pixels or its gradients disagree with its edges (centre moved > 1 px). The
    covariances (K, 2, 2) stay the edge fit's: the dual fit's residuals are not noise."""
    pixels, counts = ellipse_lib.ring_pixels(params, half_widths, grads.magnitude.shape)
    g = np.column_stack([grads.gx[pixels[:, 1], pixels[:, 0]],
                         grads.gy[pixels[:, 1], pixels[:, 0]]])
    starts = np.concatenate([[0], np.cumsum(counts)])
    dual, _ = ellipse_lib.fit_dual_batch(pixels.astype(float), g, starts, initial=params)
    good = (counts >= 12) & np.all(np.isfinite(dual), axis=1)
    good[good] = np.linalg.norm(dual[good, :2] - params[good, :2], axis=1) <= 1.0
    return np.where(good[:, None], dual, params), covariances


# where the intensity fit starts its edge blur, px (it estimates it: the benchmark's
# 0.5-1.5 px blurred renders converge from here in 2 steps)
_START_BLUR_PX = 1.0


def _fit_intensity(params: np.ndarray, covariances: np.ndarray, grads, half_widths):
    """Blurred-ellipse fits (K, 5) and their centre covariances (K, 2, 2) from the
    unsmoothed grey levels of zones (half widths (K,)) around the edge fits params (K, 5)
    (targets.ellipse.fit_intensity_image); an edge fit (and its covariance) is kept where
    a fit fails or moves its centre > 1 px."""
    if grads.grey is None:
        raise InputError("the intensity fit needs the image the gradients came from",
                         field="grads")
    fits, counts = ellipse_lib.fit_intensity_image(grads.grey, params, half_widths,
                                                   sigma=_START_BLUR_PX)
    good = (counts >= 12) & np.all(np.isfinite(fits.params), axis=1)
    good[good] = np.linalg.norm(fits.params[good, :2] - params[good, :2], axis=1) <= 1.0
    good &= np.all(np.isfinite(fits.covariances), axis=(1, 2))
    return (np.where(good[:, None], fits.params, params),
            np.where(good[:, None, None], fits.covariances, covariances))


class Fitter(NamedTuple):
    """A centre refinement: refine(edge fits (K, 5), their centre covariances (K, 2, 2),
    gradients, zone half widths (K,)) -> (params (K, 5), centre covariances (K, 2, 2));
    zone_factor: its zone's half width in units of CamCal's `-b` (always
    capped at half the gap to the next ellipse)."""

    refine: Callable
    zone_factor: float


# The intensity fit's zone reaches 2 -b: the flat grey levels either side of the edge
# separate the shading gain from a shift of the ellipse (with 1 -b, rig.bench_disks'
# 60-degree RMS is 0.019 px, with 2 -b 0.015 px; 3 -b gains < 0.001 px for 2x the pixels).
FITTERS = {"edges": Fitter(_fit_edges, 1.0), "dual": Fitter(_fit_dual, 1.0),
           "intensity": Fitter(_fit_intensity, 2.0)}


def _select_runs(starts: np.ndarray, keep: np.ndarray):
    """(row mask (N,), starts (k+1,)) of the runs of a segmented array that `keep` (K,) keeps."""
    counts = np.diff(starts)
    return np.repeat(keep, counts), np.concatenate([[0], np.cumsum(counts[keep])]).astype(int)


def _fit_chain_set(chains: edge_lib.ChainSet, options: DiskOptions):
    """(index (k,) of the chains that are ellipses, their edge-point EllipseFits): the
    direct fit, 4 Gauss–Newton steps on the Sampson distances, and the rms / size tests."""
    if len(chains) == 0:
        return np.zeros(0, int), None
    direct = ellipse_lib.fit_direct_batch(chains.points, chains.starts)
    finite = np.nonzero(np.all(np.isfinite(direct), axis=1))[0]
    rows, starts = _select_runs(chains.starts, np.isin(np.arange(len(chains)), finite))
    fits = ellipse_lib.refine_geometric_batch(chains.points[rows], starts, direct[finite],
                                              iterations=4)
    ok = (np.all(np.isfinite(fits.params), axis=1) & (fits.rms <= options.max_fit_rms)
          & (fits.params[:, 3] >= options.min_semi_minor))
    return finite[ok], ellipse_lib.EllipseFits(fits.params[ok], fits.covariances[ok],
                                               fits.rms[ok], fits.counts[ok])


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
    return _ellipses_of(edge_lib.gradients(grey, sigma=options.edges.sigma), options)


def _ellipses_of(grads: edge_lib.Gradients, options: DiskOptions) -> Ellipses:
    chains = edge_lib.closed_chain_set(grads, edge_lib.edge_map(grads, options.edges),
                                       options.edges)
    _, fits = _fit_chain_set(chains, options)
    if fits is None or len(fits.params) == 0:
        return Ellipses(np.zeros((0, 5)), np.zeros((0, 2, 2)), np.zeros(0))
    params = fits.params
    # CamCal's -l refuses ellipses whose edges are closer than 7 px; a steep view (the far
    # face of CamCal's object at 60-70 degrees, a 60-degree planar grid) has whole faces
    # with 4-7 px gaps, and their centres stay good (~0.02 px rms, rig.bench_disks) once
    # the gradient zone is confined to half the gap below. So the floor is the smaller of
    # -l and the blur zone -b: closer than that, the two blurred edges merge.
    floor = min(options.edges.min_distance, options.edges.blur_size)
    keep = _edge_gaps(params, similar_size_only=True) >= floor
    # the fit's zone never reaches halfway to a neighbour (the dot included)
    fitter = FITTERS[options.fit]
    zones = np.minimum(fitter.zone_factor * options.edges.blur_size, 0.5 * _edge_gaps(params))
    if not keep.any():
        return Ellipses(np.zeros((0, 5)), np.zeros((0, 2, 2)), np.zeros(0))
    refit, covariances = fitter.refine(params[keep], fits.covariances[keep][:, :2, :2], grads,
                                       zones[keep])
    return Ellipses(refit, covariances, fits.rms[keep])


# ----------------------------------------------------------------------------- lattices

class Lattice(NamedTuple):
    """Disks of one grid seen in the image: index (L,) into the ellipses, coords (L, 2) int
    lattice coordinates (i along the first image axis u, j along v), with det[u v] > 0."""

    index: np.ndarray
    coords: np.ndarray


def _opposite_pairs(vectors: np.ndarray) -> list[tuple[int, int, float]]:
    """Pairs (a, b, residual) of neighbour vectors (K, 2) that point opposite ways, shortest
    first (residual = |a + b| / mean length)."""
    lengths = np.hypot(vectors[:, 0], vectors[:, 1])
    a, b = np.triu_indices(len(vectors), 1)
    sums = vectors[a] + vectors[b]
    residual = np.hypot(sums[:, 0], sums[:, 1]) / (0.5 * (lengths[a] + lengths[b]))
    pairs = [(int(i), int(j), float(r)) for i, j, r in
             zip(a[residual < 0.25], b[residual < 0.25], residual[residual < 0.25])]
    return sorted(pairs, key=lambda p: lengths[p[0]] + lengths[p[1]])


def _basis_of(vectors: np.ndarray, shape: np.ndarray | None = None):
    """(score, u, v) of a lattice basis among neighbour vectors (K, 2), or None.

    Candidates are two non-parallel opposite pairs. Under foreshortening the four
    nearest neighbours can be +-u and +-2u, and a diagonal u + v can be shorter than v,
    so "the two shortest" is not enough: with the seed's ellipse shape (2, 2) (a disk's
    ellipse is the local affine image of a circle, ellipse_shapes), the grid's true steps
    are the pair that the shape maps back to orthogonal steps of equal length (square
    grids: one spacing for rows and columns). Without it, the two shortest pairs."""
    pairs = _opposite_pairs(vectors)
    if shape is not None and pairs:        # the shortest whitened step: squares, not diagonals
        shortest = min(vectors[a] @ shape @ vectors[a] for a, _, _ in pairs)
    best = None
    for p, (a, _, r1) in enumerate(pairs):
        for c, _, r2 in pairs[p + 1:]:
            u, v = vectors[a], vectors[c]
            sine = abs(u[0] * v[1] - u[1] * v[0]) / (math.hypot(*u) * math.hypot(*v))
            if sine <= 0.3:
                continue
            if shape is None:
                return r1 + r2 + (1 - sine), u, v
            uu, vv, uv = u @ shape @ u, v @ shape @ v, u @ shape @ v
            score = (r1 + r2 + abs(uv) / np.sqrt(uu * vv) + 0.5 * abs(np.log(uu / vv))
                     + 0.5 * np.log(np.sqrt(uu * vv) / shortest))
            if best is None or score < best[0]:
                best = (score, u, v)
    return best


def ellipse_shapes(params: np.ndarray) -> np.ndarray:
    """(K, 2, 2) shapes of ellipses (K, 5): their conic's quadratic part scaled to det 1
    (the identity for a circle). Disks next to each other on one plane have nearly the
    same shape; across CamCal's fold the shape jumps (one face seen steeper)."""
    M = ellipse_lib.conic_from_params(params)[:, :2, :2]
    return M / np.sqrt(np.linalg.det(M))[:, None, None]


_SHAPE_TOLERANCE = 0.3     # |S_i - S_j|_F; a 2:1 ellipse is 0.8 from a circle


def _similar(k, i, sizes, shapes) -> bool:
    """True if disk k may be disk i's lattice neighbour: size within a factor e^0.5 and
    (when shapes (K, 2, 2) are given) a similar shape."""
    if abs(math.log(sizes[k] / sizes[i])) >= 0.5:
        return False
    if shapes is None:
        return True
    d = shapes[k] - shapes[i]
    return math.sqrt(d[0, 0] ** 2 + 2 * d[0, 1] ** 2 + d[1, 1] ** 2) < _SHAPE_TOLERANCE


def _similar_table(disks_: np.ndarray, neighbours: np.ndarray, sizes, shapes) -> np.ndarray:
    """_similar of every disk (D,) with each of its neighbours (D, n), at once: (D, n) bool."""
    ok = np.abs(np.log(sizes[neighbours] / sizes[disks_, None])) < 0.5
    if shapes is not None:
        d = shapes[neighbours] - shapes[disks_, None]
        ok &= np.sqrt(d[..., 0, 0] ** 2 + 2 * d[..., 0, 1] ** 2 + d[..., 1, 1] ** 2) \
            < _SHAPE_TOLERANCE
    return ok


def _seed_basis(centres: np.ndarray, sizes: np.ndarray, free: np.ndarray, shapes=None):
    """(seed index, u (2,), v (2,)) of the most regular free disk, or None."""
    candidates = np.nonzero(free)[0]
    if len(candidates) < 5:
        return None
    k = min(9, len(candidates))
    _, near = cKDTree(centres[candidates]).query(centres[candidates], k=k)
    best = None
    neighbour_table = candidates[near[:, 1:]]
    similar_table = _similar_table(candidates, neighbour_table, sizes, shapes)
    for row, i in enumerate(candidates):
        neighbours, similar = neighbour_table[row], similar_table[row]
        if similar.sum() < 4:
            continue
        found = _basis_of(centres[neighbours[similar]] - centres[i],
                          None if shapes is None else shapes[i])
        if found is not None and (best is None or found[0] < best[0]):
            best = (found[0], i, found[1], found[2])
    if best is None:
        return None
    _, seed, u, v = best
    if u[0] * v[1] - u[1] * v[0] < 0:               # right-handed in the image (y down)
        v = -v
    return seed, u, v


_STEPS = ((1, 0), (-1, 0), (0, 1), (0, -1))


def _predicted_step(at, centres, node, di, dj, basis):
    """Image step (2,) from lattice node (i, j) to (i+di, j+dj): the quadratic (else linear)
    extrapolation of the disks behind it, else the same step taken by a side neighbour,
    else the seed's basis vector (perspective makes steps change along the lattice)."""
    i, j = node
    behind = at.get((i - di, j - dj))
    if behind is not None:
        step = centres[at[node]] - centres[behind]
        further = at.get((i - 2 * di, j - 2 * dj))
        if further is not None:          # steps shrink or grow steadily under perspective,
            previous = centres[behind] - centres[further]
            # but not across CamCal's fold, where extrapolating a jump would skip disks
            if np.linalg.norm(step - previous) < 0.1 * np.linalg.norm(step):
                step = 2 * step - previous
        return step
    for si, sj in ((dj, di), (-dj, -di)):
        side, ahead = at.get((i + si, j + sj)), at.get((i + si + di, j + sj + dj))
        if side is not None and ahead is not None:
            return centres[ahead] - centres[side]
    return basis[(abs(di), abs(dj))] * (di + dj)


def _grow(centres, sizes, shapes, free, seed, u, v, tolerance) -> Lattice:
    """Breadth-first growth of a lattice from `seed`, predicting each neighbour."""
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
            step = _predicted_step(at, centres, (i, j), di, dj, basis)
            predicted = here + step
            radius = tolerance * np.linalg.norm(step)
            hits = [k for k in tree.query_ball_point(predicted, radius)
                    if free[k] and k not in taken and _similar(k, at[(i, j)], sizes, shapes)]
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
                  min_disks: int = 6, shapes: np.ndarray | None = None) -> list[Lattice]:
    """Up to max_lattices disjoint lattices among disks at centres (K, 2) of sizes (K,)
    (only `eligible` (K,) bool ones; the orientation dots are not); shapes (K, 2, 2)
    (ellipse_shapes), when given, keep a lattice from running across a fold."""
    free = np.ones(len(centres), bool) if eligible is None else np.array(eligible, bool)
    lattices = []
    while len(lattices) < max_lattices:
        seeded = _seed_basis(centres, sizes, free, shapes)
        if seeded is None:
            break
        lattice = _grow(centres, sizes, shapes, free, *seeded, tolerance)
        free[lattice.index] = False
        if len(lattice.index) >= min_disks:
            lattices.append(lattice)
    return lattices


def _step_ratios(lattice: Lattice, centres, axis: int) -> np.ndarray:
    """(n - 1,) median over the lattice's lines of |step b| / mean |neighbouring steps|
    for each boundary b between coordinates b and b + 1 along `axis` (NaN if unknown)."""
    at = {tuple(c): k for c, k in zip(lattice.coords, lattice.index)}
    n = int(lattice.coords[:, axis].max())
    unit = np.eye(2, dtype=int)[axis]

    def length(node, b):
        a, c = at.get(tuple(node + b * unit)), at.get(tuple(node + (b + 1) * unit))
        return np.nan if a is None or c is None else np.linalg.norm(centres[c] - centres[a])

    ratios = np.full(n, np.nan)
    starts = {tuple(np.where(unit, 0, c)) for c in lattice.coords}
    for b in range(n):
        per_line = []
        for start in map(np.array, starts):
            here = length(start, b)
            around = np.nanmean([length(start, b - 1) if b > 0 else np.nan,
                                 length(start, b + 1) if b + 1 < n else np.nan]) \
                if n > 1 else np.nan
            per_line.append(here / around)
        if np.any(np.isfinite(per_line)):
            ratios[b] = np.nanmedian(per_line)
    return ratios


def cut_at_fold(lattice: Lattice, centres: np.ndarray, *, jump: float) -> list[Lattice]:
    """A lattice (L) split in two where it runs across CamCal's fold, else [lattice].

    Across the fold one step spans two margins: `jump` = 2 margin / spacing times a
    regular step (4/3 for CamCal's object), while perspective changes neighbouring steps
    by a few per cent only. The boundary whose step ratio is farthest from 1 is cut when
    it is more than halfway (in log) to the jump."""
    threshold = 0.5 * abs(np.log(jump))
    if threshold < 0.05:                 # margin ~ spacing / 2: no jump to see
        return [lattice]
    best = None
    for axis in (0, 1):
        if lattice.coords[:, axis].max() < 1:
            continue
        with np.errstate(invalid="ignore"):
            ratios = _step_ratios(lattice, centres, axis)
        strength = np.abs(np.log(ratios))
        if np.any(np.isfinite(strength)):
            b = int(np.nanargmax(strength))
            if strength[b] > threshold and (best is None or strength[b] > best[0]):
                best = (strength[b], axis, b)
    if best is None:
        return [lattice]
    _, axis, b = best
    low = lattice.coords[:, axis] <= b
    return [Lattice(lattice.index[part], lattice.coords[part] - lattice.coords[part].min(axis=0))
            for part in (low, ~low)]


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


def _homography(src: np.ndarray, dst: np.ndarray) -> np.ndarray | None:
    """Least-squares homography (3, 3) mapping points src (N, 2) to dst (N, 2), N >= 4,
    or None when they are degenerate (e.g. all on one line)."""
    if len(src) < 4 or np.linalg.matrix_rank(src - src.mean(axis=0), tol=1e-6) < 2:
        return None
    H, _ = cv2.findHomography(src.astype(np.float64), dst.astype(np.float64), 0)
    return H


def _apply(H: np.ndarray, points: np.ndarray) -> np.ndarray:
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
        H = _homography(image_points[near], lattice.coords[near].astype(float))
        if H is None:
            continue
        q = _apply(H, centres[m][None])[0]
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
        H = _homography(grid.astype(float), centres[lattice.index])
        return _apply(H, np.zeros((1, 2)))[0].sum()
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
    H = _homography(grid, centres[left_lattice.index])
    if H is None:
        return None
    fold_col = left_face.cols - 1 + left_face.fold_cells
    rows = np.arange(left_face.rows, dtype=float)
    return _apply(H, np.column_stack([np.full(len(rows), fold_col), rows]))


_GRID_SLACK = 0.3      # fold points must land this close (grid steps) to where they belong


def _right_grid(lattice: Lattice, face: Face, fold: np.ndarray, centres):
    """(col, row) grid coords (L, 2) of a right-face lattice, or None: of the four
    rotations of its coordinates, the one in which the left rows' fold points (rows, 2)
    line up as its column -fold_cells, rows 0, 1, ... (via a homography of the lattice)."""
    best, best_misfit = None, np.inf
    for R in _ROTATIONS:
        coords = (lattice.coords @ R.T).astype(float)
        H = _homography(centres[lattice.index], coords)
        if H is None:
            return None
        q = _apply(H, fold)                               # fold points in lattice coords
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


def detect_disks(image: np.ndarray, spec: TargetSpec, *,
                 options: DiskOptions = DiskOptions()) -> DiskDetection:
    """Disk centres with spec ids in image (H, W) or (H, W, 3) (CamCal §3 a–d)."""
    if not isinstance(spec, TargetSpec):
        raise TypeError(f"spec must be a TargetSpec, got {type(spec).__name__}")
    if spec.kind not in FACE_LAYOUTS:
        raise InputError(f"the disk detector serves {', '.join(FACE_LAYOUTS)} targets, not "
                         f"{spec.kind!r}", field="spec")
    grey = edge_lib.as_grey_float(image)
    grads = edge_lib.gradients(grey, sigma=options.edges.sigma)
    found = match_to_spec(_ellipses_of(grads, options), spec, options=options)
    return complete_faces(found, grads, FACE_LAYOUTS[spec.kind](spec), options=options)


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
    H = _homography(grid_known[near], image_known[near])
    if H is None:
        return None
    p, px, py = _apply(H, np.array([cell, cell + [1, 0], cell + [0, 1]]))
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
    _, fits = _fit_chain_set(chains, options)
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
                                       axis=0)) > _SHAPE_TOLERANCE:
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
    circles  the disks (targets.specs.base.Circles, target frame, metres)
    samples  boundary points per disk (the fit is exact for a pinhole camera, where the
             imaged circle is an exact conic; with distortion it is the ellipse the
             detector's fit would find)
    """
    R, t = _check_pose(R, t)
    if not isinstance(circles, Circles):
        raise TypeError(f"circles must be a targets.specs.base.Circles, got {type(circles).__name__}")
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
    ellipses = _boundary_ellipses(boundary)
    return ProjectedDisks(centres, ellipses[:, :2], ellipses[:, :2] - centres, ellipses)


def _boundary_ellipses(boundary: np.ndarray) -> np.ndarray:
    """(N, 5) ellipses through projected boundaries (N, S, 2), all disks at once.

    Least-squares conic of each boundary (batched SVD on Hartley-normalized points):
    exact when the boundary is a conic (any undistorted model); with distortion the
    boundary departs from a conic only at second order over one disk, far below the
    detector's noise.  Rows with a non-finite point, or no ellipse, are NaN.
    """
    ellipses = np.full((len(boundary), 5), np.nan)
    finite = np.all(np.isfinite(boundary), axis=(1, 2))
    if not finite.any():
        return ellipses
    points = boundary[finite]
    centre = points.mean(axis=1, keepdims=True)
    scale = np.sqrt(2) / np.sqrt(np.mean(np.sum((points - centre) ** 2, axis=-1), axis=1))
    x, y = np.moveaxis((points - centre) * scale[:, None, None], -1, 0)
    design = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], axis=-1)  # (N, S, 6)
    A, B, C, D, E, F = np.moveaxis(np.linalg.svd(design)[2][:, -1], -1, 0)
    normalized = np.stack([np.stack([A, B / 2, D / 2], -1), np.stack([B / 2, C, E / 2], -1),
                           np.stack([D / 2, E / 2, F], -1)], -2)
    T = np.zeros((len(points), 3, 3))
    T[:, 0, 0] = T[:, 1, 1] = scale
    T[:, :2, 2] = -scale[:, None] * centre[:, 0]
    T[:, 2, 2] = 1.0
    conics = np.swapaxes(T, 1, 2) @ normalized @ T
    ellipses[finite] = [ellipse_lib.params_from_conic(conic) for conic in conics]
    return ellipses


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
