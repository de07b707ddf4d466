"""The Euclidean stratum from the cameras' square pixels (and any orthogonal pairs),
for image sequences where no orthogonality table is written (seed 000 §3.3 needs
>= 5 orthogonal pairs, some of two non-axis directions, which a scene seen by a
detector rarely offers).

Stated assumption: every camera has zero skew and square pixels (a digital
camera's; focal length and principal point stay free and may differ between views).
No direction needs to be orthogonal to another: once the plane at infinity is known
(any three non-coplanar directions, §3.1.2), the absolute conic on it, Omega (3x3
symmetric, 5 unknowns up to scale, in the affine frame of §3.1.3), fixes the
Euclidean frame: X_euclidean = A X_affine, Omega = A^T A.  The image of the absolute
conic of view j is omega_j = N_j^T Omega N_j, N_j = M_j^-1 (M_j the left 3x3 of the
affine camera, pixels normalized per view by a similarity, which keeps skew and
aspect); zero skew is omega_12 = 0 and square pixels omega_11 = omega_22 (HZ §8.8,
Table 8.1; §19.5's affine-to-metric step with known skew and aspect): two rows
linear in Omega per view, so three views with different rotations suffice.  A pair
of orthogonal directions d_a, d_b adds d_a^T Omega d_b = 0 (seed 000 §3.3's
constraint, linear here).  The homogeneous system is solved by SVD (rows scaled to
unit norm); Omega must be positive definite, and the residual skew and aspect of
every view (RQ of its Euclidean camera) and the angles of the given pairs are
checked, so that a contradicted assumption or a wrong plane at infinity is refused.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from rigcal.errors import InputError
from rigcal.recon.stratified import geometry as geo

#: Null-vector ratio above which the axis scales are taken as undetermined.
_UNDETERMINED_RATIO = 0.2
#: A view whose Euclidean camera departs from square pixels by more than this
#: (|fy/fx - 1|) contradicts the assumption: the affine stratum is wrong.  (Digital
#: cameras are within a fraction of a percent, fountain-P11's 0.17 %; the synthetic
#: urban scenes draw fy/fx within 2 %.  On fountain-P11 a wrong triple of directions
#: came out at 4.9 % with camera centres 0.16 m RMS off, 16x the known-K result.)
MAX_ASPECT_ERROR = 0.03
#: A pair given as orthogonal that ends further off 90 degrees (in the frame the
#: square pixels fix) contradicts the pairs or the plane at infinity.
MAX_PAIR_ERROR_DEG = 2.0


class SquarePixelsFit(NamedTuple):
    """Result of euclidean_from_square_pixels.

    H            (4, 4) projective -> Euclidean (up to scale): diag(A, 1) H_affine
    w            (3,) eigenvalues of Omega = A^T A (the largest 1)
    angles_deg   (Q,) angle of each given orthogonal pair after the fit
    initial_deg  (Q,) the same in the affine frame (w = 1)
    aspect       (V,) fy / fx of every view's Euclidean camera (1 ideally)
    skew_deg     (V,) its pixel skew angle (0 ideally)
    condition    ratio of the two smallest singular values (small: well determined)
    """

    H: np.ndarray
    w: np.ndarray
    angles_deg: np.ndarray
    initial_deg: np.ndarray
    aspect: np.ndarray
    skew_deg: np.ndarray
    condition: float


#: Upper-triangle index pairs (p, q) of a symmetric 3x3 Omega: its 6 unknowns.
_UPPER = [(p, q) for p in range(3) for q in range(p, 3)]


def _bilinear_rows(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """(K, 6) rows r with r . omega_upper = left_k^T Omega right_k, left/right (K, 3)."""
    rows = []
    for p, q in _UPPER:
        term = left[:, p] * right[:, q]
        rows.append(term if p == q else term + left[:, q] * right[:, p])
    return np.stack(rows, axis=1)


def _camera_rows(cameras: np.ndarray) -> np.ndarray:
    """(2V, 6) zero-skew and square-pixel rows in Omega of normalized affine cameras
    (V, 3, 4): omega_12 = 0 and omega_11 - omega_22 = 0, omega = N^T Omega N."""
    N = np.linalg.inv(cameras[:, :, :3])
    first, second = N[:, :, 0], N[:, :, 1]
    skew = _bilinear_rows(first, second)
    square = _bilinear_rows(first, first) - _bilinear_rows(second, second)
    rows = np.empty((2 * len(cameras), 6))
    rows[0::2], rows[1::2] = skew, square
    return rows


def _angles(A: np.ndarray, directions: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    unit = geo.unit_rows(directions @ A.T)
    cosine = np.abs(np.sum(unit[pairs[:, 0]] * unit[pairs[:, 1]], axis=1))
    return np.degrees(np.arccos(np.clip(cosine, 0.0, 1.0)))


def intrinsics_shape(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(V,) fy/fx and (V,) skew angle (deg) of cameras P (V, 3, 4) by RQ (K R = M)."""
    aspect, skew = [], []
    for camera in P:
        # RQ of M via QR of its row-reversed transpose.
        flip = np.eye(3)[::-1]
        q, r = np.linalg.qr((flip @ camera[:, :3]).T)
        K = flip @ r.T @ flip
        K = K @ np.diag(np.sign(np.diag(K)))
        aspect.append(K[1, 1] / K[0, 0])
        skew.append(math.degrees(math.atan2(K[0, 1], K[1, 1])))
    return np.array(aspect), np.array(skew)


def euclidean_from_square_pixels(P_affine: np.ndarray, normalization: np.ndarray,
                                 H_affine: np.ndarray, directions: np.ndarray,
                                 pairs: np.ndarray) -> SquarePixelsFit:
    """Module doc.

    P_affine       (V, 3, 4) affine pixel cameras P H_affine^-1
    normalization  (V, 3, 3) per-view pixel similarities (geometry.normalization)
    H_affine       (4, 4) projective -> affine
    directions     (D, 3) every direction in the affine frame
    pairs          (Q, 2) orthogonal pairs of directions (may be empty: the cameras'
                   2V rows fix Omega's 5 unknowns from 3 views with different rotations)
    Refused (InputError) when Omega is undetermined or not positive definite, a camera's
    fy/fx is off by more than MAX_ASPECT_ERROR, or a given pair ends more than
    MAX_PAIR_ERROR_DEG off orthogonal.
    """
    pairs = np.asarray(pairs, int).reshape(-1, 2)
    rows = [geo.unit_rows(_camera_rows(normalization @ P_affine))]
    unit = geo.unit_rows(np.asarray(directions, float))
    if len(pairs):
        rows.append(geo.unit_rows(_bilinear_rows(unit[pairs[:, 0]], unit[pairs[:, 1]])))
    upper, ratio = geo.null_vector(np.vstack(rows))
    Omega = np.zeros((3, 3))
    for value, (p, q) in zip(upper, _UPPER):
        Omega[p, q] = Omega[q, p] = value
    Omega *= np.sign(np.trace(Omega))
    eigenvalues = np.linalg.eigvalsh(Omega)
    if ratio > _UNDETERMINED_RATIO:
        raise InputError(f"zero skew, square pixels and the orthogonal pairs do not fix one "
                         f"Euclidean frame (null-vector ratio {ratio:.2f}): too few constraints "
                         f"(views with alike rotations), or constraints that contradict each "
                         f"other (a pair that is not orthogonal); give anchors",
                         source="orthogonal")
    if not eigenvalues[0] > 0:
        raise InputError(f"zero skew and square pixels contradict the affine reconstruction "
                         f"(the absolute conic comes out indefinite, eigenvalues "
                         f"{np.round(eigenvalues / eigenvalues[-1], 4)}): the plane at infinity "
                         f"is wrong (a direction off it); correct the directions, or give "
                         f"anchors", source="orthogonal")
    A = np.linalg.cholesky(Omega / eigenvalues[-1]).T           # Omega ~ A^T A
    H = np.eye(4)
    H[:3, :3] = A
    aspect, skew = intrinsics_shape(P_affine @ np.linalg.inv(H))
    worst = int(np.argmax(np.abs(aspect - 1)))
    if abs(aspect[worst] - 1) > MAX_ASPECT_ERROR:
        raise InputError(f"zero skew and square pixels contradict the affine reconstruction: "
                         f"view {worst}'s camera comes out with fy/fx {aspect[worst]:.3f}: "
                         f"the plane at infinity is wrong; correct the directions, or give "
                         f"anchors", source="orthogonal")
    angles = _angles(A, unit, pairs)
    if len(pairs) and np.max(np.abs(angles - 90)) > MAX_PAIR_ERROR_DEG:
        k = int(np.argmax(np.abs(angles - 90)))
        raise InputError(f"directions {pairs[k, 0]} and {pairs[k, 1]}, given as orthogonal, "
                         f"make {angles[k]:.1f} deg in the square-pixel frame: not orthogonal"
                         f" (or the plane at infinity is wrong)", source="orthogonal")
    return SquarePixelsFit(H @ H_affine, np.linalg.eigvalsh(A.T @ A), angles,
                           _angles(np.eye(3), unit, pairs), aspect, skew, ratio)


def verified_pairs(directions: np.ndarray, *, tolerance_deg: float = 2.0) -> np.ndarray:
    """(Q, 2) pairs of Euclidean directions (D, 3) within tolerance_deg of orthogonal."""
    count = len(directions)
    pairs = np.array([(a, b) for a in range(count) for b in range(a + 1, count)],
                     int).reshape(-1, 2)
    if len(pairs) == 0:
        return pairs
    angles = _angles(np.eye(3), geo.unit_rows(directions), pairs)
    return pairs[np.abs(angles - 90.0) <= tolerance_deg]
