"""AprilGrid completion: the grid's tags that libapriltag missed, predicted from the decoded
ones by local homographies, refined (template or edge fits) and kept only if they show their own
code; and which tags should still be in view (whether more libapriltag passes are worth it)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from rigcal.targets import _apriltag
from rigcal.targets.aprilgrid_layout import aprilgrid_layout, board_plane, grid_pitch
from rigcal.targets.apriltag_passes import (AprilTagOptions, TagDetections, as_grey_u8,
                                            concatenate_detections, empty_detections,
                                            select_detections, unknown_covariance)
from rigcal.targets.apriltag_refine import (MAX_PROFILE_REACH_PX, MIN_CODE_CORRELATION,
                                            TagLayout, code_correlation, refine_corners_by_edges,
                                            refine_tags_by_template, tag_patterns)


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
                          renders of python -m bench tags the far tags' predictions converge as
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


def _ids_not_in(count: int, ids: np.ndarray) -> np.ndarray:
    """Sorted ids in [0, count) absent from ids (np.setdiff1d without its sort)."""
    absent = np.ones(count, bool)
    absent[ids[(ids >= 0) & (ids < count)]] = False
    return np.flatnonzero(absent)


def _inside(corners: np.ndarray, shape, margin: float) -> np.ndarray:
    h, w = shape
    x, y = corners[..., 0], corners[..., 1]
    return np.all((x >= margin) & (y >= margin) & (x <= w - 1 - margin) & (y <= h - 1 - margin)
                  & np.isfinite(x) & np.isfinite(y), axis=1)


# Predicted corners are up to ~2 px off: the edge fits start with wider bands, the template fit
# from the image's blur as the fits of its decoded tags found it (their median, within
# [PREDICTED_MIN_START_SIGMA_PX, PREDICTED_START_SIGMA_PX]), else from the widest.  Starting
# from the image's blur rather than 1.5 px saves iterations where the blur is small and finds
# the same tags with the same RMS on the renders of python -m bench tags and the real frames.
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
# bench/tags.py was left to a second libapriltag pass).
IN_VIEW_MARGIN_PX = 1.0


def _predictions_fit_templates(options: AprilTagOptions, layout: TagLayout | None) -> bool:
    """Predicted grid tags are refined by the template fit (else by the edge fits)."""
    return options.refine == "template" and layout is not None


def _prediction_margin_px(options: AprilTagOptions, layout: TagLayout | None) -> float:
    if _predictions_fit_templates(options, layout):
        return IN_VIEW_MARGIN_PX
    return MAX_PROFILE_REACH_PX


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
    return refined, ok, unknown_covariance(len(ids)), np.full(len(ids), np.nan)


def _completion_round(grey: np.ndarray, found: TagDetections, board: np.ndarray,
                      options: AprilTagOptions, completion: GridCompletionOptions,
                      layout: TagLayout | None) -> TagDetections:
    """Tags added next to `found` (their TagDetections; hamming -1, decision_margin 100 x the
    code correlation)."""
    centres = board.mean(axis=1)
    missing = _ids_not_in(len(board), found.ids)
    if len(missing) == 0 or len(found.ids) == 0:
        return empty_detections()
    gap = np.linalg.norm(centres[missing][:, None] - centres[found.ids][None], axis=2).min(1)
    candidates = missing[gap <= completion.reach_pitches * grid_pitch(board)]
    predicted = _predict_corners(board, found.ids, found.corners, candidates,
                                 completion.neighbours)
    side = np.linalg.norm(np.roll(predicted, -1, axis=1) - predicted, axis=-1).min(axis=1)
    usable = _inside(predicted, grey.shape, _prediction_margin_px(options, layout)) \
        & (side >= completion.min_side_px)
    candidates, predicted = candidates[usable], predicted[usable]
    if len(candidates) == 0:
        return empty_detections()
    refined, ok, covariance, sigma = _refine_predicted(grey, predicted, candidates, options,
                                                       layout, _prediction_start_sigma(found))
    correlation = code_correlation(grey, refined,
                                   tag_patterns(options, candidates),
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
    board = board_plane(tag_corners)
    # A tag whose refinement failed keeps libapriltag's corners, which are pixels off where a
    # corner square merged into its quad: leave it out, and let the prediction find it again.
    trusted = found.refined | (options.refine == "none")
    on_grid = select_detections(found, np.flatnonzero((found.ids < len(tag_corners)) & trusted))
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
        current = concatenate_detections([current, added])
    off_grid = select_detections(found, np.flatnonzero(found.ids >= len(tag_corners)))
    merged = concatenate_detections([current, off_grid])
    return select_detections(merged, np.argsort(merged.ids, kind="stable"))


MIN_IN_VIEW_SIDE_PX = 6.0   # a predicted tag smaller than this is not counted as missing
# A tag's corner is lit when the image within LIT_WINDOW_SIDES of a side around it reaches
# LIT_LEVEL of the way from the found tags' black to their white: a printed corner has the
# white gap beside it, a fisheye's dark surround of its image circle has nothing.
LIT_WINDOW_SIDES = 0.25
LIT_LEVEL = 0.5


def tags_missing_in_view(found: TagDetections, tag_corners: np.ndarray, shape, *,
                         image: np.ndarray | None = None) -> np.ndarray:
    """Grid tags (ids (M,)) not in `found` whose image, predicted by homographies fitted to
    the nearest found tags' corners (local, so that they hold under a fisheye's distortion),
    lies fully inside an image of `shape` (H, W) and, given the grey `image`, where it has
    light at every corner (not beyond a fisheye's image circle).

    Used to decide whether further detection passes are worth their cost.  A non-planar grid
    or fewer than two found tags give every missing id (nothing can be predicted).
    """
    return missing_tags_predicted(found, tag_corners, shape, image=image)[0]


def missing_tags_predicted(found: TagDetections, tag_corners: np.ndarray, shape, *,
                           image: np.ndarray | None = None
                           ) -> tuple[np.ndarray, np.ndarray | None]:
    """(ids (M,), their predicted corners (M, 4, 2) px) of tags_missing_in_view; corners
    None when nothing could be predicted (every missing id is given)."""
    board = board_plane(np.asarray(tag_corners, float))
    on_grid = select_detections(found, np.flatnonzero(found.ids < len(tag_corners)))
    missing = _ids_not_in(len(tag_corners), on_grid.ids)
    if board is None or len(on_grid.ids) < 2 or len(missing) == 0:
        return missing, None
    predicted = _predict_corners(board, on_grid.ids, on_grid.corners, missing,
                                 GridCompletionOptions.neighbours)
    side = np.linalg.norm(np.roll(predicted, -1, axis=1) - predicted, axis=-1).min(axis=1)
    in_view = _inside(predicted, shape, IN_VIEW_MARGIN_PX) & (side >= MIN_IN_VIEW_SIDE_PX)
    if image is not None and in_view.any():
        in_view[in_view] = _lit(as_grey_u8(image), predicted[in_view], side[in_view], on_grid)
    return missing[in_view], predicted[in_view]


def _lit(grey: np.ndarray, corners: np.ndarray, side: np.ndarray, found: TagDetections
         ) -> np.ndarray:
    """(N,) bool: every corner (N, 4, 2) of a tag of shortest side `side` (N,) px has a pixel
    brighter than LIT_LEVEL between the found tags' black and white within its window."""
    boxes = np.concatenate([found.corners.min(axis=1), found.corners.max(axis=1)], axis=1)
    values = np.concatenate([grey[int(y0):int(y1) + 1, int(x0):int(x1) + 1].ravel()
                             for x0, y0, x1, y1 in boxes])
    black, white = np.percentile(values, [5, 95])
    level = black + LIT_LEVEL * (white - black)
    h, w = grey.shape
    lit = np.ones(len(corners), bool)
    for n, (tag, s) in enumerate(zip(corners, side)):
        r = max(2, int(np.ceil(LIT_WINDOW_SIDES * s)))
        for x, y in np.rint(tag).astype(int):
            window = grey[max(y - r, 0):min(y + r + 1, h), max(x - r, 0):min(x + r + 1, w)]
            if window.size == 0 or window.max() < level:
                lit[n] = False
                break
    return lit
