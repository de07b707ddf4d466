"""The bundle adjuster's sparse split of a splined camera (calib/native/bundle_patches.h):
a core block and one block per knot, one residual block per (view, knot patch), points
regrouped when a solve moves them to another patch.  The problem must stay the one the
model defines: the solution is a stationary point of the per-observation automatic-
derivative reference (bundle_configured.h ConfiguredReprojectionError, which projects
every point through its own patch), and it is the same every run."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bench.bundle import IMAGE_SIZE, _splined_truth, make_synthetic_rig
from rigcal.calib import _bundle
from rigcal.calib.bundle import BundleOptions, bundle_adjust
from rigcal.calib.regularization import regularization_priors
from rigcal.calib.splined import CORE


def _pose_block(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(7,) Ceres pose block (qw, qx, qy, qz, t) of R (3, 3), t (3,)."""
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.r_[w, x, y, z, t]


def _knot_gradient(problem, intrinsics, cam_from_rig, rig_from_target) -> np.ndarray:
    """(C, N - 4) J^T r over the knots: the observations' from the autodiff reference,
    view by view, and the priors' (r = scale (x - target): J^T r = scale r)."""
    obs = problem.observations
    gradient = []
    for c in range(len(problem.models)):
        total = np.zeros(len(intrinsics[c]))
        for j in np.unique(obs.position[obs.camera == c]):
            k = np.flatnonzero((obs.camera == c) & (obs.position == j))
            ok, r, (J, _, _) = _bundle.evaluate_view(
                problem.models[c], np.asarray(intrinsics[c], float),
                _pose_block(cam_from_rig.R[c], cam_from_rig.t[c]),
                _pose_block(rig_from_target.R[j], rig_from_target.t[j]),
                problem.target_points[obs.point[k]], obs.pixels[k], np.ones(k.size), True)
            assert ok
            total += J.T @ r
        prior = problem.intrinsics_priors[c]
        np.add.at(total, prior.index,
                  prior.scale ** 2 * (np.asarray(intrinsics[c])[prior.index] - prior.target))
        gradient.append(total[4:])
    return np.array(gradient)


#: bench/bundle.py's splined lens on a coarser grid (knots ~130 px apart, spanning the
#: points 2 cameras see of 8 positions of its 14 x 10 board), with rigcal's light priors
#: (calib/regularization.py: the outer knots are seen by few points): a well-conditioned,
#: fast problem (78 iterations; without the priors, thousands).
MODEL = "splined_stereographic_order=3_Nx=8_Ny=6_fov_x_deg=70"


@pytest.fixture(scope="module")
def splined_rig():
    rig = make_synthetic_rig(models=[MODEL] * 2, num_positions=8, seed=3, noise_px=0.3,
                             intrinsics=[_splined_truth(8, 6)] * 2)
    priors = regularization_priors([MODEL] * 2, [IMAGE_SIZE] * 2,
                                   rig.problem.observations.camera.size)
    return dataclasses.replace(rig, problem=dataclasses.replace(rig.problem,
                                                                intrinsics_priors=priors))


OPTIONS = BundleOptions(fixed_intrinsics=CORE)  # the core held, as calibrate holds it
# The solve stops at |cost change| / cost < 1e-10: at a quadratic minimum the gradient
# left is then a tiny fraction of the start's.  Measured 3e-8 of it; every knot of one
# camera 1e-4 u (0.06 px) away from the solution leaves 4e-3: a minimum of another
# function (wrong knots in a block, a point held in another patch) shows.
GRADIENT_FRACTION = 1e-5


def test_split_solution_is_a_stationary_point_of_the_reference(splined_rig):
    problem = splined_rig.problem
    result = bundle_adjust(problem, OPTIONS)
    assert result.converged and result.rms_px < 0.5   # 0.3 px noise
    start = _knot_gradient(problem, problem.intrinsics, problem.cam_from_rig,
                           problem.rig_from_target)
    final = _knot_gradient(problem, result.intrinsics, result.cam_from_rig,
                           result.rig_from_target)
    assert np.abs(final).max() < GRADIENT_FRACTION * np.abs(start).max()


def test_split_solve_gives_the_same_bits_every_run(splined_rig):
    runs = []
    for run in range(2):
        ballast = [np.empty(int(n)) for n in 1 + np.arange(run * 9) * 17]  # other addresses
        result = bundle_adjust(splined_rig.problem, OPTIONS)
        runs.append(np.concatenate([*result.intrinsics, result.rig_from_target.t.ravel()]))
        del ballast
    np.testing.assert_array_equal(runs[0], runs[1])
