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

Triangulation (item 2): points at 1, 5, 20 m along camera 0's grid that camera 1 sees are
projected by the nominal rig; each of the first 100 draws' rigs triangulates those pixels plus
fresh noise (recon.triangulate, cameras 0 and 1), in its own rig frame (the reference
camera's, the frame of the exported covariance); the spread against the covariance
`rigcal reconstruct` gives (pixel noise + result.bundle.covariance), and against its
pixel-noise term alone (how much the calibration adds).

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
from rigcal.calib import poses
from rigcal.calib.bundle import BundleProblem, Observations, bundle_adjust
from rigcal.calib.camera import Camera, CameraRig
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
    return grid_rays_of(result.rig.cameras[camera], step_px)


def grid_rays_of(cam: Camera, step_px: int, *, margin_px: float = 0.0) -> np.ndarray:
    """(G, 3) unit rays of a grid over `cam`'s imager, margin_px in from its edges (finite
    ones only)."""
    grid = imager_grid(cam.image_size, step_px).reshape(-1, 2)
    grid = np.clip(grid, margin_px, np.array(cam.image_size) - 1 - margin_px)
    rays = unproject(grid, cam.model, cam.params)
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


@dataclasses.dataclass(frozen=True)
class TriangulationSpread:
    """Predicted against observed spread of points triangulated by cameras 0 and 1.

    range_m      the points' distance from camera 0
    predicted    (N, 3, 3) m^2, recon.triangulate's covariance (pixel noise + the rig's
                 exported covariance)
    observed     (N, 3, 3) m^2 over the draws (each: a re-solved rig, fresh pixel noise)
    ratio        sqrt(sum tr observed / sum tr predicted)
    point_ratios (N,)
    calibration_share  sum tr(rig term) / sum tr(predicted): how much the calibration adds
    """

    range_m: float
    predicted: np.ndarray
    observed: np.ndarray
    ratio: float
    point_ratios: np.ndarray
    calibration_share: float


def _rig_of(solution: Solution, like: CameraRig) -> CameraRig:
    """`like` with the solution's intrinsics and cam_from_rig."""
    return CameraRig(tuple(dataclasses.replace(
        c, params=solution.intrinsics[k],
        cam_from_rig=poses.Pose(solution.cam_from_rig.R[k], solution.cam_from_rig.t[k]))
        for k, c in enumerate(like.cameras)))


def stereo_points(rig: CameraRig, range_m: float, step_px: int = GRID_STEP_PX) -> np.ndarray:
    """(N, 3) rig-frame points at range_m from camera 0 along a grid of its pixels, those
    camera 1 images inside its imager too (5 px from its edges, as camera 0's grid)."""
    cam0, cam1 = rig.cameras[:2]
    rays = grid_rays_of(cam0, step_px, margin_px=5)
    points = poses.transform(*poses.invert(*cam0.cam_from_rig), range_m * rays)
    q1 = cam1.project_from_rig(points)
    # a margin of 5 px: the pixels' noise must not take them off the imager
    inside = np.all(np.isfinite(q1), axis=1) & np.all(
        (q1 >= 5) & (q1 <= np.array(cam1.image_size) - 6), axis=1)
    return points[inside]


def triangulation_spreads(result: RigCalibration, solutions: Sequence[Solution], *,
                          pixel_sigma_px: float, seed: int,
                          ranges: Sequence[float] = RANGES_M) -> list[TriangulationSpread]:
    """Item 2 of issue #24: the covariance `rigcal reconstruct` gives a point matched in
    cameras 0 and 1 (recon.triangulate: pixel noise + result.bundle.covariance) against
    the spread of the same pixels plus fresh noise triangulated by each re-solved rig
    (points in each rig's own frame, the reference camera's, as the covariance is)."""
    from rigcal.recon.triangulate import point_covariance, triangulate
    rng = np.random.default_rng(seed)
    nominal = result.rig
    rigs = [_rig_of(s, nominal) for s in solutions]
    out = []
    for r in ranges:
        points = stereo_points(nominal, r)
        pixels = np.stack([c.project_from_rig(points) for c in nominal.cameras[:2]])
        observed_views = np.ones(pixels.shape[:2], bool)
        pixel_only = point_covariance(nominal, [0, 1], points, observed_views,
                                      pixel_sigma_px=pixel_sigma_px)
        predicted = point_covariance(nominal, [0, 1], points, observed_views,
                                     pixel_sigma_px=pixel_sigma_px,
                                     rig_covariance=result.bundle.covariance)
        estimates = np.stack([
            triangulate(rig, pixels + rng.normal(0.0, pixel_sigma_px, pixels.shape),
                        cameras=[0, 1]).points for rig in rigs])           # (K, N, 3)
        deviation = estimates - estimates.mean(axis=0)
        observed = np.einsum("kni,knj->nij", deviation, deviation) / (len(rigs) - 1)
        trace_p = np.trace(predicted, axis1=1, axis2=2)
        trace_o = np.trace(observed, axis1=1, axis2=2)
        share = 1 - np.trace(pixel_only, axis1=1, axis2=2).sum() / trace_p.sum()
        out.append(TriangulationSpread(float(r), predicted, observed,
                                       float(np.sqrt(trace_o.sum() / trace_p.sum())),
                                       np.sqrt(trace_o / trace_p), float(share)))
    return out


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


#: Triangulation: pixel noise of the matched points (the detector's; calibration-dominated),
#: and how many of the draws triangulate (each draw: one triangulation per range).
TRIANGULATION_SIGMAS_PX = (0.3, 0.05)
TRIANGULATION_DRAWS = 100


def triangulation_table(draws: int = TRIANGULATION_DRAWS) -> str:
    """The markdown table of item 2: points matched in cameras 0 and 1."""
    lines = [f"Triangulation uncertainty (recon.triangulate: pixel noise + the exported rig "
             f"covariance) vs {draws} re-solved rigs triangulating noisy pixels (sampling "
             f"error ~{1 / math.sqrt(2 * (draws - 1)):.3f})", "",
             "| C | pixel σ (px) | range (m) | points | calibration's share of the variance | "
             "observed / predicted (pooled) | per point: median, 5-95 % | "
             "observed / pixel-only prediction |",
             "|---|---|---|---|---|---|---|---|"]
    for cameras in (2, 4):
        data, result, options = scene_solution(cameras)
        _, solutions = draw_solutions(data, result, options, draws=draws, seed=11)
        for sigma in TRIANGULATION_SIGMAS_PX:
            for t in triangulation_spreads(result, solutions, pixel_sigma_px=sigma, seed=3):
                pixel_only = t.ratio / math.sqrt(1 - t.calibration_share)
                lines.append(f"| {cameras} | {sigma:g} | {t.range_m:g} | {t.point_ratios.size} "
                             f"| {t.calibration_share:.2f} | {t.ratio:.3f} | "
                             f"{np.median(t.point_ratios):.2f}, "
                             f"{np.percentile(t.point_ratios, 5):.2f}-"
                             f"{np.percentile(t.point_ratios, 95):.2f} | {pixel_only:.2f} |")
    return "\n".join(lines)


def bench_all(draws: int = DRAWS) -> str:
    """Both tables: projection (item 1) and triangulation (item 2)."""
    return bench_uncertainty(draws) + "\n\n" + triangulation_table()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--draws", type=int, default=DRAWS, help=f"default {DRAWS}")
    draws = parser.parse_args().draws
    print(bench_uncertainty(draws) + "\n\n" + triangulation_table(min(draws,
                                                                     TRIANGULATION_DRAWS)))


if __name__ == "__main__":
    main()
