"""Bad inputs of the targets layer: detection files, images, target specs (rigcal's and
Kalibr's), CamCal set-up and .pt files.  Each row: a short id, how the bad file differs
from a valid one made by rigcal's own writers, and the fragments the message must hold
(the file and the field or line).  Commands run in-process: exit 2, the message, no
traceback, no output left behind."""
from __future__ import annotations

import json
import struct
import zlib

import cv2
import numpy as np
import pytest

from rigcal.app.cli import main
from rigcal.errors import FileFormatError, InputError
from rigcal.targets import detections as det
from rigcal.targets.camcal_pt import read_camcal_pt
from rigcal.targets.images import read_image
from rigcal.targets.specs.loader import format_spec, load_spec, resolve_spec


def run(argv, capsys) -> tuple[int, str]:
    """Exit code and stderr of `rigcal argv`, in-process."""
    code = main([str(a) for a in argv])
    return code, capsys.readouterr().err


# ----------------------------------------------------------------------------- detections

def valid_detections_text() -> str:
    points = det.PointSet(np.array([0, 5]), np.array([[1.0, 2.0], [30.0, 40.0]]),
                          refined=np.array([True, False]),
                          ellipses=np.array([[1.0, 2.0, 3.0, 4.0, 0.1]] * 2),
                          covariances=np.array([np.eye(2)] * 2))
    detections = det.Detections("a.png", "0" * 64, (64, 48),
                                det.TargetInfo("g", "diskgrid", "1" * 64),
                                det.DetectorInfo("disks", "1", {}), points)
    return json.dumps(det.detections_json(detections))


BAD_DETECTIONS = [
    # (id, (old, new) text replacement in the valid file, expected message fragment)
    ("huge-integer-id", ('"id": 0', '"id": 1' + "0" * 40), "field 'points[0].id'"),
    ("float-id", ('"id": 0', '"id": 1e40'), "field 'points[0].id': must be an integer"),
    ("negative-id", ('"id": 0', '"id": -1'), "field 'points[0].id'"),
    ("huge-x", ('"x": 1.0', '"x": 1' + "0" * 400), "field 'points[0].x'"),
    ("infinite-x", ('"x": 1.0', '"x": 1e400'), "field 'points[0].x'"),
    ("nan-constant", ('"x": 1.0', '"x": NaN'), "NaN is not a JSON number"),
    ("refined-string", ('"refined": true', '"refined": "yes"'), "field 'points[0].refined'"),
    ("ellipse-string", ('"ellipse": [1.0', '"ellipse": ["a"'), "field 'points[0].ellipse'"),
    ("ellipse-ragged", ('"ellipse": [1.0', '"ellipse": [[1.0]'), "field 'points[0].ellipse'"),
    ("ellipse-zero-axis", ('"ellipse": [1.0, 2.0, 3.0', '"ellipse": [1.0, 2.0, 0.0'),
     "semi-axes"),
    ("covariance-ragged", ('"covariance": [[1.0, 0.0]', '"covariance": [[1.0]'),
     "field 'points[0].covariance'"),
    ("covariance-asymmetric", ('"covariance": [[1.0, 0.0]', '"covariance": [[1.0, 0.5]'),
     "symmetric"),
    ("covariance-indefinite", ('"covariance": [[1.0, 0.0], [0.0, 1.0]]',
                               '"covariance": [[1.0, 2.0], [2.0, 1.0]]'), "semi-definite"),
    ("covariance-some-points", ('"covariance": [[1.0, 0.0], [0.0, 1.0]]}', '"z": 0}'),
     "some points only"),
    ("absurd-image-size", ('"image_size": [64, 48]', '"image_size": [1000000000, 48]'),
     "field 'image_size'"),
    ("outside-image", ('"x": 30.0', '"x": 64.0'), "outside the 64x48 image"),
]


@pytest.mark.parametrize("old_new, fragment", [r[1:] for r in BAD_DETECTIONS],
                         ids=[r[0] for r in BAD_DETECTIONS])
def test_bad_detection_files_name_file_and_field(tmp_path, old_new, fragment):
    text = valid_detections_text()
    assert old_new[0] in text
    path = tmp_path / "view.json"
    path.write_text(text.replace(old_new[0], old_new[1], 1))
    with pytest.raises(FileFormatError) as info:
        det.read_detections(path)
    assert str(path) in str(info.value) and fragment in str(info.value)


def test_detection_file_not_utf8_names_the_line(tmp_path):
    path = tmp_path / "view.json"
    path.write_bytes(valid_detections_text().encode().replace(b'"a.png"', b'"a\xff.png"'))
    with pytest.raises(FileFormatError, match=r"view\.json:1: is not UTF-8"):
        det.read_detections(path)


def test_valid_detection_file_reads(tmp_path):
    path = tmp_path / "view.json"
    path.write_text(valid_detections_text())
    points = det.read_detections(path).points
    assert points.covariances.shape == (2, 2, 2) and points.ellipses.shape == (2, 5)


# ----------------------------------------------------------------------------- images

def _png_claiming(width: int, height: int) -> bytes:
    """A PNG whose header claims width x height pixels (its data is a few bytes)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0,
                                                             0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b""))


def _encoded(suffix: str, image: np.ndarray) -> bytes:
    ok, data = cv2.imencode(suffix, image)
    assert ok
    return data.tobytes()


GREY = np.tile(np.arange(64, dtype=np.uint8) * 4, (48, 1))

BAD_IMAGES = [
    # (id, file name, bytes, expected message fragment)
    ("header-100000-squared", "big.png", _png_claiming(100_000, 100_000), "100000x100000"),
    ("header-30000-squared", "large.png", _png_claiming(30_000, 30_000), "30000x30000"),
    ("truncated-png", "cut.png", _encoded(".png", GREY)[:60], "not an image"),
    ("empty-file", "empty.png", b"", "not an image"),
    ("text-file", "notes.png", b"not an image at all\n" * 10, "not an image"),
    ("tiny-image", "tiny.png", _encoded(".png", GREY[:4, :4]), "4x4 pixels"),
    ("float-tiff", "float.tif", _encoded(".tiff", GREY.astype(np.float32)), "32-bit float"),
    ("jpeg-header-huge", "big.jpg", _encoded(".jpg", GREY)[:2] + b"\xff\xc0\x00\x11\x08"
     + struct.pack(">HH", 60000, 60000) + b"\x01" * 12, "60000x60000"),
]


@pytest.mark.parametrize("name, data, fragment", [r[1:] for r in BAD_IMAGES],
                         ids=[r[0] for r in BAD_IMAGES])
def test_bad_images_are_refused_by_the_reader(tmp_path, name, data, fragment):
    path = tmp_path / name
    path.write_bytes(data)
    for grey in (True, False):
        with pytest.raises(InputError) as info:
            read_image(path, grey=grey)
        assert str(path) in str(info.value) and fragment in str(info.value)


@pytest.mark.parametrize("name, data, fragment", [r[1:] for r in BAD_IMAGES],
                         ids=[r[0] for r in BAD_IMAGES])
def test_detect_reports_bad_images_and_exits_2(tmp_path, capsys, name, data, fragment):
    images, out = tmp_path / "images", tmp_path / "out"
    images.mkdir()
    (images / name).write_bytes(data)
    code, err = run(["detect", images, "--target", "chessboard_9x6", "-o", out], capsys)
    assert code == 2 and "Traceback" not in err
    assert f"{name}: unreadable" in err and fragment in err
    assert not out.exists()


def test_image_reader_normalises_what_it_accepts(tmp_path):
    colour = np.dstack([GREY, GREY, GREY, np.full_like(GREY, 255)])
    cases = {"grey16.png": (GREY.astype(np.uint16) * 257, (48, 64), np.uint16),
             "bgra.png": (colour, (48, 64, 3), np.uint8)}
    for name, (image, shape, dtype) in cases.items():
        cv2.imwrite(str(tmp_path / name), image)
        raw = read_image(tmp_path / name, grey=False)
        assert raw.shape == shape and raw.dtype == dtype, name
        assert read_image(tmp_path / name).shape == (48, 64)
    with pytest.raises(InputError, match="cannot read the image"):
        read_image(tmp_path)


# ----------------------------------------------------------------------------- specs

BAD_SPECS = [
    # (id, YAML text, expected message fragment: file name, line, field)
    ("not-utf8", b"kind: chessboard\nname: \xff\n", "spec.yaml:2: is not UTF-8"),
    ("yaml-syntax", b"kind: chessboard\ncols: [3\n", "spec.yaml:3: not valid YAML"),
    ("kind-a-list", b"kind: [1, 2]\n", "spec.yaml:1: field 'kind'"),
    ("no-kind", b"cols: 3\n", "field 'target_type': missing"),
    ("unknown-kind", b"kind: hexgrid\n", "unknown target kind 'hexgrid'"),
    ("units-a-list", b"kind: chessboard\nunits: [m]\n", "spec.yaml:2: field 'units'"),
    ("count-huge", b"kind: chessboard\ncols: 1000000000\n", "spec.yaml:2: field 'cols'"),
    ("count-huge-integer", b"kind: chessboard\nrows: 1" + b"0" * 400 + b"\n",
     "spec.yaml:2: field 'rows'"),
    ("count-negative", b"kind: diskgrid\nrows: -3\n", "spec.yaml:2: field 'rows'"),
    ("zero-size-board", b"kind: chessboard\nsquareSize: 0\n",
     "spec.yaml:2: field 'squareSize'"),
    ("size-nan", b"kind: diskgrid\nspacing: .nan\n", "spec.yaml:2: field 'spacing'"),
    ("size-inf", b"kind: aprilgrid\ntagSize: .inf\n", "spec.yaml:2: field 'tagSize'"),
    ("size-absurd", b"kind: chessboard\nsquareSize: 5000\n", "not a target's size"),
    ("size-mm-in-m", b"kind: chessboard\nunits: mm\nsquareSize: 1.0e-6\n",
     "spec.yaml:3: field 'squareSize'"),
    ("size-text", b"kind: chessboard\nsquareSize: 1e-3\n", "text, not a number"),
    ("margin-negative", b"kind: chessboard\nmargin: -1\n", "spec.yaml:2: field 'margin'"),
    ("flag-a-string", b"kind: diskgrid\norientationMarker: 'yes'\n",
     "field 'orientationMarker'"),
    ("two-unknown-fields", b"kind: chessboard\nfoo: 1\nbar: 2\n",
     "spec.yaml:2: field 'foo': unknown fields foo, bar"),
    ("key-given-twice", b"kind: chessboard\ncols: 5\ncols: 7\n",
     "spec.yaml:3: field 'cols': given twice"),
    ("integer-key", b"kind: chessboard\n1: 2\n", "field names must be strings"),
    ("not-a-mapping", b"- 1\n- 2\n", "must be a YAML mapping"),
    ("empty", b"", "must be a YAML mapping"),
    ("other-format", b"format: other\nkind: chessboard\n", "spec.yaml:1: field 'format'"),
    ("version-true", b"kind: chessboard\nversion: true\n", "field 'version'"),
    ("too-many-tags", b"kind: aprilgrid\ntagCols: 30\ntagRows: 30\n", "field 'tagCols'"),
    ("kalibr-missing-size", b"target_type: 'aprilgrid'\ntagCols: 6\ntagRows: 6\n"
     b"tagSpacing: 0.3\n", "field 'tagSize': required field is missing"),
    ("kalibr-checkerboard-missing-spacing", b"target_type: 'checkerboard'\ntargetCols: 6\n"
     b"targetRows: 7\ncolSpacingMeters: 0.06\n", "'rowSpacingMeters'"),
    ("kalibr-rectangular", b"target_type: 'checkerboard'\ntargetCols: 6\ntargetRows: 7\n"
     b"rowSpacingMeters: 0.06\ncolSpacingMeters: 0.05\n", "field 'colSpacingMeters'"),
    ("camcal-setup-missing", b"kind: camcal_setup\nfile: missing.ex\n",
     "spec.yaml:2: field 'file'"),
]


@pytest.mark.parametrize("text, fragment", [r[1:] for r in BAD_SPECS],
                         ids=[r[0] for r in BAD_SPECS])
def test_bad_specs_exit_2_naming_file_line_and_field(tmp_path, capsys, text, fragment):
    path = tmp_path / "spec.yaml"
    path.write_bytes(text)
    with pytest.raises(InputError) as info:
        load_spec(path)
    assert str(path) in str(info.value) and fragment in str(info.value)
    out = tmp_path / "board.svg"
    code, err = run(["target", "print", path, "-o", out], capsys)
    assert code == 2 and "Traceback" not in err and fragment in err
    assert not out.exists()


def test_kalibr_files_may_carry_fields_rigcal_ignores(tmp_path):
    path = tmp_path / "aprilgrid.yaml"
    path.write_text("target_type: 'aprilgrid'\ntagCols: 6\ntagRows: 6\ntagSize: 0.088\n"
                    "tagSpacing: 0.3\ncodeOffset: 0\n")
    assert load_spec(path).tagSize == 0.088


def test_every_builtin_spec_still_round_trips(tmp_path):
    for name in ("aprilgrid_6x6", "chessboard_9x6", "diskgrid_7x6", "camcal_planes_7x6"):
        path = tmp_path / f"{name}.yaml"
        path.write_text(format_spec(resolve_spec(name)))
        assert load_spec(path) == resolve_spec(name)


# ----------------------------------------------------------------------------- CamCal files

BAD_SETUPS = [
    # (id, set-up file text, expected fragment: file name and line)
    ("negative-header", "0 -1 1 1\n1\n0 0 0\n", "setup.ex:1: header"),
    ("huge-header", "0 1e300 1 1\n1\n0 0 0\n", "setup.ex:1: header"),
    ("huge-coordinate", "0 0 0 0\n1\n1e300 0 0\n", "setup.ex:3: feature 1"),
    ("nan-coordinate", "0 0 0 0\n1\nnan 0 0\n", "setup.ex:3: feature 1"),
    ("duplicate-feature", "0 0 0 0\n1\n0 0 0\n2\n1 0 0\n3\n0 0 0\n",
     "setup.ex:7: feature 3 is at the same place as feature 1"),
    ("zero-axes", "1 0 0 0\n1\n0 0 0\n0 0 0\n0 0 0\n", "setup.ex:2: circle 1"),
]


@pytest.mark.parametrize("text, fragment", [r[1:] for r in BAD_SETUPS],
                         ids=[r[0] for r in BAD_SETUPS])
def test_bad_camcal_setups_exit_2_naming_file_and_line(tmp_path, capsys, text, fragment):
    (tmp_path / "setup.ex").write_text(text)
    spec = tmp_path / "spec.yaml"
    spec.write_text("kind: camcal_setup\nfile: setup.ex\n")
    code, err = run(["target", "show", spec], capsys)
    assert code == 2 and "Traceback" not in err and fragment in err


def test_camcal_setup_not_utf8(tmp_path, capsys):
    (tmp_path / "setup.ex").write_bytes(b"0 0 0 0\n\xe9\n0 0 0\n")
    spec = tmp_path / "spec.yaml"
    spec.write_text("kind: camcal_setup\nfile: setup.ex\n")
    code, err = run(["target", "show", spec], capsys)
    assert code == 2 and "setup.ex:2: is not UTF-8" in err


BAD_PT_FILES = [
    # (id, .pt bytes, expected fragment)
    ("not-utf8", b"1.0 2.0\n\xff 3.0\n", "bad.pt:2: is not UTF-8"),
    ("huge-coordinate", b"1.0 2.0\n1e300 3.0\n", "bad.pt:2: coordinates beyond"),
    ("infinite", b"inf 2.0\n", "bad.pt:1: coordinates must be finite"),
    ("three-numbers", b"1 2 3\n", "bad.pt:1: expected 2 numbers"),
]


@pytest.mark.parametrize("data, fragment", [r[1:] for r in BAD_PT_FILES],
                         ids=[r[0] for r in BAD_PT_FILES])
def test_bad_camcal_pt_files_name_file_and_line(tmp_path, data, fragment):
    path = tmp_path / "bad.pt"
    path.write_bytes(data)
    with pytest.raises(FileFormatError) as info:
        read_camcal_pt(path)
    assert fragment in str(info.value)


def test_missing_files_are_input_errors_naming_them(tmp_path):
    for read in (det.read_detections, load_spec, read_camcal_pt):
        with pytest.raises(InputError, match="cannot read") as info:
            read(tmp_path / "missing.file")
        assert "missing.file" in str(info.value)
