"""`rigcal camcal` and `rigcal calibrate` end to end: a rendered CamCal two-plane target
(PNG and raw 8-bit), CamCal's options and defaults, safe caching, the .cam / .cam.tos
outputs; synthetic and real (mrcal's Figueroa corners) folders of views."""
from __future__ import annotations

import io
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from rigcal import calib
from rigcal.app import cli
from rigcal.app.commands.camcal import camcal_tos_text, read_grey_image
from rigcal.calib.camera import read_rig
from rigcal.calib.linear import toscani
from rigcal.calib.poses import matrix_from_rotvec
from rigcal.rig.synthetic import canonical_rotation
from rigcal.targets import render
from rigcal.targets.camcal_pt import write_camcal_pt
from rigcal.targets.detections import (DetectorInfo, Detections, PointSet, target_info,
                                       write_detections)
from rigcal.targets.specs.camcal_setup import format_camcal_setup
from rigcal.targets.specs.loader import resolve_spec

SIZE = (640, 512)  # CamCal's default -x -y
MODEL, TRUTH = "camcal7", np.array([700.0, 705.0, 322.0, 251.0, -0.15])
# Rendered 640x512 two-plane view, 1 px blur, 1 % noise, 84 disks of ~15 px: the focal
# lengths come out within ~0.3 px (their reported std); 2 px = several sigma.
FOCAL_TOL_PX = 2.0
CENTRE_TOL_PX = 2.0


def _render(seed: int) -> np.ndarray:
    spec = resolve_spec("camcal_planes_7x6")
    R = matrix_from_rotvec(np.array([0.1, 0.15, 0.0])) @ canonical_rotation(spec)
    t = np.array([0.0, 0.0, 1.3]) - R @ spec.points().mean(axis=0)
    image = render.render(spec, (R, t), unproject=lambda p: calib.unproject(p, MODEL, TRUTH),
                          project=lambda x: calib.project(x, MODEL, TRUTH), image_size=SIZE,
                          options=render.RenderOptions(blur_sigma_px=1.0, read_noise=0.01),
                          noise_rng=np.random.default_rng(seed)).image
    return np.clip(np.round(image), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    """A folder with view.png, view (raw bytes), setup.ex (CamCal's two planes)."""
    folder = tmp_path_factory.mktemp("camcal")
    image = _render(0)
    cv2.imwrite(str(folder / "view.png"), image)
    image.tofile(folder / "view")
    (folder / "other.png").write_bytes((folder / "view.png").read_bytes())
    (folder / "setup.ex").write_text(format_camcal_setup(resolve_spec("camcal_planes_7x6")))
    return folder


def run(*argv: str) -> int:
    return cli.main(list(argv))


def read_cam(path: Path) -> dict[str, list[float]]:
    rows = [line.split() for line in path.read_text().splitlines() if not line.startswith("#")]
    return {r[0]: [float(v) for v in r[1:]] for r in rows}


def test_camcal_default_model_on_a_rendered_image(scene, capsys, monkeypatch):
    monkeypatch.chdir(scene)
    assert run("camcal", "-i", "view.png", "-g", "setup.ex") == 0
    cam = read_cam(scene / "view.png.cam")
    assert cam["model"] == [7] and cam["size"] == list(SIZE)
    assert abs(cam["au"][0] - TRUTH[0]) < FOCAL_TOL_PX and abs(cam["av"][0] - TRUTH[1]) < FOCAL_TOL_PX
    # CamCal's origin is the top-left pixel's corner: u0 = cx + 0.5
    assert abs(cam["u0"][0] - (TRUTH[2] + 0.5)) < CENTRE_TOL_PX
    tos = np.loadtxt(scene / "view.png.cam.tos")
    assert tos.shape == (3, 4)
    assert np.linalg.norm(tos[2, :3]) == pytest.approx(1.0, abs=1e-12)
    assert "84 points detected" in capsys.readouterr().out
    edges = np.fromfile(scene / "view.png.edg", np.uint8)  # CamCal's raw edge image
    assert edges.size == SIZE[0] * SIZE[1] and set(np.unique(edges)) == {0, 255}


def test_camcal_recomputes_only_when_inputs_change(scene, capsys, monkeypatch):
    monkeypatch.chdir(scene)
    assert run("camcal", "-i", "other.png", "-g", "setup.ex", "-m", "0") == 0
    capsys.readouterr()
    assert run("camcal", "-i", "other.png", "-g", "setup.ex", "-m", "0") == 0
    assert capsys.readouterr().out.count("up to date") == 2
    assert run("camcal", "-i", "other.png", "-g", "setup.ex", "-m", "2") == 0  # new -m
    out = capsys.readouterr().out
    assert "other.png.pt: up to date" in out and "other.png.cam: up to date" not in out
    # -m 2: fixed centre = the image centre (319.5, 255.5) + CamCal's 0.5 offset
    assert read_cam(scene / "other.png.cam")["u0"] == [320.0]
    cv2.imwrite(str(scene / "other.png"), _render(1))  # the image changed: detect again
    assert run("camcal", "-i", "other.png", "-g", "setup.ex", "-m", "2") == 0
    assert "84 points detected" in capsys.readouterr().out


def test_raw_image_matches_png(scene, monkeypatch):
    monkeypatch.chdir(scene)
    assert run("camcal", "-i", "view", "-x", "640", "-y", "512", "-g", "setup.ex",
               "-m", "0") == 0
    np.testing.assert_array_equal(read_grey_image(scene / "view", width=640, height=512),
                                  cv2.imread(str(scene / "view.png"), cv2.IMREAD_GRAYSCALE))


def test_users_own_points_file_is_used_as_given(scene, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    shutil.copy(scene / "setup.ex", "setup.ex")
    spec = resolve_spec("camcal_planes_7x6")
    R = matrix_from_rotvec(np.array([0.1, 0.15, 0.0])) @ canonical_rotation(spec)
    t = np.array([0.0, 0.0, 1.3]) - R @ spec.points().mean(axis=0)
    pixels = calib.project(spec.points() @ R.T + t, MODEL, TRUTH)
    write_camcal_pt("mine.pt", np.arange(84), pixels, num_points=84)
    # no image at all: CamCal needs none when the 2-D points are given (§4)
    assert run("camcal", "-i", "absent", "-p", "mine.pt", "-g", "setup.ex", "-m", "3") == 0
    assert "your own 2-D points file" in capsys.readouterr().out
    cam = read_cam(tmp_path / "absent.cam")
    # exact points, point-to-point model #3: truth to the .pt file's 1e-4 px rounding
    assert cam["au"][0] == pytest.approx(TRUTH[0], abs=0.05)
    assert cam["distortion"][0] == pytest.approx(TRUTH[4], abs=1e-3)


def test_tos_layout_round_trip():
    """The .tos matrix, mapped back to rigcal's conventions, reprojects like P."""
    rng = np.random.default_rng(3)
    points = rng.uniform(0, 0.3, (20, 3))
    P = np.array([[700.0, 0, 320, 10], [0, 700, 250, 20], [0, 0, 1, 1.5]])
    homogeneous = np.c_[points, np.ones(20)] @ P.T
    pixels = homogeneous[:, :2] / homogeneous[:, 2:]
    M = np.loadtxt(io.StringIO(camcal_tos_text(toscani(points, pixels).P)))
    in_mm = np.c_[points * 1000, np.ones(20)] @ M.T
    np.testing.assert_allclose(in_mm[:, :2] / in_mm[:, 2:] - 0.5, pixels, atol=1e-8)


@pytest.mark.parametrize("argv, words", [
    (["-i", "view", "-x", "100", "-y", "100", "-g", "setup.ex"], "has 10000 bytes"),
    (["-i", "view.png", "-g", "absent.ex"], "no such CamCal set-up file"),
    (["-i", "view.png", "-g", "setup.ex", "-p", "bad.pt"], "expected 2 numbers"),
])
def test_camcal_bad_inputs(scene, tmp_path, monkeypatch, capsys, argv, words):
    monkeypatch.chdir(tmp_path)
    for name in ("view", "view.png", "setup.ex"):
        shutil.copy(scene / name, name)
    Path("bad.pt").write_text("1 2 3\n")
    assert run("camcal", *argv) == cli.EXIT_BAD_INPUT
    assert words in capsys.readouterr().err


def test_camcal_refuses_a_model_id_out_of_range(capsys):
    with pytest.raises(SystemExit) as exit_info:
        run("camcal", "-m", "17")
    assert exit_info.value.code == cli.EXIT_BAD_INPUT


# ------------------------------------------------------------------ rigcal calibrate --

CHESS = resolve_spec("chessboard_9x6")
CHESS_TOL_PX = 5.0  # see test_calibrate_detection_folder_writes_native_and_mrcal
OPENCV5 = np.array([600.0, 605.0, 330.0, 238.0, -0.25, 0.08, 0.001, -0.0005, 0.0])


def chessboard_views(num_views: int, rng, noise_px=0.2) -> tuple[np.ndarray, list]:
    points = CHESS.points()
    views = []
    for k in range(num_views):
        rotvec = np.array([0.4 * np.cos(k), 0.4 * np.sin(k), 0.1 * k])
        R = matrix_from_rotvec(rotvec)
        t = np.array([0.02 * k - 0.05, 0.01 * k - 0.03, 0.5]) - R @ points.mean(axis=0)
        pixels = calib.project(points @ R.T + t, "opencv5", OPENCV5)
        views.append(pixels + rng.normal(0, noise_px, pixels.shape))
    return points, views


def test_calibrate_detection_folder_writes_native_and_mrcal(tmp_path, rng, capsys):
    import mrcal
    points, views = chessboard_views(8, rng)
    for k, pixels in enumerate(views):
        write_detections(tmp_path / "det" / f"view{k}.json", Detections(
            f"view{k}.png", "0" * 64, (640, 480), target_info(CHESS),
            DetectorInfo("synthetic", "1", {}), PointSet(CHESS.point_ids(), pixels)))
    assert run("calibrate", str(tmp_path / "det"), "--target", "chessboard_9x6",
               "--model", "opencv5", "--out", str(tmp_path / "out")) == 0
    camera = read_rig(tmp_path / "out" / "camera.json").cameras[0]
    # 8 views x 54 points at 0.2 px, tilts <= 0.4 rad: the reported std of fx, cx, cy is
    # ~1.6 px (the views are close to each other), so 5 px is ~3 sigma
    np.testing.assert_allclose(camera.params[:4], OPENCV5[:4], atol=CHESS_TOL_PX)
    model = mrcal.cameramodel(str(tmp_path / "out" / "camera-0.cameramodel"))
    assert model.intrinsics()[0] == "LENSMODEL_OPENCV5"
    np.testing.assert_allclose(model.intrinsics()[1], camera.params)


def test_calibrate_mrcal_corners_vnl(tmp_path, rng):
    points, views = chessboard_views(6, rng)
    lines = ["# filename x y level"]
    for k, pixels in enumerate(views):
        # mrcal orders corners row by row along the width: same as chessboard_9x6's ids
        lines += [f"img{k}.jpg {x:.6f} {y:.6f} 0" for x, y in pixels]
    lines.append("empty.jpg - - -")
    (tmp_path / "corners.vnl").write_text("\n".join(lines) + "\n")
    spacing = float(np.linalg.norm(points[1] - points[0]))
    assert run("calibrate", "--corners", str(tmp_path / "corners.vnl"), "--object-spacing",
               str(spacing), "--object-width-n", "9", "--object-height-n", "6",
               "--imagersize", "640", "480", "--out", str(tmp_path)) == 0
    camera = read_rig(tmp_path / "camera.json").cameras[0]
    np.testing.assert_allclose(camera.params[:4], OPENCV5[:4], atol=CHESS_TOL_PX)
    # the .cameramodel carries mrcal optimization_inputs: mrcal's uncertainty tools take it
    import mrcal
    model = mrcal.cameramodel(str(tmp_path / "camera-0.cameramodel"))
    np.testing.assert_allclose(model.intrinsics()[1], camera.params)
    inputs = model.optimization_inputs()
    assert inputs["observations_board"].shape == (6, 6, 9, 3)
    centre = mrcal.unproject(np.array([320.0, 240.0]), *model.intrinsics())
    stdev = mrcal.projection_uncertainty(0.5 * centre, model, what="rms-stdev")
    # 6 views of 54 corners at 0.2 px: the centre projects to ~0.1 px (one sigma)
    assert 0.0 < stdev < 0.5


def test_calibrate_needs_its_inputs(capsys):
    assert run("calibrate") == cli.EXIT_BAD_INPUT
    assert "--corners" in capsys.readouterr().err
    assert run("calibrate", "--corners", "x.vnl") == cli.EXIT_BAD_INPUT
    assert "--object-spacing" in capsys.readouterr().err


# ------------------------------------------------------------------ real data --

def test_real_figueroa_corners_against_mrcal_solution(figueroa, tmp_path):
    """mrcal's own corner observations (186 views of a 10x10 board), re-solved as opencv8
    through corners.vnl.  mrcal's solution also estimates the board's warp, which rigcal does
    not: the focal lengths agree to 0.5 %, the principal point to 1 % of the image width."""
    observations = figueroa.observations
    lines = ["# filename x y level"]
    for k, view in enumerate(observations.reshape(len(observations), -1, 3)):
        lines += [f"v{k:03d}.jpg {x} {y} {0 if w > 0 else '-'}" for x, y, w in view]
    (tmp_path / "corners.vnl").write_text("\n".join(lines) + "\n")
    width, height = figueroa.imagersize
    assert run("calibrate", "--corners", str(tmp_path / "corners.vnl"), "--object-spacing",
               str(figueroa.spacing), "--object-width-n", "10", "--model", "opencv8",
               "--imagersize", str(width), str(height), "--outlier-threshold", "3",
               "--out", str(tmp_path)) == 0
    params = read_rig(tmp_path / "camera.json").cameras[0].params
    reference = figueroa.intrinsics
    print("rigcal fx fy cx cy", params[:4].round(2), "mrcal", reference[:4].round(2))
    np.testing.assert_allclose(params[:2], reference[:2], rtol=0.005)
    np.testing.assert_allclose(params[2:4], reference[2:4], atol=0.01 * width)


def test_calibrate_disk_detections_with_ellipse_correspondences(tmp_path):
    """Disk-grid detections are ellipse centres: --correspondence ellipse removes their
    perspective bias (exact conics of a pinhole camera), point leaves it in K."""
    from rigcal.targets.disk_bias import perspective_bias
    spec = resolve_spec("diskgrid_7x6")
    truth = np.array([600.0, 600.0, 319.5, 239.5])
    for k in range(5):
        R = matrix_from_rotvec(np.array([0.6 * np.cos(k), 0.6 * np.sin(k), 0.1]))
        R = R @ canonical_rotation(spec)
        t = np.array([0.0, 0.0, 0.7]) - R @ spec.points().mean(axis=0)
        disks = perspective_bias(lambda x: calib.project(x, "pinhole", truth), R, t,
                                 spec.circles())
        write_detections(tmp_path / "det" / f"v{k}.json", Detections(
            f"v{k}.png", "0" * 64, (640, 480), target_info(spec), DetectorInfo("synthetic", "1", {}),
            PointSet(spec.point_ids(), disks.ellipse_centres)))
    errors = {}
    for correspondence in ("point", "ellipse"):
        out = tmp_path / correspondence
        assert run("calibrate", str(tmp_path / "det"), "--target", "diskgrid_7x6", "--model",
                   "pinhole", "--correspondence", correspondence, "--out", str(out)) == 0
        errors[correspondence] = np.abs(read_rig(out / "camera.json").cameras[0].params
                                        - truth).max()
    # exact conics: the bias-free solve is exact to the solver's tolerance (1e-3 px)
    assert errors["ellipse"] < 1e-3 < errors["point"]


def test_calibrate_ellipse_needs_a_disk_target(tmp_path, rng, capsys):
    points, views = chessboard_views(3, rng)
    for k, pixels in enumerate(views):
        write_detections(tmp_path / f"view{k}.json", Detections(
            f"view{k}.png", "0" * 64, (640, 480), target_info(CHESS),
            DetectorInfo("synthetic", "1", {}), PointSet(CHESS.point_ids(), pixels)))
    assert run("calibrate", str(tmp_path), "--target", "chessboard_9x6",
               "--correspondence", "ellipse") == cli.EXIT_BAD_INPUT
    assert "disk target" in capsys.readouterr().err


def _write_views(folder: Path, views) -> None:
    """Detection files of (V, P, 2) views, the points outside the 640 x 480 image left out."""
    for k, pixels in enumerate(views):
        inside = np.all((pixels >= 0) & (pixels <= [639, 479]), axis=1)
        write_detections(folder / f"view{k}.json", Detections(
            f"view{k}.png", "0" * 64, (640, 480), target_info(CHESS),
            DetectorInfo("synthetic", "1", {}),
            PointSet(np.asarray(CHESS.point_ids())[inside], pixels[inside])))


def test_calibrate_regularizes_by_default_at_mrcal_s_optimum(tmp_path, rng):
    """The default solve carries mrcal's light priors and says so in the .cameramodel, and
    is the optimum of mrcal's regularized problem (test_rig_defaults' rule: a Gauss-Newton
    step of mrcal's problem gains nothing beyond the written digits);
    --no-regularization solves the plain problem."""
    import mrcal
    _, views = chessboard_views(8, rng)
    _write_views(tmp_path / "det", views)
    for flags, regularized in (((), True), (("--no-regularization",), False)):
        out = tmp_path / ("out" + "".join(flags))
        assert run("calibrate", str(tmp_path / "det"), "--target", "chessboard_9x6",
                   "--out", str(out), *flags) == 0
        inputs = mrcal.cameramodel(str(out / "camera-0.cameramodel")).optimization_inputs()
        assert bool(inputs["do_apply_regularization"]) is regularized
        _, x, J, _ = mrcal.optimizer_callback(**inputs, no_factorization=True)
        J = J.toarray()
        step = np.linalg.lstsq(J, -x, rcond=None)[0]
        gain = (x @ x - np.sum((x + J @ step) ** 2)) / (x @ x)
        # written to ~10 digits: 1e-9 is far below what the other problem's optimum gains
        assert gain < 1e-9, (flags, gain)


def test_calibrate_refuses_a_model_that_does_not_fit_the_lens(tmp_path, rng, capsys):
    """A 180-degree fisheye (kannala_brandt) calibrated as opencv5 (the default model):
    exit 2 naming the model as a likely cause, nothing written; --accept-implausible keeps
    it with the same message as a warning.  Boards 0.16 m away out to 85 degrees: opencv5's
    RMS is ~4 px, twice rig.plausibility's bound of ~2.2 px for 500 points."""
    fisheye = np.array([170.0, 170.0, 321.0, 239.0, 0.02, -0.01, 0.003, -0.001])
    points = CHESS.points()
    views = []
    for k in range(10):
        theta = np.radians(85.0) * (k + 0.5) / 10
        direction = np.array([np.sin(theta) * np.cos(k), np.sin(theta) * np.sin(k),
                              np.cos(theta)])
        R = matrix_from_rotvec(np.cross([0.0, 0.0, 1.0], direction) + 0.1 * rng.normal(size=3))
        pixels = calib.project(points @ R.T + 0.16 * direction, "kannala_brandt", fisheye)
        views.append(pixels + rng.normal(0, 0.2, pixels.shape))
    _write_views(tmp_path / "det", views)
    out = tmp_path / "out"
    assert run("calibrate", str(tmp_path / "det"), "--target", "chessboard_9x6",
               "--out", str(out)) == cli.EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "implausible" in err and "--model" in err
    assert not (out / "camera.json").exists()
    assert run("calibrate", str(tmp_path / "det"), "--target", "chessboard_9x6",
               "--out", str(out), "--accept-implausible") == 0
    assert "implausible" in capsys.readouterr().out
    assert (out / "camera.json").is_file()
    # the right model fits: no refusal
    assert run("calibrate", str(tmp_path / "det"), "--target", "chessboard_9x6",
               "--model", "kannala_brandt", "--out", str(tmp_path / "kb")) == 0


def test_calibrate_reports_the_deflection_of_a_board_in_squares(tmp_path, rng, capsys):
    """A BoofCV board file without a unit: lengths in squares, and the deflection too."""
    from rigcal.targets.specs.loader import load_spec
    (tmp_path / "calibration_target.yaml").write_text(
        "boofcv.alg.fiducial.calib.ConfigCalibrationTarget:\n  grid:\n    numRows: 7\n"
        "    shapeSize: 30.0\n    numCols: 10\n  type: CHESSBOARD\n")
    spec = load_spec(tmp_path / "calibration_target.yaml")
    points = spec.points()
    for k in range(8):
        R = matrix_from_rotvec([0.4 * np.cos(k), 0.4 * np.sin(k), 0.1 * k])
        t = np.array([0.8 * k - 2.0, 0.4 * k - 1.2, 20.0]) - R @ points.mean(axis=0)
        pixels = calib.project(points @ R.T + t, "opencv5", OPENCV5)
        write_detections(tmp_path / "det" / f"view{k}.json", Detections(
            f"view{k}.png", "0" * 64, (640, 480), target_info(spec),
            DetectorInfo("synthetic", "1", {}),
            PointSet(spec.point_ids(), pixels + rng.normal(0, 0.2, pixels.shape))))
    assert run("calibrate", str(tmp_path / "det"), "--target",
               str(tmp_path / "calibration_target.yaml"), "--estimate-target-shape",
               "--out", str(tmp_path / "out")) == 0
    deflection = [line for line in capsys.readouterr().out.splitlines()
                  if "target deflection" in line]
    assert deflection and "squares" in deflection[0] and "mm" not in deflection[0]
