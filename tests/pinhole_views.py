"""The distortion-free 640 x 480 camera the board-detector tests render through (f = 560 px,
centre at the image's middle): K, project, unproject and its ray grids, built once."""
from __future__ import annotations

import numpy as np

from rigcal.targets.render import ray_grids

SIZE = (640, 480)
K = np.array([[560.0, 0, 319.5], [0, 560.0, 239.5], [0, 0, 1]])


def project(points: np.ndarray) -> np.ndarray:
    """(..., 3) camera-frame points -> (..., 2) pixels."""
    q = points @ K.T
    return q[..., :2] / q[..., 2:]


def unproject(pixels: np.ndarray) -> np.ndarray:
    """(..., 2) pixels -> (..., 3) rays (z = 1)."""
    return np.concatenate([pixels, np.ones(pixels.shape[:-1] + (1,))], -1) @ np.linalg.inv(K).T


RAYS = ray_grids(unproject, SIZE)
