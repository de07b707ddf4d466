"""CamCal .pt points files: round trip, the half-pixel convention, reader errors with file and
line, refusal of partial sets, and `rigcal detect --camcal-pt`."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from rigcal.app.cli import main
from rigcal.errors import FileFormatError, InputError
from rigcal.targets import detections as det
from rigcal.targets.camcal_pt import (format_camcal_pt, parse_camcal_pt, read_camcal_pt,
                                      write_camcal_pt)

# The writer keeps 4 decimals: round-trip error <= 0.5e-4 px.
ROUND_TRIP_TOLERANCE_PX = 0.6e-4


def test_round_trip_in_target_order(tmp_path, rng):
    pixels = rng.uniform(0, 1000, (42, 2))
    order = rng.permutation(42)   # detections may come in any order; the file is in id order
    path = tmp_path / "image.pgm.pt"
    write_camcal_pt(path, order, pixels[order], num_points=42)
    np.testing.assert_allclose(read_camcal_pt(path), pixels, atol=ROUND_TRIP_TOLERANCE_PX)


def test_camcal_pixels_have_their_origin_at_the_pixel_corner():
    text = format_camcal_pt(np.array([0]), np.array([[0.0, 0.0]]), num_points=1)
    assert text.splitlines()[-1] == "0.5000 0.5000"
    np.testing.assert_array_equal(parse_camcal_pt("# c\n\n10 20\n"), [[9.5, 19.5]])


BAD_FILES = [
    ("1.0 2.0\n3.0\n", 2, "expected 2 numbers"),
    ("1.0 2.0 3.0\n", 1, "expected 2 numbers"),
    ("# ok\n1.0 x\n", 2, "not a number"),
    ("1.0 nan\n", 1, "finite"),
]


@pytest.mark.parametrize("text,line,message", BAD_FILES)
def test_reader_errors_name_file_and_line(tmp_path, text, line, message):
    path = tmp_path / "bad.pt"
    path.write_text(text)
    with pytest.raises(FileFormatError, match=message) as info:
        read_camcal_pt(path)
    assert info.value.source == str(path) and info.value.line == line
    assert f"bad.pt:{line}:" in str(info.value)


def test_reader_errors_without_a_line(tmp_path):
    (tmp_path / "empty.pt").write_text("# nothing\n")
    with pytest.raises(FileFormatError, match="no points"):
        read_camcal_pt(tmp_path / "empty.pt")
    with pytest.raises(InputError, match="cannot read"):
        read_camcal_pt(tmp_path / "missing.pt")


BAD_WRITES = [
    (dict(ids=np.array([0, 1]), pixels=np.zeros((3, 2))), "must match"),
    (dict(ids=np.array([0.0, 1.0]), pixels=np.zeros((2, 2))), "integers"),
    (dict(ids=np.array([0, 1]), pixels=np.array([[0, 0], [np.nan, 1]])), "finite"),
    (dict(ids=np.array([0, 0]), pixels=np.zeros((2, 2))), "duplicated"),
    (dict(ids=np.array([0, 2]), pixels=np.zeros((2, 2))), "missing ids 1"),
    (dict(ids=np.array([0, 1, 2, 3]), pixels=np.zeros((4, 2))), "outside 0..2"),
]


@pytest.mark.parametrize("kwargs,message", BAD_WRITES)
def test_writer_refuses_bad_or_partial_sets(tmp_path, kwargs, message):
    path = tmp_path / "x.pt"
    with pytest.raises(InputError, match=message):
        write_camcal_pt(path, num_points=3, **kwargs)
    assert not path.exists()   # nothing half-written


def test_detect_command_writes_pt_beside_complete_detections(tmp_path, capsys):
    image = np.full((400, 520), 230, np.uint8)
    for j in range(7):
        for i in range(10):
            if (i + j) % 2 == 0:
                image[40 + j * 40:80 + j * 40, 40 + i * 40:80 + i * 40] = 25
    cv2.imwrite(str(tmp_path / "board.png"), cv2.GaussianBlur(image, (0, 0), 0.8))
    out = tmp_path / "det"
    assert main(["detect", str(tmp_path / "board.png"), "--target", "chessboard_9x6",
                 "-o", str(out), "--camcal-pt"]) == 0
    (json_file,) = out.glob("board.*.json")
    points = det.read_detections(json_file).points
    pt = read_camcal_pt(json_file.with_suffix(".pt"))
    np.testing.assert_allclose(pt[points.ids], points.pixels, atol=ROUND_TRIP_TOLERANCE_PX)
    json_file.with_suffix(".pt").unlink()   # a cached rerun still writes the .pt
    capsys.readouterr()
    assert main(["detect", str(tmp_path / "board.png"), "--target", "chessboard_9x6",
                 "-o", str(out), "--camcal-pt"]) == 0
    assert "cached" in capsys.readouterr().out and json_file.with_suffix(".pt").exists()
