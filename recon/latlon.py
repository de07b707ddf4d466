"""Latitude–longitude stereo rectification for wide and fisheye pairs.

A pinhole rectification (recon.rectify) cannot hold rays near or beyond 90°
from its axis.  Here, as with mrcal's LENSMODEL_LATLON rectified models (a
transverse equirectangular map), each rectified pixel is an angle pair:

    u = cu + f · az,   az = asin(x / |p|)         (longitude: in the epipolar plane)
    v = cv + f · el,   el = atan2(y, z)           (latitude: the epipolar plane's
                                                    angle about the baseline)
    ray(az, el) = (sin az, cos az · sin el, cos az · cos el)      (unit)

in the rectified frame of recon.rectify.common_rotation (x along the baseline,
z toward the mean optical axis).  Every epipolar plane contains the baseline,
i.e. the x axis, so it is one elevation: epipolar lines are rows, in both
cameras, over the whole sphere but the baseline's two poles (|az| → 90°).
f is in pixels per radian (default the cameras' mean focal, their centre
resolution), el covers ±180°: rays behind the cameras are rectified as well.

Disparity d = u0 - u1 = f (az0 - az1) > 0.  In the epipolar plane, the triangle
camera 0 — camera 1 — point has angles π/2 - az0 at camera 0, π/2 + az1 at
camera 1 and az0 - az1 at the point; by the law of sines the range from
camera 0 is
    r0 = B cos(az1) / sin(az0 - az1),   az1 = az0 - d / f,
and the point is r0 · ray(az0, el) in rect0.  To first order a disparity noise
sigma_d gives sigma_r = r0² sigma_d / (f B cos az0).

The remap tables go through each camera's registry model (rigcal's unproject
and project, exact beyond 90° for the wide-angle models); a rectified pixel
maps to nothing (-1) where the model cannot image its ray, where project and
unproject disagree (a model folded back on itself past its domain), or beyond
the lens's field of view when one is given (fov_deg: a fisheye's image circle
inside a larger model domain).
"""
from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import numpy as np

from rigcal.calib import poses
from rigcal.calib.camera import Camera, CameraRig
from rigcal.calib.models import project, unproject
from rigcal.errors import InputError
from rigcal.recon.rectify import RectifyOptions, rectify, stereo_pair
from rigcal.recon.triangulate import select_cameras

#: A pinhole rectified image holds a field of view well below 180°; beyond this full
#: field of view (deg) of either camera, reconstruction rectifies latitude–longitude.
PINHOLE_MAX_FOV_DEG = 120.0

#: Longitudes closer than this to the baseline's poles (|az| = 90°) are left out: range
#: from disparity degenerates there (cos az -> 0).
DEFAULT_MAX_AZIMUTH_DEG = 85.0

#: The elevation range of the rectified image is that of the rays within this azimuth
#: (deg) of the middle: rays at wider azimuths and elevations beyond it are cut.
_ELEVATION_SIZING_AZIMUTH_DEG = 60.0

#: A remapped ray counts as imaged when the model's unprojection of its pixel returns
#: it to this angle (rad): a Newton unprojection is ~1e-12 off; a fold-back is far.
_ROUND_TRIP_RAD = 1e-6

_FIT_CHOICES = ("all", "valid")
PROJECTIONS = ("pinhole", "latlon")


def check_fov_deg(fov_deg) -> None:
    """InputError (source "fov_deg") unless fov_deg is None or in (0, 360] degrees."""
    if fov_deg is not None and not (isinstance(fov_deg, (int, float)) and np.isfinite(fov_deg)
                                    and 0 < fov_deg <= 360):
        raise InputError(f"must be in (0, 360] degrees, got {fov_deg!r}", source="fov_deg")


@dataclasses.dataclass(frozen=True)
class LatlonOptions:
    """How to choose the latitude–longitude rectified cameras.

    fit               "all" (the union of both cameras' fields of view) or "valid" (their
                      intersection: angles both cameras image)
    focal_scale       f = focal_scale × the cameras' mean fx, fy, in px per radian
    fov_deg           the lenses' full field of view (deg, e.g. a fisheye's image circle);
                      rays farther than fov_deg / 2 from a camera's axis are not imaged.
                      None: the models' whole domain over the imager
    max_azimuth_deg   |az| limit (deg) of the rectified image, below 90
    max_size_factor   cap on rectified width/height as a multiple of camera 0's
    samples           samples per imager side used to size the image (a grid)
    """

    fit: str = "all"
    focal_scale: float = 1.0
    fov_deg: float | None = None
    max_azimuth_deg: float = DEFAULT_MAX_AZIMUTH_DEG
    max_size_factor: float = 2.0
    samples: int = 65

    def __post_init__(self):
        if self.fit not in _FIT_CHOICES:
            raise InputError(f"must be one of {', '.join(_FIT_CHOICES)}, got {self.fit!r}",
                             source="fit")
        for name in ("focal_scale", "max_size_factor"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise InputError(f"must be a positive number, got {value!r}", source=name)
        check_fov_deg(self.fov_deg)
        if not (np.isfinite(self.max_azimuth_deg) and 0 < self.max_azimuth_deg < 90):
            raise InputError(f"must be in (0, 90) degrees, got {self.max_azimuth_deg!r}",
                             source="max_azimuth_deg")
        if not (isinstance(self.samples, int) and self.samples >= 2):
            raise InputError(f"must be an integer >= 2, got {self.samples!r}",
                             source="samples")


# ------------------------------------------------------------------ the projection

def azel_from_rays(rays) -> np.ndarray:
    """Rays (..., 3) in a rectified frame -> (az, el) (..., 2) radians (NaN for 0)."""
    rays = np.asarray(rays, dtype=float)
    # asin(x / |p|) as atan2: well conditioned up to the poles.
    az = np.arctan2(rays[..., 0], np.hypot(rays[..., 1], rays[..., 2]))
    el = np.arctan2(rays[..., 1], rays[..., 2])
    return np.stack([np.where(np.any(rays != 0, axis=-1), az, np.nan), el], axis=-1)


def rays_from_azel(azel) -> np.ndarray:
    """(az, el) (..., 2) radians -> unit rays (..., 3) in the rectified frame."""
    az, el = np.moveaxis(np.asarray(azel, dtype=float), -1, 0)
    return np.stack([np.sin(az), np.cos(az) * np.sin(el), np.cos(az) * np.cos(el)], axis=-1)


@dataclasses.dataclass(frozen=True)
class LatlonRectification:
    """A latitude–longitude rectified pair for two rig cameras (module docstring).

    cameras         (i0, i1) rig camera indices
    rect_from_cam   (R0, R1), each (3, 3): x_rect_k = R_k x_cam_k
    focal_px        f, pixels per radian of azimuth and of elevation
    centre_px       (cu, cv): the pixel of az = el = 0
    image_size      (width, height) of the rectified images
    baseline_m      B, metres (rect1 centre = (B, 0, 0) in rect0)
    rig_from_rect0  Pose: x_rig = R x_rect0 + t
    maps            ((map_x, map_y) of camera 0, (map_x, map_y) of camera 1), each
                    (height, width) float32 source pixels; -1 where nothing maps
    """

    cameras: tuple[int, int]
    rect_from_cam: tuple[np.ndarray, np.ndarray]
    focal_px: float
    centre_px: tuple[float, float]
    image_size: tuple[int, int]
    baseline_m: float
    rig_from_rect0: poses.Pose
    maps: tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]

    projection: ClassVar[str] = "latlon"

    def projection_parameters(self) -> dict:
        """The rectified cameras' projection, for files: u = cu + f az, v = cv + f el."""
        return {"focal_px_per_rad": self.focal_px, "centre_px": list(self.centre_px),
                "azimuth": "asin(x / |p|)", "elevation": "atan2(y, z)"}

    def mrcal_intrinsics(self) -> tuple[str, np.ndarray]:
        """(mrcal lens model, its parameters (4,)) of both rectified cameras: this
        projection is mrcal's LENSMODEL_LATLON (fx = fy = f, cx, cy = centre_px)."""
        return "LENSMODEL_LATLON", np.array([self.focal_px, self.focal_px, *self.centre_px])

    def azel_from_pixels(self, pixels) -> np.ndarray:
        """Rectified pixels (..., 2) -> (az, el) (..., 2) radians."""
        return (np.asarray(pixels, dtype=float) - self.centre_px) / self.focal_px

    def pixels_from_rays(self, rays) -> np.ndarray:
        """Rays (..., 3) in a rectified camera's frame -> its pixels (..., 2)."""
        return self.centre_px + self.focal_px * azel_from_rays(rays)

    def pixel_rays(self) -> np.ndarray:
        """(H, W, 3) unit ray of every rectified camera-0 pixel, so that a pixel's point
        is distance_from_disparity × its ray."""
        width, height = self.image_size
        u, v = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
        return rays_from_azel(self.azel_from_pixels(np.stack([u, v], axis=-1)))

    def range_from_disparity(self, u0_px, disparity_px) -> np.ndarray:
        """Range from camera 0 (metres) of the point at rectified column u0 (px) with
        disparity d = u0 - u1 (px), broadcast: r0 = B cos(az1) / sin(az0 - az1); NaN
        where d <= 0 or the ray at camera 1 is past the baseline's pole."""
        az0 = (np.asarray(u0_px, dtype=float) - self.centre_px[0]) / self.focal_px
        parallax = np.asarray(disparity_px, dtype=float) / self.focal_px
        az1 = az0 - parallax
        with np.errstate(divide="ignore", invalid="ignore"):
            r0 = self.baseline_m * np.cos(az1) / np.sin(parallax)
        ok = (parallax > 0) & (parallax < math.pi) & (np.abs(az1) < math.pi / 2)
        return np.where(ok, r0, np.nan)

    def distance_from_disparity(self, disparity_px) -> np.ndarray:
        """Range from camera 0 (H, W) metres from a disparity image (H, W) px whose
        columns are the rectified u; NaN where there is none."""
        d = np.asarray(disparity_px, dtype=np.float64)
        u = np.arange(d.shape[-1], dtype=float)
        return self.range_from_disparity(u, d)

    def range_sigma(self, u0_px, range_m, *, disparity_sigma_px: float) -> np.ndarray:
        """First-order range standard deviation (metres): r0² sigma_d / (f B cos az0)."""
        az0 = (np.asarray(u0_px, dtype=float) - self.centre_px[0]) / self.focal_px
        return (np.asarray(range_m, dtype=float)**2 * disparity_sigma_px
                / (self.focal_px * self.baseline_m * np.cos(az0)))


# ------------------------------------------------------------------ fields of view

def _imager_grid(camera: Camera, samples: int) -> np.ndarray:
    """(samples², 2) pixels on a grid over the imager, its outer edges included."""
    width, height = camera.image_size
    u, v = np.meshgrid(np.linspace(-0.5, width - 0.5, samples),
                       np.linspace(-0.5, height - 0.5, samples))
    return np.column_stack([u.ravel(), v.ravel()])


def _off_axis(rays: np.ndarray) -> np.ndarray:
    """Angle (...) radians of rays (..., 3) from the optical axis (z)."""
    return np.arctan2(np.linalg.norm(rays[..., :2], axis=-1), rays[..., 2])


def field_of_view_deg(camera: Camera, *, samples: int = 65) -> float:
    """The camera's full field of view (deg): twice the largest angle from its axis of
    the rays its model unprojects over the imager (pixels it cannot invert left out)."""
    rays = unproject(_imager_grid(camera, samples), camera.model, camera.params)
    angles = _off_axis(rays[np.all(np.isfinite(rays), axis=1)])
    if len(angles) == 0:
        raise InputError(f"camera {camera.name!r}: its model unprojects no pixel of "
                         "its imager", source="rig")
    return float(np.degrees(2 * angles.max()))


def choose_projection(rig: CameraRig, cameras=(0, 1), *,
                      fov_deg: float | None = None) -> tuple[str, str]:
    """("pinhole" | "latlon", why): latlon when either camera's field of view (fov_deg
    if given, else field_of_view_deg) exceeds PINHOLE_MAX_FOV_DEG."""
    check_fov_deg(fov_deg)
    indices = select_cameras(rig, cameras)
    fields = {rig.cameras[i].name: (fov_deg if fov_deg is not None
                                    else field_of_view_deg(rig.cameras[i]))
              for i in indices}
    name, widest = max(fields.items(), key=lambda item: item[1])
    if widest > PINHOLE_MAX_FOV_DEG:
        return "latlon", (f"camera {name!r} sees {widest:.0f}° > {PINHOLE_MAX_FOV_DEG:.0f}°, "
                          "more than a pinhole rectification holds")
    return "pinhole", f"the widest camera, {name!r}, sees {widest:.0f}°"


# ------------------------------------------------------------------ rectifying

def _imaged(camera: Camera, rays_in_cam: np.ndarray, fov_deg: float | None):
    """Source pixels (..., 2) of rays (..., 3) in the camera frame and whether the camera
    images them (...) bool: inside the imager, within the lens's field of view (when
    given), and unprojected back to the same ray (not a model folded back on itself)."""
    pixels = project(rays_in_cam, camera.model, camera.params)
    width, height = camera.image_size
    with np.errstate(invalid="ignore"):
        ok = np.all(np.isfinite(pixels), axis=-1) & np.all(pixels >= -0.5, axis=-1) & \
            (pixels[..., 0] <= width - 0.5) & (pixels[..., 1] <= height - 0.5)
        if fov_deg is not None:
            ok &= _off_axis(rays_in_cam) <= math.radians(fov_deg) / 2
    # The round trip only where the rest holds: unprojection is the costly part.
    back = unproject(pixels[ok], camera.model, camera.params)
    unit = rays_in_cam[ok] / np.linalg.norm(rays_in_cam[ok], axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        back = back / np.linalg.norm(back, axis=-1, keepdims=True)
        ok[ok] = np.linalg.norm(back - unit, axis=-1) < _ROUND_TRIP_RAD
    return pixels, ok


def _extent(camera: Camera, R_rect_from_cam: np.ndarray, options: LatlonOptions) -> np.ndarray:
    """(az_min, az_max, el_min, el_max) radians of the rays the camera images."""
    rays = unproject(_imager_grid(camera, options.samples), camera.model, camera.params)
    rays = rays[np.all(np.isfinite(rays), axis=1)]
    if options.fov_deg is not None:
        rays = rays[_off_axis(rays) <= math.radians(options.fov_deg) / 2]
    if len(rays) == 0:
        raise InputError(f"camera {camera.name!r} images no ray over its imager",
                         source="rig")
    azel = azel_from_rays(rays @ R_rect_from_cam.T)
    # Near the baseline's poles a wide lens sees every elevation: size the elevation
    # range over the rays nearer the middle, where it is the lens's own.
    central = azel[np.abs(azel[:, 0]) <= math.radians(_ELEVATION_SIZING_AZIMUTH_DEG)]
    if len(central) == 0:
        central = azel
    return np.array([azel[:, 0].min(), azel[:, 0].max(), central[:, 1].min(),
                     central[:, 1].max()])


def _combined_extent(extents: list[np.ndarray], options: LatlonOptions) -> np.ndarray:
    a, b = extents
    if options.fit == "all":
        combined = np.array([min(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]),
                             max(a[3], b[3])])
    else:
        combined = np.array([max(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]),
                             min(a[3], b[3])])
    limit = math.radians(options.max_azimuth_deg)
    combined[:2] = np.clip(combined[:2], -limit, limit)
    if not (combined[1] > combined[0] and combined[3] > combined[2]):
        raise InputError("the two cameras have no common field of view to rectify",
                         source="rig")
    return combined


def remap_tables(camera: Camera, R_rect_from_cam: np.ndarray, rectification_grid: np.ndarray,
                 fov_deg: float | None) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap tables (map_x, map_y), each (height, width) float32, of the unit rays
    (height, width, 3) of a rectified camera: the source pixel of every rectified
    pixel, -1 where the camera images nothing there (see _imaged)."""
    source, imaged = _imaged(camera, rectification_grid @ R_rect_from_cam, fov_deg)
    source = np.where(imaged[..., None], source, -1.0).astype(np.float32)
    return source[..., 0], source[..., 1]


def rectify_latlon(rig: CameraRig, *, cameras: tuple[int | str, int | str] = (0, 1),
                   options: LatlonOptions = LatlonOptions()) -> LatlonRectification:
    """Latitude–longitude rectification of rig cameras `cameras` (left first)."""
    indices, pair, baseline, rotations = stereo_pair(rig, cameras)
    extent = _combined_extent([_extent(c, R, options) for c, R in zip(pair, rotations)],
                              options)
    span = np.array([extent[1] - extent[0], extent[3] - extent[2]])
    focal = options.focal_scale * float(np.mean([c.params[:2] for c in pair]))
    limit = options.max_size_factor * np.asarray(pair[0].image_size, dtype=float)
    focal = float(min(focal, *(limit / span)))
    width, height = (max(int(v), 1) for v in np.ceil(focal * span))
    # Pixel centres from 0: the extent's corner is the outer edge of pixel 0, i.e. -0.5.
    centre = (-focal * extent[0] - 0.5, -focal * extent[2] - 0.5)
    rig_from_cam0 = poses.invert(*pair[0].cam_from_rig)
    rig_from_rect0 = poses.compose(*rig_from_cam0, rotations[0].T, np.zeros(3))
    shell = LatlonRectification((indices[0], indices[1]), rotations, focal, centre,
                                (width, height), baseline,
                                rig_from_rect0, ((None, None), (None, None)))
    grid = shell.pixel_rays()
    maps = tuple(remap_tables(c, R, grid, options.fov_deg) for c, R in zip(pair, rotations))
    return dataclasses.replace(shell, maps=maps)


def rectify_pair(rig: CameraRig, projection: str, *, cameras=(0, 1), fit: str = "all",
                 fov_deg: float | None = None):
    """The rectification `projection` ("pinhole": recon.rectify, or "latlon") of two rig
    cameras with the fit (and, for latlon, the lenses' field of view) asked for."""
    if projection == "latlon":
        return rectify_latlon(rig, cameras=cameras,
                              options=LatlonOptions(fit=fit, fov_deg=fov_deg))
    if projection == "pinhole":
        try:
            return rectify(rig, cameras=cameras, options=RectifyOptions(fit=fit))
        except InputError as error:
            raise InputError(f"{error.message} (the latlon rectification holds wide and "
                             "fisheye lenses)", source=error.source) from error
    raise InputError(f"must be one of {', '.join(PROJECTIONS)}, got {projection!r}",
                     source="rectification")
