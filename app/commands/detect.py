"""`rigcal detect`: one detection file per image (targets/detections.py), cached by hashes."""
from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import sys
from pathlib import Path

import cv2
import numpy as np

from rigcal.app.cli import Command, Output, path_argument
from rigcal.errors import InputError
from rigcal.fileio import atomic_write_bytes
from rigcal.targets import detections as det
from rigcal.targets.images import read_image

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
EXIT_NOTHING_FOUND = 2


@dataclasses.dataclass(frozen=True)
class ImageOutcome:
    """What happened to one image: status 'found' | 'cached' | 'empty' | 'unreadable'."""

    image: Path
    status: str
    num_points: int
    message: str


def collect_images(arguments: list[str]) -> list[Path]:
    """Image files from files and folders (folders: their image files, sorted)."""
    images: list[Path] = []
    for argument in arguments:
        path = Path(argument)
        if path.is_dir():
            images += sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        elif path.exists():
            images.append(path)
        else:
            raise InputError("no such image file or folder", source=argument)
    if not images:
        raise InputError("no images found", source=" ".join(arguments))
    return images


def output_path(out_dir: Path, image: Path, sha: str) -> Path:
    # Stem plus a hash prefix: two folders' "0001.png" must not share one file.
    return out_dir / f"{image.stem}.{sha[:8]}.json"


def _cached(path: Path, sha: str, target: det.TargetInfo, info: det.DetectorInfo) -> bool:
    if not path.exists():
        return False
    try:
        old = det.read_detections(path)
    except InputError:
        return False
    return (old.image_sha256 == sha and old.target == target and old.detector == info)


def _debug_overlay(image: np.ndarray, points: det.PointSet) -> bytes:
    grey = cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    colour = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR) if grey.ndim == 2 else grey[..., :3].copy()
    for point_id, (x, y) in zip(points.ids, points.pixels):
        centre = (int(round(x * 4)), int(round(y * 4)))
        cv2.circle(colour, centre, 12, (0, 0, 255), 1, cv2.LINE_AA, shift=2)
        cv2.putText(colour, str(point_id), (int(x) + 3, int(y) - 3), cv2.FONT_HERSHEY_PLAIN,
                    0.7, (0, 200, 0), 1, cv2.LINE_AA)
    ok, encoded = cv2.imencode(".png", colour)
    return encoded.tobytes()


def _write_camcal_pt(out: Path, spec, points: det.PointSet) -> str:
    """Writes out's `.pt` twin (targets/camcal_pt.py) when every target point was found."""
    from rigcal.targets.camcal_pt import SUFFIX, write_camcal_pt
    num_points = len(spec.point_ids())
    if len(points) != num_points:
        return f"; no {SUFFIX} file ({len(points)} of {num_points} points)"
    write_camcal_pt(out.with_suffix(SUFFIX), points.ids, points.pixels, num_points=num_points)
    return ""


def detect_one(image_path: Path, spec, out_dir: Path, *, debug_images: bool,
               force: bool, camcal_pt: bool = False) -> ImageOutcome:
    entry = det.detector_for(spec)
    info = det.DetectorInfo(entry.name, entry.version, entry.options(spec))
    target = det.target_info(spec)
    try:
        sha = det.sha256_of_file(image_path)
    except OSError as exc:
        return ImageOutcome(image_path, "unreadable", 0, f"cannot read: {exc.strerror}")
    out = output_path(out_dir, image_path, sha)
    if not force and _cached(out, sha, target, info):
        points = det.read_detections(out).points
        pt_note = _write_camcal_pt(out, spec, points) if camcal_pt else ""
        return ImageOutcome(image_path, "cached", len(points), f"up to date{pt_note}")
    try:
        image = read_image(image_path, grey=False)
    except InputError as exc:   # one bad image does not stop the others
        return ImageOutcome(image_path, "unreadable", 0, exc.message)
    points = entry.detect(image, spec)
    h, w = image.shape[:2]
    det.write_detections(out, det.Detections(str(image_path), sha, (w, h), target, info, points))
    if debug_images:
        atomic_write_bytes(out.with_suffix(".debug.png"), _debug_overlay(image, points))
    pt_note = _write_camcal_pt(out, spec, points) if camcal_pt else ""
    if len(points) == 0:
        return ImageOutcome(image_path, "empty", 0, points.problem or
                            f"no {spec.kind} points found (wrong target, or not in view?)")
    return ImageOutcome(image_path, "found", len(points), f"{len(points)} points{pt_note}")


def _progress(done: int, total: int, name: str) -> None:
    width = 30
    filled = width * done // total
    sys.stderr.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {done}/{total} {name[:40]:40s}")
    if done == total:
        sys.stderr.write("\n")
    sys.stderr.flush()


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("images", nargs="+", metavar="IMAGES_OR_FOLDER",
                        help="image files and/or folders of images")
    parser.add_argument("--target", required=True,
                        help="target spec YAML, or a built-in spec name (e.g. aprilgrid_6x6)")
    parser.add_argument("-o", "--output", required=True, type=path_argument,
                        help="folder for the detection files (one JSON per image)")
    parser.add_argument("--jobs", type=int, default=1, help="images processed in parallel")
    parser.add_argument("--debug-images", action="store_true",
                        help="also write <image>.debug.png overlays of what was found")
    parser.add_argument("--force", action="store_true", help="ignore cached results")
    parser.add_argument("--camcal-pt", action="store_true",
                        help="also write CamCal's 2-D points file (<detection file>.pt, "
                             "targets/camcal_pt.py) for images where every point was found")


def _run(args: argparse.Namespace) -> int:
    from rigcal.targets.specs.loader import resolve_spec
    if args.jobs < 1:
        raise InputError("must be >= 1", source="--jobs")
    spec = resolve_spec(args.target)
    det.detector_for(spec)  # a kind without a detector fails before any image is read
    images = collect_images(args.images)
    outcomes: list[ImageOutcome] = []
    with concurrent.futures.ThreadPoolExecutor(max_workers=args.jobs) as pool:
        futures = [pool.submit(detect_one, image, spec, args.output,
                               debug_images=args.debug_images, force=args.force,
                               camcal_pt=args.camcal_pt)
                   for image in images]
        for done, future in enumerate(concurrent.futures.as_completed(futures), 1):
            outcome = future.result()
            outcomes.append(outcome)
            _progress(done, len(images), outcome.image.name)
    for outcome in sorted(outcomes, key=lambda o: str(o.image)):
        print(f"{outcome.image}: {outcome.status}: {outcome.message}",
              file=sys.stderr if outcome.status in ("empty", "unreadable") else sys.stdout)
    usable = sum(o.num_points > 0 for o in outcomes)
    print(f"rigcal detect: {usable} of {len(outcomes)} images with points -> {args.output}",
          file=sys.stderr)
    if usable == 0:
        print("rigcal detect: error: nothing usable was found", file=sys.stderr)
        return EXIT_NOTHING_FOUND
    return 0


COMMANDS = (
    Command("detect", "detect target points in images; one detection file per image (cached)",
            "rigcal detect images/cam0 --target aprilgrid_6x6 -o session/detections --jobs 2",
            _add_arguments, _run, outputs=(Output("output", "-o/--output"),)),
)
