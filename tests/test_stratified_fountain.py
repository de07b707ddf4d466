"""Strecha fountain-P11: tracks from the images, the ground truth's reading, and the
known-K Euclidean upgrade (fountain.py)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rigcal.errors import InputError
from rigcal.recon.stratified import fountain as fo
from rigcal.recon.stratified import geometry as geo

#: The truth's cameras reproject our SIFT tracks (0.25 scale, mapped back to full
#: resolution) to ~0.2-1 px per view (median); 1.5 px fails a wrong R/t reading
#: (tens of px) or a wrong scale mapping (~2 px at 0.25 scale from a 0.5 px shift).
MAX_TRACK_MEDIAN_PX = 1.5
#: The upgrade of exact cameras: rounding of 6-digit rotations in the .camera files.
MAX_EXACT_CENTRE_M = 1e-5
MAX_EXACT_ROTATION_DEG = 0.1


def _truth_cameras(truth: fo.GroundTruth) -> np.ndarray:
    return np.array([truth.K @ np.hstack([R.T, -R.T @ c[:, None]])
                     for R, c in zip(truth.R_world_from_cam, truth.centres)])


def test_known_K_upgrade_recovers_exact_cameras(shared_data, rng):
    truth = fo.load_ground_truth(shared_data)
    G = rng.normal(size=(4, 4))
    projective = _truth_cameras(truth) @ G
    # Points 8 m along camera 0's axis (where all axes converge, PROVENANCE.md), +-1 m.
    ahead = truth.centres[0] + 8 * truth.R_world_from_cam[0][:, 2]
    points = geo.homogeneous(ahead + rng.uniform(-1, 1, (30, 3))) @ np.linalg.inv(G).T
    upgrade = fo.upgrade_with_known_K(projective, truth.K)
    H = fo.oriented(upgrade.H, projective, points, np.ones((len(projective), 30), bool))
    errors = fo.camera_errors(fo.poses(projective @ np.linalg.inv(H), truth.K), truth)
    assert np.max(errors.centre_error_m) < MAX_EXACT_CENTRE_M
    assert np.max(errors.rotation_error_deg) < MAX_EXACT_ROTATION_DEG


def test_known_K_upgrade_needs_three_views():
    with pytest.raises(InputError, match="3 views"):
        fo.upgrade_with_known_K(np.zeros((2, 3, 4)), np.eye(3))


#: The last four views (one block): tracks and truth, shared by the real-data tests.
SUBSET = slice(7, 11)


#: ../shared/data, as conftest's shared_data (a module fixture cannot use that one).
SHARED_DATA = Path(__file__).resolve().parent.parent.parent / "shared" / "data"


@pytest.fixture(scope="module")
def subset():
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data not present at {SHARED_DATA}")
    truth = fo.load_ground_truth(SHARED_DATA)
    options = fo.TrackOptions(scale=0.25, max_features=1000)
    features = [fo.detect(path, options) for path in fo.image_paths(SHARED_DATA)[SUBSET]]
    matches = [fo.pair_matches(features[j], features[j + 1], options) for j in range(3)]
    return fo.GroundTruth(truth.K, truth.R_world_from_cam[SUBSET], truth.centres[SUBSET]), \
        fo.chain_tracks(features, matches)


def test_tracks_agree_with_the_ground_truth(subset):
    truth, pixels = subset
    seen = np.isfinite(pixels[..., 0])
    assert pixels.shape[0] == 4 and np.all(seen.sum(axis=1) > 100)
    assert np.sum(seen.sum(axis=0) >= 3) > 50           # chained beyond one pair
    P = _truth_cameras(truth)
    d = geo.distances(P, geo.intersect_rays(P, pixels), pixels)
    assert np.all(np.nanmedian(d, axis=1) < MAX_TRACK_MEDIAN_PX)


def test_chain_tracks_drops_ambiguous_tracks():
    features = [fo.Features(np.arange(6, dtype=float).reshape(3, 2) + 10 * v,
                            np.zeros((3, 128), np.float32)) for v in range(3)]
    # 0-0-0 chains over three views; view 1's keypoints 1 and 2 both join view 2's 1.
    matches = [np.array([[0, 0], [1, 1], [2, 2]]), np.array([[0, 0], [1, 1], [2, 1]])]
    pixels = fo.chain_tracks(features, matches)
    counts = np.sum(np.isfinite(pixels[..., 0]), axis=0)
    assert sorted(counts.tolist()) == [3]


#: Views 7..10 (one block, no gluing) at 0.25 scale: the measured centre errors are
#: ~3 mm and rotations ~0.1 deg (bench_stratified fountain: all 11 views); 5 cm and
#: 0.5 deg fail a wrong plane at infinity (metres, tens of degrees) with a margin.
MAX_SUBSET_CENTRE_M = 0.05
MAX_SUBSET_ROTATION_DEG = 0.5


def test_projective_reconstruction_upgraded_with_known_K(subset):
    from rigcal.recon.stratified import projective as pj
    truth, pixels = subset
    structure = pj.projective_structure(pixels, options=pj.ProjectiveOptions(
        max_draws=100, min_block_tracks=30, max_iterations=60))
    known_K = fo.upgrade_with_known_K(structure.P, truth.K)
    seen = structure.used(pixels)
    H = fo.oriented(known_K.H, structure.P, np.nan_to_num(structure.points), seen)
    errors = fo.camera_errors(fo.poses(structure.P @ np.linalg.inv(H), truth.K), truth)
    assert np.max(errors.centre_error_m) < MAX_SUBSET_CENTRE_M
    assert np.max(errors.rotation_error_deg) < MAX_SUBSET_ROTATION_DEG
