"""Tests of calib/pnp.py: pose from known intrinsics, every registered model."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rigcal.calib import model_info, models, pnp, project
from rigcal.errors import InputError

# Exact data: SQPnP + Gauss–Newton in float64 converge to ~1e-15 in R and t
# (observed); 1e-9 leaves margin for the unproject Newton iteration's residual.
EXACT_ROTATION = 1e-9
EXACT_TRANSLATION_M = 1e-9
EXACT_RMS_PX = 1e-8

# Distortion terms small enough that every model stays one-to-one over the image.
SPECIAL_VALUES = {"s": 0.5, "xc": 322.0, "yc": 238.0}
PIXEL_SPACE_VALUES = {"k1": 1e-5, "k2": 1e-9}  # Personnaz: L(r) = 1 + k1 r + k2 r^2, r in px
DEFAULT_DISTORTION = 0.01


def typical_params(model: str) -> np.ndarray:
    """(N,) parameters of `model`: a 640x480 camera with mild distortion."""
    info = model_info(model)
    values = [800.0, 780.0, 320.0, 240.0]
    for name in info.param_names[4:]:
        if info.distortion_space == "pixels" and name in PIXEL_SPACE_VALUES:
            values.append(PIXEL_SPACE_VALUES[name])
        else:
            values.append(SPECIAL_VALUES.get(name, DEFAULT_DISTORTION))
    return np.array(values)


def scene(rng, *, planar=False, count=40):
    points = rng.uniform(-0.4, 0.4, (count, 3))
    if planar:
        points[:, 2] = 0.0
    R = Rotation.from_rotvec(rng.normal(0, 0.3, 3)).as_matrix()
    t = np.array([0.05, -0.02, 1.5]) + rng.normal(0, 0.05, 3)
    return points, R, t


@pytest.mark.parametrize("model", [info.name for info in models()])
@pytest.mark.parametrize("planar", [False, True])
def test_exact_data_recovers_pose_for_every_model(rng, model, planar):
    params = typical_params(model)
    points, R, t = scene(rng, planar=planar)
    pixels = project(points @ R.T + t, model, params)
    result = pnp.solve_pnp(points, pixels, model=model, params=params)
    assert np.abs(result.R_cam_from_target - R).max() < EXACT_ROTATION
    assert np.abs(result.t_cam_from_target - t).max() < EXACT_TRANSLATION_M
    assert result.rms_px < EXACT_RMS_PX
    assert result.converged
    assert result.residuals_px.shape == (len(points), 2)


def test_refinement_reaches_the_pixel_optimum(rng):
    """The refined pose's RMS is a minimum: perturbing it in any of the 6
    directions raises the cost (a test that fails if Gauss–Newton stops early
    or minimizes the wrong error, e.g. in the normalized plane)."""
    model = "opencv8"
    params = typical_params(model)
    points, R, t = scene(rng)
    pixels = project(points @ R.T + t, model, params) + rng.normal(0, 0.5, (len(points), 2))
    result = pnp.solve_pnp(points, pixels, model=model, params=params)
    cost = np.sum(result.residuals_px**2)
    for axis in range(6):
        for sign in (-1, 1):
            step = np.zeros(6)
            step[axis] = sign * 1e-5
            R2 = Rotation.from_rotvec(step[:3]).as_matrix() @ result.R_cam_from_target
            t2 = result.t_cam_from_target + step[3:]
            residual = project(points @ R2.T + t2, model, params) - pixels
            assert np.sum(residual**2) > cost


def pose_error(noise_px, seeds, model="camcal12"):
    params = typical_params(model)
    errors = []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        points, R, t = scene(rng)
        pixels = project(points @ R.T + t, model, params)
        pixels += rng.normal(0, noise_px, pixels.shape)
        result = pnp.solve_pnp(points, pixels, model=model, params=params)
        errors.append(np.linalg.norm(result.t_cam_from_target - t))
    return float(np.mean(errors))


def test_error_shrinks_with_noise():
    """Maximum likelihood pose error ~ proportional to noise: 10x less noise must
    give at least 4x less error (expected ~10x; 4x covers the spread of 8 seeds)."""
    assert pose_error(0.1, range(8)) < pose_error(1.0, range(8)) / 4


def test_rms_matches_the_noise_level(rng):
    """Per-point RMS of the fit ~ sigma * sqrt(2 (2N - 6) / (2N)) for Gaussian noise sigma
    per coordinate; within 15 % for N = 200 (the chi-square spread is ~5 %)."""
    model, sigma, count = "opencv5", 0.7, 200
    params = typical_params(model)
    points, R, t = scene(rng, count=count)
    pixels = project(points @ R.T + t, model, params) + rng.normal(0, sigma, (count, 2))
    rms = pnp.solve_pnp(points, pixels, model=model, params=params).rms_px
    expected = sigma * np.sqrt(2 * (2 * count - 6) / (2 * count))
    assert rms == pytest.approx(expected, rel=0.15)


POINTS = np.random.default_rng(3).uniform(-0.4, 0.4, (10, 3))
PIXELS = np.random.default_rng(4).uniform(100, 500, (10, 2))
PIXELS_NAN = PIXELS.copy()
PIXELS_NAN[2, 0] = np.nan
COLLINEAR = np.outer(np.arange(10.0), [0.1, 0.2, 0.3])
PINHOLE = [800.0, 780.0, 320.0, 240.0]


@pytest.mark.parametrize("points, pixels, model, params, argument", [
    (POINTS[:3], PIXELS[:3], "pinhole", PINHOLE, "points_in_target"),
    (POINTS, PIXELS[:9], "pinhole", PINHOLE, "pixels"),
    (POINTS, PIXELS_NAN, "pinhole", PINHOLE, "pixels"),
    (POINTS[:, :2], PIXELS, "pinhole", PINHOLE, "points_in_target"),
    (COLLINEAR, PIXELS, "pinhole", PINHOLE, "points_in_target"),
    (POINTS, PIXELS, "pinhole", PINHOLE[:3], "params"),
    (POINTS, PIXELS, "pinhole", [np.nan, 780.0, 320.0, 240.0], "params"),
    (POINTS, PIXELS, "no_such_model", PINHOLE, "model"),
])
def test_bad_inputs(points, pixels, model, params, argument):
    with pytest.raises(InputError) as info:
        pnp.solve_pnp(points, pixels, model=model, params=params)
    assert info.value.source == argument
