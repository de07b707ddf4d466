"""Atomic file output: write to a temporary file beside the target, then rename.

An interrupted run therefore leaves either the previous file or the new one,
never a half-written file.
"""
from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import IO, Iterator

from rigcal.errors import FileFormatError, InputError


def _default_file_mode() -> int:
    """0o666 less the process umask: what open() would give a new file (mkstemp gives 0o600)."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


_FILE_MODE = _default_file_mode()


@contextlib.contextmanager
def _replacing(target: Path, suffix: str) -> Iterator[tuple[int, Path]]:
    """Yields (fd, temporary path) beside `target`; on success fsyncs it, gives it the
    usual permissions and renames it onto `target`; on an exception removes it."""
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.stem}.", suffix=suffix, dir=target.parent)
    try:
        yield fd, Path(tmp_name)
        with open(tmp_name, "rb+") as handle:
            os.fsync(handle.fileno())
        os.chmod(tmp_name, _FILE_MODE)
        os.replace(tmp_name, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp_name)
        raise


@contextlib.contextmanager
def atomic_writer(path: str | os.PathLike, mode: str = "w") -> Iterator[IO]:
    """Context manager yielding a file object that replaces `path` on success.

    On an exception the temporary file is removed and `path` is untouched.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_writer: mode must be 'w' or 'wb', got {mode!r}")
    with _replacing(Path(path), ".tmp") as (fd, _):
        with os.fdopen(fd, mode, **({"encoding": "utf-8"} if mode == "w" else {})) as handle:
            yield handle


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Writes `text` (UTF-8) to `path` atomically."""
    with atomic_writer(path, "w") as handle:
        handle.write(text)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Writes `data` to `path` atomically."""
    with atomic_writer(path, "wb") as handle:
        handle.write(data)


def atomic_write_json(path: str | os.PathLike, document: object) -> None:
    """Writes `document` as indented JSON (trailing newline) atomically."""
    atomic_write_text(path, json.dumps(document, indent=2) + "\n")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yields a temporary path beside `path` (same suffix) for a library that writes by
    file name (cv2.FileStorage, mrcal); renames it onto `path` on success, removes it
    on an exception."""
    target = Path(path)
    with _replacing(target, target.suffix) as (fd, tmp):
        os.close(fd)
        yield tmp


def read_text(path: str | os.PathLike, *, what: str = "file") -> str:
    """The UTF-8 text of `path`.  InputError naming the file when it cannot be opened
    (`what` says what it should be, e.g. "rig file"), FileFormatError naming the file and
    the line of the first byte that is not UTF-8."""
    source = str(path)
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read the {what}: {exc.strerror or exc}", source=source) from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise FileFormatError(f"is not UTF-8 text (byte 0x{data[exc.start]:02x}): not a {what}",
                              source=source, line=line) from None


def _reject_constant(name: str):
    raise ValueError(f"{name} is not a JSON number")


def parse_json(text: str, *, source: str) -> object:
    """The parsed JSON `text`; FileFormatError naming `source` and the line for bad syntax
    (NaN, Infinity and -Infinity are refused: they are not JSON)."""
    try:
        return json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise FileFormatError(f"not valid JSON: {exc.msg} (column {exc.colno})", source=source,
                              line=exc.lineno) from None
    except (ValueError, RecursionError) as exc:
        raise FileFormatError(f"not valid JSON: {exc}", source=source) from None


def read_json(path: str | os.PathLike, *, what: str = "JSON file") -> object:
    """The parsed JSON of `path` (see read_text and parse_json for the errors)."""
    return parse_json(read_text(path, what=what), source=str(path))


def parse_yaml(text: str, *, source: str) -> object:
    """The parsed YAML `text` (safe loader); FileFormatError naming `source` and the line."""
    import yaml
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        raise FileFormatError(f"not valid YAML: {getattr(exc, 'problem', None) or exc}",
                              source=source, line=None if mark is None else mark.line + 1) from None
    except RecursionError:
        raise FileFormatError("not valid YAML: nested too deeply", source=source) from None


def read_yaml(path: str | os.PathLike, *, what: str = "YAML file") -> object:
    """The parsed YAML of `path` (see read_text and parse_yaml for the errors)."""
    return parse_yaml(read_text(path, what=what), source=str(path))
