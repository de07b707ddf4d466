"""rigcal report: the checks behind the verdict, the figures and the folder it writes."""
from __future__ import annotations

import dataclasses
import json
import re
import warnings

import numpy as np
import pytest

from partial_rigs import partial_trinocular
from rigcal.app.cli import main
from rigcal.app.report import (CameraFacts, _Facts, build_report, coverage_cells,
                               flag_worst_positions, intrinsics_covariance, position_rms,
                               projection_uncertainty, verdict)
from rigcal.app.report_html import write_report
from rigcal.calib.camera import Camera
from rigcal.errors import InputError
from rigcal.rig import synthetic
from rigcal.rig.calibrate import RigOptions, calibrate_rig
from rigcal.rig.evaluate import (EvaluationOptions, evaluate, failure_lines, split_observations,
                                 split_positions)
from rigcal.rig.observations import from_arrays

SIGMA_PX = 0.25  # per coordinate, as the paper's 0.3 px reprojection error suggests
PINHOLE = Camera("cam", "pinhole", [1000.0, 1000.0, 319.5, 239.5], (640, 480))


def small_case(num_positions=5, held_out=(3, 4), max_positions=2):
    scene = synthetic.preset_scene("personnaz", seed=1, num_positions=num_positions)
    pixels = synthetic.noisy_pixels(scene, sigma_px=SIGMA_PX, seed=2)
    data = from_arrays(scene.spec.points(), np.where(scene.visible[..., None], pixels, np.nan),
                       models=[c.model for c in scene.cameras],
                       image_sizes=[c.image_size for c in scene.cameras])
    split = split_positions(num_positions, held_out=held_out, seed=0)
    return data, evaluate(data, split, EvaluationOptions(max_positions=max_positions))


@pytest.fixture(scope="module")
def report():
    data, evaluation = small_case()
    return build_report(data, evaluation, source="synthetic personnaz")


# ---------------------------------------------------------------- checks --

def test_coverage_cells_and_corners():
    centre = np.array([[319.5, 239.5]])
    corners = np.array([[0.0, 0.0], [639.0, 0.0], [0.0, 479.0], [639.0, 479.0], [np.nan, 1.0]])
    assert coverage_cells(centre, (640, 480)).sum() == 1
    facts = CameraFacts(PINHOLE, 0.3, coverage_cells(corners, (640, 480)), np.zeros((2, 2)),
                        np.zeros(2), np.zeros(2))
    assert facts.corner_cells_seen == 4 and facts.coverage.sum() == 4


def test_projection_uncertainty_of_the_principal_point_is_its_std_everywhere():
    # ∂u/∂cx = 1, ∂v/∂cx = 0 for a pinhole: Var(cx) = 4 px² gives 2 px at every pixel.
    covariance = np.zeros((4, 4))
    covariance[2, 2] = 4.0
    _, _, std = projection_uncertainty(PINHOLE, covariance)
    np.testing.assert_allclose(std, 2.0, atol=1e-9)  # px, exact up to rounding


def test_projection_uncertainty_of_the_focal_length_grows_off_centre():
    # ∂u/∂fx = x/z = (u − cx)/fx: std = σ_fx |u − cx| / fx, 0 at the centre column.
    covariance = np.zeros((4, 4))
    covariance[0, 0] = 25.0
    grid_x, _, std = projection_uncertainty(PINHOLE, covariance)
    np.testing.assert_allclose(std[0], 5.0 * np.abs(grid_x - 319.5) / 1000.0, atol=1e-9)


def test_intrinsics_covariance_matches_the_reported_std(report):
    for c in range(2):
        covariance = intrinsics_covariance(report.final, c)
        np.testing.assert_allclose(np.sqrt(np.diag(covariance)), report.final.intrinsics_std[c],
                                   rtol=1e-12)


def test_worst_positions_are_flagged():
    rms = np.array([[0.3, 0.31, 0.9, 0.29], [0.32, 0.3, 0.3, 0.3]])
    assert flag_worst_positions(rms).tolist() == [False, False, True, False]
    residuals = np.zeros((1, 1, 3, 2))
    residuals[0, 0, :, 0] = [3.0, 4.0, np.nan]
    np.testing.assert_allclose(position_rms(residuals), [[np.sqrt(12.5)]])


def test_verdict_calls_out_a_camera_with_a_much_larger_rms(report):
    cams = tuple(CameraFacts(PINHOLE.__class__(f"c{i}", "pinhole", PINHOLE.params, (640, 480)),
                             rms, np.ones((5, 5), bool), np.ones((3, 3)), np.zeros(3),
                             np.zeros(3)) for i, rms in enumerate((0.3, 0.3, 0.95)))
    findings = verdict(_Facts(report.evaluation, report.final, cams, ()))
    assert any("Camera c2 RMS" in f and "3.2×" in f for f in findings)
    assert not any("Camera c0" in f for f in findings)


def test_verdict_calls_out_poor_corner_coverage(report):
    middle = np.zeros((5, 5), bool)
    middle[1:4, 1:4] = True
    cams = (CameraFacts(PINHOLE, 0.3, middle, np.ones((3, 3)), np.zeros(3), np.zeros(3)),)
    findings = verdict(_Facts(report.evaluation, report.final, cams, ()))
    assert any("coverage of the image corners is poor" in f.lower() for f in findings)


# ------------------------------------------------------------ the folder --

def test_report_folder_is_complete_and_local(report, tmp_path):
    index = write_report(report, tmp_path / "report")
    page = index.read_text()
    sources = re.findall(r'<img src="([^"]+)"', page)
    assert len(sources) == len(report.figures) >= 11  # 2 + 2·(residual, coverage, uncertainty) + 3
    for source in sources:
        png = (index.parent / source).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert not re.search(r"(src|href)=\"(https?:)?//", page)  # nothing fetched from elsewhere
    document = json.loads((index.parent / "evaluation.json").read_text())
    for row in document["rows"]:
        if row["delta_m"] is not None:
            assert f"<td>{row['delta_m'] * 1e3:.3f}</td>" in page
            assert f"<td>{row['reprojection_ave_px']:.3f}</td>" in page
    assert json.loads((index.parent / "calibration.json").read_text())["method"] == "SLM"


def test_rewriting_replaces_the_folder_and_leaves_no_staging(report, tmp_path):
    folder = tmp_path / "report"
    write_report(report, folder)
    (folder / "stale.txt").write_text("from an older report")
    write_report(report, folder)
    assert not (folder / "stale.txt").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["report"]


def test_report_onto_a_file_is_refused(report, tmp_path):
    target = tmp_path / "report"
    target.write_text("not a folder")
    with pytest.raises(InputError) as info:
        write_report(report, target)
    assert info.value.source == str(target)
    assert target.read_text() == "not a folder"


def test_report_of_a_planar_target_still_renders(tmp_path):
    # ONE is refused and INITIAL needs 3 views: the report says so instead of failing.
    scene = synthetic.make_scene(synthetic.resolve_spec("chessboard_9x6"),
                                 synthetic.personnaz_cameras(np.random.default_rng(0))[0],
                                 num_positions=6, min_visible_cameras=2,
                                 placement=synthetic.PlacementOptions(distance=(2.0, 2.5),
                                                                      lateral=0.1,
                                                                      tilt_deg=(10, 35),
                                                                      aim=(0.2, 0, 1)))
    pixels = synthetic.noisy_pixels(scene, sigma_px=0.1, seed=3)
    data = from_arrays(scene.spec.points(), np.where(scene.visible[..., None], pixels, np.nan),
                       models=["pinhole"] * 2, image_sizes=[c.image_size for c in scene.cameras])
    evaluation = evaluate(data, split_positions(6, held_out=[5], seed=0),
                          EvaluationOptions(max_positions=3))
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)   # matplotlib's (a contour without levels)
        report = build_report(data, evaluation)
    assert any(v.startswith("Not evaluated: ONE: ") for v in report.verdict)
    # one line per k not run, each with its own reason, not one line for all
    assert [v for v in report.verdict if v.startswith("Not evaluated at k =")] == [
        f"Not evaluated at k = {k}: not run: {reason}" for k, reason in evaluation.not_run]
    assert len(evaluation.not_run) == 2
    assert (write_report(report, tmp_path / "r")).exists()


def test_the_report_shows_the_full_calibration_not_a_subsets(report):
    data, evaluation = small_case()
    everything = sorted(evaluation.split.calibration + evaluation.split.held_out)
    assert report.final_positions == tuple(everything) == tuple(range(data.num_positions))
    full = calibrate_rig(data, RigOptions(compute_covariance=True))
    for ours, theirs in zip(report.final.rig.cameras, full.rig.cameras):
        # the same solve (rounding only: the positions' copy sums in another order),
        # while a subset's calibration differs in the 3rd-4th digit
        np.testing.assert_allclose(ours.params, theirs.params, rtol=1e-9)
    table = next(t for t in report.tables if t.section == "parameters")
    assert f"from all {data.num_positions} positions" in table.title
    assert table.rows[0][2] == f"{full.rig.cameras[0].params[0]:.6g}"
    subset = calibrate_rig(data.subset(evaluation.split.calibration[:max(evaluation.ks)]))
    assert abs(subset.rig.cameras[0].params[0] / full.rig.cameras[0].params[0] - 1) > 1e-6


def test_partial_visibility_report_has_no_library_warnings_and_squares(tmp_path):
    data = partial_trinocular()
    evaluation = evaluate(data, split_observations(data, seed=0),
                          EvaluationOptions(max_positions=8, methods=("SLM",)),
                          length_unit="square")
    with warnings.catch_warnings():
        warnings.simplefilter("error")          # matplotlib's and numpy's warnings fail
        report = build_report(data, evaluation, source="partial")
        write_report(report, tmp_path / "r")
    rows = next(t for t in report.tables if t.section == "parameters").rows
    assert any(r[1] == "tx (squares)" for r in rows) and not any("(m)" in r[1] for r in rows)
    assert "squares" in next(t for t in report.tables if t.section == "evaluation").title
    assert {"accuracy", "accuracy_std", "rig"} <= {f.name for f in report.figures}


def test_a_plot_without_values_is_left_out_with_a_sentence(tmp_path):
    data, evaluation = small_case()
    no_sigma = tuple(dataclasses.replace(r, accuracy=dataclasses.replace(
        r.accuracy, sigma_m=float("nan"))) if r.accuracy else r for r in evaluation.rows)
    report = build_report(data, dataclasses.replace(evaluation, rows=no_sigma))
    assert "accuracy_std" not in {f.name for f in report.figures}
    page = write_report(report, tmp_path / "r").read_text()
    assert "The plot of σ is left out: no calibration has a σ" in page
    assert not (tmp_path / "r" / "figures" / "accuracy_std.png").exists()


def test_report_command(tmp_path):
    session = tmp_path / "session"
    assert main(["render", "--preset", "personnaz", "--positions", "4", "--no-images",
                 "-o", str(session)]) == 0
    assert main(["report", str(session), "--held-out", "3", "--max-positions", "1",
                 "--methods", "ONE,SLM",
                 "-o", str(tmp_path / "report")]) == 0
    assert (tmp_path / "report" / "index.html").exists()
    with pytest.raises(SystemExit) as info:  # argparse: -o is required
        main(["report", str(session), "--max-positions", "2"])
    assert info.value.code == 2


# ------------------------------------------------------------ real data --

def euroc_observations(folder):
    """EuRoC cam_april: 30 synchronized AprilGrid detections per camera (Kalibr csv:
    pixel kp_x kp_y, board point p_x p_y p_z in metres); point = 4 tag_id + corner."""
    per_camera, points = [], {}
    for camera in ("cam0", "cam1"):
        frames = {}
        for path in sorted((folder / "cam_april" / camera).glob("*.csv")):
            rows = np.loadtxt(path, delimiter=",", comments="#", ndmin=2)
            frames[path.stem] = rows
            for row in rows:
                points[int(row[10]) * 4 + int(row[11])] = row[7:10]
        per_camera.append(frames)
    stems = sorted(set(per_camera[0]) & set(per_camera[1]))
    ids = sorted(points)
    index = {i: k for k, i in enumerate(ids)}
    pixels = np.full((2, len(stems), len(ids), 2), np.nan)
    for c, frames in enumerate(per_camera):
        for j, stem in enumerate(stems):
            rows = frames[stem]
            pixels[c, j, [index[int(t) * 4 + int(k)] for t, k in rows[:, 10:12]]] = rows[:, 5:7]
    return from_arrays(np.array([points[i] for i in ids]), pixels, models=["opencv4"] * 2,
                       image_sizes=[(752, 480)] * 2, camera_names=["cam0", "cam1"],
                       position_names=[s[-12:] for s in stems])


@pytest.mark.slow
def test_report_runs_end_to_end_on_real_euroc_stereo(shared_data, tmp_path):
    folder = shared_data / "euroc-cam-april-aprilgrid"
    if not folder.is_dir():
        pytest.skip("euroc-cam-april-aprilgrid not present")
    data = euroc_observations(folder)
    assert data.num_positions == 30 and data.planar
    evaluation = evaluate(data, split_positions(data.num_positions, held_out_fraction=0.3,
                                                seed=1),
                          EvaluationOptions(max_positions=5, methods=("INITIAL", "SLM")))
    # EuRoC's 30 frames span 1.5 s of a slow motion: nearly one pose, so Zhang is
    # degenerate for small k. The protocol must record that, and still evaluate the rest.
    # At k = 3..4 of these nearly equal poses SLM may end in a minimum from which no
    # held-out position registers; that is recorded, and some k <= 5 evaluates fully.
    assert all(r.ok or r.error for r in evaluation.rows)
    slm = [r for r in evaluation.rows if r.method == "SLM" and r.ok]
    evaluated = [r for r in slm if r.accuracy.num_points > 500]
    assert evaluated and all(np.isfinite(r.accuracy.delta_m) for r in evaluated)
    reasons = failure_lines(evaluation)
    for r in slm:
        if r.accuracy.num_points == 0:
            assert any(f"k = {r.num_positions}:" in line and "no held-out position" in line
                       for line in reasons)
    index = write_report(build_report(data, evaluation, source=str(folder)), tmp_path / "r")
    assert index.exists() and len(list((index.parent / "figures").glob("*.png"))) >= 11


def test_the_report_shows_the_odd_even_cross_validation(report):
    """#20: the cross-validation is drawn in the report, and said in the verdict."""
    assert any(f.name == "crossval" for f in report.figures)
    table = next(t for t in report.tables if t.section == "crossval")
    assert [row[0] for row in table.rows] == [c.camera.name for c in report.cameras]
    assert any(line.startswith("Odd/even cross-validation") for line in report.verdict)


# ------------------------------------------- the lens over the whole image (#22) --

# A 190-degree equidistant-like fisheye on a 1024 px square imager (the fisheye_stereo
# preset's lens, fx = fy so that it is radially symmetric): its corners see ~140 degrees.
FISHEYE = Camera("fisheye", "kannala_brandt",
                 [266.5, 266.5, 512.9, 505.5, 0.0291, -0.00577, 2.4e-4, 5.8e-5], (1024, 1024))
# EUCM with alpha = 0.7 > 1/2: its domain is Z > -w rho, w = (1 - alpha) / alpha, rays up
# to acos(-w) = 115.4 degrees, whose image is a disc of radius ~395 px: the imager's
# corners are outside the model's domain.
LIMITED = Camera("eucm", "eucm", [250.0, 250.0, 511.5, 511.5, 0.7, 1.0], (1024, 1024))
LIMITED_MAX_DEG = np.degrees(np.arccos(-(1 - 0.7) / 0.7))


def _radius(camera, theta_deg):
    theta = np.radians(theta_deg)
    ray = np.array([[np.sin(theta), 0.0, np.cos(theta)]])
    from rigcal.calib.models import project
    return float(np.linalg.norm(project(ray, camera.model, camera.params)[0]
                                - camera.params[2:4]))


def test_lens_samples_cover_the_image_circle_beyond_90_degrees():
    from rigcal.app.report_lens import lens_samples
    samples = lens_samples(FISHEYE)
    pixels = np.stack(np.meshgrid(samples.grid_x, samples.grid_y), axis=-1)
    assert samples.grid_x[[0, -1]].tolist() == [0, 1023] and samples.outside_fraction == 0
    # A radially symmetric lens: a pixel's ray is beyond 90 degrees exactly when the
    # pixel is farther from (cx, cy) than the 90-degree ray's image (sampled pixels 3 px
    # or more from that circle: the unprojection is exact to ~1e-8 px).
    distance = np.linalg.norm(pixels - FISHEYE.params[2:4], axis=-1)
    r90 = _radius(FISHEYE, 90.0)
    clear = np.abs(distance - r90) > 3.0
    np.testing.assert_array_equal((samples.theta_deg > 90)[clear], (distance > r90)[clear])
    assert samples.beyond_90_fraction > 0.4   # the imager's corners (4 quarter-discs)
    # The lens mapping runs to the largest angle on the imager (the corner farthest from
    # the centre) and follows the model's own projection there.
    corner = np.max(np.linalg.norm(np.array([[0, 0], [1023, 0], [0, 1023], [1023, 1023]])
                                   - FISHEYE.params[2:4], axis=1))
    assert samples.curve_theta_deg[-1] == pytest.approx(samples.max_theta_deg)
    assert samples.curve_radius_px[0, -1] == pytest.approx(corner, rel=0.01)  # grid step


def test_lens_samples_mask_outside_the_model_domain():
    from rigcal.app.report_lens import lens_samples
    samples = lens_samples(LIMITED)
    pixels = np.stack(np.meshgrid(samples.grid_x, samples.grid_y), axis=-1)
    distance = np.linalg.norm(pixels - LIMITED.params[2:4], axis=-1)
    edge = _radius(LIMITED, LIMITED_MAX_DEG - 0.01)   # the domain's cone, just inside
    outside = ~np.isfinite(samples.theta_deg)
    assert outside.any() and np.all(distance[outside] > edge)
    assert np.all(np.isfinite(samples.theta_deg[distance < edge - 1.0]))
    # Inside, the rays reach the bound (within the grid step: ~1 degree near it).
    assert LIMITED_MAX_DEG - 2.0 < samples.max_theta_deg < LIMITED_MAX_DEG


def test_uncertainty_maps_cover_the_fisheye_image_beyond_90_degrees():
    """The report's uncertainty maps (app.report.uncertainty_at_ranges) of a 190-degree
    stereo head sample its imagers edge to edge, rays beyond 90 degrees included, and
    are blank exactly where the calibrated model cannot unproject."""
    from rigcal.app.report import uncertainty_at_ranges
    from rigcal.calib.models import unproject
    scene = synthetic.preset_scene("fisheye_stereo", seed=1, num_positions=8)
    pixels = synthetic.noisy_pixels(scene, sigma_px=SIGMA_PX, seed=2)
    data = from_arrays(scene.spec.points(),
                       np.where(scene.visible[..., None], pixels, np.nan),
                       models=[c.model for c in scene.cameras],
                       image_sizes=[c.image_size for c in scene.cameras])
    calibration = calibrate_rig(data, RigOptions(method="SLM", compute_covariance=True))
    for camera, maps in zip(calibration.rig.cameras, uncertainty_at_ranges(data, calibration)):
        assert maps
        for m in maps:
            width, height = camera.image_size
            assert m.grid_px[0, [0, -1], 0].tolist() == [0, width - 1]
            assert m.grid_px[[0, -1], 0, 1].tolist() == [0, height - 1]
            rays = unproject(m.grid_px, camera.model, camera.params)
            mapped = np.all(np.isfinite(rays), axis=-1)
            np.testing.assert_array_equal(np.isfinite(m.std_px), mapped)
            assert np.any(mapped & (rays[..., 2] < 0))   # beyond 90 degrees, drawn


def test_the_report_has_a_lens_figure_per_camera(report):
    lens = [f for f in report.figures if f.section == "lens"]
    assert [f.name for f in lens] == [f"lens_{c}" for c in range(len(report.cameras))]
    assert all(f.png[:8] == b"\x89PNG\r\n\x1a\n" for f in lens)
