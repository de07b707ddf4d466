"""AprilTag and AprilGrid detection: libapriltag 3.3 + whole-tag sub-pixel refinement.

Pipeline of `detect_tags` (and `detect_aprilgrid`, which adds step 4), one module per step:
  1. apriltag_passes: libapriltag (rigcal.targets._apriltag, GIL released) finds and decodes
     quads on one or more preprocessed copies of the image (`DetectionPass`; a grey dilation
     cuts the contacts of Kalibr's corner squares); the passes are merged by tag id.
  2. apriltag_refine: corner refinement on the *original* image, by default
     `refine_tags_by_template` (the tag's whole printed pattern fitted to every pixel of the
     tag and its surround, a 2x2 covariance per corner); the fitted tag must show its own code
     (`code_correlation`).  refine="edges" fits each side alone (`refine_tag_edges`).
  3. aprilgrid_layout: `assemble_aprilgrid`, tag ids -> point ids 4*tag_id + k and 3-D
     corners; also the grid's pattern around each tag, the template fit's model.
  4. aprilgrid_completion: `complete_aprilgrid`, grid tags libapriltag missed, predicted from
     decoded neighbours, fitted the same way and kept only if they show their code; further
     libapriltag passes run one at a time while tags that should be in view (predicted by the
     nearest found tags, where the image has light) are still missing (`tags_missing_in_view`).

Pixels: (0, 0) is the centre of the top-left pixel (libapriltag's half-pixel offset is removed
in the native module).  Corner order k = 0..3 is libapriltag's: bottom-left, bottom-right,
top-right, top-left of the upright printed tag, which is Kalibr's AprilGrid corner order.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from rigcal.targets.aprilgrid_completion import (GridCompletionOptions, complete_aprilgrid,
                                                 missing_tags_predicted)
from rigcal.targets.aprilgrid_layout import aprilgrid_layout
from rigcal.targets.apriltag_passes import (APRILGRID_PASSES, AprilTagOptions, DetectionPass,
                                            TagDetections, as_grey_u8, concatenate_detections,
                                            merge_by_id, run_pass, select_detections,
                                            validate_options)
from rigcal.targets.apriltag_refine import TagLayout, refine_detections

# 2: grid completion; 3: blurred-step edge fits, staged passes; 4: Gaussian pixel model
# above 0.5 px blur, coarse first-iteration stop, one blur per tag; 5: whole-tag template fit,
# corner covariances (cached detections are redone); 6: seeds undo the pass's dilation, Huber
# weights from the second iteration, 3e-3 px stop; 7: first pass decimated by 3, the completion
# predicts every missing tag at once from the image's blur, decoded tags' fits may move half a
# side, a small final step is taken unchecked; 8: the tags still missing in view are predicted
# by local homographies and only where the image has light (a fisheye's image circle); 9: the
# later passes search only around the tags still missing
DETECTOR_VERSION = "9"


def detect_tags(image: np.ndarray, *, options: AprilTagOptions = AprilTagOptions()
                ) -> TagDetections:
    """AprilTags in one image.

    image (H, W) or (H, W, 3) uint8/uint16.  Returns TagDetections sorted by id, one per id.
    """
    validate_options(options)
    grey = as_grey_u8(image)
    return _detect_with_passes(grey, options.passes, options)


#: A later pass searches only the box around the tags still missing, grown by this many of
#: their longest sides (room for the quad's black border and the dilation), unless the box
#: covers more than REGION_MAX_FRACTION of the image (then the whole image: no gain).
REGION_MARGIN_SIDES = 1.0
REGION_MAX_FRACTION = 0.5


def _run_pass_around(grey: np.ndarray, p: DetectionPass, options: AprilTagOptions,
                     predicted: np.ndarray | None) -> TagDetections:
    """run_pass on the part of `grey` (H, W) around the predicted corners (M, 4, 2) px of
    the tags still missing (None: nothing predicted, the whole image), in grey's pixels.
    A fisheye's board cut by its image circle leaves a few tags missing in one corner of
    the image; searching all of it again costs 4-8x libapriltag's own time."""
    if predicted is None or not len(predicted):
        return run_pass(grey, p, options)
    side = np.linalg.norm(np.roll(predicted, -1, axis=1) - predicted, axis=-1).max()
    margin = REGION_MARGIN_SIDES * side
    (x0, y0), (x1, y1) = predicted.reshape(-1, 2).min(0) - margin, \
        predicted.reshape(-1, 2).max(0) + margin
    h, w = grey.shape
    x0, y0 = max(int(np.floor(x0)), 0), max(int(np.floor(y0)), 0)
    x1, y1 = min(int(np.ceil(x1)) + 1, w), min(int(np.ceil(y1)) + 1, h)
    if (x1 - x0) * (y1 - y0) > REGION_MAX_FRACTION * h * w:
        return run_pass(grey, p, options)
    found = run_pass(np.ascontiguousarray(grey[y0:y1, x0:x1]), p, options)
    return found._replace(corners=found.corners + np.array([x0, y0], float))


def _detect_with_passes(grey: np.ndarray, passes: Sequence[DetectionPass],
                        options: AprilTagOptions, layout: TagLayout | None = None
                        ) -> TagDetections:
    """Detections of `passes`, merged by id, refined (the template fit uses `layout` for the
    ids it has, plain tags for the others)."""
    found = concatenate_detections([run_pass(grey, p, options) for p in passes])
    return refine_detections(grey, merge_by_id(found), options, layout)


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
    validate_options(options)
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
        missing, predicted = missing_tags_predicted(result, tag_corners, grey.shape,
                                                    image=grey)
        if not len(missing):
            break
        raw = merge_by_id(_run_pass_around(grey, p, options, predicted))
        # Only new ids: the tags found so far stay as they are.
        new = select_detections(raw, np.flatnonzero(~np.isin(raw.ids, result.ids)))
        if len(new.ids):
            refined = refine_detections(grey, new, options, layout)
            result = completed(concatenate_detections([result, refined]))
    return select_detections(result, np.argsort(result.ids, kind="stable"))
