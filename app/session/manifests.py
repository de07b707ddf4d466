"""Stage manifests (SESSION/manifests/<stage>.json, rigcal-stage v1): what a finished stage
read and wrote, so that a later run can tell whether it is up to date.

A manifest records the stage's inputs' and outputs' SHA-256 (paths relative to the
session folder, or absolute outside it), its options and the rigcal version.  A stage is
up to date when all of them are as recorded and its outputs are intact: content hashes,
not times or mere presence.
"""
from __future__ import annotations

from pathlib import Path
from typing import NamedTuple, Sequence

import rigcal
from rigcal.app.session.config import FORMAT_VERSION, SessionConfig, relative_or_absolute
from rigcal.fileio import Fields, atomic_write_json, read_json, shown
from rigcal.targets.detections import sha256_of_file

MANIFEST_FORMAT = "rigcal-stage"


class StageState(NamedTuple):
    """name; state "done" | "to run" | "skipped"; why (a sentence)."""

    name: str
    state: str
    why: str


def hashes(paths: Sequence[Path], base: Path) -> dict[str, str]:
    """{path relative to base (or absolute): sha256} of the existing files."""
    return {relative_or_absolute(p, base): sha256_of_file(p) for p in sorted(set(paths))
            if p.is_file()}


def manifest_path(config: SessionConfig, stage: str) -> Path:
    return config.folder / "manifests" / f"{stage}.json"


def read_manifest(path: Path) -> dict | None:
    """The rigcal-stage manifest at `path` (inputs and outputs {file: sha256}, options a
    mapping, rigcal_version a string), None when there is none; FileFormatError naming
    the file and field when it is not such a file."""
    if not path.is_file():
        return None
    fields = Fields(path)
    document = fields.header(read_json(path, what="stage manifest"), MANIFEST_FORMAT,
                             FORMAT_VERSION)
    fields.get(document, "rigcal_version", "rigcal_version", str)
    fields.get(document, "options", "options", dict)
    for key in ("inputs", "outputs"):
        for name, digest in fields.get(document, key, key, dict).items():
            if not isinstance(digest, str):
                fields.fail(f"{key}.{name}", f"must be a SHA-256 string, got {shown(digest)}")
    return document


def write_manifest(path: Path, stage: str, *, options: dict, inputs: dict[str, str],
                   outputs: dict[str, str]) -> None:
    """Writes the manifest of a finished stage (atomically: the last file a stage writes)."""
    atomic_write_json(path, {"format": MANIFEST_FORMAT, "version": FORMAT_VERSION,
                             "stage": stage, "rigcal_version": rigcal.__version__,
                             "options": options, "inputs": inputs, "outputs": outputs})


def staleness(manifest: dict | None, inputs: dict, options: dict, base: Path) -> str | None:
    """Why a stage must rerun, or None when it is up to date."""
    if manifest is None:
        return "never finished"
    if manifest.get("rigcal_version") != rigcal.__version__:
        return f"made by rigcal {manifest.get('rigcal_version')}, this is {rigcal.__version__}"
    if manifest.get("options") != options:
        return "its options changed"
    if manifest.get("inputs") != inputs:
        changed = sorted(set(inputs.items()) ^ set(manifest.get("inputs", {}).items()))
        return f"input {changed[0][0]} changed" + (f" (+{len(changed) - 1} more)"
                                                   if len(changed) > 1 else "")
    for name, digest in manifest.get("outputs", {}).items():
        path = Path(name) if Path(name).is_absolute() else base / name
        if not path.is_file() or sha256_of_file(path) != digest:
            return f"output {name} is missing or was modified"
    return None
