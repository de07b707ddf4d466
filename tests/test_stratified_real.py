"""Stratified reconstruction on the VGG Model House (real corners, segments, matches)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rigcal.errors import InputError
from rigcal.recon.stratified import evaluate, pipeline, upgrade, vgg_house
from rigcal.recon.stratified import geometry as geo
from rigcal.recon.stratified import projective as pj

pytestmark = pytest.mark.realdata

#: The first six views keep the test fast (one block of 95 complete tracks).
VIEWS = 6
#: VGG's corners agree with its reference to 0.26 px median (its PROVENANCE): the
#: projective bundle adjustment must reach the paper's ~0.3 px; 0.4 px allows it.
MAX_RMS_PX = 0.4
#: 3-D error after similarity alignment, relative to the house's RMS radius, with a
#: Euclidean frame from 13 anchors, over the tracks whose VGG point reprojects within
#: 2 px of their kept observations (VGG's point of a mismatched track is a compromise
#: of its wrong corners): measured 2.0 % (3.3 % over all 495 tracks: 3-view tracks of
#: close views, kept now that their outliers are per observation, are 10-14 % off
#: with both points fitting the images); 3 % leaves room for the sampler.
MAX_RELATIVE_3D = 0.03
OPTIONS = pj.ProjectiveOptions(max_draws=100, min_block_tracks=30, max_iterations=40,
                               rejection_rounds=1)


@pytest.fixture(scope="module")
def house(shared_data_module):
    h = vgg_house.load_house(shared_data_module)
    keep = np.sum(np.isfinite(h.pixels[:VIEWS, :, 0]), axis=0) >= 2
    chosen = h.lines.view < VIEWS
    lines = upgrade.ImageLines(h.lines.view[chosen], h.lines.line[chosen],
                               h.lines.segments[chosen])
    return h._replace(pixels=h.pixels[:VIEWS, keep], lines=lines,
                      reference_points=h.reference_points[keep],
                      reference_P=h.reference_P[:VIEWS])


@pytest.fixture(scope="module")
def shared_data_module():
    """conftest's shared_data, module-scoped (the pipeline runs once per module)."""
    shared = Path(__file__).resolve().parent.parent.parent / "shared" / "data"
    if not shared.is_dir():
        pytest.skip(f"real data not present at {shared}")
    return shared


@pytest.fixture(scope="module")
def result(house):
    anchors = np.arange(0, len(house.reference_points), len(house.reference_points) // 12)
    constraints = pipeline.SceneConstraints(house.lines, house.line_direction, house.orthogonal,
                                            anchor_tracks=anchors,
                                            anchor_xyz=house.reference_points[anchors])
    return pipeline.stratify(house.pixels, constraints, options=OPTIONS)


@pytest.mark.slow
def test_projective_bundle_reaches_the_papers_reprojection(result):
    assert result.projective.refinement.rms_after_px < MAX_RMS_PX
    assert result.projective.inliers.mean() > 0.8


def test_euclidean_points_match_vggs_reference(house, result):
    used = result.projective.used(house.pixels)
    vgg = geo.distances(house.reference_P, geo.homogeneous(house.reference_points),
                        house.pixels)
    agrees = np.all(~used | (vgg <= 2.0), axis=0)
    reference = np.where(agrees[:, None], house.reference_points, np.nan)
    accuracy = evaluate.accuracy(result, house.lines, house.line_direction, house.orthogonal,
                                 reference)
    assert accuracy.point_rms_relative < MAX_RELATIVE_3D
    # Line angles: VGG's own reference lines are parallel only within 10 degrees
    # (vgg_house.PARALLEL_DEG), so medians of a few degrees are the expected level.
    spans = upgrade.space_lines(result.euclidean_cameras, house.lines, len(house.line_direction))
    assert np.median(accuracy.parallel_error_deg) < 6.0
    assert np.median(accuracy.orthogonal_error_deg) < 4.0
    assert spans.observed.sum() >= 25


def test_house_orthogonal_pairs_do_not_fix_the_scales(house, result):
    # Every orthogonal pair of the house involves a coordinate axis and a line in the
    # plane of the other two: E is flat along beta/gamma, and the fit is refused.
    c = pipeline.SceneConstraints(house.lines, house.line_direction, house.orthogonal)
    P, points = result.projective.P, result.projective.points
    infinity, _ = pipeline.points_at_infinity(P, c, plane=result.plane)
    axes = list(pipeline.default_axes(house.orthogonal, len(infinity)))
    origin, fifth = upgrade.choose_origin_and_fifth(points, result.plane, infinity[axes])
    with pytest.raises(InputError, match="do not (fix|determine)"):
        upgrade.euclidean_from_orthogonality(infinity[axes], points[origin], points[fifth],
                                             infinity, house.orthogonal)
