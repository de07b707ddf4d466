"""Accuracy of a stratified reconstruction against truth (seed 000 §3's criteria):
angles between reconstructed lines declared orthogonal, between lines declared
parallel, and 3-D point error after similarity alignment with the reference."""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from rigcal.calib.absolute_orientation import absolute_orientation
from rigcal.recon.stratified import upgrade
from rigcal.recon.stratified.pipeline import StratifiedReconstruction


class Accuracy(NamedTuple):
    """orthogonal_error_deg (P,) |angle - 90| over line pairs of orthogonal directions;
    parallel_error_deg (P,) angles between lines of one direction; point_rms (m, in
    the reference's units, after similarity alignment) and point_rms_relative (divided
    by the reference's RMS radius); reprojection_rms_px after refinement; outliers
    (tracks dropped); point_median_relative the median point error over the radius;
    outlier_observations (observations left out, of tracks kept or dropped)."""

    orthogonal_error_deg: np.ndarray
    parallel_error_deg: np.ndarray
    point_rms: float
    point_rms_relative: float
    reprojection_rms_px: float
    outliers: int
    point_median_relative: float = float("nan")
    outlier_observations: int = 0


def line_angles(directions, line_direction, observed, orthogonal
                ) -> tuple[np.ndarray, np.ndarray]:
    """Unit line directions (K, 3), their direction labels (K,), observed (K,) bool and
    orthogonal direction pairs (Q, 2) -> (|angle - 90| deg over pairs of lines of
    orthogonal directions, angles deg between lines of one direction)."""
    unit = directions
    ortho, parallel = [], []
    K = len(unit)
    for i in range(K):
        for j in range(i + 1, K):
            if not (observed[i] and observed[j]):
                continue
            cosine = abs(float(unit[i] @ unit[j]))
            di, dj = line_direction[i], line_direction[j]
            if di == dj:
                parallel.append(np.degrees(np.arccos(min(cosine, 1.0))))
            elif {(di, dj), (dj, di)} & {tuple(p) for p in orthogonal}:
                ortho.append(abs(90.0 - np.degrees(np.arccos(min(cosine, 1.0)))))
    return np.array(ortho), np.array(parallel)


def accuracy(result: StratifiedReconstruction, lines: upgrade.ImageLines,
             line_direction: np.ndarray, orthogonal: np.ndarray,
             true_points: np.ndarray, *, pixels: np.ndarray | None = None) -> Accuracy:
    """Accuracy of `result` (lines and directions as given to stratify; true_points
    (N, 3) reference coordinates, NaN rows where unknown; pixels (V, N, 2) the
    tracks, to count the observations left out)."""
    spans = upgrade.space_lines(result.euclidean_cameras, lines, len(line_direction))
    directions = upgrade.line_directions(np.nan_to_num(spans.spans))
    ortho, parallel = line_angles(directions, line_direction, spans.observed,
                                   np.asarray(orthogonal).reshape(-1, 2))
    usable = np.all(np.isfinite(result.euclidean_points), axis=1) & \
        np.all(np.isfinite(true_points), axis=1)
    fit = absolute_orientation(true_points[usable], result.euclidean_points[usable],
                               with_scale=True)
    radius = np.sqrt(np.mean(np.sum((true_points[usable] - true_points[usable].mean(0))**2,
                                    axis=1)))
    errors = np.linalg.norm(fit.residuals, axis=1)
    used = result.projective.used(pixels) if pixels is not None else None
    left_out = 0 if used is None else int(np.sum(np.isfinite(pixels[..., 0]) & ~used))
    return Accuracy(ortho, parallel, fit.rms, fit.rms / radius,
                    result.projective.refinement.rms_after_px,
                    int(np.sum(~result.projective.inliers)),
                    float(np.median(errors) / radius), left_out)
