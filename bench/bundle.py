"""Synthetic rigs for the bundle adjuster, and its benchmark.

    .venv/bin/python -m bench.bundle            # C=4, M=200, 140 points, opencv5
    .venv/bin/python -m bench.bundle --cameras 2 --positions 50 --covariance
    .venv/bin/python -m bench.bundle --model splined --cameras 2 --positions 60 --mrcal
    .venv/bin/python -m bench.bundle --model splined --cameras 2 --positions 60 --mrcal --timings
    .venv/bin/python -m bench.bundle --model splined --cameras 2 --positions 60 --mrcal --regularized
    .venv/bin/python -m bench.bundle --mrcal --timings \
        --baseline-native /tmp/old/_bundle.cpython-311-x86_64-linux-gnu.so   # A/B in one run

--baseline-native times another build of rigcal.calib._bundle (e.g. an older
commit's calib/native/bundle.cc, compiled as in build/…/build.ninja) on the same
problem in the same process, so that before/after ratios share the machine load;
options the old build does not know are left at its defaults.

--timings prints Ceres' time split summed over every solve of a run (the outlier rounds
and a splined solve's cuts: BundleResult.profile) and, with --mrcal, mrcal's iteration
count (from one more, verbose, untimed run) and the iterations and time rigcal takes to
reach mrcal's final RMS (the smallest max_iterations whose exact RMS is at most mrcal's):
on an unregularized splined problem both solvers stop at their iteration caps (rigcal
100, mrcal 300), so the full-run ratio compares caps as much as solvers.

--regularized adds mrcal's regularization to both (rigcal: calib.regularization's priors at
board_measurements' count, the splined knots' directional; mrcal: do_apply_regularization),
the problem `rigcal calibrate` and mrcal-calibrate-cameras solve by default.

make_synthetic_rig() builds a seeded scene with known truth: a planar grid target
seen by C cameras (camera 0 = rig frame, the others along a baseline, slightly
rotated) at M random positions; observations are the true projections (points
outside the imager dropped: partial visibility), plus optional Gaussian pixel
noise and gross outliers; the start is the truth perturbed by a per-parameter
table.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import importlib.machinery
import importlib.util
import os
from unittest import mock
from typing import NamedTuple, Sequence

import numpy as np

from bench.timing import clock, since
from rigcal.calib.bundle import BundleOptions, BundleProblem, Observations, bundle_adjust
from rigcal.calib.models import model_info, project
from rigcal.calib.poses import Pose, compose, matrix_from_rotvec, transform
from rigcal.calib.splined import CORE

IMAGE_SIZE = (1280, 960)  # width, height (px)

#: True intrinsics per model (px, and the model's own distortion units).
TRUE_INTRINSICS = {
    "pinhole": [900.0, 905.0, 640.0, 480.0],
    "opencv4": [900.0, 905.0, 640.0, 480.0, -0.25, 0.08, 1e-3, -5e-4],
    "opencv5": [900.0, 905.0, 640.0, 480.0, -0.25, 0.08, 1e-3, -5e-4, -0.01],
    # K with skew, then k1 (1/px), k2 (1/px^2) about its own centre (xc, yc) in px.
    "personnaz": [900.0, 905.0, 640.0, 480.0, 0.5, -4e-5, -5e-8, 650.0, 470.0],
}


def _splined_truth(nx: int, ny: int) -> list[float]:
    """A stereographic core (f = 600 px) and a smooth correction on the knots (u units, up
    to 0.01): mrcal's splined model of a lens seen over ~50 degrees by the synthetic rig's
    targets (the knot grid inside the observed field, so that every knot is well observed)."""
    i, j = np.meshgrid(np.arange(nx), np.arange(ny))
    knots = np.stack([0.01 * np.cos(i / 3.0) * np.sin(j / 4.0),
                      0.01 * np.sin(i / 4.0) * np.cos(j / 3.0)], -1)  # (Ny, Nx, 2): j major
    return [600.0, 602.0, 640.0, 480.0, *knots.ravel()]


#: mrcal's LENSMODEL_SPLINED_STEREOGRAPHIC configuration the benchmark uses (issue #22:
#: the 16 x 12 grid of mrcal's own examples).
SPLINED = "splined_stereographic_order=3_Nx=16_Ny=12_fov_x_deg=50"
TRUE_INTRINSICS[SPLINED] = _splined_truth(16, 12)

# Start = truth + perturbation: (relative, absolute) std per parameter name;
# names not listed (distortion) get 30 % relative.
_START_PERTURBATION = {"fx": (0.02, 0.0), "fy": (0.02, 0.0), "cx": (0.0, 5.0),
                       "cy": (0.0, 5.0), "xc": (0.0, 5.0), "yc": (0.0, 5.0), "s": (0.0, 0.3)}
_DEFAULT_PERTURBATION = (0.3, 0.0)
_START_ROTATION_RAD = 0.02  # std of each start pose's rotation error per axis
_START_TRANSLATION_M = 0.01


@dataclasses.dataclass(frozen=True)
class SyntheticRig:
    """A scene with known truth.

    problem                the problem to solve (perturbed start, observed pixels)
    intrinsics             C true arrays (N_c,)
    cam_from_rig           true Pose (C)
    rig_from_target        true Pose (M)
    clean_pixels           (K, 2) exact projections
    injected_outliers      (K,) bool, observations replaced by gross errors
    """

    problem: BundleProblem
    intrinsics: list[np.ndarray]
    cam_from_rig: Pose
    rig_from_target: Pose
    clean_pixels: np.ndarray
    injected_outliers: np.ndarray


def grid_target(rows: int, cols: int, spacing_m: float) -> np.ndarray:
    """(rows*cols, 3) planar grid in the target frame (z = 0), centred, metres."""
    y, x = np.mgrid[0:rows, 0:cols].astype(float)
    points = np.stack([x.ravel(), y.ravel(), np.zeros(rows * cols)], -1) * spacing_m
    return points - points.mean(axis=0) * [1, 1, 0]


def _random_rotations(rng: np.random.Generator, count: int, std_rad: float) -> np.ndarray:
    return matrix_from_rotvec(rng.normal(0.0, std_rad, (count, 3)))


def _rig(num_cameras: int, baseline_m: float) -> Pose:
    """cam_from_rig: camera c at x = c * baseline in the rig frame, yawed a little inwards."""
    rotvecs = np.zeros((num_cameras, 3))
    rotvecs[:, 1] = -0.04 * np.arange(num_cameras)
    rotvecs[:, 0] = 0.01 * np.arange(num_cameras)
    R = matrix_from_rotvec(rotvecs)
    centres = np.stack([baseline_m * np.arange(num_cameras), 0.01 * np.arange(num_cameras),
                        np.zeros(num_cameras)], -1)
    t = -(R @ centres[..., None])[..., 0]  # x_cam = R (x_rig - centre)
    return Pose(R, t)


def _motion(rng: np.random.Generator, num_positions: int, centre_x_m: float) -> Pose:
    """rig_from_target: the target 0.7-1.4 m ahead, tilted up to ~30 deg, spread laterally."""
    R = _random_rotations(rng, num_positions, 0.3) @ matrix_from_rotvec([np.pi, 0.0, 0.0])
    t = np.stack([centre_x_m + rng.uniform(-0.25, 0.25, num_positions),
                  rng.uniform(-0.2, 0.2, num_positions),
                  rng.uniform(0.7, 1.4, num_positions)], -1)
    return Pose(R, t)


def _perturb_intrinsics(rng: np.random.Generator, model: str, truth: np.ndarray) -> np.ndarray:
    names = model_info(model).param_names
    scales = [_START_PERTURBATION.get(name, _DEFAULT_PERTURBATION) for name in names]
    std = np.array([rel * abs(v) + ab for (rel, ab), v in zip(scales, truth)])
    return truth + rng.normal(0.0, 1.0, truth.size) * std


def _perturb_poses(rng: np.random.Generator, poses: Pose, keep_first: bool) -> Pose:
    count = poses.R.shape[0]
    R = _random_rotations(rng, count, _START_ROTATION_RAD) @ poses.R
    t = poses.t + rng.normal(0.0, _START_TRANSLATION_M, (count, 3))
    if keep_first:
        R[0], t[0] = poses.R[0], poses.t[0]
    return Pose(R, t)


def _observe(models, intrinsics, cam_from_rig, rig_from_target, points):
    """All (camera, position, point) whose true projection lies on the imager."""
    cams, positions, point_ids, pixels = [], [], [], []
    width, height = IMAGE_SIZE
    for c, model in enumerate(models):
        R, t = compose(cam_from_rig.R[c], cam_from_rig.t[c], rig_from_target.R, rig_from_target.t)
        in_cam = transform(R[:, None], t[:, None], points[None])  # (M, P, 3)
        uv = project(in_cam, model, intrinsics[c])
        ok = (np.isfinite(uv).all(-1) & (uv[..., 0] >= 0) & (uv[..., 0] <= width - 1)
              & (uv[..., 1] >= 0) & (uv[..., 1] <= height - 1))
        j, i = np.nonzero(ok)
        cams.append(np.full(j.size, c))
        positions.append(j)
        point_ids.append(i)
        pixels.append(uv[j, i])
    return (np.concatenate(cams), np.concatenate(positions), np.concatenate(point_ids),
            np.concatenate(pixels))


def make_synthetic_rig(*, models: Sequence[str], num_positions: int, seed: int,
                       rows: int = 14, cols: int = 10, spacing_m: float = 0.04,
                       baseline_m: float = 0.12, noise_px: float = 0.0,
                       outlier_fraction: float = 0.0, outlier_px: float = 25.0,
                       perturb_motion: bool = True,
                       intrinsics: Sequence[np.ndarray] | None = None) -> SyntheticRig:
    """A seeded synthetic rig; see the module docstring.

    models (C,) names; true intrinsics C arrays (N_c,), default TRUE_INTRINSICS[model].
    """
    rng = np.random.default_rng(seed)
    models = list(models)
    intrinsics = [np.array(TRUE_INTRINSICS[m] if intrinsics is None else intrinsics[c], float)
                  for c, m in enumerate(models)]
    cam_from_rig = _rig(len(models), baseline_m)
    rig_from_target = _motion(rng, num_positions, baseline_m * (len(models) - 1) / 2)
    points = grid_target(rows, cols, spacing_m)
    camera, position, point, clean = _observe(models, intrinsics, cam_from_rig,
                                              rig_from_target, points)
    pixels = clean + rng.normal(0.0, noise_px, clean.shape) if noise_px > 0 else clean.copy()
    outliers = rng.random(camera.size) < outlier_fraction
    directions = rng.normal(size=(int(outliers.sum()), 2))
    pixels[outliers] += outlier_px * directions / np.linalg.norm(directions, axis=1,
                                                                 keepdims=True)
    start = BundleProblem(
        models=models,
        intrinsics=[_perturb_intrinsics(rng, m, p) for m, p in zip(models, intrinsics)],
        cam_from_rig=_perturb_poses(rng, cam_from_rig, keep_first=True),
        rig_from_target=(_perturb_poses(rng, rig_from_target, keep_first=False)
                         if perturb_motion else rig_from_target),
        target_points=points,
        observations=Observations(camera, position, point, pixels))
    return SyntheticRig(start, intrinsics, cam_from_rig, rig_from_target, clean, outliers)


@dataclasses.dataclass(frozen=True)
class PeerSolution:
    """A peer's solution of a SyntheticRig problem, in rigcal's conventions.

    intrinsics C arrays (N_c,); cam_from_rig Pose (C); rig_from_target Pose (M);
    seconds (wall-clock) and cpu_seconds (process CPU time) of the optimization call
    """

    intrinsics: list[np.ndarray]
    cam_from_rig: Pose
    rig_from_target: Pose
    seconds: float
    cpu_seconds: float = float("nan")


def regularized(rig: SyntheticRig) -> SyntheticRig:
    """The rig's problem with mrcal's regularization as rigcal states it."""
    from rigcal.calib.regularization import board_measurements, regularization_priors
    problem = rig.problem
    count = board_measurements(problem.observations, problem.target_points.shape[0])
    priors = regularization_priors(problem.models, [IMAGE_SIZE] * len(problem.models), count)
    return dataclasses.replace(rig, problem=dataclasses.replace(problem,
                                                                intrinsics_priors=priors))


def solve_with_mrcal(rig: SyntheticRig, *, rows: int = 14, cols: int = 10,
                     spacing_m: float = 0.04, hold_core: bool = False) -> PeerSolution:
    """mrcal.optimize on the same observations and start (least squares, no outlier
    rejection; regularized when the problem has intrinsics_priors, unregularized else).  Every camera must have an exact
    mrcal lens model; camera 0 must be the reference (identity), as in rigcal's
    synthetic rigs.  rows/cols/spacing_m: those given to make_synthetic_rig.
    hold_core: fx fy cx cy held (do_optimize_intrinsics_core=False; rigcal:
    fixed_intrinsics=CORE), as both tools solve a splined model's knots.
    """
    import mrcal  # Debian's python3-mrcal; only the benchmark and its test need it

    from rigcal.calib.poses import rotvec_from_matrix
    problem = rig.problem
    lensmodels = {model_info(m).mrcal_lensmodel for m in problem.models}
    if len(lensmodels) != 1 or "" in lensmodels:
        raise ValueError("solve_with_mrcal needs one mrcal-compatible model for all cameras")
    obs = problem.observations
    # mrcal's board: point (row, col) at (col, row) * spacing; rigcal's grid is centred.
    centre = grid_target(rows, cols, spacing_m)[0] * -1.0
    rig_from_board_t = problem.rig_from_target.t - (problem.rig_from_target.R @ centre)
    pairs = np.unique(np.stack([obs.position, obs.camera], -1), axis=0)  # mrcal: frame-major
    board = np.zeros((len(pairs), rows, cols, 3))
    board[..., 2] = -1.0  # missing corners are "outliers" to mrcal
    slot = {tuple(pair): n for n, pair in enumerate(pairs)}
    for k in range(obs.camera.size):
        n = slot[(obs.position[k], obs.camera[k])]
        board[n, obs.point[k] // cols, obs.point[k] % cols] = (*obs.pixels[k], 1.0)
    intrinsics = np.array(problem.intrinsics, float)
    extrinsics = np.concatenate([rotvec_from_matrix(problem.cam_from_rig.R[1:]),
                                 problem.cam_from_rig.t[1:]], -1)
    frames = np.concatenate([rotvec_from_matrix(problem.rig_from_target.R), rig_from_board_t], -1)
    indices = np.stack([pairs[:, 0], pairs[:, 1], pairs[:, 1] - 1], -1).astype(np.int32)
    start = clock()
    mrcal.optimize(intrinsics, extrinsics, frames, None, board, indices, None, None,
                   lensmodels.pop(), imagersizes=np.array([IMAGE_SIZE] * len(problem.models), np.int32),
                   calibration_object_spacing=spacing_m, do_optimize_calobject_warp=False,
                   do_apply_regularization=problem.intrinsics_priors is not None,
                   do_apply_outlier_rejection=False,
                   do_optimize_intrinsics_core=not hold_core)
    seconds, cpu_seconds = since(start)
    R_frames = matrix_from_rotvec(frames[:, :3])
    cam_R = np.concatenate([np.eye(3)[None], matrix_from_rotvec(extrinsics[:, :3])])
    cam_t = np.concatenate([np.zeros((1, 3)), extrinsics[:, 3:]])
    return PeerSolution(list(intrinsics), Pose(cam_R, cam_t),
                        Pose(R_frames, frames[:, 3:] + R_frames @ centre), seconds, cpu_seconds)


def covariance_monte_carlo(rig: SyntheticRig, *, draws: int, noise_px: float,
                           seed: int = 0) -> np.ndarray:
    """Empirical / predicted std of camera 0's intrinsics over `draws` fresh noise draws
    on the same scene (the prediction: the covariance of the first draw).  Returns (N_0,)."""
    rng = np.random.default_rng(seed)
    estimates, predicted = [], None
    for draw in range(draws):
        noisy = rig.clean_pixels + rng.normal(0.0, noise_px, rig.clean_pixels.shape)
        problem = dataclasses.replace(
            rig.problem, observations=dataclasses.replace(rig.problem.observations, pixels=noisy))
        result = bundle_adjust(problem, BundleOptions(compute_covariance=draw == 0))
        predicted = result.intrinsics_std[0] if draw == 0 else predicted
        estimates.append(result.intrinsics[0])
    return np.std(estimates, axis=0, ddof=1) / predicted


class _TolerantOptions:
    """SolveOptions of another build: attributes it lacks are dropped (left at its default)."""

    def __init__(self, native):
        object.__setattr__(self, "native", native)

    def __setattr__(self, name, value):
        if hasattr(self.native, name):
            setattr(self.native, name, value)


class _OtherNative:
    """Another build of rigcal.calib._bundle behind the interface calib/bundle.py uses."""

    def __init__(self, path: str):
        loader = importlib.machinery.ExtensionFileLoader("rigcal.calib._bundle", path)
        spec = importlib.util.spec_from_file_location("rigcal.calib._bundle", path, loader=loader)
        self.module = importlib.util.module_from_spec(spec)
        loader.exec_module(self.module)

    def SolveOptions(self):  # noqa: N802 (the native name)
        return _TolerantOptions(self.module.SolveOptions())

    def solve(self, *args):
        return self.module.solve(*args[:-1], args[-1].native)


@functools.lru_cache(maxsize=None)
def _other_native(path: str) -> _OtherNative:
    return _OtherNative(path)  # loaded once: interleaved runs switch builds many times


@contextlib.contextmanager
def native_build(path: str | None):
    """Within: bundle_adjust runs on the _bundle build at `path` (None: the installed one)."""
    if path is None:
        yield
        return
    from rigcal.calib import bundle
    with mock.patch.object(bundle, "_bundle", _other_native(path)):
        yield


_TIMING_LINES = ("Residual only evaluation", "Jacobian & residual evaluation",
                 "Linear solver  ", "Total")


def ceres_timings(result) -> str:
    """Ceres' time split of the last solve, one line: 'name seconds (calls), ...'."""
    rows = [" ".join(line.split()) for line in result.report.splitlines()
            if line.strip().startswith(_TIMING_LINES) and "SCHUR" not in line
            and "CHOLESKY" not in line and "_QR" not in line]
    return "; ".join(rows)


class Timing(NamedTuple):
    """Best (minimum) wall-clock and CPU seconds over repeats, and the last result."""

    wall: float
    cpu: float
    result: object


def _timed_solve(rig: SyntheticRig, options: BundleOptions, build: str | None):
    """(wall seconds, CPU seconds, result) of one bundle_adjust on `build` (None: installed)."""
    with native_build(build):
        start = clock()
        result = bundle_adjust(rig.problem, options)
        return (*since(start), result)


def time_interleaved(rig: SyntheticRig, options: BundleOptions, repeat: int, *,
                     baseline: str | None = None, with_mrcal: bool = False,
                     hold_core: bool = False) -> dict[str, Timing]:
    """Best wall/CPU seconds of rigcal ("rigcal"), the baseline build ("baseline", when
    given) and mrcal.optimize ("mrcal", when asked), run in turn within each of `repeat`
    rounds so that all three see the same machine load."""
    runs = {"rigcal": lambda: _timed_solve(rig, options, None)}
    if baseline:
        runs["baseline"] = lambda: _timed_solve(rig, options, baseline)
    if with_mrcal:
        def run_mrcal():
            peer = solve_with_mrcal(rig, hold_core=hold_core)
            return peer.seconds, peer.cpu_seconds, peer
        runs["mrcal"] = run_mrcal
    samples: dict[str, list] = {name: [] for name in runs}
    for _ in range(repeat):
        for name, run in runs.items():
            samples[name].append(run())
    return {name: Timing(min(s[0] for s in rows), min(s[1] for s in rows), rows[-1][2])
            for name, rows in samples.items()}


def max_solution_difference(a, b) -> float:
    """Largest |difference| of the intrinsics and the camera/position translations (m)
    of two solutions (BundleResult or PeerSolution) of the same problem."""
    parts = [np.abs(np.asarray(x) - np.asarray(y)).max() for x, y in zip(a.intrinsics, b.intrinsics)]
    for pose in ("cam_from_rig", "rig_from_target"):
        parts.append(np.abs(getattr(a, pose).t - getattr(b, pose).t).max())
        parts.append(np.abs(getattr(a, pose).R - getattr(b, pose).R).max())
    return float(max(parts))


def rms_px(problem: BundleProblem, solution) -> float:
    """RMS pixel error (px per point) of a solution (BundleResult or PeerSolution) over
    the problem's observations, rigcal's projection: two tools' optima on one scale."""
    obs = problem.observations
    R, t = compose(solution.cam_from_rig.R[obs.camera], solution.cam_from_rig.t[obs.camera],
                   solution.rig_from_target.R[obs.position], solution.rig_from_target.t[obs.position])
    in_cam = transform(R, t, problem.target_points[obs.point])
    pixels = np.empty_like(obs.pixels)
    for c, model in enumerate(problem.models):
        seen = obs.camera == c
        pixels[seen] = project(in_cam[seen], model, np.asarray(solution.intrinsics[c], float))
    return float(np.sqrt(np.mean(np.sum((pixels - obs.pixels) ** 2, axis=-1))))


def mrcal_iterations(rig: SyntheticRig, *, hold_core: bool) -> tuple[int, float]:
    """(iterations, final RMS px) of mrcal.optimize on the problem, read from its verbose
    log (libdogleg's per-iteration vnlog rows on stdout/stderr, captured at the fds).
    Its stopping rule (mrcal 2.2's mrcal.c): a step under update_threshold 1e-6 in its
    scaled state, or max_iterations 300; Jt_x_threshold and trustregion_threshold 0."""
    import re
    import sys
    import tempfile

    import mrcal
    optimize = mrcal.optimize
    with tempfile.TemporaryFile() as log, mock.patch.object(
            mrcal, "optimize", functools.partial(optimize, verbose=True)):
        sys.stdout.flush(), sys.stderr.flush()
        saved = [os.dup(1), os.dup(2)]
        try:
            os.dup2(log.fileno(), 1), os.dup2(log.fileno(), 2)
            peer = solve_with_mrcal(rig, hold_core=hold_core)
        finally:
            sys.stdout.flush(), sys.stderr.flush()
            os.dup2(saved[0], 1), os.dup2(saved[1], 2)
            os.close(saved[0]), os.close(saved[1])
        log.seek(0)
        # vnlog rows "iteration step_accepted ...": a rejected step is retried under the
        # same iteration number (libdogleg reuses that iteration's factorization)
        rows = re.findall(rb"^(\d+) [01] ", log.read(), re.M)
    return len(set(rows)), rms_px(rig.problem, peer)


#: Relative RMS within which a solve has reached another's: 5e-7 in RMS is 1e-6 in the cost
#: C = N sigma^2 / 2 of N residuals at the noise, a chi^2 change 2 dC / sigma^2 = 1e-6 N
#: (0.03 on the 60-position splined problem's 33 600), far below what the data tell apart.
RMS_MATCH = 5e-7


def iterations_to_reach(rig: SyntheticRig, options: BundleOptions, rms: float,
                        repeat: int) -> tuple[int, Timing] | None:
    """The fewest Ceres iterations (max_iterations, bisected) after which rigcal's exact RMS
    is <= rms (to RMS_MATCH), and the best time of that solve over `repeat` runs; None if 100 do not."""
    def reaches(n: int) -> bool:
        result = bundle_adjust(rig.problem, dataclasses.replace(options, max_iterations=n))
        return result.rms_px <= rms * (1.0 + RMS_MATCH)
    low, high = 0, options.max_iterations  # reaches(high) checked first; low never reaches
    if not reaches(high):
        return None
    while high - low > 1:
        middle = (low + high) // 2
        low, high = (low, middle) if reaches(middle) else (middle, high)
    short = dataclasses.replace(options, max_iterations=high)
    return high, time_interleaved(rig, short, repeat)["rigcal"]


def print_profile(result) -> None:
    """BundleResult.profile, summed over the run's solves: one line."""
    p = result.profile
    steps = p["successful_steps"] + p["unsuccessful_steps"] - p["solves"]  # less iterations 0
    print(f"  Ceres over {p['solves']} solve(s): {steps} steps ({steps - p['unsuccessful_steps']} "
          f"successful), {p['residual_blocks']} residual blocks, {p['parameter_blocks']} "
          f"parameter blocks; seconds: preprocessor {p['preprocessor']:.3f}, residual "
          f"evaluation {p['residual_evaluation']:.3f}, Jacobian evaluation "
          f"{p['jacobian_evaluation']:.3f}, linear solver {p['linear_solver']:.3f}, total "
          f"{p['total']:.3f} ({1e3 * p['total'] / max(steps, 1):.1f} ms per step)")


def _print_timing(label: str, timing: Timing, reference: Timing | None) -> None:
    ratio = "" if reference is None else (
        f"; {label}/rigcal time: wall {timing.wall / reference.wall:.2f}x, "
        f"CPU {timing.cpu / reference.cpu:.2f}x")
    print(f"{label} seconds: best wall {timing.wall:.3f}, best CPU {timing.cpu:.3f}{ratio}")


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cameras", type=int, default=4)
    parser.add_argument("--positions", type=int, default=200)
    parser.add_argument("--model", default="opencv5", choices=[*sorted(TRUE_INTRINSICS), "splined"],
                        help=f"'splined': {SPLINED}")
    parser.add_argument("--noise-px", type=float, default=0.3)
    parser.add_argument("--covariance", action="store_true")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--mrcal", action="store_true",
                        help="also time mrcal.optimize on the same data and start")
    parser.add_argument("--per-observation", action="store_true",
                        help="one residual block per observation (BundleOptions.group_views=False)")
    parser.add_argument("--timings", action="store_true", help="print Ceres' time split")
    parser.add_argument("--linear-solver", default="auto", help="BundleOptions.linear_solver")
    parser.add_argument("--regularized", action="store_true",
                        help="mrcal's regularization in both solvers (their default problem)")
    parser.add_argument("--baseline-native", metavar="SO", default=None,
                        help="also time this other build of rigcal.calib._bundle (A/B)")
    parser.add_argument("--monte-carlo", type=int, default=0, metavar="DRAWS",
                        help="only check the predicted intrinsics std against DRAWS noise draws")
    args = parser.parse_args(argv)
    args.model = SPLINED if args.model == "splined" else args.model
    rig = make_synthetic_rig(models=[args.model] * args.cameras, num_positions=args.positions,
                             seed=1, noise_px=args.noise_px)
    if args.regularized:
        rig = regularized(rig)
    if args.monte_carlo:
        ratio = covariance_monte_carlo(rig, draws=args.monte_carlo, noise_px=args.noise_px)
        names = model_info(args.model).param_names
        print("empirical / predicted std of camera 0's intrinsics over "
              f"{args.monte_carlo} draws:")
        print("  " + "  ".join(f"{n}={r:.2f}" for n, r in zip(names, ratio)))
        return
    # A splined model's core and knots are nearly redundant (calib/splined.py): both tools
    # hold the core and solve the knots, as rigcal calibrate and mrcal-calibrate-cameras do.
    hold_core = args.model == SPLINED
    options = BundleOptions(compute_covariance=args.covariance, num_threads=args.threads,
                            group_views=not args.per_observation,
                            fixed_intrinsics=CORE if hold_core else None,
                            linear_solver=args.linear_solver)
    timings = time_interleaved(rig, options, args.repeat, baseline=args.baseline_native,
                               with_mrcal=args.mrcal, hold_core=hold_core)
    ours = timings["rigcal"]
    result = ours.result
    print(f"C={args.cameras} M={args.positions} points/position={rig.problem.target_points.shape[0]} "
          f"model={args.model} observations={rig.problem.observations.camera.size} "
          f"free parameters={result.num_free_parameters}")
    print(f"solver={result.linear_solver} iterations={result.iterations} "
          f"termination={result.termination} rms={result.rms_px:.4f} px "
          f"covariance={result.covariance_status}")
    print(f"interleaved over {args.repeat} rounds; load average {os.getloadavg()[0]:.2f}")
    _print_timing("rigcal", ours, None)
    if args.timings:
        print_profile(result)
    if "baseline" in timings:
        base = timings["baseline"]
        _print_timing("baseline", base, ours)
        print(f"  baseline iterations={base.result.iterations}; max |solution difference| "
              f"{max_solution_difference(result, base.result):.2e}")
        if args.timings:
            print(f"  Ceres: {ceres_timings(base.result)}")
    if "mrcal" in timings:
        peer = timings["mrcal"]
        _print_timing("mrcal", peer, ours)
        difference = max(np.abs(a - b).max() for a, b in zip(peer.result.intrinsics, result.intrinsics))
        print(f"  max |intrinsics difference| rigcal vs mrcal {difference:.2e}; RMS px "
              f"rigcal {rms_px(rig.problem, result):.6f}, mrcal {rms_px(rig.problem, peer.result):.6f}")
        if "baseline" in timings:
            base = timings["baseline"]
            print(f"  mrcal/baseline time: wall {peer.wall / base.wall:.2f}x, "
                  f"CPU {peer.cpu / base.cpu:.2f}x")
        if args.timings:
            _print_time_to_mrcal(rig, options, peer, args.repeat, hold_core)


def _print_time_to_mrcal(rig, options, peer: Timing, repeat: int, hold_core: bool) -> None:
    iterations, rms = mrcal_iterations(rig, hold_core=hold_core)
    print(f"  mrcal: {iterations} iterations, {1e3 * peer.cpu / max(iterations, 1):.1f} ms CPU "
          f"per iteration, final RMS {rms:.6f} px")
    reached = iterations_to_reach(rig, options, rms, repeat)
    if reached is None:
        print(f"  rigcal does not reach mrcal's RMS within {options.max_iterations} iterations")
        return
    n, timing = reached
    print(f"  rigcal reaches mrcal's final RMS after {n} iterations (RMS "
          f"{timing.result.rms_px:.6f} px): best wall {timing.wall:.3f}, best CPU "
          f"{timing.cpu:.3f}; mrcal/rigcal time to that RMS: wall {peer.wall / timing.wall:.2f}x, "
          f"CPU {peer.cpu / timing.cpu:.2f}x")


if __name__ == "__main__":
    main()
