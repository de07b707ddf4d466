"""Projection matrices from 5 points in correspondence and the epipoles (seed 000 §2.4, eq. 3).

Seed 000 writes m_i = P_j E_i (i = 1..5, eq. 3) in the canonical projective basis
E1..E5 = e4, e3, e2, e1, (1, 1, 1, 1) of the five points, and completes those 20
equations of a pair of views by two equations from the known epipoles.  Solved
as in Faugeras 1992 (seed 000 ref. [8]):

* Image basis.  In view j, the collineation T_j of the plane with T_j e1 ~ m_4,
  T_j e2 ~ m_3, T_j e3 ~ m_2, T_j (1, 1, 1) ~ m_1 (the images of E4, E3, E2, E1)
  gives the fifth point u_j = T_j^-1 m_5.
* One-parameter family.  Eq. 3 then says Q_j = T_j^-1 P_j has Q e_k ~ e_k
  (k = 1..3), Q e4 ~ (1, 1, 1) and Q (1, 1, 1, 1) ~ u_j:
      Q_j(x) = [diag(u_j - x) | x (1, 1, 1)^T],
  10 equations for 11 unknowns leave one parameter x_j per view.  Its optical
  centre is C(x) ~ (1/(x - u_1), 1/(x - u_2), 1/(x - u_3), 1/x).
* The epipole fixes x.  Camera b's centre is seen in view a at the epipole
  e_ab; with eps = T_a^-1 e_ab, Q_a(x_a) C(x_b) ~ eps reads
      u_a - (x_a / x_b) u_b - lambda (x_b eps - eps o u_b) = 0   (o: elementwise),
  so u_a, u_b and x_b eps - eps o u_b are dependent, one equation in x_b alone:
      x_b = det[u_a, u_b, eps o u_b] / det[u_a, u_b, eps].
  Each camera's parameter comes from the epipole of its centre in its pair's
  other view: these are the two epipole equations of a pair.

`block_cameras` applies it to consecutive pairs: view 0 from the epipole in view
1, view j >= 1 from the epipole in view j - 1 (so view j keeps the camera of
pair (j - 1, j), "only one of the possible projection matrices is kept").
Without noise every camera satisfies eq. 3 and every epipole exactly.
"""
from __future__ import annotations

import numpy as np

#: Below this |det| (unit columns) three of the four image basis points are collinear,
#: or the epipole equation is degenerate (the epipole on the line of the two fifth points).
_MIN_DETERMINANT = 1e-9
#: A parameter this close (relative) to 0 or to a u_k gives a rank-deficient camera.
_MIN_RANK_MARGIN = 1e-9


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def image_basis(m: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """T (3, 3) and u (3,): T e1 ~ m[3], T e2 ~ m[2], T e3 ~ m[1], T (1, 1, 1) ~ m[0]
    and u = T^-1 m[4], for the five homogeneous image points m (5, 3) of E1..E5.
    None when three of the first four points are collinear."""
    columns = _unit(m[[3, 2, 1]]).T
    if abs(np.linalg.det(columns)) < _MIN_DETERMINANT:
        return None
    weights = np.linalg.solve(columns, _unit(m[0]))
    if np.min(np.abs(weights)) < _MIN_DETERMINANT:
        return None
    T = columns * weights
    return T, np.linalg.solve(T, _unit(m[4]))


def family_camera(T: np.ndarray, u: np.ndarray, x: float) -> np.ndarray:
    """P (3, 4) = T Q(x), Q(x) = [diag(u - x) | x 1]: the eq. 3 camera of parameter x."""
    return T @ np.hstack([np.diag(u - x), np.full((3, 1), x)])


def centre_parameter(u_a: np.ndarray, u_b: np.ndarray, epsilon_a: np.ndarray) -> float | None:
    """x_b (the parameter of view b) from epsilon_a (3,), the epipole of b's centre in
    view a, in view a's image basis; u_a, u_b (3,) the fifth points (module doc).
    None when degenerate."""
    scale = np.linalg.norm(u_a) * np.linalg.norm(u_b) * np.linalg.norm(epsilon_a)
    denominator = np.linalg.det(np.column_stack([u_a, u_b, epsilon_a]))
    if abs(denominator) < _MIN_DETERMINANT * scale:
        return None
    x = np.linalg.det(np.column_stack([u_a, u_b, epsilon_a * u_b])) / denominator
    margin = _MIN_RANK_MARGIN * np.linalg.norm(u_b)
    if abs(x) < margin or np.min(np.abs(u_b - x)) < margin:
        return None
    return float(x)


def epipoles(F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For x_b^T F x_a = 0 (F (3, 3)): (e_ab in image a, e_ba in image b), unit:
    F e_ab = 0 (the image of b's centre in a), F^T e_ba = 0."""
    U, _, Vt = np.linalg.svd(F)
    return Vt[-1], U[:, -1]


def block_cameras(F: np.ndarray, xn: np.ndarray, basis: np.ndarray) -> np.ndarray | None:
    """Eq. 3 for a block of consecutive views.

    F (B-1, 3, 3) with xn[k+1]^T F[k] xn[k] = 0; xn (B, N, 2) image points; basis (5,)
    tracks of E1..E5.  -> P (B, 3, 4), unit Frobenius norm, in the basis E1..E5
    (P_j E_i ~ m_ij); None when the basis or an epipole equation is degenerate.
    """
    m = np.concatenate([xn[:, basis], np.ones((len(xn), 5, 1))], axis=-1)     # (B, 5, 3)
    bases = [image_basis(points) for points in m]
    if any(b is None for b in bases):
        return None
    T, u = zip(*bases)
    parameters = []
    for j in range(len(xn)):
        # The epipole of view j's centre in its neighbour a (view 1 for view 0).
        a = 1 if j == 0 else j - 1
        e_in_previous, e_in_next = epipoles(F[min(a, j)])
        epipole = e_in_next if j == 0 else e_in_previous
        x = centre_parameter(u[a], u[j], np.linalg.solve(T[a], epipole))
        if x is None:
            return None
        parameters.append(x)
    P = np.array([family_camera(T[j], u[j], x) for j, x in enumerate(parameters)])
    return P / np.linalg.norm(P, axis=(1, 2), keepdims=True)
