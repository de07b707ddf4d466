"""Self-calibration of the plane at infinity and the absolute conic from zero skew and
square pixels (recon/stratified/self_calibration.py): recovery from a wrong plane,
and the refusals (critical motion, a contradicted direction)."""
from __future__ import annotations

import numpy as np
import pytest

from rigcal.calib.absolute_orientation import absolute_orientation
from rigcal.errors import InputError
from rigcal.recon.stratified import geometry as geo
from rigcal.recon.stratified import self_calibration as sc


def _rotation(rng, degrees: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.radians(degrees) * rng.uniform(0.5, 1.0)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _scene(rng, *, views: int = 6, tilt_deg: float = 25.0):
    """Square-pixel cameras (V, 3, 4) (focal 700-1200 px, principal points within
    30 px of (320, 240)) around 200 points, in a random projective frame: (P (V, 3, 4)
    projective, H_true (4, 4) projective -> Euclidean, points (N, 4) projective,
    centres (V, 3) Euclidean)."""
    points = rng.uniform(-1, 1, (200, 3))
    cameras, centres = [], []
    for _ in range(views):
        R = _rotation(rng, tilt_deg)
        centre = -R.T @ np.array([0.0, 0.0, 6.0]) + rng.normal(0, 0.3, 3)
        f = rng.uniform(700, 1200)
        K = np.array([[f, 0, 320 + rng.uniform(-30, 30)], [0, f, 240 + rng.uniform(-30, 30)],
                      [0, 0, 1]])
        cameras.append(K @ np.hstack([R, (-R @ centre)[:, None]]))
        centres.append(centre)
    H_true = np.eye(4) + rng.normal(0, 0.3, (4, 4))       # projective -> Euclidean
    P = np.array(cameras) @ H_true
    X = geo.homogeneous(points) @ np.linalg.inv(H_true).T
    pixels = geo.project(P, X)
    return P, H_true, X, np.array(centres), geo.normalization(pixels).matrices


def _wrong_start(H_true: np.ndarray, rng, *, plane: float, conic: float) -> np.ndarray:
    """H_true with its plane at infinity and absolute conic moved (relative sizes)."""
    G_inverse = np.eye(4)
    G_inverse[:3, :3] += np.triu(rng.normal(0, conic, (3, 3)))
    G_inverse[3, :3] = rng.normal(0, plane, 3)
    return np.linalg.inv(G_inverse) @ H_true


def _centre_error(P, H, centres) -> float:
    cameras = P @ np.linalg.inv(H)
    found = np.array([-np.linalg.solve(c[:, :3], c[:, 3]) for c in cameras])
    fit = absolute_orientation(centres, found, with_scale=True)
    return float(np.max(np.linalg.norm(fit.residuals, axis=1)))


def test_recovers_the_plane_at_infinity_from_a_wrong_start(rng):
    P, H_true, X, centres, T = _scene(rng)
    start = _wrong_start(H_true, rng, plane=0.02, conic=0.02)
    before = _centre_error(P, start, centres)
    fit = sc.self_calibrate(P, T, start, X)
    # Noise-free: the residuals vanish at the truth, and LM stops when a step lowers
    # the cost by < 1e-6 of it (Ceres' function tolerance) from residuals ~1e-2: the
    # centres are then exact to ~1e-6 of the scene (radius ~1), far below the start's
    # error (~1e-1 of it).
    assert before > 1e-2
    assert _centre_error(P, fit.H, centres) < 1e-5
    assert np.max(np.abs(fit.aspect - 1)) < 1e-6
    assert np.max(np.abs(fit.skew_deg)) < 1e-4
    assert fit.condition < sc.MAX_CONDITION


def test_pure_translation_is_refused_as_critical(rng):
    # One rotation for every view: each view's two conditions are the same, so 8
    # unknowns meet 2 independent rows (a critical motion, Sturm 1997).
    P, H_true, X, centres, T = _scene(rng, tilt_deg=0.0)
    start = _wrong_start(H_true, rng, plane=0.01, conic=0.01)
    with pytest.raises(InputError, match="do not fix"):
        sc.self_calibrate(P, T, start, X)


def test_too_few_views_are_refused(rng):
    P, H_true, X, _, T = _scene(rng, views=3)
    with pytest.raises(InputError, match=">= 4 views"):
        sc.self_calibrate(P, T, H_true, X)


def test_a_direction_off_the_refined_plane_is_refused(rng):
    P, H_true, X, _, T = _scene(rng)
    # Points at infinity of the true frame's axes, and one finite point posing as a
    # direction: 1 / |XYZ| = 0.1 scene radii off the plane at infinity (> 0.05).
    directions = np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [10, 0, 0, 1.0]])
    infinity = directions @ np.linalg.inv(H_true).T
    fit = sc.self_calibrate(P, T, H_true, X, infinity[:3])
    assert np.max(fit.direction_offset) < 1e-6
    with pytest.raises(InputError, match="direction 3"):
        sc.self_calibrate(P, T, H_true, X, infinity)


@pytest.mark.parametrize("views, why", [(3, ">= 4 views"), (6, "do not fix")])
def test_stratify_keeps_the_linear_frame_and_says_why(views, why):
    # The urban scene's cameras lie on a level arc, turned about the vertical (their
    # rotation axes nearly parallel: near-critical for this self-calibration) and drawn
    # with fy/fx within 1 +- 0.02 (synthetic.py), which the assumption ignores; the
    # residuals then leave the unknowns' standard deviations at 0.2-50 (seeds 0-2), far
    # above MAX_STD.  The linear frame is kept, with a note, and is as accurate as
    # test_stratified_images requires of it (median 3-D error < 1 % of the radius).
    from rigcal.recon.stratified import evaluate, pipeline, synthetic, upgrade
    from rigcal.recon.stratified import projective as pj
    scene = synthetic.urban_scene(synthetic.SceneOptions(views=views, seed=0,
                                                        outlier_fraction=0.0))
    lines = upgrade.ImageLines(*scene.lines)
    result = pipeline.stratify(scene.pixels, pipeline.SceneConstraints(
        lines, scene.line_direction, np.array([(0, 1), (0, 2), (1, 2)]), axes=(0, 1, 2),
        cameras="square-pixels"), options=pj.ProjectiveOptions(max_draws=300))
    assert result.euclidean_method == "square-pixels"
    assert len(result.notes) == 1 and why in result.notes[0]
    accuracy = evaluate.accuracy(result, lines, scene.line_direction, scene.orthogonal,
                                 scene.points)
    assert accuracy.point_median_relative < 0.01
