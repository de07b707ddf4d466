"""The plane at infinity and the absolute conic refined together from zero skew and
square pixels (self-calibration), started from the stratified upgrade.

Seed 000 fixes the affine stratum by the plane at infinity of three directions'
points at infinity (§3.1.2) and then the Euclidean one by the absolute conic on it
(§3.2-3.3; manhattan.py does that step from square pixels, linearly, on the plane
given).  The plane is then as good as three vanishing points: on fountain-P11 its
error set the camera centres to 5x the known-K result, while the same later steps on
the known-K frame's plane met 2x.  Both strata are instead refined together here
under the stated assumption of manhattan.py (every camera has zero skew and square
pixels; focal length and principal point free per view) -- §3's introduction names
this other source of Euclidean information, "on the viewing system" (self-calibration,
its refs. [12, 28, 33]) -- the Euclidean frame being
the one where every camera's DIAC K_j K_j^T ~ M_j M_j^T (HZ §19.3;
Pollefeys et al. 1999's varying-intrinsics self-calibration, here with known skew
and aspect) has K_j[0, 1] = 0 and K_j[1, 1] = K_j[0, 0].

Parameterization: in the start frame (the linear upgrade, moved to the scene's
centroid and scaled to unit RMS radius, so that every unknown is O(1)), the new
frame is X_start = [[A, 0], [q^T, 1]] X_new: A upper triangular with A_00 = 1 (the
absolute conic's change, up to the global scale; a rotation of the frame is a gauge)
and q (3) the plane at infinity's change (the new plane at infinity is
(-A^-T q, 1) in the start frame; a translation is a gauge).  8 unknowns, 2 residuals
per view (the skew angle s / fy and fy / fx - 1 of K_j read off the DIAC), so >= 4
views; recon.least_squares.square_pixels (Ceres) from x = (0, 0, 1, 0, 1, 0, 0, 0).

Honesty: near a critical motion (Sturm 1997; Kahl, Triggs and Åström 2000: e.g.
views all alike rotated, or rotating about parallel axes with principal points
free) the residuals do not fix the 8 unknowns.  That is measured by the Jacobian at
the solution: its condition number and the first-order standard deviations of the
unknowns from the residuals' own scatter (sigma^2 (J^T J)^-1), both in the
normalized frame where an unknown's value is the relative distortion it causes.
Undetermined, or contradicted by the directions (a direction of the triple ending
off the refined plane at infinity), the refinement is not used: the caller keeps
the linear frame and says why.

    fit = self_calibrate(P, normalization, H_start, points)
    fit.H, fit.aspect, fit.skew_deg, fit.condition, fit.std
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from rigcal.errors import InputError
from rigcal.recon import least_squares
from rigcal.recon.stratified import manhattan, upgrade

#: The start: A = I, q = 0 (the linear upgrade's frame).
_START = np.array([0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0])
#: Views needed: 2 residuals each for 8 unknowns.
MIN_VIEWS = 4
#: Largest condition number of the Jacobian (unknowns O(1) in the normalized frame)
#: accepted: beyond it a direction of the unknowns moves the residuals 1e4 times less
#: than the best-fixed one, and the residuals' scatter (~1e-4 on fountain-P11) leaves
#: it at O(1), i.e. undetermined.
MAX_CONDITION = 1e4
#: Largest first-order standard deviation of an unknown accepted: one unknown of
#: 0.01 distorts the scene by ~1 % of its radius (the fountain's known-K result is
#: ~0.1 % of its extent), so beyond this the data do not fix the frame.
MAX_STD = 0.01
#: Largest distance of a direction of the triple from the refined plane at
#: infinity (|W| / |XYZ| of its point at infinity, found without the plane, in the
#: refined frame of unit RMS radius: the inverse distance, in radii, of the finite
#: point it stands for): fountain-P11's triple is 0.005-0.020 off the known-K plane
#: (and off the self-calibrated one), its other directions 0.055-1.4.
MAX_DIRECTION_OFFSET = 0.05


class SelfCalibrationFit(NamedTuple):
    """Result of self_calibrate (module doc).

    H              (4, 4) projective -> Euclidean (up to a similarity)
    plane          (4,) the refined plane at infinity, projective frame (unit norm)
    aspect         (V,) fy / fx of every refined camera (1 ideally)
    skew_deg       (V,) its skew angle (0 ideally)
    start_aspect   (V,) and start_skew_deg (V,): the same in the start frame
    direction_offset (D,) each given direction's distance from the refined plane at
                   infinity (scene radii)
    condition      condition number of the Jacobian at the solution
    std            (8,) first-order standard deviations of the unknowns
    residual_rms   RMS of the 2 V residuals (skew rad, aspect - 1) at the solution
    iterations     Levenberg-Marquardt iterations
    angles_deg     (Q,) the given orthogonal pairs' angles in the refined frame
    """

    H: np.ndarray
    plane: np.ndarray
    aspect: np.ndarray
    skew_deg: np.ndarray
    start_aspect: np.ndarray
    start_skew_deg: np.ndarray
    direction_offset: np.ndarray
    condition: float
    std: np.ndarray
    residual_rms: float
    iterations: int
    angles_deg: np.ndarray


def unit_scene(H_start: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The similarity S (4, 4) taking the finite points (N, 4) (projective, NaN rows
    skipped) of the frame H_start (4, 4) to centroid 0 and RMS radius 1."""
    xyz = upgrade.to_inhomogeneous((H_start @ points[np.all(np.isfinite(points), 1)].T).T)
    xyz = xyz[np.all(np.isfinite(xyz), axis=1)]
    if len(xyz) < 4:
        raise InputError(f"needs >= 4 reconstructed points, got {len(xyz)}", source="points")
    centre = xyz.mean(axis=0)
    radius = math.sqrt(np.mean(np.sum((xyz - centre)**2, axis=1)))
    S = np.eye(4)
    S[:3, :3] /= radius
    S[:3, 3] = -centre / radius
    return S


def correction(x: np.ndarray) -> np.ndarray:
    """G (4, 4), X_new = G X_start, of the unknowns x (8,) (module doc)."""
    G_inverse = np.eye(4)
    G_inverse[:3, :3] = [[1.0, x[0], x[1]], [0.0, x[2], x[3]], [0.0, 0.0, x[4]]]
    G_inverse[3, :3] = x[5:]
    return np.linalg.inv(G_inverse)


def direction_offsets(H: np.ndarray, infinity: np.ndarray) -> np.ndarray:
    """|W| / |XYZ| (D,) of the points at infinity (D, 4) in the frame H (unit radius)."""
    E = (H @ np.asarray(infinity, float).reshape(-1, 4).T).T
    return np.abs(E[:, 3]) / np.linalg.norm(E[:, :3], axis=1)


def _pair_angles(H: np.ndarray, infinity: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    if not len(pairs):
        return np.zeros(0)
    unit = (H @ infinity.T).T[:, :3]
    unit /= np.linalg.norm(unit, axis=1, keepdims=True)
    cosine = np.abs(np.sum(unit[pairs[:, 0]] * unit[pairs[:, 1]], axis=1))
    return np.degrees(np.arccos(np.clip(cosine, 0.0, 1.0)))


def self_calibrate(P: np.ndarray, normalization: np.ndarray, H_start: np.ndarray,
                   points: np.ndarray, infinity: np.ndarray | None = None,
                   pairs: np.ndarray | None = None) -> SelfCalibrationFit:
    """Module doc.

    P              (V, 3, 4) projective pixel cameras, V >= MIN_VIEWS
    normalization  (V, 3, 3) per-view pixel similarities (geometry.normalization:
                   similarities keep skew and aspect)
    H_start        (4, 4) projective -> the start Euclidean frame (the linear upgrade)
    points         (N, 4) projective points (NaN rows skipped) for the unit scene
    infinity       (D, 4) points at infinity of the directions that gave the start
                   plane, checked against the refined plane (None: none)
    pairs          (Q, 2) orthogonal pairs of them, checked (None: none)
    Refused (InputError) when undetermined (MAX_CONDITION, MAX_STD), when a camera
    stays off square pixels by more than manhattan.MAX_ASPECT_ERROR, when a direction
    ends more than MAX_DIRECTION_OFFSET off the plane at infinity, or a pair more than
    manhattan.MAX_PAIR_ERROR_DEG off orthogonal.
    """
    P = np.asarray(P, float)
    if len(P) < MIN_VIEWS:
        raise InputError(f"self-calibration from zero skew and square pixels needs >= "
                         f"{MIN_VIEWS} views (8 unknowns, 2 per view), got {len(P)}",
                         source="views")
    H1 = unit_scene(H_start, points) @ H_start
    cameras = normalization @ P @ np.linalg.inv(H1)
    cameras /= np.linalg.norm(cameras[:, :, :3], axis=(1, 2), keepdims=True)
    start_aspect, start_skew = manhattan.intrinsics_shape(cameras)
    x, solved = least_squares.square_pixels(_START, cameras)
    J = solved.jacobian.toarray()
    singular = np.linalg.svd(J, compute_uv=False)
    condition = float(singular[0] / max(singular[-1], 1e-300))
    redundancy = max(len(solved.residuals) - len(x), 1)
    sigma2 = 2.0 * solved.final_cost / redundancy
    with np.errstate(divide="ignore", invalid="ignore"):
        std = np.sqrt(sigma2 * np.diag(np.linalg.pinv(J.T @ J)))
    if not condition <= MAX_CONDITION or not np.max(std) <= MAX_STD:
        raise InputError(f"zero skew and square pixels do not fix the plane at infinity and "
                         f"the absolute conic in these views (Jacobian condition "
                         f"{condition:.2g}, largest standard deviation {np.max(std):.2g} of "
                         f"the normalized unknowns; a critical motion, e.g. views rotated "
                         f"alike or about parallel axes)", source="views")
    G = correction(x)
    H = G @ H1
    aspect, skew = manhattan.intrinsics_shape(cameras @ np.linalg.inv(G))
    worst = int(np.argmax(np.abs(aspect - 1)))
    if abs(aspect[worst] - 1) > manhattan.MAX_ASPECT_ERROR:
        raise InputError(f"self-calibration leaves view {worst} with fy/fx "
                         f"{aspect[worst]:.3f}: the cameras do not have square pixels",
                         source="views")
    infinity = np.zeros((0, 4)) if infinity is None else np.asarray(infinity, float)
    pairs = np.zeros((0, 2), int) if pairs is None else np.asarray(pairs, int).reshape(-1, 2)
    offsets = direction_offsets(G @ H1, infinity)
    if len(offsets) and np.max(offsets) > MAX_DIRECTION_OFFSET:
        k = int(np.argmax(offsets))
        raise InputError(f"the self-calibrated plane at infinity leaves direction {k} "
                         f"{offsets[k]:.3f} scene radii off it (> {MAX_DIRECTION_OFFSET}): "
                         f"the square-pixel cameras contradict the parallel lines",
                         source="directions")
    angles = _pair_angles(H, infinity, pairs)
    if len(angles) and np.max(np.abs(angles - 90)) > manhattan.MAX_PAIR_ERROR_DEG:
        k = int(np.argmax(np.abs(angles - 90)))
        raise InputError(f"directions {pairs[k, 0]} and {pairs[k, 1]}, orthogonal in the "
                         f"linear frame, make {angles[k]:.1f} deg after self-calibration",
                         source="orthogonal")
    plane = H.T @ np.array([0.0, 0.0, 0.0, 1.0])
    return SelfCalibrationFit(H, plane / np.linalg.norm(plane), aspect, skew, start_aspect,
                              start_skew, offsets, condition, std,
                              float(np.sqrt(np.mean(solved.residuals**2))), solved.iterations,
                              angles)
