"""The Euclidean stratum from a Manhattan triple and the cameras' square pixels,
for image sequences where no orthogonality table is written (seed 000 §3.3 needs
>= 5 orthogonal pairs, some of two non-axis directions, which an urban scene seen
by a detector rarely offers).

Stated assumptions: the three axis directions (the strongest parallel-line sets,
stratified.vanishing) are mutually orthogonal (Manhattan), and every camera has zero
skew and square pixels (a digital camera's; the focal length and principal point
stay free and may differ between views).

In the affine frame of seed 000 §3.1.3 (H_a: the axes are e1, e2, e3), orthogonal
axes leave only their scales: X_euclidean = A X_affine, A = diag(sqrt(w)) up to a
global scale, the absolute conic on the plane at infinity Omega = A^T A = diag(w).
The image of the absolute conic of view j is omega_j = N_j^T Omega N_j, N_j = M_j^-1
(M_j the left 3x3 of the affine camera, pixels normalized per view by a similarity,
which keeps skew and aspect); zero skew is omega_12 = 0 and square pixels omega_11 =
omega_22 (HZ §8.8, Table 8.1): two rows linear in w per view.  A further pair of
orthogonal directions d_a, d_b (affine coordinates) adds d_a^T diag(w) d_b = 0.  The
homogeneous system is solved by SVD (each row scaled to unit norm); w must be
positive.  The residual skew and aspect of every view, from the RQ decomposition of
its Euclidean camera, are returned so that a contradicted assumption is seen.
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


class SquarePixelsFit(NamedTuple):
    """Result of euclidean_from_square_pixels.

    H            (4, 4) projective -> Euclidean (up to scale): diag(sqrt(w), 1) H_affine
    w            (3,) the axis scales squared (Omega = diag(w)), w[0] = 1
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


def _camera_rows(cameras: np.ndarray) -> np.ndarray:
    """(2V, 3) zero-skew and square-pixel rows in w of normalized affine cameras (V, 3, 4)."""
    rows = []
    for camera in cameras:
        N = np.linalg.inv(camera[:, :3])
        scale = np.sum(N[:, 0]**2 + N[:, 1]**2)       # omega_11 + omega_22: its size
        rows.append(N[:, 0] * N[:, 1] / scale)
        rows.append((N[:, 0]**2 - N[:, 1]**2) / scale)
    return np.array(rows)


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

    P_affine       (V, 3, 4) affine pixel cameras P H_affine^-1 (axes e1, e2, e3)
    normalization  (V, 3, 3) per-view pixel similarities (geometry.normalization)
    H_affine       (4, 4) projective -> affine
    directions     (D, 3) every direction in the affine frame (axes: e1, e2, e3)
    pairs          (Q, 2) orthogonal pairs of directions beyond the axes' (may be empty)
    """
    pairs = np.asarray(pairs, int).reshape(-1, 2)
    cameras = normalization @ P_affine
    rows = [_camera_rows(cameras)]
    if len(pairs):
        unit = geo.unit_rows(directions)
        rows.append(unit[pairs[:, 0]] * unit[pairs[:, 1]])
    w, ratio = geo.null_vector(geo.unit_rows(np.vstack(rows)))
    w = w * np.sign(w[np.argmax(np.abs(w))])
    if not np.all(w > 0):
        raise InputError(f"the Manhattan and square-pixel assumptions contradict the "
                         f"affine reconstruction (axis scales squared {np.round(w / w[0], 4)}"
                         f", not all positive): the three strongest directions are not "
                         f"orthogonal, or the plane at infinity is wrong; give the "
                         f"orthogonal pairs (--orthogonal) or anchors", source="orthogonal")
    if ratio > _UNDETERMINED_RATIO:
        raise InputError(f"the square-pixel rows do not determine the axis scales (null-vector"
                         f" ratio {ratio:.2f}): views too alike; give orthogonal pairs of "
                         f"non-axis directions, or anchors", source="orthogonal")
    w = w / w[0]
    A = np.diag(np.sqrt(w))
    H = np.eye(4)
    H[:3, :3] = A
    H = H @ H_affine
    aspect, skew = intrinsics_shape(P_affine @ np.linalg.inv(H @ np.linalg.inv(H_affine)))
    worst = int(np.argmax(np.abs(aspect - 1)))
    if abs(aspect[worst] - 1) > MAX_ASPECT_ERROR:
        raise InputError(f"the Manhattan and square-pixel assumptions contradict the affine "
                         f"reconstruction: view {worst}'s camera comes out with fy/fx "
                         f"{aspect[worst]:.3f}: the axes are not orthogonal, or the plane at "
                         f"infinity is wrong; give the orthogonal pairs or anchors",
                         source="orthogonal")
    return SquarePixelsFit(H, w, _angles(A, directions, pairs),
                           _angles(np.eye(3), directions, pairs), aspect, skew, ratio)


def verified_pairs(fit: SquarePixelsFit, directions: np.ndarray, *,
                   tolerance_deg: float = 2.0) -> np.ndarray:
    """(Q, 2) pairs of directions (D, 3) (affine frame) within tolerance_deg of
    orthogonal in the fit's Euclidean frame, axis pairs (0, 1), (0, 2), (1, 2) first."""
    A = np.diag(np.sqrt(fit.w))
    count = len(directions)
    pairs = np.array([(a, b) for a in range(count) for b in range(a + 1, count)],
                     int).reshape(-1, 2)
    if len(pairs) == 0:
        return pairs
    angles = _angles(A, directions, pairs)
    keep = (np.abs(angles - 90.0) <= tolerance_deg) | np.all(pairs < 3, axis=1)
    return pairs[keep]
