"""Tests of calib/linear.py: DLT, Faugeras–Toscani, Zhang, P -> K R t."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rigcal.calib import linear
from rigcal.errors import InputError

# Exact synthetic data: the methods are closed form in float64 with Hartley
# normalization (condition numbers ~1e3-1e4), observed errors ~1e-12; 1e-9
# relative leaves three orders of margin yet fails on any modelling mistake.
EXACT_RELATIVE = 1e-9
# Same reason, for rotation entries (dimensionless) and translations (metres at ~1 m).
EXACT_ROTATION = 1e-9
EXACT_TRANSLATION_M = 1e-9

K_SKEW = np.array([[820.0, 1.5, 331.0], [0.0, 790.0, 243.0], [0.0, 0.0, 1.0]])
K_NO_SKEW = np.array([[820.0, 0.0, 331.0], [0.0, 790.0, 243.0], [0.0, 0.0, 1.0]])


def two_plane_target() -> np.ndarray:
    """CamCal-like target (seed 003 §3 c): 7x6 disks on each of two orthogonal planes, metres.
    Returns (84, 3)."""
    a, b = np.meshgrid(np.arange(1, 8) * 0.04, np.arange(1, 7) * 0.04)
    a, b = a.ravel(), b.ravel()
    zeros = np.zeros_like(a)
    return np.vstack([np.column_stack([a, b, zeros]), np.column_stack([zeros, b, a])])


def look_at_pose(rng: np.random.Generator, centre: np.ndarray, distance: float):
    """A cam_from_target pose looking at `centre` from `distance`, random-ish direction."""
    direction = np.array([1.0, 0.3, 1.0]) + rng.normal(0, 0.1, 3)
    direction /= np.linalg.norm(direction)
    eye = centre + distance * direction
    z = (centre - eye) / distance
    x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    R = np.vstack([x, np.cross(z, x), z])  # rows: camera axes in target frame
    return R, -R @ eye


def project(K, R, t, points):
    in_cam = points @ R.T + t
    pixels = in_cam @ K.T
    return pixels[:, :2] / pixels[:, 2:]


def relative_error(estimate, truth):
    return np.abs(estimate - truth).max() / np.abs(truth).max()


@pytest.fixture
def scene(rng):
    points = two_plane_target()
    R, t = look_at_pose(rng, points.mean(axis=0), 0.8)
    return points, R, t


@pytest.mark.parametrize("method, zero_skew, K", [
    (linear.dlt, False, K_SKEW),
    (linear.toscani, False, K_SKEW),
    (linear.dlt, True, K_NO_SKEW),
    (linear.toscani, True, K_NO_SKEW),
])
def test_exact_data_recovers_truth(scene, method, zero_skew, K):
    points, R, t = scene
    result = method(points, project(K, R, t, points), zero_skew=zero_skew)
    assert relative_error(result.K, K) < EXACT_RELATIVE
    assert np.abs(result.R_cam_from_target - R).max() < EXACT_ROTATION
    assert np.abs(result.t_cam_from_target - t).max() < EXACT_TRANSLATION_M
    assert result.rms_px < 1e-8  # px; the data are exact
    assert np.linalg.det(result.R_cam_from_target) == pytest.approx(1.0, abs=1e-12)


def test_toscani_solution_satisfies_its_constraint(scene):
    points, R, t = scene
    P = linear.toscani(points, project(K_NO_SKEW, R, t, points)).P
    assert np.linalg.norm(P[2, :3]) == pytest.approx(1.0, abs=1e-14)
    assert np.linalg.det(P[:, :3]) > 0


def test_zero_skew_extraction_differs_from_rq_only_by_the_skew(scene):
    """With a skewed camera, forcing zero skew must lose something (a test that can fail)."""
    points, R, t = scene
    pixels = project(K_SKEW, R, t, points)
    assert linear.toscani(points, pixels, zero_skew=True).rms_px > 0.05  # px
    assert linear.toscani(points, pixels, zero_skew=False).rms_px < 1e-8  # px


@pytest.mark.parametrize("scale", [2.5, -0.01])
def test_decompose_projection_fixes_signs(rng, scale):
    R = Rotation.from_rotvec(rng.normal(0, 1, 3)).as_matrix()
    t = rng.normal(0, 1, 3)
    P = scale * K_SKEW @ np.column_stack([R, t])
    K, R_out, t_out = linear.decompose_projection(P)
    assert relative_error(K, K_SKEW) < EXACT_RELATIVE
    assert np.abs(R_out - R).max() < EXACT_ROTATION
    assert np.abs(t_out - t).max() < EXACT_TRANSLATION_M
    assert np.all(np.diag(K) > 0) and np.linalg.det(R_out) > 0


def plane_views(rng, K, count):
    """`count` views of an 9x7 planar grid (metres): lists of (63, 2) plane points and pixels."""
    grid = np.stack(np.meshgrid(np.arange(9), np.arange(7)), -1).reshape(-1, 2) * 0.03
    planes, pixels = [], []
    for _ in range(count):
        R = Rotation.from_rotvec(rng.normal(0, 0.35, 3)).as_matrix()
        t = np.array([-0.12, -0.09, 0.7]) + rng.normal(0, 0.05, 3)
        planes.append(grid)
        pixels.append(project(K, R, t, np.column_stack([grid, np.zeros(len(grid))])))
    return planes, pixels


@pytest.mark.parametrize("zero_skew, K, views", [(False, K_SKEW, 3), (False, K_SKEW, 6),
                                                  (True, K_NO_SKEW, 2)])
def test_zhang_exact_data_recovers_truth(rng, zero_skew, K, views):
    planes, pixels = plane_views(rng, K, views)
    result = linear.zhang(planes, pixels, zero_skew=zero_skew)
    assert relative_error(result.K, K) < EXACT_RELATIVE
    assert result.R_cam_from_target.shape == (views, 3, 3)
    assert np.all(result.rms_px < 1e-8)  # px; exact data
    for R, t, plane, image in zip(result.R_cam_from_target, result.t_cam_from_target,
                                  planes, pixels):
        again = project(K, R, t, np.column_stack([plane, np.zeros(len(plane))]))
        assert np.abs(again - image).max() < 1e-8  # px


def test_zhang_accepts_3d_points_with_zero_z(rng):
    planes, pixels = plane_views(rng, K_SKEW, 3)
    planes3 = [np.column_stack([p, np.zeros(len(p))]) for p in planes]
    assert relative_error(linear.zhang(planes3, pixels).K, K_SKEW) < EXACT_RELATIVE


def focal_error(method, noise_px, seeds):
    """Mean |fx error| / fx over seeds, noise_px Gaussian per coordinate."""
    errors = []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        points = two_plane_target()
        R, t = look_at_pose(rng, points.mean(axis=0), 0.8)
        pixels = project(K_NO_SKEW, R, t, points) + rng.normal(0, noise_px, (len(points), 2))
        errors.append(abs(method(points, pixels).K[0, 0] - K_NO_SKEW[0, 0]) / K_NO_SKEW[0, 0])
    return float(np.mean(errors))


@pytest.mark.parametrize("method", [linear.dlt, linear.toscani])
def test_errors_shrink_with_noise(method):
    """Linear estimators: error ~ proportional to noise for small noise.  A 10x smaller
    noise must give an at least 4x smaller error (expected ~10x; 4x leaves room for the
    seed-to-seed spread over 8 seeds), and 0.5 px must stay below 2 % in focal."""
    seeds = range(8)
    large, small = focal_error(method, 1.0, seeds), focal_error(method, 0.1, seeds)
    assert small < large / 4
    assert focal_error(method, 0.5, seeds) < 0.02


def test_zhang_error_shrinks_with_noise():
    def error(noise_px):
        errors = []
        for seed in range(8):
            rng = np.random.default_rng(seed)
            planes, pixels = plane_views(rng, K_NO_SKEW, 5)
            noisy = [p + rng.normal(0, noise_px, p.shape) for p in pixels]
            errors.append(relative_error(linear.zhang(planes, noisy).K, K_NO_SKEW))
        return float(np.mean(errors))
    assert error(0.1) < error(1.0) / 4


GOOD_POINTS = two_plane_target()[:12]
GOOD_PIXELS = np.random.default_rng(0).uniform(0, 640, (12, 2))
COPLANAR = np.column_stack([GOOD_POINTS[:, :2], np.zeros(12)])
WITH_NAN = GOOD_PIXELS.copy()
WITH_NAN[3, 1] = np.nan


@pytest.mark.parametrize("method", [linear.dlt, linear.toscani])
@pytest.mark.parametrize("points, pixels, error, argument", [
    (COPLANAR, GOOD_PIXELS, InputError, "points_in_target"),
    (GOOD_POINTS[:5], GOOD_PIXELS[:5], InputError, "points_in_target"),
    (GOOD_POINTS, GOOD_PIXELS[:11], InputError, "pixels"),
    (GOOD_POINTS, WITH_NAN, InputError, "pixels"),
    (GOOD_POINTS[:, :2], GOOD_PIXELS, InputError, "points_in_target"),
    (GOOD_POINTS, GOOD_PIXELS.T, InputError, "pixels"),
    ("abc", GOOD_PIXELS, InputError, "points_in_target"),
])
def test_bad_inputs_3d(method, points, pixels, error, argument):
    with pytest.raises(error) as info:
        method(points, pixels)
    assert info.value.source == argument


def test_bad_inputs_zhang(rng):
    planes, pixels = plane_views(rng, K_SKEW, 3)
    table = [
        ((planes[:2], pixels[:2]), {}, "pixels"),                       # 2 views, full K
        ((planes[:1], pixels[:1]), {"zero_skew": True}, "pixels"),      # 1 view
        ((planes, pixels[:2]), {}, "pixels"),                           # count mismatch
        ((planes, [pixels[0], pixels[1][:5], pixels[2]]), {}, "pixels"),  # rows mismatch
        (([planes[0], np.column_stack([planes[1], np.ones(63)]), planes[2]], pixels), {},
         "points_in_target"),                                           # z != 0
        (([p[:3] for p in planes], [p[:3] for p in pixels]), {}, "points_in_target"),
        (([planes[0]] * 3, [pixels[0]] * 3), {}, "views"),              # one pose thrice
    ]
    for args, options, argument in table:
        with pytest.raises(InputError) as info:
            linear.zhang(*args, **options)
        assert info.value.source == argument, (argument, str(info.value))


def test_homography_rejects_collinear_points():
    line = np.column_stack([np.arange(6.0), 2 * np.arange(6.0)])
    with pytest.raises(InputError, match="collinear"):
        linear.homography(line, line)


@pytest.mark.parametrize("P, error", [
    (np.zeros((3, 4)), InputError),
    (np.ones((3, 3)), InputError),
    (np.full((3, 4), np.nan), InputError),
])
def test_decompose_projection_bad_inputs(P, error):
    with pytest.raises(error) as info:
        linear.decompose_projection(P)
    assert info.value.source == "P"


@pytest.mark.realdata
def test_vgg_house_dlt_and_toscani_match_the_published_cameras(shared_data):
    """Real data (VGG Model House, 10 views, 102-460 points each): the linear
    estimates reproject within 2 % of the published (bundle-adjusted) cameras'
    RMS (measured: at most 0.4 % worse), and the published P decomposes exactly."""
    from vgg_house_data import load_house
    house = load_house(shared_data)
    for view in range(10):
        seen = np.all(np.isfinite(house.observations[view]), axis=1)
        points, pixels = house.points[seen], house.observations[view][seen]
        published = linear.reprojection_rms(house.P[view], points, pixels)
        for method in (linear.dlt, linear.toscani):
            result = method(points, pixels, zero_skew=False)
            assert result.rms_px < 1.02 * published, (view, method.__name__)
        K, R, t = linear.decompose_projection(house.P[view])
        again = K @ np.column_stack([R, t])
        scale = house.P[view][2, 3] / again[2, 3]
        assert relative_error(scale * again, house.P[view]) < EXACT_RELATIVE


def test_agrees_with_opencv(scene, rng):
    """Cross-checks: cv2.decomposeProjectionMatrix on P (closed form: agrees to
    rounding); cv2.findHomography (plain least squares) on a plane: agrees to 1e-6
    relative, and ours fits the exact data better (measured: 1.7e-13 px vs OpenCV's
    6e-6 px worst residual, OpenCV's solver stopping early)."""
    import cv2
    points, R, t = scene
    P = 3.0 * K_SKEW @ np.column_stack([R, t])
    K_cv, R_cv, centre_h = cv2.decomposeProjectionMatrix(P)[:3]
    K, R_ours, t_ours = linear.decompose_projection(P)
    assert relative_error(K, K_cv / K_cv[2, 2]) < EXACT_RELATIVE
    assert np.abs(R_ours - R_cv).max() < EXACT_ROTATION
    centre = centre_h[:3, 0] / centre_h[3, 0]
    assert np.abs(-R_ours.T @ t_ours - centre).max() < EXACT_TRANSLATION_M
    planes, pixels = plane_views(rng, K_SKEW, 1)
    H_cv = cv2.findHomography(planes[0], pixels[0], 0)[0]
    H = linear.homography(planes[0], pixels[0])
    assert relative_error(H / H[2, 2], H_cv) < 1e-6

    def worst_px(homography):
        image = np.column_stack([planes[0], np.ones(len(planes[0]))]) @ homography.T
        return np.abs(image[:, :2] / image[:, 2:] - pixels[0]).max()
    assert worst_px(H) < 1e-9 and worst_px(H) <= worst_px(H_cv)


# ---------------------------------------------------- the known-centre start --

def test_known_centre_recovers_the_focal_lengths_exactly(rng):
    planes, pixels = plane_views(rng, K_NO_SKEW, 4)
    result = linear.zhang_known_centre(planes, pixels, centre=K_NO_SKEW[:2, 2])
    assert relative_error(result.K, K_NO_SKEW) < EXACT_RELATIVE
    assert np.all(result.rms_px < 1e-8)


def test_known_centre_works_from_one_view(rng):
    """Two unknowns, two equations per view: one tilted view is enough."""
    planes, pixels = plane_views(rng, K_NO_SKEW, 1)
    result = linear.zhang_known_centre(planes, pixels, centre=K_NO_SKEW[:2, 2])
    assert relative_error(result.K, K_NO_SKEW) < EXACT_RELATIVE


def test_known_centre_guesses_the_focal_of_fronto_parallel_views():
    """Fronto-parallel views leave no linear constraint on f: the start is the guessed
    field of view, never an error (the bundle after it finds f from the distortion and
    the views' perspective)."""
    grid = np.stack(np.meshgrid(np.arange(9), np.arange(7)), -1).reshape(-1, 2) * 0.03
    planes, pixels = [], []
    for shift in (0.0, 0.05, 0.1):
        t = np.array([-0.12 + shift, -0.09, 0.7])
        planes.append(grid)
        pixels.append(project(K_NO_SKEW, np.eye(3), t,
                              np.column_stack([grid, np.zeros(len(grid))])))
    centre = (320.0, 240.0)
    result = linear.zhang_known_centre(planes, pixels, centre=centre)
    expected = centre[0] / np.tan(np.radians(linear.GUESSED_FIELD_OF_VIEW_DEG) / 2)
    assert result.K[0, 0] == pytest.approx(expected) and result.K[1, 1] == pytest.approx(expected)
    with pytest.raises(InputError):
        linear.zhang(planes, pixels, zero_skew=True)


def test_target_frame_start_falls_back_when_zhang_puts_the_centre_off_the_image(rng):
    """Zhang's K whose principal point is off the image is replaced by the known-centre
    start; with a sound Zhang K nothing changes."""
    from rigcal.calib.view_calibration import zhang_in_target_frame
    planes, pixels = plane_views(rng, K_NO_SKEW, 4)
    points = np.column_stack([planes[0], np.zeros(len(planes[0]))])
    views = np.array(pixels)
    sound, _, _ = zhang_in_target_frame(points, views, zero_skew=True, image_size=(640, 480))
    assert relative_error(sound.K, K_NO_SKEW) < EXACT_RELATIVE
    # The same views described as from a far larger camera: Zhang's centre (331, 243) is
    # then outside a 200 x 150 image, and the start takes that image's centre instead.
    small, _, _ = zhang_in_target_frame(points, views, zero_skew=True, image_size=(200, 150))
    np.testing.assert_allclose(small.K[:2, 2], [99.5, 74.5])
