"""Pennec mean rotation (Personnaz eq. 9)."""
from __future__ import annotations

import numpy as np
import pytest

from rigcal.calib import poses
from rigcal.errors import InputError
from rigcal.rig.mean_rotation import mean_rotation


def perturbed(rng, center, m, sigma_rad):
    noise = poses.rotation_exp(rng.normal(scale=sigma_rad, size=(m, 3)))
    return center @ noise


def test_mean_satisfies_the_karcher_condition(rng):
    center = poses.rotation_exp([0.3, -1.2, 2.0])
    Q = perturbed(rng, center, 30, 0.2)
    result = mean_rotation(Q)
    assert result.converged and result.residual <= 1e-10
    tangents = poses.rotation_log(result.R.T[None] @ Q)
    assert np.linalg.norm(tangents.sum(axis=0)) <= 1e-10
    # The chordal start is not the intrinsic mean for a 0.2 rad spread: iterations happen.
    assert result.iterations >= 1


def test_mean_of_identical_rotations_is_that_rotation():
    R = poses.rotation_exp([0.1, 0.2, -0.3])
    result = mean_rotation(np.stack([R] * 5))
    assert np.allclose(result.R, R, atol=1e-14) and np.all(result.spread < 1e-12)


def test_mean_is_invariant_to_a_common_rotation(rng):
    Q = perturbed(rng, np.eye(3), 10, 0.3)
    G = poses.rotation_exp([1.0, 0.5, -0.2])
    left = mean_rotation(G[None] @ Q).R
    assert np.allclose(left, G @ mean_rotation(Q).R, atol=1e-10)


def test_estimator_is_consistent_with_noise(rng):
    # With m samples of isotropic noise sigma per axis, the mean's error is
    # ~ sigma * sqrt(3 / m) (rad); allow 3x that.
    center = poses.rotation_exp([0.0, 0.7, 0.0])
    sigma, m = 0.01, 400
    error = poses.rotation_angle(mean_rotation(perturbed(rng, center, m, sigma)).R.T @ center)
    assert error < 3 * sigma * np.sqrt(3 / m)


def test_weights_pull_toward_heavier_samples():
    A, B = poses.rotation_exp([0, 0, 0.0]), poses.rotation_exp([0, 0, 0.4])
    result = mean_rotation(np.stack([A, B]), weights=[3, 1])
    assert poses.rotvec_from_matrix(result.R)[2] == pytest.approx(0.1, abs=1e-10)


@pytest.mark.parametrize("rotations, weights, argument", [
    (np.zeros((0, 3, 3)), None, "rotations"),
    (np.eye(3), None, "rotations"),
    (np.stack([np.eye(3), 2 * np.eye(3)]), None, "rotations"),
    (np.stack([np.eye(3)] * 2), [1.0], "weights"),
    (np.stack([np.eye(3)] * 2), [0.0, 0.0], "weights"),
    (np.stack([np.eye(3)] * 2), [1.0, np.nan], "weights"),
])
def test_bad_inputs(rotations, weights, argument):
    with pytest.raises(InputError) as info:
        mean_rotation(rotations, weights=weights)
    assert info.value.source == argument
