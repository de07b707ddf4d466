"""Disk detector (targets.disks, targets.ellipse, targets.edges): synthetic truth from the
renderer, the perspective bias against the exact projected-circle conic, real circle grids."""
from __future__ import annotations

import functools
import math

import cv2
import numpy as np
import pytest

from rigcal import calib
from rigcal.calib.poses import matrix_from_rotvec
from rigcal.errors import InputError
from rigcal.targets import disk_bias, disk_ellipses, disks, edges, ellipse, render
from rigcal.targets.specs.disk_grids import DiskGridSpec
from rigcal.targets.specs.loader import resolve_spec
from rig.synthetic import canonical_rotation, conic_centre, disk_image_conic

# Detected centres (bias removed) vs the true images of the disk centres, on 640x480
# renders with 1 px blur and 1 % noise: the benchmark measures ~0.01 px RMS there;
# 0.03 px leaves room for the small disks (radius ~12 px) of these renders.
CENTRE_RMS_TOL_PX = 0.03
# Worst single centre: 5 sigma of the above.
CENTRE_MAX_TOL_PX = 0.06
# Bias function vs the closed-form conic centre (pinhole): both exact; the 128-point fit
# agrees to round-off of the Gauss-Newton stop (1e-7 px steps).
EXACT_BIAS_TOL_PX = 1e-6

SIZE = (640, 480)


def pinhole(f=700.0, size=SIZE):
    params = np.array([f, f, (size[0] - 1) / 2, (size[1] - 1) / 2])
    return (params, functools.partial(calib.project, model="pinhole", params=params),
            functools.partial(calib.unproject, model="pinhole", params=params))


def pose(spec, rotvec, distance, shift=(0.0, 0.0)):
    R = matrix_from_rotvec(np.asarray(rotvec, float)) @ canonical_rotation(spec)
    t = np.array([shift[0], shift[1], distance]) - R @ spec.points().mean(axis=0)
    return R, t


@functools.lru_cache(maxsize=None)
def rendered(spec, rotvec, distance, shift=(0.0, 0.0), blur=1.0, noise=0.01, seed=0):
    """(image, truth ProjectedDisks) of spec at a pose; cached across tests."""
    _, project, unproject = pinhole()
    R, t = pose(spec, rotvec, distance, shift)
    options = render.RenderOptions(blur_sigma_px=blur, read_noise=noise)
    image = render.render(spec, (R, t), unproject=unproject, image_size=SIZE, project=project,
                          options=options, noise_rng=np.random.default_rng(seed)).image
    return image, disk_bias.perspective_bias(project, R, t, spec.circles())


def centre_errors(found, truth):
    corrected = disk_bias.corrected_centres(found.centres, truth.bias[found.ids])
    return np.linalg.norm(corrected - truth.centres[found.ids], axis=1)


GRID = resolve_spec("diskgrid_7x6")


# ----------------------------------------------------------------------------- ellipse maths

def test_conic_round_trip_and_direct_fit_exact(rng):
    params = np.array([101.3, 57.9, 31.0, 12.5, 0.7])
    assert np.allclose(ellipse.params_from_conic(ellipse.conic_from_params(params)), params)
    a = rng.uniform(0, 2 * np.pi, 40)
    c, s = math.cos(params[4]), math.sin(params[4])
    local = np.column_stack([params[2] * np.cos(a), params[3] * np.sin(a)])
    points = params[:2] + local @ np.array([[c, -s], [s, c]]).T
    assert np.allclose(ellipse.fit_direct(points), params, atol=1e-8)
    # noisy points: the geometric refinement's covariance predicts its own error
    noisy = points + 0.05 * rng.standard_normal(points.shape)
    fit = ellipse.refine_geometric(noisy, ellipse.fit_direct(noisy))
    sigma = np.sqrt(np.diag(fit.covariance))
    assert np.all(np.abs(fit.params - params) < 5 * sigma)
    assert fit.rms == pytest.approx(0.05, rel=0.3)


def test_sampson_jacobian_matches_central_differences(rng):
    params = np.array([10.0, 20.0, 15.0, 7.0, 0.7])
    points = rng.uniform(-5, 35, (50, 2))
    _, J = ellipse.sampson_residuals(points, params, jacobian=True)
    h = 1e-6
    numeric = np.column_stack([(ellipse.sampson_distances(points, params + h * e)
                                - ellipse.sampson_distances(points, params - h * e)) / (2 * h)
                               for e in np.eye(5)])
    assert np.allclose(J, numeric, atol=1e-6)      # central differences: O(h^2) + round-off


# ----------------------------------------------------------------------------- detection

@pytest.mark.parametrize("rotvec, label", [
    ((0.0, 0.0, 0.0), "fronto-parallel"),
    ((0.0, 0.0, math.pi), "upside down"),
    ((0.0, 0.0, math.pi / 2), "quarter turn"),
    ((0.8, 0.0, 0.3), "tilted 46 degrees"),
])
def test_detects_every_disk_with_its_id(rotvec, label):
    image, truth = rendered(GRID, rotvec, 0.5)
    found = disks.detect_disks(image, GRID)
    assert list(found.ids) == list(range(42)), (label, found.messages)
    errors = centre_errors(found, truth)
    assert np.sqrt(np.mean(errors ** 2)) < CENTRE_RMS_TOL_PX, label
    assert errors.max() < CENTRE_MAX_TOL_PX, label
    assert found.ellipses.shape == (42, 5) and found.covariances.shape == (42, 2, 2)
    assert np.all(np.linalg.eigvalsh(found.covariances) > 0)


def test_bias_removal_matters_when_tilted():
    image, truth = rendered(GRID, (0.8, 0.0, 0.3), 0.5)
    found = disks.detect_disks(image, GRID)
    raw = np.linalg.norm(found.centres - truth.centres[found.ids], axis=1)
    assert np.sqrt(np.mean(raw ** 2)) > 5 * np.sqrt(np.mean(centre_errors(found, truth) ** 2))


@pytest.mark.parametrize("fit", ["edges", "dual", "intensity"])
def test_both_fitters_are_accurate(fit):
    image, truth = rendered(GRID, (0.8, 0.0, 0.3), 0.5)
    found = disks.detect_disks(image, GRID, options=disk_ellipses.DiskOptions(fit=fit))
    assert len(found.ids) == 42
    assert np.sqrt(np.mean(centre_errors(found, truth) ** 2)) < CENTRE_RMS_TOL_PX


def test_partial_view_with_the_dot_keeps_true_ids():
    image, truth = rendered(GRID, (0.0, 0.0, 0.0), 0.35, shift=(0.06, 0.0))
    found = disks.detect_disks(image, GRID)
    assert 20 <= len(found.ids) < 42 and not found.messages
    assert centre_errors(found, truth).max() < CENTRE_MAX_TOL_PX   # right ids, right places


def test_partial_view_without_the_dot_is_refused_clearly():
    image, _ = rendered(GRID, (0.0, 0.0, 0.0), 0.35, shift=(-0.06, 0.0))
    found = disks.detect_disks(image, GRID)
    assert len(found.ids) == 0
    assert any("orientation dot not found" in m for m in found.messages)


def test_grid_without_dot_numbers_from_the_image_top_left():
    spec = DiskGridSpec(orientationMarker=False)
    image, truth = rendered(spec, (0.0, 0.0, math.pi), 0.5)
    found = disks.detect_disks(image, spec)
    assert len(found.ids) == 42
    first = found.centres[found.ids == 0][0]
    assert np.all(first.sum() <= found.centres.sum(axis=1) + 1e-9)
    # seen upside down, id k is the disk the spec calls 41 - k
    assert centre_errors(found._replace(ids=41 - found.ids), truth).max() < CENTRE_MAX_TOL_PX


def test_camcal_two_planes():
    spec = resolve_spec("camcal_planes_7x6")
    image, truth = rendered(spec, (0.0, 0.0, 0.0), 1.3)
    found = disks.detect_disks(image, spec)
    assert list(found.ids) == list(range(84)), found.messages
    assert centre_errors(found, truth).max() < CENTRE_MAX_TOL_PX


# Steep faces (60-65 degrees) image disks of 3-6 px minor axis: centres to ~0.1 px; a
# wrong id would be a whole pitch (>= 10 px) off, so 0.3 px checks ids and placement.
STEEP_MAX_TOL_PX = 0.3


@pytest.mark.parametrize("rotvec", [(1.05, 0.0, 0.3), (0.0, 1.05, 0.5)],
                         ids=["60 deg about x", "60 deg about y"])
def test_detects_a_60_degree_view(rotvec):
    image, truth = rendered(GRID, rotvec, 0.45)
    found = disks.detect_disks(image, GRID)
    assert len(found.ids) >= 41, found.messages      # measured 42 and 41 (one at the border)
    errors = centre_errors(found, truth)
    assert np.sqrt(np.mean(errors ** 2)) < CENTRE_RMS_TOL_PX
    assert errors.max() < CENTRE_MAX_TOL_PX


@pytest.mark.parametrize("rotvec", [(0.0, 0.5, 0.0), (0.0, -0.5, 0.1)],
                         ids=["right face steep", "left face steep"])
def test_camcal_two_planes_both_faces_when_one_is_steep(rotvec):
    """A non-coplanar view: both faces with the spec's ids, one seen at ~60-70 degrees."""
    spec = resolve_spec("camcal_planes_7x6")
    image, truth = rendered(spec, rotvec, 1.3)
    found = disks.detect_disks(image, spec)
    assert list(found.ids) == list(range(84)), found.messages
    assert centre_errors(found, truth).max() < STEEP_MAX_TOL_PX


def test_blank_image_gives_nothing_and_says_so():
    found = disks.detect_disks(np.full((120, 160), 128, np.uint8), GRID)
    assert len(found.ids) == 0 and found.messages


def test_covariance_is_the_right_size():
    """Predicted centre sigma vs the scatter over noise realisations of one render."""
    _, project, unproject = pinhole()
    R, t = pose(GRID, (0.5, 0.2, 0.1), 0.5)
    irradiance = render.render(GRID, (R, t), unproject=unproject, image_size=SIZE,
                               project=project).irradiance
    options = render.RenderOptions(blur_sigma_px=1.0, read_noise=0.03)
    runs = [disks.detect_disks(render.form_image(irradiance, options, np.random.default_rng(s)),
                               GRID) for s in range(6)]
    assert all(len(r.ids) == 42 for r in runs)
    centres = np.array([r.centres for r in runs])
    empirical = np.sqrt(np.mean(np.var(centres, axis=0, ddof=1)))
    predicted = np.sqrt(np.mean([np.trace(r.covariances, axis1=1, axis2=2) / 2 for r in runs]))
    # 6 runs x 42 disks: the empirical sigma is good to ~5 %; the intensity fit's covariance
    # (independent pixel noise, exact here) measured 1.03 of it, so 0.8..1.25 (4 sigma)
    assert 0.8 < predicted / empirical < 1.25


# ----------------------------------------------------------------------------- bias

def test_bias_matches_exact_conic_centre():
    params, project, _ = pinhole()
    K = np.array([[params[0], 0, params[2]], [0, params[1], params[3]], [0, 0, 1]])
    R, t = pose(GRID, (0.9, 0.3, 0.2), 0.4)
    circles = GRID.circles()
    result = disk_bias.perspective_bias(project, R, t, circles)
    exact = conic_centre(disk_image_conic(K, circles.centres @ R.T + t, circles.axis_u @ R.T,
                                          circles.axis_v @ R.T))
    assert np.abs(result.ellipse_centres - exact).max() < EXACT_BIAS_TOL_PX


def _bias_of(radius, tilt_deg):
    spec = DiskGridSpec(radius=radius)
    _, project, _ = pinhole()
    R, t = pose(spec, (math.radians(tilt_deg), 0.0, 0.0), 0.5)
    return np.linalg.norm(disk_bias.perspective_bias(project, R, t, spec.circles()).bias, axis=1)


def test_bias_grows_with_tilt_and_with_disk_size_as_theory_says():
    # A disk of radius r at depth Z on the axis, its plane tilted by theta, has its ellipse
    # centre displaced by ~ f (r / Z)^2 sin(theta) cos(theta) (second order in r / Z): zero
    # facing the camera, growing with the tilt up to 45 degrees, then falling as sin 2theta.
    tilts = np.array([0, 15, 30, 45, 60])
    mean_bias = np.array([np.mean(_bias_of(0.012, a)) for a in tilts])
    assert mean_bias[0] < 1e-3                     # fronto-parallel: an affine view, no bias
    assert np.all(np.diff(mean_bias[:4]) > 0)
    shape = np.sin(np.radians(2 * tilts[1:]))
    # 15 %: the grid's disks sit off the axis and at varying depths, which the on-axis
    # formula ignores
    assert np.allclose(mean_bias[1:] / mean_bias[3], shape, rtol=0.15)
    # the bias is second order in the disk's angular size: doubling the radius ~4x
    ratio = np.mean(_bias_of(0.018, 45)) / np.mean(_bias_of(0.009, 45))
    assert 3.6 < ratio < 4.4


def test_distortion_is_handled_through_the_project_callable():
    params = np.array([700.0, 700.0, 319.5, 239.5, -0.3, 0.1, 0.0, 0.0, 0.0])
    project = functools.partial(calib.project, model="opencv5", params=params)
    R, t = pose(GRID, (0.6, 0.0, 0.0), 0.5, shift=(0.1, 0.05))
    result = disk_bias.perspective_bias(project, R, t, GRID.circles())
    assert np.all(np.isfinite(result.bias)) and np.abs(result.bias).max() > 0.01


# ----------------------------------------------------------------------------- registry

def test_registers_as_the_detector_of_disk_targets():
    from rigcal.targets import detections
    disks.register()
    entry = detections.DETECTORS["diskgrid"]
    image, _ = rendered(GRID, (0.0, 0.0, 0.0), 0.5)
    points = entry.detect(image, GRID)
    assert len(points) == 42 and points.ellipses.shape == (42, 5)
    assert entry.options(GRID)["blur_size"] == 3.0


# ----------------------------------------------------------------------------- bad inputs

R_OK, T_OK = np.eye(3), np.array([0.0, 0.0, 1.0])
PROJECT = pinhole()[1]

BAD_INPUTS = [
    ("spec not a spec", lambda: disks.detect_disks(np.zeros((50, 50), np.uint8), "diskgrid"),
     TypeError, "spec"),
    ("corner target", lambda: disks.detect_disks(np.zeros((50, 50), np.uint8),
                                                 resolve_spec("chessboard_9x6")),
     InputError, "chessboard"),
    ("1-D image", lambda: disks.detect_disks(np.zeros(50, np.uint8), GRID), InputError, "image"),
    ("NaN image", lambda: disk_ellipses.find_ellipses(np.full((50, 50), np.nan)), InputError, "NaN"),
    ("unknown fit", lambda: disk_ellipses.DiskOptions(fit="moments"), InputError, "fit"),
    ("low > high", lambda: edges.EdgeOptions(low_threshold=50, high_threshold=40),
     InputError, "low"),
    ("negative blur", lambda: edges.EdgeOptions(blur_size=-1), InputError, "blur_size"),
    ("R not a rotation", lambda: disk_bias.perspective_bias(PROJECT, 2 * R_OK, T_OK, GRID.circles()),
     InputError, "R"),
    ("t wrong shape", lambda: disk_bias.perspective_bias(PROJECT, R_OK, T_OK[:2], GRID.circles()),
     InputError, "t"),
    ("disks behind", lambda: disk_bias.perspective_bias(PROJECT, R_OK, -T_OK, GRID.circles()),
     InputError, "front"),
    ("circles not Circles", lambda: disk_bias.perspective_bias(PROJECT, R_OK, T_OK, np.zeros((3, 3))),
     TypeError, "Circles"),
    ("few samples", lambda: disk_bias.perspective_bias(PROJECT, R_OK, T_OK, GRID.circles(),
                                                   samples=4), InputError, "samples"),
    ("shape mismatch", lambda: disk_bias.corrected_centres(np.zeros((3, 2)), np.zeros((2, 2))),
     InputError, "measured"),
    ("too few points", lambda: ellipse.fit_direct(np.zeros((3, 2))), InputError, "points"),
    ("gradients shape", lambda: ellipse.fit_dual(np.zeros((8, 2)), np.zeros((7, 2)),
                                                 initial=np.array([0, 0, 1, 1, 0.0])),
     InputError, "gradients"),
]


@pytest.mark.parametrize("label, call, error, words", BAD_INPUTS, ids=[b[0] for b in BAD_INPUTS])
def test_bad_inputs(label, call, error, words):
    with pytest.raises(error, match=words):
        call()


# ----------------------------------------------------------------------------- real data

BOOFCV_REGULAR = DiskGridSpec(cols=10, rows=8, spacing=0.025, radius=0.0075, margin=0.0075,
                              orientationMarker=False)
# A wrong id puts a disk a whole pitch (26-54 px here) from where a homography of the grid
# puts it; the lens's distortion alone leaves <= 1.4 px (measured), so 0.1 pitch separates.
HOMOGRAPHY_RESIDUAL_TOL_PITCH = 0.1


def test_real_regular_circle_grids_every_disk_right_ids(shared_data):
    """BoofCV's 10x8 regular circle grid (no dot, glare and shade on the JPEGs): every disk
    of every view, ids forming the grid, disk 0 at the image's top-left corner of it."""
    folder = shared_data / "boofcv-mono-calibration" / "Sony_DSC-HX5V_CircleRegular"
    paths = sorted(folder.glob("image*.jpg"))
    assert len(paths) == 6
    for path in paths:
        found = disks.detect_disks(cv2.imread(str(path)), BOOFCV_REGULAR)
        # 80 measured on all six (the local-contrast pass finds the disks dimmed by glare)
        assert list(found.ids) == list(range(80)), (path.name, found.messages)
        grid = np.column_stack([found.ids % 10, found.ids // 10]).astype(float)
        H, _ = cv2.findHomography(grid, found.centres, 0)
        predicted = cv2.perspectiveTransform(grid[None], H)[0]
        pitch = np.median(np.linalg.norm(np.diff(found.centres.reshape(8, 10, 2), axis=1), axis=-1))
        residual = np.linalg.norm(predicted - found.centres, axis=1).max()
        assert residual < HOMOGRAPHY_RESIDUAL_TOL_PITCH * pitch, path.name
        first = predicted[0]
        corners = predicted[[9, 70, 79]]
        assert np.all(first.sum() < corners.sum(axis=1)), path.name


def test_partial_grid_without_dot_spanning_the_grid_keeps_true_ids():
    """No dot, several disks lost (painted over): the lattice still spans every row and
    column, so its place is fixed; the lost disks are refound or simply have no id."""
    spec = DiskGridSpec(orientationMarker=False)
    image, truth = rendered(spec, (0.3, 0.0, 0.1), 0.5)
    image = image.copy()
    lost = [9, 10, 23, 31]
    paper = int(np.percentile(image, 90))          # most of the image is the board
    for k in lost:                      # paint the disk the paper's colour
        x, y = truth.centres[k]
        cv2.circle(image, (int(round(x)), int(round(y))), 24, paper, -1)
    found = disks.detect_disks(image, spec)
    assert set(found.ids) == set(range(42)) - set(lost), found.messages
    assert centre_errors(found, truth).max() < CENTRE_MAX_TOL_PX


def test_partial_grid_without_dot_missing_a_row_is_refused():
    spec = DiskGridSpec(orientationMarker=False)
    image, _ = rendered(spec, (0.0, 0.0, 0.0), 0.35, shift=(0.0, -0.07))
    found = disks.detect_disks(image, spec)
    assert len(found.ids) == 0
    assert any("every row and column" in m for m in found.messages)
