"""The README stays true to the code: every registered model and subcommand is documented."""
from __future__ import annotations

import re
from pathlib import Path

from rigcal import calib
from rigcal.app import cli

REPO_README = Path(__file__).resolve().parents[1] / "README.md"


def model_table_rows() -> dict[str, str]:
    rows = {}
    for line in REPO_README.read_text().splitlines():
        match = re.match(r"\| `([a-z0-9_]+)` \| (.*)", line)
        if match:
            rows[match.group(1)] = match.group(2)
    return rows


def test_every_model_has_a_row_with_its_parameters():
    rows = model_table_rows()
    for info in calib.models():
        assert info.name in rows, f"README model table lacks {info.name}"
        for name in info.param_names[4:]:
            assert name in rows[info.name], f"README row of {info.name} lacks {name}"


def test_every_subcommand_is_in_the_readme():
    text = REPO_README.read_text()
    for command in cli.registered_commands():
        assert f"  {command.name} " in text or f"rigcal {command.name}" in text, command.name
