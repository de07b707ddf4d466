"""From a collineation to L and a displacement (seed 001 §3-4).

- `eigen_structure`: Proposition 1 (eigenvalues alpha, alpha, alpha e^{+-i theta},
  alpha = det^(1/4)), which also gives the rotation angle theta;
- `decompose_displacement_lower`: H ~ D L (D a displacement, L lower triangular)
  by either method of §3 (QL, eq. 2-4; constraints, eq. 5-8), `ql` itself;
- `decompose_collineation`: Theorem 3 (eq. 11-17) with Lemma 2, H12 = L^-1 D12 L
  for a given value of the free parameter (the choice of the absolute conic);
  `theorem3` its part independent of that parameter, to scan it cheaply;
- `absolute_conic_lower`: L from the absolute conic shared by several rotations.
"""
from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import numpy as np

from rigcal.calib import _validation as check
from rigcal.calib import poses
from rigcal.errors import InputError
from rigcal.recon.weak.devernay.checks import DegenerateMotionError


class EigenStructure(NamedTuple):
    """Proposition 1 for a collineation H12 between two reconstructions.

    normalized   (4, 4) H12 / det(H12)^(1/4), sign making its real eigenvalues ~ +1
    eigenvalues  (4,) complex eigenvalues of `normalized`, the two nearest 1 first
    angle_rad    theta, the rotation angle of D12 (from e^{+-i theta})
    deviation    largest distance of an eigenvalue from the expected
                 {1, 1, e^{i theta}, e^{-i theta}} (0 for a conjugate of a displacement)
    """

    normalized: np.ndarray
    eigenvalues: np.ndarray
    angle_rad: float
    deviation: float


def eigen_structure(H12) -> EigenStructure:
    """Proposition 1 (seed 001 §4): eigenvalues of H12 / det^(1/4).  H12 (4, 4)."""
    H = check.shaped(H12, "H12", (4, 4))
    det = np.linalg.det(H)
    if not det > 0:
        raise InputError(f"det H12 = {det:.3g} <= 0: not conjugate to a displacement "
                         "(Proposition 1 needs det > 0)", source="H12")
    H = H / det**0.25
    if np.trace(H) < 0:          # H and -H are the same collineation
        H = -H
    values = np.linalg.eigvals(H)
    order = np.argsort(np.abs(values - 1.0))
    values = values[order]
    pair = values[2:]
    angle = float(np.mean(np.abs(np.angle(pair))))
    expected = np.array([1, 1, np.exp(1j * angle), np.exp(-1j * angle)])
    candidates = [np.abs(values - expected), np.abs(values - expected[[0, 1, 3, 2]])]
    deviation = float(min(np.max(c) for c in candidates))
    return EigenStructure(H, values, angle, deviation)


def ql(A) -> tuple[np.ndarray, np.ndarray]:
    """QL decomposition A = Q L (Q orthogonal, L lower triangular, diag(L) > 0).

    A (n, n) invertible.  From the QR of the row- and column-reversed matrix.
    """
    A = np.asarray(A, dtype=float)
    J = np.eye(len(A))[::-1]
    Q, R = np.linalg.qr(J @ A @ J)
    Q, L = J @ Q @ J, J @ R @ J
    signs = np.sign(np.diag(L))
    signs[signs == 0] = 1.0
    return Q * signs, signs[:, None] * L


class DisplacementLower(NamedTuple):
    """H = scale * [R t; 0 1] L, L lower triangular, L[3,3] = 1, L[1,1], L[2,2] > 0.

    R (3, 3) rotation, t (3,), L (4, 4), scale float (= h44)
    """

    R: np.ndarray
    t: np.ndarray
    L: np.ndarray
    scale: float


def _by_ql(H: np.ndarray) -> DisplacementLower:
    """§3.1, eq. 2-4: t from the last column, A = top-left - t l^T, then QL of A."""
    h44 = H[3, 3]
    Hn = H / h44
    t, l = Hn[:3, 3], Hn[3, :3]
    Q, L3 = ql(Hn[:3, :3] - np.outer(t, l))
    if np.linalg.det(Q) < 0:         # a plane symmetry: move the sign to L's first element
        Q[:, 0] *= -1
        L3[0, :] *= -1
    L = np.eye(4)
    L[:3, :3], L[3, :3] = L3, l
    return DisplacementLower(Q, t, L, float(h44))


def _by_constraints(H: np.ndarray) -> DisplacementLower:
    """§3.2, eq. 5-8: the displacement D such that D^-1 H keeps the origin, the z
    axis, and puts the y axis into the yz plane with d > 0 (eq. 8; the sign of b is
    also fixed positive, and f = h42 is left as H gives it: a displacement does not
    change H's last row)."""
    h44 = H[3, 3]
    Hn = H / h44
    origin = Hn[:3, 3]                                   # image of the origin (eq. 5)
    z_dir = Hn[:3, 2] - origin * Hn[3, 2]                # eq. 6
    y_dir = Hn[:3, 1] - origin * Hn[3, 1]                # eq. 7
    r3 = z_dir / np.linalg.norm(z_dir)
    r2 = y_dir - (y_dir @ r3) * r3
    r2 /= np.linalg.norm(r2)
    R_inverse = np.array([np.cross(r2, r3), r2, r3])     # rows: D^-1's rotation
    D_inverse = poses.matrix_from_pose(R_inverse, -R_inverse @ origin)
    L = D_inverse @ Hn
    L[np.triu_indices(4, 1)] = 0.0                       # exact zeros of eq. 8
    return DisplacementLower(R_inverse.T, origin, L, float(h44))


#: The two representatives of SL(4)/E(3) of seed 001 §3.
DECOMPOSITIONS = {"ql": _by_ql, "constraints": _by_constraints}


def decompose_displacement_lower(H, *, method: str = "ql") -> DisplacementLower:
    """A collineation H (4, 4), h44 != 0, as scale * D L (seed 001 §3).

    method "ql" (§3.1) or "constraints" (§3.2); both give the same unique result.
    Returns DisplacementLower.
    """
    H = check.shaped(H, "H", (4, 4))
    if method not in DECOMPOSITIONS:
        raise InputError(f"unknown method {method!r}; known: {', '.join(DECOMPOSITIONS)}",
                         source="method")
    if abs(H[3, 3]) < 1e-12 * np.linalg.norm(H) or abs(np.linalg.det(H)) < 1e-300:
        raise InputError("needs h44 != 0 and det H != 0 (the projective origin must be a "
                         "finite point)", source="H")
    return DECOMPOSITIONS[method](H)


class CollineationDecomposition(NamedTuple):
    """Theorem 3: H12 / det^(1/4) = L^-1 [R t; 0 1] L (seed 001 eq. 17).

    L                  (4, 4) lower triangular, L[0,0] = 1, L[3,3] = 1
    R, t               (3, 3), (3,) the displacement D12 in L's Euclidean frame
    plane_at_infinity  (4,) (l, 1): the eigenvector of H12^T for eigenvalue 1 (eq. 11)
    """

    L: np.ndarray
    R: np.ndarray
    t: np.ndarray
    plane_at_infinity: np.ndarray


def plane_at_infinity(normalized: Sequence[np.ndarray]) -> np.ndarray:
    """(l, 1) (4,): the plane fixed by every normalized H_k^T, least squares (eq. 11).

    normalized: sequence of (4, 4) collineations with eigenvalue 1 (EigenStructure).
    """
    stacked = np.vstack([H.T - np.eye(4) for H in normalized])
    plane = np.linalg.svd(stacked)[2][-1]
    if abs(plane[3]) < 1e-9 * np.linalg.norm(plane):
        raise InputError("the plane at infinity passes through the projective origin: "
                         "choose another projective basis", source="H12")
    return plane / plane[3]


def decompose_collineation(H12, *, ratio: float = 1.0, plane=None) -> CollineationDecomposition:
    """Theorem 3 with Lemma 2 (seed 001 eq. 11-17) for one collineation H12 (4, 4).

    ratio   the free parameter of the solution manifold (the absolute conic): the
            relative scale of the rotation plane's basis against the axis in Lemma 2
            (any positive value gives an exact decomposition)
    plane   optional (4,) plane at infinity (l, 1) to use instead of H12's own
    Returns CollineationDecomposition.
    """
    return theorem3(H12, plane=plane).at_ratio(ratio)


class Theorem3(NamedTuple):
    """The part of Theorem 3 that does not depend on the free parameter (eq. 11-13):
    with M = [I 0; pi^T 1], M H12 M^-1 = [A b; 0 1] and A's real eigenvector `axis`
    (3,), its complex one `plane_vector` (3,) for the eigenvalue c + i s (|c + i s| = 1),
    and pi (4,) the plane at infinity (l, 1)."""

    pi: np.ndarray
    b: np.ndarray
    axis: np.ndarray
    plane_vector: np.ndarray
    c: float
    s: float

    def at_ratio(self, ratio: float) -> CollineationDecomposition:
        """Lemma 2 and eq. 14-17 at the free parameter `ratio` (> 0)."""
        Q_prime, L = self._lemma2(ratio)
        D = np.array([[1.0, 0, 0], [0, self.c, self.s], [0, -self.s, self.c]])
        R = Q_prime.T @ D @ Q_prime                           # eq. 14
        t = L[:3, :3] @ self.b                                # eq. 15
        return CollineationDecomposition(L, poses.nearest_rotation(R), t, self.pi)

    def lower(self, ratio: float) -> np.ndarray:
        """L (4, 4) of at_ratio(ratio), without the displacement."""
        return self._lemma2(ratio)[1]

    def _lemma2(self, ratio: float) -> tuple[np.ndarray, np.ndarray]:
        """(Q' (3, 3), L (4, 4)): A = P D P^-1 with D quasi-diagonal, P^-1 = Q' L3 (QL)."""
        P = np.column_stack([self.axis / np.linalg.norm(self.axis),
                             ratio * self.plane_vector.real, ratio * self.plane_vector.imag])
        Q_prime, L3 = ql(np.linalg.inv(P))
        if not abs(L3[0, 0]) > 1e-12 * np.abs(L3).max():
            raise np.linalg.LinAlgError("Lemma 2's basis is singular at this ratio")
        L = np.eye(4)
        L[:3, :3], L[3, :3] = L3 / L3[0, 0], self.pi[:3]    # L3[0,0]: the scale of space
        return Q_prime, L


def theorem3(H12, *, plane=None) -> Theorem3:
    """Theorem3 of a collineation H12 (4, 4) with its own plane at infinity or `plane`
    (4,); DegenerateMotionError for a displacement without a rotation."""
    structure = eigen_structure(H12)
    if structure.angle_rad < 1e-6:
        raise DegenerateMotionError("the displacement is a pure translation: its rotation "
                                    "angle is 0; add a rotation", source="H12")
    H = structure.normalized
    pi = plane_at_infinity([H]) if plane is None else np.asarray(plane, float) / plane[3]
    M = np.eye(4)
    M[3, :3] = pi[:3]
    G = M @ H @ np.linalg.inv(M)                          # eq. 11: [A b; 0 1]
    G /= G[3, 3]
    A, b = G[:3, :3], G[:3, 3]
    values, vectors = np.linalg.eig(A)
    complex_index = int(np.argmax(values.imag))
    distance = np.abs(values.imag) + np.abs(values - 1.0)
    axis_index = int(np.argmin(np.where(np.arange(3) == complex_index, np.inf, distance)))
    if not values[complex_index].imag > 1e-9:
        raise DegenerateMotionError("the affine part of the displacement has no complex "
                                    "eigenvalues: no rotation (or a wrong plane at infinity)",
                                    source="H12")
    plane_vector = vectors[:, complex_index] / np.linalg.norm(vectors[:, complex_index])
    c, s = values[complex_index].real, values[complex_index].imag
    norm = math.hypot(c, s)
    return Theorem3(pi, b, np.real(vectors[:, axis_index]), plane_vector, c / norm, s / norm)


def absolute_conic_lower(normalized: Sequence[np.ndarray], plane) -> np.ndarray | None:
    """L (4, 4) from the absolute conic shared by several displacements, linearly.

    normalized  (4, 4) collineations H_k (Proposition 1 scale), >= 2 rotating about
                non-parallel axes
    plane       (4,) plane at infinity (l, 1)
    With M = [I 0; l^T 1], M H_k M^-1 = [A_k b_k; 0 1] and A_k = C^-1 R_k C, so
    A_k W A_k^T = W for W = C^-1 C^-T (the dual of the absolute conic's image in
    the projective frame; seed 001 §4: Theorem 3's free parameter is this conic).
    One rotation leaves a pencil of W; two non-parallel ones fix it (up to scale).
    C is then the lower-triangular factor with W^-1 = C^T C (L's top-left block,
    the form of eq. 9).  Returns None when W is not positive definite (noise, or a
    wrong plane) or is not fixed (parallel axes).
    """
    plane = np.asarray(plane, float) / plane[3]
    M = np.eye(4)
    M[3, :3] = plane[:3]
    upper = [(a, b) for a in range(3) for b in range(a, 3)]
    basis = []
    for a, b in upper:
        E = np.zeros((3, 3))
        E[a, b] = E[b, a] = 1.0
        basis.append(E)
    rows = []
    for H in normalized:
        G = M @ H @ np.linalg.inv(M)
        A = G[:3, :3] / G[3, 3]
        A = A / np.cbrt(np.linalg.det(A))
        # Each symmetric basis element's image under W -> A W A^T - W, upper part.
        rows.append(np.stack([(A @ E @ A.T - E)[tuple(zip(*upper))] for E in basis], axis=1))
    _, s, Vt = np.linalg.svd(np.vstack(rows))
    if s[-2] < 1e-6 * s[0]:
        return None
    W = sum(w * E for w, E in zip(Vt[-1], basis))
    W = W * np.sign(np.trace(W))
    if np.linalg.eigvalsh(W).min() <= 0:
        return None
    # W^-1 = C^T C with C lower triangular: the Cholesky of the reversed matrix.
    J = np.eye(3)[::-1]
    C = (J @ np.linalg.cholesky(J @ np.linalg.inv(W) @ J) @ J).T
    L = np.eye(4)
    L[:3, :3], L[3, :3] = C / C[0, 0], plane[:3]
    return L
