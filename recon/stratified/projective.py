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
4. Gluing (glue.py, GLUES): each block is first bundle-adjusted on its own
   tracks (`refine_block`, ProjectiveOptions.refine_blocks); then its tracks
   intersected with the cameras already placed give the collineation between the
   two bases (§2.4.2; by default all its inlier tracks and a whitened 4x4 DLT, or
   its 5 basis points, or the overlap cameras); the block's cameras are carried
   over by it.
5. Refinement of the inliers only (refinement.py, REFINEMENTS; §2.5: outliers are
   marked, never used): the projective bundle adjustment (§2.5.2) or the epipolar
   line adjustment (§2.5.1), then outlier rejection and refinement again.

All of it runs in per-view Hartley-normalized image coordinates (conditioning);
distances are converted back to pixels, and results are in pixels.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from rigcal.calib import _validation as check
from rigcal.errors import InputError
from rigcal.recon import robust
from rigcal.recon.stratified import eq3
from rigcal.recon.stratified import geometry as geo
from rigcal.recon.stratified.glue import GLUES
from rigcal.recon.stratified.refinement import (REFINEMENTS, Refinement, bundle_adjust,
                                                observations)
from rigcal.recon.weak.fundamental import canonical_cameras, degeneracy, robust_fundamental

#: Points of a projective basis (seed 000 eq. 3).
BASIS_SIZE = 5
#: A fundamental matrix needs 8 matches.
MIN_PAIR_TRACKS = 8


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
    obs = observations(xn, scales, tracks)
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
        P, X, refinement = refine(P, xn, scales, np.flatnonzero(inliers),
                                  options.max_iterations)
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
        P, X, refinement = refine(P, xn, scales, np.flatnonzero(inliers),
                                  options.max_iterations)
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
