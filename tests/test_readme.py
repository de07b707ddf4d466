"""The README is the short front door: set-up, a quick start per job, exit codes and a link
to every docs page. The reference lives in docs/ (tests/test_docs.py checks the pages and
runs the README's commands)."""
from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
#: The front door stays short: the reference belongs in docs/.
MAX_LINES = 300


def test_readme_is_short():
    lines = README.read_text().splitlines()
    assert len(lines) <= MAX_LINES, f"README.md has {len(lines)} lines; move reference to docs/"


def test_readme_links_every_docs_page():
    text = README.read_text()
    for page in sorted((REPO / "docs").glob("*.md")):
        assert f"(docs/{page.name})" in text, f"README.md does not link docs/{page.name}"


def test_readme_has_the_set_up_commands():
    text = README.read_text()
    for needed in ("make demo", "make test", "make bench", "RIGCAL_NATIVE_ARCH=ON make setup",
                   "## Exit codes"):
        assert needed in text, f"README.md lacks {needed!r}"
