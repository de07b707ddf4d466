"""Model comparison (calib.model_comparison, `rigcal calibrate --model A,B,C`): on
synthetic fisheye views whose true model is known, the comparison must tell a biased
model from the true one, score the true one at the noise, and recommend it."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from rigcal.calib.model_comparison import (ModelScore, Spread, compare_models,
                                           observed_region, projection_spread, recommend)
from rigcal.calib.single import SingleOptions
from rigcal.errors import InputError
from test_fisheye_calibration import IMAGE_SIZE, fisheye_views, truth_params

NOISE_PX = 0.2   # per coordinate
TRUE_MODEL = "kannala_brandt"
# stereographic (4 parameters) cannot bend like the truth's k1 = 0.02 (its own series is
# theta (1 + theta^2 / 12 + ...)): tens of px at 80 degrees, far above the noise;
# mei (9) can imitate it.
MODELS = ["stereographic", TRUE_MODEL, "mei"]
OPTIONS = SingleOptions(compute_covariance=False, estimate_target_shape=False)


@pytest.fixture(scope="module")
def views():
    rng = np.random.default_rng(7)
    points, pixels = fisheye_views(TRUE_MODEL, truth_params(TRUE_MODEL), rng, count=16)
    return points, pixels + rng.normal(0, NOISE_PX, pixels.shape)


@pytest.fixture(scope="module")
def comparison(views):
    points, pixels = views
    return compare_models(points, pixels, MODELS, image_size=IMAGE_SIZE, options=OPTIONS)


def test_the_true_model_is_recommended_and_the_biased_one_is_told_apart(comparison):
    assert comparison.recommended == TRUE_MODEL, comparison.reason
    reference = comparison.score(comparison.reference)
    assert reference.vs_reference.median_px == pytest.approx(0, abs=1e-9)
    biased = comparison.score("stereographic")
    # The bias is the biased model's own: it must exceed the noise floor many times.
    assert biased.vs_reference.median_px > 5 * reference.crossval.median_px
    assert biased.held_out_px > 3 * comparison.score(TRUE_MODEL).held_out_px


def test_held_out_error_of_the_true_model_is_the_noise(comparison, views):
    """Per point, the noise is sqrt(2) NOISE_PX; a held-out view's 6 pose parameters take
    6 of its 2 x 54 degrees of freedom (-3 %) and the half's intrinsics' error adds a few
    %: within 15 % either way."""
    score = comparison.score(TRUE_MODEL)
    assert score.held_out_points == np.isfinite(views[1][..., 0]).sum()
    assert score.held_out_px == pytest.approx(np.sqrt(2) * NOISE_PX, rel=0.15)
    assert score.rms_px == pytest.approx(np.sqrt(2) * NOISE_PX, rel=0.15)


def test_projection_spread_fits_the_implied_rotation(views):
    """A principal point moved by 3 px moves every pixel by 3 px; a rotation of the camera
    takes that out exactly on the axis and, off it, all but the stereographic scale's
    growth (1/cos^2(theta/2) - 1: 13 % at 40 degrees, 84 % at 85): the median over these
    views (out to 85 degrees) must fall below half the shift.  Identical cameras: 0."""
    truth = truth_params("stereographic")
    moved = truth.copy()
    moved[2] += 3.0
    region = observed_region(views[1], IMAGE_SIZE)
    shifted = projection_spread("stereographic", truth, "stereographic", moved, region,
                                IMAGE_SIZE)
    assert shifted.median_px < 1.5
    assert shifted.worst_px < 3.0
    assert projection_spread("stereographic", truth, "stereographic", truth, region,
                             IMAGE_SIZE).worst_px < 1e-9


def test_recommendation_needs_the_noise_of_the_reference():
    def score(name, params, held_out, crossval, vs):
        return ModelScore(name, name, params, None, rms_px=held_out, held_out_px=held_out,
                          held_out_points=1000, crossval=Spread(crossval, crossval, 1.0),
                          vs_reference=Spread(vs, vs, 1.0))
    rich = score("rich", 12, 0.30, 0.5, 0.0)
    # Within the noise (0.5 px) on every count: the simple model wins.
    assert recommend([score("simple", 4, 0.30, 0.4, 0.4), rich])[1] == "simple"
    # 0.6 px from the rich model, more than its odd/even 0.5 px: told apart.
    assert recommend([score("simple", 4, 0.30, 0.4, 0.6), rich])[1] == "rich"
    # A model richer than the rest that does not fit (held-out far off) is no reference.
    misfit = score("misfit", 20, 1.0, 2.0, 3.0)
    assert recommend([score("simple", 4, 0.30, 0.4, 0.4), rich, misfit])[:2] == \
        ("rich", "simple")


def test_compare_models_refuses_too_few_views_and_repeated_models(views):
    points, pixels = views
    with pytest.raises(InputError, match="6\\+ views"):
        compare_models(points, pixels[:5], MODELS, image_size=IMAGE_SIZE, options=OPTIONS)
    with pytest.raises(InputError, match="distinct"):
        compare_models(points, pixels, ["mei", "mei"], image_size=IMAGE_SIZE)


def _corners_file(path, pixels):
    lines = ["# filename x y level"]
    for view, image in enumerate(pixels):
        lines += [f"v{view:02d}.png {u} {v} 0" if np.isfinite(u) else f"v{view:02d}.png - - -"
                  for u, v in image]
    path.write_text("\n".join(lines) + "\n")


def _calibrate(tmp_path, models: str, out: str = "out"):
    return subprocess.run(
        [sys.executable, "-m", "rigcal", "calibrate", "--corners", str(tmp_path / "c.vnl"),
         "--object-spacing", "0.04", "--object-width-n", "9", "--object-height-n", "6",
         "--imagersize", *map(str, IMAGE_SIZE), "--model", models, "--flat-target",
         "--out", str(tmp_path / out)], capture_output=True, text=True)


def test_calibrate_command_compares_writes_the_table_and_the_recommended(tmp_path, views):
    _corners_file(tmp_path / "c.vnl", views[1])
    run = _calibrate(tmp_path, "stereographic,kannala_brandt")
    assert run.returncode == 0, run.stderr
    assert "recommended" in run.stdout
    table = json.loads((tmp_path / "out" / "model-comparison.json").read_text())
    assert table["format"] == "rigcal-model-comparison"
    assert [m["model"] for m in table["models"]] == ["stereographic", "kannala_brandt"]
    assert table["recommended"] == "kannala_brandt"
    from rigcal.calib.camera import read_rig
    assert read_rig(tmp_path / "out" / "camera.json").cameras[0].model == "kannala_brandt"


@pytest.mark.parametrize("models, fragment", [("mei,mei", "named twice"),
                                              ("mei,no_such_model", "no_such_model")])
def test_calibrate_command_refuses_bad_model_lists(tmp_path, views, models, fragment):
    _corners_file(tmp_path / "c.vnl", views[1])
    run = _calibrate(tmp_path, models)
    assert run.returncode == 2
    assert "--model" in run.stderr and fragment in run.stderr
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------ a rig (rigcal rig) --

@pytest.fixture(scope="module")
def fisheye_rig():
    from rigcal.rig import synthetic
    from rigcal.rig.observations import from_arrays
    scene = synthetic.preset_scene("fisheye_stereo", seed=1, num_positions=8)
    pixels = synthetic.noisy_pixels(scene, sigma_px=NOISE_PX, seed=2)
    return from_arrays(scene.spec.points(), np.where(scene.visible[..., None], pixels, np.nan),
                       models=[c.model for c in scene.cameras],
                       image_sizes=[c.image_size for c in scene.cameras])


def test_rig_comparison_recommends_the_true_model(fisheye_rig):
    """The fisheye_stereo preset's lenses are kannala_brandt; mei (one parameter more per
    camera) fits as well, so the truth is within its noise and is recommended."""
    from rigcal.rig.model_comparison import compare_rig_models
    comparison = compare_rig_models(fisheye_rig, ["kannala_brandt", "mei"])
    assert comparison.reference == "mei" and comparison.recommended == "kannala_brandt", \
        comparison.reason
    truth = comparison.score("kannala_brandt")
    assert truth.num_params == 2 * 8
    # Per point, sqrt(2) NOISE_PX; held-out poses take 6 of each view's 2P dofs (P ~ 100+).
    assert truth.held_out_px == pytest.approx(np.sqrt(2) * NOISE_PX, rel=0.15)


def test_rig_command_refuses_a_bad_compare_models(tmp_path, capsys):
    from rigcal.app.cli import main
    session = tmp_path / "s"
    assert main(["render", "--preset", "fisheye_stereo", "-o", str(session), "--no-images",
                 "--positions", "4"]) == 0
    for argv, fragment in ((["--compare-models", "mei"], "two or more"),
                           (["--compare-models", "mei,nope"], "nope"),
                           (["--models", "mei", "--compare-models", "mei,eucm"], "not both")):
        capsys.readouterr()
        assert main(["rig", str(session), *argv, "-o", str(tmp_path / "out")]) == 2, argv
        error = capsys.readouterr().err
        assert "--compare-models" in error and fragment in error, error
        assert not (tmp_path / "out").exists()


def test_a_richer_model_that_fits_its_views_worse_is_no_reference():
    """opencv8 solved to a worse optimum than opencv5 (measured on OpenCV's stereo sample
    as a rig: RMS 0.240 against 0.214 px, held-out equal): opencv5 is the reference."""
    def score(name, params, rms, held_out):
        return ModelScore(name, name, params, None, rms_px=rms, held_out_px=held_out,
                          held_out_points=1300, crossval=Spread(0.25, 1.0, 1.0),
                          vs_reference=Spread(0.0, 0.0, 1.0))
    scores = [score("opencv5", 18, 0.214, 0.201), score("opencv8", 24, 0.240, 0.203)]
    assert recommend(scores)[0] == "opencv5"
    # Within 2 standard errors (1/sqrt(2n) = 2 %): the richer one is the reference.
    scores[1] = score("opencv8", 24, 0.216, 0.203)
    assert recommend(scores)[0] == "opencv8"


def test_pixels_on_one_line_leave_no_region_and_no_difference():
    on_a_line = np.array([[[10.0, 10.0], [20.0, 20.0], [30.0, 30.0]]])
    region = observed_region(on_a_line, IMAGE_SIZE)
    assert region.shape == (0, 2)
    truth = truth_params("stereographic")
    spread = projection_spread("stereographic", truth, "stereographic", truth, region,
                               IMAGE_SIZE)
    assert np.isnan(spread.median_px) and spread.valid_fraction == 0
