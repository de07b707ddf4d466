"""Projection uncertainty (calib.uncertainty, mrcal's definition) against Monte Carlo and
against mrcal.projection_uncertainty, on synthetic rigs of C = 2 and C = 4 cameras (issue #24).

Monte Carlo (a parametric bootstrap of the solve, as mrcal's own test does): the nominal
SLM solution of a bench.rig scene plays the truth; its predicted pixels plus fresh Gaussian
noise (the solve's sigma, per coordinate) are solved again by the same least-squares
problem (rig.uncertainty.rig_problem: priors, inliers) from the nominal state, `draws`
times.  For pixels q of a grid over each imager and a range r, each draw's solution
reprojects the point the nominal camera sees at (q, r) through the frames' mean
(calib.uncertainty.reproject_through); the observed spread of those pixels is compared
with the predicted Var(q):

    ratio = sqrt(sum_q tr S_q / sum_q tr Var(q))        (S_q: the draws' covariance at q)

and per grid point sqrt(tr S_q / tr Var(q)) (its 5-95 % range).  The ratio's own sampling
error is about 1 / sqrt(2 (draws - 1)) (a variance estimated from `draws` samples, one
dominant direction: the worst case), printed with it.

mrcal: the same solution exported with optimization_inputs (app.pipeline.export), mrcal's
projection_uncertainty at the same points and sigma; the largest |rigcal / mrcal - 1|.

    .venv/bin/python -m bench uncertainty
    .venv/bin/python -m bench.uncertainty --draws 100        # quicker, looser
"""
from __future__ import annotations

import argparse
import dataclasses
import math
from typing import Sequence

import numpy as np

from bench import rig as bench_rig
from rigcal.calib.bundle import BundleProblem, Observations, bundle_adjust
from rigcal.calib.models import unproject
from rigcal.calib.uncertainty import (Solution, StateCovariance, projection_uncertainty,
                                      reproject_through, state_covariance)
from rigcal.rig.calibrate import RigCalibration, RigOptions, calibrate_rig
from rigcal.calib.projection_diff import imager_grid
from rigcal.rig.observations import RigObservations
from rigcal.rig.uncertainty import rig_problem

RANGES_M = (1.0, 5.0, 20.0)
DRAWS = 400
POSITIONS = 10
GRID_STEP_PX = 128


@dataclasses.dataclass(frozen=True)
class SpreadComparison:
    """Predicted against observed spread, one camera at one range.

    camera, range_m
    predicted   (G, 2, 2) Var(q) px^2 (calib.uncertainty)
    observed    (G, 2, 2) the draws' sample covariance, px^2
    ratio       sqrt(sum tr observed / sum tr predicted)
    point_ratios (G,) sqrt(tr observed / tr predicted) per grid point
    """

    camera: int
    range_m: float
    predicted: np.ndarray
    observed: np.ndarray
    ratio: float
    point_ratios: np.ndarray


def grid_rays(result: RigCalibration, camera: int, step_px: int) -> np.ndarray:
    """(G, 3) unit rays of a grid over camera `camera`'s imager (finite ones only)."""
    cam = result.rig.cameras[camera]
    rays = unproject(imager_grid(cam.image_size, step_px).reshape(-1, 2), cam.model, cam.params)
    rays = rays[np.all(np.isfinite(rays), axis=1)]
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def _inlier_problem(problem: BundleProblem, result: RigCalibration) -> BundleProblem:
    """`problem` over the result's inliers, starting at the result's state, its pixels the
    ones the solution predicts (observed + residual)."""
    o, keep = problem.observations, ~result.bundle.outliers
    predicted = o.pixels + result.bundle.residuals
    weights = None if o.weights is None else o.weights[keep]
    return dataclasses.replace(
        problem, intrinsics=list(result.bundle.intrinsics),
        cam_from_rig=result.bundle.cam_from_rig, rig_from_target=result.bundle.rig_from_target,
        target_warp=result.bundle.target_warp,
        observations=Observations(o.camera[keep], o.position[keep], o.point[keep],
                                  predicted[keep], weights))


def draw_solutions(data: RigObservations, result: RigCalibration, options: RigOptions, *,
                   draws: int, seed: int) -> tuple[StateCovariance, list[Solution]]:
    """The predicted covariance and `draws` re-solved Solutions under fresh noise."""
    problem, bundle_options = rig_problem(data, result, options)
    covariance = state_covariance(problem, result.bundle, bundle_options)
    nominal = _inlier_problem(problem, result)
    quick = dataclasses.replace(bundle_options, compute_covariance=False,
                                outlier_threshold_px=None)
    o = nominal.observations
    noise_std = covariance.sigma_px / np.sqrt(np.ones(o.camera.size) if o.weights is None
                                              else o.weights)
    rng = np.random.default_rng(seed)
    solutions = []
    for _ in range(draws):
        noisy = o.pixels + rng.normal(size=o.pixels.shape) * noise_std[:, None]
        solved = bundle_adjust(dataclasses.replace(
            nominal, observations=dataclasses.replace(o, pixels=noisy)), quick)
        solutions.append(Solution.of(covariance.solution.models, solved,
                                     covariance.solution.frames))
    return covariance, solutions


def compare_spreads(covariance: StateCovariance, solutions: Sequence[Solution],
                    result: RigCalibration, *, ranges: Sequence[float] = RANGES_M,
                    step_px: int = GRID_STEP_PX) -> list[SpreadComparison]:
    """SpreadComparison of every camera at every range (math.inf: at infinity)."""
    out = []
    for c in range(len(result.rig.cameras)):
        rays = grid_rays(result, c, step_px)
        for r in ranges:
            at_infinity = math.isinf(r)
            points = rays if at_infinity else r * rays
            predicted = projection_uncertainty(points, covariance, c, at_infinity=at_infinity)
            q = np.stack([reproject_through(points, covariance.solution, s, c,
                                            at_infinity=at_infinity) for s in solutions])
            deviation = q - q.mean(axis=0)
            observed = np.einsum("kgi,kgj->gij", deviation, deviation) / (len(solutions) - 1)
            trace_p = np.trace(predicted, axis1=1, axis2=2)
            trace_o = np.trace(observed, axis1=1, axis2=2)
            out.append(SpreadComparison(c, float(r), predicted, observed,
                                        float(np.sqrt(trace_o.sum() / trace_p.sum())),
                                        np.sqrt(trace_o / trace_p)))
    return out


def mrcal_agreement(data: RigObservations, result: RigCalibration, covariance: StateCovariance,
                    *, ranges: Sequence[float] = RANGES_M, step_px: int = GRID_STEP_PX) -> float:
    """max |rigcal / mrcal - 1| of the worst-direction std over every camera's grid and
    range, mrcal.projection_uncertainty on the exported optimization_inputs, same sigma."""
    from rigcal.app.pipeline.export import rig_optimization_inputs
    from rigcal.calib.mrcal_model import load_mrcal
    mrcal = load_mrcal()
    inputs = rig_optimization_inputs(data, result)
    worst = 0.0
    for c in range(len(result.rig.cameras)):
        model = mrcal.cameramodel(optimization_inputs=inputs, icam_intrinsics=c)
        rays = grid_rays(result, c, step_px)
        for r in ranges:
            at_infinity = math.isinf(r)
            points = rays if at_infinity else r * rays
            ours = projection_uncertainty(points, covariance, c, at_infinity=at_infinity,
                                          what="worstdirection-stdev")
            theirs = mrcal.projection_uncertainty(
                points, model, atinfinity=at_infinity, what="worstdirection-stdev",
                observed_pixel_uncertainty=covariance.sigma_px)
            worst = max(worst, float(np.max(np.abs(ours / theirs - 1))))
    return worst


def scene_solution(cameras: int, *, positions: int = POSITIONS, seed: int = 3):
    """(RigObservations, SLM RigCalibration, RigOptions) of a bench.rig scene."""
    data = bench_rig.make_scene(cameras=cameras, positions=positions, seed=seed
                                ).calibration_data()
    options = RigOptions()
    return data, calibrate_rig(data, options), options


def bench_uncertainty(draws: int = DRAWS) -> str:
    """The markdown table: C = 2 and 4, ranges 1, 5, 20 m."""
    lines = [f"Projection uncertainty vs Monte Carlo ({draws} re-solves under fresh noise; "
             f"ratio's sampling error ~{1 / math.sqrt(2 * (draws - 1)):.3f}) and vs mrcal",
             "",
             "| C | M | range (m) | predicted median px | observed median px | "
             "observed / predicted (pooled) | per grid point 5-95 % | vs mrcal max rel diff |",
             "|---|---|---|---|---|---|---|---|"]
    for cameras in (2, 4):
        data, result, options = scene_solution(cameras)
        covariance, solutions = draw_solutions(data, result, options, draws=draws, seed=11)
        against_mrcal = mrcal_agreement(data, result, covariance)
        comparisons = compare_spreads(covariance, solutions, result)
        for r in RANGES_M:
            at = [s for s in comparisons if s.range_m == r]
            rms = [np.sqrt(np.trace(getattr(s, kind), axis1=1, axis2=2) / 2)
                   for s in at for kind in ("predicted", "observed")]
            predicted, observed = np.concatenate(rms[0::2]), np.concatenate(rms[1::2])
            pooled = math.sqrt(sum(np.trace(s.observed, axis1=1, axis2=2).sum() for s in at) /
                               sum(np.trace(s.predicted, axis1=1, axis2=2).sum() for s in at))
            points = np.concatenate([s.point_ratios for s in at])
            lines.append(f"| {cameras} | {POSITIONS} | {r:g} | {np.median(predicted):.3f} | "
                         f"{np.median(observed):.3f} | {pooled:.3f} | "
                         f"{np.percentile(points, 5):.2f}-{np.percentile(points, 95):.2f} | "
                         f"{against_mrcal:.1e} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--draws", type=int, default=DRAWS, help=f"default {DRAWS}")
    print(bench_uncertainty(parser.parse_args().draws))


if __name__ == "__main__":
    main()
