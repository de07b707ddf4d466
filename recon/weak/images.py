"""Matches of a weakly calibrated rig from its images: the vnl table of
projective.Matches (`# position camera point x y`) without writing it by hand.

Every image's SIFT keypoints are detected once (recon.matching.detect_features) and
matched by keypoint index (recon.matching.ratio_match_indices, Lowe's ratio test).
At every position the two images are matched and gated by the epipolar geometry of
the rig, which is fixed: one robust F (fundamental.robust_fundamental, LMedS, seed
000 §2.4.1) from the ratio-test matches of all positions pooled, and a Sampson
distance gate.  Tracks across positions come from matching the left images of every
two positions (the scene moves rigidly, so each of these is gated by its own robust
F), linking those that overlap (at least _MIN_LINK_MATCHES gated matches: the
overlapping EuRoC pairs give 500-670, the others at most 10) and chaining the left
keypoints (union-find); a track seen twice at one position keeps neither there.
Positions that overlap no other are fine: they serve F, not the upgrade.  The weak
calibration needs no tracks at all (`link=False`): F is the rig's, from the
left-right matches alone.

With an `undistort` (undistortion.Undistortion), every keypoint is undistorted
before any gate, so that the epipolar geometry is a pinhole's; keypoints the lens
model cannot invert are dropped.

Image folder: `cam0/` and `cam1/` with one image per position, paired by file
name (as a lab session: `cam0/pos007.png` and `cam1/pos007.png`); positions are
the sorted names (every image needs its partner; one camera's images one size).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np

from rigcal.errors import InputError
from rigcal.recon.matching import (Features, MatchOptions, detect_features,
                                   ratio_match_indices)
from rigcal.recon.weak.fundamental import robust_fundamental, sampson_distance
from rigcal.recon.weak.projective import Matches
from rigcal.targets.images import read_image

#: Image suffixes read from a folder.
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".pgm", ".ppm", ".bmp")
#: A robust F needs more than its 8-match minimum to be trusted for gating.
_MIN_GATE_MATCHES = 15
#: Gated left-left matches that make two positions overlap (module doc).
_MIN_LINK_MATCHES = 30


def _gated(pixels0: np.ndarray, pixels1: np.ndarray, max_epipolar_px: float, seed: int,
           what: str) -> np.ndarray:
    """(K,) bool: matches within max_epipolar_px (Sampson) of their robust F."""
    if len(pixels0) < _MIN_GATE_MATCHES:
        raise InputError(f"only {len(pixels0)} ratio-test matches {what} (need "
                         f"{_MIN_GATE_MATCHES}): too little texture or overlap",
                         source="images")
    F = robust_fundamental(pixels0, pixels1, method="lmeds", seed=seed).F
    return np.abs(sampson_distance(F, pixels0, pixels1)) < max_epipolar_px


def _once(indices: np.ndarray) -> np.ndarray:
    """(K,) bool: entries occurring once (a keypoint matched twice is ambiguous)."""
    _, inverse, counts = np.unique(indices, return_inverse=True, return_counts=True)
    return counts[inverse] == 1


class _Tracks:
    """Union-find over left keypoints (position, keypoint index)."""

    def __init__(self):
        self.parent: dict = {}

    def root(self, node):
        while self.parent.setdefault(node, node) != node:
            self.parent[node] = self.parent[self.parent[node]]
            node = self.parent[node]
        return node

    def join(self, a, b) -> None:
        self.parent[self.root(b)] = self.root(a)


def _stereo_matches(left, right, options, seed) -> list[dict]:
    """Per position: {left keypoint index: right pixel (2,)} of the gated matches."""
    indices = [ratio_match_indices(l, r, options) for l, r in zip(left, right)]
    for k, (i0, _) in enumerate(indices):
        if len(i0) < _MIN_GATE_MATCHES:
            raise InputError(f"only {len(i0)} left-right matches at position {k} (need "
                             f"{_MIN_GATE_MATCHES})", source="images")
    pooled0 = np.vstack([l.pixels[i0] for l, (i0, _) in zip(left, indices)])
    pooled1 = np.vstack([r.pixels[i1] for r, (_, i1) in zip(right, indices)])
    inside = _gated(pooled0, pooled1, options.max_epipolar_px, seed, "between the cameras")
    bounds = np.cumsum([0] + [len(i0) for i0, _ in indices])
    right_of = []
    for k, (i0, i1) in enumerate(indices):
        keep = inside[bounds[k]:bounds[k + 1]] & _once(i1)
        right_of.append(dict(zip(i0[keep].tolist(), right[k].pixels[i1[keep]])))
    return right_of


def _link_positions(left, right_of, tracks: _Tracks, a: int, b: int, options,
                    seed) -> int:
    """Chains the gated left-left matches of positions a and b that both have stereo,
    when the two overlap (_MIN_LINK_MATCHES); returns the number of gated matches."""
    ia, ib = ratio_match_indices(left[a], left[b], options)
    if len(ia) < _MIN_GATE_MATCHES:
        return 0
    keep = _gated(left[a].pixels[ia], left[b].pixels[ib], options.max_epipolar_px, seed,
                  f"between positions {a} and {b}") & _once(ib)
    if np.sum(keep) < _MIN_LINK_MATCHES:
        return int(np.sum(keep))
    for key_a, key_b in zip(ia[keep].tolist(), ib[keep].tolist()):
        if key_a in right_of[a] and key_b in right_of[b]:
            tracks.join((a, key_a), (b, key_b))
    return int(np.sum(keep))


def _undistorted(features: Features, undistort, camera: int) -> Features:
    """features with undistorted pixels (undistortion.Undistortion), keypoints the lens
    model cannot invert dropped."""
    if undistort is None:
        return features
    pixels = undistort.pixels(camera, features.pixels)
    valid = np.all(np.isfinite(pixels), axis=1)
    descriptors = None if features.descriptors is None else features.descriptors[valid]
    return Features(pixels[valid], descriptors)


def match_positions(pairs: Sequence[tuple[np.ndarray, np.ndarray]], *,
                    options: MatchOptions = MatchOptions(), min_positions: int = 1,
                    link: bool = True, undistort=None, seed: int = 0) -> Matches:
    """Matches (projective.Matches) of a stereo rig's images at n >= 2 positions.

    pairs    n (left, right) images (H, W) or (H, W, 3) uint8, position order
    options  recon.matching.MatchOptions: detector, features, ratio and the
             epipolar gate max_epipolar_px (Sampson distance, px)
    link     chain tracks across the positions that overlap (module doc); False:
             every stereo match its own point (all the weak calibration needs)
    undistort  undistortion.Undistortion or None: the pixels are then undistorted
    A point id is a track of left keypoints chained across positions; every row of
    the result is seen by both cameras at its position.  min_positions: keep only
    the tracks seen at that many positions (2 for the upgrade: a point seen once
    constrains F, not L).  Raises InputError when a pair matches too little, or
    (min_positions >= 2) when no two positions overlap.
    """
    if len(pairs) < 2:
        raise InputError(f"got {len(pairs)} image pair(s); the upgrade needs >= 2 positions",
                         source="images")
    left = [_undistorted(detect_features(l, options), undistort, 0) for l, _ in pairs]
    right = [_undistorted(detect_features(r, options), undistort, 1) for _, r in pairs]
    right_of = _stereo_matches(left, right, options, seed)
    tracks = _Tracks()
    if link:
        linked = [_link_positions(left, right_of, tracks, a, b, options, seed)
                  for a in range(len(pairs)) for b in range(a + 1, len(pairs))]
        if min_positions >= 2 and max(linked) < _MIN_LINK_MATCHES:
            raise InputError(f"no two positions overlap: at most {max(linked)} gated matches "
                             f"between the left images of any two (need "
                             f"{_MIN_LINK_MATCHES}); the motion is too large for feature "
                             "matching", source="images")
    return _tracks_to_matches(left, right_of, tracks, min_positions)


def _tracks_to_matches(left, right_of, tracks: _Tracks, min_positions: int) -> Matches:
    """Rows of every stereo match, point id = its track's index; a track seen twice at
    one position (a chaining conflict) keeps neither observation there."""
    ids: dict = {}
    rows = []
    for k, matches in enumerate(right_of):
        for key, right in matches.items():
            track = ids.setdefault(tracks.root((k, key)), len(ids))
            rows.append((k, track, left[k].pixels[key], right))
    seen: dict = {}
    for k, track, _, _ in rows:
        seen[(k, track)] = seen.get((k, track), 0) + 1
    rows = [r for r in rows if seen[(r[0], r[1])] == 1]
    positions_of = np.bincount([r[1] for r in rows], minlength=len(ids)) if rows else []
    rows = [r for r in rows if positions_of[r[1]] >= min_positions]
    if not rows:
        raise InputError("no match survived the epipolar gates", source="images")
    position = np.repeat([r[0] for r in rows], 2)
    camera = np.tile([0, 1], len(rows))
    point = np.repeat([r[1] for r in rows], 2)
    xy = np.vstack([np.vstack([l, r]) for _, _, l, r in rows])
    return Matches(position, camera, point, xy)


def _images_by_name(folder: Path, camera: str) -> dict[str, Path]:
    """{name (stem): path} of the images in folder/camera; one image per name."""
    sub = folder / camera
    if not sub.is_dir():
        raise InputError(f"needs sub-folders cam0/ and cam1/ (missing {camera}/)",
                         source=str(folder))
    try:
        paths = sorted(p for p in sub.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    except OSError as exc:
        raise InputError(f"cannot list the folder: {exc.strerror or exc}",
                         source=str(sub)) from None
    found: dict[str, Path] = {}
    for path in paths:
        if path.stem in found:
            raise InputError(f"two images of position {path.stem!r} ({found[path.stem].name} "
                             f"and {path.name})", source=str(sub))
        found[path.stem] = path
    return found


def read_image_pairs(folder: str | os.PathLike) -> tuple[list[tuple[np.ndarray, np.ndarray]],
                                                        list[str]]:
    """Image pairs of a folder with cam0/ and cam1/ (module doc) and their names.  Every
    image needs its partner, and each camera's images share one size."""
    folder = Path(folder)
    lists = [_images_by_name(folder, camera) for camera in ("cam0", "cam1")]
    for c in (0, 1):
        alone = sorted(set(lists[c]) - set(lists[1 - c]))
        if alone:
            raise InputError(f"has no partner in cam{1 - c}/ (cam0/NAME pairs with "
                             "cam1/NAME, one pair per position)", source=str(lists[c][alone[0]]))
    names = sorted(lists[0])
    if len(names) < 2:
        raise InputError(f"{len(names)} image pair(s) in cam0/ and cam1/; need >= 2 "
                         "positions (cam0/pos000.png pairs with cam1/pos000.png)",
                         source=str(folder))
    pairs = [tuple(read_image(lists[c][name], grey=True) for c in (0, 1)) for name in names]
    for c in (0, 1):
        first = pairs[0][c].shape
        for name, pair in zip(names, pairs):
            if pair[c].shape != first:
                raise InputError(f"is {pair[c].shape[1]}x{pair[c].shape[0]} px, "
                                 f"{lists[c][names[0]].name} {first[1]}x{first[0]}: one "
                                 "camera's images have one size", source=str(lists[c][name]))
    return pairs, names
