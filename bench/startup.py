"""A small stereo calibration as a whole process: `rigcal rig --corners` against
`mrcal-calibrate-cameras` on the same corners.vnl (2 cameras, 10 positions).

    .venv/bin/python -m bench startup
    .venv/bin/python -m bench.startup [--repeats N]

The corners come from the first 10 pairs of ../shared/data/opencv-stereo-chessboard in
which OpenCV finds the 9x6 board in both images (findChessboardCorners + cornerSubPix);
without that folder, from a synthetic rig (the same board, 0.3 px noise).  Both tools
solve LENSMODEL_OPENCV5 per camera and the relative pose (mrcal: its default outlier
rejection and board warp; rigcal: SLM).  On a job this small the start-up dominates:
the imports, then a fraction of a second of solving.  The runs are interleaved, so both
see the same load; the table gives the minimum wall-clock and the children's CPU time of
that same run, and mrcal / rigcal.
"""
from __future__ import annotations

import argparse
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench import SHARED_DATA
from bench.timing import Seconds, load_average

DATA = SHARED_DATA / "opencv-stereo-chessboard"
BOARD = (9, 6)                 # inner corners, as OpenCV's sample
SPACING_M = 0.025              # the sample's square size is not published: any scale will do
IMAGE_SIZE = (640, 480)
POSITIONS = 10
FOCAL_GUESS_PX = 500           # mrcal-calibrate-cameras --focal (the sample's f is ~530 px)
SIDES = ("left", "right")


def _real_corners() -> list[tuple[str, np.ndarray]] | None:
    """[(image name, (54, 2) corners)] of POSITIONS pairs, both sides found; None without
    the data."""
    if not DATA.is_dir():
        return None
    import cv2
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
    rows = []
    for left in sorted(DATA.glob("left*.jpg")):
        pair = []
        for side in SIDES:
            path = left.with_name(left.name.replace("left", side))
            grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            found, corners = cv2.findChessboardCorners(grey, BOARD)
            if not found:
                break
            corners = cv2.cornerSubPix(grey, corners, (11, 11), (-1, -1), criteria)
            pair.append((path.name, corners.reshape(-1, 2)))
        if len(pair) == 2:
            rows += pair
        if len(rows) == 2 * POSITIONS:
            return rows
    return None


def _synthetic_corners(seed: int = 0) -> list[tuple[str, np.ndarray]]:
    """The same board seen by a synthetic stereo pair (opencv5, 6 cm baseline)."""
    from rigcal.calib.models import project
    from rigcal.calib.poses import matrix_from_rotvec
    rng = np.random.default_rng(seed)
    i, j = np.meshgrid(np.arange(BOARD[0]), np.arange(BOARD[1]))
    board = np.column_stack([i.ravel(), j.ravel(), np.zeros(i.size)]) * SPACING_M
    board -= board.mean(axis=0)
    params = np.array([530.0, 530.0, 320.0, 240.0, -0.2, 0.05, 0.001, -0.001, 0.0])
    rows = []
    for position in range(POSITIONS):
        R = matrix_from_rotvec(rng.normal(0, 0.35, 3))
        t = np.array([0.0, 0.0, 0.45]) + rng.normal(0, [0.03, 0.03, 0.05])
        for side, baseline in zip(SIDES, (0.0, -0.06)):
            in_cam = board @ R.T + t + [baseline, 0.0, 0.0]
            pixels = project(in_cam, "opencv5", params) + rng.normal(0, 0.3, (len(board), 2))
            rows.append((f"{side}{position + 1:02d}.jpg", pixels))
    return rows


def write_corners(path: Path) -> str:
    """Writes mrcal's corners.vnl for the stereo set at `path`; returns where it came from."""
    rows = _real_corners()
    source = f"{DATA.name} (first {POSITIONS} pairs with both boards found)"
    if rows is None:
        rows, source = _synthetic_corners(), "synthetic stereo pair (0.3 px noise)"
    lines = ["# filename x y level"]
    for name, corners in rows:
        lines += [f"{name} {x:.4f} {y:.4f} 0" for x, y in corners]
    path.write_text("\n".join(lines) + "\n")
    return source


def _commands(corners: Path, out: Path) -> dict[str, list[str]]:
    """tool -> its command line; mrcal's only when mrcal-calibrate-cameras is installed."""
    board = ["--object-spacing", str(SPACING_M), "--object-width-n", str(BOARD[0]),
             "--object-height-n", str(BOARD[1]), "--imagersize", *map(str, IMAGE_SIZE)]
    globs = [f"{side}*.jpg" for side in SIDES]
    script = Path(sys.executable).with_name("rigcal")     # the console script, as users run it
    launcher = [str(script)] if script.exists() else [sys.executable, "-m", "rigcal"]
    rigcal = [*launcher, "rig", "--corners", str(corners),
              *[arg for glob in globs for arg in ("--glob", glob)], *board,
              "-o", str(out / "rigcal")]
    commands = {"rigcal rig --corners": rigcal}
    mrcal = shutil.which("mrcal-calibrate-cameras")
    if mrcal:
        commands["mrcal-calibrate-cameras"] = [
            mrcal, "--corners-cache", str(corners), "--lensmodel", "LENSMODEL_OPENCV5",
            "--focal", str(FOCAL_GUESS_PX), *board, "--outdir", str(out / "mrcal"), *globs]
    return commands


def _users_environment() -> dict[str, str]:
    """This environment as a user's: Python writes its bytecode caches.  A workplace that
    sets PYTHONDONTWRITEBYTECODE makes every run compile each module of both tools again
    (~0.05 s of rigcal's start-up here), which no user's second run pays."""
    return {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}


def run_process(argv: list[str], cwd: Path) -> Seconds:
    """Seconds (wall, CPU of the child) of one run of argv; CalledProcessError if it fails."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    subprocess.run(argv, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                   check=True, env=_users_environment())
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return Seconds(wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime))


def bench_startup(*, repeats: int = 5) -> str:
    """Markdown table: best of `repeats` interleaved whole-process runs of each tool."""
    with tempfile.TemporaryDirectory(prefix="rigcal-bench-startup-") as folder:
        folder = Path(folder)
        source = write_corners(folder / "corners.vnl")
        commands = _commands(folder / "corners.vnl", folder)
        for tool in ("rigcal", "mrcal"):
            (folder / tool).mkdir()
        best = {tool: Seconds(float("inf"), float("inf")) for tool in commands}
        for _ in range(repeats):
            for tool, argv in commands.items():
                spent = run_process(argv, folder)
                best[tool] = Seconds(min(best[tool].wall, spent.wall),
                                     min(best[tool].cpu, spent.cpu))
    ours = best["rigcal rig --corners"]
    rows = ["| tool | wall s | CPU s | wall / rigcal's |", "|---|---|---|---|"]
    for tool, spent in best.items():
        rows.append(f"| {tool} | {spent.wall:.2f} | {spent.cpu:.2f} | "
                    f"{spent.wall / ours.wall:.2f} |")
    if "mrcal-calibrate-cameras" not in best:
        rows.append("| mrcal-calibrate-cameras | not installed (Debian package mrcal) | | |")
    return (f"### Small stereo calibration, whole processes (best of {repeats}, interleaved)\n\n"
            f"2 cameras x {POSITIONS} positions, {BOARD[0]}x{BOARD[1]} corners: {source}; "
            f"load average {load_average()}\n\n" + "\n".join(rows) + "\n")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m bench.startup", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5, help="interleaved runs per tool")
    print(bench_startup(repeats=parser.parse_args().repeats))
