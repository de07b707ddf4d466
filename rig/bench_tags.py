"""Benchmark of the AprilGrid detector against raw libapriltag and cv2.aruco on renders.

    .venv/bin/python -m rigcal.bench tags

Renders (targets.render) Kalibr's 6x6 AprilGrid (tag36h11, 88 mm tags, spacing 0.3, corner
squares) through a 752x480 pinhole camera (f = 460 px, EuRoC-like; tags ~25-40 px) at tilts
0/30/45/60 degrees, blur sigma 0.5/1.0/1.5 px with noise 1/2/3 % of full scale (one image per
pair and tilt; a random tilt axis and roll), once with Kalibr's 2-bit tag border and once with
a 1-bit border.  Ground truth = the exact images of the tag corners.  Rows:

  rigcal                  targets.apriltag.detect_aprilgrid (default AprilGrid passes, edge
                          refinement, grid completion)
  raw libapriltag         one pass, libapriltag's own edge refinement (decimate 2, no
                          dilation), with the family's border widened to the print's
  cv2.aruco APRILTAG      cv2.aruco.detectMarkers, DICT_APRILTAG_36h11,
                          CORNER_REFINE_APRILTAG, markerBorderBits = the print's border

detected = correct tags / fully visible tags (a tag counts as correct when its id is on the grid
and its corners lie within 3 px of the truth; others are counted as wrong).  Errors are
|measured - true| corner distances in pixels over correct tags; bias = |mean error vector|;
ms = wall time per image (min of 2 runs).
The benchmark lives in rig/ because it builds cameras with calib/ (targets/ imports none of it).
"""
from __future__ import annotations

import dataclasses
import functools
import math

import cv2
import numpy as np

from rigcal.bench import timed

SIZE = (752, 480)
FOCAL_PX = 460.0
DISTANCE_M = 0.95
TILTS_DEG = (0, 30, 45, 60)
BLURS_PX = (0.5, 1.0, 1.5)
NOISES = (0.01, 0.02, 0.03)
BORDERS = (2, 1)
FACING_CAMERA = np.diag([1.0, -1.0, -1.0])
CORRECT_WITHIN_PX = 3.0   # a detection farther than this from its id's truth is a wrong one


@dataclasses.dataclass(frozen=True)
class Scene:
    tilt_deg: int
    border_bits: int
    image: np.ndarray      # (H, W) uint8
    truth: np.ndarray      # (T, 4, 2) true corners, libapriltag/Kalibr corner order
    visible: np.ndarray    # (T,) bool: all four corners inside the image
    spec: object           # AprilGridSpec


@dataclasses.dataclass(frozen=True)
class MethodResult:
    ids: np.ndarray        # (N,)
    corners: np.ndarray    # (N, 4, 2)
    seconds: float


def _scenes(seed: int, tilts=TILTS_DEG) -> list[Scene]:
    from rigcal import calib
    from rigcal.calib.poses import matrix_from_rotvec
    from rigcal.targets import render
    from rigcal.targets.spec import AprilGridSpec
    params = np.array([FOCAL_PX, FOCAL_PX, (SIZE[0] - 1) / 2, (SIZE[1] - 1) / 2])
    project = functools.partial(calib.project, model="pinhole", params=params)
    unproject = functools.partial(calib.unproject, model="pinhole", params=params)
    rays = render.ray_grids(unproject, SIZE)
    rng = np.random.default_rng(seed)
    scenes = []
    for border in BORDERS:
        spec = AprilGridSpec(borderBits=border)
        corners = spec.corner_positions()
        for tilt in tilts:
            for blur, noise in zip(BLURS_PX, NOISES):
                axis_angle = rng.uniform(0, 2 * np.pi)
                axis = np.array([math.cos(axis_angle), math.sin(axis_angle), 0.0])
                # Board y up -> camera y down, the printed side facing the camera.
                R = matrix_from_rotvec(axis * math.radians(tilt)) @ matrix_from_rotvec(
                    np.array([0.0, 0.0, rng.uniform(-0.5, 0.5)])) @ FACING_CAMERA
                t = np.array([0.0, 0.0, DISTANCE_M]) - R @ corners.mean(axis=0)
                options = render.RenderOptions(blur_sigma_px=blur, read_noise=noise)
                image = render.render(spec, (R, t), unproject=unproject, image_size=SIZE,
                                      project=project, rays=rays, options=options,
                                      noise_rng=np.random.default_rng(
                                          [seed, border, tilt, int(blur * 10)])).image
                truth = project(corners @ R.T + t).reshape(-1, 4, 2)
                inside = ((truth >= 1) & (truth <= np.array(SIZE) - 2)).all(axis=(1, 2))
                scenes.append(Scene(tilt, border, _as_u8(image), truth, inside, spec))
    return scenes


def _as_u8(image: np.ndarray) -> np.ndarray:
    if image.dtype == np.uint8:
        return image
    scale = 255.0 if image.max() <= 1.0 else 1.0
    return np.clip(np.rint(image * scale), 0, 255).astype(np.uint8)


def _rigcal(scene: Scene) -> MethodResult:
    from rigcal.targets.apriltag import APRILGRID_PASSES, AprilTagOptions, detect_aprilgrid
    options = AprilTagOptions(black_border_bits=scene.border_bits, passes=APRILGRID_PASSES)
    tag_corners = scene.spec.corner_positions().reshape(-1, 4, 3)
    found, seconds = timed(lambda: detect_aprilgrid(scene.image, tag_corners, options=options))
    return MethodResult(found.ids, found.corners, seconds)


def _raw_libapriltag(scene: Scene) -> MethodResult:
    from rigcal.targets import _apriltag
    detector = _apriltag.Detector("tag36h11", scene.border_bits, _apriltag.DetectorOptions())
    (ids, _, _, corners, _, _), seconds = timed(lambda: detector.detect(scene.image))
    return MethodResult(ids.astype(int), corners, seconds)


def _aruco(scene: Scene) -> MethodResult:
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    params = cv2.aruco.DetectorParameters_create()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_APRILTAG
    params.markerBorderBits = scene.border_bits
    (corners, ids, _), seconds = timed(
        lambda: cv2.aruco.detectMarkers(scene.image, dictionary, parameters=params))
    if ids is None:
        return MethodResult(np.zeros(0, int), np.zeros((0, 4, 2)), seconds)
    # OpenCV 4.6's DICT_APRILTAG_36h11 returns the upright tag's bottom-right, bottom-left,
    # top-left, top-right (measured on these renders): reorder to libapriltag's BL, BR, TR, TL.
    quads = np.array(corners, float).reshape(-1, 4, 2)[:, [1, 0, 3, 2]]
    return MethodResult(ids.reshape(-1).astype(int), quads, seconds)


METHODS = {"rigcal": _rigcal, "raw libapriltag": _raw_libapriltag,
           "cv2.aruco APRILTAG": _aruco}


def _score(scene: Scene, result: MethodResult):
    """(errors (M*4, 2) of correct visible tags, correct count, wrong count)."""
    on_grid = (result.ids >= 0) & (result.ids < len(scene.truth))
    errors, correct, wrong = [], 0, int((~on_grid).sum())
    for tag, quad in zip(result.ids[on_grid], result.corners[on_grid]):
        e = quad - scene.truth[tag]
        if np.linalg.norm(e, axis=1).max() > CORRECT_WITHIN_PX:
            wrong += 1
        elif scene.visible[tag]:
            correct += 1
            errors.append(e)
    return (np.concatenate(errors) if errors else np.zeros((0, 2))), correct, wrong


def _row(label: str, e: np.ndarray, correct: int, total: int, wrong: int, ms: float) -> str:
    stats = "– | – | –"
    if len(e):
        norms = np.linalg.norm(e, axis=1)
        stats = (f"{np.sqrt(np.mean(norms ** 2)):.4f} | {np.percentile(norms, 95):.4f} | "
                 f"{np.linalg.norm(e.mean(axis=0)):.4f}")
    return f"| {label} | {correct}/{total} ({100 * correct / total:.1f} %) | {wrong} | {stats} | {ms:.1f} |"


def bench_tags(*, seed: int = 4, quick: bool = False) -> str:
    """Markdown table: per border, tilt and method, detection rate, corner RMS / p95, bias, ms."""
    scenes = _scenes(seed, tilts=(0, 60) if quick else TILTS_DEG)
    rows = ["| border bits | tilt (deg) | method | detected | wrong | RMS (px) | p95 (px) | "
            "|bias| (px) | ms / image |", "|---|---|---|---|---|---|---|---|---|"]
    for border in BORDERS:
        for tilt in sorted({s.tilt_deg for s in scenes}):
            group = [s for s in scenes if s.tilt_deg == tilt and s.border_bits == border]
            total = sum(int(s.visible.sum()) for s in group)
            for name, method in METHODS.items():
                errors, correct, wrong, times = [], 0, 0, []
                for scene in group:
                    result = method(scene)
                    e, c, w = _score(scene, result)
                    errors.append(e)
                    correct, wrong = correct + c, wrong + w
                    times.append(result.seconds)
                rows.append(_row(f"{border} | {tilt} | {name}", np.concatenate(errors), correct,
                                 total, wrong, 1e3 * np.mean(times)))
    return (f"### AprilGrid corners, {SIZE[0]}x{SIZE[1]} renders, 6x6 tag36h11 grid with corner "
            f"squares, blur {'/'.join(map(str, BLURS_PX))} px, noise "
            f"{'/'.join(f'{100 * n:.0f}' for n in NOISES)} % (3 images per tilt and border, "
            f"seed {seed})\n\n" + "\n".join(rows) + "\n")


if __name__ == "__main__":
    print(bench_tags())
