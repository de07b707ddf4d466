"""What every target spec gives, and the shapes its surfaces are drawn with.

Every spec gives
  points()       (N, 3) feature reference points in the target frame, metres
  point_ids()    (N,) int ids (what detections and solvers index by)
  circles()      Circles (disk features: centre + two semi-axis vectors) or None
  surfaces()     planar patches with their black-on-white marks, for render and print
  front_normal() (3,) mean direction, in the target frame, from which it is viewed
"""
from __future__ import annotations

import abc
import dataclasses
import functools
from typing import Any, Callable, ClassVar

import numpy as np

from rigcal.targets.specs.fields import Field

FORMAT_NAME = "rigcal-target"
FORMAT_VERSION = 1
UNITS = {"m": 1.0, "cm": 1e-2, "mm": 1e-3, "square": 1.0}
#: `units: square`: the board's physical size is unknown and its lengths are given in
#: squares (squareSize 1); kept as numbers, and every length derived from them (a
#: baseline, δ) is in squares too, which TargetSpec.length_unit tells the reports.
SQUARE_UNIT = "square"

AlbedoFn = Callable[[np.ndarray], np.ndarray]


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


# ----------------------------------------------------------------------------- base

@dataclasses.dataclass(frozen=True)
class TargetSpec(abc.ABC):
    """Base of every spec kind; concrete kinds are frozen dataclasses with FIELDS.

    length_unit  "m" (lengths in metres: the YAML's m, cm or mm converted) or "square"
                 (SQUARE_UNIT: lengths in board squares, physical size unknown)
    """

    length_unit: str = dataclasses.field(default="m", kw_only=True)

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
        """The YAML fields (lengths in metres, or squares), as load_spec reads them back."""
        units = {"units": SQUARE_UNIT} if self.length_unit == SQUARE_UNIT else {}
        return {"format": FORMAT_NAME, "version": FORMAT_VERSION, "kind": self.kind, **units,
                **{f.name: getattr(self, f.name) for f in self.FIELDS}}


@functools.lru_cache(maxsize=32)
def surfaces_of(spec: TargetSpec) -> tuple[Surface, ...]:
    """spec.surfaces(), built once per (frozen, hashable) spec."""
    return tuple(spec.surfaces())


# ----------------------------------------------------------------------------- drawing helpers

def disk_albedo(centres_uv: np.ndarray, radii: np.ndarray) -> AlbedoFn:
    """Albedo of non-overlapping black disks on white, by nearest-centre look-up."""
    from scipy.spatial import cKDTree  # here: only drawing a target pays for scipy.spatial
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


def board(origin, axis_u, axis_v, size, front, albedo, circles=(), rects=()) -> Surface:
    return Surface(np.asarray(origin, float), np.asarray(axis_u, float),
                   np.asarray(axis_v, float), (float(size[0]), float(size[1])),
                   np.asarray(front, float), albedo,
                   np.asarray(circles, float).reshape(-1, 3), np.asarray(rects, float).reshape(-1, 4))


def ellipse_albedo(centres: np.ndarray, axis_u: np.ndarray, axis_v: np.ndarray) -> AlbedoFn:
    """Black ellipses (centre + two 2-D semi-axis vectors each) on white."""
    from scipy.spatial import cKDTree  # here: only drawing a target pays for scipy.spatial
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
