"""Benchmark of the ChArUco detector against cv2.aruco's on renders with exact corners.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python -m bench.charuco   # the table below (~1 min)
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
the corners both found, "CPU × reference" their CPU times (the target's: other work shares
the machine's cores and stretches wall time).  Times per image: best of REPEATS runs (wall,
and CPU by time.process_time), methods interleaved on each image.
"""
from __future__ import annotations

import argparse

import cv2
import numpy as np

from bench.board_scenes import (BLURS_PX, NOISES, SIZE, Tally, bias, common_rms, measure, p95,
                                render_scenes, rms)
from bench.timing import load_average
from rigcal.targets.charuco import detect_charuco
from rigcal.targets.specs.loader import resolve_spec

TILTS_DEG = (0, 20, 40, 55, 70)
SUPERSAMPLE = 16
REPEATS = 3
# issue 21's targets (rigcal against cv2.aruco on the same renders)
TARGET_FOUND = 0.99
TARGET_RMS_RATIO = 0.5
TARGET_TIME_RATIO = 1.5


def _scenes(seed: int, tilts):
    spec = resolve_spec("charuco_7x5")
    size = np.array([spec.squares_x, spec.squares_y]) * spec.square_size
    return render_scenes(spec, seed=seed, tilts=tilts, supersample=SUPERSAMPLE, width=size[0],
                         centre=np.array([*size / 2, 0.0]))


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


def _rows(tilt, tallies: dict[str, Tally]):
    base = tallies[REFERENCE]
    rows = []
    for name in METHODS:
        t = tallies[name]
        mine, theirs = common_rms(t, base)
        rows.append(f"| {tilt} | {name} | {t.found}/{t.visible} ({100 * t.found / t.visible:.1f} %) "
                    f"| {t.wrong} | {rms(t.errors):.3f} | {p95(t.errors):.3f} | {bias(t.errors):.3f} | "
                    f"{mine:.3f} / {theirs:.3f} | {1000 * t.wall:.1f} | {1000 * t.cpu:.1f} | "
                    f"{t.cpu / base.cpu:.2f} |")
    return rows


def bench_charuco(*, seed: int = 21, quick: bool = False) -> str:
    """Markdown table: per tilt and method, detection rate, wrong ids, RMS / p95 / bias, RMS on
    the corners both it and the reference found, times, and the time ratio to the reference."""
    spec = resolve_spec("charuco_7x5")
    scenes = _scenes(seed, (0, 55) if quick else TILTS_DEG)
    methods = _methods(spec)
    rows = ["| tilt (deg) | method | detected / visible | wrong | RMS (px) | p95 (px) | "
            "|bias| (px) | common RMS (px): method / reference | wall ms / image | "
            "CPU ms / image | CPU × reference |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    totals = []
    for tilt in sorted({s.tilt_deg for s in scenes}):
        tallies = measure([s for s in scenes if s.tilt_deg == tilt], methods,
                          repeats=REPEATS)
        rows += _rows(tilt, tallies)
        totals.append((tilt, tallies))
    return (f"### ChArUco corners, {SIZE[0]}x{SIZE[1]} renders of charuco_7x5, blur "
            f"{'/'.join(map(str, BLURS_PX))} px, noise {'/'.join(f'{100 * n:.0f}' for n in NOISES)}"
            f" %, whole and partial views (6 images per tilt, seed {seed}; load average "
            f"{load_average()})\n\n" + "\n".join(rows) + "\n\n" + _verdicts(totals) + "\n")


def _verdicts(totals) -> str:
    lines = [f"issue 21's targets (rigcal): >= {100 * TARGET_FOUND:.0f} % of the visible corners "
             f"with no wrong id, RMS <= {TARGET_RMS_RATIO}x the reference's ({REFERENCE}), "
             f"CPU time <= {TARGET_TIME_RATIO}x its", ""]
    for tilt, tallies in totals:
        ours, theirs = tallies["rigcal"], tallies[REFERENCE]
        checks = {"found": ours.found >= TARGET_FOUND * ours.visible and ours.wrong == 0,
                  "RMS": rms(ours.errors) <= TARGET_RMS_RATIO * rms(theirs.errors),
                  "time": ours.cpu <= TARGET_TIME_RATIO * theirs.cpu}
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
