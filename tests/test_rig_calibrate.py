"""Rig calibration (Personnaz & Sturm §3): ONE / INITIAL / LM / SLM on synthetic truth."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from rigcal.calib import poses
from rigcal.errors import InputError
from rigcal.rig import synthetic
from rigcal.rig.calibrate import RigOptions, calibrate_rig, initial, refine
from rigcal.rig.observations import from_arrays


def observations(scene, *, sigma_px, seed=5, models=None):
    pixels = synthetic.noisy_pixels(scene, sigma_px=sigma_px, seed=seed)
    pixels = np.where(scene.visible[..., None], pixels, np.nan)
    return from_arrays(scene.spec.points(), pixels,
                       models=models or [c.model for c in scene.cameras],
                       image_sizes=[c.image_size for c in scene.cameras])


def extrinsic_errors(result, scene):
    """(translation error m, rotation error rad) of the worst camera."""
    t_err, r_err = [], []
    for camera, truth in zip(result.rig.cameras, scene.cameras):
        t_err.append(np.linalg.norm(camera.cam_from_rig.t - truth.t_cam_from_rig))
        r_err.append(poses.rotation_angle(camera.cam_from_rig.R.T @ truth.R_cam_from_rig))
    return max(t_err), max(r_err)


@pytest.fixture(scope="module")
def personnaz_scene():
    return synthetic.preset_scene("personnaz", seed=0, num_positions=7)


def test_initial_on_exact_data_recovers_the_truth(personnaz_scene):
    # Exact pixels: every per-view calibration is exact, so are the means, the
    # Pennec mean and the triangulated motion.  1e-6 relative leaves room for the
    # solver's stopping tolerances (function tolerance 1e-10).
    result = calibrate_rig(observations(personnaz_scene, sigma_px=0.0),
                           RigOptions(method="INITIAL"))
    for camera, truth in zip(result.rig.cameras, personnaz_scene.cameras):
        scale = np.maximum(np.abs(truth.params), [1, 1, 1, 1, 1, 1e-6, 1e-9, 1, 1])
        assert np.max(np.abs(camera.params - truth.params) / scale) < 1e-6
    t_err, r_err = extrinsic_errors(result, personnaz_scene)
    assert t_err < 1e-6 and r_err < 1e-7
    assert result.rms_px < 1e-5


def test_methods_order_like_personnaz_tables(personnaz_scene):
    # Same data for all: chi (eq. 5) can only go down from INITIAL to LM (more
    # freedom, same start) to SLM (motion free too); extrinsic error should follow.
    data = observations(personnaz_scene, sigma_px=0.1)
    start = initial(data)
    lm = refine(data, start, vary_motion=False)
    slm = refine(data, start, vary_motion=True)
    assert slm.rms_px <= lm.rms_px <= start.rms_px
    # At the optimum the per-point RMS is ~ sigma * sqrt(2 (1 - F/2K)): ~0.14 px.
    assert slm.rms_px == pytest.approx(0.1 * np.sqrt(2), rel=0.1)
    assert extrinsic_errors(slm, personnaz_scene)[0] < extrinsic_errors(start, personnaz_scene)[0]
    assert slm.bundle.converged and slm.bundle.linear_solver.endswith("SCHUR")


def test_slm_errors_are_consistent_with_its_covariance(personnaz_scene):
    # Normalized errors (estimate - truth) / std over every intrinsic of both cameras
    # and the extrinsics: their mean square should be ~1 (chi-square / dof).  One seed
    # has ~24 terms, so allow [0.2, 4] (the 99.9% band of chi2(24)/24 is [0.36, 2.2]).
    data = observations(personnaz_scene, sigma_px=0.1, seed=11)
    result = calibrate_rig(data, RigOptions(method="SLM"))
    normalized = []
    for camera, truth, std in zip(result.rig.cameras, personnaz_scene.cameras,
                                  result.intrinsics_std):
        normalized += list((camera.params - truth.params) / std)
    normalized = np.asarray(normalized)
    assert np.all(np.isfinite(normalized))
    assert 0.2 < np.mean(normalized ** 2) < 4.0


def test_one_calibrates_from_a_single_position(personnaz_scene):
    data = observations(personnaz_scene, sigma_px=0.1)
    one = calibrate_rig(data, RigOptions(method="ONE", one_position=2))
    assert one.method == "ONE" and one.rig_from_target.R.shape == (1, 3, 3)
    assert one.num_observations == int(data.seen[:, 2].sum())
    slm = calibrate_rig(data, RigOptions(method="SLM"))
    assert extrinsic_errors(slm, personnaz_scene)[0] < extrinsic_errors(one, personnaz_scene)[0]


@pytest.fixture(scope="module")
def four_camera_scene():
    # The rig8 recipe with 4 cameras' worth of views: cameras 0-3 of rig8 (they
    # overlap pairwise, not all with camera 0: the co-visibility tree is needed).
    scene = synthetic.preset_scene("rig8", seed=3, num_positions=30)
    keep = [0, 2, 4, 6]
    return synthetic.Scene(scene.spec, tuple(scene.cameras[k] for k in keep),
                           scene.R_rig_from_target, scene.t_rig_from_target,
                           scene.pixels[keep], scene.visible[keep], None, None, scene.truth_seed)


def test_planar_target_four_cameras_partial_visibility(four_camera_scene):
    scene = four_camera_scene
    # opencv5 is exact here (the preset's k4..k6, s1..s4 are 0) and far better
    # conditioned than opencv8's rational terms.
    data = observations(scene, sigma_px=0.3, models=["opencv5"] * 4)
    assert data.planar and not np.all(data.usable_views)
    result = calibrate_rig(data, RigOptions(method="SLM"))
    assert result.bundle.converged
    assert result.rms_px == pytest.approx(0.3 * np.sqrt(2), rel=0.1)
    t_err, r_err = extrinsic_errors(result, scene)
    # 0.3 px over ~30 positions: mm-level extrinsics (5 sigma of the reported std).
    assert t_err < 5 * np.nanmax(result.cam_from_rig_std[:, 3:]) + 1e-4
    for camera, truth in zip(result.rig.cameras, scene.cameras):
        assert abs(camera.params[0] - truth.params[0]) < 2.0  # fx, px


def test_one_is_refused_for_a_planar_target(four_camera_scene):
    data = observations(four_camera_scene, sigma_px=0.3, models=["opencv5"] * 4)
    with pytest.raises(InputError, match="planar") as info:
        calibrate_rig(data, RigOptions(method="ONE"))
    assert info.value.source == "method"


def test_a_camera_sharing_no_position_is_refused(personnaz_scene):
    data = observations(personnaz_scene, sigma_px=0.1)
    pixels = data.pixels.copy()
    pixels[1, :4] = np.nan     # camera 1 sees positions 4-6 only
    pixels[0, 4:] = np.nan     # camera 0 sees positions 0-3 only
    lonely = from_arrays(data.target_points, pixels, models=data.models,
                         image_sizes=data.image_sizes)
    with pytest.raises(InputError, match="share no target position"):
        calibrate_rig(lonely, RigOptions(method="INITIAL"))


@pytest.mark.parametrize("options, argument", [
    (RigOptions(method="BEST"), "method"),
    (RigOptions(method="ONE", one_position=99), "one_position"),
    (RigOptions(method="INITIAL", reference_camera=5), "reference_camera"),
])
def test_bad_options(personnaz_scene, options, argument):
    with pytest.raises(InputError) as info:
        calibrate_rig(observations(personnaz_scene, sigma_px=0.1), options)
    assert info.value.source == argument


def test_rig_command_writes_rig_calibration_and_mrcal_models(tmp_path):
    session = tmp_path / "s"
    subprocess.run([sys.executable, "-m", "rigcal", "render", "--preset", "personnaz",
                    "--positions", "5", "--no-images", "-o", str(session)], check=True,
                   capture_output=True)
    result = subprocess.run([sys.executable, "-m", "rigcal", "rig", str(session), "--method",
                             "SLM", "-o", str(tmp_path / "out")], capture_output=True, text=True,
                            check=False)
    assert result.returncode == 0, result.stderr
    assert "SLM: RMS" in result.stdout
    for name in ("rig.json", "calibration-SLM.json", "camera-0.cameramodel",
                 "camera-1.cameramodel"):
        assert (tmp_path / "out" / name).exists(), name
    bad = subprocess.run([sys.executable, "-m", "rigcal", "rig", "-o", str(tmp_path / "x")],
                         capture_output=True, text=True, check=False)
    assert bad.returncode == 2 and "SESSION" in bad.stderr and "Traceback" not in bad.stderr


def test_slm_removes_the_disk_centre_bias(personnaz_scene):
    # Observations are the centres of the imaged ellipses (what a disk detector measures),
    # biased by up to ~0.15 px from the images of the disk centres, plus 0.01 px noise.
    scene = personnaz_scene
    rng = np.random.default_rng(3)
    measured = scene.ellipse_centres + 0.01 * rng.standard_normal(scene.ellipse_centres.shape)
    measured = np.where(scene.visible[..., None], measured, np.nan)
    data = from_arrays(scene.spec.points(), measured, models=[c.model for c in scene.cameras],
                       image_sizes=[c.image_size for c in scene.cameras],
                       circles=scene.spec.circles())
    biased = calibrate_rig(data, RigOptions(method="SLM", disk_bias_rounds=0,
                                            compute_covariance=False))
    corrected = calibrate_rig(data, RigOptions(method="SLM", disk_bias_rounds=2,
                                               compute_covariance=False))
    # Uncorrected, the bias (not the noise) dominates the residual; corrected, the RMS is
    # the noise's (0.01 px per coordinate -> 0.014 px per point) and the baseline error
    # falls several-fold (measured 3.3 mm -> 0.4 mm).
    assert biased.rms_px > 1.5 * corrected.rms_px
    assert corrected.rms_px == pytest.approx(0.01 * np.sqrt(2), rel=0.15)
    assert extrinsic_errors(corrected, scene)[0] < 0.3 * extrinsic_errors(biased, scene)[0]


def test_a_position_whose_shared_points_are_collinear_falls_back_to_pnp():
    """Two cameras' partial views may share one row of the board: triangulated points on
    a line do not fix the rotation about it, so INITIAL registers that position by PnP
    instead of failing (seen on the trinocular rig's corners.vnl)."""
    from rigcal.rig.calibrate import _registered_pose
    row = np.column_stack([np.arange(6) * 0.04, np.zeros(6), np.zeros(6)])
    assert _registered_pose(row + [0.1, 0.2, 1.0], row) is None


def test_one_wild_per_view_pose_does_not_carry_the_relative_pose():
    """A partial view of a few corners can have an absurd pose (t ~ 1e13 on a ChArUco
    session): INITIAL's means are taken over the positions that agree."""
    from rigcal.calib.poses import matrix_from_rotvec
    from rigcal.rig.calibrate import _agreeing
    rng = np.random.default_rng(5)
    Q = np.array([matrix_from_rotvec(np.array([0, 0.1, 0]) + rng.normal(0, 1e-3, 3))
                  for _ in range(8)])
    s = np.array([-0.1, 0, 0]) + rng.normal(0, 1e-3, (8, 3))
    s[3] = [1e13, -4e12, 2e13]
    Q[5] = matrix_from_rotvec(np.array([2.0, 0.0, 0.0]))
    keep = _agreeing(Q, s)
    assert keep.tolist() == [True, True, True, False, True, False, True, True]
    assert _agreeing(Q[:2], s[:2]).all()     # no majority to agree with: every pose
