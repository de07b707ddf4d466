"""Subcommands of rigcal.calib."""
from __future__ import annotations

import argparse
import json

import numpy as np

from rigcal.app.cli import Command
from rigcal.calib import poses
from rigcal.calib.camera import read_rig
from rigcal.calib.models import model_info, models


def _add_models_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("model", nargs="?", help="show one model in full (default: list all)")
    parser.add_argument("--json", action="store_true", help="machine-readable output")


def _chosen(name: str | None) -> list:
    """The models to show: every registered one (a configured family once, by its first
    example), the one named, or a configured family's examples when it is named bare."""
    if name is None:
        families = {}
        for info in models():
            families.setdefault(info.family, info)
        return list(families.values())
    examples = [info for info in models() if info.configuration and info.family == name]
    return examples or [model_info(name)]


def _params_text(info) -> str:
    if not info.configuration:
        return " ".join(info.param_names)
    config = info.config
    return (f"fx fy cx cy, then per knot (i, j), i < Nx = {config['Nx']}, j < Ny = "
            f"{config['Ny']}, row by row: dux_i_j duy_i_j ({' '.join(info.param_names[4:8])} "
            "...)")


def _run_models(args: argparse.Namespace) -> int:
    chosen = _chosen(args.model)
    if args.json:
        print(json.dumps([{**vars(m), "param_names": list(m.param_names)} for m in chosen],
                         indent=2))
        return 0
    for info in chosen:
        if info.configuration and not args.model:
            print(f"{info.family:14s} 4 + 2 Nx Ny params  {info.description}; configured by "
                  f"{' '.join(info.config)}, e.g. {info.name}")
            continue
        print(f"{info.name:14s} {info.num_params:2d} params  {info.description}")
        if args.model:
            print(f"  params:  {_params_text(info)}")
            print(f"  formula: {info.formula}")
            print(f"  distortion space: {info.distortion_space}; skew: {info.has_skew}; "
                  f"own distortion centre: {info.has_distortion_centre}")
            print(f"  mrcal: {info.mrcal_lensmodel or '-'}; OpenCV distortion length: "
                  f"{info.opencv_num_distortion if info.opencv_num_distortion >= 0 else '-'}; "
                  f"CamCal -m: {info.camcal_model_id if info.camcal_model_id >= 0 else '-'}")
            print(f"  wide angle (rays at and beyond 90 deg): {info.wide_angle}; "
                  f"cv2 module: {info.opencv_module or '-'}; Kalibr: {info.kalibr_model or '-'}")
    return 0


def _add_inspect_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("rig_file", help="a rigcal-rig JSON file")


def _run_inspect(args: argparse.Namespace) -> int:
    rig = read_rig(args.rig_file)
    producer = rig.provenance.get("producer", "unknown producer")
    print(f"{args.rig_file}: {len(rig.cameras)} camera(s), written by {producer}")
    for camera in rig.cameras:
        info = model_info(camera.model)
        w, h = camera.image_size
        R, t = camera.cam_from_rig
        angle = np.degrees(poses.rotation_angle(R))
        print(f"  {camera.name}: {camera.model}, {w}x{h} px, cam_from_rig: "
              f"{angle:.3f} deg, |t| = {np.linalg.norm(t):.6f} m")
        values = "  ".join(f"{n}={v:.6g}" for n, v in zip(info.param_names, camera.params))
        print(f"    {values}")
    return 0


COMMANDS = (
    Command("models", "list the registered camera models, their parameters and formulas",
            "rigcal models opencv8", _add_models_arguments, _run_models),
    Command("inspect", "check a rig file and print its cameras",
            "rigcal inspect results/rig.json", _add_inspect_arguments, _run_inspect),
)
