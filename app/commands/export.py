"""`rigcal export`: a rig file to mrcal, OpenCV, CamCal and Kalibr files (the export
stage, rigcal.app.pipeline.evaluation.export)."""
from __future__ import annotations

import argparse

from rigcal.app.cli import Command, Output
from rigcal.app.pipeline.export import export
from rigcal.calib.export import EXPORTERS


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("rig_file", help="a rigcal-rig JSON file")
    parser.add_argument("-o", "--output", required=True, help="folder to write into")
    parser.add_argument("--tools", default=",".join(EXPORTERS),
                        help=f"comma-separated subset of {','.join(EXPORTERS)} (default: all)")


def _run(args: argparse.Namespace) -> int:
    tools = [t.strip() for t in args.tools.split(",") if t.strip()]
    for report in export(args.rig_file, args.output, tools=tools):
        how = "exact" if report.exact else f"fitted, worst difference {report.worst_px:.3g} px"
        print(f"{report.tool:7s} {report.camera}: {report.model} ({how}) -> {report.path}")
    if "mrcal" in tools:
        print("note: a rig file holds no observations, so these .cameramodel files carry no "
              "optimization_inputs; those `rigcal rig` wrote beside rig.json do (mrcal's "
              "uncertainty and residual tools need them)")
    return 0


COMMANDS = (
    Command("export", "write a rig as mrcal .cameramodel, OpenCV YAML, CamCal .cam, Kalibr "
            "camchain", "rigcal export results/rig.json -o results/export", _add_arguments,
            _run, outputs=(Output("output", "-o/--output"),)),
)
