"""`rigcal session init|status|run|capture`: a resumable lab session (rigcal.app.session)."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from rigcal.app.cli import Command, Output, path_argument
from rigcal.app.commands.inputs import (add_accept_implausible_argument,
                                        add_robust_fit_arguments, robust_fit_options)
from rigcal.app.distributed import Execution
from rigcal.app.session.config import init_session
from rigcal.app.session.guidance import session_guidance
from rigcal.app.session.runner import run_session, session_status
from rigcal.app.session.stages import SOURCES, STAGE_NAMES, RunOptions
from rigcal.errors import InputError
from rigcal.rig.calibrate import RigOptions
from rigcal.fileio import atomic_write_bytes

#: `rigcal session capture` found no camera: not an error of the input, a fact of the
#: machine; scripts test for it and skip capture.
EXIT_NO_CAMERA = 3


def _add_init(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("session", type=path_argument,
                        help="session folder to create or update")
    parser.add_argument("--images", type=Path, required=True,
                        help="folder with one subfolder of images per camera")
    parser.add_argument("--target", required=True,
                        help="target spec YAML or built-in name (e.g. camcal_planes_7x6)")
    parser.add_argument("--models", default="opencv5",
                        help="camera model for all cameras, or one per camera, comma-separated")


def _add_run_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("session", type=path_argument, help="session folder (session.yaml)")
    parser.add_argument("--source", choices=SOURCES, default="auto",
                        help="what the calibration uses: detections from the images, or a "
                        "synthetic session's observations.json (default auto: detections "
                        "when there are images)")
    parser.add_argument("--held-out-fraction", type=float, default=0.4,
                        help="share of positions the evaluation holds out (default 0.4)")
    parser.add_argument("--max-positions", type=int, default=None,
                        help="K: the evaluation calibrates from k = ..K positions (default, as "
                        "`rigcal evaluate`: 7 counts from the first k at which every camera "
                        "can be calibrated)")
    parser.add_argument("--split-seed", type=int, default=0, help="seed of the evaluation split")
    add_robust_fit_arguments(parser, scope="LM/SLM: ", threshold_unit="px",
                             automatic=", SLM only")
    add_accept_implausible_argument(parser)


def _add_run(parser: argparse.ArgumentParser) -> None:
    _add_run_options(parser)
    parser.add_argument("--jobs", type=int, default=1,
                        help="local processes for detection and per-view calibration")
    parser.add_argument("--scheduler", help="Dask scheduler address (tcp://host:port) for "
                        "detection and per-view calibration; workers must see the images")
    parser.add_argument("--until", choices=STAGE_NAMES,
                        help="stop after this stage")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def _add_status(parser: argparse.ArgumentParser) -> None:
    _add_run_options(parser)
    parser.add_argument("--no-guidance", action="store_true",
                        help="leave out the capture guidance (it re-solves SLM and ranks "
                        "candidate board poses by the uncertainty they would leave: seconds)")


def _add_capture(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("session", type=path_argument,
                        help="session folder; frames go to images/cam<i>")
    parser.add_argument("--devices", default="0,1",
                        help="OpenCV VideoCapture indices, one per camera (default 0,1)")
    parser.add_argument("--frames", type=int, required=True,
                        help="synchronized frames (target positions) to save")
    parser.add_argument("--interval", type=float, default=2.0,
                        help="seconds between frames, to move the target (default 2)")


ACTIONS = {
    "init": ("write session.yaml and target.yaml for a folder of camera image folders",
             _add_init),
    "status": ("show which stages are done and which would run, and why; then where the "
               "projection uncertainty is worst and which board pose to take next "
               "(e.g. rigcal session status /tmp/session)", _add_status),
    "run": ("run every stage that is not up to date: detect, perview, INITIAL, LM, SLM, "
            "evaluate, report, export", _add_run),
    "capture": ("save N synchronized frames from cameras via OpenCV VideoCapture",
                _add_capture),
}


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True,
                                parser_class=type(parser))
    for name, (summary, add) in ACTIONS.items():
        add(sub.add_parser(name, help=summary, description=summary))


def _run_options(args: argparse.Namespace) -> RunOptions:
    execution = Execution(jobs=getattr(args, "jobs", 1), scheduler=getattr(args, "scheduler",
                                                                           None))
    return RunOptions(source=args.source, execution=execution,
                      held_out_fraction=args.held_out_fraction,
                      max_positions=args.max_positions, split_seed=args.split_seed,
                      progress=not getattr(args, "no_progress", False),
                      stop_after=getattr(args, "until", None),
                      calibration=RigOptions(**robust_fit_options(args)))


def _init(args: argparse.Namespace) -> int:
    models = [m for m in args.models.split(",") if m]
    config = init_session(args.session, images=args.images, target=args.target,
                              models=models)
    print(f"{config.folder / 'session.yaml'}: {len(config.cameras)} cameras "
          f"({', '.join(c.name for c in config.cameras)}), target {config.target_file}")
    return 0


def _status(args: argparse.Namespace) -> int:
    for state in session_status(args.session, _run_options(args)):
        print(f"{state.name:9s} {state.state:8s} {state.why}")
    if not args.no_guidance:
        for line in session_guidance(args.session, _run_options(args),
                                     say=lambda message: print(message, file=sys.stderr)):
            print(line)
    return 0


def _run(args: argparse.Namespace) -> int:
    outcomes = run_session(args.session, _run_options(args),
                               say=lambda message: print(message, file=sys.stderr))
    ran = sum(o.state == "ran" for o in outcomes)
    print(f"rigcal session: {ran} stage(s) ran, "
          f"{sum(o.state == 'up to date' for o in outcomes)} up to date, "
          f"{sum(o.state == 'skipped' for o in outcomes)} skipped"
          + "".join(f", {o.name} refused" for o in outcomes if o.state == "refused")
          + f"; results in {args.session / 'results'}")
    report = args.session / "report" / "index.html"
    if report.is_file():
        print(f"report: {report}")
    for outcome in outcomes:
        if outcome.state == "refused":
            print(f"warning: {outcome.name} was refused and has no results: {outcome.detail}")
    return 0


def _open_cameras(devices: list[int], open_device):
    """(captures, []) of every device opened with open_device (cv2.VideoCapture), or
    (None, the devices that did not open), the others released."""
    captures = [open_device(d) for d in devices]
    closed = [d for d, c in zip(devices, captures) if not c.isOpened()]
    if closed:
        for capture in captures:
            capture.release()
        return None, closed
    return captures, []


def _capture(args: argparse.Namespace) -> int:
    import cv2  # 0.7 s of start-up that only capture needs (the other actions read no video)
    try:
        devices = [int(d) for d in args.devices.split(",") if d.strip()]
    except ValueError:
        raise InputError(f"must be comma-separated integers, got {args.devices!r}",
                         source="--devices") from None
    if args.frames < 1:
        raise InputError(f"must be >= 1, got {args.frames}", source="--frames")
    captures, closed = _open_cameras(devices, cv2.VideoCapture)
    if captures is None:
        print(f"rigcal session capture: no camera at VideoCapture index(es) "
              f"{', '.join(map(str, closed))}; nothing captured", file=sys.stderr)
        return EXIT_NO_CAMERA
    try:
        for j in range(args.frames):
            # grab() on every camera first, retrieve() after: the frames are as close
            # in time as the drivers allow (hardware triggering is better still).
            if not all(c.grab() for c in captures):
                raise InputError(f"a camera stopped delivering frames at frame {j}",
                                 source="--devices")
            for c, capture in enumerate(captures):
                ok, frame = capture.retrieve()
                encoded_ok, png = cv2.imencode(".png", frame) if ok else (False, None)
                if not encoded_ok:
                    raise InputError(f"camera {devices[c]} returned no frame {j}",
                                     source="--devices")
                atomic_write_bytes(args.session / "images" / f"cam{c}" / f"pos{j:03d}.png",
                                   png.tobytes())
            print(f"\r  captured {j + 1}/{args.frames}", end="", file=sys.stderr, flush=True)
            if j + 1 < args.frames:
                time.sleep(args.interval)
        print(file=sys.stderr)
    finally:
        for capture in captures:
            capture.release()
    print(f"{args.session / 'images'}: {args.frames} frames from {len(devices)} cameras")
    return 0


RUNNERS = {"init": _init, "status": _status, "run": _run, "capture": _capture}


def _dispatch(args: argparse.Namespace) -> int:
    return RUNNERS[args.action](args)


COMMANDS = (
    Command("session", "a resumable lab session: init | status | run | capture",
            "rigcal session run /tmp/session --jobs 2", _add_arguments, _dispatch,
            outputs=(Output("session", "SESSION", actions=("init", "run", "capture")),)),
)
