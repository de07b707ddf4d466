"""recon.triangulate: points in the rig frame, honest covariance, every status path."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bench import recon as bench_recon
from rigcal.calib import poses
from rigcal.calib.bundle import ParameterCovariance, ParameterLabel
from rigcal.calib.camera import CameraRig
from rigcal.calib.models import project
from rigcal.calib.triangulation import TriangulationStatus
from rigcal.errors import InputError
from rigcal.recon.triangulate import PointStatus, point_covariance, triangulate

# Noise-free triangulation of exact projections recovers the point to this (m):
# Gauss–Newton converges to ~1e-12 relative; 1e-9 m leaves margin at 5 m.
EXACT_TOLERANCE_M = 1e-9
# Mean Mahalanobis chi^2 (3 dof) over 2000 points has std sqrt(6/2000) ~ 0.055;
# 0.25 is ~4.5 sigma, and a covariance whose std is off by 10 % (mean chi^2 2.48
# or 3.63) fails.
CHI2_MEAN_TOLERANCE = 0.25


@pytest.fixture
def rig() -> CameraRig:
    return bench_recon.synthetic_rig()


def _points(rng, count, depth=(1.0, 6.0)):
    z = rng.uniform(*depth, count)
    return np.column_stack([rng.uniform(-0.3, 0.3, (count, 2)) * z[:, None], z])


def _three_camera_rig(rig: CameraRig) -> CameraRig:
    third = dataclasses.replace(rig.cameras[1], name="top", cam_from_rig=poses.Pose(
        poses.matrix_from_rotvec([-0.01, 0.0, 0.002]), np.array([0.0, 0.1, 0.0])))
    return CameraRig(rig.cameras + (third,))


def test_status_values_extend_calib_triangulation():
    for status in TriangulationStatus:
        assert PointStatus[status.name] == status


def test_exact_projections_are_recovered_in_the_rig_frame(rig, rng):
    truth = _points(rng, 50)
    pixels = np.stack([c.project_from_rig(truth) for c in rig.cameras])
    estimate = triangulate(rig, pixels)
    assert np.all(estimate.ok)
    assert np.max(np.abs(estimate.points - truth)) < EXACT_TOLERANCE_M
    assert np.all(estimate.num_views == 2)


def test_rig_frame_other_than_camera_0(rig, rng):
    """Moving the whole rig frame moves the points with it (cam_from_rig honoured)."""
    shift = poses.Pose(poses.matrix_from_rotvec([0.1, -0.2, 0.3]), np.array([1.0, 2.0, -0.5]))
    moved = CameraRig(tuple(dataclasses.replace(c, cam_from_rig=poses.compose(
        *c.cam_from_rig, *poses.invert(*shift))) for c in rig.cameras))
    truth_cam0 = _points(rng, 20)
    truth = poses.transform(*shift, truth_cam0)
    pixels = np.stack([c.project_from_rig(truth) for c in moved.cameras])
    estimate = triangulate(moved, pixels)
    assert np.max(np.abs(estimate.points - truth)) < EXACT_TOLERANCE_M


@pytest.mark.parametrize("three", [False, True], ids=["hartley-sturm", "n-view"])
def test_covariance_matches_monte_carlo(rig, rng, three):
    rig = _three_camera_rig(rig) if three else rig
    truth = _points(rng, 2000)
    sigma = 0.5
    pixels = np.stack([c.project_from_rig(truth) for c in rig.cameras])
    estimate = triangulate(rig, pixels + rng.normal(0, sigma, pixels.shape),
                           pixel_sigma_px=sigma)
    ok = estimate.ok
    error = estimate.points[ok] - truth[ok]
    chi2 = np.einsum("ni,nij,nj->n", error, np.linalg.inv(estimate.covariance[ok]), error)
    assert abs(chi2.mean() - 3.0) < CHI2_MEAN_TOLERANCE


def test_rig_covariance_term_matches_finite_differences(rig, rng):
    """The rig term A J_p S J_p^T A^T equals the spread of points re-triangulated from
    the same pixels by rigs shifted along each parameter (central differences)."""
    truth = _points(rng, 5)
    pixels = np.stack([c.project_from_rig(truth) for c in rig.cameras])
    covariance = bench_recon.rig_covariance_example(rig)
    predicted = triangulate(rig, pixels, rig_covariance=covariance,
                            pixel_sigma_px=1e-12).covariance
    jacobian = []
    for k, label in enumerate(covariance.labels):
        step = np.sqrt(covariance.matrix[k, k])
        plus, minus = (triangulate(bench_recon.shifted_rig(rig, [label], [sign * step]),
                                   pixels).points for sign in (1.0, -1.0))
        jacobian.append((plus - minus) / (2 * step))
    J = np.stack(jacobian, axis=-1)                                  # (N, 3, F)
    expected = J @ covariance.matrix @ np.swapaxes(J, 1, 2)
    # Central differences of a smooth map with steps of one std: relative error
    # ~ (step curvature)^2, well under 1e-3 for these sub-mrad / sub-px steps.
    assert np.allclose(predicted, expected, rtol=1e-3, atol=1e-15)


def test_status_paths(rig):
    width, height = rig.cameras[0].image_size
    good = np.array([0.1, 0.05, 3.0])
    behind = np.array([0.1, 0.05, -3.0])
    pixels = np.full((2, 6, 2), np.nan)
    pixels[:, 0] = [c.project_from_rig(good) for c in rig.cameras]
    # BEHIND_CAMERA: each camera sees the mirror image of a point behind both
    # (same line through its centre), so the lines meet behind the cameras.
    for v, camera in enumerate(rig.cameras):
        in_cam = poses.transform(*camera.cam_from_rig, behind)
        pixels[v, 1] = project(-in_cam, camera.model, camera.params)
    # PARALLEL_RAYS: the same image of a point at infinity (direction +z) in both.
    for v, camera in enumerate(rig.cameras):
        pixels[v, 2] = camera.project_from_rig(good * 1e9)
    pixels[0, 3] = pixels[0, 0]                          # TOO_FEW_VIEWS: one view
    pixels[:, 4] = pixels[:, 0]
    pixels[1, 4] = [width + 50.0, height / 2]            # OUTSIDE_IMAGE
    pixels[:, 5] = pixels[:, 0]
    pixels[1, 5, 1] += 15.0                              # LARGE_RESIDUAL: a mismatch
    estimate = triangulate(rig, pixels, max_reprojection_px=2.0, min_parallax_rad=1e-4)
    expected = [PointStatus.OK, PointStatus.BEHIND_CAMERA, PointStatus.PARALLEL_RAYS,
                PointStatus.TOO_FEW_VIEWS, PointStatus.OUTSIDE_IMAGE,
                PointStatus.LARGE_RESIDUAL]
    assert [PointStatus(s) for s in estimate.status] == expected
    assert np.all(np.isnan(estimate.points[[2, 3, 4]]))
    assert np.all(np.isnan(estimate.covariance[[2, 3, 4]]))
    assert np.all(np.isfinite(estimate.covariance[0]))
    assert list(estimate.num_views) == [2, 2, 2, 1, 1, 2]


def _bad_covariance(rig, *, labels=None, matrix=None):
    labels = labels or (ParameterLabel("intrinsics", 0, "fx"),)
    return ParameterCovariance(np.eye(len(labels)) if matrix is None else matrix, labels)


BAD_INPUTS = [
    ("one camera", dict(cameras=[0]), "cameras"),
    ("unknown camera name", dict(cameras=["left", "nope"]), "cameras"),
    ("camera index out of range", dict(cameras=[0, 7]), "cameras"),
    ("camera twice", dict(cameras=[0, 0]), "cameras"),
    ("pixels wrong shape", dict(pixels=np.zeros((2, 3))), "pixels"),
    ("pixels wrong view count", dict(pixels=np.zeros((3, 4, 2))), "pixels"),
    ("pixels infinite", dict(pixels=np.full((2, 1, 2), np.inf)), "pixels"),
    ("pixels not numbers", dict(pixels=[["a", "b"]]), "pixels"),
    ("sigma zero", dict(pixel_sigma_px=0.0), "pixel_sigma_px"),
    ("sigma NaN", dict(pixel_sigma_px=np.nan), "pixel_sigma_px"),
    ("gate negative", dict(max_reprojection_px=-1.0), "max_reprojection_px"),
    ("covariance not a ParameterCovariance", dict(rig_covariance=np.eye(3)), "rig_covariance"),
    ("covariance wrong size", dict(rig_covariance="size"), "rig_covariance"),
    ("covariance unknown parameter", dict(rig_covariance="name"), "rig_covariance"),
    ("covariance unknown camera", dict(rig_covariance="camera"), "rig_covariance"),
]


@pytest.mark.parametrize("case, overrides, argument", BAD_INPUTS, ids=[c[0] for c in BAD_INPUTS])
def test_bad_inputs(rig, case, overrides, argument):
    arguments = dict(pixels=np.full((2, 1, 2), 100.0))
    arguments.update(overrides)
    special = {"size": _bad_covariance(rig, matrix=np.eye(2)),
               "name": _bad_covariance(rig, labels=(ParameterLabel("intrinsics", 0, "zz"),)),
               "camera": _bad_covariance(rig, labels=(ParameterLabel("intrinsics", 5, "fx"),))}
    if isinstance(arguments.get("rig_covariance"), str):
        arguments["rig_covariance"] = special[arguments["rig_covariance"]]
    if case == "one camera":
        arguments["pixels"] = np.zeros((1, 1, 2))
    with pytest.raises(InputError) as info:
        triangulate(rig, arguments.pop("pixels"), **arguments)
    assert info.value.source == argument


def test_rig_with_one_camera_is_refused(rig):
    single = CameraRig(rig.cameras[:1])
    with pytest.raises(InputError, match="one camera"):
        triangulate(single, np.zeros((1, 1, 2)))


def test_point_covariance_undetermined_for_nan_points(rig):
    covariance = point_covariance(rig, [0, 1], np.full((1, 3), np.nan),
                                  np.ones((2, 1), bool), pixel_sigma_px=1.0)
    assert np.all(np.isnan(covariance))
