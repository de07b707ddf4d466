"""`rigcal weak-calibrate` and `rigcal upgrade`: weakly calibrated stereo rigs.

Weak rig file (JSON, format "rigcal-weak-rig", version 1): F (x1^T F x0 = 0), the
image sizes, the projective basis (kind and its five matches), the projective
camera pair P0, P1 in that basis, the noise estimate and F's covariance.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from rigcal.calib.camera import Camera, CameraRig, default_provenance
from rigcal.cli import Command, Output
from rigcal.errors import FileFormatError, InputError
from rigcal.fileio import atomic_write_json, atomic_write_text
from rigcal.recon.weak import devernay, fundamental
from rigcal.recon.weak.projective import read_matches

WEAK_FORMAT, WEAK_VERSION = "rigcal-weak-rig", 1

_BASES = {
    "virtual": lambda F, x0, x1, size0, size1: fundamental.virtual_basis(F, size0, size1),
    "real": lambda F, x0, x1, size0, size1: fundamental.real_basis(F, x0, x1),
    "canonical": lambda F, x0, x1, size0, size1: fundamental.canonical_basis(),
}


def _load_matches(path, *, min_positions: int = 1):
    """projective.Matches of a vnl table, or of an image folder (cam0/, cam1/ paired by
    name: SIFT matches and tracks, recon.weak.images; only tracks seen at
    min_positions positions)."""
    if Path(path).is_dir():
        from rigcal.recon.weak import images
        pairs, _ = images.read_image_pairs(path)
        return images.match_positions(pairs, min_positions=min_positions)
    return read_matches(path)


def _pooled(matches):
    """All stereo matches of every position (the rig's F is fixed): (x0, x1) (N, 2)."""
    pairs = [matches.stereo(p) for p in matches.positions]
    return (np.concatenate([p.x0 for p in pairs]), np.concatenate([p.x1 for p in pairs]))


def _add_weak_calibrate(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("matches", help="vnl table '# position camera point x y', or a "
                        "folder of images cam0/NAME.png, cam1/NAME.png (one pair per position)")
    parser.add_argument("-o", "--output", required=True, help="weak rig file to write (JSON)")
    parser.add_argument("--image-size", nargs=2, type=int, required=True,
                        metavar=("W", "H"), help="imager size of both cameras (px)")
    parser.add_argument("--method", default="lmeds",
                        choices=["linear", *fundamental.ROBUST_METHODS])
    parser.add_argument("--threshold", type=float, default=1.0,
                        help="RANSAC inlier distance (px)")
    parser.add_argument("--basis", default="virtual", choices=list(_BASES))


def _run_weak_calibrate(args: argparse.Namespace) -> int:
    matches = _load_matches(args.matches)
    x0, x1 = _pooled(matches)
    options = {} if args.method == "linear" else {"threshold_px": args.threshold}
    estimate = fundamental.estimate_fundamental(x0, x1, method=args.method, **options)
    size = tuple(args.image_size)
    basis = _BASES[args.basis](estimate.F, x0[estimate.inliers], x1[estimate.inliers],
                               size, size)
    P0, P1 = fundamental.projective_cameras(estimate.F, basis, image_size0=size,
                                            image_size1=size)
    atomic_write_json(args.output, {
        "format": WEAK_FORMAT, "version": WEAK_VERSION,
        "F": estimate.F.tolist(), "image_size": [list(size), list(size)],
        "basis": {"kind": basis.kind, "points0": basis.points0.tolist(),
                  "points1": basis.points1.tolist()},
        "P": [P0.tolist(), P1.tolist()],
        "sigma_px": estimate.sigma_px, "rms_px": estimate.rms_px,
        "inliers": int(np.sum(estimate.inliers)), "matches": len(x0),
        "method": estimate.method, "covariance_F": estimate.covariance.tolist(),
        "provenance": default_provenance(options={"method": args.method,
                                                  "basis": args.basis})})
    print(f"F from {int(np.sum(estimate.inliers))}/{len(x0)} matches ({estimate.method}), "
          f"Sampson RMS {estimate.rms_px:.3f} px, noise {estimate.sigma_px:.3f} px; "
          f"wrote {args.output}")
    return 0


def read_weak_rig(path) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """(F (3, 3), cameras (2, 3, 4), image_size) of a weak rig file."""
    try:
        document = json.loads(Path(path).read_text())
    except OSError as exc:
        raise InputError(f"cannot read ({exc.strerror})", source=str(path)) from None
    except json.JSONDecodeError as exc:
        raise FileFormatError(f"not JSON ({exc.msg})", source=str(path), line=exc.lineno)
    if not isinstance(document, dict) or document.get("format") != WEAK_FORMAT:
        raise FileFormatError(f"not a {WEAK_FORMAT} file", source=str(path), field="format")
    try:
        F = np.array(document["F"], dtype=float).reshape(3, 3)
        cameras = np.array(document["P"], dtype=float).reshape(2, 3, 4)
        size = tuple(int(v) for v in document["image_size"][0])
    except (KeyError, ValueError, TypeError) as exc:
        raise FileFormatError(f"missing or malformed field ({exc})", source=str(path)) from None
    return F, cameras, size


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
    parser.add_argument("--no-check", action="store_true",
                        help="write the result even when it fails the sanity checks "
                             "(residuals against the noise, points in front, plausible K)")


def _run_upgrade(args: argparse.Namespace) -> int:
    # A point seen at one position constrains F only (weak-calibrate), not the upgrade.
    matches = _load_matches(args.matches, min_positions=2)
    cameras, size = None, tuple(args.image_size) if args.image_size else None
    if args.space == "image":
        if not args.weak:
            raise InputError("needs the weak rig file (rigcal weak-calibrate) in image "
                             "space", source="--weak")
        _, cameras, weak_size = read_weak_rig(args.weak)
        size = size or weak_size
    if size is None:
        raise InputError("needs the image size with --space disparity", source="--image-size")
    length = None
    if args.length:
        try:
            length = (int(args.length[0]), int(args.length[1]), float(args.length[2]))
        except ValueError:
            raise InputError("needs two point ids and a length in metres",
                             source="--length") from None
    stereo = [matches.stereo(p) for p in matches.positions]
    result = devernay.upgrade(stereo, cameras, zero_skew=True if args.zero_skew else None,
                              length=length, refuse_implausible=not args.no_check,
                              space=args.space)
    for failure in result.checks.failures:
        print(f"warning: implausible result kept (--no-check): {failure}")
    folder = Path(args.output)
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["# point X Y Z"] + [f"{i} {x:.9g} {y:.9g} {z:.9g}"
                                 for i, (x, y, z) in zip(result.point_ids, result.points)]
    atomic_write_text(folder / "points.vnl", "\n".join(lines) + "\n")
    rig = CameraRig(tuple(
        Camera(f"camera-{c}", "pinhole", result.K[c][[0, 1, 0, 1], [0, 1, 2, 2]], size,
               pose) for c, pose in enumerate([(np.eye(3), np.zeros(3)),
                                               result.cam1_from_cam0])))
    from rigcal.rig.export import write_mrcal
    write_mrcal(rig, folder)
    units = "metres" if result.scale == "length" else "baselines"
    print(f"Euclidean upgrade from {len(stereo)} positions, rotations "
          f"{', '.join(f'{a:.1f}' for a in result.angles_deg)} deg, image RMS "
          f"{result.rms_px:.3f} px; skew dropped in the pinhole files: "
          f"{result.K[0, 0, 1]:.3g}, {result.K[1, 0, 1]:.3g} px; units: {units}; "
          f"wrote {folder}/points.vnl, camera-0/1.cameramodel")
    return 0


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
