"""Feature matches between two images of a calibrated pair, when the user gives none.

Detector (OpenCV SIFT or ORB) -> two nearest neighbours per descriptor ->
Lowe's ratio test (Lowe 2004, §7.1: keep a match whose best distance is below
`ratio` × the second best) -> epipolar check with the rig's known geometry:
both pixels are unprojected by their own models to undistorted pinhole
coordinates, where the pair's fundamental matrix F = K1^-T [t]x R K0^-1 holds
exactly, and the Sampson distance (HZ eq. 11.9, px) must stay below a threshold
(wide-angle pairs: each ray's angle off the epipolar plane, times the focal length).
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import cv2
import numpy as np

from rigcal.calib import poses
from rigcal.calib.camera import Camera, CameraRig
from rigcal.calib.models import model_info, unproject
from rigcal.errors import InputError
from rigcal.recon.rectify import check_image
from rigcal.recon.triangulate import select_cameras


@dataclasses.dataclass(frozen=True)
class _Detector:
    create: Callable[[int], cv2.Feature2D]
    norm: int


_DETECTORS = {
    "sift": _Detector(lambda count: cv2.SIFT_create(nfeatures=count), cv2.NORM_L2),
    "orb": _Detector(lambda count: cv2.ORB_create(nfeatures=count), cv2.NORM_HAMMING),
}


@dataclasses.dataclass(frozen=True)
class MatchOptions:
    """detector "sift" | "orb"; max_features per image; ratio (Lowe's test);
    max_epipolar_px: Sampson distance gate in undistorted pixels."""

    detector: str = "sift"
    max_features: int = 4000
    ratio: float = 0.75
    max_epipolar_px: float = 2.0

    def __post_init__(self):
        if self.detector not in _DETECTORS:
            raise InputError(f"must be one of {', '.join(_DETECTORS)}, got {self.detector!r}",
                             source="detector")
        if not 0 < self.ratio <= 1:
            raise InputError(f"must be in (0, 1], got {self.ratio!r}", source="ratio")
        if not self.max_epipolar_px > 0:
            raise InputError(f"must be positive, got {self.max_epipolar_px!r}",
                             source="max_epipolar_px")
        if not (isinstance(self.max_features, int) and self.max_features > 0):
            raise InputError(f"must be a positive integer, got {self.max_features!r}",
                             source="max_features")


@dataclasses.dataclass(frozen=True)
class FeatureMatches:
    """Matched pixels (original images, rigcal convention).

    pixels0, pixels1   (M, 2)
    epipolar_px        (M,) Sampson distance (undistorted px) of each kept match
    num_candidates     matches that passed the ratio test, before the epipolar check
    """

    pixels0: np.ndarray
    pixels1: np.ndarray
    epipolar_px: np.ndarray
    num_candidates: int


def _grey8(image: np.ndarray, argument: str) -> np.ndarray:
    if image.dtype != np.uint8:
        raise InputError(f"feature detection needs 8-bit images, got {image.dtype}",
                         source=argument)
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image


@dataclasses.dataclass(frozen=True)
class Features:
    """Keypoints of one image: pixels (N, 2) (rigcal convention), descriptors (N, D)
    (None when the image has none)."""

    pixels: np.ndarray
    descriptors: np.ndarray | None


def detect_features(image, options: MatchOptions) -> Features:
    """Keypoints and descriptors of one image (detect once, match against many)."""
    extractor = _DETECTORS[options.detector].create(options.max_features)
    keypoints, descriptors = extractor.detectAndCompute(image, None)
    pixels = np.array([k.pt for k in keypoints], float).reshape(-1, 2)
    return Features(pixels, descriptors)


def ratio_match_indices(features0: Features, features1: Features,
                        options: MatchOptions) -> tuple[np.ndarray, np.ndarray]:
    """Keypoint indices (K,), (K,) into features0/features1 of the descriptor matches
    passing Lowe's ratio test (so that tracks can chain keypoints, not coordinates)."""
    if any(f.descriptors is None or len(f.descriptors) < 2 for f in (features0, features1)):
        return np.zeros(0, int), np.zeros(0, int)
    pairs = cv2.BFMatcher(_DETECTORS[options.detector].norm).knnMatch(
        features0.descriptors, features1.descriptors, k=2)
    kept = [p[0] for p in pairs if len(p) == 2 and p[0].distance < options.ratio * p[1].distance]
    return (np.array([m.queryIdx for m in kept], int),
            np.array([m.trainIdx for m in kept], int))


def ratio_matches(image0, image1, options: MatchOptions) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (K, 2), (K, 2) of descriptor matches passing Lowe's ratio test."""
    features0, features1 = (detect_features(image, options) for image in (image0, image1))
    index0, index1 = ratio_match_indices(features0, features1, options)
    return features0.pixels[index0], features1.pixels[index1]


def _pinhole(camera: Camera) -> np.ndarray:
    fx, fy, cx, cy = camera.params[:4]
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def undistorted_pixels(camera: Camera, pixels: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) -> homogeneous undistorted pinhole pixels K (x, y, 1) (N, 3)."""
    return unproject(pixels, camera.model, camera.params) @ _pinhole(camera).T


def _angular_distance(first: Camera, second: Camera, R: np.ndarray, t: np.ndarray,
                      pixels0: np.ndarray, pixels1: np.ndarray) -> np.ndarray:
    """(N,) px: the mean over both cameras of each ray's angle off the epipolar plane of
    the other's (rad) times its camera's focal length (px per radian at the centre).
    Valid for rays at and beyond 90 degrees, which have no pinhole pixels."""
    d0 = unproject(pixels0, first.model, first.params)
    d1 = unproject(pixels1, second.model, second.params)
    d0, d1 = (d / np.linalg.norm(d, axis=1, keepdims=True) for d in (d0, d1))
    # In camera 1's frame the baseline runs from its centre to camera 0's, t.
    normal1 = np.cross(t, d0 @ R.T)
    normal0 = np.cross(R.T @ t, d1 @ R)             # the same plane seen from camera 1's ray
    with np.errstate(divide="ignore", invalid="ignore"):
        off1 = np.abs(np.sum(d1 * normal1, axis=1)) / np.linalg.norm(normal1, axis=1)
        off0 = np.abs(np.sum(d0 * normal0, axis=1)) / np.linalg.norm(normal0, axis=1)
    return 0.5 * (np.mean(second.params[:2]) * np.arcsin(np.clip(off1, 0, 1))
                  + np.mean(first.params[:2]) * np.arcsin(np.clip(off0, 0, 1)))


def sampson_distance(rig: CameraRig, cameras: tuple[int, int], pixels0, pixels1) -> np.ndarray:
    """(N,) epipolar distance (px) of matches (N, 2), (N, 2) under the rig's geometry: the
    Sampson distance (HZ eq. 11.9) in undistorted px; for a pair with a wide-angle camera
    (rays at and beyond 90 degrees) the angle off the epipolar plane times the focal
    length (_angular_distance).  NaN where a pixel cannot be unprojected."""
    first, second = (rig.cameras[i] for i in cameras)
    R, t = poses.compose(*second.cam_from_rig, *poses.invert(*first.cam_from_rig))
    if model_info(first.model).wide_angle or model_info(second.model).wide_angle:
        return _angular_distance(first, second, R, t, np.asarray(pixels0, float),
                                 np.asarray(pixels1, float))
    skew = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    F = np.linalg.inv(_pinhole(second)).T @ skew @ R @ np.linalg.inv(_pinhole(first))
    x0 = undistorted_pixels(first, np.asarray(pixels0, float))
    x1 = undistorted_pixels(second, np.asarray(pixels1, float))
    Fx0, Ftx1 = x0 @ F.T, x1 @ F
    numerator = np.sum(x1 * Fx0, axis=1)**2
    denominator = Fx0[:, 0]**2 + Fx0[:, 1]**2 + Ftx1[:, 0]**2 + Ftx1[:, 1]**2
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.sqrt(numerator / denominator)


def match_features(rig: CameraRig, image0, image1, *,
                   cameras: tuple[int | str, int | str] = (0, 1),
                   options: MatchOptions = MatchOptions()) -> FeatureMatches:
    """Matches between images (H, W[, 3], uint8) of rig cameras `cameras`, checked
    by the ratio test and the rig's epipolar geometry."""
    indices = select_cameras(rig, cameras)
    if len(indices) != 2:
        raise InputError(f"needs exactly two cameras, got {len(indices)}", source="cameras")
    images = [_grey8(check_image(image, rig.cameras[i], name), name)
              for image, i, name in zip((image0, image1), indices, ("image0", "image1"))]
    pixels0, pixels1 = ratio_matches(*images, options)
    distance = sampson_distance(rig, (indices[0], indices[1]), pixels0, pixels1)
    keep = distance <= options.max_epipolar_px
    return FeatureMatches(pixels0[keep], pixels1[keep], distance[keep], len(pixels0))


# ------------------------------------------------------------------ target features

@dataclasses.dataclass(frozen=True)
class TargetMatches:
    """Target features seen in both images of a pair, matched by the spec's point id.

    ids                (M,) point ids
    pixels0, pixels1   (M, 2)
    """

    ids: np.ndarray
    pixels0: np.ndarray
    pixels1: np.ndarray


def match_detections(rig: CameraRig, detections0, detections1, *,
                     cameras: tuple[int | str, int | str] = (0, 1),
                     sources: tuple[str, str] = ("detections0", "detections1")) -> TargetMatches:
    """Pairs the points of two rigcal.targets.detections.Detections (one per camera)
    by point id; refuses detections of different targets or of another image size."""
    indices = select_cameras(rig, cameras)
    if len(indices) != 2:
        raise InputError(f"needs exactly two cameras, got {len(indices)}", source="cameras")
    for detections, index, source in zip((detections0, detections1), indices, sources):
        camera = rig.cameras[index]
        if tuple(detections.image_size) != tuple(camera.image_size):
            raise InputError(f"image {detections.image} is {detections.image_size[0]}x"
                             f"{detections.image_size[1]} px but camera {camera.name!r} is "
                             f"{camera.image_size[0]}x{camera.image_size[1]} px (image size "
                             "mismatch)", source=source)
    if detections0.target.fields_sha256 != detections1.target.fields_sha256:
        raise InputError(f"target {detections1.target.name!r} differs from "
                         f"{detections0.target.name!r}: ids would not correspond",
                         source=sources[1])
    ids, first, second = np.intersect1d(detections0.points.ids, detections1.points.ids,
                                        return_indices=True)
    return TargetMatches(ids, detections0.points.pixels[first], detections1.points.pixels[second])
