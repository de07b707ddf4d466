"""The detect stage: images -> one rigcal-detections file per image (targets/detections.py),
cached by the image's content hash.

An image's file is <folder>/<stem>.<sha8>.json (stem plus a hash prefix: two folders'
"0001.png" must not share one file).  It is up to date, and the image is not read again,
when it exists, is readable and records the same image hash, target and detector (name,
version, options).  Reading and detecting run as independent tasks wherever an Execution
says (inline, processes, Dask: rigcal.app.distributed); the files are written here, by the
calling process, so a cluster's workers only need to see the images.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import numpy as np

from rigcal.app.distributed import Execution, run_tasks
from rigcal.errors import InputError
from rigcal.fileio import atomic_write_bytes
from rigcal.targets import detections as det
from rigcal.targets.camcal_pt import SUFFIX as CAMCAL_PT_SUFFIX
from rigcal.targets.camcal_pt import write_camcal_pt
from rigcal.targets.images import read_image

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
Progress = Callable[[int, int], None]


def images_in(folder: Path) -> list[Path]:
    """The image files of `folder` (by suffix, IMAGE_SUFFIXES), sorted."""
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def detection_path(folder: Path, image: Path, sha256: str) -> Path:
    """Where the detections of `image` (content hash `sha256`) are written in `folder`."""
    return folder / f"{image.stem}.{sha256[:8]}.json"


@dataclasses.dataclass(frozen=True)
class DetectOptions:
    """force: detect again even when an up-to-date file exists; debug_images: also write
    <file>.debug.png, the image with what was found; camcal_pt: also write CamCal's 2-D
    points file (<file>.pt, targets/camcal_pt.py) when every target point was found."""

    force: bool = False
    debug_images: bool = False
    camcal_pt: bool = False


class DetectTask(NamedTuple):
    """One image to detect (a worker's whole input): the image, the target spec, and
    whether to draw the debug overlay."""

    image: Path
    spec: object
    overlay: bool = False


class DetectOutcome(NamedTuple):
    """What a worker found in one image: its size (w, h) px and points, or why it could
    not read it (problem); overlay: the debug PNG when asked for."""

    image: Path
    image_size: tuple[int, int] | None
    points: det.PointSet | None
    problem: str | None
    overlay: bytes | None = None


def detect_task(task: DetectTask) -> DetectOutcome:
    """Runs on a worker: reads one image and detects the target in it."""
    try:
        image = read_image(task.image, grey=False)
    except InputError as exc:   # one bad image does not stop the others
        return DetectOutcome(task.image, None, None, exc.message)
    points = det.detector_for(task.spec).detect(image, task.spec)
    overlay = _debug_overlay(image, points) if task.overlay else None
    return DetectOutcome(task.image, (image.shape[1], image.shape[0]), points, None, overlay)


def _debug_overlay(image: np.ndarray, points: det.PointSet) -> bytes:
    """PNG of `image` with each found point circled and labelled with its id."""
    import cv2  # 0.7 s of start-up, for an optional output: only when it is asked for
    grey = cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    colour = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR) if grey.ndim == 2 else grey[..., :3].copy()
    for point_id, (x, y) in zip(points.ids, points.pixels):
        centre = (int(round(x * 4)), int(round(y * 4)))
        cv2.circle(colour, centre, 12, (0, 0, 255), 1, cv2.LINE_AA, shift=2)
        cv2.putText(colour, str(point_id), (int(x) + 3, int(y) - 3), cv2.FONT_HERSHEY_PLAIN,
                    0.7, (0, 200, 0), 1, cv2.LINE_AA)
    _, encoded = cv2.imencode(".png", colour)
    return encoded.tobytes()


@dataclasses.dataclass(frozen=True)
class ImageOutcome:
    """What the stage did with one image.

    status      "found" | "cached" | "empty" (no point found) | "unreadable"
    num_points  points in its detection file (0 when empty or unreadable)
    message     for the user: what was found, or why nothing was
    path        its detection file (None when unreadable: no file is written)
    """

    image: Path
    status: str
    num_points: int
    message: str
    path: Path | None


class _Detector(NamedTuple):
    """What an up-to-date detection file must record: the target and the detector."""

    spec: object
    target: det.TargetInfo
    info: det.DetectorInfo


def _detector(spec) -> _Detector:
    entry = det.detector_for(spec)  # InputError for a kind without a detector
    return _Detector(spec, det.target_info(spec),
                     det.DetectorInfo(entry.name, entry.version, entry.options(spec)))


def _up_to_date(path: Path, sha256: str, detector: _Detector) -> det.Detections | None:
    """The detections in `path` when they are of this image, target and detector."""
    if not path.is_file():
        return None
    try:
        old = det.read_detections(path)
    except InputError:  # a damaged cache entry is redone, not an error
        return None
    same = (old.image_sha256 == sha256 and old.target == detector.target
            and old.detector == detector.info)
    return old if same else None


def _camcal_pt(path: Path, detector: _Detector, points: det.PointSet) -> str:
    """Writes path's `.pt` twin when every target point was found; a note otherwise."""
    num_points = len(detector.spec.point_ids())
    if len(points) != num_points:
        return f"; no {CAMCAL_PT_SUFFIX} file ({len(points)} of {num_points} points)"
    write_camcal_pt(path.with_suffix(CAMCAL_PT_SUFFIX), points.ids, points.pixels,
                    num_points=num_points)
    return ""


def _cached(image: Path, path: Path, points: det.PointSet, detector: _Detector,
            options: DetectOptions) -> ImageOutcome:
    note = _camcal_pt(path, detector, points) if options.camcal_pt else ""
    return ImageOutcome(image, "cached", len(points), f"up to date{note}", path)


def _written(found: DetectOutcome, sha256: str, folder: Path, detector: _Detector,
             options: DetectOptions) -> ImageOutcome:
    """The detection file (and its twins) of what a worker found, written atomically."""
    if found.problem is not None:
        return ImageOutcome(found.image, "unreadable", 0, found.problem, None)
    path = detection_path(folder, found.image, sha256)
    points = found.points
    det.write_detections(path, det.Detections(str(found.image), sha256, found.image_size,
                                              detector.target, detector.info, points))
    if found.overlay is not None:
        atomic_write_bytes(path.with_suffix(".debug.png"), found.overlay)
    note = _camcal_pt(path, detector, points) if options.camcal_pt else ""
    if len(points) == 0:
        return ImageOutcome(found.image, "empty", 0, points.problem or
                            f"no {detector.spec.kind} points found (wrong target, or not in "
                            "view?)", path)
    return ImageOutcome(found.image, "found", len(points), f"{len(points)} points{note}", path)


def detect(images: Sequence[Path], spec, folder: Path, options: DetectOptions = DetectOptions(),
           *, execution: Execution = Execution(),
           progress: Progress | None = None) -> list[ImageOutcome]:
    """The detect stage: a detection file in `folder` for each of `images` (N paths) of the
    target `spec`, the up-to-date ones kept (unless options.force).  Returns the N
    outcomes in the images' order; an unreadable image is an outcome, not an error (the
    others are still detected).  progress(done, total) counts the images detected."""
    detector = _detector(spec)
    outcomes: list[ImageOutcome | None] = [None] * len(images)
    todo: list[tuple[int, str]] = []  # (index into images, sha256)
    for k, image in enumerate(images):
        try:
            sha256 = det.sha256_of_file(image)
        except OSError as exc:
            outcomes[k] = ImageOutcome(image, "unreadable", 0,
                                       f"cannot read: {exc.strerror}", None)
            continue
        path = detection_path(folder, image, sha256)
        old = None if options.force else _up_to_date(path, sha256, detector)
        if old is not None:
            outcomes[k] = _cached(image, path, old.points, detector, options)
        else:
            todo.append((k, sha256))
    tasks = [DetectTask(images[k], spec, options.debug_images) for k, _ in todo]
    found = run_tasks(detect_task, tasks, execution=execution, progress=progress)
    for (k, sha256), result in zip(todo, found):
        outcomes[k] = _written(result, sha256, folder, detector, options)
    return outcomes
