"""Shared checks of the bad-input tables (tests/test_bad_inputs_*.py)."""
from __future__ import annotations

from rigcal.app.cli import EXIT_BAD_INPUT, main


def run(capsys, *argv) -> str:
    """Runs rigcal in-process; asserts exit 2 without a traceback; returns stderr."""
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert code == EXIT_BAD_INPUT, err
    return err


def assert_names(message: str, *fragments: str) -> None:
    for fragment in fragments:
        assert fragment in message, f"{fragment!r} not in {message!r}"
