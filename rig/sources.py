r"""Readers that turn inputs into RigObservations, converting at the boundary.

- one folder of rigcal-detections files per camera (`rigcal detect`), positions
  matched across cameras by the image name's stem (e.g. pos003.png -> "pos003"),
  or by a position key: a regular expression whose first group names the position
  (e.g. `(\d+)\.png$` pairs left01.png with right01.png as "01"),
- mrcal's corners.vnl with mrcal-calibrate-cameras' object options (rigcal.calib.corners).
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Sequence

import numpy as np

from rigcal.calib.corners import (board_points, check_board, check_imager_size,
                                  read_mrcal_corners)
from rigcal.calib.detection_views import common_image_size, detection_pixels
from rigcal.errors import InputError
from rigcal.rig.observations import RigObservations
from rigcal.targets.detections import Detections, read_detections
from rigcal.targets.specs.loader import resolve_spec


def camera_models(count: int, models: Sequence[str] | None, defaults: Sequence[str]) -> list[str]:
    """The model of each of `count` cameras: `defaults` when `models` is empty, one model
    for all, or one per camera (InputError naming --models otherwise)."""
    if not models:
        return list(defaults)
    if len(models) == 1:
        return list(models) * count
    if len(models) != count:
        raise InputError(f"give one model for all cameras or one per camera ({count}), got "
                         f"{len(models)}", source="--models")
    return list(models)


def _stem(image: str) -> str:
    return Path(image).name.split(".")[0]


def position_key_function(position_key: str | None):
    """The function image name -> position name: the stem when position_key is None,
    else the first group of the regular expression position_key, searched in the image's
    file name (no directory).  Raises InputError for an invalid or group-less regex."""
    if position_key is None:
        return _stem
    try:
        pattern = re.compile(position_key)
    except re.error as exc:
        raise InputError(f"is not a regular expression ({exc})",
                         source="--position-key") from None
    if pattern.groups < 1:
        raise InputError(f"{position_key!r} has no group: its first group (...) must name "
                         "the position, e.g. '(\\d+)\\.png$'", source="--position-key")

    def key(image: str) -> str | None:
        match = pattern.search(Path(image).name)
        return None if match is None else match.group(1)

    return key


def _detections_by_position(folder: Path, key) -> dict[str, tuple[Path, Detections]]:
    """Position name -> (file, Detections) of one camera's folder; every image must have a
    key, and a different one."""
    files = sorted(folder.glob("*.json"))
    if not files:
        raise InputError("holds no detection files (*.json)", source=str(folder))
    by_position: dict = {}
    for path in files:
        detections = read_detections(path)
        position = key(detections.image)
        if position is None:
            raise InputError(f"image {Path(detections.image).name!r} does not match the "
                             "position key (--position-key)", source=str(path))
        if position in by_position:
            raise InputError(f"image {Path(detections.image).name!r} has position "
                             f"{position!r}, as {Path(by_position[position][1].image).name!r} "
                             "does: the position key must tell a camera's images apart",
                             source=str(path))
        by_position[position] = (path, detections)
    return by_position


def from_detections(folders: Sequence[str | Path], *, target: str | Path,
                    models: Sequence[str], position_key: str | None = None) -> RigObservations:
    """One folder of rigcal-detections files per camera; positions matched across cameras
    by image stem, or by position_key (see position_key_function).  Every file must have
    been detected with `target` (calib.detection_views)."""
    spec = resolve_spec(target)
    key = position_key_function(position_key)
    per_camera = [_detections_by_position(Path(folder), key) for folder in folders]
    sizes = [common_image_size([d for _, d in found.values()], source=str(folder))
             for folder, found in zip(folders, per_camera)]
    positions = sorted(set().union(*per_camera))
    pixels = np.full((len(folders), len(positions), len(spec.point_ids()), 2), np.nan)
    sources = [["" for _ in positions] for _ in folders]
    for c, found in enumerate(per_camera):
        seen = [j for j, position in enumerate(positions) if position in found]
        files = [found[positions[j]] for j in seen]
        for j, (path, _) in zip(seen, files):
            sources[c][j] = str(path)
        pixels[c, seen] = detection_pixels([d for _, d in files], spec,
                                           sources=[str(path) for path, _ in files],
                                           given=f"the target spec {str(target)!r}")
    return RigObservations(spec.points(), pixels,
                           tuple(camera_models(len(folders), models, ["opencv5"] * len(folders))),
                           tuple(sizes), tuple(Path(f).name for f in folders),
                           tuple(positions), spec.circles(),
                           view_sources=tuple(tuple(row) for row in sources))


def from_mrcal_corners(path: str | Path, *, globs: Sequence[str], spacing: float,
                       width_n: int, height_n: int, image_size: tuple[int, int],
                       models: Sequence[str]) -> RigObservations:
    """mrcal's corners.vnl (rigcal.calib.corners) with mrcal-calibrate-cameras' object
    options (checked before the file is read); one glob per camera, positions matched by
    the order of the sorted names."""
    check_board(spacing=spacing, width_n=width_n, height_n=height_n)
    size = check_imager_size(image_size)
    corners = read_mrcal_corners(path, globs=globs, width_n=width_n, height_n=height_n)
    points = board_points(spacing=spacing, width_n=width_n, height_n=height_n)
    return RigObservations(points, corners.pixels,
                           tuple(camera_models(len(globs), models, ["opencv5"] * len(globs))),
                           tuple([size] * len(globs)),
                           tuple(f"cam{c}" for c in range(len(globs))),
                           tuple(f"pos{j:03d}" for j in range(corners.pixels.shape[1])),
                           view_sources=tuple(
                               tuple(f"{path}, image {names[j]}" if j < len(names) else ""
                                     for j in range(corners.pixels.shape[1]))
                               for names in corners.image_names))
