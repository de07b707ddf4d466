"""The final refinement of the Devernay upgrade, beyond the paper: maximum
likelihood over L, the displacements D_0k and the Euclidean points, the image
distance of every observed pixel (the unknowns of §5 plus the points)."""
from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import numpy as np
import scipy.sparse

from rigcal.calib import poses
from rigcal.recon.weak.devernay.checks import (DegenerateMotionError, check_observed,
                                               residual_ratio, unobserved)
from rigcal.recon.weak.devernay.parameters import (NUM_D_PARAMS, NUM_L_PARAMS,
                                                   displacement_from_params,
                                                   lower_from_params, params_from_lower,
                                                   skews)
from rigcal.recon.weak.devernay.solve import Solution, least_squares


#: Iteration cap of the bundle (it converges in ~10 iterations from §5 on our
#: synthetic rigs).
_BUNDLE_EVALUATIONS = 100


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


def _bundle_unpack(params, sign, n, M):
    L = lower_from_params(params[:NUM_L_PARAMS], sign)
    motions = [np.eye(4)] + [
        displacement_from_params(params[NUM_L_PARAMS + NUM_D_PARAMS * k:
                                        NUM_L_PARAMS + NUM_D_PARAMS * (k + 1)])
        for k in range(n - 1)]
    points = params[NUM_L_PARAMS + NUM_D_PARAMS * (n - 1):].reshape(M, 3)
    return L, motions, points


def _bundle_residuals(params, sign, n, M, observations, cameras, skew_weight):
    L, motions, points = _bundle_unpack(params, sign, n, M)
    L_inverse = np.linalg.inv(L)
    # Projective cameras of each position acting on Euclidean points at position 0:
    # P_c L^-1 D_0k (seed 001 eq. 1 read from the Euclidean side).
    per_position = np.stack([[P @ L_inverse @ D for P in cameras] for D in motions])
    X = np.hstack([points[observations.point], np.ones((len(observations.point), 1))])
    P = per_position[observations.position]                    # (m, 2, 3, 4)
    h = np.einsum("mcij,mj->cmi", P, X)
    residuals = (h[..., :2] / h[..., 2:] - observations.pixels).ravel()
    if skew_weight > 0:
        residuals = np.concatenate([residuals, skew_weight * skews(cameras, L)])
    return residuals


def _bundle_sparsity(n, M, observations, with_skew) -> scipy.sparse.csr_matrix:
    m = len(observations.point)
    columns = NUM_L_PARAMS + NUM_D_PARAMS * (n - 1) + 3 * M
    structure = scipy.sparse.lil_matrix((4 * m + (2 if with_skew else 0), columns), dtype=int)
    for camera in range(2):
        for coordinate in range(2):
            rows = (camera * m + np.arange(m)) * 2 + coordinate
            structure[rows, :NUM_L_PARAMS] = 1
            for k in range(1, n):
                at_k = rows[observations.position == k]
                start = NUM_L_PARAMS + NUM_D_PARAMS * (k - 1)
                structure[at_k, start:start + NUM_D_PARAMS] = 1
            point_start = NUM_L_PARAMS + NUM_D_PARAMS * (n - 1) + 3 * observations.point
            for axis in range(3):
                structure[rows, point_start + axis] = 1
    if with_skew:
        structure[4 * m:, :NUM_L_PARAMS] = 1
    return structure.tocsr()


def bundle(solution: Solution, stereo, reconstructions, cameras, use_skew) -> Solution:
    """Maximum likelihood over L, D_0k and the points (see upgrade's `bundle`) from
    a §5 solution; refuses (DegenerateMotionError) an unobserved direction."""
    n = len(stereo)
    sign = float(np.sign(solution.L[0, 0]))
    L = solution.L
    ids, first = points_at_first_position(stereo, reconstructions, L, np.eye(4),
                                          np.stack(solution.displacements))
    motions = [np.eye(4)]
    for D in solution.displacements:
        motions.append(D @ motions[-1])
    start = np.concatenate([params_from_lower(L)] + [
        np.concatenate([poses.rotvec_from_matrix(D[:3, :3]), D[:3, 3]])
        for D in motions[1:]] + [first.ravel()])
    observations = _observations(stereo, ids)
    skew_weight = 1e3 if use_skew else 0.0
    result = least_squares(
        lambda p: _bundle_residuals(p, sign, n, len(ids), observations, cameras, skew_weight),
        start, _bundle_sparsity(n, len(ids), observations, use_skew),
        max_evaluations=_BUNDLE_EVALUATIONS)
    check_observed(unobserved(result.jac, constraint_rows=2 if use_skew else 0), use_skew)
    L, motions, points = _bundle_unpack(result.x, sign, n, len(ids))
    image = _bundle_residuals(result.x, sign, n, len(ids), observations, cameras, 0.0)
    successive = [motions[k + 1] @ np.linalg.inv(motions[k]) for k in range(n - 1)]
    rms = math.sqrt(np.mean(image.reshape(-1, 2)**2) * 2)
    ratio = residual_ratio(image, reconstructions, len(ids), n)
    return Solution(L, successive, rms, result.jac, dict(zip(ids.tolist(), points)), ratio)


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
