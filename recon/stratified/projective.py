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
   tracks (block_refinement.py, ProjectiveOptions.refine_blocks), from each of
   the few best LMedS bases (a locally optimized LMedS: the best refined block
   wins); then its tracks
   intersected with the cameras already placed give the collineation between the
   two bases (§2.4.2; by default all its inlier tracks and a whitened 4x4 DLT, or
   its 5 basis points, or the overlap cameras); the block's cameras are carried
   over by it.
5. Refinement of the inliers only (refinement.py, REFINEMENTS; §2.5: outliers are
   marked, never used): the projective bundle adjustment (§2.5.2) or the epipolar
   line adjustment (§2.5.1), then outlier rejection and refinement again.

Outliers are judged per observation (observations.py) at every stage after the
pairs' F: a wrong image point is removed and its track kept when its other
observations agree; a track is dropped only when fewer than two of them remain.
The pairs' F rejects matches, not observations (which of the two points is wrong
it cannot tell): those tracks are only kept out of the bases.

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
from rigcal.recon.stratified import observations as ob
from rigcal.recon.stratified.block_refinement import best_refined_block, masked, usable_tracks
from rigcal.recon.stratified.glue import GLUES
from rigcal.recon.stratified.refinement import REFINEMENTS, Refinement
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
    refine_blocks      bundle-adjust each block before gluing it (`refine_block`), from
                       each of its `refined_bases` best LMedS bases, keeping the best:
                       fountain-P11 and the VGG house need it
    refined_bases      how many of the best LMedS bases of a block are refined (the
                       VGG house's block 5..8: the best LMedS score refined into a
                       wrong minimum, 3-5 px, for 2 of 3 seeds; the best of 5 never)
    false_alarm        probability that a clean observation is judged an outlier
                       (observations.py)
    min_view_fraction  a view keeping fewer of its observations than this fraction
                       is refused: its camera, not its points, is wrong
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
    refined_bases: int = 5
    false_alarm: float = ob.FALSE_ALARM
    min_view_fraction: float = 0.5
    seed: int = 0


class BlockEstimate(NamedTuple):
    """One block's LMedS result.

    views        (B,) its views, consecutive
    basis        (5,) the tracks of the winning projective basis
    draws_eq6    m of eq. 6 for B views
    draws        subsamples evaluated (min(m, max_draws))
    degenerate   subsamples skipped (four of the five points coplanar)
    median_r2    the winning median of r_i^2 (eq. 5), px^2
    inliers      (N,) bool, tracks this block judged inliers (>= 2 observations kept
                 once refined, else eq. 4's LMedS verdict on the evaluated tracks)
    evaluated    (N,) bool, tracks seen in all its views (scored by eq. 4)
    seconds      wall-clock time of the LMedS loop (for the throughput benchmark)
    observation_inliers  (B, N) bool, the observations the refined block kept (None
                 when it was not refined)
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
    observation_inliers: np.ndarray | None = None


class ProjectiveStructure(NamedTuple):
    """Cameras and points up to one collineation of space.

    P              (V, 3, 4) pixel cameras, unit Frobenius norm
    points         (N, 4) homogeneous points, unit norm; NaN rows for outliers and
                   tracks seen fewer than twice
    inliers        (N,) bool, tracks reconstructed (>= 2 observations kept)
    track_rms_px   (N,) RMS reprojection error per track over its kept observations
                   (px; for a dropped track over all of them, intersected with the
                   final cameras, for inspection)
    blocks         tuple of BlockEstimate
    refinement     Refinement
    observation_inliers  (V, N) bool, the observations used (None: every observation
                   of an inlier track, `used`)
    observation_error_px (V, N) distance of each observation to its track's point
                   (px; NaN where unobserved or the track is dropped)
    sigma_px       the robust image noise of the final outlier test (px)
    """

    P: np.ndarray
    points: np.ndarray
    inliers: np.ndarray
    track_rms_px: np.ndarray
    blocks: tuple
    refinement: Refinement
    observation_inliers: np.ndarray | None = None
    observation_error_px: np.ndarray | None = None
    sigma_px: float = float("nan")

    def used(self, pixels) -> np.ndarray:
        """(V, N) bool: the observations of pixels (V, N, 2) the structure rests on."""
        seen = np.all(np.isfinite(np.asarray(pixels, dtype=float)), axis=-1)
        kept = self.inliers[None] if self.observation_inliers is None else \
            self.observation_inliers
        return seen & kept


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
    if options.refined_bases < 1:
        raise InputError(f"must be >= 1, got {options.refined_bases}",
                         source="refined_bases")
    if not 0.0 < options.false_alarm < 1.0:
        raise InputError(f"must be in (0, 1), got {options.false_alarm}",
                         source="false_alarm")
    if not 0.0 <= options.min_view_fraction <= 1.0:
        raise InputError(f"must be in [0, 1], got {options.min_view_fraction}",
                         source="min_view_fraction")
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
                rng: np.random.Generator) -> tuple[BlockEstimate, list[np.ndarray]]:
    """LMedS over 5-track subsamples for one block (§2.4.1, recon.robust.search).

    pair PairCameras of its B-1 consecutive pairs, xn (B, N, 2) normalized points of the block's views,
    scales (B,), pixels_first (N, 2) pixels in its first view (for bucketing),
    candidates (C,) tracks complete in the block and epipolar inliers.
    Returns (BlockEstimate of the best basis, views unset; the cameras (B, 3, 4),
    normalized coordinates, of the options.refined_bases best bases, best first).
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
    found = robust.search(model, groups, draws=min(eq6, options.max_draws), rng=rng,
                          keep=options.refined_bases)
    if found.best is None:
        raise InputError("every drawn basis was degenerate (the tracks lie on a plane?)",
                         source="pixels")
    basis, P = found.best.model
    r, _ = track_residuals(P, xn, scales, tracks)
    inliers = np.zeros(xn.shape[1], bool)
    inliers[tracks] = _robust_inliers(r, found.best.score, options.inlier_sigmas)
    return BlockEstimate(np.zeros(0, int), basis, eq6, found.draws, found.degenerate,
                         found.best.score, inliers, evaluated, found.seconds), \
        [h.model[1] for h in found.ranked]


# ------------------------------------------------------------------ driver

def _glued_cameras(pixels, xn, norm, options, rng):
    """Every block's cameras in one projective frame (steps 1-4) -> (P (V, 3, 4),
    [BlockEstimate], rejected (V, N) bool: observations some block left out)."""
    pair = pair_cameras(pixels, norm, outlier_fraction=options.pair_outlier_fraction,
                        confidence=options.confidence, seed=options.seed)
    seen = np.all(np.isfinite(pixels), axis=-1)
    usable = seen & pair.epipolar_inliers
    blocks = plan_blocks(usable, min_tracks=options.min_block_tracks)
    P = np.full((len(pixels), 3, 4), np.nan)
    placed = np.zeros(len(pixels), bool)
    rejected = np.zeros(seen.shape, bool)
    estimates = []
    for views in blocks:
        candidates = np.flatnonzero(np.all(usable[views], axis=0))
        block_pairs = PairCameras(pair.F[views[:-1]], pair.cameras[views[:-1]],
                                  pair.epipolar_inliers)
        estimate, ranked = lmeds_block(block_pairs, xn[views], norm.scales[views],
                                       pixels[views[0]], candidates, options, rng)
        P_block = ranked[0]
        if options.refine_blocks:
            P_block, verdict = best_refined_block(ranked, xn[views], norm.scales[views],
                                                  options)
            judged = seen[views] & (seen[views].sum(axis=0) >= 2)[None]
            rejected[views] |= judged & ~verdict.inliers
            estimate = estimate._replace(inliers=usable_tracks(verdict),
                                         observation_inliers=verdict.inliers)
        estimate = estimate._replace(views=views)
        estimates.append(estimate)
        if not placed.any():
            P[views], placed[views] = P_block, True
        else:
            GLUES[options.glue](P, placed, masked(xn, ~rejected), views, estimate, P_block)
    return P, estimates, rejected


def _block_rejected(xn, estimates) -> np.ndarray:
    """(V, N) observations the blocks' LMedS verdicts left out, for blocks that were
    not refined (those give whole tracks: each of their observations in the block)."""
    rejected = np.zeros(xn.shape[:2], bool)
    for e in estimates:
        if e.observation_inliers is None:
            rejected[e.views] |= (e.evaluated & ~e.inliers)[None]
    return rejected & np.all(np.isfinite(xn), axis=-1)


def _track_rms(P, xn, scales, kept) -> np.ndarray:
    """(N,) RMS distance (px) of the kept (V, N) observations to their track's point
    (all the observations of a track with < 2 kept, for inspection)."""
    seen = np.all(np.isfinite(xn), axis=-1)
    kept = np.where((kept.sum(axis=0) >= 2)[None], kept, seen)
    points = geo.intersect_rays(P, masked(xn, kept))
    d = np.where(kept, geo.distances(P, points, xn) / scales[:, None], np.nan)
    with np.errstate(invalid="ignore"):
        return np.sqrt(np.nanmean(d**2, axis=0))


def _checked_views(kept: np.ndarray, seen: np.ndarray, options: ProjectiveOptions) -> None:
    """Refuses a view that keeps fewer than options.min_view_fraction of its
    observations: its camera is wrong (a failed block or glue), not its points."""
    fraction = kept.sum(axis=1) / np.maximum(seen.sum(axis=1), 1)
    bad = np.flatnonzero(fraction < options.min_view_fraction)
    if len(bad):
        shares = ", ".join(f"view {v}: {fraction[v]:.0%}" for v in bad)
        raise InputError(f"the reconstruction leaves out most observations of some views "
                         f"({shares} kept; at least {options.min_view_fraction:.0%} "
                         f"needed): their cameras are wrong (a block or its glue failed; "
                         f"try another --min-block-tracks or --seed)", source="pixels")


def _refine(P, xn, scales, kept, options):
    refine = REFINEMENTS[options.refinement]
    tracks = np.flatnonzero(kept.sum(axis=0) >= 2)
    if len(tracks) < options.min_block_tracks:
        raise InputError(f"only {len(tracks)} tracks survive outlier rejection",
                         source="pixels")
    P, X, refinement = refine(P, masked(xn, kept), scales, tracks, options.max_iterations)
    return P / np.linalg.norm(P, axis=(1, 2), keepdims=True), X, refinement


def _refine_with_rejection(P, xn, scales, verdict, options):
    """Refinement of the kept observations, then every observation judged again
    (observations.judge: rejects, and re-admits those the glued cameras misjudged)
    and the refinement rerun, until the set is stable (at most
    ProjectiveOptions.rejection_rounds times).  -> (P, X (T, 4) points of the tracks
    with >= 2 kept observations, kept (V, N) the observations P and X rest on,
    Refinement)."""
    seen = np.all(np.isfinite(xn), axis=-1)
    first_rms = None
    for _ in range(options.rejection_rounds + 1):
        P, X, refinement = _refine(P, xn, scales, verdict.inliers, options)
        first_rms = refinement.rms_before_px if first_rms is None else first_rms
        judged = ob.judge(P, xn, scales, seen, false_alarm=options.false_alarm)
        if np.array_equal(judged.inliers, verdict.inliers):
            break
        verdict = judged
    else:
        P, X, refinement = _refine(P, xn, scales, verdict.inliers, options)
    return P, X, verdict.inliers, refinement._replace(rms_before_px=first_rms)


def _basis_frame(P, points, basis):
    """Cameras (V, 3, 4) and points (N, 4) moved to the frame where the first block's
    basis tracks (5,) are E1..E5 (eq. 3's frame, the LMedS cameras'): the bundle
    adjustments leave the projective gauge free, and the upgrade's algebraic
    estimates and conditioning tests (points and plane at infinity, axes) read the
    frame (the VGG house's were refused in frames the repeated adjustments had
    skewed).  Unchanged if a basis track was dropped."""
    if not np.all(np.isfinite(points[basis])):
        return P, points
    H = geo.collineation(points[basis], geo.CANONICAL_BASIS)
    if H is None:
        return P, points
    P = P @ np.linalg.inv(H)
    return P / np.linalg.norm(P, axis=(1, 2), keepdims=True), geo.unit_rows(points @ H.T)


def projective_structure(pixels, *, options: ProjectiveOptions = ProjectiveOptions()
                         ) -> ProjectiveStructure:
    """Seed 000 §2 from point tracks.

    pixels  (V, N, 2) track i's pixel in view v, NaN where not observed; V >= 2,
            consecutive views sharing >= 8 tracks, blocks >= options.min_block_tracks
    Returns ProjectiveStructure (outliers marked per observation, not used by the
    refinement).
    """
    pixels = _checked_pixels(pixels)
    options = _checked_options(options)
    norm = geo.normalization(pixels)
    xn = norm.apply(pixels)
    rng = np.random.default_rng(options.seed)
    P, estimates, rejected = _glued_cameras(pixels, xn, norm, options, rng)
    seen = np.all(np.isfinite(xn), axis=-1)
    candidates = seen & ~rejected & ~_block_rejected(xn, estimates)
    verdict = ob.judge(P, xn, norm.scales, candidates, false_alarm=options.false_alarm)
    P, X, kept, refinement = _refine_with_rejection(P, xn, norm.scales, verdict, options)
    _checked_views(kept, seen, options)
    inliers = kept.sum(axis=0) >= 2
    points = np.full((pixels.shape[1], 4), np.nan)
    points[inliers] = geo.unit_rows(X)
    P, points = _basis_frame(P, points, estimates[0].basis)
    P_pixels = norm.to_pixels(P)
    # Homogeneous points are unchanged by the per-view image normalization.
    return ProjectiveStructure(P_pixels / np.linalg.norm(P_pixels, axis=(1, 2), keepdims=True),
                               points, inliers, _track_rms(P, xn, norm.scales, kept),
                               tuple(estimates), refinement, kept,
                               ob.errors(P, xn, norm.scales, kept),
                               ob.robust_sigma(P, xn, norm.scales, kept))
