"""`rigcal weak-calibrate` and `rigcal upgrade`: weakly calibrated stereo rigs (the stages
of rigcal.app.pipeline.weak, where the weak rig file is described)."""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from rigcal.app.cli import Command, Output
from rigcal.app.pipeline.weak import (BASES, UpgradeOptions, image_size_of, load_matches,
                                      read_weak_rig, read_weak_undistortion, upgrade,
                                      weak_calibrate, write_upgrade, write_weak_rig)
from rigcal.errors import InputError
from rigcal.recon import robust
from rigcal.recon.arguments import renamed_sources
from rigcal.recon.weak.devernay import upgrade as devernay
from rigcal.recon.weak.undistortion import undistortion_from

_UNDISTORT_HELP = ("lens models of both cameras (a rigcal rig file, BoofCV stereo.yaml or "
                   "one mrcal .cameramodel per camera): the points are undistorted with "
                   "them into one pinhole before F and the upgrade (the one assumption "
                   "about the lenses; their extrinsics are not used)")


def _add_undistort(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--undistort", nargs="+", metavar="RIG", help=_UNDISTORT_HELP)


def _undistortion(args: argparse.Namespace):
    """The Undistortion of --undistort (printed as the assumption it is), or None."""
    if not args.undistort:
        return None
    undistortion = undistortion_from(args.undistort)
    print(f"assumed: {undistortion.describe()}")
    return undistortion


def _add_weak_calibrate(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("matches", help="vnl table '# position camera point x y', or a "
                        "folder of images cam0/NAME.png, cam1/NAME.png (one pair per position)")
    parser.add_argument("-o", "--output", required=True, help="weak rig file to write (JSON)")
    parser.add_argument("--image-size", nargs=2, type=int, required=True,
                        metavar=("W", "H"), help="imager size of both cameras (px)")
    parser.add_argument("--method", default="lmeds",
                        choices=["linear", *robust.METHODS])
    parser.add_argument("--threshold", type=float, default=1.0,
                        help="RANSAC inlier distance (px)")
    parser.add_argument("--basis", default="virtual", choices=list(BASES))
    _add_undistort(parser)


def _run_weak_calibrate(args: argparse.Namespace) -> int:
    size = image_size_of(args.image_size, "--image-size")
    if not 0 < args.threshold < math.inf:
        raise InputError(f"must be a positive number of pixels, got {args.threshold}",
                         source="--threshold")
    undistortion = _undistortion(args)
    # F is the rig's: the left-right matches of every position, no tracks between them.
    matches = load_matches(args.matches, image_size=size, size_source="--image-size",
                           link=False, undistort=undistortion)
    weak = weak_calibrate(matches, size, method=args.method, threshold_px=args.threshold,
                          basis=args.basis, source=str(args.matches),
                          undistorted=undistortion.record() if undistortion else None)
    write_weak_rig(args.output, weak)
    estimate, inliers = weak.estimate, int(np.sum(weak.estimate.inliers))
    print(f"F from {inliers}/{weak.num_matches} matches ({estimate.method}), "
          f"Sampson RMS {estimate.rms_px:.3f} px, noise {estimate.sigma_px:.3f} px; "
          f"wrote {args.output}")
    return 0


def _add_upgrade(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("matches", help="vnl table '# position camera point x y', or a "
                        "folder of images cam0/NAME.png, cam1/NAME.png (one pair per position)")
    parser.add_argument("--weak", help="weak rig file (rigcal weak-calibrate); not used "
                        "with --space disparity")
    parser.add_argument("--space", default="image", choices=list(devernay.SPACES),
                        help="image: any weakly calibrated pair; disparity: a rectified "
                             "pair (matches on equal rows), reconstructed as (x, y, d, 1) "
                             "with §5's distance in disparity space")
    parser.add_argument("--image-size", nargs=2, type=int, metavar=("W", "H"),
                        help="imager size (px) for the camera files; default: the weak "
                             "rig file's")
    parser.add_argument("-o", "--output", required=True, help="output folder")
    parser.add_argument("--length", nargs=3, metavar=("P", "Q", "METRES"),
                        help="known distance between points P and Q (sets the scale)")
    parser.add_argument("--zero-skew", action="store_true",
                        help="assume zero skew (needed with a single displacement or "
                             "parallel rotation axes)")
    parser.add_argument("--square-pixels", action="store_true",
                        help="assume fx = fy for both cameras (with --zero-skew, what "
                             "nearly parallel rotation axes leave undetermined)")
    _add_undistort(parser)
    parser.add_argument("--no-check", action="store_true",
                        help="write the result even when it fails the sanity checks "
                             "(residuals against the noise, points in front, plausible K)")


def _length(values) -> tuple[int, int, float] | None:
    """--length P Q METRES: two different point ids and a positive finite length."""
    if not values:
        return None
    try:
        p, q, metres = int(values[0]), int(values[1]), float(values[2])
    except ValueError:
        raise InputError(f"needs two point ids and a length in metres, got "
                         f"{' '.join(values)}", source="--length") from None
    if p == q or min(p, q) < 0 or not 0 < metres < math.inf:
        raise InputError(f"needs two different point ids >= 0 and a positive length, got "
                         f"{' '.join(values)}", source="--length")
    return p, q, metres


def _check_undistortion(args: argparse.Namespace, undistortion) -> None:
    """The weak rig and the upgrade's matches must be undistorted alike."""
    recorded = read_weak_undistortion(args.weak) if args.weak else None
    if recorded is None and undistortion is None:
        return
    if undistortion is None:
        raise InputError(f"the weak rig {args.weak} was calibrated on undistorted points "
                         f"(pinhole f, cx, cy = {', '.join(f'{v:g}' for v in recorded)}): "
                         "pass the same --undistort", source="--undistort")
    if args.space == "disparity":
        raise InputError("a rectified pair (--space disparity) is already undistorted",
                         source="--undistort")
    ours = np.array([undistortion.focal_px, *undistortion.centre])
    if recorded is None or not np.allclose(recorded, ours, rtol=0, atol=1e-6):
        raise InputError(f"differs from the weak rig {args.weak}'s undistortion (pinhole "
                         f"{'none' if recorded is None else recorded.tolist()}): pass the "
                         "--undistort weak-calibrate was given", source="--undistort")


def _run_upgrade(args: argparse.Namespace) -> int:
    size = image_size_of(args.image_size, "--image-size") if args.image_size else None
    length = _length(args.length)
    if args.space == "image" and not args.weak:
        raise InputError("needs the weak rig file (rigcal weak-calibrate) in image space",
                         source="--weak")
    if args.space == "disparity" and size is None:
        raise InputError("needs the image size with --space disparity", source="--image-size")
    undistortion = _undistortion(args)
    _check_undistortion(args, undistortion)
    cameras = None
    if args.space == "image":
        _, cameras, weak_size = read_weak_rig(args.weak)
        size = size or weak_size
    # A point seen at one position constrains F only (weak-calibrate), not the upgrade.
    matches = load_matches(args.matches, min_positions=2, image_size=size,
                           size_source="--image-size" if args.image_size else
                           f"{args.weak}: field 'image_size'", undistort=undistortion)
    options = UpgradeOptions(space=args.space, zero_skew=True if args.zero_skew else None,
                             square_pixels=args.square_pixels, length=length,
                             check=not args.no_check)
    with renamed_sources({"length": "--length"}):
        result = upgrade(matches, cameras, options, source=str(args.matches))
    for failure in result.checks.failures:
        print(f"warning: implausible result kept (--no-check): {failure}")
    folder = Path(args.output)
    written = write_upgrade(folder, result, size)
    _print_upgrade(result, matches.positions, written)
    return 0


def _print_upgrade(result: devernay.EuclideanUpgrade, positions: np.ndarray, written) -> None:
    """The summary: what was assumed, what the motions determine, what was written;
    positions (n,): the matches' position numbers of the upgrade's positions."""
    assumed = [name for name, used in (("zero skew", result.zero_skew),
                                       ("square pixels", result.square_pixels)) if used]
    print(f"assumed: {', '.join(assumed) if assumed else 'nothing about the intrinsics'}")
    groups = len(result.groups.references)
    print(f"pairs of positions: "
          f"{', '.join(f'{positions[a]}-{positions[b]}' for a, b in result.pairs)} "
          f"({groups} group{'s' if groups > 1 else ''} sharing the rig); rotations "
          f"{', '.join(f'{a:.1f}' for a in result.angles_deg)} deg"
          + (f", axes {result.axes_angle_deg:.1f} deg apart"
             if np.isfinite(result.axes_angle_deg) else "")
          + f"; {result.outliers} observations inconsistent between positions, left out "
          "of the final bundle")
    uncertainty = result.uncertainty
    if uncertainty is not None:
        print(f"predicted 1 sigma (noise {uncertainty.sigma_px:.3f} px): "
              f"{uncertainty.describe()}")
        for name in uncertainty.undetermined:
            print(f"warning: not determined by the motions (--no-check): {name} "
                  f"{uncertainty.std[name]:.3g}")
    units = "metres" if result.scale == "length" else "baselines"
    K = result.K
    print(f"Euclidean upgrade from {len(positions)} positions, image RMS "
          f"{result.rms_px:.3f} px; "
          + "; ".join(f"camera {c}: fx {K[c, 0, 0]:.2f} fy {K[c, 1, 1]:.2f} c "
                      f"({K[c, 0, 2]:.2f}, {K[c, 1, 2]:.2f}) px, skew {K[c, 0, 1]:.3g} px "
                      "(dropped in the pinhole file)" for c in (0, 1))
          + f"; units: {units}; wrote {', '.join(str(p) for p in written)}, "
          f"camera-0/1.cameramodel")


COMMANDS = (
    Command("weak-calibrate", "weak calibration of a stereo rig: robust F and the "
            "projective camera pair",
            "rigcal weak-calibrate matches.vnl --image-size 640 480 -o weak.json",
            _add_weak_calibrate, _run_weak_calibrate,
            outputs=(Output("output", "-o/--output", "file"),)),
    Command("upgrade", "Euclidean reconstruction from a weakly calibrated rig moved "
            "rigidly (Devernay & Faugeras)",
            "rigcal upgrade matches.vnl --weak weak.json -o out --length 3 7 0.25",
            _add_upgrade, _run_upgrade, outputs=(Output("output", "-o/--output"),)),
)
