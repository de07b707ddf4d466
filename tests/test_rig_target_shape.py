"""Estimating the target's own shape (a deflected, non-flat board) in LM/SLM."""
from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from bench import rig as bench_rig
from rigcal.app.pipeline.calibration import calibration_document
from rigcal.calib.bundle import BundleProblem, bundle_adjust
from rigcal.calib.target_warp import target_warp_basis, warped_points
from rigcal.errors import InputError
from rigcal.rig.calibrate import RigOptions, calibrate_rig, rig_residuals

#: The true deflection at the board's centre (m): mrcal reports warps of a few mm on
#: real boards (its Figueroa data set: ~1-2 mm).
TRUE_WARP = np.array([2.0e-3, -1.5e-3])


@pytest.fixture(scope="module")
def warped_scene():
    return bench_rig.make_scene(cameras=2, positions=20, seed=4, target_warp=TRUE_WARP)


@pytest.fixture(scope="module")
def flat_and_shaped(warped_scene):
    data = warped_scene.calibration_data()
    flat = calibrate_rig(data, RigOptions(method="SLM", estimate_target_shape=False))
    shaped = calibrate_rig(data, RigOptions(method="SLM", estimate_target_shape=True))
    return flat, shaped


def _solution(result):
    cameras = result.rig.cameras
    return bench_rig.Solution(np.array([c.params for c in cameras]),
                              np.array([c.cam_from_rig.R for c in cameras]),
                              np.array([c.cam_from_rig.t for c in cameras]), result.rms_px,
                              bench_rig.Seconds(0, 0), bench_rig.Seconds(0, 0))


def test_basis_is_a_centre_deflection_along_the_normal():
    board = bench_rig.board_points()
    basis = target_warp_basis(board)
    assert basis.shape == (len(board), 3, 2)
    assert np.all(basis[:, :2] == 0)                  # along the board's normal (+z) only
    corners = [0, bench_rig.COLS - 1, len(board) - 1]
    assert np.allclose(basis[corners], 0)            # the edges stay put
    assert basis[:, 2].max(axis=0) == pytest.approx([1.0, 1.0], abs=0.02)  # ~1 at the centre
    moved = warped_points(board, basis, [1e-3, 0.0])
    assert np.max(moved[:, 2]) == pytest.approx(1e-3, rel=0.02)


def test_basis_refuses_a_non_planar_target():
    points = np.random.default_rng(0).normal(size=(20, 3))
    with pytest.raises(InputError, match="planar"):
        target_warp_basis(points)


def test_warp_is_recovered_within_its_uncertainty(flat_and_shaped):
    _, shaped = flat_and_shaped
    assert shaped.bundle.converged
    std = shaped.target_warp_std
    assert np.all(np.isfinite(std)) and np.all(std < 0.2e-3)  # well determined: < 0.2 mm
    # 4 sigma: a wrong sign or scale in the basis or its Jacobian would miss by > 10 sigma.
    assert np.all(np.abs(shaped.target_warp - TRUE_WARP) < 4 * std)


def test_shape_estimation_beats_the_flat_board(warped_scene, flat_and_shaped):
    flat, shaped = flat_and_shaped
    # The flat model cannot explain a 2 mm deflection: its RMS is above the noise
    # floor (0.3 px per coordinate -> ~0.42 px per point) and the shaped one's is not.
    assert shaped.rms_px < flat.rms_px
    assert shaped.rms_px == pytest.approx(bench_rig.NOISE_PX * np.sqrt(2), rel=0.05)
    # Against the truth: the flat model's intrinsics absorb the deflection (worst
    # projection difference ~11 px here, measured) and the shaped one's do not (~1.5 px).
    flat_accuracy = bench_rig.accuracy(warped_scene, _solution(flat))
    shaped_accuracy = bench_rig.accuracy(warped_scene, _solution(shaped))
    assert shaped_accuracy.intrinsics_px < 0.3 * flat_accuracy.intrinsics_px
    assert shaped_accuracy.rotation_mrad < flat_accuracy.rotation_mrad
    # Held-out reconstruction against the true (warped) board (Personnaz eq. 19): better,
    # if only by ~1 % (3.33 vs 3.37 mm): at 1 m with a 0.12 m baseline, triangulation
    # noise dominates δ, not the rig's bias.
    assert shaped_accuracy.held_out_mm < flat_accuracy.held_out_mm


def test_residuals_and_outliers_use_the_estimated_shape(warped_scene, flat_and_shaped):
    _, shaped = flat_and_shaped
    # The solver's residuals (bundle.cc) against an independent projection in Python of
    # the warped points: equal only if the solver uses the estimated shape (the flat
    # board's would differ by up to ~2 px at the centre).
    data = warped_scene.calibration_data()
    warped = dataclasses.replace(data, target_points=warped_points(
        data.target_points, target_warp_basis(data.target_points), shaped.target_warp))
    expected = rig_residuals(warped, shaped.rig, shaped.rig_from_target)
    np.testing.assert_allclose(shaped.residuals, expected, atol=1e-6)  # px
    # Outlier rejection judges the same residuals: at 5 sigma (2.1 px per point) almost
    # nothing of pure 0.3 px Gaussian noise is rejected (the flat model's 2 mm error
    # would push hundreds of edge points over it).
    robust = calibrate_rig(data, RigOptions(method="SLM", estimate_target_shape=True,
                                            outlier_threshold_px=5 * bench_rig.NOISE_PX))
    assert robust.bundle.outliers.sum() < 1e-3 * robust.num_observations


def test_a_flat_board_gives_a_zero_warp():
    scene = bench_rig.make_scene(cameras=2, positions=12, seed=5)
    shaped = calibrate_rig(scene.calibration_data(),
                           RigOptions(method="SLM", estimate_target_shape=True))
    assert np.all(np.abs(shaped.target_warp) < 4 * shaped.target_warp_std)


def test_document_reports_the_warp(flat_and_shaped):
    flat, shaped = flat_and_shaped
    assert calibration_document(flat)["target_warp"] is None
    warp = json.loads(json.dumps(calibration_document(shaped)))["target_warp"]
    assert warp["names"] == ["kx", "ky"]
    assert warp["values"] == pytest.approx(shaped.target_warp.tolist(), rel=1e-12)
    assert warp["std"] == pytest.approx(shaped.target_warp_std.tolist(), rel=1e-12)
    # the camera covariance excludes the warp's rows (its own field has them)
    assert len(calibration_document(shaped)["covariance"]["parameters"]) == 9 + 9 + 6


BAD_OPTIONS = [
    ("INITIAL", dict(method="INITIAL", estimate_target_shape=True), "estimate_target_shape"),
]


@pytest.mark.parametrize("case, options, source", BAD_OPTIONS, ids=[c[0] for c in BAD_OPTIONS])
def test_shape_needs_lm_or_slm(warped_scene, case, options, source):
    with pytest.raises(InputError) as info:
        calibrate_rig(warped_scene.calibration_data(), RigOptions(**options))
    assert info.value.source == source


def test_bundle_validates_the_warp_inputs():
    scene = bench_rig.make_scene(cameras=2, positions=5, seed=6)
    data = scene.calibration_data()
    start = calibrate_rig(data, RigOptions(method="INITIAL"))
    base = dict(models=list(data.models), intrinsics=[c.params for c in start.rig.cameras],
                cam_from_rig=(np.array([c.cam_from_rig.R for c in start.rig.cameras]),
                              np.array([c.cam_from_rig.t for c in start.rig.cameras])),
                rig_from_target=tuple(start.rig_from_target), target_points=data.target_points,
                observations=data.as_bundle_observations())
    cases = [(dict(target_warp_basis=np.zeros((3, 3, 2))), "target_warp_basis"),
             (dict(target_warp=np.zeros(2)), "target_warp"),
             (dict(target_warp_basis=target_warp_basis(data.target_points),
                   target_warp=np.zeros(3)), "target_warp")]
    for extra, source in cases:
        with pytest.raises(InputError) as info:
            bundle_adjust(BundleProblem(**base, **extra))
        assert info.value.source == source


def test_cli_estimates_the_target_shape(tmp_path, warped_scene):
    """rigcal rig --estimate-target-shape on the warped scene written as mrcal corners.vnl
    (every position seen by both cameras is a pair of images; "-" = missing corner)."""
    pixels = warped_scene.pixels[:, warped_scene.calibration]
    lines = ["# filename x y level"]
    for c in range(pixels.shape[0]):
        for j in range(pixels.shape[1]):
            lines += [f"cam{c}-{j:03d}.png " + ("- - -" if np.isnan(x) else f"{x} {y} 0")
                      for x, y in pixels[c, j]]
    (tmp_path / "corners.vnl").write_text("\n".join(lines) + "\n")
    done = subprocess.run(
        [sys.executable, "-m", "rigcal", "rig", "--corners", str(tmp_path / "corners.vnl"),
         "--glob", "cam0-*", "--glob", "cam1-*", "--object-spacing", str(bench_rig.SPACING_M),
         "--object-width-n", str(bench_rig.COLS), "--object-height-n", str(bench_rig.ROWS),
         "--imagersize", *map(str, bench_rig.IMAGE_SIZE), "--estimate-target-shape",
         "-o", str(tmp_path / "out")], capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    assert "target deflection: kx" in done.stdout
    warp = json.loads((tmp_path / "out" / "calibration-SLM.json").read_text())["target_warp"]
    assert np.all(np.abs(np.array(warp["values"]) - TRUE_WARP) < 4 * np.array(warp["std"]))


def test_real_figueroa_board_warp_against_mrcal(figueroa):
    """mrcal's Figueroa corners (186 views of a 10x10 chessboard, opencv8; see
    test_camcal_cli): rigcal's estimated deflection against mrcal's own calobject_warp
    (-1.040, 0.525) mm from the same observations.  Measured: (-1.043, 0.531) mm, and the
    inlier RMS falls from 1.13 px (flat board) to 0.78 px per point, 3 px rejection."""
    from rigcal.rig.observations import from_arrays

    observations, warp, spacing = figueroa.observations, figueroa.calobject_warp, figueroa.spacing
    n = observations.shape[1]
    i, j = np.mgrid[0:n, 0:n].astype(float)
    board = np.stack([j.ravel(), i.ravel(), np.zeros(n * n)], -1) * spacing  # mrcal's board
    pixels = observations[..., :2].reshape(1, len(observations), -1, 2).copy()
    pixels[observations[..., 2].reshape(1, len(observations), -1) <= 0] = np.nan
    data = from_arrays(board, pixels, models=["opencv8"],
                       image_sizes=[figueroa.imagersize])
    result = calibrate_rig(data, RigOptions(method="SLM", estimate_target_shape=True,
                                            outlier_threshold_px=3.0))
    # The same definition as mrcal's (deflection at the centre along the board's
    # normal, edges fixed): 0.03 mm is ~3 % of the warp, a few of rigcal's sigma.
    np.testing.assert_allclose(result.target_warp, warp, atol=3e-5)
    assert result.bundle.rms_px < 0.85  # flat: 1.13 px
    reference = figueroa.intrinsics
    np.testing.assert_allclose(result.rig.cameras[0].params[:2], reference[:2], rtol=1e-3)


@pytest.mark.parametrize("warp", [(1e-3,), (np.nan, 0.0), "flat"])
def test_scene_refuses_a_bad_warp(warp):
    with pytest.raises(InputError) as info:
        bench_rig.make_scene(cameras=2, positions=4, seed=1, target_warp=warp)
    assert info.value.source == "target_warp"
