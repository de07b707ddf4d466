"""Which numbers k of calibration positions an evaluation can run (rig.evaluate).

Personnaz & Sturm calibrate from the first k = 1..7 calibration positions.  With a
planar target or partial visibility the first few k cannot calibrate the rig: a camera
sees the target at too few of them (a plane needs 3 views per camera), or shares none
with the other cameras, so its pose in the rig is undetermined.  Running those k only
fills a table with failures.  The sweep instead starts at the first k whose positions
pass the same checks INITIAL makes (per-view tasks, co-visibility), found without
solving anything, and records for each smaller k why it was not run.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from rigcal.calib.calibration_inputs import MIN_POINTS_3D_VIEW
from rigcal.errors import InputError
from rigcal.rig.observations import RigObservations
from rigcal.rig.per_view import view_tasks

#: Personnaz & Sturm evaluate 7 counts of calibration positions, k = 1..7 (§4.3); by
#: default the sweep runs as many counts from the first one the data supports.
DEFAULT_NUM_COUNTS = 7


@dataclasses.dataclass(frozen=True)
class Counts:
    """The ks to run, why the smaller ones are not run, and one sentence on the choice.

    ks        ascending; () when no k is supported
    not_run   (k, reason) for every k below ks[0]; when none is supported, for the largest
              DEFAULT_NUM_COUNTS ks considered
    sentence  what was chosen and why, for the user
    """

    ks: tuple[int, ...]
    not_run: tuple[tuple[int, str], ...]
    sentence: str


def unsupported_reason(data: RigObservations, positions: Sequence[int], *,
                       reference_camera: int = 0, max_views: int | None = None) -> str | None:
    """Why `positions` cannot calibrate the rig (INITIAL's own checks, without solving),
    or None: each camera needs the views per-view calibration needs (3 of a plane, or one
    3-D view of MIN_POINTS_3D_VIEW points), and each must share a calibrated position
    with the others, chained to the reference camera."""
    subset = data.subset(positions)
    try:
        tasks, _ = view_tasks(subset, max_views=max_views)
    except InputError as exc:
        return exc.message
    calibrated = np.zeros((subset.num_cameras, subset.num_positions), bool)
    for task in tasks:
        calibrated[task.camera, list(task.positions)] = True
    for c in range(subset.num_cameras):
        if not calibrated[c].any():
            return (f"camera {subset.camera_names[c]!r} has no view of the target that "
                    f"calibrates it alone ({MIN_POINTS_3D_VIEW}+ points off one plane)")
    shared = calibrated.astype(int) @ calibrated.T.astype(int) > 0      # (C, C)
    linked = {reference_camera}
    while True:
        more = {b for a in linked for b in np.flatnonzero(shared[a])} - linked
        if not more:
            break
        linked |= {int(b) for b in more}
    lonely = [subset.camera_names[c] for c in range(subset.num_cameras) if c not in linked]
    if lonely:
        return (f"camera(s) {', '.join(lonely)} share no calibrated position with camera "
                f"{subset.camera_names[reference_camera]!r} (directly or through the others)")
    return None


def counts_to_run(data: RigObservations, calibration: Sequence[int], *,
                  max_positions: int | None = None, reference_camera: int = 0,
                  max_views: int | None = None) -> Counts:
    """The ks of an evaluation over `calibration` (the ordered calibration positions):
    from the first k whose positions calibration[:k] the data supports
    (unsupported_reason), DEFAULT_NUM_COUNTS of them when max_positions is None, else
    up to max_positions; never more than len(calibration)."""
    largest = len(calibration) if max_positions is None else min(max_positions,
                                                                  len(calibration))
    reasons: list[tuple[int, str]] = []
    first = None
    for k in range(1, largest + 1):
        reason = unsupported_reason(data, calibration[:k], reference_camera=reference_camera,
                                    max_views=max_views)
        if reason is None:
            first = k
            break
        reasons.append((k, reason))
    if first is None:
        not_run = tuple(reasons[-DEFAULT_NUM_COUNTS:])   # the largest ks: the closest to work
        sentence = (f"no k up to {largest} of the {len(calibration)} calibration positions "
                    f"can calibrate the rig")
        return Counts((), not_run, sentence)
    not_run = tuple(reasons)
    last = min(first + DEFAULT_NUM_COUNTS - 1, largest) if max_positions is None else largest
    ks = tuple(range(first, last + 1))
    why = (f"from k = {first}, the first count at which every camera can be calibrated "
           f"and linked to the others" if first > 1 else "from k = 1")
    if len(ks) == DEFAULT_NUM_COUNTS and max_positions is None:
        bound = f"{len(ks)} counts, as Personnaz & Sturm's k = 1..{DEFAULT_NUM_COUNTS}"
    elif last == len(calibration):
        bound = f"up to all {last} calibration positions"
    else:
        bound = f"up to max_positions = {last}"
    return Counts(ks, not_run, f"k = {first}..{last}: {why}; {bound}.")
