"""The `rigcal` command: one program, one subcommand per job.

Subcommands are registered by the command modules (rigcal.app.commands): each module
named in COMMAND_INDEX defines `COMMANDS`, a sequence of `Command`, and runs the
pipeline's stages (rigcal.app.pipeline).  COMMAND_INDEX repeats each command's name
and summary so that `rigcal --help` imports no command module and `rigcal NAME ...`
imports only NAME's module (the modules pull in numpy, cv2, scipy: seconds of
start-up); tests/test_cli.py checks the index against every module's COMMANDS, so the
two cannot drift.
Exit codes: 0 ok, 2 bad input (the message names the argument or file),
1 internal error (a bug: the traceback is printed for the report).
A command's output paths (Command.outputs) are checked before it runs, and an output
folder it was given is created for it and removed again if it fails (any exit code
but 0): a failed command leaves no partial output.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib
import sys
import traceback
from pathlib import Path
from typing import Callable, Iterator, NamedTuple, Sequence

import rigcal
from rigcal import fileio
from rigcal.errors import InputError

EXIT_OK, EXIT_INTERNAL, EXIT_BAD_INPUT = 0, 1, 2


@dataclasses.dataclass(frozen=True)
class Output:
    """An output path argument of a command, checked before the command runs.

    dest      the attribute of the parsed arguments (None, an option not given: skipped)
    argument  how messages name it, e.g. "-o/--output"
    kind      "file": created or replaced (atomically) by the command;
              "folder": written into; created before the command runs if absent, and
              then removed again if the command fails
    actions   for a command with actions (`target print`, `session init`): the actions
              that write it (None: every action)
    """

    dest: str
    argument: str
    kind: str = "folder"
    actions: tuple[str, ...] | None = None

    def __post_init__(self):
        if self.kind not in ("file", "folder"):
            raise ValueError(f"Output.kind must be 'file' or 'folder', got {self.kind!r}")


@dataclasses.dataclass(frozen=True)
class Command:
    """One subcommand.

    name          e.g. "models"
    summary       one line for `rigcal --help`
    example       a real command line, shown in `rigcal NAME --help`
    add_arguments fills the subcommand's argparse parser
    run           does the job from the parsed arguments; returns an exit code
    outputs       the output path arguments (rigcal.fileio checks them before `run`)
    """

    name: str
    summary: str
    example: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]
    outputs: tuple[Output, ...] = ()


def path_argument(text: str) -> Path:
    """argparse `type` of a path argument: Path(text), refusing "" (Path("") would
    silently be the current folder)."""
    if not text:
        raise argparse.ArgumentTypeError("empty path")
    return Path(text)


class IndexEntry(NamedTuple):
    """Where a subcommand lives: its name and summary (for `rigcal --help`) and the module
    whose COMMANDS defines it (imported only when the subcommand is used)."""

    name: str
    summary: str
    module: str

    def load(self) -> Command:
        """The Command itself, from its module's COMMANDS."""
        commands = importlib.import_module(self.module).COMMANDS
        return next(c for c in commands if c.name == self.name)


# In data-flow order (targets, calib, rig, recon), as `rigcal --help` lists them.
COMMAND_INDEX: tuple[IndexEntry, ...] = tuple(IndexEntry(*row) for row in (
    ("target", "print a target 1:1 (SVG/PDF) or show a target spec", "rigcal.app.commands.target"),
    ("detect", "detect target points in images; one detection file per image (cached)",
     "rigcal.app.commands.detect"),
    ("models", "list the registered camera models, their parameters and formulas",
     "rigcal.app.commands.models"),
    ("inspect", "check a rig file and print its cameras", "rigcal.app.commands.models"),
    ("camcal", "CamCal-compatible calibration of one image of a 3-D disk target (-m 0..16), "
     "writing <image>.cam and <image>.cam.tos", "rigcal.app.commands.camcal"),
    ("calibrate", "calibrate one camera from a folder of views (rigcal detections or mrcal "
     "corners.vnl); writes the native file and a mrcal .cameramodel", "rigcal.app.commands.camcal"),
    ("render", "write a synthetic session: rendered images + exact ground truth",
     "rigcal.app.commands.render"),
    ("rig", "calibrate a rig (ONE / INITIAL / LM / SLM of Personnaz & Sturm)",
     "rigcal.app.commands.rig"),
    ("crossval", "odd/even cross-validation: calibrate two halves of the positions apart and "
     "compare the rigs over the imager", "rigcal.app.commands.crossval"),
    ("uncertainty", "projection uncertainty of a calibration over each imager at chosen "
     "ranges (mrcal's definition)", "rigcal.app.commands.uncertainty"),
    ("diff", "projection difference of two calibrations over each imager, the implied "
     "rotation fitted (as mrcal-show-projection-diff)", "rigcal.app.commands.diff"),
    ("export", "write a rig as mrcal .cameramodel, OpenCV YAML, CamCal .cam, Kalibr camchain",
     "rigcal.app.commands.export"),
    ("evaluate", "held-out reconstruction accuracy of ONE / INITIAL / LM / SLM "
     "(Personnaz & Sturm §4.2)", "rigcal.app.commands.evaluate"),
    ("report", "static HTML report of a rig calibration and its evaluation",
     "rigcal.app.commands.evaluate"),
    ("session", "a resumable lab session: init | status | run | capture",
     "rigcal.app.commands.session"),
    ("reconstruct", "triangulate matched points or compute dense clouds with a calibrated rig",
     "rigcal.app.commands.reconstruct"),
    ("weak-calibrate", "weak calibration of a stereo rig: robust F and the projective camera "
     "pair", "rigcal.app.commands.weak"),
    ("upgrade", "Euclidean reconstruction from a weakly calibrated rig moved rigidly "
     "(Devernay & Faugeras)", "rigcal.app.commands.weak"),
    ("stratify", "projective -> affine -> Euclidean reconstruction from tracks and "
     "parallel/orthogonal lines (Faugeras 1995)", "rigcal.app.commands.stratify"),
))

class _Parser(argparse.ArgumentParser):
    """argparse with rigcal's exit code for bad arguments (2, as argparse's own)."""

    def error(self, message: str):  # noqa: D401 - argparse API
        self.print_usage(sys.stderr)
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


def registered_commands() -> list[Command]:
    """Every indexed command, loaded (imports every command module: slow; for tests)."""
    return [entry.load() for entry in COMMAND_INDEX]


def _chosen_name(argv: Sequence[str], names: set[str]) -> str | None:
    """The subcommand named in argv: its first non-option word, if it is a known name."""
    first = next((a for a in argv if not a.startswith("-")), None)
    return first if first in names else None


def build_parser(index: Sequence[IndexEntry],
                 loaded: dict[str, Command]) -> argparse.ArgumentParser:
    """The parser of every indexed command; only the commands in `loaded` (name -> Command)
    get their arguments, the others are listed with their summary."""
    parser = _Parser(
        prog="rigcal",
        description="Calibrate camera rigs from images of a target; reconstruct with them.",
        epilog="example (a synthetic session, then its rig calibration):\n"
               "  rigcal render --preset personnaz -o /tmp/session\n"
               "  rigcal rig /tmp/session --method SLM -o /tmp/session/results\n"
               "run 'rigcal COMMAND --help' for a command's options and its example",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"rigcal {rigcal.__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for entry in index:
        command = loaded.get(entry.name)
        epilog = f"example:\n  {command.example}" if command else None
        child = sub.add_parser(entry.name, help=entry.summary, description=entry.summary,
                               epilog=epilog,
                               formatter_class=argparse.RawDescriptionHelpFormatter)
        if command:
            command.add_arguments(child)
            child.set_defaults(_run=command.run, _outputs=command.outputs)
    return parser


class _Failed(Exception):
    """A command returned a non-zero exit code: raised through output_folder so that it
    removes the folders it created."""

    def __init__(self, code: int):
        super().__init__(code)
        self.code = code


def _given_outputs(outputs: Sequence[Output], args: argparse.Namespace) -> list[tuple[Output, str]]:
    """(output, path) of each of `outputs` that this invocation writes."""
    action = getattr(args, "action", None)
    chosen = [(o, getattr(args, o.dest)) for o in outputs
              if o.actions is None or action in o.actions]
    return [(o, value) for o, value in chosen if value is not None]


def _path_values(args: argparse.Namespace, skip: set[str]) -> list:
    """Every str or Path value of the parsed arguments except `skip`'s: the candidate
    input files (check_not_an_input ignores values that name no file)."""
    values = []
    for name, value in vars(args).items():
        if name.startswith("_") or name in skip:
            continue
        for item in value if isinstance(value, (list, tuple)) else [value]:
            if isinstance(item, (str, Path)) and item:
                values.append(item)
    return values


@contextlib.contextmanager
def _prepared_outputs(args: argparse.Namespace) -> Iterator[None]:
    """Checks every output path of the command before it runs (InputError naming the
    argument; an output file must not be one of its input files), then holds its output
    folders (rigcal.fileio.output_folder) while it runs."""
    outputs = getattr(args, "_outputs", ())
    given = _given_outputs(outputs, args)
    inputs = _path_values(args, {o.dest for o in outputs})
    for output, path in given:  # all checked before any folder is created
        if output.kind == "file":
            fileio.check_output_file(path, argument=output.argument)
            fileio.check_not_an_input(path, inputs, argument=output.argument)
        else:
            fileio.check_output_folder(path, argument=output.argument)
    with contextlib.ExitStack() as stack:
        for output, path in given:
            if output.kind == "folder":
                stack.enter_context(fileio.output_folder(path, argument=output.argument))
        yield


def _run_command(args: argparse.Namespace) -> int:
    """The command's exit code; its output folders are removed if it is not 0."""
    try:
        with _prepared_outputs(args):
            try:
                code = int(args._run(args) or EXIT_OK)
            except BrokenPipeError:  # stdout's reader left (`| head`): not a failure
                code = EXIT_OK
            if code != EXIT_OK:
                raise _Failed(code)
    except _Failed as failed:
        return failed.code
    return code


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the command line; returns the exit code (never raises for user errors)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    by_name = {entry.name: entry for entry in COMMAND_INDEX}
    chosen = _chosen_name(argv, set(by_name))
    loaded = {chosen: by_name[chosen].load()} if chosen else {}
    parser = build_parser(COMMAND_INDEX, loaded)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help(sys.stderr)
        return EXIT_BAD_INPUT
    try:
        return _run_command(args)
    except InputError as exc:
        print(f"rigcal {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"rigcal {args.command}: interrupted; finished outputs are intact",
              file=sys.stderr)
        return 130
    except BrokenPipeError:
        return EXIT_OK
    except Exception:  # noqa: BLE001 - the one place that turns bugs into exit code 1
        traceback.print_exc()
        print(f"rigcal {args.command}: internal error (a bug in rigcal; please report the "
              "traceback above)", file=sys.stderr)
        return EXIT_INTERNAL
