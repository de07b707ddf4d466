"""Benchmark of the disk detector against cv2.findCirclesGrid on rendered disk grids.

    .venv/bin/python -m bench disks [--quick]

Renders (targets.render) a 9x7 disk grid (40 mm pitch, 12 mm radius, orientation dot)
through a 1280x1024 pinhole camera (f = 1400 px) at tilts 0..60 degrees, blur sigma
0.5/1.0/1.5 px and noise 1/2/3 % of full scale; ground truth = the exact images of the
disk centres. Rows per tilt: rigcal's default fit (intensity), its dual-conic and
edge-point fits, each with the perspective bias removed (targets.disk_bias.perspective_bias
at the true camera and pose, as a converged calibration would) and the default also
without it; cv2.findCirclesGrid (symmetric grid, SimpleBlobDetector with its area window
opened to the disks and closed to the dot; its points matched to the nearest true
centre) raw, as a user gets it, and with rigcal's bias correction applied to it.
Errors are |measured - true| in pixels; bias = |mean error vector|.

Timing: per image, rigcal (default options) and cv2.findCirclesGrid are run alternately
`repeats` times and each keeps its best wall-clock and best CPU (time.process_time) time;
the table gives the mean over the images of a tilt, and the machine's load average
(shared machines make wall-clock pessimistic; compare the ratios, measured in one run).
The other fits are timed once (their ms are indicative only).
The summary states issue 4's targets at 60 degrees: RMS <= 0.02 px, |bias| <= 0.005 px
(bias removed), >= 3x lower RMS than cv2.findCirclesGrid, and no slower than it.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import cv2
import numpy as np

from bench.renders import pinhole_camera, tilted
from bench.timing import Seconds, best_of, load_average


SIZE = (1280, 1024)
FOCAL_PX = 1400.0
TILTS_DEG = (0, 30, 45, 60)
BLURS_PX = (0.5, 1.0, 1.5)
NOISES = (0.01, 0.02, 0.03)


def _scenes(seed: int, tilts=TILTS_DEG):
    """[(tilt, image, truth ProjectedDisks, spec)] rendered with known geometry, for the
    tilts asked (each tilt's scenes are the same whichever others are asked)."""
    from rigcal.targets import disk_bias, render
    from rigcal.targets.specs.disk_grids import DiskGridSpec
    spec = DiskGridSpec(cols=9, rows=7, spacing=0.04, radius=0.012, margin=0.03)
    project, unproject, rays = pinhole_camera(FOCAL_PX, SIZE)
    rng = np.random.default_rng(seed)
    scenes = []
    for tilt in TILTS_DEG:
        for blur, noise in zip(BLURS_PX, NOISES):
            R = tilted(rng, tilt, max_roll_rad=0.3)
            t = np.array([rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), 0.55]) \
                - R @ spec.points().mean(axis=0)
            if tilt not in tilts:            # the poses are drawn all the same: same scenes
                continue
            options = render.RenderOptions(blur_sigma_px=blur, read_noise=noise)
            image = render.render(spec, (R, t), unproject=unproject, image_size=SIZE,
                                  project=project, rays=rays, options=options,
                                  noise_rng=np.random.default_rng([seed, tilt, int(blur * 10)])).image
            scenes.append((tilt, image, disk_bias.perspective_bias(project, R, t, spec.circles()),
                           spec))
    return scenes


def _rigcal_errors(found, truth) -> dict[str, np.ndarray]:
    raw = found.centres - truth.centres[found.ids]
    return {"bias removed": raw - truth.bias[found.ids], "no bias removal": raw}


def _opencv_detect(image, truth, spec):
    """cv2.findCirclesGrid's points (P, 2), or None."""
    areas = math.pi * truth.ellipses[:, 2] * truth.ellipses[:, 3]
    params = cv2.SimpleBlobDetector_Params()
    params.minArea, params.maxArea = 0.5 * areas.min(), 2.0 * areas.max()   # dots are 1/4
    detector = cv2.SimpleBlobDetector_create(params)
    ok, points = cv2.findCirclesGrid(image, (spec.cols, spec.rows),
                                     flags=cv2.CALIB_CB_SYMMETRIC_GRID, blobDetector=detector)
    return points.reshape(-1, 2) if ok else None


def _opencv_errors(points, truth) -> dict[str, np.ndarray]:
    if points is None:
        return {"": np.zeros((0, 2)), "rigcal's bias correction applied": np.zeros((0, 2))}
    nearest = np.argmin(np.linalg.norm(points[:, None] - truth.centres[None], axis=2), axis=1)
    raw = points - truth.centres[nearest]
    return {"": raw, "rigcal's bias correction applied": raw - truth.bias[nearest]}


DEFAULT = "rigcal"
PEER = "cv2.findCirclesGrid"
OTHER_FITS = ("dual", "edges")


class Stats(NamedTuple):
    found: int
    total: int
    rms: float
    p95: float
    bias: float


def _stats(errors: np.ndarray, total: int) -> Stats:
    if len(errors) == 0:
        return Stats(0, total, math.nan, math.nan, math.nan)
    norms = np.linalg.norm(errors, axis=1)
    return Stats(len(errors), total, float(np.sqrt(np.mean(norms ** 2))),
                 float(np.percentile(norms, 95)), float(np.linalg.norm(errors.mean(axis=0))))


def _row(tilt, name, st: Stats, timing: Seconds | None) -> str:
    ms = "– | –" if timing is None else f"{1e3 * timing.wall:.0f} | {1e3 * timing.cpu:.0f}"
    if st.found == 0:
        return f"| {tilt} | {name} | 0/{st.total} | – | – | – | {ms} |"
    return (f"| {tilt} | {name} | {st.found}/{st.total} | {st.rms:.4f} | {st.p95:.4f} | "
            f"{st.bias:.4f} | {ms} |")


def _measure_tilt(group, repeats: int):
    """{row name: (errors (E, 2), Seconds or None)} for the scenes of one tilt."""
    from rigcal.targets import disk_ellipses, disks
    errors: dict[str, list] = {}
    times: dict[str, list] = {DEFAULT: [], PEER: []}
    for _, image, truth, spec in group:
        found, t_ours = best_of(lambda: disks.detect_disks(image, spec), repeats=1)
        points, t_peer = best_of(lambda: _opencv_detect(image, truth, spec), repeats=1)
        for _ in range(repeats - 1):                 # interleaved: the same load for both
            t_ours = Seconds(*np.minimum(t_ours, best_of(
                lambda: disks.detect_disks(image, spec), repeats=1)[1]))
            t_peer = Seconds(*np.minimum(t_peer, best_of(
                lambda: _opencv_detect(image, truth, spec), repeats=1)[1]))
        times[DEFAULT].append(t_ours)
        times[PEER].append(t_peer)
        for variant, e in _rigcal_errors(found, truth).items():
            errors.setdefault(f"{DEFAULT} ({disk_ellipses.DiskOptions().fit}), {variant}",
                              []).append(e)
        for fit in OTHER_FITS:
            other, t = best_of(lambda: disks.detect_disks(
                image, spec, options=disk_ellipses.DiskOptions(fit=fit)), repeats=1)
            name = f"{DEFAULT} ({fit}), bias removed"
            errors.setdefault(name, []).append(_rigcal_errors(other, truth)["bias removed"])
            times.setdefault(name, []).append(t)
        for variant, e in _opencv_errors(points, truth).items():
            errors.setdefault(f"{PEER}, {variant}" if variant else PEER, []).append(e)
    timing_of = {f"{DEFAULT} ({disk_ellipses.DiskOptions().fit}), bias removed": times[DEFAULT],
                 PEER: times[PEER]}
    timing_of.update({k: v for k, v in times.items() if k not in (DEFAULT, PEER)})
    return {name: (np.concatenate(e), Seconds(*np.mean(timing_of[name], axis=0))
                   if name in timing_of else None) for name, e in errors.items()}


def bench_disks(*, seed: int = 4, quick: bool = False, repeats: int = 3) -> str:
    """Markdown table: per tilt and method, detection rate, centre error RMS / p95, bias,
    ms per image (wall, CPU); then the ratios to cv2.findCirclesGrid and issue 4's targets.
    quick: tilts 0 and 60 only, 2 repeats."""
    tilts = (0, 60) if quick else TILTS_DEG
    scenes = _scenes(seed, tilts)
    load_before = load_average()
    header = ["| tilt (deg) | method | detected | RMS (px) | p95 (px) | |bias| (px) | "
              "wall ms / image | CPU ms / image |", "|---|---|---|---|---|---|---|---|"]
    rows, ratios, results = list(header), [], {}
    for tilt in tilts:
        group = [s for s in scenes if s[0] == tilt]
        total = sum(len(s[2].centres) for s in group)
        measured = _measure_tilt(group, 2 if quick else repeats)
        results[tilt] = {name: (_stats(e, total), t) for name, (e, t) in measured.items()}
        for name, (st, t) in results[tilt].items():
            rows.append(_row(tilt, name, st, t))
        ours_name = next(n for n in results[tilt] if n.startswith(DEFAULT) and
                         n.endswith("bias removed") and "(dual)" not in n and "(edges)" not in n)
        ours, t_ours = results[tilt][ours_name]
        peer, t_peer = results[tilt][PEER]
        ratios.append(f"| {tilt} | {peer.rms / ours.rms:.1f} | {t_peer.wall / t_ours.wall:.2f} | "
                      f"{t_peer.cpu / t_ours.cpu:.2f} |")
    summary = _targets(results[max(tilts)], max(tilts))
    return (f"### Disk centres, {SIZE[0]}x{SIZE[1]} renders, 9x7 grid, blur "
            f"{'/'.join(map(str, BLURS_PX))} px, noise {'/'.join(f'{100 * n:.0f}' for n in NOISES)} %"
            f" (3 images per tilt, seed {seed}; load average {load_before} before, "
            f"{load_average()} after)\n\n" + "\n".join(rows) + "\n\n"
            "| tilt (deg) | RMS cv2 / rigcal | wall time cv2 / rigcal | CPU time cv2 / rigcal |\n"
            "|---|---|---|---|\n" + "\n".join(ratios) + "\n\n" + summary)


# issue 4's targets for disk centres (bias removed), at the steepest tilt
TARGET_RMS_PX = 0.02
TARGET_BIAS_PX = 0.005
TARGET_RMS_RATIO = 3.0


def _targets(results, tilt) -> str:
    ours_name = next(n for n in results if n.startswith(DEFAULT) and n.endswith("bias removed")
                     and "(dual)" not in n and "(edges)" not in n)
    (ours, t_ours), (peer, t_peer) = results[ours_name], results[PEER]
    checks = [
        (f"RMS <= {TARGET_RMS_PX} px", ours.rms <= TARGET_RMS_PX, f"{ours.rms:.4f} px"),
        (f"|bias| <= {TARGET_BIAS_PX} px", ours.bias <= TARGET_BIAS_PX, f"{ours.bias:.4f} px"),
        (f">= {TARGET_RMS_RATIO:.0f}x lower RMS than cv2", peer.rms >= TARGET_RMS_RATIO * ours.rms,
         f"{peer.rms / ours.rms:.1f}x"),
        ("no slower than cv2 (wall)", t_ours.wall <= t_peer.wall,
         f"{1e3 * t_ours.wall:.0f} vs {1e3 * t_peer.wall:.0f} ms"),
        ("no slower than cv2 (CPU)", t_ours.cpu <= t_peer.cpu,
         f"{1e3 * t_ours.cpu:.0f} vs {1e3 * t_peer.cpu:.0f} ms"),
    ]
    lines = [f"Issue 4's targets at {tilt} degrees ({ours_name}):"]
    lines += [f"- {label}: {'met' if ok else 'NOT met'} ({value})" for label, ok, value in checks]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(bench_disks())
