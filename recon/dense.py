"""Dense stereo on a rectified pair: OpenCV SGBM disparity -> depth -> point cloud.

Disparity d = u0 - u1 (px) on rectified rows (recon.rectify); depth Z = f B / d;
a pixel (u, v) of rectified camera 0 is the point Z K^-1 [u, v, 1] in rect0,
mapped to the rig frame (metres).  First-order depth noise for a disparity
noise sigma_d: sigma_Z = Z^2 sigma_d / (f B).
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from rigcal.calib import poses
from rigcal.calib.camera import CameraRig
from rigcal.errors import InputError
from rigcal.recon.rectify import RectifyOptions, StereoRectification, rectify, remap_pair

_SGBM_MODES = {"sgbm": cv2.STEREO_SGBM_MODE_SGBM, "hh": cv2.STEREO_SGBM_MODE_HH,
               "sgbm3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY, "hh4": cv2.STEREO_SGBM_MODE_HH4}

#: cv2.StereoSGBM returns disparities in fixed point with 4 fractional bits.
_SGBM_DISPARITY_SCALE = 16.0


@dataclasses.dataclass(frozen=True)
class SgbmParameters:
    """cv2.StereoSGBM parameters (see its documentation); p1/p2 None = the usual
    8 / 32 × channels × block_size², scaled to the smoothness penalties."""

    min_disparity: int = 0
    num_disparities: int = 128          # a multiple of 16
    block_size: int = 5                 # odd, >= 1
    p1: int | None = None
    p2: int | None = None
    disp12_max_diff: int = 1
    pre_filter_cap: int = 63
    uniqueness_ratio: int = 10
    speckle_window_size: int = 100
    speckle_range: int = 2
    mode: str = "sgbm3way"

    def __post_init__(self):
        if self.num_disparities <= 0 or self.num_disparities % 16:
            raise InputError(f"must be a positive multiple of 16, got {self.num_disparities}",
                             source="num_disparities")
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise InputError(f"must be odd and >= 1, got {self.block_size}", source="block_size")
        if self.mode not in _SGBM_MODES:
            raise InputError(f"must be one of {', '.join(_SGBM_MODES)}, got {self.mode!r}",
                             source="mode")
        if self.p1 is not None and self.p2 is not None and not 0 <= self.p1 < self.p2:
            raise InputError(f"needs 0 <= p1 < p2, got {self.p1}, {self.p2}", source="p1")

    def matcher(self, channels: int) -> cv2.StereoSGBM:
        area = channels * self.block_size**2
        return cv2.StereoSGBM_create(
            minDisparity=self.min_disparity, numDisparities=self.num_disparities,
            blockSize=self.block_size,
            P1=self.p1 if self.p1 is not None else 8 * area,
            P2=self.p2 if self.p2 is not None else 32 * area,
            disp12MaxDiff=self.disp12_max_diff, preFilterCap=self.pre_filter_cap,
            uniquenessRatio=self.uniqueness_ratio, speckleWindowSize=self.speckle_window_size,
            speckleRange=self.speckle_range, mode=_SGBM_MODES[self.mode])


@dataclasses.dataclass(frozen=True)
class PointCloud:
    """Points with optional colours.

    points   (M, 3) rig frame, metres
    colours  (M, 3) uint8 RGB, or None for grey images
    pixels   (M, 2) rectified camera-0 pixel each point comes from
    """

    points: np.ndarray
    colours: np.ndarray | None
    pixels: np.ndarray


@dataclasses.dataclass(frozen=True)
class DenseResult:
    """Everything a dense reconstruction of one pair produced.

    rectification    StereoRectification
    rectified        (image0, image1) rectified images (H, W[, C])
    disparity        (H, W) float32 px, NaN where SGBM found none
    depth            (H, W) float64 metres, NaN where no disparity: rect0 z (pinhole),
                     the range from camera 0 (latlon)
    cloud            PointCloud of the valid pixels
    """

    rectification: StereoRectification
    rectified: tuple[np.ndarray, np.ndarray]
    disparity: np.ndarray
    depth: np.ndarray
    cloud: PointCloud


def _grey(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        return image
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.shape[2] == 3 else image[..., 0]


def disparity(rectified0, rectified1, *,
              parameters: SgbmParameters = SgbmParameters()) -> np.ndarray:
    """SGBM disparity (H, W) float32 px of two rectified 8-bit images (H, W[, 3]);
    NaN where SGBM finds no disparity (its invalid value, or d <= 0)."""
    images = [np.asarray(image) for image in (rectified0, rectified1)]
    if images[0].shape != images[1].shape:
        raise InputError(f"has shape {images[1].shape} but rectified0 has {images[0].shape}",
                         source="rectified1")
    if images[0].dtype != np.uint8:
        raise InputError(f"SGBM needs 8-bit images, got {images[0].dtype}", source="rectified0")
    # SGBM leaves its first min_disparity + num_disparities columns without a disparity
    # (their search would start left of image 1): black columns on the left keep the
    # image's own, whose matches in image 1 may then fall off its edge, as they should.
    pad = max(0, parameters.min_disparity + parameters.num_disparities)
    grey = [cv2.copyMakeBorder(_grey(image), 0, 0, pad, 0, cv2.BORDER_CONSTANT, value=0)
            for image in images]
    raw = parameters.matcher(1).compute(grey[0], grey[1])[:, pad:].astype(np.float32)
    result = raw / _SGBM_DISPARITY_SCALE
    result[raw < (parameters.min_disparity - 1) * _SGBM_DISPARITY_SCALE + 1] = np.nan
    result[result <= 0] = np.nan
    return result


def depth_from_disparity(disparity_px: np.ndarray, rectification) -> np.ndarray:
    """(H, W) metres from a disparity image (H, W) px; NaN where d <= 0 or NaN: depth
    Z = f B / d along rect0's z (pinhole), or the range from camera 0 (recon.latlon)."""
    return rectification.distance_from_disparity(disparity_px)


def depth_sigma(depth_m, rectification: StereoRectification, *,
                disparity_sigma_px: float) -> np.ndarray:
    """First-order depth standard deviation (metres): Z^2 sigma_d / (f B), for a pinhole
    rectification (a latlon one has LatlonRectification.range_sigma)."""
    if rectification.projection != "pinhole":
        raise InputError(f"is a {rectification.projection} rectification: its ranges' "
                         "sigma is rectification.range_sigma", source="rectification")
    return (np.asarray(depth_m, dtype=float)**2 * disparity_sigma_px
            / (rectification.focal_px * rectification.baseline_m))


def points_from_depth(depth_m: np.ndarray, rectification) -> np.ndarray:
    """(H, W) depth (or latlon range) -> (H, W, 3) points in the rig frame (NaN where
    depth is NaN)."""
    rays = rectification.pixel_rays()
    return poses.transform(*rectification.rig_from_rect0, rays * depth_m[..., None])


def point_cloud(depth_m: np.ndarray, rectification,
                image0: np.ndarray | None = None) -> PointCloud:
    """Valid pixels of a depth map as a PointCloud; colours from a colour (BGR)
    rectified image0 (H, W, 3), none for grey."""
    points = points_from_depth(depth_m, rectification)
    valid = np.isfinite(depth_m)
    rows, columns = np.nonzero(valid)
    colours = None
    if image0 is not None and image0.ndim == 3 and image0.shape[2] == 3:
        colours = np.ascontiguousarray(image0[rows, columns][:, ::-1]).astype(np.uint8)
    return PointCloud(points[valid], colours, np.column_stack([columns, rows]).astype(float))


def source_inside(rectification, rig: CameraRig, which: int) -> np.ndarray:
    """(H, W) bool: rectified pixels of pair camera `which` that come from its imager."""
    width, height = rig.cameras[rectification.cameras[which]].image_size
    map_x, map_y = rectification.maps[which]
    return (map_x >= 0) & (map_x <= width - 1) & (map_y >= 0) & (map_y <= height - 1)


def reconstruct_dense(rig: CameraRig, image0, image1, *,
                      cameras: tuple[int | str, int | str] = (0, 1),
                      rectify_options: RectifyOptions = RectifyOptions(),
                      parameters: SgbmParameters = SgbmParameters(),
                      rectification=None) -> DenseResult:
    """Rectify (or reuse `rectification`: a StereoRectification, or recon.latlon's
    LatlonRectification for wide pairs), SGBM, depth, and a cloud in the rig frame.
    image0/1 are the original images (H, W[, 3]) of the two cameras (BGR if colour)."""
    if rectification is None:
        rectification = rectify(rig, cameras=cameras, options=rectify_options)
    rectified = remap_pair(rectification, rig, image0, image1)
    disparity_px = disparity(*rectified, parameters=parameters)
    disparity_px[~source_inside(rectification, rig, 0)] = np.nan
    depth = depth_from_disparity(disparity_px, rectification)
    return DenseResult(rectification, rectified, disparity_px, depth,
                       point_cloud(depth, rectification, rectified[0]))
