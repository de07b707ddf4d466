"""H12 between two projective reconstructions of the same points (seed 001 eq. 1).

`collineation_linear`: the 4x4 DLT; `collineation`: LMedS over 5-point subsamples
(recon.robust, buckets in image 0) with the image residual of seed 000 eq. 4-5,
then `refine_collineation`, the image distance at position 2 by least squares
(recon.least_squares).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from rigcal.calib import _validation as check
from rigcal.errors import InputError
from rigcal.recon import least_squares
from rigcal.recon.robust import bucket_indices, lmeds_inliers, search, subsample_count
from rigcal.recon.weak.projective import project_homogeneous


#: A collineation is fixed by 5 points in general position (15 degrees of freedom, 3 each).
MIN_POINTS = 5
#: An image distance (both cameras) below this is no evidence of an outlier: exact
#: data have round-off medians (~1e-10 px) that would reject round-off, and the
#: tracks rejected are left out of the bundle.
MIN_OUTLIER_PX = 0.25


class Collineation(NamedTuple):
    """X2 ~ H X1 between two projective reconstructions.

    H        (4, 4) unit Frobenius norm
    inliers  (N,) bool, the matches used
    rms_px   RMS over inliers (and both cameras) of the image distance (px per point)
    """

    H: np.ndarray
    inliers: np.ndarray
    rms_px: float


def _whitening(X: np.ndarray) -> np.ndarray:
    """T (4, 4) with X T^T of unit singular values (conditioning of the 4x4 DLT)."""
    _, s, Vt = np.linalg.svd(X, full_matrices=False)
    return (Vt.T / s).T * math.sqrt(len(X))


def _collineation_dlt(X1: np.ndarray, X2: np.ndarray) -> np.ndarray:
    T1, T2 = _whitening(X1), _whitening(X2)
    Y1, Y2 = X1 @ T1.T, X2 @ T2.T
    rows = []
    for a in range(4):            # the 2x2 minors of [Y2, H Y1] vanish
        for b in range(a + 1, 4):
            row = np.zeros((len(Y1), 4, 4))
            row[:, b] = Y2[:, a:a + 1] * Y1
            row[:, a] = -Y2[:, b:b + 1] * Y1
            rows.append(row.reshape(-1, 16))
    H = np.linalg.svd(np.vstack(rows))[2][-1].reshape(4, 4)
    H = np.linalg.solve(T2, H @ T1)
    return H / np.linalg.norm(H)


def collineation_linear(X1, X2) -> np.ndarray:
    """Linear (DLT) collineation X2 ~ H X1 from homogeneous points X1, X2 (N, 4), N >= 5.

    Returns H (4, 4), unit norm.
    """
    X1 = check.rows(X1, "X1", 4, min_rows=MIN_POINTS)
    X2 = check.rows(X2, "X2", 4, min_rows=MIN_POINTS)
    check.same_count(X1, "X1", X2, "X2")
    return _collineation_dlt(X1, X2)


def image_residuals(H: np.ndarray, X1: np.ndarray, cameras: np.ndarray,
                    pixels2: np.ndarray) -> np.ndarray:
    """(2, N, 2) image distance of H X1 to the observed pixels2 (2, N, 2) at position 2."""
    Y = X1 @ H.T
    return np.stack([project_homogeneous(P, Y) for P in cameras]) - pixels2


def _squared_image_error(H, X1, cameras, pixels2) -> np.ndarray:
    """Seed 000 eq. 4: r_i = sum over cameras of the image distance; returns r_i^2."""
    residuals = image_residuals(H, X1, cameras, pixels2)
    r = np.sum(np.linalg.norm(residuals, axis=2), axis=0)
    return np.where(np.isfinite(r), r, np.inf)**2


def refine_collineation(H, X1, cameras, pixels2) -> np.ndarray:
    """Levenberg-Marquardt on the 16 entries of H, kept of unit norm (the scale is a
    gauge), minimizing the image distance at position 2 (recon.least_squares).

    H (4, 4), X1 (N, 4), cameras (2, 3, 4), pixels2 (2, N, 2).  Returns H (4, 4) unit norm.
    """
    H, _ = least_squares.collineation(H, X1, pixel_rows(pixels2), cameras=cameras)
    return H / np.linalg.norm(H)


def pixel_rows(pixels: np.ndarray) -> np.ndarray:
    """Both cameras' pixels (2, N, 2) as rows (N, 4): camera 0 x, y, camera 1 x, y."""
    return np.ascontiguousarray(np.asarray(pixels).transpose(1, 0, 2).reshape(-1, 4))


def collineation(X1, X2, pixels2, cameras, *, robust: bool = True,
                 outlier_fraction: float = 0.3, confidence: float = 0.99,
                 max_subsamples: int = 2000, seed: int = 0) -> Collineation:
    """Robust collineation between two projective reconstructions of the same points.

    X1, X2    (N, 4) the points reconstructed at positions 1 and 2, N >= 5
    pixels2   (2, N, 2) their pixels at position 2 (cameras 0 and 1)
    cameras   (2, 3, 4) the rig's projective cameras P0, P1
    robust    LMedS over 5-point subsamples (seed 000 §2.4.1, eq. 5-6), buckets in
              image 0; else all points are trusted
    Then the linear estimate on the inliers is refined (image distance, px).
    Returns Collineation.
    """
    X1 = check.rows(X1, "X1", 4, min_rows=MIN_POINTS)
    X2 = check.rows(X2, "X2", 4, min_rows=MIN_POINTS)
    check.same_count(X1, "X1", X2, "X2")
    pixels2 = check.shaped(pixels2, "pixels2", (2, len(X1), 2))
    cameras = check.shaped(cameras, "cameras", (2, 3, 4))
    inliers = np.ones(len(X1), bool)
    if robust and len(X1) > MIN_POINTS:
        inliers = _lmeds_inliers(X1, X2, pixels2, cameras, outlier_fraction, confidence,
                                 max_subsamples, seed)
    H = _collineation_dlt(X1[inliers], X2[inliers])
    H = refine_collineation(H, X1[inliers], cameras, pixels2[:, inliers])
    rms = math.sqrt(np.mean(np.sum(image_residuals(H, X1[inliers], cameras,
                                                   pixels2[:, inliers])**2, axis=2)))
    return Collineation(H, inliers, rms)


class _CollineationModel:
    """H from 5 point pairs as a recon.robust Estimator: squared image error (seed
    000 eq. 4, px^2) at position 2."""

    sample_size = MIN_POINTS

    def __init__(self, X1, X2, pixels2, cameras):
        self.X1, self.X2, self.pixels2, self.cameras = X1, X2, pixels2, cameras

    def fit(self, sample: np.ndarray) -> list[np.ndarray]:
        return [_collineation_dlt(self.X1[sample], self.X2[sample])]

    def squared_errors(self, H: np.ndarray) -> np.ndarray:
        return _squared_image_error(H, self.X1, self.cameras, self.pixels2)


def _lmeds_inliers(X1, X2, pixels2, cameras, outlier_fraction, confidence, max_subsamples,
                   seed) -> np.ndarray:
    count = min(max_subsamples, subsample_count(sample_size=MIN_POINTS,
                                                outlier_fraction=outlier_fraction,
                                                confidence=confidence))
    found = search(_CollineationModel(X1, X2, pixels2, cameras),
                   bucket_indices(pixels2[0], buckets=4), draws=count,
                   rng=np.random.default_rng(seed))
    inliers = np.zeros(len(X1), bool)
    if found.best is not None:
        inliers = lmeds_inliers(found.best.squared, num_params=MIN_POINTS) | (
            found.best.squared < MIN_OUTLIER_PX**2)
    if np.sum(inliers) < MIN_POINTS:
        raise InputError(f"only {int(np.sum(inliers))} of {len(X1)} matched points agree "
                         "with one collineation (need 5)", source="X1")
    return inliers
