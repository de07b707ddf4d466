"""AprilTag and AprilGrid detection: libapriltag 3.3 + whole-tag sub-pixel refinement.

Pipeline of `detect_tags` (and `detect_aprilgrid`, which adds step 4):
  1. libapriltag (rigcal.targets._apriltag, GIL released) finds and decodes quads, on one or
     more preprocessed copies of the image (`DetectionPass`).  Kalibr's AprilGrid prints a
     small black square at each gap crossing whose corners touch the four tags' corners; the
     touching blacks merge into one connected component and libapriltag's quad fit then fails.
     A grey-level dilation (bright regions grow by a pixel or two) cuts those contacts; the
     2-bit black border and the bit cells survive it.  Passes are merged by tag id.
  2. Corner refinement on the *original* image, by default `refine_tags_by_template` (native,
     GIL released): the tag's whole printed pattern (its decoded or predicted code, the black
     border and, on an AprilGrid, the gap, Kalibr's corner squares and the neighbours'
     borders) warped by a homography, integrated over each pixel, blurred by a Gaussian,
     between fitted black and white levels with a shading gradient, is fitted to the raw grey
     levels of every pixel of the tag and its surround (Levenberg-Marquardt, Huber-weighted).
     The corners are the homography's images of the black square's corners, with a 2x2
     covariance each.  Every bit edge informs the corners, and the data bits beside the border
     are part of the model rather than a bias.  The fitted tag must show its own code
     (`code_correlation`), which drops libapriltag's rare false decodes.  The per-side
     blurred-step fits (`refine_tag_edges`) remain as refine="edges".
  3. `assemble_aprilgrid`: tag ids -> point ids 4*tag_id + k and 3-D corners.
  4. `complete_aprilgrid`: grid tags libapriltag missed, predicted from decoded neighbours,
     fitted the same way and kept only if they show their code; further libapriltag passes
     run one at a time while tags that should be in view are still missing.

Pixels: (0, 0) is the centre of the top-left pixel (libapriltag's half-pixel offset is removed
in the native module).  Corner order k = 0..3 is libapriltag's: bottom-left, bottom-right,
top-right, top-left of the upright printed tag, which is Kalibr's AprilGrid corner order.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple, Sequence

import cv2
import numpy as np

from rigcal.targets import _apriltag

# 2: grid completion; 3: blurred-step edge fits, staged passes; 4: Gaussian pixel model
# above 0.5 px blur, coarse first-iteration stop, one blur per tag; 5: whole-tag template fit,
# corner covariances (cached detections are redone); 6: seeds undo the pass's dilation, Huber
# weights from the second iteration, 3e-3 px stop; 7: first pass decimated by 3, the completion
# predicts every missing tag at once from the image's blur, decoded tags' fits may move half a
# side, a small final step is taken unchecked
DETECTOR_VERSION = "7"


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
# Chosen on ../shared/data/aprilgrid-images and the renders of rig/bench_tags.py: one
# decimated pass (libapriltag's cost) finds enough seeds for the grid completion in most
# views (one decoded tag is enough to predict its neighbours).  Decimated by 3 it is cheaper
# than decimated by 2 and finds fewer seeds, but the same tags in the end, on the renders
# (rigcal.bench tags) and the real frames (tests/test_apriltag.py -k real).  The others run one
# at a time, cheapest first, only while tags are still missing.  A 3 px dilation or none at all finds
# seeds where the 2 px one erodes thin, steeply foreshortened 1-bit borders (with them every
# tag of rig/bench_tags.py's 1-bit renders is found, 432 of 432; without, one 60-degree,
# 1.5 px-blur render had no seed and 395 were found); the full-resolution and zoomed passes
# help small tags (top.png, top_right.png).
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


def _unknown_covariance(n: int) -> np.ndarray:
    return np.full((n, 4, 2, 2), np.nan)


def _empty_detections() -> TagDetections:
    return TagDetections(np.zeros(0, int), np.zeros((0, 4, 2)), np.zeros(0, int), np.zeros(0),
                         np.zeros(0, bool), _unknown_covariance(0), np.zeros(0))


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


def _validate_options(options: AprilTagOptions) -> None:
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
    half-width, (k - 1) / 2 px: libapriltag's quads are that much too small on every side (median corner error 0.78 px with k = 2 and 1.6 px with k = 3 on the 30-degree render
    of tests/test_apriltag.py -k seeds_undo -s; 0.10 and 0.23 px after this).  The template fit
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


def _run_pass(grey: np.ndarray, p: DetectionPass, options: AprilTagOptions) -> TagDetections:
    ids, hamming, margin, corners, _, _ = _native_detector(options, p.decimate).detect(
        _preprocess(grey, p))
    keep = margin >= options.min_decision_margin
    n = int(keep.sum())
    return TagDetections(ids[keep].astype(int),
                         _to_original_pixels(_undo_erosion(corners[keep], p), p),
                         hamming[keep].astype(int), margin[keep].astype(float),
                         np.zeros(n, bool), _unknown_covariance(n), np.full(n, np.nan))


def _concatenate(parts: Sequence[TagDetections]) -> TagDetections:
    if not parts:
        return _empty_detections()
    return TagDetections(*(np.concatenate([getattr(d, f) for d in parts])
                           for f in TagDetections._fields))


def _select(d: TagDetections, index: np.ndarray) -> TagDetections:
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
    return _select(d, keep[np.argsort(d.ids[keep], kind="stable")])   # sorted by id


# ---------------------------------------------------------------- sub-pixel refinement

def _bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of image (H, W) at pixel coordinates x, y (any same shape); NaN outside."""
    h, w = image.shape
    inside = (x >= 0) & (y >= 0) & (x <= w - 1) & (y <= h - 1)
    xc, yc = np.clip(x, 0, w - 1.001), np.clip(y, 0, h - 1.001)
    x0, y0 = xc.astype(np.int32), yc.astype(np.int32)   # floor: both are >= 0
    fx, fy = xc - x0, yc - y0
    flat = image.ravel()
    index = y0 * w + x0
    top = flat[index] * (1 - fx) + flat[index + 1] * fx
    bottom = flat[index + w] * (1 - fx) + flat[index + w + 1] * fx
    return np.where(inside, top * (1 - fy) + bottom * fy, np.nan)


@dataclasses.dataclass(frozen=True)
class EdgeBand:
    """Which pixels each side's blurred-step fit uses, in bit cells of the tag.

    inner_border_fraction  reach inside the black square, as a fraction of the black border's
                           width (the data bits beyond it are not part of the step model)
    outer_cells            reach into the white surround (a plain tag's white ring is 1 cell,
                           printed with more paper around it; an AprilGrid's gap is 0.3 x 10
                           = 3 cells): 1.2 cells reach the white level under 1.5 px blur on
                           12 px tags (35 instead of 32 of 36 tags at 60 deg in
                           tests/test_apriltag.py)
    end_fraction           length left out at each end of a side: the neighbouring side's
                           blur and Kalibr's corner squares, which touch the tag's corners
    min_reach_px, max_reach_px  clamps of both reaches (pixels)
    """

    inner_border_fraction: float = 0.5
    outer_cells: float = 1.2
    end_fraction: float = 0.12
    min_reach_px: float = 1.0
    max_reach_px: float = 10.0


EDGE_BAND = EdgeBand()
MAX_PROFILE_REACH_PX = EDGE_BAND.max_reach_px   # completion keeps predicted tags this far inside


def _clockwise(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(quads made clockwise on screen (y down), flipped (N,) bool) of corners (N, 4, 2)."""
    area = 0.5 * np.sum(corners[:, :, 0] * np.roll(corners[:, :, 1], -1, 1)
                        - np.roll(corners[:, :, 0], -1, 1) * corners[:, :, 1], axis=1)
    flip = area < 0
    return np.where(flip[:, None, None], corners[:, ::-1], corners), flip


def _side_bands(quads: np.ndarray, *, black_border_bits: int, cells_across: int,
                band: EdgeBand) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(inner, outer, end_margin), each (N, 4) pixels, of side k = corner k -> k+1 of quads
    (N, 4, 2).  A side's cell size across it is its two neighbouring sides' mean length over
    cells_across: under a steep tilt the cells are much thinner one way than the other."""
    side = np.linalg.norm(np.roll(quads, -1, axis=1) - quads, axis=-1)
    cell_across = 0.5 * (np.roll(side, 1, axis=1) + np.roll(side, -1, axis=1)) / cells_across
    clamp = functools.partial(np.clip, a_min=band.min_reach_px, a_max=band.max_reach_px)
    inner = clamp(band.inner_border_fraction * black_border_bits * cell_across)
    outer = clamp(band.outer_cells * cell_across)
    return inner, outer, np.maximum(band.end_fraction * side, 1.0)


class EdgeRefinement(NamedTuple):
    """Per-tag result of refine_corners_by_edges (N tags).

    corners   (N, 4, 2) refined corners (the input corners where not ok)
    ok        (N,) bool: every side's fit succeeded and no corner moved > max_shift_px
    sigma     (N, 4) fitted blur of side k beyond the pixel footprint (px)
    contrast  (N, 4) white - black of side k (grey levels)
    rms       (N, 4) robustly weighted residual RMS of side k (grey levels)
    """

    corners: np.ndarray
    ok: np.ndarray
    sigma: np.ndarray
    contrast: np.ndarray
    rms: np.ndarray


def refine_tag_edges(image: np.ndarray, corners: np.ndarray, *, black_border_bits: int,
                     cells_across: int, initial_error_px: float = 1.5, iterations: int = 2,
                     max_shift_px: float = 5.0, band: EdgeBand = EDGE_BAND,
                     shared_blur: bool = True) -> EdgeRefinement:
    """Sub-pixel tag corners from blurred-step fits to the pixels along the four sides.

    image (H, W) grey; corners (N, 4, 2) initial corners of the black squares (any consistent
    winding).  cells_across: bit cells across the black square (8 for tag36h11, 10 with a
    2-bit border).  Each side's pixels are fitted (native, GIL released) with a straight
    step between black and white levels, blurred by a Gaussian and integrated over the square
    pixel (targets/native/apriltag_refine.cc): no interpolation, hence no sub-pixel phase
    bias, and the maximum-likelihood line under Gaussian noise (Huber-weighted against
    stray structure).  Corners are the intersections of adjacent sides' lines; the first of
    `iterations` widens the band by initial_error_px.  shared_blur: the last iteration fits
    the four sides jointly with one blur (the optics'), each with its own line and levels;
    False fits every side alone (sigma (N, 4) then differs per side).
    """
    corners = np.asarray(corners, float)
    if corners.ndim != 3 or corners.shape[1:] != (4, 2):
        raise ValueError(f"corners must have shape (N, 4, 2), got {corners.shape}")
    n = corners.shape[0]
    if n == 0:
        return EdgeRefinement(corners.copy(), np.zeros(0, bool), *(np.zeros((0, 4)),) * 3)
    quads, flip = _clockwise(corners)
    inner, outer, ends = _side_bands(quads, black_border_bits=black_border_bits,
                                     cells_across=cells_across, band=band)
    refined, ok, sigma, contrast, rms = _apriltag.refine_quads_by_edge_model(
        as_grey_u8(image), quads, inner, outer, ends, float(initial_error_px), int(iterations),
        joint=bool(shared_blur))
    # Back to the caller's winding: corner k of a flipped quad was corner 3 - k, and side k
    # of the clockwise quad is side 2 - k (mod 4) of the caller's.
    refined = np.where(flip[:, None, None], refined[:, ::-1], refined)
    unflip = np.array([2, 1, 0, 3])
    per_side = [np.where(flip[:, None], v[:, unflip], v) for v in (sigma, contrast, rms)]
    shift = np.linalg.norm(refined - corners, axis=-1).max(axis=1)
    ok = ok & np.all(np.isfinite(refined), axis=(1, 2)) & (shift <= max_shift_px)
    return EdgeRefinement(np.where(ok[:, None, None], refined, corners), ok, *per_side)


def refine_corners_by_edges(image: np.ndarray, corners: np.ndarray, *, black_border_bits: int,
                            cells_across: int, initial_error_px: float = 1.5,
                            iterations: int = 2, max_shift_px: float = 5.0):
    """refine_tag_edges' (corners (N, 4, 2), ok (N,)) only (the refiners' common signature)."""
    result = refine_tag_edges(image, corners, black_border_bits=black_border_bits,
                              cells_across=cells_across, initial_error_px=initial_error_px,
                              iterations=iterations, max_shift_px=max_shift_px)
    return result.corners, result.ok


def refine_corners_by_cornersubpix(image: np.ndarray, corners: np.ndarray, *,
                                   cells_across: int, black_border_bits: int,
                                   max_shift_px: float = 3.0):
    """cv2.cornerSubPix with a window of ~0.8 border width (the comparison method).

    Same arguments and result as refine_corners_by_edges.
    """
    corners = np.asarray(corners, float)
    if corners.shape[0] == 0:
        return corners.copy(), np.zeros(0, bool)
    side = np.linalg.norm(np.roll(corners, -1, axis=1) - corners, axis=-1).mean(axis=1)
    out = corners.copy()
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 1e-3)
    grey = np.asarray(image, np.uint8)
    for i, quad in enumerate(corners):
        half = int(np.clip(round(0.8 * black_border_bits * side[i] / cells_across), 2, 10))
        pts = quad.astype(np.float32).reshape(-1, 1, 2).copy()
        cv2.cornerSubPix(grey, pts, (half, half), (-1, -1), criteria)
        out[i] = pts.reshape(4, 2)
    shift = np.linalg.norm(out - corners, axis=-1).max(axis=1)
    ok = shift <= max_shift_px
    return np.where(ok[:, None, None], out, corners), ok


# ---------------------------------------------------------------- whole-tag template fit

class TagLayout(NamedTuple):
    """The printed pattern around each tag, the model of refine_tags_by_template.

    bounds   (B,) cell-interval boundaries in tag cells, the same on both axes (the black
             square is [0, C]^2; u right and v down on the upright printed tag)
    values   (T, B + 1, B + 1) float32 albedo (0 black .. 1 white) of interval pair [v][u]
             around tag id t; the first and last intervals run to infinity
    margin   cells of surround fitted beyond the black square on each side
    cells    C, bit cells across the black square
    """

    bounds: np.ndarray
    values: np.ndarray
    margin: float
    cells: int


# A plain tag's print: its white ring (1 cell) is part of the design, beyond it nothing is known.
PLAIN_TAG_MARGIN_CELLS = 1.0
# An AprilGrid's tags: half the gap (the other half belongs to the neighbour's fit), at most 2
# cells (the blur's reach; more surround adds pixels but no information).
GRID_MARGIN_GAP_FRACTION = 0.5
GRID_MAX_MARGIN_CELLS = 2.0


@functools.lru_cache(maxsize=8)
def _all_codes(family: str, black_border_bits: int) -> np.ndarray:
    """(codes, C, C) float32 cells of every tag of the family (1 white), row 0 at the top."""
    n = _apriltag.num_codes(family)
    return np.stack([_apriltag.tag_image(family, black_border_bits, t)[1:-1, 1:-1]
                     for t in range(n)]).astype(np.float32) / 255.0


@functools.lru_cache(maxsize=8)
def plain_tag_layout(family: str, black_border_bits: int) -> TagLayout:
    """Every code of the family alone on white paper (values indexed by tag id; cached:
    padding tag36h11's 587 codes took a noticeable share of a small image's detection)."""
    codes = _all_codes(family, black_border_bits)
    cells = codes.shape[1]
    values = np.pad(codes, ((0, 0), (1, 1), (1, 1)), constant_values=1.0)
    bounds = np.arange(cells + 1.0)
    values.setflags(write=False), bounds.setflags(write=False)     # shared by the cache
    return TagLayout(bounds, values, PLAIN_TAG_MARGIN_CELLS, cells)


def aprilgrid_layout(tag_corners: np.ndarray, *, family: str, black_border_bits: int,
                     corner_squares: bool = True) -> TagLayout | None:
    """The grid around each of its tags (values indexed by tag id), None if not planar.

    tag_corners (T, 4, 3) as for detect_aprilgrid.  Each tag's surround is painted from the
    grid itself: the gap, Kalibr's corner squares (squares of the gap's side at every tag
    corner, if corner_squares) and the neighbours' black borders.
    """
    tag_corners = np.asarray(tag_corners, float)
    return _aprilgrid_layout(tag_corners.tobytes(), tag_corners.shape, family,
                             black_border_bits, bool(corner_squares))


@functools.lru_cache(maxsize=8)
def _aprilgrid_layout(key: bytes, shape, family: str, black_border_bits: int,
                      corner_squares: bool) -> TagLayout | None:
    board = _board_plane(np.frombuffer(key).reshape(shape))
    if board is None:
        return None
    codes = _all_codes(family, black_border_bits)[:len(board)]
    cells = codes.shape[1]
    # Tag t's frame: top-left corner (libapriltag corner 3), one cell along u and along v.
    origin = board[:, 3]
    axes = np.stack([board[:, 2] - board[:, 3], board[:, 0] - board[:, 3]], axis=-1) / cells
    cell = np.linalg.norm(axes[:, :, 0], axis=1).mean()
    gap = _gap_cells(board, cells, cell)
    b = black_border_bits
    bounds = (np.concatenate([[-gap - b, -gap], np.arange(cells + 1.0), [cells + gap, cells + gap + b]])
              if np.isfinite(gap) else np.arange(cells + 1.0))
    mids = np.concatenate([[bounds[0] - 0.5], 0.5 * (bounds[1:] + bounds[:-1]), [bounds[-1] + 0.5]])
    u, v = np.meshgrid(mids, mids)                                    # [v][u]
    samples = origin[:, None, None] + u[None, ..., None] * axes[:, None, None, :, 0] \
        + v[None, ..., None] * axes[:, None, None, :, 1]                # (T, I, I, 2) board
    values = _paint_grid(samples.reshape(-1, 2), origin, axes, codes, gap, corner_squares)
    margin = min(GRID_MARGIN_GAP_FRACTION * gap, GRID_MAX_MARGIN_CELLS) if np.isfinite(gap) \
        else PLAIN_TAG_MARGIN_CELLS
    return TagLayout(bounds, values.reshape(len(board), len(mids), len(mids)).astype(np.float32),
                     float(margin), cells)


def _grid_pitch(board: np.ndarray) -> float:
    """Distance between neighbouring tags' centres on the board (T, 4, 2); a tag's side if
    the grid has one tag."""
    if len(board) < 2:
        return float(np.linalg.norm(board[:, 1] - board[:, 0], axis=1).mean())
    centres = board.mean(axis=1)
    spacing = np.linalg.norm(centres[:, None] - centres[None], axis=2)
    np.fill_diagonal(spacing, np.inf)
    return float(spacing.min())


def _gap_cells(board: np.ndarray, cells: int, cell: float) -> float:
    """The white gap between neighbouring tags, in cells (inf for a single tag)."""
    gap = _grid_pitch(board) / cell - cells
    return gap if gap > 0 else np.inf


def _paint_grid(points: np.ndarray, origin: np.ndarray, axes: np.ndarray, codes: np.ndarray,
                gap: float, corner_squares: bool) -> np.ndarray:
    """Albedo (P,) of the grid at board points (P, 2): tag cells, corner squares, white."""
    cells = codes.shape[1]
    local = np.einsum("tij,ptj->pti", np.linalg.inv(axes), points[:, None] - origin[None])
    u, v = local[..., 0], local[..., 1]                               # (P, T) tag cells
    inside = (u >= 0) & (u < cells) & (v >= 0) & (v < cells)
    which = np.argmax(inside, axis=1)
    rows = np.arange(len(points))
    iu = np.clip(np.floor(u[rows, which]).astype(int), 0, cells - 1)
    iv = np.clip(np.floor(v[rows, which]).astype(int), 0, cells - 1)
    in_tag = inside.any(axis=1)
    value = np.where(in_tag, codes[which, iv, iu], 1.0)
    if corner_squares and np.isfinite(gap):
        beside_u = ((u >= -gap) & (u < 0)) | ((u >= cells) & (u < cells + gap))
        beside_v = ((v >= -gap) & (v < 0)) | ((v >= cells) & (v < cells + gap))
        value = np.where((beside_u & beside_v).any(axis=1) & ~in_tag, 0.0, value)
    return value


# The fitted tag's data cells correlate at least this much with its code (see
# GridCompletionOptions.min_code_correlation for why 0.6 separates tag36h11's codes).
MIN_CODE_CORRELATION = 0.6


class TemplateRefinement(NamedTuple):
    """Per-tag result of refine_tags_by_template (N tags).

    corners     (N, 4, 2) refined corners (the input corners where not ok)
    ok          (N,) bool: the fit converged, explains the image and moved no corner too far
                (max_shift_px, or max_shift_sides of the start's shortest side)
    sigma       (N,) fitted blur, px (the Gaussian's beyond the pixel's box)
    contrast    (N,) white - black, grey levels
    rms         (N,) robustly weighted residual RMS, grey levels
    explained   (N,) 1 - (robustly weighted residual sum of squares) / (the fitted pixels'
                grey-level sum of squares about their mean)
    covariance  (N, 4, 2, 2) px^2 of each corner (residual variance x (J^T W J)^-1)
    """

    corners: np.ndarray
    ok: np.ndarray
    sigma: np.ndarray
    contrast: np.ndarray
    rms: np.ndarray
    explained: np.ndarray
    covariance: np.ndarray


# The fitted surround reaches this many blur sigmas (at least 1 px) plus a pixel beyond the
# black square, at least MIN_MARGIN_CELLS and at most the layout's margin.
EDGE_REACH_SIGMAS = 3.0
MIN_MARGIN_CELLS = 0.5
# A gross-failure check, not the code check (that is code_correlation's): a tag's own code
# explains 0.999 of a clean render's grey-level variance and another code 0.42
# (tests/test_tag_template.py -k wrong_code -s), more with a 2-bit border, which alone explains
# much; a fit that slid off the tag or diverged explains little.  Low contrast and strong noise
# lower the right code's figure too, so the threshold stays far below 1.
MIN_EXPLAINED_VARIANCE = 0.6
# A decoded tag's corners may move max_shift_px or this fraction of the quad's shortest side,
# whichever is larger: a libapriltag quad merged with one of Kalibr's corner squares (0.3 of a
# tag's side across) starts that far off, and its fit converges (on one 60-degree, 1-bit
# render of rig/bench_tags.py two such seeds were the only ones, and rejecting them cost two
# more libapriltag passes).  The tag's id was decoded there, so the fit cannot slide onto
# another tag's place and keep its code.  Predicted tags keep max_shift_px: a wrong layout
# predicts a tag off its place, and a fit sliding there would hide the wrong layout
# (test_completion_without_seeds_or_on_a_blank_image_adds_nothing).
SEED_MAX_SHIFT_SIDES = 0.5
# From the first Huber-weighted iteration on, a Levenberg-Marquardt step moving no corner more
# than this (px) is taken without the evaluation that would check it, and ends the fit: close
# to the minimum the Gauss-Newton model is accurate, and the check costs a whole iteration (most
# fits end one evaluation sooner).  Against checking every step the corners move by a small
# fraction of their noise and the covariance hardly at all (tests/test_tag_template.py -k
# unchecked -s: 0.006 px at most, noise 0.017 px), and the renders' RMS of rigcal.bench tags
# is unchanged.
UNCHECKED_STEP_PX = 0.05


def refine_tags_by_template(image: np.ndarray, corners: np.ndarray, ids: np.ndarray,
                            layout: TagLayout, *, initial_sigma_px: float = 1.0,
                            max_iterations: int = 10, max_shift_px: float = 5.0,
                            max_shift_sides: float = 0.0,
                            min_explained: float = MIN_EXPLAINED_VARIANCE,
                            unchecked_step_px: float = UNCHECKED_STEP_PX,
                            threads: int = 1) -> TemplateRefinement:
    """Sub-pixel tag corners from a fit of each tag's whole printed pattern to its pixels.

    image (H, W) grey; corners (N, 4, 2) initial corners (libapriltag order); ids (N,) the tags'
    ids in layout.  The model (targets/native/tag_template_fit.cc): the layout's pattern warped
    by a homography, integrated over each pixel, blurred by a Gaussian, between a black and a
    white level with a linear shading gradient; fitted by Levenberg-Marquardt on the raw grey
    levels of every pixel of the tag and `layout.margin` cells of its surround.  A corner may
    move max_shift_px, or max_shift_sides of the start's shortest side if that is more;
    unchecked_step_px: see UNCHECKED_STEP_PX (0 checks every step).  threads: tags fitted in
    parallel (native threads, GIL released).
    """
    corners = np.asarray(corners, float)
    if corners.ndim != 3 or corners.shape[1:] != (4, 2):
        raise ValueError(f"corners must have shape (N, 4, 2), got {corners.shape}")
    ids = np.asarray(ids, int)
    if ids.shape != (len(corners),) or (len(ids) and (ids.min() < 0 or ids.max() >= len(layout.values))):
        raise ValueError(f"ids must be (N,) = ({len(corners)},) tag ids below {len(layout.values)}")
    n = len(corners)
    # Surround beyond the blurred edge's reach adds pixels, not information.
    side_px = np.linalg.norm(np.roll(corners, -1, axis=1) - corners, axis=-1).min(axis=1) \
        if n else np.zeros(0)
    cell_px = side_px / layout.cells
    margin = np.clip((EDGE_REACH_SIGMAS * max(initial_sigma_px, 1.0) + 1.0) / np.maximum(cell_px, 1e-6),
                     MIN_MARGIN_CELLS, layout.margin)
    region = np.stack([-margin, layout.cells + margin], axis=-1)
    fitted, ok, sigma, contrast, rms, explained, covariance, _ = _apriltag.fit_tag_templates(
        as_grey_u8(image), corners, _UNIT_SQUARE_CORNERS * layout.cells, layout.bounds,
        layout.values[ids], region, initial_sigma=float(initial_sigma_px),
        max_iterations=int(max_iterations), unchecked_step_px=float(unchecked_step_px),
        threads=int(threads))
    shift = np.linalg.norm(fitted - corners, axis=-1).max(axis=1) if n else np.zeros(0)
    ok = ok & np.all(np.isfinite(fitted), axis=(1, 2)) \
        & (shift <= np.maximum(max_shift_px, max_shift_sides * side_px)) \
        & (explained >= min_explained)
    blocks = covariance.reshape(n, 4, 2, 4, 2)[:, np.arange(4), :, np.arange(4), :]  # (4, N, 2, 2)
    blocks = np.moveaxis(blocks, 0, 1)
    return TemplateRefinement(np.where(ok[:, None, None], fitted, corners), ok, sigma, contrast,
                              rms, explained, np.where(ok[:, None, None, None], blocks, np.nan))


def _refine_by_template(grey: np.ndarray, d: TagDetections, options: AprilTagOptions,
                        layout: TagLayout | None, **fit) -> TagDetections:
    """d with template-refined corners; tags off `layout` (or all, if None) as plain tags."""
    plain = plain_tag_layout(options.family, options.black_border_bits)
    on_layout = d.ids < len(layout.values) if layout is not None else np.zeros(len(d.ids), bool)
    corners, refined = d.corners.copy(), np.zeros(len(d.ids), bool)
    covariance, sigma = _unknown_covariance(len(d.ids)), np.full(len(d.ids), np.nan)
    for rows, lay in ((np.flatnonzero(on_layout), layout), (np.flatnonzero(~on_layout), plain)):
        if len(rows) == 0:
            continue
        r = refine_tags_by_template(grey, d.corners[rows], d.ids[rows], lay,
                                    max_shift_sides=SEED_MAX_SHIFT_SIDES,
                                    threads=options.nthreads, **fit)
        corners[rows], refined[rows], covariance[rows], sigma[rows] = \
            r.corners, r.ok, r.covariance, r.sigma
    # libapriltag's rare false decodes (1-bit borders, max_hamming 1) fit a pattern that is not
    # there: the fitted tag's cells must show its code, as for the completion's predictions.
    verified = code_correlation(grey, corners, _tag_patterns(options, d.ids),
                                black_border_bits=options.black_border_bits)
    refined &= verified >= MIN_CODE_CORRELATION
    return d._replace(corners=corners, refined=refined,
                      covariance=np.where(refined[:, None, None, None], covariance, np.nan),
                      blur_sigma=np.where(refined, sigma, np.nan))


def _refine(grey: np.ndarray, d: TagDetections, options: AprilTagOptions,
            layout: TagLayout | None = None) -> TagDetections:
    if options.refine == "none" or len(d.ids) == 0:
        return d
    if options.refine == "template":
        return _refine_by_template(grey, d, options, layout)
    cells = _apriltag.tag_image(options.family, options.black_border_bits, 0).shape[0] - 2
    refiner = {"edges": refine_corners_by_edges,
               "cornersubpix": refine_corners_by_cornersubpix}[options.refine]
    corners, ok = refiner(grey, d.corners, black_border_bits=options.black_border_bits,
                          cells_across=cells)
    return d._replace(corners=corners, refined=ok)


def detect_tags(image: np.ndarray, *, options: AprilTagOptions = AprilTagOptions()
                ) -> TagDetections:
    """AprilTags in one image.

    image (H, W) or (H, W, 3) uint8/uint16.  Returns TagDetections sorted by id, one per id.
    """
    _validate_options(options)
    grey = as_grey_u8(image)
    return _detect_with_passes(grey, options.passes, options)


def _detect_with_passes(grey: np.ndarray, passes: Sequence[DetectionPass],
                        options: AprilTagOptions, layout: TagLayout | None = None
                        ) -> TagDetections:
    """Detections of `passes`, merged by id, refined (the template fit uses `layout` for the
    ids it has, plain tags for the others)."""
    found = _concatenate([_run_pass(grey, p, options) for p in passes])
    return _refine(grey, merge_by_id(found), options, layout)


# ---------------------------------------------------------------- AprilGrid assembly

class GridPoints(NamedTuple):
    """Target points seen in one image (M points).

    ids        (M,) point ids, 4 * tag_id + corner
    pixels     (M, 2)
    points     (M, 3) target-frame coordinates (metres)
    """

    ids: np.ndarray
    pixels: np.ndarray
    points: np.ndarray


def assemble_aprilgrid(tags: TagDetections, tag_corners: np.ndarray) -> GridPoints:
    """Tag detections -> grid points, for a grid whose tag t has 3-D corners tag_corners[t].

    tag_corners (T, 4, 3): corner k of tag t in the target frame, k in libapriltag/Kalibr order.
    Tags with ids >= T (not on this grid) are ignored, so partial and mixed views work.
    """
    tag_corners = np.asarray(tag_corners, float)
    if tag_corners.ndim != 3 or tag_corners.shape[1:] != (4, 3):
        raise ValueError(f"tag_corners must have shape (T, 4, 3), got {tag_corners.shape}")
    on_grid = tags.ids < tag_corners.shape[0]
    ids = tags.ids[on_grid]
    point_ids = (4 * ids[:, None] + np.arange(4)[None, :]).reshape(-1)
    return GridPoints(point_ids, tags.corners[on_grid].reshape(-1, 2),
                      tag_corners[ids].reshape(-1, 3))


def kalibr_aprilgrid_corners(*, rows: int, cols: int, tag_size: float,
                             tag_spacing: float) -> np.ndarray:
    """(rows*cols, 4, 3) corners of Kalibr's AprilGrid (metres, z = 0).

    Kalibr's convention: tag id = row * cols + col, row 0 at the bottom; tag id 0's corner 0
    (bottom-left) is the origin, x to the right, y up; gap = tag_spacing * tag_size.
    A private stand-in for rigcal.targets.spec's AprilGrid until the two are reconciled.
    """
    pitch = tag_size * (1.0 + tag_spacing)
    row, col = np.divmod(np.arange(rows * cols), cols)
    origin = np.stack([col * pitch, row * pitch, np.zeros_like(col, float)], axis=-1)
    unit = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float) * tag_size
    return origin[:, None, :] + unit[None, :, :]


# ---------------------------------------------------------------- AprilGrid completion

@dataclasses.dataclass(frozen=True)
class GridCompletionOptions:
    """Finding the grid's tags that libapriltag missed, from the ones it decoded.

    Kalibr's corner squares touch the tags' corners; under blur and tilt their black regions
    merge with the tag borders and libapriltag fits no quad there, although the tag is in full
    view.  Each missing tag is predicted by a homography fitted to the nearest decoded tags
    (local, so lens distortion matters little), its corners are refined (the template fit, or
    the edge fits), and it is kept only if the image inside agrees with that tag's own code.
    A round predicts every missing tag within reach; the next retries those that failed, from
    the nearest tags found by then.

    neighbours            decoded tags whose corners fit the local homography
    reach_pitches         a tag is predicted only within this board distance (in pitches) of
                          a decoded or already completed tag.  Unbounded by default: on the
                          renders of rigcal.bench tags the far tags' predictions converge as
                          the neighbours' do (the same tags found, the same RMS) and one or two
                          rounds replace up to five with 1.6 pitches; the real aprilgrid-images
                          frames keep their counts
    min_side_px           predicted tags smaller than this are not tried
    min_code_correlation  Pearson correlation of the sampled data cells with the tag's code;
                          tag36h11 codes differ in >= 11 of 36 bits in every rotation, so
                          another code correlates <= 1 - 2*11/36 = 0.39, and random texture
                          ~0 +- 0.17: 0.6 accepts the right code only
    max_rounds            growth rounds
    """

    neighbours: int = 4
    reach_pitches: float = math.inf
    min_side_px: float = 6.0
    min_code_correlation: float = MIN_CODE_CORRELATION
    max_rounds: int = 12


# Unit square (u right, v down on the printed tag) at libapriltag's corner order
# bottom-left, bottom-right, top-right, top-left.
_UNIT_SQUARE_CORNERS = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], np.float32)


def _board_plane(tag_corners: np.ndarray) -> np.ndarray | None:
    """(T, 4, 2) in-plane board coordinates of a planar grid at z = const, else None."""
    z = tag_corners[..., 2]
    if np.ptp(z) > 1e-9 * max(1.0, np.abs(tag_corners).max()):
        return None
    return tag_corners[..., :2]


def fit_homographies(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """(N, 3, 3) least-squares homographies (DLT, Hartley-normalized) mapping src (N, P, 2) to
    dst (N, P, 2), P >= 4, all N at once; NaN where the points are degenerate."""
    def normalizer(points):
        centre = points.mean(axis=1)
        scale = np.sqrt(2) / np.maximum(np.linalg.norm(points - centre[:, None], axis=2)
                                        .mean(axis=1), 1e-12)
        T = np.zeros((len(points), 3, 3))
        T[:, 0, 0] = T[:, 1, 1] = scale
        T[:, :2, 2] = -scale[:, None] * centre
        T[:, 2, 2] = 1
        return T
    Ts, Td = normalizer(src), normalizer(dst)
    a, b = _apply_homographies(Ts, src), _apply_homographies(Td, dst)
    x, y = a[..., 0], a[..., 1]
    u, v = b[..., 0], b[..., 1]
    one, zero = np.ones_like(x), np.zeros_like(x)
    rows = np.concatenate([
        np.stack([x, y, one, zero, zero, zero, -u * x, -u * y, -u], axis=-1),
        np.stack([zero, zero, zero, x, y, one, -v * x, -v * y, -v], axis=-1)], axis=1)
    _, singular, vt = np.linalg.svd(rows, full_matrices=False)   # (N, 9) and (N, 9, 9)
    H = np.linalg.inv(Td) @ vt[:, -1].reshape(-1, 3, 3) @ Ts
    degenerate = singular[:, 7] <= 1e-9 * singular[:, 0]
    H[degenerate] = np.nan
    return H / H[:, 2:, 2:]


def unit_square_homographies(corners: np.ndarray) -> np.ndarray:
    """(N, 3, 3) homographies mapping the unit square's corners (u right, v down; in
    libapriltag's order (0, 1), (1, 1), (1, 0), (0, 0)) to corners (N, 4, 2).

    Heckbert's closed form (Fundamentals of Texture Mapping, 1989, sec. 2.2.3): no solve.
    """
    p00, p10, p11, p01 = corners[:, 3], corners[:, 2], corners[:, 1], corners[:, 0]
    total = p00 - p10 + p11 - p01
    d1, d2 = p10 - p11, p01 - p11
    det = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    g = (total[:, 0] * d2[:, 1] - total[:, 1] * d2[:, 0]) / det
    h = (d1[:, 0] * total[:, 1] - d1[:, 1] * total[:, 0]) / det
    H = np.empty((len(corners), 3, 3))
    H[:, :2, 0] = p10 - p00 + g[:, None] * p10
    H[:, :2, 1] = p01 - p00 + h[:, None] * p01
    H[:, :2, 2] = p00
    H[:, 2] = np.stack([g, h, np.ones_like(g)], axis=-1)
    return H


def _apply_homographies(H: np.ndarray, points: np.ndarray) -> np.ndarray:
    """points (N, P, 2) mapped by H (N, 3, 3)."""
    mapped = points @ H[:, :2, :2].transpose(0, 2, 1) + H[:, None, :2, 2]
    w = points @ H[:, 2, :2][:, :, None] + H[:, None, 2:, 2]
    return mapped / w


def _predict_corners(board: np.ndarray, known: np.ndarray, known_corners: np.ndarray,
                     targets: np.ndarray, neighbours: int) -> np.ndarray:
    """Image corners (len(targets), 4, 2) of tags `targets` from homographies fitted to the
    `neighbours` known tags nearest each (board (T, 4, 2); known ids (K,), corners (K, 4, 2))."""
    centres = board.mean(axis=1)
    distance = np.linalg.norm(centres[targets][:, None] - centres[known][None], axis=2)
    nearest = np.sort(np.argsort(distance, axis=1)[:, :neighbours], axis=1)  # (N, k) into known
    # Targets with the same nearest tags share their homography: from a few decoded tags, most
    # of the grid is predicted from a handful of sets.
    sets, which = np.unique(nearest, axis=0, return_inverse=True)
    src = board[known[sets]].reshape(len(sets), -1, 2)
    dst = known_corners[sets].reshape(len(sets), -1, 2)
    return _apply_homographies(fit_homographies(src, dst)[which.ravel()], board[targets])


@functools.lru_cache(maxsize=8)
def _data_cell_centres(cells: int, border: int) -> np.ndarray:
    """(M, 3) homogeneous unit-square coordinates (u right, v down) of the centres of the data
    cells of a tag `cells` across with a `border`-cell black border, row by row."""
    r, c = np.mgrid[border:cells - border, border:cells - border]
    return np.stack([(c.ravel() + 0.5) / cells, (r.ravel() + 0.5) / cells, np.ones(r.size)],
                    axis=-1)


def _ids_not_in(count: int, ids: np.ndarray) -> np.ndarray:
    """Sorted ids in [0, count) absent from ids (np.setdiff1d without its sort)."""
    absent = np.ones(count, bool)
    absent[ids[(ids >= 0) & (ids < count)]] = False
    return np.flatnonzero(absent)


def code_correlation(grey: np.ndarray, corners: np.ndarray, patterns: np.ndarray,
                     *, black_border_bits: int) -> np.ndarray:
    """Pearson correlation (N,) of the image at the data cells' centres with the expected code.

    grey (H, W) grey levels; corners (N, 4, 2) the black squares' corners (libapriltag order);
    patterns (N, C, C) expected cells (0 black, 1 white; row 0 at the tag's top).  NaN where a
    cell centre falls outside the image or the samples or the code are constant.
    """
    cells = patterns.shape[1]
    b = black_border_bits
    if len(corners) == 0:
        return np.zeros(0)
    # All tags' homographies, cell centres, samples and correlations at once.
    mapped = unit_square_homographies(np.asarray(corners, float)) \
        @ _data_cell_centres(cells, b).T                               # (N, 3, M)
    samples = _bilinear(grey, mapped[:, 0] / mapped[:, 2], mapped[:, 1] / mapped[:, 2])  # (N, M)
    code = patterns[:, b:cells - b, b:cells - b].reshape(len(corners), -1).astype(float)
    s0 = samples - samples.mean(axis=1, keepdims=True)
    c0 = code - code.mean(axis=1, keepdims=True)
    norm = np.sqrt(np.sum(s0 ** 2, axis=1) * np.sum(c0 ** 2, axis=1))
    valid = np.all(np.isfinite(samples), axis=1) & (norm > 0)
    out = np.full(len(corners), np.nan)
    out[valid] = np.sum(s0[valid] * c0[valid], axis=1) / norm[valid]
    return out


def _tag_patterns(options: AprilTagOptions, ids: np.ndarray) -> np.ndarray:
    """(N, C, C) expected cells of tags `ids`: 0 black, 1 white, without the white ring."""
    codes = _all_codes(options.family, options.black_border_bits)
    return codes[np.asarray(ids, int)]


def _inside(corners: np.ndarray, shape, margin: float) -> np.ndarray:
    h, w = shape
    x, y = corners[..., 0], corners[..., 1]
    return np.all((x >= margin) & (y >= margin) & (x <= w - 1 - margin) & (y <= h - 1 - margin)
                  & np.isfinite(x) & np.isfinite(y), axis=1)


# Predicted corners are up to ~2 px off: the edge fits start with wider bands, the template fit
# from the image's blur as the fits of its decoded tags found it (their median, within
# [PREDICTED_MIN_START_SIGMA_PX, PREDICTED_START_SIGMA_PX]), else from the widest.  Starting
# from the image's blur rather than 1.5 px saves iterations where the blur is small and finds
# the same tags with the same RMS on the renders of rigcal.bench tags and the real frames.
PREDICTED_START_SIGMA_PX = 1.5
PREDICTED_MIN_START_SIGMA_PX = 0.5
PREDICTED_START_ERROR_PX = 2.0


def _prediction_start_sigma(found: TagDetections) -> float:
    """The template fit's starting blur (px) for tags predicted from `found`."""
    known = found.blur_sigma[found.refined & np.isfinite(found.blur_sigma)]
    if not len(known):
        return PREDICTED_START_SIGMA_PX
    return float(np.clip(np.median(known), PREDICTED_MIN_START_SIGMA_PX, PREDICTED_START_SIGMA_PX))


# A predicted tag must lie this far inside the image (px).  The edge fits sample profiles up to
# MAX_PROFILE_REACH_PX beyond a side; the template fit uses whatever part of its surround is in
# the image, so a tag in view (IN_VIEW_MARGIN_PX, as tags_missing_in_view counts it) is tried
# (with the edge fits' margin, a tag a few px from the image's edge on a 30-degree render of
# rig/bench_tags.py was left to a second libapriltag pass).
IN_VIEW_MARGIN_PX = 1.0


def _predictions_fit_templates(options: AprilTagOptions, layout: TagLayout | None) -> bool:
    """Predicted grid tags are refined by the template fit (else by the edge fits)."""
    return options.refine == "template" and layout is not None


def _prediction_margin_px(options: AprilTagOptions, layout: TagLayout | None) -> float:
    return IN_VIEW_MARGIN_PX if _predictions_fit_templates(options, layout) else MAX_PROFILE_REACH_PX


def _refine_predicted(grey: np.ndarray, predicted: np.ndarray, ids: np.ndarray,
                      options: AprilTagOptions, layout: TagLayout | None, start_sigma_px: float
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(corners (N, 4, 2), ok (N,), covariance (N, 4, 2, 2), blur sigma (N,)) of grid tags
    predicted at `predicted` (N, 4, 2): the template fit of their own code (starting from a
    blur of start_sigma_px), or the edge fits."""
    if _predictions_fit_templates(options, layout):
        r = refine_tags_by_template(grey, predicted, ids, layout, initial_sigma_px=start_sigma_px,
                                    threads=options.nthreads)
        return r.corners, r.ok, r.covariance, r.sigma
    cells = _apriltag.tag_image(options.family, options.black_border_bits, 0).shape[0] - 2
    refined, ok = refine_corners_by_edges(grey, predicted,
                                          black_border_bits=options.black_border_bits,
                                          cells_across=cells,
                                          initial_error_px=PREDICTED_START_ERROR_PX)
    return refined, ok, _unknown_covariance(len(ids)), np.full(len(ids), np.nan)


def _completion_round(grey: np.ndarray, found: TagDetections, board: np.ndarray,
                      options: AprilTagOptions, completion: GridCompletionOptions,
                      layout: TagLayout | None) -> TagDetections:
    """Tags added next to `found` (their TagDetections; hamming -1, decision_margin 100 x the
    code correlation)."""
    centres = board.mean(axis=1)
    missing = _ids_not_in(len(board), found.ids)
    if len(missing) == 0 or len(found.ids) == 0:
        return _empty_detections()
    gap = np.linalg.norm(centres[missing][:, None] - centres[found.ids][None], axis=2).min(1)
    candidates = missing[gap <= completion.reach_pitches * _grid_pitch(board)]
    predicted = _predict_corners(board, found.ids, found.corners, candidates,
                                 completion.neighbours)
    side = np.linalg.norm(np.roll(predicted, -1, axis=1) - predicted, axis=-1).min(axis=1)
    usable = _inside(predicted, grey.shape, _prediction_margin_px(options, layout)) \
        & (side >= completion.min_side_px)
    candidates, predicted = candidates[usable], predicted[usable]
    if len(candidates) == 0:
        return _empty_detections()
    refined, ok, covariance, sigma = _refine_predicted(grey, predicted, candidates, options,
                                                       layout, _prediction_start_sigma(found))
    correlation = code_correlation(grey, refined,
                                   _tag_patterns(options, candidates),
                                   black_border_bits=options.black_border_bits)
    keep = ok & (correlation >= completion.min_code_correlation)
    n = int(keep.sum())
    return TagDetections(candidates[keep], refined[keep], np.full(n, -1), correlation[keep] * 100,
                         np.ones(n, bool), covariance[keep], sigma[keep])


def complete_aprilgrid(image: np.ndarray, found: TagDetections, tag_corners: np.ndarray, *,
                       options: AprilTagOptions = AprilTagOptions(),
                       completion: GridCompletionOptions = GridCompletionOptions(),
                       corner_squares: bool = True) -> TagDetections:
    """found plus the grid's tags predicted from it (see GridCompletionOptions), sorted by id.

    image (H, W[, 3]); found: detect_tags' result; tag_corners (T, 4, 3) the grid's tag corners
    (planar; a non-planar target is returned unchanged); corner_squares: the print has
    Kalibr's corner squares (the template fit's model of the surround).  Added tags have
    hamming -1 and decision_margin = 100 * their code correlation.
    """
    tag_corners = np.asarray(tag_corners, float)
    if tag_corners.ndim != 3 or tag_corners.shape[1:] != (4, 3):
        raise ValueError(f"tag_corners must have shape (T, 4, 3), got {tag_corners.shape}")
    board = _board_plane(tag_corners)
    # A tag whose refinement failed keeps libapriltag's corners, which are pixels off where a
    # corner square merged into its quad: leave it out, and let the prediction find it again.
    trusted = found.refined | (options.refine == "none")
    on_grid = _select(found, np.flatnonzero((found.ids < len(tag_corners)) & trusted))
    if board is None or len(on_grid.ids) == 0:
        return found
    grey = as_grey_u8(image)
    layout = aprilgrid_layout(tag_corners, family=options.family,
                              black_border_bits=options.black_border_bits,
                              corner_squares=corner_squares)
    current = on_grid
    for _ in range(completion.max_rounds):
        added = _completion_round(grey, current, board, options, completion, layout)
        if len(added.ids) == 0:
            break
        current = _concatenate([current, added])
    off_grid = _select(found, np.flatnonzero(found.ids >= len(tag_corners)))
    merged = _concatenate([current, off_grid])
    return _select(merged, np.argsort(merged.ids, kind="stable"))


MIN_IN_VIEW_SIDE_PX = 6.0   # a predicted tag smaller than this is not counted as missing


def tags_missing_in_view(found: TagDetections, tag_corners: np.ndarray, shape
                         ) -> np.ndarray:
    """Grid tags (ids (M,)) not in `found` whose image, predicted by one homography fitted
    to the found tags' corners, lies fully inside an image of `shape` (H, W).

    Used to decide whether further detection passes are worth their cost; lens distortion
    only makes the prediction coarse.  A non-planar grid or fewer than two found tags give
    every missing id (nothing can be predicted).
    """
    board = _board_plane(np.asarray(tag_corners, float))
    on_grid = _select(found, np.flatnonzero(found.ids < len(tag_corners)))
    missing = _ids_not_in(len(tag_corners), on_grid.ids)
    if board is None or len(on_grid.ids) < 2 or len(missing) == 0:
        return missing
    H, _ = cv2.findHomography(board[on_grid.ids].reshape(-1, 2),
                              on_grid.corners.reshape(-1, 2), cv2.RANSAC, 3.0)
    if H is None:
        return missing
    predicted = cv2.perspectiveTransform(board[missing].reshape(1, -1, 2), H).reshape(-1, 4, 2)
    side = np.linalg.norm(np.roll(predicted, -1, axis=1) - predicted, axis=-1).min(axis=1)
    return missing[_inside(predicted, shape, IN_VIEW_MARGIN_PX) & (side >= MIN_IN_VIEW_SIDE_PX)]


def detect_aprilgrid(image: np.ndarray, tag_corners: np.ndarray, *,
                     options: AprilTagOptions = AprilTagOptions(black_border_bits=2,
                                                                passes=APRILGRID_PASSES),
                     completion: GridCompletionOptions | None = GridCompletionOptions(),
                     corner_squares: bool = True) -> TagDetections:
    """Tags of one AprilGrid: libapriltag passes, sub-pixel refinement (options.refine; the
    template fit models the grid around each tag, with Kalibr's corner squares if
    corner_squares), complete_aprilgrid (None: no completion); the passes marked
    only_if_missing run one at a time, each followed by the completion, while
    tags_missing_in_view finds grid tags still missing (their new ids only are added).

    image (H, W[, 3]); tag_corners (T, 4, 3) tag t's corners in the target frame.
    """
    _validate_options(options)
    grey = as_grey_u8(image)
    first = [p for p in options.passes if not p.only_if_missing]
    later = [p for p in options.passes if p.only_if_missing]
    if not first:
        first, later = later, []

    layout = aprilgrid_layout(tag_corners, family=options.family,
                              black_border_bits=options.black_border_bits,
                              corner_squares=corner_squares)

    def completed(tags: TagDetections) -> TagDetections:
        if completion is None:
            return tags
        return complete_aprilgrid(grey, tags, tag_corners, options=options,
                                  completion=completion, corner_squares=corner_squares)

    result = completed(_detect_with_passes(grey, first, options, layout=layout))
    for p in later:
        if not len(tags_missing_in_view(result, tag_corners, grey.shape)):
            break
        raw = merge_by_id(_run_pass(grey, p, options))
        new = _select(raw, np.flatnonzero(~np.isin(raw.ids, result.ids)))   # found ones stay
        if len(new.ids):
            result = completed(_concatenate([result, _refine(grey, new, options, layout)]))
    return _select(result, np.argsort(result.ids, kind="stable"))
