"""The final refinement of the Devernay upgrade, beyond the paper: maximum
likelihood over L, the displacements D_0k and the Euclidean points, the image
distance of every observed pixel (the unknowns of §5 plus the points)."""
from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import numpy as np

from rigcal.calib import poses
from rigcal.recon import least_squares
from rigcal.recon.weak.devernay.checks import (DegenerateMotionError, check_observed,
                                               residual_ratio, unobserved)
from rigcal.recon.weak.devernay.collineation import pixel_rows
from rigcal.recon.weak.devernay.parameters import (displacement_from_params, lower_from_params,
                                                   params_from_lower)
from rigcal.recon.weak.devernay.solve import SKEW_WEIGHT, Solution


#: Iteration cap of the bundle (it converges in ~10 iterations from §5 on our
#: synthetic rigs).
_BUNDLE_ITERATIONS = 100


class _Observations(NamedTuple):
    """Every stereo observation: position (m,), point index (m,), pixels (2, m, 2)."""

    position: np.ndarray
    point: np.ndarray
    pixels: np.ndarray


def _observations(stereo, ids: np.ndarray) -> _Observations:
    index = {int(i): k for k, i in enumerate(ids)}
    positions, points, pixels = [], [], []
    for k, s in enumerate(stereo):
        positions.append(np.full(len(s.point), k))
        points.append(np.array([index[int(i)] for i in s.point], dtype=int))
        pixels.append(np.stack([s.x0, s.x1]))
    return _Observations(np.concatenate(positions), np.concatenate(points),
                         np.concatenate(pixels, axis=1))


def points_at_first_position(stereo, reconstructions, L, cam0_from_e, displacements):
    """Every point, from the first position that sees it, carried back to position 0:
    (ids (M,), points (M, 3)) in the frame cam0_from_e (4, 4) of L's Euclidean frame;
    displacements (n-1, 4, 4) D_{k,k+1}."""
    to_first = np.eye(4)
    seen: dict[int, np.ndarray] = {}
    for k, (s, r) in enumerate(zip(stereo, reconstructions)):
        if k > 0:
            to_first = to_first @ np.linalg.inv(displacements[k - 1])
        X = (r.points @ L.T) @ cam0_from_e.T @ to_first.T
        for point_id, x in zip(s.point, X):
            seen.setdefault(int(point_id), x[:3] / x[3])
    ids = np.array(sorted(seen), dtype=int)
    return ids, np.array([seen[i] for i in ids]).reshape(-1, 3)


def bundle(solution: Solution, stereo, reconstructions, cameras, use_skew) -> Solution:
    """Maximum likelihood over L, D_0k and the points (see upgrade's `bundle`) from
    a §5 solution, by Ceres (least_squares.devernay_bundle); refuses
    (DegenerateMotionError) an unobserved direction."""
    n = len(stereo)
    sign = float(np.sign(solution.L[0, 0]))
    L = solution.L
    ids, first = points_at_first_position(stereo, reconstructions, L, np.eye(4),
                                          np.stack(solution.displacements))
    motions = [np.eye(4)]
    for D in solution.displacements:
        motions.append(D @ motions[-1])
    observations = _observations(stereo, ids)
    lower, solved_motions, points, solved = least_squares.devernay_bundle(
        params_from_lower(L), sign,
        [np.concatenate([poses.rotvec_from_matrix(D[:3, :3]), D[:3, 3]]) for D in motions[1:]],
        first, observations.position, observations.point,
        pixel_rows(observations.pixels), cameras=cameras,
        skew_weight=SKEW_WEIGHT if use_skew else 0.0, max_iterations=_BUNDLE_ITERATIONS)
    check_observed(unobserved(solved.jacobian, constraint_rows=2 if use_skew else 0), use_skew)
    image = solved.residuals[:4 * len(observations.point)]
    motions = [np.eye(4)] + [displacement_from_params(d) for d in solved_motions]
    successive = [motions[k + 1] @ np.linalg.inv(motions[k]) for k in range(n - 1)]
    rms = math.sqrt(np.mean(image.reshape(-1, 2)**2) * 2)
    ratio = residual_ratio(image, reconstructions, len(ids), n)
    return Solution(lower_from_params(lower, sign), successive, rms, solved.jacobian,
                    dict(zip(ids.tolist(), points)), ratio)


def best_bundle(solutions: Sequence[Solution], stereo, reconstructions, cameras,
                use_skew) -> Solution:
    """The bundle from each of the best §5 solutions; the least image distance wins
    (bench_weak seed 43: the best §5 solution's bundle stopped in a local minimum,
    focal lengths 12 % off at 0.67 px, the second's reached the right rig).  The
    first's observability check decides degeneracy."""
    bundled = [bundle(solutions[0], stereo, reconstructions, cameras, use_skew)]
    for solution in solutions[1:]:
        try:
            bundled.append(bundle(solution, stereo, reconstructions, cameras, use_skew))
        except DegenerateMotionError:
            continue
    return min(bundled, key=lambda solution: solution.rms_px)
