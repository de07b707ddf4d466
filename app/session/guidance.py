"""`rigcal session status`'s capture guidance: from the session's SLM calibration (the
stage's own solve, redone: deterministic), which board pose to take next
(rig.capture_guidance through app.pipeline.guidance)."""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable

from rigcal.app.pipeline.guidance import calibration_guidance, guidance_lines
from rigcal.app.session import stages
from rigcal.app.session.config import read_session
from rigcal.app.session.runner import stage_status
from rigcal.app.session.stages import Context, RunOptions
from rigcal.errors import InputError
from rigcal.rig.calibrate import refine_rig
from rigcal.targets.specs.loader import load_spec


def session_guidance(folder: str | Path, options: RunOptions = RunOptions(), *,
                     say: Callable[[str], None] = lambda message: None) -> list[str]:
    """The guidance's lines, or one line saying why there is none (the SLM stage not up
    to date, or a calibration the uncertainty does not apply to)."""
    ctx = Context(read_session(folder), options, say)
    slm = next(s for s in stages.STAGES if s.name == "SLM")
    state = stage_status(ctx, slm)
    if state.state != "done":
        return [f"capture guidance: after the SLM stage, which is {state.state} "
                f"({state.why}): run `rigcal session run` first"]
    solve = dataclasses.replace(options.calibration, method="SLM")
    try:
        say("capture guidance: re-solving the session's SLM calibration...")
        result = refine_rig(ctx.data(), ctx.initial(), solve)
        spec = load_spec(ctx.config.target_file)
        guidance = calibration_guidance(ctx.data(), result, spec, solve, say=say)
    except InputError as exc:
        return [f"capture guidance: none ({exc})"]
    unit = "m" if spec.length_unit == "m" else "squares"
    return guidance_lines(guidance, result.rig, unit)
