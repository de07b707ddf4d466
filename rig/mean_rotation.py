"""The mean of rotations (Pennec), Personnaz & Sturm §3.2.1 eq. (9).

Eq. (9) iterates   Q̄_{t+1} = Q̄_t · exp( (1/m) Σ_j log(Q̄_t⁻¹ Q_j) ),
the fixed point of which is the Karcher (intrinsic) mean: Σ_j log(Q̄⁻¹ Q_j) = 0.
The paper stops "when Σ_j ||Q̄⁻¹ Q_j|| < 1e-10"; read literally that never holds
for rotations that differ, so rigcal stops when the *summed log residual*
||Σ_j log(Q̄⁻¹ Q_j)|| (rad) is below the tolerance, 1e-10 by default — the
quantity that vanishes at the mean.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from rigcal.calib import poses
from rigcal.errors import InputError


@dataclasses.dataclass(frozen=True)
class MeanRotation:
    """Result of mean_rotation.

    R           (3, 3) the mean rotation
    iterations  iterations of eq. (9) used
    residual    ||Σ_j log(R⁻¹ Q_j)|| at the end, rad (m ||Σ_j w_j log(R⁻¹ Q_j)||, weights
                normalized to sum 1, when weighted)
    spread      (m,) angle of each R⁻¹ Q_j, rad (how far each input is from the mean)
    converged   residual <= tolerance
    """

    R: np.ndarray
    iterations: int
    residual: float
    spread: np.ndarray
    converged: bool


def mean_rotation(rotations, *, tolerance: float = 1e-10, max_iterations: int = 100,
                  weights=None) -> MeanRotation:
    """Karcher mean of rotations (m, 3, 3) by Personnaz eq. (9), optionally weighted (m,).

    Starts from the chordal mean (the rotation nearest to Σ Q_j), which is within
    the basin of the intrinsic mean for any spread below 90 degrees.
    """
    Q = np.asarray(rotations, dtype=np.float64)
    if Q.ndim != 3 or Q.shape[1:] != (3, 3) or Q.shape[0] == 0:
        raise InputError(f"must have shape (m, 3, 3) with m >= 1, got {Q.shape}",
                         source="rotations")
    if not np.all(poses.is_rotation(Q, tolerance=1e-6)):
        raise InputError("every entry must be a rotation matrix", source="rotations")
    w = np.ones(len(Q)) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (len(Q),) or np.any(~(w >= 0)) or not w.sum() > 0:
        raise InputError(f"must be {len(Q)} non-negative numbers, not all zero",
                         source="weights")
    w = w / w.sum()
    mean = poses.nearest_rotation(np.einsum("j,jab->ab", w, Q))
    for iteration in range(max_iterations + 1):
        tangents = poses.rotation_log(np.swapaxes(mean, 0, 1)[None] @ Q)  # (m, 3)
        step = w @ tangents
        # m ||Σ w_j log_j|| with normalized weights: the summed log residual when unweighted.
        residual = float(len(Q) * np.linalg.norm(step))
        if residual <= tolerance or iteration == max_iterations:
            break
        mean = mean @ poses.rotation_exp(step)
    spread = np.linalg.norm(poses.rotation_log(np.swapaxes(mean, 0, 1)[None] @ Q), axis=1)
    return MeanRotation(mean, iteration, residual, spread, residual <= tolerance)
