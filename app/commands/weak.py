"""`rigcal weak-calibrate` and `rigcal upgrade`: weakly calibrated stereo rigs.

Weak rig file (JSON, format "rigcal-weak-rig", version 1): F (x1^T F x0 = 0), the
image sizes, the projective basis (kind and its five matches), the projective
camera pair P0, P1 in that basis, the noise estimate and F's covariance.
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from rigcal.calib.camera import Camera, CameraRig, default_provenance
from rigcal.calib.export import write_mrcal
from rigcal.app.cli import Command, Output
from rigcal.errors import FileFormatError, InputError
from rigcal.fileio import atomic_write_json, atomic_write_text, read_json
from rigcal.recon import robust
from rigcal.recon.arguments import renamed_sources
from rigcal.recon.table import MAX_MAGNITUDE
from rigcal.recon.weak import fundamental, projective
from rigcal.recon.weak.devernay import upgrade as devernay
from rigcal.recon.weak.projective import read_matches
from rigcal.targets.images import check_image_size

WEAK_FORMAT, WEAK_VERSION = "rigcal-weak-rig", 1

_BASES = {
    "virtual": lambda F, x0, x1, size0, size1: fundamental.virtual_basis(F, size0, size1),
    "real": lambda F, x0, x1, size0, size1: fundamental.real_basis(F, x0, x1),
    "canonical": lambda F, x0, x1, size0, size1: fundamental.canonical_basis(),
}


def _load_matches(path, *, min_positions: int = 1, image_size=None,
                  size_source: str = "--image-size"):
    """projective.Matches of a vnl table, or of an image folder (cam0/, cam1/ paired by
    name: SIFT matches and tracks, recon.weak.images; only tracks seen at
    min_positions positions, and images of `image_size` (W, H), from `size_source`,
    when given)."""
    if Path(path).is_dir():
        from rigcal.recon.weak import images  # cv2's SIFT: 1.8 s of start-up, folders only
        pairs, names = images.read_image_pairs(path)
        height, width = pairs[0][0].shape[:2]
        if image_size is not None and tuple(image_size) != (width, height):
            raise InputError(f"is {image_size[0]}x{image_size[1]}, the images of {path} "
                             f"{width}x{height} (cam0/{names[0]})", source=size_source)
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
                        choices=["linear", *robust.METHODS])
    parser.add_argument("--threshold", type=float, default=1.0,
                        help="RANSAC inlier distance (px)")
    parser.add_argument("--basis", default="virtual", choices=list(_BASES))


def _run_weak_calibrate(args: argparse.Namespace) -> int:
    size = _image_size(args.image_size, "--image-size")
    if not 0 < args.threshold < math.inf:
        raise InputError(f"must be a positive number of pixels, got {args.threshold}",
                         source="--threshold")
    matches = _load_matches(args.matches, image_size=size)
    x0, x1 = _pooled(matches)
    reason = fundamental.degeneracy(x0, x1)
    if reason is not None:  # before the solver: it would fail on these, naming no file
        raise InputError("the stereo matches (points seen by both cameras at one position) "
                         f"do not determine the epipolar geometry: {reason}",
                         source=str(args.matches))
    options = {} if args.method == "linear" else {"threshold_px": args.threshold}
    estimate = fundamental.estimate_fundamental(x0, x1, method=args.method, **options)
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
    """(F (3, 3), cameras (2, 3, 4), image_size of camera 0) of a weak rig file, checked:
    format and version, F finite of rank 2, the image sizes, P0 and P1 finite of rank 3
    and consistent with F.  FileFormatError names the file and the field."""
    source = str(path)
    document = read_json(path, what="weak rig file (rigcal weak-calibrate)")
    if not isinstance(document, dict) or document.get("format") != WEAK_FORMAT:
        raise FileFormatError(f"not a {WEAK_FORMAT} file (written by rigcal weak-calibrate)",
                              source=source, field="format")
    version = document.get("version")
    if version != WEAK_VERSION or isinstance(version, bool):
        raise FileFormatError(f"version {version!r} is not supported (this rigcal reads "
                              f"version {WEAK_VERSION})", source=source, field="version")
    F = _matrix(document, "F", (3, 3), source)
    singular = np.linalg.svd(F, compute_uv=False)
    if not singular[1] > _RANK_TOLERANCE * singular[0] or \
            singular[2] > _RANK_TOLERANCE * singular[0]:
        raise FileFormatError(f"must have rank 2 (singular values {singular[0]:.3g}, "
                              f"{singular[1]:.3g}, {singular[2]:.3g})", source=source,
                              field="F")
    sizes = document.get("image_size")
    if not isinstance(sizes, list) or len(sizes) != 2:
        raise FileFormatError("must be [[W, H], [W, H]], one per camera", source=source,
                              field="image_size")
    size = [_image_size(value, source, f"image_size[{c}]") for c, value in enumerate(sizes)]
    cameras = _matrix(document, "P", (2, 3, 4), source)
    for c, P in enumerate(cameras):
        singular = np.linalg.svd(P, compute_uv=False)
        if not singular[2] > _RANK_TOLERANCE * singular[0]:
            raise FileFormatError("must have rank 3 (a projective camera)", source=source,
                                  field=f"P[{c}]")
    implied = projective.fundamental_of(*cameras)
    unit = F / np.linalg.norm(F)
    if min(np.linalg.norm(implied - unit), np.linalg.norm(implied + unit)) > _AGREEMENT:
        raise FileFormatError("P[0] and P[1] do not have the epipolar geometry F (was the "
                              "file edited?)", source=source, field="P")
    return F, cameras, size[0]


#: A singular value below this fraction of the largest is zero (F's third, P's ...);
#: the writer's F and P are exact to ~1e-15.
_RANK_TOLERANCE = 1e-9
#: |F(P0, P1) - F| (unit norms, up to sign) of a consistent weak rig file.
_AGREEMENT = 1e-6


def _matrix(document: dict, key: str, shape: tuple[int, ...], source: str) -> np.ndarray:
    """document[key], nested lists of `shape` of JSON numbers (not true/false) each
    finite with |value| <= MAX_MAGNITUDE, as an array; FileFormatError naming the field."""
    if key not in document:
        raise FileFormatError("is missing", source=source, field=key)
    items = [document[key]]
    for size in shape:
        if not all(isinstance(v, list) and len(v) == size for v in items):
            raise FileFormatError(f"must be {'x'.join(map(str, shape))} nested lists of "
                                  "numbers", source=source, field=key)
        items = [x for v in items for x in v]
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and
               abs(v) <= MAX_MAGNITUDE for v in items):  # 1e400 parses as inf
        raise FileFormatError(f"must hold finite numbers (|value| <= {MAX_MAGNITUDE:g})",
                              source=source, field=key)
    return np.array(items, dtype=float).reshape(shape)


def _image_size(value, source: str, field: str | None = None) -> tuple[int, int]:
    """A (W, H) imager size, two positive integers (targets.images.check_image_size's
    limits), from the command line or a file; InputError naming source and field."""
    if not isinstance(value, (list, tuple)) or len(value) != 2 or any(
            isinstance(v, bool) or not isinstance(v, int) for v in value):
        raise InputError(f"must be W H, two positive integers, got {value!r}", source=source,
                         field=field)
    check_image_size(*value, source=source, field=field)
    return int(value[0]), int(value[1])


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


def _upgraded(stereo, cameras, args: argparse.Namespace, length) -> devernay.EuclideanUpgrade:
    """devernay.upgrade; its errors name its arguments (stereo, H12, X1...), which on the
    command line all come from the matches (length: from --length)."""
    with renamed_sources({"length": "--length"}, default=str(args.matches)):
        return devernay.upgrade(stereo, cameras, zero_skew=True if args.zero_skew else None,
                                length=length, refuse_implausible=not args.no_check,
                                space=args.space)


def _run_upgrade(args: argparse.Namespace) -> int:
    size = _image_size(args.image_size, "--image-size") if args.image_size else None
    length = _length(args.length)
    if args.space == "image" and not args.weak:
        raise InputError("needs the weak rig file (rigcal weak-calibrate) in image space",
                         source="--weak")
    if args.space == "disparity" and size is None:
        raise InputError("needs the image size with --space disparity", source="--image-size")
    cameras = None
    if args.space == "image":
        _, cameras, weak_size = read_weak_rig(args.weak)
        size = size or weak_size
    # A point seen at one position constrains F only (weak-calibrate), not the upgrade.
    matches = _load_matches(args.matches, min_positions=2, image_size=size,
                            size_source="--image-size" if args.image_size else
                            f"{args.weak}: field 'image_size'")
    for point in length[:2] if length else ():
        if point not in matches.point:
            raise InputError(f"point {point} is not in the matches {args.matches}",
                             source="--length")
    stereo = [matches.stereo(p) for p in matches.positions]
    for position, pair in zip(matches.positions, stereo):
        if len(pair.point) == 0:
            raise InputError(f"position {position} has no point seen by both cameras",
                             source=str(args.matches))
    result = _upgraded(stereo, cameras, args, length)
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
