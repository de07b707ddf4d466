"""PLY point clouds (Turk 1994; the format MeshLab, CloudCompare and Open3D read):
binary little-endian or ASCII, with per-vertex RGB colour when given.  Written
atomically (rigcal.fileio)."""
from __future__ import annotations

import os

import numpy as np

from rigcal.errors import InputError
from rigcal.fileio import atomic_writer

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


def read_ply(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """Reads a PLY written by write_ply: points (M, 3) float64 and colours (M, 3) uint8
    or None.  (For round-trip tests and quick checks, not a general PLY reader.)"""
    data = open(path, "rb").read()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise InputError("not a PLY file (no 'ply' magic or 'end_header')", source=str(path))
    header = data[:end].decode("ascii").splitlines()
    count = next(int(line.split()[2]) for line in header if line.startswith("element vertex"))
    coloured = any(line.endswith(" red") for line in header)
    body = data[end + len(b"end_header\n"):]
    if "format binary_little_endian 1.0" in header:
        fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")] if coloured else []
        table = np.frombuffer(body, dtype=fields, count=count)
        xyz = np.column_stack([table["x"], table["y"], table["z"]]).astype(np.float64)
        rgb = np.column_stack([table["red"], table["green"], table["blue"]]) if coloured else None
        return xyz, rgb
    rows = np.loadtxt(body.decode("ascii").splitlines(), ndmin=2) if count else \
        np.zeros((0, 6 if coloured else 3))
    return rows[:, :3], rows[:, 3:6].astype(np.uint8) if coloured else None
