"""Dependencies point one way: targets -> calib -> rig -> recon (DESIGN.md).  Every import
in a module folder, at module level or inside a function, is checked."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ORDER = ["targets", "calib", "rig", "recon"]


def rigcal_imports(path: Path) -> set[str]:
    """The rigcal subpackages (targets, calib, ...) a file imports."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        names = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{alias.name}" for alias in node.names]
        for name in names:
            parts = name.split(".")
            if parts[0] == "rigcal" and len(parts) > 1 and parts[1] in ORDER:
                found.add(parts[1])
    return found


@pytest.mark.parametrize("module", ORDER)
def test_a_module_imports_only_lower_modules(module):
    allowed = set(ORDER[:ORDER.index(module) + 1])
    offenders = {str(path.relative_to(REPO)): sorted(rigcal_imports(path) - allowed)
                 for path in sorted((REPO / module).rglob("*.py"))
                 if rigcal_imports(path) - allowed}
    assert not offenders, f"{module}/ imports higher modules: {offenders}"
