"""Seed 001 §5: least squares over L (8 unknowns) and the n - 1 displacements (6
each), the distance between the points of position k carried to k + 1 by
L^-1 D L and their observation there, in image space or in disparity space
(SPACES); with the zero-skew rows when asked (§4, ref. [8]), and the square-pixel
rows.  Solved by Ceres
(recon.least_squares.transfer, whose functors are the residuals).
"""
from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import numpy as np

from rigcal.calib import poses
from rigcal.errors import InputError
from rigcal.recon import least_squares
from rigcal.recon.weak.devernay.collineation import pixel_rows
from rigcal.recon.weak.devernay.parameters import (NUM_CONSTRAINT_ROWS, displacement_from_params,
                                                   lower_from_params, params_from_lower)
from rigcal.recon.weak.projective import (disparity_origin, disparity_reconstruction,
                                          projective_reconstruction)

#: Iteration cap: §5's transfer cost only initializes the bundle.
_INITIAL_ITERATIONS = 30
#: Weight of the zero-skew rows (skew / fy is unitless): 1e-3 of skew costs ~1 px.
SKEW_WEIGHT = 1e3
#: Weight of the square-pixel rows (fx^2 / fy^2 - 1): 1e-3 of it (0.05 % of aspect)
#: costs ~1 px.
ASPECT_WEIGHT = 1e3


class Pair(NamedTuple):
    """Two positions k -> l that overlap: their common points."""

    X: np.ndarray          # (m, 4) projective points at position k
    pixels: np.ndarray     # (2, m, 2) their observed pixels at position l
    X2: np.ndarray         # (m, 4) the same points reconstructed at position l
    space: str = "image"   # key of SPACES: where §5 measures the transfer distance


class Space(NamedTuple):
    """A reconstruction space: its reconstruction of one position's matches, the
    targets of §5's transfer (least_squares.transfer) and the distances per point."""

    reconstruct: object         # (x0, x1, cameras) -> ProjectiveReconstruction
    targets: object             # Pair -> (m, 4): pixels at k+1 (image), X_{k+1} (disparity)
    distances_per_point: int    # the unit of rms_px: point-camera (2) or point (1)


#: Where the positions are reconstructed and §5 measures: "image" (any weakly
#: calibrated pair, the cameras of fundamental.projective_cameras; the pixels of
#: H X_k by both cameras) or "disparity" (a rectified pair, (x, y, d, 1) - origin
#: with projective.disparity_cameras; seed 001 §5, "the minimization is done in
#: image and disparity space": (x, y, d) of H X_k vs those of X_{k+1}).
SPACES: dict[str, Space] = {
    "image": Space(lambda x0, x1, cameras: projective_reconstruction(x0, x1, *cameras),
                   lambda pair: pixel_rows(pair.pixels), 2),
    "disparity": Space(lambda x0, x1, cameras: disparity_reconstruction(
        x0, x1, origin=disparity_origin(cameras)), lambda pair: pair.X2, 1),
}


class _Rows(NamedTuple):
    """§5's data for least_squares.transfer: points (R, 4), targets (R, 4), pair (R,)
    and the space (SPACES) they are in."""

    points: np.ndarray
    targets: np.ndarray
    pair: np.ndarray
    space: str


def _rows(pairs: Sequence[Pair]) -> _Rows:
    spaces = {pair.space for pair in pairs}
    if len(spaces) != 1:
        raise InputError(f"the pairs mix spaces {sorted(spaces)}", source="space")
    space = spaces.pop()
    return _Rows(np.vstack([pair.X for pair in pairs]),
                 np.vstack([SPACES[space].targets(pair) for pair in pairs]),
                 np.concatenate([np.full(len(pair.X), k) for k, pair in enumerate(pairs)]),
                 space)


def _params(L: np.ndarray, displacements) -> tuple[np.ndarray, float, np.ndarray]:
    """(L's 8 parameters, sign, displacements (K, 6)) of L (4, 4) scaled to
    |L[0,0]| = 1 and displacements (4, 4) each."""
    sign = float(np.sign(L[0, 0]))
    lower = params_from_lower(L / abs(L[0, 0]))
    return lower, sign, np.array([np.concatenate([poses.rotvec_from_matrix(D[:3, :3]), D[:3, 3]])
                                  for D in displacements])


def transfer_cost(L, displacements, pairs, cameras) -> float:
    """Median |transfer residual| (px) of L (4, 4) and displacements (4, 4) each (inf
    where a point maps to infinity)."""
    rows = _rows(pairs)
    _, _, solved = least_squares.transfer(*_params(L, displacements), rows.points,
                                          rows.targets, rows.pair, space=rows.space,
                                          cameras=cameras, max_iterations=0)
    residuals = solved.residuals
    return float(np.median(np.where(np.isfinite(residuals), np.abs(residuals), np.inf)))


class Solution(NamedTuple):
    """A solution of §5 (or of the bundle, which also sets points and residual_ratio)."""

    L: np.ndarray
    displacements: list[np.ndarray]     # D_kl of each Pair, L's Euclidean frame
    rms_px: float
    jacobian: object
    points: dict | None = None          # id -> (3,) at position 0, L's frame (bundle)
    residual_ratio: float = math.nan    # see UpgradeChecks (bundle only)


def solve(L, displacements, pairs, cameras, use_skew, square_pixels=False) -> Solution:
    """§5: least squares over L (8) and the displacements (6 each), image distance
    (with the zero-skew rows when use_skew, the square-pixel rows when square_pixels),
    from L (4, 4) and displacements."""
    rows = _rows(pairs)
    lower, sign, start = _params(L, displacements)
    lower, solved_displacements, solved = least_squares.transfer(
        lower, sign, start, rows.points, rows.targets, rows.pair, space=rows.space,
        cameras=cameras, skew_weight=SKEW_WEIGHT if use_skew else 0.0,
        aspect_weight=ASPECT_WEIGHT if square_pixels else 0.0,
        max_iterations=_INITIAL_ITERATIONS)
    constraint_rows = NUM_CONSTRAINT_ROWS * (int(use_skew) + int(square_pixels))
    transfer = solved.residuals[:len(solved.residuals) - constraint_rows]
    distances = sum(SPACES[p.space].distances_per_point * len(p.X) for p in pairs)
    rms = math.sqrt(np.sum(transfer**2) / distances)
    return Solution(lower_from_params(lower, sign),
                    [displacement_from_params(d) for d in solved_displacements], rms,
                    solved.jacobian)
