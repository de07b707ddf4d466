"""Sub-pixel AprilTag corners: per-side blurred-step edge fits, cv2.cornerSubPix (the
comparison method), and the whole-tag template fit with its code check.

The template fit (`refine_tags_by_template`, native, GIL released) warps the tag's whole printed
pattern (its decoded or predicted code, the black border and, on an AprilGrid, the gap, Kalibr's
corner squares and the neighbours' borders: a `TagLayout`) by a homography, integrates it over
each pixel, blurs it by a Gaussian between fitted black and white levels with a shading
gradient, and fits it to the raw grey levels of every pixel of the tag and its surround
(Levenberg-Marquardt, Huber-weighted).  The corners are the homography's images of the black
square's corners, with a 2x2 covariance each.  Every bit edge informs the corners, and the data
bits beside the border are part of the model rather than a bias.  The fitted tag must show its
own code (`code_correlation`), which drops libapriltag's rare false decodes.  The per-side fits
(`refine_tag_edges`) remain as refine="edges".
"""
from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import cv2
import numpy as np

from rigcal.targets import _apriltag
from rigcal.targets.apriltag_passes import (AprilTagOptions, TagDetections, as_grey_u8,
                                            unknown_covariance)


# ---------------------------------------------------------------- per-side edge fits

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


@functools.lru_cache(maxsize=8)
def family_codes(family: str, black_border_bits: int) -> np.ndarray:
    """(codes, C, C) float32 cells of every tag of the family (1 white), row 0 at the top."""
    n = _apriltag.num_codes(family)
    return np.stack([_apriltag.tag_image(family, black_border_bits, t)[1:-1, 1:-1]
                     for t in range(n)]).astype(np.float32) / 255.0


@functools.lru_cache(maxsize=8)
def plain_tag_layout(family: str, black_border_bits: int) -> TagLayout:
    """Every code of the family alone on white paper (values indexed by tag id; cached:
    padding tag36h11's 587 codes took a noticeable share of a small image's detection)."""
    codes = family_codes(family, black_border_bits)
    cells = codes.shape[1]
    values = np.pad(codes, ((0, 0), (1, 1), (1, 1)), constant_values=1.0)
    bounds = np.arange(cells + 1.0)
    values.setflags(write=False), bounds.setflags(write=False)     # shared by the cache
    return TagLayout(bounds, values, PLAIN_TAG_MARGIN_CELLS, cells)


# The fitted tag's data cells correlate at least this much with its code (see
# aprilgrid_completion.GridCompletionOptions.min_code_correlation for why 0.6 separates
# tag36h11's codes).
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
# render of bench/tags.py two such seeds were the only ones, and rejecting them cost two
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
# unchecked -s: 0.006 px at most, noise 0.017 px), and the renders' RMS of python -m bench tags
# is unchanged.
UNCHECKED_STEP_PX = 0.05


# Unit square (u right, v down on the printed tag) at libapriltag's corner order
# bottom-left, bottom-right, top-right, top-left.
_UNIT_SQUARE_CORNERS = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], np.float32)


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
    count = len(layout.values)
    if ids.shape != (len(corners),) or (len(ids) and (ids.min() < 0 or ids.max() >= count)):
        raise ValueError(f"ids must be (N,) = ({len(corners)},) tag ids below {count}")
    n = len(corners)
    # Surround beyond the blurred edge's reach adds pixels, not information.
    side_px = np.linalg.norm(np.roll(corners, -1, axis=1) - corners, axis=-1).min(axis=1) \
        if n else np.zeros(0)
    cell_px = side_px / layout.cells
    margin = np.clip((EDGE_REACH_SIGMAS * max(initial_sigma_px, 1.0) + 1.0)
                     / np.maximum(cell_px, 1e-6),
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
    covariance, sigma = unknown_covariance(len(d.ids)), np.full(len(d.ids), np.nan)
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
    verified = code_correlation(grey, corners, tag_patterns(options, d.ids),
                                black_border_bits=options.black_border_bits)
    refined &= verified >= MIN_CODE_CORRELATION
    return d._replace(corners=corners, refined=refined,
                      covariance=np.where(refined[:, None, None, None], covariance, np.nan),
                      blur_sigma=np.where(refined, sigma, np.nan))


def refine_detections(grey: np.ndarray, d: TagDetections, options: AprilTagOptions,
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


# ---------------------------------------------------------------- code check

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


@functools.lru_cache(maxsize=8)
def _data_cell_centres(cells: int, border: int) -> np.ndarray:
    """(M, 3) homogeneous unit-square coordinates (u right, v down) of the centres of the data
    cells of a tag `cells` across with a `border`-cell black border, row by row."""
    r, c = np.mgrid[border:cells - border, border:cells - border]
    return np.stack([(c.ravel() + 0.5) / cells, (r.ravel() + 0.5) / cells, np.ones(r.size)],
                    axis=-1)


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


def tag_patterns(options: AprilTagOptions, ids: np.ndarray) -> np.ndarray:
    """(N, C, C) expected cells of tags `ids`: 0 black, 1 white, without the white ring."""
    codes = family_codes(options.family, options.black_border_bits)
    return codes[np.asarray(ids, int)]
