"""Rig covariance: consistent with the actual errors over noise seeds, written in full
into calibration-<METHOD>.json and read back by recon."""
from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from bench import rig as bench_rig
from rigcal.app.pipeline.calibration import calibration_document
from rigcal.errors import FileFormatError, InputError
from rigcal.recon.rig_input import rig_covariance_from_calibration
from rigcal.rig.calibrate import RigOptions, calibrate_rig

SEEDS = 30


@pytest.fixture(scope="module")
def consistency():
    return bench_rig.covariance_consistency(cameras=2, positions=10, seeds=SEEDS)


def test_nees_over_seeds_matches_the_parameter_count(consistency):
    # NEES = e^T Σ^-1 e of the 24 camera parameters is chi2(24) per seed if Σ is right,
    # so its mean over 30 seeds is 24 ± 1.3 (std sqrt(2 * 24 / 30)): [0.75, 1.3] x F is
    # beyond 4 std either way (also allowing for Σ's own estimated residual variance and
    # the linearization).  A covariance off by 1.5x in variance leaves the band.
    assert consistency.dof == 24
    assert np.all(np.isfinite(consistency.nees))
    assert 0.75 < consistency.mean_nees_per_dof < 1.3


def test_every_parameter_z_score_is_consistent(consistency):
    # mean z^2 of one parameter over 30 seeds ~ chi2(30)/30: 99.9 % band [0.4, 2.1];
    # 24 parameters: [0.3, 2.5] keeps the chance of a false failure < 1 %.
    assert np.all((0.3 < consistency.z_squared) & (consistency.z_squared < 2.5)), \
        dict(zip(consistency.labels, np.round(consistency.z_squared, 2)))


def test_mis_scaled_covariance_is_detected(consistency):
    # The same errors judged against a covariance 2x too small in variance: the test's
    # band must reject it (the check can fail).
    assert not 0.75 < 2 * consistency.mean_nees_per_dof < 1.3


def test_consistency_refuses_a_single_seed():
    with pytest.raises(InputError, match="seeds"):
        bench_rig.covariance_consistency(cameras=2, positions=10, seeds=1)


# -------------------------------------------------- the file and its reader --

@pytest.fixture(scope="module")
def calibrated():
    scene = bench_rig.make_scene(cameras=2, positions=10, seed=3)
    return calibrate_rig(scene.calibration_data(), RigOptions(method="SLM"))


@pytest.fixture
def document(calibrated):
    return json.loads(json.dumps(calibration_document(calibrated)))  # as written


def test_document_holds_the_full_covariance(calibrated, document):
    covariance = calibrated.bundle.covariance
    written = document["covariance"]
    assert len(written["parameters"]) == covariance.matrix.shape[0] == 9 + 9 + 6
    assert written["parameters"][-1] == {"block": "cam_from_rig", "camera": 1, "name": "tz"}
    assert np.array_equal(np.array(written["matrix"]), covariance.matrix)  # exact round trip
    # the std fields stay and agree with the diagonal
    fx_std = document["cameras"][0]["params_std"]["fx"]
    assert fx_std == pytest.approx(np.sqrt(covariance.matrix[0, 0]), rel=1e-12)


def test_recon_reads_the_full_covariance(tmp_path, calibrated, document):
    path = tmp_path / "calibration-SLM.json"
    path.write_text(json.dumps(document))
    covariance = rig_covariance_from_calibration(path, calibrated.rig)
    expected = calibrated.bundle.covariance
    assert covariance.labels == expected.labels
    assert np.array_equal(covariance.matrix, expected.matrix)
    # correlations are kept (the diagonal reader would have zeros off the diagonal):
    # fx and fy of one camera are strongly correlated.
    correlation = covariance.matrix[0, 1] / np.sqrt(covariance.matrix[0, 0]
                                                    * covariance.matrix[1, 1])
    assert abs(correlation) > 0.3


def test_recon_falls_back_to_the_stds_without_covariance(tmp_path, calibrated, document):
    document["covariance"] = None  # INITIAL / ONE, or a file from before this field
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(document))
    covariance = rig_covariance_from_calibration(path, calibrated.rig)
    expected = calibrated.bundle.covariance
    assert covariance.labels == expected.labels
    assert np.allclose(covariance.matrix, np.diag(np.diag(expected.matrix)), rtol=1e-12)


def _edit(document, case):
    bad = copy.deepcopy(document)
    covariance = bad["covariance"]
    if case == "not an object":
        bad["covariance"] = [1, 2]
    elif case == "parameters not a list":
        covariance["parameters"] = "fx"
    elif case == "unknown block":
        covariance["parameters"][0]["block"] = "motion"
    elif case == "camera out of range":
        covariance["parameters"][0]["camera"] = 5
    elif case == "camera not an integer":
        covariance["parameters"][0]["camera"] = True
    elif case == "unknown name":
        covariance["parameters"][0]["name"] = "focal"
    elif case == "duplicate":
        covariance["parameters"][1] = covariance["parameters"][0]
    elif case == "wrong shape":
        covariance["matrix"] = covariance["matrix"][:-1]
    elif case == "not numbers":
        covariance["matrix"][0][0] = "x"
    elif case == "asymmetric":
        covariance["matrix"][0][1] += 1.0
    elif case == "negative variance":
        covariance["matrix"][2][2] = -1.0
    return bad


BAD_COVARIANCES = [
    ("not an object", "covariance"),
    ("parameters not a list", "covariance.parameters"),
    ("unknown block", "covariance.parameters[0].block"),
    ("camera out of range", "covariance.parameters[0].camera"),
    ("camera not an integer", "covariance.parameters[0].camera"),
    ("unknown name", "covariance.parameters[0].name"),
    ("duplicate", "covariance.parameters"),
    ("wrong shape", "covariance.matrix"),
    ("not numbers", "covariance.matrix"),
    ("asymmetric", "covariance.matrix"),
    ("negative variance", "covariance.matrix"),
]


@pytest.mark.parametrize("case, field", BAD_COVARIANCES, ids=[c[0] for c in BAD_COVARIANCES])
def test_bad_covariance_fields(tmp_path, calibrated, document, case, field):
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(_edit(document, case)))
    with pytest.raises(FileFormatError) as info:
        rig_covariance_from_calibration(path, calibrated.rig)
    assert info.value.field == field and info.value.source == str(path)
