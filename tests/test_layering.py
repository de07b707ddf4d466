"""Dependencies point one way (DESIGN.md): the base (rigcal.errors, rigcal.fileio) <
targets < calib < rig < recon < app.  Every import in a module folder, at module level or
inside a function, is checked; so is every #include of the compiled code in a module's
native/ folder (a lower module never includes a higher module's header)."""
from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
#: The layers, lowest first: a layer may import itself and the layers before it.
ORDER = ["targets", "calib", "rig", "recon", "app"]
#: What every layer may use; the base itself imports no layer.
BASE = ("rigcal/__init__.py", "rigcal/errors.py", "rigcal/fileio.py")
#: The entry point of `python -m rigcal`: above every layer (it runs the app's main).
ENTRY_POINT = "rigcal/__main__.py"


def rigcal_imports(path: Path) -> set[str]:
    """The rigcal layers (targets, calib, ..., app) a file imports."""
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


@pytest.mark.parametrize("name", BASE)
def test_the_base_imports_no_layer(name):
    assert not rigcal_imports(REPO / name), f"{name} imports {sorted(rigcal_imports(REPO / name))}"


def test_the_package_holds_only_the_base_and_the_entry_point():
    """A module added to rigcal/ would escape the layering: it belongs in a layer."""
    found = sorted(str(p.relative_to(REPO)) for p in (REPO / "rigcal").glob("*.py"))
    assert found == sorted(BASE + (ENTRY_POINT,))


# ------------------------------------------------------------------- C++ --

INCLUDE = re.compile(r'^\s*#\s*include\s*[<"]([^>"]+)[>"]', re.MULTILINE)


def native_files(module: str) -> list[Path]:
    """The compiled sources and headers of a layer (its native/ folders, at any depth)."""
    return sorted(p for p in (REPO / module).rglob("*")
                  if p.suffix in (".cc", ".h", ".hpp", ".cpp") and "native" in p.parts)


def included_layer(source: Path, include: str) -> str | None:
    """The layer whose file `include` names, from `source`: resolved against the source's
    folder, the repository root and every layer's native/ folder; None for a system or
    third-party header (found in no layer)."""
    candidates = [source.parent / include, REPO / include]
    candidates += [REPO / m / "native" / include for m in ORDER]
    for candidate in candidates:
        if candidate.is_file():
            relative = candidate.resolve().relative_to(REPO.resolve())
            return relative.parts[0] if relative.parts[0] in ORDER else None
    return None


def native_includes(path: Path) -> set[str]:
    """The layers a C++ file includes headers of (its own layer included)."""
    layers = {included_layer(path, name) for name in INCLUDE.findall(path.read_text())}
    return layers - {None}


@pytest.mark.parametrize("module", ORDER)
def test_compiled_code_includes_only_lower_modules(module):
    allowed = set(ORDER[:ORDER.index(module) + 1])
    offenders = {str(path.relative_to(REPO)): sorted(native_includes(path) - allowed)
                 for path in native_files(module) if native_includes(path) - allowed}
    assert not offenders, f"{module}/ includes higher modules' headers: {offenders}"


def test_the_include_check_sees_a_cross_module_include(tmp_path):
    """included_layer resolves a path into another layer's native/ folder (the check
    above is not vacuous): calib's models.h, named from anywhere."""
    assert included_layer(tmp_path / "x.cc", "calib/native/models.h") == "calib"
    assert included_layer(tmp_path / "x.cc", "models.h") == "calib"
    assert included_layer(tmp_path / "x.cc", "vector") is None
