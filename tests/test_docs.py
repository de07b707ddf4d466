"""The docs stay true to the code.

Every command line in a fenced ```sh block of README.md and docs/*.md is checked:
a `rigcal ...` line names a real subcommand, only options that subcommand has (spelled
out in full: argparse's abbreviations are not accepted here) and parses; `make X` names
a Makefile target; `scripts/X.sh` exists and knows its options; `.venv/bin/python -m M`
names a module that exists. Then the commands of each page are run for real, in order,
in one temporary folder per page, as a user would type them: `rigcal ...` in-process and
`.venv/bin/python -c ...` as a subprocess. A line is checked but not run when it ends
with one of the comments in NOT_RUN. Every backticked `rigcal.module.name` and repo path
must exist, and the pages carry the tables and lists other tests rely on (the model
table, every subcommand).
"""
from __future__ import annotations

import contextlib
import dataclasses
import glob
import importlib
import importlib.util
import io
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from rigcal import calib
from rigcal.app import cli

REPO = Path(__file__).resolve().parents[1]
DOCS = REPO / "docs"
PAGES = [REPO / "README.md", *sorted(DOCS.glob("*.md"))]

#: A documented command ending with one of these comments is checked, not run.
NOT_RUN = {
    "# (your data)": "needs the user's own files",
    "# (shared data)": "needs ../shared/data",
    "# (slow)": "takes minutes",
}
#: The programs a ```sh block may call; anything else is a docs error.
RIGCAL_PROGRAMS = ("rigcal", ".venv/bin/rigcal")
PYTHON = ".venv/bin/python"
#: Top-level folders of the repo: a backticked path starting with one must exist.
REPO_FOLDERS = ("app", "bench", "calib", "docs", "recon", "rig", "rigcal", "scripts",
                "targets", "tests", ".ci")


@dataclasses.dataclass(frozen=True)
class DocCommand:
    """One command line of a ```sh block.

    page   the Markdown file
    line   its first line number (1-based)
    words  the shell words, continuation lines joined, NAME=value prefixes and the
           trailing comment removed
    env    the NAME=value prefixes
    note   the trailing comment ("" if none)
    """

    page: Path
    line: int
    words: tuple[str, ...]
    env: tuple[str, ...]
    note: str

    def __str__(self) -> str:
        return f"{self.page.relative_to(REPO)}:{self.line}: {shlex.join(self.words)}"

    @property
    def runs(self) -> bool:
        return self.note not in NOT_RUN


def sh_blocks(text: str) -> list[tuple[int, list[str]]]:
    """(line number of the block's first line, its lines) of every ```sh block."""
    blocks, current, start = [], None, 0
    for number, line in enumerate(text.splitlines(), 1):
        if current is None and line.strip() == "```sh":
            current, start = [], number + 1
        elif current is not None and line.strip() == "```":
            blocks.append((start, current))
            current = None
        elif current is not None:
            current.append(line)
    return blocks


def page_commands(page: Path) -> list[DocCommand]:
    """Every command of the page's ```sh blocks, in order."""
    commands = []
    for start, lines in sh_blocks(page.read_text()):
        pending, first = "", 0
        for offset, line in enumerate(lines):
            if not pending:
                first = start + offset
            if line.rstrip().endswith("\\"):
                pending += line.rstrip()[:-1] + " "
                continue
            text, pending = pending + line, ""
            if text.strip() and not text.strip().startswith("#"):
                commands.append(_command(page, first, text))
    return commands


def split_comment(text: str) -> tuple[str, str]:
    """(the command, its trailing comment): the comment starts at the first `#` that is
    outside quotes and after a blank, as in a shell."""
    quote = None
    for i, char in enumerate(text):
        if quote:
            quote = None if char == quote else quote
        elif char in "'\"":
            quote = char
        elif char == "#" and (i == 0 or text[i - 1].isspace()):
            return text[:i], text[i:].strip()
    return text, ""


def _command(page: Path, line: int, text: str) -> DocCommand:
    code, note = split_comment(text)
    words = shlex.split(code)
    env = []
    while words and re.fullmatch(r"[A-Z_][A-Z0-9_]*=\S*", words[0]):
        env.append(words.pop(0))
    return DocCommand(page, line, tuple(words), tuple(env), note)


ALL_COMMANDS = [command for page in PAGES for command in page_commands(page)]


def rigcal_arguments(command: DocCommand) -> list[str] | None:
    """The arguments after the program if the command is a rigcal one, else None."""
    words = list(command.words)
    if words[0] in RIGCAL_PROGRAMS:
        return words[1:]
    if words[:3] == [PYTHON, "-m", "rigcal"]:
        return words[3:]
    return None


# -- static checks ---------------------------------------------------------------------

def _subparsers(parser):
    return next((a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction"),
                None)


def check_rigcal_line(arguments: list[str]) -> list[str]:
    """Problems of one `rigcal` command line (empty if none): its subcommand (and action)
    must exist, each option must be one of that parser's, spelled in full, and the whole
    line must parse."""
    by_name = {entry.name: entry for entry in cli.COMMAND_INDEX}
    name = next((a for a in arguments if not a.startswith("-")), None)
    if name is None and arguments in (["--help"], ["-h"], ["--version"]):
        return []
    if name not in by_name:
        return [f"no subcommand {name!r}"]
    parser = cli.build_parser(cli.COMMAND_INDEX, {name: by_name[name].load()})
    parsers, node = [parser], parser
    for word in arguments:  # descend along the subcommand and its action, if any
        sub = _subparsers(node)
        if sub is None:
            break
        if word in sub.choices:
            node = sub.choices[word]
            parsers.append(node)
    problems = []
    known = {option for p in parsers for option in p._option_string_actions}
    for word in arguments:
        if word.startswith("-") and not re.fullmatch(r"-\d.*", word) and word != "-":
            option = word.split("=", 1)[0]
            if option not in known:
                problems.append(f"{parsers[-1].prog} has no option {option}")
    stderr = io.StringIO()
    with contextlib.redirect_stderr(stderr), contextlib.redirect_stdout(io.StringIO()):
        try:
            parser.parse_args(arguments)
        except SystemExit as exit_:
            if exit_.code:
                problems.append(stderr.getvalue().strip().splitlines()[-1])
    return problems


def _module_exists(module: str) -> bool:
    if module == "rigcal" or module.startswith("rigcal."):
        return importlib.util.find_spec(module) is not None
    path = REPO.joinpath(*module.split("."))
    return (path.with_suffix(".py").is_file() or (path / "__main__.py").is_file()
            or (path / "__init__.py").is_file())


def _module_source(module: str) -> str:
    """The source text of a repo module run with `python -m` (its __main__ for a package;
    "" for an installed rigcal module)."""
    path = REPO.joinpath(*module.split("."))
    for candidate in (path.with_suffix(".py"), path / "__main__.py"):
        if candidate.is_file():
            return candidate.read_text()
    return ""


def _module_argument_problems(module: str, arguments: list[str]) -> list[str]:
    """A benchmark's options must be in its source; `python -m bench NAME` must name a
    registered benchmark (a `"NAME":` key of bench/__main__.py)."""
    source = _module_source(module)
    if not source:
        return []
    problems = [f"{module} has no option {w}" for w in arguments
                if w.startswith("--") and f'"{w.split("=")[0]}"' not in source]
    if module == "bench":
        problems += [f"no benchmark {w!r} in bench/__main__.py" for w in arguments
                     if not w.startswith("-") and f'"{w}":' not in source]
    return problems


def _makefile_targets() -> set[str]:
    text = (REPO / "Makefile").read_text()
    return set(re.findall(r"^([a-z][\w-]*):", text, flags=re.M))


def check_other_line(command: DocCommand) -> list[str]:
    """Problems of a non-rigcal command line."""
    words = list(command.words)
    program = words[0]
    if program == "make":
        missing = set(words[1:]) - _makefile_targets()
        return [f"no Makefile target {sorted(missing)}"] if missing else []
    if program.startswith("scripts/"):
        script = REPO / program
        if not script.is_file():
            return [f"no script {program}"]
        text = script.read_text()
        return [f"{program} has no option {w}" for w in words[1:]
                if w.startswith("--") and w not in text]
    if program == PYTHON:
        if words[1:2] == ["-c"]:
            compile(words[2], str(command), "exec")
            return []
        if words[1:2] == ["-m"]:
            module = words[2]
            if module == "pytest":
                return [f"no test file {w}" for w in words[3:]
                        if w.startswith("tests/") and not (REPO / w.split("::")[0]).exists()]
            if not _module_exists(module):
                return [f"no module {module}"]
            return _module_argument_problems(module, words[3:])
        return [] if (REPO / words[1]).is_file() else [f"no file {words[1]}"]
    return [f"unknown program {program!r}: use rigcal, make, scripts/, {PYTHON}, or a "
            "```text block"]


@pytest.mark.parametrize("command", ALL_COMMANDS, ids=str)
def test_documented_command_exists(command):
    arguments = rigcal_arguments(command)
    problems = (check_rigcal_line(arguments) if arguments is not None
                else check_other_line(command))
    assert not problems, f"{command}: " + "; ".join(problems)


def test_not_run_notes_are_known():
    """A trailing comment either explains (free text) or is one of NOT_RUN; a typo in a
    marker would silently run a command that needs user data."""
    for command in ALL_COMMANDS:
        if command.note.startswith("# ("):
            assert command.note in NOT_RUN, f"{command}: unknown marker {command.note!r}"


def test_few_commands_are_not_run():
    skipped = [c for c in ALL_COMMANDS if not c.runs]
    assert len(skipped) <= len(ALL_COMMANDS) // 3, [str(c) for c in skipped]


def test_every_subcommand_has_a_documented_example():
    used = {rigcal_arguments(c)[0] for c in ALL_COMMANDS if rigcal_arguments(c)}
    for entry in cli.COMMAND_INDEX:
        assert entry.name in used, f"no ```sh example of rigcal {entry.name} in the docs"


def test_command_line_page_lists_every_subcommand():
    text = (DOCS / "command-line.md").read_text()
    for command in cli.registered_commands():
        assert f"| `{command.name}` |" in text, f"docs/command-line.md lacks {command.name}"


def model_table_rows() -> dict[str, str]:
    """The model table's row of each model: its first row on the page (later tables, such
    as the model comparisons', name models too)."""
    rows = {}
    for line in (DOCS / "camera-models.md").read_text().splitlines():
        match = re.match(r"\| `([a-z0-9_]+)` \| (.*)", line)
        if match:
            rows.setdefault(match.group(1), match.group(2))
    return rows


def test_every_model_has_a_row_with_its_parameters():
    rows = model_table_rows()
    for info in calib.models():  # a configured family: one row, its configuration's keys
        key = info.family
        assert key in rows, f"docs/camera-models.md's model table lacks {key}"
        for name in (info.config if info.configuration else info.param_names[4:]):
            assert name in rows[key], f"docs/camera-models.md: {key} lacks {name}"


def _resolves(dotted: str) -> bool:
    """`rigcal.a.b.c`: the longest importable module prefix, then attributes."""
    parts = dotted.split(".")
    for cut in range(len(parts), 0, -1):
        module_name = ".".join(parts[:cut])
        try:
            if importlib.util.find_spec(module_name) is None:
                continue
        except ModuleNotFoundError:
            continue
        thing = importlib.import_module(module_name)
        for attribute in parts[cut:]:
            if not hasattr(thing, attribute):
                return False
            thing = getattr(thing, attribute)
        return True
    return False


def _backticked(page: Path) -> list[tuple[int, str]]:
    spans = []
    for number, line in enumerate(page.read_text().splitlines(), 1):
        spans += [(number, span) for span in re.findall(r"`([^`\s]+)`", line)]
    return spans


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_named_modules_and_files_exist(page):
    missing = []
    for number, span in _backticked(page):
        dotted = re.fullmatch(r"(rigcal(?:\.\w+)+)(?:\(.*)?", span)
        if dotted and not _resolves(dotted.group(1)):
            missing.append(f"{number}: {span}")
        path = re.fullmatch(r"([\w.-]+)/[\w./-]*[\w-]", span)
        if path and path.group(1) in REPO_FOLDERS and "*" not in span:
            if not (REPO / span).exists():
                missing.append(f"{number}: {span}")
    assert not missing, f"{page.relative_to(REPO)} names what does not exist: {missing}"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_relative_links_resolve(page):
    for target in re.findall(r"\]\(([^)\s]+)\)", page.read_text()):
        if re.match(r"[a-z]+://|#", target):
            continue
        path = (page.parent / target.split("#")[0]).resolve()
        assert path.exists(), f"{page.relative_to(REPO)} links to missing {target}"


def test_index_lists_every_page():
    text = (DOCS / "index.md").read_text()
    for page in DOCS.glob("*.md"):
        if page.name != "index.md":
            assert f"({page.name})" in text, f"docs/index.md does not link {page.name}"


# -- running the documented commands -----------------------------------------------------

def _expand(word: str, folder: Path) -> list[str]:
    """A shell's glob expansion of one word, relative to `folder` (unmatched: as is)."""
    if not re.search(r"[*?[]", word):
        return [word]
    matches = sorted(glob.glob(word, root_dir=folder))
    return matches or [word]


def run_command(command: DocCommand, folder: Path, capsys) -> None:
    """Runs one documented command in `folder`; fails the test naming it if it fails."""
    words = [w for word in command.words for w in _expand(word, folder)]
    assert not [w for w in words if w.startswith("/")], \
        f"{command}: documented commands that run use relative paths (they run in a " \
        "temporary folder)"
    arguments = rigcal_arguments(command)
    if arguments is not None:
        program_words = len(command.words) - len(arguments)
        with contextlib.chdir(folder):
            try:
                code = cli.main(words[program_words:])
            except SystemExit as exit_:  # --help and --version exit from argparse
                code = exit_.code or 0
        output = capsys.readouterr()
        assert code == 0, f"{command}: exit code {code}\n{output.err[-3000:]}"
    else:  # `.venv/bin/python -c CODE`; sys.executable is the venv's interpreter
        result = subprocess.run([sys.executable, *words[1:]], cwd=folder, capture_output=True,
                                text=True, check=False)
        assert result.returncode == 0, f"{command}: {result.stderr[-3000:]}"


def _runnable(command: DocCommand) -> bool:
    return command.runs and (rigcal_arguments(command) is not None
                             or command.words[:2] == (PYTHON, "-c"))


#: Pages whose commands run in a second or two. The others render, calibrate and
#: reconstruct (several seconds to half a minute each): their runs are marked slow, and
#: `-m "not slow"` still checks their commands statically.
QUICK_PAGES = {"command-line.md", "camera-models.md"}


def _page_param(page: Path):
    marks = () if page.name in QUICK_PAGES else (pytest.mark.slow,)
    return pytest.param(page, marks=marks, id=page.name)


RUN_PAGES = [_page_param(p) for p in PAGES if any(_runnable(c) for c in page_commands(p))]


@pytest.mark.parametrize("page", RUN_PAGES)
def test_page_commands_run(page, tmp_path, capsys):
    """The page's commands, in order, in one folder: each later command may use what
    an earlier one wrote, as in a shell."""
    for command in page_commands(page):
        if _runnable(command):
            run_command(command, tmp_path, capsys)
