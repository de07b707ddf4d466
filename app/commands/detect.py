"""`rigcal detect`: one detection file per image (targets/detections.py), cached by hashes
(the detect stage, rigcal.app.pipeline.detect)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rigcal.app.cli import Command, Output, path_argument
from rigcal.app.distributed import Execution
from rigcal.app.pipeline.detect import DetectOptions, ImageOutcome, detect, images_in
from rigcal.app.progress import ProgressBar
from rigcal.errors import InputError
from rigcal.targets import detections as det
from rigcal.targets.specs.loader import resolve_spec

EXIT_NOTHING_FOUND = 2


def collect_images(arguments: list[str]) -> list[Path]:
    """Image files from files and folders (folders: their image files, sorted)."""
    images: list[Path] = []
    for argument in arguments:
        path = Path(argument)
        if path.is_dir():
            images += images_in(path)
        elif path.exists():
            images.append(path)
        else:
            raise InputError("no such image file or folder", source=argument)
    if not images:
        raise InputError("no images found", source=" ".join(arguments))
    return images


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("images", nargs="+", metavar="IMAGES_OR_FOLDER",
                        help="image files and/or folders of images")
    parser.add_argument("--target", required=True,
                        help="target spec YAML, or a built-in spec name (e.g. aprilgrid_6x6)")
    parser.add_argument("-o", "--output", required=True, type=path_argument,
                        help="folder for the detection files (one JSON per image)")
    parser.add_argument("--jobs", type=int, default=1,
                        help="images processed in parallel (worker processes)")
    parser.add_argument("--debug-images", action="store_true",
                        help="also write <image>.debug.png overlays of what was found")
    parser.add_argument("--force", action="store_true", help="ignore cached results")
    parser.add_argument("--camcal-pt", action="store_true",
                        help="also write CamCal's 2-D points file (<detection file>.pt, "
                             "targets/camcal_pt.py) for images where every point was found")


def _run(args: argparse.Namespace) -> int:
    if args.jobs < 1:
        raise InputError("must be >= 1", source="--jobs")
    spec = resolve_spec(args.target)
    det.detector_for(spec)  # a kind without a detector fails before any image is read
    images = collect_images(args.images)
    options = DetectOptions(force=args.force, debug_images=args.debug_images,
                            camcal_pt=args.camcal_pt)
    outcomes: list[ImageOutcome] = detect(images, spec, args.output, options,
                                          execution=Execution(jobs=args.jobs),
                                          progress=ProgressBar("detect"))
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
