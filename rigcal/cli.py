"""The `rigcal` command: one program, one subcommand per job.

Subcommands are registered by the modules: each module listed in
COMMAND_MODULES has a `cli.py` defining `COMMANDS`, a sequence of `Command`.
Exit codes: 0 ok, 2 bad input (the message names the argument or file),
1 internal error (a bug: the traceback is printed for the report).
"""
from __future__ import annotations

import argparse
import dataclasses
import importlib
import sys
import traceback
from typing import Callable, Sequence

import rigcal
from rigcal.errors import InputError

# Lowest module first, so `rigcal --help` lists commands in data-flow order.
COMMAND_MODULES = ("rigcal.targets.cli", "rigcal.targets.detect_cli", "rigcal.calib.cli",
                   "rigcal.calib.camcal_cli", "rigcal.rig.cli", "rigcal.rig.calibrate_cli",
                   "rigcal.rig.export_cli", "rigcal.rig.evaluate_cli", "rigcal.rig.session_cli",
                   "rigcal.recon.cli", "rigcal.recon.weak.cli", "rigcal.recon.stratified.cli")

EXIT_OK, EXIT_INTERNAL, EXIT_BAD_INPUT = 0, 1, 2


@dataclasses.dataclass(frozen=True)
class Command:
    """One subcommand.

    name          e.g. "models"
    summary       one line for `rigcal --help`
    example       a real command line, shown in `rigcal NAME --help`
    add_arguments fills the subcommand's argparse parser
    run           does the job from the parsed arguments; returns an exit code
    """

    name: str
    summary: str
    example: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


class _Parser(argparse.ArgumentParser):
    """argparse with rigcal's exit code for bad arguments (2, as argparse's own)."""

    def error(self, message: str):  # noqa: D401 - argparse API
        self.print_usage(sys.stderr)
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


def registered_commands() -> list[Command]:
    """Every module's commands, in COMMAND_MODULES order."""
    commands: list[Command] = []
    for module_name in COMMAND_MODULES:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name != module_name:
                raise
            continue  # a module with no commands yet
        commands.extend(module.COMMANDS)
    return commands


def build_parser(commands: Sequence[Command]) -> argparse.ArgumentParser:
    lines = "\n".join(f"  {c.example}" for c in commands)
    parser = _Parser(
        prog="rigcal",
        description="Calibrate camera rigs from images of a target; reconstruct with them.",
        epilog=f"examples:\n{lines}\n\nrun 'rigcal COMMAND --help' for a command's options.",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"rigcal {rigcal.__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for command in commands:
        child = sub.add_parser(command.name, help=command.summary, description=command.summary,
                               epilog=f"example:\n  {command.example}",
                               formatter_class=argparse.RawDescriptionHelpFormatter)
        command.add_arguments(child)
        child.set_defaults(_run=command.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the command line; returns the exit code (never raises for user errors)."""
    parser = build_parser(registered_commands())
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help(sys.stderr)
        return EXIT_BAD_INPUT
    try:
        return int(args._run(args) or EXIT_OK)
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
