"""Rotations and rigid poses: quaternion, angle-axis, matrix, compose, invert, log/exp.

Conventions (README "Conventions"):
- A pose `a_from_b` is (R, t) with x_a = R @ x_b + t; R (..., 3, 3), t (..., 3).
- Quaternions are unit (w, x, y, z), scalar first; functions returning one pick
  w >= 0 (q and -q are the same rotation).
- A rotation vector (angle-axis) r has angle |r| (radians) about r / |r|;
  exp: r -> R (Rodrigues), log: R -> r with |r| in [0, pi].

Every function broadcasts over leading dimensions.  Small-angle branches use
Taylor series so that values stay accurate near the identity.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from rigcal.errors import InputError

# Below this angle (rad) the Rodrigues coefficients switch to their Taylor
# series: the truncation error (~theta^4 / 120) is far below 1e-16 there.
_SMALL_ANGLE = 1e-4


class Pose(NamedTuple):
    """A rigid transform a_from_b: x_a = R @ x_b + t.  R (..., 3, 3), t (..., 3)."""

    R: np.ndarray
    t: np.ndarray


def _array(value, argument: str, trailing: tuple[int, ...]) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.shape[array.ndim - len(trailing):] != trailing or array.ndim < len(trailing):
        raise InputError(f"must have shape (..., {', '.join(map(str, trailing))}), "
                         f"got {array.shape}", source=argument)
    return array


def _skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrix [v]x."""
    zero = np.zeros_like(v[..., 0])
    return np.stack([np.stack([zero, -v[..., 2], v[..., 1]], -1),
                     np.stack([v[..., 2], zero, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], zero], -1)], -2)


# ------------------------------------------------------------- rotations --

def matrix_from_rotvec(rotvec) -> np.ndarray:
    """exp map: rotation vectors (..., 3) -> rotation matrices (..., 3, 3) (Rodrigues)."""
    r = _array(rotvec, "rotvec", (3,))
    theta2 = np.sum(r * r, axis=-1)
    theta = np.sqrt(theta2)
    small = theta < _SMALL_ANGLE
    safe = np.where(small, 1.0, theta)
    # R = I + a [r]x + b [r]x^2 with a = sin(t)/t, b = (1 - cos(t))/t^2.
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    K = _skew(r)
    return np.eye(3) + a[..., None, None] * K + b[..., None, None] * (K @ K)


def quat_from_matrix(R) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4), w >= 0.

    Shepperd's method: pivots on the largest of w², x², y², z² so that the
    division is always by a number >= 1/2 (stable for every rotation, incl. pi).
    """
    R = _array(R, "R", (3, 3))
    trace = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    # 4 * (w², x², y², z²) up to the common term: choose the largest.
    diagonal = np.stack([trace, R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]], -1)
    pivot = np.argmax(diagonal, axis=-1)
    candidates = np.stack([
        np.stack([1 + trace, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                  R[..., 1, 0] - R[..., 0, 1]], -1),
        np.stack([R[..., 2, 1] - R[..., 1, 2], 1 + 2 * R[..., 0, 0] - trace,
                  R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0]], -1),
        np.stack([R[..., 0, 2] - R[..., 2, 0], R[..., 0, 1] + R[..., 1, 0],
                  1 + 2 * R[..., 1, 1] - trace, R[..., 1, 2] + R[..., 2, 1]], -1),
        np.stack([R[..., 1, 0] - R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0],
                  R[..., 1, 2] + R[..., 2, 1], 1 + 2 * R[..., 2, 2] - trace], -1),
    ], -2)  # (..., 4 candidates, 4)
    q = np.take_along_axis(candidates, pivot[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def matrix_from_quat(quat) -> np.ndarray:
    """Quaternions (..., 4) (w, x, y, z; normalized here) -> rotation matrices (..., 3, 3)."""
    q = _array(quat, "quat", (4,))
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(~(norm > 1e-12)):
        raise InputError("a quaternion has zero (or non-finite) norm", source="quat")
    w, x, y, z = np.moveaxis(q / norm, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def rotvec_from_quat(quat) -> np.ndarray:
    """Quaternions (..., 4) -> rotation vectors (..., 3) with angle in [0, pi]."""
    q = _array(quat, "quat", (4,))
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(q[..., :1] < 0, -q, q)
    w, v = q[..., 0], q[..., 1:]
    s = np.linalg.norm(v, axis=-1)
    small = s < _SMALL_ANGLE
    # angle / s with angle = 2 atan2(s, w); Taylor near s = 0: (2/w)(1 - s²/(3w²)).
    factor = np.where(small, 2.0 / w * (1.0 - s * s / (3.0 * w * w)),
                      2.0 * np.arctan2(s, w) / np.where(small, 1.0, s))
    return v * factor[..., None]


def quat_from_rotvec(rotvec) -> np.ndarray:
    """Rotation vectors (..., 3) -> unit quaternions (..., 4), w >= 0 for |r| <= pi."""
    r = _array(rotvec, "rotvec", (3,))
    theta = np.linalg.norm(r, axis=-1)
    small = theta < _SMALL_ANGLE
    half_sinc = np.where(small, 0.5 - theta * theta / 48.0,
                         np.sin(theta / 2) / np.where(small, 1.0, theta))
    return np.concatenate([np.cos(theta / 2)[..., None], r * half_sinc[..., None]], -1)


def rotvec_from_matrix(R) -> np.ndarray:
    """log map: rotation matrices (..., 3, 3) -> rotation vectors (..., 3), |r| <= pi."""
    return rotvec_from_quat(quat_from_matrix(R))


#: The exponential and logarithm maps of SO(3), by their Lie-group names.
rotation_exp = matrix_from_rotvec
rotation_log = rotvec_from_matrix


def quat_multiply(a, b) -> np.ndarray:
    """Hamilton product a ⊗ b of quaternions (..., 4): the rotation b, then a."""
    a = _array(a, "a", (4,))
    b = _array(b, "b", (4,))
    aw, av = a[..., :1], a[..., 1:]
    bw, bv = b[..., :1], b[..., 1:]
    w = aw * bw - np.sum(av * bv, axis=-1, keepdims=True)
    v = aw * bv + bw * av + np.cross(av, bv)
    return np.concatenate([w, v], -1)


def rotation_angle(R) -> np.ndarray:
    """Angle (...) in radians of rotation matrices (..., 3, 3)."""
    return np.linalg.norm(rotvec_from_matrix(R), axis=-1)


def is_rotation(R, *, tolerance: float = 1e-6) -> np.ndarray:
    """(...) bool: R (..., 3, 3) is orthonormal (|R^T R - I| <= tolerance) with det +1."""
    R = _array(R, "R", (3, 3))
    orthonormal = np.max(np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)), axis=(-2, -1))
    return (orthonormal <= tolerance) & (np.linalg.det(R) > 0)


def nearest_rotation(M) -> np.ndarray:
    """The rotation (..., 3, 3) nearest to M (..., 3, 3) in Frobenius norm (SVD, det +1)."""
    M = _array(M, "M", (3, 3))
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    return U @ Vt


# ----------------------------------------------------------------- poses --

def compose(R_ab, t_ab, R_bc, t_bc) -> Pose:
    """a_from_c = a_from_b ∘ b_from_c.  R (..., 3, 3), t (..., 3); broadcasts."""
    R_ab, R_bc = _array(R_ab, "R_ab", (3, 3)), _array(R_bc, "R_bc", (3, 3))
    t_ab, t_bc = _array(t_ab, "t_ab", (3,)), _array(t_bc, "t_bc", (3,))
    return Pose(R_ab @ R_bc, (R_ab @ t_bc[..., None])[..., 0] + t_ab)


def invert(R, t) -> Pose:
    """b_from_a from a_from_b: (R^T, -R^T t).  R (..., 3, 3), t (..., 3)."""
    R, t = _array(R, "R", (3, 3)), _array(t, "t", (3,))
    Rt = np.swapaxes(R, -1, -2)
    return Pose(Rt, -(Rt @ t[..., None])[..., 0])


def transform(R, t, points) -> np.ndarray:
    """Points in frame b (..., 3) -> frame a with a_from_b = (R, t); broadcasts."""
    R, t = _array(R, "R", (3, 3)), _array(t, "t", (3,))
    points = _array(points, "points", (3,))
    return np.einsum("...ij,...j->...i", R, points) + t


def matrix_from_pose(R, t) -> np.ndarray:
    """(R (..., 3, 3), t (..., 3)) -> homogeneous 4x4 matrices (..., 4, 4)."""
    R, t = _array(R, "R", (3, 3)), _array(t, "t", (3,))
    shape = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(shape + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def pose_from_matrix(T) -> Pose:
    """Homogeneous matrices (..., 4, 4) -> Pose(R (..., 3, 3), t (..., 3))."""
    T = _array(T, "T", (4, 4))
    return Pose(T[..., :3, :3].copy(), T[..., :3, 3].copy())
