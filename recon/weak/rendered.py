"""Rendered images of a weakly calibrated rig with truth: three textured cubes (one
tiled multi-scale texture) seen by a 0.15 m baseline rig at three positions, rotated
by `angle_deg` about non-parallel axes through the scene (recon.synthetic_scene).
Shared by tests/test_weak_images_upgrade.py and bench_weak.bench_images."""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from rigcal.calib import poses
from rigcal.calib.camera import Camera
from rigcal.fileio import atomic_write_bytes
from rigcal.recon import synthetic_scene as ss

IMAGE_SIZE, INTRINSICS = (400, 300), (420.0, 415.0, 200.0, 150.0)
#: Rotation axes of positions 1, 2 (position 0 is the identity).
AXES = ((0.3, 0.9, 0.3), (0.9, 0.2, -0.3))
_SCENE_CENTRE = np.array([0.0, 0.0, 1.8])


def cube_patches() -> list:
    """18 TexturedPatch: three cubes 1.6-2.1 m in front of camera 0."""
    texture = ss.random_texture(np.random.default_rng(3), size=256)
    cubes = (([0.0, 0.0, 1.6], 0.6, [0.5, 0.6, 0.2], 0.004),
             ([-0.45, 0.25, 2.1], 0.45, [0.2, -0.7, 0.4], 0.003),
             ([0.45, -0.2, 2.0], 0.45, [-0.4, 0.3, 0.6], 0.003))
    return [face for centre, size, rotvec, texel in cubes
            for face in ss.box_patches(centre, size, poses.matrix_from_rotvec(rotvec),
                                       texture, texel_m=texel)]


def rig_poses() -> list[poses.Pose]:
    """cam_from_rig of cameras 0 and 1 (camera 0 is the rig frame)."""
    R1 = poses.matrix_from_rotvec(np.radians([0.5, -4.0, 1.0]))
    return [poses.Pose(np.eye(3), np.zeros(3)),
            poses.Pose(R1, -R1 @ np.array([0.15, 0.005, 0.01]))]


def motions(angle_deg: float) -> list[np.ndarray]:
    """(4, 4) rig_from_scene of the 3 positions."""
    out = [np.eye(4)]
    for axis in AXES:
        R = poses.matrix_from_rotvec(np.radians(angle_deg) * np.array(axis)
                                     / np.linalg.norm(axis))
        out.append(poses.matrix_from_pose(R, _SCENE_CENTRE - R @ _SCENE_CENTRE))
    return out


def write_rig_images(folder: str | os.PathLike, *, angle_deg: float = 10.0) -> np.ndarray:
    """Write folder/cam0/posNNN.png, folder/cam1/posNNN.png; returns the truth (H, W, 3):
    the scene point (metres, frame of camera 0 at position 0) under each pixel of
    camera 0 at position 0 (NaN: background)."""
    folder, patches, truth = Path(folder), cube_patches(), None
    for k, D in enumerate(motions(angle_deg)):
        for c, pose in enumerate(rig_poses()):
            R_c, t_c = poses.compose(pose.R, pose.t, D[:3, :3], D[:3, 3])
            camera = Camera("c", "pinhole", list(INTRINSICS), IMAGE_SIZE,
                            poses.Pose(R_c, t_c))
            render = ss.render(camera, patches, supersample=1)
            ok, png = cv2.imencode(".png", render.image)
            if not ok:
                raise RuntimeError("cv2.imencode failed to encode a PNG")
            atomic_write_bytes(folder / f"cam{c}" / f"pos{k:03d}.png", png.tobytes())
            if k == 0 and c == 0:
                truth = render.points
    return truth
