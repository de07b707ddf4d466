"""BundleResult.profile: Ceres' time split and the cost after every iteration, summed
over every solve of a run (outlier rounds, a splined solve's cuts)."""
from __future__ import annotations

import numpy as np

from bench.bundle import SPLINED, make_synthetic_rig
from rigcal.calib.bundle import BundleOptions, bundle_adjust
from rigcal.calib.splined import CORE


def _check_profile(result) -> None:
    p = result.profile
    # Every solve records its start (iteration 0) and then one entry per iteration.
    assert p["solves"] >= result.rounds
    assert p["cost"].shape == p["seconds"].shape == (result.iterations + p["solves"],)
    # Ceres counts each solve's iteration 0 as a successful step.
    assert p["successful_steps"] + p["unsuccessful_steps"] == result.iterations + p["solves"]
    assert np.all(np.diff(p["seconds"]) >= 0.0)
    assert p["cost"][-1] == result.final_cost  # the same number Ceres reports, not a recompute
    assert p["cost"][0] == result.initial_cost
    phases = sum(p[k] for k in ("preprocessor", "minimizer", "postprocessor"))
    assert 0.0 < phases <= p["total"] * (1 + 1e-9) + 1e-6  # Ceres' total holds its phases


def test_profile_of_one_solve():
    rig = make_synthetic_rig(models=["opencv5"] * 2, num_positions=6, seed=41, noise_px=0.3)
    result = bundle_adjust(rig.problem, BundleOptions())
    assert result.profile["solves"] == 1
    _check_profile(result)
    # LM never accepts an increase: along one solve the cost does not grow.
    assert np.all(np.diff(result.profile["cost"]) <= 0.0)


def test_profile_sums_a_splined_solve_cut_in_several():
    rig = make_synthetic_rig(models=[SPLINED], num_positions=6, seed=42, noise_px=0.3)
    result = bundle_adjust(rig.problem, BundleOptions(fixed_intrinsics=CORE, max_iterations=15))
    _check_profile(result)
    assert result.profile["solves"] > 1  # the perturbed start moves >1 % of points across patches
