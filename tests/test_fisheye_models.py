"""The wide-angle models against their references, over their whole fields of view:
cv2.fisheye (kannala_brandt), cv2.omnidir (mei), mrcal (stereographic), and the
papers' closed forms written out again here (double sphere, EUCM).  The
registry-wide checks (gradients, round trips, NaN outside the domain) are in
test_models.py."""
from __future__ import annotations

import cv2
import mrcal
import numpy as np
import pytest

import model_fields
from rigcal import calib

# Same formula in double precision (as test_models.PEER_PX).
PEER_PX = 1e-9
# Gradients of the same formula: relative to each column's largest entry.
PEER_GRADIENT_REL = 1e-9


def camera_matrix(params) -> np.ndarray:
    fx, fy, cx, cy = params[:4]
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def test_kannala_brandt_is_cv2_fisheye(rng):
    params = model_fields.wide_angle_params("kannala_brandt", rng)
    # cv2.fisheye works on x/z: only points in front of the camera (theta < 90 deg)
    theta = np.radians(89.0) * np.sqrt(rng.random(500))
    points = model_fields.directions(theta, rng.uniform(0, 2 * np.pi, 500)) * 2.0
    theirs, _ = cv2.fisheye.projectPoints(points.reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                                          camera_matrix(params), params[4:])
    ours = calib.project(points, "kannala_brandt", params)
    assert np.max(np.abs(ours - theirs[:, 0, :])) < PEER_PX


def test_mei_is_cv2_omnidir_over_the_whole_field(rng):
    if not hasattr(cv2, "omnidir"):
        pytest.skip("this OpenCV has no contrib omnidir module")
    params = model_fields.wide_angle_params("mei", rng)
    points = model_fields.points_over_field("mei", params, rng, 500)
    assert np.any(points[:, 2] < 0)  # beyond 90 degrees: xi ~ 1.1 reaches ~155
    xi, distortion = params[4], params[5:]
    theirs, _ = cv2.omnidir.projectPoints(points.reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                                          camera_matrix(params), xi, distortion.reshape(1, 4))
    ours = calib.project(points, "mei", params)
    assert np.max(np.abs(ours - theirs[:, 0, :])) < PEER_PX


def test_stereographic_is_mrcal_over_the_whole_sphere(rng):
    params = model_fields.wide_angle_params("stereographic", rng)
    points = model_fields.points_over_field("stereographic", params, rng, 500)
    theirs, dq_dpoints, dq_dparams = mrcal.project(points, "LENSMODEL_STEREOGRAPHIC", params,
                                                   get_gradients=True)
    ours = calib.project(points, "stereographic", params, get_gradients=True)
    assert np.max(np.abs(ours.pixels - theirs)) < PEER_PX * np.abs(theirs).max() / 1e3
    for mine, reference in ((ours.dpixels_dpoints, dq_dpoints),
                            (ours.dpixels_dparams, dq_dparams)):
        scale = np.abs(reference).max(axis=(0, 1), keepdims=True) + 1e-300
        assert np.max(np.abs(mine - reference) / scale) < PEER_GRADIENT_REL


def double_sphere_paper(params, points):
    """Usenko, Demmel, Cremers 2018, eq. (40)-(45), written out again."""
    fx, fy, cx, cy, xi, alpha = params
    x, y, z = points.T
    d1 = np.sqrt(x**2 + y**2 + z**2)
    d2 = np.sqrt(x**2 + y**2 + (xi * d1 + z) ** 2)
    denominator = alpha * d2 + (1 - alpha) * (xi * d1 + z)
    return np.stack([fx * x / denominator + cx, fy * y / denominator + cy], axis=1)


def eucm_paper(params, points):
    """Khomutenko et al. 2016 in Usenko et al. 2018's form, eq. (16)-(18)."""
    fx, fy, cx, cy, alpha, beta = params
    x, y, z = points.T
    d = np.sqrt(beta * (x**2 + y**2) + z**2)
    denominator = alpha * d + (1 - alpha) * z
    return np.stack([fx * x / denominator + cx, fy * y / denominator + cy], axis=1)


@pytest.mark.parametrize("model, formula", [("double_sphere", double_sphere_paper),
                                            ("eucm", eucm_paper)])
def test_follows_the_paper_over_the_whole_field(model, formula, rng):
    params = model_fields.wide_angle_params(model, rng)
    points = model_fields.points_over_field(model, params, rng, 500)
    assert np.any(points[:, 2] < 0)
    assert np.max(np.abs(calib.project(points, model, params) - formula(params, points))) < 1e-10


@pytest.mark.parametrize("model", ["mei", "double_sphere", "eucm"])
def test_the_domain_bound_is_where_the_papers_put_it(model, rng):
    """Just inside the bound: imaged and recovered; just outside: NaN both ways."""
    params = model_fields.wide_angle_params(model, rng)
    bound = model_fields.max_angle(model, params)
    inside = model_fields.directions(np.full(8, bound - 1e-6), np.linspace(0, 6, 8))
    outside = model_fields.directions(np.full(8, bound + 1e-6), np.linspace(0, 6, 8))
    pixels = calib.project(inside, model, params)
    assert np.all(np.isfinite(pixels))
    assert np.max(np.abs(calib.unproject(pixels, model, params) - inside)) < 1e-6
    assert np.all(np.isnan(calib.project(outside, model, params)))


def test_kannala_brandt_unprojects_to_its_fold_and_no_further():
    # theta_d = theta (1 - 0.1 theta^2) folds where 1 - 0.3 theta^2 = 0: theta = 1.826 rad
    params = np.array([300.0, 300.0, 320.0, 240.0, -0.1, 0.0, 0.0, 0.0])
    fold = np.sqrt(1 / 0.3)
    near = model_fields.directions(np.array([fold - 1e-4, np.pi / 2, 1e-3]), np.zeros(3))
    rays = calib.unproject(calib.project(near, "kannala_brandt", params), "kannala_brandt",
                           params)
    assert np.max(np.abs(rays - near)) < 1e-9
    theta_d_fold = fold * (1 - 0.1 * fold**2)
    beyond = [[320 + 300 * theta_d_fold * 1.001, 240.0]]
    assert np.all(np.isnan(calib.unproject(beyond, "kannala_brandt", params)))


@pytest.mark.parametrize("model", list(model_fields.WIDE_ANGLE_PARAMS))
def test_rays_at_and_behind_90_degrees_are_imaged(model, rng):
    params = model_fields.wide_angle_params(model, rng)
    theta = np.array([np.pi / 2, min(0.99 * model_fields.max_angle(model, params), 3.0)])
    rays = model_fields.directions(theta, np.array([0.3, 2.0]))
    pixels = calib.project(rays, model, params)
    assert np.all(np.isfinite(pixels))
    assert np.max(np.abs(calib.unproject(pixels, model, params) - rays)) < 1e-9


@pytest.mark.parametrize("model", list(model_fields.WIDE_ANGLE_PARAMS))
def test_pnp_finds_a_board_seen_beyond_90_degrees(model, rng):
    """A board whose rays all lie past 90 degrees from the axis: the pose start is
    solved about the rays' mean direction (calib/pnp.py), then refined in pixels."""
    from rigcal.calib.pnp import solve_pnp
    from rigcal.calib.poses import matrix_from_rotvec

    params = model_fields.wide_angle_params(model, rng)
    angle = min(0.85 * model_fields.max_angle(model, params), np.radians(100))
    gx, gy = np.meshgrid(np.linspace(-0.15, 0.15, 6), np.linspace(-0.1, 0.1, 5))
    board = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    R = matrix_from_rotvec([0.0, angle, 0.0]) @ matrix_from_rotvec([0.1, -0.2, 0.05])
    t = 1.5 * model_fields.directions(np.array(angle), np.array(0.0))
    in_cam = board @ R.T + t
    assert np.all(in_cam[:, 2] < 0) == (angle > np.radians(95))
    pixels = calib.project(in_cam, model, params)
    result = solve_pnp(board, pixels, model=model, params=params)
    assert np.abs(result.R_cam_from_target - R).max() < 1e-9
    assert np.abs(result.t_cam_from_target - t).max() < 1e-9


def test_every_wide_angle_model_has_its_field_of_view_written_out():
    """A new wide-angle model needs its parameters and domain in model_fields, or the
    registry-wide tests would not know its field of view."""
    wide = {info.name for info in calib.models() if info.wide_angle}
    assert wide == set(model_fields.WIDE_ANGLE_PARAMS) == set(model_fields._MAX_ANGLE)
    assert {"kannala_brandt", "mei", "double_sphere", "eucm", "stereographic"} <= wide
