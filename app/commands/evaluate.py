"""`rigcal evaluate` (Personnaz & Sturm §4.2 tables) and `rigcal report` (HTML report)."""
from __future__ import annotations

import argparse
import sys

from rigcal.app.cli import Command, Output, path_argument
from rigcal.app.commands.inputs import (add_position_key_argument, load_observations,
                                        target_length_unit, target_spec)
from rigcal.app.pipeline.evaluation import EvaluationRequest, evaluate, write_evaluation
from rigcal.app.pipeline.report import report
from rigcal.errors import InputError
from rigcal.fileio import check_output_file
from rigcal.rig.calibrate import METHODS
from rigcal.rig.evaluate import DEFAULT_HELD_OUT_FRACTION
from rigcal.rig.evaluation_counts import DEFAULT_NUM_COUNTS
from rigcal.rig.evaluation_output import markdown_tables


def _index_list(text: str, argument: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise InputError(f"must be comma-separated position indices, got {text!r}",
                         source=argument) from None


def _method_list(text: str) -> tuple[str, ...]:
    methods = tuple(m.strip().upper() for m in text.split(",") if m.strip())
    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        raise InputError(f"must be a comma-separated subset of {','.join(METHODS)}, got "
                         f"{text!r}", source="--methods")
    return methods


def add_input_arguments(parser: argparse.ArgumentParser) -> None:
    """What to evaluate and how to split it (shared by evaluate and report)."""
    parser.add_argument("session", nargs="?", help="a session folder (rigcal render)")
    parser.add_argument("--detections", nargs="+", metavar="DIR",
                        help="one folder of rigcal-detections files per camera; positions "
                        "are matched by image stem (or --position-key)")
    parser.add_argument("--target", help="target spec (name or YAML) for --detections")
    add_position_key_argument(parser)
    parser.add_argument("--models", help="camera model for all cameras or one per camera, "
                        "comma-separated (default: the session's, else opencv5)")
    held = parser.add_mutually_exclusive_group()
    held.add_argument("--held-out", help="held-out position indices, e.g. 3,4,5")
    held.add_argument("--held-out-fraction", type=float, default=DEFAULT_HELD_OUT_FRACTION,
                      help=f"share of positions held out (default {DEFAULT_HELD_OUT_FRACTION})")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the split and of the order positions are added in")
    parser.add_argument("--max-positions", type=int, default=None,
                        help=f"K: calibrate from k = ..K positions (default: "
                        f"{DEFAULT_NUM_COUNTS} counts from the first k at which every "
                        f"camera can be calibrated; smaller k are not run, and said why)")
    parser.add_argument("--methods", default=",".join(METHODS),
                        help="comma-separated methods (default all four)")


def _check_split_options(args: argparse.Namespace) -> None:
    """One input, and the split's options that need no observations, named as on the
    command line (the held-out indices are checked against the positions by
    split_positions)."""
    if args.session and args.detections:
        raise InputError("give a SESSION folder or --detections, not both", source="input")
    if args.seed < 0:
        raise InputError(f"must be >= 0, got {args.seed}", source="--seed")
    if args.held_out is None and not 0 < args.held_out_fraction < 1:
        raise InputError(f"must be in (0, 1), got {args.held_out_fraction}",
                         source="--held-out-fraction")
    if args.max_positions is not None and args.max_positions < 1:
        raise InputError(f"must be >= 1, got {args.max_positions}", source="--max-positions")



def run_evaluation(args: argparse.Namespace):
    """(observations, evaluation) as the arguments say; progress on stderr.  The options
    are checked before the observations are read."""
    _check_split_options(args)
    held_out = _index_list(args.held_out, "--held-out") if args.held_out else None
    methods = _method_list(args.methods)
    data = load_observations(args)
    request = EvaluationRequest(held_out=held_out, held_out_fraction=args.held_out_fraction,
                                seed=args.seed, max_positions=args.max_positions,
                                methods=methods, length_unit=target_length_unit(args))
    split = request.split(data)
    unused = data.num_positions - len(split.calibration) - len(split.held_out)
    print(f"rigcal {args.command}: {data.num_cameras} cameras, {data.num_positions} positions "
          f"({len(split.calibration)} calibration, {len(split.held_out)} held out"
          + (f", {unused} seen by no camera" if unused else "") + ")", file=sys.stderr)
    evaluation = evaluate(data, split, request,
                          progress=lambda m: print(f"  calibrating, {m}", file=sys.stderr))
    if evaluation.counts:
        print(f"rigcal {args.command}: {evaluation.counts}", file=sys.stderr)
    return data, evaluation


def _source(args: argparse.Namespace) -> str:
    return str(args.session) if args.session else " ".join(map(str, args.detections))


def _evaluate_arguments(parser: argparse.ArgumentParser) -> None:
    add_input_arguments(parser)
    parser.add_argument("-o", "--output", type=path_argument,
                        help="evaluation JSON (rigcal-evaluation v1); the markdown tables go "
                        "next to it as .md (default: print the tables only)")


def _run_evaluate(args: argparse.Namespace) -> int:
    if args.output:  # its .md twin is an output too (rigcal.app.cli checks --output itself)
        if args.output.suffix == ".md":
            raise InputError("must not end in .md: the markdown tables go to OUTPUT.md",
                             source=f"-o/--output {args.output}")
        check_output_file(args.output.with_suffix(".md"), argument="-o/--output (.md)")
    _, evaluation = run_evaluation(args)
    if args.output:
        files = write_evaluation(evaluation, args.output, source=_source(args))
        print(f"wrote {files.evaluation} and {files.tables}", file=sys.stderr)
    print(markdown_tables(evaluation))
    return 0


def _report_arguments(parser: argparse.ArgumentParser) -> None:
    add_input_arguments(parser)
    parser.add_argument("-o", "--output", type=path_argument, required=True,
                        help="report folder (index.html, figures, evaluation.json); "
                        "replaced atomically")


def _run_report(args: argparse.Namespace) -> int:
    data, evaluation = run_evaluation(args)
    built = report(data, evaluation, args.output, source=_source(args),
                   spec=target_spec(args))
    print(f"wrote {args.output / 'index.html'}")
    for line in built.verdict:
        print(f"  - {line}")
    return 0


COMMANDS = (
    Command("evaluate", "held-out reconstruction accuracy of ONE / INITIAL / LM / SLM "
            "(Personnaz & Sturm §4.2)",
            "rigcal evaluate /tmp/session --held-out-fraction 0.5 -o /tmp/session/evaluation.json",
            _evaluate_arguments, _run_evaluate,
            outputs=(Output("output", "-o/--output", "file"),)),
    Command("report", "static HTML report of a rig calibration and its evaluation",
            "rigcal report /tmp/session -o /tmp/session/report", _report_arguments, _run_report,
            outputs=(Output("output", "-o/--output"),)),
)
