"""Grids of black disks: kinds `diskgrid` (planar) and `camcal_planes` (CamCal's object).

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
"""
from __future__ import annotations

import dataclasses
from typing import ClassVar

import numpy as np

from rigcal.errors import InputError
from rigcal.targets.specs.base import Circles, Surface, TargetSpec, board, disk_albedo
from rigcal.targets.specs.fields import (Field, parse_boolean, parse_non_negative_float,
                                         parse_positive_float, parse_positive_int, parse_text)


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


def _layout_fields(spacing: float, radius: float, margin: float, name: str) -> tuple[Field, ...]:
    """The YAML fields of a grid of disks (both kinds: the same fields, their own defaults)."""
    return (Field("cols", parse_positive_int(2), 7), Field("rows", parse_positive_int(2), 6),
            Field("spacing", parse_positive_float, spacing, is_length=True),
            Field("radius", parse_positive_float, radius, is_length=True),
            Field("margin", parse_non_negative_float, margin, is_length=True),
            Field("orientationMarker", parse_boolean, True),
            Field("name", parse_text, name))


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
    FIELDS: ClassVar[tuple[Field, ...]] = _layout_fields(spacing, radius, margin, name)  # ^ defaults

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
        return (board([low, low, 0], [1, 0, 0], [0, 1, 0], size, [0, 0, -1],
                       disk_albedo(disks[:, :2], disks[:, 2]), circles=disks),)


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
    FIELDS: ClassVar[tuple[Field, ...]] = _layout_fields(spacing, radius, margin, name)  # ^ defaults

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
            result.append(board(o, u, v, (self.face_width, self.face_height), front,
                                 disk_albedo(face[:, :2], face[:, 2]), circles=face))
        return tuple(result)
