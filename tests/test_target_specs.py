"""Target specs: geometry, Kalibr conventions, CamCal setup files, bad specs."""
from __future__ import annotations

import numpy as np
import pytest

from rigcal.errors import FileFormatError, InputError
from rigcal.targets import tag36h11
from rigcal.targets.specs.camcal_setup import (format_camcal_setup, parse_camcal_setup,
                                               read_camcal_setup)
from rigcal.targets.specs.loader import builtin_specs, format_spec, load_spec, resolve_spec

GEOMETRY_TOL_M = 1e-12   # spec positions are exact sums of a few doubles


def test_every_builtin_spec_loads_and_round_trips(tmp_path):
    assert set(builtin_specs()) >= {"aprilgrid_6x6", "camcal_planes_7x6", "diskgrid_7x6",
                                      "chessboard_9x6"}
    for name, path in builtin_specs().items():
        spec = load_spec(path)
        again = tmp_path / f"{name}.yaml"
        again.write_text(format_spec(spec))
        assert load_spec(again) == spec
        assert spec.points().shape == (len(spec.point_ids()), 3)


def test_aprilgrid_follows_kalibr():
    grid = resolve_spec("aprilgrid_6x6")
    corners = grid.corner_positions()
    assert corners.shape == (144, 3)
    pitch = 0.088 * 1.3
    # tag 7 = column 1, row 1 (ids run along x from the bottom-left)
    np.testing.assert_allclose(corners[4 * 7:4 * 8, :2],
                               [[pitch, pitch], [pitch + 0.088, pitch],
                                [pitch + 0.088, pitch + 0.088], [pitch, pitch + 0.088]],
                               atol=GEOMETRY_TOL_M)
    # Kalibr's createGridPoints: point (r, c) at x = (c//2)(1+s)T + (c%2)T, same for y
    cols = 12
    index = grid.kalibr_point_index(np.arange(144))
    r, c = np.divmod(index, cols)
    kalibr = np.column_stack([(c // 2) * pitch + (c % 2) * 0.088, (r // 2) * pitch + (r % 2) * 0.088])
    np.testing.assert_allclose(corners[:, :2], kalibr, atol=GEOMETRY_TOL_M)
    assert sorted(index) == list(range(144))


def test_kalibr_yaml_loads_unchanged(tmp_path):
    path = tmp_path / "aprilgrid.yaml"
    path.write_text("target_type: 'aprilgrid'\ntagCols: 6\ntagRows: 6\ntagSize: 0.088\n"
                    "tagSpacing: 0.3\n")
    assert load_spec(path) == resolve_spec("aprilgrid_6x6").__class__(name="aprilgrid")
    chess = tmp_path / "checkerboard.yaml"
    chess.write_text("target_type: 'checkerboard'\ntargetCols: 6\ntargetRows: 7\n"
                     "rowSpacingMeters: 0.06\ncolSpacingMeters: 0.06\n")
    board = load_spec(chess)
    assert (board.cols, board.rows, board.squareSize) == (6, 7, 0.06)


def test_tag36h11_matches_official_renderings(shared_data):
    import cv2
    folder = shared_data / "apriltag-tag-renderings" / "tag36h11"
    for tag_id in (0, 1, 35, 586):
        image = cv2.imread(str(folder / f"tag36_11_{tag_id:05d}.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal((image[1:9, 1:9, 0] > 128).astype(np.uint8),
                                      tag36h11.tag_bits(tag_id))


def test_tag36h11_codebook_is_distinct():
    bits = tag36h11.all_tag_bits(tag36h11.num_tags())
    assert bits.shape == (587, 8, 8)
    assert np.all(bits[:, 0, :] == 0) and np.all(bits[:, :, 7] == 0)     # black border
    flat = bits[:, 1:7, 1:7].reshape(587, 36)
    hamming = (flat[:, None, :] != flat[None, :, :]).sum(-1)
    assert hamming[~np.eye(587, dtype=bool)].min() >= 11                  # 36h11: distance 11


def test_albedo_agrees_with_printed_shapes(rng):
    """The renderer's albedo and the printer's vector shapes describe the same marks."""
    for name in builtin_specs():
        for surface in resolve_spec(name).surfaces():
            uv = rng.uniform([0, 0], surface.size, size=(20000, 2))
            black = np.zeros(len(uv), bool)
            for u, v, r in surface.circles:
                black |= np.hypot(uv[:, 0] - u, uv[:, 1] - v) <= r
            for u, v, w, h in surface.rects:
                black |= (uv[:, 0] >= u) & (uv[:, 0] < u + w) & (uv[:, 1] >= v) & (uv[:, 1] < v + h)
            mismatch = (surface.albedo(uv) == 0) != black
            # samples within 1e-12 m of an edge may fall either way (floating point)
            assert mismatch.sum() <= 2, (name, mismatch.sum())


def test_chessboard_corners_sit_where_four_squares_meet():
    board = resolve_spec("chessboard_9x6")
    surface = board.surfaces()[0]
    low = surface.origin[:2]
    eps = 1e-4
    for point in board.points()[[0, 8, 53]]:
        uv = point[:2] - low
        quad = surface.albedo(uv + np.array([[-eps, -eps], [eps, -eps], [eps, eps], [-eps, eps]]))
        assert quad[0] == quad[2] != quad[1] == quad[3]
    assert surface.albedo(np.array([board.margin + eps] * 2)) == 0.0   # top-left square black


def test_camcal_planes_geometry():
    target = resolve_spec("camcal_planes_7x6")
    points = target.points()
    assert points.shape == (84, 3)
    np.testing.assert_allclose(points[0], [0.04, 0.04, 0.0], atol=GEOMETRY_TOL_M)  # mm -> m
    np.testing.assert_allclose(points[42], [0.44, 0.04, -0.04], atol=GEOMETRY_TOL_M)
    assert np.all(points[:42, 2] == 0) and np.allclose(points[42:, 0], 0.44)
    circles = target.circles()
    np.testing.assert_allclose(circles.radii, 0.02)
    # the two faces are orthogonal
    assert abs(circles.normals[0] @ circles.normals[42]) < 1e-15


def test_camcal_setup_file_round_trip(tmp_path):
    target = resolve_spec("camcal_planes_7x6")
    setup = tmp_path / "setup.ex"
    setup.write_text(format_camcal_setup(target))
    parsed = read_camcal_setup(setup)
    assert (parsed.setup_type, parsed.grid_cols, parsed.grid_rows, parsed.num_grids) == (1, 7, 6, 2)
    np.testing.assert_allclose(parsed.points, target.points(), atol=1e-9)   # 1e-6 mm printed
    yaml_path = tmp_path / "target.yaml"
    yaml_path.write_text("kind: camcal_setup\nfile: setup.ex\n")
    from_file = load_spec(yaml_path)
    np.testing.assert_allclose(from_file.points(), target.points(), atol=1e-9)
    assert len(from_file.surfaces()) == 2


def test_camcal_type0_points(tmp_path):
    setup = tmp_path / "points.ex"
    setup.write_text("0 2 1 1\n1\n0 0 0\n2\n10 0 0\n")
    parsed = read_camcal_setup(setup)
    np.testing.assert_allclose(parsed.points, [[0, 0, 0], [0.01, 0, 0]])
    assert parsed.axis_u is None


BAD_SPECS = [
    # (yaml text, exception type, field named, line)
    ("kind: aprilgrid\ntagCols: 0\n", InputError, "tagCols", 2),
    ("kind: aprilgrid\ntagSize: -0.1\n", InputError, "tagSize", 2),
    ("kind: aprilgrid\ntagSpacing: 1.5\n", InputError, "tagSpacing", 2),
    ("kind: aprilgrid\nfamily: 25h9\n", InputError, "family", 2),
    ("kind: aprilgrid\ntagCols: 30\ntagRows: 30\n", InputError, "tagCols", 2),
    ("kind: diskgrid\nspacing: 0.02\nradius: 0.012\n", InputError, "radius", 3),
    ("kind: diskgrid\nmargin: 0.001\n", InputError, "margin", 2),
    ("kind: chessboard\ncols: 2\n", InputError, "cols", 2),  # findChessboardCornersSB needs >= 3
    ("kind: chessboard\nsquareSize: .nan\n", InputError, "squareSize", 2),
    ("kind: chessboard\nsquare: 0.03\n", InputError, "square", 2),
    ("kind: hexgrid\n", InputError, "kind", 1),
    ("cols: 3\n", InputError, "target_type", None),
    ("kind: chessboard\nunits: inch\n", InputError, "units", 2),
    ("kind: chessboard\nversion: 9\n", InputError, "version", 2),
    ("kind: camcal_setup\n", InputError, "file", None),
    ("kind: camcal_setup\nfile: missing.ex\n", InputError, "file", 2),
    ("kind: diskgrid\norientationMarker: 1\n", InputError, "orientationMarker", 2),
]


@pytest.mark.parametrize("text, error, field, line", BAD_SPECS)
def test_bad_specs_are_rejected_naming_the_field(tmp_path, text, error, field, line):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(error) as info:
        load_spec(path)
    assert info.value.field == field
    assert info.value.line == line
    assert str(path) in str(info.value)


BAD_SETUPS = [
    ("", "empty"), ("1 7 6\n", "header"), ("2 1 1 1\n1\n0 0 0\n", "type must be 0 or 1"),
    ("1 1 1 1\n1\n0 0 0\n1 0 0\n", "whole records"), ("0 1 1 1\n1\n0 x 0\n", "feature 1"),
    ("1 1 1 1\n1\n0 0 0\n1 0 0\n2 0 0\n", "parallel"), ("0 3 1 1\n1\n0 0 0\n", "announces"),
]


@pytest.mark.parametrize("text, message", BAD_SETUPS)
def test_bad_camcal_setup_files(text, message):
    with pytest.raises(FileFormatError, match=message) as info:
        parse_camcal_setup(text, source="setup.ex")
    assert "setup.ex" in str(info.value)


def test_unreadable_and_unknown_spec(tmp_path):
    with pytest.raises(InputError, match="cannot read"):
        load_spec(tmp_path / "nothing.yaml")
    (tmp_path / "broken.yaml").write_text("kind: [unclosed\n")
    with pytest.raises(FileFormatError) as info:
        load_spec(tmp_path / "broken.yaml")
    assert info.value.line is not None
    with pytest.raises(InputError, match="built-in"):
        resolve_spec("no_such_target")
