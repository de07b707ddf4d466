"""Capture guidance (rig.capture_guidance, issue #24 item 4): guided against random board
poses, views needed to reach the same worst-case projection uncertainty.

On the rendered rig preset (`rigcal render --preset personnaz`: two cameras 1 m apart, the
CamCal two-plane target, pixel noise 0.1 px as the render writes it), per seed:

1. The views so far: the preset's first START positions, noisy, calibrated as `rigcal rig`
   does (SLM, defaults).  U0 = the worst-direction 1-sigma projection uncertainty, worst
   over both imagers at the median target distance and at infinity (rig.capture_guidance's
   "worst" metric, the score `rigcal session status` ranks by).
2. The target: U* = TARGET_FRACTION x U0.
3. Views added one at a time until the predicted worst case is <= U* (first order, the
   information of each added view's observations at the current solution):
   - guided:  each time the best-ranked pose of the guidance's grid (3 x 3 regions x 3
              distances x 5 tilts per camera);
   - random (preset): the preset's own next positions (its sampler: 2-3 m, tilts up to
              15 deg, what a session would take without guidance);
   - random (grid): a pose drawn uniformly from the guidance's own grid (same seed).
   Views to reach U* (more than MAX_VIEWS: not reached, counted as MAX_VIEWS + 1).
4. Check by re-solving: the guided views rendered with the truth cameras plus fresh noise,
   the rig calibrated again from START + guided views, its uncertainty computed anew
   (rig.uncertainty) -- what the session would actually have after following the guidance.

    .venv/bin/python -m bench capture_guidance
    .venv/bin/python -m bench.capture_guidance --seeds 2        # quicker
"""
from __future__ import annotations

import argparse
import dataclasses
import math
from typing import Sequence

import numpy as np

from rigcal.calib import poses
from rigcal.calib.models import project
from rigcal.rig import synthetic
from rigcal.rig.calibrate import RigOptions, calibrate_rig
from rigcal.rig.capture_guidance import (GuidanceOptions, add_view, candidate_views,
                                         observed_by, rank_views, rig_state_information,
                                         score, score_grid)
from rigcal.rig.crossval import median_range
from rigcal.rig.observations import from_arrays

PRESET = "personnaz"
SIGMA_PX = 0.1            # rigcal render's default --pixel-noise
START = 3                 # views so far
TARGET_FRACTION = 0.25    # U* = TARGET_FRACTION x U0
MAX_VIEWS = 40            # views added at most
SEEDS = (0, 1, 2, 3, 4)
#: An easier target read off the same sequences (greedy choices do not depend on the target).
HALF_FRACTION = 0.5


@dataclasses.dataclass(frozen=True)
class SeedOutcome:
    """One seed: U0, U* (px), the views each strategy needed (MAX_VIEWS + 1: not reached)
    and the uncertainty the re-solved guided calibration has (px); half: (guided, random
    preset) views to reach HALF_FRACTION x U0 on the same sequences."""

    seed: int
    start_px: float
    target_px: float
    guided: int
    random_preset: int
    random_grid: int
    resolved_px: float
    half: tuple[int, int] = (0, 0)


def observations(scene: synthetic.Scene, R: np.ndarray, t: np.ndarray, *, seed: int):
    """RigObservations of the truth cameras seeing the target at rig_from_target (R (M, 3,
    3), t (M, 3)), each pixel plus N(0, SIGMA_PX) noise, NaN where not seen."""
    rng = np.random.default_rng(seed)
    points = scene.spec.points()
    pixels = np.full((len(scene.cameras), R.shape[0], points.shape[0], 2), np.nan)
    for c, camera in enumerate(scene.cameras):
        for j in range(R.shape[0]):
            R_cam = camera.R_cam_from_rig @ R[j]
            t_cam = camera.R_cam_from_rig @ t[j] + camera.t_cam_from_rig
            exact = project(points @ R_cam.T + t_cam, camera.model, camera.params)
            seen = synthetic.visibility(scene.spec, camera, R_cam, t_cam, exact)
            pixels[c, j, seen] = exact[seen] + SIGMA_PX * rng.standard_normal((seen.sum(), 2))
    return from_arrays(points, pixels, models=[c.model for c in scene.cameras],
                       image_sizes=[c.image_size for c in scene.cameras])


def views_to_reach(scores: Sequence[float], target: float) -> int:
    """1-based index of the first score <= target, MAX_VIEWS + 1 when none is."""
    below = [k for k, s in enumerate(scores) if s <= target]
    return below[0] + 1 if below else MAX_VIEWS + 1


def guided_views(information, views, grid, target: float):
    """(scores after each added view, the views chosen), greedy, until target or MAX_VIEWS."""
    scores, chosen = [], []
    while len(scores) < MAX_VIEWS and (not scores or scores[-1] > target):
        best = rank_views(information, views, grid)[0]
        information = add_view(information, best.view)
        scores.append(best.score_px), chosen.append(best.view)
    return scores, chosen


def sequence_scores(information, views, grid, target: float) -> list[float]:
    """Scores after each of `views` added in order, until target or MAX_VIEWS."""
    scores = []
    for view in views[:MAX_VIEWS]:
        information = add_view(information, view)
        scores.append(score(information, grid))
        if scores[-1] <= target:
            break
    return scores


def run_seed(seed: int, *, options: GuidanceOptions = GuidanceOptions()) -> SeedOutcome:
    scene = synthetic.preset_scene(PRESET, seed=seed, num_positions=START + MAX_VIEWS)
    R, t = scene.R_rig_from_target, scene.t_rig_from_target
    data = observations(scene, R[:START], t[:START], seed=seed)
    rig_options = RigOptions()
    result = calibrate_rig(data, rig_options)
    information = rig_state_information(data, result, rig_options)
    distance = median_range(data, result)
    grid = score_grid(information, result.rig, (distance, math.inf), options.step_px)
    start = score(information, grid)
    target = TARGET_FRACTION * start
    candidates = candidate_views(result.rig, scene.spec, distance, options)

    guided, chosen = guided_views(information, candidates, grid, target)
    preset_views = []
    for j in range(START, START + MAX_VIEWS):          # the preset's next positions
        pose = poses.Pose(R[j], t[j])
        camera, point = observed_by(result.rig, scene.spec, pose,
                                    min_points=options.min_points)
        preset_views.append(dataclasses.replace(candidates[0], rig_from_target=pose,
                                                observed_camera=camera,
                                                observed_point=point))
    preset = sequence_scores(information, preset_views, grid, target)
    rng = np.random.default_rng([seed, 7])
    drawn = [candidates[k] for k in rng.integers(0, len(candidates), MAX_VIEWS)]
    from_grid = sequence_scores(information, drawn, grid, target)

    # Re-solve with the guided views rendered by the truth: what following it gives.
    R_all = np.concatenate([R[:START], [v.rig_from_target.R for v in chosen]])
    t_all = np.concatenate([t[:START], [v.rig_from_target.t for v in chosen]])
    data_all = observations(scene, R_all, t_all, seed=seed + 1000)
    result_all = calibrate_rig(data_all, rig_options)
    information_all = rig_state_information(data_all, result_all, rig_options)
    grid_all = score_grid(information_all, result_all.rig,
                          (median_range(data_all, result_all), math.inf), options.step_px)
    resolved = score(information_all, grid_all)
    return SeedOutcome(seed, start, target, views_to_reach(guided, target),
                       views_to_reach(preset, target), views_to_reach(from_grid, target),
                       resolved, (views_to_reach(guided, HALF_FRACTION * start),
                                  views_to_reach(preset, HALF_FRACTION * start)))


def table(outcomes: Sequence[SeedOutcome]) -> str:
    def count(n: int) -> str:
        return f"> {MAX_VIEWS}" if n > MAX_VIEWS else str(n)

    lines = ["| seed | U0 (px) | U* (px) | guided views | random (preset) views | "
             "random (grid) views | guided / preset | re-solved guided U (px) |",
             "|---|---|---|---|---|---|---|---|"]
    for o in outcomes:
        lines.append(f"| {o.seed} | {o.start_px:.3f} | {o.target_px:.3f} | {count(o.guided)} | "
                     f"{count(o.random_preset)} | {count(o.random_grid)} | "
                     f"{o.guided / o.random_preset:.2f} | {o.resolved_px:.3f} |")
    guided = sum(o.guided for o in outcomes)
    preset = sum(o.random_preset for o in outcomes)
    grid = sum(o.random_grid for o in outcomes)
    lines.append(f"\nOver {len(outcomes)} seeds: guided {guided} views, random (preset) "
                 f"{preset}, random (grid) {grid}: {1 - guided / preset:.0%} fewer than the "
                 f"preset's random poses, {1 - guided / grid:.0%} fewer than random grid poses "
                 f"(counts beyond {MAX_VIEWS} taken as {MAX_VIEWS + 1}: a lower bound). "
                 f"Re-solved: the guided calibration's own U over U* is "
                 f"{min(o.resolved_px / o.target_px for o in outcomes):.2f}–"
                 f"{max(o.resolved_px / o.target_px for o in outcomes):.2f}. To "
                 f"{HALF_FRACTION} x U0 instead: guided {sum(o.half[0] for o in outcomes)} "
                 f"views, random (preset) {sum(o.half[1] for o in outcomes)}.")
    return "\n".join(lines)


def bench_capture_guidance(seeds: Sequence[int] = SEEDS) -> str:
    """The markdown table of `python -m bench capture_guidance`."""
    outcomes = []
    for seed in seeds:
        outcomes.append(run_seed(seed))
        print(f"  seed {seed}: {outcomes[-1]}", flush=True)
    header = (f"Capture guidance on the {PRESET} preset, {START} views so far, pixel noise "
              f"{SIGMA_PX} px; views added to reach U* = {TARGET_FRACTION} x U0 (worst-case "
              f"projection uncertainty over both imagers at the median target distance and "
              f"at infinity)\n\n")
    return header + table(outcomes)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=len(SEEDS), help="seeds 0..N-1")
    args = parser.parse_args(argv)
    print(bench_capture_guidance(tuple(range(args.seeds))))


if __name__ == "__main__":
    main()
