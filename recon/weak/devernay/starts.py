"""Starts of §5's least squares (seed 001 §4): candidate L by Theorem 3 on each
rotating displacement (its own plane at infinity and the shared one, the free
parameter at zero skew) and by the absolute conic of all of them, each with its
displacements by absolute orientation, ranked by transfer distance.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import scipy.optimize

from rigcal.calib import poses
from rigcal.calib.absolute_orientation import absolute_orientation
from rigcal.calib.linear import decompose_projection
from rigcal.errors import InputError
from rigcal.recon.weak.devernay.checks import DegenerateMotionError
from rigcal.recon.weak.devernay.decomposition import (absolute_conic_lower,
                                                      decompose_collineation,
                                                      plane_at_infinity, theorem3)
from rigcal.recon.weak.devernay.parameters import skews
from rigcal.recon.weak.devernay.solve import transfer_cost


class Start(NamedTuple):
    """A start of §5's least squares: L (4, 4), the displacements D_{k,k+1} (4, 4)
    in L's frame, its median transfer distance (px) and how it was made."""

    L: np.ndarray
    displacements: list[np.ndarray]
    transfer_px: float
    origin: str


def _candidate_lowers(structures, cameras, min_rotation_deg):
    """(origin, L (4, 4)) candidates for L.

    Theorem 3 on each rotating displacement, with its own plane at infinity and with
    the plane shared by all (eq. 11, least squares), its free parameter at zero skew;
    and, with two or more rotating displacements, the absolute conic fixed by all of
    them at once (`absolute_conic_lower`) on each plane.  The plane of one noisy
    collineation is badly conditioned (its eigenvalue 1 is double), so no single
    candidate is reliable at 0.5 px: seed 10 of bench_weak starts 6x above the true
    transfer cost from the most rotated displacement alone."""
    rotating = [s.normalized for s in structures if np.degrees(s.angle_rad) >= min_rotation_deg]
    planes = [(f"own plane of displacement {k}", [H]) for k, H in enumerate(rotating)]
    if len(rotating) > 1:
        planes.append(("shared plane", rotating))
    for plane_name, planes_from in planes:
        try:
            plane = plane_at_infinity(planes_from)
        except InputError:
            continue
        for k, H in enumerate(rotating):
            if len(planes_from) == 1 and planes_from[0] is not H:
                continue
            yield f"Theorem 3 on displacement {k}, {plane_name}", lambda H=H, plane=plane: (
                decompose_collineation(H, ratio=_zero_skew_ratio(H, cameras, plane),
                                       plane=plane).L)
        if len(rotating) > 1:
            yield f"absolute conic, {plane_name}", lambda plane=plane: absolute_conic_lower(
                rotating, plane)


def candidate_starts(structures, cameras, pairs, min_rotation_deg) -> list[Start]:
    """Starts (structures: EigenStructure of each displacement, pairs: solve.Pair):
    every candidate L with its displacements by absolute orientation of the
    Euclidean points (calib.absolute_orientation) and the handedness that puts the
    points in front of camera 0; sorted by transfer distance."""
    found = []
    for origin, make in _candidate_lowers(structures, cameras, min_rotation_deg):
        try:
            L = make()
        except (DegenerateMotionError, np.linalg.LinAlgError):
            continue
        if L is None or not np.all(np.isfinite(L)):
            continue
        displacements = [_aligned_displacement(L, pair.X, pair.X2) for pair in pairs]
        L, displacements = _handed(L, displacements, cameras, pairs[0].X)
        cost = transfer_cost(L, displacements, pairs, cameras)
        if np.isfinite(cost):
            found.append(Start(L, displacements, cost, origin))
    if not found:
        raise DegenerateMotionError("no displacement could be decomposed (Theorem 3): "
                                    "add a position rotated about another axis",
                                    source="stereo")
    return sorted(found, key=lambda start: start.transfer_px)


def _zero_skew_ratio(H: np.ndarray, cameras: np.ndarray, plane: np.ndarray) -> float:
    """The free parameter of Theorem 3 at which both cameras have zero skew (§4)."""
    decomposition = theorem3(H, plane=plane)

    def cost(log_ratio):
        try:
            L = decomposition.lower(math.exp(log_ratio))
        except np.linalg.LinAlgError:
            return math.inf
        if not np.all(np.isfinite(L)):
            return math.inf          # an extreme ratio: P of Lemma 2 numerically singular
        return float(np.sum(skews(cameras, L)**2))
    grid = np.linspace(-9, 9, 73)
    values = [cost(g) for g in grid]
    best = int(np.argmin(values))
    low, high = grid[max(best - 1, 0)], grid[min(best + 1, len(grid) - 1)]
    return math.exp(scipy.optimize.minimize_scalar(cost, bounds=(low, high),
                                                   method="bounded").x)


def _handed(L: np.ndarray, displacements: list[np.ndarray], cameras: np.ndarray,
            X: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """L (and the displacements) of the handedness that puts the points in front of
    camera 0 (§3.1: the sign of L's first element is free)."""
    K, R, t = decompose_projection(cameras[0] @ np.linalg.inv(L))
    Xe = X @ L.T
    depth = (Xe[:, :3] / Xe[:, 3:]) @ R[2] + t[2]
    if np.median(depth) > 0:
        return L, displacements
    S = np.diag([-1.0, 1, 1, 1])
    return S @ L, [S @ D @ S for D in displacements]


def _aligned_displacement(L: np.ndarray, X1: np.ndarray, X2: np.ndarray) -> np.ndarray:
    """Rigid D with L X2 ~ D L X1 (Umeyama, no scale) for projective points (m, 4)."""
    Y1, Y2 = X1 @ L.T, X2 @ L.T
    fit = absolute_orientation(Y2[:, :3] / Y2[:, 3:], Y1[:, :3] / Y1[:, 3:])
    return poses.matrix_from_pose(fit.R_a_from_b, fit.t_a_from_b)
