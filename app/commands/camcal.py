"""`rigcal camcal` (CamCal-compatible single-image calibration) and `rigcal calibrate`
(one camera from a folder of views).

`rigcal camcal` keeps CamCal's options and defaults (manual §4.2–4.5): -i image (raw 8-bit
of -x by -y pixels, or PNG/JPEG/PGM/TIFF/BMP), -g set-up (a CamCal set-up file, or a rigcal
target spec), -p 2-D points file, -e edge image, -r camera file, -m 0..16, and the detector's
-b -l -c -s -S.  CamCal never recomputes a .pt or .cam "already present on the disk"; rigcal
recomputes when the inputs changed: each file it writes has a sidecar `<file>.rigcal.json`
with the SHA-256 of its inputs and the options.  A .pt without a sidecar is the user's own
("use your own 2D points file", §4.3) and is used as given.  -e names the edge image
written when the image is detected (raw 8-bit, 255 on edge pixels, CamCal's `<image>.edg`);
rigcal never reads one (its detector needs the gradients, not a binary edge map).

Outputs (atomic): `<image>.cam`, rigcal's CamCal camera layout (calib.export.camcal_cam_text:
origin at the top-left pixel's corner, T in mm), and `<image>.cam.tos`, the linear
Faugeras–Toscani perspective matrix M (3 x 4, CamCal §2.3: (su, sv, s) = M (x, y, z, 1)) in
CamCal's conventions (pixel origin at the corner of the top-left pixel, target in mm),
scaled so that |m3| = 1 and det(M[:, :3]) > 0: one comment line, then three lines of four
numbers.

The .cam layout and the mrcal writer are calib.export's, mrcal's corners.vnl reader
calib.corners'.
"""
from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import numpy as np

from rigcal.app.cli import Command, Output
from rigcal.app.commands.inputs import (add_accept_implausible_argument,
                                        add_robust_fit_arguments, target_shape_choice)
from rigcal.app.pipeline.model_comparison import compare_and_choose
from rigcal.calib import poses
from rigcal.calib.camera import CameraRig, default_provenance, write_rig
from rigcal.calib.corners import (board_points, check_board, check_imager_size,
                                  read_mrcal_corners)
from rigcal.calib.detection_views import (common_image_size, detection_pixels,
                                          read_detection_folder)
from rigcal.calib.export import camcal_cam_text, write_mrcal
from rigcal.calib.mrcal_model import board_lattice, optimization_inputs
from rigcal.calib.models import model_info
from rigcal.calib.splined import check_name as check_splined_name
from rigcal.calib.splined import is_splined
from rigcal.calib.single import (CAMCAL_MODES, DEFAULT_CAMCAL_MODE, SingleCalibration,
                                 SingleOptions, calibrate_single)
from rigcal.calib.target_warp import target_warp_document, target_warp_summary
from rigcal.errors import InputError, listed
from rigcal.rig.plausibility import ImplausibleCalibration, camera_implausibility
from rigcal.fileio import (atomic_write_bytes, atomic_write_json,
                           atomic_write_text, check_file_name, check_output_file)
from rigcal.targets.camcal_pt import read_camcal_pt, write_camcal_pt
from rigcal.targets.images import MIN_IMAGE_SIDE, check_image_size, read_image
from rigcal.targets.specs.base import Circles
from rigcal.targets.specs.camcal_setup import read_camcal_setup
from rigcal.targets.specs.loader import builtin_specs, resolve_spec

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".pgm", ".pnm", ".tif", ".tiff", ".bmp")
SIDECAR_SUFFIX = ".rigcal.json"
CAMCAL_MINUS_RIGCAL_PX = 0.5  # CamCal's pixel origin is the top-left pixel's corner
MM_PER_M = 1000.0


# ------------------------------------------------------------------------ inputs --

def read_grey_image(path: Path, *, width: int, height: int) -> np.ndarray:
    """(height, width) uint8: a raw 8-bit file of width*height bytes (CamCal §4.2), or any
    image format OpenCV reads (by suffix), converted to grey by targets.images.read_image.
    InputError naming the file (or -x/-y for a raw image's impossible size)."""
    if path.suffix.lower() in IMAGE_SUFFIXES:
        return read_image(path, grey=True)
    check_image_size(width, height, source="-x/-y", minimum=MIN_IMAGE_SIDE)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read the image: {exc.strerror}", source=str(path)) from None
    if len(data) != width * height:
        raise InputError(f"a raw image of -x {width} by -y {height} has {width * height} "
                         f"bytes, the file has {len(data)}", source=str(path))
    return np.frombuffer(data, np.uint8).reshape(height, width)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _one_board(spec, source: str):
    """`spec`, unless it is a target of several boards (their poses unknown: `rigcal rig`)."""
    if spec.kind == "multi":
        raise InputError("a target of several boards is calibrated by `rigcal rig` (which "
                         "estimates the boards' poses), not one camera at a time", source=source)
    return spec


def _setup_target(path: str):
    """(points (P, 3), circles or None, spec for detection or None) from a CamCal set-up file
    or a rigcal target spec (YAML or built-in name).  A set-up file whose points are those of
    a built-in disk target is detected with that spec."""
    if path in builtin_specs() or Path(path).suffix.lower() in (".yaml", ".yml"):
        spec = _one_board(resolve_spec(path), path)
        return spec.points(), spec.circles(), spec
    if not Path(path).is_file():
        raise InputError("no such CamCal set-up file", source=path)
    setup = read_camcal_setup(path)
    circles = (None if setup.setup_type == 0 else
               Circles(setup.points, setup.axis_u, setup.axis_v))
    for name in builtin_specs():
        spec = resolve_spec(name)
        if spec.circles() is not None and spec.points().shape == setup.points.shape \
                and np.allclose(spec.points(), setup.points, atol=1e-6):
            return setup.points, circles, spec
    return setup.points, circles, None


def _sidecar_matches(path: Path, inputs: dict) -> bool:
    sidecar = Path(str(path) + SIDECAR_SUFFIX)
    if not (path.is_file() and sidecar.is_file()):
        return False
    try:
        return json.loads(sidecar.read_text()) == inputs
    except (OSError, ValueError):
        return False


def _write_sidecar(path: Path, inputs: dict) -> None:
    atomic_write_json(Path(str(path) + SIDECAR_SUFFIX), inputs)


def _detector_options(args) -> dict:
    return {"blur_size": args.b, "min_distance": args.l, "closure_gap": args.c,
            "low_threshold": args.s, "high_threshold": args.S}


def _points_file(args, image_path: Path, setup_sha: str, num_points: int, spec) -> np.ndarray:
    """The 2-D points (P, 2) in rigcal pixels: from -p when up to date or the user's own,
    else detected in the image and written to -p."""
    points_path = Path(args.p or f"{args.i}.pt")
    sidecar = Path(str(points_path) + SIDECAR_SUFFIX)
    if points_path.is_file() and not sidecar.is_file():
        print(f"{points_path}: using your own 2-D points file (no rigcal sidecar)")
        return read_camcal_pt(points_path)
    inputs = {"image_sha256": _sha256(image_path) if image_path.is_file() else None,
              "setup_sha256": setup_sha, "detector": _detector_options(args)}
    if _sidecar_matches(points_path, inputs):
        print(f"{points_path}: up to date")
        return read_camcal_pt(points_path)
    if spec is None:
        raise InputError("detection needs a disk target the detector knows (a rigcal spec, "
                         "or a set-up file of a built-in disk target); give your own points "
                         "with -p", source=args.g)
    # The disk detector loads cv2 and its native kernels (1.5 s of start-up): here, where an
    # image without an up-to-date points file is detected, not for every camcal command.
    from rigcal.targets.disk_ellipses import DiskOptions
    from rigcal.targets.disks import detect_disks
    from rigcal.targets.edges import EdgeOptions
    image = read_grey_image(image_path, width=args.x, height=args.y)
    options = DiskOptions(edges=EdgeOptions(blur_size=args.b, min_distance=args.l,
                                            closure_gap=args.c, low_threshold=args.s,
                                            high_threshold=args.S))
    found = detect_disks(image, spec, options=options)
    _write_edge_image(Path(args.e or f"{args.i}.edg"), image, options.edges)
    write_camcal_pt(points_path, found.ids, found.centres, num_points=num_points)
    _write_sidecar(points_path, inputs)
    print(f"{points_path}: {len(found.ids)} points detected")
    return read_camcal_pt(points_path)


# ------------------------------------------------------------------------ outputs --

def _write_edge_image(path: Path, image: np.ndarray, options) -> None:
    """CamCal's edge image (§4.2): raw 8-bit, the image's size, 255 on edge pixels."""
    from rigcal.targets import edges  # with the detector only: see _points_file
    grads = edges.gradients(edges.as_grey_float(image), sigma=options.sigma)
    atomic_write_bytes(path, np.asarray(edges.edge_map(grads, options), np.uint8).tobytes())

def camcal_tos_text(P: np.ndarray) -> str:
    """The .cam.tos text of a rigcal projection matrix P (3, 4) (pixels from metres, pixel
    origin at the top-left pixel's centre) in CamCal's conventions (see the module doc)."""
    to_corner = np.array([[1.0, 0.0, CAMCAL_MINUS_RIGCAL_PX], [0.0, 1.0, CAMCAL_MINUS_RIGCAL_PX],
                          [0.0, 0.0, 1.0]])
    from_mm = np.diag([1 / MM_PER_M] * 3 + [1.0])
    M = to_corner @ P @ from_mm
    M = M * np.sign(np.linalg.det(M[:, :3])) / np.linalg.norm(M[2, :3])
    rows = [" ".join(repr(float(v)) for v in row) for row in M]
    return ("# CamCal Toscani perspective matrix M (3x4), written by rigcal: (su, sv, s) = "
            "M (x, y, z, 1); origin at the corner of the top-left pixel; x, y, z in mm; |m3| = 1\n"
            + "\n".join(rows) + "\n")


def _summary(result: SingleCalibration, length_unit: str = "m") -> str:
    """The command's printed summary; length_unit: the target's ("m" or "square")."""
    inliers = int(np.isfinite(result.residuals_px[..., 0]).sum() - result.outliers.sum())
    lines = [f"model {result.model}: RMS {result.rms_px:.4f} px over {inliers} inliers"
             + (f", object-space RMS {1000 * result.rms_object_m:.4f} mm"
                if np.isfinite(result.rms_object_m) else "")]
    if result.weights is not None and np.ptp(result.weights[np.isfinite(result.weights)]) > 0:
        lines[0] += (f" (unweighted; weighted by the corners' levels, as mrcal: "
                     f"{result.weighted_rms_px:.4f} px)")
    if result.outlier_threshold is not None:
        lines.append(f"  outliers: {int(result.outliers.sum())} rejected, "
                     f"{result.outlier_threshold.describe()}")
    info = model_info(result.model)
    shown = 4 if info.configuration else info.num_params   # a splined model: its core
    for name, value, std in zip(info.param_names[:shown], result.params, result.params_std):
        lines.append(f"  {name:8s} {value: .6g}  +- {std:.3g}")
    if shown < info.num_params:
        knots = result.params[shown:]
        lines.append(f"  (core held from the stereographic fit) {info.num_params - shown} "
                     f"knot values, |max| {np.abs(knots).max():.3g}, RMS "
                     f"{np.sqrt(np.mean(knots**2)):.3g}: in the rig file")
    if result.target_warp is not None:
        lines.append("  target deflection: "
                     + target_warp_summary(result.target_warp, result.target_warp_std,
                                           length_unit))
    lines += [f"warning: {w}" for w in result.warnings]
    return "\n".join(lines)


# ------------------------------------------------------------------ rigcal camcal --

def _add_camcal_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-i", default="example", help="image file: raw 8-bit (-x by -y) or "
                        "PNG/JPEG/PGM/TIFF/BMP (default: example)")
    parser.add_argument("-x", type=int, default=640, help="raw image width (default 640)")
    parser.add_argument("-y", type=int, default=512, help="raw image height (default 512)")
    parser.add_argument("-e", default=None, help="edge image written when detecting: raw "
                        "8-bit, 255 = edge (default <image>.edg; never read: the detector "
                        "needs its own gradients)")
    parser.add_argument("-p", default=None, help="2-D points file (default <image>.pt)")
    parser.add_argument("-g", default="setup.ex", help="CamCal set-up file or rigcal target "
                        "spec (default setup.ex)")
    parser.add_argument("-r", default=None, help="camera file (default <image>.cam)")
    parser.add_argument("-m", type=int, default=DEFAULT_CAMCAL_MODE, choices=sorted(CAMCAL_MODES),
                        metavar="0..16", help="CamCal camera model id (default 7)")
    parser.add_argument("-b", type=float, default=3.0, help="edge blur size, px (default 3)")
    parser.add_argument("-l", type=float, default=7.0, help="shortest distance between two "
                        "ellipses' edges, px (default 7)")
    parser.add_argument("-c", type=float, default=4.0, help="largest gap of a closed chain, px "
                        "(default 4)")
    parser.add_argument("-s", type=float, default=20.0, help="hysteresis low threshold "
                        "(default 20)")
    parser.add_argument("-S", type=float, default=40.0, help="hysteresis high threshold "
                        "(default 40)")


def _check_camcal_outputs(args: argparse.Namespace) -> None:
    """The files `rigcal camcal` may write, checked before any work (rigcal.fileio): the
    camera file, its .tos and sidecar; the points file, its sidecar and the edge image
    unless the points file is the user's own (no sidecar: never rewritten)."""
    camera = str(args.r or f"{args.i}.cam")
    outputs = [("-r", camera), ("-r", camera + ".tos"), ("-r", camera + SIDECAR_SUFFIX)]
    points = str(args.p or f"{args.i}.pt")
    if not (Path(points).is_file() and not Path(points + SIDECAR_SUFFIX).is_file()):
        outputs += [("-p", points), ("-p", points + SIDECAR_SUFFIX),
                    ("-e", str(args.e or f"{args.i}.edg"))]
    for argument, path in outputs:
        check_output_file(path, argument=argument)


def _run_camcal(args: argparse.Namespace) -> int:
    _check_camcal_outputs(args)
    image_path = Path(args.i)
    camera_path = Path(args.r or f"{args.i}.cam")
    setup_sha = _sha256(Path(args.g)) if Path(args.g).is_file() else args.g
    points, circles, spec = _setup_target(args.g)
    pixels = _points_file(args, image_path, setup_sha, len(points), spec)
    if pixels.shape != points.shape[:1] + (2,):
        raise InputError(f"has {len(pixels)} points, the set-up {len(points)}",
                         source=str(args.p or f"{args.i}.pt"))
    points_path = Path(args.p or f"{args.i}.pt")
    inputs = {"points_sha256": _sha256(points_path), "setup_sha256": setup_sha, "m": args.m,
              "size": [args.x, args.y]}
    tos_path = Path(str(camera_path) + ".tos")
    if _sidecar_matches(camera_path, inputs) and tos_path.is_file():
        print(f"{camera_path}: up to date")
        return 0
    model, options = SingleOptions.from_camcal(args.m)
    if options.correspondence == "ellipse" and circles is None:
        print("warning: a type-0 (points) set-up has no circles: ellipse-to-point models "
              "use point-to-point correspondences")
        options = SingleOptions(error_space=options.error_space, fixed_centre=options.fixed_centre)
    size = _image_size(image_path, args)
    result = calibrate_single(points, pixels, model=model, image_size=size, circles=circles,
                              options=options)
    atomic_write_text(camera_path, camcal_cam_text(result.camera(view=0), model=model,
                                                   params=result.params))
    atomic_write_text(tos_path, camcal_tos_text(result.linear.P))
    _write_sidecar(camera_path, inputs)
    print(_summary(result))
    print(f"wrote {camera_path} and {tos_path}")
    return 0


def _image_size(image_path: Path, args) -> tuple[int, int]:
    if image_path.suffix.lower() in IMAGE_SUFFIXES and image_path.is_file():
        height, width = read_grey_image(image_path, width=args.x, height=args.y).shape
        return width, height
    return args.x, args.y


# --------------------------------------------------------------- rigcal calibrate --

#: `rigcal calibrate` skips a view with fewer points (a pose and the intrinsics it adds to
#: need far more than the 3 of PnP).
MIN_CALIBRATE_POINTS = 12


def _views_from_detections(folder: Path, target: str):
    """(points (P, 3), pixels (V, P, 2), image_size, names, circles or None, weights None)
    from rigcal detection files, each detected with `target` (calib.detection_views); names
    are the files' names."""
    spec = _one_board(resolve_spec(target), target)
    files, detections = zip(*read_detection_folder(folder))
    size = common_image_size(detections, source=str(folder))
    pixels = detection_pixels(detections, spec, sources=[str(f) for f in files],
                              given=f"--target {target!r}")
    return spec.points(), pixels, size, [f.name for f in files], spec.circles(), None


def _views_from_corners(args):
    """(points, pixels (V, P, 2), image_size, names, None, weights (V, P)) of corners.vnl's
    images matching --glob with a board (the others said on stdout, as mrcal leaves them
    out), named by image, weighted by their corners' levels as mrcal weights them
    (calib.corners); the --object-* and --imagersize options are checked before the file
    is read."""
    check_board(spacing=args.object_spacing, width_n=args.object_width_n,
                height_n=args.object_height_n)
    size = check_imager_size(args.imagersize)
    corners = read_mrcal_corners(args.corners, globs=[args.glob], width_n=args.object_width_n,
                                 height_n=args.object_height_n)
    for note in corners.notes(args.corners):
        print(note)
    points = board_points(spacing=args.object_spacing, width_n=args.object_width_n,
                          height_n=args.object_height_n)
    return (points, corners.pixels[0], size, list(corners.image_names[0]), None,
            corners.weights[0])


def _check_plausible(result: SingleCalibration, names, accept: bool) -> None:
    """ImplausibleCalibration (exit 2, nothing written) when no detector's noise explains
    the residuals (rig.plausibility.camera_implausibility); with `accept`, a warning."""
    problem = camera_implausibility(result.residuals_px, result.outliers, names)
    if problem is None:
        return
    if not accept:
        raise ImplausibleCalibration(problem + " (to keep the result anyway: "
                                     "--accept-implausible)", source="calibration")
    print(f"warning: {problem}")


def _write_mrcal_model(result: SingleCalibration, rig: CameraRig, points: np.ndarray,
                       pixels: np.ndarray, args, out: Path) -> Path:
    """<out>/<name>-0.cameramodel, carrying mrcal's optimization_inputs (the problem rigcal
    solved, stated on mrcal's board: calib.mrcal_model) when the target is a planar lattice
    and mrcal has the model, so that mrcal's uncertainty and residual tools accept it."""
    lattice = board_lattice(points)
    inputs = None if lattice is None else optimization_inputs(
        lattice=lattice, pixels=pixels[None], outliers=result.outliers[None],
        weights=None if result.weights is None else result.weights[None],
        models=[result.model], intrinsics=[result.params], image_sizes=[result.image_size],
        cam_from_rig=[poses.Pose(np.eye(3), np.zeros(3))],
        rig_from_target=poses.Pose(result.R_cam_from_target, result.t_cam_from_target),
        target_warp=result.target_warp,
        regularized=is_splined(result.model) or result.options.regularize,
        fixed_core=is_splined(result.model))   # calibrate_single's splined solve
    note = f"rigcal calibrate, RMS {result.rms_px:.4f} px per point"
    return write_mrcal(rig, out, prefix=f"{args.name}-", optimization_inputs=inputs,
                       note=note)[0].path


def _model_name(name: str) -> str:
    """--model's value: a model calib.model_info knows, or the splined family with its
    configuration in part (calibrate_single completes it)."""
    try:
        if is_splined(name):
            check_splined_name(name)
            return name
        return model_info(name).name
    except InputError as exc:
        raise argparse.ArgumentTypeError(exc.message) from None


def _model_names(value: str) -> tuple[str, ...]:
    """--model's value: one model (_model_name), or several, comma-separated and distinct,
    to compare (app.pipeline.model_comparison)."""
    names = tuple(_model_name(n.strip()) for n in value.split(","))
    if len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"a model is named twice in {value!r}")
    return names


def _add_calibrate_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("folder", nargs="?", help="folder of rigcal detection files (*.json) "
                        "of one camera")
    parser.add_argument("--target", help="target spec of the detections (file or built-in)")
    parser.add_argument("--corners", help="mrcal corners.vnl instead of detection files (its "
                        "level column weighs each corner as mrcal does: 1/2^level on the "
                        "residual)")
    parser.add_argument("--glob", default="*", help="images of corners.vnl to use (default *)")
    parser.add_argument("--object-spacing", type=float, help="board spacing, m (mrcal option)")
    parser.add_argument("--object-width-n", type=int, default=10, help="corners along the "
                        "board's width (mrcal option, default 10)")
    parser.add_argument("--object-height-n", type=int, default=None, help="corners along the "
                        "height (default: the width)")
    parser.add_argument("--imagersize", type=int, nargs=2, metavar=("W", "H"),
                        help="image size for corners.vnl")
    parser.add_argument("--model", default=("opencv5",), type=_model_names,
                        help="camera model (default opencv5; `rigcal models` lists them): a "
                        "registered name, or mrcal's splined model as "
                        "splined_stereographic_order=3_Nx=16_Ny=12_fov_x_deg=100 (or mrcal's "
                        "LENSMODEL_SPLINED_STEREOGRAPHIC_... name), keys left out taking "
                        "order=3 Nx=16 Ny=12 and a fov_x_deg that covers the imager; "
                        "several, comma-separated (e.g. mei,kannala_brandt,double_sphere): "
                        "each fitted and compared (RMS, held-out, odd/even, against the "
                        "richest that fits) in <out>/model-comparison.json, the recommended "
                        "one written")
    parser.add_argument("--error", choices=("pixel", "object"), default="pixel",
                        help="error space (default pixel)")
    parser.add_argument("--correspondence", choices=("point", "ellipse"), default="point",
                        help="ellipse: disk detections are ellipse centres; remove their "
                        "perspective/distortion bias (disk targets; default point)")
    parser.add_argument("--fixed-centre", action="store_true", help="hold cx, cy at the "
                        "image centre")
    add_robust_fit_arguments(parser, scope="", threshold_unit="px, or m for --error object",
                             automatic=", pixel error")
    add_accept_implausible_argument(parser)
    parser.add_argument("--out", default=".", help="output folder (default .)")
    parser.add_argument("--name", default="camera", help="camera name (default camera)")


def _check_calibrate_outputs(args: argparse.Namespace) -> None:
    """--name makes the output files' names: one file name, and both files writable in
    --out (rigcal.app.cli checks --out itself)."""
    check_file_name(args.name, argument="--name")
    for name in (f"{args.name}.json", f"{args.name}-0.cameramodel"):
        check_output_file(Path(args.out) / name, argument="--name")


def _run_calibrate(args: argparse.Namespace) -> int:
    _check_calibrate_outputs(args)
    if args.corners:
        missing = [o for o, v in (("--object-spacing", args.object_spacing),
                                  ("--imagersize", args.imagersize)) if v is None]
        if missing:
            raise InputError(f"corners.vnl needs {' and '.join(missing)}", source="--corners")
        if args.object_height_n is None:
            args.object_height_n = args.object_width_n
        points, pixels, size, names, circles, weights = _views_from_corners(args)
    else:
        if not args.folder or not args.target:
            raise InputError("give a folder of detection files and --target, or --corners",
                             source="arguments")
        points, pixels, size, names, circles, weights = _views_from_detections(
            Path(args.folder), args.target)
    if args.correspondence == "ellipse" and circles is None:
        raise InputError("ellipse correspondences need a disk target (its circles)",
                         source="--correspondence")
    seen = np.isfinite(pixels[..., 0]).sum(axis=1)
    usable = seen >= MIN_CALIBRATE_POINTS
    if not usable.any():
        raise InputError(f"none of its {len(names)} view(s) has {MIN_CALIBRATE_POINTS}+ "
                         "points of the target: nothing to calibrate from",
                         source=args.corners or args.folder)
    if not usable.all():
        print(f"{int((~usable).sum())} view(s) with fewer than {MIN_CALIBRATE_POINTS} points "
              "skipped: " + listed(n for n, u in zip(names, usable) if not u))
    shape = target_shape_choice(args)
    options = SingleOptions(error_space=args.error, correspondence=args.correspondence,
                            fixed_centre=args.fixed_centre,
                            outlier_threshold=args.outlier_threshold,
                            reject_outliers=not args.no_outlier_rejection and (
                                args.error == "pixel" or args.outlier_threshold is not None),
                            estimate_target_shape=shape,
                            regularize=not args.no_regularization and args.error == "pixel")
    source = args.corners or args.folder
    if len(args.model) > 1:
        result = compare_and_choose(points, pixels[usable], args.model, image_size=size,
                                    circles=circles, options=options, out=Path(args.out),
                                    source=source,
                                    weights=None if weights is None else weights[usable])
    else:
        try:
            result = calibrate_single(points, pixels[usable], model=args.model[0],
                                      image_size=size, circles=circles, options=options,
                                      weights=None if weights is None else weights[usable])
        except InputError as exc:   # about the views as a whole: name what they were read from
            raise InputError(f"the {int(usable.sum())} views of {source}: {exc}") from None
    _check_plausible(result, [n for n, u in zip(names, usable) if u], args.accept_implausible)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    provenance = default_provenance(options={
        "model": result.model, "error": args.error, "fixed_centre": args.fixed_centre,
        "correspondence": args.correspondence, "views": int(usable.sum()),
        "estimate_target_shape": shape})
    if result.target_warp is not None:
        provenance["target_warp"] = target_warp_document(result.target_warp,
                                                            result.target_warp_std)
    rig = CameraRig((result.camera(name=args.name),), provenance)
    write_rig(out / f"{args.name}.json", rig)
    mrcal_path = _write_mrcal_model(result, rig, points, pixels[usable], args, out)
    print(_summary(result, "m" if args.corners else resolve_spec(args.target).length_unit))
    print(f"wrote {out / (args.name + '.json')} and {mrcal_path}")
    return 0


COMMANDS = (
    Command("camcal", "CamCal-compatible calibration of one image of a 3-D disk target "
            "(-m 0..16), writing <image>.cam and <image>.cam.tos",
            "rigcal camcal -i example.png -g setup.ex -m 7", _add_camcal_arguments, _run_camcal),
    Command("calibrate", "calibrate one camera from a folder of views (rigcal detections or "
            "mrcal corners.vnl); writes the native file and a mrcal .cameramodel",
            "rigcal calibrate detections/cam0 --target chessboard_9x6 --model opencv5 --out out",
            _add_calibrate_arguments, _run_calibrate, outputs=(Output("out", "--out"),)),
)
