"""The stratified pipeline's image measurements from an image sequence, without
hand-written tables (seed 000 §2 takes point tracks, §3 line segments):

- point tracks: SIFT keypoints of each image (recon.matching.detect_features, the
  matcher `rigcal reconstruct` uses) matched between consecutive views by Lowe's
  ratio test (recon.matching.ratio_match_indices), each pair's matches kept when
  its robust F accepts them (recon.weak.fundamental, LMedS, seed 000 §2.4.1),
  chained through shared keypoints (stratified.fountain.chain_tracks);
- line segments: OpenCV's LSD (von Gioi et al. 2012, cv2.createLineSegmentDetector,
  present again in OpenCV 4.6), segments shorter than `min_segment_fraction` of the
  image diagonal dropped (their direction is too noisy to vote for a vanishing
  point).

Both run on the images downscaled by `scale` (INTER_AREA); pixels are mapped back to
full resolution ((x + 0.5) / scale - 0.5, rigcal's pixel-centre convention).

    sequence = read_sequence(folder)            # Sequence: paths, images (grey uint8)
    pixels = sequence_tracks(sequence.images)   # (V, N, 2), NaN = not seen
    view, segments = sequence_segments(sequence.images)
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import NamedTuple, Sequence as Seq

import cv2
import numpy as np

from rigcal.errors import InputError
from rigcal.recon.matching import MatchOptions, detect_features, ratio_match_indices
from rigcal.recon.stratified.fountain import chain_tracks
from rigcal.recon.weak.fundamental import robust_fundamental
from rigcal.recon.weak.images import IMAGE_SUFFIXES
from rigcal.targets.images import read_image

#: A long side above this is downscaled for SIFT and LSD when no scale is given:
#: fountain-P11's 3072 px at 0.25 (768 px) gives its reference tracks (bench.stratified).
AUTO_LONG_SIDE_PX = 1024


@dataclasses.dataclass(frozen=True)
class ImageOptions:
    """scale: downscaling for SIFT and LSD (None: long side to AUTO_LONG_SIDE_PX, never
    up); max_features per image; ratio (Lowe's test); min_matches a consecutive pair
    needs; min_segment_fraction: shortest segment kept, of the image diagonal; seed of
    the robust F."""

    scale: float | None = None
    max_features: int = 4000
    ratio: float = 0.75
    min_matches: int = 30
    min_segment_fraction: float = 0.02
    seed: int = 0

    def __post_init__(self):
        if self.scale is not None and not 0 < self.scale <= 1:
            raise InputError(f"must be in (0, 1], got {self.scale!r}", source="scale")
        if not 0 < self.min_segment_fraction < 1:
            raise InputError(f"must be in (0, 1), got {self.min_segment_fraction!r}",
                             source="min_segment_fraction")

    def scale_for(self, image: np.ndarray) -> float:
        """The downscaling of one image (H, W)."""
        if self.scale is not None:
            return self.scale
        return min(1.0, AUTO_LONG_SIDE_PX / max(image.shape[:2]))


class Sequence(NamedTuple):
    """paths (V,) in view order (sorted names); images (V,) grey uint8 (H, W), one size."""

    paths: tuple
    images: tuple


def read_sequence(folder) -> Sequence:
    """The images of `folder` (IMAGE_SUFFIXES), sorted by name: views 0..V-1."""
    folder = Path(folder)
    paths = tuple(sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES))
    if len(paths) < 3:
        raise InputError(f"has {len(paths)} images ({', '.join(IMAGE_SUFFIXES)}); the "
                         f"stratified reconstruction needs >= 3 views", source=str(folder))
    images = tuple(read_image(p, grey=True) for p in paths)
    for path, image in zip(paths, images):
        if image.shape != images[0].shape:
            raise InputError(f"is {image.shape[1]}x{image.shape[0]} px, {paths[0].name} "
                             f"{images[0].shape[1]}x{images[0].shape[0]}: one camera's "
                             f"sequence has one image size", source=str(path))
        if image.dtype != np.uint8:
            raise InputError(f"needs 8-bit images, got {image.dtype}", source=str(path))
    return Sequence(paths, images)


def _small(image: np.ndarray, scale: float) -> np.ndarray:
    if scale == 1.0:
        return image
    return cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)


def _full_resolution(pixels: np.ndarray, scale: float) -> np.ndarray:
    return (pixels + 0.5) / scale - 0.5


def sequence_tracks(images: Seq[np.ndarray], options: ImageOptions = ImageOptions(),
                    *, names: Seq[str] | None = None) -> np.ndarray:
    """(V, N, 2) full-resolution point tracks of images (V,) grey uint8, NaN = not seen
    (module doc); names (V,) for the messages."""
    names = names or [f"view {v}" for v in range(len(images))]
    match = MatchOptions(max_features=options.max_features, ratio=options.ratio)
    features = []
    for image in images:
        scale = options.scale_for(image)
        found = detect_features(_small(image, scale), match)
        features.append(dataclasses.replace(found, pixels=_full_resolution(found.pixels, scale)))
    matches = []
    for j in range(len(images) - 1):
        index0, index1 = ratio_match_indices(features[j], features[j + 1], match)
        if len(index0) < options.min_matches:
            raise InputError(f"only {len(index0)} ratio-test matches between {names[j]} and "
                             f"{names[j + 1]} (need {options.min_matches}): consecutive "
                             f"views must overlap", source="images")
        F = robust_fundamental(features[j].pixels[index0], features[j + 1].pixels[index1],
                               seed=options.seed)
        matches.append(np.stack([index0, index1], axis=1)[F.inliers])
    return chain_tracks(features, matches)


def detect_segments(image: np.ndarray, options: ImageOptions = ImageOptions()) -> np.ndarray:
    """(S, 4) LSD segments x0 y0 x1 y1 of one grey image (H, W), full resolution,
    at least min_segment_fraction of the diagonal long."""
    scale = options.scale_for(image)
    found = cv2.createLineSegmentDetector().detect(_small(image, scale))[0]
    segments = np.zeros((0, 4)) if found is None else found.reshape(-1, 4).astype(float)
    segments = _full_resolution(segments, scale)
    length = np.hypot(segments[:, 2] - segments[:, 0], segments[:, 3] - segments[:, 1])
    return segments[length >= options.min_segment_fraction * np.hypot(*image.shape[:2])]


def sequence_segments(images: Seq[np.ndarray], options: ImageOptions = ImageOptions()
                      ) -> tuple[np.ndarray, np.ndarray]:
    """view (S,) and segments (S, 4) of every image (detect_segments)."""
    found = [detect_segments(image, options) for image in images]
    view = np.concatenate([np.full(len(s), v) for v, s in enumerate(found)]).astype(int)
    return view, np.vstack(found)
