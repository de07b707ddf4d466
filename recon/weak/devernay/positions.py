"""Which rig positions the upgrade relates: every two positions that share enough
points seen by both cameras (not only successive ones) make a pair, with its own
collineation and displacement; the pairs link the positions into groups.

Groups that share no points are fine: the rig, hence L and the projective frame, is
one for all of them (seed 001 eq. 1 holds for every pair), only their motions relative
to each other are unknown.  EuRoC V1_01 (recon/weak and bench/weak_euroc.py) has two
such groups, {Q1, M1} and {Q2, M2}, seen from opposite walls.
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

from rigcal.errors import InputError
from rigcal.recon.weak.devernay.collineation import MIN_POINTS


class PositionPair(NamedTuple):
    """Positions a < b sharing points: ids (m,), their reconstructions X1 at a and X2
    at b (m, 4), their pixels at b (2, m, 2)."""

    a: int
    b: int
    point: np.ndarray
    X1: np.ndarray
    X2: np.ndarray
    pixels: np.ndarray


class Groups(NamedTuple):
    """of (n,): each position's group (-1: in no pair); references: the first
    position of each group (whose camera-0 frame holds the group's points)."""

    of: np.ndarray
    references: tuple[int, ...]


def overlapping_pairs(reconstructions, stereo, *,
                      min_points: int = MIN_POINTS) -> list[PositionPair]:
    """Every two positions sharing >= min_points points (a collineation needs 5);
    InputError when no two do."""
    pairs, most = [], (0, 0, 1)
    for a in range(len(stereo)):
        for b in range(a + 1, len(stereo)):
            common, i, j = np.intersect1d(stereo[a].point, stereo[b].point,
                                          return_indices=True)
            if len(common) > most[0]:
                most = (len(common), a, b)
            if len(common) >= min_points:
                pairs.append(PositionPair(a, b, common, reconstructions[a].points[i],
                                          reconstructions[b].points[j],
                                          np.stack([stereo[b].x0[j], stereo[b].x1[j]])))
    if not pairs:
        count, a, b = most
        raise InputError(f"no two positions share {min_points} points seen by both cameras "
                         f"(the most, positions {a} and {b}, share {count} points); a "
                         f"collineation needs {min_points}", source="matches")
    return pairs


def groups_of(pairs: Sequence[PositionPair], n: int) -> Groups:
    """The connected groups of n positions linked by the pairs."""
    parent = list(range(n))

    def root(k):
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k
    for pair in pairs:
        parent[max(root(pair.a), root(pair.b))] = min(root(pair.a), root(pair.b))
    linked = {p.a for p in pairs} | {p.b for p in pairs}
    references = sorted({root(k) for k in linked})
    of = np.array([references.index(root(k)) if k in linked else -1 for k in range(n)])
    return Groups(of, tuple(references))


def motions_from(pairs: Sequence[PositionPair], displacements: Sequence[np.ndarray],
                 groups: Groups) -> np.ndarray:
    """(n, 4, 4) X_k = M_k X_ref of every position from the pairs' displacements
    (X_b = D X_a), along a spanning tree from each group's reference; NaN outside the
    groups."""
    n = len(groups.of)
    motions = np.full((n, 4, 4), np.nan)
    for reference in groups.references:
        motions[reference] = np.eye(4)
    placed = set(groups.references)
    grew = True
    while grew:
        grew = False
        for pair, D in zip(pairs, displacements):
            if pair.a in placed and pair.b not in placed:
                motions[pair.b] = D @ motions[pair.a]
            elif pair.b in placed and pair.a not in placed:
                motions[pair.a] = np.linalg.solve(D, motions[pair.b])
            else:
                continue
            placed |= {pair.a, pair.b}
            grew = True
    return motions


def axes_angle_deg(displacements: Sequence[np.ndarray], min_rotation_deg: float) -> float:
    """Smallest angle (deg) between the rotation axes of the displacements that rotate
    by min_rotation_deg or more (NaN with fewer than two): near 0, the absolute conic
    is barely determined (seed 001 §4)."""
    axes = []
    for D in displacements:
        R = D[:3, :3]
        angle = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
        if angle >= min_rotation_deg:
            axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
            axes.append(axis / np.linalg.norm(axis))
    angles = [np.degrees(np.arccos(min(abs(float(u @ v)), 1.0)))
              for i, u in enumerate(axes) for v in axes[i + 1:]]
    return float(min(angles)) if angles else float("nan")
