"""Accuracy of recon/ against ground truth, and on real BoofCV stereo scenes.

    .venv/bin/python -m bench.recon            # every table
    .venv/bin/python -m bench.recon sparse     # one: sparse|dense|box|boofcv

sparse  triangulated depth error vs distance against the predicted standard
        deviation (covariance from pixel noise, and from pixel noise + rig
        uncertainty): a ratio near 1 means the covariance is honest.
dense   SGBM on rendered fronto-parallel planes: depth bias and robust spread vs
        distance, against Z^2 sigma_d / (f B) with one sigma_d fitted over all.
box     SGBM on a rendered box in front of a backdrop: share of pixels within 1 %.
boofcv  Bumblebee2 scenes rectified with BoofCV's calibration (and, for comparison,
        OpenCV's stereoCalibrate of the same chessboard pairs): vertical disparity
        of matched SIFT features (epipolar lines horizontal?) and dense cloud size.
"""
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from bench import SHARED_DATA
from rigcal.calib import poses
from rigcal.calib.bundle import POSE_TANGENT_NAMES, ParameterCovariance, ParameterLabel
from rigcal.calib.camera import Camera, CameraRig
from rigcal.calib.models import model_info
from rigcal.recon import synthetic_scene
from rigcal.recon.boofcv import read_boofcv_stereo
from rigcal.recon.dense import SgbmParameters, reconstruct_dense
from rigcal.recon.matching import match_features
from rigcal.recon.rectify import rectify, rectify_pixels, remap_pair
from rigcal.recon.triangulate import triangulate

BOOFCV_SCENES = ("chair01", "chair02", "garden01", "garden02", "lantern01", "stones01",
                 "sundial01", "wall01")

#: 1.4826 x median absolute deviation = sigma for a Gaussian; robust to SGBM outliers.
_MAD_TO_SIGMA = 1.4826


def synthetic_rig(*, image_size=(640, 480), baseline_m: float = 0.12) -> CameraRig:
    """A distorted (opencv4) stereo pair with a slightly rotated right camera."""
    width, height = image_size
    focal = 0.625 * width
    left = np.array([focal, focal, (width - 1) / 2, (height - 1) / 2, -0.25, 0.07, 5e-4, -3e-4])
    right = left * [1.005, 1.003, 1, 1, 1, 1, 1, 1] + [0, 0, 2, -1, 0, 0, 0, 0]
    pose = poses.Pose(poses.matrix_from_rotvec([0.002, 0.01, -0.003]),
                      np.array([-baseline_m, 0.001, -0.002]))
    return CameraRig((Camera("left", "opencv4", left, image_size),
                      Camera("right", "opencv4", right, image_size, pose)))


def rig_covariance_example(rig: CameraRig) -> ParameterCovariance:
    """A diagonal rig covariance: right camera's pose (0.1 mrad, 0.2 mm) and both
    cameras' fx, fy, cx, cy (0.3 px) — typical of a good calibration."""
    labels, variances = [], []
    for index in range(len(rig.cameras)):
        for name in ("fx", "fy", "cx", "cy"):
            labels.append(ParameterLabel("intrinsics", index, name))
            variances.append(0.3**2)
    for name in POSE_TANGENT_NAMES:
        labels.append(ParameterLabel("cam_from_rig", 1, name))
        variances.append(1e-4**2 if name.startswith("r") else 2e-4**2)
    return ParameterCovariance(np.diag(variances), tuple(labels))


def shifted_rig(rig: CameraRig, labels, values) -> CameraRig:
    """`rig` moved by `values` (F,) along the parameters `labels` (ParameterLabel),
    poses in bundle's tangent convention (R <- Exp(w) R, t <- t + dt)."""
    cameras = list(rig.cameras)
    for value, label in zip(values, labels):
        camera = cameras[label.index]
        if label.block == "intrinsics":
            params = camera.params.copy()
            params[model_info(camera.model).param_names.index(label.name)] += value
            cameras[label.index] = dataclasses.replace(camera, params=params)
            continue
        k = POSE_TANGENT_NAMES.index(label.name)
        R, t = camera.cam_from_rig
        if k < 3:
            R = poses.matrix_from_rotvec(value * np.eye(3)[k]) @ R
        else:
            t = t + value * np.eye(3)[k - 3]
        cameras[label.index] = dataclasses.replace(camera, cam_from_rig=poses.Pose(R, t))
    return CameraRig(tuple(cameras))


def _drawn_rig(rig: CameraRig, covariance: ParameterCovariance,
               rng: np.random.Generator) -> CameraRig:
    """A rig drawn from N(rig, covariance)."""
    draw = rng.multivariate_normal(np.zeros(len(covariance.labels)), covariance.matrix)
    return shifted_rig(rig, covariance.labels, draw)


@dataclasses.dataclass(frozen=True)
class SparseRow:
    """One distance: RMS depth error (m) over trials and the RMS predicted std (m)."""

    distance_m: float
    rms_error_m: float
    predicted_m: float
    with_rig: bool

    @property
    def ratio(self) -> float:
        return self.rms_error_m / self.predicted_m


def sparse_accuracy(*, distances=(1.0, 2.0, 4.0, 8.0, 16.0), points: int = 200,
                    trials: int = 20, pixel_sigma_px: float = 0.3,
                    seed: int = 9) -> list[SparseRow]:
    """Monte Carlo of triangulated depth vs the covariance's prediction, without and
    with rig uncertainty (the rig drawn per trial from rig_covariance_example)."""
    rng = np.random.default_rng(seed)
    rig = synthetic_rig()
    covariance = rig_covariance_example(rig)
    rows = []
    for with_rig in (False, True):
        for distance in distances:
            truth = np.column_stack([rng.uniform(-0.3, 0.3, (points, 2)) * distance,
                                     np.full(points, distance)])
            errors, predicted = [], []
            for _ in range(trials):
                true_rig = _drawn_rig(rig, covariance, rng) if with_rig else rig
                pixels = np.stack([c.project_from_rig(truth) for c in true_rig.cameras])
                pixels = pixels + rng.normal(0, pixel_sigma_px, pixels.shape)
                estimate = triangulate(rig, pixels, pixel_sigma_px=pixel_sigma_px,
                                       rig_covariance=covariance if with_rig else None)
                ok = estimate.ok
                errors.append(estimate.points[ok, 2] - truth[ok, 2])
                predicted.append(estimate.std[ok, 2])
            rows.append(SparseRow(distance, float(np.sqrt(np.mean(np.concatenate(errors)**2))),
                                  float(np.sqrt(np.mean(np.concatenate(predicted)**2))),
                                  with_rig))
    return rows


@dataclasses.dataclass(frozen=True)
class DenseRow:
    """One plane distance: valid share, median error (m), robust sigma (m), the
    disparity noise it implies, sigma f B / Z^2 (px), and the predicted
    Z^2 sigma_d / (f B) (m) with one sigma_d (the median over distances)."""

    distance_m: float
    valid_fraction: float
    median_error_m: float
    robust_sigma_m: float
    implied_sigma_d_px: float
    predicted_m: float


def _dense_errors(rig: CameraRig, patches, parameters: SgbmParameters):
    renders = [synthetic_scene.render(c, patches) for c in rig.cameras]
    result = reconstruct_dense(rig, renders[0].image, renders[1].image, parameters=parameters)
    rect = result.rectification
    # Truth depth of each rectified pixel's ray: re-render rect0 through its own pinhole.
    rect_camera = Camera("rect0", "pinhole", rect.K[[0, 1, 0, 1], [0, 1, 2, 2]],
                         rect.image_size, poses.invert(*rect.rig_from_rect0))
    truth = synthetic_scene.render(rect_camera, patches, supersample=1).depth
    return result, truth


def dense_accuracy(*, distances=(1.0, 2.0, 4.0, 8.0), image_size=(640, 480),
                   seed: int = 5) -> tuple[list[DenseRow], float]:
    """SGBM depth on textured fronto planes; returns rows and the fitted sigma_d (px)."""
    rng = np.random.default_rng(seed)
    rig = synthetic_rig(image_size=image_size)
    texture = synthetic_scene.random_texture(rng)
    parameters = SgbmParameters(num_disparities=64)
    measured = []
    for distance in distances:
        # Texels ~0.7 px at the image centre at every distance: the same look.
        texel = 0.7 * distance / rig.cameras[0].params[0]
        plane = [synthetic_scene.fronto_plane(distance, texture, half_size_m=2 * distance,
                                              texel_m=texel)]
        result, truth = _dense_errors(rig, plane, parameters)
        valid = np.isfinite(result.depth) & np.isfinite(truth)
        error = result.depth[valid] - truth[valid]
        median = float(np.median(error))
        sigma = _MAD_TO_SIGMA * float(np.median(np.abs(error - median)))
        scale = distance**2 / (result.rectification.focal_px * result.rectification.baseline_m)
        measured.append((distance, valid.sum() / np.isfinite(truth).sum(), median, sigma, scale))
    # One sigma_d for all distances: the median of the implied ones (a Z^2 law with
    # constant disparity noise predicts equal implied values).
    sigma_d = float(np.median([s / sc for _, _, _, s, sc in measured]))
    rows = [DenseRow(d, float(v), m, s, s / sc, sc * sigma_d) for d, v, m, s, sc in measured]
    return rows, sigma_d


@dataclasses.dataclass(frozen=True)
class BoxResult:
    """valid_fraction of rectified pixels with truth; within_1pct share of those
    with |error| < 1 % of depth; median_abs_error_m."""

    valid_fraction: float
    within_1pct: float
    median_abs_error_m: float


def box_accuracy(*, image_size=(640, 480), seed: int = 6) -> BoxResult:
    """A 0.6 m cube at 2 m (turned 30 deg) in front of a backdrop at 4 m."""
    rng = np.random.default_rng(seed)
    rig = synthetic_rig(image_size=image_size)
    texture = synthetic_scene.random_texture(rng)
    texel = 0.7 * 2.0 / rig.cameras[0].params[0]
    R = poses.matrix_from_rotvec([0.3, np.radians(30), 0.1])
    patches = synthetic_scene.box_patches([0.0, 0.0, 2.0], 0.6, R, texture, texel_m=texel)
    patches.append(synthetic_scene.fronto_plane(4.0, texture, half_size_m=8.0, texel_m=2 * texel))
    result, truth = _dense_errors(rig, patches, SgbmParameters(num_disparities=64))
    has_truth = np.isfinite(truth)
    valid = np.isfinite(result.depth) & has_truth
    error = np.abs(result.depth[valid] - truth[valid])
    return BoxResult(float(valid.sum() / has_truth.sum()),
                     float(np.mean(error < 0.01 * truth[valid])), float(np.median(error)))


@dataclasses.dataclass(frozen=True)
class EpipolarRow:
    """One real pair: matches, vertical disparity |y0 - y1| of matched features in
    the rectified images (px): median, RMS, mean (signed); the same median after
    NCC refinement of each match (feature localization noise removed) and how many
    matches it refined; and the dense cloud size."""

    scene: str
    matches: int
    median_abs_dy_px: float
    rms_dy_px: float
    mean_dy_px: float
    refined_matches: int
    refined_median_abs_dy_px: float
    refined_mean_dy_px: float
    cloud_points: int


#: NCC refinement: template half-size, search radius (px), and the lowest peak
#: correlation accepted (below it the patch is too ambiguous to measure dy).
_NCC_HALF, _NCC_SEARCH, _NCC_MIN_PEAK = 7, 3, 0.9


def _parabola_peak(scores: np.ndarray) -> float:
    """Sub-pixel offset in (-0.5, 0.5) of the maximum of 3 samples (centre highest)."""
    left, centre, right = scores
    denominator = left - 2 * centre + right
    return 0.0 if denominator >= 0 else 0.5 * (left - right) / denominator


def ncc_vertical_disparity(rectified0: np.ndarray, rectified1: np.ndarray, points0: np.ndarray,
                           points1: np.ndarray) -> np.ndarray:
    """dy (M,) = y0 - y1 of rectified matches re-measured by normalized cross-correlation
    of a (2h+1)^2 patch of image 0 over a +-3 px window of image 1 around the match, with
    parabolic sub-pixel peaks; NaN where the patch leaves an image or the peak is weak."""
    grey = [cv2.cvtColor(im, cv2.COLOR_BGR2GRAY) if im.ndim == 3 else im
            for im in (rectified0, rectified1)]
    h, r = _NCC_HALF, _NCC_SEARCH
    out = np.full(len(points0), np.nan)
    for k, ((x0, y0), (x1, y1)) in enumerate(zip(np.round(points0).astype(int),
                                                 np.round(points1).astype(int))):
        if min(x0 - h, y0 - h, x1 - h - r, y1 - h - r) < 0 or \
                max(x0 + h, x1 + h + r) >= grey[0].shape[1] or \
                max(y0 + h, y1 + h + r) >= grey[0].shape[0]:
            continue
        template = grey[0][y0 - h:y0 + h + 1, x0 - h:x0 + h + 1]
        window = grey[1][y1 - h - r:y1 + h + r + 1, x1 - h - r:x1 + h + r + 1]
        scores = cv2.matchTemplate(window, template, cv2.TM_CCOEFF_NORMED)
        row, column = np.unravel_index(np.argmax(scores), scores.shape)
        if scores[row, column] < _NCC_MIN_PEAK or not (0 < row < 2 * r) or \
                not (0 < column < 2 * r):
            continue
        found_y = y1 - r + row + _parabola_peak(scores[row - 1:row + 2, column])
        out[k] = y0 - found_y
    return out


def opencv_bumblebee_rig(data: Path = SHARED_DATA) -> CameraRig:
    """A peer's calibration of the same Bumblebee2 from the same 11 chessboard pairs
    (6x4 inner corners, 30 mm): cv2.calibrateCamera per camera then cv2.stereoCalibrate,
    k1 k2 only (BoofCV's model), as an opencv4 CameraRig."""
    folder = data / "boofcv-stereo-calibration" / "Bumblebee2_Chess"
    board = np.zeros((24, 3), np.float32)
    board[:, :2] = np.mgrid[0:6, 0:4].T.reshape(-1, 2) * 0.030
    objects, corners = [], ([], [])
    for index in range(1, 12):
        found = [cv2.findChessboardCornersSB(
            cv2.imread(str(folder / f"{side}{index:02d}.jpg"), cv2.IMREAD_GRAYSCALE), (6, 4))
            for side in ("left", "right")]
        if all(ok for ok, _ in found):
            objects.append(board)
            for side, (_, points) in enumerate(found):
                corners[side].append(points)
    flags = cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST
    size = (640, 480)
    mono = [cv2.calibrateCamera(objects, c, size, None, None, flags=flags)[1:3] for c in corners]
    _, K0, d0, K1, d1, R, T, _, _ = cv2.stereoCalibrate(
        objects, *corners, *mono[0], *mono[1], size,
        flags=flags | cv2.CALIB_USE_INTRINSIC_GUESS)

    def camera(name, K, d, pose):
        return Camera(name, "opencv4", np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2],
                                             d.ravel()[:4]], size, pose)
    return CameraRig((camera("left", K0, d0, poses.Pose(np.eye(3), np.zeros(3))),
                      camera("right", K1, d1, poses.Pose(R, T.ravel()))))


def boofcv_rig(data: Path = SHARED_DATA) -> CameraRig:
    """BoofCV's own solution, stereo.yaml of Bumblebee2_Chess."""
    return read_boofcv_stereo(data / "boofcv-stereo-calibration" / "Bumblebee2_Chess" /
                              "stereo.yaml")


def boofcv_epipolar(data: Path = SHARED_DATA, *, scenes=BOOFCV_SCENES, dense: bool = True,
                    rig: CameraRig | None = None) -> list[EpipolarRow]:
    """Bumblebee2 scenes rectified with `rig` (default BoofCV's stereo.yaml): epipolar
    error on SIFT matches (ratio test + a 2 px epipolar gate, computed before
    rectification)."""
    rig = boofcv_rig(data) if rig is None else rig
    rectification = rectify(rig)
    rows, pooled = [], []
    for scene in scenes:
        images = [cv2.imread(str(data / "boofcv-stereo-scenes" / f"{scene}_{side}.jpg"))
                  for side in ("left", "right")]
        matches = match_features(rig, *images)
        points = [rectify_pixels(rectification, rig, k, p)
                  for k, p in enumerate((matches.pixels0, matches.pixels1))]
        dy = points[0][:, 1] - points[1][:, 1]
        rectified = remap_pair(rectification, rig, *images)
        refined = ncc_vertical_disparity(*rectified, *points)
        cloud = (len(reconstruct_dense(rig, *images, rectification=rectification).cloud.points)
                 if dense else 0)
        rows.append(_epipolar_row(scene, dy, refined, cloud))
        pooled.append((dy, refined))
    if len(scenes) > 1:
        rows.append(_epipolar_row("all (pooled)", *(np.concatenate(p) for p in zip(*pooled)),
                                  sum(r.cloud_points for r in rows)))
    return rows


def _epipolar_row(scene: str, dy: np.ndarray, refined: np.ndarray,
                  cloud_points: int) -> EpipolarRow:
    kept = refined[np.isfinite(refined)]
    return EpipolarRow(scene, len(dy), float(np.median(np.abs(dy))),
                       float(np.sqrt(np.mean(dy**2))), float(np.mean(dy)), len(kept),
                       float(np.median(np.abs(kept))) if len(kept) else np.nan,
                       float(np.mean(kept)) if len(kept) else np.nan, cloud_points)


# ------------------------------------------------------------------ tables

def _sparse_table() -> str:
    lines = ["| distance m | rig uncertainty | RMS depth error mm | predicted std mm | ratio |",
             "|---|---|---|---|---|"]
    for row in sparse_accuracy():
        lines.append(f"| {row.distance_m:g} | {'yes' if row.with_rig else 'no'} | "
                     f"{1e3 * row.rms_error_m:.2f} | {1e3 * row.predicted_m:.2f} | "
                     f"{row.ratio:.2f} |")
    return "\n".join(lines)


def _dense_table() -> str:
    rows, sigma_d = dense_accuracy()
    lines = [f"SGBM disparity noise sigma_d = {sigma_d:.3f} px (median over distances)",
             "| plane distance m | valid % | median error mm | robust sigma mm | "
             "implied sigma_d px | predicted mm | ratio |", "|---|---|---|---|---|---|---|"]
    for row in rows:
        lines.append(f"| {row.distance_m:g} | {100 * row.valid_fraction:.1f} | "
                     f"{1e3 * row.median_error_m:.2f} | {1e3 * row.robust_sigma_m:.2f} | "
                     f"{row.implied_sigma_d_px:.3f} | {1e3 * row.predicted_m:.2f} | "
                     f"{row.robust_sigma_m / row.predicted_m:.2f} |")
    return "\n".join(lines)


def _box_table() -> str:
    box = box_accuracy()
    return ("| valid % | within 1 % of depth | median abs error mm |\n|---|---|---|\n"
            f"| {100 * box.valid_fraction:.1f} | {100 * box.within_1pct:.1f} % | "
            f"{1e3 * box.median_abs_error_m:.2f} |")


def _boofcv_table() -> str:
    if not (SHARED_DATA / "boofcv-stereo-scenes").is_dir():
        return f"(skipped: {SHARED_DATA} absent)"
    return "\n\n".join(f"calibration: {name}\n\n{_epipolar_table(make(SHARED_DATA))}"
                       for name, make in (("BoofCV stereo.yaml", boofcv_rig),
                                          ("OpenCV stereoCalibrate of the same 11 pairs",
                                           opencv_bumblebee_rig)))


def _epipolar_table(rig: CameraRig) -> str:
    lines = ["| scene | matches | median abs dy px | RMS dy px | mean dy px | NCC-refined | "
             "refined median abs dy px | refined mean dy px | cloud points |",
             "|---|---|---|---|---|---|---|---|---|"]
    for row in boofcv_epipolar(rig=rig):
        lines.append(f"| {row.scene} | {row.matches} | {row.median_abs_dy_px:.3f} | "
                     f"{row.rms_dy_px:.3f} | {row.mean_dy_px:+.3f} | {row.refined_matches} | "
                     f"{row.refined_median_abs_dy_px:.3f} | {row.refined_mean_dy_px:+.3f} | "
                     f"{row.cloud_points} |")
    return "\n".join(lines)


TABLES: dict[str, Callable[[], str]] = {"sparse": _sparse_table, "dense": _dense_table,
                                        "box": _box_table, "boofcv": _boofcv_table}


def bench_recon(names=tuple(TABLES)) -> str:
    """The chosen tables as markdown (the function `make bench` registers)."""
    return "\n\n".join(f"### recon {name}\n\n{TABLES[name]()}" for name in names)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("tables", nargs="*", metavar="TABLE",
                        help=f"any of {', '.join(TABLES)} (default: all)")
    args = parser.parse_args(argv)
    unknown = [t for t in args.tables if t not in TABLES]
    if unknown:
        parser.error(f"unknown table(s) {', '.join(unknown)}; choose from {', '.join(TABLES)}")
    print(bench_recon(tuple(args.tables) or tuple(TABLES)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
