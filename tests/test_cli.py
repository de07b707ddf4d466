"""The `rigcal` command line: registration, help, version, exit codes."""
from __future__ import annotations

import importlib
import re
import subprocess
import sys
from pathlib import Path

import pytest

import rigcal
from rigcal.app import cli


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rigcal", *args], capture_output=True,
                          text=True, check=False)


def test_version_matches_package():
    result = run("--version")
    assert result.returncode == 0
    assert result.stdout.strip() == f"rigcal {rigcal.__version__}"


def test_help_lists_every_registered_subcommand_with_an_example():
    result = run("--help")
    assert result.returncode == 0
    commands = cli.registered_commands()
    assert commands, "no subcommand registered"
    for command in commands:
        assert command.name in result.stdout
        assert command.example.startswith("rigcal " + command.name)



@pytest.mark.parametrize("name", [entry.name for entry in cli.COMMAND_INDEX])
def test_every_subcommand_help_ends_with_its_example(name, capsys):
    # In-process: one subprocess per command would re-import numpy/cv2 each time.
    command = next(c for c in cli.registered_commands() if c.name == name)
    with pytest.raises(SystemExit) as exit_info:
        cli.main([name, "--help"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.rstrip().endswith(command.example)


def test_no_command_is_bad_input():
    result = run()
    assert result.returncode == cli.EXIT_BAD_INPUT


@pytest.mark.parametrize("args, names", [
    (("no-such-command",), "no-such-command"),
    (("models", "no-such-model"), "no-such-model"),
    (("models", "--bogus-flag"), "--bogus-flag"),
])
def test_bad_input_exits_2_without_traceback_naming_the_argument(args, names):
    result = run(*args)
    assert result.returncode == cli.EXIT_BAD_INPUT
    assert "Traceback" not in result.stderr
    assert names in result.stderr


def _explode(_args):
    raise RuntimeError("boom")


# A command module for the index tests below: this test module itself.
COMMANDS = (cli.Command("explode", "raises", "rigcal explode", lambda p: None, _explode),)


def test_internal_error_exits_1_with_traceback(monkeypatch, capsys):
    monkeypatch.setattr(cli, "COMMAND_INDEX", (cli.IndexEntry("explode", "raises", __name__),))
    assert cli.main(["explode"]) == cli.EXIT_INTERNAL
    err = capsys.readouterr().err
    assert "Traceback" in err and "internal error" in err


def test_index_matches_every_module_commands():
    """COMMAND_INDEX lists exactly the modules' commands, with the same summaries."""
    modules = dict.fromkeys(entry.module for entry in cli.COMMAND_INDEX)
    defined = [(c.name, c.summary, m) for m in modules
               for c in importlib.import_module(m).COMMANDS]
    assert sorted(defined) == sorted(tuple(entry) for entry in cli.COMMAND_INDEX)
    names = [entry.name for entry in cli.COMMAND_INDEX]
    assert len(names) == len(set(names)), "a command name is indexed twice"


def test_every_command_module_is_indexed():
    """A new command module (a module defining COMMANDS) cannot be forgotten in
    COMMAND_INDEX, and commands live in the app layer only."""
    root = Path(cli.__file__).resolve().parents[1]
    indexed = {entry.module for entry in cli.COMMAND_INDEX}
    for folder in ("targets", "calib", "rig", "recon", "app"):
        for path in sorted((root / folder).rglob("*.py")):
            if not re.search(r"^COMMANDS\b", path.read_text(), re.MULTILINE):
                continue
            module = ".".join(("rigcal",) + path.relative_to(root).with_suffix("").parts)
            assert module in indexed, f"{path} defines COMMANDS but is not in COMMAND_INDEX"
    assert all(module.startswith("rigcal.app.commands.") for module in indexed)


def test_help_imports_no_command_module():
    """`rigcal --help` and `rigcal models --help` import only what they need (no cv2:
    rigcal.calib loads its names on first use)."""
    probe = ("import sys, contextlib, io\n"
             "from rigcal.app import cli\n"
             "for argv in (['--help'], ['models', '--help']):\n"
             "    with contextlib.suppress(SystemExit), contextlib.redirect_stdout(io.StringIO()):\n"
             "        cli.main(argv)\n"
             "    print(sorted({e.module for e in cli.COMMAND_INDEX if e.module in sys.modules}),\n"
             "          'cv2' in sys.modules)\n")
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                            check=True)
    after_help, after_models = result.stdout.splitlines()
    assert after_help == "[] False"
    assert after_models == "['rigcal.app.commands.models'] False"


@pytest.mark.parametrize("argv, chosen", [
    ([], None), (["--help"], None), (["--version"], None), (["models"], "models"),
    (["-h", "rig", "--help"], "rig"), (["no-such-command"], None),
])
def test_chosen_command_is_the_first_word(argv, chosen):
    names = {entry.name for entry in cli.COMMAND_INDEX}
    assert cli._chosen_name(argv, names) == chosen


def test_top_level_help_example_is_the_commands_own(capsys):
    """The example under `rigcal --help` is made of the commands' own examples (which the
    per-command tests run), so it cannot drift from what the commands accept."""
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    lines = [line.strip() for line in capsys.readouterr().out.splitlines()]
    shown = [line for line in lines if line.startswith("rigcal ")]
    examples = {command.example for command in cli.registered_commands()}
    assert len(shown) >= 2 and set(shown) <= examples
