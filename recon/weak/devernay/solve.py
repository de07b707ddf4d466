"""Seed 001 §5: least squares over L (8 unknowns) and the n - 1 displacements (6
each), the distance between the points of position k carried to k + 1 by
L^-1 D L and their observation there, in image space or in disparity space
(SPACES); with the zero-skew rows when asked (§4, ref. [8]).
"""
from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import numpy as np
import scipy.optimize
import scipy.sparse

from rigcal.calib import poses
from rigcal.recon.weak.devernay.collineation import image_residuals
from rigcal.recon.weak.devernay.parameters import (NUM_D_PARAMS, NUM_L_PARAMS,
                                                   displacement_from_params,
                                                   lower_from_params, params_from_lower,
                                                   skews)
from rigcal.recon.weak.projective import (disparity_coordinates, disparity_origin,
                                          disparity_reconstruction, projective_reconstruction)


#: Iteration cap: §5's transfer cost only initializes the bundle.
_INITIAL_EVALUATIONS = 30


class Pair(NamedTuple):
    """Successive positions k -> k+1: their common points."""

    X: np.ndarray          # (m, 4) projective points at position k
    pixels: np.ndarray     # (2, m, 2) their observed pixels at position k+1
    X2: np.ndarray         # (m, 4) the same points reconstructed at position k+1
    space: str = "image"   # key of SPACES: where §5 measures the transfer distance


def _image_transfer(H, pair, cameras) -> np.ndarray:
    """§5 in image space: H X_k projected by both cameras vs the pixels at k+1 (4 m,)."""
    return image_residuals(H, pair.X, cameras, pair.pixels).ravel()


def _disparity_transfer(H, pair, cameras) -> np.ndarray:
    """§5 in disparity space (seed 001 §5, "the minimization is done in image and
    disparity space"): (x, y, d) of H X_k vs those of X_{k+1} (3 m,)."""
    return (disparity_coordinates(pair.X @ H.T) - disparity_coordinates(pair.X2)).ravel()


class Space(NamedTuple):
    """A reconstruction space: its reconstruction of one position's matches, its
    §5 transfer residuals and how many residuals / distances each point gives."""

    reconstruct: object         # (x0, x1, cameras) -> ProjectiveReconstruction
    transfer: object            # (H, Pair, cameras) -> residuals
    residuals_per_point: int
    distances_per_point: int    # the unit of rms_px: point-camera (2) or point (1)


#: Where the positions are reconstructed and §5 measures: "image" (any weakly
#: calibrated pair, the cameras of fundamental.projective_cameras) or "disparity"
#: (a rectified pair, (x, y, d, 1) - origin with projective.disparity_cameras).
SPACES: dict[str, Space] = {
    "image": Space(lambda x0, x1, cameras: projective_reconstruction(x0, x1, *cameras),
                   _image_transfer, 4, 2),
    "disparity": Space(lambda x0, x1, cameras: disparity_reconstruction(
        x0, x1, origin=disparity_origin(cameras)), _disparity_transfer, 3, 1),
}


def transfer_residuals(params, sign, pairs, cameras, skew_weight) -> np.ndarray:
    """§5's residuals of every Pair (SPACES' transfer) at params (8 + 6 (n-1),), then
    skew_weight x both cameras' skews when skew_weight > 0."""
    L = lower_from_params(params[:NUM_L_PARAMS], sign)
    L_inverse = np.linalg.inv(L)
    blocks = []
    for k, pair in enumerate(pairs):
        start = NUM_L_PARAMS + NUM_D_PARAMS * k
        H = L_inverse @ displacement_from_params(params[start:start + NUM_D_PARAMS]) @ L
        blocks.append(SPACES[pair.space].transfer(H, pair, cameras))
    if skew_weight > 0:
        blocks.append(skew_weight * skews(cameras, L))
    return np.concatenate(blocks)


def transfer_sparsity(pairs: Sequence[Pair], with_skew: bool) -> scipy.sparse.csr_matrix:
    """Each pair's residuals depend on L and its own displacement only (§5)."""
    rows = sum(SPACES[p.space].residuals_per_point * len(p.X) for p in pairs) + (
        2 if with_skew else 0)
    structure = scipy.sparse.lil_matrix((rows, NUM_L_PARAMS + NUM_D_PARAMS * len(pairs)),
                                        dtype=int)
    row = 0
    for k, pair in enumerate(pairs):
        count = SPACES[pair.space].residuals_per_point * len(pair.X)
        start = NUM_L_PARAMS + NUM_D_PARAMS * k
        structure[row:row + count, :NUM_L_PARAMS] = 1
        structure[row:row + count, start:start + NUM_D_PARAMS] = 1
        row += count
    if with_skew:
        structure[row:, :NUM_L_PARAMS] = 1
    return structure.tocsr()


def _column_groups(structure: scipy.sparse.csr_matrix) -> list[np.ndarray]:
    """Columns that share no row, greedily: perturbed together in finite differences."""
    columns = structure.tocsc()
    groups: list[tuple[list[int], np.ndarray]] = []
    for column in range(columns.shape[1]):
        rows = columns.indices[columns.indptr[column]:columns.indptr[column + 1]]
        for members, used in groups:
            if not used[rows].any():
                members.append(column)
                used[rows] = True
                break
        else:
            used = np.zeros(columns.shape[0], bool)
            used[rows] = True
            groups.append(([column], used))
    return [np.array(members) for members, _ in groups]


def least_squares(function, start: np.ndarray, structure: scipy.sparse.csr_matrix, *,
                  max_evaluations: int):
    """scipy's trust-region least squares with a dense Jacobian by grouped central
    differences over the known sparsity (few groups: L, displacements, point axes)."""
    groups = _column_groups(structure)
    mask = structure.toarray().astype(bool)

    def jacobian(x):
        J = np.zeros(mask.shape)
        for members in groups:
            step = 1e-6 * np.maximum(np.abs(x[members]), 1.0)
            delta = np.zeros_like(x)
            delta[members] = step
            difference = function(x + delta) - function(x - delta)
            for column, h in zip(members, step):
                rows = mask[:, column]
                J[rows, column] = difference[rows] / (2 * h)
        return J

    return scipy.optimize.least_squares(function, start, jac=jacobian, method="trf",
                                        x_scale="jac", tr_solver="exact",
                                        max_nfev=max_evaluations)


def transfer_cost(L, displacements, pairs, cameras) -> float:
    """Median |transfer residual| (px) of L (4, 4) and displacements (4, 4) each."""
    sign = float(np.sign(L[0, 0]))
    L = L / abs(L[0, 0])
    params = np.concatenate([params_from_lower(L)] + [
        np.concatenate([poses.rotvec_from_matrix(D[:3, :3]), D[:3, 3]]) for D in displacements])
    residuals = transfer_residuals(params, sign, pairs, cameras, 0.0)
    return float(np.median(np.where(np.isfinite(residuals), np.abs(residuals), np.inf)))


class Solution(NamedTuple):
    """A solution of §5 (or of the bundle, which also sets points and residual_ratio)."""

    L: np.ndarray
    displacements: list[np.ndarray]     # D_{k,k+1}, L's Euclidean frame
    rms_px: float
    jacobian: object
    points: dict | None = None          # id -> (3,) at position 0, L's frame (bundle)
    residual_ratio: float = math.nan    # see UpgradeChecks (bundle only)


def solve(L, displacements, pairs, cameras, use_skew) -> Solution:
    """§5: least squares over L (8) and the displacements (6 each), image distance."""
    sign = float(np.sign(L[0, 0]))
    L = L / abs(L[0, 0])
    start = np.concatenate([params_from_lower(L)] + [
        np.concatenate([poses.rotvec_from_matrix(D[:3, :3]), D[:3, 3]])
        for D in displacements])
    # Skew residual in pixels per unit focal: weight so that 1e-3 skew costs ~1 px.
    skew_weight = 1e3 if use_skew else 0.0
    solution = least_squares(
        lambda p: transfer_residuals(p, sign, pairs, cameras, skew_weight), start,
        transfer_sparsity(pairs, use_skew), max_evaluations=_INITIAL_EVALUATIONS)
    params = solution.x
    transfer = transfer_residuals(params, sign, pairs, cameras, 0.0)
    L = lower_from_params(params[:NUM_L_PARAMS], sign)
    displacements = [displacement_from_params(params[NUM_L_PARAMS + NUM_D_PARAMS * k:
                                                     NUM_L_PARAMS + NUM_D_PARAMS * (k + 1)])
                     for k in range(len(pairs))]
    distances = sum(SPACES[p.space].distances_per_point * len(p.X) for p in pairs)
    rms = math.sqrt(np.sum(transfer**2) / distances)
    return Solution(L, displacements, rms, solution.jac)
