"""Printer: the SVG carries the spec's exact dimensions; PDF page size; CLI."""
from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pytest

from rigcal.app.cli import main
from rigcal.errors import InputError
from rigcal.targets import printing
from rigcal.targets.specs.loader import resolve_spec

PRINT_TOL_MM = 1e-3    # SVG numbers are written with 4 decimals (0.1 um)
NS = "{http://www.w3.org/2000/svg}"


def _svg(spec):
    return ET.fromstring(printing.svg_text(spec))


def test_svg_diskgrid_has_the_spec_dimensions():
    spec = resolve_spec("diskgrid_7x6")
    root = _svg(spec)
    assert root.get("width") == "300.0000mm" and root.get("height") == "260.0000mm"
    circles = np.array([[float(c.get(k)) for k in ("cx", "cy", "r")]
                        for c in root.iter(NS + "circle")])
    grid = circles[:42]
    np.testing.assert_allclose(grid[:, 2], 12.0, atol=PRINT_TOL_MM)
    # pitch 40 mm along rows and columns; disk 0 at the margin (30 mm)
    np.testing.assert_allclose(np.diff(grid[:7, 0]), 40.0, atol=PRINT_TOL_MM)
    np.testing.assert_allclose(grid[::7, 1], 30.0 + 40.0 * np.arange(6), atol=PRINT_TOL_MM)
    np.testing.assert_allclose(circles[42], [50.0, 50.0, 6.0], atol=PRINT_TOL_MM)   # marker


def test_svg_aprilgrid_tags_and_gaps_have_kalibr_sizes():
    spec = resolve_spec("aprilgrid_6x6")
    root = _svg(spec)
    rects = np.array([[float(r.get(k)) for k in ("x", "y", "width", "height")]
                      for r in root.iter(NS + "rect")])[1:]           # [0] is the white board
    # black border rows of a tag are one merged rect of 88 mm; bits are 8.8 mm tall
    assert np.isclose(rects[:, 2], 88.0, atol=PRINT_TOL_MM).sum() >= 2 * 36
    np.testing.assert_allclose(np.unique(np.round(rects[:, 3], 4)), [8.8, 26.4], atol=PRINT_TOL_MM)
    # tag 0's black square sits at the bottom-left (Kalibr's origin, y up on the page)
    board_h = float(root.get("height").removesuffix("mm"))
    tag0_bottom = board_h - (20.0 + 26.4)          # margin + corner square
    assert np.any(np.isclose(rects[:, 1] + rects[:, 3], tag0_bottom, atol=PRINT_TOL_MM)
                  & np.isclose(rects[:, 0], 46.4, atol=PRINT_TOL_MM))


def test_svg_camcal_faces_side_by_side():
    root = _svg(resolve_spec("camcal_planes_7x6"))
    assert root.get("width") == f"{440 * 2 + printing.GAP_MM:.4f}mm"
    circles = [c for c in root.iter(NS + "circle")]
    assert len(circles) == 2 * 42 + 1


def test_pdf_page_size(tmp_path):
    path = printing.write_printable(resolve_spec("chessboard_9x6"), tmp_path / "board.pdf")
    data = path.read_bytes()
    assert data.startswith(b"%PDF")
    # MediaBox in points: 360 x 270 mm
    box = data[data.index(b"/MediaBox"):].split(b"]")[0].split(b"[")[1].split()
    np.testing.assert_allclose([float(v) for v in box[2:]], [360 / 25.4 * 72, 270 / 25.4 * 72],
                               atol=0.01)


def test_bad_output_suffix(tmp_path):
    with pytest.raises(InputError, match="svg"):
        printing.write_printable(resolve_spec("chessboard_9x6"), tmp_path / "board.png")


def test_cli_print_and_show(tmp_path, capsys):
    out = tmp_path / "grid.svg"
    assert main(["target", "print", "aprilgrid_6x6", "-o", str(out)]) == 0
    assert out.read_text().startswith("<svg")
    assert main(["target", "show", "camcal_planes_7x6"]) == 0
    assert "84 disk features" in capsys.readouterr().out
    assert main(["target", "show", str(tmp_path / "missing.yaml")]) == 2
