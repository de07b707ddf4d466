"""recon's files: vnl match/point tables, BoofCV stereo.yaml, mrcal .cameramodel
pairs, and `rigcal reconstruct` end to end (exit codes, messages, outputs)."""
from __future__ import annotations

import json
from typing import NamedTuple

import cv2
import numpy as np
import pytest

from bench import recon as bench_recon
from rigcal.app import cli
from rigcal.calib import poses
from rigcal.calib.camera import CameraRig, write_rig
from rigcal.calib.export import write_mrcal
from rigcal.calib.models import model_info
from rigcal.errors import FileFormatError, InputError
from rigcal.recon import synthetic_scene
from rigcal.recon.boofcv import read_boofcv_stereo
from rigcal.recon.matching import match_detections
from rigcal.recon.ply import read_ply
from rigcal.recon.rig_input import (load_rig, rig_covariance_from_calibration,
                                    rig_from_cameramodels)
from rigcal.recon.triangulate import PointStatus, triangulate
from rigcal.recon.vnl import read_matches, write_matches, write_points
from rigcal.targets.detections import (DetectorInfo, Detections, PointSet, TargetInfo,
                                       write_detections)

# Values written with 6 decimals (px and m) round-trip to half a unit; the pixel
# rounding moves a 2.5 m point by ~1e-7 m, under half a written unit.
VNL_PIXEL_TOLERANCE = 5e-7
VNL_METRE_TOLERANCE = 5e-7


@pytest.fixture
def rig() -> CameraRig:
    return bench_recon.synthetic_rig(image_size=(320, 240))


class _Result(NamedTuple):
    returncode: int
    stderr: str


@pytest.fixture
def run(capsys):
    """`rigcal reconstruct ARGS` in this process (a subprocess costs seconds)."""
    def call(*args) -> _Result:
        code = cli.main(["reconstruct", *map(str, args)])
        return _Result(code, capsys.readouterr().err)
    return call


# ------------------------------------------------------------------ vnl

def test_matches_round_trip(tmp_path, rng):
    pixels = rng.uniform(0, 300, (2, 5, 2))
    pixels[1, 3] = np.nan
    write_matches(tmp_path / "m.vnl", ["left", "right"], [f"p{i}" for i in range(5)], pixels)
    table = read_matches(tmp_path / "m.vnl")
    assert table.cameras == ("left", "right") and table.points[4] == "p4"
    assert np.allclose(table.pixels, pixels, atol=VNL_PIXEL_TOLERANCE, equal_nan=True)


def test_hand_written_table_with_comments_and_column_order(tmp_path):
    (tmp_path / "m.vnl").write_text("#!/usr/bin/env vnl-filter\n# point x y camera\n"
                                    "## a comment\nA 10 20 1\nA 11.5 20 0\n\nB 1 2 0\nB - - 1\n")
    table = read_matches(tmp_path / "m.vnl")
    assert table.cameras == ("1", "0") and table.points == ("A", "B")
    assert np.array_equal(table.pixels[1, 0], [11.5, 20]) and np.isnan(table.pixels[0, 1, 0])


BAD_TABLES = [
    ("no header", "left p 1 2\n", 1),
    ("missing column", "# camera point x\nleft p 1\n", 1),
    ("field count", "# camera point x y\nleft p 1\n", 2),
    ("not a number", "# camera point x y\nleft p one 2\n", 2),
    ("infinite", "# camera point x y\nleft p inf 2\n", 2),
    ("duplicate", "# camera point x y\nleft p 1 2\nleft p 3 4\n", 3),
    ("empty", "# camera point x y\n", None),
]


@pytest.mark.parametrize("case, text, line", BAD_TABLES, ids=[c[0] for c in BAD_TABLES])
def test_bad_tables_name_file_and_line(tmp_path, case, text, line):
    path = tmp_path / "m.vnl"
    path.write_text(text)
    with pytest.raises(FileFormatError) as info:
        read_matches(path)
    assert info.value.source == str(path) and info.value.line == line


def test_unreadable_table(tmp_path):
    with pytest.raises(InputError, match="cannot read"):
        read_matches(tmp_path / "absent.vnl")


def test_points_table(tmp_path, rig, rng):
    truth = np.array([[0.1, 0.0, 2.0], [0.0, 0.0, 3.0]])
    pixels = np.stack([c.project_from_rig(truth) for c in rig.cameras])
    pixels[1, 1] = np.nan
    estimate = triangulate(rig, pixels)
    write_points(tmp_path / "points.vnl", ["a", "b"], estimate)
    lines = (tmp_path / "points.vnl").read_text().splitlines()
    assert lines[0] == "# point X Y Z sx sy sz status"
    a, b = (line.split() for line in lines[2:])
    assert np.allclose([float(v) for v in a[1:4]], truth[0], atol=VNL_METRE_TOLERANCE)
    assert a[-1] == "ok" and all(float(v) > 0 for v in a[4:7])
    assert b[1:7] == ["-"] * 6 and b[-1] == PointStatus.TOO_FEW_VIEWS.label
    with pytest.raises(InputError):
        write_points(tmp_path / "x.vnl", ["a"], estimate)


# ------------------------------------------------------------------ rig inputs

BOOFCV_YAML = """\
left:
  pinhole: {fx: 500.0, fy: 502.0, cx: 320.0, cy: 240.0, width: 640, height: 480, skew: 0.0}
  model: pinhole_radial_tangential
  radial_tangential: {radial: [-0.3, 0.1], t1: 0.001, t2: -0.002}
model: stereo_camera
rightToLeft:
  rotation: [1, 0, 0, 0, 1, 0, 0, 0, 1]
  x: 120.0
  y: 1.0
  z: -1.0
right:
  pinhole: {fx: 510.0, fy: 512.0, cx: 318.0, cy: 242.0, width: 640, height: 480, skew: 0.0}
  model: pinhole_radial_tangential
  radial_tangential: {radial: [-0.3, 0.1, 0.01], t1: 0.0, t2: 0.0}
"""


def test_boofcv_reader(tmp_path):
    path = tmp_path / "stereo.yaml"
    path.write_text(BOOFCV_YAML)
    rig = read_boofcv_stereo(path)
    left, right = rig.cameras
    assert left.model == "opencv4" and right.model == "opencv5"
    assert np.array_equal(left.params, [500, 502, 320, 240, -0.3, 0.1, 0.001, -0.002])
    # rightToLeft T = right camera centre in the left frame (mm -> m).
    centre = poses.invert(*right.cam_from_rig).t
    assert np.allclose(centre, [0.12, 0.001, -0.001])


BAD_BOOFCV = [
    ("model: stereo_camera", "model: mono", "model"),
    ("skew: 0.0}", "skew: 0.5}", "left.pinhole.skew"),
    ("radial: [-0.3, 0.1], ", "radial: [1, 2, 3, 4], ", "left.radial_tangential.radial"),
    ("rotation: [1, 0, 0, 0, 1, 0, 0, 0, 1]", "rotation: [2, 0, 0, 0, 1, 0, 0, 0, 1]",
     "rightToLeft.rotation"),
    ("  x: 120.0\n", "", "rightToLeft.x"),
    ("fx: 500.0,", "fx: abc,", "left.pinhole.fx"),
]


@pytest.mark.parametrize("old, new, field", BAD_BOOFCV, ids=[c[2] for c in BAD_BOOFCV])
def test_boofcv_bad_files_name_the_field(tmp_path, old, new, field):
    path = tmp_path / "stereo.yaml"
    path.write_text(BOOFCV_YAML.replace(old, new))
    with pytest.raises(FileFormatError) as info:
        read_boofcv_stereo(path)
    assert info.value.field == field and info.value.source == str(path)


def test_boofcv_not_yaml(tmp_path):
    path = tmp_path / "stereo.yaml"
    path.write_text("left: [unclosed\n")
    with pytest.raises(FileFormatError, match="YAML"):
        read_boofcv_stereo(path)


def test_mrcal_cameramodel_pair_round_trip(tmp_path, rig):
    write_mrcal(rig, tmp_path)
    back = rig_from_cameramodels(sorted(tmp_path.glob("*.cameramodel")))
    for ours, theirs in zip(rig.cameras, back.cameras):
        assert theirs.model == ours.model and np.allclose(theirs.params, ours.params)
        assert np.allclose(theirs.cam_from_rig.R, ours.cam_from_rig.R, atol=1e-12)
        assert np.allclose(theirs.cam_from_rig.t, ours.cam_from_rig.t, atol=1e-12)


def test_load_rig_dispatch_and_errors(tmp_path, rig):
    write_rig(tmp_path / "rig.json", rig)
    assert len(load_rig([tmp_path / "rig.json"]).cameras) == 2
    with pytest.raises(InputError, match="one rig file"):
        load_rig([tmp_path / "rig.json", tmp_path / "rig.json"])
    with pytest.raises(InputError):
        load_rig([])
    (tmp_path / "bad.cameramodel").write_text("not a model")
    with pytest.raises(InputError, match="mrcal"):
        load_rig([tmp_path / "bad.cameramodel", tmp_path / "bad.cameramodel"])


# ------------------------------------------------------------------ command line

@pytest.fixture(scope="module")
def rendered_pair():
    """Colour renders (left, right) of a textured plane at 1.5 m, made once."""
    rig = bench_recon.synthetic_rig(image_size=(320, 240))
    texture = synthetic_scene.random_texture(np.random.default_rng(4), size=256)
    plane = [synthetic_scene.fronto_plane(1.5, texture, half_size_m=3.0,
                                          texel_m=1.5 * 1.5 / rig.cameras[0].params[0])]
    return [np.dstack([synthetic_scene.render(c, plane).image] * 3) for c in rig.cameras]


@pytest.fixture
def session(tmp_path, rig, rendered_pair):
    """A rig file, the rendered pair as PNG files, and a matches table."""
    write_rig(tmp_path / "rig.json", rig)
    for camera, image in zip(rig.cameras, rendered_pair):
        cv2.imwrite(str(tmp_path / f"{camera.name}.png"), image)
    truth = np.array([[0.1, 0.05, 1.5], [-0.2, 0.1, 2.5]])
    pixels = np.stack([c.project_from_rig(truth) for c in rig.cameras])
    write_matches(tmp_path / "matches.vnl", ["left", "right"], ["a", "b"], pixels)
    return tmp_path


def test_cli_sparse_from_a_table(run, session):
    result = run(session / "rig.json", "--points", session / "matches.vnl",
                  "-o", session / "out")
    assert result.returncode == 0, result.stderr
    lines = (session / "out" / "points.vnl").read_text().splitlines()
    assert [line.split()[-1] for line in lines[2:]] == ["ok", "ok"]
    assert float(lines[3].split()[3]) == pytest.approx(2.5, abs=VNL_METRE_TOLERANCE)
    assert read_ply(session / "out" / "points.ply")[0].shape == (2, 3)


def test_cli_sparse_with_matching_and_mrcal_models(run, session, rig):
    write_mrcal(rig, session / "models")
    models = sorted((session / "models").glob("*.cameramodel"))
    result = run(*models, "--pairs", session / "left.png", session / "right.png",
                  "-o", session / "out")
    assert result.returncode == 0, result.stderr
    assert "matches" in result.stderr                      # progress on stderr
    table = read_matches(session / "out" / "matches.vnl")
    assert len(table.points) > 20


def test_cli_dense(run, session):
    result = run(session / "rig.json", "--pairs", session / "left.png", session / "right.png",
                  "--mode", "dense", "--num-disparities", "48", "--ascii", "-o", session / "out")
    assert result.returncode == 0, result.stderr
    folder = session / "out" / "left"
    points, colours = read_ply(folder / "cloud.ply")
    assert colours is not None and len(points) > 10000
    # The plane is at z = 1.5 m in the rig frame (the left camera's).
    assert np.median(points[:, 2]) == pytest.approx(1.5, rel=0.01)
    assert cv2.imread(str(folder / "disparity.png"), cv2.IMREAD_UNCHANGED).dtype == np.uint16


def _detections(camera, ids, pixels, *, target="chessboard_9x6", size=None):
    return Detections(f"{camera.name}.png", "0" * 64, size or camera.image_size,
                      TargetInfo(target, "chessboard", target[0] * 64),
                      DetectorInfo("test", "1", {}),
                      PointSet(np.asarray(ids), np.asarray(pixels, float)))


def test_cli_sparse_from_target_detections(run, session, rig):
    """Points seen by both cameras are matched by target point id (3 of 4 here)."""
    truth = np.array([[0.0, 0.0, 1.0], [0.1, 0.0, 1.2], [0.0, 0.1, 1.4], [0.1, 0.1, 1.6]])
    pixels = [c.project_from_rig(truth) for c in rig.cameras]
    write_detections(session / "l.json", _detections(rig.cameras[0], [0, 1, 2, 3], pixels[0]))
    write_detections(session / "r.json", _detections(rig.cameras[1], [3, 1, 0],
                                                     pixels[1][[3, 1, 0]]))
    result = run(session / "rig.json", "--detections", session / "l.json", session / "r.json",
                 "-o", session / "out")
    assert result.returncode == 0, result.stderr
    rows = [line.split() for line in (session / "out" / "points.vnl").read_text()
            .splitlines()[2:]]
    assert [r[0] for r in rows] == ["l:0", "l:1", "l:3"]
    assert np.allclose([[float(v) for v in r[1:4]] for r in rows], truth[[0, 1, 3]],
                       atol=VNL_METRE_TOLERANCE)


@pytest.mark.parametrize("case", ["size", "target"])
def test_match_detections_refuses_mismatches(rig, case):
    left = _detections(rig.cameras[0], [0], [[1.0, 2.0]])
    right = _detections(rig.cameras[1], [0], [[1.0, 2.0]],
                        **({"size": (640, 480)} if case == "size" else {"target": "april"}))
    with pytest.raises(InputError, match="image size mismatch" if case == "size" else
                       "differs") as info:
        match_detections(rig, left, right)
    assert info.value.source == "detections1"


CLI_ERRORS = [
    ("one camera", "one_camera", "needs two or more"),
    ("image size mismatch", "small_image", "image size mismatch"),
    ("odd pair list", "odd_pairs", "LEFT RIGHT"),
    ("no input", "nothing", "--pairs"),
    ("missing image", "missing_image", "cannot read the image"),
    ("unknown camera", "unknown_camera", "no camera named"),
]


@pytest.mark.parametrize("case, setup, message", CLI_ERRORS, ids=[c[0] for c in CLI_ERRORS])
def test_cli_errors_exit_2_with_a_message(run, session, rig, case, setup, message):
    rig_file, pairs, extra = session / "rig.json", [session / "left.png",
                                                    session / "right.png"], []
    if setup == "one_camera":
        write_rig(session / "one.json", CameraRig(rig.cameras[:1]))
        rig_file = session / "one.json"
    elif setup == "small_image":
        cv2.imwrite(str(session / "small.png"), np.zeros((10, 10), np.uint8))
        pairs = [session / "left.png", session / "small.png"]
    elif setup == "odd_pairs":
        pairs = pairs[:1]
    elif setup == "nothing":
        pairs = []
    elif setup == "missing_image":
        pairs = [session / "left.png", session / "absent.png"]
    elif setup == "unknown_camera":
        extra = ["--cameras", "left", "middle"]
    result = run(rig_file, *(["--pairs", *pairs] if pairs else []), *extra,
                  "-o", session / "out")
    assert result.returncode == 2
    assert message in result.stderr
    assert "Traceback" not in result.stderr


# ------------------------------------------------------------------ rig uncertainty

def _calibration_document(rig: CameraRig) -> dict:
    """What `rigcal rig` writes (rigcal-calibration v1), reduced to what recon reads."""
    cameras = []
    for index, camera in enumerate(rig.cameras):
        names = model_info(camera.model).param_names
        cameras.append({"name": camera.name,
                        "params_std": {n: (0.3 if n in ("fx", "fy", "cx", "cy") else None)
                                       for n in names},
                        "cam_from_rig_std": ([None] * 6 if index == 0 else
                                             [1e-4, 1e-4, 1e-4, 2e-4, 2e-4, 2e-4])})
    return {"format": "rigcal-calibration", "version": 1, "cameras": cameras}


def test_calibration_summary_gives_the_rig_covariance(tmp_path, rig):
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(_calibration_document(rig)))
    covariance = rig_covariance_from_calibration(path, rig)
    assert len(covariance.labels) == 4 + 4 + 6
    assert covariance.labels[-1] == ("cam_from_rig", 1, "tz")
    assert covariance.matrix[-1, -1] == pytest.approx(4e-8)
    # The same covariance as bench_recon's example: identical point covariance.
    truth = np.array([[0.1, 0.0, 2.0]])
    pixels = np.stack([c.project_from_rig(truth) for c in rig.cameras])
    ours = triangulate(rig, pixels, rig_covariance=covariance).covariance
    example = triangulate(rig, pixels,
                          rig_covariance=bench_recon.rig_covariance_example(rig)).covariance
    assert np.allclose(ours, example, rtol=1e-12)


def test_cli_calibration_widens_the_standard_deviations(run, session, rig):
    (session / "calibration.json").write_text(json.dumps(_calibration_document(rig)))
    sigma = []
    for extra in ([], ["--calibration", session / "calibration.json"]):
        assert run(session / "rig.json", "--points", session / "matches.vnl", *extra,
                   "-o", session / "out").returncode == 0
        row = (session / "out" / "points.vnl").read_text().splitlines()[2].split()
        sigma.append(float(row[6]))
    # 0.3 px intrinsics and 0.1 mrad / 0.2 mm extrinsics against 0.5 px pixel noise:
    # the depth std grows by ~17 % for this point (measured); without the term, 0 %.
    assert sigma[1] > 1.1 * sigma[0]


BAD_CALIBRATIONS = [
    ("not json", "{", None),
    ("wrong format", {"format": "rigcal-rig"}, "format"),
    ("camera count", {"format": "rigcal-calibration", "cameras": []}, "cameras"),
    ("camera name", "rename", "cameras[0].name"),
    ("negative std", "negative", "cameras[1].params_std"),
    ("pose std not a list", "pose", "cameras[0].cam_from_rig_std"),
]


@pytest.mark.parametrize("case, content, field", BAD_CALIBRATIONS,
                         ids=[c[0] for c in BAD_CALIBRATIONS])
def test_bad_calibration_summaries(tmp_path, rig, case, content, field):
    document = _calibration_document(rig)
    if content == "rename":
        document["cameras"][0]["name"] = "other"
    elif content == "negative":
        document["cameras"][1]["params_std"]["fx"] = -1.0
    elif content == "pose":
        document["cameras"][0]["cam_from_rig_std"] = 0.1
    else:
        document = content
    path = tmp_path / "calibration.json"
    path.write_text(document if isinstance(document, str) else json.dumps(document))
    with pytest.raises(FileFormatError) as info:
        rig_covariance_from_calibration(path, rig)
    assert info.value.field == field and info.value.source == str(path)
