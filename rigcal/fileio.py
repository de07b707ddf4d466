"""File input and output.

Output is atomic: write to a temporary file beside the target, then rename.  An
interrupted run therefore leaves either the previous file or the new one, never a
half-written file; an OSError while writing (disk full, permissions) becomes an
InputError naming the file.  Output paths given on the command line are checked
before any work (check_output_file, check_output_folder), and a new output folder
is removed again when the command fails (output_folder).

Input: UTF-8 text, JSON and YAML readers whose errors name the file and line, and
Fields, the typed access to a parsed document whose errors name the file and field.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import IO, Any, Iterator, Mapping, NoReturn

from rigcal.errors import FileFormatError, InputError


def _process_umask() -> int:
    """The process umask (os.umask can only read it by setting it)."""
    umask = os.umask(0)
    os.umask(umask)
    return umask


_UMASK = _process_umask()
#: 0o666 less the umask: what open() would give a new file (mkstemp gives 0o600).
_FILE_MODE = 0o666 & ~_UMASK


#: Bytes of the target's name kept in a temporary's name: the temporary must fit in
#: NAME_MAX (255) even when the target's own name nearly fills it.
_TEMPORARY_NAME_BYTES = 64
#: A longer "suffix" is no file-format suffix: the temporary goes without it.
_TEMPORARY_SUFFIX_BYTES = 32


def _shortened(name: str, size: int) -> str:
    """`name` cut to at most `size` bytes in the file system's encoding."""
    return os.fsdecode(os.fsencode(name)[:size])


def _temporary_affixes(target: Path, suffix: str) -> tuple[str, str]:
    """(prefix, suffix) of a temporary beside `target`: ".<start of its stem>." and
    `suffix` unless it is too long to be a format suffix."""
    keep = suffix if len(os.fsencode(suffix)) <= _TEMPORARY_SUFFIX_BYTES else ""
    return f".{_shortened(target.stem, _TEMPORARY_NAME_BYTES)}.", keep


def _missing_top(folder: Path) -> Path | None:
    """The outermost of `folder` and its ancestors that does not exist (what
    folder.mkdir(parents=True) creates first), or None when `folder` exists."""
    folder = Path(os.path.abspath(folder))
    if os.path.lexists(folder):
        return None
    top = folder
    for ancestor in folder.parents:
        if os.path.lexists(ancestor):
            break
        top = ancestor
    return top


def _remove_empty_folders(folder: Path, top: Path | None) -> None:
    """Removes `folder` and its ancestors up to `top` (folders one write created) while
    they are empty: another writer may have put its file in them meanwhile."""
    if top is None:
        return
    folder = Path(os.path.abspath(folder))
    for candidate in (folder, *folder.parents):
        try:
            os.rmdir(candidate)
        except OSError:
            return
        if candidate == top:
            return


def _write_error(exc: OSError, target: Path) -> InputError:
    """The InputError of an OSError met while writing `target`."""
    return InputError(f"cannot write the file: {exc.strerror or exc}", source=str(target))


@contextlib.contextmanager
def _replacing(target: Path, suffix: str) -> Iterator[tuple[int, Path]]:
    """Yields (fd, temporary path) beside `target`; on success fsyncs it, gives it the
    usual permissions and renames it onto `target`; on an exception removes it (and
    the folders it created for it, if still empty).  An OSError, in the body or here,
    becomes an InputError naming `target`: the previous file is intact."""
    created = _missing_top(target.parent)
    prefix, suffix = _temporary_affixes(target, suffix)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=target.parent)
    except OSError as exc:
        _remove_empty_folders(target.parent, created)
        raise _write_error(exc, target) from exc
    try:
        yield fd, Path(tmp_name)
        with open(tmp_name, "rb+") as handle:
            os.fsync(handle.fileno())
        os.chmod(tmp_name, _FILE_MODE)
        os.replace(tmp_name, target)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp_name)
        _remove_empty_folders(target.parent, created)
        if isinstance(exc, OSError):
            raise _write_error(exc, target) from exc
        raise


@contextlib.contextmanager
def atomic_writer(path: str | os.PathLike, mode: str = "w") -> Iterator[IO]:
    """Context manager yielding a file object that replaces `path` on success.

    On an exception the temporary file is removed and `path` is untouched; an OSError
    (disk full, no permission) is raised as an InputError naming `path`.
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
    atomic_write_text(path, json_text(document) + "\n")


def json_text(document: object, indent: str = "") -> str:
    """`document` as JSON, objects and lists of objects indented by 2 per level, and every
    list of numbers (or of such lists) on one line: a point list reads as one line, and
    the C encoder writes it (json.dumps with indent= runs the pure-Python one: 7.8 s of a
    39 MB observations.json, one number a line)."""
    inner = indent + "  "
    if isinstance(document, Mapping) and document:
        items = (f"{inner}{json.dumps(str(k))}: {json_text(v, inner)}" for k, v in document.items())
        return "{\n" + ",\n".join(items) + "\n" + indent + "}"
    if isinstance(document, (list, tuple)) and document and not _flat(document):
        return "[\n" + ",\n".join(inner + json_text(v, inner) for v in document) + \
            "\n" + indent + "]"
    return json.dumps(document, separators=(", ", ": "))


def _flat(values: list | tuple) -> bool:
    """True for a list of numbers, strings, booleans or None, or of such lists."""
    return all(v is None or isinstance(v, (int, float, str, bool)) or
               (isinstance(v, (list, tuple)) and all(
                   u is None or isinstance(u, (int, float, str, bool)) for u in v))
               for v in values)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yields a temporary path beside `path` (same suffix) for a library that writes by
    file name (cv2.FileStorage, mrcal); renames it onto `path` on success, removes it
    on an exception (an OSError becomes an InputError naming `path`)."""
    target = Path(path)
    with _replacing(target, target.suffix) as (fd, tmp):
        os.close(fd)
        yield tmp


@contextlib.contextmanager
def replaced_folder(path: str | os.PathLike) -> Iterator[Path]:
    """Yields an empty staging folder beside `path` to fill; on success it takes the
    place of `path` by renames (a previous folder there is removed only then), on an
    exception it is removed and `path` is untouched.  OSErrors become InputErrors
    naming `path`."""
    folder = Path(path)
    created = _missing_top(folder.parent)
    prefix, _ = _temporary_affixes(folder, "")
    try:
        folder.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=prefix, dir=folder.parent))
    except OSError as exc:
        _remove_empty_folders(folder.parent, created)
        raise _write_error(exc, folder) from exc
    try:
        yield staging
        os.chmod(staging, 0o777 & ~_UMASK)  # mkdtemp's 0700 would hide it from others
        old = None
        if folder.exists():
            old = Path(tempfile.mkdtemp(prefix=f"{prefix}old.", dir=folder.parent))
            os.rename(folder, old / "previous")
        os.rename(staging, folder)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException as exc:
        shutil.rmtree(staging, ignore_errors=True)
        _remove_empty_folders(folder.parent, created)
        if isinstance(exc, OSError):
            raise _write_error(exc, folder) from exc
        raise


# ------------------------------------------------------------ output paths --

#: Kernel interfaces, not places for files: writing there fails oddly or changes the
#: system (root may write /proc/sys, or replace /dev/null by a file).  /dev/shm is
#: shared memory, a file system like /tmp.
_SYSTEM_ROOTS = ("/proc", "/sys", "/dev")
_SYSTEM_EXCEPTIONS = ("/dev/shm",)
#: NAME_MAX and PATH_MAX of Linux's file systems, when pathconf cannot tell.
_NAME_MAX, _PATH_MAX = 255, 4096


def _limits(folder: Path) -> tuple[int, int]:
    """(NAME_MAX, PATH_MAX) of the file system holding `folder`, in bytes."""
    try:
        return os.pathconf(folder, "PC_NAME_MAX"), os.pathconf(folder, "PC_PATH_MAX")
    except (OSError, ValueError):
        return _NAME_MAX, _PATH_MAX


def _nearest_existing(path: Path) -> Path:
    """`path` (absolute) or its nearest ancestor that exists."""
    return next(p for p in (path, *path.parents) if os.path.lexists(p))


def _is_within(path: str, folder: str) -> bool:
    """Whether `path` is `folder` or inside it (both absolute and resolved)."""
    return path == folder or path.startswith(folder + "/")


def _check_location(path: Path, *, holder: Path, source: str) -> None:
    """The checks of every output path (absolute): not under /proc, /sys or /dev, names
    within the file system's NAME_MAX and PATH_MAX, and the nearest existing folder at
    or above `holder`, the folder the files will be written in, is a writable folder."""
    existing = _nearest_existing(holder)
    real = os.path.realpath(existing)
    for root in _SYSTEM_ROOTS:
        if _is_within(real, root) and not any(_is_within(real, e) for e in _SYSTEM_EXCEPTIONS):
            raise InputError(f"is under {root}, a kernel interface, not a place for output "
                             "files", source=source)
    name_max, path_max = _limits(existing)
    if len(os.fsencode(path)) >= path_max:
        raise InputError(f"is {len(os.fsencode(path))} bytes long (absolute); this file "
                         f"system allows {path_max - 1}", source=source)
    for part in path.parts:
        if len(os.fsencode(part)) > name_max:
            raise InputError(f"has a name of {len(os.fsencode(part))} bytes "
                             f"({_shortened(part, 24)}...); this file system allows "
                             f"{name_max}", source=source)
    if not os.path.isdir(existing):
        what = "is a broken symbolic link" if os.path.islink(existing) else "is not a folder"
        raise InputError(f"cannot be created: {existing} {what}", source=source)
    if not os.access(existing, os.W_OK | os.X_OK):
        raise InputError(f"cannot be written: the folder {existing} is not writable",
                         source=source)


def _absolute(path: str | os.PathLike, source: str) -> Path:
    """`path` made absolute (not resolved: symbolic links stay what the user named)."""
    text = os.fspath(path)
    if not text:
        raise InputError("is empty", source=source)
    if "\0" in str(text):
        raise InputError("contains a NUL character", source=source)
    return Path(os.path.abspath(text))


def check_output_file(path: str | os.PathLike, *, argument: str) -> Path:
    """`path` (as given), checked as a file to create or replace: not a folder or a
    device, and see _check_location.  InputError naming `argument` and `path`."""
    source = f"{argument} {os.fspath(path)}"
    absolute = _absolute(path, source)
    if os.fspath(path).endswith(os.sep) or os.path.isdir(absolute):
        raise InputError("is a folder; give a file name", source=source)
    if os.path.exists(absolute) and not os.path.isfile(absolute):
        raise InputError("exists and is not a regular file", source=source)
    if os.path.islink(absolute) and not os.path.exists(absolute):
        raise InputError("is a broken symbolic link", source=source)
    _check_location(absolute, holder=absolute.parent, source=source)
    return Path(path)


def check_output_folder(path: str | os.PathLike, *, argument: str) -> Path:
    """`path` (as given), checked as a folder to write into (created if absent): not a
    file, writable itself if it exists, and see _check_location.  InputError naming
    `argument` and `path`."""
    source = f"{argument} {os.fspath(path)}"
    absolute = _absolute(path, source)
    if os.path.lexists(absolute) and not os.path.isdir(absolute):
        what = ("is a broken symbolic link" if not os.path.exists(absolute)
                else "exists and is not a folder")
        raise InputError(what, source=source)
    _check_location(absolute, holder=absolute, source=source)
    return Path(path)


def check_file_name(name: str, *, argument: str) -> str:
    """`name`, checked as one file name that an output's name is made from (e.g. a camera
    name): not empty, no "/" or NUL, not "." or "..".  InputError naming `argument`."""
    if not name or name in (".", "..") or "/" in name or "\0" in name:
        raise InputError(f"{name!r} cannot be part of a file name (give a name without "
                         "'/', not '.' or '..')", source=argument)
    return name


def check_not_an_input(path: str | os.PathLike, inputs, *, argument: str) -> None:
    """InputError naming `argument` when the output file `path` is one of the files
    `inputs` (paths; any that do not exist are ignored): writing it would replace an
    input of the same run."""
    if not os.path.isfile(path):
        return
    for candidate in inputs:
        try:
            same = os.path.isfile(candidate) and os.path.samefile(candidate, path)
        except (OSError, ValueError):  # not a path after all
            same = False
        if same:
            raise InputError(f"is also an input ({os.fspath(candidate)}); give another "
                             "output file", source=f"{argument} {os.fspath(path)}")


@contextlib.contextmanager
def output_folder(path: str | os.PathLike, *, argument: str) -> Iterator[Path]:
    """Checks `path` (check_output_folder), creates it if absent and yields it.  If it
    was created here and the body raises an Exception, it is removed again (with what
    the body wrote into it): a failed command leaves no partial output folder.  A
    KeyboardInterrupt keeps it: the finished files are whole and a rerun uses them.
    An existing folder is never removed."""
    folder = check_output_folder(path, argument=argument)
    created = _missing_top(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create the folder: {exc.strerror or exc}",
                         source=f"{argument} {os.fspath(path)}") from exc
    try:
        yield folder
    except Exception:
        if created is not None:
            shutil.rmtree(created, ignore_errors=True)
        raise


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
        raise FileFormatError(f"not valid JSON: {exc}", source=source,
                              line=_constant_line(text)) from None


def _constant_line(text: str) -> int | None:
    """The line of the first bare NaN/Infinity in `text` (what parse_json refuses), if any."""
    import re
    match = re.search(r"(?<![\w\"])-?(NaN|Infinity)(?![\w\"])", text)
    return None if match is None else text.count("\n", 0, match.start()) + 1


def read_json(path: str | os.PathLike, *, what: str = "JSON file") -> object:
    """The parsed JSON of `path` (see read_text and parse_json for the errors)."""
    return parse_json(read_text(path, what=what), source=str(path))


def parse_yaml(text: str, *, source: str) -> object:
    """The parsed YAML `text` (safe loader, libyaml's when PyYAML has it: 5-10x faster);
    FileFormatError naming `source` and the line."""
    import yaml
    try:
        return yaml.load(text, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
    except yaml.YAMLError as exc:
        raise FileFormatError(f"not valid YAML: {getattr(exc, 'problem', None) or exc}",
                              source=source, line=_yaml_error_line(exc, text)) from None
    except RecursionError:
        raise FileFormatError("not valid YAML: nested too deeply", source=source) from None


def _yaml_error_line(exc, text: str) -> int | None:
    """1-based line of a YAML error: its mark, or (a ReaderError: a character YAML does not
    allow, e.g. NUL) its character position."""
    mark = getattr(exc, "problem_mark", None)
    if mark is not None:
        return mark.line + 1
    position = getattr(exc, "position", None)
    return None if position is None else text.count("\n", 0, position) + 1


def read_yaml(path: str | os.PathLike, *, what: str = "YAML file") -> object:
    """The parsed YAML of `path` (see read_text and parse_yaml for the errors)."""
    return parse_yaml(read_text(path, what=what), source=str(path))


def yaml_field_lines(text: str) -> dict[str, int]:
    """Field path ("cameras[0].name") -> 1-based line of every mapping key and list item
    of the YAML `text`: Fields' `lines`; {} for text that is no YAML (parse_yaml says
    why).  Each node is walked once, so that aliases cannot make the walk explode."""
    import yaml
    try:
        root = yaml.compose(text, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
    except (yaml.YAMLError, RecursionError):
        return {}
    lines: dict[str, int] = {}
    walked: set[int] = set()
    pending = [("", root)]
    while pending:
        path, node = pending.pop()
        if node is None or id(node) in walked:
            continue
        walked.add(id(node))
        if isinstance(node, yaml.MappingNode):
            for key, value in node.value:
                if isinstance(key, yaml.ScalarNode):
                    child = f"{path}.{key.value}" if path else str(key.value)
                    lines[child] = key.start_mark.line + 1  # a repeated key: the last, as load
                    pending.append((child, value))
        elif isinstance(node, yaml.SequenceNode):
            for i, item in enumerate(node.value):
                lines[f"{path}[{i}]"] = item.start_mark.line + 1
                pending.append((f"{path}[{i}]", item))
    return lines


def read_yaml_fields(path: str | os.PathLike, *, what: str = "YAML file"
                     ) -> tuple[object, "Fields"]:
    """The parsed YAML of `path` (errors as read_yaml) and the Fields to read it with,
    whose errors give the line of the field."""
    text = read_text(path, what=what)
    document = parse_yaml(text, source=str(path))
    return document, Fields(path, lines=yaml_field_lines(text))


# ------------------------------------------------------------ typed fields --

#: Characters of a bad value a message shows (a damaged file may hold a huge one).
SHOWN_CHARS = 160

_KIND_NAMES = {str: "a string", int: "an integer", float: "a number", list: "a list",
               dict: "an object (mapping)", bool: "true/false", type(None): "null"}


def shown(value: Any, limit: int = SHOWN_CHARS) -> str:
    """repr(value), cut to `limit` characters."""
    try:
        text = repr(value)
    except RecursionError:      # lists nested thousands deep
        return f"a {type(value).__name__} nested too deeply to show"
    return text if len(text) <= limit else text[:limit - 3] + "..."


def finite_number(value: Any) -> float | None:
    """`value` as a float if it is a finite number (int or float, not bool), else None."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        number = float(value)
    except OverflowError:       # a JSON integer beyond the float range
        return None
    return number if math.isfinite(number) else None


def _only_numbers(value: Any) -> bool:
    """True when `value` is a number (not bool) or nested lists of them; iterative, so
    that a deeply nested damaged file cannot overflow the stack."""
    pending = [value]
    while pending:
        item = pending.pop()
        if isinstance(item, list):
            pending.extend(item)
        elif isinstance(item, bool) or not isinstance(item, (int, float)):
            return False
    return True


def _parent(field: str) -> str | None:
    """The field holding `field` ("a.b[2].c" -> "a.b[2]", "a[2]" -> "a"), None at the top."""
    cut = max(field.rfind("."), field.rfind("["))
    return field[:cut] if cut > 0 else None


class Fields:
    """Typed access to a parsed JSON or YAML document (dicts, lists, strings, numbers):
    every error is a FileFormatError naming the file (`source`), the field (a path such
    as "cameras[1].params.fx") and, when `lines` (field path -> 1-based line) knows the
    field or one that holds it, the line.

    Kinds (get): str, int (not bool), float (any finite number, not bool: returned as a
    float), bool, list, dict, type(None), or a tuple of them (plain isinstance).
    """

    def __init__(self, source: str | os.PathLike, *, lines: Mapping[str, int] | None = None):
        self.source = str(source)
        self.lines = dict(lines or {})

    def line(self, field: str | None) -> int | None:
        """The line of `field`, or of the nearest field holding it, if known."""
        while field is not None:
            if field in self.lines:
                return self.lines[field]
            field = _parent(field)
        return None

    def fail(self, field: str | None, message: str) -> NoReturn:
        raise FileFormatError(message, source=self.source, field=field, line=self.line(field))

    def get(self, mapping: Any, key: str, field: str, kind: type | tuple[type, ...],
            default: Any = ...) -> Any:
        """mapping[key] (field: its path), of `kind`; `default` when it is absent and a
        default is given.  A `mapping` that is not one fails as its own field."""
        if not isinstance(mapping, dict):
            parent = _parent(field)
            self.fail(parent, f"must be {_KIND_NAMES[dict]}, got {shown(mapping)}")
        if key not in mapping:
            if default is not ...:
                return default
            self.fail(field, "is missing")
        value = mapping[key]
        if kind is float:
            number = finite_number(value)
            if number is None:
                self.fail(field, f"must be a finite number, got {shown(value)}")
            return number
        kinds = kind if isinstance(kind, tuple) else (kind,)
        if (isinstance(value, bool) and bool not in kinds) or not isinstance(value, kinds):
            names = " or ".join(_KIND_NAMES.get(k, k.__name__) for k in kinds)
            self.fail(field, f"must be {names}, got {shown(value)}")
        return value

    def mapping(self, value: Any, field: str) -> dict:
        """`value`, which must be a mapping (a JSON object)."""
        if not isinstance(value, dict):
            self.fail(field, f"must be {_KIND_NAMES[dict]}, got {shown(value)}")
        return value

    def header(self, document: Any, expected_format: str, version: int) -> dict:
        """The top-level mapping of a file of `expected_format` and `version`: format
        first, then version (a file of another version is refused, not half-understood)."""
        if not isinstance(document, dict):
            self.fail("format", f"the file must hold {_KIND_NAMES[dict]} with format "
                      f"{expected_format!r}, got {shown(document)}")
        if document.get("format") != expected_format:
            self.fail("format", f"must be {expected_format!r}, got "
                      f"{shown(document.get('format'))}")
        found = self.get(document, "version", "version", int)
        if found != version:
            self.fail("version", f"unsupported version {found} (this rigcal reads version "
                      f"{version})")
        return document

    def index(self, mapping: Any, key: str, field: str, count: int, what: str) -> int:
        """An integer in [0, count): the index of one of `count` `what`s."""
        value = self.get(mapping, key, field, int)
        if not 0 <= value < count:
            self.fail(field, f"{what} {value} does not exist (there are {count}: "
                      f"0..{count - 1})")
        return value

    def numbers(self, value: Any, field: str, shape: tuple[int, ...]):
        """`value`, nested lists of finite numbers (not bools or strings), as a float64
        numpy array of exactly `shape`."""
        import numpy as np  # here: the command line's start-up imports fileio, not numpy
        if not _only_numbers(value):
            self.fail(field, f"must be numbers of shape {shape}, got {shown(value)}")
        try:
            array = np.array(value, dtype=np.float64)
        except (ValueError, OverflowError):   # ragged lists; an integer beyond float range
            self.fail(field, f"must be finite numbers of shape {shape}, got {shown(value)}")
        if array.size == 0 and 0 in shape:    # [] is every empty shape: (0,) as (0, 2)
            array = array.reshape(shape)
        if array.shape != shape:
            self.fail(field, f"must have shape {shape}, got {array.shape}")
        if not np.all(np.isfinite(array)):
            self.fail(field, f"must be finite numbers, got {shown(value)}")
        return array
