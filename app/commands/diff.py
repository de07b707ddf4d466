"""`rigcal diff A B`: the projection difference of two calibrations of the same cameras over
each imager, the implied transform between their frames fitted (calib.projection_diff, as
mrcal-show-projection-diff): per camera the median, RMS, 95th percentile and worst
difference, a JSON file and a plot."""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from rigcal.app.cli import Command, Output
from rigcal.app.report_figures import crossval_maps
from rigcal.calib import poses
from rigcal.calib.camera import CameraRig, read_rig
from rigcal.calib.projection_diff import GRID_STEP_PX, RigDifference, diff_rigs
from rigcal.errors import InputError
from rigcal.fileio import atomic_write_bytes, atomic_write_json

FORMAT_NAME = "rigcal-diff"
FORMAT_VERSION = 1


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("a", metavar="A", help="a rig or camera file (rigcal-rig .json) or "
                        "a mrcal .cameramodel")
    parser.add_argument("b", metavar="B", help="the same cameras calibrated otherwise")
    parser.add_argument("--range", type=float, default=math.inf, metavar="DISTANCE",
                        help="distance from the camera the compared points are at, in the "
                        "files' length unit; a rigid transform is fitted (default: "
                        "infinity, a rotation is fitted)")
    parser.add_argument("--per-camera", action="store_true",
                        help="fit each camera's own transform (each lens compared alone); "
                        "default: one for the whole rig, so that the cameras' relative poses "
                        "are compared too")
    parser.add_argument("--step", type=int, default=GRID_STEP_PX, metavar="PX",
                        help=f"grid spacing over the imager, px (default {GRID_STEP_PX})")
    parser.add_argument("-o", "--output", required=True,
                        help="folder for diff.json and diff.png")


def read_calibration(path: str) -> CameraRig:
    """A rig from a rigcal-rig file, or a one-camera rig from a mrcal .cameramodel."""
    if path.endswith(".cameramodel"):
        if not Path(path).is_file():
            raise InputError("no such file", source=path)
        from rigcal.calib.mrcal_model import read_cameramodel
        return CameraRig((read_cameramodel(path),))
    return read_rig(path)


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(poses.rotvec_from_matrix(R))))


def document(diff: RigDifference, a: str, b: str) -> dict:
    """diff.json: the inputs, the range, the fitted transform(s) and per-camera numbers."""
    def number(value: float):
        return None if not math.isfinite(value) else round(float(value), 6)

    return {
        "format": FORMAT_NAME, "version": FORMAT_VERSION, "a": a, "b": b,
        "range": "inf" if math.isinf(diff.range_m) else diff.range_m,
        "per_camera": diff.per_camera,
        "cameras": [{"camera": d.camera, "median_px": number(d.median_px),
                     "rms_px": number(d.rms_px), "p95_px": number(d.p95_px),
                     "max_px": number(d.max_px),
                     "b_from_a": {"R": t.R.tolist(), "t": t.t.tolist()}}
                    for d, t in zip(diff.cameras, diff.b_from_a)],
    }


def table(diff: RigDifference) -> str:
    lines = ["camera     median px   RMS px   95% px   max px   fitted rotation",
             "---------- --------- -------- -------- -------- ---------------"]
    for d, t in zip(diff.cameras, diff.b_from_a):
        lines.append(f"{d.camera:<10} {d.median_px:9.3f} {d.rms_px:8.3f} {d.p95_px:8.3f} "
                     f"{d.max_px:8.3f} {_angle_deg(t.R):11.4f} deg")
    return "\n".join(lines)


def _run(args: argparse.Namespace) -> int:
    if not (args.range > 0):
        raise InputError(f"must be a distance > 0 (or inf), got {args.range}", source="--range")
    if args.step < 1:
        raise InputError(f"must be >= 1 px, got {args.step}", source="--step")
    rig_a, rig_b = read_calibration(args.a), read_calibration(args.b)
    try:
        diff = diff_rigs(rig_a, rig_b, args.range, per_camera=args.per_camera,
                         step_px=args.step)
    except InputError as exc:
        raise InputError(f"{args.a} and {args.b}: {exc.message}", source="A B") from None
    where = "infinity" if math.isinf(diff.range_m) else f"{diff.range_m:g}"
    fitted = "each camera's own" if diff.per_camera else "one for the whole rig"
    print(f"projection difference at {where} over each imager (implied "
          f"{'rotation' if math.isinf(diff.range_m) else 'transform'} fitted: {fitted}):")
    print(table(diff))
    out = Path(args.output)
    atomic_write_json(out / "diff.json", document(diff, args.a, args.b))
    atomic_write_bytes(out / "diff.png", crossval_maps(
        diff.cameras, range_m=diff.range_m, label="A vs B (px)",
        title=f"projection difference of {_shown(args.a, args.b)} and "
              f"{_shown(args.b, args.a)} at {where}, implied motion fitted"))
    print(f"wrote {out / 'diff.json'}, {out / 'diff.png'}")
    return 0


def _shown(path: str, other: str) -> str:
    """`path`'s name, with its folder when `other` has the same name (a/rig.json, b/rig.json)."""
    path_, other_ = Path(path), Path(other)
    if path_.name != other_.name:
        return path_.name
    return f"{path_.parent.name}/{path_.name}" if path_.parent.name else path_.name


COMMANDS = (
    Command("diff", "projection difference of two calibrations over each imager, the implied "
            "rotation fitted (as mrcal-show-projection-diff)",
            "rigcal diff before/rig.json after/rig.json -o diff", _add_arguments, _run,
            outputs=(Output("output", "-o/--output"),)),
)
