"""Disk targets: the detector (CamCal §3 a–d), its registry entry, and where its parts live.

Pipeline of `detect_disks(image, spec)`:
  a) sub-pixel Canny–Deriche edges, b) closed chains (targets.edges, CamCal's options
     `-b -l -c -s -S` with its defaults, manual §4.5);
  c) one ellipse per closed chain (targets.ellipse): Fitzgibbon's direct fit, Gauss–Newton
     on the Sampson distances, then — by default — a least-squares fit of a blurred
     ellipse (step edge through a Gaussian) to the unsmoothed grey levels of the chain's
     blur zone (`DiskOptions.fit`: "intensity", "dual" for Ouellet's dual conic on the
     gradients, or "edges"; bench/disks.py measures them). Chains that are no ellipse
     (fit rms), too small, or closer than `-l` pixels to another ellipse are dropped.
     All chains of an image are fitted at once (batched numpy, the intensity fit in C++,
     rigcal.targets._edges);
  d) matching to the spec: a lattice is grown from the most regular disk (four neighbours
     in two opposite pairs), neighbour by neighbour with a linear prediction; the
     orientation dot (a disk of half radius in the cell between disks 0, 1, cols, cols+1)
     and the lattice's extent decide the ids. CamCal's two planes: the face with the dot
     is the left face (ids 0..cols*rows-1); the other lattice is the right face, its rows
     running the way the left face's do and its first column next to the fold.
Partial views: with the dot seen, any part of a face whose placement in the grid is
unique gets ids; otherwise (no dot, or several placements fit) the face is refused and
`DiskDetection.messages` says why. A spec without a dot (orientationMarker: false) needs
the whole grid and its ids follow the image: disk 0 is the corner nearest the image's
top-left.

Per point the detector gives: id, centre (the fitted ellipse's centre), the ellipse
(5 parameters, targets.ellipse) and the 2x2 centre covariance (px^2): the intensity
fit's s^2 (D^T D)^-1 (it predicts the centres' scatter under independent pixel noise to
a few %), or the edge-point fit's for the other fits.

The centre of an imaged disk's ellipse is not the image of the disk's centre: that
perspective/distortion bias is targets.disk_bias's.

Modules: targets.disk_ellipses (a–c: ellipses of closed edge chains, DiskOptions),
targets.disk_lattices (lattices grown over the ellipses, cut at CamCal's fold),
targets.disk_matching (d: ids from the spec's faces, then the faces completed),
targets.disk_bias (the perspective bias).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from rigcal.errors import InputError
from rigcal.targets import edges as edge_lib
from rigcal.targets.disk_ellipses import DiskOptions, ellipses_of
from rigcal.targets.disk_matching import (FACE_LAYOUTS, DiskDetection, complete_faces,
                                          match_to_spec)
from rigcal.targets.specs.base import TargetSpec

DETECTOR_VERSION = "2"     # 2: intensity-model fit by default


def detect_disks(image: np.ndarray, spec: TargetSpec, *,
                 options: DiskOptions = DiskOptions()) -> DiskDetection:
    """Disk centres with spec ids in image (H, W) or (H, W, 3) (CamCal §3 a–d)."""
    if not isinstance(spec, TargetSpec):
        raise TypeError(f"spec must be a TargetSpec, got {type(spec).__name__}")
    if spec.kind not in FACE_LAYOUTS:
        raise InputError(f"the disk detector serves {', '.join(FACE_LAYOUTS)} targets, not "
                         f"{spec.kind!r}", field="spec")
    grey = edge_lib.as_grey_float(image)
    grads = edge_lib.gradients(grey, sigma=options.edges.sigma)
    found = match_to_spec(ellipses_of(grads, options), spec, options=options)
    return complete_faces(found, grads, FACE_LAYOUTS[spec.kind](spec), options=options)


# ----------------------------------------------------------------------------- detector registry

def detect_points(image: np.ndarray, spec: TargetSpec, *, options: DiskOptions = DiskOptions()):
    """The registry's form (targets.detections.PointSet) of detect_disks."""
    from rigcal.targets.detections import PointSet
    found = detect_disks(image, spec, options=options)
    # Without the dot a disk grid's ids follow the image (module docstring): the board
    # may be labelled turned.
    return PointSet(found.ids, found.centres, ellipses=found.ellipses,
                    covariances=found.covariances,
                    orientation_known=bool(getattr(spec, "orientationMarker", True)))


def register(kinds: Sequence[str] = tuple(FACE_LAYOUTS)) -> None:
    """Registers the disk detector for its target kinds in targets.detections.DETECTORS."""
    from rigcal.targets.detections import DetectorEntry, register_detector
    for kind in kinds:
        register_detector(DetectorEntry(kind, "rigcal-disks", DETECTOR_VERSION,
                                        lambda image, spec: detect_points(image, spec),
                                        lambda spec: DiskOptions().as_json()))
