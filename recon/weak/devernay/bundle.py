"""Maximum likelihood over L, the motions of the positions and the Euclidean points:
the image distance of every observed pixel (the unknowns of §5 plus the points).

Positions form groups (`positions.Groups`: those linked by overlapping pairs); each
group has a reference position whose camera-0 frame holds its points, and every other
position of the group a motion X_k = M_k X_ref.  The groups share L (one rig, one
projective frame), nothing else.  The native bundle knows one identity position
(label 0): every group's reference gets that label, which is exact because the
groups' points are distinct unknowns.
"""
from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import numpy as np

from rigcal.calib import poses
from rigcal.recon import least_squares
from rigcal.recon.weak.devernay.checks import residual_ratio, unobserved
from rigcal.recon.weak.devernay.collineation import pixel_rows
from rigcal.recon.weak.devernay.parameters import (NUM_CONSTRAINT_ROWS, displacement_from_params,
                                                   lower_from_params, params_from_lower)
from rigcal.recon.weak.devernay.positions import Groups
from rigcal.recon.weak.devernay.solve import ASPECT_WEIGHT, SKEW_WEIGHT


#: Iteration cap of the bundle (it converges in ~10 iterations from §5 on our
#: synthetic rigs).
_BUNDLE_ITERATIONS = 100
#: An observation is an outlier when its squared image distance (4 coordinates) to its
#: point triangulated with the bundled rig exceeds this many times the median one
#: (`consistent`):
#: chi-square(4) at 0.999 over its median (18.47 / 3.357), ~0.1 % of right ones lost.
#: (The collineations' LMedS threshold, on 5-point fits whose transfer error grows with
#: depth, rejected 20 % of the tracks of a clean 0.5 px scene.)
_OUTLIER_CHI2_RATIO = 18.47 / 3.357
#: Below this image distance (px, 4 coordinates) nothing is an outlier (round-off).
_MIN_OUTLIER_PX = 0.25


class Tracks(NamedTuple):
    """The bundle's points and their observations.

    ids       (M,) point ids
    group     (M,) the group of positions of each point
    position  (m,) observation's position (index into the stereo matches)
    track     (m,) observation's point (index into ids)
    row       (m,) observation's row in its position's StereoMatches
    pixels    (2, m, 2) cameras 0 and 1
    """

    ids: np.ndarray
    group: np.ndarray
    position: np.ndarray
    track: np.ndarray
    row: np.ndarray
    pixels: np.ndarray


def tracks_of(stereo, groups: Groups, excluded: set) -> Tracks:
    """Tracks of the positions in a group, without the point ids in `excluded` (the
    outliers of the collineations).  A point seen in two groups (too few common
    points to link them) belongs to the first; its other observations are dropped."""
    index: dict[int, int] = {}
    ids, group, position, track, row, pixels = [], [], [], [], [], []
    for k, s in enumerate(stereo):
        g = groups.of[k]
        if g < 0:
            continue
        for j, point_id in enumerate(s.point.tolist()):
            if point_id in excluded:
                continue
            if point_id not in index:
                index[point_id] = len(ids)
                ids.append(point_id)
                group.append(g)
            elif group[index[point_id]] != g:
                continue
            position.append(k)
            track.append(index[point_id])
            row.append(j)
            pixels.append((s.x0[j], s.x1[j]))
    pixels = np.array(pixels, dtype=float).reshape(-1, 2, 2).transpose(1, 0, 2)
    return Tracks(np.array(ids, int), np.array(group, int), np.array(position, int),
                  np.array(track, int), np.array(row, int), pixels)


def reference_points(tracks: Tracks, reconstructions, L: np.ndarray,
                     motions: np.ndarray) -> np.ndarray:
    """(M, 3) every point from the first position that sees it, carried to its group's
    reference position, in L's Euclidean frame; motions (n, 4, 4) X_k = M_k X_ref."""
    points = np.full((len(tracks.ids), 3), np.nan)
    first = np.unique(tracks.track, return_index=True)[1]
    for j, o in zip(np.unique(tracks.track), first):
        k = tracks.position[o]
        x = L @ reconstructions[k].points[tracks.row[o]]
        x = np.linalg.solve(motions[k], x / x[3])
        points[j] = x[:3] / x[3]
    return points


class BundleSolution(NamedTuple):
    """The bundle's optimum.

    L               (4, 4); motions (n, 4, 4) X_k = M_k X_ref (identity at references,
                    NaN at positions in no group); points (M, 3) at the references
    rms_px          RMS image distance (px per point per camera)
    jacobian        sparse (rows, unknowns): L (8), the moving positions (6 each), the
                    points (3 each); constraint rows last
    residuals       (rows,) at the optimum
    image_rows      how many of the rows are image residuals (the rest: constraints)
    residual_ratio  UpgradeChecks.residual_ratio
    observed        checks.unobserved of the Jacobian
    """

    L: np.ndarray
    motions: np.ndarray
    points: np.ndarray
    rms_px: float
    jacobian: object
    residuals: np.ndarray
    image_rows: int
    residual_ratio: float
    observed: float


def bundle(L: np.ndarray, motions: np.ndarray, tracks: Tracks, groups: Groups,
           reconstructions, cameras, use_skew: bool, square_pixels: bool) -> BundleSolution:
    """Maximum likelihood (module doc) from L (4, 4) and motions (n, 4, 4), by Ceres
    (least_squares.devernay_bundle)."""
    sign = float(np.sign(L[0, 0]))
    L = L / abs(L[0, 0])
    moving = [k for k in range(len(groups.of)) if groups.of[k] >= 0
              and k not in groups.references]
    label = np.zeros(len(groups.of), int)
    label[moving] = np.arange(1, len(moving) + 1)
    start = reference_points(tracks, reconstructions, L, motions)
    lower, solved_motions, points, solved = least_squares.devernay_bundle(
        params_from_lower(L), sign,
        np.array([np.concatenate([poses.rotvec_from_matrix(motions[k][:3, :3]),
                                  motions[k][:3, 3]]) for k in moving]).reshape(-1, 6),
        start, label[tracks.position], tracks.track, pixel_rows(tracks.pixels),
        cameras=cameras, skew_weight=SKEW_WEIGHT if use_skew else 0.0,
        aspect_weight=ASPECT_WEIGHT if square_pixels else 0.0,
        max_iterations=_BUNDLE_ITERATIONS)
    constraint_rows = NUM_CONSTRAINT_ROWS * (int(use_skew) + int(square_pixels))
    image_rows = 4 * len(tracks.track)
    image = solved.residuals[:image_rows]
    solved_all = np.array(motions, dtype=float)
    for k, params in zip(moving, solved_motions):
        solved_all[k] = displacement_from_params(params)
    rms = math.sqrt(np.mean(image.reshape(-1, 2)**2) * 2)
    used = sorted(set(tracks.position.tolist()))
    ratio = residual_ratio(image, [reconstructions[k] for k in used], len(tracks.ids),
                           len(moving) + 1)
    return BundleSolution(lower_from_params(lower, sign), solved_all, points, rms,
                          solved.jacobian, solved.residuals, image_rows, ratio,
                          unobserved(solved.jacobian, constraint_rows=constraint_rows))


def best_bundle(starts: Sequence[tuple[np.ndarray, np.ndarray]], tracks, groups,
                reconstructions, cameras, use_skew, square_pixels) -> BundleSolution:
    """The bundle from each start (L, motions) of the best §5 solutions; the least
    image distance wins (bench_weak seed 43: the best §5 solution's bundle stopped in a
    local minimum, focal lengths 12 % off at 0.67 px, the second's reached the right
    rig)."""
    bundled = [bundle(L, motions, tracks, groups, reconstructions, cameras, use_skew,
                      square_pixels) for L, motions in starts]
    return min(bundled, key=lambda solution: solution.rms_px)


def _euclidean_cameras(L: np.ndarray, motions: np.ndarray, cameras) -> np.ndarray:
    """(n, 2, 3, 4): camera c at position k, P_c L^-1 M_k, of a point at its reference."""
    L_inverse = np.linalg.inv(L)
    return np.stack([[P @ L_inverse @ M for P in cameras] for M in motions])


def _track_errors(P: np.ndarray, positions: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """(r,) squared image distance (both cameras) of a track's r observations (positions
    (r,), pixels (2, r, 2)) to its point triangulated linearly (DLT) from all of them;
    P (n, 2, 3, 4) the cameras of every position."""
    cams = P[positions].reshape(-1, 3, 4)                      # (2 r, 3, 4)
    xy = pixels.transpose(1, 0, 2).reshape(-1, 2)
    A = np.concatenate([xy[:, :1] * cams[:, 2] - cams[:, 0], xy[:, 1:] * cams[:, 2] - cams[:, 1]])
    X = np.linalg.svd(A)[2][-1]
    projected = cams @ X
    with np.errstate(divide="ignore", invalid="ignore"):
        distance = projected[:, :2] / projected[:, 2:] - xy
    squared = np.sum(distance.reshape(len(positions), 2, 2)**2, axis=(1, 2))
    return np.where(np.isfinite(squared), squared, np.inf)


def consistent(solution: BundleSolution, tracks: Tracks, cameras) -> np.ndarray:
    """(m,) bool: the observations consistent with the solution's rig and motions.

    Every track is triangulated from all its observations (the solution's points are
    not needed: tracks may hold others); the bound is _OUTLIER_CHI2_RATIO times the
    median squared image distance (or _MIN_OUTLIER_PX), and a track's worst
    observation beyond it is dropped and the track triangulated again, until the rest
    agree: one wrong observation costs its track only itself."""
    P = _euclidean_cameras(solution.L, np.nan_to_num(solution.motions), cameras)
    order = np.argsort(tracks.track, kind="stable")
    rows_of = np.split(order, np.flatnonzero(np.diff(tracks.track[order])) + 1)
    errors = np.concatenate([_track_errors(P, tracks.position[r], tracks.pixels[:, r])
                             for r in rows_of])
    bound = max(_OUTLIER_CHI2_RATIO * float(np.median(errors)), _MIN_OUTLIER_PX**2)
    keep = np.zeros(len(tracks.track), bool)
    for rows in rows_of:
        while len(rows):
            squared = _track_errors(P, tracks.position[rows], tracks.pixels[:, rows])
            worst = int(np.argmax(squared))
            if squared[worst] < bound:
                keep[rows] = True
                break
            rows = np.delete(rows, worst)
    return keep


def selected(tracks: Tracks, keep: np.ndarray) -> Tracks:
    """The observations `keep` (m,) bool of tracks, the points renumbered."""
    used, track = np.unique(tracks.track[keep], return_inverse=True)
    return Tracks(tracks.ids[used], tracks.group[used], tracks.position[keep], track,
                  tracks.row[keep], tracks.pixels[:, keep])
