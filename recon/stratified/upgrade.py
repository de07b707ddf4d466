"""Affine and Euclidean upgrades of a projective reconstruction (seed 000 §3).

- `point_at_infinity`: the point V where parallel space lines meet, from their
  images in all views jointly: d_ij^T P_j V = 0, SVD (§3.1.1), optionally
  constrained to a known plane at infinity (§3.1.2, "the point at infinity of
  any line ... by intersecting it with the plane at infinity").
- `point_at_infinity_by_vanishing_points`: the Remark of §3.1.1 (a vanishing
  point per image, then their linear reconstruction), for comparison.
- `plane_at_infinity`: V_k^T Pi = 0 from >= 3 non-aligned V_k (§3.1.2).
- `affine_collineation`: H_a taking (V_X, V_Y, V_Z, C, S) to (e1, e2, e3, e4,
  [alpha, beta, gamma, 1]) (§3.1.3); with skews (λ, μ, ν) the axes go to
  [1,0,0,0], [λ,1,0,0], [μ,ν,1,0] (§3.3).
- `euclidean_from_orthogonality`: minimizes E(1, β, γ, λ, μ, ν) = sum over
  orthogonal pairs of (V_i^T V_j)^2 by Levenberg-Marquardt (§3.3, recon's Ceres
  engine: recon.least_squares.orthogonality), V_i taken as
  unit vectors (the homogeneous V_i have arbitrary scale, so the raw dot product
  would be minimized by shrinking them); β, γ are optimized as logarithms (the
  scales keep the sign of their start, a reflection at most).
- `euclidean_from_anchors`: >= 5 points with known coordinates, a 4x4 DLT (§3).
- `scale_from_length`: the global scale from one known distance.

Points are homogeneous (N, 4) in the projective frame; collineations H (4, 4)
map them to the new frame (X_new ~ H X), cameras become P H^-1.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from rigcal.errors import InputError
from rigcal.recon import least_squares
from rigcal.recon.stratified import geometry as geo

#: Null-vector ratio (smallest / second smallest singular value) above which a
#: homogeneous system is refused as undetermined.
_UNDETERMINED_RATIO = 0.2
#: Smallest singular value of the unit reference axes (in a conditioned affine
#: frame) below which they are refused as (nearly) coplanar or parallel.
MIN_AXES_SINGULAR = 1e-2
#: Largest condition number of the Jacobian of E accepted at the solution.
MAX_ORTHOGONALITY_CONDITION = 1e6
#: Largest beta/alpha or gamma/alpha accepted: the fifth point S is chosen with
#: balanced affine coordinates, so true ratios are O(1); a fit running beyond this
#: is the degenerate "squash an axis" minimum of E that undetermined pairs allow.
MAX_AXIS_SCALE_RATIO = 100.0
#: Unknowns of E with alpha = 1 (beta, gamma, lambda, mu, nu).
EUCLIDEAN_UNKNOWNS = 5
#: Anchors a 4x4 collineation needs (15 unknowns, 3 equations per point).
MIN_ANCHORS = 5
#: Anchors whose extent across their flattest direction is below this fraction of
#: their extent along the widest are coplanar.
_COPLANAR_RATIO = 1e-6


class ImageLines(NamedTuple):
    """Observed line segments: view (L,), line (L,) space-line index, segments (L, 4)
    x0 y0 x1 y1 (px)."""

    view: np.ndarray
    line: np.ndarray
    segments: np.ndarray


def homogeneous_lines(segments: np.ndarray) -> np.ndarray:
    """Segments (L, 4) -> image lines (L, 3) through both endpoints, with unit
    normal (a^2 + b^2 = 1) so that d^T [x, y, 1] is a distance in pixels."""
    ends = segments.reshape(-1, 2, 2)
    lines = np.cross(geo.homogeneous(ends[:, 0]), geo.homogeneous(ends[:, 1]))
    normal = np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    if np.any(normal < 1e-12):
        bad = int(np.flatnonzero(normal[:, 0] < 1e-12)[0])
        raise InputError(f"segment {bad} has coincident endpoints", source="segments")
    return lines / normal


def _line_rows(P: np.ndarray, lines: ImageLines, members) -> np.ndarray:
    chosen = np.isin(lines.line, members)
    d = homogeneous_lines(lines.segments[chosen])
    rows = np.einsum("li,lij->lj", d, P[lines.view[chosen]])
    return geo.unit_rows(rows)


class PointAtInfinity(NamedTuple):
    """V (4,) unit homogeneous point; ratio of the two smallest singular values
    (small: well determined); rows, the number of image lines used."""

    V: np.ndarray
    ratio: float
    rows: int


def point_at_infinity(P, lines: ImageLines, members, *, plane=None) -> PointAtInfinity:
    """§3.1.1: V with d_ij^T P_j V = 0 for every image d_ij of the space lines
    `members` (indices into lines.line), P (V, 3, 4) pixel cameras.  With `plane`
    (4,), V is sought on it (V = B y, B a basis of the plane)."""
    rows = _line_rows(P, lines, members)
    if plane is None:
        V, ratio = geo.null_vector(rows)
        return PointAtInfinity(V, ratio, len(rows))
    basis = np.linalg.svd(plane[None])[2][1:].T                 # (4, 3), Pi^T B = 0
    y, ratio = geo.null_vector(rows @ basis)
    return PointAtInfinity(geo.unit_rows(basis @ y), ratio, len(rows))


def point_at_infinity_by_vanishing_points(P, lines: ImageLines, members) -> PointAtInfinity:
    """The Remark of §3.1.1: v_j from d_ij^T v_j = 0 in each view with >= 2 of the
    lines, then V from [v_j]x P_j V = 0 (linear reconstruction).  ratio as above."""
    chosen = np.isin(lines.line, members)
    d = homogeneous_lines(lines.segments[chosen])
    views = lines.view[chosen]
    rows = []
    for view in np.unique(views):
        if np.sum(views == view) < 2:
            continue
        v, _ = geo.null_vector(d[views == view])
        cross = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
        rows.append(geo.unit_rows(cross @ P[view]))
    if len(rows) < 2:
        raise InputError("the vanishing-point method needs two views with >= 2 of the "
                         "parallel lines each", source="lines")
    V, ratio = geo.null_vector(np.vstack(rows))
    return PointAtInfinity(V, ratio, int(np.sum(chosen)))


def plane_at_infinity(points: np.ndarray) -> np.ndarray:
    """§3.1.2: Pi (4,) with V_k^T Pi = 0 for points at infinity (D, 4), D >= 3 not aligned."""
    if len(points) < 3:
        raise InputError(f"the plane at infinity needs >= 3 directions of parallel lines, "
                         f"got {len(points)}", source="directions")
    singular = np.linalg.svd(geo.unit_rows(points), compute_uv=False)
    if singular[2] < MIN_AXES_SINGULAR * singular[0]:
        raise InputError("the points at infinity of the directions are (nearly) aligned: "
                         "three non-coplanar directions are needed", source="directions")
    plane, _ = geo.null_vector(geo.unit_rows(points))
    return plane


def affine_frame(plane: np.ndarray) -> np.ndarray:
    """A collineation (4, 4) taking `plane` to T = 0 (rows: a basis orthogonal to
    nothing in particular, then Pi): some affine frame, for choices and checks."""
    basis = np.linalg.svd(plane[None])[2][1:]                   # (3, 4), orthonormal
    H = np.vstack([basis, plane])
    return H


def to_inhomogeneous(points: np.ndarray) -> np.ndarray:
    """(N, 4) -> (N, 3); NaN where the last coordinate is 0 (at infinity)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        result = points[:, :3] / points[:, 3:]
    return np.where(np.abs(points[:, 3:]) > 1e-12 * np.linalg.norm(points, axis=1,
                                                                    keepdims=True),
                    result, np.nan)


def check_axes(plane: np.ndarray, axes: np.ndarray, points: np.ndarray | None = None
               ) -> None:
    """Refuses reference axes (3, 4) that are (nearly) coplanar on the plane at
    infinity: their unit directions in affine_frame(plane) must span 3-D.  That frame
    is arbitrary, and a skewed one makes orthogonal axes look coplanar (the VGG
    house's, 2.6e-3, in some projective frames): with the scene's finite points
    (N, 4) the frame whitened by their spread is tried too, and either passing is
    enough."""
    frame = affine_frame(plane)
    smallest = _axes_singular(frame, axes)
    if points is not None and not smallest >= MIN_AXES_SINGULAR:
        inside = to_inhomogeneous(geo.unit_rows(points) @ frame.T)
        inside = inside[np.all(np.isfinite(inside), axis=1)]
        if len(inside) >= 4:
            _, singular, Vt = np.linalg.svd(inside - inside.mean(axis=0), full_matrices=False)
            if singular[-1] > 0:
                whitened = np.block([[np.diag(1.0 / singular) @ Vt, np.zeros((3, 1))],
                                     [np.zeros((1, 3)), np.ones((1, 1))]]) @ frame
                smallest = max(smallest, _axes_singular(whitened, axes))
    if not smallest >= MIN_AXES_SINGULAR:
        raise InputError(f"the three reference axes are (nearly) parallel or coplanar "
                         f"(smallest singular value {smallest:.1e} < {MIN_AXES_SINGULAR})",
                         source="axes")


def _axes_singular(frame: np.ndarray, axes: np.ndarray) -> float:
    """Smallest singular value of the unit directions of axes (3, 4) in an affine
    frame (4, 4)."""
    directions = geo.unit_rows((frame @ axes.T).T[:, :3])
    return float(np.linalg.svd(directions, compute_uv=False)[-1])


def choose_origin_and_fifth(points: np.ndarray, plane: np.ndarray,
                            axes: np.ndarray) -> tuple[int, int]:
    """Default C and S of §3.1.3 among finite points (N, 4) (NaN rows skipped): C the
    point nearest the coordinate-wise median in an affine frame, S the point whose
    axis coordinates relative to C are all farthest from 0 (in units of their spread),
    so that S lies on none of the three coordinate planes through C."""
    valid = np.flatnonzero(np.all(np.isfinite(points), axis=1))
    if len(valid) < 2:
        raise InputError("needs >= 2 reconstructed points for the origin and the fifth "
                         "point", source="points")
    H0 = affine_frame(plane)
    xyz = to_inhomogeneous((H0 @ points[valid].T).T)
    finite = np.all(np.isfinite(xyz), axis=1)
    valid, xyz = valid[finite], xyz[finite]
    origin = int(np.argmin(np.linalg.norm(xyz - np.median(xyz, axis=0), axis=1)))
    axis_vectors = (H0 @ axes.T)[:3]                              # columns: the axes
    coordinates = np.linalg.solve(axis_vectors, (xyz - xyz[origin]).T).T
    spread = np.median(np.abs(coordinates), axis=0) + 1e-300
    fifth = int(np.argmax(np.min(np.abs(coordinates) / spread, axis=1)))
    return int(valid[origin]), int(valid[fifth])


class AffineParameters(NamedTuple):
    """Image of the fifth point (alpha, beta, gamma) and skews (lam, mu, nu), §3.1.3/§3.3."""

    alpha: float = 1.0
    beta: float = 1.0
    gamma: float = 1.0
    lam: float = 0.0
    mu: float = 0.0
    nu: float = 0.0


def affine_collineation(axes: np.ndarray, origin: np.ndarray, fifth: np.ndarray,
                        parameters: AffineParameters = AffineParameters()) -> np.ndarray:
    """H_a (4, 4): V_X, V_Y, V_Z (axes (3, 4)) -> [1,0,0,0], [λ,1,0,0], [μ,ν,1,0],
    origin C (4,) -> [0,0,0,1], fifth S (4,) -> [α, β, γ, 1] (§3.1.3, §3.3)."""
    p = parameters
    target = np.array([[1, 0, 0, 0], [p.lam, 1, 0, 0], [p.mu, p.nu, 1, 0], [0, 0, 0, 1],
                       [p.alpha, p.beta, p.gamma, 1]], dtype=float)
    H = geo.collineation(np.vstack([axes, origin, fifth]), target)
    if H is None:
        raise InputError("the axes, origin and fifth point are not a projective basis "
                         "(the fifth point lies on a coordinate plane through the origin, "
                         "or the axes are dependent)", source="fifth")
    return H


def affine_change(parameters: AffineParameters) -> np.ndarray:
    """A (4, 4) affine, taking the frame of affine_collineation with the default
    parameters to the frame with `parameters`: e1 -> [1,0,0], e2 -> [λ,1,0], e3 ->
    [μ,ν,1] (directions, up to scale d_k) and [1,1,1] -> [α,β,γ].  In closed form,
    so that no LM step can fail on a degenerate basis."""
    p = parameters
    U = np.array([[1.0, p.lam, p.mu], [0.0, 1.0, p.nu], [0.0, 0.0, 1.0]])
    d = np.linalg.solve(U, [p.alpha, p.beta, p.gamma])
    A = np.eye(4)
    A[:3, :3] = U * d
    return A


class OrthogonalityFit(NamedTuple):
    """Result of euclidean_from_orthogonality.

    parameters     AffineParameters (alpha = 1)
    H              (4, 4) projective -> Euclidean (up to scale) collineation
    angles_deg     (Q,) angle of each orthogonal pair after the fit (90 ideally)
    initial_deg    (Q,) the same in the starting affine frame
    iterations     Levenberg-Marquardt iterations (recon.least_squares.orthogonality)
    condition      condition number of the Jacobian at the solution
    """

    parameters: AffineParameters
    H: np.ndarray
    angles_deg: np.ndarray
    initial_deg: np.ndarray
    iterations: int
    condition: float


def _pair_cosines(H: np.ndarray, infinity: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    directions = geo.unit_rows((H @ infinity.T).T[:, :3])
    return np.sum(directions[pairs[:, 0]] * directions[pairs[:, 1]], axis=1)


def _angles(cosines: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.abs(cosines), 0.0, 1.0)))


def euclidean_from_orthogonality(axes, origin, fifth, infinity, pairs, *,
                                 start: AffineParameters = AffineParameters()
                                 ) -> OrthogonalityFit:
    """§3.3: minimize E(1, β, γ, λ, μ, ν) = sum_(i,j) (V_i^T V_j)^2 by LM.

    axes (3, 4) V_X, V_Y, V_Z; origin, fifth (4,); infinity (D, 4) points at
    infinity of every direction; pairs (Q, 2) indices into infinity of orthogonal
    directions, Q >= 5 (the pairs among the axes count).  `start`: the affine
    stage's values (the paper's initial values).
    """
    pairs = np.asarray(pairs, dtype=int)
    if pairs.ndim != 2 or pairs.shape[1] != 2 or len(pairs) < EUCLIDEAN_UNKNOWNS:
        raise InputError(f"needs >= {EUCLIDEAN_UNKNOWNS} pairs of orthogonal directions "
                         f"(β, γ, λ, μ, ν), got {len(pairs) if pairs.ndim == 2 else 0}; or "
                         f"give >= {MIN_ANCHORS} anchor points", source="orthogonal")
    if np.any(pairs[:, 0] == pairs[:, 1]):
        raise InputError("a direction cannot be orthogonal to itself", source="orthogonal")
    alpha = start.alpha
    base = affine_collineation(axes, origin, fifth)

    def collineation(q):
        return affine_change(AffineParameters(alpha, alpha * math.exp(q[0]),
                                              alpha * math.exp(q[1]), q[2], q[3], q[4])) @ base

    q0 = np.array([math.log(start.beta / alpha), math.log(start.gamma / alpha),
                   start.lam, start.mu, start.nu])
    initial = _angles(_pair_cosines(collineation(q0), infinity, pairs))
    # The directions in the base frame; the engine applies affine_change to them.
    q, solved = least_squares.orthogonality(q0, (base @ infinity.T).T[:, :3], pairs)
    singular = np.linalg.svd(solved.jacobian.toarray(), compute_uv=False)
    condition = float(singular[0] / max(singular[-1], 1e-300))
    if not condition <= MAX_ORTHOGONALITY_CONDITION:
        raise InputError(f"the orthogonal pairs do not determine the Euclidean frame "
                         f"(Jacobian condition {condition:.1e}): give pairs involving more "
                         f"directions, or not all parallel to one plane", source="orthogonal")
    if np.max(np.abs(q[:2])) > math.log(MAX_AXIS_SCALE_RATIO):
        raise InputError(f"the orthogonal pairs do not fix the relative axis scales (the fit "
                         f"runs off to beta/alpha = {math.exp(q[0]):.3g}, gamma/alpha = "
                         f"{math.exp(q[1]):.3g}, a degenerate frame): pairs of a coordinate "
                         f"axis with a direction in the plane of the two others carry no "
                         f"scale; give pairs like two orthogonal roof slopes, or anchors",
                         source="orthogonal")
    parameters = AffineParameters(alpha, alpha * math.exp(q[0]), alpha * math.exp(q[1]),
                                  q[2], q[3], q[4])
    H = collineation(q)
    return OrthogonalityFit(parameters, H, _angles(_pair_cosines(H, infinity, pairs)), initial,
                            solved.iterations, condition)


def check_anchor_geometry(anchors: np.ndarray, source="anchors") -> None:
    """Refuses anchors (K, 3) that cannot fix a 3-D frame, before any reconstruction:
    coincident points, or points on one plane (or line)."""
    centre = anchors.mean(axis=0)
    if not np.mean(np.linalg.norm(anchors - centre, axis=1)) > 0:
        raise InputError("the anchor points coincide", source=source)
    extent = np.linalg.svd(anchors - centre, compute_uv=False)
    if extent[2] < _COPLANAR_RATIO * extent[0]:
        # Points of one plane fix a collineation on that plane only: the DLT's null
        # space is then several-dimensional and its "solution" arbitrary.
        raise InputError("the anchor points are not in general position: they lie on one "
                         "plane (or line), and a 3-D frame needs anchors off every single "
                         "plane", source=source)


def euclidean_from_anchors(points: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """§3 first bullet: H (4, 4) with anchors_i ~ H points_i (a 4x4 DLT).

    points (K, 4) projective homogeneous, anchors (K, 3) Euclidean, K >= 5 in
    general position.  Both sides are normalized first (Hartley) for conditioning.
    """
    if len(points) < MIN_ANCHORS:
        raise InputError(f"needs >= {MIN_ANCHORS} anchor points with known coordinates, "
                         f"got {len(points)}", source="anchors")
    check_anchor_geometry(anchors)
    centre = anchors.mean(axis=0)
    spread = np.mean(np.linalg.norm(anchors - centre, axis=1))
    T = np.diag([math.sqrt(3) / spread] * 3 + [1.0])
    T[:3, 3] = -centre * math.sqrt(3) / spread
    Y = geo.homogeneous(anchors) @ T.T
    X = geo.unit_rows(points)
    rows = []
    for k in range(3):
        # Y_4 (H X)_k - Y_k (H X)_4 = 0, linear in vec(H) (row-major).
        row = np.zeros((len(X), 4, 4))
        row[:, k, :] = Y[:, 3:4] * X
        row[:, 3, :] = -Y[:, k:k + 1] * X
        rows.append(row.reshape(len(X), 16))
    h, ratio = geo.null_vector(np.vstack(rows))
    if ratio > _UNDETERMINED_RATIO:
        raise InputError("the anchor points are not in general position (four of them "
                         "coplanar, or too few)", source="anchors")
    return np.linalg.inv(T) @ h.reshape(4, 4)


def scale_from_length(points: np.ndarray, first: int, second: int, metres: float) -> float:
    """The factor making |points[first] - points[second]| = metres (points (N, 3))."""
    if not metres > 0:
        raise InputError(f"must be positive, got {metres}", source="length")
    distance = float(np.linalg.norm(points[first] - points[second]))
    if not distance > 0 or not math.isfinite(distance):
        raise InputError("the two points of the known length coincide or are not "
                         "reconstructed", source="length")
    return metres / distance


def oriented(P: np.ndarray, H: np.ndarray, points: np.ndarray, seen: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """Cameras P H^-1 (V, 3, 4) with det M > 0 and the collineation H' (4, 4) (H, or
    H mirrored) that puts most observed points (points (N, 4), seen (V, N) bool) in
    front of the cameras: the orthogonality and anchor criteria cannot tell a
    scene from its mirror image."""
    for mirror in (np.eye(4), np.diag([1.0, 1.0, -1.0, 1.0])):
        H_candidate = mirror @ H
        cameras = P @ np.linalg.inv(H_candidate)
        cameras *= np.sign(np.linalg.det(cameras[:, :, :3]))[:, None, None]
        X = (H_candidate @ points.T).T
        with np.errstate(invalid="ignore"):
            depth = np.einsum("vj,nj->vn", cameras[:, 2], X) * np.sign(X[:, 3])[None]
        if np.sum((depth > 0) & seen) >= 0.5 * np.sum(seen & np.isfinite(depth)):
            return cameras, H_candidate
    return cameras, H_candidate


class SpaceLines(NamedTuple):
    """Space lines from their images: spans (K, 2, 4) two homogeneous points of
    each line (NaN for lines seen in < 2 views), observed (K,) bool."""

    spans: np.ndarray
    observed: np.ndarray


def space_lines(P: np.ndarray, lines: ImageLines, count: int) -> SpaceLines:
    """Each space line k < count as the intersection of the planes P_j^T d_kj of its
    images (SVD: the two smallest right singular vectors span it)."""
    spans = np.full((count, 2, 4), np.nan)
    observed = np.zeros(count, bool)
    for k in range(count):
        chosen = lines.line == k
        if len(np.unique(lines.view[chosen])) < 2:
            continue
        planes = geo.unit_rows(np.einsum("li,lij->lj", homogeneous_lines(
            lines.segments[chosen]), P[lines.view[chosen]]))
        spans[k] = np.linalg.svd(planes)[2][-2:]
        observed[k] = True
    return SpaceLines(spans, observed)


def line_directions(spans: np.ndarray) -> np.ndarray:
    """Unit directions (K, 3) of lines spanned by Euclidean homogeneous points (K, 2, 4)."""
    a, b = spans[:, 0], spans[:, 1]
    at_infinity = a[:, 3:] * b - b[:, 3:] * a          # the combination with T = 0
    return geo.unit_rows(at_infinity[:, :3])


def line_endpoints(P: np.ndarray, lines: ImageLines, spans: np.ndarray) -> np.ndarray:
    """Finite endpoints (K, 2, 3) of each space line, frame of P and spans (K, 2, 4):
    the extreme points of the line whose images are nearest the segment endpoints."""
    ends = np.full((len(spans), 2, 3), np.nan)
    for k in np.flatnonzero(np.all(np.isfinite(spans[:, 0]), axis=1)):
        chosen = np.flatnonzero(lines.line == k)
        # Re-span by a finite point and the point at infinity: s is then a length.
        finite = spans[k, np.argmax(np.abs(spans[k, :, 3]))]
        a = finite / finite[3]
        b = np.append(line_directions(spans[k:k + 1])[0], 0.0)
        params = []
        for index in chosen:
            camera = P[lines.view[index]]
            image_a, image_b = camera @ a, camera @ b
            image_line = np.cross(image_a, image_b)
            image_line = image_line / np.linalg.norm(image_line[:2])
            for x in lines.segments[index].reshape(2, 2):
                # The endpoint's foot on the line's image, then cross(foot, a + s b) = 0
                # (consistent, so the algebraic solution is the exact one).
                foot = np.append(x - (image_line[:2] @ x + image_line[2]) * image_line[:2], 1.0)
                ca, cb = np.cross(foot, image_a), np.cross(foot, image_b)
                params.append(-float(ca @ cb) / float(cb @ cb))
        points = to_inhomogeneous(np.array([a + min(params) * b, a + max(params) * b]))
        ends[k] = points
    return ends
