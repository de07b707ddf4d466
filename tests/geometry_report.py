"""Prints the accuracy numbers of the multiple-view geometry primitives (calib/
linear, pnp, triangulation, absolute_orientation) quoted in the README.

    .venv/bin/python tests/geometry_report.py

Synthetic scenes are seeded (same generators as the tests); the real-data lines
need ../shared/data and are skipped without it.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

import test_linear as tl
import test_pnp as tp
import test_triangulation as tt
from conftest import SHARED_DATA
from rigcal.calib import linear, models, pnp, project
from rigcal.calib import triangulation as tri
from rigcal.calib.absolute_orientation import absolute_orientation


def exact_linear() -> None:
    rng = np.random.default_rng(20021209)
    points = tl.two_plane_target()
    R, t = tl.look_at_pose(rng, points.mean(axis=0), 0.8)
    for name, method, zero_skew, K in [("dlt", linear.dlt, False, tl.K_SKEW),
                                       ("toscani", linear.toscani, False, tl.K_SKEW),
                                       ("toscani zero-skew", linear.toscani, True, tl.K_NO_SKEW)]:
        result = method(points, tl.project(K, R, t, points), zero_skew=zero_skew)
        print(f"exact  {name:18s} K rel err {tl.relative_error(result.K, K):.1e}  "
              f"R err {np.abs(result.R_cam_from_target - R).max():.1e}")
    planes, pixels = tl.plane_views(rng, tl.K_SKEW, 3)
    print(f"exact  zhang (3 views)     K rel err "
          f"{tl.relative_error(linear.zhang(planes, pixels).K, tl.K_SKEW):.1e}")


def exact_pnp() -> None:
    rng = np.random.default_rng(20021209)
    worst = 0.0
    for info in models():
        params = tp.typical_params(info.name)
        points, R, t = tp.scene(rng)
        pixels = project(points @ R.T + t, info.name, params)
        result = pnp.solve_pnp(points, pixels, model=info.name, params=params)
        worst = max(worst, np.abs(result.t_cam_from_target - t).max())
    print(f"exact  pnp, all {len(models())} models   worst |t err| {worst:.1e} m")


def hartley_sturm_vs_others() -> None:
    rows = []
    for seed in range(5):
        rng = np.random.default_rng(seed)
        X = tt.points(rng)
        x0 = tt.pinhole(tt.P0, X) + rng.normal(0, 1.0, X[:, :2].shape)
        x1 = tt.pinhole(tt.P1, X) + rng.normal(0, 1.0, X[:, :2].shape)
        rows.append([
            tt.mean_reprojection(tri.triangulate_two_view(x0, x1, tt.P0, tt.P1).points, x0, x1),
            tt.mean_reprojection(tri.triangulate_linear(np.stack([x0, x1]),
                                                        np.stack([tt.P0, tt.P1])).points, x0, x1),
            tt.mean_reprojection(tri.triangulate_midpoint(x0, x1, tt.P0, tt.P1), x0, x1)])
    rows = np.array(rows)
    print("noisy  two-view, 1 px, 5 seeds x 500 points: mean |x0-x0'|^2+|x1-x1'|^2 (px^2)")
    for name, column in zip(["hartley-sturm", "linear", "midpoint"], rows.T):
        print(f"       {name:14s} " + " ".join(f"{value:.5f}" for value in column))


def absolute_orientation_exact() -> None:
    rng = np.random.default_rng(20021209)
    R = Rotation.from_rotvec(rng.normal(0, 1.5, 3)).as_matrix()
    b = rng.uniform(-1, 1, (30, 3))
    fit = absolute_orientation(0.37 * b @ R.T + [1.0, 2.0, 3.0], b, with_scale=True)
    print(f"exact  absolute orientation R err {np.abs(fit.R_a_from_b - R).max():.1e}  "
          f"scale err {abs(fit.scale - 0.37):.1e}")


def vgg_house() -> None:
    if not SHARED_DATA.is_dir():
        print("real   (../shared/data absent: skipped)")
        return
    from vgg_house_data import load_house
    house = load_house(SHARED_DATA)
    ratios = []
    for view in range(10):
        seen = np.all(np.isfinite(house.observations[view]), axis=1)
        points, pixels = house.points[seen], house.observations[view][seen]
        published = linear.reprojection_rms(house.P[view], points, pixels)
        ratios.append([linear.dlt(points, pixels).rms_px / published,
                       linear.toscani(points, pixels, zero_skew=False).rms_px / published])
    ratios = np.array(ratios)
    print(f"real   VGG house, DLT / Toscani RMS over published cameras' RMS: worst "
          f"{ratios[:, 0].max():.4f} / {ratios[:, 1].max():.4f}")
    linear_result = tri.triangulate_linear(house.observations, house.P)
    cameras = [linear.decompose_projection(P) for P in house.P]
    refined = tri.triangulate_views(
        house.observations, models=["pinhole_skew"] * 10,
        params=[[c.K[0, 0], c.K[1, 1], c.K[0, 2], c.K[1, 2], c.K[0, 1]] for c in cameras],
        R_cam_from_world=np.stack([c.R for c in cameras]),
        t_cam_from_world=np.stack([c.t for c in cameras]))
    for name, result in (("linear", linear_result), ("gauss-newton", refined)):
        distance = np.linalg.norm(result.points - house.points, axis=1)
        print(f"real   VGG house 672 points, {name:12s}: median distance to published "
              f"{np.median(distance):.1e} (scene ~6 units), median RMS "
              f"{np.median(result.reprojection_error):.3f} px")


if __name__ == "__main__":
    exact_linear()
    exact_pnp()
    absolute_orientation_exact()
    hartley_sturm_vs_others()
    vgg_house()
