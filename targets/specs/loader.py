"""The target-spec registry and its YAML files: load_spec reads rigcal's specs, Kalibr's
aprilgrid.yaml / checkerboard.yaml and BoofCV's calibration_target.yaml unchanged,
resolve_spec also takes the name of a built-in spec (this folder's *.yaml), format_spec
writes one.

Kinds (`SPEC_KINDS`; the YAML field `kind` — or Kalibr's `target_type` — selects one):
aprilgrid, chessboard, charuco, diskgrid, camcal_planes, camcal_setup, square_grid, ecocheck,
multi (several boards, targets.specs.multi);
each kind's module gives its frame and numbering.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable

import yaml

from rigcal.errors import FileFormatError, InputError
from rigcal.fileio import parse_yaml, read_text
from rigcal.targets.specs.aprilgrid import AprilGridSpec
from rigcal.targets.specs.boofcv import is_boofcv, spec_from_boofcv
from rigcal.targets.specs.base import (FORMAT_NAME, FORMAT_VERSION, SQUARE_UNIT, UNITS,
                                       TargetSpec)
from rigcal.targets.specs.camcal_setup import CamcalSetupSpec
from rigcal.targets.specs.charuco import CharucoSpec
from rigcal.targets.specs.chessboard import ChessboardSpec
from rigcal.targets.specs.disk_grids import CamcalPlanesSpec, DiskGridSpec
from rigcal.targets.specs.ecocheck import ECoCheckSpec
from rigcal.targets.specs.fields import REQUIRED, check_length, shown
from rigcal.targets.specs.multi import MultiBoardSpec, boards_from_document
from rigcal.targets.specs.square_grid import SquareGridSpec

BUILTIN_DIR = Path(__file__).resolve().parent

#: The kinds by name, in the order error messages list them.
SPEC_KINDS: dict[str, type[TargetSpec]] = {
    cls.kind: cls for cls in (AprilGridSpec, ChessboardSpec, CharucoSpec, DiskGridSpec,
                              CamcalPlanesSpec, CamcalSetupSpec, SquareGridSpec,
                              ECoCheckSpec, MultiBoardSpec)}


def _key_lines(text: str) -> tuple[dict[str, int], list[tuple[str, int]]]:
    """Top-level YAML key -> 1-based line, for error messages, and the keys given twice
    with the line of the repeat (the YAML loader silently keeps the last)."""
    try:
        node = yaml.compose(text)
    except (yaml.YAMLError, RecursionError):
        return {}, []
    if not isinstance(node, yaml.MappingNode):
        return {}, []
    lines: dict[str, int] = {}
    repeated = []
    for key, _ in node.value:
        if not isinstance(key, yaml.ScalarNode):
            continue
        if key.value in lines:
            repeated.append((key.value, key.start_mark.line + 1))
        lines.setdefault(key.value, key.start_mark.line + 1)
    return lines, repeated


def _spec_kind(document: dict, fail) -> tuple[str, type[TargetSpec]]:
    """(the key that names the kind, the spec class): rigcal's `kind`, or Kalibr's
    `target_type` (its "checkerboard" is our chessboard)."""
    kind_key = "kind" if "kind" in document else "target_type"
    if kind_key not in document:
        fail("missing: a target spec names its kind ('kind', or Kalibr's 'target_type'; "
             f"known: {', '.join(SPEC_KINDS)})", kind_key)
    kind = document[kind_key]
    if kind == "checkerboard":
        kind = "chessboard"            # Kalibr's name
    if not isinstance(kind, str) or kind not in SPEC_KINDS:
        fail(f"unknown target kind {shown(kind)}; known: {', '.join(SPEC_KINDS)}", kind_key)
    return kind_key, SPEC_KINDS[kind]


def _check_header(document: dict, fail) -> None:
    """rigcal's optional `format` and `version` fields."""
    if "format" in document and document["format"] != FORMAT_NAME:
        fail(f"must be {FORMAT_NAME!r}, got {shown(document['format'])}", "format")
    version = document.get("version", FORMAT_VERSION)
    if isinstance(version, bool) or version != FORMAT_VERSION:
        fail(f"unsupported version {shown(version)} (this rigcal reads {FORMAT_VERSION})",
             "version")


def _field_values(document: dict, cls, units: str, *, kalibr: bool, fail) -> dict[str, Any]:
    """The parsed values of cls.FIELDS given in `document` (lengths in metres); Kalibr's
    required fields must be there in a Kalibr file."""
    values: dict[str, Any] = {}
    for f in cls.FIELDS:
        key = next((k for k in (f.name, *f.aliases) if k in document), None)
        if key is None:
            if f.default == REQUIRED or (kalibr and f.kalibr):
                names = " or ".join(repr(k) for k in (f.name, *f.aliases))
                fail(f"required field is missing (kind {cls.kind}; {names})", f.name)
            continue
        try:
            value = f.parse(document[key], key)
            if f.is_length:
                value *= UNITS[units]
                check_length(value, key)
        except InputError as exc:
            fail(exc.message, key)
        values[f.name] = value
    return values


def spec_from_fields(document: dict, *, source: str = "<spec>", base_dir: str | Path = ".",
                     lines: dict[str, int] | None = None) -> TargetSpec:
    """Builds a spec from a YAML mapping; errors name `source`, the line and the field.

    rigcal's own specs (with `kind`) may hold only the kind's fields; Kalibr's files (with
    `target_type`) may carry fields rigcal does not use, which are ignored, but must give
    the fields Kalibr requires.
    """
    lines = lines or {}

    def fail(message, key):
        raise InputError(message, source=source, line=lines.get(key), field=key)

    if not isinstance(document, dict):
        raise InputError("a target spec must be a YAML mapping", source=source)
    odd_keys = [k for k in document if not isinstance(k, str)]
    if odd_keys:
        raise InputError(f"field names must be strings, got {shown(odd_keys[0])}",
                         source=source)
    kind_key, cls = _spec_kind(document, fail)
    kalibr = kind_key == "target_type" and "format" not in document
    _check_header(document, fail)
    units = document.get("units", "mm" if cls is CamcalSetupSpec else "m")
    if not isinstance(units, str) or units not in UNITS:
        fail(f"units must be one of {', '.join(UNITS)}, got {shown(units)}", "units")
    values = _field_values(document, cls, units, kalibr=kalibr, fail=fail)
    known = {"format", "version", "kind", "target_type", "units", "colSpacingMeters"}
    known.update(k for f in cls.FIELDS for k in (f.name, *f.aliases))
    unknown = sorted(set(document) - known, key=lambda k: (lines.get(k, 0), k))
    if unknown and not kalibr:
        fail(f"unknown field{'s' if len(unknown) > 1 else ''} {', '.join(unknown)} for kind "
             f"{cls.kind} (known: {', '.join(f.name for f in cls.FIELDS)})", unknown[0])
    if "colSpacingMeters" in document and document["colSpacingMeters"] != document.get(
            "rowSpacingMeters", document["colSpacingMeters"]):
        fail("rectangular squares are not supported: colSpacingMeters must equal "
             "rowSpacingMeters", "colSpacingMeters")
    if cls is CamcalSetupSpec:
        values.update(units=units, base_dir=str(base_dir))
    if units == SQUARE_UNIT:
        values.update(length_unit=SQUARE_UNIT)
    if cls is MultiBoardSpec and "boards" in values:   # each board is a spec of its own
        try:
            values["boards"] = boards_from_document(
                values["boards"], base_dir=Path(base_dir), source=source,
                build=spec_from_fields, resolve=resolve_spec)
        except InputError as exc:
            where = exc.field if exc.field and exc.field != "boards" else ""
            fail(f"{where}: {exc.message}" if where else exc.message, "boards")
    try:
        spec = cls(**values)
    except InputError as exc:
        fail(exc.message, exc.field)
    if cls is CamcalSetupSpec:
        try:
            spec.setup()
        except InputError as exc:
            if isinstance(exc, FileFormatError):
                raise
            fail(exc.message, "file")
    return spec


def load_spec(path: str | Path) -> TargetSpec:
    """Reads a target spec YAML (ours, Kalibr's aprilgrid/checkerboard yaml, or BoofCV's
    calibration_target.yaml: targets.specs.boofcv).
    InputError naming the file, the line and the field (rigcal.fileio's readers for
    UTF-8 and YAML syntax; a key given twice is refused too)."""
    path = Path(path)
    text = read_text(path, what="target spec")
    document = parse_yaml(text, source=str(path))
    lines, repeated = _key_lines(text)
    if repeated:
        key, line = repeated[0]
        raise FileFormatError("given twice (YAML keeps only the last)", source=str(path),
                              line=line, field=key)
    if is_boofcv(document):                       # BoofCV's calibration_target.yaml
        return spec_from_boofcv(document, text=text, source=str(path), known=SPEC_KINDS,
                                build=spec_from_fields)
    return spec_from_fields(document, source=str(path), base_dir=path.parent, lines=lines)


def format_spec(spec: TargetSpec) -> str:
    """YAML text of `spec` (lengths in metres)."""
    return yaml.safe_dump(spec.fields(), sort_keys=False)


def builtin_specs() -> dict[str, Path]:
    """Name -> path of the specs shipped in targets/specs/."""
    return {p.stem: p for p in sorted(BUILTIN_DIR.glob("*.yaml"))}


def resolve_spec(name_or_path: str | Path) -> TargetSpec:
    """A spec from a file path, or from the name of a built-in spec (e.g. "aprilgrid_6x6")."""
    builtin = builtin_specs()
    if str(name_or_path) in builtin:
        return load_spec(builtin[str(name_or_path)])
    path = Path(name_or_path)
    if not path.exists():
        raise InputError(f"no such target spec file, and not a built-in spec (built-in: "
                         f"{', '.join(builtin)})", source=str(name_or_path))
    return load_spec(path)


def spec_source(name_or_path: str | Path) -> Path:
    """The file behind `resolve_spec(name_or_path)`."""
    builtin = builtin_specs()
    return builtin[str(name_or_path)] if str(name_or_path) in builtin else Path(name_or_path)


def kinds() -> Iterable[str]:
    return tuple(SPEC_KINDS)
