"""`rigcal reconstruct`: sparse or dense reconstruction with a calibrated rig (the stages
of rigcal.app.pipeline.reconstruction)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from rigcal.app.cli import Command, Output
from rigcal.app.pipeline.reconstruction import (DenseOptions, Matches, Pair, TriangulationOptions,
                                                dense_pairs, match_detection_pairs,
                                                match_image_pairs, triangulate_matches,
                                                write_matches_table, write_points)
from rigcal.calib.camera import CameraRig
from rigcal.errors import FileFormatError, InputError
from rigcal.recon.arguments import renamed_sources
from rigcal.recon.dense import SgbmParameters
from rigcal.recon.matching import MatchOptions
from rigcal.recon.rig_input import load_rig
from rigcal.recon.triangulate import PointEstimates
from rigcal.recon.vnl import MatchTable, read_matches

# Runs as is from the project root when ../shared/data is present.
EXAMPLE = ("rigcal reconstruct ../shared/data/boofcv-stereo-calibration/Bumblebee2_Chess/"
           "stereo.yaml --pairs ../shared/data/boofcv-stereo-scenes/chair01_left.jpg "
           "../shared/data/boofcv-stereo-scenes/chair01_right.jpg --mode dense -o out/chair")


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("rig", nargs="+", metavar="RIG",
                        help="a rigcal-rig file, a BoofCV stereo.yaml, or mrcal .cameramodel "
                             "files (one per camera)")
    parser.add_argument("--pairs", nargs="+", metavar="IMAGE", default=[],
                        help="images LEFT RIGHT [LEFT RIGHT ...] of the two --cameras")
    parser.add_argument("-o", "--output", required=True, help="output folder")
    parser.add_argument("--mode", choices=("sparse", "dense"), default="sparse")
    parser.add_argument("--points", metavar="MATCHES.vnl",
                        help="sparse: matched pixels '# camera point x y' (any number of "
                             "cameras); without it features are matched in each pair")
    parser.add_argument("--detections", nargs="+", metavar="JSON", default=[],
                        help="sparse: target detection files LEFT RIGHT [LEFT RIGHT ...] "
                             "(rigcal detect); points are matched by target point id")
    parser.add_argument("--cameras", nargs=2, metavar=("LEFT", "RIGHT"), default=["0", "1"],
                        help="rig cameras (names or indices) of the pairs (default: 0 1)")
    parser.add_argument("--calibration", metavar="JSON",
                        help="sparse: rigcal-calibration summary of the rig (rigcal rig); its "
                             "parameter covariance (the full matrix; the standard deviations "
                             "in older files) is added to the point covariance")
    parser.add_argument("--pixel-sigma", type=float, default=0.5,
                        help="pixel noise (px) for the point covariance (default 0.5)")
    parser.add_argument("--max-reprojection-px", type=float, default=None,
                        help="flag points whose RMS reprojection error exceeds this")
    parser.add_argument("--detector", choices=("sift", "orb"), default="sift")
    parser.add_argument("--ratio", type=float, default=0.75, help="Lowe's ratio (0.75)")
    parser.add_argument("--max-epipolar-px", type=float, default=2.0,
                        help="epipolar (Sampson) gate for matches, px (2)")
    parser.add_argument("--fit", choices=("all", "valid"), default="all",
                        help="rectified size: keep all source pixels, or only valid ones")
    parser.add_argument("--rectification", choices=("auto", "pinhole", "latlon"),
                        default="auto",
                        help="dense: rectified views, pinhole or latitude-longitude "
                             "(mrcal's LENSMODEL_LATLON: wide and fisheye lenses, rays "
                             "beyond 90 degrees); auto: latlon when a camera sees more than "
                             "120 degrees (default)")
    parser.add_argument("--fov-deg", type=float, default=None, metavar="DEG",
                        help="dense latlon: the lenses' full field of view (a fisheye's "
                             "image circle), when it is narrower than the model's over the "
                             "imager")
    parser.add_argument("--num-disparities", type=int, default=128, help="SGBM, multiple of 16")
    parser.add_argument("--min-disparity", type=int, default=0)
    parser.add_argument("--block-size", type=int, default=5, help="SGBM block size, odd")
    parser.add_argument("--ascii", action="store_true", help="write ASCII PLY (default binary)")


def _progress(message: str) -> None:
    print(f"rigcal reconstruct: {message}", file=sys.stderr, flush=True)


def _camera_index(rig: CameraRig, key: str) -> int | None:
    """The rig index of a camera name or index as written (a name wins over an index);
    None when the rig has no such camera."""
    names = [c.name for c in rig.cameras]
    if key in names:
        return names.index(key)
    if key.isascii() and key.isdigit() and int(key) < len(names):
        return int(key)
    return None


def _rig_cameras(rig: CameraRig) -> str:
    """'0 left, 1 right': the rig's cameras for messages."""
    return ", ".join(f"{i} {c.name}" for i, c in enumerate(rig.cameras))


def _argument_cameras(rig: CameraRig, keys) -> list[int]:
    """Rig indices of the --cameras LEFT RIGHT pair."""
    indices = [_camera_index(rig, key) for key in keys]
    for key, index in zip(keys, indices):
        if index is None:
            raise InputError(f"no camera named {key!r} in the rig (its cameras: "
                             f"{_rig_cameras(rig)})", source="--cameras")
    if len(set(indices)) != len(indices):
        raise InputError(f"names camera {rig.cameras[indices[0]].name!r} twice",
                         source="--cameras")
    return indices


def _table_cameras(rig: CameraRig, table: MatchTable) -> list[int]:
    """Rig indices of a matches table's cameras; an unknown or repeated camera is named
    with the line of its first row."""
    indices: dict[int, str] = {}
    for key, line in zip(table.cameras, table.camera_lines):
        index = _camera_index(rig, key)
        if index is None:
            raise FileFormatError(f"no camera named {key!r} in the rig (its cameras: "
                                  f"{_rig_cameras(rig)})", source=table.source, line=line,
                                  field="camera")
        if index in indices:
            raise FileFormatError(f"camera {key!r} is camera {indices[index]!r} again "
                                  f"(rig camera {index} {rig.cameras[index].name})",
                                  source=table.source, line=line, field="camera")
        indices[index] = key
    if len(indices) < 2:
        raise FileFormatError(f"observes points with camera {table.cameras[0]!r} only: "
                              "triangulation needs two or more cameras", source=table.source)
    return list(indices)


def _pairs(paths: list[str], option: str = "--pairs") -> list[Pair]:
    """One Pair per LEFT RIGHT; names are the left files' stems, made unique."""
    if len(paths) % 2:
        raise InputError(f"needs LEFT RIGHT pairs, got {len(paths)} paths", source=option)
    pairs, seen = [], set()
    for i in range(0, len(paths), 2):
        name = Path(paths[i]).stem
        if name in seen:
            name = f"{name}-{i // 2}"
        seen.add(name)
        pairs.append(Pair(name, paths[i], paths[i + 1]))
    return pairs


def _sparse(rig: CameraRig, args, output: Path, matches: Matches) -> None:
    """The triangulate stage on `matches`, its files, and a summary."""
    options = TriangulationOptions(pixel_sigma_px=args.pixel_sigma,
                                   max_reprojection_px=args.max_reprojection_px,
                                   calibration=args.calibration)
    estimates: PointEstimates = triangulate_matches(rig, matches, options)
    points = write_points(output, matches.labels, estimates, ascii_ply=args.ascii)
    counts = np.bincount(estimates.status, minlength=6)
    _progress(f"{estimates.ok.sum()} of {len(matches.labels)} points ok "
              f"(status counts {counts.tolist()}); wrote {points}")


def _table_matches(rig: CameraRig, path: str) -> Matches:
    table = read_matches(path)
    return Matches(list(table.points), table.pixels, tuple(_table_cameras(rig, table)))


#: The options of the library and pipeline arguments whose errors name them.
_OPTIONS = {"pairs": "--pairs", "detections": "--detections",
            "pixel_sigma_px": "--pixel-sigma", "max_reprojection_px": "--max-reprojection-px",
            "detector": "--detector", "ratio": "--ratio", "max_epipolar_px": "--max-epipolar-px",
            "fit": "--fit", "fov_deg": "--fov-deg", "rectification": "--rectification",
            "num_disparities": "--num-disparities",
            "min_disparity": "--min-disparity", "block_size": "--block-size"}


def _check_inputs(args: argparse.Namespace) -> None:
    """One source of points: --points, --detections or --pairs (dense: --pairs only)."""
    given = [option for option, value in (("--points", args.points),
                                          ("--detections", args.detections),
                                          ("--pairs", args.pairs)) if value]
    if len(given) > 1:
        raise InputError(f"give one of --points, --detections and --pairs, not "
                         f"{' and '.join(given)}", source=given[1])
    if args.mode == "dense" and given and given[0] != "--pairs":
        raise InputError("--mode dense computes clouds from image --pairs", source=given[0])
    if not given:
        raise InputError("give image --pairs (or, in sparse mode, --points or --detections)",
                         source="--pairs")


def _run(args: argparse.Namespace) -> int:
    _check_inputs(args)
    rig = load_rig(args.rig)
    if len(rig.cameras) < 2:
        raise InputError(f"the rig has {len(rig.cameras)} camera: reconstruction needs two "
                         "or more", source=" ".join(args.rig))
    output = Path(args.output)
    indices = _argument_cameras(rig, args.cameras)
    with renamed_sources(_OPTIONS):
        if args.points:
            _sparse(rig, args, output, _table_matches(rig, args.points))
        elif args.detections:
            matches = match_detection_pairs(rig, _pairs(args.detections, "--detections"),
                                            indices, progress=_progress)
            _sparse(rig, args, output, matches)
        elif args.mode == "sparse":
            options = MatchOptions(detector=args.detector, ratio=args.ratio,
                                   max_epipolar_px=args.max_epipolar_px)
            matches = match_image_pairs(rig, _pairs(args.pairs), indices, options,
                                        progress=_progress)
            write_matches_table(output, rig, matches)
            _sparse(rig, args, output, matches)
        else:
            sgbm = SgbmParameters(min_disparity=args.min_disparity,
                                  num_disparities=args.num_disparities,
                                  block_size=args.block_size)
            dense_pairs(rig, _pairs(args.pairs), indices,
                        DenseOptions(fit=args.fit, sgbm=sgbm, ascii_ply=args.ascii,
                                     rectification=args.rectification, fov_deg=args.fov_deg),
                        output,
                        progress=_progress)
    return 0


COMMANDS = (
    Command("reconstruct", "triangulate matched points or compute dense clouds with a "
            "calibrated rig", EXAMPLE, _add_arguments, _run,
            outputs=(Output("output", "-o/--output"),)),
)
