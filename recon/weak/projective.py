"""Projective reconstruction with a weakly calibrated rig, and the matches file.

At every rig position the matched points are reconstructed in the rig's fixed
projective basis (seed 001 §2): the projective cameras P0, P1 of
fundamental.projective_cameras never change, so two positions' reconstructions
differ by a collineation H12 (seed 001 eq. 1), which the devernay package exploits.

Each match is first corrected to satisfy the epipolar constraint exactly with
the optimal (Hartley-Sturm) correction — a projectively invariant criterion —
then intersected linearly, so the reconstruction does not depend on the basis.

Matches file (vnl, whitespace separated, '#' comments):

    # position camera point x y
    0 0 17 312.25 208.5      # position 0, camera 0 of the rig, point id 17
    0 1 17 280.10 209.0

The same point id names the same physical point across positions.
"""
from __future__ import annotations

import math
import os
from typing import NamedTuple

import numpy as np

from rigcal.calib import _validation as check
from rigcal.calib.triangulation import hartley_sturm_correction
from rigcal.errors import InputError
from rigcal.recon.table import Row, Table, read_table

MATCHES_HEADER = "# position camera point x y"
_COLUMNS = ("position", "camera", "point", "x", "y")


class Matches(NamedTuple):
    """Matched image points of a stereo rig at several positions (rows of the file).

    position  (M,) int rig position
    camera    (M,) int 0 or 1
    point     (M,) int point id (same id: same physical point)
    xy        (M, 2) pixels
    """

    position: np.ndarray
    camera: np.ndarray
    point: np.ndarray
    xy: np.ndarray

    @property
    def positions(self) -> np.ndarray:
        """Sorted distinct positions (n,)."""
        return np.unique(self.position)

    def stereo(self, position: int) -> "StereoMatches":
        """Points seen by both cameras at `position`, sorted by id."""
        rows = self.position == position
        ids0 = dict(zip(self.point[rows & (self.camera == 0)],
                        self.xy[rows & (self.camera == 0)]))
        ids1 = dict(zip(self.point[rows & (self.camera == 1)],
                        self.xy[rows & (self.camera == 1)]))
        common = np.array(sorted(set(ids0) & set(ids1)), dtype=int)
        if len(common) == 0:
            return StereoMatches(common, np.zeros((0, 2)), np.zeros((0, 2)))
        return StereoMatches(common, np.array([ids0[i] for i in common]),
                             np.array([ids1[i] for i in common]))


class StereoMatches(NamedTuple):
    """point (N,) ids; x0, x1 (N, 2) pixels in cameras 0 and 1."""

    point: np.ndarray
    x0: np.ndarray
    x1: np.ndarray


def read_matches(path: str | os.PathLike) -> Matches:
    """Reads a matches vnl file (module doc; recon.table reads it).  Errors name the
    file, line and column."""
    table = read_table(path, _COLUMNS, what="matches")
    keys = [_key(table, row) for row in table]
    table.check_unique(keys, _COLUMNS[:3])
    xy = [(table.number(row, "x"), table.number(row, "y")) for row in table]
    integer = np.array(keys, dtype=int).reshape(-1, 3)
    return Matches(integer[:, 0], integer[:, 1], integer[:, 2], np.array(xy, dtype=float))


def _key(table: Table, row: Row) -> tuple[int, int, int]:
    """(position, camera, point) of a row of the matches table."""
    return (table.integer(row, "position"),
            table.integer(row, "camera", maximum=1, meaning="a stereo rig: camera 0 or 1"),
            table.integer(row, "point"))


def format_matches(matches: Matches) -> str:
    """Matches -> vnl text (module doc)."""
    lines = [MATCHES_HEADER] + [
        f"{p} {c} {i} {x:.6f} {y:.6f}"
        for p, c, i, (x, y) in zip(matches.position, matches.camera, matches.point, matches.xy)]
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------ reconstruction --

class ProjectiveReconstruction(NamedTuple):
    """Points in the rig's projective basis at one position.

    points         (N, 4) homogeneous, unit norm, sign with the last coordinate >= 0
    corrected0/1   (N, 2) the optimally corrected pixels (exact epipolar matches)
    correction_px  (N,) sqrt(|x0 - c0|^2 + |x1 - c1|^2), the Hartley-Sturm cost (px)
    """

    points: np.ndarray
    corrected0: np.ndarray
    corrected1: np.ndarray
    correction_px: np.ndarray


def fundamental_of(P0: np.ndarray, P1: np.ndarray) -> np.ndarray:
    """F (3, 3), x1^T F x0 = 0, of projective cameras P0, P1 (3, 4) (HZ §9.2.2)."""
    centre0 = np.linalg.svd(P0)[2][-1]
    e1 = P1 @ centre0
    cross = np.array([[0, -e1[2], e1[1]], [e1[2], 0, -e1[0]], [-e1[1], e1[0], 0]])
    F = cross @ P1 @ np.linalg.pinv(P0)
    return F / np.linalg.norm(F)


def triangulate_homogeneous(P0: np.ndarray, P1: np.ndarray, x0: np.ndarray,
                            x1: np.ndarray) -> np.ndarray:
    """Linear (DLT) intersection, HZ §12.2: x0, x1 (N, 2) -> unit points (N, 4)."""
    rows = np.stack([x0[:, 0:1] * P0[2] - P0[0], x0[:, 1:2] * P0[2] - P0[1],
                     x1[:, 0:1] * P1[2] - P1[0], x1[:, 1:2] * P1[2] - P1[1]], axis=1)
    X = np.linalg.svd(rows)[2][:, -1, :]
    return X * np.where(X[:, 3:] < 0, -1.0, 1.0)


def projective_reconstruction(x0, x1, P0, P1) -> ProjectiveReconstruction:
    """Reconstruct matches (x0, x1 (N, 2) pixels) in the basis of P0, P1 (3, 4).

    Optimal correction (Hartley-Sturm, via calib.triangulation) with the F of
    the pair, then linear intersection of the corrected, exactly epipolar, rays.
    Returns ProjectiveReconstruction.
    """
    x0 = check.rows(x0, "x0", 2)
    x1 = check.rows(x1, "x1", 2)
    check.same_count(x0, "x0", x1, "x1")
    P0 = check.shaped(P0, "P0", (3, 4))
    P1 = check.shaped(P1, "P1", (3, 4))
    c0, c1 = hartley_sturm_correction(x0, x1, fundamental_of(P0, P1))
    if not (np.all(np.isfinite(c0)) and np.all(np.isfinite(c1))):
        bad = int(np.flatnonzero(~np.all(np.isfinite(np.hstack([c0, c1])), axis=1))[0])
        raise InputError(f"match {bad} lies at an epipole: no epipolar line", source="x0")
    cost = np.sqrt(np.sum((x0 - c0)**2, axis=1) + np.sum((x1 - c1)**2, axis=1))
    return ProjectiveReconstruction(triangulate_homogeneous(P0, P1, c0, c1), c0, c1, cost)


def project_homogeneous(P: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of homogeneous points (N, 4) through P (3, 4)."""
    h = points @ P.T
    return h[:, :2] / h[:, 2:]


# ------------------------------------------------------ disparity space --

#: The projective cameras of disparity space (seed 001 §5: a rectified pair's
#: disparity map is a projective reconstruction (x, y, d, 1)): P0 (x, y, d, 1) =
#: (x, y) and P1 (x, y, d, 1) = (x - d, y), x0 - x1 = d on a rectified pair.
DISPARITY_CAMERAS = np.array([[[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1]],
                              [[1.0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]]])


def disparity_cameras(origin) -> np.ndarray:
    """(2, 3, 4) DISPARITY_CAMERAS for coordinates (x, y, d) - origin (3,).

    The plane at infinity of disparity space is d = 0, through (0, 0, 0, 1): the
    upgrade's L (seed 001 eq. 9, last row (l, 1)) needs it off the origin, so the
    coordinates are taken relative to an origin of non-zero disparity (e.g. the
    mean (x, y, d) of the matches).
    """
    origin = check.shaped(origin, "origin", (3,))
    if not abs(origin[2]) > 0:
        raise InputError("the origin's disparity must be non-zero (d = 0 is the plane at "
                         "infinity)", source="origin")
    shift = np.eye(4)
    shift[:3, 3] = origin
    return DISPARITY_CAMERAS @ shift


def disparity_origin(cameras: np.ndarray) -> np.ndarray:
    """The origin (3,) of disparity_cameras(origin) = cameras (2, 3, 4)."""
    return np.array([cameras[0][0, 3], cameras[0][1, 3], cameras[0][0, 3] - cameras[1][0, 3]])


def disparity_reconstruction(x0, x1, *, origin=(0.0, 0.0, 1.0)) -> ProjectiveReconstruction:
    """Matches of a rectified pair (x0, x1 (N, 2), equal rows) in disparity space.

    Points (x0, y, x0 - x1) - origin, 1, with y the mean of the two rows: the
    optimal correction onto the rectified epipolar constraint y0 = y1 (each row
    moves half the difference, so correction_px = |y0 - y1| / sqrt(2)).  Returned
    unit norm with the last coordinate > 0, as projective_reconstruction's; their
    cameras are disparity_cameras(origin).  Returns ProjectiveReconstruction.
    """
    x0 = check.rows(x0, "x0", 2)
    x1 = check.rows(x1, "x1", 2)
    check.same_count(x0, "x0", x1, "x1")
    origin = check.shaped(origin, "origin", (3,))
    y = 0.5 * (x0[:, 1] + x1[:, 1])
    points = np.column_stack([np.column_stack([x0[:, 0], y, x0[:, 0] - x1[:, 0]]) - origin,
                              np.ones(len(x0))])
    corrected0 = np.column_stack([x0[:, 0], y])
    corrected1 = np.column_stack([x1[:, 0], y])
    cost = np.abs(x0[:, 1] - x1[:, 1]) / math.sqrt(2)
    return ProjectiveReconstruction(points / np.linalg.norm(points, axis=1, keepdims=True),
                                    corrected0, corrected1, cost)


def disparity_coordinates(points: np.ndarray) -> np.ndarray:
    """(x, y, d) - origin (N, 3) of homogeneous disparity-space points (N, 4)."""
    return points[:, :3] / points[:, 3:]
