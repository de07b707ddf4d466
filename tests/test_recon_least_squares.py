"""recon.least_squares: the Ceres problems of recon.  Residuals against their
formulas in numpy, Jacobians against central differences, and bad inputs refused
with InputError (never a Ceres abort)."""
from __future__ import annotations

import numpy as np
import pytest

from rigcal.calib import poses
from rigcal.calib.linear import normalizing_transform
from rigcal.calib.triangulation import fundamental_from_projections
from rigcal.errors import InputError
from rigcal.recon import _least_squares as native
from rigcal.recon import least_squares as ls
from rigcal.recon.weak import fundamental
from rigcal.recon.weak.devernay import parameters
from rigcal.recon.weak.fundamental import symmetric_epipolar_distance

#: Residuals of the functors against numpy's formulas (round-off, px).
SAME_PX = 1e-9
#: Autodiff Jacobians against central differences (relative to the largest entry).
DERIVATIVE_TOLERANCE = 1e-6
#: Central-difference step on the parameters.
STEP = 1e-6


def _rig(rng):
    """L's parameters and sign, two projective cameras (2, 3, 4), a displacement (6,)."""
    lower = np.array([0.1, 1.2, -0.05, 0.2, 0.9, 0.01, -0.02, 0.03]) + rng.normal(
        scale=0.01, size=8)
    K = np.array([[800.0, 0, 320], [0, 780, 240], [0, 0, 1]])
    cam0 = K @ np.eye(3, 4)
    cam1 = K @ np.column_stack([poses.matrix_from_rotvec([0, 0.05, 0]), [-1.0, 0, 0]])
    L = parameters.lower_from_params(lower, 1.0)
    cameras = np.stack([cam0 @ L, cam1 @ L])       # projective cameras: P_c = K [R t] L
    return lower, cameras, np.array([0.02, -0.1, 0.05, 0.1, 0.0, -0.2])


def _projective_points(rng, L, count):
    euclidean = np.column_stack([rng.uniform(-1, 1, (count, 2)), rng.uniform(4, 6, count),
                                 np.ones(count)])
    return euclidean @ np.linalg.inv(L).T


def _project(P, X):
    h = X @ P.T
    return h[:, :2] / h[:, 2:]


def test_transfer_residuals_are_section_5():
    rng = np.random.default_rng(0)
    lower, cameras, d = _rig(rng)
    L = parameters.lower_from_params(lower, 1.0)
    X = _projective_points(rng, L, 10)
    H = np.linalg.inv(L) @ parameters.displacement_from_params(d) @ L
    pixels = np.hstack([_project(P, X @ H.T) for P in cameras]) + 0.5
    _, _, solved = ls.transfer(lower, 1.0, d[None], X, pixels, np.zeros(10, int),
                               space="image", cameras=cameras, skew_weight=1e3,
                               max_iterations=0)
    assert np.allclose(solved.residuals[:40], -0.5, atol=SAME_PX)
    assert np.allclose(solved.residuals[40:], 1e3 * parameters.skews(cameras, L), atol=1e-9)
    # The square-pixel rows come after the zero-skew rows: weight (fx^2 / fy^2 - 1).
    _, _, solved = ls.transfer(lower, 1.0, d[None], X, pixels, np.zeros(10, int),
                               space="image", cameras=cameras, skew_weight=1e3,
                               aspect_weight=10.0, max_iterations=0)
    K = parameters.intrinsics(cameras, L)
    assert np.allclose(solved.residuals[42:], 10.0 * (K[:, 0, 0]**2 / K[:, 1, 1]**2 - 1),
                       atol=1e-9)
    X2 = X @ H.T * 2.0
    _, _, solved = ls.transfer(lower, 1.0, d[None], X, X2, np.zeros(10, int),
                               space="disparity", cameras=cameras, max_iterations=0)
    assert np.allclose(solved.residuals, 0.0, atol=SAME_PX)


def test_bundle_residuals_are_the_euclidean_reprojection():
    rng = np.random.default_rng(1)
    lower, cameras, d = _rig(rng)
    L = parameters.lower_from_params(lower, 1.0)
    points = np.column_stack([rng.uniform(-1, 1, (6, 2)), rng.uniform(4, 6, 6)])
    D = parameters.displacement_from_params(d)
    position, point = np.repeat([0, 1], 6), np.tile(np.arange(6), 2)
    moved = np.vstack([points, points @ D[:3, :3].T + D[:3, 3]])
    homogeneous = np.column_stack([moved, np.ones(12)]) @ np.linalg.inv(L).T
    pixels = np.hstack([_project(P, homogeneous) for P in cameras]) + 0.25
    *_, solved = ls.devernay_bundle(lower, 1.0, d[None], points, position, point, pixels,
                                    cameras=cameras, max_iterations=0)
    assert np.allclose(solved.residuals, -0.25, atol=SAME_PX)


def _numeric_jacobian(evaluate, x):
    return fundamental._numeric_jacobian(evaluate, x, step=STEP)


def test_jacobians_match_central_differences():
    rng = np.random.default_rng(2)
    lower, cameras, d = _rig(rng)
    L = parameters.lower_from_params(lower, 1.0)
    X = _projective_points(rng, L, 8)
    pixels = np.hstack([_project(P, X) for P in cameras])
    pair = np.zeros(8, int)

    def transfer(x):
        return ls.transfer(x[:8], 1.0, x[None, 8:], X, pixels, pair, space="image",
                           cameras=cameras, skew_weight=10.0, aspect_weight=10.0,
                           max_iterations=0)[2].residuals
    x = np.concatenate([lower, d])
    J = ls.transfer(lower, 1.0, d[None], X, pixels, pair, space="image", cameras=cameras,
                    skew_weight=10.0, aspect_weight=10.0,
                    max_iterations=0)[2].jacobian.toarray()
    numeric = _numeric_jacobian(transfer, x)
    assert np.abs(J - numeric).max() < DERIVATIVE_TOLERANCE * np.abs(numeric).max()

    x0 = rng.uniform(0, 640, (12, 2))
    x1 = x0 + rng.normal(scale=3.0, size=(12, 2)) + [20, 0]
    T0, T1 = (normalizing_transform(x) for x in (x0, x1))
    U0, V0 = poses.matrix_from_rotvec([0.1, 0.2, 0.3]), poses.matrix_from_rotvec([0, -0.1, 0.2])
    rank2 = np.array([0.01, -0.02, 0.0, 0.03, 0.0, 0.01, 0.4])
    for distance in ("sampson", "symmetric"):
        def epipolar(r):
            return ls.rank2_fundamental(r, U0, V0, T0, T1, x0, x1, distance=distance,
                                        max_iterations=0)[1].residuals
        _, solved = ls.rank2_fundamental(rank2, U0, V0, T0, T1, x0, x1, distance=distance,
                                         max_iterations=0)
        numeric = _numeric_jacobian(epipolar, rank2)
        assert np.abs(solved.jacobian.toarray() - numeric).max() < (
            DERIVATIVE_TOLERANCE * np.abs(numeric).max())
        F = fundamental.RankTwoParameterization(U0, V0).matrix(rank2)
        expected = fundamental.DISTANCES[distance](T1.T @ F @ T0, x0, x1).ravel()
        assert np.allclose(solved.residuals, expected, atol=SAME_PX)


def test_projective_bundle_lowers_the_cost_and_keeps_unit_norms():
    rng = np.random.default_rng(3)
    P = rng.normal(size=(3, 3, 4))
    X = np.column_stack([rng.normal(size=(20, 3)), np.full(20, 3.0)])
    view, track = np.repeat(np.arange(3), 20), np.tile(np.arange(20), 3)
    h = np.einsum("mij,mj->mi", P[view], X[track])
    xn = h[:, :2] / h[:, 2:] + rng.normal(scale=1e-3, size=(60, 2))
    start_P = P + rng.normal(scale=1e-3, size=P.shape)
    P_out, X_out, solved = ls.projective_bundle(start_P, X, view, track, xn, np.ones(60),
                                                max_iterations=50)
    assert solved.final_cost < 0.1 * solved.initial_cost
    assert np.allclose(np.linalg.norm(P_out.reshape(3, 12), axis=1), 1.0)
    assert np.allclose(np.linalg.norm(X_out, axis=1), 1.0)


def test_epipolar_adjust_residuals_are_distances_to_epipolar_lines():
    rng = np.random.default_rng(6)
    P = rng.normal(size=(3, 3, 4))
    xa, xb = rng.uniform(-1, 1, (15, 2)), rng.uniform(-1, 1, (15, 2))
    scales = np.array([2.0, 3.0, 5.0])
    _, solved = ls.epipolar_adjust(P, [(0, 2, xa, xb)], scales, max_iterations=0)
    F = fundamental_from_projections(P[0], P[2])
    expected = symmetric_epipolar_distance(F, xa, xb) / scales[[2, 0]]
    assert np.allclose(np.abs(solved.residuals), np.abs(expected.ravel()), atol=SAME_PX)


def _transfer_args(**change):
    rng = np.random.default_rng(4)
    lower, cameras, d = _rig(rng)
    args = dict(lower=lower, sign=1.0, displacements=d[None],
                points=_projective_points(rng, parameters.lower_from_params(lower, 1.0), 6),
                targets=np.zeros((6, 4)), pair=np.zeros(6, int), space="image",
                cameras=cameras, max_iterations=5)
    args.update(change)
    return args


BAD = [
    (dict(lower=np.full(8, np.nan)), "lower: contains NaN"),
    (dict(lower=np.zeros(7)), "lower: must have shape"),
    (dict(sign=0.5), "sign: must be"),
    (dict(pair=np.full(6, 3)), "pair: indices must be"),
    (dict(pair=np.zeros(6)), "pair: must be 6 integer"),
    (dict(targets=np.zeros((5, 4))), "targets: must have shape"),
    (dict(space="voxel"), "space"),
    (dict(max_iterations=-1), "max_iterations"),
    (dict(cameras=np.zeros((1, 3, 4))), "cameras: must have shape"),
]


@pytest.mark.parametrize("change, message", BAD)
def test_bad_transfer_inputs_are_refused(change, message):
    args = _transfer_args(**change)
    with pytest.raises(InputError, match=message):
        ls.transfer(args.pop("lower"), args.pop("sign"), args.pop("displacements"),
                    args.pop("points"), args.pop("targets"), args.pop("pair"), **args)


def test_bad_bundle_inputs_are_refused():
    with pytest.raises(InputError, match="points: has a zero row"):
        ls.projective_bundle(np.ones((2, 3, 4)), np.zeros((3, 4)), [0, 1], [0, 1],
                             np.zeros((2, 2)), np.ones(2), max_iterations=3)
    with pytest.raises(InputError, match="scale: must be positive"):
        ls.projective_bundle(np.ones((2, 3, 4)), np.ones((3, 4)), [0, 1], [0, 1],
                             np.zeros((2, 2)), [1.0, -1.0], max_iterations=3)
    with pytest.raises(InputError, match="position: indices must be"):
        ls.devernay_bundle(np.ones(8), 1.0, np.zeros((1, 6)), np.ones((2, 3)), [0, 2],
                           [0, 1], np.zeros((2, 4)), cameras=np.ones((2, 3, 4)))


def test_native_checks_sizes_itself():
    """Even called directly, inconsistent sizes raise ValueError (not a Ceres CHECK)."""
    with pytest.raises(ValueError, match="pair: index out of range"):
        native.solve_transfer(np.ones(8), 1.0, np.zeros((1, 6)), np.ones((2, 4)),
                              np.zeros((2, 4)), np.array([0, 5]), "image",
                              np.ones((2, 3, 4)), 0.0, 0.0, 3)
    with pytest.raises(ValueError, match="x1: expected 8 values"):
        native.refine_fundamental(np.zeros(7), np.eye(3), np.eye(3), np.eye(3), np.eye(3),
                                  np.zeros((4, 2)), np.zeros((3, 2)), "sampson", 3)


def test_a_point_at_infinity_is_nan_when_evaluating_and_refused_when_solving():
    rng = np.random.default_rng(5)
    lower, cameras, d = _rig(rng)
    X = _projective_points(rng, parameters.lower_from_params(lower, 1.0), 3)
    targets = X.copy()
    targets[0, 3] = 0.0                 # its disparity-space target is at infinity
    args = (lower, 1.0, d[None], X, targets, np.zeros(3, int))
    _, _, solved = ls.transfer(*args, space="disparity", cameras=cameras, max_iterations=0)
    assert solved.termination == "NOT_RUN" and np.isnan(solved.residuals).all()
    with pytest.raises(InputError, match="cannot be evaluated"):
        ls.transfer(*args, space="disparity", cameras=cameras, max_iterations=5)


def _affine_directions(affine, directions, alpha):
    """Seed 000 §3.3's directions after upgrade.affine_change (alpha free), unit rows."""
    from rigcal.recon.stratified import upgrade
    A = upgrade.affine_change(upgrade.AffineParameters(
        alpha, alpha * np.exp(affine[0]), alpha * np.exp(affine[1]), *affine[2:]))
    moved = directions @ A[:3, :3].T
    return moved / np.linalg.norm(moved, axis=1, keepdims=True)


def test_orthogonality_residuals_are_cosines_after_the_affine_change():
    rng = np.random.default_rng(7)
    directions = rng.normal(size=(6, 3))
    pairs = np.array([[0, 1], [0, 2], [1, 2], [3, 4], [4, 5], [2, 5]])
    affine = np.array([0.1, -0.2, 0.05, -0.1, 0.2])
    _, solved = ls.orthogonality(affine, directions, pairs, max_iterations=0)
    # alpha = -1.7 gives the same cosines: the engine fixes alpha = 1.
    moved = _affine_directions(affine, directions, alpha=-1.7)
    expected = np.sum(moved[pairs[:, 0]] * moved[pairs[:, 1]], axis=1)
    assert np.allclose(solved.residuals, expected, atol=1e-12)

    def cosines(x):
        return ls.orthogonality(x, directions, pairs, max_iterations=0)[1].residuals
    numeric = _numeric_jacobian(cosines, affine)
    assert np.abs(solved.jacobian.toarray() - numeric).max() < (
        DERIVATIVE_TOLERANCE * np.abs(numeric).max())


def test_orthogonality_recovers_an_affine_change():
    """Base-frame directions that a known change makes orthogonal in pairs: the fit
    from the identity finds that change, cosines 0."""
    from rigcal.recon.stratified import upgrade
    rng = np.random.default_rng(8)
    truth = np.array([0.3, -0.4, 0.2, -0.1, 0.15])
    first = rng.normal(size=(3, 3))
    euclidean = np.vstack([np.eye(3), first, np.cross(first, rng.normal(size=(3, 3)))])
    pairs = np.array([[0, 1], [0, 2], [1, 2], [3, 6], [4, 7], [5, 8]])
    change = upgrade.affine_change(upgrade.AffineParameters(
        1.0, np.exp(truth[0]), np.exp(truth[1]), *truth[2:]))[:3, :3]
    base = np.linalg.solve(change, euclidean.T).T
    found, solved = ls.orthogonality(np.zeros(5), base, pairs)
    assert solved.termination == "CONVERGENCE"
    assert np.max(np.abs(solved.residuals)) < 1e-8
    assert np.allclose(found, truth, atol=1e-6)


def _scaled_rotation_residuals(v, cameras):
    """fountain.py's former numpy formula of the known-K residuals."""
    N = cameras[:, :, :3] + cameras[:, :, 3:] * v[None, None, :]
    NNt = N @ N.transpose(0, 2, 1)
    NNt /= np.trace(NNt, axis1=1, axis2=2)[:, None, None] / 3
    return (NNt - np.eye(3))[:, *np.triu_indices(3)].ravel()


@pytest.mark.parametrize("size", [1.0, 1e3, 1e6])
def test_scaled_rotations_residuals_jacobian_and_solution(size):
    """Also for a plane at infinity far out (|v| ~ 1e6, as fountain-P11's frame)."""
    rng = np.random.default_rng(9)
    v_true = size * np.array([0.2, -0.1, 0.3])
    R = [poses.matrix_from_rotvec(rng.normal(scale=0.3, size=3)) for _ in range(4)]
    m = rng.normal(size=(4, 3)) / size     # M_j and m_j v^T of order 1, as fountain's
    # N_j = M_j + m_j v^T = s_j R_j at the truth.
    cameras = np.array([np.column_stack([s * Rj - np.outer(mj, v_true), mj])
                        for s, Rj, mj in zip([1.0, 2.0, 0.5, 3.0], R, m)])
    v0 = v_true + size * np.array([0.05, -0.03, 0.02])
    _, solved = ls.scaled_rotations(v0, cameras, max_iterations=0)
    assert np.allclose(solved.residuals, _scaled_rotation_residuals(v0, cameras), atol=1e-12)
    numeric = fundamental._numeric_jacobian(
        lambda x: ls.scaled_rotations(x, cameras, max_iterations=0)[1].residuals, v0,
        step=STEP * size)
    assert np.abs(solved.jacobian.toarray() - numeric).max() < (
        DERIVATIVE_TOLERANCE * np.abs(numeric).max())
    found, solved = ls.scaled_rotations(v0, cameras)
    assert np.allclose(found, v_true, rtol=0, atol=1e-8 * size)
    assert solved.final_cost < 1e-20


@pytest.mark.parametrize("call, message", [
    (lambda: ls.orthogonality(np.zeros(5), np.ones((3, 3)), [[0, 3]]), "pairs: indices must"),
    (lambda: ls.orthogonality(np.zeros(5), np.ones((3, 3)), [[0, 1, 2]]), "pairs: must have"),
    (lambda: ls.orthogonality(np.zeros(5), np.zeros((3, 3)), [[0, 1]]), "directions: has a zero"),
    (lambda: ls.orthogonality(np.zeros(4), np.ones((3, 3)), [[0, 1]]), "affine: must have"),
    (lambda: ls.scaled_rotations([np.nan, 0, 0], np.ones((3, 3, 4))), "v: contains NaN"),
    (lambda: ls.scaled_rotations(np.zeros(3), np.ones((3, 4))), "cameras: must have shape"),
])
def test_bad_upgrade_inputs_are_refused(call, message):
    with pytest.raises(InputError, match=message):
        call()


def test_native_upgrade_fits_check_sizes_themselves():
    with pytest.raises(ValueError, match="pairs: index out of range"):
        native.fit_orthogonality(np.zeros(5), np.ones((3, 3)), np.array([0, 7]), 3)
    with pytest.raises(ValueError, match="cameras: expected shape"):
        native.fit_scaled_rotations(np.zeros(3), np.ones((2, 3, 3)), 3)


def _rig_problem(rng):
    """The rig bundle's blocks and observations: 6 points seen at a reference and at
    one moved position (the truth, pixels exact)."""
    intrinsics = np.array([800.0, 0.98, 320, 240, 0.5, 780, 1.01, 330, 250, -0.3])
    rotation, baseline = np.array([0.01, 0.05, -0.02]), np.array([-1.0, 0.02, 0.01])
    baseline /= np.linalg.norm(baseline)
    motion = np.array([0.02, -0.1, 0.05, 0.1, 0.0, -0.2])
    points = np.column_stack([rng.uniform(-1, 1, (6, 2)), rng.uniform(4, 6, 6)])
    R, D = poses.matrix_from_rotvec(rotation), parameters.displacement_from_params(motion)

    def pixels_of(x):
        K = [np.array([[k[0], k[4], k[2]], [0, k[0] * k[1], k[3]], [0, 0, 1]])
             for k in intrinsics.reshape(2, 5)]
        return np.hstack([_project(K[0] @ np.eye(3, 4), np.column_stack([x, np.ones(len(x))])),
                          _project(K[1] @ np.column_stack([R, baseline]),
                                   np.column_stack([x, np.ones(len(x))]))])
    moved = points @ D[:3, :3].T + D[:3, 3]
    pixels = np.vstack([pixels_of(points), pixels_of(moved)])
    position, point = np.repeat([0, 1], 6), np.tile(np.arange(6), 2)
    return intrinsics, rotation, baseline, motion[None], points, position, point, pixels


def test_rig_bundle_residuals_jacobian_and_fixed_intrinsics():
    rng = np.random.default_rng(3)
    intrinsics, rotation, baseline, motions, points, position, point, pixels = _rig_problem(rng)
    *_, solved = ls.rig_bundle(intrinsics, rotation, baseline, motions, points, position,
                               point, pixels + 0.25, max_iterations=0)
    assert np.allclose(solved.residuals, -0.25, atol=SAME_PX)
    # Jacobian columns: intrinsics (10), rotation (3), then the baseline's tangent (2):
    # check the blocks without a manifold against central differences.
    def residuals(x):
        return ls.rig_bundle(x[:10], x[10:13], baseline, x[13:19][None], x[19:].reshape(-1, 3),
                             position, point, pixels, max_iterations=0)[-1].residuals
    x = np.concatenate([intrinsics, rotation, motions[0], points.ravel()])
    numeric = _numeric_jacobian(residuals, x)
    J = solved.jacobian.toarray()
    analytic = np.hstack([J[:, :13], J[:, 15:]])
    assert np.abs(analytic - numeric).max() < DERIVATIVE_TOLERANCE * np.abs(numeric).max()
    # Held intrinsics (the skews) stay and drop out of the Jacobian's columns.
    start = intrinsics + [5, 0, 2, -2, 0, -5, 0, 1, 1, 0]
    solution, *_, solved = ls.rig_bundle(start, rotation, baseline, motions, points,
                                         position, point, pixels, fixed=[4, 9])
    assert solution[4] == intrinsics[4] and solution[9] == intrinsics[9]
    assert solved.jacobian.shape[1] == 8 + 3 + 2 + 6 + 3 * len(points)


def test_bad_rig_bundle_inputs_are_refused():
    rng = np.random.default_rng(4)
    args = list(_rig_problem(rng))
    with pytest.raises(InputError, match="baseline: must be a non-zero"):
        ls.rig_bundle(args[0], args[1], np.zeros(3), *args[3:])
    with pytest.raises(InputError, match="fixed: must be indices"):
        ls.rig_bundle(*args, fixed=[10])
    with pytest.raises(InputError, match="position: indices must be"):
        ls.rig_bundle(*args[:5], args[5] + 1, *args[6:])
    with pytest.raises(ValueError, match="fixed: at least one intrinsic must be free"):
        native.solve_rig_bundle(*args, np.arange(10), 3)


def test_square_pixels_residuals_are_the_cameras_skew_and_aspect():
    """square_pixels' residuals are K's skew / fy and fy / fx - 1 (the RQ of the
    corrected camera, manhattan.intrinsics_shape), its Jacobian central differences."""
    from rigcal.recon.stratified import manhattan, self_calibration
    rng = np.random.default_rng(12)
    cameras = []
    for _ in range(5):
        K = np.array([[900.0, 9.0, 20.0], [0.0, 900 * rng.uniform(0.97, 1.03), -10.0],
                      [0.0, 0.0, 1.0]]) / 900
        R = poses.matrix_from_rotvec(rng.normal(scale=0.4, size=3))
        cameras.append(K @ np.column_stack([R, rng.normal(size=3)]))
    cameras = np.array(cameras)
    x = np.array([0.01, -0.02, 0.98, 0.03, 1.02, 0.05, -0.04, 0.02])
    _, solved = ls.square_pixels(x, cameras, max_iterations=0)
    aspect, skew_deg = manhattan.intrinsics_shape(
        cameras @ np.linalg.inv(self_calibration.correction(x)))
    # skew / fy = tan(skew angle); the RQ and the DIAC agree to rounding.
    assert np.allclose(solved.residuals[0::2], np.tan(np.radians(skew_deg)), atol=1e-12)
    assert np.allclose(solved.residuals[1::2], aspect - 1, atol=1e-12)
    numeric = fundamental._numeric_jacobian(
        lambda y: ls.square_pixels(y, cameras, max_iterations=0)[1].residuals, x, step=STEP)
    assert np.abs(solved.jacobian.toarray() - numeric).max() < (
        DERIVATIVE_TOLERANCE * np.abs(numeric).max())
    with pytest.raises(InputError, match="x: must have"):
        ls.square_pixels(np.zeros(7), cameras)
    with pytest.raises(ValueError, match="cameras: expected shape"):
        native.fit_square_pixels(np.zeros(8), np.ones((2, 3, 3)), 3)
