"""Stratified reconstruction, end to end: projective (§2) -> affine (§3.1) ->
Euclidean (§3.2-3.3, or anchors) -> metric scale (one known length).

    >>> result = stratify(pixels, SceneConstraints(lines, line_direction, orthogonal))
    >>> result.euclidean_points, result.euclidean_cameras
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from rigcal.errors import InputError
from rigcal.recon.stratified import geometry as geo
from rigcal.recon.stratified import manhattan, self_calibration, uncertainty, upgrade
from rigcal.recon.stratified.projective import (ProjectiveOptions, ProjectiveStructure,
                                                projective_structure)
from rigcal.recon.stratified.upgrade import ImageLines, OrthogonalityFit

#: How the points at infinity are found: §3.1.1's joint method or the Remark's.
INFINITY_METHODS = {"joint": upgrade.point_at_infinity,
                    "vanishing-points": upgrade.point_at_infinity_by_vanishing_points}
#: What the Euclidean stage may assume of the cameras: nothing (§3.3's orthogonal
#: pairs alone) or zero skew and square pixels (recon/stratified/manhattan.py).
CAMERA_ASSUMPTIONS = ("none", "square-pixels")


@dataclasses.dataclass(frozen=True)
class SceneConstraints:
    """What the user knows about the scene (seed 000 §3).

    lines           ImageLines; lines.line indexes line_direction
    line_direction  (K,) direction of each space line (same value: parallel in space)
    orthogonal      (Q, 2) pairs of orthogonal directions (may be empty)
    axes            (3,) directions of the X, Y, Z axes, or None: a mutually
                    orthogonal triple of `orthogonal` if there is one, else the first three
    origin, fifth   track indices of C and S (§3.1.3), or None for automatic choices
    anchor_tracks   (A,) tracks with known coordinates anchor_xyz (A, 3) (m), or empty;
                    >= 5 inliers among them make the Euclidean frame from the anchors
                    instead (anchors marked outliers are dropped)
    length          (track, track, metres) fixing the global scale, or None
    infinity_method "joint" (§3.1.1) or "vanishing-points" (the Remark)
    cameras         "none" or "square-pixels" (CAMERA_ASSUMPTIONS): with square pixels
                    the absolute conic comes from the cameras' zero skew and square
                    pixels and the orthogonal pairs together (manhattan.py; no pair
                    needed)
    self_calibrate  with square pixels: the plane at infinity and the absolute conic
                    then refined together from the cameras (self_calibration.py), kept
                    unless undetermined or contradicted (said in the result's notes);
                    False: the linear frame on the directions' plane at infinity
    """

    lines: ImageLines
    line_direction: np.ndarray
    orthogonal: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 2), int))
    axes: tuple | None = None
    origin: int | None = None
    fifth: int | None = None
    anchor_tracks: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, int))
    anchor_xyz: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    length: tuple | None = None
    infinity_method: str = "joint"
    cameras: str = "none"
    self_calibrate: bool = True


class StratifiedReconstruction(NamedTuple):
    """All three strata.

    projective          ProjectiveStructure (cameras, homogeneous points, inliers)
    infinity            (D, 4) points at infinity of the directions, on the plane
    infinity_ratio      (D,) null-vector ratio of each (small: well determined)
    plane               (4,) the plane at infinity, projective frame
    origin, fifth       tracks chosen as C and S
    H_affine            (4, 4) projective -> affine (alpha = beta = gamma = 1)
    H_euclidean         (4, 4) projective -> Euclidean, with the metric scale if known
    affine_points       (N, 3), NaN for outliers
    euclidean_points    (N, 3) (m if a length was given), NaN for outliers
    affine_cameras      (V, 3, 4); euclidean_cameras (V, 3, 4), det M > 0
    orthogonality       OrthogonalityFit, manhattan.SquarePixelsFit,
                        self_calibration.SelfCalibrationFit, or None (anchors)
    euclidean_method    "orthogonality" | "square-pixels" | "self-calibration" | "anchors"
    scale               the factor applied for `length` (1.0 without one)
    notes               (n,) str: what the run chose not to use, and why
    """

    projective: ProjectiveStructure
    infinity: np.ndarray
    infinity_ratio: np.ndarray
    plane: np.ndarray
    origin: int
    fifth: int
    H_affine: np.ndarray
    H_euclidean: np.ndarray
    affine_points: np.ndarray
    euclidean_points: np.ndarray
    affine_cameras: np.ndarray
    euclidean_cameras: np.ndarray
    orthogonality: OrthogonalityFit | manhattan.SquarePixelsFit | None
    euclidean_method: str
    scale: float
    notes: tuple = ()


def _checked_constraints(c: SceneConstraints, views: int, tracks: int) -> None:
    segments = np.asarray(c.lines.segments, dtype=float)
    if segments.ndim != 2 or segments.shape[1] != 4 or not np.all(np.isfinite(segments)):
        raise InputError("must be finite with shape (L, 4)", source="lines.segments")
    if np.any((c.lines.view < 0) | (c.lines.view >= views)):
        raise InputError(f"view indices must be in 0..{views - 1}", source="lines.view")
    if np.any((c.lines.line < 0) | (c.lines.line >= len(c.line_direction))):
        raise InputError(f"line indices must be in 0..{len(c.line_direction) - 1}",
                         source="lines.line")
    directions = int(np.max(c.line_direction)) + 1 if len(c.line_direction) else 0
    pairs = np.asarray(c.orthogonal, dtype=int).reshape(-1, 2)
    if np.any((pairs < 0) | (pairs >= directions)):
        raise InputError(f"direction indices must be in 0..{directions - 1}",
                         source="orthogonal")
    for name in ("origin", "fifth"):
        value = getattr(c, name)
        if value is not None and not 0 <= value < tracks:
            raise InputError(f"must be a track index in 0..{tracks - 1}", source=name)
    if c.cameras not in CAMERA_ASSUMPTIONS:
        raise InputError(f"unknown assumption {c.cameras!r}; known: "
                         f"{', '.join(CAMERA_ASSUMPTIONS)}", source="cameras")
    if c.infinity_method not in INFINITY_METHODS:
        raise InputError(f"unknown method {c.infinity_method!r}; known: "
                         f"{', '.join(INFINITY_METHODS)}", source="infinity_method")


def default_axes(orthogonal: np.ndarray, directions: int) -> tuple[int, int, int]:
    """A mutually orthogonal triple of directions from the pairs, else (0, 1, 2)."""
    pairs = {tuple(sorted(p)) for p in np.asarray(orthogonal, dtype=int).reshape(-1, 2)}
    for a in range(directions):
        for b in range(a + 1, directions):
            for c in range(b + 1, directions):
                if {(a, b), (a, c), (b, c)} <= pairs:
                    return a, b, c
    if directions < 3:
        raise InputError(f"needs >= 3 directions of parallel lines, got {directions}",
                         source="line_direction")
    return 0, 1, 2


def points_at_infinity(P, c: SceneConstraints, *, plane=None):
    """(D, 4) points at infinity of each direction and (D,) their ratios."""
    directions = int(np.max(c.line_direction)) + 1
    results = []
    for direction in range(directions):
        members = np.flatnonzero(c.line_direction == direction)
        if c.infinity_method == "joint":
            result = upgrade.point_at_infinity(P, c.lines, members, plane=plane)
        else:
            result = upgrade.point_at_infinity_by_vanishing_points(P, c.lines, members)
        if result.rows < 3:
            raise InputError(f"direction {direction} has {result.rows} line images; its "
                             f"point at infinity needs >= 3 (two lines in two views, or one "
                             f"line in three)", source="line_direction")
        results.append(result)
    return np.array([r.V for r in results]), np.array([r.ratio for r in results])


def _homogeneous_points(projective: ProjectiveStructure, H: np.ndarray) -> np.ndarray:
    return upgrade.to_inhomogeneous((H @ np.nan_to_num(projective.points).T).T) + \
        np.where(projective.inliers[:, None], 0.0, np.nan)


def _square_pixels(projective, pixels, H_affine, infinity, free, pairs, refine: bool):
    """manhattan.euclidean_from_square_pixels with the given orthogonal pairs, then
    (refine) self_calibration.self_calibrate from it, checked against the directions'
    points at infinity free (D, 4) (not constrained to the plane); (H, fit, method,
    notes)."""
    normalization = geo.normalization(pixels).matrices
    fit = manhattan.euclidean_from_square_pixels(
        projective.P @ np.linalg.inv(H_affine), normalization,
        H_affine, (H_affine @ infinity.T).T[:, :3], pairs)
    if not refine:
        return fit.H, fit, "square-pixels", ()
    try:
        refined = self_calibration.self_calibrate(
            projective.P, normalization, fit.H, projective.points, free, pairs)
    except InputError as error:
        return fit.H, fit, "square-pixels", (
            f"self-calibration not used, the plane at infinity is the directions' "
            f"({error})",)
    return refined.H, refined, "self-calibration", ()


def _euclidean(projective, c, axes_V, origin_X, fifth_X, infinity, pairs):
    if len(c.anchor_tracks) >= upgrade.MIN_ANCHORS:
        # Outlier anchors are dropped (never used); enough must remain.
        usable = projective.inliers[c.anchor_tracks]
        if usable.sum() < upgrade.MIN_ANCHORS:
            raise InputError(f"{int((~usable).sum())} of the {len(usable)} anchor tracks are "
                             f"outliers; {upgrade.MIN_ANCHORS} inliers are needed",
                             source="anchors")
        H = upgrade.euclidean_from_anchors(projective.points[c.anchor_tracks[usable]],
                                           c.anchor_xyz[usable])
        return H, None, "anchors"
    fit = upgrade.euclidean_from_orthogonality(axes_V, origin_X, fifth_X, infinity, pairs)
    return fit.H, fit, "orthogonality"


def stratify(pixels, constraints: SceneConstraints, *,
             options: ProjectiveOptions = ProjectiveOptions(),
             structure: ProjectiveStructure | None = None) -> StratifiedReconstruction:
    """Seed 000 end to end.

    pixels       (V, N, 2) point tracks, NaN = not observed (projective_structure)
    constraints  SceneConstraints (lines, directions, orthogonal pairs, anchors, length)
    structure    projective_structure(pixels, options) when already computed (the
                 directions of an image sequence are found with its cameras)
    Returns StratifiedReconstruction.
    """
    projective = structure if structure is not None else \
        projective_structure(pixels, options=options)
    c = constraints
    _checked_constraints(c, projective.P.shape[0], projective.points.shape[0])
    free, _ = points_at_infinity(projective.P, c)
    plane = upgrade.plane_at_infinity(free)
    infinity, ratio = points_at_infinity(projective.P, c, plane=plane) \
        if c.infinity_method == "joint" else (free, _)
    axes = c.axes if c.axes is not None else default_axes(c.orthogonal, len(infinity))
    axes_V = infinity[list(axes)]
    upgrade.check_axes(plane, axes_V, projective.points[projective.inliers])
    origin, fifth = upgrade.choose_origin_and_fifth(projective.points, plane, axes_V)
    origin = c.origin if c.origin is not None else origin
    fifth = c.fifth if c.fifth is not None else fifth
    for name, track in (("origin", origin), ("fifth", fifth)):
        if not projective.inliers[track]:
            raise InputError(f"track {track} is an outlier", source=name)
    origin_X, fifth_X = projective.points[origin], projective.points[fifth]
    H_affine = upgrade.affine_collineation(axes_V, origin_X, fifth_X)
    pairs = np.asarray(c.orthogonal, dtype=int).reshape(-1, 2)
    if c.cameras == "square-pixels" and len(c.anchor_tracks) < upgrade.MIN_ANCHORS:
        H_e, fit, method, notes = _square_pixels(projective, pixels, H_affine, infinity,
                                                 free, pairs, c.self_calibrate)
    else:
        H_e, fit, method = _euclidean(projective, c, axes_V, origin_X, fifth_X, infinity,
                                      pairs)
        notes = ()
    seen = projective.used(pixels)
    cameras_e, H_e = upgrade.oriented(projective.P, H_e, np.nan_to_num(projective.points), seen)
    scale = 1.0
    euclidean = _homogeneous_points(projective, H_e)
    if c.length is not None:
        first, second, metres = c.length
        for track in (first, second):
            if not 0 <= int(track) < len(projective.inliers) or not projective.inliers[track]:
                raise InputError(f"track {track} of the known length is not reconstructed "
                                 f"(an outlier, or seen in < 2 views)", source="length")
        scale = upgrade.scale_from_length(euclidean, int(first), int(second), float(metres))
        H_e = np.diag([scale, scale, scale, 1.0]) @ H_e
        euclidean = euclidean * scale
        cameras_e = cameras_e @ np.diag([1 / scale] * 3 + [1.0])
    cameras_a = projective.P @ np.linalg.inv(H_affine)
    return StratifiedReconstruction(
        projective, infinity, ratio, plane, origin, fifth, H_affine, H_e,
        _homogeneous_points(projective, H_affine), euclidean, cameras_a, cameras_e, fit,
        method, scale, notes)


def euclidean_uncertainty(pixels, result: StratifiedReconstruction,
                          constraints: SceneConstraints, *,
                          sigma_px: float | None = None) -> uncertainty.Uncertainty:
    """First-order covariances (seed 000 §2.3, uncertainty.py) of a result of `stratify`
    with the anchors route: the frame's H is the anchor DLT of the estimate, times the
    mirror and scale `stratify` chose (those taken as exact).  pixels (V, N, 2) as given
    to stratify; sigma_px None: estimated from the bundle residuals."""
    if result.euclidean_method != "anchors":
        raise InputError("the covariance needs the anchors route (>= 5 anchor tracks): the "
                         "orthogonality route's frame depends on the line segments, whose "
                         "noise is not propagated", source="anchors")
    usable = result.projective.inliers[constraints.anchor_tracks]
    selected = constraints.anchor_tracks[usable]
    xyz = constraints.anchor_xyz[usable]
    H_dlt = upgrade.euclidean_from_anchors(result.projective.points[selected], xyz)
    fixed = result.H_euclidean @ np.linalg.inv(H_dlt)
    anchors_only = uncertainty.anchor_frame(xyz)

    def frame(cameras, points):
        return fixed @ anchors_only(cameras, points)

    return uncertainty.propagate(pixels, result.projective, frame, selected, sigma_px=sigma_px)
