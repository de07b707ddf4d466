"""The stratify stage from an image sequence (`rigcal stratify FOLDER`): the tables
of `rigcal stratify TRACKS.vnl` measured instead of written by hand, the
reconstruction, and the tables written out so that a user can correct them and
rerun from them.

    measured = measure(folder, options)        # tracks, segments, directions, structure
    result, used, orthogonal = reconstruct(measured, constraints)
    write_tables(out, used, orthogonal)        # tracks/segments/directions/orthogonal.vnl

Steps (recon.stratified): SIFT tracks of consecutive views and LSD segments
(images.py) -> the projective structure of the tracks (§2) -> segments grouped into
directions with its cameras (vanishing.py) -> unless an orthogonality table is
given: the plane at infinity from the triple of directions (among the 8 strongest)
whose Euclidean frame from zero skew and square pixels (manhattan.py, a stated
assumption) has the squarest cameras; only if no triple is consistent so, the
triple is also taken as orthogonal (a stated Manhattan assumption) -> the pairs of
the triple this frame finds within 2 degrees of orthogonal added, and the frame
refitted with them when its cameras stay as square -> the plane at infinity and the
absolute conic refined together from the square pixels (self_calibration.py).
"""
from __future__ import annotations

import dataclasses
import itertools
import sys
from pathlib import Path
from typing import NamedTuple

import numpy as np

from rigcal.errors import InputError
from rigcal.fileio import atomic_write_text
from rigcal.recon.stratified import images, manhattan, upgrade, vanishing
from rigcal.recon.stratified.pipeline import SceneConstraints, stratify
from rigcal.recon.stratified.projective import (ProjectiveOptions, ProjectiveStructure,
                                                projective_structure)


#: A pair of directions this close to orthogonal (deg) in the square-pixel frame is
#: added as an orthogonal pair (the segments' directions scatter by ~0.2-1 deg).
VERIFY_DEG = 2.0
#: The folder route accepts a triple only when every camera comes out this close to
#: square pixels (|fy/fx - 1| + |skew| in rad): digital cameras are within a fraction
#: of a percent (fountain-P11's fy/fx 1.0017), while on fountain-P11 a triple with a
#: direction 0.06 scene sizes off the plane at infinity passed manhattan.py's 3 % at
#: 1.2 % with camera centres 0.17 m RMS off (17x the known-K result).
MAX_ASPECT_ERROR = 0.01


@dataclasses.dataclass(frozen=True)
class ImageRunOptions:
    """images: ImageOptions (SIFT, LSD); directions: DirectionOptions; projective:
    ProjectiveOptions."""

    images: images.ImageOptions = images.ImageOptions()
    directions: vanishing.DirectionOptions = vanishing.DirectionOptions()
    projective: ProjectiveOptions = ProjectiveOptions()


class Measured(NamedTuple):
    """pixels (V, N, 2) tracks; labels (N,) p0..; lines ImageLines (one space line per
    segment with a direction); line_direction (K,); direction_labels (D,) d0..,
    strongest first; structure ProjectiveStructure; paths (V,) the images."""

    pixels: np.ndarray
    labels: tuple
    lines: upgrade.ImageLines
    line_direction: np.ndarray
    direction_labels: tuple
    structure: ProjectiveStructure
    paths: tuple


def _say(message: str) -> None:
    print(f"rigcal stratify: {message}", file=sys.stderr, flush=True)


def measure(folder, options: ImageRunOptions = ImageRunOptions()) -> Measured:
    """Tracks, segments, the projective structure and the directions of `folder`."""
    sequence = images.read_sequence(folder)
    names = [p.name for p in sequence.paths]
    _say(f"{len(names)} images; SIFT tracks of consecutive views")
    pixels = images.sequence_tracks(sequence.images, options.images, names=names)
    _say(f"{pixels.shape[1]} tracks; projective structure (seed 000 §2, LMedS + bundle "
         f"adjustment)")
    structure = projective_structure(pixels, options=options.projective)
    view, segments = images.sequence_segments(sequence.images, options.images)
    _say(f"{len(segments)} LSD segments; grouping them by point at infinity")
    found = vanishing.group_directions(structure.P, view, segments, options.directions)
    if len(found.V) < 3:
        raise InputError(f"found {len(found.V)} directions of parallel lines in "
                         f"{len(sequence.paths)} images (the plane at infinity needs 3): "
                         f"too few straight edges, or write the tables by hand",
                         source=str(folder))
    keep = found.direction >= 0
    lines = upgrade.ImageLines(view[keep], np.arange(int(keep.sum())), segments[keep])
    labels = tuple(f"p{i}" for i in range(pixels.shape[1]))
    return Measured(pixels, labels, lines, found.direction[keep],
                    tuple(f"d{k}" for k in range(len(found.V))), structure, sequence.paths)


def _axis_pairs() -> np.ndarray:
    return np.array([(0, 1), (0, 2), (1, 2)])


def _subset(measured: Measured, directions) -> Measured:
    """measured with the lines of `directions` only, renumbered in that order."""
    order = {d: k for k, d in enumerate(directions)}
    keep = np.isin(measured.line_direction, list(directions))
    lines = upgrade.ImageLines(measured.lines.view[keep], np.arange(int(keep.sum())),
                               measured.lines.segments[keep])
    return measured._replace(
        lines=lines, line_direction=np.array([order[d] for d in measured.line_direction[keep]]),
        direction_labels=tuple(measured.direction_labels[d] for d in directions))


def _try(measured: Measured, constraints: SceneConstraints, pairs, *,
         self_calibrate: bool = False):
    """(result or None when refused, constraints): stratify on measured's lines, the
    directions 0, 1, 2 as the affine frame's axes, square pixels and `pairs`; the
    triples are compared by their linear frames (self_calibrate False)."""
    c = dataclasses.replace(constraints, lines=measured.lines,
                            line_direction=measured.line_direction,
                            orthogonal=np.asarray(pairs, int).reshape(-1, 2), axes=(0, 1, 2),
                            self_calibrate=self_calibrate)
    try:
        return stratify(measured.pixels, c, structure=measured.structure), c
    except InputError:
        return None, c


def _aspect_error(result) -> float:
    fit = result.orthogonality
    return float(np.max(np.abs(fit.aspect - 1)) + np.max(np.abs(np.radians(fit.skew_deg))))


def best_triple(measured: Measured, constraints: SceneConstraints, *, candidates: int = 8):
    """(directions (3,), result, constraints, manhattan) of the triple among the
    `candidates` strongest directions whose plane at infinity gives the squarest
    pixels: first with the square pixels alone (no orthogonality assumed), then, if
    none is consistent, with the triple taken as orthogonal (Manhattan).  A spurious
    direction (off the plane at infinity) makes the pixels skewed or oblong."""
    count = min(candidates, len(measured.direction_labels))
    for manhattan_axes in (False, True):
        best = None
        for triple in itertools.combinations(range(count), 3):
            result, c = _try(_subset(measured, triple), constraints,
                             _axis_pairs() if manhattan_axes else [])
            if result is not None and (best is None or _aspect_error(result) < best[0]):
                best = (_aspect_error(result), triple, result, c)
        if best is not None and best[0] <= MAX_ASPECT_ERROR:
            return best[1], best[2], best[3], manhattan_axes
    raise InputError(f"no three of the {count} strongest directions give a plane at infinity "
                     f"with square-pixel cameras (within {100 * MAX_ASPECT_ERROR:g} %), with "
                     f"or without taking them as orthogonal: "
                     f"correct the tables (--tables-only), or give anchors", source="images")


def reconstruct(measured: Measured, constraints: SceneConstraints) -> tuple:
    """(StratifiedReconstruction, Measured used (its directions, the triple first),
    orthogonal pairs (Q, 2) used).  constraints: with cameras "square-pixels", no
    anchors and no orthogonal pairs, the route of the module doc (best_triple, then
    the directions on its plane at infinity and the pairs it verifies); otherwise as
    given, on measured's lines."""
    c = dataclasses.replace(constraints, lines=measured.lines,
                            line_direction=measured.line_direction)
    if c.cameras != "square-pixels" or len(c.anchor_tracks) or len(c.orthogonal):
        result = stratify(measured.pixels, c, structure=measured.structure)
        return result, measured, np.asarray(c.orthogonal, int).reshape(-1, 2)
    triple, result, c, assumed = best_triple(measured, c)
    # The plane at infinity stays the triple's: another direction added to it moved
    # it on fountain-P11 (fy/fx 0.98-1.01 after the refit, centres 0.9 m off).
    used = _subset(measured, list(triple))
    pairs = _axis_pairs() if assumed else np.zeros((0, 2), int)
    directions = (result.H_euclidean @ result.infinity.T).T[:, :3]
    verified = manhattan.verified_pairs(directions, tolerance_deg=VERIFY_DEG)
    if len(verified) and not assumed:
        refit, _ = _try(used, constraints, verified)
        # Kept only when its cameras are at least as square (and so within the limit).
        if refit is not None and _aspect_error(refit) <= _aspect_error(result):
            result, pairs = refit, verified
    # Then both strata refined together from the square pixels (self_calibration.py;
    # the linear frame kept, and said in result.notes, if that is undetermined).
    refined, _ = _try(used, constraints, pairs, self_calibrate=constraints.self_calibrate)
    return (refined if refined is not None else result), used, pairs


def write_tables(folder: Path, measured: Measured, orthogonal: np.ndarray) -> dict:
    """tracks.vnl, segments.vnl, directions.vnl, orthogonal.vnl (the formats `rigcal
    stratify TRACKS.vnl` reads; orthogonal.vnl only with pairs) into `folder`,
    atomically.  Returns {name: path}."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    pixels, lines = measured.pixels, measured.lines
    names = ", ".join(p.name for p in measured.paths[:3]) + \
        (", ..." if len(measured.paths) > 3 else "")
    tables = {
        "tracks": ["# view point x y", f"## SIFT tracks of {names} (views in name order)"] + [
            f"{v} {measured.labels[i]} {pixels[v, i, 0]:.3f} {pixels[v, i, 1]:.3f}"
            for v in range(len(pixels)) for i in range(pixels.shape[1])
            if np.isfinite(pixels[v, i, 0])],
        "segments": ["# view line x0 y0 x1 y1", "## LSD segments, one space line each"] + [
            f"{v} l{k} " + " ".join(f"{c:.3f}" for c in s)
            for v, k, s in zip(lines.view, lines.line, lines.segments)],
        "directions": ["# line direction", "## parallel-line sets, strongest first"] + [
            f"l{k} {measured.direction_labels[d]}"
            for k, d in sorted(zip(lines.line, measured.line_direction), key=lambda x: x[1])],
        "orthogonal": ["# direction_a direction_b",
                       "## pairs found within 2 deg of orthogonal (the first three "
                       "directions' only if taken as orthogonal)"] + [
            f"{measured.direction_labels[a]} {measured.direction_labels[b]}"
            for a, b in orthogonal]}
    if not len(orthogonal):
        del tables["orthogonal"]        # an empty table is refused when read back
    paths = {}
    for name, rows in tables.items():
        paths[name] = folder / f"{name}.vnl"
        atomic_write_text(paths[name], "\n".join(rows) + "\n")
    return paths
