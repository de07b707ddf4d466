"""Reconstruction with a calibrated rig (`rigcal reconstruct`): match -> triangulate, sparse,
and rectify -> match -> cloud, dense.  The computations are recon's; a stage adds its files.

    match_image_pairs(rig, pairs, cameras, options)   -> Matches   (features, epipolar gate)
    match_detection_pairs(rig, pairs, cameras)        -> Matches   (target point ids)
    triangulate_matches(rig, matches, options)        -> PointEstimates
    write_points(folder, labels, estimates)           -> points.vnl, points.ply
    dense_pairs(rig, pairs, cameras, options, folder) -> rectification.json,
                                                         rectified{0,1}.cameramodel, per pair:
                                                         rectified*.png, disparity.png,
                                                         cloud.ply (pinhole or latlon)

Errors name the inputs as the stages call them ("pairs", "detections", an image's path);
`rigcal reconstruct` renames them after its options (recon.arguments.renamed_sources).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import cv2
import numpy as np

from rigcal.calib import poses
from rigcal.calib.camera import CameraRig
from rigcal.calib.mrcal_model import load_mrcal
from rigcal.errors import InputError
from rigcal.fileio import atomic_path, atomic_write_bytes, atomic_write_json
from rigcal.recon.arguments import renamed_sources
from rigcal.recon.dense import SgbmParameters, reconstruct_dense
from rigcal.recon.latlon import choose_projection, rectify_pair
from rigcal.recon.matching import MatchOptions, match_detections, match_features
from rigcal.recon.ply import write_ply
from rigcal.recon.rectify import check_image
from rigcal.recon.rig_input import rig_covariance_from_calibration
from rigcal.recon.triangulate import PointEstimates, triangulate
from rigcal.recon.vnl import write_matches
from rigcal.recon.vnl import write_points as write_points_vnl
from rigcal.targets.detections import read_detections
from rigcal.targets.images import read_image

Progress = Callable[[str], None]


class Pair(NamedTuple):
    """One synchronized pair of files (images or detection files) of the two cameras; name
    labels its points and its output folder."""

    name: str
    first: str
    second: str


class Matches(NamedTuple):
    """Matched pixels ready to triangulate: labels (N,) name the points ("pair:i");
    pixels (V, N, 2) px, NaN where a camera did not see a point; cameras (V,) rig indices."""

    labels: list[str]
    pixels: np.ndarray
    cameras: tuple[int, ...]


def read_image_8bit(path: str) -> np.ndarray:
    """(H, W) or (H, W, 3) BGR uint8 pixels of an image file (targets.images.read_image:
    a missing, damaged or oversized file names itself)."""
    image = read_image(path, grey=False)
    if image.dtype != np.uint8:
        raise InputError(f"needs an 8-bit image, got {image.dtype}", source=path)
    return image


def _joined(labels: list[str], pixels: list[np.ndarray], cameras: Sequence[int]) -> Matches:
    return Matches(labels, np.concatenate(pixels, axis=1), tuple(cameras))


def match_image_pairs(rig: CameraRig, pairs: Sequence[Pair], cameras: Sequence[int],
                      options: MatchOptions = MatchOptions(), *,
                      progress: Progress | None = None) -> Matches:
    """Features matched in each image pair of `cameras` (two rig indices), kept where they
    agree with the rig's epipolar geometry; InputError (source "pairs") when no pair has
    any match."""
    labels, pixels = [], []
    for number, pair in enumerate(pairs, start=1):
        images = [read_image_8bit(pair.first), read_image_8bit(pair.second)]
        with renamed_sources({"image0": pair.first, "image1": pair.second}):
            matches = match_features(rig, *images, cameras=tuple(cameras), options=options)
        if progress:
            progress(f"pair {number} {pair.name}: {len(matches.pixels0)} matches "
                     f"({matches.num_candidates} before the epipolar check)")
        labels += [f"{pair.name}:{i}" for i in range(len(matches.pixels0))]
        pixels.append(np.stack([matches.pixels0, matches.pixels1]))
    if not labels:
        raise InputError("no feature matches in any pair", source="pairs")
    return _joined(labels, pixels, cameras)


def match_detection_pairs(rig: CameraRig, pairs: Sequence[Pair], cameras: Sequence[int], *,
                          progress: Progress | None = None) -> Matches:
    """The target points both detection files of each pair saw, matched by point id;
    InputError (source "detections") when no pair shares any (an empty result would look
    like one)."""
    labels, pixels = [], []
    for pair in pairs:
        matches = match_detections(rig, read_detections(pair.first),
                                   read_detections(pair.second), cameras=tuple(cameras),
                                   sources=(pair.first, pair.second))
        if progress:
            progress(f"{pair.name}: {len(matches.ids)} target points seen by both cameras")
        labels += [f"{pair.name}:{i}" for i in matches.ids]
        pixels.append(np.stack([matches.pixels0, matches.pixels1]))
    if not labels:
        raise InputError("no target point is seen by both cameras in any pair",
                         source="detections")
    return _joined(labels, pixels, cameras)


@dataclasses.dataclass(frozen=True)
class TriangulationOptions:
    """pixel_sigma_px: pixel noise of the point covariance; max_reprojection_px: flag
    points whose RMS reprojection error exceeds it (None: never); calibration: a
    rigcal-calibration summary whose rig covariance joins the point covariance."""

    pixel_sigma_px: float = 0.5
    max_reprojection_px: float | None = None
    calibration: Path | None = None


def triangulate_matches(rig: CameraRig, matches: Matches,
                        options: TriangulationOptions = TriangulationOptions()) -> PointEstimates:
    """The triangulate stage: every matched point, with its covariance and status."""
    covariance = (rig_covariance_from_calibration(options.calibration, rig)
                  if options.calibration else None)
    return triangulate(rig, matches.pixels, cameras=list(matches.cameras),
                       pixel_sigma_px=options.pixel_sigma_px,
                       max_reprojection_px=options.max_reprojection_px,
                       rig_covariance=covariance)


def write_matches_table(folder: Path, rig: CameraRig, matches: Matches) -> Path:
    """folder/matches.vnl: the matched pixels, as `--points` reads them back."""
    path = folder / "matches.vnl"
    write_matches(path, [rig.cameras[i].name for i in matches.cameras], matches.labels,
                  matches.pixels)
    return path


def write_points(folder: Path, labels: Sequence[str], estimates: PointEstimates, *,
                 ascii_ply: bool = False) -> Path:
    """folder/points.vnl (every point, its covariance and status) and points.ply (the
    points whose status is ok); returns points.vnl's path."""
    write_points_vnl(folder / "points.vnl", labels, estimates)
    write_ply(folder / "points.ply", estimates.points[estimates.ok], binary=not ascii_ply)
    return folder / "points.vnl"


def _write_png(path: Path, image: np.ndarray) -> None:
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise InputError("OpenCV could not encode the image", source=str(path))
    atomic_write_bytes(path, encoded.tobytes())


@dataclasses.dataclass(frozen=True)
class DenseOptions:
    """The rectification (rectification: "auto", "pinhole" or "latlon", auto = latlon when
    a camera sees more than recon.latlon.PINHOLE_MAX_FOV_DEG; fit: "all" source pixels
    kept, or "valid" ones only; fov_deg: the lenses' field of view for latlon, None = the
    models' over the imager) and SGBM's parameters; ascii_ply writes ASCII PLY clouds."""

    fit: str = "all"
    sgbm: SgbmParameters = SgbmParameters()
    ascii_ply: bool = False
    rectification: str = "auto"
    fov_deg: float | None = None


def dense_rectification(rig: CameraRig, cameras: Sequence[int], options: DenseOptions, *,
                        progress: Progress | None = None):
    """The rectification of the pair `cameras` that options ask for (auto: chosen by the
    cameras' fields of view), said in progress."""
    projection, why = options.rectification, "as asked"
    if projection == "auto":
        projection, why = choose_projection(rig, tuple(cameras), fov_deg=options.fov_deg)
    rectification = rectify_pair(rig, projection, cameras=tuple(cameras), fit=options.fit,
                                 fov_deg=options.fov_deg)
    if progress:
        width, height = rectification.image_size
        progress(f"rectification: {projection} ({why}), {width} x {height} px")
    return rectification


RECTIFICATION_FORMAT = "rigcal-rectification"


def write_rectification(path: Path, rig: CameraRig, rectification) -> None:
    """path (JSON, format rigcal-rectification v1): how to read the dense outputs — the
    projection ("pinhole" or "latlon") and its parameters, the rectified image size, the
    baseline, the cameras and rig_from_rect0 (R, t)."""
    R, t = rectification.rig_from_rect0
    atomic_write_json(path, {
        "format": RECTIFICATION_FORMAT, "version": 1, "projection": rectification.projection,
        **rectification.projection_parameters(),
        "image_size": list(rectification.image_size), "baseline_m": rectification.baseline_m,
        "cameras": [rig.cameras[i].name for i in rectification.cameras],
        "rig_from_rect0": {"R": np.asarray(R).tolist(), "t": np.asarray(t).tolist()},
        "depth": "rect0 z (pinhole) or the range from camera 0 (latlon), metres"})


def write_rectified_cameramodels(folder: Path, rectification) -> list[Path]:
    """folder/rectified0.cameramodel and rectified1.cameramodel: the rectified cameras as
    mrcal models (LENSMODEL_PINHOLE or LENSMODEL_LATLON), the rig frame as reference, so
    that mrcal's stereo tools (mrcal.stereo_range, mrcal.stereo_unproject) read the
    disparities."""
    mrcal = load_mrcal()
    lensmodel, params = rectification.mrcal_intrinsics()
    rect0_from_rig = poses.invert(*rectification.rig_from_rect0)
    paths = []
    for k in (0, 1):
        # rect1 is rect0 shifted by the baseline along x: x_rect1 = x_rect0 - (B, 0, 0).
        t = rect0_from_rig.t - np.array([k * rectification.baseline_m, 0.0, 0.0])
        rt = np.concatenate([poses.rotvec_from_matrix(rect0_from_rig.R), t])
        model = mrcal.cameramodel(intrinsics=(lensmodel, params),
                                  imagersize=np.array(rectification.image_size),
                                  extrinsics_rt_fromref=rt)
        paths.append(folder / f"rectified{k}.cameramodel")
        with atomic_path(paths[-1]) as tmp:
            model.write(str(tmp), note=f"rigcal {rectification.projection} rectified camera {k}")
    return paths


def dense_pairs(rig: CameraRig, pairs: Sequence[Pair], cameras: Sequence[int],
                options: DenseOptions, folder: Path, *,
                progress: Progress | None = None) -> list[Path]:
    """The dense stage: each image pair rectified (dense_rectification: pinhole, or
    latitude–longitude for wide lenses), matched (SGBM) and turned into a cloud,
    written to folder/<pair>/ (rectified0/1.png, disparity.png: 16 x disparity as 16-bit,
    0 where none; cloud.ply), with folder/rectification.json (write_rectification) and
    the rectified cameras as mrcal models (write_rectified_cameramodels).  Every image is checked before the first pair is written.
    Returns the cloud files."""
    rectification = dense_rectification(rig, cameras, options, progress=progress)
    # Every image checked before the first pair's folder is written: a bad last image
    # must not leave the earlier pairs' outputs behind as if the run had worked.
    for pair in pairs:
        for path, index in zip((pair.first, pair.second), cameras):
            check_image(read_image_8bit(path), rig.cameras[index], path)
    write_rectification(folder / "rectification.json", rig, rectification)
    write_rectified_cameramodels(folder, rectification)
    clouds = []
    for number, pair in enumerate(pairs, start=1):
        if progress:
            progress(f"pair {number} {pair.name}: rectifying and matching (SGBM)")
        images = [read_image_8bit(pair.first), read_image_8bit(pair.second)]
        with renamed_sources({"image0": pair.first, "image1": pair.second}):
            result = reconstruct_dense(rig, *images, rectification=rectification,
                                       parameters=options.sgbm)
        out = folder / pair.name
        for k, image in enumerate(result.rectified):
            _write_png(out / f"rectified{k}.png", image)
        # 16-bit PNG of 16 x disparity (SGBM's fixed point); 0 = no disparity.
        fixed = np.where(np.isfinite(result.disparity), result.disparity * 16, 0)
        _write_png(out / "disparity.png", np.clip(fixed, 0, 65535).astype(np.uint16))
        cloud = result.cloud
        write_ply(out / "cloud.ply", cloud.points, colours=cloud.colours,
                  binary=not options.ascii_ply)
        if progress:
            progress(f"pair {number} {pair.name}: {len(cloud.points)} points -> "
                     f"{out / 'cloud.ply'}")
        clouds.append(out / "cloud.ply")
    return clouds
