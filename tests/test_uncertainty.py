"""Projection uncertainty (calib.uncertainty, rig.uncertainty): the state covariance against
the solver's own, the projection against mrcal.projection_uncertainty on the same problem,
and the prediction against a Monte Carlo of re-solves (bench.uncertainty)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from bench import uncertainty as bench_uncertainty
from rigcal.calib.bundle import POSE_TANGENT_NAMES
from rigcal.calib.models import model_info
from rigcal.calib.uncertainty import projection_uncertainty, worst_direction_stdev
from rigcal.errors import InputError
from rigcal.rig.calibrate import RigOptions, calibrate_rig
from rigcal.rig.uncertainty import (parse_ranges, rig_state_covariance, uncertainty_maps)

DRAWS = 120


@pytest.fixture(scope="module")
def solved():
    return bench_uncertainty.scene_solution(2)


@pytest.fixture(scope="module")
def covariance(solved):
    data, result, options = solved
    return rig_state_covariance(data, result, options)


def _camera_rows(covariance, labels, rig):
    """The rows of covariance.matrix of calib.bundle's ParameterLabels."""
    rows = []
    for label in labels:
        if label.block == "intrinsics":
            names = model_info(rig.cameras[label.index].model).param_names
            rows.append(covariance.intrinsics_columns[label.index][names.index(label.name)])
        else:
            rows.append(covariance.cam_from_rig_columns[label.index][
                POSE_TANGENT_NAMES.index(label.name)])
    return rows


def test_state_covariance_is_the_solvers_without_priors(solved):
    # Without priors Var(b) = sigma^2 (J^T J)^-1 is what Ceres' covariance computes from its
    # own Jacobian; the camera block (motion marginalized) must agree to round-off of a
    # well-conditioned 80x80 inverse (1e-8 relative, the cond ~1e6 of J^T J times 1e-16 x 100).
    data, _, _ = solved
    options = RigOptions(regularize=False)
    result = calibrate_rig(data, options)
    covariance = rig_state_covariance(data, result, options)
    exported = result.bundle.covariance
    rows = _camera_rows(covariance, exported.labels, result.rig)
    ours = covariance.matrix[np.ix_(rows, rows)]
    scale = np.sqrt(np.outer(np.diag(exported.matrix), np.diag(exported.matrix)))
    assert np.max(np.abs(ours - exported.matrix) / scale) < 1e-8


def test_projection_uncertainty_is_mrcals(solved, covariance):
    # The same problem (exported optimization_inputs, regularization included) and the same
    # sigma: both evaluate one formula in double precision, so 1e-6 relative is round-off
    # with a wide margin (measured 1e-11), and any modelling difference (a frame left out of
    # the mean, a missing prior, a translation at infinity) is > 1e-3.
    data, result, _ = solved
    pytest.importorskip("mrcal")
    assert bench_uncertainty.mrcal_agreement(data, result, covariance,
                                             ranges=(1.0, 20.0, math.inf)) < 1e-6


@pytest.fixture(scope="module")
def draws(solved):
    data, result, options = solved
    return bench_uncertainty.draw_solutions(data, result, options, draws=DRAWS, seed=5)


def test_prediction_matches_monte_carlo(solved, draws):
    # A variance estimated from N draws has a relative std <= sqrt(2 / (N - 1)) (one
    # dominant direction), so the pooled std ratio has std <= 1 / sqrt(2 (N - 1)) = 0.065
    # for N = 120: a band of 3.5 of those, [0.77, 1.23], fails falsely < 1e-3 of the time
    # and rejects a covariance 2x off in variance (ratio 0.71, checked below).
    _, result, _ = solved
    covariance, solutions = draws
    band = 3.5 / math.sqrt(2 * (DRAWS - 1))
    comparisons = bench_uncertainty.compare_spreads(covariance, solutions, result,
                                                    ranges=(1.0, 20.0))
    for c in comparisons:
        assert abs(c.ratio - 1) < band, (c.camera, c.range_m, c.ratio)
    doubled = dataclasses.replace(covariance, matrix=2 * covariance.matrix)
    wrong = bench_uncertainty.compare_spreads(doubled, solutions, result, ranges=(20.0,))
    assert all(abs(c.ratio - 1) > band for c in wrong)


def test_triangulation_uncertainty_matches_monte_carlo(solved, draws):
    # Issue #24 item 2: recon.triangulate's covariance (pixel noise + the exported rig
    # covariance) against 40 re-solved rigs triangulating the same pixels plus fresh noise.
    # At 0.05 px of pixel noise the calibration is most of the variance (its share is
    # checked), so leaving it out is a ratio ~2; the band, 3.5 / sqrt(2 (40 - 1)) = 0.40 as
    # in the projection test, keeps the right covariance and rejects the pixel-only one.
    _, result, _ = solved
    _, solutions = draws
    (spread,) = bench_uncertainty.triangulation_spreads(result, solutions[:40],
                                                        pixel_sigma_px=0.05, seed=7,
                                                        ranges=(5.0,))
    band = 3.5 / math.sqrt(2 * (40 - 1))
    assert spread.calibration_share > 0.5
    assert abs(spread.ratio - 1) < band, spread.ratio
    pixel_only = spread.ratio / math.sqrt(1 - spread.calibration_share)
    assert abs(pixel_only - 1) > band


def test_infinity_is_the_limit_of_far_points(solved, covariance):
    # At 1e6 m the translations move a pixel by ~1e-6 of what the rotations do: the
    # worst-direction std must equal the at-infinity one to ~1e-5 relative.
    _, result, _ = solved
    rays = bench_uncertainty.grid_rays(result, 1, 256)
    far = projection_uncertainty(1e6 * rays, covariance, 1, what="worstdirection-stdev")
    infinite = projection_uncertainty(rays, covariance, 1, at_infinity=True,
                                      what="worstdirection-stdev")
    assert np.allclose(far, infinite, rtol=1e-5)
    near = projection_uncertainty(0.5 * rays, covariance, 1, what="worstdirection-stdev")
    assert not np.allclose(near, infinite, rtol=0.05)     # range matters up close


def test_shapes_and_what(covariance):
    points = np.tile([0.1, -0.05, 3.0], (4, 5, 1))
    var_q = projection_uncertainty(points, covariance, 0)
    assert var_q.shape == (4, 5, 2, 2)
    worst = projection_uncertainty(points, covariance, 0, what="worstdirection-stdev")
    rms = projection_uncertainty(points, covariance, 0, what="rms-stdev")
    assert worst.shape == rms.shape == (4, 5)
    assert np.allclose(worst, worst_direction_stdev(var_q))
    assert np.all(worst >= rms)       # the major semi-axis bounds the RMS of both


def test_maps_per_camera_and_range(solved, covariance):
    _, result, _ = solved
    maps = uncertainty_maps(covariance, result.rig, (1.0, math.inf), step_px=256)
    assert [(m.camera_index, m.range_m) for m in maps] == [(0, 1.0), (0, math.inf),
                                                           (1, 1.0), (1, math.inf)]
    for m in maps:
        assert m.std_px.shape == m.grid_px.shape[:2]
        assert 0 < m.centre_px <= m.median_px * 3 and m.median_px <= m.worst_px


@pytest.mark.parametrize("text, value", [("1,5,20", (1.0, 5.0, 20.0)),
                                         ("2, inf", (2.0, math.inf))])
def test_parse_ranges(text, value):
    assert parse_ranges(text) == value


@pytest.mark.parametrize("text", ["", "1,,2", "0", "-1", "nan", "five"])
def test_parse_ranges_refuses(text):
    with pytest.raises(InputError, match="--range"):
        parse_ranges(text)


@pytest.mark.parametrize("kwargs, source", [
    (dict(what="variance"), "what"), (dict(camera=2), "camera"), (dict(camera=True), "camera"),
    (dict(points_in_cam=np.zeros((3, 2))), "points_in_cam"),
    (dict(points_in_cam=np.full(3, np.nan)), "points_in_cam")])
def test_bad_arguments(covariance, kwargs, source):
    arguments = dict(points_in_cam=np.array([0.0, 0.0, 1.0]), covariance=covariance, camera=0)
    arguments.update(kwargs)
    with pytest.raises(InputError) as error:
        projection_uncertainty(**arguments)
    assert error.value.source == source


def test_refuses_what_it_cannot_propagate(solved):
    data, result, options = solved
    with pytest.raises(InputError, match="loss"):
        rig_state_covariance(data, result, dataclasses.replace(options, loss="huber"))
    with pytest.raises(InputError, match="INITIAL"):
        rig_state_covariance(data, dataclasses.replace(result, method="INITIAL"), options)
    with pytest.raises(InputError, match="observed_pixel_uncertainty"):
        rig_state_covariance(data, result, options, observed_pixel_uncertainty=0.0)


def test_a_fisheye_rig_beyond_90_degrees():
    # kannala_brandt lenses of 190 degrees (the fisheye_stereo preset): the same exact
    # agreement with Ceres' covariance (its Jacobians are the registry's, as ours), and the
    # map reaches rays beyond 90 degrees from the axis, finite there.
    from rigcal.rig import synthetic
    from rigcal.rig.observations import from_arrays
    from rigcal.calib.models import unproject
    scene = synthetic.preset_scene("fisheye_stereo", seed=1, num_positions=12)
    pixels = synthetic.noisy_pixels(scene, sigma_px=0.2, seed=2)
    data = from_arrays(scene.spec.points(), np.where(scene.visible[..., None], pixels, np.nan),
                       models=[c.model for c in scene.cameras],
                       image_sizes=[c.image_size for c in scene.cameras])
    options = RigOptions(regularize=False)
    result = calibrate_rig(data, options)
    covariance = rig_state_covariance(data, result, options)
    exported = result.bundle.covariance
    rows = _camera_rows(covariance, exported.labels, result.rig)
    scale = np.sqrt(np.outer(np.diag(exported.matrix), np.diag(exported.matrix)))
    assert np.max(np.abs(covariance.matrix[np.ix_(rows, rows)] - exported.matrix) / scale) < 1e-8
    (m,) = uncertainty_maps(covariance, result.rig, (math.inf,), cameras=[0], step_px=64)
    camera = result.rig.cameras[0]
    rays = unproject(m.grid_px, camera.model, camera.params)
    behind = rays[..., 2] < 0
    assert behind.any() and np.all(np.isfinite(m.std_px[behind]))


def test_chunked_information_is_the_same(solved, covariance, monkeypatch):
    # J^T J summed over chunks of observations is the same sum: equal to round-off.
    from rigcal.calib import uncertainty
    data, result, options = solved
    monkeypatch.setattr(uncertainty, "_CHUNK_OBSERVATIONS", 97)
    chunked = rig_state_covariance(data, result, options)
    np.testing.assert_allclose(chunked.matrix, covariance.matrix, rtol=1e-9,
                               atol=1e-12 * np.abs(covariance.matrix).max())


def test_priors_of_fixed_parameters_leave_no_row_shared(solved):
    # One prior residual per regularized parameter, each its own row: a fixed parameter's
    # prior drops out (constant), and the next camera's rows must not land on its row.
    from rigcal.calib import uncertainty
    from rigcal.calib.bundle_checks import check_problem
    from rigcal.rig.uncertainty import rig_problem
    data, result, options = solved
    problem, bundle_options = rig_problem(data, result, options)
    checked = check_problem(problem, bundle_options)
    fixed = [mask.copy() for mask in checked.fixed]
    fixed[0][checked.priors[0].index[0]] = True
    checked = checked._replace(fixed=fixed)
    layout = uncertainty._columns(checked, bundle_options, np.arange(data.num_positions))
    J_p = uncertainty._prior_jacobian(checked, layout).toarray()
    assert J_p.shape[0] == sum(p.size for p in checked.priors)
    assert np.all(np.count_nonzero(J_p, axis=1) <= 1)
    assert np.count_nonzero(J_p) == J_p.shape[0] - 1
