"""Photoreal-enough images of a target through any camera model.

The renderer knows nothing of camera models (targets/ imports none of calib/): the
caller passes `unproject(pixels (..., 2)) -> rays (..., 3)` in the camera frame
(and optionally `project(points (..., 3)) -> pixels (..., 2)` to bound the work).

Image formation, per pixel (pixel (0, 0) = centre of the top-left pixel):
  1. irradiance = area average of the scene radiance over the pixel footprint
     [x-0.5, x+0.5] x [y-0.5, y+0.5] (box filter). The radiance is sampled at the
     pixel corners and centre; where these disagree (an edge crosses the pixel, plus
     a one-pixel dilation) the footprint is supersampled on an n x n grid, else the
     common value is exact. Marks much thinner than a pixel may be missed.
  2. optional defocus: Gaussian blur of the irradiance (sigma in pixels);
  3. optional vignetting: gain 1 - v (r / r_corner)^2, r from the image centre;
  4. optional sensor noise: Gaussian with variance read^2 + shot * value (full-scale
     units), from the caller's generator (noise is seeded apart from the geometry);
  5. optional gamma: value^(1/gamma); then quantised to 8 or 16 bits.
Radiance: white paper `white`, black ink `black`, no target `background`, no ray at all
(`unproject` gives NaN: outside a fisheye's image circle) `outside`.
"""
from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

import numpy as np

from rigcal.targets.specs.base import Surface, TargetSpec, surfaces_of

RayFn = Callable[[np.ndarray], np.ndarray]
ProjectFn = Callable[[np.ndarray], np.ndarray]


@dataclasses.dataclass(frozen=True)
class RenderOptions:
    """How to form the image (see the module docstring); levels in full-scale units."""

    supersample: int = 4
    white: float = 0.85
    black: float = 0.08
    background: float = 0.3
    outside: float = 0.0
    blur_sigma_px: float = 0.0
    vignetting: float = 0.0
    read_noise: float = 0.0
    shot_noise: float = 0.0
    gamma: float = 1.0
    bit_depth: int = 8

    def __post_init__(self):
        if not (isinstance(self.supersample, int) and 1 <= self.supersample <= 64):
            raise ValueError(f"supersample must be an int in [1, 64], got {self.supersample!r}")
        if self.bit_depth not in (8, 16):
            raise ValueError(f"bit_depth must be 8 or 16, got {self.bit_depth!r}")
        for name in ("white", "black", "background", "outside"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)!r}")
        for name in ("blur_sigma_px", "vignetting", "read_noise", "shot_noise"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if not self.gamma > 0:
            raise ValueError(f"gamma must be > 0, got {self.gamma!r}")


@dataclasses.dataclass(frozen=True)
class RenderResult:
    """image (H, W) uint8 or uint16; irradiance (H, W) float, noise-free and before
    gamma; supersampled (H, W) bool: pixels whose footprint was supersampled."""

    image: np.ndarray
    irradiance: np.ndarray
    supersampled: np.ndarray


def _check_pose(R, t) -> tuple[np.ndarray, np.ndarray]:
    R, t = np.asarray(R, float), np.asarray(t, float)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError(f"cam_from_target R must be a finite (3, 3) array, got shape {R.shape}")
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise ValueError(f"cam_from_target t must be a finite (3,) array, got shape {t.shape}")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0:
        raise ValueError("cam_from_target R must be a rotation matrix")
    return R, t


def scene_radiance(surfaces: Sequence[Surface], rays_in_cam: np.ndarray, R: np.ndarray,
                   t: np.ndarray, options: RenderOptions) -> np.ndarray:
    """Radiance (...) seen along rays (..., 3) from the camera centre; nearest surface wins.

    R, t: cam_from_target. Rays with NaN (outside a model's valid field) see `outside`.
    """
    shape = rays_in_cam.shape[:-1]
    d = rays_in_cam.reshape(-1, 3) @ R                    # R^T d: directions in the target frame
    o = -R.T @ t                                          # camera centre in the target frame
    best = np.full(len(d), np.inf)
    value = np.where(np.all(np.isfinite(d), axis=1), options.background, options.outside)
    for surface in surfaces:
        normal = np.cross(surface.axis_u, surface.axis_v)
        denom = d @ normal
        with np.errstate(divide="ignore", invalid="ignore"):
            s = ((surface.origin - o) @ normal) / denom
        hit = np.isfinite(s) & (s > 0) & (s < best)
        if not np.any(hit):
            continue
        idx = np.nonzero(hit)[0]
        p = o + s[idx, None] * d[idx] - surface.origin
        uv = np.column_stack([p @ surface.axis_u, p @ surface.axis_v])
        inside = (uv[:, 0] >= 0) & (uv[:, 0] <= surface.size[0]) & (uv[:, 1] >= 0) \
            & (uv[:, 1] <= surface.size[1])
        idx, uv = idx[inside], uv[inside]
        best[idx] = s[idx]
        value[idx] = options.black + (options.white - options.black) * surface.albedo(uv)
    return value.reshape(shape)


def _work_window(surfaces, R, t, project: ProjectFn | None, width: int, height: int):
    """(x0, y0, x1, y1) pixel box that can see the target (whole image without `project`)."""
    if project is None:
        return 0, 0, width, height
    edge = np.linspace(0.0, 1.0, 33)
    outline = []
    for s in surfaces:
        u, v = s.size
        uv = np.concatenate([np.column_stack([edge * u, 0 * edge]), np.column_stack([edge * u, 0 * edge + v]),
                             np.column_stack([0 * edge, edge * v]), np.column_stack([0 * edge + u, edge * v])])
        outline.append(s.to_target(uv))
    points = np.concatenate(outline) @ R.T + t
    if np.any(points[:, 2] <= 0):
        return 0, 0, width, height                         # target straddles the camera plane
    pixels = project(points)
    if not np.all(np.isfinite(pixels)):
        return 0, 0, width, height
    x0, y0 = np.floor(pixels.min(axis=0)).astype(int) - 2
    x1, y1 = np.ceil(pixels.max(axis=0)).astype(int) + 3
    return max(x0, 0), max(y0, 0), min(x1, width), min(y1, height)


@dataclasses.dataclass(frozen=True)
class RayGrids:
    """A camera's rays through every pixel corner (H+1, W+1, 3) and centre (H, W, 3):
    computed once per camera (ray_grids) and reused for every target position."""

    corners: np.ndarray
    centres: np.ndarray


def ray_grids(unproject: RayFn, image_size: tuple[int, int]) -> RayGrids:
    """The RayGrids of a camera of `image_size` (width, height)."""
    width, height = image_size
    xs, ys = np.arange(width + 1, dtype=float) - 0.5, np.arange(height + 1, dtype=float) - 0.5
    corners = unproject(np.stack(np.meshgrid(xs, ys), -1))
    centres = unproject(np.stack(np.meshgrid(xs[:-1] + 0.5, ys[:-1] + 0.5), -1))
    return RayGrids(corners, centres)


def _footprint_irradiance(surfaces, unproject, grids: RayGrids, R, t, window, options):
    """(irradiance, supersampled) inside the window, by adaptive footprint sampling."""
    x0, y0, x1, y1 = window
    xs, ys = np.arange(x0, x1, dtype=float), np.arange(y0, y1, dtype=float)
    corners = scene_radiance(surfaces, grids.corners[y0:y1 + 1, x0:x1 + 1], R, t, options)
    centres = scene_radiance(surfaces, grids.centres[y0:y1, x0:x1], R, t, options)
    quad = np.stack([corners[:-1, :-1], corners[:-1, 1:], corners[1:, :-1], corners[1:, 1:]])
    mixed = np.any(quad != centres[None], axis=0)
    mixed = _dilate(mixed)
    irradiance = centres.copy()
    rows, cols = np.nonzero(mixed)
    n = options.supersample
    offsets = (np.arange(n) + 0.5) / n - 0.5
    sub = np.stack(np.meshgrid(offsets, offsets), -1).reshape(-1, 2)
    for start in range(0, len(rows), 20000):               # bounded memory
        r, c = rows[start:start + 20000], cols[start:start + 20000]
        pixels = np.column_stack([xs[c], ys[r]])[:, None, :] + sub[None]
        radiance = scene_radiance(surfaces, unproject(pixels), R, t, options)
        irradiance[r, c] = radiance.mean(axis=1)
    return irradiance, mixed


def _dilate(mask: np.ndarray) -> np.ndarray:
    out = mask.copy()
    out[1:] |= mask[:-1]
    out[:-1] |= mask[1:]
    grown = out.copy()
    out[:, 1:] |= grown[:, :-1]
    out[:, :-1] |= grown[:, 1:]
    return out


def _vignetting_gain(width: int, height: int, strength: float) -> np.ndarray:
    x = np.arange(width) - (width - 1) / 2
    y = np.arange(height) - (height - 1) / 2
    r2 = x[None, :] ** 2 + y[:, None] ** 2
    return 1.0 - strength * r2 / r2.max()


def form_image(irradiance: np.ndarray, options: RenderOptions,
               noise_rng: np.random.Generator | None) -> np.ndarray:
    """Blur, vignetting, noise, gamma and quantisation of an irradiance map (H, W)."""
    import cv2
    value = irradiance
    if options.blur_sigma_px > 0:
        value = cv2.GaussianBlur(value, (0, 0), options.blur_sigma_px,
                                 borderType=cv2.BORDER_REPLICATE)
    if options.vignetting > 0:
        value = value * _vignetting_gain(value.shape[1], value.shape[0], options.vignetting)
    if options.read_noise > 0 or options.shot_noise > 0:
        if noise_rng is None:
            raise ValueError("noise_rng is required when read_noise or shot_noise > 0")
        sigma = np.sqrt(options.read_noise ** 2 + options.shot_noise * np.clip(value, 0, None))
        value = value + sigma * noise_rng.standard_normal(value.shape)
    value = np.clip(value, 0.0, 1.0)
    if options.gamma != 1.0:
        value = value ** (1.0 / options.gamma)
    full = 255 if options.bit_depth == 8 else 65535
    return np.rint(value * full).astype(np.uint8 if options.bit_depth == 8 else np.uint16)


def render(target: TargetSpec | Sequence[Surface], cam_from_target: tuple, *,
           unproject: RayFn, image_size: tuple[int, int], options: RenderOptions = RenderOptions(),
           project: ProjectFn | None = None, rays: RayGrids | None = None,
           noise_rng: np.random.Generator | None = None) -> RenderResult:
    """Renders `target` seen by one camera.

    target          a TargetSpec (its surfaces()) or a sequence of Surface
    cam_from_target (R (3, 3), t (3,)): x_cam = R x_target + t, metres
    unproject       pixels (..., 2) -> rays (..., 3) in the camera frame (NaN = no ray)
    image_size      (width, height) in pixels
    project         optional points (..., 3) -> pixels (..., 2): limits the work to the
                    target's image box (a speed-up only; the result is the same)
    rays            optional ray_grids(unproject, image_size) of this camera, to reuse
    noise_rng       generator for sensor noise (required if the options ask for noise)
    Returns RenderResult (image (H, W)).
    """
    surfaces = surfaces_of(target) if isinstance(target, TargetSpec) else tuple(target)
    if not surfaces or not all(isinstance(s, Surface) for s in surfaces):
        raise TypeError("target must be a TargetSpec or a non-empty sequence of Surface")
    R, t = _check_pose(*cam_from_target)
    width, height = image_size
    if not (isinstance(width, (int, np.integer)) and isinstance(height, (int, np.integer))
            and width > 0 and height > 0):
        raise ValueError(f"image_size must be two positive ints (width, height), got {image_size!r}")
    if rays is None:
        rays = ray_grids(unproject, (width, height))
    elif rays.centres.shape != (height, width, 3):
        raise ValueError(f"rays were computed for another image size: {rays.centres.shape[:2]}")
    # Outside the work window: background, or `outside` where the pixel has no ray.
    irradiance = np.where(np.all(np.isfinite(rays.centres), axis=-1), options.background,
                          options.outside)
    supersampled = np.zeros((height, width), bool)
    x0, y0, x1, y1 = _work_window(surfaces, R, t, project, width, height)
    if x1 > x0 and y1 > y0:
        window_irr, window_mixed = _footprint_irradiance(surfaces, unproject, rays, R, t,
                                                         (x0, y0, x1, y1), options)
        irradiance[y0:y1, x0:x1] = window_irr
        supersampled[y0:y1, x0:x1] = window_mixed
    return RenderResult(form_image(irradiance, options, noise_rng), irradiance, supersampled)
