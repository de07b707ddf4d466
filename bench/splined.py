"""mrcal's splined stereographic model on real corners: `rigcal calibrate` beside
mrcal-calibrate-cameras, same corners, same lens model (issue #22).

Data: ../shared/data/opencv-omnidir-corners/omni_calib_data.xml (the cv::omnidir
tutorial: 15 views x 54 corners, 1280x960) and ../shared/data/boofcv-fisheye-calibration/
chessboard (24 full boards of 6x4 corners, 640x720, rigcal's chessboard detector), written
as one corners.vnl each.  Both tools run as a user runs them, with their defaults (outlier
rejection, board deflection, regularization), then on a flat board with every corner
(rigcal --flat-target --no-outlier-rejection; mrcal --skip-calobject-warp-solve
--skip-outlier-rejection):

    rigcal calibrate --corners corners.vnl ... --model splined_stereographic_Nx=..._Ny=...
    mrcal-calibrate-cameras --corners-cache corners.vnl --lensmodel <rigcal's full name>

rigcal chooses fov_x_deg (its knots cover the imager under its stereographic fit); mrcal
gets the same full configuration and a --focal guess (CASES).  Reported:
- RMS        per point over each tool's inliers, from each written .cameramodel's
             optimization_inputs by the same code (mrcal.optimizer_callback), px
- outliers   the corners each rejected
- diff       rigcal's against mrcal's projection, mrcal.projection_diff (an implied
             rotation fitted, as mrcal-show-projection-diff, over the observed region):
             median and worst px over the points of a 60-wide grid inside the hull of the
             observed corners (outside it both extrapolate, by their priors)
- time       the whole command, s (2 shared cores: ratios only)
and, in a second table, each tool's held-out error: both run flat with every corner on the
even views and on the odd ones, and each half's views are posed (calib.pnp, the same for
both) with the intrinsics the tool fitted to the other half; RMS over both halves, px.

    .venv/bin/python -m bench.splined
"""
from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.fisheye import load_boofcv_chessboard, load_omnidir
from bench.rig import _mrcal_rms_per_point
from bench.rig_peers import board_grid, camera_globs, corners_vnl
from rigcal.calib.model_comparison import held_out_residuals, held_out_rms
from rigcal.calib.mrcal_model import load_mrcal, read_cameramodel

RIGCAL = str(Path(sys.executable).with_name("rigcal"))
#: (data set, loader, knots Nx, Ny: the grid's aspect near the imager's, mrcal's --focal:
#: its seed's; with the stereographic fit's fx, 182 px, it ends at 40 px RMS on the
#: cv::omnidir corners, with 300 or 500 at its optimum)
CASES = (("cv::omnidir tutorial", load_omnidir, 16, 12, 500.0),
         ("BoofCV fisheye chessboard", load_boofcv_chessboard, 10, 11, 300.0))


def _write_corners(folder: Path, points, pixels) -> list[str]:
    """corners.vnl of pixels (V, P, 2) in `folder`; mrcal's board options."""
    grid = board_grid(points)
    positions = list(range(len(pixels)))
    (folder / "corners.vnl").write_text(corners_vnl(pixels[None], grid, ["cam"], positions))
    return grid.mrcal_options()


def _run(command: list[str], folder: Path) -> float:
    start = time.perf_counter()
    run = subprocess.run(command, cwd=folder, capture_output=True, text=True)
    if run.returncode != 0:
        raise RuntimeError(f"{command[0]} failed: {run.stderr.strip()[-400:]}")
    return time.perf_counter() - start


def _rms_outliers(path: Path) -> tuple[float, int]:
    """RMS per point over the inliers and the outlier count of a written .cameramodel."""
    mrcal = load_mrcal()
    inputs = mrcal.cameramodel(str(path)).optimization_inputs()
    x = mrcal.optimizer_callback(**inputs, no_jacobian=True, no_factorization=True)[1]
    boards = inputs["observations_board"]
    observed = int(np.isfinite(boards[..., 0]).sum() - (boards[..., 0] < 0).sum())
    return _mrcal_rms_per_point(x, boards), observed - int((boards[..., 2] > 0).sum())


def _difference_where_seen(models, pixels) -> np.ndarray:
    """|projection difference| (px) of two cameramodels on a 60-wide grid, at the grid
    points inside the hull of the observed corners pixels (V, P, 2); the implied rotation
    fitted over that region (mrcal.projection_diff's focus)."""
    from scipy.spatial import Delaunay

    mrcal = load_mrcal()
    seen = pixels[np.isfinite(pixels[..., 0])]
    centre = seen.mean(axis=0)
    radius = float(np.median(np.linalg.norm(seen - centre, axis=1)))
    difference, _, grid, _ = mrcal.projection_diff(models, gridn_width=60,
                                                   use_uncertainties=False,
                                                   focus_center=centre, focus_radius=radius)
    inside = Delaunay(seen).find_simplex(grid.reshape(-1, 2)) >= 0
    difference = difference.ravel()[inside]
    return difference[np.isfinite(difference)]


#: The two ways each tool is run: its defaults, and every corner on a flat board.
VARIANTS = {"defaults": ([], []),
            "flat, every corner": (["--flat-target", "--no-outlier-rejection"],
                                   ["--skip-calobject-warp-solve", "--skip-outlier-rejection"])}


def _solve_both(folder: Path, points, pixels, size, nx: int, ny: int, focal: float,
                variant: str) -> tuple[float, float]:
    """Runs rigcal calibrate, then mrcal-calibrate-cameras with rigcal's full lens model,
    on pixels (V, P, 2) in `folder`; (rigcal's, mrcal's) whole-command seconds."""
    board = _write_corners(folder, points, pixels)
    rigcal_options, mrcal_options = VARIANTS[variant]
    common = ["--corners", "corners.vnl", *board, "--imagersize", *map(str, size)]
    rigcal_time = _run([RIGCAL, "calibrate", *common, "--model",
                        f"splined_stereographic_Nx={nx}_Ny={ny}", *rigcal_options,
                        "--out", "rigcal"], folder)
    rigcal_model = folder / "rigcal" / "camera-0.cameramodel"
    mrcal = load_mrcal()
    lensmodel = mrcal.cameramodel(str(rigcal_model)).intrinsics()[0]
    (folder / "mrcal").mkdir()
    mrcal_time = _run(["mrcal-calibrate-cameras", "--corners-cache", "corners.vnl",
                       "--lensmodel", lensmodel, "--focal", f"{focal:g}",
                       *board, "--imagersize", *map(str, size), *mrcal_options,
                       "--outdir", "mrcal", *camera_globs(["cam"])], folder)
    return rigcal_time, mrcal_time


def compare(name: str, loader, nx: int, ny: int, focal: float, folder: Path,
            variant: str) -> list[dict]:
    points, pixels, size = loader()
    rigcal_time, mrcal_time = _solve_both(folder, points, pixels, size, nx, ny, focal, variant)
    mrcal = load_mrcal()
    rigcal_model = folder / "rigcal" / "camera-0.cameramodel"
    lensmodel = mrcal.cameramodel(str(rigcal_model)).intrinsics()[0]
    mrcal_model = folder / "mrcal" / "camera-0.cameramodel"
    models = [mrcal.cameramodel(str(p)) for p in (rigcal_model, mrcal_model)]
    difference = _difference_where_seen(models, pixels)
    rows = []
    for tool, path, seconds in (("rigcal", rigcal_model, rigcal_time),
                                ("mrcal", mrcal_model, mrcal_time)):
        rms, outliers = _rms_outliers(path)
        rows.append(dict(data=name, variant=variant, tool=tool, lensmodel=lensmodel,
                         rms=rms, outliers=outliers, seconds=seconds))
    rows[0].update(median_diff=float(np.median(difference)), worst_diff=float(difference.max()))
    return rows


def held_out(loader, nx: int, ny: int, focal: float, folder: Path) -> dict[str, float]:
    """Per tool, the RMS error of each half's views posed with its fit to the other half."""
    points, pixels, size = loader()
    halves = (np.arange(0, len(pixels), 2), np.arange(1, len(pixels), 2))
    errors = {"rigcal": [], "mrcal": []}
    for k, (fit, test) in enumerate((halves, halves[::-1])):
        half = folder / f"half{k}"
        half.mkdir()
        _solve_both(half, points, pixels[fit], size, nx, ny, focal, "flat, every corner")
        keep = np.isfinite(pixels[test][..., 0])
        for tool in errors:
            camera = read_cameramodel(half / tool / "camera-0.cameramodel")
            errors[tool].append(held_out_residuals(camera.model, camera.params, None, points,
                                                   pixels[test], keep))
    return {tool: held_out_rms(np.concatenate(e)) for tool, e in errors.items()}


def main(argv=()) -> int:
    print("| data | run | tool | lens model | RMS px | outliers | time s | rigcal vs mrcal "
          "median / worst px |")
    print("|---|---|---|---|---|---|---|---|")
    for name, loader, nx, ny, focal in CASES:
        for variant in VARIANTS:
            with tempfile.TemporaryDirectory() as tmp:
                for row in compare(name, loader, nx, ny, focal, Path(tmp), variant):
                    diff = (f"{row['median_diff']:.3f} / {row['worst_diff']:.2f}"
                            if "median_diff" in row else "")
                    print(f"| {row['data']} | {row['variant']} | {row['tool']} | "
                          f"`{row['lensmodel']}` | {row['rms']:.4f} | {row['outliers']} | "
                          f"{row['seconds']:.1f} | {diff} |", flush=True)
    print("\n| data | rigcal held-out px | mrcal held-out px | ratio |\n|---|---|---|---|")
    for name, loader, nx, ny, focal in CASES:
        with tempfile.TemporaryDirectory() as tmp:
            errors = held_out(loader, nx, ny, focal, Path(tmp))
        print(f"| {name} | {errors['rigcal']:.4f} | {errors['mrcal']:.4f} | "
              f"{errors['rigcal'] / errors['mrcal']:.3f} |", flush=True)
    return 0


def bench_splined() -> str:
    """`make bench`'s section: main's two tables under one heading."""
    import contextlib
    import io
    text = io.StringIO()
    with contextlib.redirect_stdout(text):
        main()
    return "### mrcal's splined stereographic model: rigcal calibrate vs mrcal-calibrate-" \
        "cameras\n\n" + text.getvalue()


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
