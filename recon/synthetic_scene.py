"""Synthetic stereo scenes with ground-truth geometry: textured planar patches
(a plane, a box) rendered through any registered camera model.

Each pixel's ray (rigcal's unproject, so every model works) is intersected
with the patches in the rig frame; the nearest hit is shaded by sampling the
patch's texture (bilinear, cv2.remap, tiled), averaged over a supersample
grid inside the pixel.  Truth per pixel: the point hit and its depth.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import cv2
import numpy as np

from rigcal.calib import poses
from rigcal.calib.camera import Camera
from rigcal.calib.models import unproject


@dataclasses.dataclass(frozen=True)
class TexturedPatch:
    """A planar rectangle in the rig frame.

    origin          (3,) a corner, metres
    axis_u, axis_v  (3,) orthonormal in-plane directions
    size_u, size_v  extent along them, metres
    texture         (T, T) uint8, tiled; texel_m metres per texel
    """

    origin: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray
    size_u: float
    size_v: float
    texture: np.ndarray
    texel_m: float

    @property
    def normal(self) -> np.ndarray:
        return np.cross(self.axis_u, self.axis_v)


@dataclasses.dataclass(frozen=True)
class Rendering:
    """image (H, W) uint8; depth (H, W) z in the camera frame, metres (NaN: no hit,
    at the pixel centre); points (H, W, 3) hit points in the rig frame."""

    image: np.ndarray
    depth: np.ndarray
    points: np.ndarray


def random_texture(rng: np.random.Generator, *, size: int = 512) -> np.ndarray:
    """(size, size) uint8 multi-scale noise with strong local contrast (for stereo)."""
    texture = np.zeros((size, size))
    for scale, weight in ((1, 1.0), (4, 0.8), (16, 0.6)):
        coarse = rng.uniform(-1, 1, (size // scale, size // scale))
        texture += weight * cv2.resize(coarse, (size, size), interpolation=cv2.INTER_CUBIC)
    texture = (texture - texture.min()) / np.ptp(texture)
    return (40 + 180 * texture).astype(np.uint8)


def fronto_plane(depth_m: float, texture: np.ndarray, *, half_size_m: float,
                 texel_m: float) -> TexturedPatch:
    """A square at z = depth_m facing the rig (normal along -z), centred on the z axis."""
    return TexturedPatch(np.array([-half_size_m, -half_size_m, depth_m]), np.array([1.0, 0, 0]),
                         np.array([0, 1.0, 0]), 2 * half_size_m, 2 * half_size_m,
                         texture, texel_m)


def box_patches(centre, size_m: float, rotation, texture: np.ndarray, *,
                texel_m: float) -> list[TexturedPatch]:
    """The six faces of a cube of side size_m, centred at `centre` (3,), rotated by R (3, 3)."""
    centre, R = np.asarray(centre, float), np.asarray(rotation, float)
    faces = []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            n = sign * R[:, axis]
            u, v = R[:, (axis + 1) % 3], R[:, (axis + 2) % 3]
            origin = centre + 0.5 * size_m * (n - u - v)
            faces.append(TexturedPatch(origin, u, v, size_m, size_m, texture, texel_m))
    return faces


def _hits(patch: TexturedPatch, centre: np.ndarray, directions: np.ndarray):
    """Ray parameters s (n,) (inf: miss) and texel coordinates (n, 2) of rays centre + s d."""
    with np.errstate(divide="ignore", invalid="ignore"):
        s = ((patch.origin - centre) @ patch.normal) / (directions @ patch.normal)
    local = centre + s[:, None] * directions - patch.origin
    u, v = local @ patch.axis_u, local @ patch.axis_v
    inside = (s > 0) & (u >= 0) & (u <= patch.size_u) & (v >= 0) & (v <= patch.size_v)
    return np.where(inside, s, np.inf), np.column_stack([u, v]) / patch.texel_m


def ray_distances(patches: Sequence[TexturedPatch], centre, directions) -> np.ndarray:
    """Ray parameter s (n,) of the nearest patch hit by each ray centre + s d (inf: no hit):
    the range in metres for unit directions (n, 3); centre (3,) in the rig frame."""
    directions = np.asarray(directions, dtype=float).reshape(-1, 3)
    best = np.full(len(directions), np.inf)
    for patch in patches:
        best = np.minimum(best, _hits(patch, np.asarray(centre, dtype=float), directions)[0])
    return best


def _sample(texture: np.ndarray, texels: np.ndarray) -> np.ndarray:
    """Bilinear, tiled texture values (n,) at texel coordinates (n, 2)."""
    count = len(texels)
    width = 1024  # cv2.remap needs maps under SHRT_MAX rows/columns: fold into a block
    padded = np.zeros((-(-count // width) * width, 2), dtype=np.float32)
    padded[:count] = np.mod(texels, texture.shape[0])
    block = padded.reshape(-1, width, 2)
    values = cv2.remap(texture, block[..., 0], block[..., 1], cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_WRAP)
    return values.reshape(-1)[:count].astype(np.float64)


def _shade(camera: Camera, patches: Sequence[TexturedPatch], pixels: np.ndarray,
           background: float):
    """Radiance (n,), ray parameter (n,) and hit points (n, 3) of pixels (n, 2)."""
    rig_from_cam = poses.invert(*camera.cam_from_rig)
    rays = unproject(pixels, camera.model, camera.params)
    directions = rays @ rig_from_cam.R.T
    best = np.full(len(pixels), np.inf)
    value = np.full(len(pixels), float(background))
    for patch in patches:
        s, texels = _hits(patch, rig_from_cam.t, directions)
        nearer = s < best
        if np.any(nearer):
            value[nearer] = _sample(patch.texture, texels[nearer])
            best[nearer] = s[nearer]
    points = rig_from_cam.t + np.where(np.isfinite(best), best, np.nan)[:, None] * directions
    return value, best, points


def render(camera: Camera, patches: Sequence[TexturedPatch], *, supersample: int = 2,
           background: float = 0.0) -> Rendering:
    """Image of `patches` through `camera`, with its per-pixel truth."""
    width, height = camera.image_size
    u, v = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
    centres = np.column_stack([u.ravel(), v.ravel()])
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    total = np.zeros(len(centres))
    for dx in offsets:
        for dy in offsets:
            total += _shade(camera, patches, centres + [dx, dy], background)[0]
    _, s, points = _shade(camera, patches, centres, background)
    depth = poses.transform(*camera.cam_from_rig, points)[:, 2]
    image = np.clip(np.round(total / supersample**2), 0, 255).astype(np.uint8)
    return Rendering(image.reshape(height, width), depth.reshape(height, width),
                     points.reshape(height, width, 3))
