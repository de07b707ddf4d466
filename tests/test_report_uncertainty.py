"""The report's projection uncertainty is rig.uncertainty's (mrcal's definition, the rig
frame averaged over the positions), at the median target distance and at infinity."""
from __future__ import annotations

import math

import numpy as np
import pytest

from rigcal.app.report import build_report
from rigcal.rig.calibrate import RigOptions
from rigcal.rig.crossval import median_range
from rigcal.rig.uncertainty import camera_uncertainty, rig_state_covariance
from test_report import small_case


@pytest.fixture(scope="module")
def case():
    data, evaluation = small_case()
    return data, build_report(data, evaluation, source="synthetic personnaz")


def test_maps_at_the_target_distance_and_infinity(case):
    data, report = case
    used = data.subset(list(report.final_positions))
    covariance = rig_state_covariance(used, report.final, RigOptions(method=report.final.method))
    distance = median_range(used, report.final)
    for c, facts in enumerate(report.cameras):
        assert [m.range_m for m in facts.uncertainty_maps] == [distance, math.inf]
        # the verdict's map is the first, and it is the library's for the same calibration
        # (the same computation: equal to round-off)
        assert np.array_equal(facts.uncertainty_px, facts.uncertainty_maps[0].std_px)
        step = int(round(facts.grid_x[1] - facts.grid_x[0]))
        expected = camera_uncertainty(covariance, report.final.rig, c, distance, step_px=step)
        np.testing.assert_allclose(facts.uncertainty_px, expected.std_px, rtol=1e-9)
        # the renderer's 0.25 px noise over a few positions: tenths of a pixel, not 0
        assert 0.01 < facts.uncertainty_maps[0].median_px < 2.0


def test_one_figure_per_camera_with_every_range(case):
    _, report = case
    figures = [f for f in report.figures if f.section == "uncertainty"]
    assert [f.name for f in figures] == [f"uncertainty_{c}" for c in range(len(report.cameras))]
    assert all(f.png[:8] == b"\x89PNG\r\n\x1a\n" and "infinity" in f.caption for f in figures)
