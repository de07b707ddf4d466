"""N-view projective structure from point tracks (Faugeras et al. 1995, seed 000 §2).

Steps, each a function below:

1. `pair_cameras`: the fundamental matrix of every consecutive pair of views,
   robustly (recon.weak.fundamental, seed 000 §2.2), and its canonical camera
   pair; tracks rejected by the epipolar geometry are never drawn into a basis.
2. `plan_blocks`: consecutive blocks of views sharing enough complete tracks,
   consecutive blocks sharing >= 2 views (§2.4.2).
3. `lmeds_block`: LMedS (§2.4.1, eq. 5) over m random 5-track subsamples drawn
   from different image buckets, m from eq. 6 (`draw_count`).  For a
   subsample, each view's camera in the projective basis E1..E5 of the five
   points comes from one of BASIS_CAMERAS: "eq3" is eq. 3 as written (eq3.py:
   P_j E_i ~ m_ij exactly, the parameter those equations leave free fixed by the
   epipole of the view's centre in its pair's other view); "pair-cameras" (the
   default) takes each pair's canonical F-cameras and maps E1..E5 onto the five
   points intersected with them (exact for the epipoles; for the points only
   when the five matches satisfy F).  Both agree without noise; with noise the
   F-cameras, which rest on all of a pair's matches, start better: LMedS median
   r^2 4-9x lower on synthetic scenes (same result after the bundle
   adjustment), and on fountain-P11 the block 2..6 whose eq. 3 start no bundle
   adjustment recovered (bench_stratified eq3 / fountain).  View j keeps the
   camera of pair (j-1, j) ("only one of the possible projection matrices is
   kept").  Each track is intersected linearly and scored by
   r_i = sum_j d(m_ij, P_j M_i) (eq. 4).
4. Gluing (GLUES): each block is first bundle-adjusted on its own tracks
   (`refine_block`, ProjectiveOptions.refine_blocks); then its tracks intersected with the cameras already
   placed give the collineation between the two bases (§2.4.2; by default all
   its inlier tracks and a whitened 4x4 DLT, or its 5 basis points, or the
   overlap cameras); the block's cameras are carried over by it.
5. Refinement of the inliers only (§2.5; outliers are marked, never used):
   `bundle_adjust` (§2.5.2, projective bundle adjustment, over-parameterized
   as the paper's: 12 entries per camera, 4 per point, Levenberg-Marquardt with
   an analytic Jacobian and the Schur complement on the points) or `epipolar_adjust` (§2.5.1, the
   distances of points to the epipolar lines of their correspondents over
   all pairs of views, varying the cameras only).

All of it runs in per-view Hartley-normalized image coordinates (conditioning);
distances are converted back to pixels, and results are in pixels.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np
import scipy.optimize
import scipy.sparse

from rigcal.calib import _validation as check
from rigcal.calib.triangulation import fundamental_from_projections
from rigcal.errors import InputError
from rigcal.recon import robust
from rigcal.recon.stratified import eq3
from rigcal.recon.stratified import geometry as geo
from rigcal.recon.weak.fundamental import (canonical_cameras, degeneracy, robust_fundamental,
                                           symmetric_epipolar_distance)

#: Points of a projective basis (seed 000 eq. 3).
BASIS_SIZE = 5
#: A fundamental matrix needs 8 matches.
MIN_PAIR_TRACKS = 8
#: The bundle adjustment stops when a step lowers the cost by less than this fraction.
_BUNDLE_RELATIVE_DECREASE = 1e-7
#: Weight of the unit-norm gauge residuals of the over-parameterized adjustments
#: (camera and point scales are free; the residual is 0 at the solution, it only
#: keeps the normal equations from drifting along the scale directions).
_GAUGE_WEIGHT = 1.0


@dataclasses.dataclass(frozen=True)
class ProjectiveOptions:
    """Options of `projective_structure`.

    outlier_fraction   eps of eq. 6: probability that a 2-view match is an outlier
    confidence         P of eq. 6: probability that one subsample is clean
    max_draws          cap on the m of eq. 6 (the report gives both)
    buckets            the first view of a block is cut into buckets x buckets cells
    min_block_tracks   complete tracks a block needs (>= 5; more for a good basis)
    inlier_sigmas      inlier if r_i <= inlier_sigmas * robust sigma (Rousseeuw)
    refinement         "bundle" (§2.5.2), "epipolar" (§2.5.1) or "none"
    glue               "whitened-points" (default: all complete tracks of the block,
                       both sets whitened, 4x4 DLT), "points" (the same unwhitened),
                       "cameras" (the overlap cameras fix the collineation) or "basis"
                       (§2.4.2 literally: the block's basis points intersected with the
                       overlap cameras), see GLUES
    max_iterations     cap on the refinement's iterations
    rejection_rounds   after refinement, tracks with an RMS reprojection error above
                       inlier_sigmas x 1.4826 x the median track RMS are marked
                       outliers (those below it inliers) and the refinement rerun,
                       at most this many times
    pair_outlier_fraction  eps for the pairwise robust F (recon.weak.fundamental)
    basis_cameras      "pair-cameras" (default: the pairs' F-cameras mapped onto the five
                       points) or "eq3" (eq. 3 as written, eq3.py), see BASIS_CAMERAS
    refine_blocks      bundle-adjust each block before gluing it (when there are >= 2
                       blocks; `refine_block`): fountain-P11 and the VGG house bench
                       (500 draws) need it
    seed               the sampler's seed (reproducible results)
    """

    outlier_fraction: float = 0.15
    confidence: float = 0.99
    max_draws: int = 2000
    buckets: int = 4
    min_block_tracks: int = 12
    inlier_sigmas: float = 2.5
    refinement: str = "bundle"
    glue: str = "whitened-points"
    max_iterations: int = 200
    rejection_rounds: int = 3
    pair_outlier_fraction: float = 0.3
    basis_cameras: str = "pair-cameras"
    refine_blocks: bool = True
    seed: int = 0


class BlockEstimate(NamedTuple):
    """One block's LMedS result.

    views        (B,) its views, consecutive
    basis        (5,) the tracks of the winning projective basis
    draws_eq6    m of eq. 6 for B views
    draws        subsamples evaluated (min(m, max_draws))
    degenerate   subsamples skipped (four of the five points coplanar)
    median_r2    the winning median of r_i^2 (eq. 5), px^2
    inliers      (N,) bool, tracks this block judged inliers
    evaluated    (N,) bool, tracks seen in all its views (scored by eq. 4)
    seconds      wall-clock time of the LMedS loop (for the throughput benchmark)
    """

    views: np.ndarray
    basis: np.ndarray
    draws_eq6: int
    draws: int
    degenerate: int
    median_r2: float
    inliers: np.ndarray
    evaluated: np.ndarray
    seconds: float


class Refinement(NamedTuple):
    """method, iterations, rms_before_px, rms_after_px (reprojection over inliers)."""

    method: str
    iterations: int
    rms_before_px: float
    rms_after_px: float


class ProjectiveStructure(NamedTuple):
    """Cameras and points up to one collineation of space.

    P              (V, 3, 4) pixel cameras, unit Frobenius norm
    points         (N, 4) homogeneous points, unit norm; NaN rows for outliers and
                   tracks seen fewer than twice
    inliers        (N,) bool, tracks used by the refinement
    track_rms_px   (N,) RMS reprojection error per track over its views (px; also
                   for outliers, intersected with the final cameras, for inspection)
    blocks         tuple of BlockEstimate
    refinement     Refinement
    """

    P: np.ndarray
    points: np.ndarray
    inliers: np.ndarray
    track_rms_px: np.ndarray
    blocks: tuple
    refinement: Refinement


def draw_count(*, views: int, outlier_fraction: float, confidence: float,
               sample_size: int = BASIS_SIZE) -> int:
    """Seed 000 eq. 6: m with 1 - (1 - (1 - eps)^((N-1) p))^m >= P for N views.
    (eps 0.15, P 0.99, p 5, N 10 gives the paper's m = 6907.)"""
    if views < 2:
        raise InputError(f"needs >= 2 views, got {views}", source="views")
    return robust.subsample_count(sample_size=(views - 1) * sample_size,
                                  outlier_fraction=outlier_fraction, confidence=confidence)


# ------------------------------------------------------------------ input

def _checked_pixels(pixels) -> np.ndarray:
    x = check.float_array(pixels, "pixels")
    if x.ndim != 3 or x.shape[2] != 2:
        raise InputError(f"must have shape (V, N, 2), got {x.shape}", source="pixels")
    if x.shape[0] < 2:
        raise InputError(f"needs >= 2 views, got {x.shape[0]}", source="pixels")
    if np.any(np.isinf(x)):
        raise InputError("contains infinite values (NaN means 'not observed')",
                         source="pixels")
    if np.any(np.isnan(x[..., 0]) != np.isnan(x[..., 1])):
        raise InputError("has a NaN x with a finite y (or the reverse)", source="pixels")
    return x


def _checked_options(options: ProjectiveOptions) -> ProjectiveOptions:
    if not 0.0 <= options.outlier_fraction < 1.0:
        raise InputError(f"must be in [0, 1), got {options.outlier_fraction}",
                         source="outlier_fraction")
    if not 0.0 < options.confidence < 1.0:
        raise InputError(f"must be in (0, 1), got {options.confidence}", source="confidence")
    if options.max_draws < 1:
        raise InputError(f"must be >= 1, got {options.max_draws}", source="max_draws")
    if options.min_block_tracks < BASIS_SIZE:
        raise InputError(f"must be >= {BASIS_SIZE}, got {options.min_block_tracks}",
                         source="min_block_tracks")
    if options.glue not in GLUES:
        raise InputError(f"unknown glue {options.glue!r}; known: {', '.join(GLUES)}",
                         source="glue")
    if options.basis_cameras not in BASIS_CAMERAS:
        raise InputError(f"unknown basis_cameras {options.basis_cameras!r}; known: "
                         f"{', '.join(BASIS_CAMERAS)}", source="basis_cameras")
    if options.refinement not in REFINEMENTS:
        raise InputError(f"unknown refinement {options.refinement!r}; known: "
                         f"{', '.join(REFINEMENTS)}", source="refinement")
    return options


# ------------------------------------------------------------------ step 1

class PairCameras(NamedTuple):
    """F (V-1, 3, 3): each consecutive pair's fundamental matrix, xn[v+1]^T F[v] xn[v] = 0,
    unit norm, normalized coordinates; cameras (V-1, 2, 3, 4): its canonical pair;
    epipolar_inliers (N,) bool, False for a track rejected by some F."""

    F: np.ndarray
    cameras: np.ndarray
    epipolar_inliers: np.ndarray


def pair_cameras(pixels: np.ndarray, norm: geo.Normalization, *, outlier_fraction: float,
                 confidence: float, seed: int = 0) -> PairCameras:
    """Robust F (LMedS) of every consecutive pair (pixels (V, N, 2)) -> PairCameras."""
    seen = np.all(np.isfinite(pixels), axis=-1)
    fundamentals, cameras, epipolar_inliers = [], [], np.ones(pixels.shape[1], bool)
    for j in range(pixels.shape[0] - 1):
        common = np.flatnonzero(seen[j] & seen[j + 1])
        if len(common) < MIN_PAIR_TRACKS:
            raise InputError(f"views {j} and {j + 1} share {len(common)} tracks; the "
                             f"fundamental matrix needs {MIN_PAIR_TRACKS}", source="pixels")
        reason = degeneracy(pixels[j, common], pixels[j + 1, common])
        if reason is not None:
            raise InputError(f"views {j} and {j + 1}: {reason}", source="pixels")
        estimate = robust_fundamental(pixels[j, common], pixels[j + 1, common], seed=seed,
                                      outlier_fraction=outlier_fraction, confidence=confidence)
        epipolar_inliers[common[~estimate.inliers]] = False
        F = np.linalg.inv(norm.matrices[j + 1]).T @ estimate.F @ np.linalg.inv(norm.matrices[j])
        fundamentals.append(F / np.linalg.norm(F))
        cameras.append(np.stack(canonical_cameras(fundamentals[-1])))
    return PairCameras(np.array(fundamentals), np.array(cameras), epipolar_inliers)


# ------------------------------------------------------------------ step 2

def plan_blocks(complete: np.ndarray, *, min_tracks: int) -> list[np.ndarray]:
    """Consecutive blocks of views, each with >= min_tracks tracks seen in all its
    views, consecutive blocks sharing two views (§2.4.2).

    complete (V, N) bool: track usable in a basis in view v.  Returns [views (B,)].
    """
    views = complete.shape[0]

    def shared(first: int, last: int) -> int:
        return int(np.sum(np.all(complete[first:last + 1], axis=0)))

    blocks, first = [], 0
    while True:
        if shared(first, first + 1) < min_tracks:
            raise InputError(f"views {first}..{first + 1} share {shared(first, first + 1)} "
                             f"complete tracks; a block needs {min_tracks}", source="pixels")
        last = first + 1
        while last + 1 < views and shared(first, last + 1) >= min_tracks:
            last += 1
        blocks.append(np.arange(first, last + 1))
        if last == views - 1:
            return blocks
        if last - first < 2 or shared(last - 1, last + 1) < min_tracks:
            raise InputError(f"no block of >= 3 views with {min_tracks} common tracks "
                             f"overlaps view {last} and view {last + 1} by two views: the "
                             f"blocks cannot be glued (§2.4.2)", source="pixels")
        first = last - 1


# ------------------------------------------------------------------ step 3

def cameras_from_pair_cameras(pair: PairCameras, xn: np.ndarray,
                              basis: np.ndarray) -> np.ndarray | None:
    """The default route to eq. 3's cameras (module doc, step 3 says why):
    each pair's canonical F-cameras, re-expressed in the basis by the collineation
    taking E1..E5 to the five points intersected with them (exact for the epipoles,
    for the points only when the five matches satisfy F exactly).

    pair: PairCameras of the block's B-1 consecutive pairs; xn (B, N, 2) normalized
    points; basis (5,) tracks.  -> P (B, 3, 4) in the basis E1..E5; None if degenerate."""
    P = np.empty((len(xn), 3, 4))
    for k, cameras in enumerate(pair.cameras):
        points = geo.intersect_rays(cameras, xn[k:k + 2, basis])
        T = geo.basis_collineation(points)
        if T is None:
            return None
        in_basis = cameras @ T
        if k == 0:
            P[0] = in_basis[0]
        P[k + 1] = in_basis[1]
    return P / np.linalg.norm(P, axis=(1, 2), keepdims=True)


def cameras_from_eq3(pair: PairCameras, xn: np.ndarray, basis: np.ndarray) -> np.ndarray | None:
    """Eq. 3 as written (§2.4): each view's P from the five points' images and the
    epipoles in their projective basis (eq3.block_cameras; same arguments and result
    as cameras_from_pair_cameras)."""
    return eq3.block_cameras(pair.F, xn, basis)


#: How a 5-track basis gives a block's cameras: name -> (PairCameras, xn, basis) -> P | None.
BASIS_CAMERAS = {"eq3": cameras_from_eq3, "pair-cameras": cameras_from_pair_cameras}


def track_residuals(P: np.ndarray, xn: np.ndarray, scales: np.ndarray,
                    tracks: np.ndarray, *, fast: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 4: r_i = sum_j d(m_ij, P_j M_i) (px) for `tracks`, with M_i the linear
    intersection; P (B, 3, 4), xn (B, N, 2), scales (B,).  -> (r (T,), points (T, 4))."""
    points = geo.intersect_rays(P, xn[:, tracks], fast=fast)
    d = geo.distances(P, points, xn[:, tracks]) / scales[:, None]
    return np.nansum(d, axis=0), points


def _robust_inliers(r: np.ndarray, median_r2: float, sigmas: float) -> np.ndarray:
    """(T,) bool: residuals r (T,) >= 0 within LMedS's robust bound for median r^2."""
    return r <= robust.lmeds_inlier_bound(median_r2, count=len(r), num_params=BASIS_SIZE,
                                          sigmas=sigmas)


class _BasisModel:
    """A block's cameras from a 5-track basis as a robust.Estimator: eq. 4's
    squared r_i over the tracks seen in all its views (the models are (basis, P))."""

    sample_size = BASIS_SIZE

    def __init__(self, pair: PairCameras, xn: np.ndarray, scales: np.ndarray,
                 tracks: np.ndarray, to_cameras):
        self.pair, self.xn, self.scales, self.tracks = pair, xn, scales, tracks
        self.to_cameras = to_cameras

    def fit(self, basis: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        P = self.to_cameras(self.pair, self.xn, basis)
        return [] if P is None else [(basis, P)]

    def squared_errors(self, model) -> np.ndarray:
        r, _ = track_residuals(model[1], self.xn, self.scales, self.tracks, fast=True)
        return r**2


def lmeds_block(pair: PairCameras, xn: np.ndarray, scales: np.ndarray, pixels_first: np.ndarray,
                candidates: np.ndarray, options: ProjectiveOptions,
                rng: np.random.Generator) -> tuple[BlockEstimate, np.ndarray]:
    """LMedS over 5-track subsamples for one block (§2.4.1, recon.robust.search).

    pair PairCameras of its B-1 consecutive pairs, xn (B, N, 2) normalized points of the block's views,
    scales (B,), pixels_first (N, 2) pixels in its first view (for bucketing),
    candidates (C,) tracks complete in the block and epipolar inliers.
    Returns (BlockEstimate with views unset, P (B, 3, 4) normalized coordinates).
    """
    # Eq. 4 sums over the N views: only tracks seen in all the block's views are
    # comparable (shorter tracks are judged after gluing, in _classify).
    evaluated = np.all(np.isfinite(xn[..., 0]), axis=0)
    tracks = np.flatnonzero(evaluated)
    groups = [candidates[g] for g in robust.bucket_indices(pixels_first[candidates],
                                                           buckets=options.buckets)]
    eq6 = draw_count(views=len(xn), outlier_fraction=options.outlier_fraction,
                     confidence=options.confidence)
    model = _BasisModel(pair, xn, scales, tracks, BASIS_CAMERAS[options.basis_cameras])
    found = robust.search(model, groups, draws=min(eq6, options.max_draws), rng=rng)
    if found.best is None:
        raise InputError("every drawn basis was degenerate (the tracks lie on a plane?)",
                         source="pixels")
    basis, P = found.best.model
    r, _ = track_residuals(P, xn, scales, tracks)
    inliers = np.zeros(xn.shape[1], bool)
    inliers[tracks] = _robust_inliers(r, found.best.score, options.inlier_sigmas)
    return BlockEstimate(np.zeros(0, int), basis, eq6, found.draws, found.degenerate,
                         found.best.score, inliers, evaluated, found.seconds), P


# ------------------------------------------------------------------ step 4

def glue_block(P_global: np.ndarray, placed: np.ndarray, xn: np.ndarray, views: np.ndarray,
               block: BlockEstimate, P_block: np.ndarray) -> None:
    """Carries a block's cameras into the global basis (§2.4.2), in place.

    P_global (V, 3, 4), placed (V,) bool (cameras already in the global basis),
    xn (V, N, 2), views (B,) and P_block (B, 3, 4) the block, block its LMedS result.
    The block's basis points intersected with the placed overlap cameras are
    H E_i, so P_global = P_block H^-1.
    """
    overlap = views[placed[views]]
    points = geo.intersect_rays(P_global[overlap], xn[overlap][:, block.basis])
    H = geo.basis_collineation(points)
    if H is None:
        raise InputError(f"the basis of block {views[0]}..{views[-1]} is degenerate in the "
                         f"overlap views {overlap.tolist()}", source="pixels")
    inverse = np.linalg.inv(H)
    for k, view in enumerate(views):
        if not placed[view]:
            camera = P_block[k] @ inverse
            P_global[view] = camera / np.linalg.norm(camera)
            placed[view] = True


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
    G = G.reshape(4, 4)
    for k, view in enumerate(views):
        if not placed[view]:
            camera = P_block[k] @ G
            P_global[view] = camera / np.linalg.norm(camera)
            placed[view] = True


def glue_by_points(P_global: np.ndarray, placed: np.ndarray, xn: np.ndarray,
                   views: np.ndarray, block: BlockEstimate, P_block: np.ndarray, *,
                   whiten: bool = False) -> None:
    """Like glue_block, with every inlier track complete in the block instead of its
    five basis points: each is intersected in the block's frame (all block views) and in
    the global frame (all placed views that see it), and H follows from the point
    pairs by a linear 4x4 DLT.  Many points average the noise of a short overlap
    baseline that makes the 5-point (basis) and the 2-camera (cameras) glues fragile."""
    tracks = np.flatnonzero(block.evaluated & block.inliers)
    block_points = geo.intersect_rays(P_block, xn[views][:, tracks])
    placed_views = np.flatnonzero(placed)
    global_points = geo.intersect_rays(P_global[placed_views], xn[placed_views][:, tracks])
    H = geo.collineation_dlt(block_points, global_points, max_ratio=0.9, whiten=whiten)
    if H is None:
        raise InputError(f"the tracks of block {views[0]}..{views[-1]} do not fix its "
                         f"collineation to the previous blocks", source="pixels")
    for k, view in enumerate(views):
        if not placed[view]:
            camera = P_block[k] @ np.linalg.inv(H)
            P_global[view] = camera / np.linalg.norm(camera)
            placed[view] = True


#: How consecutive blocks are glued (§2.4.2): name -> function(P_global, placed, xn,
#: views, BlockEstimate, P_block), in place.
def glue_by_whitened_points(P_global, placed, xn, views, block, P_block) -> None:
    """glue_by_points with both point sets whitened (geometry.whitening) before the DLT
    (the default; fountain-P11's blocks glue with it, bench_stratified fountain)."""
    glue_by_points(P_global, placed, xn, views, block, P_block, whiten=True)


GLUES = {"points": glue_by_points, "basis": glue_block, "cameras": glue_by_cameras,
         "whitened-points": glue_by_whitened_points}


# ------------------------------------------------------------------ step 5

class _Observations(NamedTuple):
    view: np.ndarray    # (M,)
    track: np.ndarray   # (M,) index into the refined points
    xn: np.ndarray      # (M, 2)
    scale: np.ndarray   # (M,)


def _observations(xn: np.ndarray, scales: np.ndarray, tracks: np.ndarray) -> _Observations:
    seen = np.all(np.isfinite(xn[:, tracks]), axis=-1)
    view, track = np.nonzero(seen)
    return _Observations(view, track, xn[view, tracks[track]], scales[view])


def _reprojection(P: np.ndarray, X: np.ndarray, obs: _Observations):
    """Residuals (M, 2) px, the homogeneous images h (M, 3)."""
    h = np.einsum("mij,mj->mi", P[obs.view], X[obs.track])
    return (h[:, :2] / h[:, 2:] - obs.xn) / obs.scale[:, None], h


def _bundle_blocks(P: np.ndarray, X: np.ndarray, obs: _Observations):
    """Residuals r (M, 2) px and their Jacobian blocks d r / d P_v (M, 2, 12)
    (row-major P) and d r / d X_i (M, 2, 4)."""
    r, h = _reprojection(P, X, obs)
    w = h[:, 2]
    # d(h0/h2, h1/h2)/dh (M, 2, 3), divided by the pixel scale.
    D = np.zeros((len(w), 2, 3))
    D[:, 0, 0] = D[:, 1, 1] = 1 / w
    D[:, :, 2] = -h[:, :2] / w[:, None]**2
    D /= obs.scale[:, None, None]
    dP = np.einsum("mrk,mj->mrkj", D, X[obs.track]).reshape(len(w), 2, 12)
    dX = np.einsum("mrk,mkj->mrj", D, P[obs.view])
    return r, dP, dX


def _shared_point_pairs(obs: _Observations) -> tuple[np.ndarray, np.ndarray]:
    """All ordered pairs (m1, m2) of observations of one point (for the Schur complement)."""
    order = np.argsort(obs.track, kind="stable")
    bounds = np.flatnonzero(np.diff(obs.track[order])) + 1
    first, second = [], []
    for group in np.split(order, bounds):
        first.append(np.repeat(group, len(group)))
        second.append(np.tile(group, len(group)))
    return np.concatenate(first), np.concatenate(second)


def _summing(index: np.ndarray, size: int) -> scipy.sparse.csr_matrix:
    """S (size, len(index)) with (S @ values)[k] = sum of values[index == k] (much
    faster than np.add.at)."""
    return scipy.sparse.csr_matrix((np.ones(len(index)), (index, np.arange(len(index)))),
                                   shape=(size, len(index)))


class _Structure(NamedTuple):
    """The fixed sparsity of a bundle problem: sums by view, by point, by view pair."""

    by_view: scipy.sparse.csr_matrix
    by_point: scipy.sparse.csr_matrix
    by_pair: scipy.sparse.csr_matrix
    pairs: tuple


def _structure(obs: _Observations, views: int, points: int) -> _Structure:
    m1, m2 = _shared_point_pairs(obs)
    return _Structure(_summing(obs.view, views), _summing(obs.track, points),
                      _summing(obs.view[m1] * views + obs.view[m2], views * views), (m1, m2))


def _schur_step(P, X, obs, structure: _Structure, damping):
    """One damped Gauss-Newton step (LM, Levenberg damping: the gauge directions
    have no curvature) by the Schur complement on the 4x4 point blocks (Triggs et
    al. 2000 §6.1): (U - W V^-1 W^T) dc = -gc + W V^-1 gp, dp = V^-1 (-gp - W^T dc)."""
    views, points = len(P), len(X)
    r, Jc, Jp = _bundle_blocks(P, X, obs)
    U = (structure.by_view @ (Jc.transpose(0, 2, 1) @ Jc).reshape(-1, 144)).reshape(
        views, 12, 12)
    V = (structure.by_point @ (Jp.transpose(0, 2, 1) @ Jp).reshape(-1, 16)).reshape(
        points, 4, 4)
    gc = structure.by_view @ (Jc.transpose(0, 2, 1) @ r[..., None])[..., 0]
    gp = structure.by_point @ (Jp.transpose(0, 2, 1) @ r[..., None])[..., 0]
    W = Jc.transpose(0, 2, 1) @ Jp                                     # (M, 12, 4)
    V_inverse = np.linalg.inv(V + damping * np.eye(4))
    Y = W @ V_inverse[obs.track]                                       # W V^-1
    m1, m2 = structure.pairs
    S = -(structure.by_pair @ (Y[m1] @ W[m2].transpose(0, 2, 1)).reshape(-1, 144))
    S = S.reshape(views, views, 12, 12)
    S[np.arange(views), np.arange(views)] += U + damping * np.eye(12)
    b = -gc + structure.by_view @ (Y @ gp[obs.track][..., None])[..., 0]
    S = S.transpose(0, 2, 1, 3).reshape(12 * views, 12 * views)
    dc = np.linalg.solve(S, b.ravel()).reshape(views, 12)
    rhs = -gp - structure.by_point @ (dc[obs.view][:, None, :] @ W)[:, 0]
    dp = (V_inverse @ rhs[..., None])[..., 0]
    return dc.reshape(views, 3, 4), dp


def bundle_adjust(P: np.ndarray, X: np.ndarray, obs: _Observations, *,
                  max_iterations: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Projective bundle adjustment (§2.5.2): P (V, 3, 4), X (T, 4) -> refined
    (P, X, iterations), minimizing the pixel reprojection error of `obs` by
    Levenberg-Marquardt with the Schur complement over the points.  Over-
    parameterized as the paper's (12 + 4 per camera and point; "the minimization
    converges because of the nice properties of LM"): the scale of every P and X
    is reset to 1 after each step, which leaves the residuals unchanged."""
    P, X = geo.unit_rows(P.reshape(len(P), 12)).reshape(P.shape), geo.unit_rows(X)
    structure = _structure(obs, len(P), len(X))
    r, Jc, Jp = _bundle_blocks(P, X, obs)
    # Start at 1e-4 of the mean curvature (the diagonal of J^T J).
    damping = 1e-4 * (np.sum(Jc**2) + np.sum(Jp**2)) / (12 * len(P) + 4 * len(X))
    cost = float(np.sum(r**2))
    iterations = 0
    while iterations < max_iterations:
        iterations += 1
        dc, dp = _schur_step(P, X, obs, structure, damping)
        P_new = geo.unit_rows((P + dc).reshape(len(P), 12)).reshape(P.shape)
        X_new = geo.unit_rows(X + dp)
        new_cost = float(np.sum(_reprojection(P_new, X_new, obs)[0]**2))
        if new_cost < cost:
            converged = cost - new_cost < _BUNDLE_RELATIVE_DECREASE * cost
            P, X, cost = P_new, X_new, new_cost
            damping /= 3.0
            if converged:
                break
        else:
            damping *= 4.0
            if damping > 1e12:
                break
    return P, X, iterations


def _pairs_with_tracks(seen: np.ndarray) -> list[tuple[int, int, np.ndarray]]:
    views = len(seen)
    pairs = []
    for a in range(views):
        for b in range(a + 1, views):
            common = np.flatnonzero(seen[a] & seen[b])
            if len(common) >= MIN_PAIR_TRACKS:
                pairs.append((a, b, common))
    return pairs


def epipolar_adjust(P: np.ndarray, xn: np.ndarray, scales: np.ndarray, *,
                    max_iterations: int) -> tuple[np.ndarray, int]:
    """Epipolar line adjustment (§2.5.1): the cameras P (V, 3, 4) minimizing the
    distances (px) of every point to the epipolar line of its correspondent, over
    all pairs of views sharing >= 8 tracks of xn (V, T, 2).  -> (P, evaluations)."""
    views = len(P)
    pairs = _pairs_with_tracks(np.all(np.isfinite(xn), axis=-1))

    def residuals(params):
        cameras = params.reshape(views, 3, 4)
        parts = [_GAUGE_WEIGHT * (np.sum(params.reshape(views, 12)**2, axis=1) - 1)]
        for a, b, common in pairs:
            F = fundamental_from_projections(cameras[a], cameras[b])
            d = symmetric_epipolar_distance(F, xn[a, common], xn[b, common])
            parts.append((d / scales[[b, a]]).ravel())
        return np.concatenate(parts)

    sparsity = [np.kron(np.eye(views), np.ones((1, 12)))]
    for a, b, common in pairs:
        block = np.zeros((2 * len(common), views * 12))
        block[:, a * 12:(a + 1) * 12] = block[:, b * 12:(b + 1) * 12] = 1
        sparsity.append(block)
    solution = scipy.optimize.least_squares(
        residuals, geo.unit_rows(P.reshape(views, 12)).ravel(), method="trf", x_scale="jac",
        jac_sparsity=scipy.sparse.csr_matrix(np.vstack(sparsity)), max_nfev=max_iterations)
    return solution.x.reshape(views, 3, 4), int(solution.nfev)


def _rms(P: np.ndarray, X: np.ndarray, obs: _Observations) -> float:
    r, _ = _reprojection(P, X, obs)
    return float(np.sqrt(np.mean(np.sum(r**2, axis=1))))


def _refine_bundle(P, xn, scales, tracks, options):
    obs = _observations(xn, scales, tracks)
    X = geo.intersect_rays(P, xn[:, tracks])
    before = _rms(P, X, obs)
    P, X, iterations = bundle_adjust(P, X, obs, max_iterations=options.max_iterations)
    return P, X, Refinement("bundle", iterations, before, _rms(P, X, obs))


def _refine_epipolar(P, xn, scales, tracks, options):
    obs = _observations(xn, scales, tracks)
    before = _rms(P, geo.intersect_rays(P, xn[:, tracks]), obs)
    P, iterations = epipolar_adjust(P, xn[:, tracks], scales,
                                    max_iterations=options.max_iterations)
    X = geo.intersect_rays(P, xn[:, tracks])
    return P, X, Refinement("epipolar", iterations, before, _rms(P, X, obs))


def _refine_none(P, xn, scales, tracks, options):
    obs = _observations(xn, scales, tracks)
    X = geo.intersect_rays(P, xn[:, tracks])
    rms = _rms(P, X, obs)
    return P, X, Refinement("none", 0, rms, rms)


#: §2.5's refinements: name -> (P, xn, scales, tracks, options) -> (P, X, Refinement).
REFINEMENTS = {"bundle": _refine_bundle, "epipolar": _refine_epipolar, "none": _refine_none}


# ------------------------------------------------------------------ driver

def refine_block(P: np.ndarray, xn: np.ndarray, scales: np.ndarray, rejected: np.ndarray,
                 options: ProjectiveOptions) -> np.ndarray:
    """Bundle adjustment of one block before it is glued: P (B, 3, 4) its LMedS
    cameras, xn (B, N, 2), scales (B,), rejected (N,) its LMedS outliers.  Every track
    seen >= 2 times in the block is judged by _classify's rule (mean distance per view
    against the robust threshold); the inliers refine the cameras.  The LMedS cameras
    rest on the few tracks seen in all the block's views and on five noisy basis
    points; gluing them unrefined left fountain-P11's bundle adjustment in a wrong
    minimum (bench_stratified fountain)."""
    views_seen = np.sum(np.all(np.isfinite(xn), axis=-1), axis=0)
    tracks = np.flatnonzero((views_seen >= 2) & ~rejected)
    r, _ = track_residuals(P, xn, scales, tracks)
    r = r / views_seen[tracks]
    tracks = tracks[_robust_inliers(r, float(np.median(r**2)), options.inlier_sigmas)]
    if len(tracks) < options.min_block_tracks:
        return P
    obs = _observations(xn, scales, tracks)
    refined, _, _ = bundle_adjust(P, geo.intersect_rays(P, xn[:, tracks]), obs,
                                  max_iterations=options.max_iterations)
    return refined / np.linalg.norm(refined, axis=(1, 2), keepdims=True)


def _glued_cameras(pixels, xn, norm, options, rng):
    pair = pair_cameras(pixels, norm, outlier_fraction=options.pair_outlier_fraction,
                        confidence=options.confidence, seed=options.seed)
    seen = np.all(np.isfinite(pixels), axis=-1)
    usable = seen & pair.epipolar_inliers
    blocks = plan_blocks(usable, min_tracks=options.min_block_tracks)
    P = np.full((len(pixels), 3, 4), np.nan)
    placed = np.zeros(len(pixels), bool)
    estimates = []
    for views in blocks:
        candidates = np.flatnonzero(np.all(usable[views], axis=0))
        block_pairs = PairCameras(pair.F[views[:-1]], pair.cameras[views[:-1]],
                                  pair.epipolar_inliers)
        estimate, P_block = lmeds_block(block_pairs, xn[views], norm.scales[views],
                                        pixels[views[0]], candidates, options, rng)
        if options.refine_blocks and len(blocks) > 1:
            P_block = refine_block(P_block, xn[views], norm.scales[views],
                                   estimate.evaluated & ~estimate.inliers, options)
        estimates.append(estimate._replace(views=views))
        if not placed.any():
            P[views], placed[views] = P_block, True
        else:
            GLUES[options.glue](P, placed, xn, views, estimate, P_block)
    return P, estimates


def _classify(P, xn, scales, estimates, options) -> np.ndarray:
    """Tracks judged outliers by a block stay outliers; all tracks with >= 2 views
    are judged again with the glued cameras by the same LMedS rule, on the mean
    distance per view r_i / n_i (tracks of different lengths are then comparable)."""
    views_seen = np.sum(np.all(np.isfinite(xn), axis=-1), axis=0)
    rejected = np.zeros(xn.shape[1], bool)
    for estimate in estimates:
        rejected |= estimate.evaluated & ~estimate.inliers
    tracks = np.flatnonzero(views_seen >= 2)
    r, _ = track_residuals(P, xn, scales, tracks)
    r = r / views_seen[tracks]
    inliers = np.zeros(xn.shape[1], bool)
    inliers[tracks] = _robust_inliers(r, float(np.median(r**2)), options.inlier_sigmas)
    return inliers & ~rejected


def _track_rms(P, xn, scales) -> tuple[np.ndarray, np.ndarray]:
    points = geo.intersect_rays(P, xn)
    d = geo.distances(P, points, xn) / scales[:, None]
    with np.errstate(invalid="ignore"):
        return np.sqrt(np.nanmean(d**2, axis=0)), points


def _refine_with_rejection(P, xn, scales, inliers, options):
    """Refinement, then re-judging every track by its RMS against the robust
    threshold (ProjectiveOptions.rejection_rounds) and refining again with the new
    inliers, until the set is stable."""
    inliers = inliers.copy()
    seen_twice = np.sum(np.all(np.isfinite(xn), axis=-1), axis=0) >= 2
    refine = REFINEMENTS[options.refinement]
    first_rms = None
    for _ in range(options.rejection_rounds + 1):
        P, X, refinement = refine(P, xn, scales, np.flatnonzero(inliers), options)
        P = P / np.linalg.norm(P, axis=(1, 2), keepdims=True)
        first_rms = refinement.rms_before_px if first_rms is None else first_rms
        track_rms, _ = _track_rms(P, xn, scales)
        threshold = options.inlier_sigmas * robust.MAD_TO_SIGMA * np.median(track_rms[inliers])
        # Rejects, and re-admits tracks the noisy LMedS cameras misjudged.
        judged = seen_twice & (track_rms <= threshold)
        if np.array_equal(judged, inliers):
            break
        inliers = judged
        if inliers.sum() < options.min_block_tracks:
            raise InputError(f"only {inliers.sum()} tracks survive outlier rejection",
                             source="pixels")
    else:
        P, X, refinement = refine(P, xn, scales, np.flatnonzero(inliers), options)
        P = P / np.linalg.norm(P, axis=(1, 2), keepdims=True)
    return P, X, inliers, refinement._replace(rms_before_px=first_rms)


def projective_structure(pixels, *, options: ProjectiveOptions = ProjectiveOptions()
                         ) -> ProjectiveStructure:
    """Seed 000 §2 from point tracks.

    pixels  (V, N, 2) track i's pixel in view v, NaN where not observed; V >= 2,
            consecutive views sharing >= 8 tracks, blocks >= options.min_block_tracks
    Returns ProjectiveStructure (outliers marked, not used by the refinement).
    """
    pixels = _checked_pixels(pixels)
    options = _checked_options(options)
    norm = geo.normalization(pixels)
    xn = norm.apply(pixels)
    rng = np.random.default_rng(options.seed)
    P, estimates = _glued_cameras(pixels, xn, norm, options, rng)
    inliers = _classify(P, xn, norm.scales, estimates, options)
    P, X, inliers, refinement = _refine_with_rejection(P, xn, norm.scales, inliers, options)
    track_rms, _ = _track_rms(P, xn, norm.scales)
    tracks = np.flatnonzero(inliers)
    points = np.full((pixels.shape[1], 4), np.nan)
    points[tracks] = geo.unit_rows(X)
    P_pixels = norm.to_pixels(P)
    # Homogeneous points are unchanged by the per-view image normalization.
    return ProjectiveStructure(P_pixels / np.linalg.norm(P_pixels, axis=(1, 2), keepdims=True),
                               points, inliers, track_rms, tuple(estimates), refinement)
