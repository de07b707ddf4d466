"""Lattices of disks in an image: grown from the most regular disk neighbour by neighbour
(CamCal §3 d), and cut where one runs across CamCal's fold."""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from rigcal.targets import ellipse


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
    M = ellipse.conic_from_params(params)[:, :2, :2]
    return M / np.sqrt(np.linalg.det(M))[:, None, None]


SHAPE_TOLERANCE = 0.3     # |S_i - S_j|_F; a 2:1 ellipse is 0.8 from a circle


def _similar(k, i, sizes, shapes) -> bool:
    """True if disk k may be disk i's lattice neighbour: size within a factor e^0.5 and
    (when shapes (K, 2, 2) are given) a similar shape."""
    if abs(math.log(sizes[k] / sizes[i])) >= 0.5:
        return False
    if shapes is None:
        return True
    d = shapes[k] - shapes[i]
    return math.sqrt(d[0, 0] ** 2 + 2 * d[0, 1] ** 2 + d[1, 1] ** 2) < SHAPE_TOLERANCE


def _similar_table(disks_: np.ndarray, neighbours: np.ndarray, sizes, shapes) -> np.ndarray:
    """_similar of every disk (D,) with each of its neighbours (D, n), at once: (D, n) bool."""
    ok = np.abs(np.log(sizes[neighbours] / sizes[disks_, None])) < 0.5
    if shapes is not None:
        d = shapes[neighbours] - shapes[disks_, None]
        ok &= np.sqrt(d[..., 0, 0] ** 2 + 2 * d[..., 0, 1] ** 2 + d[..., 1, 1] ** 2) \
            < SHAPE_TOLERANCE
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
