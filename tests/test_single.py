"""calib.single: single-camera calibration on synthetic truth, CamCal's -m table, per-view
reduced models, covariance consistency over seeds, and bad inputs."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rigcal.calib import model_info, models, project
from rigcal.calib.calibration_inputs import image_centre
from rigcal.calib.planar_view import calibrate_view_planar
from rigcal.calib.single import CAMCAL_MODES, SingleOptions, calibrate_single
from rigcal.errors import InputError
from rigcal.targets.disk_bias import perspective_bias
from rigcal.targets.specs.base import Circles

IMAGE_SIZE = (640, 512)
TRUTH = {"pinhole": np.array([800.0, 810.0, 320.0, 250.0]),
         "camcal7": np.array([800.0, 810.0, 320.0, 250.0, -0.2])}
# Exact data: the solvers stop at ~1e-12 relative steps; 1e-6 px / 1e-6 of a parameter
# leaves room for the finite-difference Jacobian of the object-space solver.
EXACT_TOL = 1e-6
DISK_RADIUS = 0.012  # m: large disks make the ellipse-centre bias visible (~0.1 px)


def two_planes() -> np.ndarray:
    """CamCal-like target: 7x6 points on each of two orthogonal planes (x = 0, y = 0), m."""
    u, v = np.meshgrid(np.arange(7) * 0.04 + 0.03, np.arange(6) * 0.04 + 0.03)
    zeros = np.zeros(42)
    return np.vstack([np.stack([zeros, u.ravel(), v.ravel()], 1),
                      np.stack([u.ravel(), zeros, v.ravel()], 1)])


def two_plane_circles(points: np.ndarray) -> Circles:
    """Disks of DISK_RADIUS centred on `points`, in their planes."""
    on_x0 = points[:, 0] == 0
    axis_u = np.where(on_x0[:, None], [0, DISK_RADIUS, 0], [DISK_RADIUS, 0, 0]).astype(float)
    axis_v = np.tile([0, 0, DISK_RADIUS], (len(points), 1)).astype(float)
    return Circles(points, axis_u, axis_v)


def view_pose(rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
    """cam_from_target looking at the target's corner edge from ~0.8 m."""
    jitter = np.zeros(3) if rng is None else rng.normal(0, 0.05, 3)
    R = Rotation.from_rotvec(np.array([0.3, -0.7, 0.1]) + jitter).as_matrix()
    t = np.array([0.0, -0.1, 0.8]) - R @ np.array([0.15, 0.15, 0.12])
    return R, t


def synthetic_view(model: str, *, noise_px: float = 0.0, rng=None):
    points = two_planes()
    R, t = view_pose(rng)
    pixels = project(points @ R.T + t, model, TRUTH[model])
    if noise_px:
        pixels = pixels + rng.normal(0, noise_px, pixels.shape)
    return points, pixels, R, t


# ------------------------------------------------------------------- CamCal table --

def test_camcal_table_covers_every_mode_with_registered_models():
    assert sorted(CAMCAL_MODES) == list(range(17))
    names = {m.name for m in models()}
    for mode, entry in CAMCAL_MODES.items():
        assert entry.model in names
        if mode >= 7:  # the distortion models #7..#16 are CamCal's own (manual §2.4)
            assert model_info(entry.model).camcal_model_id == mode
    assert [m for m, e in CAMCAL_MODES.items() if e.error_space == "pixel"] == [0, 4]
    assert [m for m, e in CAMCAL_MODES.items() if e.fixed_centre] == [2, 6]
    assert [m for m, e in CAMCAL_MODES.items() if e.correspondence == "point"] == [0, 1, 2, 3]


# ------------------------------------------------------------------- exact truth --

@pytest.mark.parametrize("error_space", ["pixel", "object"])
@pytest.mark.parametrize("model", ["pinhole", "camcal7"])
def test_exact_data_recovers_truth(model, error_space):
    points, pixels, R, t = synthetic_view(model)
    result = calibrate_single(points, pixels, model=model, image_size=IMAGE_SIZE,
                              options=SingleOptions(error_space=error_space))
    scale = np.maximum(np.abs(TRUTH[model]), 1.0)
    np.testing.assert_allclose(result.params / scale, TRUTH[model] / scale, atol=EXACT_TOL)
    np.testing.assert_allclose(result.R_cam_from_target[0], R, atol=EXACT_TOL)
    assert result.rms_px < EXACT_TOL
    assert result.linear is not None and result.reduced is False


def test_fixed_centre_holds_the_image_centre():
    points, pixels, _, _ = synthetic_view("camcal7")
    result = calibrate_single(points, pixels, model="camcal7", image_size=IMAGE_SIZE,
                              options=SingleOptions(error_space="object", fixed_centre=True))
    np.testing.assert_array_equal(result.params[2:4], image_centre(IMAGE_SIZE))
    assert np.all(np.isnan(result.params_std[2:4]))
    # the true centre is (320, 250), not (319.5, 255.5): the fit is no longer exact
    assert result.rms_px > 0.01


def test_ellipse_correspondence_removes_the_centre_bias():
    """Observations = centres of the imaged disks' ellipses (exact conics).  Treating them as
    points leaves the bias in the parameters; the ellipse correspondence removes it."""
    model = "pinhole"
    points = two_planes()
    R, t = view_pose()
    circles = two_plane_circles(points)
    disks = perspective_bias(lambda x: project(x, model, TRUTH[model]), R, t, circles)
    assert np.max(np.linalg.norm(disks.bias, axis=1)) > 0.05  # px: the bias is real here
    as_points = calibrate_single(points, disks.ellipse_centres, model=model,
                                 image_size=IMAGE_SIZE)
    as_ellipses = calibrate_single(points, disks.ellipse_centres, model=model,
                                   image_size=IMAGE_SIZE, circles=circles,
                                   options=SingleOptions(correspondence="ellipse"))
    point_error = np.abs(as_points.params - TRUTH[model]).max()
    ellipse_error = np.abs(as_ellipses.params - TRUTH[model]).max()
    # 1e-3 px-scale parameters: the boundary conic fit is exact for a pinhole camera
    assert ellipse_error < 1e-3 < point_error
    assert as_ellipses.rms_px < 1e-4


def test_outliers_are_rejected_and_reported(rng):
    points, pixels, _, _ = synthetic_view("camcal7", noise_px=0.1, rng=rng)
    pixels[[3, 50]] += [[15.0, 0.0], [0.0, -20.0]]
    result = calibrate_single(points, pixels, model="camcal7", image_size=IMAGE_SIZE,
                              options=SingleOptions(outlier_threshold=1.0, loss="huber"))
    assert set(np.flatnonzero(result.outliers[0])) == {3, 50}
    # 0.1 px noise on 84 points: the focal lengths are good to ~1 px (3 sigma ~ 3 px)
    assert np.abs(result.params[:2] - TRUTH["camcal7"][:2]).max() < 3.0


# ------------------------------------------------------------------- planar targets --

def planar_views(num_views: int, rng, *, noise_px: float = 0.0, tilt: float = 0.5):
    u, v = np.meshgrid(np.arange(9) * 0.03, np.arange(6) * 0.03)
    points = np.stack([u.ravel(), v.ravel(), np.zeros(54)], 1)
    pixels, truth_poses = [], []
    for k in range(num_views):
        angle = tilt * np.array([np.cos(2 * np.pi * k / max(num_views, 1)),
                                 np.sin(2 * np.pi * k / max(num_views, 1)), 0.0])
        R = Rotation.from_rotvec(angle).as_matrix()
        t = np.array([0.0, 0.0, 0.6]) - R @ np.array([0.12, 0.075, 0.0])
        image = project(points @ R.T + t, "pinhole", np.array([800.0, 800.0, 319.5, 255.5]))
        pixels.append(image + (rng.normal(0, noise_px, image.shape) if noise_px else 0))
        truth_poses.append((R, t))
    return points, np.array(pixels), truth_poses


def test_planar_multiview_uses_zhang(rng):
    points, pixels, _ = planar_views(4, rng)
    result = calibrate_single(points, pixels, model="pinhole", image_size=IMAGE_SIZE)
    np.testing.assert_allclose(result.params, [800, 800, 319.5, 255.5], atol=1e-6)


def test_one_planar_view_gives_the_documented_reduced_model(rng):
    points, pixels, _ = planar_views(1, rng)
    with pytest.raises(InputError, match="calibrate_view_planar"):
        calibrate_single(points, pixels, model="pinhole", image_size=IMAGE_SIZE)
    reduced = calibrate_view_planar(points, pixels[0], image_size=IMAGE_SIZE)
    assert reduced.reduced and reduced.model == "pinhole" and reduced.warnings
    np.testing.assert_allclose(reduced.params, [800, 800, 319.5, 255.5], atol=1e-6)
    noisy_points, noisy, _ = planar_views(1, rng, noise_px=0.2)
    noisy_result = calibrate_view_planar(noisy_points, noisy[0], image_size=IMAGE_SIZE)
    # the reported std of f explains its error (4 sigma: a one-sample check)
    assert abs(noisy_result.params[0] - 800) < 4 * noisy_result.params_std[0]


def test_fronto_parallel_planar_view_is_refused(rng):
    points, pixels, _ = planar_views(1, rng, tilt=0.05)
    with pytest.raises(InputError, match="fronto-parallel"):
        calibrate_view_planar(points, pixels[0], image_size=IMAGE_SIZE)


# ------------------------------------------------------------------- covariance --

@pytest.mark.parametrize("error_space, seeds", [("pixel", 60), ("object", 50)])
@pytest.mark.slow
def test_covariance_is_statistically_consistent(error_space, seeds):
    """Normalized parameter errors (estimate − truth) / reported std over >= 50 seeds: their
    mean square must be 1 ± 0.2 (the issue's criterion; with 50 x 5 correlated samples the
    sampling std of that mean is ~0.1).  Pixel noise is Gaussian, so the object-space error
    (CamCal's mm error) is Gaussian to first order too, with a per-point scale (depth / f):
    unweighted least squares stays unbiased and its sandwich-free covariance is close."""
    model, noise_px = "camcal7", 0.3
    squared = []
    for seed in range(seeds):
        rng = np.random.default_rng(1000 + seed)
        points, pixels, _, _ = synthetic_view(model, noise_px=noise_px, rng=rng)
        result = calibrate_single(points, pixels, model=model, image_size=IMAGE_SIZE,
                                  options=SingleOptions(error_space=error_space))
        squared.append(((result.params - TRUTH[model]) / result.params_std) ** 2)
    mean_square = float(np.mean(squared))
    print(f"{error_space}: mean squared normalized error {mean_square:.3f} over {seeds} seeds")
    assert 0.8 < mean_square < 1.2, mean_square


# ------------------------------------------------------------------- bad inputs --

def _bad(kind: str):
    points, pixels, _, _ = synthetic_view("pinhole")
    rng = np.random.default_rng(7)
    if kind == "too few points":
        return dict(points=points[:8], pixels=pixels[:8])
    if kind == "NaN point":
        points = points.copy()
        points[0, 0] = np.nan
        return dict(points=points, pixels=pixels)
    if kind == "infinite pixel":
        pixels = pixels.copy()
        pixels[0, 0] = np.inf
        return dict(points=points, pixels=pixels)
    if kind == "half-NaN pixel":
        pixels = pixels.copy()
        pixels[0, 0] = np.nan
        return dict(points=points, pixels=pixels)
    if kind == "coplanar single view":
        plane_points, plane_pixels, _ = planar_views(1, rng)
        return dict(points=plane_points, pixels=plane_pixels)
    if kind == "identical planar views":
        plane_points, plane_pixels, _ = planar_views(1, rng)
        return dict(points=plane_points, pixels=np.repeat(plane_pixels, 4, axis=0))
    if kind == "pixel shape":
        return dict(points=points, pixels=pixels[:, :1])
    if kind == "image size":
        return dict(points=points, pixels=pixels, image_size=(0, 10))
    if kind == "unknown fixed parameter":
        return dict(points=points, pixels=pixels, options=SingleOptions(fixed=("k9",)))
    if kind == "ellipse without circles":
        return dict(points=points, pixels=pixels,
                    options=SingleOptions(correspondence="ellipse"))
    raise AssertionError(kind)


@pytest.mark.parametrize("kind, error, message", [
    ("too few points", InputError, "needs 12"),
    ("NaN point", InputError, "NaN"),
    ("infinite pixel", InputError, "finite"),
    ("half-NaN pixel", InputError, "both coordinates"),
    ("coplanar single view", InputError, "planar target cannot determine K"),
    ("identical planar views", InputError, "do not determine K"),
    ("pixel shape", InputError, "shape"),
    ("image size", InputError, "positive"),
    ("unknown fixed parameter", InputError, "unknown parameter"),
    ("ellipse without circles", InputError, "circles"),
])
def test_bad_inputs(kind, error, message):
    arguments = dict(model="pinhole", image_size=IMAGE_SIZE) | _bad(kind)
    with pytest.raises(error, match=message):
        calibrate_single(arguments.pop("points"), arguments.pop("pixels"), **arguments)


@pytest.mark.parametrize("field, value", [("error_space", "mm"), ("correspondence", "conic"),
                                          ("loss", "l1"), ("loss_scale", 0.0),
                                          ("outlier_threshold", -1.0), ("ellipse_rounds", 0)])
def test_bad_options(field, value):
    with pytest.raises(InputError, match=f"options.{field}"):
        SingleOptions(**{field: value})


def test_bad_camcal_mode():
    with pytest.raises(InputError, match="0..16"):
        SingleOptions.from_camcal(17)


# ------------------------------------------------------------------- real data --

BOOFCV_SONY_CHESS = {"fx": 701.0116882676376, "fy": 698.6537946928421,
                     "cx": 308.4551818095542, "cy": 246.84300560315452,
                     "k1": -0.25559248570886445, "k2": 0.09997127476560613}
# The reference is BoofCV's own solve of the same images (no ground truth): the same model
# (2 radial terms) on other corner detections agrees to ~0.5 % in focal length; 1 % and
# 5 px in the principal point are a few of the reported standard deviations.
REAL_FOCAL_RTOL = 0.01
REAL_CENTRE_TOL_PX = 5.0
REAL_RMS_TOL_PX = 0.3  # sub-pixel corners of a 640x480 JPEG chessboard


def _sony(shared_data, subset: str) -> list:
    import cv2
    folder = shared_data / "boofcv-mono-calibration" / subset
    return [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in sorted(folder.glob("*.jpg"))]


def _radial2(result) -> dict:
    return dict(zip(("fx", "fy", "cx", "cy", "k1", "k2"), result.params[:6]))


@pytest.mark.slow
def test_real_boofcv_chessboard_against_reference(shared_data):
    from rigcal.targets.chessboard import detect_chessboard
    images = _sony(shared_data, "Sony_DSC-HX5V_Chess")
    corners = [detect_chessboard(image, cols=6, rows=4) for image in images]
    pixels = np.array([c.pixels for c in corners if len(c.ids)])
    assert len(pixels) >= 10
    i, j = np.meshgrid(np.arange(6), np.arange(4))
    points = np.stack([i.ravel() * 0.03, j.ravel() * 0.03, np.zeros(24)], 1)
    # BoofCV's model: pinhole + 2 radial terms = opencv4 with p1 = p2 = 0
    result = calibrate_single(points, pixels, model="opencv4", image_size=(640, 480),
                              options=SingleOptions(fixed=("p1", "p2")))
    found = _radial2(result)
    print({k: round(float(v), 4) for k, v in found.items()}, "RMS", round(result.rms_px, 4))
    assert result.rms_px < REAL_RMS_TOL_PX
    for name in ("fx", "fy"):
        assert found[name] == pytest.approx(BOOFCV_SONY_CHESS[name], rel=REAL_FOCAL_RTOL)
    for name in ("cx", "cy"):
        assert abs(found[name] - BOOFCV_SONY_CHESS[name]) < REAL_CENTRE_TOL_PX


BOOFCV_SONY_CIRCLE_ASYM = {"fx": 702.3105920586398, "fy": 703.3375263167515,
                           "cx": 314.85220222425215, "cy": 247.40680116242027}


def test_real_boofcv_asymmetric_circle_grid_against_reference(shared_data):
    """BoofCV's asymmetric circle grid set (5 columns of 4 disks, alternately offset; its own
    intrinsic.yaml as reference).  OpenCV's blob finder gives 20 centres in 4 of the 9
    images; centres of disks (not ellipse fits, so the perspective bias stays): 2 % in
    focal length, 10 px in the principal point (4 views)."""
    import cv2
    grids = []
    for image in _sony(shared_data, "Sony_DSC-HX5V_CircleAsym"):
        found, centres = cv2.findCirclesGrid(image, (4, 5), flags=cv2.CALIB_CB_ASYMMETRIC_GRID)
        if found:
            grids.append(centres.reshape(-1, 2).astype(float))
    assert len(grids) >= 4
    # OpenCV's asymmetric layout: point (j, i) at ((2 j + i mod 2) s, i s); the scale s does
    # not change the intrinsics
    i, j = np.divmod(np.arange(20), 4)
    points = np.stack([(2 * j + i % 2) * 0.03, i * 0.03, np.zeros(20)], 1)
    result = calibrate_single(points, np.array(grids), model="opencv4", image_size=(640, 480),
                              options=SingleOptions(fixed=("p1", "p2")))
    found = _radial2(result)
    print({k: round(float(v), 4) for k, v in found.items()}, "RMS", round(result.rms_px, 4))
    assert result.rms_px < 0.5
    for name in ("fx", "fy"):
        assert found[name] == pytest.approx(BOOFCV_SONY_CIRCLE_ASYM[name], rel=0.02)
    for name in ("cx", "cy"):
        assert abs(found[name] - BOOFCV_SONY_CIRCLE_ASYM[name]) < 10.0
