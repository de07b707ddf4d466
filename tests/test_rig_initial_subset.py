"""Speed-ups of INITIAL and SLM: per-camera initialisation from a subset of the views (planar
targets), cached visibility; SLM still reaches the same optimum."""
from __future__ import annotations

import numpy as np
import pytest

from bench import rig as bench_rig
from rigcal.errors import InputError
from rigcal.rig.calibrate import RigOptions, initial, refine
from rigcal.rig.per_view import initial_subset


def test_subset_keeps_everything_below_the_cap():
    usable = np.array([[1, 1, 0, 1], [0, 1, 1, 1]], bool)
    assert initial_subset(usable, None).tolist() == [True, True, True, True]
    assert initial_subset(usable, 3).tolist() == [True, True, True, True]
    assert initial_subset(np.array([[1, 0], [1, 0]], bool), 5).tolist() == [True, False]


def test_subset_caps_each_camera_and_prefers_shared_positions():
    rng = np.random.default_rng(7)
    usable = rng.random((4, 300)) < 0.5
    taken = initial_subset(usable, 20)
    per_camera = (usable & taken).sum(axis=1)
    # every camera gets its 20, and not many more (a position is taken for the camera
    # that still needs it; the others seeing it get it too)
    assert np.all(per_camera >= 20) and np.all(per_camera <= 60)
    # shared positions first: the taken ones are seen by more cameras than the rest
    seen_by = usable.sum(axis=0)
    assert seen_by[taken].mean() > seen_by[~taken & usable.any(axis=0)].mean()
    np.testing.assert_array_equal(initial_subset(usable, 20), taken)  # deterministic


def test_subset_gives_every_camera_its_views_when_it_has_few():
    usable = np.zeros((3, 100), bool)
    usable[0] = usable[1] = True
    usable[2, :5] = True  # camera 2 sees 5 positions only
    taken = initial_subset(usable, 10)
    assert (usable[2] & taken).sum() == 5


@pytest.mark.parametrize("max_views", [2, 0, 3.5, "40"])
def test_bad_max_views(max_views):
    data = bench_rig.make_scene(cameras=2, positions=6, seed=2).calibration_data()
    with pytest.raises(InputError) as info:
        initial(data, RigOptions(initial_max_views=max_views))
    assert info.value.source == "initial_max_views"


def test_slm_from_a_subset_initial_reaches_the_same_optimum():
    scene = bench_rig.make_scene(cameras=2, positions=60, seed=8)
    data = scene.calibration_data()
    results = {}
    for max_views in (None, 12):
        options = RigOptions(method="SLM", compute_covariance=False,
                             initial_max_views=max_views)
        start = initial(data, options)
        results[max_views] = refine(data, start, vary_motion=True, options=options)
    full, subset = results[None], results[12]
    assert subset.bundle.converged and full.bundle.converged
    # The same least-squares problem from two starts: the same minimum, to the solver's
    # tolerances (function tolerance 1e-10 relative on the cost).
    assert subset.rms_px == pytest.approx(full.rms_px, rel=1e-8)
    for a, b in zip(subset.rig.cameras, full.rig.cameras):
        np.testing.assert_allclose(a.params, b.params, rtol=1e-5, atol=1e-8)


def test_visibility_is_cached_and_read_only():
    data = bench_rig.make_scene(cameras=2, positions=4, seed=2).calibration_data()
    assert data.seen is data.seen and data.usable_views is data.usable_views
    for array in (data.seen, data.usable_views, data.pixels):
        with pytest.raises(ValueError):
            array[0, 0] = 0


def test_uncompressed_view_blocks_reach_the_same_optimum():
    # compress_views only changes how a view's rows reach Ceres (R of the QR of [J r]
    # instead of J itself, same normal equations): the same steps and minimum.
    from rigcal.calib.bundle import BundleOptions, BundleProblem, bundle_adjust

    data = bench_rig.make_scene(cameras=2, positions=8, seed=9).calibration_data()
    start = initial(data, RigOptions())
    problem = BundleProblem(
        list(data.models), [c.params for c in start.rig.cameras],
        (np.array([c.cam_from_rig.R for c in start.rig.cameras]),
         np.array([c.cam_from_rig.t for c in start.rig.cameras])),
        tuple(start.rig_from_target), data.target_points, data.as_bundle_observations())
    compressed, plain = (bundle_adjust(problem, BundleOptions(compress_views=flag))
                         for flag in (True, False))
    assert compressed.rms_px == pytest.approx(plain.rms_px, rel=1e-9)
    for a, b in zip(compressed.intrinsics, plain.intrinsics):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9)
