"""`rigcal session run | status`: the stages (rigcal.app.session.stages) in order, each
run only when it is not up to date.

A stage is up to date when its manifest exists and its inputs' hashes, options and the
rigcal version are those recorded and its outputs are intact (their hashes too);
otherwise it reruns.  Every output is written atomically and the manifest last, so an
interrupted run (SIGINT, SIGTERM, kill -9) leaves each stage either finished or to be
redone; detection keeps every image it finished (its per-image cache is by content
hash).  One run at a time holds SESSION/.lock.
"""
from __future__ import annotations

import contextlib
import fcntl
import os
import signal
import time
from pathlib import Path
from typing import Callable, Iterator, NamedTuple

from rigcal.app.session import stages
from rigcal.app.session.config import read_session
from rigcal.app.session.manifests import (StageState, hashes, manifest_path, read_manifest,
                                          staleness, write_manifest)
from rigcal.app.session.stages import Context, RunOptions, Stage
from rigcal.errors import InputError
from rigcal.rig.plausibility import ImplausibleCalibration


class StageOutcome(NamedTuple):
    """name; state "ran" | "up to date" | "skipped" | "refused" (Stage.refusable); detail."""

    name: str
    state: str
    detail: str


def stage_status(ctx: Context, stage: Stage) -> StageState:
    """Whether `stage` is up to date, without running anything."""
    base = ctx.config.folder
    skip = stage.skip(ctx)
    if skip:
        return StageState(stage.name, "skipped", skip)
    try:
        inputs = hashes(stage.inputs(ctx), base)
    except InputError as exc:
        return StageState(stage.name, "to run", str(exc))
    try:
        manifest = read_manifest(manifest_path(ctx.config, stage.name))
    except InputError as exc:
        # A manifest only vouches for finished work: a damaged one means redo the stage.
        return StageState(stage.name, "to run", f"its manifest is unreadable ({exc})")
    why = staleness(manifest, inputs, stage.options(ctx), base)
    return StageState(stage.name, "to run" if why else "done", why or "up to date")


def _run_stage(ctx: Context, stage: Stage) -> StageOutcome:
    base = ctx.config.folder
    state = stage_status(ctx, stage)
    if state.state == "done":
        ctx.say(f"== {stage.name}: up to date")
        return StageOutcome(stage.name, "up to date", "inputs unchanged")
    if state.state == "skipped":
        ctx.say(f"== {stage.name}: skipped: {state.why}")
        return StageOutcome(stage.name, "skipped", state.why)
    ctx.say(f"== {stage.name}: {stage.summary} ({state.why})")
    try:
        outputs = stage.run(ctx)
    except ImplausibleCalibration as exc:
        if not stage.refusable:
            raise
        ctx.say(f"== {stage.name}: refused, the run goes on without it: {exc}")
        # an earlier run's manifest no longer vouches for anything: status says "to run"
        manifest_path(ctx.config, stage.name).unlink(missing_ok=True)
        return StageOutcome(stage.name, "refused", str(exc))
    # Inputs hashed again after the run: detection writes the inputs of later stages,
    # and what the manifest vouches for must be what the stage actually read.
    write_manifest(manifest_path(ctx.config, stage.name), stage.name,
                   options=stage.options(ctx), inputs=hashes(stage.inputs(ctx), base),
                   outputs=hashes(outputs, base))
    _pause_for_tests(stage.name)
    return StageOutcome(stage.name, "ran", f"{len(outputs)} output file(s)")


#: Test hook: `RIGCAL_SESSION_PAUSE_AFTER=<stage>` makes a run wait after that stage's
#: manifest is written, so tests can interrupt it at a known point (a fast stage would
#: otherwise race the signal).  Never set in normal use.
PAUSE_AFTER_ENV = "RIGCAL_SESSION_PAUSE_AFTER"
_PAUSE_S = 60.0


def _pause_for_tests(stage: str) -> None:
    if os.environ.get(PAUSE_AFTER_ENV) == stage:
        time.sleep(_PAUSE_S)


@contextlib.contextmanager
def _session_lock(folder: Path) -> Iterator[None]:
    with open(folder / ".lock", "a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise InputError("another `rigcal session run` is using this session",
                             source=str(folder)) from None
        yield


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM (kill) unwinds like SIGINT, so temporary files are removed."""
    def handler(signum, frame):
        raise KeyboardInterrupt
    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread: leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _remove_temporaries(folder: Path) -> None:
    """Temporary files left by a process killed with SIGKILL (atomic_writer's names)."""
    for sub in ("detections", "results", "report", "export", "manifests"):
        for path in (folder / sub).rglob(".*.tmp"):
            path.unlink(missing_ok=True)


def run_session(folder: str | Path, options: RunOptions = RunOptions(), *,
                say: Callable[[str], None] = print) -> list[StageOutcome]:
    """Runs every stage that is not up to date, in order (see the module docstring).
    A stage's InputError stops the run; finished stages and outputs are kept."""
    config = read_session(folder)
    ctx = Context(config, options, say)
    outcomes = []
    with _session_lock(config.folder), _sigterm_as_interrupt():
        _remove_temporaries(config.folder)
        for stage in stages.STAGES:  # looked up here: tests replace a stage
            outcomes.append(_run_stage(ctx, stage))
            if stage.name == options.stop_after:
                break
    return outcomes


def session_status(folder: str | Path, options: RunOptions = RunOptions()) -> list[StageState]:
    """Each stage's state: "done" or "to run" (and why)."""
    ctx = Context(read_session(folder), options, lambda message: None)
    return [stage_status(ctx, stage) for stage in stages.STAGES]
