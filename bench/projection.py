"""Projection benchmark: rigcal.calib.project vs mrcal.project vs cv2.projectPoints.

    .venv/bin/python -m bench projection
"""
from __future__ import annotations

import numpy as np

from bench.timing import best_time


def bench_projection(*, points: int = 1_000_000, seed: int = 1) -> str:
    """Projection of `points` random points through OpenCV-family models, with and
    without gradients: rigcal.calib.project vs mrcal.project vs cv2.projectPoints."""
    import cv2
    import mrcal

    from rigcal import calib

    rng = np.random.default_rng(seed)
    xyz = np.concatenate([rng.uniform(-0.5, 0.5, (points, 2)), np.ones((points, 1))], 1)
    xyz *= rng.uniform(1, 4, (points, 1))
    rows = ["| model | gradients | rigcal ms | mrcal ms | OpenCV ms | mrcal/rigcal | "
            "OpenCV/rigcal | max abs diff vs mrcal (px) |",
            "|---|---|---|---|---|---|---|---|"]
    for model in ("opencv4", "opencv8", "opencv12"):
        info = calib.model_info(model)
        params = np.array([1200, 1190, 640, 512] + [0.01 * (-1) ** i for i in
                                                    range(info.opencv_num_distortion)])
        K = np.array([[params[0], 0, params[2]], [0, params[1], params[3]], [0, 0, 1.0]])
        zeros = np.zeros(3)
        for gradients in (False, True):
            ours = best_time(lambda: calib.project(xyz, model, params, get_gradients=gradients))
            theirs = best_time(lambda: mrcal.project(xyz, info.mrcal_lensmodel, params,
                                                     get_gradients=gradients))
            opencv = best_time(lambda: cv2.projectPoints(xyz, zeros, zeros, K, params[4:]))
            diff = np.max(np.abs(calib.project(xyz, model, params) -
                                 mrcal.project(xyz, info.mrcal_lensmodel, params)))
            # cv2.projectPoints' Python binding always returns (so computes) its
            # Jacobian, so the same call stands for both rows.
            rows.append(f"| {model} | {'yes' if gradients else 'no'} | {1e3 * ours:.1f} | "
                        f"{1e3 * theirs:.1f} | {1e3 * opencv:.1f} | {theirs / ours:.2f} | "
                        f"{opencv / ours:.2f} | {diff:.1e} |")
    return (f"### Projection, {points:,} points (min of 5 runs)\n\n" + "\n".join(rows) + "\n")
