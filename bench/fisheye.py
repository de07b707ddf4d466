"""Fisheye single-camera calibration on real corners, rigcal beside cv2.omnidir and
cv2.fisheye on the same corners (issue #22).

Data: ../shared/data/opencv-omnidir-corners/omni_calib_data.xml (the cv::omnidir
tutorial's 15 views x 54 corners of one omnidirectional camera, 1280x960),
../shared/data/boofcv-fisheye-calibration/chessboard (26 images of a 6x4-corner
chessboard, 640x720; rigcal's chessboard detector, full boards only; BoofCV's own Mei
solution beside), and a synthetic Kannala-Brandt lens whose truth is known
(synthetic_kannala_brandt: 20 whole 9x6 boards out to 80 degrees off axis, 0.3 px noise).  Every solver gets every corner (no outlier rejection, flat board,
zero skew).  Reported per solver:
- RMS       of |reprojection error| over all corners, px, computed here from each
            solution with rigcal's projection (the same formula as the peer's)
- odd/even  the worst projection difference over the imager between the models fitted
            to the odd and to the even views (a cross-validation difference: what the
            data determine), px, over the pixels both unproject
- held-out  RMS |reprojection error| of each half's views, posed (calib.pnp) with the
            intrinsics the solver fitted to the other half, px: the same posing for
            every solver, so the column compares the intrinsics alone (inf: a view could
            not be posed)
- vs omnidir  rigcal mei against cv2.omnidir's solution: worst projection difference, px
- time      the calibration call, min of 3 runs, ms
rigcal starts without any focal length (calib.wide_start); the peers get theirs from
their own initialisation (cv2.omnidir) or the image size (cv2.fisheye).

    .venv/bin/python -m bench.fisheye
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from bench.timing import best_time
from rigcal.calib.convert import projection_difference
from rigcal.calib.model_comparison import held_out_residuals, held_out_rms
from rigcal.calib.models import project
from rigcal.calib.single import SingleOptions, calibrate_single

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
DATA = SHARED / "opencv-omnidir-corners"
BOOFCV = SHARED / "boofcv-fisheye-calibration" / "chessboard"
MODELS = ("mei", "kannala_brandt", "double_sphere", "eucm", "stereographic")
OPTIONS = SingleOptions(compute_covariance=False, estimate_target_shape=False)


def load_omnidir(path: Path = DATA / "omni_calib_data.xml"):
    """points (P, 3), pixels (V, P, 2), image_size (w, h) of the cv::omnidir tutorial."""
    import cv2

    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    objects, images = storage.getNode("objectPoints"), storage.getNode("imagePoints")
    points = objects.at(0).mat().reshape(-1, 3)
    pixels = np.array([images.at(i).mat().reshape(-1, 2) for i in range(images.size())])
    size = storage.getNode("imageSize")
    width, height = int(size.at(0).real()), int(size.at(1).real())
    storage.release()
    return points, pixels, (width, height)


#: The synthetic lens: kannala_brandt fx fy cx cy k1..k4 (a 190-degree lens on 1024x1024).
SYNTHETIC_KB = np.array([330.0, 331.0, 515.0, 509.0, 0.02, -0.01, 0.004, -0.001])
SYNTHETIC_SIZE = (1024, 1024)


def synthetic_kannala_brandt(*, views: int = 20, noise_px: float = 0.3, seed: int = 0):
    """points (54, 3), pixels (V, 54, 2), image_size of whole 9x6 boards (40 mm) 0.3-0.6 m
    away seen by SYNTHETIC_KB, their centres out to 80 degrees off axis, tilted ~20
    degrees, with Gaussian noise of noise_px per coordinate; views cut by the image's
    edge are drawn again (cv2.fisheye takes whole boards only)."""
    from rigcal.calib.poses import matrix_from_rotvec
    rng = np.random.default_rng(seed)
    gx, gy = np.meshgrid(np.arange(9) * 0.04, np.arange(6) * 0.04)
    points = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    points -= points.mean(axis=0)
    out = []
    while len(out) < views:
        theta = np.radians(80.0) * np.sqrt(rng.uniform())
        phi = rng.uniform(0, 2 * np.pi)
        direction = np.array([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi),
                              np.cos(theta)])
        axis = np.cross([0.0, 0.0, 1.0], direction)
        face = matrix_from_rotvec(axis / max(np.linalg.norm(axis), 1e-12) * theta)
        R = face @ matrix_from_rotvec(rng.normal(0, 0.35, 3))
        pixels = project(points @ R.T + rng.uniform(0.3, 0.6) * direction, "kannala_brandt",
                         SYNTHETIC_KB)
        if np.all((pixels >= 0) & (pixels <= np.array(SYNTHETIC_SIZE) - 1)):
            out.append(pixels + rng.normal(0, noise_px, pixels.shape))
    return points, np.array(out), SYNTHETIC_SIZE


def load_boofcv_chessboard(folder: Path = BOOFCV):
    """points (24, 3) (unit squares, BoofCV's), pixels (V, 24, 2) of the images where the
    whole board is found, image_size."""
    import cv2

    from rigcal.targets.chessboard import detect_chessboard
    from rigcal.targets.specs.chessboard import ChessboardSpec

    spec = ChessboardSpec(cols=4, rows=6, squareSize=1.0)
    views, size = [], None
    for path in sorted(folder.glob("*.jpg"), key=lambda p: int(p.stem)):
        image = cv2.imread(str(path))
        size = (image.shape[1], image.shape[0])
        found = detect_chessboard(image, cols=spec.cols, rows=spec.rows)
        if len(found.ids) == spec.cols * spec.rows:
            pixels = np.full((spec.cols * spec.rows, 2), np.nan)
            pixels[found.ids] = found.pixels
            views.append(pixels)
    return spec.points(), np.array(views), size


def boofcv_mei(folder: Path = BOOFCV) -> np.ndarray:
    """BoofCV's Mei solution (fisheye.yaml) as rigcal mei params."""
    import yaml

    doc = yaml.safe_load((folder / "fisheye.yaml").read_text())
    pinhole, distortion = doc["pinhole"], doc["radial_tangential"]
    return np.array([pinhole["fx"], pinhole["fy"], pinhole["cx"], pinhole["cy"],
                     doc["mirror_offset"], *distortion["radial"][:2],
                     distortion["t1"], distortion["t2"]])


def rms_of(model, params, R, t, points, pixels) -> float:
    in_cam = np.einsum("vij,pj->vpi", R, points) + t[:, None]
    error = project(in_cam, model, params) - pixels
    return float(np.sqrt(np.nanmean(np.sum(error**2, axis=-1))))


def rigcal_solve(model, points, pixels, size):
    result = calibrate_single(points, pixels, model=model, image_size=size, options=OPTIONS)
    return result.params, result.rms_px


def omnidir_solve(points, pixels, size):
    """cv2.omnidir.calibrate -> (mei params, RMS recomputed over the views it kept)."""
    import cv2

    objects = [points.reshape(-1, 1, 3).astype(np.float64)] * len(pixels)
    images = [p.reshape(-1, 1, 2).astype(np.float64) for p in pixels]
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-8)
    rms, K, xi, D, rvecs, tvecs, kept = cv2.omnidir.calibrate(
        objects, images, size, None, None, None, cv2.omnidir.CALIB_FIX_SKEW, criteria)
    params = np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2], np.ravel(xi)[0], np.ravel(D)]
    kept = np.ravel(kept).astype(int)
    R = np.array([cv2.Rodrigues(r)[0] for r in rvecs])
    t = np.array([np.ravel(v) for v in tvecs])
    return params, rms_of("mei", params, R, t, points, pixels[kept]), len(kept)


def fisheye_solve(points, pixels, size):
    """cv2.fisheye.calibrate -> (kannala_brandt params, its RMS) or None when it fails."""
    import cv2

    objects = [points.reshape(1, -1, 3).astype(np.float64)] * len(pixels)
    images = [p.reshape(1, -1, 2).astype(np.float64) for p in pixels]
    flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-10)
    try:
        rms, K, D, rvecs, tvecs = cv2.fisheye.calibrate(objects, images, size, None, None,
                                                        flags=flags, criteria=criteria)
    except cv2.error as exc:
        return None, str(exc).strip().splitlines()[-1]
    params = np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2], np.ravel(D)]
    R = np.array([cv2.Rodrigues(r)[0] for r in rvecs])
    t = np.array([np.ravel(v) for v in tvecs])
    return params, rms_of("kannala_brandt", params, R, t, points, pixels)


def odd_even(solve, model, points, pixels, size) -> float:
    odd, even = solve(points, pixels[1::2], size)[0], solve(points, pixels[::2], size)[0]
    if odd is None or even is None:
        return float("nan")
    return projection_difference(model, odd, model, even, size).worst_px


def held_out(solve, model, points, pixels, size) -> float:
    """RMS over both halves of the views posed with the other half's intrinsics, px."""
    halves = (np.arange(0, len(pixels), 2), np.arange(1, len(pixels), 2))
    errors = []
    for fit, test in (halves, halves[::-1]):
        params = solve(points, pixels[fit], size)[0]
        if params is None:
            return float("nan")
        keep = np.all(np.isfinite(pixels[test]), axis=-1)
        errors.append(held_out_residuals(model, params, None, points, pixels[test], keep))
    return held_out_rms(np.concatenate(errors))


def compare(name: str, points, pixels, size) -> dict:
    """Prints the table of one data set; returns rigcal's params by model."""
    print(f"{name}: {len(pixels)} views x {points.shape[0]} corners, {size[0]}x{size[1]}")
    print(f"{'solver':28s} {'RMS px':>8s} {'odd/even px':>12s} {'held-out px':>12s} "
          f"{'time ms':>9s}")
    solutions = {}
    for model in MODELS:
        def solve(p, q, s, model=model):
            return rigcal_solve(model, p, q, s)
        params, rms = solve(points, pixels, size)
        solutions[model] = params
        seconds = best_time(lambda: solve(points, pixels, size), repeats=3)
        print(f"{'rigcal ' + model:28s} {rms:8.4f} "
              f"{odd_even(solve, model, points, pixels, size):12.3f} "
              f"{held_out(solve, model, points, pixels, size):12.4f} {1e3 * seconds:9.1f}")
    params, rms, kept = omnidir_solve(points, pixels, size)
    seconds = best_time(lambda: omnidir_solve(points, pixels, size), repeats=3)
    print(f"{f'cv2.omnidir ({kept} views kept)':28s} {rms:8.4f} "
          f"{odd_even(omnidir_solve, 'mei', points, pixels, size):12.3f} "
          f"{held_out(omnidir_solve, 'mei', points, pixels, size):12.4f} {1e3 * seconds:9.1f}")
    difference = projection_difference("mei", solutions["mei"], "mei", params, size)
    print(f"rigcal mei vs cv2.omnidir: worst projection difference {difference.worst_px:.3f} px "
          f"over {100 * difference.valid_fraction:.0f} % of the imager")
    fisheye, rms = fisheye_solve(points, pixels, size)
    if fisheye is None:
        print(f"cv2.fisheye: failed ({rms})")
    else:
        seconds = best_time(lambda: fisheye_solve(points, pixels, size), repeats=3)
        print(f"{'cv2.fisheye':28s} {rms:8.4f} "
              f"{odd_even(fisheye_solve, 'kannala_brandt', points, pixels, size):12.3f} "
              f"{held_out(fisheye_solve, 'kannala_brandt', points, pixels, size):12.4f} "
              f"{1e3 * seconds:9.1f}")
        difference = projection_difference("kannala_brandt", solutions["kannala_brandt"],
                                           "kannala_brandt", fisheye, size)
        print(f"rigcal kannala_brandt vs cv2.fisheye: worst projection difference "
              f"{difference.worst_px:.3f} px over {100 * difference.valid_fraction:.0f} % of "
              "the imager")
    return solutions


def main(argv=()) -> int:
    for folder in (DATA, BOOFCV):
        if not folder.exists():
            print(f"skipped: {folder} is absent")
            return 0
    compare("cv::omnidir tutorial corners", *load_omnidir())
    print()
    points, pixels, size = synthetic_kannala_brandt()
    solutions = compare("synthetic kannala_brandt lens (truth known), 0.3 px noise", points,
                        pixels, size)
    difference = projection_difference("kannala_brandt", solutions["kannala_brandt"],
                                       "kannala_brandt", SYNTHETIC_KB, size)
    print(f"rigcal kannala_brandt vs the truth: worst projection difference "
          f"{difference.worst_px:.3f} px over {100 * difference.valid_fraction:.0f} % of the "
          "imager")
    print()
    solutions = compare("BoofCV fisheye chessboard", *load_boofcv_chessboard())
    size = load_boofcv_chessboard()[2]
    difference = projection_difference("mei", solutions["mei"], "mei", boofcv_mei(), size)
    print(f"rigcal mei vs BoofCV's fisheye.yaml: worst projection difference "
          f"{difference.worst_px:.3f} px over {100 * difference.valid_fraction:.0f} % of the "
          "imager")
    return 0


def bench_fisheye() -> str:
    """`make bench`'s section: main's tables as a markdown block."""
    import contextlib
    import io
    text = io.StringIO()
    with contextlib.redirect_stdout(text):
        main()
    return "### Fisheye lenses on real corners (rigcal, cv2.omnidir, cv2.fisheye)\n\n```\n" + \
        text.getvalue() + "```\n"


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
