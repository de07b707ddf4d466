"""3-D absolute orientation: the similarity or rigid motion best aligning two point sets.

Closed form by SVD (Umeyama 1991, eq. 38–42; Horn 1987 in quaternion form gives
the same optimum), with the reflection fix: R = U diag(1, 1, det(U V^T)) V^T.
This is the registration step of Personnaz & Sturm §3.2.2 (initial motion from
triangulated target points) and §4.2 (held-out accuracy δ, eq. 19), their ref. [12].

    >>> fit = absolute_orientation(points_in_cam, points_in_target)
    >>> fit.R_a_from_b, fit.t_a_from_b, fit.rms          # cam_from_target here
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from rigcal.calib import _validation as check
from rigcal.errors import InputError

#: Three non-collinear points fix a rigid motion.
MIN_POINTS = 3


class AbsoluteOrientation(NamedTuple):
    """points_a ~ scale * R_a_from_b @ points_b + t_a_from_b, least squares.

    R_a_from_b  (3, 3)  rotation, det +1
    t_a_from_b  (3,)    translation, units of points_a
    scale       float   1.0 unless with_scale=True
    rms         float   sqrt(sum w |a - (s R b + t)|^2 / sum w), units of points_a
    residuals   (N, 3)  a - (s R b + t)
    """

    R_a_from_b: np.ndarray
    t_a_from_b: np.ndarray
    scale: float
    rms: float
    residuals: np.ndarray


def _weights(value, count: int) -> np.ndarray:
    if value is None:
        return np.ones(count)
    weights = check.float_array(value, "weights")
    if weights.shape != (count,):
        raise InputError(f"must have shape ({count},), got {weights.shape}", source="weights")
    check.finite(weights, "weights")
    if np.any(weights < 0) or not np.sum(weights) > 0:
        raise InputError("must be non-negative with a positive sum", source="weights")
    return weights


def absolute_orientation(points_a, points_b, *, weights=None,
                         with_scale: bool = False) -> AbsoluteOrientation:
    """Least-squares a_from_b (and scale) with points_a ~ s R points_b + t.

    points_a, points_b  (N, 3) corresponding points, N >= 3, those of positive
                        weight not collinear
    weights             (N,) non-negative, or None for all ones
    with_scale          also estimate the scale s (Umeyama eq. 42); else s = 1
    Minimizes sum_i w_i |a_i - (s R b_i + t)|^2 (Umeyama eq. 1, weighted).
    Returns AbsoluteOrientation.
    """
    a = check.rows(points_a, "points_a", 3, min_rows=MIN_POINTS)
    b = check.rows(points_b, "points_b", 3, min_rows=MIN_POINTS)
    check.same_count(a, "points_a", b, "points_b")
    w = _weights(weights, len(a))
    used = w > 0
    if check.affine_rank(b[used])[0] < 2 or check.affine_rank(a[used])[0] < 2:
        raise InputError("points (of positive weight) are collinear: the rotation about "
                         "their line is undetermined", source="points_b")
    w = w / np.sum(w)
    mean_a, mean_b = w @ a, w @ b
    centred_a, centred_b = a - mean_a, b - mean_b
    covariance = (centred_a * w[:, None]).T @ centred_b        # Umeyama eq. 38
    U, singular, Vt = np.linalg.svd(covariance)
    reflection = np.sign(np.linalg.det(U) * np.linalg.det(Vt))  # eq. 39-40
    D = np.array([1.0, 1.0, reflection if reflection != 0 else 1.0])
    R = (U * D) @ Vt
    scale = 1.0
    if with_scale:
        variance_b = float(w @ np.sum(centred_b**2, axis=1))   # eq. 36
        scale = float(singular @ D) / variance_b                # eq. 42
    t = mean_a - scale * R @ mean_b                             # eq. 41
    residuals = a - (scale * b @ R.T + t)
    rms = float(np.sqrt(w @ np.sum(residuals**2, axis=1)))
    return AbsoluteOrientation(R, t, scale, rms, residuals)
