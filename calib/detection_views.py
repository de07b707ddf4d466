"""Detection files as calibration views: the one place detected points become pixels.

A detection file (rigcal.targets.detections) records the target it was detected with
(name, kind, SHA-256 of the spec's fields) and point ids of that target.  Turning it into
pixels in another spec's point order is only meaningful for the same target, so every
file's recorded target is compared with the spec given, and every point id must be one
of the spec's: both refusals name the detection file.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from rigcal.errors import InputError
from rigcal.targets.detections import Detections, read_detections, target_info


def check_target(detections: Detections, spec, *, source: str, given: str) -> None:
    """InputError naming `source` (the detection file) unless it was detected with `spec`
    (same name, kind and fields); `given` says where the spec came from, e.g.
    "--target 'chessboard_9x6'"."""
    recorded, expected = detections.target, target_info(spec)
    if recorded == expected:
        return
    if (recorded.name, recorded.kind) == (expected.name, expected.kind):
        raise InputError(
            f"was detected with a target {recorded.name!r} ({recorded.kind}) whose fields "
            f"differ from those of {given} (fields_sha256 {recorded.fields_sha256[:12]}... vs "
            f"{expected.fields_sha256[:12]}...): give the spec the detections were made with",
            source=source)
    raise InputError(
        f"was detected with target {recorded.name!r} ({recorded.kind}), but {given} is "
        f"{expected.name!r} ({expected.kind}): give the target the detections were made with",
        source=source)


def view_pixels(detections: Detections, index_of: dict[int, int], spec_name: str, *,
                source: str) -> np.ndarray:
    """(P, 2) pixels of one detection file in the spec's point order (index_of: point id ->
    row), NaN where the point was not detected; InputError naming `source` for a point id
    the spec does not have."""
    points = detections.points
    pixels = np.full((len(index_of), 2), np.nan)
    for n, point_id in enumerate(points.ids.tolist()):
        row = index_of.get(int(point_id))
        if row is None:
            raise InputError(f"point id {point_id} is not a point of target {spec_name!r} "
                             f"({len(index_of)} points)", source=source,
                             field=f"points[{n}].id")
        pixels[row] = points.pixels[n]
    return pixels


def detection_pixels(detections: Sequence[Detections], spec, *, sources: Sequence[str],
                     given: str) -> np.ndarray:
    """(V, P, 2) pixels of V detection files (sources: their paths) in spec.points() order,
    NaN where a point was not detected.  Each file must have been detected with `spec`
    (check_target; `given` names where the spec came from) and name only its point ids."""
    index_of = {int(i): k for k, i in enumerate(spec.point_ids())}
    name = target_info(spec).name
    pixels = np.full((len(detections), len(index_of), 2), np.nan)
    for v, (d, source) in enumerate(zip(detections, sources, strict=True)):
        check_target(d, spec, source=source, given=given)
        pixels[v] = view_pixels(d, index_of, name, source=source)
    return pixels


def common_image_size(detections: Sequence[Detections], *, source: str) -> tuple[int, int]:
    """The (width, height) every detection file of one camera shares; InputError naming
    `source` (the camera's folder) when they differ or there is none."""
    sizes = sorted({tuple(d.image_size) for d in detections})
    if len(sizes) != 1:
        raise InputError("detections of one camera must share one image size, got "
                         f"{sizes or 'no detection file'}", source=source)
    return sizes[0]


def read_detection_folder(folder: Path) -> list[tuple[Path, Detections]]:
    """(file, Detections) of every detection file (*.json) in one camera's folder, sorted
    by name; InputError naming the folder when it holds none."""
    files = sorted(Path(folder).glob("*.json"))
    if not files:
        raise InputError("holds no detection files (*.json)", source=str(folder))
    return [(path, read_detections(path)) for path in files]
