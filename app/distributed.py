"""Where a session's independent tasks run: inline, a local process pool, or Dask.

Detection (one task per image) and per-view calibration (one task per camera and
position) are embarrassingly parallel.  `run_tasks(function, items, execution=...)`
runs `function(item)` for every item and returns the results in the items' order,
whichever backend ran them, so a session's files do not depend on where it ran:

  inline     jobs = 1, no scheduler: in this process (the reference behaviour)
  processes  jobs = N > 1: a local process pool (CPU-bound Python and Ceres)
  dask       scheduler = "tcp://host:port": a Dask distributed cluster (Debian's
             python3-distributed) for sessions larger than one machine (many rigs,
             1e5 images).  Workers must import the same rigcal and, for detection,
             see the images at the same paths (a shared file system); results come
             back to this process, which alone writes the session's files.

`function` must be a module-level function and items picklable (both travel to
worker processes).  A task's exception propagates to the caller.
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import re
from typing import Callable, Sequence, TypeVar

from rigcal.errors import InputError

Item = TypeVar("Item")
Result = TypeVar("Result")
Progress = Callable[[int, int], None]

#: A Dask scheduler address: protocol://host[:port] (tcp, tls, ucx, ws, wss, inproc).
SCHEDULER_ADDRESS = re.compile(r"^(tcp|tls|ucx|ws|wss|inproc)://[^\s/]+$")
#: Seconds to wait for a Dask scheduler before calling the address wrong.
SCHEDULER_TIMEOUT_S = 10


@dataclasses.dataclass(frozen=True)
class Execution:
    """How to run independent tasks.

    jobs       local worker processes (1 = inline in this process)
    scheduler  Dask scheduler address ("tcp://10.0.0.5:8786"); overrides jobs
    """

    jobs: int = 1
    scheduler: str | None = None

    def __post_init__(self):
        if not isinstance(self.jobs, int) or self.jobs < 1:
            raise InputError(f"must be an integer >= 1, got {self.jobs!r}", source="--jobs")
        if self.scheduler is not None and not SCHEDULER_ADDRESS.match(self.scheduler):
            raise InputError(f"must be a Dask scheduler address such as tcp://127.0.0.1:8786, "
                             f"got {self.scheduler!r}", source="--scheduler")

    @property
    def backend(self) -> str:
        """"dask" | "processes" | "inline"."""
        if self.scheduler is not None:
            return "dask"
        return "processes" if self.jobs > 1 else "inline"


def _run_inline(function, items, execution: Execution, progress: Progress) -> list:
    results = []
    for item in items:
        results.append(function(item))
        progress(len(results), len(items))
    return results


def _run_processes(function, items, execution: Execution, progress: Progress) -> list:
    results: list = [None] * len(items)
    with concurrent.futures.ProcessPoolExecutor(max_workers=execution.jobs) as pool:
        futures = {pool.submit(function, item): k for k, item in enumerate(items)}
        for done, future in enumerate(concurrent.futures.as_completed(futures), 1):
            results[futures[future]] = future.result()
            progress(done, len(items))
    return results


def _dask_client(address: str):
    try:  # Dask: optional, and seconds of start-up that only a --scheduler run needs
        from distributed import Client
    except ImportError:
        raise InputError("needs Dask distributed (Debian package python3-distributed; "
                         "`make setup` installs it)", source="--scheduler") from None
    try:
        return Client(address, timeout=SCHEDULER_TIMEOUT_S, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise InputError(f"cannot reach the Dask scheduler: {exc}", source=address) from None


def _run_dask(function, items, execution: Execution, progress: Progress) -> list:
    from distributed import as_completed  # imported by _dask_client first: see there
    client = _dask_client(execution.scheduler)
    try:
        # pure=False: every item is one task even when two items are equal.
        futures = client.map(function, items, pure=False)
        index = {future.key: k for k, future in enumerate(futures)}
        results: list = [None] * len(items)
        for done, future in enumerate(as_completed(futures, loop=client.loop), 1):
            results[index[future.key]] = future.result()
            progress(done, len(items))
        return results
    finally:
        client.close()


BACKENDS: dict[str, Callable] = {
    "inline": _run_inline,
    "processes": _run_processes,
    "dask": _run_dask,
}


def run_tasks(function: Callable[[Item], Result], items: Sequence[Item], *,
              execution: Execution = Execution(),
              progress: Progress | None = None) -> list[Result]:
    """[function(item) for item in items], run where `execution` says.

    items     sequence of picklable task descriptions (length T)
    progress  called as progress(done, T) after each finished task (any order)
    Returns the T results in the items' order.
    """
    items = list(items)
    if not items:
        return []
    return BACKENDS[execution.backend](function, items, execution,
                                       progress or (lambda done, total: None))
