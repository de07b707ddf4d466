"""Detection files (schema, reader errors naming file and field) and the `rigcal detect` command."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from rigcal.app.cli import main
from rigcal.errors import FileFormatError, InputError
from rigcal.targets import detections as det
from rigcal.targets.specs.loader import resolve_spec


def sample(points=None) -> det.Detections:
    points = points or det.PointSet(np.array([0, 5]), np.array([[1.25, 2.5], [30.0, 40.0]]),
                                    refined=np.array([True, False]))
    return det.Detections("a.png", "0" * 64, (64, 48), det.TargetInfo("g", "aprilgrid", "1" * 64),
                          det.DetectorInfo("apriltag", "1", {"x": 1}), points)


def test_round_trip(tmp_path):
    path = tmp_path / "d.json"
    det.write_detections(path, sample())
    back = det.read_detections(path)
    np.testing.assert_array_equal(back.points.ids, [0, 5])
    np.testing.assert_array_equal(back.points.pixels, [[1.25, 2.5], [30.0, 40.0]])
    np.testing.assert_array_equal(back.points.refined, [True, False])
    assert back.target == sample().target and back.detector == sample().detector
    assert back.image_size == (64, 48)


def mutate(document, dotted, value):
    keys = dotted.split(".")
    obj = document
    for k in keys[:-1]:
        obj = obj[int(k)] if k.isdigit() else obj[k]
    if value is KeyError:
        del obj[keys[-1]]
    else:
        obj[int(keys[-1]) if keys[-1].isdigit() else keys[-1]] = value


BAD_FILES = [
    ("format", "other", "format"), ("version", 2, "version"), ("version", KeyError, "version"),
    ("image_sha256", "xyz", "image_sha256"), ("image_size", [64], "image_size"),
    ("image_size", [64, 0], "image_size"), ("points.0.x", "1", "points[0].x"),
    ("points.0.y", None, "points[0].y"), ("points.1.id", 0, "points"),
    ("points.0.id", 1.5, "points[0].id"), ("points.0.x", 500.0, "points"),
    ("detector.name", KeyError, "detector.name"), ("target", [], "target"),
]


@pytest.mark.parametrize("field,value,named", BAD_FILES)
def test_reader_rejects_bad_files_naming_file_and_field(tmp_path, field, value, named):
    document = det.detections_json(sample())
    mutate(document, field, value)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(document))
    with pytest.raises(FileFormatError) as info:
        det.read_detections(path)
    assert str(path) in str(info.value) and f"field '{named}'" in str(info.value)


def test_reader_rejects_unreadable_and_non_json(tmp_path):
    with pytest.raises(InputError, match="cannot read"):
        det.read_detections(tmp_path / "missing.json")
    (tmp_path / "x.json").write_text("{\n  nope")
    with pytest.raises(FileFormatError, match=r"x.json:2: not valid JSON"):
        det.read_detections(tmp_path / "x.json")


def test_registry_has_tags_chessboards_disks_and_names_missing_kinds():
    assert det.detector_for(resolve_spec("aprilgrid_6x6")).name == "apriltag"
    assert det.detector_for(resolve_spec("chessboard_9x6")).kind == "chessboard"
    assert det.detector_for(resolve_spec("diskgrid_7x6")).name == "rigcal-disks"

    class PointsOnlySetup:  # CamCal type-0 setups have points, nothing to detect
        kind = "camcal_setup"

    with pytest.raises(InputError, match="no detector for target kind 'camcal_setup'"):
        det.detector_for(PointsOnlySetup())


def chessboard_image(path):
    image = np.full((400, 520), 230, np.uint8)
    for j in range(7):
        for i in range(10):
            if (i + j) % 2 == 0:
                image[40 + j * 40:80 + j * 40, 40 + i * 40:80 + i * 40] = 25
    cv2.imwrite(str(path), cv2.GaussianBlur(image, (0, 0), 0.8))


def test_detect_command_writes_caches_and_reports(tmp_path, capsys):
    images = tmp_path / "images"
    images.mkdir()
    chessboard_image(images / "board.png")
    (images / "broken.png").write_bytes(b"not a png")
    cv2.imwrite(str(images / "blank.png"), np.full((100, 100), 200, np.uint8))
    out = tmp_path / "det"
    assert main(["detect", str(images), "--target", "chessboard_9x6", "-o", str(out),
                 "--jobs", "2", "--debug-images"]) == 0
    captured = capsys.readouterr()
    assert "broken.png: unreadable" in captured.err and "blank.png: empty" in captured.err
    files = sorted(out.glob("board.*.json"))
    assert len(files) == 1 and len(list(out.glob("board.*.debug.png"))) == 1
    board = det.read_detections(files[0])
    assert len(board.points) == 54 and board.image_size == (520, 400)
    np.testing.assert_allclose(board.points.pixels[0], [79.5, 79.5], atol=0.1)
    assert main(["detect", str(images / "board.png"), "--target", "chessboard_9x6",
                 "-o", str(out)]) == 0
    assert "cached" in capsys.readouterr().out


def test_detect_command_fails_only_when_nothing_usable(tmp_path, capsys):
    cv2.imwrite(str(tmp_path / "blank.png"), np.full((100, 100), 200, np.uint8))
    code = main(["detect", str(tmp_path / "blank.png"), "--target", "aprilgrid_6x6",
                 "-o", str(tmp_path / "out")])
    assert code == 2 and "nothing usable" in capsys.readouterr().err
    assert main(["detect", str(tmp_path / "nope.png"), "--target", "aprilgrid_6x6",
                 "-o", str(tmp_path / "out")]) == 2
    assert main(["detect", str(tmp_path / "blank.png"), "--target", "diskgrid_7x6",
                 "-o", str(tmp_path / "out")]) == 2


def test_detect_command_says_why_a_chessboard_was_refused(tmp_path, capsys):
    """A 5x4 spec on a 9x6 board: the chessboard detector's refusal ("wrong target") is the
    image's message, not the generic "no points found"."""
    chessboard_image(tmp_path / "board.png")
    spec = tmp_path / "small.yaml"
    spec.write_text("format: rigcal-target\nversion: 1\nkind: chessboard\nname: small\n"
                    "cols: 5\nrows: 4\nsquareSize: 0.03\nmargin: 0.03\n")
    code = main(["detect", str(tmp_path / "board.png"), "--target", str(spec),
                 "-o", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2 and "board.png: empty" in err
    assert "wrong target" in err and "no chessboard points found" not in err
