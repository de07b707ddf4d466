"""`rigcal uncertainty`: the projection uncertainty of a rig calibration (rig.uncertainty,
mrcal's definition: the calibration's noise propagated through the solve, the rig frame
averaged over the target positions), per camera over the imager at chosen ranges.  It
calibrates as `rigcal rig` does (same inputs and options), then propagates."""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from rigcal.app.cli import Command, Output
from rigcal.app.commands.inputs import load_observations, target_length_unit
from rigcal.app.commands.rig import (add_input_arguments, add_solve_arguments, check_options,
                                     rig_options)
from rigcal.app.report_figures import projection_uncertainty_maps
from rigcal.errors import InputError
from rigcal.fileio import atomic_write_bytes, atomic_write_json
from rigcal.rig.crossval import median_range
from rigcal.rig.uncertainty import (UncertaintyMap, parse_ranges, rig_state_covariance,
                                    uncertainty_maps)

FORMAT_NAME = "rigcal-uncertainty"
FORMAT_VERSION = 1
#: The printed summary: the imager cut into this many cells across and down.
SUMMARY_CELLS = 3


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    add_input_arguments(parser)
    add_solve_arguments(parser)
    parser.add_argument("--camera", type=int, action="append", metavar="N",
                        help="a camera index (repeat for several; default: every camera)")
    parser.add_argument("--range", default=None, metavar="R1,R2,...",
                        help="distances from the camera, in the target's length unit, "
                        "comma-separated; inf = at infinity (default: the median target "
                        "distance and inf)")
    parser.add_argument("--step", type=int, default=32, metavar="PX",
                        help="grid spacing over the imager, px (default 32)")
    parser.add_argument("-o", "--output", required=True,
                        help="folder for uncertainty.json and uncertainty.png")


def cell_summary(m: UncertaintyMap, cells: int = SUMMARY_CELLS) -> list[str]:
    """The map's worst std in each of cells x cells regions of the imager, as text rows."""
    rows = np.array_split(np.arange(m.std_px.shape[0]), cells)
    cols = np.array_split(np.arange(m.std_px.shape[1]), cells)
    lines = []
    for r in rows:
        values = []
        for c in cols:
            block = m.std_px[np.ix_(r, c)]
            values.append(f"{np.nanmax(block):8.3f}" if np.isfinite(block).any() else "       -")
        lines.append(" ".join(values))
    return lines


def document(maps, unit: str) -> dict:
    """uncertainty.json: per camera and range, the grid, its std and the summaries."""
    def number(value: float):
        return None if not math.isfinite(value) else round(float(value), 6)

    return {"format": FORMAT_NAME, "version": FORMAT_VERSION, "unit": unit,
            "what": "worst-direction 1-sigma projection std, px (mrcal's definition)",
            "maps": [{"camera": m.camera, "camera_index": m.camera_index,
                      "range": "inf" if math.isinf(m.range_m) else m.range_m,
                      "median_px": number(m.median_px), "worst_px": number(m.worst_px),
                      "centre_px": number(m.centre_px),
                      "grid_x": m.grid_px[0, :, 0].tolist(), "grid_y": m.grid_px[:, 0, 1].tolist(),
                      "std_px": [[number(v) for v in row] for row in m.std_px]}
                     for m in maps]}


def _run(args: argparse.Namespace) -> int:
    check_options(args)
    if args.method not in ("LM", "SLM"):
        raise InputError(f"the uncertainty is of an LM or SLM solve, not {args.method}",
                         source="--method")
    if args.loss != "none":
        raise InputError("the uncertainty propagates Gaussian pixel noise through a "
                         "least-squares solve; a robust loss reweights it", source="--loss")
    ranges = parse_ranges(args.range) if args.range is not None else None
    if args.step < 1:
        raise InputError(f"must be >= 1 px, got {args.step}", source="--step")
    data = load_observations(args)
    for c in args.camera or ():
        if not 0 <= c < data.num_cameras:
            raise InputError(f"must be a camera index in [0, {data.num_cameras}), got {c}",
                             source="--camera")
    options = rig_options(args)
    print(f"rigcal uncertainty: calibrating {data.num_cameras} cameras, "
          f"{data.num_positions} positions ({args.method})...", file=sys.stderr)
    from rigcal.rig.calibrate import calibrate_rig
    result = calibrate_rig(data, options)
    if ranges is None:
        ranges = (median_range(data, result), math.inf)
    print(f"{result.method}: RMS {result.rms_px:.4f} px over {result.num_observations} "
          f"inliers; propagating...", file=sys.stderr)
    covariance = rig_state_covariance(data, result, options)
    maps = uncertainty_maps(covariance, result.rig, ranges, cameras=args.camera,
                            step_px=args.step)
    unit = "m" if target_length_unit(args) == "m" else "squares"
    print(f"projection uncertainty (worst-direction 1 sigma, px; input noise "
          f"{covariance.sigma_px:.3f} px per coordinate):")
    for m in maps:
        where = "infinity" if math.isinf(m.range_m) else f"{m.range_m:.4g} {unit}"
        print(f"{m.camera} at {where}: centre {m.centre_px:.3f}, median {m.median_px:.3f}, "
              f"worst {m.worst_px:.3f}; worst per region of the imager:")
        for line in cell_summary(m):
            print("    " + line)
    out = Path(args.output)
    atomic_write_json(out / "uncertainty.json", document(maps, unit))
    sizes = [result.rig.cameras[m.camera_index].image_size for m in maps]
    atomic_write_bytes(out / "uncertainty.png",
                       projection_uncertainty_maps(maps, sizes, unit=unit))
    print(f"wrote {out / 'uncertainty.json'}, {out / 'uncertainty.png'}")
    return 0


COMMANDS = (
    Command("uncertainty", "projection uncertainty of a calibration over each imager at "
            "chosen ranges (mrcal's definition)",
            "rigcal uncertainty /tmp/session --camera 1 --range 1,5,20 -o /tmp/unc",
            _add_arguments, _run, outputs=(Output("output", "-o/--output"),)),
)
