"""Bad inputs of the recon layer: the vnl tables of reconstruct, weak-calibrate / upgrade and
stratify (one reader, recon.table), weak rig files, BoofCV stereo.yaml, mrcal .cameramodel
files, image folders, PLY clouds, Strecha .camera files, the commands' options, and
degenerate numbers (coincident, collinear or coplanar points, too few matches).  Each row
builds one bad input from a valid one made by rigcal itself and expects exit code 2, a
message naming the file and line or field (or the option), no traceback and no output."""
from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pytest
import yaml

from bench import recon as bench_recon
from bad_input_checks import assert_names, run
from rigcal.app.cli import main
from rigcal.calib.camera import write_rig
from rigcal.calib.export import write_mrcal
from rigcal.calib.models import model_info
from rigcal.errors import FileFormatError, InputError
from rigcal.recon.ply import read_ply, write_ply
from rigcal.recon.stratified import fountain, synthetic as stratified_synthetic
from rigcal.recon.table import read_table
from rigcal.recon.vnl import write_matches
from rigcal.recon.weak import fundamental
from rigcal.recon.weak.synthetic import make_scene, matches_text
from rigcal.targets.detections import (Detections, DetectorInfo, PointSet, TargetInfo,
                                       write_detections)


Edit = Callable[[bytes], bytes]


def line(number: int, text: str) -> Edit:
    """Replaces line `number` (1-based) by `text`."""
    def edit(data: bytes) -> bytes:
        lines = data.decode().split("\n")
        lines[number - 1] = text
        return "\n".join(lines).encode()
    return edit


def replace(old: str, new: str) -> Edit:
    """Replaces the first `old` (which must be there) by `new`."""
    def edit(data: bytes) -> bytes:
        assert old.encode() in data, old
        return data.replace(old.encode(), new.encode(), 1)
    return edit


def append(row: str) -> Edit:
    """`row` added at the end."""
    return lambda data: data + row.encode() + b"\n"


def keep_lines(count: int) -> Edit:
    """The first `count` lines only."""
    return lambda data: b"\n".join(data.split(b"\n")[:count]) + b"\n"


def bad_byte(number: int) -> Edit:
    """A byte that is not UTF-8 at the start of line `number`."""
    def edit(data: bytes) -> bytes:
        lines = data.split(b"\n")
        lines[number - 1] = b"\xff" + lines[number - 1]
        return b"\n".join(lines)
    return edit


def copy(source: Path, folder: Path, edit: Edit | None = None) -> Path:
    """`source` copied into `folder` (same name), edited."""
    target = folder / source.name
    data = source.read_bytes()
    target.write_bytes(edit(data) if edit else data)
    return target


# -------------------------------------------------------- reconstruct --points --

@pytest.fixture(scope="module")
def calibrated(tmp_path_factory) -> dict[str, Path]:
    """A two-camera rig ("left", "right") as a rig file and mrcal models, its matches
    table (6 points, rows 2-7 left, 8-13 right) and a BoofCV stereo.yaml."""
    folder = tmp_path_factory.mktemp("calibrated")
    rig = bench_recon.synthetic_rig(image_size=(320, 240))
    write_rig(folder / "rig.json", rig)
    write_mrcal(rig, folder / "mrcal")
    rng = np.random.default_rng(1)
    points = np.column_stack([rng.uniform(-0.3, 0.3, 6), rng.uniform(-0.2, 0.2, 6),
                              rng.uniform(1.5, 3.0, 6)])
    pixels = np.stack([camera.project_from_rig(points) for camera in rig.cameras])
    write_matches(folder / "matches.vnl", ["left", "right"], [f"p{i}" for i in range(6)],
                  pixels)
    pinhole = {"fx": 500.0, "fy": 502.0, "cx": 160.0, "cy": 120.0, "width": 320,
               "height": 240, "skew": 0.0}
    side = {"pinhole": pinhole, "model": "pinhole_radial_tangential",
            "radial_tangential": {"radial": [-0.3, 0.1], "t1": 0.001, "t2": -0.002}}
    (folder / "stereo.yaml").write_text(yaml.safe_dump({
        "model": "stereo_camera", "left": side, "right": side,
        "rightToLeft": {"rotation": [1, 0, 0, 0, 1, 0, 0, 0, 1], "x": 120.0, "y": 1.0,
                        "z": -1.0}}, sort_keys=False))
    return {"rig": folder / "rig.json", "matches": folder / "matches.vnl",
            "boofcv": folder / "stereo.yaml", "mrcal": folder / "mrcal"}


def test_the_valid_matches_reconstruct(calibrated, tmp_path):
    assert main(["reconstruct", str(calibrated["rig"]), "--points", str(calibrated["matches"]),
                 "-o", str(tmp_path / "out")]) == 0


MATCHES = [
    ("not UTF-8", bad_byte(3), [":3:", "not UTF-8"]),
    ("no header", line(1, "left p9 1 2"), [":1:", "data before the header"]),
    ("header lacks y", line(1, "# camera point x"), [":1:", "header lacks column(s) y"]),
    ("header repeats x", line(1, "# camera point x x y"), [":1:", "names x twice"]),
    ("short row", line(4, "left p2 10"), [":4:", "has 3 fields, the header 4"]),
    ("not a number", line(4, "left p2 1O 20"), [":4:", "field 'x'", "'1O' is not a number"]),
    ("nan", line(5, "left p3 nan 20"), [":5:", "field 'x'", "finite"]),
    ("inf", line(5, "left p3 10 -inf"), [":5:", "field 'y'", "finite"]),
    ("1e308", line(6, "left p4 1e308 20"), [":6:", "field 'x'", "out of range"]),
    ("x given, y missing", line(6, "left p4 10 -"), [":6:", "field 'y'", "both"]),
    ("duplicate", line(3, "left p0 10 20"), [":3:", "camera left, point p0 appears twice",
                                             "first on line 2"]),
    ("camera the rig lacks", line(9, "cam7 p1 10 20"),
     [":9:", "field 'camera'", "no camera named 'cam7'", "0 left, 1 right"]),
    ("camera as name and index", line(9, "0 p1 10 20"), [":9:", "field 'camera'", "again"]),
    ("one camera only", keep_lines(7), ["matches.vnl", "camera 'left' only"]),
    ("no rows", keep_lines(1), ["matches.vnl", "has no rows"]),
    ("every row unobserved", lambda data: b"# camera point x y\nleft p0 - -\nright p0 - -\n",
     ["matches.vnl", "no matches"]),
]


@pytest.mark.parametrize("edit, fragments", [c[1:] for c in MATCHES],
                         ids=[c[0] for c in MATCHES])
def test_bad_matches_tables(calibrated, tmp_path, capsys, edit, fragments):
    matches = copy(calibrated["matches"], tmp_path, edit)
    err = run(capsys, "reconstruct", calibrated["rig"], "--points", matches,
              "-o", tmp_path / "out")
    assert_names(err, str(matches), *fragments)
    assert not (tmp_path / "out").exists()


RECONSTRUCT_OPTIONS = [
    ("cameras unknown", ["--pairs", "a.png", "b.png", "--cameras", "0", "cam7"],
     ["--cameras", "no camera named 'cam7'"]),
    ("cameras twice", ["--pairs", "a.png", "b.png", "--cameras", "left", "0"],
     ["--cameras", "twice"]),
    ("pixel sigma 0", ["--points", "MATCHES", "--pixel-sigma", "0"], ["--pixel-sigma"]),
    ("reprojection gate nan", ["--points", "MATCHES", "--max-reprojection-px", "nan"],
     ["--max-reprojection-px"]),
    ("points and pairs", ["--points", "MATCHES", "--pairs", "a.png", "b.png"],
     ["--pairs", "give one of"]),
    ("points in dense mode", ["--points", "MATCHES", "--mode", "dense"],
     ["--points", "--mode dense"]),
    ("block size even", ["--mode", "dense", "--pairs", "a.png", "a.png", "--block-size", "4"],
     ["--block-size", "odd"]),
    ("image of another size", ["--mode", "dense", "--pairs", "small.png", "b.png"],
     ["small.png", "120x100", "camera 'left'"]),
    ("16-bit image", ["--pairs", "a.png", "deep.png"], ["deep.png", "8-bit"]),
    ("missing image", ["--pairs", "a.png", "absent.png"], ["absent.png", "cannot read"]),
]


@pytest.mark.parametrize("options, fragments", [c[1:] for c in RECONSTRUCT_OPTIONS],
                         ids=[c[0] for c in RECONSTRUCT_OPTIONS])
def test_bad_reconstruct_options(calibrated, tmp_path, capsys, options, fragments):
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (240, 320), dtype=np.uint8)
    for name in ("a.png", "b.png"):
        cv2.imwrite(str(tmp_path / name), image)
    cv2.imwrite(str(tmp_path / "small.png"), image[:100, :120])
    cv2.imwrite(str(tmp_path / "deep.png"), image.astype(np.uint16) * 256)
    options = [str(tmp_path / o) if o.endswith(".png") else
               str(calibrated["matches"]) if o == "MATCHES" else o for o in options]
    err = run(capsys, "reconstruct", calibrated["rig"], *options, "-o", tmp_path / "out")
    assert_names(err, *fragments)
    assert not (tmp_path / "out").exists()


def test_a_bad_last_pair_leaves_no_dense_output(calibrated, tmp_path, capsys):
    """Every image is checked before the first pair's outputs are written (the output
    folder exists already, so it is not removed on failure)."""
    image = np.random.default_rng(0).integers(0, 255, (240, 320), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "good.png"), image)
    cv2.imwrite(str(tmp_path / "small.png"), image[:100, :120])
    (tmp_path / "out").mkdir()
    err = run(capsys, "reconstruct", calibrated["rig"], "--mode", "dense", "--pairs",
              tmp_path / "good.png", tmp_path / "good.png", tmp_path / "good.png",
              tmp_path / "small.png", "-o", tmp_path / "out")
    assert_names(err, str(tmp_path / "small.png"), "120x100")
    assert list((tmp_path / "out").iterdir()) == []


def test_detections_without_common_points_are_refused(calibrated, tmp_path, capsys):
    rig = bench_recon.synthetic_rig(image_size=(320, 240))
    pixels = [c.project_from_rig(np.array([[0.0, 0.0, 1.0], [0.1, 0.0, 1.2]]))
              for c in rig.cameras]
    paths = []
    for camera, ids, xy in zip(rig.cameras, ([0, 1], [5, 6]), pixels):
        paths.append(tmp_path / f"{camera.name}.json")
        write_detections(paths[-1], Detections(
            f"{camera.name}.png", "0" * 64, camera.image_size,
            TargetInfo("chessboard_9x6", "chessboard", "c" * 64), DetectorInfo("test", "1", {}),
            PointSet(np.asarray(ids), xy)))
    err = run(capsys, "reconstruct", calibrated["rig"], "--detections", *paths,
              "-o", tmp_path / "out")
    assert_names(err, "--detections", "no target point is seen by both cameras")
    assert not (tmp_path / "out").exists()


def _calibration(change: Callable[[dict], None]) -> dict:
    """A rigcal-calibration summary (what reconstruct --calibration reads) of the
    calibrated rig, changed."""
    rig = bench_recon.synthetic_rig(image_size=(320, 240))
    cameras = [{"name": camera.name,
                "params_std": {n: 0.3 for n in model_info(camera.model).param_names},
                "cam_from_rig_std": [1e-4] * 6} for camera in rig.cameras]
    document = {"format": "rigcal-calibration", "version": 1, "cameras": cameras}
    change(document)
    return document


def _std(value) -> Callable[[dict], None]:
    return lambda document: document["cameras"][1]["params_std"].__setitem__("fx", value)


CALIBRATIONS = [
    ("huge std", _std(1e300), ["field 'cameras[1].params_std'"]),
    ("std true", _std(True), ["field 'cameras[1].params_std'"]),
    ("huge integer covariance", lambda d: d.__setitem__("covariance", {
        "parameters": [{"block": "intrinsics", "camera": 0, "name": "fx"}],
        "matrix": [[10**400]]}), ["field 'covariance.matrix'"]),
    ("covariance of another camera", lambda d: d.__setitem__("covariance", {
        "parameters": [{"block": "intrinsics", "camera": 2, "name": "fx"}],
        "matrix": [[1.0]]}), ["field 'covariance.parameters[0].camera'"]),
]


@pytest.mark.parametrize("change, fragments", [c[1:] for c in CALIBRATIONS],
                         ids=[c[0] for c in CALIBRATIONS])
def test_bad_calibration_summaries(calibrated, tmp_path, capsys, change, fragments):
    summary = tmp_path / "calibration.json"
    summary.write_text(json.dumps(_calibration(change)))
    err = run(capsys, "reconstruct", calibrated["rig"], "--points", calibrated["matches"],
              "--calibration", summary, "-o", tmp_path / "out")
    assert_names(err, str(summary), *fragments)
    assert not (tmp_path / "out").exists()


BOOFCV = [
    ("not UTF-8", bad_byte(2), [":2:", "not UTF-8"]),
    ("not YAML", replace("model: stereo_camera", "model: [stereo"), ["not valid YAML"]),
    ("radial not numbers", replace("- -0.3", "- a"), ["field 'left.radial_tangential.radial[0]'"]),
    ("rotation not numbers", replace("rotation:\n  - 1", "rotation:\n  - one"),
     ["field 'rightToLeft.rotation[0]'"]),
    ("width not an integer", replace("width: 320", "width: 320.5"),
     ["field 'left.pinhole.width'", "positive integer"]),
    ("focal length 0", replace("fx: 500.0", "fx: 0.0"), ["field 'left.pinhole.fx'"]),
    ("huge baseline", replace("x: 120.0", "x: 1.0e+300"), ["field 'rightToLeft.x'"]),
    ("missing t2", replace("t2: -0.002", "t3: -0.002"),
     ["field 'left.radial_tangential.t2'", "missing"]),
]


@pytest.mark.parametrize("edit, fragments", [c[1:] for c in BOOFCV], ids=[c[0] for c in BOOFCV])
def test_bad_boofcv_files(calibrated, tmp_path, capsys, edit, fragments):
    stereo = copy(calibrated["boofcv"], tmp_path, edit)
    err = run(capsys, "reconstruct", stereo, "--points", calibrated["matches"],
              "--cameras", "left", "right", "-o", tmp_path / "out")
    assert_names(err, str(stereo), *fragments)
    assert not (tmp_path / "out").exists()


CAMERAMODELS = [
    ("not UTF-8", bad_byte(3), [":3:", "not UTF-8"]),
    ("not a model", lambda data: b"{'lensmodel': }", ["not a readable mrcal .cameramodel"]),
    ("negative focal length", replace("'intrinsics': [ 20", "'intrinsics': [ -20"),
     ["field 'intrinsics[0]'"]),
    ("huge distortion", replace("-0.25,", "-1e308,"), ["field 'intrinsics[4]'", "1e+09"]),
    ("far translation", replace("-0.12,", "1e300,"), ["field 'extrinsics'"]),
]


@pytest.mark.parametrize("edit, fragments", [c[1:] for c in CAMERAMODELS],
                         ids=[c[0] for c in CAMERAMODELS])
def test_bad_cameramodels(calibrated, tmp_path, capsys, edit, fragments):
    first, second = sorted(calibrated["mrcal"].glob("*.cameramodel"))
    bad = copy(second, tmp_path, edit)
    err = run(capsys, "reconstruct", first, bad, "--points", calibrated["matches"],
              "--cameras", "0", "1", "-o", tmp_path / "out")
    assert_names(err, str(bad), *fragments)
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------ weak-calibrate / upgrade --

@pytest.fixture(scope="module")
def weak(tmp_path_factory) -> dict[str, Path]:
    """Matches of a synthetic weak rig (3 positions x 2 cameras x 30 points; line 2 is
    position 0, camera 0, point 0) and its weak rig file (rigcal weak-calibrate)."""
    folder = tmp_path_factory.mktemp("weak")
    (folder / "m.vnl").write_text(matches_text(make_scene(positions=3, points=30,
                                                          noise_px=0.1, seed=1)))
    assert main(["weak-calibrate", str(folder / "m.vnl"), "--image-size", "640", "480",
                 "-o", str(folder / "weak.json")]) == 0
    return {"matches": folder / "m.vnl", "weak": folder / "weak.json"}


def _rows(xy0: Callable[[int], tuple[float, float]], count: int = 20) -> Edit:
    """`count` matches at position 0, camera 0 at xy0(i), camera 1 spread out."""
    rows = ["# position camera point x y"]
    for i in range(count):
        rows += [f"0 0 {i} {xy0(i)[0]} {xy0(i)[1]}", f"0 1 {i} {37 * i % 600} {53 * i % 400}"]
    return lambda data: ("\n".join(rows) + "\n").encode()


WEAK_MATCHES = [
    ("not UTF-8", bad_byte(4), [":4:", "not UTF-8"]),
    ("camera 2", line(3, "0 2 1 10 20"), [":3:", "field 'camera'", "camera 0 or 1"]),
    ("negative position", line(3, "-1 0 1 10 20"), [":3:", "field 'position'", ">= 0"]),
    ("point not an integer", line(3, "0 0 1.5 10 20"), [":3:", "field 'point'", "integer"]),
    ("y nan", line(3, "0 0 1 10 nan"), [":3:", "field 'y'", "finite"]),
    ("x 1e308", line(3, "0 0 1 1e308 20"), [":3:", "field 'x'", "out of range"]),
    ("duplicate", line(3, "0 0 0 10 20"), [":3:", "position 0, camera 0, point 0 appears "
                                           "twice", "first on line 2"]),
    ("truncated row", line(3, "0 0 1 10"), [":3:", "has 4 fields"]),
    ("too few matches", _rows(lambda i: (17 * i % 600, 29 * i % 400), count=6),
     ["m.vnl", "only 6 matches", "(need 8)"]),
    ("repeated points", _rows(lambda i: (5.0 + i % 3, 7.0 * (i % 2))),
     ["m.vnl", "only 6 distinct points in the first image"]),
    ("collinear points", _rows(lambda i: (10.0 * i, 3.0 * i)), ["m.vnl", "on one line"]),
]


@pytest.mark.parametrize("edit, fragments", [c[1:] for c in WEAK_MATCHES],
                         ids=[c[0] for c in WEAK_MATCHES])
def test_bad_weak_matches(weak, tmp_path, capsys, edit, fragments):
    matches = copy(weak["matches"], tmp_path, edit)
    err = run(capsys, "weak-calibrate", matches, "--image-size", "640", "480",
              "-o", tmp_path / "w.json")
    assert_names(err, *fragments)
    assert not (tmp_path / "w.json").exists()


WEAK_OPTIONS = [
    ("zero width", ["--image-size", "0", "480"], ["--image-size", "0x480"]),
    ("negative height", ["--image-size", "640", "-480"], ["--image-size"]),
    ("huge size", ["--image-size", "1000000", "480"], ["--image-size", "larger"]),
    ("threshold 0", ["--image-size", "640", "480", "--threshold", "0"], ["--threshold"]),
    ("threshold nan", ["--image-size", "640", "480", "--threshold", "nan"], ["--threshold"]),
]


@pytest.mark.parametrize("options, fragments", [c[1:] for c in WEAK_OPTIONS],
                         ids=[c[0] for c in WEAK_OPTIONS])
def test_bad_weak_calibrate_options(weak, tmp_path, capsys, options, fragments):
    err = run(capsys, "weak-calibrate", weak["matches"], *options, "-o", tmp_path / "w.json")
    assert_names(err, *fragments)
    assert not (tmp_path / "w.json").exists()


def _json(change: Callable[[dict], None]) -> Edit:
    def edit(data: bytes) -> bytes:
        document = json.loads(data)
        change(document)
        return json.dumps(document).encode()
    return edit


def _set(key: str, value) -> Edit:
    return _json(lambda document: document.__setitem__(key, value))


WEAK_RIGS = [
    ("not UTF-8", bad_byte(5), [":5:", "not UTF-8"]),
    ("not JSON", lambda data: data[:100], ["not valid JSON"]),
    ("other format", _set("format", "rigcal-rig"), ["field 'format'"]),
    ("version 99", _set("version", 99), ["field 'version'", "version 99 is not supported"]),
    ("F 2x2", _set("F", [[1, 0], [0, 1]]), ["field 'F'", "3x3"]),
    ("F rank 3", _set("F", [[1, 0, 0], [0, 1, 0], [0, 0, 1]]), ["field 'F'", "rank 2"]),
    ("F zero", _set("F", [[0] * 3] * 3), ["field 'F'", "rank 2"]),
    ("F infinite", lambda data: re.sub(rb'("F": \[\s*\[\s*)[-+.e0-9]+', rb"\g<1>1e400", data,
                                       count=1), ["field 'F'", "finite"]),
    ("F true", _json(lambda d: d["F"][0].__setitem__(0, True)), ["field 'F'", "finite numbers"]),
    ("image size 0", _set("image_size", [[0, 480], [640, 480]]), ["field 'image_size[0]'"]),
    ("image size strings", _set("image_size", [["640", "480"], [640, 480]]),
     ["field 'image_size[0]'", "integers"]),
    ("P 3x3", _json(lambda d: d.__setitem__("P", [row[:3] for row in d["P"][0]])),
     ["field 'P'", "2x3x4"]),
    ("P missing", _json(lambda d: d.pop("P")), ["field 'P'", "missing"]),
    ("P rank 2", _json(lambda d: d["P"][0].__setitem__(2, d["P"][0][1])),
     ["field 'P[0]'", "rank 3"]),
    ("P not of F", _json(lambda d: d["P"][1][0].__setitem__(3, d["P"][1][0][3] + 0.5)),
     ["field 'P'", "epipolar geometry F"]),
]


@pytest.mark.parametrize("edit, fragments", [c[1:] for c in WEAK_RIGS],
                         ids=[c[0] for c in WEAK_RIGS])
def test_bad_weak_rig_files(weak, tmp_path, capsys, edit, fragments):
    rig = copy(weak["weak"], tmp_path, edit)
    err = run(capsys, "upgrade", weak["matches"], "--weak", rig, "-o", tmp_path / "out")
    assert_names(err, str(rig), *fragments)
    assert not (tmp_path / "out").exists()


UPGRADE_OPTIONS = [
    ("length not ids", ["--length", "a", "b", "0.3"], ["--length", "point ids"]),
    ("length one point", ["--length", "5", "5", "0.3"], ["--length", "different"]),
    ("length zero", ["--length", "0", "5", "0"], ["--length", "positive"]),
    ("length unknown point", ["--length", "0", "999", "0.3"], ["--length", "point 999"]),
    ("image size 0", ["--image-size", "0", "5"], ["--image-size"]),
]


@pytest.mark.parametrize("options, fragments", [c[1:] for c in UPGRADE_OPTIONS],
                         ids=[c[0] for c in UPGRADE_OPTIONS])
def test_bad_upgrade_options(weak, tmp_path, capsys, options, fragments):
    err = run(capsys, "upgrade", weak["matches"], "--weak", weak["weak"], *options,
              "-o", tmp_path / "out")
    assert_names(err, *fragments)
    assert not (tmp_path / "out").exists()


def test_a_position_without_stereo_matches_is_named(weak, tmp_path, capsys):
    rows = weak["matches"].read_text().splitlines()
    matches = tmp_path / "m.vnl"
    matches.write_text("\n".join(r for r in rows if not r.startswith("1 1 ")) + "\n")
    err = run(capsys, "upgrade", matches, "--weak", weak["weak"], "-o", tmp_path / "out")
    assert_names(err, str(matches), "position 1 has no point seen by both cameras")
    assert not (tmp_path / "out").exists()


def _image_folder(folder: Path, sizes: dict[str, tuple[int, int]]) -> Path:
    """folder/cam0, cam1 with a noise image per 'camN/NAME.png': (W, H)."""
    rng = np.random.default_rng(0)
    for name, (width, height) in sizes.items():
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(folder / name), rng.integers(0, 255, (height, width), dtype=np.uint8))
    return folder


IMAGE_FOLDERS = [
    ("unpaired image", {"cam0/p0.png": (64, 48), "cam1/p0.png": (64, 48),
                        "cam0/p1.png": (64, 48), "cam1/p1.png": (64, 48),
                        "cam0/p2.png": (64, 48)}, ["cam0/p2.png", "no partner in cam1/"]),
    ("two images of a position", {"cam0/p0.png": (64, 48), "cam0/p0.jpg": (64, 48),
                                  "cam1/p0.png": (64, 48)}, ["cam0", "two images of position"]),
    ("sizes differ", {"cam0/p0.png": (64, 48), "cam1/p0.png": (64, 48),
                      "cam0/p1.png": (80, 48), "cam1/p1.png": (64, 48)},
     ["cam0/p1.png", "80x48"]),
    ("one position", {"cam0/p0.png": (64, 48), "cam1/p0.png": (64, 48)}, [">= 2 positions"]),
    ("not the image size", {"cam0/p0.png": (64, 48), "cam1/p0.png": (64, 48),
                            "cam0/p1.png": (64, 48), "cam1/p1.png": (64, 48)},
     ["--image-size", "64x48"]),
]


@pytest.mark.parametrize("sizes, fragments", [c[1:] for c in IMAGE_FOLDERS],
                         ids=[c[0] for c in IMAGE_FOLDERS])
def test_bad_image_folders(tmp_path, capsys, sizes, fragments):
    folder = _image_folder(tmp_path / "images", sizes)
    err = run(capsys, "weak-calibrate", folder, "--image-size", "640", "480",
              "-o", tmp_path / "w.json")
    assert_names(err, *fragments)
    assert not (tmp_path / "w.json").exists()


SPREAD = np.random.default_rng(5).uniform(0, 600, (20, 2))
DEGENERATE = [
    ("coincident", np.full((20, 2), 5.0), SPREAD, "coincide|distinct"),
    ("collinear", np.column_stack([np.arange(20.0), 2 * np.arange(20.0)]), SPREAD, "one line"),
    ("three distinct", np.repeat(SPREAD[:3], 7, axis=0)[:20], SPREAD, "only 3 distinct"),
    ("seven matches", SPREAD[:7], SPREAD[7:14], "needs at least 8"),
]


@pytest.mark.parametrize("method", ["linear", "lmeds", "ransac"])
@pytest.mark.parametrize("x0, x1, message", [c[1:] for c in DEGENERATE],
                         ids=[c[0] for c in DEGENERATE])
def test_degenerate_matches_are_refused_before_the_solver(method, x0, x1, message):
    """No LinAlgError and no rank-1 'F': the reason, as an InputError."""
    with pytest.raises(InputError, match=message):
        fundamental.estimate_fundamental(x0, x1, method=method)


@pytest.mark.parametrize("method", ["lmeds", "ransac"])
def test_degenerate_samples_are_skipped(method):
    """Most matches at one point: the samples drawn from them have no F (their
    normalization divides by zero); the estimate refuses or succeeds, never crashes."""
    x0 = np.vstack([np.full((12, 2), 5.0), SPREAD[:9]])
    x1 = np.vstack([np.full((12, 2), 9.0), SPREAD[9:18]])
    try:
        F = fundamental.estimate_fundamental(x0, x1, method=method).F
    except InputError:
        return
    assert np.linalg.matrix_rank(F) == 2


# ----------------------------------------------------------------- stratify --

@pytest.fixture(scope="module")
def stratified(tmp_path_factory) -> dict[str, Path]:
    """`rigcal stratify` inputs of a small synthetic scene (3 views; tracks line 2 is
    view 0, point p0), and an anchors table of 6 clean tracks."""
    scene = stratified_synthetic.urban_scene(stratified_synthetic.SceneOptions(
        views=3, facade_points=12, seed=4))
    folder = tmp_path_factory.mktemp("stratify")
    paths = stratified_synthetic.write_inputs(scene, folder)
    clean = np.flatnonzero(~scene.outlier_tracks)[:6]
    paths["anchors"] = folder / "anchors.vnl"
    paths["anchors"].write_text("# point X Y Z\n" + "".join(
        f"p{i} {x!r} {y!r} {z!r}\n" for i, (x, y, z) in zip(clean, scene.points[clean])))
    return paths


def stratify_argv(paths: dict[str, Path], output: Path, *options) -> list:
    anchors = ["--anchors", paths["anchors"]] if "anchors" in paths else []
    orthogonal = ["--orthogonal", paths["orthogonal"]] if "orthogonal" in paths else []
    return ["stratify", paths["tracks"], "--segments", paths["segments"], "--directions",
            paths["directions"], *orthogonal, *anchors, "--max-draws", "20", "-o", output,
            *options]


def _all_tracks(xy: Callable[[float, float], tuple[float, float]]) -> Edit:
    """Every track row's x y replaced by xy(x, y)."""
    def edit(data: bytes) -> bytes:
        rows = data.decode().strip().split("\n")
        moved = [" ".join(r.split()[:2] + [str(v) for v in xy(*map(float, r.split()[2:]))])
                 for r in rows[1:]]
        return ("\n".join(rows[:1] + moved) + "\n").encode()
    return edit


def _anchors(xyz: Callable[[int], tuple[float, float, float]], count: int = 6) -> Edit:
    def edit(data: bytes) -> bytes:
        rows = data.decode().strip().split("\n")
        labels = [r.split()[0] for r in rows[1:count + 1]]
        return ("# point X Y Z\n" + "".join(f"{label} {' '.join(map(str, xyz(k)))}\n"
                                            for k, label in enumerate(labels))).encode()
    return edit


STRATIFY = [
    ("tracks not UTF-8", "tracks", bad_byte(7), [":7:", "not UTF-8"]),
    ("tracks view gap", "tracks", line(2, "7 p0 10 20"),
     [":2:", "field 'view'", "views must be 0..V-1"]),
    ("tracks huge view", "tracks", line(2, "2000000000 p0 10 20"), [":2:", "field 'view'"]),
    ("tracks duplicate", "tracks", line(3, "0 p0 10 20"), [":3:", "view 0, point p0"]),
    ("tracks x inf", "tracks", line(3, "0 p1 inf 20"), [":3:", "field 'x'"]),
    ("tracks coincide", "tracks", _all_tracks(lambda x, y: (5.0, 5.0)),
     ["views 0 and 1", "only 1 distinct points"]),
    ("tracks collinear", "tracks", _all_tracks(lambda x, y: (x, x)), ["on one line"]),
    ("segment in no view", "segments", line(2, "3 L0 1 2 30 40"),
     [":2:", "field 'view'", "views 0..2"]),
    ("segment of zero length", "segments", line(2, "0 L0 10 20 10 20"),
     [":2:", "zero length"]),
    ("segment twice", "segments", line(3, "0 L0 1 2 30 40"), [":3:", "view 0, line L0"]),
    ("segment 1e308", "segments", line(2, "0 L0 1e308 2 30 40"), [":2:", "field 'x0'"]),
    ("direction twice", "directions", line(3, "L0 A-y"), [":3:", "line L0 appears twice"]),
    ("direction of no segment", "directions", line(2, "L99 A-x"),
     [":2:", "field 'line'", "no segment"]),
    ("orthogonal to itself", "orthogonal", line(2, "A-x A-x"),
     [":2:", "orthogonal to itself"]),
    ("orthogonal pair twice", "orthogonal", append("A-y A-x"), ["appears twice",
                                                                "first on line 2"]),
    ("anchor not a track", "anchors", line(2, "nowhere 1 2 3"),
     [":2:", "field 'point'", "not in the tracks"]),
    ("anchor twice", "anchors", lambda data: data + data.split(b"\n")[1] + b"\n",
     [":8:", "point p", "appears twice", "first on line 2"]),
    ("two anchors", "anchors", keep_lines(3), ["has 2 anchors", ">= 5"]),
    ("anchors coincide", "anchors", _anchors(lambda k: (1.0, 2.0, 3.0)), ["coincide"]),
    ("anchors coplanar", "anchors", _anchors(lambda k: (k, k * k, 0.0)), ["one plane"]),
]


@pytest.mark.parametrize("which, edit, fragments", [c[1:] for c in STRATIFY],
                         ids=[c[0] for c in STRATIFY])
def test_bad_stratify_tables(stratified, tmp_path, capsys, which, edit, fragments):
    paths = dict(stratified, **{which: copy(stratified[which], tmp_path, edit)})
    if which != "anchors":
        paths.pop("anchors")
    err = run(capsys, *stratify_argv(paths, tmp_path / "out"))
    assert_names(err, str(paths[which]), *fragments)
    assert not (tmp_path / "out").exists()


STRATIFY_OPTIONS = [
    ("sigma negative", ["--covariance", "--sigma-px", "-1"], ["--sigma-px"]),
    ("seed negative", ["--seed", "-1"], ["--seed"]),
    ("length zero", ["--length", "p0", "p1", "0"], ["--length", "positive"]),
    ("draws zero", ["--max-draws", "0"], ["--max-draws"]),
    ("outlier fraction 1.5", ["--outlier-fraction", "1.5"], ["--outlier-fraction"]),
    ("min block tracks 0", ["--min-block-tracks", "0"], ["--min-block-tracks"]),
]


@pytest.mark.parametrize("options, fragments", [c[1:] for c in STRATIFY_OPTIONS],
                         ids=[c[0] for c in STRATIFY_OPTIONS])
def test_bad_stratify_options(stratified, tmp_path, capsys, options, fragments):
    err = run(capsys, *stratify_argv(stratified, tmp_path / "out", *options))
    assert_names(err, *fragments)
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------- PLY, .camera, tables --

@pytest.fixture(scope="module")
def clouds(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("ply")
    points = np.random.default_rng(2).uniform(-1, 1, (5, 3))
    write_ply(folder / "binary.ply", points, colours=np.full((5, 3), 7, np.uint8))
    write_ply(folder / "ascii.ply", points, binary=False)
    return {"binary": folder / "binary.ply", "ascii": folder / "ascii.ply"}


PLY = [
    ("truncated body", "binary", lambda data: data[:-4], "truncated"),
    ("nan vertex", "binary", lambda data: data[:-15] + b"\x00\x00\xc0\x7f" + data[-11:],
     "not finite"),
    ("no end_header", "ascii", replace("end_header", "end_head"), "not a PLY"),
    ("big-endian", "ascii", replace("format ascii", "format binary_big_endian"),
     "unsupported format"),
    ("header not ASCII", "ascii", replace("comment rigcal", "comment \xe9"), "not ASCII"),
    ("double properties", "ascii", replace("float x", "double x"), "unsupported vertex"),
    ("vertex count", "ascii", replace("element vertex 5", "element vertex 6"), "6"),
    ("count not a number", "ascii", replace("element vertex 5", "element vertex five"),
     "element vertex COUNT"),
    ("ascii nan", "ascii", lambda data: data.rstrip(b"\n").rsplit(b"\n", 1)[0] + b"\nnan 0 0\n",
     "field 'x'"),
]


@pytest.mark.parametrize("which, edit, message", [c[1:] for c in PLY], ids=[c[0] for c in PLY])
def test_bad_ply_files(clouds, tmp_path, which, edit, message):
    path = copy(clouds[which], tmp_path, edit)
    with pytest.raises(FileFormatError, match=message) as info:
        read_ply(path)
    assert info.value.source == str(path)


def test_ply_round_trip_still_reads(clouds):
    assert read_ply(clouds["binary"])[1].shape == (5, 3)
    assert read_ply(clouds["ascii"])[0].shape == (5, 3)


STRECHA_CAMERA = "2759.48 0 1520.69\n0 2764.16 1006.81\n0 0 1\n0 0 0\n" \
                 "1 0 0\n0 1 0\n0 0 1\n-7.2 -7.5 0.2\n3072 2048\n"


@pytest.mark.parametrize("text, fragments", [
    (STRECHA_CAMERA.replace("1006.81", "nan"), [":2:", "field 'number 6'", "finite"]),
    (STRECHA_CAMERA.replace("\n3072 2048\n", "\n3072\n"), ["has 25 numbers, expected 26"]),
    (STRECHA_CAMERA + "7\n", [":10:", "more than 26"]),
    (STRECHA_CAMERA.replace("0 0 0\n", "0 0 x\n"), [":4:", "'x' is not a number"]),
], ids=["nan", "truncated", "one more", "not a number"])
def test_bad_strecha_camera_files(tmp_path, text, fragments):
    folder = tmp_path / fountain.FOLDER / "gt_dense_cameras"
    folder.mkdir(parents=True)
    (folder / "0000.png.camera").write_text(text)
    with pytest.raises(FileFormatError) as info:
        fountain.load_ground_truth(tmp_path)
    assert_names(str(info.value), "0000.png.camera", *fragments)


def test_headerless_tables_name_line_and_column(tmp_path):
    path = tmp_path / "house.p3d"
    path.write_text("1 2 3\n4 5\n")
    with pytest.raises(FileFormatError, match=r"house.p3d:2: has 2 fields, the format 3"):
        read_table(path, ["X", "Y", "Z"], header=False)
    path.write_text("\ufeff# a b\n1 2\n\n3 x\n")
    table = read_table(path, ["a", "b"])
    with pytest.raises(FileFormatError, match=r"house.p3d:4: field 'b': 'x' is not a number"):
        [table.number(row, "b") for row in table]
