"""Calibrating wide-angle cameras without a pinhole start (calib.wide_start): synthetic
fisheye views of a chessboard (truth known, boards up to 85 degrees off the axis) must be
recovered by calibrate_single and calibrate_camera_planar for every wide-angle model,
with no focal length given."""
from __future__ import annotations

import numpy as np
import pytest

import model_fields
from rigcal import calib
from rigcal.calib.poses import matrix_from_rotvec
from rigcal.calib.single import calibrate_single
from rigcal.calib.view_calibration import calibrate_camera_planar

IMAGE_SIZE = (640, 480)
# ~185 degrees across the short side: the paraxial focal length of every truth below.
PARAXIAL_FOCAL_PX = 150.0
# Noise-free corners: the solve reaches round-off (the bundle stops at ~1e-10 px).
EXACT_RMS_PX = 1e-6
EXACT_PARAMS_REL = 1e-6
TRUTH_EXTRAS = {
    "kannala_brandt": [0.02, -0.004, 5e-4, -3e-5],
    "mei": [1.2, -0.05, 0.01, 2e-4, -3e-4],
    "double_sphere": [-0.15, 0.58],
    "eucm": [0.62, 1.05],
    "stereographic": [],
}


def truth_params(model: str) -> np.ndarray:
    """A fisheye of paraxial focal PARAXIAL_FOCAL_PX (Mei's and double sphere's fx is
    (1 + xi) times it) centred a little off the image centre."""
    extras = TRUTH_EXTRAS[model]
    scale = 1 + extras[0] if model in ("mei", "double_sphere") else 1.0
    return np.array([PARAXIAL_FOCAL_PX * scale, PARAXIAL_FOCAL_PX * scale * 1.01, 323.0, 237.5,
                     *extras])


def chessboard(cols: int = 9, rows: int = 6, spacing: float = 0.04) -> np.ndarray:
    gx, gy = np.meshgrid(np.arange(cols) * spacing, np.arange(rows) * spacing)
    points = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    return points - points.mean(axis=0)


def fisheye_views(model: str, params, rng, count: int = 14):
    """pixels (V, P, 2), NaN outside the image; boards 0.3-0.6 m away, centres from the
    axis out to 85 degrees, tilted up to ~35 degrees."""
    points = chessboard()
    views = []
    for j in range(count):
        theta = np.radians(85.0) * np.sqrt((j + 0.5) / count)
        direction = model_fields.directions(np.array(theta), np.array(rng.uniform(0, 2 * np.pi)))
        axis = np.cross([0.0, 0.0, 1.0], direction)
        face = matrix_from_rotvec(axis / max(np.linalg.norm(axis), 1e-12) * theta)
        R = face @ matrix_from_rotvec(rng.normal(0, 0.35, 3))
        pixels = calib.project(points @ R.T + rng.uniform(0.3, 0.6) * direction, model, params)
        outside = ~((pixels[:, 0] >= 0) & (pixels[:, 0] <= IMAGE_SIZE[0] - 1)
                    & (pixels[:, 1] >= 0) & (pixels[:, 1] <= IMAGE_SIZE[1] - 1))
        pixels[outside] = np.nan
        if np.isfinite(pixels[:, 0]).sum() >= 12:
            views.append(pixels)
    return points, np.array(views)


@pytest.mark.parametrize("model", list(TRUTH_EXTRAS))
def test_calibrate_single_recovers_a_fisheye_without_a_focal_length(model, rng):
    truth = truth_params(model)
    points, pixels = fisheye_views(model, truth, rng)
    assert len(pixels) >= 10
    result = calibrate_single(points, pixels, model=model, image_size=IMAGE_SIZE)
    assert result.rms_px < EXACT_RMS_PX
    assert np.allclose(result.params, truth, rtol=EXACT_PARAMS_REL, atol=1e-8)


@pytest.mark.parametrize("model", ["kannala_brandt", "double_sphere"])
def test_rig_per_camera_start_is_the_same_generic_start(model, rng):
    truth = truth_params(model)
    points, pixels = fisheye_views(model, truth, rng)
    estimate = calibrate_camera_planar(points, pixels, model=model, image_size=IMAGE_SIZE)
    assert np.nanmax(estimate.view_rms_px) < EXACT_RMS_PX
    assert np.allclose(estimate.params, truth, rtol=EXACT_PARAMS_REL, atol=1e-8)
