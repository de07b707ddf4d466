"""`rigcal calibrate --estimate-target-shape` (single camera): the board's own deflection
estimated with the camera (calib.bundle.target_warp_basis, mrcal's calobject_warp), on a
synthetic warped board with known truth and on mrcal's real Figueroa corners."""
from __future__ import annotations

import json

import numpy as np
import pytest

from rigcal import calib
from rigcal.app import cli
from rigcal.calib.corners import board_points
from rigcal.calib.poses import matrix_from_rotvec
from rigcal.calib.single import SingleOptions, calibrate_single
from rigcal.calib.target_warp import target_warp_basis, warped_points
from rigcal.errors import InputError

MODEL = "opencv5"
TRUTH = np.array([600.0, 605.0, 330.0, 238.0, -0.25, 0.08, 0.001, -0.0005, 0.0])
IMAGE_SIZE = (640, 480)
WIDTH_N, HEIGHT_N, SPACING_M = 10, 8, 0.03
NOISE_PX = 0.2
#: The true deflection at the board's centre (m): mrcal reports warps of ~1 mm on real
#: boards (Figueroa: (-1.04, 0.53) mm); 2 mm makes a flat model visibly wrong here.
TRUE_WARP = np.array([2.0e-3, -1.5e-3])


def _views(rng, num_views: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """(flat board points (P, 3), pixels (V, P, 2)) of the WARPED board, seeded noise."""
    points = board_points(spacing=SPACING_M, width_n=WIDTH_N, height_n=HEIGHT_N)
    warped = warped_points(points, target_warp_basis(points), TRUE_WARP)
    centre = points.mean(axis=0)
    views = []
    for k in range(num_views):
        angle = 2 * np.pi * k / num_views
        R = matrix_from_rotvec([0.5 * np.cos(angle), 0.5 * np.sin(angle), 0.2 * k])
        t = np.array([0.03 * np.cos(3 * angle), 0.02 * np.sin(2 * angle), 0.45 + 0.01 * k])
        pixels = calib.project((warped - centre) @ R.T + t, MODEL, TRUTH)
        views.append(pixels + rng.normal(0.0, NOISE_PX, pixels.shape))
    return points, np.array(views)


@pytest.fixture(scope="module")
def scene():
    return _views(np.random.default_rng(7))


@pytest.fixture(scope="module")
def flat_and_shaped(scene):
    points, pixels = scene
    flat = calibrate_single(points, pixels, model=MODEL, image_size=IMAGE_SIZE)
    shaped = calibrate_single(points, pixels, model=MODEL, image_size=IMAGE_SIZE,
                              options=SingleOptions(estimate_target_shape=True))
    return flat, shaped


def test_flat_calibration_reports_no_warp(flat_and_shaped):
    flat, _ = flat_and_shaped
    assert flat.target_warp is None and flat.target_warp_std is None


def test_warp_is_recovered_within_its_uncertainty(flat_and_shaped):
    _, shaped = flat_and_shaped
    std = shaped.target_warp_std
    assert np.all(np.isfinite(std)) and np.all(std < 0.2e-3)  # well determined: < 0.2 mm
    # 4 sigma: a wrong sign or scale of the basis would miss by > 10 sigma
    assert np.all(np.abs(shaped.target_warp - TRUE_WARP) < 4 * std)


def test_shape_estimation_reaches_the_noise_floor(flat_and_shaped):
    flat, shaped = flat_and_shaped
    # per point RMS of 2-D Gaussian noise = NOISE_PX * sqrt(2); 5 %: 1280 points' sampling
    assert shaped.rms_px == pytest.approx(NOISE_PX * np.sqrt(2), rel=0.05)
    assert flat.rms_px > 1.2 * shaped.rms_px  # the flat board cannot explain 2 mm
    # the residuals are those of the warped board: their RMS is the reported one
    assert np.sqrt(np.nanmean(np.sum(shaped.residuals_px ** 2, -1))) == pytest.approx(
        shaped.rms_px, rel=1e-9)
    # and the intrinsics are closer to the truth than the flat board's
    flat_error = np.abs(flat.params[:4] - TRUTH[:4]).max()
    shaped_error = np.abs(shaped.params[:4] - TRUTH[:4]).max()
    assert shaped_error < flat_error


@pytest.mark.parametrize("options, source", [
    (dict(estimate_target_shape=True, error_space="object"), "options.estimate_target_shape"),
    (dict(estimate_target_shape="yes"), "options.estimate_target_shape"),
])
def test_bad_options(options, source):
    with pytest.raises(InputError) as info:
        SingleOptions(**options)
    assert info.value.source == source


def test_refuses_a_3d_target(rng):
    points = rng.uniform(-0.1, 0.1, (30, 3))
    pixels = calib.project(points + [0.0, 0.0, 0.5], "pinhole", TRUTH[:4])
    with pytest.raises(InputError) as info:
        calibrate_single(points, pixels, model="pinhole", image_size=IMAGE_SIZE,
                         options=SingleOptions(estimate_target_shape=True))
    assert info.value.source == "options.estimate_target_shape"


def _corners_vnl(path, pixels: np.ndarray) -> None:
    """mrcal's corners.vnl of pixels (V, P, 2) (NaN: missing)."""
    lines = ["# filename x y level"]
    for k, view in enumerate(pixels):
        lines += [f"v{k:03d}.jpg {x} {y} 0" if np.isfinite(x) else f"v{k:03d}.jpg - - -"
                  for x, y in view]
    path.write_text("\n".join(lines) + "\n")


def test_cli_reports_the_warp_and_mrcal_agrees(scene, tmp_path, capsys):
    import mrcal
    _, pixels = scene
    _corners_vnl(tmp_path / "corners.vnl", pixels)
    assert cli.main(["calibrate", "--corners", str(tmp_path / "corners.vnl"),
                     "--object-spacing", str(SPACING_M), "--object-width-n", str(WIDTH_N),
                     "--object-height-n", str(HEIGHT_N), "--imagersize", *map(str, IMAGE_SIZE),
                     "--model", MODEL, "--estimate-target-shape", "--out", str(tmp_path)]) == 0
    assert "target deflection: kx" in capsys.readouterr().out
    document = json.loads((tmp_path / "camera.json").read_text())
    warp = document["provenance"]["target_warp"]
    assert document["provenance"]["options"]["estimate_target_shape"] is True
    assert np.all(np.abs(np.array(warp["values"]) - TRUE_WARP) < 4 * np.array(warp["std"]))
    # The .cameramodel states the same problem to mrcal, warp included: mrcal's own
    # residuals at rigcal's solution have rigcal's RMS (a sign or axis mismatch between
    # the two warp definitions would leave ~mm of board error, several px).
    model = mrcal.cameramodel(str(tmp_path / "camera-0.cameramodel"))
    inputs = model.optimization_inputs()
    np.testing.assert_allclose(inputs["calobject_warp"], warp["values"], rtol=1e-12)
    x = mrcal.optimizer_callback(**inputs, no_jacobian=True)[1]
    measurements = x[:2 * pixels.shape[0] * pixels.shape[1]]
    rms_mrcal = np.sqrt(np.sum(measurements ** 2) / np.isfinite(pixels[..., 0]).sum())
    # the CLI's solve is calibrate_single's with these options (deterministic)
    calibration = calibrate_single(*scene, model=MODEL, image_size=IMAGE_SIZE,
                                   options=SingleOptions(estimate_target_shape=True))
    assert rms_mrcal == pytest.approx(calibration.rms_px, rel=1e-6)


def test_real_figueroa_board_warp_against_mrcal(figueroa, tmp_path, capsys):
    """mrcal's Figueroa corners (186 views of a 10x10 chessboard, opencv8) through
    `rigcal calibrate --corners --estimate-target-shape`: the single-camera warp against
    mrcal's own calobject_warp (-1.040, 0.525) mm from the same observations."""
    observations, mrcal_warp = figueroa.observations, figueroa.calobject_warp
    spacing = figueroa.spacing
    pixels = observations[..., :2].reshape(len(observations), -1, 2).copy()
    pixels[observations[..., 2].reshape(len(observations), -1) <= 0] = np.nan
    _corners_vnl(tmp_path / "corners.vnl", pixels)
    width, height = figueroa.imagersize
    assert cli.main(["calibrate", "--corners", str(tmp_path / "corners.vnl"),
                     "--object-spacing", str(spacing), "--object-width-n", "10",
                     "--model", "opencv8", "--imagersize", str(width), str(height),
                     "--outlier-threshold", "3", "--estimate-target-shape",
                     "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    print(out)
    warp = json.loads((tmp_path / "camera.json").read_text())["provenance"]["target_warp"]
    # the same definition as mrcal's: 0.03 mm is ~3 % of the warp, a few of rigcal's sigma
    np.testing.assert_allclose(warp["values"], mrcal_warp, atol=3e-5)
    rms = float(out.split("RMS ")[1].split(" px")[0])
    assert rms < 0.85  # flat board, same rejection: 1.13 px (the rig-level measurement)
