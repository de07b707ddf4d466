"""Atomic file output: all or nothing, usual permissions, temporaries cleaned up."""
from __future__ import annotations

import os
import re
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


# ------------------------------------------------------------ typed fields --

def _fails(call, field, message, *, line=None):
    """`call` raises a FileFormatError naming f.json, `field`, `line`, whose message (without
    them) matches `message`."""
    from rigcal.errors import FileFormatError

    with pytest.raises(FileFormatError) as info:
        call()
    assert re.search(message, info.value.message), info.value.message
    assert (info.value.source, info.value.field, info.value.line) == ("f.json", field, line)


def test_fields_get_checks_kinds_and_names_the_value():
    fields = fileio.Fields("f.json")
    doc = {"a": {"b": 3, "t": True, "s": "x" * 1000, "inf": float("inf")}, "l": [1]}
    assert fields.get(doc["a"], "b", "a.b", int) == 3
    assert fields.get(doc["a"], "b", "a.b", float) == 3.0
    assert type(fields.get(doc["a"], "b", "a.b", float)) is float
    assert fields.get(doc, "absent", "absent", str, None) is None
    _fails(lambda: fields.get(doc["a"], "c", "a.c", int), "a.c", "^is missing$")
    _fails(lambda: fields.get(doc["a"], "b", "a.b", str), "a.b", "^must be a string, got 3$")
    _fails(lambda: fields.get(doc["a"], "t", "a.t", int), "a.t", "must be an integer, got True")
    _fails(lambda: fields.get(doc["a"], "inf", "a.inf", float), "a.inf",
           "must be a finite number, got inf")
    _fails(lambda: fields.get(doc["a"], "b", "a.b", (str, type(None))), "a.b",
           "must be a string or null, got 3")
    _fails(lambda: fields.get(doc["l"], "x", "l.x", int), "l",
           r"must be an object \(mapping\), got \[1\]")
    with pytest.raises(fileio.FileFormatError) as info:
        fields.get(doc["a"], "s", "a.s", int)
    assert len(info.value.message) < 200 and info.value.message.endswith("...")


def test_fields_numbers_are_finite_lists_of_one_shape():
    fields = fileio.Fields("f.json")
    assert fields.numbers([[1, 2.5], [3, 4]], "p", (2, 2)).tolist() == [[1, 2.5], [3, 4]]
    # A view with no points writes [] (as json.dumps of a (0, 2) array does)
    assert fields.numbers([], "p", (0, 2)).shape == (0, 2)
    deep = [1.0]
    for _ in range(5000):
        deep = [deep]
    for value, message in [([True, 1], "must be numbers of shape"),
                           (["1", 2], "must be numbers of shape"),
                           ([[1, 2], [3]], "must be finite numbers of shape"),
                           ([10 ** 400, 1], "must be finite numbers of shape"),
                           (deep, "must be finite numbers of shape"),
                           ([1, 2, 3], r"must have shape \(2,\), got \(3,\)"),
                           ([float("inf"), 1], "must be finite numbers, got")]:
        _fails(lambda: fields.numbers(value, "p", (2,)), "p", message)


def test_fields_header_index_and_mapping():
    fields = fileio.Fields("f.json")
    good = {"format": "x", "version": 1}
    assert fields.header(good, "x", 1) is good
    _fails(lambda: fields.header([1], "x", 1), "format", "must hold an object")
    _fails(lambda: fields.header({"format": "y"}, "x", 1), "format", "must be 'x', got 'y'")
    _fails(lambda: fields.header({"format": "x"}, "x", 1), "version", "is missing")
    _fails(lambda: fields.header({"format": "x", "version": 2}, "x", 1), "version",
           r"unsupported version 2 \(this rigcal reads version 1\)")
    assert fields.index({"c": 2}, "c", "v.c", 3, "camera") == 2
    _fails(lambda: fields.index({"c": 3}, "c", "v.c", 3, "camera"), "v.c",
           r"camera 3 does not exist \(there are 3: 0..2\)")
    _fails(lambda: fields.mapping(3, "v[0]"), "v[0]", "must be an object")


def test_yaml_fields_give_the_line_of_the_field_or_its_holder(tmp_path):
    path = tmp_path / "f.yaml"
    path.write_text("a: 1\ncameras:\n  - name: c\n    size: [1, 2]\n  - {name: d}\n")
    document, fields = fileio.read_yaml_fields(path)
    assert document["cameras"][1] == {"name": "d"}
    assert [fields.line(f) for f in ("a", "cameras[0].size", "cameras[0].size[1]",
                                     "cameras[1].size", "absent", None)] == [1, 4, 4, 5, None,
                                                                             None]
    with pytest.raises(fileio.FileFormatError, match=r"f.yaml:5: field 'cameras\[1\].size'"):
        fields.get(document["cameras"][1], "size", "cameras[1].size", list)
    # Aliases are walked once: nine levels of ten-fold aliases stay a small walk.
    bomb = "a0: &a0 [x]\n" + "".join(
        f"a{k}: &a{k} [{', '.join([f'*a{k - 1}'] * 10)}]\n" for k in range(1, 10))
    assert len(fileio.yaml_field_lines(bomb)) < 200
    assert fileio.yaml_field_lines("a: [unclosed\n") == {}
