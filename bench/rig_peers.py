"""One rig's detections handed to the peers: mrcal's corners.vnl (and mrcal-calibrate-cameras
read back) and OpenCV's object/image points (cv2.calibrateCamera + cv2.stereoCalibrate).

Used by bench/real_rigs.py; the conversions are tested in tests/test_bench_real_rigs.py.

mrcal's board is a regular grid: point (i, j) at (i, j) * spacing, written row-major, every
point of every view on its own row ('- - -' for a corner the detector did not find, one
'- -' row for an image without the board).  A target whose points lie on a coarser regular
grid's nodes (a chessboard: the grid itself; Kalibr's AprilGrid: tag corners at multiples
of tagSize * tagSpacing / 3 = 8.8 mm for EuRoC's, a 76 x 76 grid) is embedded in that grid
(board_grid), the nodes no feature sits on always missing: mrcal then solves the target's
exact geometry.  Image names are '<camera>-<position index>.png', one glob per camera, so
that mrcal pairs the views into positions by the number, as it pairs real file names.
"""
from __future__ import annotations

import dataclasses
import math
import subprocess
from pathlib import Path
from typing import Sequence

import numpy as np

from rigcal.calib import poses
from rigcal.calib.camera import Camera, CameraRig, default_provenance
from rigcal.errors import InputError

#: A view with fewer points is not given to any peer (mrcal drops boards of <= 3 corners;
#: rig.observations.MIN_POINTS_PER_VIEW agrees).
MIN_VIEW_POINTS = 4
#: Regular grids tried for board_grid: spacing = smallest coordinate step / k, k <= this.
MAX_GRID_SUBDIVISION = 12
#: mrcal-calibrate-cameras writes one .cameramodel per camera under this name.
MRCAL_MODEL_NAME = "camera-{}.cameramodel"


@dataclasses.dataclass(frozen=True)
class BoardGrid:
    """The regular grid mrcal sees a planar target as.

    spacing           grid step (target length units)
    width_n, height_n nodes along the target's x and y
    node              (P,) int: the row-major node (j * width_n + i) of each target point
    """

    spacing: float
    width_n: int
    height_n: int
    node: np.ndarray

    def mrcal_options(self) -> list[str]:
        return ["--object-spacing", f"{self.spacing:.12g}", "--object-width-n",
                str(self.width_n), "--object-height-n", str(self.height_n)]


def board_grid(target_points: np.ndarray) -> BoardGrid:
    """The coarsest regular grid whose nodes hold every point of a planar target (P, 3),
    z = 0; InputError when none within MAX_GRID_SUBDIVISION."""
    points = np.asarray(target_points, float)
    if points.ndim != 2 or points.shape[1] != 3 or not np.allclose(points[:, 2], 0):
        raise InputError(f"must be a planar target (P, 3) with z = 0, got {points.shape}",
                         source="target_points")
    offsets = points[:, :2] - points[:, :2].min(axis=0)
    steps = np.diff(np.unique(offsets.round(12)))
    extent = max(float(offsets.max()), 1e-300)
    step = float(steps[steps > 1e-9 * extent].min())
    for k in range(1, MAX_GRID_SUBDIVISION + 1):
        cells = offsets / (step / k)
        if np.all(np.abs(cells - cells.round()) < 1e-6):
            ij = cells.round().astype(int)
            width_n, height_n = (int(v) + 1 for v in ij.max(axis=0))
            return BoardGrid(step / k, width_n, height_n, ij[:, 1] * width_n + ij[:, 0])
    raise InputError(f"its points lie on no regular grid of step {step:g}/k, k <= "
                     f"{MAX_GRID_SUBDIVISION}: mrcal cannot take it", source="target_points")


def image_name(camera: str, position: int) -> str:
    """The name a view has in corners.vnl; mrcal's frame number is `position`."""
    return f"{camera}-{position:04d}.png"


def camera_globs(cameras: Sequence[str]) -> list[str]:
    """One mrcal glob per camera, matching image_name's names of that camera only."""
    return [f"{camera}-*.png" for camera in cameras]


def corners_vnl(pixels: np.ndarray, grid: BoardGrid, cameras: Sequence[str],
                positions: Sequence[int]) -> str:
    """corners.vnl text of pixels (C, M, P, 2) (NaN = not seen) at `positions`: every
    camera's image at every one of them, '- -' where it has < MIN_VIEW_POINTS points."""
    lines = ["# filename x y level"]
    nodes = grid.width_n * grid.height_n
    for j in positions:
        for c, camera in enumerate(cameras):
            name = image_name(camera, int(j))
            seen = np.isfinite(pixels[c, j]).all(axis=1)
            if seen.sum() < MIN_VIEW_POINTS:
                lines.append(f"{name} - -")
                continue
            on_grid = np.full((nodes, 2), np.nan)
            on_grid[grid.node[seen]] = pixels[c, j, seen]
            lines += [f"{name} {x:.6f} {y:.6f} 0" if np.isfinite(x) else f"{name} - - -"
                      for x, y in on_grid]
    return "\n".join(lines) + "\n"


@dataclasses.dataclass(frozen=True)
class PeerResult:
    """A peer's calibration of one set of positions.

    rig          CameraRig (cam_from_rig: camera 0 is the rig frame)
    rms_px       RMS over the inliers of |residual|, per point
    inliers      observed points the RMS is over
    outliers     observed points the peer rejected
    views        (camera, position) views it used
    """

    rig: CameraRig
    rms_px: float
    inliers: int
    outliers: int
    views: int


def mrcal_command(corners: Path, cameras: Sequence[str], grid: BoardGrid,
                  image_size: tuple[int, int], focal_px: float, outdir: Path) -> list[str]:
    """mrcal-calibrate-cameras with its defaults (outlier rejection, board warp), opencv5."""
    return ["mrcal-calibrate-cameras", "--corners-cache", str(corners),
            "--lensmodel", "LENSMODEL_OPENCV5", "--focal", f"{focal_px:g}",
            *grid.mrcal_options(), "--imagersize", *map(str, image_size),
            "--outdir", str(outdir), *camera_globs(cameras)]


def run_mrcal(pixels: np.ndarray, grid: BoardGrid, cameras: Sequence[str],
              positions: Sequence[int], image_size: tuple[int, int], focal_px: float,
              folder: Path) -> PeerResult:
    """mrcal-calibrate-cameras on `positions` of pixels (C, M, P, 2), in `folder`."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "corners.vnl").write_text(corners_vnl(pixels, grid, cameras, positions))
    run = subprocess.run(mrcal_command(folder / "corners.vnl", cameras, grid, image_size,
                                       focal_px, folder), cwd=folder,
                         capture_output=True, text=True)
    if run.returncode != 0:
        last = (run.stderr.strip().splitlines() or ["(no message)"])[-1]
        raise RuntimeError(f"mrcal-calibrate-cameras failed: {last}")
    return read_mrcal(folder, len(cameras))


def read_mrcal(folder: Path, cameras: int) -> PeerResult:
    """mrcal-calibrate-cameras' .cameramodel files in `folder` -> PeerResult: the rig
    (recon.rig_input) and the RMS of its residual vector over the inlier corners."""
    import mrcal
    from bench.rig import _mrcal_rms_per_point
    from rigcal.recon.rig_input import rig_from_cameramodels

    paths = [folder / MRCAL_MODEL_NAME.format(c) for c in range(cameras)]
    inputs = mrcal.cameramodel(str(paths[0])).optimization_inputs()
    x = mrcal.optimizer_callback(**inputs, no_jacobian=True, no_factorization=True)[1]
    boards = inputs["observations_board"]
    weight = boards[..., 2]
    inliers = int((weight > 0).sum())
    # mrcal marks its outliers by a negative weight; a missing corner has -1 from the start.
    observed = int(np.isfinite(boards[..., 0]).sum() - (boards[..., 0] < 0).sum())
    return PeerResult(rig_from_cameramodels(paths), _mrcal_rms_per_point(x, boards), inliers,
                      max(0, observed - inliers), int(len(boards)))


def mrcal_median_range(folder: Path, grid: BoardGrid) -> float:
    """Median distance of the board's centre from the reference camera over the frames of
    the calibration in `folder` (target units): rig.crossval.median_range, from mrcal."""
    import mrcal

    inputs = mrcal.cameramodel(str(folder / MRCAL_MODEL_NAME.format(0))).optimization_inputs()
    centre = np.array([(grid.width_n - 1) / 2, (grid.height_n - 1) / 2, 0.0]) * grid.spacing
    in_reference = mrcal.transform_point_rt(inputs["frames_rt_toref"], centre)
    return float(np.median(np.linalg.norm(in_reference, axis=-1)))


def _opencv_view(target_points, pixels_view):
    seen = np.isfinite(pixels_view).all(axis=1)
    return (target_points[seen].astype(np.float32), pixels_view[seen].astype(np.float32), seen)


def calibrate_opencv(target_points: np.ndarray, pixels: np.ndarray,
                     image_sizes: Sequence[tuple[int, int]], cameras: Sequence[str],
                     positions: Sequence[int]) -> PeerResult:
    """OpenCV's defaults: cv2.calibrateCamera per camera (k1 k2 p1 p2 k3 = opencv5) on
    every view of it, then cv2.stereoCalibrate of each camera against camera 0 on the
    points both see (CALIB_FIX_INTRINSIC, its default: the intrinsics of the first step).
    pixels (C, M, P, 2), NaN = not seen; only `positions` are used."""
    import cv2

    calibrated, squared, count, views = [], 0.0, 0, 0
    for c in range(len(cameras)):
        own = [_opencv_view(target_points, pixels[c, j]) for j in positions]
        own = [v for v in own if len(v[0]) >= MIN_VIEW_POINTS]
        if len(own) < 3:
            raise InputError(f"camera {cameras[c]!r} has {len(own)} views: too few for "
                             "cv2.calibrateCamera", source="positions")
        rms, K, d, _, _ = cv2.calibrateCamera([v[0] for v in own], [v[1] for v in own],
                                              tuple(image_sizes[c]), None, None)
        n = sum(len(v[0]) for v in own)
        squared, count, views = squared + rms ** 2 * n, count + n, views + len(own)
        calibrated.append((K, d.ravel()[:5]))
    out = []
    for c, (K, d) in enumerate(calibrated):
        R, t = np.eye(3), np.zeros(3)
        if c:
            R, t = _opencv_pair(target_points, pixels, positions, calibrated, c,
                                image_sizes, cameras)
        params = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], *d])
        out.append(Camera(cameras[c], "opencv5", params, tuple(image_sizes[c]),
                          poses.Pose(R, t)))
    rig = CameraRig(tuple(out), default_provenance(inputs={"opencv": "bench.rig_peers"}))
    return PeerResult(rig, math.sqrt(squared / count), count, 0, views)


def _opencv_pair(target_points, pixels, positions, calibrated, c, image_sizes, cameras):
    """cam_c_from_cam0 (R (3, 3), t (3,)) from cv2.stereoCalibrate on shared points."""
    import cv2

    objects, first, other = [], [], []
    for j in positions:
        both = np.isfinite(pixels[0, j]).all(axis=1) & np.isfinite(pixels[c, j]).all(axis=1)
        if both.sum() >= MIN_VIEW_POINTS:
            objects.append(target_points[both].astype(np.float32))
            first.append(pixels[0, j, both].astype(np.float32))
            other.append(pixels[c, j, both].astype(np.float32))
    if not objects:
        raise InputError(f"camera {cameras[c]!r} shares no view with {cameras[0]!r}: "
                         "cv2.stereoCalibrate cannot place it", source="positions")
    (K0, d0), (Kc, dc) = calibrated[0], calibrated[c]
    result = cv2.stereoCalibrate(objects, first, other, K0, d0, Kc, dc,
                                 tuple(image_sizes[0]), flags=cv2.CALIB_FIX_INTRINSIC)
    return result[5], result[6].ravel()
