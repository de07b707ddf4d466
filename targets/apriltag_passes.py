"""libapriltag's passes over an image: the detector options, the preprocessed copies it
searches, its detections moved back to the original pixels, and their merging by tag id.

Kalibr's AprilGrid prints a small black square at each gap crossing whose corners touch the four
tags' corners; the touching blacks merge into one connected component and libapriltag's quad fit
then fails.  A grey-level dilation (bright regions grow by a pixel or two) cuts those contacts;
the 2-bit black border and the bit cells survive it.  Passes are merged by tag id.

Pixels: (0, 0) is the centre of the top-left pixel (libapriltag's half-pixel offset is removed
in the native module).  Corner order k = 0..3 is libapriltag's: bottom-left, bottom-right,
top-right, top-left of the upright printed tag, which is Kalibr's AprilGrid corner order.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple, Sequence

import cv2
import numpy as np

from rigcal.targets import _apriltag


@dataclasses.dataclass(frozen=True)
class DetectionPass:
    """One preprocessed copy of the image that libapriltag searches.

    upsample     integer zoom (cubic) before the search; >1 helps small tags
    dilate_px    side of the square grey-dilation kernel, in pixels of the zoomed image
                 (0 = none); cuts corner contacts between neighbouring black regions
    decimate     libapriltag's quad_decimate for this pass (on the zoomed image)
    only_if_missing  in detect_aprilgrid, run (in order, one at a time) only while the
                 earlier passes and the grid completion leave tags missing that should be in
                 view (detect_tags, which knows no grid, always runs it)
    """

    upsample: int = 1
    dilate_px: int = 0
    decimate: float = 2.0
    only_if_missing: bool = False


PLAIN_TAG_PASSES = (DetectionPass(upsample=1, dilate_px=0, decimate=2.0),)
# Chosen on ../shared/data/aprilgrid-images and the renders of bench/tags.py: one
# decimated pass (libapriltag's cost) finds enough seeds for the grid completion in most
# views (one decoded tag is enough to predict its neighbours).  Decimated by 3 it is cheaper
# than decimated by 2 and finds fewer seeds, but the same tags in the end, on the renders
# (python -m bench tags) and the real frames (tests/test_apriltag.py -k real).  The others
# run one at a time, cheapest first, only while tags are still missing.  A 3 px dilation or
# none at all finds seeds where the 2 px one erodes thin, steeply foreshortened 1-bit
# borders (with them every tag of bench/tags.py's 1-bit renders is found, 432 of 432;
# without, one 60-degree, 1.5 px-blur render had no seed and 395 were found); the
# full-resolution and zoomed passes help small tags (top.png, top_right.png).
APRILGRID_PASSES = (DetectionPass(upsample=1, dilate_px=2, decimate=3.0),
                    DetectionPass(upsample=1, dilate_px=3, decimate=2.0, only_if_missing=True),
                    DetectionPass(upsample=1, dilate_px=0, decimate=2.0, only_if_missing=True),
                    DetectionPass(upsample=1, dilate_px=2, decimate=1.0, only_if_missing=True),
                    DetectionPass(upsample=2, dilate_px=4, decimate=2.0, only_if_missing=True))

REFINEMENTS = ("template", "edges", "cornersubpix", "none")


@dataclasses.dataclass(frozen=True)
class AprilTagOptions:
    """Detector options (libapriltag's, plus rigcal's passes and refinement).

    family             libapriltag family name, e.g. "tag36h11"
    black_border_bits  width of the printed black border in bit cells (Kalibr AprilGrid: 2)
    passes             preprocessed copies searched; detections merged by id
    quad_sigma, refine_edges, decode_sharpening, nthreads, max_hamming: libapriltag's options
                       (nthreads also runs the template fits in parallel)
    refine             "template" (whole-tag fit of the known code, default), "edges" (per-side
                       line fits), "cornersubpix" (cv2) or "none"
    min_decision_margin  detections with a lower libapriltag decision margin are dropped
    """

    family: str = "tag36h11"
    black_border_bits: int = 1
    passes: tuple[DetectionPass, ...] = PLAIN_TAG_PASSES
    quad_sigma: float = 0.0
    refine_edges: bool = True
    decode_sharpening: float = 0.25
    nthreads: int = 1
    max_hamming: int = 1
    refine: str = "template"
    min_decision_margin: float = 10.0

    def as_json(self) -> dict:
        """JSON-ready form (for the detection file's detector.options)."""
        return {**dataclasses.asdict(self), "passes": [dataclasses.asdict(p) for p in self.passes]}


class TagDetections(NamedTuple):
    """Tags found in one image (N tags).

    ids              (N,) int
    corners          (N, 4, 2) pixels, corner order bottom-left, bottom-right, top-right, top-left
    hamming          (N,) bits corrected
    decision_margin  (N,) libapriltag's decode margin
    refined          (N,) bool: the sub-pixel refinement succeeded (else libapriltag's corners)
    covariance       (N, 4, 2, 2) px^2 of each corner (the template fit's), NaN where unknown
    blur_sigma       (N,) px, the template fit's blur (the Gaussian's beyond the pixel's box),
                     NaN where unknown
    """

    ids: np.ndarray
    corners: np.ndarray
    hamming: np.ndarray
    decision_margin: np.ndarray
    refined: np.ndarray
    covariance: np.ndarray
    blur_sigma: np.ndarray


def unknown_covariance(n: int) -> np.ndarray:
    return np.full((n, 4, 2, 2), np.nan)


def empty_detections() -> TagDetections:
    return TagDetections(np.zeros(0, int), np.zeros((0, 4, 2)), np.zeros(0, int), np.zeros(0),
                         np.zeros(0, bool), unknown_covariance(0), np.zeros(0))


def as_grey_u8(image: np.ndarray, *, name: str = "image") -> np.ndarray:
    """(H, W) or (H, W, 3|4) uint8/uint16/float image -> (H, W) uint8.

    16-bit images keep their top 8 bits; colour is converted with OpenCV's BGR weights.
    """
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] in (3, 4):
        code = cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        image = cv2.cvtColor(image, code)
    if image.ndim != 2 or min(image.shape) < 8:
        raise ValueError(f"{name} must be an (H, W) or (H, W, 3) image of at least 8x8 pixels, "
                         f"got shape {image.shape}")
    if image.dtype == np.uint8:
        return np.ascontiguousarray(image)
    if image.dtype == np.uint16:
        return (image >> 8).astype(np.uint8)
    if np.issubdtype(image.dtype, np.floating):
        if not np.all(np.isfinite(image)):
            raise ValueError(f"{name} has NaN or infinite pixels")
        return np.clip(np.rint(image), 0, 255).astype(np.uint8)
    raise TypeError(f"{name} must be uint8, uint16 or float, got {image.dtype}")


def validate_options(options: AprilTagOptions) -> None:
    if not isinstance(options, AprilTagOptions):
        raise TypeError(f"options must be AprilTagOptions, got {type(options).__name__}")
    if options.family not in _apriltag.stock_families():
        raise ValueError(f"options.family: unknown tag family {options.family!r}; known: "
                         f"{', '.join(_apriltag.stock_families())}")
    if options.refine not in REFINEMENTS:
        raise ValueError(f"options.refine must be one of {REFINEMENTS}, got {options.refine!r}")
    if not options.passes:
        raise ValueError("options.passes must not be empty")
    for p in options.passes:
        if p.upsample < 1 or p.dilate_px < 0 or p.decimate < 1:
            raise ValueError(f"options.passes: bad pass {p} (upsample >= 1, dilate_px >= 0, "
                             "decimate >= 1)")


@functools.lru_cache(maxsize=16)
def _native_detector(options: AprilTagOptions, decimate: float) -> "_apriltag.Detector":
    """libapriltag's detector for these options (cached: building the family's decode table
    costs ~0.4 ms, a fifth of a small image's detection)."""
    native = _apriltag.DetectorOptions()
    native.quad_decimate = decimate
    native.quad_sigma = options.quad_sigma
    native.refine_edges = options.refine_edges
    native.decode_sharpening = options.decode_sharpening
    native.nthreads = options.nthreads
    native.max_hamming = options.max_hamming
    return _apriltag.Detector(options.family, options.black_border_bits, native)


def _preprocess(image: np.ndarray, p: DetectionPass) -> np.ndarray:
    if p.upsample > 1:
        image = cv2.resize(image, None, fx=p.upsample, fy=p.upsample,
                           interpolation=cv2.INTER_CUBIC)
    if p.dilate_px > 0:
        image = cv2.dilate(image, np.ones((p.dilate_px, p.dilate_px), np.uint8))
    return image


def _to_original_pixels(points: np.ndarray, p: DetectionPass) -> np.ndarray:
    """Pass-image pixels -> original pixels (undo the dilation's shift, then the zoom)."""
    # An even kernel's anchor (k // 2) is half a pixel off its centre: output(x) = D(x - 0.5).
    shift = 0.5 if p.dilate_px % 2 == 0 and p.dilate_px > 0 else 0.0
    # cv2.resize maps zoomed pixel centres x_z to (x_z + 0.5) / u - 0.5.
    return (points - shift + 0.5) / p.upsample - 0.5


def _undo_erosion(quads: np.ndarray, p: DetectionPass) -> np.ndarray:
    """(N, 4, 2) black quads found on a pass's dilated image, each side moved back out.

    The grey dilation by a centred k x k square moves each black edge inward by the window's
    half-width, (k - 1) / 2 px: libapriltag's quads are that much too small on every side
    (median corner error 0.78 px with k = 2 and 1.6 px with k = 3 on the 30-degree render of
    tests/test_apriltag.py -k seeds_undo -s; 0.10 and 0.23 px after this).  The template fit
    then starts close and needs fewer iterations.
    """
    reach = 0.5 * (p.dilate_px - 1)
    if reach <= 0 or not len(quads):
        return quads
    edge = np.roll(quads, -1, axis=1) - quads                             # side k: corner k -> k+1
    normal = np.stack([edge[..., 1], -edge[..., 0]], axis=-1)
    normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)
    outward = np.sign(np.sum((quads - quads.mean(axis=1, keepdims=True)) * normal, axis=-1))
    normal *= outward[..., None]
    offset = np.sum(quads * normal, axis=-1) + reach                      # side k: n . x = offset
    # Corner k is where sides k - 1 and k meet (Cramer's rule; a corner between parallel sides,
    # which no convex quad has, stays where it was).
    (a, b), (c, d) = np.moveaxis(np.roll(normal, 1, axis=1), -1, 0), np.moveaxis(normal, -1, 0)
    e, f = np.roll(offset, 1, axis=1), offset
    det = a * d - b * c
    safe = np.abs(det) > 1e-9
    det = np.where(safe, det, 1.0)
    grown = np.stack([(e * d - b * f) / det, (a * f - e * c) / det], axis=-1)
    return np.where(safe[..., None], grown, quads)


def run_pass(grey: np.ndarray, p: DetectionPass, options: AprilTagOptions) -> TagDetections:
    ids, hamming, margin, corners, _, _ = _native_detector(options, p.decimate).detect(
        _preprocess(grey, p))
    keep = margin >= options.min_decision_margin
    n = int(keep.sum())
    return TagDetections(ids[keep].astype(int),
                         _to_original_pixels(_undo_erosion(corners[keep], p), p),
                         hamming[keep].astype(int), margin[keep].astype(float),
                         np.zeros(n, bool), unknown_covariance(n), np.full(n, np.nan))


def concatenate_detections(parts: Sequence[TagDetections]) -> TagDetections:
    if not parts:
        return empty_detections()
    return TagDetections(*(np.concatenate([getattr(d, f) for d in parts])
                           for f in TagDetections._fields))


def select_detections(d: TagDetections, index: np.ndarray) -> TagDetections:
    return TagDetections(*(getattr(d, f)[index] for f in TagDetections._fields))


def merge_by_id(d: TagDetections) -> TagDetections:
    """One detection per id: the best decision margin among those at the same place.

    An id seen at two places (farther apart than half the tag's side) is dropped entirely:
    it is a false or duplicated decode, and a calibration must not get it.
    """
    unique, counts = np.unique(d.ids, return_counts=True)
    keep = list(np.flatnonzero(np.isin(d.ids, unique[counts == 1])))   # the usual case
    for tag_id in unique[counts > 1]:
        rows = np.flatnonzero(d.ids == tag_id)
        centres = d.corners[rows].mean(axis=1)
        side = np.linalg.norm(d.corners[rows, 1] - d.corners[rows, 0], axis=-1).min()
        spread = np.linalg.norm(centres - centres[0], axis=-1).max()
        if spread <= 0.5 * side:
            keep.append(rows[np.argmax(d.decision_margin[rows])])
    keep = np.array(keep, int)
    return select_detections(d, keep[np.argsort(d.ids[keep], kind="stable")])   # sorted by id
