"""Detection files (one JSON per image) and the registry of detectors by target kind.

Schema, format "rigcal-detections", version 1:

    {"format": "rigcal-detections", "version": 1,
     "image": "cam0/0001.png",            # as given on the command line
     "image_sha256": "<64 hex>",          # of the image file's bytes (the cache key)
     "image_size": [w, h],                # pixels
     "target": {"name": ..., "kind": ..., "fields_sha256": "<64 hex>"},
     "detector": {"name": "apriltag", "version": "1", "options": {...}},
     "orientation_known": true,           # optional (absent: false)
     "points": [{"id": 0, "x": 12.5, "y": 40.25, ...}, ...]}

Point ids are the target spec's (rigcal.targets.spec: point_ids()).  x, y: pixels, (0, 0) =
centre of the top-left pixel, x right, y down.  Optional per-point fields: "refined" (bool,
sub-pixel refinement succeeded), "ellipse" ([cx, cy, a, b, angle_rad]) and "covariance"
([[sxx, sxy], [sxy, syy]], px^2) for disk detectors.  "orientation_known": the detector decided
which way up the board is (tag ids, colour parity, an orientation dot); false when its ids may
be those of the board turned (a chessboard of even cols + rows, a disk grid without a dot):
rig.orientation then chooses.  Files written before it existed read as false, which costs
nothing when their ids were right.  Files are written atomically.

A detector is one `DetectorEntry` in DETECTORS, keyed by the spec kind it serves; a new kind
(e.g. the disk detector for "diskgrid" and "camcal_planes") is one more `register_detector`.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import re
from pathlib import Path
from typing import Any, Callable

import numpy as np

from rigcal.errors import InputError
from rigcal.fileio import Fields, atomic_write_json, parse_json, read_text, shown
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
    orientation_known  the ids are the board's as it lies, not possibly those of the board
                 turned (module docstring)
    """

    ids: np.ndarray
    pixels: np.ndarray
    refined: np.ndarray | None = None
    ellipses: np.ndarray | None = None
    covariances: np.ndarray | None = None
    problem: str = ""
    orientation_known: bool = True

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
    return PointSet(found.ids, found.pixels, problem=found.problem,
                    orientation_known=found.orientation_known)


def _register_builtin_detectors() -> None:
    if "aprilgrid" in DETECTORS:
        return
    from rigcal.targets import apriltag, charuco, chessboard, disks, ecocheck, square_grid
    register_detector(DetectorEntry("aprilgrid", "apriltag", apriltag.DETECTOR_VERSION,
                                    _detect_aprilgrid,
                                    lambda spec: _aprilgrid_options(spec).as_json()))
    register_detector(DetectorEntry("chessboard", "opencv-findChessboardCornersSB",
                                    chessboard.DETECTOR_VERSION, _detect_chessboard,
                                    lambda spec: chessboard.ChessboardOptions().as_json()))
    register_detector(DetectorEntry("charuco", "charuco", charuco.DETECTOR_VERSION,
                                    lambda image, spec: charuco.detect_charuco(image, spec),
                                    lambda spec: charuco.CharucoOptions().as_json()))
    register_detector(DetectorEntry("ecocheck", "ecocheck", ecocheck.DETECTOR_VERSION,
                                    lambda image, spec: ecocheck.detect_ecocheck(image, spec),
                                    lambda spec: ecocheck.ECoCheckOptions().as_json()))
    register_detector(DetectorEntry("square_grid", "rigcal-square-grid",
                                    square_grid.DETECTOR_VERSION, square_grid.detect_square_grid,
                                    lambda spec: square_grid.SquareGridOptions().as_json()))
    disks.register()
    from rigcal.targets import multi_detect
    register_detector(DetectorEntry("multi", "multi-board", multi_detect.DETECTOR_VERSION,
                                    multi_detect.detect_multi_board,
                                    multi_detect.multi_board_options))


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
            "orientation_known": bool(d.points.orientation_known),
            "points": [_point_json(d.points, i) for i in range(len(d.points))]}


def write_detections(path: str | Path, d: Detections) -> None:
    """Writes one detection file atomically."""
    atomic_write_json(path, detections_json(d))


# ----------------------------------------------------------------------------- reading

def _read_covariance(r: Fields, value: Any, field: str) -> np.ndarray:
    """A 2x2 point covariance (px^2): symmetric positive semi-definite."""
    c = r.numbers(value, field, (2, 2))
    scale = max(abs(c).max(), 1e-300)
    if abs(c[0, 1] - c[1, 0]) > 1e-9 * scale:
        r.fail(field, f"must be symmetric, got {c.tolist()}")
    if c[0, 0] < 0 or c[1, 1] < 0 or c[0, 0] * c[1, 1] - c[0, 1] ** 2 < -1e-12 * scale ** 2:
        r.fail(field, f"must be positive semi-definite, got {c.tolist()}")
    return c


def _read_ellipse(r: Fields, value: Any, field: str) -> np.ndarray:
    """[cx, cy, a, b, angle_rad] with semi-axes a, b > 0."""
    e = r.numbers(value, field, (5,))
    if not (e[2] > 0 and e[3] > 0):
        r.fail(field, f"semi-axes a, b must be > 0, got {e.tolist()}")
    return e


def _read_point(r: Fields, p: Any, where: str) -> tuple[int, list[float], dict[str, Any]]:
    """(id, [x, y], the optional fields present) of points[i]."""
    r.mapping(p, where)
    point_id = r.get(p, "id", f"{where}.id", int)
    if not 0 <= point_id < MAX_POINT_ID:
        r.fail(f"{where}.id", f"must be in 0..{MAX_POINT_ID - 1}, got {shown(point_id)}")
    optional: dict[str, Any] = {}
    if "refined" in p:
        optional["refined"] = r.get(p, "refined", f"{where}.refined", bool)
    if "ellipse" in p:
        optional["ellipse"] = _read_ellipse(r, p["ellipse"], f"{where}.ellipse")
    if "covariance" in p:
        optional["covariance"] = _read_covariance(r, p["covariance"], f"{where}.covariance")
    return point_id, [r.get(p, "x", f"{where}.x", float), r.get(p, "y", f"{where}.y", float)], \
        optional


def _read_points(r: Fields, raw: list) -> PointSet:
    ids, pixels, optional = [], [], []
    for i, p in enumerate(raw):
        point_id, pixel, extra = _read_point(r, p, f"points[{i}]")
        ids.append(point_id)
        pixels.append(pixel)
        optional.append(extra)
    if len(set(ids)) != len(ids):
        r.fail("points", "duplicate point ids")

    def column(name: str, empty_shape: tuple[int, ...], dtype):
        """The optional field `name` of every point (M, ...), None when no point has it."""
        given = [name in extra for extra in optional]
        if not any(given):
            return None
        if not all(given):
            r.fail("points", f"'{name}' given for some points only (missing at "
                   f"points[{given.index(False)}])")
        return np.array([extra[name] for extra in optional], dtype).reshape((-1,) + empty_shape)

    return PointSet(np.asarray(ids, int).reshape(-1), np.asarray(pixels, float).reshape(-1, 2),
                    column("refined", (), bool), column("ellipse", (5,), float),
                    column("covariance", (2, 2), float))


def parse_detections(document: Any, *, source: str = "<detections>") -> Detections:
    """A Detections from the parsed JSON; FileFormatError naming source and field."""
    r = Fields(source)
    r.header(document, FORMAT_NAME, FORMAT_VERSION)
    image = r.get(document, "image", "image", str)
    sha = r.get(document, "image_sha256", "image_sha256", str)
    if not _SHA256.match(sha):
        r.fail("image_sha256", "must be 64 lower-case hex digits")
    size = r.get(document, "image_size", "image_size", list)
    if len(size) != 2 or any(isinstance(v, bool) or not isinstance(v, int) or v <= 0
                             for v in size):
        r.fail("image_size", f"must be [width, height], positive integers, got {shown(size)}")
    try:
        check_image_size(*size, source=source)
    except InputError as exc:
        r.fail("image_size", exc.message)
    target = r.get(document, "target", "target", dict)
    detector = r.get(document, "detector", "detector", dict)
    points = _read_points(r, r.get(document, "points", "points", list))
    known = "orientation_known" in document and r.get(document, "orientation_known",
                                                      "orientation_known", bool)
    points = dataclasses.replace(points, orientation_known=known)
    w, h = size
    outside = ~np.all((points.pixels > -1) & (points.pixels < [w, h]), axis=1)
    if outside.any():
        i = int(np.argmax(outside))
        r.fail("points", f"a point lies outside the {w}x{h} image (points[{i}] at "
               f"{points.pixels[i].tolist()})")
    return Detections(
        image, sha, (w, h),
        TargetInfo(*(r.get(target, key, f"target.{key}", str)
                     for key in ("name", "kind", "fields_sha256"))),
        DetectorInfo(r.get(detector, "name", "detector.name", str),
                     r.get(detector, "version", "detector.version", str),
                     r.get(detector, "options", "detector.options", dict)),
        points)


def read_detections(path: str | Path) -> Detections:
    """Reads one detection file; InputError naming the file when it cannot be read,
    FileFormatError naming the file and the line (JSON syntax, not UTF-8) or the field."""
    source = str(path)
    document = parse_json(read_text(path, what="detection file"), source=source)
    return parse_detections(document, source=source)
