"""Detection files (one JSON per image) and the registry of detectors by target kind.

Schema, format "rigcal-detections", version 1:

    {"format": "rigcal-detections", "version": 1,
     "image": "cam0/0001.png",            # as given on the command line
     "image_sha256": "<64 hex>",          # of the image file's bytes (the cache key)
     "image_size": [w, h],                # pixels
     "target": {"name": ..., "kind": ..., "fields_sha256": "<64 hex>"},
     "detector": {"name": "apriltag", "version": "1", "options": {...}},
     "points": [{"id": 0, "x": 12.5, "y": 40.25, ...}, ...]}

Point ids are the target spec's (rigcal.targets.spec: point_ids()).  x, y: pixels, (0, 0) =
centre of the top-left pixel, x right, y down.  Optional per-point fields: "refined" (bool,
sub-pixel refinement succeeded), "ellipse" ([cx, cy, a, b, angle_rad]) and "covariance"
([[sxx, sxy], [sxy, syy]], px^2) for disk detectors.  Files are written atomically.

A detector is one `DetectorEntry` in DETECTORS, keyed by the spec kind it serves; a new kind
(e.g. the disk detector for "diskgrid" and "camcal_planes") is one more `register_detector`.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import re
from pathlib import Path
from typing import Any, Callable

import numpy as np

from rigcal.errors import FileFormatError, InputError
from rigcal.fileio import atomic_write_json, parse_json, read_text
from rigcal.targets.images import check_image_size

FORMAT_NAME = "rigcal-detections"
FORMAT_VERSION = 1
_SHA256 = re.compile(r"^[0-9a-f]{64}$")
#: Point ids are spec point ids (int32 in the native code): 0 <= id < 2**31.
MAX_POINT_ID = 2 ** 31


@dataclasses.dataclass(frozen=True)
class PointSet:
    """Points found in one image (M points).

    ids          (M,) int, unique
    pixels       (M, 2) float
    refined      (M,) bool or None
    ellipses     (M, 5) [cx, cy, a, b, angle] or None
    covariances  (M, 2, 2) px^2 or None
    problem      why a detector refused what it found ("" otherwise); not written to files
    """

    ids: np.ndarray
    pixels: np.ndarray
    refined: np.ndarray | None = None
    ellipses: np.ndarray | None = None
    covariances: np.ndarray | None = None
    problem: str = ""

    def __len__(self) -> int:
        return len(self.ids)


def empty_points() -> PointSet:
    return PointSet(np.zeros(0, int), np.zeros((0, 2)))


@dataclasses.dataclass(frozen=True)
class DetectorInfo:
    name: str
    version: str
    options: dict[str, Any]


@dataclasses.dataclass(frozen=True)
class TargetInfo:
    name: str
    kind: str
    fields_sha256: str


@dataclasses.dataclass(frozen=True)
class Detections:
    """One detection file."""

    image: str
    image_sha256: str
    image_size: tuple[int, int]
    target: TargetInfo
    detector: DetectorInfo
    points: PointSet


# ----------------------------------------------------------------------------- registry

@dataclasses.dataclass(frozen=True)
class DetectorEntry:
    """A detector for one target kind.

    detect(image (H, W[, 3]) array, spec) -> PointSet with the spec's point ids
    options(spec) -> the JSON-ready options it will use (recorded, and part of the cache key)
    """

    kind: str
    name: str
    version: str
    detect: Callable[[np.ndarray, Any], PointSet]
    options: Callable[[Any], dict[str, Any]]


DETECTORS: dict[str, DetectorEntry] = {}


def register_detector(entry: DetectorEntry) -> DetectorEntry:
    DETECTORS[entry.kind] = entry
    return entry


def detector_for(spec) -> DetectorEntry:
    """The registered detector of spec.kind; InputError naming the kind when there is none."""
    _register_builtin_detectors()
    try:
        return DETECTORS[spec.kind]
    except KeyError:
        raise InputError(f"no detector for target kind {spec.kind!r} yet (detectors exist for: "
                         f"{', '.join(sorted(DETECTORS))})", source="--target") from None


def _aprilgrid_options(spec):
    from rigcal.targets.apriltag_passes import APRILGRID_PASSES, PLAIN_TAG_PASSES, AprilTagOptions
    family = spec.family if spec.family.startswith("tag") else f"tag{spec.family}"
    # The dilation passes cut the contacts of Kalibr's corner squares (targets/apriltag_passes.py).
    passes = APRILGRID_PASSES if spec.cornerSquares else PLAIN_TAG_PASSES
    return AprilTagOptions(family=family, black_border_bits=spec.borderBits, passes=passes)


def _detect_aprilgrid(image, spec) -> PointSet:
    from rigcal.targets.aprilgrid_layout import assemble_aprilgrid
    from rigcal.targets.apriltag import detect_aprilgrid
    tag_corners = spec.corner_positions().reshape(-1, 4, 3)
    # libapriltag, then the grid completed from decoded neighbours (targets/apriltag.py).
    tags = detect_aprilgrid(image, tag_corners, options=_aprilgrid_options(spec),
                            corner_squares=spec.cornerSquares)
    grid = assemble_aprilgrid(tags, tag_corners)
    on_grid = tags.ids < spec.num_tags
    refined = np.repeat(tags.refined[on_grid], 4)
    covariance = tags.covariance[on_grid].reshape(-1, 2, 2)   # same order as grid's points
    known = np.all(np.isfinite(covariance), axis=(1, 2))
    return PointSet(grid.ids, grid.pixels, refined=refined,
                    covariances=covariance if known.all() and len(known) else None)


def _detect_chessboard(image, spec) -> PointSet:
    from rigcal.targets.chessboard import detect_chessboard
    found = detect_chessboard(image, cols=spec.cols, rows=spec.rows)
    return PointSet(found.ids, found.pixels, problem=found.problem)


def _register_builtin_detectors() -> None:
    if "aprilgrid" in DETECTORS:
        return
    from rigcal.targets import apriltag, chessboard, disks
    register_detector(DetectorEntry("aprilgrid", "apriltag", apriltag.DETECTOR_VERSION,
                                    _detect_aprilgrid,
                                    lambda spec: _aprilgrid_options(spec).as_json()))
    register_detector(DetectorEntry("chessboard", "opencv-findChessboardCornersSB",
                                    chessboard.DETECTOR_VERSION, _detect_chessboard,
                                    lambda spec: chessboard.ChessboardOptions().as_json()))
    disks.register()


# ----------------------------------------------------------------------------- hashing

def sha256_of_file(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def target_info(spec) -> TargetInfo:
    fields = json.dumps(spec.fields(), sort_keys=True, default=str)
    return TargetInfo(str(getattr(spec, "name", spec.kind)), spec.kind,
                      hashlib.sha256(fields.encode()).hexdigest())


# ----------------------------------------------------------------------------- writing

def _point_json(points: PointSet, i: int) -> dict[str, Any]:
    entry: dict[str, Any] = {"id": int(points.ids[i]), "x": float(points.pixels[i, 0]),
                             "y": float(points.pixels[i, 1])}
    if points.refined is not None:
        entry["refined"] = bool(points.refined[i])
    if points.ellipses is not None:
        entry["ellipse"] = [float(v) for v in points.ellipses[i]]
    if points.covariances is not None:
        entry["covariance"] = np.asarray(points.covariances[i], float).tolist()
    return entry


def detections_json(d: Detections) -> dict[str, Any]:
    return {"format": FORMAT_NAME, "version": FORMAT_VERSION, "image": d.image,
            "image_sha256": d.image_sha256, "image_size": [int(v) for v in d.image_size],
            "target": dataclasses.asdict(d.target), "detector": dataclasses.asdict(d.detector),
            "points": [_point_json(d.points, i) for i in range(len(d.points))]}


def write_detections(path: str | Path, d: Detections) -> None:
    """Writes one detection file atomically."""
    atomic_write_json(path, detections_json(d))


# ----------------------------------------------------------------------------- reading

class _Reader:
    """Field checks that name the file and the field."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, message: str, field: str):
        raise FileFormatError(message, source=self.source, field=field)

    def get(self, obj: dict, key: str, kind, where: str = ""):
        field = f"{where}.{key}" if where else key
        if key not in obj:
            self.fail("missing", field)
        value = obj[key]
        if kind is float:
            number = _finite_number(value)
            if number is None:
                self.fail(f"must be a finite number, got {_shown(value)}", field)
            return number
        if kind is int and (isinstance(value, bool) or not isinstance(value, int)):
            self.fail(f"must be an integer, got {_shown(value)}", field)
        if kind is not int and not isinstance(value, kind):
            self.fail(f"must be {kind.__name__}, got {type(value).__name__}", field)
        return value

    def numbers(self, value: Any, shape: tuple[int, ...], field: str) -> np.ndarray:
        """`value`, nested JSON lists of finite numbers of `shape`, as a float array
        (checked element by element: numpy would take true as 1 and refuse ragged rows
        with a ValueError)."""
        def valid(v, dims) -> bool:
            if not dims:
                return _finite_number(v) is not None
            return isinstance(v, list) and len(v) == dims[0] and all(valid(x, dims[1:])
                                                                     for x in v)
        if not valid(value, shape):
            self.fail(f"must be finite numbers of shape {shape}, got {_shown(value)}", field)
        return np.array(value, float)


def _finite_number(value: Any) -> float | None:
    """`value` as a float if it is a finite JSON number (not a bool), else None."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        number = float(value)
    except OverflowError:       # a JSON integer beyond the float range
        return None
    return number if math.isfinite(number) else None


def _shown(value: Any, limit: int = 60) -> str:
    """repr(value), cut to `limit` characters (a damaged file may hold a huge value)."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _read_covariance(r: _Reader, value: Any, field: str) -> np.ndarray:
    """A 2x2 point covariance (px^2): symmetric positive semi-definite."""
    c = r.numbers(value, (2, 2), field)
    scale = max(abs(c).max(), 1e-300)
    if abs(c[0, 1] - c[1, 0]) > 1e-9 * scale:
        r.fail(f"must be symmetric, got {c.tolist()}", field)
    if c[0, 0] < 0 or c[1, 1] < 0 or c[0, 0] * c[1, 1] - c[0, 1] ** 2 < -1e-12 * scale ** 2:
        r.fail(f"must be positive semi-definite, got {c.tolist()}", field)
    return c


def _read_ellipse(r: _Reader, value: Any, field: str) -> np.ndarray:
    """[cx, cy, a, b, angle_rad] with semi-axes a, b > 0."""
    e = r.numbers(value, (5,), field)
    if not (e[2] > 0 and e[3] > 0):
        r.fail(f"semi-axes a, b must be > 0, got {e.tolist()}", field)
    return e


def _read_point(r: _Reader, p: Any, where: str) -> tuple[int, list[float], dict[str, Any]]:
    """(id, [x, y], the optional fields present) of points[i]."""
    if not isinstance(p, dict):
        r.fail("must be an object", where)
    point_id = r.get(p, "id", int, where)
    if not 0 <= point_id < MAX_POINT_ID:
        r.fail(f"must be in 0..{MAX_POINT_ID - 1}, got {_shown(point_id)}", f"{where}.id")
    optional: dict[str, Any] = {}
    if "refined" in p:
        optional["refined"] = r.get(p, "refined", bool, where)
    if "ellipse" in p:
        optional["ellipse"] = _read_ellipse(r, p["ellipse"], f"{where}.ellipse")
    if "covariance" in p:
        optional["covariance"] = _read_covariance(r, p["covariance"], f"{where}.covariance")
    return point_id, [r.get(p, "x", float, where), r.get(p, "y", float, where)], optional


def _read_points(r: _Reader, raw: list) -> PointSet:
    ids, pixels, optional = [], [], []
    for i, p in enumerate(raw):
        point_id, pixel, extra = _read_point(r, p, f"points[{i}]")
        ids.append(point_id)
        pixels.append(pixel)
        optional.append(extra)
    if len(set(ids)) != len(ids):
        r.fail("duplicate point ids", "points")

    def column(name: str, empty_shape: tuple[int, ...], dtype):
        """The optional field `name` of every point (M, ...), None when no point has it."""
        given = [name in extra for extra in optional]
        if not any(given):
            return None
        if not all(given):
            r.fail(f"'{name}' given for some points only (missing at points[{given.index(False)}])",
                   "points")
        return np.array([extra[name] for extra in optional], dtype).reshape((-1,) + empty_shape)

    return PointSet(np.asarray(ids, int).reshape(-1), np.asarray(pixels, float).reshape(-1, 2),
                    column("refined", (), bool), column("ellipse", (5,), float),
                    column("covariance", (2, 2), float))


def parse_detections(document: Any, *, source: str = "<detections>") -> Detections:
    """A Detections from the parsed JSON; FileFormatError naming source and field."""
    r = _Reader(source)
    if not isinstance(document, dict):
        r.fail("must be a JSON object", "<top>")
    if document.get("format") != FORMAT_NAME:
        r.fail(f"must be {FORMAT_NAME!r}, got {document.get('format')!r}", "format")
    version = r.get(document, "version", int)
    if version != FORMAT_VERSION:
        r.fail(f"unsupported version {version} (this rigcal reads {FORMAT_VERSION})", "version")
    image = r.get(document, "image", str)
    sha = r.get(document, "image_sha256", str)
    if not _SHA256.match(sha):
        r.fail("must be 64 lower-case hex digits", "image_sha256")
    size = r.get(document, "image_size", list)
    if len(size) != 2 or any(isinstance(v, bool) or not isinstance(v, int) or v <= 0
                             for v in size):
        r.fail(f"must be [width, height], positive integers, got {_shown(size)}", "image_size")
    try:
        check_image_size(*size, source=source)
    except InputError as exc:
        r.fail(exc.message, "image_size")
    target = r.get(document, "target", dict)
    detector = r.get(document, "detector", dict)
    points = _read_points(r, r.get(document, "points", list))
    w, h = size
    outside = ~np.all((points.pixels > -1) & (points.pixels < [w, h]), axis=1)
    if outside.any():
        i = int(np.argmax(outside))
        r.fail(f"a point lies outside the {w}x{h} image (points[{i}] at "
               f"{points.pixels[i].tolist()})", "points")
    return Detections(
        image, sha, (w, h),
        TargetInfo(r.get(target, "name", str, "target"), r.get(target, "kind", str, "target"),
                   r.get(target, "fields_sha256", str, "target")),
        DetectorInfo(r.get(detector, "name", str, "detector"),
                     r.get(detector, "version", str, "detector"),
                     r.get(detector, "options", dict, "detector")),
        points)


def read_detections(path: str | Path) -> Detections:
    """Reads one detection file; InputError naming the file when it cannot be read,
    FileFormatError naming the file and the line (JSON syntax, not UTF-8) or the field."""
    source = str(path)
    document = parse_json(read_text(path, what="detection file"), source=source)
    return parse_detections(document, source=source)
