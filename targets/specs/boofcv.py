"""BoofCV's calibration_target.yaml (a serialized ConfigCalibrationTarget) as a rigcal spec.

BoofCV writes its target under the key `boofcv.alg.fiducial.calib.ConfigCalibrationTarget`
with `type` (CHESSBOARD when absent, its default) and the description the type uses:
`grid` (numRows, numCols, shapeSize, shapeDistance) or `ecocheck` (markerShapes: numRows,
numCols, squareSize; errorCorrectionLevel, checksumBits).  The file gives no length unit, so
the spec's lengths are in squares (`units: square`, targets.specs.base.SQUARE_UNIT): every
length is divided by the square's side (a circle grid's by its centre distance, the side of
its lattice's squares), and whatever a calibration measures in length is in those units.

  CHESSBOARD        numRows x numCols squares -> chessboard of (numCols-1) x (numRows-1) inner
                    corners (BoofCV counts squares, rigcal inner corners)
  SQUARE_GRID       numRows x numCols black squares, shapeDistance the gap between their
                    sides -> square_grid (the same frame and corner order as BoofCV's)
  ECOCHECK          markerShapes[0], numRows x numCols squares -> ecocheck squares_x = numCols,
                    squares_y = numRows, error_correction = errorCorrectionLevel (BoofCV's
                    default 3); one board only
  CIRCLE_GRID       numRows x numCols disks of diameter shapeSize, centres shapeDistance apart
                    -> diskgrid without rigcal's orientation dot (the same disks; rigcal
                    measures their centres where BoofCV takes tangent points)
  CIRCLE_HEXAGONAL, HAMMING_*: refused with the reason.
Keys BoofCV writes that rigcal does not use (BoofCV.Version, ...) are ignored.
"""
from __future__ import annotations

from typing import Any, Callable, Mapping

import yaml

from rigcal.errors import InputError
from rigcal.targets.specs.base import FORMAT_NAME, FORMAT_VERSION, SQUARE_UNIT
from rigcal.targets.specs.fields import shown

CONFIG_KEY = "boofcv.alg.fiducial.calib.ConfigCalibrationTarget"
#: ConfigECoCheckMarkers' defaults: rigcal's ecocheck decodes these unless its spec has a field.
ECOCHECK_DEFAULTS = {"checksumBits": 6, "dataBitWidthFraction": 0.7,
                     "dataBorderFraction": 0.15}
#: BoofCV's target types rigcal cannot read, and why.
REFUSED_TYPES = {
    "CIRCLE_HEXAGONAL": "a hexagonal circle grid (every other row shifted by half the centre "
                        "distance) is not a rectangular diskgrid, and rigcal has no hexagonal "
                        "kind",
    "HAMMING_CHESSBOARD": "BoofCV's Hamming chessboard (ArUco-style markers) has no rigcal kind",
    "HAMMING_GRID": "BoofCV's Hamming grid (ArUco-style markers) has no rigcal kind"}
TYPES = ("CHESSBOARD", "SQUARE_GRID", "ECOCHECK", "CIRCLE_GRID", *REFUSED_TYPES)


def is_boofcv(document: Any) -> bool:
    """True for a BoofCV calibration_target.yaml (its ConfigCalibrationTarget key)."""
    return isinstance(document, dict) and CONFIG_KEY in document


def _key_lines(text: str) -> dict[str, int]:
    """Dotted key path inside CONFIG_KEY ("grid.numRows", "ecocheck.markerShapes[0].numRows")
    -> 1-based line, for error messages."""
    try:
        root = yaml.compose(text)
    except (yaml.YAMLError, RecursionError):
        return {}
    lines: dict[str, int] = {}

    def walk(node, path):
        if isinstance(node, yaml.MappingNode):
            for key, value in node.value:
                if isinstance(key, yaml.ScalarNode):
                    name = f"{path}.{key.value}" if path else key.value
                    lines.setdefault(name, key.start_mark.line + 1)
                    walk(value, name)
        elif isinstance(node, yaml.SequenceNode):
            for i, item in enumerate(node.value):
                lines.setdefault(f"{path}[{i}]", item.start_mark.line + 1)
                walk(item, f"{path}[{i}]")
    walk(root, "")
    return {k[len(CONFIG_KEY) + 1:]: v for k, v in lines.items() if k.startswith(CONFIG_KEY + ".")}


class _Reader:
    """Typed access to the BoofCV mapping; InputError naming the file, line and dotted key."""

    def __init__(self, source: str, lines: dict[str, int]):
        self.source, self.lines = source, lines

    def fail(self, key: str, message: str):
        line = self.lines.get(key, self.lines.get(key.rsplit(".", 1)[0]))
        raise InputError(message, source=self.source, line=line, field=key)

    def mapping(self, value, key: str) -> dict:
        if not isinstance(value, dict):
            self.fail(key, f"must be a mapping (BoofCV's {key}), got {shown(value)}")
        return value

    def integer(self, block: dict, key: str, path: str) -> int:
        value = block.get(key)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            self.fail(f"{path}.{key}", f"must be a positive integer, got {shown(value)}"
                      + (" (missing)" if key not in block else ""))
        return value

    def length(self, block: dict, key: str, path: str) -> float:
        value = block.get(key)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0 \
                or value == float("inf"):
            self.fail(f"{path}.{key}", f"must be a positive finite number, got {shown(value)}"
                      + (" (missing)" if key not in block else ""))
        return float(value)


def _grid_fields(kind_of_type: str, grid: dict, r: _Reader) -> tuple[dict, dict[str, str]]:
    """(rigcal fields, rigcal field -> BoofCV key) of a `grid` description."""
    rows, cols = r.integer(grid, "numRows", "grid"), r.integer(grid, "numCols", "grid")
    size = r.length(grid, "shapeSize", "grid")
    if kind_of_type == "CHESSBOARD":
        return ({"kind": "chessboard", "cols": cols - 1, "rows": rows - 1, "squareSize": 1.0,
                 "margin": 0.5},
                {"cols": "grid.numCols", "rows": "grid.numRows", "squareSize": "grid.shapeSize"})
    distance = r.length(grid, "shapeDistance", "grid")
    if kind_of_type == "SQUARE_GRID":
        gap = distance / size
        return ({"kind": "square_grid", "rows": rows, "cols": cols, "square_size": 1.0,
                 "spacing": gap, "margin": max(gap, 0.5)},
                {"rows": "grid.numRows", "cols": "grid.numCols", "square_size": "grid.shapeSize",
                 "spacing": "grid.shapeDistance"})
    radius = 0.5 * size / distance                         # CIRCLE_GRID, in centre distances
    return ({"kind": "diskgrid", "rows": rows, "cols": cols, "spacing": 1.0, "radius": radius,
             "margin": max(2 * radius, 0.5), "orientationMarker": False},
            {"rows": "grid.numRows", "cols": "grid.numCols", "spacing": "grid.shapeDistance",
             "radius": "grid.shapeSize"})


def _ecocheck_fields(block: dict, r: _Reader, known: Mapping[str, type]
                     ) -> tuple[dict, dict[str, str]]:
    """(rigcal fields, rigcal field -> BoofCV key) of an `ecocheck` description."""
    if "ecocheck" not in known:
        r.fail("type", "BoofCV's ECOCHECK board maps to rigcal's kind 'ecocheck', which is not "
               f"yet a known kind in this rigcal (known: {', '.join(known)})")
    shapes = block.get("markerShapes")
    if not isinstance(shapes, list) or not shapes:
        r.fail("ecocheck.markerShapes", f"must list the board's shape, got {shown(shapes)}")
    duplicated = block.get("firstTargetDuplicated", 1)
    if len(shapes) > 1 or duplicated != 1:
        r.fail("ecocheck.markerShapes", "several ECoCheck boards in one target "
               f"({len(shapes)} shape(s), firstTargetDuplicated {shown(duplicated)}): a rigcal "
               "ecocheck spec is one board (of a set of num_markers boards of one shape, "
               "marker_id which); write one rigcal spec per board")
    shape = r.mapping(shapes[0], "ecocheck.markerShapes[0]")
    path = "ecocheck.markerShapes[0]"
    rows, cols = r.integer(shape, "numRows", path), r.integer(shape, "numCols", path)
    r.length(shape, "squareSize", path)
    level = block.get("errorCorrectionLevel", 3)
    if isinstance(level, bool) or not isinstance(level, int) or not 0 <= level <= 9:
        r.fail("ecocheck.errorCorrectionLevel", f"must be an integer in 0..9, got {shown(level)}")
    fields = {"kind": "ecocheck", "squares_x": cols, "squares_y": rows, "square_size": 1.0,
              "error_correction": level}
    origin = {"squares_x": f"{path}.numCols", "squares_y": f"{path}.numRows",
              "square_size": f"{path}.squareSize",
              "error_correction": "ecocheck.errorCorrectionLevel"}
    names = {f.name for f in known["ecocheck"].FIELDS}
    for key, default in ECOCHECK_DEFAULTS.items():
        ours = {"checksumBits": "checksum_bits"}.get(key)
        if key in block and ours in names:
            fields[ours], origin[ours] = block[key], f"ecocheck.{key}"
        elif key in block and block[key] != default:
            r.fail(f"ecocheck.{key}", f"rigcal's ecocheck reads BoofCV's default {key} "
                   f"{default}, got {shown(block[key])}")
    return fields, origin


def spec_from_boofcv(document: dict, *, text: str, source: str, known: Mapping[str, type],
                     build: Callable[..., Any]):
    """The rigcal spec of a BoofCV calibration_target.yaml (module docstring).

    document: the parsed file; text: its text (for line numbers); known: the loader's
    SPEC_KINDS; build(fields, source=, lines=): the loader's spec_from_fields.  Errors name
    the file, the line and BoofCV's key."""
    r = _Reader(source, _key_lines(text))
    config = r.mapping(document[CONFIG_KEY], CONFIG_KEY)
    kind_of_type = config.get("type", "CHESSBOARD")
    if kind_of_type not in TYPES:
        r.fail("type", f"unknown BoofCV target type {shown(kind_of_type)}; BoofCV's types: "
               f"{', '.join(TYPES)}")
    if kind_of_type in REFUSED_TYPES:
        r.fail("type", f"BoofCV's {kind_of_type} cannot be read: {REFUSED_TYPES[kind_of_type]}")
    if kind_of_type == "ECOCHECK":
        fields, origin = _ecocheck_fields(r.mapping(config.get("ecocheck"), "ecocheck"), r,
                                          known)
    else:
        fields, origin = _grid_fields(kind_of_type, r.mapping(config.get("grid"), "grid"), r)
    fields = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "units": SQUARE_UNIT, **fields}
    if "name" in {f.name for f in known[fields["kind"]].FIELDS}:
        fields["name"] = f"boofcv_{kind_of_type.lower()}"
    lines = {ours: r.lines.get(theirs) for ours, theirs in origin.items()}
    try:
        return build(fields, source=source, lines=lines)
    except InputError as exc:
        if exc.source != source or exc.field not in origin:
            raise
        raise InputError(f"{exc.message} (BoofCV's {origin[exc.field]} as rigcal's "
                         f"{fields['kind']} field {exc.field})", source=source,
                         line=lines.get(exc.field), field=origin[exc.field]) from None
