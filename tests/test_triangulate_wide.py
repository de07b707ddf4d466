"""Triangulation of points a fisheye pair sees at and beyond 90 degrees from its axes
(calib.triangulation.triangulate_rays, through recon.triangulate): exact points, honest
covariances, statuses."""
from __future__ import annotations

import numpy as np
import pytest

from bench import recon_fisheye
from rigcal.calib import triangulation as calib_triangulation
from rigcal.calib.triangulation import TriangulationStatus
from rigcal.recon.matching import MatchOptions, sampson_distance
from rigcal.recon.triangulate import PointStatus, triangulate

#: Exact projections: the models' unprojection (~1e-12) over ranges of a few metres.
EXACT_M = 1e-9
PIXEL_SIGMA_PX = 0.3


@pytest.fixture(scope="module")
def fisheye():
    """The fisheye_stereo preset's head and points all around it that both lenses image,
    with how many lie behind camera 0 (z < 0)."""
    rig = recon_fisheye.fisheye_rig(image_side=1024)
    rng = np.random.default_rng(21)
    directions = rng.normal(size=(3000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    points = directions * rng.uniform(0.5, 2.0, (3000, 1))
    pixels = np.stack([c.project_from_rig(points) for c in rig.cameras])
    with np.errstate(invalid="ignore"):
        inside = np.all(np.isfinite(pixels), axis=(0, 2)) & \
            np.all((pixels >= 0) & (pixels <= 1023), axis=(0, 2))
    return rig, points[inside], pixels[:, inside]


def test_points_beyond_90_degrees_are_exact(fisheye):
    rig, points, pixels = fisheye
    behind = points[:, 2] < 0
    assert behind.sum() > 100
    estimate = triangulate(rig, pixels)
    assert np.all(estimate.status == PointStatus.OK)
    assert np.max(np.linalg.norm(estimate.points - points, axis=1)) < EXACT_M


def test_covariance_is_honest_beyond_90_degrees(fisheye):
    """Mean of e^T Sigma^-1 e over noisy trials is 3 (chi-square, 3 dof): over n ~ 1800
    points its standard error is sqrt(6 / n) ~ 0.06; 0.3 is 5 of them.  (The points stay
    within 2 m of the 1024 px lenses, where the first-order covariance holds: at 512 px
    and 3 m depth errors leave the linear regime and the mean rises to ~3.8.)"""
    rig, points, pixels = fisheye
    rng = np.random.default_rng(5)
    behind = points[:, 2] < 0
    chi = []
    for _ in range(3):
        noisy = pixels + rng.normal(0, PIXEL_SIGMA_PX, pixels.shape)
        estimate = triangulate(rig, noisy, pixel_sigma_px=PIXEL_SIGMA_PX)
        keep = behind & estimate.ok & np.all(np.isfinite(estimate.covariance), axis=(1, 2))
        error = estimate.points[keep] - points[keep]
        chi.append(np.einsum("ni,nij,nj->n", error, np.linalg.inv(estimate.covariance[keep]),
                             error))
    chi = np.concatenate(chi)
    assert len(chi) > 1000
    assert abs(np.mean(chi) - 3.0) < 0.3


def _ray_arguments(rig):
    return dict(models=[c.model for c in rig.cameras], params=[c.params for c in rig.cameras],
                R_cam_from_world=np.stack([c.cam_from_rig.R for c in rig.cameras]),
                t_cam_from_world=np.stack([c.cam_from_rig.t for c in rig.cameras]))


def test_ray_statuses(fisheye):
    rig, points, pixels = fisheye
    # One view only; both rays parallel (a point at infinity along the optical axis);
    # a point on the far side of camera 0's ray (its pixel is the antipode's).
    far = np.array([0.0, 0.0, 1e9])
    parallel = np.stack([c.project_from_rig(far) for c in rig.cameras])
    lonely = pixels[:, 0].copy()
    lonely[1] = np.nan
    result = calib_triangulation.triangulate_rays(
        np.stack([lonely, parallel], axis=1), **_ray_arguments(rig),
        min_parallax_rad=1e-6)
    assert result.status.tolist() == [TriangulationStatus.TOO_FEW_VIEWS,
                                      TriangulationStatus.PARALLEL_RAYS]
    assert np.all(np.isnan(result.points))
    # A point 2 m ahead seen by camera 1, and by camera 0 looking the other way: the
    # rays' nearest point lies behind camera 0's ray.
    ahead = np.array([0.3, 0.0, 2.0])
    wrong = np.stack([rig.cameras[0].project_from_rig(-ahead),
                      rig.cameras[1].project_from_rig(ahead)])
    result = calib_triangulation.triangulate_rays(wrong[:, None], **_ray_arguments(rig),
                                                  refine_iterations=0)
    assert result.status[0] == TriangulationStatus.BEHIND_CAMERA


def test_epipolar_gate_holds_beyond_90_degrees(fisheye):
    """recon.matching's gate on a fisheye pair: exact matches (behind the cameras too)
    are ~0 px off their epipolar planes; mismatched pairs are far."""
    rig, points, pixels = fisheye
    distance = sampson_distance(rig, (0, 1), pixels[0], pixels[1])
    assert np.all(np.isfinite(distance)) and np.max(distance) < 1e-6
    shuffled = sampson_distance(rig, (0, 1), pixels[0], pixels[1][::-1])
    assert np.median(shuffled) > 10 * MatchOptions().max_epipolar_px
