"""Small projective-geometry kernels shared by the stratified pipeline (seed 000).

Everything works on homogeneous arrays and broadcasts over many points:
projective bases and the collineation between two bases (seed 000 eq. 3,
§2.4.2, §3.1.3), batched linear N-view intersection, reprojection distances,
and per-view similarity normalization for conditioning.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from rigcal.errors import InputError

#: The canonical projective basis of seed 000 eq. 3, E1..E5 as rows (5, 4).
CANONICAL_BASIS = np.array([[0, 0, 0, 1], [0, 0, 1, 0], [0, 1, 0, 0], [1, 0, 0, 0],
                            [1, 1, 1, 1]], dtype=float)
#: Below this |lambda_min| / |lambda_max| four of five points are (nearly) coplanar.
_GENERAL_POSITION_RATIO = 1e-6
#: Above this condition number the first four points are taken as coplanar.
_MAX_BASIS_CONDITION = 1e10


def homogeneous(points: np.ndarray) -> np.ndarray:
    """(..., d) -> (..., d + 1) with a trailing 1."""
    return np.concatenate([points, np.ones(points.shape[:-1] + (1,))], axis=-1)


def basis_matrix(points: np.ndarray) -> np.ndarray | None:
    """T (4, 4) with T B_k ~ points_k for the standard basis B = (e1, e2, e3, e4,
    e1+e2+e3+e4): points (5, 4) homogeneous.  None when four of them are coplanar.

    Columns are lambda_k points_k with points_5 = sum lambda_k points_k.
    """
    columns = points[:4].T
    if np.linalg.cond(columns / np.linalg.norm(columns, axis=0)) > _MAX_BASIS_CONDITION:
        return None
    try:
        lambdas = np.linalg.solve(columns, points[4])
    except np.linalg.LinAlgError:
        return None
    magnitude = np.abs(lambdas)
    if not np.all(np.isfinite(lambdas)) or magnitude.min() < _GENERAL_POSITION_RATIO * \
            magnitude.max():
        return None
    return columns * lambdas


def collineation(source: np.ndarray, target: np.ndarray) -> np.ndarray | None:
    """H (4, 4) with H source_k ~ target_k for two projective bases (5, 4) each
    (seed 000 §2.4.2 glues blocks with it, §3.1.3 builds H_a with it).
    None when either set is not in general position."""
    T_source, T_target = basis_matrix(source), basis_matrix(target)
    if T_source is None or T_target is None:
        return None
    H = T_target @ np.linalg.inv(T_source)
    return H / np.linalg.norm(H)


def basis_collineation(points: np.ndarray) -> np.ndarray | None:
    """H (4, 4) taking the canonical E1..E5 of eq. 3 to points (5, 4): points_k ~ H E_k."""
    return collineation(CANONICAL_BASIS, points)


#: Start vector of the inverse iteration (any vector not orthogonal to the solution).
_INVERSE_ITERATION_START = np.array([0.7, 0.5, 0.3, 0.4])
#: Relative shift keeping A^T A invertible for noise-free data.
_INVERSE_ITERATION_SHIFT = 1e-12


def intersect_rays(P: np.ndarray, x: np.ndarray, *, fast: bool = False) -> np.ndarray:
    """Linear N-view intersection (HZ §12.2, homogeneous DLT), batched.

    P (V, 3, 4) cameras, x (V, N, 2) image points, NaN = not observed
    -> (N, 4) unit homogeneous points: the smallest eigenvector of A^T A, each
    view's two rows scaled to unit norm.  fast=True finds it by two steps of
    inverse iteration (batched 4x4 solves, several times faster than eigh; the
    error is of order (lambda_min / lambda_2)^2, negligible for scoring).
    Rows of points seen < 2 times are junk: callers mask them.
    """
    observed = np.all(np.isfinite(x), axis=-1)                     # (V, N)
    x = np.where(observed[..., None], x, 0.0)
    rows_u = x[..., :1] * P[:, None, 2] - P[:, None, 0]            # (V, N, 4)
    rows_v = x[..., 1:] * P[:, None, 2] - P[:, None, 1]
    rows = np.concatenate([rows_u, rows_v], axis=0)                # (2V, N, 4)
    rows = rows / np.maximum(np.linalg.norm(rows, axis=-1, keepdims=True), 1e-300)
    rows = rows * np.concatenate([observed, observed], axis=0)[..., None]
    normal = np.einsum("kni,knj->nij", rows, rows)                 # (N, 4, 4)
    if not fast:
        return np.linalg.eigh(normal)[1][..., 0]
    shift = _INVERSE_ITERATION_SHIFT * np.trace(normal, axis1=1, axis2=2)
    shifted = normal + shift[:, None, None] * np.eye(4)
    vector = np.broadcast_to(_INVERSE_ITERATION_START, (len(normal), 4))[..., None]
    for _ in range(2):
        vector = np.linalg.solve(shifted, vector)
        vector = vector / np.linalg.norm(vector, axis=1, keepdims=True)
    return vector[..., 0]


def project(P: np.ndarray, points: np.ndarray) -> np.ndarray:
    """P (V, 3, 4), homogeneous points (N, 4) -> image points (V, N, 2)."""
    image = np.einsum("vij,nj->vni", P, points)
    with np.errstate(divide="ignore", invalid="ignore"):
        return image[..., :2] / image[..., 2:]


def distances(P: np.ndarray, points: np.ndarray, x: np.ndarray) -> np.ndarray:
    """|x - P X| (V, N), NaN where x is not observed (x (V, N, 2))."""
    return np.linalg.norm(project(P, points) - x, axis=-1)


class Normalization(NamedTuple):
    """Per-view similarities x_n = s (x - c) (Hartley 1997, for conditioning).

    matrices (V, 3, 3); scales (V,) so that a normalized distance / scale is pixels.
    """

    matrices: np.ndarray
    scales: np.ndarray

    def apply(self, x: np.ndarray) -> np.ndarray:
        """x (V, N, 2) pixels -> normalized (V, N, 2)."""
        return x * self.scales[:, None, None] + self.matrices[:, None, :2, 2]

    def to_pixels(self, P: np.ndarray) -> np.ndarray:
        """Normalized cameras (V, 3, 4) -> pixel cameras (V, 3, 4)."""
        return np.linalg.inv(self.matrices) @ P

    def to_normalized(self, P: np.ndarray) -> np.ndarray:
        """Pixel cameras (V, 3, 4) -> normalized cameras (V, 3, 4)."""
        return self.matrices @ P


def normalization(x: np.ndarray) -> Normalization:
    """Similarity per view taking its observed points (V, N, 2) to centroid 0 and
    mean distance sqrt(2) from it."""
    matrices, scales = [], []
    for view, points in enumerate(x):
        seen = points[np.all(np.isfinite(points), axis=-1)]
        if len(seen) < 2:
            raise InputError(f"view {view} observes {len(seen)} points; needs >= 2",
                             source="pixels")
        centre = seen.mean(axis=0)
        spread = np.mean(np.linalg.norm(seen - centre, axis=1))
        scale = np.sqrt(2.0) / max(spread, 1e-12)
        matrices.append(np.array([[scale, 0, -scale * centre[0]],
                                  [0, scale, -scale * centre[1]], [0, 0, 1.0]]))
        scales.append(scale)
    return Normalization(np.array(matrices), np.array(scales))


def unit_rows(array: np.ndarray) -> np.ndarray:
    """Each last-axis vector scaled to unit norm."""
    return array / np.linalg.norm(array, axis=-1, keepdims=True)


def null_vector(rows: np.ndarray) -> tuple[np.ndarray, float]:
    """Unit least-squares solution of rows (M, k) v = 0 by SVD, and the ratio of the
    two smallest singular values (small: well determined; ~1: undetermined)."""
    _, singular, Vt = np.linalg.svd(rows)
    if len(singular) < rows.shape[1]:
        return Vt[-1], 1.0
    return Vt[-1], float(singular[-1] / max(singular[-2], 1e-300))


#: Index pairs (a, b) of the 2x2 minors Y_a (H X)_b - Y_b (H X)_a of Y ~ H X.
_MINORS = [(a, b) for a in range(4) for b in range(a + 1, 4)]


def whitening(points: np.ndarray) -> np.ndarray:
    """W (4, 4) making the unit rows of points (K, 4) orthonormal columns (X W^T = U
    of the SVD X = U S V^T, W = S^-1 V^T): the 4-D analogue of Hartley's
    normalization, for conditioning a DLT in an arbitrary projective frame."""
    _, singular, Vt = np.linalg.svd(unit_rows(points), full_matrices=False)
    return np.diag(1.0 / np.maximum(singular, 1e-300 + 1e-12 * singular[0])) @ Vt


def collineation_dlt(source: np.ndarray, target: np.ndarray, *,
                     max_ratio: float = 0.5, whiten: bool = False) -> np.ndarray | None:
    """H (4, 4) with target_k ~ H source_k in least squares (linear, 6 minors per
    point), source and target (K, 4) homogeneous, K >= 5.  whiten: both sets are
    whitened first (`whitening`: the algebraic error of a DLT depends on the frame,
    and the projective frames of LMedS bases are badly scaled).  None when
    undetermined (null-vector ratio above max_ratio)."""
    if len(source) < 5:
        return None
    W_source, W_target = (whitening(source), whitening(target)) if whiten else \
        (np.eye(4), np.eye(4))
    X, Y = unit_rows(source @ W_source.T), unit_rows(target @ W_target.T)
    rows = []
    for a, b in _MINORS:
        row = np.zeros((len(X), 4, 4))
        row[:, b, :] = Y[:, a:a + 1] * X
        row[:, a, :] = -Y[:, b:b + 1] * X
        rows.append(row.reshape(len(X), 16))
    h, ratio = null_vector(np.vstack(rows))
    if ratio > max_ratio:
        return None
    H = np.linalg.solve(W_target, h.reshape(4, 4) @ W_source)
    return H / np.linalg.norm(H)
