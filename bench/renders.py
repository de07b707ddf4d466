"""The camera and the board poses of the detector benchmarks' renders (disks, tags).

Both render a target through a distortion-free pinhole camera whose principal point is
the imager's centre, at a known tilt about a random axis in the image plane: the truth
is then the exact projection of the target's points.
"""
from __future__ import annotations

import functools
import math
from typing import Callable, NamedTuple

import numpy as np

from rigcal import calib
from rigcal.calib.poses import matrix_from_rotvec
from rigcal.targets import render


class RenderCamera(NamedTuple):
    """A pinhole camera for targets.render.render.

    project    (..., 3) points in the camera frame -> (..., 2) pixels
    unproject  (..., 2) pixels -> (..., 3) rays
    rays       render.ray_grids of unproject over the imager (computed once, reused)
    """

    project: Callable[[np.ndarray], np.ndarray]
    unproject: Callable[[np.ndarray], np.ndarray]
    rays: object


def pinhole_camera(focal_px: float, image_size: tuple[int, int]) -> RenderCamera:
    """fx = fy = focal_px, the principal point at the centre of the (width, height) imager."""
    width, height = image_size
    params = np.array([focal_px, focal_px, (width - 1) / 2, (height - 1) / 2])
    project = functools.partial(calib.project, model="pinhole", params=params)
    unproject = functools.partial(calib.unproject, model="pinhole", params=params)
    return RenderCamera(project, unproject, render.ray_grids(unproject, image_size))


def tilted(rng: np.random.Generator, tilt_deg: float, *, max_roll_rad: float) -> np.ndarray:
    """(3, 3) a roll about the optical axis, uniform in +-max_roll_rad, then a tilt of
    tilt_deg about a random axis in the image plane.  Draws the axis, then the roll, from
    rng (the order the benchmarks' seeds were recorded with)."""
    axis_angle = rng.uniform(0, 2 * np.pi)
    axis = np.array([math.cos(axis_angle), math.sin(axis_angle), 0.0])
    tilt = matrix_from_rotvec(axis * math.radians(tilt_deg))
    return tilt @ matrix_from_rotvec(np.array([0.0, 0.0, rng.uniform(-max_roll_rad,
                                                                     max_roll_rad)]))
