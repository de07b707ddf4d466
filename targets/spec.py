"""Calibration-target specs: one YAML file per target, read alike by detector, solver,
renderer and printer.

Every spec gives
  points()       (N, 3) feature reference points in the target frame, metres
  point_ids()    (N,) int ids (what detections and solvers index by)
  circles()      Circles (disk features: centre + two semi-axis vectors) or None
  surfaces()     planar patches with their black-on-white marks, for render and print
  front_normal() (3,) mean direction, in the target frame, from which it is viewed

Kinds (a registry, `SPEC_KINDS`; the YAML field `kind` — or Kalibr's `target_type` —
selects one). Each kind keeps the frame of the peer whose files it reads:

aprilgrid (Kalibr, aslam_cameras_april GridCalibrationTargetAprilgrid.cpp and
    kalibr_create_target_pdf): fields tagCols, tagRows, tagSize [m, edge of a tag's
    black square], tagSpacing [gap / tagSize], family 36h11; ours: borderBits (2, as
    Kalibr prints; 1 for libapriltag-3-style tags), cornerSquares (Kalibr's black
    squares of side tagSpacing*tagSize touching each tag corner), margin.
    Frame: origin at the outer bottom-left corner of tag 0's black square, x right,
    y UP on the printed page, z out of the page (towards the viewer). Tags are
    numbered row by row from the bottom-left: tag (col i, row j) has id j*tagCols + i,
    its lower-left corner at ((1+tagSpacing)*tagSize*i, (1+tagSpacing)*tagSize*j).
    Point id = 4*tag_id + corner, corner 0 (x0,y0), 1 (x0+s,y0), 2 (x0+s,y0+s),
    3 (x0,y0+s): the counter-clockwise order of libapriltag's p[0..3] that Kalibr's
    computeObservation maps to its grid points (`kalibr_point_index` converts).
    Each tag is printed upright: bit row 0 (MSB first) at the top (largest y).
chessboard (OpenCV): cols x rows inner corners, square size; origin at inner corner 0,
    x along a row, y down the page, z into the board; id = row*cols + col; the outer
    square at the top-left is black.
diskgrid: cols x rows black disks (radius) at pitch `spacing`; origin at the centre of
    disk 0, x right, y down, z into the board; id = row*cols + col. Orientation: a small
    disk (radius/2) at the centre of the cell between disks 0, 1, cols, cols+1 — not a
    feature, it breaks the 180-degree symmetry for the detector.
camcal_planes (CamCal manual §4.4): two orthogonal faces of cols x rows disks each,
    opened towards the camera like a book; origin at the upper-left corner of the
    object, x right, y down, z away from the viewer; the left face is z = 0
    (0 <= x <= W), the right face is x = W (-W <= z <= 0), W the face width. Disks are
    numbered as CamCal lists them: face by face from left to right, each face row by
    row from the top, each row from left to right (for the right face: from the fold
    outwards).
camcal_setup: a CamCal setup file (`file`, relative to the YAML; `units`, default mm):
    type 0 = points, type 1 = circles (centre + two semi-axes); see read_camcal_setup.

Lengths are metres unless the YAML says `units: mm` (or cm); converted when read.
"""
from __future__ import annotations

import abc
import dataclasses
import functools
import math
from pathlib import Path
from typing import Any, Callable, ClassVar, Iterable

import numpy as np
import yaml

from rigcal.errors import FileFormatError, InputError
from rigcal.fileio import parse_yaml, read_text

FORMAT_NAME = "rigcal-target"
FORMAT_VERSION = 1
UNITS = {"m": 1.0, "cm": 1e-2, "mm": 1e-3}
BUILTIN_DIR = Path(__file__).resolve().parent / "specs"

AlbedoFn = Callable[[np.ndarray], np.ndarray]
REQUIRED = "<required>"


# ----------------------------------------------------------------------------- results

@dataclasses.dataclass(frozen=True)
class Circles:
    """Disk features (CamCal type 1): centre and two semi-axis vectors, target frame, metres.

    centres, axis_u, axis_v: (N, 3). A circle has |axis_u| = |axis_v| = radius, u ⟂ v;
    the boundary is centre + cos(a) axis_u + sin(a) axis_v.
    """

    centres: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray

    @property
    def radii(self) -> np.ndarray:
        """(N,) mean semi-axis length, metres."""
        return 0.5 * (np.linalg.norm(self.axis_u, axis=-1) + np.linalg.norm(self.axis_v, axis=-1))

    @property
    def normals(self) -> np.ndarray:
        """(N, 3) unit normals u x v."""
        n = np.cross(self.axis_u, self.axis_v)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    def boundary(self, num_samples: int) -> np.ndarray:
        """(N, num_samples, 3) points on every boundary, evenly spaced in angle."""
        a = np.linspace(0.0, 2 * np.pi, num_samples, endpoint=False)
        return (self.centres[:, None] + np.cos(a)[None, :, None] * self.axis_u[:, None]
                + np.sin(a)[None, :, None] * self.axis_v[:, None])


@dataclasses.dataclass(frozen=True)
class Surface:
    """One flat patch of a target: a white board with black marks.

    A point at surface coordinates (u, v) in [0, size[0]] x [0, size[1]] (metres) is
    origin + u axis_u + v axis_v in the target frame. `albedo(uv (..., 2)) -> (...)`
    gives 1 (white) or 0 (black); `circles (K, 3)` rows (u, v, r) and `rects (K, 4)`
    rows (u, v, width, height) are the same black marks as vector shapes (printer).
    `front_normal` (3,) points to the side the marks are printed on.
    """

    origin: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray
    size: tuple[float, float]
    front_normal: np.ndarray
    albedo: AlbedoFn
    circles: np.ndarray
    rects: np.ndarray

    def to_target(self, uv: np.ndarray) -> np.ndarray:
        """(..., 2) surface coordinates -> (..., 3) target-frame points."""
        uv = np.asarray(uv, float)
        return self.origin + uv[..., :1] * self.axis_u + uv[..., 1:] * self.axis_v


# ----------------------------------------------------------------------------- fields

@dataclasses.dataclass(frozen=True)
class Field:
    """One YAML field of a spec kind: its name, aliases (Kalibr's names), parser, default.

    kalibr: Kalibr's own target file must give it (its parser requires it), so a Kalibr
    file without it is refused rather than read with rigcal's default.
    """

    name: str
    parse: Callable[[Any, str], Any]
    default: Any = None          # REQUIRED: the field must be given
    aliases: tuple[str, ...] = ()
    is_length: bool = False
    kalibr: bool = False


#: Most features along one side of a grid target (a 1000 x 1000 grid is already 10^6 points).
MAX_GRID_SIDE = 1000
#: Lengths (metres, after `units`) outside this range are a unit mix-up or a damaged file,
#: not a target: 1 um marks, 1 km boards; also the bound on CamCal setup coordinates.
MIN_LENGTH_M, MAX_LENGTH_M = 1e-6, 1e3


def _shown(value: Any, limit: int = 60) -> str:
    """repr(value), cut to `limit` characters (a damaged file may hold a huge value)."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _number(value) -> float | None:
    """`value` as a finite float if it is a YAML number (not a bool), else None."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        number = float(value)
    except OverflowError:       # an integer beyond the float range
        return None
    return number if math.isfinite(number) else None


def _not_a_number(value) -> str:
    """'got <value>' for a value that should be a number, with YAML 1.1's trap spelled out:
    1e-3 (an exponent without a sign) and quoted numbers are text."""
    hint = ""
    if isinstance(value, str):
        try:
            float(value)
            hint = (" (text, not a number: YAML reads quoted numbers and exponents without a "
                    "sign, like 1e-3, as text; write 0.001 or 1.0e-3)")
        except ValueError:
            pass
    return f"got {_shown(value)}{hint}"


def _positive_int(minimum: int = 1, maximum: int = MAX_GRID_SIDE):
    def parse(value, name):
        if isinstance(value, bool) or not isinstance(value, int) or not \
                minimum <= value <= maximum:
            raise InputError(f"must be an integer in {minimum}..{maximum}, "
                             f"{_not_a_number(value)}", field=name)
        return value
    return parse


def _positive_float(value, name):
    number = _number(value)
    if number is None or number <= 0:
        raise InputError(f"must be a positive finite number, {_not_a_number(value)}",
                         field=name)
    return number


def _non_negative_float(value, name):
    number = _number(value)
    if number is None or number < 0:
        raise InputError(f"must be a finite number >= 0, {_not_a_number(value)}", field=name)
    return number


def _boolean(value, name):
    if not isinstance(value, bool):
        raise InputError(f"must be true or false, got {_shown(value)}", field=name)
    return value


def _family(value, name):
    if not isinstance(value, str) or value.lower() not in ("36h11", "t36h11", "tag36h11"):
        raise InputError(f"only the tag36h11 family is supported, got {_shown(value)}",
                         field=name)
    return "36h11"


def _text(value, name):
    if not isinstance(value, str) or not value:
        raise InputError(f"must be a non-empty string, got {_shown(value)}", field=name)
    return value


def _check_length(metres: float, name: str) -> None:
    """InputError unless a length (m) is 0 (margins) or within MIN_LENGTH_M..MAX_LENGTH_M."""
    if metres != 0 and not MIN_LENGTH_M <= metres <= MAX_LENGTH_M:
        raise InputError(f"{metres:g} m is not a target's size (between {MIN_LENGTH_M:g} and "
                         f"{MAX_LENGTH_M:g} m; check `units`)", field=name)


# ----------------------------------------------------------------------------- base

class TargetSpec(abc.ABC):
    """Base of every spec kind; concrete kinds are frozen dataclasses with FIELDS."""

    kind: ClassVar[str]
    feature_type: ClassVar[str]          # "corner" | "disk" | "point"
    FIELDS: ClassVar[tuple[Field, ...]]

    @abc.abstractmethod
    def points(self) -> np.ndarray:
        """(N, 3) feature reference points, target frame, metres."""

    def point_ids(self) -> np.ndarray:
        """(N,) int ids of the features, in points() order."""
        return np.arange(len(self.points()))

    def circles(self) -> Circles | None:
        """The disk features (same order as points()), or None for corner targets."""
        return None

    @abc.abstractmethod
    def surfaces(self) -> tuple[Surface, ...]:
        """The printed patches, for the renderer and the printer."""

    def front_normal(self) -> np.ndarray:
        """(3,) unit mean viewing direction (from the target towards a camera)."""
        n = np.sum([s.front_normal for s in surfaces_of(self)], axis=0)
        return n / np.linalg.norm(n)

    def page_down(self) -> np.ndarray:
        """(3,) unit direction, target frame, that points down the printed page (upright view)."""
        return np.array([0.0, 1.0, 0.0])

    def fields(self) -> dict[str, Any]:
        """The YAML fields (lengths in metres), as load_spec reads them back."""
        return {"format": FORMAT_NAME, "version": FORMAT_VERSION, "kind": self.kind,
                **{f.name: getattr(self, f.name) for f in self.FIELDS}}


SPEC_KINDS: dict[str, type[TargetSpec]] = {}


@functools.lru_cache(maxsize=32)
def surfaces_of(spec: TargetSpec) -> tuple[Surface, ...]:
    """spec.surfaces(), built once per (frozen, hashable) spec."""
    return tuple(spec.surfaces())


def _register(cls):
    SPEC_KINDS[cls.kind] = cls
    return cls


# ----------------------------------------------------------------------------- albedo helpers

def _disk_albedo(centres_uv: np.ndarray, radii: np.ndarray) -> AlbedoFn:
    """Albedo of non-overlapping black disks on white, by nearest-centre look-up."""
    from scipy.spatial import cKDTree
    tree = cKDTree(centres_uv)
    reach = float(np.max(radii)) * (1 + 1e-12)
    padded = np.append(radii, -1.0)                     # index len(radii) = no disk in reach

    def albedo(uv):
        # the nearest centre decides: exact for non-overlapping disks whose gaps exceed
        # the largest radius (checked by the layouts that use it)
        dist, idx = tree.query(uv.reshape(-1, 2), k=1, distance_upper_bound=reach, workers=2)
        inside = dist <= padded[idx]
        return np.where(inside, 0.0, 1.0).reshape(uv.shape[:-1])
    return albedo


def _board(origin, axis_u, axis_v, size, front, albedo, circles=(), rects=()) -> Surface:
    return Surface(np.asarray(origin, float), np.asarray(axis_u, float),
                   np.asarray(axis_v, float), (float(size[0]), float(size[1])),
                   np.asarray(front, float), albedo,
                   np.asarray(circles, float).reshape(-1, 3), np.asarray(rects, float).reshape(-1, 4))


# ----------------------------------------------------------------------------- AprilGrid

@_register
@dataclasses.dataclass(frozen=True)
class AprilGridSpec(TargetSpec):
    """Kalibr AprilGrid (see the module docstring for frame, numbering and corner order)."""

    tagCols: int = 6
    tagRows: int = 6
    tagSize: float = 0.088
    tagSpacing: float = 0.3
    family: str = "36h11"
    borderBits: int = 2
    cornerSquares: bool = True
    margin: float = 0.02
    name: str = "aprilgrid"

    kind: ClassVar[str] = "aprilgrid"
    feature_type: ClassVar[str] = "corner"
    FIELDS: ClassVar[tuple[Field, ...]] = (
        Field("tagCols", _positive_int(), 6, kalibr=True),
        Field("tagRows", _positive_int(), 6, kalibr=True),
        Field("tagSize", _positive_float, 0.088, is_length=True, kalibr=True),
        Field("tagSpacing", _positive_float, 0.3, kalibr=True),
        Field("family", _family, "36h11", aliases=("tagFamily",)),
        Field("borderBits", _positive_int(), 2),
        Field("cornerSquares", _boolean, True),
        Field("margin", _non_negative_float, 0.02, is_length=True),
        Field("name", _text, "aprilgrid"))

    def __post_init__(self):
        from rigcal.targets import tag36h11
        if self.tagCols * self.tagRows > tag36h11.num_tags():
            raise InputError(f"{self.tagCols}x{self.tagRows} tags exceed the "
                             f"{tag36h11.num_tags()} codes of tag36h11", field="tagCols")
        if self.tagSpacing > 1.0:
            raise InputError(f"must be in (0, 1] (a fraction of tagSize), got {self.tagSpacing}",
                             field="tagSpacing")
        if self.borderBits > 2:
            raise InputError(f"must be 1 or 2, got {self.borderBits}", field="borderBits")

    @property
    def num_tags(self) -> int:
        return self.tagCols * self.tagRows

    @property
    def pitch(self) -> float:
        """Distance between the lower-left corners of neighbouring tags, metres."""
        return (1.0 + self.tagSpacing) * self.tagSize

    def tag_origins(self) -> np.ndarray:
        """(T, 2) lower-left corner (x, y) of every tag's black square, by tag id."""
        ids = np.arange(self.num_tags)
        return np.stack([ids % self.tagCols, ids // self.tagCols], axis=-1) * self.pitch

    def corner_positions(self) -> np.ndarray:
        """(4T, 3) tag corners; row 4*tag_id + corner (corner order in the module doc)."""
        offsets = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float) * self.tagSize
        xy = (self.tag_origins()[:, None, :] + offsets[None]).reshape(-1, 2)
        return np.column_stack([xy, np.zeros(len(xy))])

    def points(self) -> np.ndarray:
        return self.corner_positions()

    def page_down(self) -> np.ndarray:
        return np.array([0.0, -1.0, 0.0])          # Kalibr's y points up the page

    def kalibr_point_index(self, point_ids) -> np.ndarray:
        """Kalibr's grid-point index (row-major over 2*tagRows x 2*tagCols) of our point ids."""
        point_ids = np.asarray(point_ids, int)
        tag, corner = point_ids // 4, point_ids % 4
        cols = 2 * self.tagCols
        base = (tag // self.tagCols) * 2 * cols + (tag % self.tagCols) * 2
        return base + np.array([0, 1, cols + 1, cols])[corner]

    def _tag_cells(self) -> np.ndarray:
        """(T, 6+2*borderBits, same) uint8 tag images, 1 white; row 0 = top of the tag."""
        from rigcal.targets import tag36h11
        codes = tag36h11.all_tag_bits(self.num_tags)[:, 1:7, 1:7]   # the 6x6 data bits
        b = self.borderBits
        cells = np.zeros((self.num_tags, 6 + 2 * b, 6 + 2 * b), np.uint8)
        cells[:, b:b + 6, b:b + 6] = codes
        return cells

    def _extent(self) -> tuple[float, float, float]:
        """(low, width, height): board corner offset from the origin and board size."""
        pad = (self.tagSpacing * self.tagSize if self.cornerSquares else 0.0) + self.margin
        width = (self.tagCols - 1) * self.pitch + self.tagSize + 2 * pad
        height = (self.tagRows - 1) * self.pitch + self.tagSize + 2 * pad
        return -pad, width, height

    def surfaces(self) -> tuple[Surface, ...]:
        low, width, height = self._extent()
        cells, origins = self._tag_cells(), self.tag_origins()
        n_cells = cells.shape[1]
        bit = self.tagSize / n_cells
        square = self.tagSpacing * self.tagSize

        def albedo(uv):
            x, y = uv[..., 0] + low, uv[..., 1] + low
            col = np.floor(x / self.pitch).astype(int)
            row = np.floor(y / self.pitch).astype(int)
            lx, ly = x - col * self.pitch, y - row * self.pitch
            in_grid = (col >= 0) & (col < self.tagCols) & (row >= 0) & (row < self.tagRows)
            in_tag = in_grid & (lx < self.tagSize) & (ly < self.tagSize)
            tag = np.clip(row, 0, self.tagRows - 1) * self.tagCols + np.clip(col, 0, self.tagCols - 1)
            cx = np.clip((lx / bit).astype(int), 0, n_cells - 1)
            cy = np.clip(n_cells - 1 - (ly / bit).astype(int), 0, n_cells - 1)
            value = np.where(in_tag, cells[tag, cy, cx], 1).astype(float)
            if self.cornerSquares:
                value = np.where(self._in_corner_square(x, y), 0.0, value)
            return value

        rects = [self._tag_rects(cells[t], origins[t], bit, low) for t in range(self.num_tags)]
        if self.cornerSquares:
            rects.append(self._corner_square_rects(low, square))
        return (_board([low, low, 0], [1, 0, 0], [0, 1, 0], (width, height), [0, 0, 1], albedo,
                       rects=np.concatenate(rects)),)

    def _in_corner_square(self, x, y) -> np.ndarray:
        """True inside Kalibr's corner squares (in the gaps at every tag corner)."""
        square = self.tagSpacing * self.tagSize
        # gap index g: the gap between tag g-1 and tag g starts at g*pitch - square.
        gx = np.floor((x + square) / self.pitch).astype(int)
        gy = np.floor((y + square) / self.pitch).astype(int)
        in_gap_x = (x + square - gx * self.pitch) < square
        in_gap_y = (y + square - gy * self.pitch) < square
        ok_x = (gx >= 0) & (gx <= self.tagCols)
        ok_y = (gy >= 0) & (gy <= self.tagRows)
        return in_gap_x & in_gap_y & ok_x & ok_y

    def _corner_square_rects(self, low, square) -> np.ndarray:
        g = np.arange(self.tagCols + 1) * self.pitch - square
        h = np.arange(self.tagRows + 1) * self.pitch - square
        gx, gy = np.meshgrid(g, h)
        n = gx.size
        return np.column_stack([gx.ravel() - low, gy.ravel() - low,
                                np.full(n, square), np.full(n, square)])

    @staticmethod
    def _tag_rects(cells, origin, bit, low) -> np.ndarray:
        """Black cells of one tag as (u, v, w, h) rectangles, merged along rows."""
        rects = []
        n = cells.shape[0]
        for r in range(n):
            y = origin[1] + (n - 1 - r) * bit - low
            c = 0
            while c < n:
                if cells[r, c]:
                    c += 1
                    continue
                start = c
                while c < n and not cells[r, c]:
                    c += 1
                rects.append([origin[0] + start * bit - low, y, (c - start) * bit, bit])
        return np.array(rects).reshape(-1, 4)


def aprilgrid_corner_positions(spec: AprilGridSpec) -> np.ndarray:
    """(4T, 3) AprilGrid corners, row = 4*tag_id + corner; see AprilGridSpec."""
    return spec.corner_positions()


# ----------------------------------------------------------------------------- chessboard

@_register
@dataclasses.dataclass(frozen=True)
class ChessboardSpec(TargetSpec):
    """Chessboard, OpenCV's frame (module docstring); cols x rows INNER corners."""

    cols: int = 9
    rows: int = 6
    squareSize: float = 0.03
    margin: float = 0.03
    name: str = "chessboard"

    kind: ClassVar[str] = "chessboard"
    feature_type: ClassVar[str] = "corner"
    FIELDS: ClassVar[tuple[Field, ...]] = (
        Field("cols", _positive_int(3), 9, aliases=("targetCols",), kalibr=True),
        Field("rows", _positive_int(3), 6, aliases=("targetRows",), kalibr=True),
        Field("squareSize", _positive_float, 0.03, aliases=("rowSpacingMeters",), is_length=True,
              kalibr=True),
        Field("margin", _non_negative_float, 0.03, is_length=True),
        Field("name", _text, "chessboard"))

    def points(self) -> np.ndarray:
        r, c = np.divmod(np.arange(self.rows * self.cols), self.cols)
        return np.column_stack([c * self.squareSize, r * self.squareSize, np.zeros(r.size)])

    def surfaces(self) -> tuple[Surface, ...]:
        s, m = self.squareSize, self.margin
        low = -s - m
        width, height = (self.cols + 1) * s + 2 * m, (self.rows + 1) * s + 2 * m

        def albedo(uv):
            # square (i, j) spans [(i-1)s, is) x [(j-1)s, js); (0, 0) is black.
            i = np.floor((uv[..., 0] + low) / s).astype(int) + 1
            j = np.floor((uv[..., 1] + low) / s).astype(int) + 1
            inside = (i >= 0) & (i <= self.cols) & (j >= 0) & (j <= self.rows)
            return np.where(inside & ((i + j) % 2 == 0), 0.0, 1.0)

        j, i = np.divmod(np.arange((self.rows + 1) * (self.cols + 1)), self.cols + 1)
        black = (i + j) % 2 == 0
        rects = np.column_stack([(i[black] - 1) * s - low, (j[black] - 1) * s - low,
                                 np.full(black.sum(), s), np.full(black.sum(), s)])
        return (_board([low, low, 0], [1, 0, 0], [0, 1, 0], (width, height), [0, 0, -1],
                       albedo, rects=rects),)


# ----------------------------------------------------------------------------- disk grids

def _grid_disks(cols, rows, spacing) -> np.ndarray:
    """(rows*cols, 2) disk centres (x right, y down) row-major from disk 0 at (0, 0)."""
    r, c = np.divmod(np.arange(rows * cols), cols)
    return np.column_stack([c * spacing, r * spacing]).astype(float)


def _check_disk_layout(spacing, radius, margin):
    if 2 * radius >= spacing:
        raise InputError(f"disks overlap: 2*radius={2 * radius} >= spacing={spacing}",
                         field="radius")
    if margin < radius:
        raise InputError(f"must be >= radius ({radius}) so every disk is on the board, "
                         f"got {margin}", field="margin")


@_register
@dataclasses.dataclass(frozen=True)
class DiskGridSpec(TargetSpec):
    """Planar grid of black disks with an orientation dot (module docstring)."""

    cols: int = 7
    rows: int = 6
    spacing: float = 0.04
    radius: float = 0.012
    margin: float = 0.03
    orientationMarker: bool = True
    name: str = "diskgrid"

    kind: ClassVar[str] = "diskgrid"
    feature_type: ClassVar[str] = "disk"
    FIELDS: ClassVar[tuple[Field, ...]] = (
        Field("cols", _positive_int(2), 7), Field("rows", _positive_int(2), 6),
        Field("spacing", _positive_float, 0.04, is_length=True),
        Field("radius", _positive_float, 0.012, is_length=True),
        Field("margin", _non_negative_float, 0.03, is_length=True),
        Field("orientationMarker", _boolean, True),
        Field("name", _text, "diskgrid"))

    def __post_init__(self):
        _check_disk_layout(self.spacing, self.radius, self.margin)
        if self.orientationMarker and self.cols == 2 and self.rows == 2:
            raise InputError("a 2x2 grid stays symmetric with the marker; use >= 3 columns",
                             field="cols")

    def points(self) -> np.ndarray:
        xy = _grid_disks(self.cols, self.rows, self.spacing)
        return np.column_stack([xy, np.zeros(len(xy))])

    def circles(self) -> Circles:
        n = self.rows * self.cols
        return Circles(self.points(), np.tile([self.radius, 0, 0], (n, 1)),
                       np.tile([0, self.radius, 0], (n, 1)))

    def orientation_marker(self) -> np.ndarray | None:
        """(3,) centre (x, y, 0) and radius of the orientation dot, or None."""
        if not self.orientationMarker:
            return None
        return np.array([0.5 * self.spacing, 0.5 * self.spacing, 0.5 * self.radius])

    def surfaces(self) -> tuple[Surface, ...]:
        low = -self.margin
        disks = np.column_stack([_grid_disks(self.cols, self.rows, self.spacing) - low,
                                 np.full(self.rows * self.cols, self.radius)])
        marker = self.orientation_marker()
        if marker is not None:
            disks = np.vstack([disks, [marker[0] - low, marker[1] - low, marker[2]]])
        size = ((self.cols - 1) * self.spacing + 2 * self.margin,
                (self.rows - 1) * self.spacing + 2 * self.margin)
        return (_board([low, low, 0], [1, 0, 0], [0, 1, 0], size, [0, 0, -1],
                       _disk_albedo(disks[:, :2], disks[:, 2]), circles=disks),)


@_register
@dataclasses.dataclass(frozen=True)
class CamcalPlanesSpec(TargetSpec):
    """CamCal's default object: two orthogonal faces of cols x rows disks (module doc)."""

    cols: int = 7
    rows: int = 6
    spacing: float = 0.06
    radius: float = 0.02
    margin: float = 0.04
    orientationMarker: bool = True
    name: str = "camcal_planes"

    kind: ClassVar[str] = "camcal_planes"
    feature_type: ClassVar[str] = "disk"
    FIELDS: ClassVar[tuple[Field, ...]] = (
        Field("cols", _positive_int(2), 7), Field("rows", _positive_int(2), 6),
        Field("spacing", _positive_float, 0.06, is_length=True),
        Field("radius", _positive_float, 0.02, is_length=True),
        Field("margin", _non_negative_float, 0.04, is_length=True),
        Field("orientationMarker", _boolean, True),
        Field("name", _text, "camcal_planes"))

    def __post_init__(self):
        _check_disk_layout(self.spacing, self.radius, self.margin)

    @property
    def face_width(self) -> float:
        return (self.cols - 1) * self.spacing + 2 * self.margin

    @property
    def face_height(self) -> float:
        return (self.rows - 1) * self.spacing + 2 * self.margin

    def _faces(self) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray], ...]:
        """(origin, axis_u, axis_v, front) of the left and the right face."""
        w = self.face_width
        return ((np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, -1.0])),
                (np.array([w, 0, 0]), np.array([0, 0, -1.0]), np.array([0, 1.0, 0]),
                 np.array([-1.0, 0, 0])))

    def _face_disks_uv(self) -> np.ndarray:
        return _grid_disks(self.cols, self.rows, self.spacing) + self.margin

    def points(self) -> np.ndarray:
        uv = self._face_disks_uv()
        return np.concatenate([o + uv[:, :1] * u + uv[:, 1:] * v for o, u, v, _ in self._faces()])

    def circles(self) -> Circles:
        n = self.rows * self.cols
        axes_u = np.concatenate([np.tile(u * self.radius, (n, 1)) for _, u, _, _ in self._faces()])
        axes_v = np.concatenate([np.tile(v * self.radius, (n, 1)) for _, _, v, _ in self._faces()])
        return Circles(self.points(), axes_u, axes_v)

    def surfaces(self) -> tuple[Surface, ...]:
        uv = self._face_disks_uv()
        disks = np.column_stack([uv, np.full(len(uv), self.radius)])
        result = []
        for index, (o, u, v, front) in enumerate(self._faces()):
            face = disks
            if self.orientationMarker and index == 0:   # only the left face: breaks the swap
                face = np.vstack([disks, [self.margin + 0.5 * self.spacing,
                                          self.margin + 0.5 * self.spacing, 0.5 * self.radius]])
            result.append(_board(o, u, v, (self.face_width, self.face_height), front,
                                 _disk_albedo(face[:, :2], face[:, 2]), circles=face))
        return tuple(result)


# ----------------------------------------------------------------------------- CamCal files

@dataclasses.dataclass(frozen=True)
class CamcalSetup:
    """A parsed CamCal setup file (manual §4.4), lengths converted to metres.

    setup_type 0 (points) or 1 (circles); grid_cols, grid_rows, num_grids from the
    header; points (N, 3); axis_u, axis_v (N, 3) semi-axes (None for type 0).
    """

    setup_type: int
    grid_cols: int
    grid_rows: int
    num_grids: int
    points: np.ndarray
    axis_u: np.ndarray | None
    axis_v: np.ndarray | None


def _numbers(line: str, count: int, source: str, line_no: int, what: str) -> list[float]:
    parts = line.split()
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise FileFormatError(f"{what}: expected {count} numbers, got {_shown(line.strip())}",
                              source=source, line=line_no) from None
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise FileFormatError(f"{what}: expected {count} finite numbers, got "
                              f"{_shown(line.strip())}", source=source, line=line_no)
    return values


def _setup_header(header: str, source: str, line_no: int) -> tuple[int, int, int, int]:
    """(type, grid cols, grid rows, number of grids) of a setup file's first line."""
    values = _numbers(header, 4, source, line_no, "header <type> <cols> <rows> <grids>")
    if values[0] not in (0, 1) or any(v != int(v) or not 0 <= v <= MAX_GRID_SIDE
                                      for v in values):
        raise FileFormatError(f"header: type must be 0 or 1 and the sizes integers in "
                              f"0..{MAX_GRID_SIDE}, got {_shown(header.strip())}", source=source,
                              line=line_no)
    setup_type, cols, rows, grids = (int(v) for v in values)
    return setup_type, cols, rows, grids


def _check_features(data: np.ndarray, feature_lines: list[int], source: str) -> None:
    """Feature vectors (K, V, 3) in metres: within MAX_LENGTH_M of the origin, no two
    features at the same place (a copied record would be matched twice)."""
    far = np.abs(data).max(axis=(1, 2)) > MAX_LENGTH_M
    if far.any():
        k = int(np.argmax(far))
        raise FileFormatError(f"feature {k + 1}: a coordinate beyond {MAX_LENGTH_M:g} m (check "
                              "the units)", source=source, line=feature_lines[k])
    _, first, counts = np.unique(data[:, 0], axis=0, return_index=True, return_counts=True)
    if np.any(counts > 1):
        k = int(np.sort(first[counts > 1])[0])
        again = int(np.flatnonzero(np.all(data[:, 0] == data[k, 0], axis=1))[1])
        raise FileFormatError(f"feature {again + 1} is at the same place as feature {k + 1} "
                              f"(line {feature_lines[k]})", source=source,
                              line=feature_lines[again])


def parse_camcal_setup(text: str, *, source: str = "<setup>", unit: float = 1e-3) -> CamcalSetup:
    """Parses a CamCal setup file's text (manual §4.4). `unit`: metres per file unit (mm).

    Layout: a header `<type> <grid cols> <grid rows> <number of grids>`, then per feature
    a label line `<circle #i>` / `<point #i>` (any single token, e.g. its index) followed
    by one line of 3 numbers (type 0: the point) or three (type 1: centre, first axis,
    second axis; the axes are read as semi-axis vectors). Blank lines are ignored.
    FileFormatError naming `source` and the line for anything else, for coordinates beyond
    MAX_LENGTH_M and for two features at the same place.
    """
    lines = [(i + 1, raw) for i, raw in enumerate(text.splitlines()) if raw.strip()]
    if not lines:
        raise FileFormatError("empty CamCal setup file", source=source)
    line_no, header = lines[0]
    setup_type, cols, rows, grids = _setup_header(header, source, line_no)
    vectors_per_feature = 1 if setup_type == 0 else 3
    record = 1 + vectors_per_feature
    body = lines[1:]
    if len(body) % record:
        raise FileFormatError(f"{len(body)} lines after the header are not whole records of "
                              f"{record} lines (label + {vectors_per_feature} vectors)",
                              source=source, line=body[-1][0] if body else line_no)
    data = np.array([[_numbers(raw, 3, source, n, f"feature {k // record + 1}")
                      for n, raw in body[k + 1:k + record]] for k in range(0, len(body), record)],
                    float).reshape(-1, vectors_per_feature, 3) * unit
    if len(data) == 0:
        raise FileFormatError("no features after the header", source=source, line=line_no)
    if cols * rows * grids not in (0, len(data)):
        raise FileFormatError(f"header announces {cols}x{rows}x{grids} features, the file has "
                              f"{len(data)}", source=source, line=line_no)
    _check_features(data, [body[k + 1][0] for k in range(0, len(body), record)], source)
    if setup_type == 0:
        return CamcalSetup(0, cols, rows, grids, data[:, 0], None, None)
    degenerate = np.linalg.norm(np.cross(data[:, 1], data[:, 2]), axis=-1) <= 0
    if np.any(degenerate):
        bad = int(np.argmax(degenerate))
        raise FileFormatError(f"circle {bad + 1}: its two axes are parallel or zero",
                              source=source, line=body[bad * record][0])
    return CamcalSetup(1, cols, rows, grids, data[:, 0], data[:, 1], data[:, 2])


def read_camcal_setup(path: str | Path, *, unit: float = 1e-3) -> CamcalSetup:
    """Reads a CamCal setup file (mm by default) into metres (rigcal.fileio.read_text:
    InputError naming the file when it cannot be read or is not UTF-8)."""
    return parse_camcal_setup(read_text(path, what="CamCal setup file"), source=str(path),
                              unit=unit)


def format_camcal_setup(spec: TargetSpec, *, unit: float = 1e-3) -> str:
    """CamCal setup-file text (type 1 for disk targets, type 0 otherwise), in mm by default."""
    points, circles = spec.points() / unit, spec.circles()
    cols, rows = getattr(spec, "cols", len(points)), getattr(spec, "rows", 1)
    grids = len(points) // (cols * rows) if len(points) % (cols * rows) == 0 else 1
    if cols * rows * grids != len(points):
        cols, rows, grids = len(points), 1, 1
    setup_type = 1 if circles is not None else 0
    out = [f"{setup_type} {cols} {rows} {grids}"]
    for i, p in enumerate(points):
        out.append(str(i + 1))
        vectors = [p] if circles is None else [p, circles.axis_u[i] / unit, circles.axis_v[i] / unit]
        out.extend(" ".join(f"{x:.6f}" for x in vec) for vec in vectors)
    return "\n".join(out) + "\n"


def _coplanar_groups(circles: Circles, tolerance: float) -> list[np.ndarray]:
    """Indices of circles grouped by their supporting plane (normal up to sign, offset)."""
    normals = circles.normals
    groups: list[list[int]] = []
    keys: list[tuple[np.ndarray, float]] = []
    for i, (n, c) in enumerate(zip(normals, circles.centres)):
        for key, group in zip(keys, groups):
            if abs(abs(key[0] @ n) - 1) < 1e-6 and abs(key[0] @ c - key[1]) < tolerance:
                group.append(i)
                break
        else:
            keys.append((n, float(n @ c)))
            groups.append([i])
    return [np.array(g) for g in groups]


@_register
@dataclasses.dataclass(frozen=True)
class CamcalSetupSpec(TargetSpec):
    """A target given by a CamCal setup file; `file` is relative to the YAML."""

    file: str = "setup.ex"
    units: str = "mm"
    name: str = "camcal_setup"
    base_dir: str = "."

    kind: ClassVar[str] = "camcal_setup"
    feature_type: ClassVar[str] = "disk"
    FIELDS: ClassVar[tuple[Field, ...]] = (Field("file", _text, REQUIRED), Field("name", _text, "camcal_setup"))

    def setup(self) -> CamcalSetup:
        path = Path(self.base_dir) / self.file
        if not path.is_file():
            raise InputError(f"CamCal setup file not found: {path}", field="file")
        return read_camcal_setup(path, unit=UNITS[self.units])

    def points(self) -> np.ndarray:
        return self.setup().points

    def circles(self) -> Circles | None:
        setup = self.setup()
        return None if setup.setup_type == 0 else Circles(setup.points, setup.axis_u, setup.axis_v)

    def fields(self) -> dict[str, Any]:
        return {**super().fields(), "units": self.units}

    def surfaces(self) -> tuple[Surface, ...]:
        """One surface per plane of circles (type-0 setups have nothing to draw)."""
        circles = self.circles()
        if circles is None:
            raise InputError("a type-0 CamCal setup (points only) has no drawable features",
                             field="file")
        result = []
        margin = float(np.max(circles.radii)) * 1.5
        for group in _coplanar_groups(circles, tolerance=1e-6 + 1e-3 * margin):
            result.append(self._plane_surface(circles, group, margin))
        return tuple(result)

    @staticmethod
    def _plane_surface(circles: Circles, group: np.ndarray, margin: float) -> Surface:
        u = circles.axis_u[group[0]] / np.linalg.norm(circles.axis_u[group[0]])
        normal = circles.normals[group[0]]
        v = np.cross(normal, u)
        centres = circles.centres[group]
        uv = np.column_stack([centres @ u, centres @ v])
        low = uv.min(axis=0) - margin
        size = uv.max(axis=0) + margin - low
        origin = low[0] * u + low[1] * v + (normal @ centres[0]) * normal
        # each circle (or ellipse) in surface coordinates: centre and semi-axes
        au = np.column_stack([circles.axis_u[group] @ u, circles.axis_u[group] @ v])
        av = np.column_stack([circles.axis_v[group] @ u, circles.axis_v[group] @ v])
        local = uv - low
        albedo = _ellipse_albedo(local, au, av)
        disks = np.column_stack([local, circles.radii[group]])
        return _board(origin, u, v, size, -normal, albedo, circles=disks)


def _ellipse_albedo(centres: np.ndarray, axis_u: np.ndarray, axis_v: np.ndarray) -> AlbedoFn:
    """Black ellipses (centre + two 2-D semi-axis vectors each) on white."""
    from scipy.spatial import cKDTree
    tree = cKDTree(centres)
    k = min(4, len(centres))
    inverse = np.linalg.inv(np.stack([axis_u, axis_v], axis=-1))   # (K, 2, 2): uv -> (a, b)

    def albedo(uv):
        flat = uv.reshape(-1, 2)
        _, idx = tree.query(flat, k=k)
        idx = idx.reshape(len(flat), k)
        local = np.einsum("nkij,nkj->nki", inverse[idx], flat[:, None, :] - centres[idx])
        inside = np.any(np.sum(local ** 2, axis=-1) <= 1.0, axis=1)
        return np.where(inside, 0.0, 1.0).reshape(uv.shape[:-1])
    return albedo


# ----------------------------------------------------------------------------- YAML I/O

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
        fail(f"unknown target kind {_shown(kind)}; known: {', '.join(SPEC_KINDS)}", kind_key)
    return kind_key, SPEC_KINDS[kind]


def _check_header(document: dict, fail) -> None:
    """rigcal's optional `format` and `version` fields."""
    if "format" in document and document["format"] != FORMAT_NAME:
        fail(f"must be {FORMAT_NAME!r}, got {_shown(document['format'])}", "format")
    version = document.get("version", FORMAT_VERSION)
    if isinstance(version, bool) or version != FORMAT_VERSION:
        fail(f"unsupported version {_shown(version)} (this rigcal reads {FORMAT_VERSION})",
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
                _check_length(value, key)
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
        raise InputError(f"field names must be strings, got {_shown(odd_keys[0])}",
                         source=source)
    kind_key, cls = _spec_kind(document, fail)
    kalibr = kind_key == "target_type" and "format" not in document
    _check_header(document, fail)
    units = document.get("units", "mm" if cls is CamcalSetupSpec else "m")
    if not isinstance(units, str) or units not in UNITS:
        fail(f"units must be one of {', '.join(UNITS)}, got {_shown(units)}", "units")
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
    """Reads a target spec YAML (ours or Kalibr's aprilgrid/checkerboard yaml).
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
