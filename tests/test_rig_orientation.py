"""A symmetric board's labelling made consistent in the rig (rig.orientation), and
implausible calibrations refused (rig.plausibility), on synthetic rigs with known truth."""
from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

from rigcal.app.cli import main
from rigcal.calib import poses
from rigcal.rig import synthetic
from rigcal.rig.calibrate import RigOptions, calibrate_rig
from rigcal.rig.observations import from_arrays
from rigcal.rig.orientation import board_symmetry, orient_to_rig, with_turns
from rigcal.rig.plausibility import DETECTOR_NOISE_PX, ImplausibleCalibration, rms_bound_px
from rigcal.targets import detections as det
from rigcal.targets.specs.chessboard import ChessboardSpec
from rigcal.targets.specs.loader import resolve_spec

SIGMA_PX = 0.2
#: SLM on SIGMA_PX noise, 3 cameras, 14 positions: extrinsics within these of the truth.
T_TOL_M, R_TOL_RAD = 5e-3, 2e-3


def scene(spec, *, seed=0, positions=14):
    """3 opencv5 cameras 0.25 m apart aimed at a board about 1.5 m ahead, turned any way."""
    rng = np.random.default_rng([seed, 1])
    params = [[1100 + 20 * c, 1100 + 20 * c, 640, 512, -0.2, 0.05, 1e-4, -2e-4, 0.0]
              for c in range(3)]
    cameras, aim, distance = synthetic.cameras_in_rig(
        ["cam0", "cam1", "cam2"], ["opencv5"] * 3, params, [(1280, 1024)] * 3,
        [np.array([0.25 * c, rng.uniform(-0.02, 0.02), 0.0]) for c in range(3)],
        np.array([0.25, 0.0, 1.5]))
    placement = synthetic.PlacementOptions(distance=(distance - 0.3, distance + 0.3),
                                           lateral=0.2, tilt_deg=(10, 45),
                                           roll_deg=(-180, 180), aim=tuple(aim))
    return synthetic.make_scene(spec, cameras, num_positions=positions, placement=placement,
                                seed=seed + 7, min_visible_cameras=2)


def observations(truth, *, sigma_px=SIGMA_PX, turned=(), known=False, drop=()):
    """Noisy observations of `truth` as a detector that cannot orient the board labels them:
    the views `turned` {(c, j): k} labelled turned by k; views in `drop` unseen."""
    pixels = synthetic.noisy_pixels(truth, sigma_px=sigma_px, seed=3)
    pixels = np.where(truth.visible[..., None], pixels, np.nan)
    for c, j in drop:
        pixels[c, j] = np.nan
    symmetry = board_symmetry(truth.spec.points())
    for (c, j), k in dict(turned).items():
        # the detector calls the point a turn carries point i onto "i"
        pixels[c, j] = pixels[c, j, symmetry.permutation(k)]
    data = from_arrays(truth.spec.points(), pixels, models=[c.model for c in truth.cameras],
                       image_sizes=[c.image_size for c in truth.cameras])
    return dataclasses.replace(data, orientation_known=np.full(pixels.shape[:2], known))


def extrinsic_errors(result, truth):
    t_err = max(np.linalg.norm(c.cam_from_rig.t - k.t_cam_from_rig)
                for c, k in zip(result.rig.cameras, truth.cameras))
    r_err = max(poses.rotation_angle(c.cam_from_rig.R.T @ k.R_cam_from_rig)
                for c, k in zip(result.rig.cameras, truth.cameras))
    return t_err, r_err


def relabelled_views(result, data):
    """{(camera name, position name)} named by the 'relabelled' warning."""
    changed = np.nonzero(result.view_turns != data.view_turns)
    return {(data.camera_names[c], data.position_names[j]) for c, j in zip(*changed)}


@pytest.fixture(scope="module")
def chessboard_13x9():
    return scene(ChessboardSpec(cols=13, rows=9, squareSize=0.04, margin=0.02))


@pytest.fixture(scope="module")
def chessboard_7x7():
    return scene(ChessboardSpec(cols=7, rows=7, squareSize=0.06, margin=0.02), seed=1)


def test_board_symmetry_from_the_points():
    assert board_symmetry(ChessboardSpec(cols=13, rows=9).points()).order == 2
    assert board_symmetry(ChessboardSpec(cols=9, rows=6).points()).order == 2   # as points
    square = board_symmetry(ChessboardSpec(cols=7, rows=7).points())
    assert square.order == 4
    assert np.array_equal(square.permutation(2), square.step[square.step])
    assert np.array_equal(square.permutation(4), np.arange(49))
    assert board_symmetry(resolve_spec("camcal_planes_7x6").points()).order == 1   # 3-D
    assert board_symmetry(np.random.default_rng(0).random((20, 3)) * [1, 1, 0]).order == 1
    # a turn's pose carries the points onto their permuted selves
    points = ChessboardSpec(cols=7, rows=7).points()
    moved = poses.transform(*square.pose(1), points)
    assert np.allclose(moved, points[square.permutation(1)], atol=1e-12)


def test_with_turns_is_relative_to_the_input_labels(chessboard_7x7):
    data = observations(chessboard_7x7)
    turns = np.random.default_rng(0).integers(0, 4, data.view_turns.shape)
    once = with_turns(data, turns)
    assert with_turns(once, turns) is once                       # idempotent
    back = with_turns(once, np.zeros_like(turns))
    assert np.array_equal(np.isnan(back.pixels), np.isnan(data.pixels))
    assert np.allclose(np.nan_to_num(back.pixels), np.nan_to_num(data.pixels))


def test_flipped_views_of_a_180_degree_board_are_relabelled(chessboard_13x9):
    # One camera's labels turned at 9 of 14 positions (the others seen as they lie): as the
    # 3-camera rig of issue 20 (INITIAL 417 px, exit 0).  Each position's minority is relabelled.
    seen = chessboard_13x9.visible.sum(axis=2) >= 4
    turned = {(int(j % 3), j): 1 for j in range(9) if seen[:, j].all()}
    assert len(turned) >= 5
    data = observations(chessboard_13x9, turned=turned)
    for method in ("INITIAL", "SLM"):
        result = calibrate_rig(data, RigOptions(method=method))
        t_err, r_err = extrinsic_errors(result, chessboard_13x9)
        assert t_err < T_TOL_M * (4 if method == "INITIAL" else 1), method
        assert r_err < R_TOL_RAD * (4 if method == "INITIAL" else 1), method
        assert relabelled_views(result, data) == {(data.camera_names[c], data.position_names[j])
                                                  for c, j in turned}
        assert any(w.startswith(f"relabelled {len(turned)} view(s)") for w in result.warnings)
    assert result.rms_px < 2 * SIGMA_PX


def test_square_board_views_turned_by_90_degrees(chessboard_7x7):
    seen = chessboard_7x7.visible.sum(axis=2) >= 4
    rng = np.random.default_rng(5)
    turned = {(int(c), j): int(rng.integers(1, 4)) for j in range(14) for c in [j % 3]
              if seen[:, j].all()}
    data = observations(chessboard_7x7, turned=turned)
    result = calibrate_rig(data, RigOptions(method="SLM"))
    # the same solve as of the views labelled right (a small board: 4 mrad from the truth)
    right = calibrate_rig(observations(chessboard_7x7, known=True), RigOptions(method="SLM"))
    for camera, expected in zip(result.rig.cameras, right.rig.cameras):
        assert np.allclose(camera.params, expected.params, rtol=1e-6)
        assert np.allclose(camera.cam_from_rig.t, expected.cam_from_rig.t, atol=1e-7)
    assert result.rms_px == pytest.approx(right.rms_px, rel=1e-6)
    # each position's turns now agree: the relabelling undid every turn, up to one per position
    net = (result.view_turns - np.array([[turned.get((c, j), 0) for j in range(14)]
                                         for c in range(3)])) % 4
    for j in range(14):
        assert len(set(net[seen[:, j], j])) == 1


def test_views_of_one_camera_only_and_oriented_views_keep_their_labels(chessboard_13x9):
    # Positions 0-3 are seen by camera 0 alone, two of them turned: any labelling is the same
    # rig there.  Camera 0's views are oriented (the detector decided): never relabelled, the
    # turned views of cameras 1 and 2 are relabelled to agree with it.
    seen = chessboard_13x9.visible.sum(axis=2) >= 4
    drop = [(c, j) for j in range(4) for c in (1, 2)]
    turned = {(0, 0): 1, (0, 2): 1}
    turned.update({(c, j): 1 for j in range(4, 12) for c in [1 + j % 2] if seen[:, j].all()})
    data = observations(chessboard_13x9, turned=turned, drop=drop)
    known = np.zeros(data.view_turns.shape, bool)
    known[0] = True
    data = dataclasses.replace(data, orientation_known=known)
    result = calibrate_rig(data, RigOptions(method="SLM"))
    assert not result.view_turns[0].any()
    assert relabelled_views(result, data) == {(data.camera_names[c], data.position_names[j])
                                              for c, j in turned if c != 0}
    t_err, r_err = extrinsic_errors(result, chessboard_13x9)
    assert t_err < T_TOL_M and r_err < R_TOL_RAD


def test_held_out_views_are_relabelled_to_agree_with_a_calibrated_rig(chessboard_13x9):
    # The evaluation's held-out positions were never seen by INITIAL: the calibrated rig
    # decides their labelling (orient_to_rig), here one camera turned at each of them.
    rig = calibrate_rig(observations(chessboard_13x9).subset(range(10))).rig
    turned = {(j % 3, j): 1 for j in range(10, 14)}
    held_out = observations(chessboard_13x9, turned=turned).subset(range(10, 14))
    oriented = orient_to_rig(held_out, rig)
    assert {(c, j + 10) for c, j in zip(*np.nonzero(oriented.data.view_turns))} == set(turned)
    assert oriented.warnings[0].startswith("relabelled 4 view(s)")


def test_without_relabelling_the_flipped_rig_is_an_error_naming_the_views(chessboard_13x9):
    # The same flips, the views claimed oriented (today's behaviour for such a detector):
    # never exit 0.  The message names the worst views and the likely cause.
    seen = chessboard_13x9.visible.sum(axis=2) >= 4
    turned = {(int(j % 3), j): 1 for j in range(9) if seen[:, j].all()}
    data = observations(chessboard_13x9, turned=turned, known=True)
    fast = dict(reject_outliers=False, estimate_target_shape=False)   # the same refusal
    for options in (RigOptions(method="INITIAL"), RigOptions(method="SLM", **fast)):
        with pytest.raises(ImplausibleCalibration) as error:
            calibrate_rig(data, options)
        message = str(error.value)
        assert "camera 'cam" in message and "mislabelled board" in message
    kept = calibrate_rig(data, RigOptions(method="SLM", accept_implausible=True, **fast))
    assert any("implausible" in w for w in kept.warnings)


def test_wrongly_paired_views_are_an_error(chessboard_13x9):
    data = observations(chessboard_13x9, known=True)
    pixels = np.array(data.pixels)
    pixels[1] = np.roll(pixels[1], 1, axis=0)        # camera 1 paired with the next position
    for options in (RigOptions(method="INITIAL"),
                    # (no outlier rounds nor target shape: the same refusal, 10x sooner)
                    RigOptions(method="SLM", reject_outliers=False,
                               estimate_target_shape=False)):
        with pytest.raises(ImplausibleCalibration, match="paired"):
            calibrate_rig(dataclasses.replace(data, pixels=pixels), options)


def test_detector_noise_at_the_stated_bound_is_plausible(chessboard_13x9):
    # Noise of half DETECTOR_NOISE_PX (1 px per coordinate: far noisier than a detector)
    # is no reason to refuse: the bound is not tight against honest data.
    data = observations(chessboard_13x9, sigma_px=DETECTOR_NOISE_PX / 2)
    result = calibrate_rig(data, RigOptions(method="SLM"))
    assert result.rms_px < rms_bound_px(result.num_observations)


def test_rms_bound_comes_from_the_noise():
    # many points: the per-point RMS of noise sigma per coordinate is sigma * sqrt(2)
    assert abs(rms_bound_px(10 ** 6) / (DETECTOR_NOISE_PX * np.sqrt(2)) - 1) < 0.01
    assert rms_bound_px(4) > rms_bound_px(100) > rms_bound_px(10 ** 4)
    assert rms_bound_px(100, slack=4.0) == pytest.approx(4 * rms_bound_px(100))


def test_detection_files_carry_the_orientation(tmp_path):
    def document(known):
        points = det.PointSet(np.array([0, 5]), np.array([[1.0, 2.0], [30.0, 40.0]]),
                              orientation_known=known)
        return det.detections_json(det.Detections(
            "a.png", "0" * 64, (64, 48), det.TargetInfo("c", "chessboard", "0" * 64),
            det.DetectorInfo("d", "1", {}), points))
    for known in (True, False):
        assert det.parse_detections(document(known)).points.orientation_known is known
    older = document(True)
    del older["orientation_known"]          # written before the field: labellings are tried
    assert det.parse_detections(older).points.orientation_known is False
    bad = document(True)
    bad["orientation_known"] = 1
    with pytest.raises(det.InputError, match="orientation_known"):
        det.parse_detections(bad)


def write_corners_vnl(path, truth, turned, width_n, height_n):
    """truth's exact pixels as a corners.vnl of cam{c}-{j:03d}.png, views in `turned`
    labelled turned 180 degrees; mrcal's board frame is the chessboard spec's."""
    symmetry = board_symmetry(truth.spec.points())
    lines = ["# filename x y level"]
    noise = np.random.default_rng(2).normal(scale=SIGMA_PX, size=truth.pixels.shape)
    for c in range(len(truth.cameras)):
        for j in range(truth.pixels.shape[1]):
            name = f"cam{c}-{j:03d}.png"
            pixels = truth.pixels[c, j] + noise[c, j]
            visible = truth.visible[c, j]
            if visible.sum() < 4:
                lines.append(f"{name} - -")
                continue
            if (c, j) in turned:
                pixels, visible = pixels[symmetry.permutation(1)], visible[symmetry.permutation(1)]
            lines += [f"{name} {x!r} {y!r} 0" if v else f"{name} - - -"
                      for (x, y), v in zip(pixels, visible)]
    path.write_text("\n".join(lines) + "\n")


def test_rig_corners_relabels_and_refuses_through_the_command(tmp_path, capsys,
                                                              chessboard_13x9):
    seen = chessboard_13x9.visible.sum(axis=2) >= 4
    turned = {(int(j % 3), j) for j in range(9) if seen[:, j].all()}
    vnl = tmp_path / "corners.vnl"
    write_corners_vnl(vnl, chessboard_13x9, turned, 13, 9)
    argv = ["rig", "--corners", str(vnl), "--glob", "cam0-*", "--glob", "cam1-*",
            "--glob", "cam2-*", "--object-spacing", "0.04", "--object-width-n", "13",
            "--object-height-n", "9", "--imagersize", "1280", "1024", "--models", "opencv5"]
    assert main(argv + ["-o", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    assert f"relabelled {len(turned)} view(s)" in out
    # camera 1's frame numbers shifted by one, as a wrong pairing does: exit 2, nothing
    # written; --accept-implausible writes it with the reason as a warning
    shifted = tmp_path / "shifted.vnl"
    shifted.write_text(re.sub(r"cam1-(\d+)", lambda m: f"cam1-{int(m[1]) + 1:03d}",
                              vnl.read_text()))
    argv[2:3] = [str(shifted), "--method", "INITIAL"]
    assert main(argv + ["-o", str(tmp_path / "bad")]) == 2
    assert "implausible" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
    assert main(argv + ["--accept-implausible", "-o", str(tmp_path / "kept")]) == 0
    assert "implausible" in capsys.readouterr().out
    assert (tmp_path / "kept" / "rig.json").exists()


def test_the_chi_square_quantile_is_close_and_errs_tolerant():
    """rig.plausibility's closed form against scipy's exact quantile (scipy.stats is kept
    out of the rig command's imports)."""
    from scipy.stats import chi2
    from rigcal.rig.plausibility import FALSE_ALARM, chi2_quantile
    dof = np.array([2, 4, 10, 20, 50, 200, 2000, 20000])
    ratio = chi2_quantile(dof) / chi2.ppf(1 - FALSE_ALARM, dof)
    assert np.all(ratio >= 1.0) and np.all(ratio[dof >= 20] < 1.012) and ratio[0] < 1.1


def test_the_written_problem_carries_the_relabelled_views(chessboard_13x9, tmp_path):
    """The .cameramodel's optimization_inputs hold the views as the solve labelled them:
    mrcal's residuals of the written problem are rigcal's (a turned view left as detected
    would be tens of pixels off)."""
    from rigcal.app.pipeline.export import write_cameramodels
    from rigcal.calib.mrcal_model import load_mrcal
    seen = chessboard_13x9.visible.sum(axis=2) >= 4
    turned = {(int(j % 3), j): 1 for j in range(9) if seen[:, j].all()}
    data = observations(chessboard_13x9, turned=turned)
    result = calibrate_rig(data)
    write_cameramodels(data, result, tmp_path)
    mrcal = load_mrcal()
    inputs = mrcal.cameramodel(str(tmp_path / "camera-0.cameramodel")).optimization_inputs()
    _, x, _, _ = mrcal.optimizer_callback(**inputs, no_jacobian=True, no_factorization=True)
    boards = x[:mrcal.num_measurements_boards(**inputs)].reshape(-1, 2)
    weights = inputs["observations_board"][..., 2].ravel()
    rms = np.sqrt(np.mean(np.sum(boards[weights > 0] ** 2, axis=1)))
    assert rms == pytest.approx(result.rms_px, rel=1e-6)
