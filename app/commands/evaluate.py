"""`rigcal evaluate` (Personnaz & Sturm §4.2 tables) and `rigcal report` (HTML report)."""
from __future__ import annotations

import argparse
import sys

from rigcal.app.cli import Command, Output, path_argument
from rigcal.errors import InputError
from rigcal.fileio import atomic_write_json, atomic_write_text
from rigcal.app import session
from rigcal.rig import sources
from rigcal.rig.calibrate import METHODS, RigOptions
from rigcal.rig.evaluate import (DEFAULT_HELD_OUT_FRACTION, DEFAULT_MAX_POSITIONS,
                                 EvaluationOptions, evaluate, evaluation_document,
                                 markdown_tables, split_positions)
from rigcal.rig.observations import RigObservations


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


def load_observations(args: argparse.Namespace) -> RigObservations:
    """A session folder, or one detections folder per camera (+ --target)."""
    models = sources.parse_models(args.models)
    if args.session and args.detections:
        raise InputError("give a SESSION folder or --detections, not both", source="input")
    if args.session:
        return session.from_session(args.session, models=models)
    if args.detections:
        if not args.target:
            raise InputError("--detections needs --target SPEC", source="--target")
        return sources.from_detections(args.detections, target=args.target,
                                       models=models or (), position_key=args.position_key)
    raise InputError("give a SESSION folder or --detections DIR...", source="input")


def add_input_arguments(parser: argparse.ArgumentParser) -> None:
    """What to evaluate and how to split it (shared by evaluate and report)."""
    parser.add_argument("session", nargs="?", help="a session folder (rigcal render)")
    parser.add_argument("--detections", nargs="+", metavar="DIR",
                        help="one folder of rigcal-detections files per camera; positions "
                        "are matched by image stem (or --position-key)")
    parser.add_argument("--target", help="target spec (name or YAML) for --detections")
    sources.add_position_key_argument(parser)
    parser.add_argument("--models", help="camera model for all cameras or one per camera, "
                        "comma-separated (default: the session's, else opencv5)")
    held = parser.add_mutually_exclusive_group()
    held.add_argument("--held-out", help="held-out position indices, e.g. 3,4,5")
    held.add_argument("--held-out-fraction", type=float, default=DEFAULT_HELD_OUT_FRACTION,
                      help=f"share of positions held out (default {DEFAULT_HELD_OUT_FRACTION})")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the split and of the order positions are added in")
    parser.add_argument("--max-positions", type=int, default=DEFAULT_MAX_POSITIONS,
                        help=f"K: calibrate from k = 1..K positions (default "
                        f"{DEFAULT_MAX_POSITIONS})")
    parser.add_argument("--methods", default=",".join(METHODS),
                        help="comma-separated methods (default all four)")


def _check_split_options(args: argparse.Namespace) -> None:
    """The split's options that need no observations, named as on the command line (the
    held-out indices are checked against the positions by split_positions)."""
    if args.seed < 0:
        raise InputError(f"must be >= 0, got {args.seed}", source="--seed")
    if args.held_out is None and not 0 < args.held_out_fraction < 1:
        raise InputError(f"must be in (0, 1), got {args.held_out_fraction}",
                         source="--held-out-fraction")
    if args.max_positions < 1:
        raise InputError(f"must be >= 1, got {args.max_positions}", source="--max-positions")


def run_evaluation(args: argparse.Namespace):
    """(observations, evaluation) as the arguments say; progress on stderr.  The options
    are checked before the observations are read."""
    _check_split_options(args)
    held_out = _index_list(args.held_out, "--held-out") if args.held_out else None
    methods = _method_list(args.methods)
    data = load_observations(args)
    split = split_positions(data.num_positions, held_out=held_out,
                            held_out_fraction=args.held_out_fraction, seed=args.seed)
    options = EvaluationOptions(max_positions=args.max_positions, methods=methods,
                                rig_options=RigOptions(compute_covariance=False))
    print(f"rigcal {args.command}: {data.num_cameras} cameras, {data.num_positions} positions "
          f"({len(split.calibration)} calibration, {len(split.held_out)} held out)",
          file=sys.stderr)
    evaluation = evaluate(data, split, options,
                          progress=lambda m: print(f"  calibrating, {m}", file=sys.stderr))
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
        from rigcal.fileio import check_output_file
        if args.output.suffix == ".md":
            raise InputError("must not end in .md: the markdown tables go to OUTPUT.md",
                             source=f"-o/--output {args.output}")
        check_output_file(args.output.with_suffix(".md"), argument="-o/--output (.md)")
    _, evaluation = run_evaluation(args)
    tables = markdown_tables(evaluation)
    if args.output:
        atomic_write_json(args.output, evaluation_document(evaluation, source=_source(args)))
        atomic_write_text(args.output.with_suffix(".md"), tables)
        print(f"wrote {args.output} and {args.output.with_suffix('.md')}", file=sys.stderr)
    print(tables)
    return 0


def _report_arguments(parser: argparse.ArgumentParser) -> None:
    add_input_arguments(parser)
    parser.add_argument("-o", "--output", type=path_argument, required=True,
                        help="report folder (index.html, figures, evaluation.json); "
                        "replaced atomically")


def _run_report(args: argparse.Namespace) -> int:
    from rigcal.app.report import build_report, write_report  # matplotlib only when needed
    data, evaluation = run_evaluation(args)
    report = build_report(data, evaluation, source=_source(args))
    write_report(report, args.output)
    print(f"wrote {args.output / 'index.html'}")
    for line in report.verdict:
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
