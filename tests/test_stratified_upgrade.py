"""Seed 000 §3: affine and Euclidean upgrades (points/plane at infinity, H_a, E, anchors)."""
from __future__ import annotations

import numpy as np
import pytest

from rigcal.calib.absolute_orientation import absolute_orientation
from rigcal.errors import InputError
from rigcal.recon.stratified import evaluate, pipeline, synthetic, upgrade
from rigcal.recon.stratified import projective as pj
from rigcal.recon.stratified.geometry import homogeneous, unit_rows

#: Noise-free inputs: exact up to rounding in a randomly distorted projective frame.
EXACT_DEG = 1e-5
EXACT_RELATIVE = 1e-6


class Distorted:
    """A scene's true cameras and points seen through a random collineation G."""

    def __init__(self, scene, rng):
        self.G = np.eye(4) + 0.3 * rng.normal(size=(4, 4))
        self.P = scene.P @ np.linalg.inv(self.G)
        self.points = unit_rows(homogeneous(scene.points) @ self.G.T)
        self.lines = upgrade.ImageLines(*scene.lines)

    def direction(self, V):
        """The Euclidean direction of a projective point at infinity V (4,)."""
        back = np.linalg.solve(self.G, V)
        return back[:3] / np.linalg.norm(back[:3])


@pytest.fixture(scope="module")
def clean_scene():
    return synthetic.urban_scene(synthetic.SceneOptions(views=4, pixel_sigma=0.0,
                                                        line_sigma=0.0, outlier_fraction=0.0,
                                                        facade_points=20, seed=2))


@pytest.fixture
def distorted(clean_scene, rng):
    return Distorted(clean_scene, rng)


def _angle_deg(a, b):
    return np.degrees(np.arccos(min(1.0, abs(float(a @ b)))))


def _constraints(scene, **kw):
    return pipeline.SceneConstraints(upgrade.ImageLines(*scene.lines), scene.line_direction,
                                     scene.orthogonal, **kw)


def test_points_and_plane_at_infinity_are_exact_without_noise(clean_scene, distorted):
    c = _constraints(clean_scene)
    for method in pipeline.INFINITY_METHODS:
        V, _ = pipeline.points_at_infinity(distorted.P, pipeline.SceneConstraints(
            c.lines, c.line_direction, c.orthogonal, infinity_method=method))
        for k, true in enumerate(clean_scene.directions):
            assert _angle_deg(distorted.direction(V[k]), true) < EXACT_DEG
    plane = upgrade.plane_at_infinity(V)
    expected = unit_rows(np.linalg.inv(distorted.G).T @ [0, 0, 0, 1.0])
    assert abs(abs(plane @ expected) - 1) < 1e-10


def test_affine_frame_maps_the_basis(distorted, clean_scene):
    V, _ = pipeline.points_at_infinity(distorted.P, _constraints(clean_scene))
    H = upgrade.affine_collineation(V[:3], distorted.points[0], distorted.points[9],
                                    upgrade.AffineParameters(2.0, 3.0, 4.0))
    mapped = (H @ np.vstack([V[:3], distorted.points[[0, 9]]]).T).T
    expected = np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [2, 3, 4, 1.0]])
    assert np.allclose(np.abs(np.sum(unit_rows(mapped) * unit_rows(expected), 1)), 1,
                       atol=1e-12)
    # Affine: every point at infinity stays at infinity (§3.1.3).
    assert np.allclose((H @ V.T)[3], 0, atol=1e-12)


def test_orthogonality_recovers_euclidean_structure_without_noise(distorted, clean_scene):
    c = _constraints(clean_scene)
    V, _ = pipeline.points_at_infinity(distorted.P, c)
    axes = pipeline.default_axes(c.orthogonal, len(V))
    plane = upgrade.plane_at_infinity(V)
    origin, fifth = upgrade.choose_origin_and_fifth(distorted.points, plane, V[list(axes)])
    fit = upgrade.euclidean_from_orthogonality(V[list(axes)], distorted.points[origin],
                                               distorted.points[fifth], V, c.orthogonal)
    assert np.max(np.abs(fit.angles_deg - 90)) < EXACT_DEG
    assert np.max(np.abs(fit.initial_deg - 90)) > 10          # the affine frame was skewed
    X = upgrade.to_inhomogeneous((fit.H @ distorted.points.T).T)
    # The criterion cannot tell the scene from its mirror image (upgrade.oriented picks the one in
    # front of the cameras in the pipeline); which comes out here follows the signs LAPACK's SVD
    # gives the points at infinity, so the structure is compared up to a reflection too.
    rms = min(absolute_orientation(clean_scene.points, X * mirror, with_scale=True).rms
              for mirror in ([1.0, 1.0, 1.0], [1.0, 1.0, -1.0]))
    assert rms < EXACT_RELATIVE * np.ptp(clean_scene.points)


def test_anchors_recover_the_frame_without_noise(distorted, clean_scene):
    chosen = np.array([0, 3, 5, 6, 9, 12, 30])
    H = upgrade.euclidean_from_anchors(distorted.points[chosen], clean_scene.points[chosen])
    X = upgrade.to_inhomogeneous((H @ distorted.points.T).T)
    assert np.max(np.abs(X - clean_scene.points)) < EXACT_RELATIVE * np.ptp(clean_scene.points)


def test_joint_points_at_infinity_beat_per_image_vanishing_points(clean_scene, rng):
    # The Remark of §3.1.1: per-image vanishing points "provide much worse results".
    errors = {method: [] for method in pipeline.INFINITY_METHODS}
    for seed in range(4):
        noisy = synthetic.urban_scene(synthetic.SceneOptions(
            views=4, facade_points=20, line_sigma=1.0, seed=10 + seed))
        d = Distorted(noisy, rng)
        for method in errors:
            V, _ = pipeline.points_at_infinity(d.P, pipeline.SceneConstraints(
                d.lines, noisy.line_direction, infinity_method=method))
            errors[method] += [_angle_deg(d.direction(v), t) for v, t in zip(V,
                                                                             noisy.directions)]
    assert np.mean(errors["joint"]) < np.mean(errors["vanishing-points"])


def test_stratify_end_to_end_with_scale():
    scene = synthetic.urban_scene(synthetic.SceneOptions(views=5, facade_points=30, seed=4))
    clean = np.flatnonzero(~scene.outlier_tracks)[:2]
    metres = float(np.linalg.norm(scene.points[clean[0]] - scene.points[clean[1]]))
    result = pipeline.stratify(scene.pixels, _constraints(scene, length=(clean[0], clean[1],
                                                                         metres)),
                               options=pj.ProjectiveOptions(max_draws=60, max_iterations=60,
                                                            rejection_rounds=1))
    accuracy = evaluate.accuracy(result, upgrade.ImageLines(*scene.lines), scene.line_direction,
                                 scene.orthogonal, scene.points)
    # 0.5 px noise, 0.3 px line noise: each line is intersected from its own 5 short
    # segments, so single roof lines stray ~3 deg (max < 5), the median stays < 1 deg;
    # 3-D error after similarity alignment < 1 % of the scene radius.
    assert np.median(accuracy.orthogonal_error_deg) < 1.0
    assert np.max(accuracy.orthogonal_error_deg) < 5.0
    assert np.median(accuracy.parallel_error_deg) < 1.0
    assert accuracy.point_rms_relative < 0.01
    known = np.linalg.norm(result.euclidean_points[clean[0]] - result.euclidean_points[clean[1]])
    assert known == pytest.approx(metres, rel=1e-9)
    # Metric: the scaled reconstruction matches the truth without a scale in the fit.
    rigid = absolute_orientation(scene.points[result.projective.inliers],
                                          result.euclidean_points[result.projective.inliers])
    assert rigid.rms < 0.05 * np.ptp(scene.points)
    # Cameras are oriented: every inlier in front of every camera that sees it.
    X = homogeneous(np.nan_to_num(result.euclidean_points))
    depth = np.einsum("vj,nj->vn", result.euclidean_cameras[:, 2], X)
    seen = result.projective.used(scene.pixels)
    assert np.all(depth[seen] > 0)


def test_refuses_undetermined_vertical_scale(distorted, clean_scene):
    # Only horizontal/vertical pairs (no roof slopes): the vertical scale is free.
    c = _constraints(clean_scene)
    V, _ = pipeline.points_at_infinity(distorted.P, c)
    plane = upgrade.plane_at_infinity(V)
    origin, fifth = upgrade.choose_origin_and_fifth(distorted.points, plane, V[:3])
    pairs = clean_scene.orthogonal[:6]
    with pytest.raises(InputError, match="do not (determine|fix)"):
        upgrade.euclidean_from_orthogonality(V[:3], distorted.points[origin],
                                             distorted.points[fifth], V, pairs)


@pytest.mark.parametrize("case, message", [
    ("two directions", "needs >= 3 directions"),
    ("coplanar directions", "aligned"),
    ("parallel axes", "nearly"),
    ("four pairs", "needs >= 5 pairs"),
    ("self pair", "orthogonal to itself"),
    ("four anchors", "needs >= 5 anchor"),
    ("coplanar anchors", "general position"),
    ("zero length", "must be positive"),
])
def test_refusals(case, message, distorted, clean_scene):
    V, _ = pipeline.points_at_infinity(distorted.P, _constraints(clean_scene))
    X = distorted.points
    floor = np.flatnonzero(np.abs(clean_scene.points[:, 2]) < 1e-9)  # z = 0 points
    actions = {
        "two directions": lambda: upgrade.plane_at_infinity(V[:2]),
        "coplanar directions": lambda: upgrade.plane_at_infinity(V[[0, 1, 3, 4]]),
        "parallel axes": lambda: upgrade.check_axes(upgrade.plane_at_infinity(V),
                                                    np.vstack([V[0], V[0] + 1e-4 * V[1], V[2]])),
        "four pairs": lambda: upgrade.euclidean_from_orthogonality(V[:3], X[0], X[9], V,
                                                                   [[0, 1]] * 4),
        "self pair": lambda: upgrade.euclidean_from_orthogonality(V[:3], X[0], X[9], V,
                                                                  [[0, 0]] * 5),
        "four anchors": lambda: upgrade.euclidean_from_anchors(X[:4], clean_scene.points[:4]),
        "coplanar anchors": lambda: upgrade.euclidean_from_anchors(
            X[floor], clean_scene.points[floor]),
        "zero length": lambda: upgrade.scale_from_length(clean_scene.points, 0, 1, 0.0),
    }
    with pytest.raises(InputError, match=message):
        actions[case]()
