"""Matches of a weakly calibrated rig from its images: the vnl table of
projective.Matches (`# position camera point x y`) without writing it by hand.

At every position the two images are matched with recon.matching (SIFT, Lowe's
ratio test) and gated by the epipolar geometry of the rig, which is fixed: one
robust F (fundamental.robust_fundamental, LMedS, seed 000 §2.4.1) from the
ratio-test matches of all positions pooled, and a Sampson distance gate.  Tracks
across positions come from matching the left images of successive positions (the
scene moves rigidly, so these matches are gated by their own robust F) and
chaining them through the left keypoints.  recon.matching.ratio_matches returns
pixels, not keypoint indices; a keypoint is found again by its exact coordinates
(SIFT is deterministic on the same image), and coordinates shared by several
keypoints are dropped as ambiguous.

Image folder: `cam0/` and `cam1/` with one image per position, paired by file
name (as a lab session: `cam0/pos007.png` and `cam1/pos007.png`); positions are
the sorted common names.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from rigcal.errors import InputError
from rigcal.recon.matching import MatchOptions, ratio_matches
from rigcal.recon.weak.fundamental import robust_fundamental, sampson_distance
from rigcal.recon.weak.projective import Matches

#: Image suffixes read from a folder.
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".pgm", ".ppm", ".bmp")
#: Keypoint coordinates are compared after rounding to this many decimals (px):
#: the same keypoint gives bit-identical coordinates, distinct ones differ more.
_KEY_DECIMALS = 4
#: A robust F needs more than its 8-match minimum to be trusted for gating.
_MIN_GATE_MATCHES = 15


def _keys(pixels: np.ndarray) -> list[tuple[float, float]]:
    return [tuple(row) for row in np.round(pixels, _KEY_DECIMALS)]


def _gated(pixels0: np.ndarray, pixels1: np.ndarray, max_epipolar_px: float, seed: int,
           what: str) -> np.ndarray:
    """(K,) bool: matches within max_epipolar_px (Sampson) of their robust F."""
    if len(pixels0) < _MIN_GATE_MATCHES:
        raise InputError(f"only {len(pixels0)} ratio-test matches {what} (need "
                         f"{_MIN_GATE_MATCHES}): too little texture or overlap",
                         source="images")
    F = robust_fundamental(pixels0, pixels1, method="lmeds", seed=seed).F
    return np.abs(sampson_distance(F, pixels0, pixels1)) < max_epipolar_px


def _unique_rows(pixels: np.ndarray) -> np.ndarray:
    """(K,) bool: rows whose rounded coordinates occur once (unambiguous keypoints)."""
    keys = _keys(pixels)
    counts: dict = {}
    for key in keys:
        counts[key] = counts.get(key, 0) + 1
    return np.array([counts[key] == 1 for key in keys], bool)


def match_positions(pairs: Sequence[tuple[np.ndarray, np.ndarray]], *,
                    options: MatchOptions = MatchOptions(), seed: int = 0) -> Matches:
    """Matches (projective.Matches) of a stereo rig's images at n >= 2 positions.

    pairs    n (left, right) images (H, W) or (H, W, 3) uint8, position order
    options  recon.matching.MatchOptions: detector, features, ratio and the
             epipolar gate max_epipolar_px (Sampson distance, px)
    A point id is a track of left keypoints chained across successive positions;
    every row of the result is seen by both cameras at its position.
    Raises InputError when a pair or two successive positions match too little.
    """
    if len(pairs) < 2:
        raise InputError(f"got {len(pairs)} image pair(s); the upgrade needs >= 2 positions",
                         source="images")
    stereo = [ratio_matches(left, right, options) for left, right in pairs]
    for k, (p0, _) in enumerate(stereo):
        if len(p0) < _MIN_GATE_MATCHES:
            raise InputError(f"only {len(p0)} left-right matches at position {k} (need "
                             f"{_MIN_GATE_MATCHES})", source="images")
    pooled0 = np.vstack([p0 for p0, _ in stereo])
    pooled1 = np.vstack([p1 for _, p1 in stereo])
    inside = _gated(pooled0, pooled1, options.max_epipolar_px, seed, "between the cameras")
    bounds = np.cumsum([0] + [len(p0) for p0, _ in stereo])
    # Left keypoint (position, key) -> right pixel, for the unambiguous gated matches.
    right_of: list[dict] = []
    for k, (p0, p1) in enumerate(stereo):
        keep = inside[bounds[k]:bounds[k + 1]] & _unique_rows(p0)
        right_of.append(dict(zip(_keys(p0[keep]), p1[keep])))
    parent: dict = {}

    def root(node):
        while parent.setdefault(node, node) != node:
            parent[node] = parent[parent[node]]
            node = parent[node]
        return node

    for k in range(len(pairs) - 1):
        a, b = ratio_matches(pairs[k][0], pairs[k + 1][0], options)
        if len(a) < _MIN_GATE_MATCHES:
            raise InputError(f"only {len(a)} matches between the left images of positions "
                             f"{k} and {k + 1} (need {_MIN_GATE_MATCHES}): the motion is too "
                             "large for feature matching", source="images")
        keep = _gated(a, b, options.max_epipolar_px, seed,
                      f"between positions {k} and {k + 1}") & _unique_rows(a) & _unique_rows(b)
        for key_a, key_b in zip(_keys(a[keep]), _keys(b[keep])):
            if key_a in right_of[k] and key_b in right_of[k + 1]:
                parent[root((k + 1, key_b))] = root((k, key_a))
    return _tracks_to_matches(pairs, right_of, root)


def _tracks_to_matches(pairs, right_of, root) -> Matches:
    """Rows of every stereo match, point id = its track's index; a track seen twice at
    one position (a chaining conflict) keeps neither observation there."""
    ids: dict = {}
    rows = []
    for k in range(len(pairs)):
        for key, right in right_of[k].items():
            track = ids.setdefault(root((k, key)), len(ids))
            rows.append((k, track, np.array(key), right))
    seen: dict = {}
    for k, track, _, _ in rows:
        seen[(k, track)] = seen.get((k, track), 0) + 1
    rows = [r for r in rows if seen[(r[0], r[1])] == 1]
    if not rows:
        raise InputError("no match survived the epipolar gates", source="images")
    position = np.repeat([r[0] for r in rows], 2)
    camera = np.tile([0, 1], len(rows))
    point = np.repeat([r[1] for r in rows], 2)
    xy = np.vstack([np.vstack([left, right]) for _, _, left, right in rows])
    return Matches(position, camera, point, xy)


def read_image_pairs(folder: str | os.PathLike) -> tuple[list[tuple[np.ndarray, np.ndarray]],
                                                        list[str]]:
    """Image pairs of a folder with cam0/ and cam1/ (module doc) and their names."""
    folder = Path(folder)
    lists = []
    for camera in ("cam0", "cam1"):
        sub = folder / camera
        if not sub.is_dir():
            raise InputError(f"needs sub-folders cam0/ and cam1/ (missing {camera}/)",
                             source=str(folder))
        lists.append({p.stem: p for p in sub.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES})
    names = sorted(set(lists[0]) & set(lists[1]))
    if len(names) < 2:
        raise InputError(f"{len(names)} image name(s) common to cam0/ and cam1/; need >= 2 "
                         "positions (cam0/pos000.png pairs with cam1/pos000.png)",
                         source=str(folder))
    pairs = []
    for name in names:
        images = [cv2.imread(str(lists[c][name]), cv2.IMREAD_GRAYSCALE) for c in (0, 1)]
        for c, image in enumerate(images):
            if image is None:
                raise InputError("cannot read the image", source=str(lists[c][name]))
        pairs.append((images[0], images[1]))
    return pairs, names
