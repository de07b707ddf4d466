"""The observation inputs shared by `rigcal rig`, `rigcal evaluate` and `rigcal report`: a
session folder, one detections folder per camera (+ --target), or mrcal's corners.vnl
(`rigcal rig` only); their options, and the RigObservations they give."""
from __future__ import annotations

import argparse
import sys

from rigcal.app.session.config import from_session, read_session
from rigcal.calib.models import model_info
from rigcal.errors import InputError
from rigcal.rig import sources
from rigcal.rig.observations import RigObservations
from rigcal.targets.specs.loader import load_spec, resolve_spec


def parse_models(text: str | None) -> list[str] | None:
    """--models "m" or "m0,m1,...": registered model names (InputError naming --models
    otherwise), None when the option is not given."""
    if text is None:
        return None
    names = [name.strip() for name in text.split(",")]
    if not all(names):
        raise InputError(f"must be model names separated by commas, got {text!r}",
                         source="--models")
    for name in names:
        try:
            model_info(name)
        except InputError as exc:
            raise InputError(exc.message, source="--models") from None
    return names


def add_position_key_argument(parser: argparse.ArgumentParser) -> None:
    """Adds --position-key REGEX (for from_detections' position_key) to a command's parser."""
    parser.add_argument(
        "--position-key", metavar="REGEX", default=None,
        help="(--detections) pair the cameras' images by the first group of REGEX searched "
             "in each image's file name, e.g. '(\\d+)\\.png$' pairs left01.png with "
             "right01.png (default: the file name's stem; when the cameras share no stem, "
             "the frame number, as mrcal pairs images)")


def _from_corners(args: argparse.Namespace, models: list[str] | None) -> RigObservations:
    needed = {"--glob": args.glob, "--object-spacing": args.object_spacing,
              "--object-width-n": args.object_width_n,
              "--object-height-n": args.object_height_n, "--imagersize": args.imagersize}
    missing = [k for k, v in needed.items() if v is None]
    if missing:
        raise InputError(f"--corners needs {', '.join(missing)}", source=missing[0])
    return sources.from_mrcal_corners(args.corners, globs=args.glob,
                                      spacing=args.object_spacing, width_n=args.object_width_n,
                                      height_n=args.object_height_n,
                                      image_size=tuple(args.imagersize), models=models or ())


def load_observations(args: argparse.Namespace, *, several_boards: bool = False
                      ) -> RigObservations:
    """The observations the arguments name: args.session, else args.detections (which
    needs args.target), else args.corners where the command has it; InputError naming
    what to give when none is.  What the reader left out is said on stderr.
    several_boards: a --target of kind multi is accepted (`rigcal rig` only)."""
    data = _observations(args, several_boards)
    for note in data.notes:
        print(f"rigcal {getattr(args, 'command', '')}: {note}", file=sys.stderr)
    return data


def _observations(args: argparse.Namespace, several_boards: bool = False) -> RigObservations:
    models = parse_models(args.models)
    if args.session:
        return from_session(args.session, models=models)
    if args.detections:
        if not args.target:
            raise InputError("--detections needs --target SPEC", source="--target")
        return sources.from_detections(args.detections, target=args.target,
                                       models=models or (), position_key=args.position_key,
                                       several_boards=several_boards)
    has_corners = hasattr(args, "corners")
    if has_corners and args.corners:
        return _from_corners(args, models)
    inputs = "a SESSION folder, --detections DIR... or --corners FILE" if has_corners else \
        "a SESSION folder or --detections DIR..."
    raise InputError(f"give {inputs}", source="input")


def target_length_unit(args: argparse.Namespace) -> str:
    """The target's length unit ("m", or "square" for a spec with `units: square`) of the
    observations the arguments name; "m" for corners.vnl (mrcal's --object-spacing)."""
    if getattr(args, "session", None):
        return load_spec(read_session(args.session).target_file).length_unit
    if getattr(args, "target", None):
        return resolve_spec(args.target).length_unit
    return "m"


def target_spec(args: argparse.Namespace):
    """The TargetSpec of the observations the arguments name (a session's or --target's),
    None for corners.vnl (no spec)."""
    if getattr(args, "session", None):
        return load_spec(read_session(args.session).target_file)
    if getattr(args, "target", None):
        return resolve_spec(args.target)
    return None


def add_robust_fit_arguments(parser: argparse.ArgumentParser, *, scope: str,
                             threshold_unit: str, automatic: str) -> None:
    """--outlier-threshold, --no-outlier-rejection and the target's shape
    (--estimate-target-shape | --flat-target) of a calibration command; `scope` says which
    solves they act on (e.g. "LM/SLM: "), `automatic` when the threshold is automatic."""
    parser.add_argument("--outlier-threshold", type=float, default=None,
                        help=f"{scope}reject observations whose error exceeds this "
                        f"({threshold_unit}) and re-solve (default{automatic}: 5 "
                        "sigmas of the residuals, at least 0.1 px)")
    parser.add_argument("--no-outlier-rejection", action="store_true",
                        help=f"{scope}keep every observation")
    parser.add_argument("--no-regularization", action="store_true",
                        help=f"{scope}no priors on the intrinsics (default: mrcal's light "
                        "priors pull distortion towards 0 and the principal point towards "
                        "the imager's centre; calib.regularization)")
    shape = parser.add_mutually_exclusive_group()
    shape.add_argument("--estimate-target-shape", action="store_true",
                       help=f"{scope}always estimate the planar target's deflection (kx, ky "
                       "at its centre; mrcal's calobject_warp), reported with its std "
                       "(default: estimated when the views determine it)")
    shape.add_argument("--flat-target", action="store_true", help=f"{scope}hold the target flat")


def add_accept_implausible_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--accept-implausible", action="store_true",
                        help="write the calibration even when it is implausible (the solver "
                        "did not converge, or residuals beyond any detector's noise: "
                        "rig.plausibility), its reasons printed as warnings")


def robust_fit_options(args: argparse.Namespace) -> dict:
    """RigOptions fields of add_robust_fit_arguments' and add_accept_implausible_argument's
    options."""
    return dict(reject_outliers=not args.no_outlier_rejection,
                outlier_threshold_px=args.outlier_threshold,
                regularize=not args.no_regularization,
                estimate_target_shape=target_shape_choice(args),
                accept_implausible=args.accept_implausible)


def target_shape_choice(args: argparse.Namespace) -> bool | None:
    """estimate_target_shape of add_robust_fit_arguments' options: True, False or None
    (automatic)."""
    return True if args.estimate_target_shape else False if args.flat_target else None
