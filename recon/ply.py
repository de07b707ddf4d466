"""PLY point clouds (Turk 1994; the format MeshLab, CloudCompare and Open3D read):
binary little-endian or ASCII, with per-vertex RGB colour when given.  Written
atomically (rigcal.fileio)."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from rigcal.errors import FileFormatError, InputError
from rigcal.fileio import atomic_writer
from rigcal.recon.table import parse_table

_FORMATS = {True: "binary_little_endian", False: "ascii"}


def _checked(points, colours) -> tuple[np.ndarray, np.ndarray | None]:
    try:
        xyz = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"must be numbers ({exc})", source="points") from None
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise InputError(f"must have shape (M, 3), got {xyz.shape}", source="points")
    if not np.all(np.isfinite(xyz)):
        raise InputError("contains NaN or infinite values: drop undetermined points first",
                         source="points")
    if colours is None:
        return xyz, None
    rgb = np.asarray(colours)
    if rgb.shape != xyz.shape:
        raise InputError(f"must have shape {xyz.shape} like points, got {rgb.shape}",
                         source="colours")
    if rgb.dtype != np.uint8:
        if np.any((rgb < 0) | (rgb > 255)) or not np.all(np.isfinite(rgb)):
            raise InputError("must be 0..255 (uint8 RGB)", source="colours")
        rgb = rgb.astype(np.uint8)
    return xyz, rgb


def _header(count: int, binary: bool, coloured: bool, comment: str | None) -> str:
    lines = ["ply", f"format {_FORMATS[binary]} 1.0"]
    if comment:
        lines += [f"comment {line}" for line in comment.splitlines()]
    lines += [f"element vertex {count}", "property float x", "property float y",
              "property float z"]
    if coloured:
        lines += ["property uchar red", "property uchar green", "property uchar blue"]
    return "\n".join(lines + ["end_header"]) + "\n"


def write_ply(path: str | os.PathLike, points, *, colours=None, binary: bool = True,
              comment: str | None = "rigcal point cloud, rig frame, metres") -> None:
    """Writes points (M, 3) (metres) with optional colours (M, 3) uint8 RGB as PLY.
    binary=True: binary little-endian float32 + uchar; False: ASCII."""
    xyz, rgb = _checked(points, colours)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if rgb is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    table = np.empty(len(xyz), dtype=fields)
    table["x"], table["y"], table["z"] = xyz.T
    if rgb is not None:
        table["red"], table["green"], table["blue"] = rgb.T
    header = _header(len(xyz), binary, rgb is not None, comment)
    with atomic_writer(path, "wb") as handle:
        handle.write(header.encode("ascii"))
        if binary:
            handle.write(table.tobytes())
        else:
            formats = "%.7g %.7g %.7g" + (" %d %d %d" if rgb is not None else "")
            rows = np.column_stack([xyz] + ([rgb.astype(np.float64)] if rgb is not None else []))
            handle.write("".join((formats % tuple(row)) + "\n" for row in rows).encode("ascii"))


#: The vertex properties write_ply writes, without and with colour.
_PROPERTIES = {False: ["float x", "float y", "float z"],
               True: ["float x", "float y", "float z", "uchar red", "uchar green",
                      "uchar blue"]}


def _ply_header(data: bytes, source: str) -> tuple[bool, int, bool, int]:
    """(binary, vertex count, coloured, header size in bytes) of a PLY as write_ply
    writes it; FileFormatError naming the file and header line otherwise."""
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise FileFormatError("not a PLY file (no 'ply' magic or 'end_header')", source=source)
    try:
        lines = data[:end].decode("ascii").split("\n")
    except UnicodeDecodeError as exc:
        raise FileFormatError("the PLY header is not ASCII", source=source,
                              line=data.count(b"\n", 0, exc.start) + 1) from None
    entries = [(number, line.split()) for number, line in enumerate(lines, start=1)]
    entries = [(number, words) for number, words in entries
               if words and words[0] not in ("ply", "comment", "obj_info")]
    formats = {" ".join(words[1:]): number for number, words in entries
               if words[0] == "format"}
    elements = [(number, words) for number, words in entries if words[0] == "element"]
    properties = [" ".join(words[1:]) for _, words in entries if words[0] == "property"]
    if len(formats) != 1 or set(formats) - {f"{f} 1.0" for f in _FORMATS.values()}:
        raise FileFormatError(f"unsupported format {' / '.join(formats) or '(none)'} (read_ply "
                              "reads binary_little_endian or ascii 1.0)", source=source,
                              line=next(iter(formats.values()), None))
    if len(elements) != 1 or len(elements[0][1]) != 3 or elements[0][1][1] != "vertex" \
            or not (elements[0][1][2].isascii() and elements[0][1][2].isdigit()):
        raise FileFormatError("needs one 'element vertex COUNT' (read_ply reads the point "
                              "clouds write_ply writes)", source=source,
                              line=elements[0][0] if elements else None)
    coloured = len(properties) == len(_PROPERTIES[True])
    if properties != _PROPERTIES[coloured]:
        raise FileFormatError(f"unsupported vertex properties {', '.join(properties)} "
                              f"(read_ply reads {', '.join(_PROPERTIES[True])})",
                              source=source, line=elements[0][0])
    binary = "binary_little_endian 1.0" in formats
    return binary, int(elements[0][1][2]), coloured, end + len(b"end_header\n")


def read_ply(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """Reads a PLY written by write_ply: points (M, 3) float64 and colours (M, 3) uint8
    or None.  (For round-trip tests and quick checks, not a general PLY reader: another
    layout, a truncated body or a non-finite coordinate is a FileFormatError.)"""
    source = str(path)
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read the PLY file: {exc.strerror or exc}",
                         source=source) from None
    binary, count, coloured, start = _ply_header(data, source)
    if binary:
        xyz, rgb = _binary_body(data[start:], count, coloured, source)
    else:
        xyz, rgb = _ascii_body(data, start, count, coloured, source)
    bad = np.flatnonzero(~np.all(np.isfinite(xyz), axis=1))
    if len(bad):
        raise FileFormatError(f"vertex {bad[0]} is not finite ({xyz[bad[0]].tolist()})",
                              source=source)
    return xyz, rgb


def _binary_body(body: bytes, count: int, coloured: bool,
                 source: str) -> tuple[np.ndarray, np.ndarray | None]:
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")] if coloured else []
    dtype = np.dtype(fields)
    if len(body) != count * dtype.itemsize:
        raise FileFormatError(f"has {len(body)} bytes of vertices, {count} vertices need "
                              f"{count * dtype.itemsize} (truncated or damaged)", source=source)
    table = np.frombuffer(body, dtype=dtype, count=count)
    xyz = np.column_stack([table["x"], table["y"], table["z"]]).astype(np.float64)
    rgb = np.column_stack([table["red"], table["green"], table["blue"]]) if coloured else None
    return xyz, rgb


def _ascii_body(data: bytes, start: int, count: int, coloured: bool,
                source: str) -> tuple[np.ndarray, np.ndarray | None]:
    """The vertex rows after the header (recon.table reads them, naming file lines)."""
    names = [p.split()[1] for p in _PROPERTIES[coloured]]
    if count == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8) if coloured else None
    try:
        text = data[start:].decode("ascii")
    except UnicodeDecodeError as exc:
        raise FileFormatError("the ASCII PLY body is not ASCII", source=source,
                              line=data.count(b"\n", 0, start + exc.start) + 1) from None
    table = parse_table(text, names, source=source, what="vertices", header=False,
                        first_line=data.count(b"\n", 0, start) + 1)
    if len(table) != count:
        table.fail(f"has {len(table)} vertex rows, the header {count}")
    xyz = np.array([[table.number(row, c) for c in "xyz"] for row in table])
    rgb = np.array([[table.integer(row, c, maximum=255) for c in names[3:]] for row in table],
                   dtype=np.uint8) if coloured else None
    return xyz, rgb
