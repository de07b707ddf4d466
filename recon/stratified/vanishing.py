"""Line segments grouped into directions of parallel space lines (the `# line
direction` table of seed 000 §3.1, found instead of written by hand).

Parallel space lines meet at their point at infinity V (4,), and the image of
every one of them in view j passes through the vanishing point P_j V (§3.1.1:
d_ij^T P_j V = 0).  With the projective cameras P of the tracks known, a direction
is therefore one 3-D point V consistent with segments of *all* views at once, and
is found by sequential RANSAC in space (not per image, so that the vanishing points
of one direction in different views need no matching):

- hypothesis: in one view, the segments agreeing with the vanishing point of two of
  them (drawn with probability ~ length: long segments have accurate directions); the
  same in a view of the farther half of the sequence (the widest baselines fix V
  best: a direction parallel to the camera path is otherwise poorly fixed); V from
  both sets' planes d^T P_j, refitted by their endpoint distances;
- consensus: the segments within `tolerance_px` of V, the distance being that of a
  segment's endpoints from the line through its midpoint and its vanishing point
  P_j V (a total-least-squares line constrained to pass through the vanishing
  point; both endpoints are equally far from it), in the views where >= 2 agree;
- the best hypothesis (summed length of its segments) is refitted on its segments
  by their endpoint distances (geometric_fit), its consensus recomputed (thrice), its segments removed, and the next direction sought, until one has
  fewer than `min_segments` segments or is seen in fewer than `min_views` views.

Directions come out strongest first; a segment within the tolerance of two
directions is left out (ambiguous).  Each segment is its own space line (a
direction needs no line matched across views: §3.1.1's rows are per image line).

    found = group_directions(P, view, segments)
    found.direction   # (S,) direction of each segment, -1 for none
    found.V           # (D, 4) points at infinity, strongest first
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from rigcal.errors import InputError
from rigcal.recon.stratified import geometry as geo
from rigcal.recon.stratified import upgrade

#: Hypotheses scored per batch (memory: batch x segments x 3 floats).
_BATCH = 256
#: Consensus refits of each direction (widening the tolerance first, LO-RANSAC
#: style, merged distinct directions on fountain-P11 and the synthetic corner).
_REFITS = 3
#: Reweighting iterations of geometric_fit.
_IRLS = 5


@dataclasses.dataclass(frozen=True)
class DirectionOptions:
    """tolerance_px: endpoint distance from the line through the midpoint and the
    vanishing point (full-resolution px); min_segments, min_views: the least a
    direction must gather; max_directions; draws: RANSAC hypotheses per direction;
    seed of the sampler."""

    tolerance_px: float = 2.0
    min_segments: int = 20
    min_views: int = 3
    max_directions: int = 10
    draws: int = 500
    seed: int = 0

    def __post_init__(self):
        if not self.tolerance_px > 0:
            raise InputError(f"must be positive, got {self.tolerance_px!r}",
                             source="tolerance_px")
        for name in ("min_segments", "min_views", "max_directions", "draws"):
            if not int(getattr(self, name)) >= 1:
                raise InputError(f"must be >= 1, got {getattr(self, name)!r}", source=name)


class Directions(NamedTuple):
    """direction (S,) int, -1 = no direction; V (D, 4) unit points at infinity in the
    frame of P, strongest first; support_px (D,) summed length of their segments;
    views (D,) how many views see each."""

    direction: np.ndarray
    V: np.ndarray
    support_px: np.ndarray
    views: np.ndarray


def _planes(P: np.ndarray, view: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """(S, 4) unit back-projected planes d^T P_view of the segments (S, 4)."""
    d = upgrade.homogeneous_lines(segments)
    return geo.unit_rows(np.einsum("si,sij->sj", d, P[view]))


def vanishing_distances(P: np.ndarray, view: np.ndarray, segments: np.ndarray,
                        V: np.ndarray) -> np.ndarray:
    """Endpoint distance (px) of each segment (S, 4) of view (S,) from the line through
    its midpoint and the vanishing point P_view V; V (4,) or (B, 4) -> (S,) or (B, S).
    Infinite where the vanishing point is the midpoint itself."""
    V = np.atleast_2d(V)
    ends = segments.reshape(-1, 2, 2)
    middle = geo.homogeneous(ends.mean(axis=1))                     # (S, 3)
    half = 0.5 * (ends[:, 1] - ends[:, 0])                           # (S, 2)
    vanishing = np.einsum("sij,bj->bsi", P[view], V)                 # (B, S, 3)
    line = np.cross(middle[None], vanishing)                         # (B, S, 3)
    norm = np.linalg.norm(line[..., :2], axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        distance = np.abs(np.sum(line[..., :2] * half[None], axis=-1)) / norm
    distance = np.where(norm > 0, distance, np.inf)
    return distance[0] if distance.shape[0] == 1 else distance


def image_distances(segments: np.ndarray, vanishing: np.ndarray) -> np.ndarray:
    """(S,) endpoint distance (px) of segments (S, 4) of one image from the lines
    through their midpoints and the image point `vanishing` (3,) (homogeneous)."""
    ends = segments.reshape(-1, 2, 2)
    line = np.cross(geo.homogeneous(ends.mean(axis=1)), vanishing[None])
    norm = np.linalg.norm(line[:, :2], axis=1)
    half = 0.5 * (ends[:, 1] - ends[:, 0])
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(norm > 0, np.abs(np.sum(line[:, :2] * half, axis=1)) / norm, np.inf)


def _view_consensus(segments, lines, candidates, weight, rng, tolerance) -> np.ndarray:
    """Segments (indices into candidates, one view) agreeing with the vanishing point of
    two of them drawn ~ weight."""
    pair = rng.choice(candidates, size=2, replace=False,
                      p=weight[candidates] / weight[candidates].sum())
    v = np.cross(lines[pair[0]], lines[pair[1]])
    return candidates[image_distances(segments[candidates], v) <= tolerance]


def _hypotheses(P, view, segments, planes, weight, pool, count, rng, tolerance
                ) -> np.ndarray:
    """(B, 4) hypotheses: in a view drawn ~ segment length, the segments agreeing with
    the vanishing point of two of them; the same in a view of the farther half of the
    sequence (the widest baselines fix V best); V from both sets' planes, refitted by
    their endpoint distances (geometric_fit)."""
    lines = upgrade.homogeneous_lines(segments)
    views = np.unique(view[pool])
    if len(views) < 2:
        return np.zeros((0, 4))
    by_view = {v: pool[view[pool] == v] for v in views}
    p = weight[pool] / weight[pool].sum()
    out = []
    for s1 in rng.choice(pool, size=count, p=p):
        first = view[s1]
        distance = np.abs(views - first)
        far = views[distance >= max(1, distance.max() / 2)]
        second = rng.choice(far)
        if len(by_view[first]) < 2 or len(by_view[second]) < 2:
            continue
        members = np.concatenate([
            _view_consensus(segments, lines, by_view[first], weight, rng, tolerance),
            _view_consensus(segments, lines, by_view[second], weight, rng, tolerance)])
        if len(members) < 4:
            continue
        V, _ = geo.null_vector(planes[members])
        out.append(geometric_fit(P, view[members], segments[members], V, iterations=2))
    return np.array(out).reshape(-1, 4)


def _consensus(P, view, segments, V, tolerance, views: int) -> np.ndarray:
    """(B, S) bool: segments within tolerance of V (B, 4), counted only in the views
    where >= 2 of them agree (one segment agrees with any vanishing point on its line:
    a point off the plane at infinity can gather one segment of each view)."""
    inside = np.atleast_2d(vanishing_distances(P, view, segments, V) <= tolerance)
    one_hot = np.eye(views, dtype=int)[view]                        # (S, V)
    agreeing = (inside.astype(int) @ one_hot) >= 2                  # (B, V)
    return inside & agreeing[:, view]


def _best(P, view, segments, length, pool, hypotheses, tolerance) -> np.ndarray:
    best, score = None, -1.0
    for start in range(0, len(hypotheses), _BATCH):
        batch = hypotheses[start:start + _BATCH]
        inside = _consensus(P, view[pool], segments[pool], batch, tolerance, len(P))
        scores = inside @ length[pool]
        k = int(np.argmax(scores))
        if scores[k] > score:
            best, score = batch[k], float(scores[k])
    return best


def _distance_rows(P, view, segments) -> tuple[np.ndarray, np.ndarray]:
    """The endpoint distance of vanishing_distances as a ratio of linear forms in V:
    |a_s . V| / |B_s V|, a (S, 4), B (S, 2, 4) (line = [m]x P V, a = half^T line_xy)."""
    ends = segments.reshape(-1, 2, 2)
    middle = geo.homogeneous(ends.mean(axis=1))
    half = 0.5 * (ends[:, 1] - ends[:, 0])
    cross = np.zeros((len(middle), 3, 3))
    cross[:, 0, 1], cross[:, 0, 2] = -middle[:, 2], middle[:, 1]
    cross[:, 1, 0], cross[:, 1, 2] = middle[:, 2], -middle[:, 0]
    cross[:, 2, 0], cross[:, 2, 1] = -middle[:, 1], middle[:, 0]
    B = (cross @ P[view])[:, :2]                                   # (S, 2, 4)
    return np.einsum("si,sij->sj", half, B), B


def geometric_fit(P, view, segments, V, *, iterations: int = _IRLS) -> np.ndarray:
    """V (4,) minimizing the summed squared endpoint distances (vanishing_distances) of
    segments (S, 4) of views view (S,), from the start V: each iteration is the null
    vector of the rows a_s / |B_s V_prev| (iteratively reweighted, so that the
    algebraic error becomes the geometric one; the planes' algebraic error is not:
    in fountain-P11 it moved the wall's horizontal direction, parallel to the camera
    path, off the plane at infinity)."""
    a, B = _distance_rows(P, view, segments)
    for _ in range(iterations):
        weight = np.linalg.norm(np.einsum("sij,j->si", B, V), axis=1)
        V, _ = geo.null_vector(a / np.maximum(weight, 1e-300)[:, None])
    return V


def _refit(P, view, segments, planes, pool, V, tolerance) -> tuple[np.ndarray, np.ndarray]:
    """V refitted (geometric_fit) on its consensus in `pool`, and that consensus."""
    members = pool
    for _ in range(_REFITS):
        members = pool[_consensus(P, view[pool], segments[pool], V, tolerance, len(P))[0]]
        if len(members) < 3:
            break
        V = geometric_fit(P, view[members], segments[members], V)
    members = pool[_consensus(P, view[pool], segments[pool], V, tolerance, len(P))[0]]
    return V, members


def group_directions(P, view, segments, options: DirectionOptions = DirectionOptions()
                     ) -> Directions:
    """Directions of parallel lines among segments (S, 4) (x0 y0 x1 y1, px) of views
    view (S,), with the projective pixel cameras P (V, 3, 4) (module doc)."""
    P = np.asarray(P, float)
    segments = np.asarray(segments, float).reshape(-1, 4)
    view = np.asarray(view, int).reshape(-1)
    if len(view) != len(segments) or np.any((view < 0) | (view >= len(P))):
        raise InputError(f"needs one view in 0..{len(P) - 1} per segment", source="view")
    length = np.hypot(segments[:, 2] - segments[:, 0], segments[:, 3] - segments[:, 1])
    planes = _planes(P, view, segments)
    rng = np.random.default_rng(options.seed)
    direction = np.full(len(segments), -1)
    pool = np.flatnonzero(length > 0)
    found, support, seen = [], [], []
    while len(found) < options.max_directions and len(pool) >= options.min_segments:
        hypotheses = _hypotheses(P, view, segments, planes, length, pool, options.draws, rng,
                                 options.tolerance_px)
        if len(hypotheses) == 0:
            break
        V = _best(P, view, segments, length, pool, hypotheses, options.tolerance_px)
        V, members = _refit(P, view, segments, planes, pool, V, options.tolerance_px)
        views = len(np.unique(view[members]))
        if len(members) < options.min_segments or views < options.min_views:
            break
        direction[members] = len(found)
        found.append(V)
        support.append(float(length[members].sum()))
        seen.append(views)
        pool = np.setdiff1d(pool, members)
    V = np.array(found).reshape(-1, 4)
    if len(V) > 1:
        # A segment agreeing with two directions' vanishing points (in a view where
        # they are close) says nothing about either: left out.
        near = vanishing_distances(P, view, segments, V).reshape(len(V), -1) <= \
            options.tolerance_px
        direction[near.sum(axis=0) >= 2] = -1
    return Directions(direction, V, np.array(support), np.array(seen, int))
