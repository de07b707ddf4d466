"""`rigcal upgrade FOLDER`: the Devernay upgrade end to end from rendered images of
three textured cubes seen by a rig at three positions (rotations of 10 deg about
non-parallel axes through the scene; recon.weak.rendered), checked against the
renderer's truth."""
from __future__ import annotations

import numpy as np
import pytest

from bench import weak as bench_weak
from rigcal.recon.weak import rendered

#: Focal error of the upgraded K: 3.8 % seen (5.3 % before the bundle ran to convergence in
#: Ceres: scipy stopped at its evaluation cap; SIFT noise ~0.6 px on the collineations of
#: ~60 tracks per position pair, 1 px renders); 8 % leaves room for that noise and is
#: far below a wrong solution (> 17 %, bench_weak) or §5 without the bundle (16 % seen);
#: `python -m bench.weak --images` prints it.
MAX_FOCAL_ERROR = 0.08
#: Shape error after similarity alignment (best 90 % of the points: a tracked point on a
#: cube edge gets the wrong face's truth), relative to the scene's RMS radius (~0.4 m).
MAX_SHAPE_ERROR = 0.05


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("rig_images")
    return root, rendered.write_rig_images(root)


@pytest.mark.slow
def test_upgrade_from_images_recovers_k_and_shape(folder, tmp_path):
    root, truth_map = folder
    result = bench_weak.upgrade_folder(root, truth_map, tmp_path / "out")
    assert result.points >= 30
    assert result.focal_error < MAX_FOCAL_ERROR
    assert result.shape_error < MAX_SHAPE_ERROR
