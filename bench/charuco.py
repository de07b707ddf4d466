"""Benchmark of the ChArUco detector against cv2.aruco's on renders with exact corners.

    .venv/bin/python -m bench.charuco            # the table below (~2 min)
    .venv/bin/python -m bench.charuco --quick    # tilts 0 and 55 only

Renders (targets.render, 16 x 16 samples per pixel at edges) of the built-in `charuco_7x5`
(OpenCV's 7 x 5 board, 40 mm squares, 30 mm DICT_5X5_100 markers) through a 752 x 480 pinhole
camera (f = 600 px; squares ~30-45 px at 0.55-0.8 m) at tilts 0/20/40/55/70 degrees about a
random axis, blur sigma 0.5/1.0/1.5 px with noise 1/2/3 % of full scale, each once whole and
once partial (the image's side edge cuts the board 0.1-0.4 of its width from its centre): 6
images per tilt.
Ground truth = the exact images of the inner corners.  Rows:

  rigcal                   targets.charuco.detect_charuco (markers by cv2.aruco, corners
                           identified by two agreeing markers, the pattern fit)
  cv2.aruco                cv2.aruco.detectMarkers (default parameters) then
                           interpolateCornersCharuco (local homographies of the nearest
                           markers, then its own cv2.cornerSubPix)
  cv2.aruco + cornerSubPix the same, then cv2.cornerSubPix again (window 5 x 5, to 0.001 px),
                           as OpenCV's calibration samples do

visible = inner corners whose truth lies inside the image, 4 px from its edges; detected = corners within 3 px of
their id's truth / visible; wrong = corners farther than that (a wrong id, or a failed
refinement).  Errors |measured - true| in pixels over the correct corners; bias = |mean error
vector|; "common RMS" compares each method with the reference (cv2.aruco + cornerSubPix) on
the corners both found, "× reference" their times.  Times per image: best
of REPEATS runs (wall, and CPU by time.process_time), methods interleaved on each image.
"""
from __future__ import annotations

import argparse
import math
from typing import NamedTuple

import cv2
import numpy as np

from bench.timing import best_of, load_average
from rigcal.targets.charuco import detect_charuco
from rigcal.targets.render import RenderOptions, ray_grids, render
from rigcal.targets.specs.loader import resolve_spec

SIZE = (752, 480)
FOCAL_PX = 600.0
TILTS_DEG = (0, 20, 40, 55, 70)
BLURS_PX = (0.5, 1.0, 1.5)
NOISES = (0.01, 0.02, 0.03)
SUPERSAMPLE = 16
CORRECT_WITHIN_PX = 3.0
# A corner closer than this to the image's edge has no pattern around it to be measured by.
VISIBLE_MARGIN_PX = 4.0
REPEATS = 3
K = np.array([[FOCAL_PX, 0, (SIZE[0] - 1) / 2], [0, FOCAL_PX, (SIZE[1] - 1) / 2], [0, 0, 1]])
# issue 21's targets (rigcal against cv2.aruco on the same renders)
TARGET_FOUND = 0.99
TARGET_RMS_RATIO = 0.5
TARGET_TIME_RATIO = 1.5


def _project(points):
    q = points @ K.T
    return q[..., :2] / q[..., 2:]


def _unproject(pixels):
    return np.concatenate([pixels, np.ones(pixels.shape[:-1] + (1,))], -1) @ np.linalg.inv(K).T


class Scene(NamedTuple):
    tilt_deg: int
    partial: bool
    image: np.ndarray
    truth: np.ndarray        # (N, 2) every corner's exact pixel
    visible: np.ndarray      # (N,) bool: inside the image


def _pose(rng, spec, tilt_deg: float, partial: bool):
    """cam_from_target (R, t): a roll, a tilt about a random axis, at 0.55-0.8 m, the board's
    centre on the optical axis; partial views move it sideways until the image's left or
    right edge runs 0.1-0.4 of the board's width from its centre; the tilt is from facing
    the camera along the line of sight."""
    axis = rng.uniform(0, 2 * np.pi)
    R = cv2.Rodrigues(np.array([math.cos(axis), math.sin(axis), 0.0]) * math.radians(tilt_deg))[0] \
        @ cv2.Rodrigues(np.array([0.0, 0.0, rng.uniform(-0.5, 0.5)]))[0]
    size = np.array([spec.squares_x, spec.squares_y]) * spec.square_size
    distance = rng.uniform(0.55, 0.8)
    shift = 0.0
    if partial:
        edge = distance * (SIZE[0] / 2) / FOCAL_PX         # the image's half width, metres
        shift = rng.choice([-1.0, 1.0]) * (edge - rng.uniform(0.1, 0.4) * size[0])
    centre = np.array([shift, 0.0, distance])
    # The tilt is from facing the camera (the line of sight to the board's centre), so that
    # partial views at the image's edge are no more oblique than whole ones.
    sight = centre / np.linalg.norm(centre)
    turn = np.cross([0.0, 0.0, 1.0], sight)
    R = cv2.Rodrigues(turn / max(np.linalg.norm(turn), 1e-12)
                      * math.asin(min(np.linalg.norm(turn), 1.0)))[0] @ R
    t = centre - R @ np.array([*size / 2, 0.0])
    return R, t


def _scenes(seed: int, tilts) -> list[Scene]:
    spec = resolve_spec("charuco_7x5")
    rays = ray_grids(_unproject, SIZE)
    rng = np.random.default_rng(seed)
    scenes = []
    for tilt in tilts:
        for blur, noise in zip(BLURS_PX, NOISES):
            for partial in (False, True):
                R, t = _pose(rng, spec, tilt, partial)
                options = RenderOptions(supersample=SUPERSAMPLE, blur_sigma_px=blur,
                                        read_noise=noise)
                image = render(spec, (R, t), unproject=_unproject, image_size=SIZE,
                               project=_project, rays=rays, options=options,
                               noise_rng=np.random.default_rng(rng.integers(1 << 30))).image
                truth = _project(spec.points() @ R.T + t)
                visible = np.all((truth >= VISIBLE_MARGIN_PX)
                                 & (truth <= np.array(SIZE) - 1 - VISIBLE_MARGIN_PX), axis=1)
                scenes.append(Scene(tilt, partial, image, truth, visible))
    return scenes


# ---------------------------------------------------------------- the methods

def _rigcal(spec):
    def run(image):
        found = detect_charuco(image, spec)
        return found.ids, found.pixels
    return run


def _opencv(spec, *, subpix: bool):
    dictionary = cv2.aruco.Dictionary_get(getattr(cv2.aruco, spec.dictionary))
    board = cv2.aruco.CharucoBoard_create(spec.squares_x, spec.squares_y, spec.square_size,
                                          spec.marker_size, dictionary)
    parameters = cv2.aruco.DetectorParameters_create()
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-3)

    def run(image):
        corners, ids, _ = cv2.aruco.detectMarkers(image, dictionary, parameters=parameters)
        if ids is None or len(ids) == 0:
            return np.zeros(0, int), np.zeros((0, 2))
        count, pixels, point_ids = cv2.aruco.interpolateCornersCharuco(corners, ids, image,
                                                                       board)
        if not count or point_ids is None:
            return np.zeros(0, int), np.zeros((0, 2))
        if subpix:
            pixels = cv2.cornerSubPix(image, pixels.astype(np.float32), (5, 5), (-1, -1),
                                      criteria)
        return np.asarray(point_ids, int).ravel(), np.asarray(pixels, float).reshape(-1, 2)
    return run


METHODS = ("rigcal", "cv2.aruco", "cv2.aruco + cornerSubPix")
#: What rigcal is compared with (issue 21): interpolateCornersCharuco + cornerSubPix.
REFERENCE = "cv2.aruco + cornerSubPix"


def _methods(spec):
    return {"rigcal": _rigcal(spec), "cv2.aruco": _opencv(spec, subpix=False),
            "cv2.aruco + cornerSubPix": _opencv(spec, subpix=True)}


class Tally(NamedTuple):
    visible: int
    found: int
    wrong: int
    errors: np.ndarray       # (M, 2) measured - true, correct corners
    keys: list               # (scene index, id) of the correct corners
    wall: float
    cpu: float


def _measure(scenes: list[Scene], methods) -> dict[str, Tally]:
    parts = {name: dict(found=0, wrong=0, errors=[], keys=[], wall=0.0, cpu=0.0)
             for name in methods}
    for k, scene in enumerate(scenes):
        for name, run in methods.items():
            (ids, pixels), seconds = best_of(lambda: run(scene.image), repeats=REPEATS)
            error = pixels - scene.truth[ids]
            correct = np.linalg.norm(error, axis=-1) <= CORRECT_WITHIN_PX
            p = parts[name]
            p["found"] += int(correct.sum())
            p["wrong"] += int((~correct).sum())
            p["errors"].append(error[correct])
            p["keys"] += [(k, int(i)) for i in ids[correct]]
            p["wall"] += seconds.wall
            p["cpu"] += seconds.cpu
    visible = int(sum(s.visible.sum() for s in scenes))
    return {name: Tally(visible, p["found"], p["wrong"], np.concatenate(p["errors"]),
                        p["keys"], p["wall"] / len(scenes), p["cpu"] / len(scenes))
            for name, p in parts.items()}


def _rms(errors: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(errors ** 2, axis=-1)))) if len(errors) else math.nan


def _common_rms(a: Tally, b: Tally) -> tuple[float, float]:
    """RMS of a and b over the corners both found correctly."""
    common = set(a.keys) & set(b.keys)
    pick = [np.array([k in common for k in t.keys], bool) for t in (a, b)]
    return _rms(a.errors[pick[0]]), _rms(b.errors[pick[1]])


def _rows(tilt, tallies: dict[str, Tally]):
    base = tallies[REFERENCE]
    rows = []
    for name in METHODS:
        t = tallies[name]
        norms = np.linalg.norm(t.errors, axis=-1)
        mine, theirs = _common_rms(t, base)
        rows.append(f"| {tilt} | {name} | {t.found}/{t.visible} ({100 * t.found / t.visible:.1f} %) "
                    f"| {t.wrong} | {_rms(t.errors):.3f} | "
                    f"{np.percentile(norms, 95) if len(norms) else math.nan:.3f} | "
                    f"{np.linalg.norm(t.errors.mean(axis=0)) if len(norms) else math.nan:.3f} | "
                    f"{mine:.3f} / {theirs:.3f} | {1000 * t.wall:.1f} | {1000 * t.cpu:.1f} | "
                    f"{t.wall / base.wall:.2f} |")
    return rows


def bench_charuco(*, seed: int = 21, quick: bool = False) -> str:
    """Markdown table: per tilt and method, detection rate, wrong ids, RMS / p95 / bias, RMS on
    the corners both it and the reference found, times, and the time ratio to the reference."""
    spec = resolve_spec("charuco_7x5")
    scenes = _scenes(seed, (0, 55) if quick else TILTS_DEG)
    methods = _methods(spec)
    rows = ["| tilt (deg) | method | detected / visible | wrong | RMS (px) | p95 (px) | "
            "|bias| (px) | common RMS (px): method / reference | wall ms / image | "
            "CPU ms / image | × reference |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    totals = []
    for tilt in sorted({s.tilt_deg for s in scenes}):
        tallies = _measure([s for s in scenes if s.tilt_deg == tilt], methods)
        rows += _rows(tilt, tallies)
        totals.append((tilt, tallies))
    return (f"### ChArUco corners, {SIZE[0]}x{SIZE[1]} renders of charuco_7x5, blur "
            f"{'/'.join(map(str, BLURS_PX))} px, noise {'/'.join(f'{100 * n:.0f}' for n in NOISES)}"
            f" %, whole and partial views (6 images per tilt, seed {seed}; load average "
            f"{load_average()})\n\n" + "\n".join(rows) + "\n\n" + _verdicts(totals) + "\n")


def _verdicts(totals) -> str:
    lines = [f"issue 21's targets (rigcal): >= {100 * TARGET_FOUND:.0f} % of the visible corners "
             f"with no wrong id, RMS <= {TARGET_RMS_RATIO}x the reference's ({REFERENCE}), "
             f"time <= {TARGET_TIME_RATIO}x its", ""]
    for tilt, tallies in totals:
        ours, theirs = tallies["rigcal"], tallies[REFERENCE]
        checks = {"found": ours.found >= TARGET_FOUND * ours.visible and ours.wrong == 0,
                  "RMS": _rms(ours.errors) <= TARGET_RMS_RATIO * _rms(theirs.errors),
                  "time": ours.wall <= TARGET_TIME_RATIO * theirs.wall}
        lines.append(f"- tilt {tilt}: " + ", ".join(f"{k} {'met' if v else 'NOT met'}"
                                                     for k, v in checks.items()))
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tilts 0 and 55 only")
    parser.add_argument("--seed", type=int, default=21)
    args = parser.parse_args(argv)
    print(bench_charuco(seed=args.seed, quick=args.quick))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
