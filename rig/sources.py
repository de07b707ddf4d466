r"""Readers that turn inputs into RigObservations, converting at the boundary.

- one folder of rigcal-detections files per camera (`rigcal detect`), positions
  matched across cameras by the image name's stem (e.g. pos003.png -> "pos003"),
  or by a position key: a regular expression whose first group names the position
  (e.g. `(\d+)\.png$` pairs left01.png with right01.png as "01"),
- mrcal's corners.vnl with mrcal-calibrate-cameras' object options (rigcal.calib.corners),
  views paired by frame number exactly as mrcal-calibrate-cameras pairs them.

Both leave out what a user's data holds as a matter of course, and say so in the
observations' `notes` (one line per kind, naming the files): images without the target,
positions no camera sees.  What leaves the rig undetermined is an InputError.
"""
from __future__ import annotations

import dataclasses
import re
from pathlib import Path
from typing import Sequence

import numpy as np

from rigcal.calib.corners import (board_points, check_board, check_imager_size, frame_keys,
                                  read_mrcal_corners)
from rigcal.calib.detection_views import (common_image_size, detection_pixels,
                                          read_detection_folder)
from rigcal.errors import InputError, listed
from rigcal.rig.observations import MIN_POINTS_PER_VIEW, RigObservations
from rigcal.targets.detections import Detections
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


def _frame_number_keys(cameras: Sequence[list[tuple[Path, Detections]]],
                       folders: Sequence[Path]) -> list:
    """Per camera, the function image -> position of mrcal's pairing (calib.corners.
    frame_keys: the camera's image names less their common prefix and suffix are frame
    numbers, paired by value; 'left01.jpg' and 'right1.jpg' are position '01', named with
    as many digits as the longest key)."""
    per_camera = []
    for files, folder in zip(cameras, folders):
        names = [Path(d.image).name for _, d in files]
        per_camera.append(dict(zip(names, frame_keys(names, glob=str(folder)))))
    width = max(len(k) for keys in per_camera for k in keys.values())
    return [lambda image, keys=keys: (None if Path(image).name not in keys else
                                      f"{int(keys[Path(image).name]):0{width}d}")
            for keys in per_camera]


def _position_keys(cameras: Sequence[list[tuple[Path, Detections]]], folders: Sequence[Path],
                   position_key: str | None) -> list:
    """Per camera, the function image -> position name: position_key's
    (position_key_function); without it the image stem when the cameras' folders share
    stems, else the frame number as mrcal pairs images (_frame_number_keys)."""
    if position_key is not None or len(cameras) < 2:
        return [position_key_function(position_key)] * len(cameras)
    stems = [{_stem(d.image) for _, d in files} for files in cameras]
    shared = any(stems[a] & stems[b] for a in range(len(stems))
                 for b in range(a + 1, len(stems)))
    if shared:
        return [_stem] * len(cameras)
    try:
        return _frame_number_keys(cameras, folders)
    except InputError:   # no frame numbers either: the stems, and the error says what to do
        return [_stem] * len(cameras)


def _detections_by_position(files: list[tuple[Path, Detections]], key
                            ) -> dict[str, tuple[Path, Detections]]:
    """Position name -> (file, Detections) of one camera's files; every image must have a
    key, and a different one."""
    by_position: dict = {}
    for path, detections in files:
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


def _left_out_views(data: RigObservations, folders: Sequence[Path]) -> RigObservations:
    """`data` without the views where the target was not found (fewer than
    MIN_POINTS_PER_VIEW points: an image without the target, as `rigcal detect` writes it)
    and without the positions no camera sees, each said in one line of `notes`.
    InputError naming a camera's folder when none of its files has the target, or the
    pairing when no position is seen by two cameras (the rig is then undetermined)."""
    found = data.usable_views
    for c, folder in enumerate(folders):
        if not found[c].any():
            raise InputError(f"none of its {sum(map(bool, data.view_sources[c]))} detection "
                             f"file(s) has the target ({MIN_POINTS_PER_VIEW}+ points): camera "
                             f"{data.camera_names[c]!r} cannot be calibrated", source=str(folder))
    if data.num_cameras > 1 and not np.any(found.sum(axis=0) >= 2):
        raise InputError("no position is seen by two cameras, so the rig is undetermined: "
                         "positions pair the cameras' images by name (the stem, or "
                         "--position-key REGEX whose first group names the position, e.g. "
                         "'(\\d+)\\.png$' pairs left01.png with right01.png)",
                         source="--position-key")
    empty = [(c, j) for c, j in zip(*np.nonzero(~found)) if data.view_sources[c][j]]
    unseen = np.flatnonzero(~found.any(axis=0))
    notes = []
    if len(unseen):
        notes.append(f"left out {len(unseen)} position(s) where no camera found the target: "
                     + listed(f"{data.position_names[j]} ("
                              + ", ".join(row[j] for row in data.view_sources if row[j])
                              + ")" for j in unseen))
    alone = [data.view_sources[c][j] for c, j in empty if found[:, j].any()]
    if alone:
        notes.append(f"left out {len(alone)} detection file(s) without the target (fewer than "
                     f"{MIN_POINTS_PER_VIEW} points), their positions seen by other cameras: "
                     + listed(alone))
    pixels = data.pixels.copy()
    pixels[~found] = np.nan
    kept = np.flatnonzero(found.any(axis=0))
    return dataclasses.replace(data, pixels=pixels, notes=data.notes + tuple(notes)).subset(kept)


def from_detections(folders: Sequence[str | Path], *, target: str | Path,
                    models: Sequence[str], position_key: str | None = None,
                    several_boards: bool = False) -> RigObservations:
    """One folder of rigcal-detections files per camera; positions matched across cameras
    by image stem, or when the folders share no stem by frame number as mrcal pairs
    (left01.png with right01.png), or by position_key (see position_key_function).  Every file must have
    been detected with `target` (calib.detection_views).  Views without the target and
    positions no camera sees are left out (_left_out_views, said in `notes`).
    A target of several boards (kind multi: its points in their boards' frames, not one
    rigid layout) only with several_boards, for rig.multi_board's solve."""
    spec = resolve_spec(target)
    if spec.kind == "multi" and not several_boards:
        raise InputError("a target of several boards is calibrated by `rigcal rig` (which "
                         "estimates the boards' poses), not here", source=str(target))
    folders = [Path(folder) for folder in folders]
    cameras = [read_detection_folder(folder) for folder in folders]
    keys = _position_keys(cameras, folders, position_key)
    per_camera = [_detections_by_position(files, key) for files, key in zip(cameras, keys)]
    sizes = [common_image_size([d for _, d in found.values()], source=str(folder))
             for folder, found in zip(folders, per_camera)]
    positions = sorted(set().union(*per_camera))
    pixels = np.full((len(folders), len(positions), len(spec.point_ids()), 2), np.nan)
    sources = [["" for _ in positions] for _ in folders]
    known = np.ones((len(folders), len(positions)), bool)   # the detector's orientation
    for c, found in enumerate(per_camera):
        seen = [j for j, position in enumerate(positions) if position in found]
        files = [found[positions[j]] for j in seen]
        for j, (path, detections) in zip(seen, files):
            sources[c][j] = str(path)
            known[c, j] = detections.points.orientation_known
        pixels[c, seen] = detection_pixels([d for _, d in files], spec,
                                           sources=[str(path) for path, _ in files],
                                           given=f"the target spec {str(target)!r}")
    data = RigObservations(spec.points(), pixels,
                           tuple(camera_models(len(folders), models, ["opencv5"] * len(folders))),
                           tuple(sizes), tuple(f.name for f in folders), tuple(positions),
                           spec.circles(), view_sources=tuple(tuple(row) for row in sources),
                           orientation_known=known)
    return _left_out_views(data, folders)


def from_mrcal_corners(path: str | Path, *, globs: Sequence[str], spacing: float,
                       width_n: int, height_n: int, image_size: tuple[int, int],
                       models: Sequence[str]) -> RigObservations:
    """mrcal's corners.vnl (rigcal.calib.corners) with mrcal-calibrate-cameras' object
    options (checked before the file is read); one glob per camera, views paired into
    positions as mrcal pairs them (by frame number), each position named by its frame
    key ('01' for left01.jpg), images without a board left out (said in `notes`)."""
    check_board(spacing=spacing, width_n=width_n, height_n=height_n)
    size = check_imager_size(image_size)
    corners = read_mrcal_corners(path, globs=globs, width_n=width_n, height_n=height_n)
    points = board_points(spacing=spacing, width_n=width_n, height_n=height_n)
    return RigObservations(points, corners.pixels,
                           tuple(camera_models(len(globs), models, ["opencv5"] * len(globs))),
                           tuple([size] * len(globs)),
                           tuple(f"cam{c}" for c in range(len(globs))), corners.frame_keys,
                           view_sources=tuple(tuple(f"{path}, image {name}" if name else ""
                                                    for name in names)
                                              for names in corners.image_names),
                           notes=corners.notes(path),
                           # mrcal records no colours: a turned board reads the same
                           orientation_known=np.zeros(corners.pixels.shape[:2], bool),
                           weights=corners.weights)   # mrcal's, from the corners' levels
