"""Timing helpers shared by the benchmarks: wall-clock and CPU seconds, best of repeats.

Wall-clock is time.perf_counter; CPU is time.process_time, the time of every thread of
this process (Ceres uses every core, mrcal one): on a shared machine the CPU figure is the
one to trust, and ratios of two tools timed in one run are fairer than either time alone.
Minimums, not means: the least disturbed run is the closest to the code's own cost.

    start = clock(); ...; spent = since(start)          # Seconds(wall, cpu)
    result, best = best_of(lambda: detect(image), repeats=3)
"""
from __future__ import annotations

import os
import time
from typing import Callable, NamedTuple, TypeVar

Result = TypeVar("Result")


class Seconds(NamedTuple):
    """A duration (or, from clock(), an instant): wall-clock and CPU seconds."""

    wall: float
    cpu: float


def clock() -> Seconds:
    """The current instant, to give to since()."""
    return Seconds(time.perf_counter(), time.process_time())


def since(start: Seconds) -> Seconds:
    """The Seconds spent from `start` (a clock() value) to now."""
    now = clock()
    return Seconds(now.wall - start.wall, now.cpu - start.cpu)


def plus(a: Seconds, b: Seconds) -> Seconds:
    """a + b, field by field (a NamedTuple's own + would concatenate the tuples)."""
    return Seconds(a.wall + b.wall, a.cpu + b.cpu)


def best_of(function: Callable[[], Result], *, repeats: int) -> tuple[Result, Seconds]:
    """(the last result of `function()`, Seconds of the best wall and best CPU time over
    `repeats` runs, each minimum taken on its own)."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    wall = cpu = float("inf")
    result = None
    for _ in range(repeats):
        start = clock()
        result = function()
        spent = since(start)
        wall, cpu = min(wall, spent.wall), min(cpu, spent.cpu)
    return result, Seconds(wall, cpu)


def best_time(function: Callable[[], object], *, repeats: int = 5) -> float:
    """Minimum wall-clock seconds of `function()` over `repeats` runs, after one warm-up
    run (caches, lazy imports and first-touch allocations left out)."""
    function()
    return best_of(function, repeats=repeats)[1].wall


def load_average() -> str:
    """The machine's 1, 5 and 15 minute load averages, e.g. "1.52, 1.10, 0.98", printed
    next to times measured on a shared machine ("unknown" where the system has none)."""
    try:
        return ", ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "unknown"
