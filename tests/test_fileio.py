"""Atomic file output: all or nothing, usual permissions, temporaries cleaned up."""
from __future__ import annotations

import os
import stat

import pytest

from rigcal import fileio


def test_written_files_get_the_usual_permissions(tmp_path):
    umask = os.umask(0o022)
    try:
        path = tmp_path / "out.txt"
        fileio.atomic_write_text(path, "hello\n")
    finally:
        os.umask(umask)
    assert path.read_text() == "hello\n"
    # mkstemp alone would leave 0o600: other users could not read a shared result.
    assert stat.S_IMODE(path.stat().st_mode) == fileio._FILE_MODE


def test_an_exception_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "data.bin"
    fileio.atomic_write_bytes(path, b"old")
    with pytest.raises(RuntimeError):
        with fileio.atomic_writer(path, "wb") as handle:
            handle.write(b"new, half")
            raise RuntimeError("interrupted")
    assert path.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data.bin"]


def test_atomic_path_for_libraries_that_write_by_name(tmp_path):
    path = tmp_path / "sub" / "model.yaml"
    with fileio.atomic_path(path) as tmp:
        assert tmp.suffix == ".yaml" and tmp.parent == path.parent
        tmp.write_text("x: 1\n")
    assert path.read_text() == "x: 1\n"
    with pytest.raises(ValueError):
        with fileio.atomic_path(path) as tmp:
            tmp.write_text("x: 2\n")
            raise ValueError("library failed")
    assert path.read_text() == "x: 1\n" and len(list(path.parent.iterdir())) == 1


def test_bad_mode_is_refused(tmp_path):
    with pytest.raises(ValueError, match="mode"):
        with fileio.atomic_writer(tmp_path / "x", "a"):
            pass


def test_read_json_names_the_file_and_line(tmp_path):
    from rigcal.errors import FileFormatError, InputError

    path = tmp_path / "bad.json"
    path.write_text('{\n  "a": 1,,\n}\n')
    with pytest.raises(FileFormatError) as info:
        fileio.read_json(path)
    assert info.value.source == str(path) and info.value.line == 2
    with pytest.raises(InputError, match="cannot read"):
        fileio.read_json(tmp_path / "absent.json")
    path.write_text('{"a": [1, 2]}')
    assert fileio.read_json(path) == {"a": [1, 2]}
