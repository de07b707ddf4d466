"""Subcommands of rigcal.calib."""
from __future__ import annotations

import argparse
import json

from rigcal.calib.models import model_info, models
from rigcal.cli import Command


def _add_models_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("model", nargs="?", help="show one model in full (default: list all)")
    parser.add_argument("--json", action="store_true", help="machine-readable output")


def _run_models(args: argparse.Namespace) -> int:
    chosen = [model_info(args.model)] if args.model else list(models())
    if args.json:
        print(json.dumps([{**vars(m), "param_names": list(m.param_names)} for m in chosen],
                         indent=2))
        return 0
    for info in chosen:
        print(f"{info.name:13s} {info.num_params:2d} params  {info.description}")
        if args.model:
            print(f"  params:  {' '.join(info.param_names)}")
            print(f"  formula: {info.formula}")
            print(f"  distortion space: {info.distortion_space}; skew: {info.has_skew}; "
                  f"own distortion centre: {info.has_distortion_centre}")
            print(f"  mrcal: {info.mrcal_lensmodel or '-'}; OpenCV distortion length: "
                  f"{info.opencv_num_distortion if info.opencv_num_distortion >= 0 else '-'}; "
                  f"CamCal -m: {info.camcal_model_id if info.camcal_model_id >= 0 else '-'}")
    return 0


COMMANDS = (
    Command("models", "list the registered camera models, their parameters and formulas",
            "rigcal models opencv8", _add_models_arguments, _run_models),
)
