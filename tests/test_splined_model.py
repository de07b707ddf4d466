"""mrcal's splined stereographic model in the registry: identical to mrcal.project
(pixels and gradients) over the knots' field and past it, for both orders and
non-square grids; its names (rigcal's, mrcal's, short ones); unprojection.  The
registry-wide checks (central differences, round trips, NaN outside the domain) run on
the registry's examples in test_models.py."""
from __future__ import annotations

import mrcal
import numpy as np
import pytest

import model_fields
from rigcal import calib
from rigcal.calib.models import configured_name
from rigcal.errors import InputError

# Same formula in double precision (test_models.PEER_PX); gradients relative to each
# column's largest entry.
PEER_PX = 1e-9
PEER_GRADIENT_REL = 1e-9

CONFIGS = [dict(order=3, Nx=16, Ny=12, fov_x_deg=100), dict(order=2, Nx=11, Ny=8, fov_x_deg=170),
           dict(order=3, Nx=30, Ny=20, fov_x_deg=200), dict(order=2, Nx=3, Ny=3, fov_x_deg=60)]


def _name(config) -> str:
    return configured_name("splined_stereographic", config)


def _params(info, rng) -> np.ndarray:
    core = [300 + 20 * rng.random(), 295 + 20 * rng.random(), 320 + 5 * rng.random(),
            240 + 5 * rng.random()]
    return np.concatenate([core, rng.uniform(-0.02, 0.02, info.num_params - 4)])


def _points(config, rng, n: int, beyond: float = 1.0) -> np.ndarray:
    """(n, 3) points whose u lies in `beyond` x the knots' rectangle, at 0.5-4 m."""
    ux_max, uy_max = model_fields.splined_field_u(config)
    u = rng.uniform(-1, 1, (n, 2)) * [ux_max, uy_max] * beyond
    rays = np.concatenate([u, (1 - 0.25 * np.sum(u**2, axis=1))[:, None]], axis=1)
    return rays / np.linalg.norm(rays, axis=1, keepdims=True) * rng.uniform(0.5, 4, (n, 1))


@pytest.mark.parametrize("config", CONFIGS, ids=_name)
@pytest.mark.parametrize("beyond", [1.0, 1.5])
def test_is_mrcal_project_pixels_and_gradients(config, beyond, rng):
    """beyond 1.5: the outer patches extrapolated, as mrcal does."""
    info = calib.model_info(_name(config))
    params = _params(info, rng)
    points = _points(config, rng, 400, beyond)
    ours = calib.project(points, info.name, params, get_gradients=True)
    theirs, dq_dpoints, dq_dparams = mrcal.project(points, info.mrcal_lensmodel, params,
                                                   get_gradients=True)
    assert np.max(np.abs(ours.pixels - theirs)) < PEER_PX * max(1.0, np.abs(theirs).max() / 1e3)
    for mine, reference in ((ours.dpixels_dpoints, dq_dpoints),
                            (ours.dpixels_dparams, dq_dparams)):
        scale = np.abs(reference).max(axis=(0, 1), keepdims=True) + 1e-300
        assert np.max(np.abs(mine - reference) / scale) < PEER_GRADIENT_REL


@pytest.mark.parametrize("config", CONFIGS[:2], ids=_name)
def test_unprojects_the_knots_field_to_the_ray(config, rng):
    info = calib.model_info(_name(config))
    params = _params(info, rng)
    points = _points(config, rng, 300)
    rays = calib.unproject(calib.project(points, info.name, params), info.name, params)
    assert np.max(np.abs(rays - points / np.linalg.norm(points, axis=1, keepdims=True))) < 1e-9


def test_the_parameters_are_mrcals_knot_order(rng):
    """Knot (i, j)'s values are parameters 4 + 2 (j Nx + i) (+1 for duy): a bump of dux at
    knot (i, j) moves u only along x, most at that knot's u (mrcal.knots_for_splined_models)."""
    config = dict(order=3, Nx=9, Ny=7, fov_x_deg=120)
    info = calib.model_info(_name(config))
    ux, uy = mrcal.knots_for_splined_models(info.mrcal_lensmodel)
    i, j = 5, 3   # an inner knot: the clamped outer patches weigh no knot as much
    params = np.zeros(info.num_params)
    params[:4] = [1, 1, 0, 0]
    params[info.param_names.index(f"dux_{i}_{j}")] = 1e-3
    assert info.param_names.index(f"dux_{i}_{j}") == 4 + 2 * (j * 9 + i)
    u = np.stack(np.meshgrid(ux, uy), axis=-1).reshape(-1, 2)
    rays = np.concatenate([u, (1 - 0.25 * np.sum(u**2, axis=1))[:, None]], axis=1)
    moved = calib.project(rays, info.name, params) - u
    assert np.abs(moved[:, 1]).max() < 1e-15
    assert np.argmax(moved[:, 0]) == j * 9 + i
    assert moved[j * 9 + i, 0] == pytest.approx(1e-3 * (4 / 6) ** 2, rel=1e-12)  # cubic B-spline


def test_names_rigcal_mrcal_and_short():
    full = "splined_stereographic_order=3_Nx=16_Ny=12_fov_x_deg=100"
    assert calib.model_info(full).name == full
    assert calib.model_info("LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=16_Ny=12_fov_x_deg=100"
                            ).name == full
    assert calib.model_info("splined_stereographic_fov_x_deg=100").name == full  # defaults
    assert calib.model_info("splined_stereographic_Ny=12_fov_x_deg=100_Nx=16").name == full
    assert calib.model_info(full).num_params == 4 + 2 * 16 * 12
    assert calib.model_info(full).mrcal_lensmodel == \
        "LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=16_Ny=12_fov_x_deg=100"
    assert calib.model_info(full).config == dict(order=3, Nx=16, Ny=12, fov_x_deg=100)
    assert mrcal.lensmodel_num_params(calib.model_info(full).mrcal_lensmodel) == \
        calib.model_info(full).num_params


@pytest.mark.parametrize("name, words", [
    ("splined_stereographic", "fov_x_deg"),                               # no field of view
    ("splined_stereographic_order=4_fov_x_deg=100", "order must be 2 or 3"),
    ("splined_stereographic_Nx=3_fov_x_deg=100", "at least order + 1"),
    ("splined_stereographic_fov_x_deg=400", "fov_x_deg"),
    ("splined_stereographic_width=3_fov_x_deg=100", "'width=3'"),
    ("splined_stereographic_Nx=-3_fov_x_deg=100", "'Nx=-3'"),
])
def test_bad_configurations_are_input_errors_naming_the_model(name, words):
    with pytest.raises(InputError) as info:
        calib.model_info(name)
    assert info.value.source == "model" and words in str(info.value)


# ------------------------------------------------------------ calibration, export --

# Exact views of a 185-degree Kannala-Brandt lens: a cubic 10 x 8 knot grid over the
# imager fits it to ~0.23 px, the bias of mrcal's directional knot priors on exact data
# (mrcal.optimize on the same problem, started there, stays at the same RMS; 0.006 px
# without priors).
SPLINED_FIT_PX = 0.3
# mrcal's .cameramodel text keeps 10 significant digits (test_fisheye_export.MRCAL_FILE_PX).
MRCAL_FILE_PX = 1e-6


@pytest.mark.slow
def test_calibrate_single_starts_from_a_stereographic_fit_and_holds_its_core(rng):
    from test_fisheye_calibration import IMAGE_SIZE, fisheye_views, truth_params
    from rigcal.calib.single import SingleOptions, calibrate_single

    points, pixels = fisheye_views("kannala_brandt", truth_params("kannala_brandt"), rng, 24)
    options = SingleOptions(compute_covariance=False)
    result = calibrate_single(points, pixels, model="splined_stereographic_Nx=10_Ny=8",
                              image_size=IMAGE_SIZE, options=options)
    stereographic = calibrate_single(points, pixels, model="stereographic",
                                     image_size=IMAGE_SIZE, options=options)
    info = calib.model_info(result.model)
    assert info.config["Nx"] == 10 and info.config["order"] == 3
    ux, uy = model_fields.splined_field_u(info.config)   # the knots cover the imager's u
    half = np.array(IMAGE_SIZE) / 2 / stereographic.params[:2]
    assert ux >= half[0] and uy >= half[1]
    assert np.allclose(result.params[:4], stereographic.params[:4], rtol=1e-6)
    assert np.all(np.isnan(result.params_std[:4]))
    assert result.rms_px < SPLINED_FIT_PX < stereographic.rms_px


def test_mrcal_cameramodel_is_exact(tmp_path, rng):
    from rigcal.calib.camera import Camera, CameraRig
    from rigcal.calib.export import write_mrcal

    info = calib.model_info(_name(CONFIGS[1]))
    params = _params(info, rng)
    rig = CameraRig((Camera("c", info.name, params, (640, 480)),))
    report = write_mrcal(rig, tmp_path)[0]
    assert report.exact and report.model == info.mrcal_lensmodel
    written = mrcal.cameramodel(str(report.path)).intrinsics()
    assert written[0] == info.mrcal_lensmodel
    points = _points(CONFIGS[1], rng, 200)
    assert np.max(np.abs(mrcal.project(points, *written)
                         - calib.project(points, info.name, params))) < MRCAL_FILE_PX


@pytest.mark.parametrize("model, words", [
    ("splined_stereographic_order=5", "order must be 2 or 3"),
    ("splined_stereographic_Nx=2_Ny=9", "at least order + 1"),
    ("splined_stereographic_knots=9", "'knots=9'"),
])
def test_calibrate_refuses_a_bad_configuration_before_reading(tmp_path, model, words):
    import subprocess
    import sys

    result = subprocess.run([sys.executable, "-m", "rigcal", "calibrate", "--corners",
                             str(tmp_path / "absent.vnl"), "--model", model, "--out",
                             str(tmp_path / "out")], capture_output=True, text=True)
    assert result.returncode == 2 and words in result.stderr
    assert not (tmp_path / "out").exists()


# rigcal's solution is mrcal's optimum when both solve one problem: mrcal.optimize started
# there lowers its own cost (reprojection + regularization) by only its stopping slack
# (measured 1.4e-7 relative); without the knots' 10x tangential pull it lowered it 48 %.
SAME_OPTIMUM_RELATIVE_COST = 1e-5


def test_rigcal_solves_mrcals_regularized_splined_problem(rng, tmp_path, monkeypatch):
    from test_fisheye_calibration import IMAGE_SIZE, fisheye_views, truth_params

    from bench.splined import _write_corners
    from rigcal.app.cli import main
    points, pixels = fisheye_views("kannala_brandt", truth_params("kannala_brandt"), rng, 12)
    pixels = pixels + rng.normal(scale=0.3, size=pixels.shape)
    board = _write_corners(tmp_path, points, pixels)
    monkeypatch.chdir(tmp_path)
    assert main(["calibrate", "--corners", "corners.vnl", *board, "--imagersize",
                 *map(str, IMAGE_SIZE), "--model", "splined_stereographic_Nx=10_Ny=8",
                 "--flat-target", "--no-outlier-rejection", "--out", "r"]) == 0
    inputs = mrcal.cameramodel("r/camera-0.cameramodel").optimization_inputs()

    def cost():
        x = mrcal.optimizer_callback(**inputs, no_jacobian=True, no_factorization=True)[1]
        return float(x @ x)
    ours = cost()
    inputs["do_optimize_intrinsics_core"] = False    # rigcal calibrate holds it, as mrcal
    mrcal.optimize(**inputs)
    assert (ours - cost()) / cost() < SAME_OPTIMUM_RELATIVE_COST
