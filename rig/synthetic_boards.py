"""A synthetic rig without overlapping views around a target of several boards, with exact
truth (tests, bench/multi_board.py).

The "ring" scene: C cameras at the rig's centre pointing outward, 360 / C degrees apart
in yaw (about the rig's vertical, camera 0's -y), each with a horizontal field of view
fov_deg; the object is B boards on an arc around the rig, facing its centre, board k at
azimuth (k - (B - 1) / 2) * board_spacing_deg and radius `radius`, pitched by
+-board_pitch_deg in turn; the rig turns (yaw at random) and sways (pitch/roll within 15
degrees, a few centimetres) in the middle.  With boards spaced
closer than the cameras, a camera between two boards sees both (that links the boards),
while no two cameras see one board at the same time when fov + a board's width < the
cameras' spacing (checked by the tests on the scene itself).  Truth and noise come from
separately seeded generators, as in rig.synthetic.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from rigcal.calib import poses, project
from rigcal.rig.observations import RigObservations
from rigcal.targets.detections import (DetectorInfo, Detections, PointSet, target_info,
                                       write_detections)
from rigcal.targets.specs.base import TargetSpec
from rigcal.targets.specs.loader import format_spec, spec_from_fields
from rigcal.targets.specs.multi import MultiBoardSpec

#: ring_scene's noise, px per coordinate; its boards' names and ArUco dictionaries.
SIGMA_PX = 0.3
BOARD_NAMES = ("left", "middle", "right")
DICTIONARIES = ("DICT_4X4_100", "DICT_5X5_100", "DICT_6X6_100")


@dataclasses.dataclass(frozen=True)
class BoardRing:
    """The scene's truth.

    board_points     (P, 3) every board's points in its own frame, stacked
    point_board      (P,) board of each point
    object_from_board  Pose (B,): board k in the object frame (board 0's: identity)
    cam_from_rig     Pose (C,) (camera 0's: identity)
    rig_from_object  Pose (M,)
    pixels           (C, M, P, 2) exact pixels, NaN where not seen
    model, params (N,), image_size: every camera's
    """

    board_points: np.ndarray
    point_board: np.ndarray
    object_from_board: poses.Pose
    cam_from_rig: poses.Pose
    rig_from_object: poses.Pose
    pixels: np.ndarray
    model: str
    params: np.ndarray
    image_size: tuple[int, int]

    def observations(self, *, sigma_px: float, seed: int) -> RigObservations:
        """The pixels with Gaussian noise of sigma_px per coordinate (seeded apart)."""
        noise = np.random.default_rng(seed).normal(0.0, sigma_px, self.pixels.shape)
        C, M = self.pixels.shape[:2]
        return RigObservations(self.board_points, self.pixels + noise, (self.model,) * C,
                               (self.image_size,) * C, tuple(f"cam{c}" for c in range(C)),
                               tuple(f"pos{j:03d}" for j in range(M)))

    def board_views(self) -> np.ndarray:
        """(C, M, B) number of points of each board each camera sees at each position."""
        seen = np.isfinite(self.pixels[..., 0])
        B = self.object_from_board.R.shape[0]
        return np.stack([seen[..., self.point_board == b].sum(axis=-1) for b in range(B)],
                        axis=-1)


def _yaw(degrees: float) -> np.ndarray:
    """Rotation about the rig's vertical (camera 0's y axis, pointing down)."""
    return poses.matrix_from_rotvec(np.array([0.0, math.radians(degrees), 0.0]))


def board_ring(board: TargetSpec, *, num_cameras: int = 4, num_boards: int = 3,
               num_positions: int = 40, radius: float = 1.5, board_spacing_deg: float = 50.0,
               fov_deg: float = 50.0, board_pitch_deg: float = 20.0,
               image_size: tuple[int, int] = (640, 480),
               min_points: int = 6, seed: int = 0) -> BoardRing:
    """The ring scene (module docstring) with `board`'s points on every board (z = 0 in its
    frame, seen from -z); views of fewer than min_points points of a board are dropped."""
    rng = np.random.default_rng(seed)
    w, h = image_size
    f = 0.5 * w / math.tan(math.radians(fov_deg) / 2)
    params = np.array([f, f, (w - 1) / 2, (h - 1) / 2])
    points = board.points()
    # board k, in the ring's frame (centre of the rig's travel, y down): its z axis outward
    ring_from_board = []
    for k in range(num_boards):
        # columns: x, y, z of the board; pitched +-board_pitch_deg in turn (Zhang needs
        # views of the boards at different tilts, not only about the vertical)
        pitch = math.radians(board_pitch_deg * (1 if k % 2 == 0 else -1))
        yaw = _yaw((k - (num_boards - 1) / 2) * board_spacing_deg)
        R = yaw @ poses.matrix_from_rotvec([pitch, 0.0, 0.0])
        ring_from_board.append((R, yaw @ np.array([0.0, 0.0, radius]) - R @ points.mean(axis=0)))
    board0_from_ring = poses.invert(*ring_from_board[0])   # the object frame is board 0's
    object_from_board = [poses.compose(*board0_from_ring, *p) for p in ring_from_board]
    # the cameras on the rig's body, 5 cm out from its centre; the rig frame is camera 0's
    body_from_cam = [(_yaw(360.0 * c / num_cameras),
                      _yaw(360.0 * c / num_cameras) @ [0.0, 0.0, 0.05])
                     for c in range(num_cameras)]
    cam_from_rig = [poses.compose(*poses.invert(*p), *body_from_cam[0]) for p in body_from_cam]
    rig_from_object = []
    for _ in range(num_positions):
        tilt = np.radians(rng.uniform(-15, 15, 2))
        R = poses.matrix_from_rotvec([tilt[0], 0.0, tilt[1]]) @ _yaw(rng.uniform(0, 360)).T
        body_from_ring = (R, rng.uniform(-0.15, 0.15, 3) * [1, 0.3, 1])
        rig_from_object.append(poses.compose(
            *poses.invert(*body_from_cam[0]),
            *poses.compose(*body_from_ring, *ring_from_board[0])))
    board_of = np.repeat(np.arange(num_boards), len(points))
    stacked = np.tile(points, (num_boards, 1))
    pixels = np.full((num_cameras, num_positions, len(stacked), 2), np.nan)
    for c, (Rc, tc) in enumerate(cam_from_rig):
        for j, (Rj, tj) in enumerate(rig_from_object):
            for b, (Rb, tb) in enumerate(object_from_board):
                R, t = poses.compose(Rc, tc, *poses.compose(Rj, tj, Rb, tb))
                in_cam = poses.transform(R, t, points)
                facing = (R @ [0.0, 0.0, -1.0]) @ -(R @ points.mean(axis=0) + t) > 0
                uv = project(in_cam, "pinhole", params)
                inside = facing & (in_cam[:, 2] > 0.1) & np.all(
                    (uv >= 0) & (uv <= [w - 1, h - 1]), axis=1)
                if inside.sum() >= min_points:
                    pixels[c, j, (board_of == b)] = np.where(inside[:, None], uv, np.nan)
    stack = lambda ps: poses.Pose(np.array([p[0] for p in ps]), np.array([p[1] for p in ps]))
    return BoardRing(stacked, board_of, stack(object_from_board), stack(cam_from_rig),
                     stack(rig_from_object), pixels, "pinhole", params, image_size)


def three_charuco() -> MultiBoardSpec:
    """ring_scene's target: three ChArUco boards (10 x 7 squares of 50 mm, 35 mm markers)
    told apart by their dictionaries."""
    board = {"kind": "charuco", "squares_x": 10, "squares_y": 7, "square_size": 0.05,
             "marker_size": 0.035}
    return spec_from_fields({"kind": "multi", "name": "three_charuco", "boards": [
        {"name": name, "spec": {**board, "dictionary": d}}
        for name, d in zip(BOARD_NAMES, DICTIONARIES)]})


def ring_scene(seed: int = 0) -> BoardRing:
    """The benchmark's scene: board_ring's defaults with three_charuco, 40 positions."""
    return board_ring(three_charuco().boards[0].spec, num_positions=40, seed=seed)


def write_ring_detections(folder: str | Path, seed: int = 0) -> None:
    """ring_scene(seed) with SIGMA_PX noise (seeded 1000 + seed) as files:
    folder/three_charuco.yaml and one rigcal-detections file per seen view in
    folder/cam<c>/pos<jjj>.json (ids of the multi spec; no image behind them), for
    `rigcal rig --detections folder/cam0 ... --target folder/three_charuco.yaml`."""
    folder = Path(folder)
    spec = three_charuco()
    truth = ring_scene(seed)
    data = truth.observations(sigma_px=SIGMA_PX, seed=1000 + seed)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "three_charuco.yaml").write_text(format_spec(spec))
    ids = spec.point_ids()
    for c in range(data.num_cameras):
        (folder / f"cam{c}").mkdir(exist_ok=True)
        for j in np.flatnonzero(data.seen[c].any(axis=1)):
            seen = data.seen[c, j]
            name = data.position_names[j]
            write_detections(folder / f"cam{c}" / f"{name}.json", Detections(
                f"cam{c}/{name}.png", "0" * 64, truth.image_size, target_info(spec),
                DetectorInfo("synthetic", "1", {"sigma_px": SIGMA_PX}),
                PointSet(ids[seen], data.pixels[c, j, seen])))
