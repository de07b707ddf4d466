"""The stratify stage's files (`rigcal stratify`, Faugeras et al. 1995): the projective,
affine and Euclidean points and cameras of recon.stratified.pipeline.stratify, the line
drawings, and the first-order uncertainty of the anchors route.

    write_outputs(folder, result, labels, lines, line_count, pixels)
        projective-/affine-/euclidean-points.vnl, *-cameras.vnl, euclidean-points.ply,
        euclidean.obj, affine-/euclidean-views.png, outliers.vnl (per observation)
    write_uncertainty(folder, uncertainty, labels)
        euclidean-covariance.vnl, uncertainty.json
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from rigcal.fileio import atomic_write_json
from rigcal.recon.ply import write_ply
from rigcal.recon.stratified import io, upgrade
from rigcal.recon.stratified.pipeline import StratifiedReconstruction
from rigcal.recon.stratified.uncertainty import Uncertainty


def write_outputs(folder: Path, result: StratifiedReconstruction, labels: tuple,
                  lines: upgrade.ImageLines, line_count: int, pixels: np.ndarray) -> None:
    """Every output file of `rigcal stratify` into `folder` (atomically, each);
    pixels (V, N, 2) the tracks given to stratify (for outliers.vnl)."""
    folder.mkdir(parents=True, exist_ok=True)
    projective = upgrade.to_inhomogeneous(np.nan_to_num(result.projective.points))
    projective[~result.projective.inliers] = np.nan
    io.write_points(folder / "projective-points.vnl", labels, projective,
                    comment="projective frame (homogeneous points divided by W); outliers omitted")
    io.write_points(folder / "affine-points.vnl", labels, result.affine_points,
                    comment="affine frame: origin C, axes VX VY VZ, S = (1, 1, 1)")
    metric = result.scale != 1.0 or result.euclidean_method == "anchors"
    unit = "metres" if metric else "unknown global scale"
    io.write_points(folder / "euclidean-points.vnl", labels, result.euclidean_points,
                    comment=f"Euclidean frame ({unit}), {result.euclidean_method}")
    structure = result.projective
    io.write_outliers(folder / "outliers.vnl", labels, pixels, structure.used(pixels),
                      structure.observation_error_px
                      if structure.observation_error_px is not None else
                      np.full(pixels.shape[:2], np.nan),
                      comment=f"observations left out (px from their track's point; image "
                              f"noise {structure.sigma_px:.3g} px); track: kept from its "
                              f"other observations, or dropped")
    io.write_cameras(folder / "cameras.vnl", result.euclidean_cameras,
                     comment=f"Euclidean 3x4 pixel cameras ({unit}), det M > 0")
    io.write_cameras(folder / "projective-cameras.vnl", result.projective.P,
                     comment="projective 3x4 pixel cameras")
    io.write_cameras(folder / "affine-cameras.vnl", result.affine_cameras,
                     comment="affine 3x4 pixel cameras")
    finite = result.euclidean_points[np.all(np.isfinite(result.euclidean_points), axis=1)]
    write_ply(folder / "euclidean-points.ply", finite,
              comment=f"rigcal stratify, Euclidean frame ({unit})")
    for stratum, cameras, points in (("affine", result.affine_cameras, result.affine_points),
                                     ("euclidean", result.euclidean_cameras,
                                      result.euclidean_points)):
        spans = upgrade.space_lines(cameras, lines, line_count)
        segments = upgrade.line_endpoints(cameras, lines, spans.spans)
        if stratum == "euclidean":
            io.write_obj(folder / "euclidean.obj", points, segments)
        io.write_views(folder / f"{stratum}-views.png", points, segments,
                       title=f"{stratum} reconstruction")


def write_uncertainty(folder: Path, result: Uncertainty, labels: tuple) -> None:
    """euclidean-covariance.vnl and uncertainty.json into `folder` (atomically)."""
    io.write_covariances(folder / "euclidean-covariance.vnl", labels, result.points,
                         comment=f"first-order covariance (m^2), image noise "
                                 f"{result.sigma_px:.4g} px (seed 000 §2.3)")
    atomic_write_json(folder / "uncertainty.json", {
        "format": "rigcal-stratify-uncertainty", "version": 1,
        "sigma_px": result.sigma_px,
        "fundamental": [{"views": [v, v + 1], "F": F.tolist(), "covariance_F": C.tolist()}
                        for v, (F, C) in enumerate(zip(result.fundamental,
                                                       result.F_covariance))],
        "centre_covariance": result.centres.tolist()})
