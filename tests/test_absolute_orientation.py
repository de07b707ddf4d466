"""Tests of calib/absolute_orientation.py (Umeyama/Horn with reflection fix)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rigcal.calib.absolute_orientation import absolute_orientation
from rigcal.errors import InputError

# Exact data: one 3x3 SVD in float64 on points of ~1 m; observed errors ~1e-15.
# 1e-12 (rotation entries, metres, relative scale) leaves ample margin.
EXACT = 1e-12


def truth(rng):
    return Rotation.from_rotvec(rng.normal(0, 1.5, 3)).as_matrix(), rng.normal(0, 2, 3)


@pytest.mark.parametrize("with_scale, scale", [(False, 1.0), (True, 0.37)])
@pytest.mark.parametrize("planar", [False, True])
def test_exact_data_recovers_truth(rng, with_scale, scale, planar):
    R, t = truth(rng)
    b = rng.uniform(-1, 1, (30, 3))
    if planar:  # coplanar points are fine: the reflection fix decides the sign
        b[:, 2] = 0.0
    a = scale * b @ R.T + t
    fit = absolute_orientation(a, b, with_scale=with_scale)
    assert np.abs(fit.R_a_from_b - R).max() < EXACT
    assert np.abs(fit.t_a_from_b - t).max() < EXACT
    assert abs(fit.scale - scale) < EXACT
    assert fit.rms < EXACT


def test_minimal_three_points(rng):
    R, t = truth(rng)
    b = rng.uniform(-1, 1, (3, 3))
    fit = absolute_orientation(b @ R.T + t, b)
    assert np.abs(fit.R_a_from_b - R).max() < 1e-10  # 3 points: worse conditioned


def test_reflection_is_never_returned(rng):
    """Mirrored data: the best rotation (det +1) is returned, not the reflection."""
    b = rng.uniform(-1, 1, (20, 3))
    a = b * [1.0, 1.0, -1.0]
    fit = absolute_orientation(a, b)
    assert np.linalg.det(fit.R_a_from_b) == pytest.approx(1.0, abs=1e-12)
    assert fit.rms > 0.1  # metres: a mirror cannot be fitted by a rotation


def test_weights_ignore_outliers(rng):
    R, t = truth(rng)
    b = rng.uniform(-1, 1, (30, 3))
    a = b @ R.T + t
    a[:5] += rng.normal(0, 5.0, (5, 3))  # gross outliers
    weights = np.r_[np.zeros(5), np.ones(25)]
    fit = absolute_orientation(a, b, weights=weights)
    assert np.abs(fit.R_a_from_b - R).max() < EXACT
    assert fit.rms < EXACT
    assert absolute_orientation(a, b).rms > 0.1  # unweighted, the outliers show


def test_weighted_equals_repeated_points(rng):
    """Integer weights must equal repeating points that many times."""
    R, t = truth(rng)
    b = rng.uniform(-1, 1, (10, 3))
    a = b @ R.T + t + rng.normal(0, 0.01, (10, 3))
    counts = rng.integers(1, 4, 10)
    weighted = absolute_orientation(a, b, weights=counts, with_scale=True)
    repeated = absolute_orientation(np.repeat(a, counts, 0), np.repeat(b, counts, 0),
                                    with_scale=True)
    assert np.abs(weighted.R_a_from_b - repeated.R_a_from_b).max() < EXACT
    assert abs(weighted.scale - repeated.scale) < EXACT
    assert weighted.rms == pytest.approx(repeated.rms, rel=1e-10)


def test_error_shrinks_with_noise():
    def error(noise):
        rng = np.random.default_rng(11)
        errors = []
        for _ in range(10):
            R, t = truth(rng)
            b = rng.uniform(-1, 1, (50, 3))
            a = b @ R.T + t + rng.normal(0, noise, (50, 3))
            errors.append(np.abs(absolute_orientation(a, b).R_a_from_b - R).max())
        return np.mean(errors)
    assert error(0.001) < error(0.01) / 4  # error ~ noise; 4x covers seed spread


B = np.random.default_rng(0).uniform(-1, 1, (6, 3))
COLLINEAR = np.outer(np.arange(6.0), [1.0, 2.0, 3.0])


@pytest.mark.parametrize("a, b, options, argument", [
    (B[:2], B[:2], {}, "points_a"),
    (B, B[:5], {}, "points_b"),
    (B[:, :2], B, {}, "points_a"),
    (np.where(np.eye(6, 3) > 0, np.nan, B), B, {}, "points_a"),
    (COLLINEAR, COLLINEAR, {}, "points_b"),
    (B, B, {"weights": np.ones(5)}, "weights"),
    (B, B, {"weights": -np.ones(6)}, "weights"),
    (B, B, {"weights": np.zeros(6)}, "weights"),
    (B, B, {"weights": np.r_[np.nan, np.ones(5)]}, "weights"),
    (B, B, {"weights": np.r_[1.0, 1.0, np.zeros(4)]}, "points_b"),  # 2 used points: a line
])
def test_bad_inputs(a, b, options, argument):
    with pytest.raises(InputError) as info:
        absolute_orientation(a, b, **options)
    assert info.value.source == argument
