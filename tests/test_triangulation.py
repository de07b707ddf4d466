"""Tests of calib/triangulation.py: Hartley–Sturm, N-view linear + Gauss–Newton, statuses."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rigcal.calib import project
from rigcal.calib import triangulation as tri
from rigcal.calib.triangulation import TriangulationStatus as Status
from rigcal.errors import InputError

# Exact data: closed-form/SVD solutions in float64 at ~4 m depth, conditioning
# ~1e3, observed errors ~1e-13 m; 1e-9 m (relative ~2.5e-10) keeps margin.
EXACT_M = 1e-9
EXACT_PX = 1e-8

K0 = np.array([[800.0, 0.0, 320.0], [0.0, 780.0, 240.0], [0.0, 0.0, 1.0]])
K1 = np.array([[700.0, 0.0, 300.0], [0.0, 710.0, 250.0], [0.0, 0.0, 1.0]])
R1 = Rotation.from_rotvec([0.02, -0.1, 0.03]).as_matrix()
T1 = np.array([-0.3, 0.01, 0.02])
P0 = K0 @ np.column_stack([np.eye(3), np.zeros(3)])
P1 = K1 @ np.column_stack([R1, T1])
OPENCV8 = np.array([800, 780, 320, 240, 0.01, 0.01, 0.001, 0.001, 0.01, 0, 0, 0.0])
PINHOLE1 = np.array([700.0, 710.0, 300.0, 250.0])


def pinhole(P, X):
    x = np.concatenate([X, np.ones(X.shape[:-1] + (1,))], -1) @ P.T
    return x[..., :2] / x[..., 2:]


def points(rng, count=500):
    return rng.uniform(-1, 1, (count, 3)) + [0.0, 0.0, 4.0]


def test_two_view_exact(rng):
    X = points(rng)
    result = tri.triangulate_two_view(pinhole(P0, X), pinhole(P1, X), P0, P1)
    assert np.abs(result.points - X).max() < EXACT_M
    assert np.all(result.ok)
    assert result.reprojection_error.max() < EXACT_PX


def test_two_view_broadcasts_leading_dimensions(rng):
    X = points(rng, 24).reshape(2, 3, 4, 3)
    result = tri.triangulate_two_view(pinhole(P0, X), pinhole(P1, X), P0, P1)
    assert result.points.shape == (2, 3, 4, 3) and result.status.shape == (2, 3, 4)
    assert np.abs(result.points - X).max() < EXACT_M


def test_linear_exact_n_views(rng):
    X = points(rng)
    P2 = K0 @ np.column_stack([Rotation.from_rotvec([0, 0.2, 0]).as_matrix(), [0.5, 0, 0.1]])
    P = np.stack([P0, P1, P2])
    result = tri.triangulate_linear(np.stack([pinhole(p, X) for p in P]), P)
    assert np.abs(result.points - X).max() < EXACT_M
    assert np.all(result.ok)


def test_correction_lies_on_epipolar_lines_and_is_a_minimum(rng):
    """Corrected points satisfy x1^T F x0 = 0; no other point of the epipolar
    pencil is closer (sampled check of the global minimum)."""
    X = points(rng, 200)
    x0 = pinhole(P0, X) + rng.normal(0, 1.0, (200, 2))
    x1 = pinhole(P1, X) + rng.normal(0, 1.0, (200, 2))
    F = tri.fundamental_from_projections(P0, P1)
    c0, c1 = tri.hartley_sturm_correction(x0, x1, F)
    h0, h1 = np.column_stack([c0, np.ones(200)]), np.column_stack([c1, np.ones(200)])
    epipolar = np.einsum("ni,ij,nj->n", h1 / np.linalg.norm(F.T @ h1.T, axis=0)[:, None], F, h0)
    assert np.abs(epipolar).max() < 1e-9  # px: distance of c0 to the epipolar line of c1
    optimal = np.sum((c0 - x0)**2, 1) + np.sum((c1 - x1)**2, 1)
    # Any other consistent pair: project triangulations of perturbed points.
    for _ in range(20):
        Y = tri.triangulate_two_view(c0, c1, P0, P1).points + rng.normal(0, 0.01, (200, 3))
        other = np.sum((pinhole(P0, Y) - x0)**2, 1) + np.sum((pinhole(P1, Y) - x1)**2, 1)
        assert np.all(other >= optimal - 1e-9)


def mean_reprojection(Y, x0, x1):
    return float(np.mean(np.sum((pinhole(P0, Y) - x0)**2, 1) + np.sum((pinhole(P1, Y) - x1)**2, 1)))


def test_hartley_sturm_beats_linear_and_midpoint_over_seeds():
    """Hartley–Sturm is the global minimizer of the two-image squared distance, so
    its mean reprojection error is below the linear and midpoint methods' on every
    seed (noise 1 px per coordinate, 500 points)."""
    for seed in range(5):
        rng = np.random.default_rng(seed)
        X = points(rng)
        x0 = pinhole(P0, X) + rng.normal(0, 1.0, X[:, :2].shape)
        x1 = pinhole(P1, X) + rng.normal(0, 1.0, X[:, :2].shape)
        optimal = mean_reprojection(tri.triangulate_two_view(x0, x1, P0, P1).points, x0, x1)
        linear = mean_reprojection(
            tri.triangulate_linear(np.stack([x0, x1]), np.stack([P0, P1])).points, x0, x1)
        midpoint = mean_reprojection(tri.triangulate_midpoint(x0, x1, P0, P1), x0, x1)
        assert optimal < linear and optimal < midpoint, (seed, optimal, linear, midpoint)


def test_rectified_pair_epipoles_at_infinity(rng):
    """Epipoles at infinity (f = 0): the sextic drops degree; must still be exact."""
    P1_rectified = K0 @ np.column_stack([np.eye(3), [-0.3, 0.0, 0.0]])
    X = points(rng)
    result = tri.triangulate_two_view(pinhole(P0, X), pinhole(P1_rectified, X), P0, P1_rectified)
    assert np.abs(result.points - X).max() < EXACT_M
    assert np.all(result.ok)


def test_error_shrinks_with_noise():
    """3-D error ~ proportional to pixel noise: 10x less noise, >= 4x less error."""
    def error(noise):
        rng = np.random.default_rng(7)
        X = points(rng)
        x0 = pinhole(P0, X) + rng.normal(0, noise, X[:, :2].shape)
        x1 = pinhole(P1, X) + rng.normal(0, noise, X[:, :2].shape)
        return np.mean(np.linalg.norm(tri.triangulate_two_view(x0, x1, P0, P1).points - X, axis=1))
    assert error(0.1) < error(1.0) / 4


def test_statuses(rng):
    X = np.array([[0.0, 0.0, 4.0],         # fine
                  [0.0, 0.0, -4.0],        # behind both cameras
                  [0.0, 0.0, 1e12]])       # at infinity: parallel rays
    x0, x1 = pinhole(P0, X), pinhole(P1, X)
    for result in (tri.triangulate_two_view(x0, x1, P0, P1),
                   tri.triangulate_linear(np.stack([x0, x1]), np.stack([P0, P1]))):
        assert result.status.tolist() == [Status.OK, Status.BEHIND_CAMERA, Status.PARALLEL_RAYS]
        assert np.isnan(result.points[2]).all() and np.isfinite(result.points[1]).all()


def test_missing_observations_give_too_few_views(rng):
    X = points(rng, 3)
    x = np.stack([pinhole(P0, X), pinhole(P1, X)])
    x[1, 0] = np.nan
    result = tri.triangulate_linear(x, np.stack([P0, P1]))
    assert result.status.tolist() == [Status.TOO_FEW_VIEWS, Status.OK, Status.OK]
    assert np.isnan(result.points[0]).all()


def model_pixels(X):
    return np.stack([project(X, "opencv8", OPENCV8), project(X @ R1.T + T1, "pinhole", PINHOLE1)])


def test_models_exact(rng):
    X = points(rng)
    pixels = model_pixels(X)
    views = tri.triangulate_views(pixels, models=["opencv8", "pinhole"], params=[OPENCV8, PINHOLE1],
                                  R_cam_from_world=np.stack([np.eye(3), R1]),
                                  t_cam_from_world=np.stack([np.zeros(3), T1]))
    pair = tri.triangulate_pair(pixels[0], pixels[1], model0="opencv8", params0=OPENCV8,
                                model1="pinhole", params1=PINHOLE1,
                                R_cam1_from_cam0=R1, t_cam1_from_cam0=T1)
    for result in (views, pair):
        assert np.abs(result.points - X).max() < EXACT_M
        assert np.all(result.ok) and result.reprojection_error.max() < EXACT_PX


def test_refinement_lowers_pixel_error_for_distorted_cameras(rng):
    """Gauss–Newton minimizes the true pixel error: never worse than the linear
    start on any point, and better on average (noise 1 px)."""
    X = points(rng)
    pixels = model_pixels(X) + rng.normal(0, 1.0, (2, len(X), 2))
    options = dict(models=["opencv8", "pinhole"], params=[OPENCV8, PINHOLE1],
                   R_cam_from_world=np.stack([np.eye(3), R1]),
                   t_cam_from_world=np.stack([np.zeros(3), T1]))
    linear = tri.triangulate_views(pixels, refine_iterations=0, **options)
    refined = tri.triangulate_views(pixels, **options)
    assert np.all(refined.reprojection_error <= linear.reprojection_error + 1e-12)
    assert refined.reprojection_error.mean() < linear.reprojection_error.mean()


GOOD = np.zeros((4, 2))


@pytest.mark.parametrize("call, argument", [
    (lambda: tri.triangulate_two_view(GOOD, GOOD[:3], P0, P1), "observations1"),
    (lambda: tri.triangulate_two_view(GOOD[:, :1], GOOD, P0, P1), "observations0"),
    (lambda: tri.triangulate_two_view(np.full((4, 2), np.nan), GOOD, P0, P1), "observations0"),
    (lambda: tri.triangulate_two_view(GOOD, GOOD, P0[:2], P1), "P0"),
    (lambda: tri.triangulate_two_view(GOOD, GOOD, np.zeros((3, 4)), P1), "P"),
    (lambda: tri.triangulate_linear(np.stack([GOOD, GOOD]), np.stack([P0])), "P"),
    (lambda: tri.triangulate_linear(np.stack([GOOD, np.full((4, 2), np.inf)]),
                                    np.stack([P0, P1])), "observations"),
    (lambda: tri.hartley_sturm_correction(GOOD, GOOD, np.eye(4)), "F"),
    (lambda: tri.triangulate_views(np.stack([GOOD, GOOD]), models=["pinhole"],
                                   params=[PINHOLE1], R_cam_from_world=np.eye(3)[None],
                                   t_cam_from_world=np.zeros((1, 3))), "pixels"),
    (lambda: tri.triangulate_views(np.stack([GOOD, GOOD]), models=["pinhole", "pinhole"],
                                   params=[PINHOLE1, PINHOLE1[:3]],
                                   R_cam_from_world=np.stack([np.eye(3)] * 2),
                                   t_cam_from_world=np.zeros((2, 3))), "params"),
    (lambda: tri.triangulate_views(np.stack([GOOD, GOOD]), models=["pinhole", "pinhole"],
                                   params=[PINHOLE1, PINHOLE1],
                                   R_cam_from_world=np.stack([np.eye(3), 2 * np.eye(3)]),
                                   t_cam_from_world=np.zeros((2, 3))), "R_cam_from_world"),
    (lambda: tri.triangulate_views(np.stack([GOOD, GOOD]), models=["pinhole", "nope"],
                                   params=[PINHOLE1, PINHOLE1],
                                   R_cam_from_world=np.stack([np.eye(3)] * 2),
                                   t_cam_from_world=np.zeros((2, 3))), "model"),
    (lambda: tri.triangulate_pair(GOOD, GOOD, model0="pinhole", params0=PINHOLE1,
                                  model1="pinhole", params1=PINHOLE1,
                                  R_cam1_from_cam0=np.eye(3), t_cam1_from_cam0=np.zeros(3)),
     "t_cam1_from_cam0"),
])
def test_bad_inputs(call, argument):
    with pytest.raises(InputError) as info:
        call()
    assert info.value.source == argument


@pytest.mark.realdata
def test_vgg_house_reproduces_published_points(shared_data):
    """Real data (VGG Model House, 672 points in 2-10 views, scene ~6 units):
    linear DLT lands within 0.01 units (median; measured 2.2e-3) of the published
    points; Gauss–Newton in pixels, which those bundle-adjusted points minimize,
    within 1e-4 (measured 3.2e-5) and never raises a point's reprojection error."""
    from vgg_house_data import load_house
    from rigcal.calib import linear
    house = load_house(shared_data)
    linear_result = tri.triangulate_linear(house.observations, house.P)
    assert np.all(linear_result.ok)
    assert np.median(np.linalg.norm(linear_result.points - house.points, axis=1)) < 1e-2
    cameras = [linear.decompose_projection(P) for P in house.P]
    params = [[c.K[0, 0], c.K[1, 1], c.K[0, 2], c.K[1, 2], c.K[0, 1]] for c in cameras]
    refined = tri.triangulate_views(house.observations, models=["pinhole_skew"] * 10,
                                    params=params,
                                    R_cam_from_world=np.stack([c.R for c in cameras]),
                                    t_cam_from_world=np.stack([c.t for c in cameras]))
    assert np.all(refined.ok)
    assert np.median(np.linalg.norm(refined.points - house.points, axis=1)) < 1e-4
    assert np.all(refined.reprojection_error <= linear_result.reprojection_error + 1e-9)


@pytest.mark.realdata
def test_vgg_house_unmirrored_frame_is_reported_behind(shared_data):
    """The published (left-handed) frame: every point is flagged, none raises."""
    from vgg_house_data import load_house
    house = load_house(shared_data)
    mirror = np.diag([1.0, 1.0, -1.0, 1.0])
    result = tri.triangulate_linear(house.observations, house.P @ mirror)
    assert np.all(result.status == Status.BEHIND_CAMERA)


def test_linear_agrees_with_opencv(rng):
    """cv2.triangulatePoints (two-view DLT) on exact data: the same points."""
    import cv2
    X = points(rng, 50)
    x0, x1 = pinhole(P0, X), pinhole(P1, X)
    homogeneous = cv2.triangulatePoints(P0, P1, x0.T.copy(), x1.T.copy())
    theirs = (homogeneous[:3] / homogeneous[3]).T
    ours = tri.triangulate_linear(np.stack([x0, x1]), np.stack([P0, P1])).points
    assert np.abs(ours - theirs).max() < EXACT_M


def test_point_on_the_baseline_is_parallel():
    """A point on the baseline images at both epipoles: depth undetermined."""
    centre1 = -R1.T @ T1
    X = np.array([2.5 * centre1, [0.0, 0.0, 4.0]])  # on the baseline, beyond camera 1
    result = tri.triangulate_two_view(pinhole(P0, X), pinhole(P1, X), P0, P1)
    assert result.status.tolist() == [Status.PARALLEL_RAYS, Status.OK]
    assert np.isnan(result.points[0]).all()


def test_pair_and_views_triangulate_rays_beyond_90_degrees():
    """A 190-degree stereo head (kannala_brandt): points beside and behind the cameras have
    no pinhole coordinates; triangulate_pair and triangulate_views take them by their rays
    (exact data: the points come back to 1e-9 m) and the rest by Hartley-Sturm / DLT."""
    from rigcal import calib
    params = np.array([320.0, 320.0, 511.5, 511.5, 0.01, -0.002, 0.0005, -0.0001])
    R1, t1 = np.eye(3), np.array([-0.12, 0.0, 0.0])       # cam1_from_cam0
    angle = np.radians(np.array([0.0, 40.0, 80.0, 92.0, 94.0]))
    points = np.stack([np.sin(angle), 0.3 * np.ones_like(angle), np.cos(angle)], axis=1) * 2.0
    pixels0 = calib.project(points, "kannala_brandt", params)
    pixels1 = calib.project(points @ R1.T + t1, "kannala_brandt", params)
    pair = calib.triangulate_pair(pixels0, pixels1, model0="kannala_brandt", params0=params,
                                  model1="kannala_brandt", params1=params,
                                  R_cam1_from_cam0=R1, t_cam1_from_cam0=t1)
    assert np.all(pair.status == 0)
    np.testing.assert_allclose(pair.points, points, atol=1e-9)
    views = calib.triangulate_views(np.stack([pixels0, pixels1]),
                                    models=["kannala_brandt"] * 2, params=[params, params],
                                    R_cam_from_world=np.stack([np.eye(3), R1]),
                                    t_cam_from_world=np.stack([np.zeros(3), t1]))
    assert np.all(views.status == 0)
    np.testing.assert_allclose(views.points, points, atol=1e-9)
