"""CamCal's 2-D points file `<image>.pt` (CamCal manual §4.3), read and written.

The manual says only that CamCal stores "2D positions of the centers of gravity of the
ellipses" in `<image_file>.pt` after steps a)-d) (edges, chains, ellipses, matching); it gives
no layout.  rigcal defines this one:

    # optional comment lines start with '#'; blank lines are ignored
    x y            one line per target point, in the setup file's circle order
    x y            (point id 0, 1, ..., N-1 of the target spec), decimal numbers

Pixels are in CamCal's convention: the origin is the *corner* of the top-left pixel, so a
pixel centre has half-integer coordinates.  rigcal's convention puts the top-left pixel's
centre at (0, 0); the reader and writer convert (CAMCAL_MINUS_RIGCAL_PX = +0.5 on x and y).
A file holds every point (CamCal matches the whole target before writing): writing a partial
set is refused with the missing ids named.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from rigcal.errors import FileFormatError, InputError
from rigcal.fileio import atomic_write_text, read_text
from rigcal.targets.images import MAX_IMAGE_SIDE

CAMCAL_MINUS_RIGCAL_PX = 0.5
SUFFIX = ".pt"


def parse_camcal_pt(text: str, *, source: str = "<pt>") -> np.ndarray:
    """Text of a `.pt` file -> (N, 2) pixels in rigcal's convention, row i = point id i.

    Raises FileFormatError naming `source` and the line for a line that is not two finite
    numbers within MAX_IMAGE_SIDE px of the origin (no image rigcal reads is larger), and
    for a file without points.
    """
    rows = []
    for number, line in enumerate(text.splitlines(), 1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        fields = stripped.split()
        if len(fields) != 2:
            raise FileFormatError(f"expected 2 numbers 'x y', got {len(fields)} fields",
                                  source=source, line=number)
        try:
            x, y = float(fields[0]), float(fields[1])
        except ValueError:
            raise FileFormatError(f"not a number in {stripped[:60]!r}", source=source,
                                  line=number) from None
        if not (math.isfinite(x) and math.isfinite(y)):
            raise FileFormatError(f"coordinates must be finite, got {stripped[:60]!r}",
                                  source=source, line=number)
        if max(abs(x), abs(y)) > MAX_IMAGE_SIDE:
            raise FileFormatError(f"coordinates beyond {MAX_IMAGE_SIDE} px are in no image, got "
                                  f"{stripped[:60]!r}", source=source, line=number)
        rows.append((x, y))
    if not rows:
        raise FileFormatError("no points in CamCal .pt file", source=source)
    return np.array(rows) - CAMCAL_MINUS_RIGCAL_PX


def read_camcal_pt(path: str | Path) -> np.ndarray:
    """Reads a CamCal `.pt` file -> (N, 2) rigcal pixels, row i = point id i."""
    return parse_camcal_pt(read_text(path, what="CamCal .pt file"), source=str(path))


def format_camcal_pt(ids: np.ndarray, pixels: np.ndarray, *, num_points: int) -> str:
    """`.pt` text for points ids (M,) at rigcal pixels (M, 2) of a target of num_points points.

    Every id 0..num_points-1 must be present exactly once (InputError naming the missing or
    duplicated ids otherwise); lines are written in id order with 4 decimals (1e-4 px).
    """
    ids = np.asarray(ids)
    pixels = np.asarray(pixels, float)
    if ids.ndim != 1 or pixels.shape != (len(ids), 2):
        raise InputError(f"ids (M,) and pixels (M, 2) must match, got {ids.shape} and "
                         f"{pixels.shape}", source="pixels")
    if not np.issubdtype(ids.dtype, np.integer):
        raise InputError(f"ids must be integers, got {ids.dtype}", source="ids")
    if not np.all(np.isfinite(pixels)):
        raise InputError("pixels must be finite", source="pixels")
    if len(np.unique(ids)) != len(ids):
        raise InputError("duplicated point ids", source="ids")
    missing = np.setdiff1d(np.arange(num_points), ids)
    if len(missing):
        shown = ", ".join(map(str, missing[:10])) + (" ..." if len(missing) > 10 else "")
        raise InputError(f"a CamCal .pt file needs all {num_points} points; missing ids "
                         f"{shown}", source="ids")
    extra = ids[(ids < 0) | (ids >= num_points)]
    if len(extra):
        raise InputError(f"ids outside 0..{num_points - 1}: {extra[:10].tolist()}",
                         source="ids")
    ordered = pixels[np.argsort(ids)] + CAMCAL_MINUS_RIGCAL_PX
    lines = ["# CamCal 2-D points (rigcal): x y per point, in target order; origin at the "
             "top-left pixel's corner"]
    lines += [f"{x:.4f} {y:.4f}" for x, y in ordered]
    return "\n".join(lines) + "\n"


def write_camcal_pt(path: str | Path, ids: np.ndarray, pixels: np.ndarray, *,
                    num_points: int) -> None:
    """Writes a `.pt` file atomically (see format_camcal_pt for the arguments and errors)."""
    atomic_write_text(path, format_camcal_pt(ids, pixels, num_points=num_points))
