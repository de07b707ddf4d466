"""What a rig calibration consumes: which camera saw which target point where.

`RigObservations` is dense: pixels (C, M, P, 2) with NaN where camera c did not
see point i at position j — partial targets and positions a camera misses are
just NaN.  Constructors convert every input format at the boundary.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Sequence

import numpy as np

from rigcal.calib.bundle import Observations
from rigcal.calib.models import model_info
from rigcal.errors import InputError
from rigcal.targets.specs.base import Circles

# A view (camera c at position j) with fewer points than this is ignored: a
# pose needs 3, and per-view calibration far more (see rig.calibrate).
MIN_POINTS_PER_VIEW = 4


@dataclasses.dataclass(frozen=True)
class RigObservations:
    """Detections of one target by a rig of C cameras at M positions.

    target_points  (P, 3) target frame, metres
    pixels         (C, M, P, 2) observed pixels; NaN = not seen
    models         (C,) model name each camera is calibrated with
    image_sizes    (C,) (width, height) px
    camera_names   (C,) names
    position_names (M,) names (e.g. the image stems), for reports
    circles        the disks behind the points (targets.spec.Circles, same order), when the
                   points are centres of imaged disks: their ellipse centres are biased, and
                   LM/SLM can remove the bias (rig.calibrate); None for corner targets
    view_sources   (C, M) the file each view was read from ("" unknown), so an error in one
                   view names its file; () when no view's file is known
    notes          what the reader left out (images without the target, positions no
                   camera sees), one line each, for the front end to tell the user
    orientation_known  (C, M) bool: the detector decided the board's orientation in the view
                   (colour parity, tag ids, an orientation dot); False: its labels may be any
                   of those a symmetric board admits (rig.orientation chooses); None = all True
    view_turns     (C, M) int: the turns (rig.orientation.BoardSymmetry) each view's labels
                   were corrected by, relative to the input's; None = all 0
    weights        (C, M, P) > 0 where seen: each observation's weight on its squared pixel
                   error (1/sigma^2 up to a common factor, as calib.bundle.Observations; e.g.
                   mrcal's corner levels, calib.corners); entries where unseen are ignored
                   (stored NaN); None = all 1.  It follows the pixels through every subset
                   and relabelling
    """

    target_points: np.ndarray
    pixels: np.ndarray
    models: tuple[str, ...]
    image_sizes: tuple[tuple[int, int], ...]
    camera_names: tuple[str, ...]
    position_names: tuple[str, ...]
    circles: Circles | None = None
    view_sources: tuple[tuple[str, ...], ...] = ()
    notes: tuple[str, ...] = ()
    orientation_known: np.ndarray | None = None
    view_turns: np.ndarray | None = None
    weights: np.ndarray | None = None

    def __post_init__(self):
        points = _float_array(self.target_points, "target_points")
        pixels = _float_array(self.pixels, "pixels")
        if points.ndim != 2 or points.shape[1] != 3 or not np.all(np.isfinite(points)):
            raise InputError(f"must be finite (P, 3), got {points.shape}", source="target_points")
        if pixels.ndim != 4 or pixels.shape[2:] != (points.shape[0], 2):
            raise InputError(f"must have shape (C, M, {points.shape[0]}, 2), got {pixels.shape}",
                             source="pixels")
        cameras, positions = pixels.shape[:2]
        for name, value, count in (("models", self.models, cameras),
                                   ("image_sizes", self.image_sizes, cameras),
                                   ("camera_names", self.camera_names, cameras),
                                   ("position_names", self.position_names, positions)):
            if len(value) != count:
                raise InputError(f"needs {count} entries, got {len(value)}", source=name)
        for model in self.models:
            model_info(model)
        if self.view_sources and (len(self.view_sources) != cameras or any(
                len(row) != positions for row in self.view_sources)):
            raise InputError(f"must be ({cameras}, {positions}) file names", source="view_sources")
        if self.circles is not None and len(self.circles.centres) != len(points):
            raise InputError(f"needs one disk per target point ({len(points)}), got "
                             f"{len(self.circles.centres)}", source="circles")
        object.__setattr__(self, "orientation_known", _per_view(
            self.orientation_known, (cameras, positions), bool, True, "orientation_known"))
        object.__setattr__(self, "view_turns", _per_view(
            self.view_turns, (cameras, positions), int, 0, "view_turns"))
        pixels = pixels.copy()
        pixels[~np.all(np.isfinite(pixels), axis=-1)] = np.nan  # one NaN -> both NaN
        object.__setattr__(self, "weights", _weights(self.weights, pixels))
        object.__setattr__(self, "target_points", points)
        object.__setattr__(self, "pixels", _read_only(pixels))  # seen is cached from it
        object.__setattr__(self, "models", tuple(self.models))
        object.__setattr__(self, "image_sizes", tuple(_image_size(s, c)
                                                     for c, s in enumerate(self.image_sizes)))
        object.__setattr__(self, "camera_names", tuple(self.camera_names))
        object.__setattr__(self, "position_names", tuple(self.position_names))
        object.__setattr__(self, "notes", tuple(self.notes))

    @property
    def num_cameras(self) -> int:
        return self.pixels.shape[0]

    @property
    def num_positions(self) -> int:
        return self.pixels.shape[1]

    # seen and usable_views are computed once (read-only): INITIAL asks for them per
    # position, which recomputed over all (C, M, P) was O(M^2) (12 s at C=8, M=1000).
    @functools.cached_property
    def seen(self) -> np.ndarray:
        """(C, M, P) bool, read-only."""
        return _read_only(np.isfinite(self.pixels[..., 0]))

    @functools.cached_property
    def usable_views(self) -> np.ndarray:
        """(C, M) bool, read-only: the view has at least MIN_POINTS_PER_VIEW points."""
        return _read_only(self.seen.sum(axis=2) >= MIN_POINTS_PER_VIEW)

    @property
    def planar(self) -> bool:
        """True when the target points are coplanar (relative tolerance 1e-9)."""
        centred = self.target_points - self.target_points.mean(axis=0)
        singular = np.linalg.svd(centred, compute_uv=False)
        return bool(singular[2] <= 1e-9 * singular[0])

    def subset(self, positions: Sequence[int]) -> "RigObservations":
        """The same rig with only the given positions (in that order)."""
        positions = list(positions)
        bad = [j for j in positions if not 0 <= j < self.num_positions]
        if bad or not positions:
            raise InputError(f"positions must be a non-empty list in [0, {self.num_positions}), "
                             f"got {positions}", source="positions")
        return dataclasses.replace(self, pixels=self.pixels[:, positions],
                                   position_names=tuple(self.position_names[j]
                                                        for j in positions),
                                   view_sources=tuple(tuple(row[j] for j in positions)
                                                      for row in self.view_sources),
                                   orientation_known=self.orientation_known[:, positions],
                                   view_turns=self.view_turns[:, positions],
                                   weights=None if self.weights is None
                                   else self.weights[:, positions])

    def view_name(self, camera: int, position: int) -> str:
        """'camera 'cam0' at position 'pos001' (its file)', for messages about one view."""
        name = (f"camera {self.camera_names[camera]!r} at position "
                f"{self.position_names[position]!r}")
        source = self.view_sources[camera][position] if self.view_sources else ""
        return f"{name} ({source})" if source else name

    @property
    def weighted(self) -> bool:
        """True when some seen observation's weight differs from the others'."""
        if self.weights is None:
            return False
        seen = self.weights[self.seen]
        return bool(seen.size and np.ptp(seen) > 0)

    def as_bundle_observations(self) -> Observations:
        """Flattened for calib.bundle: every seen (camera, position, point), with its
        weight (None when all are 1)."""
        camera, position, point = np.nonzero(self.seen)
        weights = None if self.weights is None else self.weights[camera, position, point]
        return Observations(camera, position, point, self.pixels[camera, position, point],
                            weights)


def _float_array(value, argument: str) -> np.ndarray:
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"must be an array of numbers ({exc})", source=argument) from None


def _image_size(size, camera: int) -> tuple[int, int]:
    """(width, height) of camera `camera`: two whole numbers > 0 (768 or 768.0, not 76.8,
    NaN or "768")."""
    values = list(size) if isinstance(size, (tuple, list, np.ndarray)) else []
    if len(values) != 2 or not all(
            isinstance(v, (int, float, np.number)) and not isinstance(v, bool)
            and math.isfinite(v) and v > 0 and v == int(v) for v in values):
        raise InputError(f"must be (width, height), two whole numbers of pixels > 0, got "
                         f"{size!r}", source=f"image_sizes[{camera}]")
    return int(values[0]), int(values[1])


def _per_view(value, shape: tuple[int, int], dtype, default, argument: str) -> np.ndarray:
    """A read-only (C, M) array of `dtype` from `value` (None: filled with `default`)."""
    if value is None:
        return _read_only(np.full(shape, default, dtype))
    array = np.asarray(value)
    kind_ok = array.dtype == bool if dtype is bool else np.issubdtype(array.dtype, np.integer)
    if array.shape != shape or not (kind_ok or array.size == 0):
        raise InputError(f"must be a ({shape[0]}, {shape[1]}) array of {dtype.__name__}, got "
                         f"{array.dtype} {array.shape}", source=argument)
    return _read_only(array.astype(dtype, copy=True))


def _weights(value, pixels: np.ndarray) -> np.ndarray | None:
    """A read-only (C, M, P) copy of `value`, NaN where `pixels` (C, M, P, 2) is unseen;
    InputError unless every seen entry is finite and > 0.  None stays None."""
    if value is None:
        return None
    weights = _float_array(value, "weights")
    if weights.shape != pixels.shape[:3]:
        raise InputError(f"must have shape {pixels.shape[:3]} (C, M, P), got {weights.shape}",
                         source="weights")
    seen = np.isfinite(pixels[..., 0])
    bad = seen & ~(np.isfinite(weights) & (weights > 0))
    if bad.any():
        c, j, i = (int(k[0]) for k in np.nonzero(bad))
        raise InputError(f"must be finite and > 0 where a point is seen; camera {c}, "
                         f"position {j}, point {i} has {weights[c, j, i]!r}", source="weights")
    return _read_only(np.where(seen, weights, np.nan))


def _read_only(array: np.ndarray) -> np.ndarray:
    array.flags.writeable = False
    return array


def from_arrays(target_points, pixels, *, models: Sequence[str],
                image_sizes: Sequence[tuple[int, int]],
                camera_names: Sequence[str] | None = None,
                position_names: Sequence[str] | None = None,
                circles: Circles | None = None) -> RigObservations:
    """RigObservations with default names cam<i> and pos<jjj>."""
    pixels = np.asarray(pixels, dtype=np.float64)
    if pixels.ndim != 4:
        raise InputError(f"must have shape (C, M, P, 2), got {pixels.shape}", source="pixels")
    cameras, positions = pixels.shape[:2]
    return RigObservations(
        target_points, pixels, tuple(models), tuple(image_sizes),
        tuple(camera_names or (f"cam{c}" for c in range(cameras))),
        tuple(position_names or (f"pos{j:03d}" for j in range(positions))), circles)
