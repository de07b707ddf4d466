"""The `rigcal` command line: registration, help, version, exit codes."""
from __future__ import annotations

import subprocess
import sys

import pytest

import rigcal
from rigcal import cli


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
        sub = run(command.name, "--help")
        assert sub.returncode == 0, sub.stderr
        assert command.example in sub.stdout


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


def test_internal_error_exits_1_with_traceback(monkeypatch, capsys):
    def explode(_args):
        raise RuntimeError("boom")

    commands = [cli.Command("explode", "raises", "rigcal explode", lambda p: None, explode)]
    monkeypatch.setattr(cli, "registered_commands", lambda: commands)
    assert cli.main(["explode"]) == cli.EXIT_INTERNAL
    err = capsys.readouterr().err
    assert "Traceback" in err and "internal error" in err
