"""recon.weak.devernay: positions paired wherever they overlap (groups that share no
points share the rig), outliers between positions kept out of the final bundle, the
square-pixel assumption and the covariance of the upgraded rig."""
from __future__ import annotations

import numpy as np
import pytest

from rigcal.recon.weak.devernay import checks
from rigcal.recon.weak.devernay import upgrade as up
from rigcal.recon.weak.devernay.positions import axes_angle_deg
from rigcal.recon.weak.projective import StereoMatches
from rigcal.recon.weak.synthetic import make_scene, weak_rig

#: Exact data: intrinsics to 1e-4 px (as test_weak_upgrade).
EXACT_K_PX = 1e-4
#: 0.5 px noise, 40 points: focal lengths within 3 % (test_weak_upgrade's bound).
NOISY_FOCAL = 0.03
#: A wrong observation moved by this (px) along the rows of both images.
OUTLIER_SHIFT_PX = 25.0


def _split(stereo, first: int, offset: int = 1000):
    """The positions from `first` on renumbered: no point in common with the others."""
    return [s if k < first else StereoMatches(s.point + offset, s.x0, s.x1)
            for k, s in enumerate(stereo)]


def test_groups_that_share_no_points_share_the_rig():
    scene = make_scene(positions=4, points=30, noise_px=0.0, seed=8)
    cameras, stereo = weak_rig(scene)
    result = up.upgrade(_split(stereo, 2), cameras)
    assert result.pairs == ((0, 1), (2, 3))
    assert result.groups.references == (0, 2) and list(result.groups.of) == [0, 0, 1, 1]
    assert np.max(np.abs(result.K - scene.K)) < EXACT_K_PX
    # Each group's motion from its own reference, against the truth (baseline = 1).
    scale = 1.0 / np.linalg.norm(scene.cam1_from_cam0.t)
    truth = scene.rig_from_rig0[3] @ np.linalg.inv(scene.rig_from_rig0[2])
    assert np.allclose(result.motions[3][:3, :3], truth[:3, :3], atol=1e-7)
    assert np.allclose(result.motions[3][:3, 3], truth[:3, 3] * scale, atol=1e-6)
    assert np.all(np.isnan(result.displacements[1]))        # no motion across groups
    assert set(result.point_groups) == {0, 1}


def test_non_consecutive_positions_are_paired():
    """Positions 0 and 2 share points that position 1 does not see."""
    scene = make_scene(positions=3, points=30, noise_px=0.0, seed=8)
    cameras, stereo = weak_rig(scene)
    s = stereo[1]
    keep = s.point < 20                                    # position 1 sees 20 of 30
    result = up.upgrade([stereo[0], StereoMatches(s.point[keep], s.x0[keep], s.x1[keep]),
                         stereo[2]], cameras)
    assert (0, 2) in result.pairs and len(result.pairs) == 3
    assert np.max(np.abs(result.K - scene.K)) < EXACT_K_PX


def test_an_outlier_between_positions_is_kept_out_of_the_bundle():
    scene = make_scene(positions=4, points=40, noise_px=0.5, seed=1)
    cameras, stereo = weak_rig(scene)
    clean = up.upgrade(stereo, cameras)
    s = stereo[2]
    x0, x1 = s.x0.copy(), s.x1.copy()
    x0[5, 0] += OUTLIER_SHIFT_PX                          # a wrong match between positions,
    x1[5, 0] += OUTLIER_SHIFT_PX                          # consistent with F (same row)
    moved = list(stereo)
    moved[2] = StereoMatches(s.point, x0, x1)
    result = up.upgrade(moved, cameras)
    assert result.outliers >= 1 and clean.outliers == 0
    # The point stays, from its other positions, and the rig is the clean one's.
    assert 5 in result.point_ids
    focal = result.K[:, [0, 1], [0, 1]] / clean.K[:, [0, 1], [0, 1]]
    assert np.max(np.abs(focal - 1)) < 0.01
    assert np.max(np.abs(result.K[:, :2, 2] - clean.K[:, :2, 2])) < 5.0


def test_square_pixels_are_imposed():
    scene = make_scene(positions=3, points=30, noise_px=0.5, seed=3)
    cameras, stereo = weak_rig(scene)
    result = up.upgrade(stereo, cameras, zero_skew=True, square_pixels=True)
    assert result.square_pixels and result.zero_skew
    assert np.allclose(result.K[:, 0, 0], result.K[:, 1, 1], rtol=1e-5)
    assert np.allclose(result.K[:, 0, 1], 0.0, atol=1e-3)


def test_parallel_axes_are_refused_with_the_covariance_and_fixed_by_assumptions():
    scene = make_scene(positions=3, points=30, noise_px=0.3, seed=10, motion="parallel_axes")
    cameras, stereo = weak_rig(scene)
    with pytest.raises(checks.DegenerateMotionError,
                       match=r"parallel axes.*predicted 1 sigma.*focal %.*--zero-skew"):
        up.upgrade(stereo, cameras)
    free = up.upgrade(stereo, cameras, refuse_implausible=False)
    assert free.uncertainty.undetermined and free.axes_angle_deg < 5.0
    result = up.upgrade(stereo, cameras, zero_skew=True, square_pixels=True)
    assert result.uncertainty.undetermined == ()
    truth = scene.K[:, [0, 1], [0, 1]]
    assert np.max(np.abs(result.K[:, [0, 1], [0, 1]] / truth - 1)) < NOISY_FOCAL


def test_covariance_predicts_the_focal_error():
    """Over seeds the focal errors scatter like the predicted sigma (0.5 px noise):
    the normalized error's RMS is within [0.4, 2.5] (8 seeds; a chi-square bound)."""
    normalized = []
    for seed in range(8):
        scene = make_scene(positions=4, points=40, noise_px=0.5, seed=seed)
        cameras, stereo = weak_rig(scene)
        try:
            result = up.upgrade(stereo, cameras)
        except checks.ImplausibleUpgradeError:
            continue                                   # a wrong solution (bench_weak)
        focal = 0.5 * (result.K[0, 0, 0] + result.K[0, 1, 1])
        truth = 0.5 * (scene.K[0, 0, 0] + scene.K[0, 1, 1])
        normalized.append((100 * (focal / truth - 1))
                          / result.uncertainty.std["camera 0 focal %"])
    assert len(normalized) >= 6
    assert 0.4 < np.sqrt(np.mean(np.square(normalized))) < 2.5


def test_axes_angle():
    def about(axis, degrees):
        from rigcal.calib import poses
        D = np.eye(4)
        D[:3, :3] = poses.matrix_from_rotvec(np.radians(degrees) * np.asarray(axis, float))
        return D
    assert axes_angle_deg([about([0, 1, 0], 30), about([1, 0, 0], 20)], 2.0) == \
        pytest.approx(90.0)
    assert np.isnan(axes_angle_deg([about([0, 1, 0], 30), about([1, 0, 0], 1)], 2.0))
