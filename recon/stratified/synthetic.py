"""Synthetic urban scenes with truth for the stratified pipeline (seed 000 §4's setting).

Two box "buildings", the second turned about the vertical, the first with a
right-angled gable roof, give seven line directions (two horizontal per
building, the vertical, two roof slopes at 45 degrees) and nine orthogonal
pairs; the roof slopes are what fixes the vertical scale (with only horizontal
and vertical lines it is undetermined, and the Euclidean upgrade refuses).
Pinhole cameras with different, unknown focal lengths circle the scene.  Truth and noise are generated separately from one seed: tracks of the
box corners and of points on the facades with Gaussian pixel noise and gross
outliers, and image segments of the box edges (a random sub-segment of each
edge's image, endpoints with Gaussian noise).

World frame: z up, metres.  Pixels: rigcal convention.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from rigcal.calib.poses import matrix_from_rotvec

#: Image size (width, height) of the synthetic cameras, px.
IMAGE_SIZE = (1024, 768)
#: The six edges of a box through each corner axis (corner pairs), by direction 0, 1, 2.
_EDGES = {0: [(0, 1), (2, 3), (4, 5), (6, 7)], 1: [(0, 2), (1, 3), (4, 6), (5, 7)],
          2: [(0, 4), (1, 5), (2, 6), (3, 7)]}


@dataclasses.dataclass(frozen=True)
class SceneOptions:
    """views, facade points per building, pixel noise (px), outlier track fraction
    (one wrong observation in each such track), wrong_observations (the fraction of
    all observations displaced, each independently: a track may have several),
    line endpoint noise (px), visibility "all" or "two-groups" (building A in the
    first views, B in the last, overlapping by `overlap` views), seed.

    The wrong observations are drawn from their own generator, after everything
    else: a scene with wrong_observations > 0 is its outlier-free twin (same seed,
    wrong_observations 0) but for those displacements."""

    views: int = 6
    facade_points: int = 60
    pixel_sigma: float = 0.5
    outlier_fraction: float = 0.1
    line_sigma: float = 0.3
    visibility: str = "all"
    overlap: int = 3
    seed: int = 0
    wrong_observations: float = 0.0


class LineSet(NamedTuple):
    """Image segments: view (L,), line (L,) 3-D line index, segments (L, 4) x0 y0 x1 y1."""

    view: np.ndarray
    line: np.ndarray
    segments: np.ndarray


class UrbanScene(NamedTuple):
    """A synthetic scene and its observations.

    points           (N, 3) true points (m)
    pixels           (V, N, 2) observed tracks, NaN = not seen
    outlier_tracks   (N,) bool, tracks with a gross error
    outlier_observations (V, N) bool, the observations with a gross error
    P                (V, 3, 4) true pixel cameras K [R | t]
    lines            LineSet of the observed segments
    line_points      (K, 2, 3) true endpoints of each 3-D line
    line_direction   (K,) direction index of each line (parallel lines share it)
    directions       (D, 3) unit true directions
    orthogonal       (Q, 2) pairs of orthogonal direction indices
    """

    points: np.ndarray
    pixels: np.ndarray
    outlier_tracks: np.ndarray
    outlier_observations: np.ndarray
    P: np.ndarray
    lines: LineSet
    line_points: np.ndarray
    line_direction: np.ndarray
    directions: np.ndarray
    orthogonal: np.ndarray


def _box(origin, size, yaw) -> tuple[np.ndarray, np.ndarray]:
    """Corners (8, 3) (index bits: x, y, z) and axes (3, 3) rows of a box turned by yaw."""
    R = matrix_from_rotvec(np.array([0, 0, yaw]))
    bits = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], float)
    return origin + (bits * size) @ R.T, R.T


def _facade_points(corners: np.ndarray, count: int, rng) -> np.ndarray:
    """Points on the four walls and the roof of a box (corners (8, 3))."""
    o, ex, ey, ez = corners[0], corners[1] - corners[0], corners[2] - corners[0], \
        corners[4] - corners[0]
    faces = [(o, ex, ez), (o + ey, ex, ez), (o, ey, ez), (o + ex, ey, ez), (o + ez, ex, ey)]
    chosen = rng.integers(len(faces), size=count)
    u, v = rng.uniform(0.05, 0.95, (2, count))
    return np.array([faces[f][0] + a * faces[f][1] + b * faces[f][2]
                     for f, a, b in zip(chosen, u, v)])


def _gable(corners: np.ndarray) -> tuple[np.ndarray, list]:
    """Ridge points (2, 3) of a 45-degree gable roof on a box's top (ridge along its
    x edge) and its five roof lines as (point, point, direction index)."""
    o, ex, ey, ez = corners[0], corners[1] - corners[0], corners[2] - corners[0], \
        corners[4] - corners[0]
    half = 0.5 * np.linalg.norm(ey) * ez / np.linalg.norm(ez)
    ridge = np.array([o + ez + 0.5 * ey + half, o + ex + ez + 0.5 * ey + half])
    top = corners[4:]
    lines = [(ridge[0], ridge[1], 0)]
    for r, (front, back) in zip(ridge, [(top[0], top[2]), (top[1], top[3])]):
        lines += [(front, r, 5), (r, back, 6)]
    return ridge, lines


def _roof_points(corners, ridge, count, rng) -> np.ndarray:
    top = corners[4:]
    u, v = rng.uniform(0.05, 0.95, (2, count))
    side = rng.integers(2, size=count)
    start = np.where(side[:, None] == 0, top[0], top[2])
    return start + u[:, None] * (top[1] - top[0]) + v[:, None] * (ridge[0] - start)


def _cameras(views: int, centre: np.ndarray, rng) -> np.ndarray:
    """Pinhole cameras (V, 3, 4) on an arc, looking at `centre`, focal 800-1300 px."""
    P = []
    for angle in np.linspace(-0.9, 0.5, views):
        position = centre + np.array([22 * np.sin(angle), -22 * np.cos(angle),
                                      rng.uniform(1.0, 6.0)])
        forward = centre - position
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, [0, 0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        R = np.stack([right, down, forward])                      # cam_from_world
        f = rng.uniform(800, 1300)
        K = np.array([[f, 0, IMAGE_SIZE[0] / 2 + rng.normal(0, 10)],
                      [0, f * rng.uniform(0.98, 1.02), IMAGE_SIZE[1] / 2 + rng.normal(0, 10)],
                      [0, 0, 1]])
        P.append(K @ np.hstack([R, (-R @ position)[:, None]]))
    return np.array(P)


def _project(P: np.ndarray, points: np.ndarray) -> np.ndarray:
    h = np.einsum("vij,nj->vni", P, np.hstack([points, np.ones((len(points), 1))]))
    return h[..., :2] / h[..., 2:]


def _visibility(options: SceneOptions, building: np.ndarray) -> np.ndarray:
    """(V, N) bool: everything, or building 0 in the first views and 1 in the last."""
    V = options.views
    if options.visibility == "all":
        return np.ones((V, len(building)), bool)
    split = (V + options.overlap) // 2
    first = np.arange(V)[:, None] < split
    last = np.arange(V)[:, None] >= split - options.overlap
    return np.where(building[None] == 0, first, last)


def _segments(P, line_points, visible_lines, options, rng) -> LineSet:
    views, lines, segments = [], [], []
    for v in range(len(P)):
        for k in np.flatnonzero(visible_lines[v]):
            a, b = np.sort(rng.uniform(0.05, 0.95, 2))
            if b - a < 0.3:
                a, b = 0.1, 0.9
            ends = line_points[k, 0] + np.array([[a], [b]]) * (line_points[k, 1] -
                                                               line_points[k, 0])
            image = _project(P[v:v + 1], ends)[0] + rng.normal(0, options.line_sigma, (2, 2))
            views.append(v)
            lines.append(k)
            segments.append(image.ravel())
    return LineSet(np.array(views), np.array(lines), np.array(segments))


def urban_scene(options: SceneOptions = SceneOptions()) -> UrbanScene:
    """Two box buildings seen by options.views cameras (module doc)."""
    rng = np.random.default_rng(options.seed)
    yaw = np.deg2rad(30.0)
    corners_a, axes_a = _box(np.array([-6.0, 0.0, 0.0]), np.array([5.0, 4.0, 6.0]), 0.0)
    corners_b, axes_b = _box(np.array([2.0, 1.0, 0.0]), np.array([4.0, 3.0, 4.0]), yaw)
    ridge, roof_lines = _gable(corners_a)
    roof = _roof_points(corners_a, ridge, options.facade_points // 3, rng)
    points_a = np.vstack([corners_a, ridge, roof,
                          _facade_points(corners_a, options.facade_points, rng)])
    points = np.vstack([points_a, corners_b,
                        _facade_points(corners_b, options.facade_points, rng)])
    building = np.repeat([0, 1], [len(points_a), 8 + options.facade_points])
    P = _cameras(options.views, np.array([0.0, 2.0, 2.5]), rng)
    clean = _project(P, points)
    pixels = clean + rng.normal(0, options.pixel_sigma, clean.shape)
    pixels[~_visibility(options, building)] = np.nan
    outliers = rng.random(len(points)) < options.outlier_fraction
    wrong = np.zeros(pixels.shape[:2], bool)
    for i in np.flatnonzero(outliers):
        seen = np.flatnonzero(np.isfinite(pixels[:, i, 0]))
        view = rng.choice(seen)
        pixels[view, i] += rng.uniform(8, 40) * np.array([np.cos(a := rng.uniform(0, 6.3)),
                                                          np.sin(a)])
        wrong[view, i] = True
    line_points, line_direction, line_building = [], [], []
    for b, (corners, first_direction) in enumerate([(corners_a, 0), (corners_b, 3)]):
        for axis, edges in _EDGES.items():
            for i, j in edges:
                line_points.append([corners[i], corners[j]])
                line_direction.append(2 if axis == 2 else first_direction + axis)
                line_building.append(b)
    for start, end, direction in roof_lines:
        line_points.append([start, end])
        line_direction.append(direction)
        line_building.append(0)
    line_points = np.array(line_points)
    visible_lines = _visibility(options, np.array(line_building))
    slopes = np.array([[0, 1, 1], [0, 1, -1]]) / np.sqrt(2)
    directions = np.vstack([axes_a[0], axes_a[1], [0, 0, 1.0], axes_b[0], axes_b[1],
                            slopes @ axes_a])
    orthogonal = np.array([[0, 1], [0, 2], [1, 2], [3, 4], [3, 2], [4, 2], [5, 6], [5, 0],
                           [6, 0]])
    segments = _segments(P, line_points, visible_lines, options, rng)
    wrong |= _wrong_observations(pixels, options)
    return UrbanScene(points, pixels, np.any(wrong, axis=0), wrong, P, segments, line_points,
                      np.array(line_direction), directions, orthogonal)


def _wrong_observations(pixels: np.ndarray, options: SceneOptions) -> np.ndarray:
    """Displaces options.wrong_observations of the observed pixels (V, N, 2) in place,
    each by 8-40 px in a random direction (a gross error), from a generator of its own
    (SceneOptions doc).  Returns the (V, N) bool of the displaced ones."""
    rng = np.random.default_rng([options.seed, 1])
    seen = np.isfinite(pixels[..., 0])
    wrong = seen & (rng.random(seen.shape) < options.wrong_observations)
    count = int(wrong.sum())
    angle = rng.uniform(0, 2 * np.pi, count)
    pixels[wrong] += rng.uniform(8, 40, count)[:, None] * np.stack([np.cos(angle),
                                                                  np.sin(angle)], axis=1)
    return wrong


#: Labels of the synthetic directions (A: first building, B: second, roof slopes).
DIRECTION_LABELS = ("A-x", "A-y", "vertical", "B-x", "B-y", "roof-up", "roof-down")


def write_inputs(scene: UrbanScene, folder) -> dict:
    """The scene's observations as the vnl tables of `rigcal stratify` in `folder`:
    tracks.vnl, segments.vnl, directions.vnl, orthogonal.vnl.  Returns {name: path}."""
    from pathlib import Path

    from rigcal.fileio import atomic_write_text

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tracks = ["# view point x y"] + [
        f"{v} p{i} {scene.pixels[v, i, 0]:.4f} {scene.pixels[v, i, 1]:.4f}"
        for v in range(len(scene.pixels)) for i in range(scene.pixels.shape[1])
        if np.isfinite(scene.pixels[v, i, 0])]
    segments = ["# view line x0 y0 x1 y1"] + [
        f"{v} L{k} " + " ".join(f"{c:.4f}" for c in s)
        for v, k, s in zip(*scene.lines)]
    directions = ["# line direction"] + [f"L{k} {DIRECTION_LABELS[d]}"
                                         for k, d in enumerate(scene.line_direction)]
    orthogonal = ["# direction_a direction_b"] + [
        f"{DIRECTION_LABELS[a]} {DIRECTION_LABELS[b]}" for a, b in scene.orthogonal]
    paths = {}
    for name, rows in (("tracks", tracks), ("segments", segments), ("directions", directions),
                       ("orthogonal", orthogonal)):
        paths[name] = folder / f"{name}.vnl"
        atomic_write_text(paths[name], "\n".join(rows) + "\n")
    return paths
