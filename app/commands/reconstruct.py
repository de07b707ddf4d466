"""`rigcal reconstruct`: sparse or dense reconstruction with a calibrated rig."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from rigcal.calib.camera import CameraRig
from rigcal.app.cli import Command, Output
from rigcal.errors import FileFormatError, InputError
from rigcal.fileio import atomic_write_bytes
from rigcal.recon.arguments import renamed_sources
from rigcal.recon.dense import SgbmParameters, reconstruct_dense
from rigcal.recon.matching import MatchOptions, match_detections, match_features
from rigcal.recon.ply import write_ply
from rigcal.recon.rectify import RectifyOptions, check_image, rectify
from rigcal.recon.rig_input import load_rig, rig_covariance_from_calibration
from rigcal.recon.triangulate import PointEstimates, triangulate
from rigcal.recon.vnl import MatchTable, read_matches, write_matches, write_points
from rigcal.targets.detections import read_detections
from rigcal.targets.images import read_image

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


def _read_image(path: str) -> np.ndarray:
    """(H, W) or (H, W, 3) BGR uint8 pixels of an image file (targets.images.read_image:
    a missing, damaged or oversized file names itself)."""
    image = read_image(path, grey=False)
    if image.dtype != np.uint8:
        raise InputError(f"needs an 8-bit image, got {image.dtype}", source=path)
    return image


def _pairs(paths: list[str], option: str = "--pairs") -> list[tuple[str, str, str]]:
    """(name, left, right) per pair; names are the left files' stems, made unique."""
    if len(paths) % 2:
        raise InputError(f"needs LEFT RIGHT pairs, got {len(paths)} paths", source=option)
    pairs, seen = [], set()
    for i in range(0, len(paths), 2):
        name = Path(paths[i]).stem
        if name in seen:
            name = f"{name}-{i // 2}"
        seen.add(name)
        pairs.append((name, paths[i], paths[i + 1]))
    return pairs


def _write_sparse(output: Path, labels, estimates: PointEstimates, ascii_ply: bool) -> None:
    write_points(output / "points.vnl", labels, estimates)
    ok = estimates.ok
    write_ply(output / "points.ply", estimates.points[ok], binary=not ascii_ply)
    counts = np.bincount(estimates.status, minlength=6)
    _progress(f"{ok.sum()} of {len(labels)} points ok "
              f"(status counts {counts.tolist()}); wrote {output / 'points.vnl'}")


def _triangulate(rig: CameraRig, args, pixels, indices) -> PointEstimates:
    covariance = (rig_covariance_from_calibration(args.calibration, rig)
                  if args.calibration else None)
    return triangulate(rig, pixels, cameras=indices, pixel_sigma_px=args.pixel_sigma,
                       max_reprojection_px=args.max_reprojection_px, rig_covariance=covariance)


def _sparse_from_table(rig: CameraRig, args, output: Path) -> None:
    table = read_matches(args.points)
    indices = _table_cameras(rig, table)
    estimates = _triangulate(rig, args, table.pixels, indices)
    _write_sparse(output, list(table.points), estimates, args.ascii)


def _sparse_from_features(rig: CameraRig, args, output: Path, indices) -> None:
    options = MatchOptions(detector=args.detector, ratio=args.ratio,
                           max_epipolar_px=args.max_epipolar_px)
    labels, pixels = [], []
    for number, (name, left, right) in enumerate(_pairs(args.pairs), start=1):
        images = [_read_image(left), _read_image(right)]
        with renamed_sources({"image0": left, "image1": right}):
            matches = match_features(rig, *images, cameras=tuple(indices), options=options)
        _progress(f"pair {number} {name}: {len(matches.pixels0)} matches "
                  f"({matches.num_candidates} before the epipolar check)")
        labels += [f"{name}:{i}" for i in range(len(matches.pixels0))]
        pixels.append(np.stack([matches.pixels0, matches.pixels1]))
    if not labels:
        raise InputError("no feature matches in any pair", source="--pairs")
    pixels = np.concatenate(pixels, axis=1)
    names = [rig.cameras[i].name for i in indices]
    write_matches(output / "matches.vnl", names, labels, pixels)
    estimates = _triangulate(rig, args, pixels, indices)
    _write_sparse(output, labels, estimates, args.ascii)


def _sparse_from_detections(rig: CameraRig, args, output: Path, indices) -> None:
    labels, pixels = [], []
    for name, left, right in _pairs(args.detections, "--detections"):
        matches = match_detections(rig, read_detections(left), read_detections(right),
                                   cameras=tuple(indices), sources=(left, right))
        _progress(f"{name}: {len(matches.ids)} target points seen by both cameras")
        labels += [f"{name}:{i}" for i in matches.ids]
        pixels.append(np.stack([matches.pixels0, matches.pixels1]))
    if not labels:  # nothing to triangulate: an empty points.vnl would look like a result
        raise InputError("no target point is seen by both cameras in any pair",
                         source="--detections")
    pixels = np.concatenate(pixels, axis=1)
    estimates = _triangulate(rig, args, pixels, indices)
    _write_sparse(output, labels, estimates, args.ascii)


def _write_image(path: Path, image: np.ndarray) -> None:
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise InputError("OpenCV could not encode the image", source=str(path))
    atomic_write_bytes(path, encoded.tobytes())


def _dense(rig: CameraRig, args, output: Path, indices) -> None:
    parameters = SgbmParameters(min_disparity=args.min_disparity,
                                num_disparities=args.num_disparities,
                                block_size=args.block_size)
    rectification = rectify(rig, cameras=tuple(indices), options=RectifyOptions(fit=args.fit))
    pairs = _pairs(args.pairs)
    # Every image checked before the first pair's folder is written: a bad last image
    # must not leave the earlier pairs' outputs behind as if the run had worked.
    for _, *paths in pairs:
        for path, index in zip(paths, indices):
            check_image(_read_image(path), rig.cameras[index], path)
    for number, (name, left, right) in enumerate(pairs, start=1):
        _progress(f"pair {number} {name}: rectifying and matching (SGBM)")
        images = [_read_image(left), _read_image(right)]
        with renamed_sources({"image0": left, "image1": right}):
            result = reconstruct_dense(rig, *images, rectification=rectification,
                                       parameters=parameters)
        folder = output / name
        for k, image in enumerate(result.rectified):
            _write_image(folder / f"rectified{k}.png", image)
        # 16-bit PNG of 16 x disparity (SGBM's fixed point); 0 = no disparity.
        fixed = np.where(np.isfinite(result.disparity), result.disparity * 16, 0)
        _write_image(folder / "disparity.png", np.clip(fixed, 0, 65535).astype(np.uint16))
        cloud = result.cloud
        write_ply(folder / "cloud.ply", cloud.points, colours=cloud.colours,
                  binary=not args.ascii)
        _progress(f"pair {number} {name}: {len(cloud.points)} points -> {folder / 'cloud.ply'}")


#: The options of the library arguments whose errors name them.
_OPTIONS = {"pixel_sigma_px": "--pixel-sigma", "max_reprojection_px": "--max-reprojection-px",
            "detector": "--detector", "ratio": "--ratio", "max_epipolar_px": "--max-epipolar-px",
            "fit": "--fit", "num_disparities": "--num-disparities",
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
            _sparse_from_table(rig, args, output)
        elif args.detections:
            _sparse_from_detections(rig, args, output, indices)
        elif args.mode == "sparse":
            _sparse_from_features(rig, args, output, indices)
        else:
            _dense(rig, args, output, indices)
    return 0


COMMANDS = (
    Command("reconstruct", "triangulate matched points or compute dense clouds with a "
            "calibrated rig", EXAMPLE, _add_arguments, _run,
            outputs=(Output("output", "-o/--output"),)),
)
