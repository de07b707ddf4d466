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


def test_a_target_name_of_name_max_bytes_gets_a_short_temporary(tmp_path):
    path = tmp_path / ("n" * 251 + ".txt")  # 255 bytes: the temporary must be shorter
    fileio.atomic_write_text(path, "long\n")
    assert path.read_text() == "long\n" and len(list(tmp_path.iterdir())) == 1


def test_an_oserror_while_writing_names_the_file_keeps_the_old_one(tmp_path):
    from rigcal.errors import InputError

    path = tmp_path / "data.txt"
    fileio.atomic_write_text(path, "old\n")
    with pytest.raises(InputError, match="cannot write the file: No space left") as info:
        with fileio.atomic_writer(path) as handle:
            handle.write("new, half")
            raise OSError(28, "No space left on device")
    assert info.value.source == str(path)
    assert path.read_text() == "old\n" and [p.name for p in tmp_path.iterdir()] == ["data.txt"]
    with pytest.raises(InputError, match="cannot write"):
        with fileio.atomic_path(tmp_path / "new" / "deeper" / "model.yaml") as tmp:
            raise OSError(5, "Input/output error")
    # The folders made for the failed file are gone again.
    assert [p.name for p in tmp_path.iterdir()] == ["data.txt"]


def test_replaced_folder_swaps_in_whole_or_keeps_the_old_folder(tmp_path):
    folder = tmp_path / "report"
    with fileio.replaced_folder(folder) as staging:
        (staging / "index.html").write_text("one")
    with pytest.raises(RuntimeError):
        with fileio.replaced_folder(folder) as staging:
            (staging / "index.html").write_text("two, half")
            raise RuntimeError("interrupted")
    assert (folder / "index.html").read_text() == "one"
    with fileio.replaced_folder(folder) as staging:
        (staging / "index.html").write_text("three")
    assert (folder / "index.html").read_text() == "three"
    assert [p.name for p in tmp_path.iterdir()] == ["report"]


def test_output_folder_removes_only_what_it_created(tmp_path):
    with pytest.raises(RuntimeError):
        with fileio.output_folder(tmp_path / "a" / "b", argument="-o") as folder:
            (folder / "half.txt").write_text("x")
            raise RuntimeError("failed")
    assert not (tmp_path / "a").exists()
    existing = tmp_path / "existing"
    existing.mkdir()
    (existing / "keep.txt").write_text("keep")
    with pytest.raises(RuntimeError):
        with fileio.output_folder(existing, argument="-o") as folder:
            raise RuntimeError("failed")
    assert (existing / "keep.txt").read_text() == "keep"
    with pytest.raises(KeyboardInterrupt):  # an interrupted run keeps its finished files
        with fileio.output_folder(tmp_path / "interrupted", argument="-o") as folder:
            (folder / "done.txt").write_text("done")
            raise KeyboardInterrupt
    assert (tmp_path / "interrupted" / "done.txt").exists()


def test_good_output_paths_pass_the_checks(tmp_path):
    assert fileio.check_output_file(tmp_path / "new" / "x.json", argument="-o") == \
        tmp_path / "new" / "x.json"
    assert fileio.check_output_folder(tmp_path, argument="-o") == tmp_path
    assert fileio.check_file_name("camera-0", argument="--name") == "camera-0"
    if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK):  # memory, not a device
        assert fileio.check_output_folder("/dev/shm/rigcal-out", argument="-o")
