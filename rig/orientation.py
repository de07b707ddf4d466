"""A symmetric board's labelling made consistent across the cameras and positions of a rig.

A planar target whose points map onto themselves when it is turned about its normal (a
chessboard of even cols + rows by 180°, a square one also by 90°; any corners.vnl grid, since
mrcal records no colours) can be labelled by a detector in 2 or 4 ways that fit a view equally
well.  For one camera a turned labelling is only the board seen turned: its pose absorbs it and
the intrinsics are unchanged (Zhang's homographies and the single-camera bundle fit it as
well).  What it breaks is the rig: camera b's labelling relative to camera a's at a position
decides the cam_b_from_cam_a that position gives.  A view whose detector decided the
orientation (colour parity, tag ids, an orientation dot: RigObservations.orientation_known)
keeps its labels; the others are chosen here from the per-view poses (rig.per_view), before
INITIAL averages them:

1. relative poses, along the co-visibility tree: each position two cameras share gives one
   candidate child_from_parent per relative turn; the candidate most positions agree with is
   the rig's (a wrong turn's candidate is the right one composed with a half (quarter) turn
   about that position's board normal: 180° (90°) away from it, and from the other positions'
   wrong candidates by twice the angle between the normals), and every position keeps the
   turn closest to it;
2. per position, every camera's rig_from_target under each of its turns; the turns that make
   them agree, with as few views relabelled as possible (turning every view of a position
   together is the same rig: the board's pose absorbs it).

Turns are counted in the board's cyclic group: turns[c, j] = k means the input's labels of
view (c, j) were corrected by k turns of 360°/order (BoardSymmetry).
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple, Sequence

import numpy as np

from rigcal.calib import poses
from rigcal.calib.pnp import solve_pnp
from rigcal.errors import InputError, listed
from rigcal.rig.mean_rotation import mean_rotation
from rigcal.rig.observations import RigObservations
from rigcal.rig.per_view import ViewCalibration, covisibility_tree

def _nearest(points: np.ndarray, queries: np.ndarray, block: int = 512
             ) -> tuple[np.ndarray, np.ndarray]:
    """(distance (Q,), index (Q,)) of each query's nearest point (P, 3), by blocks of
    queries (boards hold at most a few thousand points; no k-d tree to import)."""
    distance, index = np.empty(len(queries)), np.empty(len(queries), int)
    for start in range(0, len(queries), block):
        d2 = np.sum((queries[start:start + block, None] - points[None]) ** 2, axis=-1)
        index[start:start + block] = np.argmin(d2, axis=1)
        distance[start:start + block] = np.sqrt(d2[np.arange(len(d2)),
                                                    index[start:start + block]])
    return distance, index


#: Points map onto each other under a turn when they are closer than this fraction of the
#: target's extent (specs place them exactly; corners.vnl boards are built from the spacing).
MATCH_TOLERANCE = 1e-6
#: Two pose estimates agree when their rotations differ by less than this (rad) and their
#: translations by less than this fraction of the typical camera-to-board distance.  Right
#: labellings agree to ~0.01 (per-view poses, trinocular rig: median 0.3°, at most 2°); a wrong
#: turn is 180° (90°) from the right one, and two positions' wrong candidates agree only when
#: their board normals are within AGREEMENT / 2 of each other.
AGREEMENT = 0.1
#: Phase 1 tries the candidates of at most this many shared positions as the rig's (the
#: first ones, in position order): enough for a consensus, bounded cost for M in the 1000s.
MAX_HYPOTHESIS_POSITIONS = 64


@dataclasses.dataclass(frozen=True)
class BoardSymmetry:
    """The turns of a planar target about its normal that map its points onto themselves.

    order  n: 1 (no symmetry, or a 3-D target), 2 (180°) or 4 (90°)
    step   (P,) int: one turn (360°/n) carries point i onto point step[i]
    turn   Pose (R (3, 3), t (3,)) of one turn in the target frame, about `centre`
    centre (3,) the points' centroid, target frame: no turn moves it
    """

    order: int
    step: np.ndarray
    turn: poses.Pose
    centre: np.ndarray

    def permutation(self, turns: int) -> np.ndarray:
        """(P,) int: `turns` turns carry point i onto point permutation(turns)[i]."""
        index = np.arange(len(self.step))
        for _ in range(int(turns) % self.order):
            index = self.step[index]
        return index

    def pose(self, turns: int) -> poses.Pose:
        """`turns` turns (negative: the other way) as a pose of the target frame."""
        R, t = np.eye(3), np.zeros(3)
        for _ in range(int(turns) % self.order):
            R, t = poses.compose(*self.turn, R, t)
        return poses.Pose(R, t)


def board_symmetry(target_points: np.ndarray) -> BoardSymmetry:
    """The symmetry of target_points (P, 3): the largest n in (4, 2) whose turn about the
    points' normal through their centroid maps them onto themselves, else order 1."""
    points = np.asarray(target_points, float)
    centroid = points.mean(axis=0)
    identity = BoardSymmetry(1, np.arange(len(points)), poses.Pose(np.eye(3), np.zeros(3)),
                             centroid)
    _, singular, axes = np.linalg.svd(points - centroid)
    if len(points) < 3 or singular[2] > 1e-9 * singular[0]:
        return identity
    tolerance = MATCH_TOLERANCE * float(np.ptp(points, axis=0).max())
    for order in (4, 2):
        R = poses.matrix_from_rotvec(axes[2] * (2 * np.pi / order))
        turned = (points - centroid) @ R.T + centroid
        distance, step = _nearest(points, turned)
        if np.all(distance <= tolerance) and len(set(step.tolist())) == len(points):
            return BoardSymmetry(order, step, poses.Pose(R, centroid - R @ centroid),
                                 centroid)
    return identity


def with_turns(data: RigObservations, turns: np.ndarray | None) -> RigObservations:
    """`data` with each view's labels corrected by turns (C, M) int (relative to the input's
    labels, as data.view_turns); `data` itself when they are already so (or turns is None)."""
    if turns is None:
        return data
    turns = np.asarray(turns)
    if turns.shape != data.view_turns.shape:
        raise InputError(f"must have shape {data.view_turns.shape}, got {turns.shape}",
                         source="view_turns")
    symmetry = board_symmetry(data.target_points)
    change = (turns - data.view_turns) % symmetry.order
    if not change.any():
        return data
    pixels = np.array(data.pixels)
    weights = None if data.weights is None else np.array(data.weights)
    for k in range(1, symmetry.order):
        views = change == k
        if views.any():
            for values in (pixels, weights):   # a point's weight goes with its pixel
                if values is not None:
                    turned = np.empty_like(values[views])
                    turned[:, symmetry.permutation(k)] = values[views]
                    values[views] = turned
    return dataclasses.replace(data, pixels=pixels, weights=weights,
                               view_turns=turns % symmetry.order)


class Orientation(NamedTuple):
    """What orient_views decided.

    data      the observations relabelled (data.view_turns says how)
    views     the per-view calibrations, their poses turned to the new labels
    warnings  which views were relabelled (one line), and camera pairs whose relative
              labelling the positions they share do not decide
    """

    data: RigObservations
    views: tuple[ViewCalibration, ...]
    warnings: tuple[str, ...]


def orient_views(data: RigObservations, views: Sequence[ViewCalibration],
                 intrinsics: Sequence[np.ndarray], *, reference: int = 0) -> Orientation:
    """The labelling of every view of a symmetric board that the rig explains (module
    docstring), from the per-view calibrations `views` and each camera's intrinsics (C arrays,
    for the PnP poses of the views INITIAL did not calibrate alone); reference: the rig
    frame's camera."""
    symmetry = board_symmetry(data.target_points)
    if symmetry.order == 1 or data.orientation_known[data.usable_views].all():
        return Orientation(data, tuple(views), ())
    by_view = {(v.camera, v.position): v for v in views}
    scale = float(np.median([np.linalg.norm(v.t_cam_from_target) for v in views]))
    cam_from_rig, warnings = _extrinsics(data, by_view, symmetry, scale, reference)
    relabelled = _agreeing(data, _view_poses(data, by_view, intrinsics), cam_from_rig,
                           symmetry, scale)
    change = (relabelled.view_turns - data.view_turns) % symmetry.order
    turned_views = tuple(_turned_view(v, symmetry, change[v.camera, v.position]) for v in views)
    return Orientation(relabelled, turned_views,
                       tuple(_relabelled_warning(data, change, symmetry)) + tuple(warnings))


def orient_to_rig(data: RigObservations, rig) -> Orientation:
    """The labelling of every view of a symmetric board that a calibrated `rig`
    (calib.camera.CameraRig of data's cameras) explains: step 2 of the module docstring
    with its cam_from_rig, each view's pose by PnP with its intrinsics.  For views no
    calibration relabelled, e.g. held-out positions (views is empty in the result)."""
    symmetry = board_symmetry(data.target_points)
    if symmetry.order == 1 or data.orientation_known[data.usable_views].all():
        return Orientation(data, (), ())
    view_poses = _view_poses(data, {}, [camera.params for camera in rig.cameras])
    if not view_poses:
        return Orientation(data, (), ())
    scale = float(np.median([np.linalg.norm(pose.t) for pose in view_poses.values()]))
    relabelled = _agreeing(data, view_poses, [c.cam_from_rig for c in rig.cameras], symmetry,
                           scale)
    change = (relabelled.view_turns - data.view_turns) % symmetry.order
    return Orientation(relabelled, (), tuple(_relabelled_warning(data, change, symmetry)))


def _agreeing(data, view_poses, cam_from_rig, symmetry, scale) -> RigObservations:
    """`data` relabelled so that at every position its views' rig_from_target agree
    (_position_turns), from view_poses {(c, j): cam_from_target as labelled}."""
    by_position: dict[int, dict[int, poses.Pose]] = {}
    for (c, j), pose in view_poses.items():
        by_position.setdefault(j, {})[c] = pose
    turns = np.array(data.view_turns)
    for j, seen in by_position.items():
        for c, k in _position_turns(data, j, seen, cam_from_rig, symmetry, scale).items():
            turns[c, j] = (turns[c, j] + k) % symmetry.order
    return with_turns(data, turns)


def _turned_view(view: ViewCalibration, symmetry: BoardSymmetry, k: int) -> ViewCalibration:
    """The view's pose for labels corrected by k turns: cam_from_target ∘ turn^-k."""
    if k == 0:
        return view
    R, t = poses.compose(view.R_cam_from_target, view.t_cam_from_target,
                         *symmetry.pose(-k))
    return dataclasses.replace(view, R_cam_from_target=R, t_cam_from_target=t)


def _distances(R_a, t_a, R_b, t_b, scale: float) -> np.ndarray:
    """max(rotation angle, |translation difference| / scale) of poses (..., 3, 3), (..., 3)
    broadcast against each other."""
    cosine = (np.einsum("...ij,...ij->...", R_a, R_b) - 1) / 2
    angle = np.arccos(np.clip(cosine, -1, 1))
    return np.maximum(angle, np.linalg.norm(t_a - t_b, axis=-1) / scale)


# ------------------------------------------------- 1. relative poses --

def _extrinsics(data, by_view, symmetry, scale, reference):
    """cam_from_rig (C Poses) of the labelling most positions agree on, along the
    co-visibility tree, and warnings for the edges that labelling does not decide."""
    cam_from_rig: list[poses.Pose | None] = [None] * data.num_cameras
    cam_from_rig[reference] = poses.Pose(np.eye(3), np.zeros(3))
    warnings = []
    for parent, child in covisibility_tree(data, list(by_view.values()), reference):
        shared = [j for j in range(data.num_positions)
                  if (parent, j) in by_view and (child, j) in by_view]
        R, t, allowed = _candidates(data, by_view, symmetry, parent, child, shared)
        pose, agree, rival = _consensus(R, t, allowed, scale)
        if rival * 2 > agree:
            warnings.append(
                f"the board's labelling of camera {data.camera_names[child]!r} relative to "
                f"{data.camera_names[parent]!r} is ambiguous: {agree} of their {len(shared)} "
                f"shared position(s) agree with one labelling, {rival} with another (more "
                "positions with differently tilted boards decide it)")
        cam_from_rig[child] = poses.compose(*pose, *cam_from_rig[parent])
    return cam_from_rig, warnings


def _candidates(data, by_view, symmetry, parent, child, shared):
    """child_from_parent at each shared position under each relative turn k of the child's
    labels: R (J, n, 3, 3), t (J, n, 3), allowed (J, n) bool (only k = 0 when both views'
    orientation is known)."""
    n = symmetry.order
    R, t = np.empty((len(shared), n, 3, 3)), np.empty((len(shared), n, 3))
    allowed = np.ones((len(shared), n), bool)
    for a, j in enumerate(shared):
        p, c = by_view[parent, j], by_view[child, j]
        target_from_parent = poses.invert(p.R_cam_from_target, p.t_cam_from_target)
        for k in range(n):
            turned = poses.compose(c.R_cam_from_target, c.t_cam_from_target, *symmetry.pose(-k))
            R[a, k], t[a, k] = poses.compose(*turned, *target_from_parent)
        if data.orientation_known[parent, j] and data.orientation_known[child, j]:
            allowed[a, 1:] = False
    return R, t, allowed


def _consensus(R, t, allowed, scale):
    """(the relative pose, number of positions agreeing with it, the most positions agreeing
    with a pose that is not it): the candidate that minimizes the sum over positions of its
    distance to their nearest allowed candidate, each capped at AGREEMENT; the pose is the
    mean of the positions' candidates nearest to it."""
    hypotheses = np.argwhere(allowed[:MAX_HYPOTHESIS_POSITIONS])             # (H, 2)
    HR, Ht = R[hypotheses[:, 0], hypotheses[:, 1]], t[hypotheses[:, 0], hypotheses[:, 1]]
    d = _distances(HR[:, None, None], Ht[:, None, None], R[None], t[None], scale)
    d = np.where(allowed[None], d, np.inf)                                   # (H, J, n)
    nearest = d.min(axis=2)
    best = int(np.argmin(np.minimum(nearest, AGREEMENT).sum(axis=1)))
    agrees = nearest[best] < AGREEMENT
    far = _distances(HR, Ht, HR[best], Ht[best], scale) >= AGREEMENT
    rival = int((nearest[far] < AGREEMENT).sum(axis=1).max()) if far.any() else 0
    chosen = np.argmin(d[best], axis=1)
    use = np.flatnonzero(agrees) if agrees.any() else np.arange(len(chosen))
    mean_R = mean_rotation(R[use, chosen[use]]).R
    return poses.Pose(mean_R, t[use, chosen[use]].mean(axis=0)), int(agrees.sum()), rival


# ------------------------------------------------- 2. per position --

def _view_poses(data, by_view, intrinsics) -> dict[tuple[int, int], poses.Pose]:
    """cam_from_target (as labelled) of every usable view: the per-view calibration's, else
    PnP with the camera's intrinsics (a view PnP cannot place keeps its labels)."""
    out = {}
    for c, j in zip(*np.nonzero(data.usable_views)):
        c, j = int(c), int(j)
        view = by_view.get((c, j))
        if view is not None:
            out[c, j] = poses.Pose(view.R_cam_from_target, view.t_cam_from_target)
            continue
        seen = data.seen[c, j]
        try:
            pnp = solve_pnp(data.target_points[seen], data.pixels[c, j, seen],
                            model=data.models[c], params=intrinsics[c])
        except InputError:
            continue
        out[c, j] = poses.Pose(pnp.R_cam_from_target, pnp.t_cam_from_target)
    return out


def _position_turns(data, j, seen, cam_from_rig, symmetry, scale) -> dict[int, int]:
    """The turn of each camera's view at position j that makes their rig_from_target agree:
    every allowed turn of the anchor (a camera whose view is oriented, else the one seeing
    most points) is tried, each other camera takes its turn nearest to the anchor's pose;
    the least total disagreement wins, then the fewest relabelled views.  Poses are compared
    by their rotation and the board centre's place in the rig, which a turn about that centre
    leaves alone: turning every view together then costs exactly the same."""
    cameras = sorted(seen)
    if len(cameras) < 2:
        return {}
    known = {c: bool(data.orientation_known[c, j]) for c in cameras}
    n = symmetry.order
    R, centre_in_rig = {}, {}
    for c in cameras:
        rig_from_target = poses.compose(*poses.invert(*cam_from_rig[c]), *seen[c])
        centre_in_rig[c] = poses.transform(*rig_from_target, symmetry.centre)
        for k in range(n):
            R[c, k] = rig_from_target.R @ symmetry.pose(-k).R
    anchor = max(cameras, key=lambda c: (known[c], data.seen[c, j].sum(), -c))
    tried = []
    for k_anchor in ([0] if known[anchor] else range(n)):
        turns, cost = {anchor: k_anchor}, 0.0
        for c in cameras:
            if c == anchor:
                continue
            d = {k: float(_distances(R[c, k], centre_in_rig[c], R[anchor, k_anchor],
                                     centre_in_rig[anchor], scale))
                 for k in ([0] if known[c] else range(n))}
            turns[c] = min(d, key=d.get)
            cost += min(d[turns[c]], AGREEMENT)
        tried.append((cost, sum(k != 0 for k in turns.values()), turns))
    least = min(cost for cost, _, _ in tried)
    return min((t for t in tried if t[0] <= least + 1e-9), key=lambda t: t[1])[2]


def _relabelled_warning(data, change, symmetry) -> list[str]:
    """The one line naming the relabelled views (empty when none)."""
    views = [f"{data.camera_names[c]}/{data.position_names[j]}"
             + ("" if symmetry.order == 2 else f" ({360 // symmetry.order * int(change[c, j])}°)")
             for c, j in zip(*np.nonzero(change))]
    if not views:
        return []
    turn = "180°" if symmetry.order == 2 else "a multiple of 90°"
    return [f"relabelled {len(views)} view(s) of the symmetric board (turned {turn}) to agree "
            f"with the rig: {listed(views)}"]
