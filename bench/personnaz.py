"""Reproduces Personnaz & Sturm §4.3 on the synthetic personnaz preset.

    .venv/bin/python -m bench.personnaz --seeds 5

Per seed: a personnaz scene of 14 positions (their geometry: two cameras 1 ± 0.1 m
apart, the CamCal two-plane target at 2.5 ± 0.5 m), Gaussian pixel noise of
--sigma px per coordinate (0.25 px gives SLM a 0.30 px average reprojection error,
the paper's table at 7 pairs), 7 positions held out and 7 to calibrate from; the
§4.2 protocol (rigcal.rig.evaluate) at k = 7.  Printed per method, averaged over
the seeds: δ (eq. 19) on the noisy held-out pixels — the paper's protocol — and
δ on the exact held-out pixels (the calibration's own error, which only a
synthetic scene can show), next to the paper's ONE 0.51, INITIAL 0.31, SLM 0.19 mm.
"""
from __future__ import annotations

import argparse
import dataclasses
from typing import Sequence

import numpy as np

from rigcal.rig import synthetic
from rigcal.rig.evaluate import (Evaluation, EvaluationOptions, evaluate, held_out_accuracy,
                                 split_positions)
from rigcal.rig.observations import RigObservations, from_arrays

PAPER_DELTA_MM = {"ONE": 0.51, "INITIAL": 0.31, "LM": None, "SLM": 0.19}
PAPER_REPROJECTION_PX = {"ONE": None, "INITIAL": 0.44, "LM": 0.34, "SLM": 0.30}
NUM_POSITIONS, NUM_HELD_OUT, K = 14, 7, 7


@dataclasses.dataclass(frozen=True)
class SeedOutcome:
    """One seed at k = K: per method δ (m) noisy / exact held-out, reprojection ave (px)."""

    seed: int
    delta_m: dict
    exact_delta_m: dict
    reprojection_px: dict


def _observations(scene, pixels) -> RigObservations:
    return from_arrays(scene.spec.points(), np.where(scene.visible[..., None], pixels, np.nan),
                       models=[c.model for c in scene.cameras],
                       image_sizes=[c.image_size for c in scene.cameras])


def run_seed(seed: int, *, sigma_px: float) -> SeedOutcome:
    scene = synthetic.preset_scene("personnaz", seed=seed, num_positions=NUM_POSITIONS)
    noisy = _observations(scene, synthetic.noisy_pixels(scene, sigma_px=sigma_px,
                                                         seed=1000 + seed))
    exact = _observations(scene, scene.pixels)
    split = split_positions(NUM_POSITIONS, held_out=range(NUM_HELD_OUT, NUM_POSITIONS),
                            seed=seed)
    evaluation: Evaluation = evaluate(noisy, split, EvaluationOptions(max_positions=K))
    delta, exact_delta, reprojection = {}, {}, {}
    for method in evaluation.methods:
        row = evaluation.row(method, K)
        if row is None or not row.ok:
            continue
        delta[method] = row.accuracy.delta_m
        exact_delta[method] = held_out_accuracy(row.calibration.rig, exact,
                                                split.held_out).delta_m
        reprojection[method] = row.reprojection_ave_px
    return SeedOutcome(seed, delta, exact_delta, reprojection)


def _mean(outcomes: Sequence[SeedOutcome], field: str, method: str) -> tuple[float, float]:
    """(mean, std of the mean) over the seeds that calibrated."""
    values = np.array([getattr(o, field)[method] for o in outcomes
                       if method in getattr(o, field)])
    if values.size < 2:
        return (float(values.mean()) if values.size else np.nan), np.nan
    return float(values.mean()), float(values.std(ddof=1) / np.sqrt(values.size))


def table(outcomes: Sequence[SeedOutcome], sigma_px: float) -> str:
    lines = [f"personnaz preset, {NUM_POSITIONS} positions ({K} calibrate, {NUM_HELD_OUT} held "
             f"out), pixel noise {sigma_px} px per coordinate, seeds "
             f"{', '.join(str(o.seed) for o in outcomes)}; k = {K} (ONE: 1 position). "
             f"± = std of the mean over seeds.", "",
             "| method | δ (mm), noisy held-out (the protocol) | δ (mm), exact held-out "
             "(calibration error) | reprojection ave. (px) | paper δ (mm) | paper reproj. (px) |",
             "|---|---:|---:|---:|---:|---:|"]
    for method in ("ONE", "INITIAL", "LM", "SLM"):
        d, de = _mean(outcomes, "delta_m", method)
        x, xe = _mean(outcomes, "exact_delta_m", method)
        r, _ = _mean(outcomes, "reprojection_px", method)
        paper = PAPER_DELTA_MM[method]
        reproj = PAPER_REPROJECTION_PX[method]
        lines.append(f"| {method} | {d * 1e3:.3f} ± {de * 1e3:.3f} | {x * 1e3:.3f} ± "
                     f"{xe * 1e3:.3f} | {r:.3f} | {'–' if paper is None else paper} | "
                     f"{'–' if reproj is None else reproj} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=5, help="number of truth seeds (0..n-1)")
    parser.add_argument("--sigma", type=float, default=0.25, help="pixel noise, px")
    args = parser.parse_args(argv)
    outcomes = []
    for seed in range(args.seeds):
        outcomes.append(run_seed(seed, sigma_px=args.sigma))
        o = outcomes[-1]
        print(f"seed {seed}: " + ", ".join(f"{m} {o.delta_m[m] * 1e3:.3f}/"
                                           f"{o.exact_delta_m[m] * 1e3:.3f} mm"
                                           for m in o.delta_m), flush=True)
    print(table(outcomes, args.sigma))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
