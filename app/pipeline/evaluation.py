"""The evaluate stage (Personnaz & Sturm §4.2, rig.evaluate's protocol).

    EvaluationRequest.split(data)          -> PositionSplit (rig.evaluate.split_observations)
    evaluate(data, split, request)         -> Evaluation
    write_evaluation(evaluation, path)     -> EvaluationFiles (JSON + markdown tables)
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

from rigcal.fileio import atomic_write_json, atomic_write_text
from rigcal.rig.calibrate import METHODS
from rigcal.rig.evaluate import (DEFAULT_HELD_OUT_FRACTION, Evaluation, EvaluationOptions,
                                 PositionSplit, split_observations)
from rigcal.rig.evaluate import evaluate as evaluate_protocol
from rigcal.rig.evaluation_output import evaluation_document, markdown_tables
from rigcal.rig.observations import RigObservations


@dataclasses.dataclass(frozen=True)
class EvaluationRequest:
    """What to evaluate: the split (held_out position indices, else a seeded share
    held_out_fraction of the positions), the sweep (k calibration positions up to
    max_positions, None = as many counts as Personnaz & Sturm's from the first k the
    data supports; `methods` among METHODS) and the target's length unit ("m" or
    "square").  Every calibration runs without covariance."""

    held_out: Sequence[int] | None = None
    held_out_fraction: float = DEFAULT_HELD_OUT_FRACTION
    seed: int = 0
    max_positions: int | None = None
    methods: tuple[str, ...] = METHODS
    length_unit: str = "m"

    def split(self, data: RigObservations) -> PositionSplit:
        """The calibration / held-out split of the positions of `data`."""
        return split_observations(data, held_out=self.held_out,
                                  held_out_fraction=self.held_out_fraction, seed=self.seed)


def evaluate(data: RigObservations, split: PositionSplit, request: EvaluationRequest, *,
             progress: Callable[[str], None] | None = None) -> Evaluation:
    """The evaluate stage: every method for each supported k of `split`, each evaluated
    on the held-out positions; progress(message) once per k.  InputError when nothing
    can be evaluated (rig.evaluate.evaluate)."""
    options = EvaluationOptions(max_positions=request.max_positions, methods=request.methods)
    return evaluate_protocol(data, split, options, length_unit=request.length_unit,
                             progress=progress)


class EvaluationFiles(NamedTuple):
    """evaluation (rigcal-evaluation v1, JSON) and its markdown tables (.md twin)."""

    evaluation: Path
    tables: Path


def write_evaluation(evaluation: Evaluation, path: Path, *, source: str) -> EvaluationFiles:
    """Writes `path` and its .md twin, atomically; `source` names what was evaluated."""
    files = EvaluationFiles(path, path.with_suffix(".md"))
    atomic_write_json(files.evaluation, evaluation_document(evaluation, source=source))
    atomic_write_text(files.tables, markdown_tables(evaluation))
    return files
