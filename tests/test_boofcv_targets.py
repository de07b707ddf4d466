"""BoofCV's calibration_target.yaml loads unchanged (targets.specs.boofcv): every type BoofCV
writes maps onto a rigcal kind with its lengths in squares, or is refused with the reason."""
from __future__ import annotations

import numpy as np
import pytest

from rigcal.errors import InputError
from rigcal.targets.specs.base import SQUARE_UNIT
from rigcal.targets.specs.boofcv import CONFIG_KEY
from rigcal.targets.specs.chessboard import ChessboardSpec
from rigcal.targets.specs.disk_grids import DiskGridSpec
from rigcal.targets.specs.loader import SPEC_KINDS, load_spec
from rigcal.targets.specs.square_grid import SquareGridSpec

HEADER = ("# Serialized boofcv.alg.fiducial.calib.ConfigCalibrationTarget\n"
          "BoofCV.GIT_SHA: a9ab9041d1703a9c09c31999043382e870554729\n"
          f"{CONFIG_KEY}:\n")


def _write(tmp_path, body: str, name="calibration_target.yaml"):
    path = tmp_path / name
    path.write_text(HEADER + body + "BoofCV.Version: 0.39-SNAPSHOT\n")
    return path


def test_square_grid_in_squares(tmp_path):
    spec = load_spec(_write(tmp_path, "  grid:\n    numRows: 8\n    shapeDistance: 0.38889\n"
                                      "    shapeSize: 0.5\n    numCols: 6\n  type: SQUARE_GRID\n"))
    assert isinstance(spec, SquareGridSpec) and spec.length_unit == SQUARE_UNIT
    assert (spec.rows, spec.cols, spec.square_size) == (8, 6, 1.0)
    assert spec.spacing == pytest.approx(0.38889 / 0.5)
    assert len(spec.points()) == 4 * 8 * 6


def test_chessboard_is_the_default_type_and_counts_squares(tmp_path):
    spec = load_spec(_write(tmp_path, "  grid:\n    numRows: 7\n    shapeSize: 30.0\n"
                                      "    numCols: 5\n"))
    assert isinstance(spec, ChessboardSpec) and spec.length_unit == SQUARE_UNIT
    assert (spec.cols, spec.rows, spec.squareSize) == (4, 6, 1.0)    # inner corners


def test_circle_grid_is_a_diskgrid_without_the_orientation_dot(tmp_path):
    spec = load_spec(_write(tmp_path, "  grid:\n    numRows: 8\n    shapeDistance: 2.5\n"
                                      "    shapeSize: 1.5\n    numCols: 10\n  type: CIRCLE_GRID\n"))
    assert isinstance(spec, DiskGridSpec) and not spec.orientationMarker
    assert (spec.cols, spec.rows, spec.spacing) == (10, 8, 1.0)
    assert spec.radius == pytest.approx(0.75 / 2.5)


@pytest.mark.parametrize("body, field, words", [
    ("  grid:\n    numRows: 24\n    shapeDistance: 1.2\n    shapeSize: 1.0\n    numCols: 28\n"
     "  type: CIRCLE_HEXAGONAL\n", "type", "hexagonal circle grid"),
    ("  type: HAMMING_GRID\n", "type", "Hamming grid"),
    ("  type: TRIANGLES\n", "type", "unknown BoofCV target type 'TRIANGLES'"),
    ("  grid:\n    numRows: 0\n    shapeSize: 1.0\n    numCols: 5\n", "grid.numRows",
     "positive integer, got 0"),
    ("  grid:\n    numRows: 7\n    numCols: 5\n", "grid.shapeSize", "missing"),
    ("  grid:\n    numRows: 4\n    shapeSize: 1.0\n    numCols: 3\n  type: SQUARE_GRID\n",
     "grid.shapeDistance", "missing"),
    ("  grid:\n    numRows: 3\n    shapeSize: 1.0\n    numCols: 5\n", "grid.numRows",
     "as rigcal's chessboard field rows"),            # 2 inner corners: below rigcal's 3
    ("  grid:\n    numRows: 4\n    shapeDistance: 1.0\n    shapeSize: 1.0\n    numCols: 3\n"
     "  type: CIRCLE_GRID\n", "grid.shapeSize", "disks overlap"),
    ("  grid: 7\n", "grid", "must be a mapping")])
def test_refusals_name_the_line_and_boofcvs_key(tmp_path, body, field, words):
    path = _write(tmp_path, body)
    with pytest.raises(InputError, match=words) as caught:
        load_spec(path)
    assert caught.value.field == field and caught.value.source == str(path)
    line = path.read_text().splitlines()[caught.value.line - 1]
    parts = field.split(".")
    # the key's own line, or for a missing key its parent's
    assert f"{parts[-1]}:" in line or ("missing" in words and f"{parts[-2]}:" in line)


ECOCHECK = ("  ecocheck:\n    markerShapes:\n    - numRows: 14\n      squareSize: 1.0\n"
            "      numCols: 10\n  type: ECOCHECK\n")


def test_ecocheck_maps_to_the_ecocheck_kind_or_says_it_is_unknown(tmp_path):
    path = _write(tmp_path, ECOCHECK)
    if "ecocheck" not in SPEC_KINDS:
        with pytest.raises(InputError, match="kind 'ecocheck', which is not yet a known kind"):
            load_spec(path)
        return
    spec = load_spec(path)
    assert spec.kind == "ecocheck" and spec.length_unit == SQUARE_UNIT
    assert (spec.squares_x, spec.squares_y, spec.square_size) == (10, 14, 1.0)
    assert spec.error_correction == 3                    # BoofCV's default level


def test_several_ecocheck_boards_are_refused(tmp_path):
    path = _write(tmp_path, ECOCHECK.replace("  type:", "    firstTargetDuplicated: 3\n  type:"))
    words = "several ECoCheck boards" if "ecocheck" in SPEC_KINDS else "not yet a known kind"
    with pytest.raises(InputError, match=words):
        load_spec(path)


EXPECTED = {   # BoofCV-Data's files: (rigcal kind, its grid, spacing in squares)
    "boofcv-mono-calibration/Sony_DSC-HX5V_Square": ("square_grid", (4, 3), 1.0),
    "boofcv-mono-calibration/PULNiX_CCD_6mm_Zhang": ("square_grid", (8, 8), 0.77778),
    "boofcv-fisheye-calibration/square_grid": ("square_grid", (4, 3), 1.0),
    "boofcv-mono-calibration/Sony_DSC-HX5V_Chess": ("chessboard", (6, 4), None),
    "boofcv-fisheye-calibration/chessboard": ("chessboard", (6, 4), None),
    "boofcv-stereo-calibration/Bumblebee2_Chess": ("chessboard", (6, 4), None),
    "boofcv-mono-calibration/Sony_DSC-HX5V_CircleRegular": ("diskgrid", (8, 10), 1.0)}


@pytest.mark.realdata
@pytest.mark.parametrize("folder", sorted(EXPECTED))
def test_the_real_files_load_unchanged(shared_data, folder):
    path = shared_data / folder / "calibration_target.yaml"
    if not path.exists():
        pytest.skip(f"{path} absent")
    kind, grid, spacing = EXPECTED[folder]
    spec = load_spec(path)
    assert spec.kind == kind and spec.length_unit == SQUARE_UNIT
    assert (spec.rows, spec.cols) == grid
    if spacing is not None:
        assert spec.spacing == pytest.approx(spacing)
    assert np.all(np.isfinite(spec.points()))


@pytest.mark.realdata
def test_the_real_hexagonal_file_is_refused_with_the_reason(shared_data):
    path = shared_data / "boofcv-mono-calibration/Sony_DSC-HX5V_CircleHexagonal" \
        / "calibration_target.yaml"
    if not path.exists():
        pytest.skip(f"{path} absent")
    with pytest.raises(InputError, match="hexagonal circle grid .* not a rectangular diskgrid"):
        load_spec(path)


def test_a_board_in_squares_is_shown_in_squares_and_not_printed(tmp_path, capsys):
    """Its physical size is unknown: `target show` says squares, `target print` refuses (exit
    2, nothing written) rather than print 1 m squares."""
    from rigcal.app.cli import main
    from rigcal.targets.printing import svg_text
    path = _write(tmp_path, "  grid:\n    numRows: 4\n    shapeDistance: 30.0\n"
                            "    shapeSize: 30.0\n    numCols: 3\n  type: SQUARE_GRID\n")
    with pytest.raises(InputError, match="lengths are in squares"):
        svg_text(load_spec(path))
    assert main(["target", "print", str(path), "-o", str(tmp_path / "board.svg")]) == 2
    assert not (tmp_path / "board.svg").exists()
    assert main(["target", "show", str(path)]) == 0
    assert "surface 0: 7.0 x 9.0 squares" in capsys.readouterr().out
