"""Stereo rectification of two rig cameras of any registered model.

The two cameras are replaced by virtual pinhole cameras that share one
rotation and one K, with the baseline along their x axis, so that epipolar
lines are image rows (Fusiello, Trucco & Verri 2000, §3: new x axis along the
baseline, new y orthogonal to it and to a chosen "up" direction, new z = x × y).
As in Bouguet's variant, the chosen z direction is the mean of the two optical
axes, so that both cameras turn by similar small angles.

The remapping maps are computed from rigcal's own models, for any model:
    map_k(u, v) = project_k( R_rect_from_cam_k^T · K_rect^-1 [u, v, 1]^T )
and applied with cv2.remap.  The focal length defaults to the cameras' mean,
and the rectified image is sized to keep the field of view ("all": every
source pixel is inside; "valid": only rectified pixels that come from inside
both imagers), its size capped (max_size_factor) by lowering the focal length.

Frames: rect0 is camera 0's centre with the common rotation; rect1 is at
(B, 0, 0) in rect0 (B the baseline, metres), so disparity d = u0 - u1 > 0 and
depth Z = f B / d.  Give the left camera first, or the images come out turned.
"""
from __future__ import annotations

import dataclasses
from typing import ClassVar

import cv2
import numpy as np

from rigcal.calib import poses
from rigcal.calib.camera import Camera, CameraRig
from rigcal.calib.models import project, unproject
from rigcal.errors import InputError
from rigcal.recon.triangulate import select_cameras

#: Rays within this cosine of the image plane (angle > ~84 deg) are left out when
#: sizing: a pinhole image cannot hold them at any finite size.
_MIN_RAY_COSINE = 0.1

_FIT_CHOICES = ("all", "valid")


@dataclasses.dataclass(frozen=True)
class RectifyOptions:
    """How to choose the rectified cameras.

    fit              "all" (keep every source pixel) or "valid" (no empty border)
    focal_scale      rectified focal = focal_scale × mean of the cameras' fx, fy
    max_size_factor  cap on rectified width/height as a multiple of camera 0's
    boundary_samples samples per imager edge used to size the image
    """

    fit: str = "all"
    focal_scale: float = 1.0
    max_size_factor: float = 2.0
    boundary_samples: int = 64

    def __post_init__(self):
        if self.fit not in _FIT_CHOICES:
            raise InputError(f"must be one of {', '.join(_FIT_CHOICES)}, got {self.fit!r}",
                             source="fit")
        for name in ("focal_scale", "max_size_factor"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise InputError(f"must be a positive number, got {getattr(self, name)!r}",
                                 source=name)
        if not (isinstance(self.boundary_samples, int) and self.boundary_samples >= 2):
            raise InputError(f"must be an integer >= 2, got {self.boundary_samples!r}",
                             source="boundary_samples")


@dataclasses.dataclass(frozen=True)
class StereoRectification:
    """A rectified pinhole pair for two rig cameras.

    cameras         (i0, i1) rig camera indices
    rect_from_cam   (R0, R1), each (3, 3): x_rect_k = R_k x_cam_k
    K               (3, 3) shared pinhole matrix of both rectified cameras (px)
    image_size      (width, height) of the rectified images
    baseline_m      B, metres (rect1 centre = (B, 0, 0) in rect0)
    rig_from_rect0  Pose: x_rig = R x_rect0 + t
    maps            ((map_x, map_y) of camera 0, (map_x, map_y) of camera 1), each
                    (height, width) float32 source pixels; -1 where nothing maps
    """

    cameras: tuple[int, int]
    rect_from_cam: tuple[np.ndarray, np.ndarray]
    K: np.ndarray
    image_size: tuple[int, int]
    baseline_m: float
    rig_from_rect0: poses.Pose
    maps: tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]

    #: The rectified cameras' projection (recon.latlon has the other one).
    projection: ClassVar[str] = "pinhole"

    @property
    def focal_px(self) -> float:
        return float(self.K[0, 0])

    def projection_parameters(self) -> dict:
        """The rectified cameras' projection, for files: u = K (x/z, y/z, 1)."""
        return {"K": self.K.tolist()}

    def mrcal_intrinsics(self) -> tuple[str, np.ndarray]:
        """(mrcal lens model, its parameters (4,)) of both rectified cameras."""
        return "LENSMODEL_PINHOLE", self.K[[0, 1, 0, 1], [0, 1, 2, 2]].copy()

    def pixels_from_rays(self, rays) -> np.ndarray:
        """Rays (..., 3) in a rectified camera's frame -> its pixels (..., 2); NaN for
        rays at z <= 0 (a pinhole images none of them)."""
        rays = np.asarray(rays, dtype=float) @ self.K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(rays[..., 2:] > 0, rays[..., :2] / rays[..., 2:], np.nan)

    def pixel_rays(self) -> np.ndarray:
        """(H, W, 3) ray of every rectified camera-0 pixel, scaled to z = 1, so that a
        pixel's point is distance_from_disparity × its ray."""
        width, height = self.image_size
        u, v = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
        return np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(self.K).T

    def distance_from_disparity(self, disparity_px) -> np.ndarray:
        """Depth Z = f B / d (H, W) metres along rect0's z from a disparity image
        (H, W) px; NaN where d <= 0 or NaN."""
        d = np.asarray(disparity_px, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(d > 0, self.focal_px * self.baseline_m / d, np.nan)


# ------------------------------------------------------------------ geometry

def common_rotation(cam1_from_cam0: poses.Pose) -> tuple[np.ndarray, np.ndarray]:
    """(R_rect_from_cam0, R_rect_from_cam1): x along the baseline (Fusiello §3),
    z closest to the mean optical axis, y = z × x."""
    R10, t10 = cam1_from_cam0
    centre1_in_cam0 = -R10.T @ t10
    baseline = np.linalg.norm(centre1_in_cam0)
    if not baseline > 0:
        raise InputError("the two cameras share one centre: no baseline to rectify",
                         source="rig")
    x_axis = centre1_in_cam0 / baseline
    mean_axis = np.array([0.0, 0.0, 1.0]) + R10.T @ np.array([0.0, 0.0, 1.0])
    y_axis = np.cross(mean_axis, x_axis)
    if not np.linalg.norm(y_axis) > 1e-9:
        raise InputError("the baseline is along the optical axes: a forward-moving pair "
                         "cannot be rectified by rotation", source="rig")
    y_axis /= np.linalg.norm(y_axis)
    R0 = np.stack([x_axis, y_axis, np.cross(x_axis, y_axis)])
    return R0, R0 @ R10.T


def _boundary_pixels(camera: Camera, samples: int) -> dict[str, np.ndarray]:
    """Pixels (samples, 2) along each edge of the imager (outer edge, px)."""
    width, height = camera.image_size
    xs = np.linspace(-0.5, width - 0.5, samples)
    ys = np.linspace(-0.5, height - 0.5, samples)
    return {"left": np.column_stack([np.full(samples, -0.5), ys]),
            "right": np.column_stack([np.full(samples, width - 0.5), ys]),
            "top": np.column_stack([xs, np.full(samples, -0.5)]),
            "bottom": np.column_stack([xs, np.full(samples, height - 0.5)])}


def _rectified_normalized(camera: Camera, R_rect_from_cam: np.ndarray,
                          pixels: np.ndarray) -> np.ndarray:
    """Pixels (n, 2) -> normalized rectified coordinates (m, 2) of rays well in front."""
    rays = unproject(pixels, camera.model, camera.params) @ R_rect_from_cam.T
    rays = rays[np.all(np.isfinite(rays), axis=1)]
    rays = rays[rays[:, 2] > _MIN_RAY_COSINE * np.linalg.norm(rays, axis=1)]
    return rays[:, :2] / rays[:, 2:]


def _extent(camera: Camera, R: np.ndarray, samples: int, fit: str) -> np.ndarray:
    """(xmin, xmax, ymin, ymax) in normalized rectified coordinates for one camera."""
    edges = {name: _rectified_normalized(camera, R, pixels)
             for name, pixels in _boundary_pixels(camera, samples).items()}
    if any(len(e) == 0 for e in edges.values()):
        raise InputError(f"camera {camera.name!r}: an imager edge has no ray in front of "
                         "the rectified cameras", source="rig")
    if fit == "all":
        every = np.concatenate(list(edges.values()))
        return np.array([every[:, 0].min(), every[:, 0].max(),
                         every[:, 1].min(), every[:, 1].max()])
    return np.array([edges["left"][:, 0].max(), edges["right"][:, 0].min(),
                     edges["top"][:, 1].max(), edges["bottom"][:, 1].min()])


def _combined_extent(extents: list[np.ndarray], fit: str) -> np.ndarray:
    a, b = extents
    if fit == "all":
        return np.array([min(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), max(a[3], b[3])])
    combined = np.array([max(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), min(a[3], b[3])])
    if not (combined[1] > combined[0] and combined[3] > combined[2]):
        raise InputError("the two cameras have no common field of view to rectify",
                         source="rig")
    return combined


def _rectified_camera(cameras: list[Camera], rotations, options: RectifyOptions):
    """K (3, 3) and image size (width, height) keeping the field of view."""
    focal = options.focal_scale * np.mean([c.params[:2] for c in cameras])
    extent = _combined_extent([_extent(c, R, options.boundary_samples, options.fit)
                               for c, R in zip(cameras, rotations)], options.fit)
    span = np.array([extent[1] - extent[0], extent[3] - extent[2]])
    limit = options.max_size_factor * np.asarray(cameras[0].image_size, dtype=float)
    focal = min(focal, *(limit / span))
    width, height = (int(v) for v in np.ceil(focal * span))
    # Pixel centres from 0: the extent's corner is the outer edge of pixel 0, i.e. -0.5.
    K = np.array([[focal, 0.0, -focal * extent[0] - 0.5],
                  [0.0, focal, -focal * extent[2] - 0.5], [0.0, 0.0, 1.0]])
    return K, (max(width, 1), max(height, 1))


def remap_tables(camera: Camera, R_rect_from_cam: np.ndarray, K: np.ndarray,
                 image_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap tables (map_x, map_y), each (height, width) float32: the source
    pixel of every rectified pixel, -1 where the model images nothing."""
    width, height = image_size
    u, v = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
    rays = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(K).T
    source = project(rays @ R_rect_from_cam, camera.model, camera.params)
    source = np.where(np.isfinite(source), source, -1.0).astype(np.float32)
    return source[..., 0], source[..., 1]


def stereo_pair(rig: CameraRig, cameras: tuple[int | str, int | str]
                ) -> tuple[list[int], list[Camera], float, tuple[np.ndarray, np.ndarray]]:
    """(the two rig cameras' indices and cameras, left first; the baseline, the rig's
    length unit; each camera's R_rect_from_cam (3, 3) of common_rotation) of a
    rectification of `cameras`, the arguments checked."""
    if isinstance(rig, CameraRig) and len(rig.cameras) < 2:
        raise InputError("the rig has one camera: stereo needs two", source="rig")
    indices = select_cameras(rig, cameras)
    if len(indices) != 2:
        raise InputError(f"needs exactly two cameras, got {len(indices)}", source="cameras")
    pair = [rig.cameras[i] for i in indices]
    cam1_from_cam0 = poses.compose(*pair[1].cam_from_rig, *poses.invert(*pair[0].cam_from_rig))
    rotations = common_rotation(cam1_from_cam0)
    return indices, pair, float(np.linalg.norm(cam1_from_cam0.t)), rotations


def rectify(rig: CameraRig, *, cameras: tuple[int | str, int | str] = (0, 1),
            options: RectifyOptions = RectifyOptions()) -> StereoRectification:
    """Rectification of rig cameras `cameras` (left first), with its remap tables."""
    indices, pair, baseline, rotations = stereo_pair(rig, cameras)
    K, size = _rectified_camera(pair, rotations, options)
    maps = tuple(remap_tables(c, R, K, size) for c, R in zip(pair, rotations))
    rig_from_cam0 = poses.invert(*pair[0].cam_from_rig)
    rig_from_rect0 = poses.compose(*rig_from_cam0, rotations[0].T, np.zeros(3))
    return StereoRectification((indices[0], indices[1]), rotations, K, size,
                               baseline, rig_from_rect0, maps)


# ------------------------------------------------------------------ using it

def check_image(image, camera: Camera, argument: str) -> np.ndarray:
    """`image` as an array (H, W) or (H, W, C) whose size is the camera's imager."""
    array = np.asarray(image)
    if array.ndim not in (2, 3) or array.size == 0:
        raise InputError(f"must be an image (H, W) or (H, W, C), got shape {array.shape}",
                         source=argument)
    width, height = camera.image_size
    if array.shape[:2] != (height, width):
        raise InputError(f"is {array.shape[1]}x{array.shape[0]} px but camera "
                         f"{camera.name!r} is {width}x{height} px (image size mismatch)",
                         source=argument)
    return array


def remap_pair(rectification, rig: CameraRig, image0, image1, *,
               interpolation: int = cv2.INTER_LINEAR) -> tuple[np.ndarray, np.ndarray]:
    """Rectified images of cameras (i0, i1), each (height, width[, C]); black outside
    (any rectification with maps: pinhole here, or recon.latlon's)."""
    images = [check_image(image, rig.cameras[i], name) for image, i, name in
              zip((image0, image1), rectification.cameras, ("image0", "image1"))]
    return tuple(cv2.remap(image, map_x, map_y, interpolation, borderMode=cv2.BORDER_CONSTANT,
                           borderValue=0)
                 for image, (map_x, map_y) in zip(images, rectification.maps))


def rectify_pixels(rectification, rig: CameraRig, which: int, pixels) -> np.ndarray:
    """Original pixels (N, 2) of pair camera `which` (0 or 1) -> rectified pixels (N, 2)
    (any rectification: pinhole here, or recon.latlon's)."""
    if which not in (0, 1):
        raise InputError(f"must be 0 or 1, got {which!r}", source="which")
    camera = rig.cameras[rectification.cameras[which]]
    rays = unproject(np.asarray(pixels, dtype=float), camera.model, camera.params)
    return rectification.pixels_from_rays(rays @ rectification.rect_from_cam[which].T)
