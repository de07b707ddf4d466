"""Benchmark of the disk detector against cv2.findCirclesGrid on rendered disk grids.

    .venv/bin/python -m rigcal.bench disks

Renders (targets.render) a 9x7 disk grid (40 mm pitch, 12 mm radius, orientation dot)
through a 1280x1024 pinhole camera (f = 1400 px) at tilts 0..60 degrees, blur sigma
0.5/1.0/1.5 px and noise 1/2/3 % of full scale; ground truth = the exact images of the
disk centres. Rows: rigcal with the dual-conic fit and with the edge-point fit, each with
the perspective bias removed (targets.disks.perspective_bias at the true camera and pose,
as a converged calibration would) and without the correction, and
cv2.findCirclesGrid (symmetric grid, SimpleBlobDetector with its area window opened to
the disks and closed to the dot), whose points are matched to the nearest true centre.
Errors are |measured - true| in pixels; bias = |mean error vector|; ms = wall time per
image (min of 2 runs; the raw and the bias-removed rows of a fit share one detection).

The benchmark lives in rig/ because it builds cameras with calib/ (targets/ imports none of it).
"""
from __future__ import annotations

import functools
import math

import cv2
import numpy as np

from rigcal.bench import timed

SIZE = (1280, 1024)
TILTS_DEG = (0, 30, 45, 60)
BLURS_PX = (0.5, 1.0, 1.5)
NOISES = (0.01, 0.02, 0.03)


def _scenes(seed: int):
    """[(tilt, image, truth ProjectedDisks, spec)] rendered with known geometry."""
    from rigcal import calib
    from rigcal.calib.poses import matrix_from_rotvec
    from rigcal.targets import disks, render
    from rigcal.targets.spec import DiskGridSpec
    spec = DiskGridSpec(cols=9, rows=7, spacing=0.04, radius=0.012, margin=0.03)
    params = np.array([1400.0, 1400.0, (SIZE[0] - 1) / 2, (SIZE[1] - 1) / 2])
    project = functools.partial(calib.project, model="pinhole", params=params)
    unproject = functools.partial(calib.unproject, model="pinhole", params=params)
    rays = render.ray_grids(unproject, SIZE)
    rng = np.random.default_rng(seed)
    scenes = []
    for tilt in TILTS_DEG:
        for blur, noise in zip(BLURS_PX, NOISES):
            axis_angle = rng.uniform(0, 2 * np.pi)
            axis = np.array([math.cos(axis_angle), math.sin(axis_angle), 0.0])
            R = matrix_from_rotvec(axis * math.radians(tilt)) @ matrix_from_rotvec(
                np.array([0.0, 0.0, rng.uniform(-0.3, 0.3)]))
            t = np.array([rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), 0.55]) \
                - R @ spec.points().mean(axis=0)
            options = render.RenderOptions(blur_sigma_px=blur, read_noise=noise)
            image = render.render(spec, (R, t), unproject=unproject, image_size=SIZE,
                                  project=project, rays=rays, options=options,
                                  noise_rng=np.random.default_rng([seed, tilt, int(blur * 10)])).image
            scenes.append((tilt, image, disks.perspective_bias(project, R, t, spec.circles()),
                           spec))
    return scenes


def _rigcal(fit: str):
    """One detection per image gives both rows of a fit: bias removed and raw."""
    from rigcal.targets import disks

    def run(image, truth, spec):
        found, seconds = timed(lambda: disks.detect_disks(image, spec,
                                                           options=disks.DiskOptions(fit=fit)))
        raw = found.centres - truth.centres[found.ids]
        return {"bias removed": raw - truth.bias[found.ids], "no bias removal": raw}, seconds
    return run


def _opencv(image, truth, spec):
    areas = math.pi * truth.ellipses[:, 2] * truth.ellipses[:, 3]
    params = cv2.SimpleBlobDetector_Params()
    params.minArea, params.maxArea = 0.5 * areas.min(), 2.0 * areas.max()   # dots are 1/4
    detector = cv2.SimpleBlobDetector_create(params)
    (ok, points), seconds = timed(lambda: cv2.findCirclesGrid(
        image, (spec.cols, spec.rows), flags=cv2.CALIB_CB_SYMMETRIC_GRID, blobDetector=detector))
    if not ok:
        return np.zeros((0, 2)), seconds
    points = points.reshape(-1, 2)
    nearest = np.argmin(np.linalg.norm(points[:, None] - truth.centres[None], axis=2), axis=1)
    return points - truth.centres[nearest], seconds


def _single(method):
    def run(image, truth, spec):
        errors, seconds = method(image, truth, spec)
        return {"": errors}, seconds
    return run


METHODS = {
    "rigcal dual-conic": _rigcal("dual"),
    "rigcal edge fit": _rigcal("edges"),
    "cv2.findCirclesGrid": _single(_opencv),
}


def _row(tilt, name, e, total, ms) -> str:
    if len(e) == 0:
        return f"| {tilt} | {name} | 0/{total} | – | – | – | {ms:.0f} |"
    norms = np.linalg.norm(e, axis=1)
    return (f"| {tilt} | {name} | {len(e)}/{total} | {np.sqrt(np.mean(norms ** 2)):.4f}"
            f" | {np.percentile(norms, 95):.4f} | {np.linalg.norm(e.mean(axis=0)):.4f}"
            f" | {ms:.0f} |")


def bench_disks(*, seed: int = 4) -> str:
    """Markdown table: per tilt and method, detection rate, centre error RMS / p95, bias, ms."""
    scenes = _scenes(seed)
    rows = ["| tilt (deg) | method | detected | RMS (px) | p95 (px) | |bias| (px) | ms / image |",
            "|---|---|---|---|---|---|---|"]
    for tilt in TILTS_DEG:
        group = [s for s in scenes if s[0] == tilt]
        total = sum(len(s[2].centres) for s in group)
        for name, method in METHODS.items():
            errors, times = {}, []
            for _, image, truth, spec in group:
                variants, seconds = method(image, truth, spec)
                for variant, e in variants.items():
                    errors.setdefault(variant, []).append(e)
                times.append(seconds)
            for variant, e in errors.items():
                label = f"{name}, {variant}" if variant else name
                rows.append(_row(tilt, label, np.concatenate(e), total, 1e3 * np.mean(times)))
    return (f"### Disk centres, {SIZE[0]}x{SIZE[1]} renders, 9x7 grid, blur "
            f"{'/'.join(map(str, BLURS_PX))} px, noise {'/'.join(f'{100 * n:.0f}' for n in NOISES)} %"
            f" (3 images per tilt, seed {seed})\n\n" + "\n".join(rows) + "\n")


if __name__ == "__main__":
    print(bench_disks())
