"""Gluing consecutive blocks of views (Faugeras et al. 1995, seed 000 §2.4.2).

Each block of projective.lmeds_block has its cameras in the projective basis of
its own five tracks; two consecutive blocks share >= 2 views, through which the
collineation between the two bases is found and the new block's cameras are
carried into the global basis.  GLUES names the ways: the block's basis points
(§2.4.2 literally), the overlap cameras, or every inlier track (whitened or not).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from rigcal.errors import InputError
from rigcal.recon import least_squares
from rigcal.recon.stratified import geometry as geo

#: Points of a projective basis: the least number of tracks that fix a collineation.
BASIS_POINTS = 5

if TYPE_CHECKING:
    from rigcal.recon.stratified.projective import BlockEstimate


def glue_block(P_global: np.ndarray, placed: np.ndarray, xn: np.ndarray, views: np.ndarray,
               block: BlockEstimate, P_block: np.ndarray) -> None:
    """Carries a block's cameras into the global basis (§2.4.2), in place.

    P_global (V, 3, 4), placed (V,) bool (cameras already in the global basis),
    xn (V, N, 2) (NaN: unobserved or an outlier observation), views (B,) and P_block (B, 3, 4) the block, block its LMedS result.
    The block's basis points intersected with the placed overlap cameras are
    H E_i, so P_global = P_block H^-1.  The block's own images of them replace the
    E_i: a refined block's cameras (refine_block) have left the basis's frame (the
    bundle adjustment's gauge is free).
    """
    overlap = views[placed[views]]
    points = geo.intersect_rays(P_global[overlap], xn[overlap][:, block.basis])
    H = geo.collineation(geo.intersect_rays(P_block, xn[views][:, block.basis]), points)
    if H is None:
        raise InputError(f"the basis of block {views[0]}..{views[-1]} is degenerate in the "
                         f"overlap views {overlap.tolist()}", source="pixels")
    _place(P_global, placed, views, P_block, np.linalg.inv(H))


def glue_by_cameras(P_global: np.ndarray, placed: np.ndarray, xn: np.ndarray,
                    views: np.ndarray, block: BlockEstimate, P_block: np.ndarray) -> None:
    """Like glue_block, but G = H^-1 from the overlap cameras themselves: each
    overlap view gives P_block_j G ~ P_global_j, 12 linear equations once the
    unknown scale is projected out; >= 2 views with distinct centres fix G.
    Better conditioned than the basis points intersected from two close views."""
    overlap = np.flatnonzero(placed[views])
    rows = []
    for k in overlap:
        target = P_global[views[k]].ravel() / np.linalg.norm(P_global[views[k]])
        # vec(P_block G) = (P_block (x) I4) vec(G), row-major vec.
        linear = np.kron(P_block[k] / np.linalg.norm(P_block[k]), np.eye(4))
        rows.append(linear - np.outer(target, target @ linear))
    G, ratio = geo.null_vector(np.vstack(rows))
    if ratio > 0.5:
        raise InputError(f"the overlap views {views[overlap].tolist()} do not fix the "
                         f"collineation between the bases of two blocks", source="pixels")
    _place(P_global, placed, views, P_block, G.reshape(4, 4))


def glue_by_points(P_global: np.ndarray, placed: np.ndarray, xn: np.ndarray,
                   views: np.ndarray, block: BlockEstimate, P_block: np.ndarray, *,
                   whiten: bool = False) -> None:
    """Like glue_block, with every inlier track complete in the block instead of its
    five basis points: each is intersected in the block's frame (all block views) and in
    the global frame (all placed views that see it), and H follows from the point
    pairs by a linear 4x4 DLT.  Many points average the noise of a short overlap
    baseline that makes the 5-point (basis) and the 2-camera (cameras) glues fragile."""
    placed_views = np.flatnonzero(placed)
    seen = np.all(np.isfinite(xn), axis=-1)          # the observations kept so far
    tracks = np.flatnonzero(block.evaluated & block.inliers &
                            (seen[views].sum(axis=0) >= 2) &
                            (seen[placed_views].sum(axis=0) >= 2))
    block_points = geo.intersect_rays(P_block, xn[views][:, tracks])
    global_points = geo.intersect_rays(P_global[placed_views], xn[placed_views][:, tracks])
    H = geo.collineation_dlt(block_points, global_points, max_ratio=0.9, whiten=whiten)
    if H is None:
        raise InputError(f"the tracks of block {views[0]}..{views[-1]} do not fix its "
                         f"collineation to the previous blocks", source="pixels")
    _place(P_global, placed, views, P_block, np.linalg.inv(_reprojection_refined(
        H, P_global, xn, views, placed, block_points, tracks)))


def _reprojection_refined(H, P_global, xn, views, placed, block_points, tracks):
    """H (4, 4) (block -> global) refined to minimize the image distances of the
    block's points block_points (T, 4) of `tracks`, carried by H, in the last two
    overlap views (recon.least_squares.collineation).  The DLT's algebraic 3-D error
    is dominated by the depth error of the global points, intersected from a few
    views (a 2-view overlap for a block's own tracks): on the VGG house it placed view
    9 ~100 px off.  The unrefined H when too few tracks are seen in both views."""
    overlap = views[placed[views]][-2:]
    seen = np.all(np.isfinite(xn[overlap][:, tracks]), axis=(0, 2))
    if len(overlap) < 2 or seen.sum() < 2 * BASIS_POINTS:
        return H
    pixels = xn[overlap][:, tracks[seen]].transpose(1, 0, 2).reshape(-1, 4)
    refined, _ = least_squares.collineation(H, block_points[seen], pixels,
                                            cameras=P_global[overlap])
    return refined


def _place(P_global: np.ndarray, placed: np.ndarray, views: np.ndarray, P_block: np.ndarray,
           block_from_global: np.ndarray) -> None:
    """The block's cameras not yet placed, P_block (B, 3, 4) G with G (4, 4) taking
    the global basis to the block's (points: X_block = G X_global), unit norm, in place."""
    for k, view in enumerate(views):
        if not placed[view]:
            camera = P_block[k] @ block_from_global
            P_global[view] = camera / np.linalg.norm(camera)
            placed[view] = True


def glue_by_whitened_points(P_global, placed, xn, views, block, P_block) -> None:
    """glue_by_points with both point sets whitened (geometry.whitening) before the DLT
    (the default; fountain-P11's blocks glue with it, bench_stratified fountain)."""
    glue_by_points(P_global, placed, xn, views, block, P_block, whiten=True)


#: How consecutive blocks are glued (§2.4.2): name -> function(P_global, placed, xn,
#: views, BlockEstimate, P_block), in place.
GLUES = {"points": glue_by_points, "basis": glue_block, "cameras": glue_by_cameras,
         "whitened-points": glue_by_whitened_points}
