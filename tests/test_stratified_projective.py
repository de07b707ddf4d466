"""Seed 000 §2: projective structure from tracks (bases, LMedS, blocks, refinement)."""
from __future__ import annotations

import numpy as np
import pytest

from rigcal.errors import InputError
from rigcal.recon.stratified import eq3
from rigcal.recon.stratified import geometry as geo
from rigcal.recon.stratified import projective as pj
from rigcal.recon.stratified import synthetic, upgrade
from rigcal.recon.stratified.glue import GLUES

#: Synthetic pixel noise (px); the refined RMS must approach it (sqrt(2) sigma per
#: point less the fitted degrees of freedom: ~0.6 px), 0.8 px allows the 2-3 views
#: short tracks and the LMedS misses of a 5-view scene.
NOISE_PX = 0.5
MAX_REFINED_RMS_PX = 0.8
#: Best projective alignment of the reconstruction to the truth (4x4 DLT on all
#: inliers): relative RMS 3-D error.  0.5 px on a 1000 px image over a 22 m
#: standoff gives ~1 cm on a ~6 m scene: 1 % leaves a factor ~5.
MAX_RELATIVE_3D = 0.01
#: Small, fast options: eq. 6 asks 117 draws for 5 views, 80 suffice here.
FAST = pj.ProjectiveOptions(max_draws=80, max_iterations=80, rejection_rounds=2)


@pytest.fixture(scope="module")
def scene():
    return synthetic.urban_scene(synthetic.SceneOptions(views=5, facade_points=30, seed=3,
                                                        pixel_sigma=NOISE_PX))


@pytest.fixture(scope="module")
def structure(scene):
    return pj.projective_structure(scene.pixels, options=FAST)


def _aligned_relative_error(structure, true_points) -> float:
    inl = structure.inliers
    H = upgrade.euclidean_from_anchors(structure.points[inl], true_points[inl])
    X = upgrade.to_inhomogeneous((H @ structure.points[inl].T).T)
    radius = np.sqrt(np.mean(np.sum((true_points[inl] - true_points[inl].mean(0))**2, 1)))
    return float(np.sqrt(np.mean(np.sum((X - true_points[inl])**2, 1))) / radius)


def test_draw_count_is_the_papers():
    # Seed 000 §2.4.1: eps = 15 %, P = 0.99, p = 5 -> m = 6907 (N = 10 views).
    assert pj.draw_count(views=10, outlier_fraction=0.15, confidence=0.99) == 6907
    assert pj.draw_count(views=2, outlier_fraction=0.0, confidence=0.99) == 1


def test_basis_collineation_maps_the_canonical_basis(rng):
    points = rng.normal(size=(5, 4))
    H = geo.basis_collineation(points)
    mapped = geo.unit_rows((H @ geo.CANONICAL_BASIS.T).T)
    # Equal up to sign and scale: |cos| = 1 to rounding.
    assert np.allclose(np.abs(np.sum(mapped * geo.unit_rows(points), axis=1)), 1, atol=1e-12)


def test_collineation_refuses_four_coplanar_points(rng):
    points = rng.normal(size=(5, 4))
    points[3] = points[0] + 2 * points[1] - points[2]      # 4 points on one plane
    assert geo.basis_collineation(points) is None


@pytest.fixture(scope="module")
def noise_free():
    scene = synthetic.urban_scene(synthetic.SceneOptions(views=4, pixel_sigma=0.0,
                                                         outlier_fraction=0.0, seed=1))
    norm = geo.normalization(scene.pixels)
    pair = pj.pair_cameras(scene.pixels, norm, outlier_fraction=0.1, confidence=0.99)
    return norm, norm.apply(scene.pixels), pair


#: A basis of tracks of both buildings (not four on one facade).
BASIS = np.array([0, 7, 20, 40, 90])


@pytest.mark.parametrize("route", sorted(pj.BASIS_CAMERAS))
def test_basis_cameras_satisfy_eq3_exactly_without_noise(noise_free, route):
    norm, xn, pair = noise_free
    P = pj.BASIS_CAMERAS[route](pair, xn, BASIS)
    # Eq. 3: P_j E_i ~ m_ij; and every other track reprojects exactly (noise-free F).
    images = geo.project(P, geo.CANONICAL_BASIS)
    assert np.max(np.abs(images - xn[:, BASIS]) / norm.scales[:, None, None]) < 1e-6
    r, _ = pj.track_residuals(P, xn, norm.scales, np.arange(xn.shape[1]))
    assert np.max(r) < 1e-5                                   # px, summed over 4 views


def test_eq3_and_pair_cameras_agree_without_noise(noise_free):
    _, xn, pair = noise_free
    direct = pj.cameras_from_eq3(pair, xn, BASIS)
    mapped = pj.cameras_from_pair_cameras(pair, xn, BASIS)
    sign = np.sign(np.sum(direct * mapped, axis=(1, 2)))[:, None, None]
    # Both unit-norm, so 1e-9 is rounding of the 1e-16 relative computation.
    assert np.max(np.abs(direct - sign * mapped)) < 1e-9


def test_eq3_epipoles_are_the_images_of_the_centres(noise_free):
    _, xn, pair = noise_free
    P = pj.cameras_from_eq3(pair, xn, BASIS)
    for k, F in enumerate(pair.F):
        e_k, e_next = eq3.epipoles(F)
        centre_next = np.linalg.svd(P[k + 1])[2][-1]
        centre_k = np.linalg.svd(P[k])[2][-1]
        # |sin| between the homogeneous image of the centre and the epipole.
        for image, epipole in ((P[k] @ centre_next, e_k), (P[k + 1] @ centre_k, e_next)):
            assert np.linalg.norm(np.cross(geo.unit_rows(image), epipole)) < 1e-8


def test_eq3_refuses_collinear_image_basis(noise_free):
    _, xn, pair = noise_free
    xn = xn.copy()
    # Three of the four first basis points on one image line in view 2.
    xn[2, BASIS[2]] = 0.5 * (xn[2, BASIS[1]] + xn[2, BASIS[3]])
    assert pj.cameras_from_eq3(pair, xn, BASIS) is None


def test_family_camera_maps_the_basis(rng):
    m = np.concatenate([rng.normal(size=(5, 2)), np.ones((5, 1))], axis=1)
    T, u = eq3.image_basis(m)
    P = eq3.family_camera(T, u, 0.37)
    images = (P @ geo.CANONICAL_BASIS.T).T
    assert np.allclose(images[:, :2] / images[:, 2:], m[:, :2], atol=1e-12)


def test_unknown_basis_cameras_is_refused():
    with pytest.raises(InputError, match="basis_cameras"):
        pj.projective_structure(np.zeros((2, 10, 2)),
                                options=pj.ProjectiveOptions(basis_cameras="nope"))


def test_outliers_are_marked_and_the_rest_refined(scene, structure):
    used = structure.used(scene.pixels)
    seen = np.isfinite(scene.pixels[..., 0])
    # Every gross error (8-40 px in one view) is left out, its track kept from its
    # other views (4 of 5); at most 2 clean observations lost (1e-3 false alarms).
    assert np.all(~used[scene.outlier_observations])
    assert np.sum(seen & ~used & ~scene.outlier_observations) <= 2
    assert np.all(structure.inliers[scene.outlier_tracks])
    flagged = ~structure.inliers
    assert np.all(np.isnan(structure.points[flagged]))
    assert np.isnan(structure.observation_error_px[~seen]).all()
    assert np.all(structure.observation_error_px[scene.outlier_observations] > 8 * NOISE_PX)
    r = structure.refinement
    assert r.method == "bundle" and r.rms_after_px < min(r.rms_before_px, MAX_REFINED_RMS_PX)
    (block,) = structure.blocks
    assert block.draws_eq6 == pj.draw_count(views=5, outlier_fraction=0.15, confidence=0.99)
    assert block.draws == FAST.max_draws
    assert _aligned_relative_error(structure, scene.points) < MAX_RELATIVE_3D


@pytest.mark.parametrize("glue", sorted(GLUES))
def test_blocks_are_glued(glue):
    # Building A in views 0-3, B in 1-5: no 12 tracks span all six views.
    scene = synthetic.urban_scene(synthetic.SceneOptions(
        views=6, facade_points=30, visibility="two-groups", overlap=3, seed=5))
    options = pj.ProjectiveOptions(max_draws=80, max_iterations=80, rejection_rounds=2,
                                   glue=glue)
    result = pj.projective_structure(scene.pixels, options=options)
    assert [b.views.tolist() for b in result.blocks] == [[0, 1, 2, 3], [2, 3, 4, 5]]
    assert result.refinement.rms_after_px < MAX_REFINED_RMS_PX
    assert _aligned_relative_error(result, scene.points) < MAX_RELATIVE_3D


def test_epipolar_line_adjustment_reduces_the_error(scene):
    # From the LMedS cameras (refine_block would start it at the bundle's optimum,
    # which the epipolar distances do not share).
    options = pj.ProjectiveOptions(max_draws=80, max_iterations=30, rejection_rounds=0,
                                   refinement="epipolar", refine_blocks=False)
    result = pj.projective_structure(scene.pixels, options=options)
    assert result.refinement.method == "epipolar"
    assert result.refinement.rms_after_px < result.refinement.rms_before_px
    assert result.refinement.rms_after_px < 1.5 * MAX_REFINED_RMS_PX


def test_plan_blocks_refuses_unglueable_views():
    complete = np.zeros((4, 40), bool)
    complete[:2, :20] = complete[2:, 20:] = True            # views 0-1 and 2-3 share nothing
    with pytest.raises(InputError, match="cannot be glued"):
        pj.plan_blocks(complete, min_tracks=12)


_GOOD = np.zeros((2, 20, 2))


@pytest.mark.parametrize("pixels, options, message", [
    (np.zeros((2, 20)), FAST, "shape"),
    (np.zeros((1, 20, 2)), FAST, ">= 2 views"),
    (np.where(np.arange(2)[:, None, None] == 0, np.inf, _GOOD), FAST, "infinite"),
    (np.concatenate([np.full((2, 20, 1), np.nan), _GOOD[..., :1]], axis=-1), FAST, "NaN x"),
    ("pixels", FAST, "numbers"),
    (np.random.default_rng(0).uniform(0, 100, (2, 6, 2)), FAST, "share 6 tracks"),
    (_GOOD, pj.ProjectiveOptions(outlier_fraction=1.0), "outlier_fraction"),
    (_GOOD, pj.ProjectiveOptions(confidence=1.0), "confidence"),
    (_GOOD, pj.ProjectiveOptions(max_draws=0), "max_draws"),
    (_GOOD, pj.ProjectiveOptions(min_block_tracks=4), "min_block_tracks"),
    (_GOOD, pj.ProjectiveOptions(refinement="newton"), "refinement"),
    (_GOOD, pj.ProjectiveOptions(glue="tape"), "glue"),
    (_GOOD, pj.ProjectiveOptions(refined_bases=0), "refined_bases"),
    (_GOOD, pj.ProjectiveOptions(false_alarm=0.0), "false_alarm"),
    (_GOOD, pj.ProjectiveOptions(min_view_fraction=1.5), "min_view_fraction"),
])
def test_bad_inputs(pixels, options, message):
    with pytest.raises(InputError, match=message):
        pj.projective_structure(pixels, options=options)
