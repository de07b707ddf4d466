"""Loader of the VGG Model House geometry in ../shared/data (for real-data tests).

Its world frame is left-handed relative to its cameras (det M < 0 for every P
while the points have positive projective depth), so the loader mirrors z in
both the points and the cameras: the images are unchanged, and rigcal's
cheirality (HZ §6.2.3 depth) then puts the points in front of the cameras.
"""
from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

MIRROR_Z = np.diag([1.0, 1.0, -1.0])


class House(NamedTuple):
    """P (10, 3, 4); points (672, 3); observations (10, 672, 2), NaN = not seen."""

    P: np.ndarray
    points: np.ndarray
    observations: np.ndarray


def load_house(shared_data: Path) -> House:
    root = shared_data / "vgg-model-house-geometry"
    P = np.stack([np.loadtxt(root / f"3D/house.{v:03d}.P") for v in range(10)])
    P = P @ np.diag([1.0, 1.0, -1.0, 1.0])
    points = np.loadtxt(root / "3D/house.p3d") @ MIRROR_Z
    table = [line.split() for line in (root / "2D/house.nview-corners").read_text().splitlines()
             if line.strip()]
    index = np.array([[-1 if entry == "*" else int(entry) for entry in row] for row in table])
    observations = np.full((10, len(index), 2), np.nan)
    for view in range(10):
        corners = np.loadtxt(root / f"2D/house.{view:03d}.corners")
        seen = index[:, view] >= 0
        observations[view, seen] = corners[index[seen, view]]
    return House(P, points, observations)
