"""A synthetic rig with partial visibility, shared by the evaluation and report tests."""
from __future__ import annotations

import numpy as np

from rigcal.rig import synthetic
from rigcal.rig.observations import RigObservations, from_arrays
from rigcal.targets.specs.loader import resolve_spec


def partial_trinocular(num_positions: int = 16, seed: int = 5,
                       sigma_px: float = 0.1) -> RigObservations:
    """3 cameras on a 50° arc, an AprilGrid anywhere within 0.5 m of the aim: the third
    camera sees it at a few positions only.  Noise sigma_px per coordinate, seeded."""
    cameras, aim, distance = synthetic.rig8_cameras(np.random.default_rng([0, 1]), 3)
    placement = synthetic.PlacementOptions(distance=(distance - 0.6, distance + 0.4),
                                           lateral=0.5, tilt_deg=(0, 45),
                                           roll_deg=(-180, 180), aim=tuple(aim))
    scene = synthetic.make_scene(resolve_spec("aprilgrid_6x6"), cameras,
                                 num_positions=num_positions, placement=placement, seed=seed)
    pixels = synthetic.noisy_pixels(scene, sigma_px=sigma_px, seed=11)
    return from_arrays(scene.spec.points(), np.where(scene.visible[..., None], pixels, np.nan),
                       models=[c.model for c in scene.cameras],
                       image_sizes=[c.image_size for c in scene.cameras])
