"""Renderer: intensity centroids of rendered disks against the analytic centres."""
from __future__ import annotations

import numpy as np
import pytest

from rigcal.calib import project, unproject
from rigcal.calib.poses import matrix_from_rotvec
from rigcal.rig.synthetic import CameraTruth, disk_image_centres, homography_matrix
from rigcal.targets import render as R
from rigcal.targets.specs.base import Circles, Surface, disk_albedo
from rigcal.targets.specs.disk_grids import DiskGridSpec
from rigcal.targets.specs.loader import resolve_spec

CENTROID_TOL_PX = 0.005     # the bound for an independent intensity centroid
PINHOLE = [2000.0, 2000.0, 159.3, 161.7]     # fx fy cx cy: centre off the pixel grid
SIZE = (320, 320)


def _one_disk(radius: float) -> tuple[Surface, Circles]:
    """A white 1 m board with one black disk at its middle (target frame: z = 0 plane)."""
    surface = Surface(np.array([-0.5, -0.5, 0.0]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]),
                      (1.0, 1.0), np.array([0, 0, -1.0]),
                      disk_albedo(np.array([[0.5, 0.5]]), np.array([radius])),
                      np.array([[0.5, 0.5, radius]]), np.zeros((0, 4)))
    circle = Circles(np.zeros((1, 3)), np.array([[radius, 0, 0]]), np.array([[0, radius, 0]]))
    return surface, circle


def _intensity_centroid(irradiance: np.ndarray, options: R.RenderOptions) -> np.ndarray:
    """Centroid (x, y) of the ink, weight (white - I) / (white - black); independent of
    the renderer's geometry (only the image is used)."""
    weight = (options.white - irradiance) / (options.white - options.black)
    weight[np.abs(weight) < 1e-12] = 0.0
    ys, xs = np.mgrid[:irradiance.shape[0], :irradiance.shape[1]]
    return np.array([(weight * xs).sum(), (weight * ys).sum()]) / weight.sum()


def _render_disk(radius, R_cam_from_target, t, supersample=16):
    surface, circle = _one_disk(radius)
    camera = CameraTruth("c", "pinhole", np.array(PINHOLE), SIZE, np.eye(3), np.zeros(3))
    options = R.RenderOptions(supersample=supersample, bit_depth=16)
    result = R.render([surface], (R_cam_from_target, t),
                      unproject=lambda p: unproject(p, "pinhole", PINHOLE),
                      project=lambda x: project(x, "pinhole", PINHOLE),
                      image_size=SIZE, options=options)
    ellipse, region = disk_image_centres(circle, camera, R_cam_from_target, t)
    centre = project(t, "pinhole", PINHOLE)
    return result, options, ellipse[0], region[0], centre


def test_fronto_parallel_centroid_matches_analytic_centre():
    t = np.array([0.0021, -0.0013, 1.0])          # disk centre at a sub-pixel position
    result, options, ellipse, _, centre = _render_disk(0.02, np.eye(3), t)  # radius 40 px
    measured = _intensity_centroid(result.irradiance, options)
    np.testing.assert_allclose(ellipse, centre, atol=1e-9)   # fronto-parallel: no bias
    assert np.linalg.norm(measured - centre) <= CENTROID_TOL_PX
    # the quantised 16-bit image gives the same answer
    image = result.image.astype(float) / 65535
    assert np.linalg.norm(_intensity_centroid(image, options) - centre) <= CENTROID_TOL_PX
    # only pixels an edge crosses were supersampled (a ring, not the whole disk)
    assert 0 < result.supersampled.sum() < 0.3 * np.pi * 40 ** 2


def _oblique_case(tilt_deg: float, radius: float):
    rotation = matrix_from_rotvec(np.array([np.radians(tilt_deg), 0.0, 0.0]))
    t = np.array([0.0011, 0.0007, 0.8])
    return _render_disk(radius, rotation, t, supersample=12)


@pytest.mark.parametrize("tilt_deg, radius", [(30.0, 0.02), (55.0, 0.02), (55.0, 0.01)])
def test_oblique_centroid_follows_the_ellipse_centre_not_the_projected_centre(tilt_deg, radius):
    result, options, ellipse, region, centre = _oblique_case(tilt_deg, radius)
    measured = _intensity_centroid(result.irradiance, options)
    bias = np.linalg.norm(ellipse - centre)
    assert bias > 20 * CENTROID_TOL_PX                 # the bias is real and measurable here
    np.testing.assert_allclose(region, ellipse, atol=1e-4)   # polygon centroid, 256 points
    assert np.linalg.norm(measured - ellipse) <= CENTROID_TOL_PX
    assert abs(np.linalg.norm(measured - centre) - bias) <= CENTROID_TOL_PX


def test_bias_grows_with_tilt_and_disk_size():
    camera = CameraTruth("c", "pinhole", np.array(PINHOLE), SIZE, np.eye(3), np.zeros(3))

    def bias(tilt_deg, radius):
        _, circle = _one_disk(radius)
        rotation = matrix_from_rotvec(np.array([np.radians(tilt_deg), 0.0, 0.0]))
        t = np.array([0.0011, 0.0007, 0.8])
        ellipse, _ = disk_image_centres(circle, camera, rotation, t)
        return np.linalg.norm(ellipse[0] - project(t, "pinhole", PINHOLE))

    # theory (disk on the optical axis, first order): bias = f r^2 sin(2 tilt) / (2 z^2):
    # it grows with the tilt up to 45 degrees, then falls as the disk turns edge-on
    tilts = np.array([0.0, 15.0, 30.0, 45.0, 60.0])
    by_tilt = np.array([bias(a, 0.02) for a in tilts])
    assert by_tilt[0] < 1e-9 and np.all(np.diff(by_tilt[:4]) > 0)
    np.testing.assert_allclose(by_tilt[1:] / np.sin(np.radians(2 * tilts[1:])),
                               2000 * 0.02 ** 2 / (2 * 0.8 ** 2), rtol=0.05)
    radii = [0.005, 0.01, 0.02, 0.04]
    by_radius = np.array([bias(45.0, r) for r in radii])
    assert np.all(np.diff(by_radius) > 0)
    # theory: to first order the bias is quadratic in the radius (f r^2 sin cos / z^2)
    ratios = by_radius[1:] / by_radius[:-1]
    np.testing.assert_allclose(ratios, 4.0, rtol=0.05)


def test_exact_conic_agrees_with_a_dense_boundary_fit():
    from rigcal.rig.synthetic import conic_centre, disk_image_conic, fit_conic
    rng = np.random.default_rng(3)
    _, circle = _one_disk(0.03)
    K = homography_matrix("pinhole_skew", [900.0, 950.0, 300.0, 200.0, 3.0])
    for _ in range(5):
        rotation = matrix_from_rotvec(rng.uniform(-0.8, 0.8, 3))
        t = np.array([*rng.uniform(-0.2, 0.2, 2), rng.uniform(0.6, 1.5)])
        boundary = circle.boundary(64)[0] @ rotation.T + t
        pixels = project(boundary, "pinhole_skew", [900.0, 950.0, 300.0, 200.0, 3.0])
        exact = disk_image_conic(K, rotation @ circle.centres[0] + t, rotation @ circle.axis_u[0],
                                 rotation @ circle.axis_v[0])
        homogeneous = np.column_stack([pixels, np.ones(len(pixels))])
        # every projected boundary point lies on the exact conic
        residual = np.einsum("ni,ij,nj->n", homogeneous, exact, homogeneous)
        assert np.max(np.abs(residual)) < 1e-10
        np.testing.assert_allclose(conic_centre(fit_conic(pixels)), conic_centre(exact), atol=1e-6)


def test_aprilgrid_render_is_detected_by_libapriltag_with_kalibr_corner_order():
    apriltag = pytest.importorskip("apriltag")
    spec = resolve_spec("aprilgrid_6x6")
    grid = spec.__class__(tagCols=2, tagRows=2, borderBits=1, cornerSquares=False, name="g")
    K = [1200.0, 1200.0, 319.5, 239.5]
    size = (640, 480)
    rotation = np.diag([1.0, -1.0, -1.0])        # y up on the page -> image y down, facing us
    centre = grid.points().mean(axis=0)
    t = np.array([0.0, 0.0, 0.9]) - rotation @ centre
    result = R.render(grid, (rotation, t), unproject=lambda p: unproject(p, "pinhole", K),
                      image_size=size, options=R.RenderOptions(supersample=4))
    detections = apriltag.apriltag("tag36h11").detect(result.image)
    truth = project(grid.points() @ rotation.T + t, "pinhole", K)
    assert sorted(d["id"] for d in detections) == [0, 1, 2, 3]
    for d in detections:
        # python3-apriltag reports libapriltag's raw quad p[0..3] (no sub-pixel refinement,
        # its own pixel origin up to 0.5 px off ours): 1 px checks ids and corner ORDER,
        # neighbouring corners being ~117 px apart
        corners = np.asarray(d["lb-rb-rt-lt"])
        np.testing.assert_allclose(corners, truth[4 * d["id"]:4 * d["id"] + 4], atol=1.0)


BAD_RENDER_CALLS = [
    (dict(cam_from_target=(np.eye(2), np.zeros(3))), ValueError),
    (dict(cam_from_target=(np.eye(3), np.zeros(2))), ValueError),
    (dict(cam_from_target=(2 * np.eye(3), np.zeros(3))), ValueError),
    (dict(cam_from_target=(np.eye(3), np.array([0, 0, np.nan]))), ValueError),
    (dict(image_size=(0, 10)), ValueError),
    (dict(image_size=(10.5, 10)), ValueError),
    (dict(target=[]), TypeError),
    (dict(options=R.RenderOptions(read_noise=0.1)), ValueError),     # noise without a generator
]


@pytest.mark.parametrize("change, error", BAD_RENDER_CALLS)
def test_bad_render_calls(change, error):
    call = dict(target=DiskGridSpec(), cam_from_target=(np.eye(3), np.array([0, 0, 1.0])),
                image_size=(40, 30), options=R.RenderOptions())
    call.update(change)
    target = call.pop("target")
    pose = call.pop("cam_from_target")
    with pytest.raises(error):
        R.render(target, pose, unproject=lambda p: unproject(p, "pinhole", [50, 50, 20, 15]),
                 **call)


@pytest.mark.parametrize("options", [dict(supersample=0), dict(bit_depth=12), dict(white=1.5),
                                     dict(gamma=0.0), dict(blur_sigma_px=-1.0)])
def test_bad_render_options(options):
    with pytest.raises(ValueError, match=next(iter(options))):
        R.RenderOptions(**options)


def test_image_formation_steps():
    irradiance = np.full((40, 60), 0.5)
    base = R.form_image(irradiance, R.RenderOptions(bit_depth=16), None)
    assert base.dtype == np.uint16 and np.all(base == round(0.5 * 65535))
    vignetted = R.form_image(irradiance, R.RenderOptions(vignetting=0.3), None)
    assert vignetted[20, 30] > vignetted[0, 0]                 # darker corners
    assert vignetted[0, 0] == round(0.5 * 0.7 * 255)
    gamma = R.form_image(irradiance, R.RenderOptions(gamma=2.2), None)
    assert gamma[0, 0] == round(0.5 ** (1 / 2.2) * 255)
    noisy_a = R.form_image(irradiance, R.RenderOptions(read_noise=0.02, bit_depth=16),
                           np.random.default_rng(5))
    noisy_b = R.form_image(irradiance, R.RenderOptions(read_noise=0.02, bit_depth=16),
                           np.random.default_rng(5))
    np.testing.assert_array_equal(noisy_a, noisy_b)            # seeded
    # read-noise sigma 0.02 full scale, 2400 pixels: the sample std is within 10 %
    assert abs(noisy_a.std() / 65535 - 0.02) < 0.002
