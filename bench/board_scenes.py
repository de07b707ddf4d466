"""Renders of a board with its exact corners, and the scoring of corner detectors on them,
shared by the corner benchmarks (bench/charuco.py, bench/boards.py).

A scene is one render (targets.render) through a 752 x 480 pinhole camera (f = 600 px) of a
board at 0.55-0.8 m, tilted from facing the camera about a random axis, blurred and noisy;
partial views move the board sideways until the image's side edge cuts it.  The truth is the
exact projection of the spec's points.  A method is a function image -> (ids (M,), pixels
(M, 2)); `measure` scores methods on scenes, interleaved image by image:

    scenes = render_scenes(spec, seed=21, tilts=(0, 55), width=0.2, centre=(0.1, 0.07, 0))
    tallies = measure(scenes, {"mine": run}, repeats=3)     # name -> Tally

A method whose ids are not the board's own (a symmetric board's turn, or no ids at all) is
scored through `Labels`: the truth picks the board's turn, or each corner takes the id of
the nearest true corner, and the table says so.
"""
from __future__ import annotations

import math
from typing import Callable, NamedTuple

import cv2
import numpy as np

from bench.timing import best_of
from rigcal.targets.render import RenderOptions, ray_grids, render

SIZE = (752, 480)
FOCAL_PX = 600.0
K = np.array([[FOCAL_PX, 0, (SIZE[0] - 1) / 2], [0, FOCAL_PX, (SIZE[1] - 1) / 2], [0, 0, 1]])
BLURS_PX = (0.5, 1.0, 1.5)
NOISES = (0.01, 0.02, 0.03)
CORRECT_WITHIN_PX = 3.0
# A corner closer than this to the image's edge has no pattern around it to be measured by.
VISIBLE_MARGIN_PX = 4.0

Method = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


def project(points):
    q = points @ K.T
    return q[..., :2] / q[..., 2:]


def unproject(pixels):
    return np.concatenate([pixels, np.ones(pixels.shape[:-1] + (1,))], -1) @ np.linalg.inv(K).T


class Scene(NamedTuple):
    tilt_deg: int
    partial: bool
    image: np.ndarray
    truth: np.ndarray        # (N, 2) every corner's exact pixel
    visible: np.ndarray      # (N,) bool: inside the image


def pose(rng, tilt_deg: float, partial: bool, *, width: float, centre: np.ndarray,
         base: np.ndarray = np.eye(3)):
    """cam_from_target (R, t): the board turned by `base` (3, 3) to face the camera upright,
    rolled, tilted about a random axis, its point `centre` (3,) (board frame, metres) at
    0.55-0.8 m on the optical axis; partial views move it sideways until the image's left or
    right edge runs 0.1-0.4 of the board's `width` (metres) from its centre; the tilt is from
    facing the camera along the line of sight."""
    axis = rng.uniform(0, 2 * np.pi)
    R = cv2.Rodrigues(np.array([math.cos(axis), math.sin(axis), 0.0]) * math.radians(tilt_deg))[0] \
        @ cv2.Rodrigues(np.array([0.0, 0.0, rng.uniform(-0.5, 0.5)]))[0] @ base
    distance = rng.uniform(0.55, 0.8)
    shift = 0.0
    if partial:
        edge = distance * (SIZE[0] / 2) / FOCAL_PX         # the image's half width, metres
        shift = rng.choice([-1.0, 1.0]) * (edge - rng.uniform(0.1, 0.4) * width)
    in_cam = np.array([shift, 0.0, distance])
    # The tilt is from facing the camera (the line of sight to the board's centre), so that
    # partial views at the image's edge are no more oblique than whole ones.
    sight = in_cam / np.linalg.norm(in_cam)
    turn = np.cross([0.0, 0.0, 1.0], sight)
    R = cv2.Rodrigues(turn / max(np.linalg.norm(turn), 1e-12)
                      * math.asin(min(np.linalg.norm(turn), 1.0)))[0] @ R
    t = in_cam - R @ np.asarray(centre, float)
    return R, t


def render_scenes(spec, *, seed: int, tilts, supersample: int, width: float, centre,
                  base: np.ndarray = np.eye(3),
                  conditions=tuple(zip(BLURS_PX, NOISES))) -> list[Scene]:
    """For every tilt, one whole and one partial view at each (blur px, noise) of
    `conditions` (by default BLURS_PX with NOISES: 6 scenes a tilt), drawn from one
    generator seeded `seed` (pose's other args)."""
    rays = ray_grids(unproject, SIZE)
    rng = np.random.default_rng(seed)
    scenes = []
    for tilt in tilts:
        for blur, noise in conditions:
            for partial in (False, True):
                R, t = pose(rng, tilt, partial, width=width, centre=centre, base=base)
                options = RenderOptions(supersample=supersample, blur_sigma_px=blur,
                                        read_noise=noise)
                image = render(spec, (R, t), unproject=unproject, image_size=SIZE,
                               project=project, rays=rays, options=options,
                               noise_rng=np.random.default_rng(rng.integers(1 << 30))).image
                truth = project(spec.points() @ R.T + t)
                visible = np.all((truth >= VISIBLE_MARGIN_PX)
                                 & (truth <= np.array(SIZE) - 1 - VISIBLE_MARGIN_PX), axis=1)
                scenes.append(Scene(tilt, partial, image, truth, visible))
    return scenes


# ---------------------------------------------------------------- scoring

class Labels(NamedTuple):
    """How a method's ids are scored: `turns` (T, N) id permutations of the board's
    symmetry (the identity first) of which the truth picks, per image, the one that puts
    the most corners within CORRECT_WITHIN_PX; `nearest`: the method gives no ids, each
    corner takes the nearest true corner's (one corner an id, the nearest; the rest wrong)."""

    turns: np.ndarray | None = None
    nearest: bool = False


AS_GIVEN = Labels()


def half_turn(num_points: int) -> Labels:
    """A board whose row-major ids a half turn reverses (id -> N - 1 - id)."""
    ids = np.arange(num_points)
    return Labels(turns=np.stack([ids, ids[::-1]]))


def _labelled(ids: np.ndarray, pixels: np.ndarray, truth: np.ndarray, labels: Labels):
    """(ids (M,), pixels - truth[ids] (M, 2)) with the ids as `labels` scores them."""
    if labels.nearest:
        if not len(pixels):
            return ids, np.zeros((0, 2))
        distance = np.linalg.norm(pixels[:, None] - truth[None], axis=-1)      # (M, N)
        ids = np.argmin(distance, axis=1)
        error = pixels - truth[ids]
        # One corner per id: others that chose it are as far as they are from nothing.
        order = np.argsort(distance[np.arange(len(ids)), ids])
        taken = np.zeros(len(truth), bool)
        for k in order:
            if taken[ids[k]]:
                error[k] = np.inf
            taken[ids[k]] = True
        return ids, error
    if labels.turns is None:
        return ids, pixels - truth[ids]
    best = None
    for turn in labels.turns:
        error = pixels - truth[turn[ids]]
        within = int(np.sum(np.linalg.norm(error, axis=-1) <= CORRECT_WITHIN_PX))
        if best is None or within > best[0]:
            best = (within, turn[ids], error)
    return best[1], best[2]


class Tally(NamedTuple):
    visible: int
    found: int
    wrong: int
    errors: np.ndarray       # (M, 2) measured - true, correct corners
    keys: list               # (scene index, id) of the correct corners
    wall: float
    cpu: float
    visible_partial: int = 0  # of `visible`, in partial views
    found_partial: int = 0


def measure(scenes: list[Scene], methods: dict[str, Method], *, repeats: int,
            labels: dict[str, Labels] | None = None) -> dict[str, Tally]:
    """Per method: visible corners within CORRECT_WITHIN_PX of their id's truth (found), the
    corners beyond it (wrong), their errors, and the best-of-`repeats` times per image (mean over scenes);
    methods interleaved on each image.  labels: per method, how its ids are scored
    (default AS_GIVEN)."""
    labels = labels or {}
    parts = {name: dict(found=0, wrong=0, errors=[], keys=[], wall=0.0, cpu=0.0,
                        found_partial=0) for name in methods}
    for k, scene in enumerate(scenes):
        for name, run in methods.items():
            (ids, pixels), seconds = best_of(lambda: run(scene.image), repeats=repeats)
            ids, error = _labelled(ids, pixels, scene.truth, labels.get(name, AS_GIVEN))
            correct = np.linalg.norm(error, axis=-1) <= CORRECT_WITHIN_PX
            # A right corner beyond the visible margin is neither found nor wrong: it is
            # outside the denominator (counting it would put the rate above 100 %).
            counted = ~correct | scene.visible[ids]
            ids, error, correct = ids[counted], error[counted], correct[counted]
            p = parts[name]
            p["found"] += int(correct.sum())
            p["found_partial"] += int(correct.sum()) if scene.partial else 0
            p["wrong"] += int((~correct).sum())
            p["errors"].append(error[correct])
            p["keys"] += [(k, int(i)) for i in ids[correct]]
            p["wall"] += seconds.wall
            p["cpu"] += seconds.cpu
    visible = int(sum(s.visible.sum() for s in scenes))
    visible_partial = int(sum(s.visible.sum() for s in scenes if s.partial))
    return {name: Tally(visible, p["found"], p["wrong"], np.concatenate(p["errors"]),
                        p["keys"], p["wall"] / len(scenes), p["cpu"] / len(scenes),
                        visible_partial, p["found_partial"])
            for name, p in parts.items()}


def rms(errors: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(errors ** 2, axis=-1)))) if len(errors) else math.nan


def common_rms(a: Tally, b: Tally) -> tuple[float, float]:
    """RMS of a and b over the corners both found correctly."""
    common = set(a.keys) & set(b.keys)
    pick = [np.array([k in common for k in t.keys], bool) for t in (a, b)]
    return rms(a.errors[pick[0]]), rms(b.errors[pick[1]])


def p95(errors: np.ndarray) -> float:
    return float(np.percentile(np.linalg.norm(errors, axis=-1), 95)) if len(errors) else math.nan


def bias(errors: np.ndarray) -> float:
    """|mean error vector|, px."""
    return float(np.linalg.norm(errors.mean(axis=0))) if len(errors) else math.nan
