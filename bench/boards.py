"""Benchmark of the ECoCheck, chessboard and square-grid detectors against OpenCV's best on
the same boards, on renders with exact corners (the ChArUco table is bench/charuco.py's).

    .venv/bin/python -m bench.boards            # the three tables (~2 min)
    .venv/bin/python -m bench.boards --quick    # tilts 0 and 55, blur 0.5 px and 1 % noise only

Renders as bench/charuco.py's (bench/board_scenes.py: 752 x 480 pinhole camera, f = 600 px,
board at 0.55-0.8 m, tilts 0/20/40/55/70 degrees about a random axis, blur sigma
0.5/1.0/1.5 px with noise 1/2/3 % of full scale, each once whole and once partial, the
image's side edge 0.1-0.4 of the corners' width from their centre: 6 images per tilt) of

  ecocheck_9x7     BoofCV's 9 x 7 squares of 30 mm (8 x 6 inner corners), 8 x 8 samples
                   per pixel at edges
  chessboard_9x6   OpenCV's 9 x 6 inner corners of 30 mm squares, 8 x 8 samples
  square_grid_4x3  BoofCV's 4 x 3 squares of 30 mm, 30 mm apart (48 corners), 16 x 16 (the
                   edge fits see the renderer's error at 8 x 8: 0.036 px RMS noise-free,
                   0.018 at 16 x 16; ECoCheck's 0.004 and 0.003)

Methods, with how their ids are scored (bench.board_scenes.Labels):

  rigcal                 targets.ecocheck / chessboard / square_grid's detector; its ids as
                         given, except the square grid's, up to the board's half turn (no
                         detector can tell it: rig.orientation makes a rig's views agree)
  cv2 SB                 cv2.findChessboardCornersSB on the inner corners with rigcal's
                         flags (NORMALIZE_IMAGE, EXHAUSTIVE, ACCURACY); all or nothing, so it
                         finds no partial view; ids up to OpenCV's order (which corner it
                         starts at, which way: the truth picks)
  cv2 SB + cornerSubPix  the same, then cv2.cornerSubPix (winSize 5 x 5, to 0.001 px)
  cv2 contours + cornerSubPix
                         OpenCV has no square-grid detector: Otsu's threshold, the dark
                         regions' convex 4-gons (cv2.approxPolyDP) not touching the image's
                         border, their vertices by cornerSubPix; no ids: each corner takes
                         the nearest true corner's (a test of the corners' accuracy only)

Columns as bench/charuco.py's: found = corners within 3 px of their id's truth, whole and
partial views apart, over the visible corners (truth inside the image, 4 px from its
edges); wrong = the other corners returned; RMS / p95 / |bias| of |measured - true| px over
the found corners; "common RMS" on the corners both the method and the reference (the first
OpenCV row) found; times per image (one run each: REPEATS), methods interleaved on each image.

Left out: cv2.findChessboardCorners (+ cornerSubPix, OpenCV's calibration tutorial) finds
the same whole views, to the same corners after cornerSubPix, in 1-6 ms, but takes 4-6 s to
fail on each partial view.
"""
from __future__ import annotations

import argparse
from typing import Callable, NamedTuple

import cv2
import numpy as np

from bench.board_scenes import (BLURS_PX, NOISES, SIZE, AS_GIVEN, Labels, Method, Tally, bias,
                                common_rms, half_turn, measure, p95, render_scenes, rms)
from bench.timing import load_average
from rig.synthetic import canonical_rotation
from rigcal.targets.chessboard import ChessboardOptions, detect_chessboard
from rigcal.targets.ecocheck import detect_ecocheck
from rigcal.targets.specs.loader import resolve_spec
from rigcal.targets.square_grid import detect_square_grid

TILTS_DEG = (0, 20, 40, 55, 70)
QUICK_TILTS_DEG = (0, 55)
#: --quick renders only the sharpest (blur px, noise) at each tilt: a check of the tables, not a benchmark
QUICK_CONDITIONS = ((BLURS_PX[0], NOISES[0]),)
# One run per method and image: SB's 0.2-0.5 s calls vary less than the load does, and 3
# would triple the run.
REPEATS = 1
SUBPIX_WINDOW = (5, 5)
SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-3)
# The contour pipeline keeps 4-gons of at least this many px^2 (the squares here: >= 150).
MIN_QUAD_AREA_PX2 = 36.0
NOTHING = (np.zeros(0, int), np.zeros((0, 2)))


def grid_labellings(cols: int, rows: int) -> Labels:
    """OpenCV's orders of a cols x rows grid of row-major ids: from any of its 4 corners,
    along the rows (cols != rows; the board's half turn and the two mirror images)."""
    ids = np.arange(cols * rows).reshape(rows, cols)
    return Labels(turns=np.stack([ids.ravel(), ids[::-1, ::-1].ravel(), ids[:, ::-1].ravel(),
                                  ids[::-1, :].ravel()]))


# ---------------------------------------------------------------- the methods

def _subpix(image, pixels):
    return cv2.cornerSubPix(image, pixels.astype(np.float32).reshape(-1, 1, 2), SUBPIX_WINDOW,
                            (-1, -1), SUBPIX_CRITERIA).reshape(-1, 2).astype(float)


def _sb(cols: int, rows: int, *, subpix: bool) -> Method:
    flags = ChessboardOptions().flags()

    def run(image):
        found, corners = cv2.findChessboardCornersSB(image, (cols, rows), flags=flags)
        if not found or corners is None:
            return NOTHING
        pixels = corners.reshape(-1, 2).astype(float)
        return np.arange(len(pixels)), _subpix(image, pixels) if subpix else pixels
    return run


def _contour_corners(image):
    """Vertices of the dark convex 4-gons, cornerSubPix'ed; ids meaningless (-1)."""
    _, dark = cv2.threshold(image, 0, 255, cv2.THRESH_BINARY_INV + cv2.THRESH_OTSU)
    contours, hierarchy = cv2.findContours(dark, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    quads = []
    for contour, parent in zip(contours, hierarchy[0][:, 3] if hierarchy is not None else ()):
        quad = cv2.approxPolyDP(contour, 0.05 * cv2.arcLength(contour, True), True)
        x, y, w, h = cv2.boundingRect(quad)
        if parent == -1 and len(quad) == 4 and cv2.isContourConvex(quad) \
                and cv2.contourArea(quad) >= MIN_QUAD_AREA_PX2 and x > 0 and y > 0 \
                and x + w < image.shape[1] and y + h < image.shape[0]:
            quads.append(quad.reshape(4, 2))
    if not quads:
        return NOTHING
    pixels = _subpix(image, np.concatenate(quads))
    return np.full(len(pixels), -1), pixels


def _point_set(detect: Callable) -> Method:
    def run(image):
        found = detect(image)
        return found.ids, found.pixels
    return run


class Board(NamedTuple):
    name: str                     # built-in spec
    title: str
    supersample: int
    methods: Callable             # spec -> {method: (run, Labels)}, the reference first
    note: str                     # what the table cannot show, a sentence


def _ecocheck_methods(spec):
    cols, rows = spec.squares_x - 1, spec.squares_y - 1
    opencv = grid_labellings(cols, rows)
    return {"cv2 SB": (_sb(cols, rows, subpix=False), opencv),
            "rigcal": (_point_set(lambda image: detect_ecocheck(image, spec)), AS_GIVEN),
            "cv2 SB + cornerSubPix": (_sb(cols, rows, subpix=True), opencv)}


def _chessboard_methods(spec):
    cols, rows = spec.cols, spec.rows
    opencv = grid_labellings(cols, rows)
    return {"cv2 SB": (_sb(cols, rows, subpix=False), opencv),
            "rigcal": (_point_set(lambda image: detect_chessboard(image, cols=cols, rows=rows)),
                       AS_GIVEN),
            "cv2 SB + cornerSubPix": (_sb(cols, rows, subpix=True), opencv)}


def _square_grid_methods(spec):
    return {"cv2 contours + cornerSubPix": (_contour_corners, Labels(nearest=True)),
            "rigcal": (_point_set(lambda image: detect_square_grid(image, spec)),
                       half_turn(len(spec.points())))}


BOARDS = (
    Board("ecocheck_9x7", "ECoCheck corners", 8, _ecocheck_methods,
          "OpenCV cannot give ids on partial views: cv2 SB finds the whole board or nothing "
          "(its partial grids, CALIB_CB_LARGER, carry no ids without the dots)"),
    Board("chessboard_9x6", "Chessboard corners", 8, _chessboard_methods,
          "No method identifies a partial chessboard (no corner carries its id): every partial "
          "view is refused"),
    Board("square_grid_4x3", "Square-grid corners", 16, _square_grid_methods,
          "OpenCV has no square-grid detector, and rigcal refuses partial square grids (no code "
          "identifies them); the contour row's ids are the truth's, so its 'wrong' counts only "
          "corners 3 px from every true one"),
)


# ---------------------------------------------------------------- the tables

def _scenes(board: Board, spec, seed: int, tilts, conditions):
    points = spec.points()
    low, high = points.min(axis=0), points.max(axis=0)
    return render_scenes(spec, seed=seed, tilts=tilts, supersample=board.supersample,
                         width=float(high[0] - low[0]), centre=(low + high) / 2,
                         base=canonical_rotation(spec), conditions=conditions)


def _percent(found: int, visible: int) -> str:
    return f"{found}/{visible} ({100 * found / visible:.1f} %)" if visible else "-"


def _rows(tilt, tallies: dict[str, Tally], reference: str) -> list[str]:
    base = tallies[reference]
    rows = []
    for name, t in tallies.items():
        mine, theirs = common_rms(t, base)
        rows.append(f"| {tilt} | {name} "
                    f"| {_percent(t.found - t.found_partial, t.visible - t.visible_partial)} "
                    f"| {_percent(t.found_partial, t.visible_partial)} | {t.wrong} "
                    f"| {rms(t.errors):.3f} | {p95(t.errors):.3f} | {bias(t.errors):.3f} "
                    f"| {mine:.3f} / {theirs:.3f} | {1000 * t.wall:.1f} | {1000 * t.cpu:.1f} "
                    f"| {t.wall / base.wall:.2f} |")
    return rows


HEADER = ["| tilt (deg) | method | found / visible, whole views | found / visible, partial "
          "views | wrong | RMS (px) | p95 (px) | \\|bias\\| (px) | common RMS (px): method / "
          "reference | wall ms / image | CPU ms / image | × reference |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|"]


def bench_board(board: Board, *, seed: int = 21, quick: bool = False) -> str:
    """One board's markdown table: per tilt and method, found corners in whole and partial
    views, wrong ids, RMS / p95 / bias, RMS on the corners both it and the reference found,
    times, and the time ratio to the reference (the first OpenCV method)."""
    spec = resolve_spec(board.name)
    conditions = QUICK_CONDITIONS if quick else tuple(zip(BLURS_PX, NOISES))
    scenes = _scenes(board, spec, seed, QUICK_TILTS_DEG if quick else TILTS_DEG, conditions)
    methods = board.methods(spec)
    reference = next(iter(methods))
    rows = list(HEADER)
    for tilt in sorted({s.tilt_deg for s in scenes}):
        tallies = measure([s for s in scenes if s.tilt_deg == tilt],
                          {name: run for name, (run, _) in methods.items()}, repeats=REPEATS,
                          labels={name: labels for name, (_, labels) in methods.items()})
        rows += _rows(tilt, tallies, reference)
    return (f"### {board.title}, {SIZE[0]}x{SIZE[1]} renders of {board.name}, blur "
            f"{'/'.join(str(b) for b, _ in conditions)} px, noise "
            f"{'/'.join(f'{100 * n:.0f}' for _, n in conditions)} %, whole and partial views "
            f"({2 * len(conditions)} images per tilt, seed {seed}; load average "
            f"{load_average()})\n\n" + "\n".join(rows) + f"\n\nReference: {reference}. "
            f"{board.note}.\n")


def bench_boards(*, seed: int = 21, quick: bool = False) -> str:
    """The ECoCheck, chessboard and square-grid tables, one after the other."""
    return "\n".join(bench_board(board, seed=seed, quick=quick) for board in BOARDS)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="tilts 0 and 55, blur 0.5 px and 1 %% noise only")
    parser.add_argument("--seed", type=int, default=21)
    parser.add_argument("--boards", default=",".join(b.name for b in BOARDS),
                        help="comma-separated built-in specs, of " + ", ".join(b.name for b in BOARDS))
    args = parser.parse_args(argv)
    known = {b.name: b for b in BOARDS}
    names = args.boards.split(",")
    unknown = [name for name in names if name not in known]
    if unknown:
        parser.error(f"unknown board(s) {', '.join(unknown)}; known: {', '.join(known)}")
    for name in names:
        print(bench_board(known[name], seed=args.seed, quick=args.quick))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
