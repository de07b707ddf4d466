"""Synthetic weakly calibrated rigs with ground truth: two pinhole cameras, a random
3-D point cloud moved rigidly in front of the rig to several positions.

Truth and noise come from separate seeded generators, so a change of noise level
keeps the same scene.  Motions come from one table (MOTIONS): "general" (rotations
about random axes: the Euclidean upgrade is determined), "translation" (no
rotation: degenerate) and "parallel_axes" (all rotations about parallel axes:
the absolute conic keeps one free parameter).

    >>> scene = make_scene(positions=3, noise_px=0.5, seed=1)
    >>> scene.pixels.shape            # (positions, 2 cameras, points, 2)
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

from rigcal.calib import poses
from rigcal.errors import InputError

IMAGE_SIZE = (640, 480)


@dataclasses.dataclass(frozen=True)
class WeakRigScene:
    """A stereo rig looking at one rigid cloud at several positions.

    K                 (2, 3, 3) true intrinsics of cameras 0 and 1 (skew allowed)
    cam1_from_cam0    Pose, true extrinsics (metres); the rig frame is camera 0's
    image_size        (width, height) of both cameras
    points            (N, 3) the cloud in the rig frame at position 0 (metres)
    rig_from_rig0     (n, 4, 4) motion of the cloud: X_k = D_k X_0 (D_0 = I)
    pixels_true       (n, 2, N, 2) exact projections [position, camera, point]
    pixels            (n, 2, N, 2) with Gaussian noise noise_px per coordinate
    noise_px          the noise level
    """

    K: np.ndarray
    cam1_from_cam0: poses.Pose
    image_size: tuple[int, int]
    points: np.ndarray
    rig_from_rig0: np.ndarray
    pixels_true: np.ndarray
    pixels: np.ndarray
    noise_px: float

    def projection(self, camera: int) -> np.ndarray:
        """True P (3, 4) of camera 0 or 1, rig frame (camera 0) -> pixels."""
        pose = (poses.Pose(np.eye(3), np.zeros(3)) if camera == 0 else self.cam1_from_cam0)
        return self.K[camera] @ np.column_stack([pose.R, pose.t])

    def displacement(self, k: int) -> np.ndarray:
        """True D_{k,k+1} (4, 4) between successive positions: X_{k+1} = D X_k."""
        return self.rig_from_rig0[k + 1] @ np.linalg.inv(self.rig_from_rig0[k])


def _rotation_about_centre(R: np.ndarray, centre: np.ndarray, shift: np.ndarray) -> np.ndarray:
    D = np.eye(4)
    D[:3, :3] = R
    D[:3, 3] = centre - R @ centre + shift
    return D


def _general(rng: np.random.Generator, centre: np.ndarray) -> np.ndarray:
    axis = rng.normal(size=3)
    angle = np.radians(rng.uniform(15, 30))
    R = poses.matrix_from_rotvec(angle * axis / np.linalg.norm(axis))
    return _rotation_about_centre(R, centre, rng.normal(scale=0.05, size=3))


def _translation(rng: np.random.Generator, centre: np.ndarray) -> np.ndarray:
    return _rotation_about_centre(np.eye(3), centre, rng.normal(scale=0.15, size=3))


def _parallel_axes(rng: np.random.Generator, centre: np.ndarray) -> np.ndarray:
    # Every rotation about the camera's y axis (a turntable), through varying points.
    angle = np.radians(rng.uniform(15, 30)) * rng.choice([-1, 1])
    R = poses.matrix_from_rotvec(np.array([0.0, angle, 0.0]))
    shift = rng.normal(scale=0.05, size=3) * [1, 0, 1]
    return _rotation_about_centre(R, centre, shift)


#: Motion generators: name -> (rng, cloud centre (3,)) -> D (4, 4) from position 0.
MOTIONS: dict[str, Callable[[np.random.Generator, np.ndarray], np.ndarray]] = {
    "general": _general,
    "translation": _translation,
    "parallel_axes": _parallel_axes,
}


def default_intrinsics(*, skew: float = 0.0) -> np.ndarray:
    """(2, 3, 3) two slightly different 640x480 cameras; `skew` px on both."""
    return np.array([[[820.0, skew, 330.0], [0.0, 805.0, 235.0], [0.0, 0.0, 1.0]],
                     [[790.0, skew, 312.0], [0.0, 800.0, 247.0], [0.0, 0.0, 1.0]]])


def default_extrinsics() -> poses.Pose:
    """cam1_from_cam0: camera 1 0.2 m to the right, converging by 4 degrees."""
    R = poses.matrix_from_rotvec(np.radians([0.5, -4.0, 1.0]))
    centre1 = np.array([0.2, 0.005, 0.01])
    return poses.Pose(R, -R @ centre1)


def _project(P: np.ndarray, points: np.ndarray) -> np.ndarray:
    h = points @ P[:, :3].T + P[:, 3]
    return h[:, :2] / h[:, 2:]


def make_scene(*, positions: int = 3, points: int = 60, noise_px: float = 0.0,
               motion: str = "general", skew: float = 0.0, rectified: bool = False,
               seed: int = 0, noise_seed: int | None = None) -> WeakRigScene:
    """A seeded synthetic rig and cloud (module doc).

    positions  n >= 2 rig positions (n - 1 displacements)
    points     N points kept (all visible in both images at every position)
    noise_px   Gaussian pixel noise per coordinate (px)
    motion     key of MOTIONS
    skew       skew of both true cameras (px); 0 for pinhole cameras
    rectified  a rectified pair instead: camera 0's K for both, camera 1 0.2 m to
               the right, no rotation (matches on equal rows, x0 - x1 = disparity)
    seed       the scene's seed; noise_seed (default seed + 1) the noise's
    Returns WeakRigScene.
    """
    if motion not in MOTIONS:
        raise InputError(f"unknown motion {motion!r}; known: {', '.join(MOTIONS)}",
                         source="motion")
    if positions < 2 or points < 8:
        raise InputError("needs positions >= 2 and points >= 8", source="positions")
    rng = np.random.default_rng(seed)
    K, extrinsics = default_intrinsics(skew=skew), default_extrinsics()
    if rectified:
        K = np.stack([K[0], K[0]])
        extrinsics = poses.Pose(np.eye(3), np.array([-0.2, 0.0, 0.0]))
    centre = np.array([0.1, 0.0, 2.5])
    D = np.stack([np.eye(4)] + [MOTIONS[motion](rng, centre) for _ in range(positions - 1)])
    projections = [K[0] @ np.eye(3, 4),
                   K[1] @ np.column_stack([extrinsics.R, extrinsics.t])]
    kept = np.zeros((0, 3))
    while len(kept) < points:
        candidates = centre + rng.uniform(-1, 1, size=(4 * points, 3)) * [0.55, 0.4, 0.45]
        visible = np.ones(len(candidates), bool)
        for Dk in D:
            moved = candidates @ Dk[:3, :3].T + Dk[:3, 3]
            for P in projections:
                depth = moved @ P[2, :3] + P[2, 3]
                x = _project(P, moved)
                visible &= (depth > 0) & np.all((x > 5) & (x < np.array(IMAGE_SIZE) - 5), 1)
        kept = np.vstack([kept, candidates[visible]])
    cloud = kept[:points]
    pixels_true = np.stack([np.stack([_project(P, cloud @ Dk[:3, :3].T + Dk[:3, 3])
                                      for P in projections]) for Dk in D])
    noise_rng = np.random.default_rng(seed + 1 if noise_seed is None else noise_seed)
    pixels = pixels_true + noise_rng.normal(scale=noise_px, size=pixels_true.shape)
    return WeakRigScene(K, extrinsics, IMAGE_SIZE, cloud, D, pixels_true, pixels,
                        float(noise_px))


def matches_text(scene: WeakRigScene) -> str:
    """The scene's noisy pixels as a vnl table `# position camera point x y`."""
    lines = ["# position camera point x y"]
    n, cameras, N, _ = scene.pixels.shape
    for k in range(n):
        for c in range(cameras):
            for i in range(N):
                x, y = scene.pixels[k, c, i]
                lines.append(f"{k} {c} {i} {x:.6f} {y:.6f}")
    return "\n".join(lines) + "\n"


def weak_rig(scene: WeakRigScene, *, method: str = "linear"):
    """The weak calibration the upgrade starts from, estimated from the scene's own pixels:
    F of all positions' matches (`method` of fundamental.estimate_fundamental), the
    projective camera pair in a virtual basis, and one StereoMatches per position.
    Returns (cameras (2, 3, 4), [StereoMatches] (positions,))."""
    from rigcal.recon.weak import fundamental
    from rigcal.recon.weak.projective import StereoMatches
    x0, x1 = scene.pixels[:, 0].reshape(-1, 2), scene.pixels[:, 1].reshape(-1, 2)
    F = fundamental.estimate_fundamental(x0, x1, method=method).F
    basis = fundamental.virtual_basis(F, scene.image_size, scene.image_size)
    cameras = np.stack(fundamental.projective_cameras(F, basis, image_size0=scene.image_size,
                                                      image_size1=scene.image_size))
    ids = np.arange(len(scene.points))
    stereo = [StereoMatches(ids, scene.pixels[k, 0], scene.pixels[k, 1])
              for k in range(len(scene.pixels))]
    return cameras, stereo
