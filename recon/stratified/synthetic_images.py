"""A small synthetic image sequence for `rigcal stratify FOLDER`: the outside corner
of a box building (two textured walls at a right angle, window-like rectangles on
them, a tiled ground) rendered by planar homographies (cv2.warpPerspective) into
square-pixel pinhole cameras on an arc, with the truth.

    truth = write_sequence("corner/")       # corner/view00.png ...; SequenceTruth
"""
from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

#: Image size (W, H) px and texture resolution (px per metre).
IMAGE_SIZE = (640, 480)
_TEXTURE_PX_PER_M = 60


class SequenceTruth(NamedTuple):
    """P (V, 3, 4) pixel cameras; K (V, 3, 3); centres (V, 3) metres; paths (V,)."""

    P: np.ndarray
    K: np.ndarray
    centres: np.ndarray
    paths: tuple


def _texture(width_m: float, height_m: float, rng, *, windows: bool) -> np.ndarray:
    """Blurred noise (keypoints) with dark rectangles (straight edges), uint8."""
    shape = (int(height_m * _TEXTURE_PX_PER_M), int(width_m * _TEXTURE_PX_PER_M))
    noise = cv2.GaussianBlur(rng.uniform(0, 255, shape).astype(np.float32), (0, 0), 2.0)
    image = np.clip(90 + 1.2 * (noise - noise.mean()) + 60, 0, 255).astype(np.uint8)
    step = _TEXTURE_PX_PER_M
    if windows:
        for y in range(step // 2, shape[0] - step, int(1.5 * step)):
            for x in range(step // 2, shape[1] - step, int(1.5 * step)):
                cv2.rectangle(image, (x, y), (x + step - 10, y + step - 10), 30, 3)
    else:
        for y in range(0, shape[0], step):
            cv2.line(image, (0, y), (shape[1] - 1, y), 40, 2)
        for x in range(0, shape[1], step):
            cv2.line(image, (x, 0), (x, shape[0] - 1), 40, 2)
    return image


def _faces(rng) -> list:
    """(origin, u axis, v axis, width m, height m, texture) of each plane (Z up)."""
    return [
        (np.array([0.0, 0, 0]), np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), 8.0, 5.0,
         _texture(8.0, 5.0, rng, windows=True)),                    # wall y = 0
        (np.array([0.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, 1.0]), 8.0, 5.0,
         _texture(8.0, 5.0, rng, windows=True)),                    # wall x = 0
        (np.array([0.0, 0, 0]), np.array([1.0, 0, 0]), np.array([0, -1.0, 0]), 8.0, 6.0,
         _texture(8.0, 6.0, rng, windows=False)),                   # ground in front of y=0
    ]


def _camera(angle: float, rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """K, R (cam_from_world), centre of a camera outside the corner, looking at it."""
    target = np.array([2.5, 2.5, 1.8])
    centre = np.array([2.5 + 10 * np.sin(angle), 2.5 - 10 * np.cos(angle), 1.6])
    forward = target - centre
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    R = np.stack([right, np.cross(forward, right), forward])
    f = rng.uniform(480, 560)
    K = np.array([[f, 0, IMAGE_SIZE[0] / 2 + rng.normal(0, 5)],
                  [0, f, IMAGE_SIZE[1] / 2 + rng.normal(0, 5)], [0, 0, 1]])
    return K, R, centre


def render(P: np.ndarray, faces: list) -> np.ndarray:
    """One grey image (H, W) of the faces seen by camera P (3, 4)."""
    canvas = np.full(IMAGE_SIZE[::-1], 200, np.uint8)
    for origin, u, v, width, height, texture in faces:
        scale = 1.0 / _TEXTURE_PX_PER_M
        # texture pixel (a, b) -> world origin + a s u + b' s v, b' = height - b s (rows down)
        to_world = np.column_stack([u * scale, -v * scale, origin + v * height])
        H = P[:, :3] @ to_world + np.outer(P[:, 3], [0, 0, 1])
        warped = cv2.warpPerspective(texture, H, IMAGE_SIZE, flags=cv2.INTER_LINEAR)
        mask = cv2.warpPerspective(np.full(texture.shape, 255, np.uint8), H, IMAGE_SIZE,
                                   flags=cv2.INTER_NEAREST)
        canvas[mask > 0] = warped[mask > 0]
    return canvas


def write_sequence(folder, *, views: int = 5, arc: float = 0.7, seed: int = 0
                   ) -> SequenceTruth:
    """PNG views of the corner into `folder` (view00.png ...), from `views` cameras
    spread over `arc` radians around it, and the truth."""
    rng = np.random.default_rng(seed)
    faces = _faces(rng)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    Ps, Ks, centres, paths = [], [], [], []
    for k, angle in enumerate(np.linspace(-arc / 2, arc / 2, views) - 0.785):
        K, R, centre = _camera(angle, rng)
        P = K @ np.hstack([R, (-R @ centre)[:, None]])
        path = folder / f"view{k:02d}.png"
        cv2.imwrite(str(path), render(P, faces))
        Ps.append(P), Ks.append(K), centres.append(centre), paths.append(path)
    return SequenceTruth(np.array(Ps), np.array(Ks), np.array(centres), tuple(paths))
