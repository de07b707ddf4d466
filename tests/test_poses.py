"""calib.poses: rotation conversions, log/exp, pose algebra, against scipy as an oracle."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rigcal.calib import poses
from rigcal.errors import InputError

# Double-precision round-trip tolerance: conversions chain a handful of
# O(1) operations, so errors of a few ulp (~1e-15) are expected; 1e-12 leaves
# margin without hiding a wrong formula (those give errors >= 1e-6).
TIGHT = 1e-12


def random_rotvecs(rng, n, max_angle=np.pi):
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return axis * rng.uniform(0, max_angle, size=(n, 1))


@pytest.fixture
def rotvecs(rng):
    # Generic angles plus the hard ones: identity, tiny, near the small-angle
    # switch (1e-4 rad) on both sides, and close to pi.
    special = np.array([[0, 0, 0], [1e-12, 0, 0], [0, 9.99e-5, 0], [0, 0, 1.001e-4],
                        [np.pi - 1e-9, 0, 0], [0, np.pi - 1e-3, 0]])
    return np.concatenate([random_rotvecs(rng, 200), special])


def test_exp_matches_scipy(rotvecs):
    expected = Rotation.from_rotvec(rotvecs).as_matrix()
    assert np.max(np.abs(poses.matrix_from_rotvec(rotvecs) - expected)) < TIGHT


def test_log_inverts_exp(rotvecs):
    recovered = poses.rotvec_from_matrix(poses.matrix_from_rotvec(rotvecs))
    generic = np.linalg.norm(rotvecs, axis=1) < np.pi - 1e-6
    assert np.max(np.abs(recovered[generic] - rotvecs[generic])) < 1e-10
    # Near pi the log is ill-conditioned in the axis sign only: compare rotations.
    R = poses.matrix_from_rotvec(recovered)
    assert np.max(np.abs(R - poses.matrix_from_rotvec(rotvecs))) < 1e-10


def test_quaternion_round_trips_and_scipy_order(rotvecs):
    R = poses.matrix_from_rotvec(rotvecs)
    q = poses.quat_from_matrix(R)
    assert np.all(q[:, 0] >= 0)
    assert np.max(np.abs(np.linalg.norm(q, axis=1) - 1)) < TIGHT
    assert np.max(np.abs(poses.matrix_from_quat(q) - R)) < TIGHT
    scipy_xyzw = Rotation.from_matrix(R).as_quat()
    scipy_wxyz = np.roll(scipy_xyzw, 1, axis=1) * np.sign(scipy_xyzw[:, 3:4] + 1e-300)
    assert np.max(np.abs(np.abs(q) - np.abs(scipy_wxyz))) < 1e-9
    assert np.max(np.abs(poses.quat_from_rotvec(rotvecs) - q)) < 1e-9


def test_small_angle_accuracy_is_relative_not_absolute():
    # A 1e-9 rad rotation must be recovered to ~1e-9 relative, which a naive
    # arccos((trace - 1) / 2) formula cannot do.
    r = np.array([3e-10, -4e-10, 0.0])
    assert np.allclose(poses.rotvec_from_matrix(poses.matrix_from_rotvec(r)), r,
                       rtol=1e-6, atol=0)


def test_quat_multiply_composes_like_matrices(rng):
    a, b = random_rotvecs(rng, 50), random_rotvecs(rng, 50)
    qa, qb = poses.quat_from_rotvec(a), poses.quat_from_rotvec(b)
    Rab = poses.matrix_from_quat(poses.quat_multiply(qa, qb))
    assert np.max(np.abs(Rab - poses.matrix_from_rotvec(a) @ poses.matrix_from_rotvec(b))) < TIGHT


def test_compose_invert_transform(rng):
    R_ab = poses.matrix_from_rotvec(random_rotvecs(rng, 20))
    R_bc = poses.matrix_from_rotvec(random_rotvecs(rng, 20))
    t_ab, t_bc = rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    points_c = rng.normal(size=(20, 3))
    a_from_c = poses.compose(R_ab, t_ab, R_bc, t_bc)
    direct = poses.transform(*a_from_c, points_c)
    chained = poses.transform(R_ab, t_ab, poses.transform(R_bc, t_bc, points_c))
    assert np.max(np.abs(direct - chained)) < TIGHT
    c_from_a = poses.invert(*a_from_c)
    assert np.max(np.abs(poses.transform(*c_from_a, direct) - points_c)) < TIGHT
    T = poses.matrix_from_pose(*a_from_c)
    assert T.shape == (20, 4, 4)
    back = poses.pose_from_matrix(T)
    assert np.array_equal(back.R, a_from_c.R) and np.array_equal(back.t, a_from_c.t)


def test_broadcasting_one_pose_many_points(rng):
    R = poses.matrix_from_rotvec([0.1, 0.2, 0.3])
    points = rng.normal(size=(4, 5, 3))
    out = poses.transform(R, [1.0, 2.0, 3.0], points)
    assert out.shape == (4, 5, 3)
    assert np.allclose(out[2, 3], R @ points[2, 3] + [1, 2, 3], atol=TIGHT)


def test_nearest_rotation_and_is_rotation(rng):
    R = poses.matrix_from_rotvec(random_rotvecs(rng, 10))
    noisy = R + 1e-3 * rng.normal(size=R.shape)
    fixed = poses.nearest_rotation(noisy)
    assert np.all(poses.is_rotation(fixed))
    assert not np.any(poses.is_rotation(noisy))
    assert not poses.is_rotation(np.diag([1.0, 1.0, -1.0]))  # a reflection
    assert np.max(poses.rotation_angle(np.swapaxes(fixed, 1, 2) @ R)) < 1e-2


@pytest.mark.parametrize("function, args, argument", [
    (poses.matrix_from_rotvec, ([1.0, 2.0],), "rotvec"),
    (poses.quat_from_matrix, (np.eye(4),), "R"),
    (poses.matrix_from_quat, ([0.0, 0.0, 0.0, 0.0],), "quat"),
    (poses.matrix_from_quat, ([1.0, 0.0, 0.0],), "quat"),
    (poses.transform, (np.eye(3), [0.0, 0.0, 0.0], [[1.0, 2.0]]), "points"),
    (poses.compose, (np.eye(3), [0, 0], np.eye(3), [0, 0, 0]), "t_ab"),
])
def test_bad_inputs_name_the_argument(function, args, argument):
    with pytest.raises(InputError) as info:
        function(*args)
    assert info.value.source == argument
