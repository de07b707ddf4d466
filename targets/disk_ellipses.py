"""Ellipses of a disk target's image (CamCal §3 a–c): closed edge chains (targets.edges),
one ellipse per chain (targets.ellipse, targets.ellipse_batch), refined by the fit that
DiskOptions.fit names (targets.ellipse_intensity for the default grey-level fit).
"""
from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from rigcal.errors import InputError
from rigcal.targets import edges as edge_lib
from rigcal.targets import ellipse_batch, ellipse_intensity


@dataclasses.dataclass(frozen=True)
class DiskOptions:
    """Disk detector options.

    edges           CamCal's edge/chain options (targets.edges.EdgeOptions)
    fit             "intensity" (blurred-ellipse model fitted to the grey levels, default),
                    "dual" (gradient dual conic) or "edges" (edge points only); each
                    refines the edge-point fit, and bench/disks.py measures all three
    max_fit_rms     chains whose edge points are farther (rms, pixels) from their ellipse
                    are no ellipse
    min_semi_minor  smallest semi-minor axis kept, pixels
    match_tolerance neighbour search radius when growing a lattice, fraction of the step
    """

    edges: edge_lib.EdgeOptions = edge_lib.EdgeOptions()
    fit: str = "intensity"
    max_fit_rms: float = 0.5
    min_semi_minor: float = 2.5
    match_tolerance: float = 0.3

    def __post_init__(self):
        if self.fit not in FITTERS:
            raise InputError(f"must be one of {', '.join(FITTERS)}, got {self.fit!r}", field="fit")
        for name in ("max_fit_rms", "min_semi_minor", "match_tolerance"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise InputError(f"must be a positive number, got {value!r}", field=name)

    def as_json(self) -> dict:
        return {"blur_size": self.edges.blur_size, "min_distance": self.edges.min_distance,
                "closure_gap": self.edges.closure_gap, "low_threshold": self.edges.low_threshold,
                "high_threshold": self.edges.high_threshold, "fit": self.fit,
                "max_fit_rms": self.max_fit_rms, "min_semi_minor": self.min_semi_minor,
                "match_tolerance": self.match_tolerance}


class Ellipses(NamedTuple):
    """K ellipses found in an image: params (K, 5) (targets.ellipse), covariances (K, 2, 2)
    of the centres (px^2), rms (K,) edge-point distance to the ellipse (px)."""

    params: np.ndarray
    covariances: np.ndarray
    rms: np.ndarray

    def __len__(self) -> int:
        return len(self.params)


# ----------------------------------------------------------------------------- ellipse fitting

def _fit_edges(params: np.ndarray, covariances: np.ndarray, grads, half_widths):
    return params, covariances


def _fit_dual(params: np.ndarray, covariances: np.ndarray, grads, half_widths):
    """Dual-conic fits (K, 5) on the gradients of the blur zones (CamCal's `-b`, half widths
    (K,)) around the edge fits params (K, 5) (each zone is centred on its edge fit, within
    ~0.02 px of the truth: symmetric enough). An edge fit is kept where its zone has fewer
    than 12 pixels or its gradients disagree with its edges (centre moved > 1 px). The
    covariances (K, 2, 2) stay the edge fit's: the dual fit's residuals are not noise."""
    pixels, counts = ellipse_intensity.ring_pixels(params, half_widths, grads.magnitude.shape)
    g = np.column_stack([grads.gx[pixels[:, 1], pixels[:, 0]],
                         grads.gy[pixels[:, 1], pixels[:, 0]]])
    starts = np.concatenate([[0], np.cumsum(counts)])
    dual, _ = ellipse_batch.fit_dual_batch(pixels.astype(float), g, starts, initial=params)
    good = (counts >= 12) & np.all(np.isfinite(dual), axis=1)
    good[good] = np.linalg.norm(dual[good, :2] - params[good, :2], axis=1) <= 1.0
    return np.where(good[:, None], dual, params), covariances


# where the intensity fit starts its edge blur, px (it estimates it: the benchmark's
# 0.5-1.5 px blurred renders converge from here in 2 steps)
_START_BLUR_PX = 1.0


def _fit_intensity(params: np.ndarray, covariances: np.ndarray, grads, half_widths):
    """Blurred-ellipse fits (K, 5) and their centre covariances (K, 2, 2) from the
    unsmoothed grey levels of zones (half widths (K,)) around the edge fits params (K, 5)
    (targets.ellipse.fit_intensity_image); an edge fit (and its covariance) is kept where
    a fit fails or moves its centre > 1 px."""
    if grads.grey is None:
        raise InputError("the intensity fit needs the image the gradients came from",
                         field="grads")
    fits, counts = ellipse_intensity.fit_intensity_image(grads.grey, params, half_widths,
                                                   sigma=_START_BLUR_PX)
    good = (counts >= 12) & np.all(np.isfinite(fits.params), axis=1)
    good[good] = np.linalg.norm(fits.params[good, :2] - params[good, :2], axis=1) <= 1.0
    good &= np.all(np.isfinite(fits.covariances), axis=(1, 2))
    return (np.where(good[:, None], fits.params, params),
            np.where(good[:, None, None], fits.covariances, covariances))


class Fitter(NamedTuple):
    """A centre refinement: refine(edge fits (K, 5), their centre covariances (K, 2, 2),
    gradients, zone half widths (K,)) -> (params (K, 5), centre covariances (K, 2, 2));
    zone_factor: its zone's half width in units of CamCal's `-b` (always
    capped at half the gap to the next ellipse)."""

    refine: Callable
    zone_factor: float


# The intensity fit's zone reaches 2 -b: the flat grey levels either side of the edge
# separate the shading gain from a shift of the ellipse (with 1 -b, bench/disks.py'
# 60-degree RMS is 0.019 px, with 2 -b 0.015 px; 3 -b gains < 0.001 px for 2x the pixels).
FITTERS = {"edges": Fitter(_fit_edges, 1.0), "dual": Fitter(_fit_dual, 1.0),
           "intensity": Fitter(_fit_intensity, 2.0)}


def _select_runs(starts: np.ndarray, keep: np.ndarray):
    """(row mask (N,), starts (k+1,)) of the runs of a segmented array that `keep` (K,) keeps."""
    counts = np.diff(starts)
    return np.repeat(keep, counts), np.concatenate([[0], np.cumsum(counts[keep])]).astype(int)


def fit_chain_set(chains: edge_lib.ChainSet, options: DiskOptions):
    """(index (k,) of the chains that are ellipses, their edge-point EllipseFits): the
    direct fit, 4 Gauss–Newton steps on the Sampson distances, and the rms / size tests."""
    if len(chains) == 0:
        return np.zeros(0, int), None
    direct = ellipse_batch.fit_direct_batch(chains.points, chains.starts)
    finite = np.nonzero(np.all(np.isfinite(direct), axis=1))[0]
    rows, starts = _select_runs(chains.starts, np.isin(np.arange(len(chains)), finite))
    fits = ellipse_batch.refine_geometric_batch(chains.points[rows], starts, direct[finite],
                                              iterations=4)
    ok = (np.all(np.isfinite(fits.params), axis=1) & (fits.rms <= options.max_fit_rms)
          & (fits.params[:, 3] >= options.min_semi_minor))
    return finite[ok], ellipse_batch.EllipseFits(fits.params[ok], fits.covariances[ok],
                                               fits.rms[ok], fits.counts[ok])


def _radius_towards(params: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """(K,) distance from the centre to the ellipse along +-direction: params (K, 5),
    unit directions (K, 2)."""
    c, s = np.cos(params[:, 4]), np.sin(params[:, 4])
    u = c * directions[:, 0] + s * directions[:, 1]
    v = -s * directions[:, 0] + c * directions[:, 1]
    return 1.0 / np.sqrt((u / params[:, 2]) ** 2 + (v / params[:, 3]) ** 2)


def _edge_gaps(params: np.ndarray, *, similar_size_only: bool = False) -> np.ndarray:
    """(K,) smallest distance from each ellipse's edge to another ellipse's edge, pixels,
    along the lines joining their centres (inf when alone). similar_size_only: only
    neighbours within 3/4..4/3 of its size count (CamCal's `-l` test; the orientation dot,
    half a disk, sits closer to its four disks by design and is exempt)."""
    if len(params) < 2:
        return np.full(len(params), np.inf)
    k = min(7, len(params))
    dist, idx = cKDTree(params[:, :2]).query(params[:, :2], k=k)
    i = np.repeat(np.arange(len(params)), k - 1)
    j = idx[:, 1:].ravel()
    d = np.maximum(dist[:, 1:].ravel(), 1e-12)
    direction = (params[j, :2] - params[i, :2]) / d[:, None]
    gap = d - _radius_towards(params[i], direction) - _radius_towards(params[j], direction)
    if similar_size_only:
        sizes = np.sqrt(params[:, 2] * params[:, 3])
        gap = np.where(np.abs(np.log(sizes[i] / sizes[j])) <= np.log(4 / 3), gap, np.inf)
    gaps = np.full(len(params), np.inf)
    np.minimum.at(gaps, i, gap)
    np.minimum.at(gaps, j, gap)
    return gaps


def find_ellipses(image: np.ndarray, *, options: DiskOptions = DiskOptions()) -> Ellipses:
    """All ellipses of closed edge chains in image (H, W) or (H, W, 3) (CamCal §3 a–c)."""
    grey = edge_lib.as_grey_float(image)
    return ellipses_of(edge_lib.gradients(grey, sigma=options.edges.sigma), options)


def ellipses_of(grads: edge_lib.Gradients, options: DiskOptions) -> Ellipses:
    chains = edge_lib.closed_chain_set(grads, edge_lib.edge_map(grads, options.edges),
                                       options.edges)
    _, fits = fit_chain_set(chains, options)
    if fits is None or len(fits.params) == 0:
        return Ellipses(np.zeros((0, 5)), np.zeros((0, 2, 2)), np.zeros(0))
    params = fits.params
    # CamCal's -l refuses ellipses whose edges are closer than 7 px; a steep view (the far
    # face of CamCal's object at 60-70 degrees, a 60-degree planar grid) has whole faces
    # with 4-7 px gaps, and their centres stay good (~0.02 px rms, bench/disks.py) once
    # the gradient zone is confined to half the gap below. So the floor is the smaller of
    # -l and the blur zone -b: closer than that, the two blurred edges merge.
    floor = min(options.edges.min_distance, options.edges.blur_size)
    keep = _edge_gaps(params, similar_size_only=True) >= floor
    # the fit's zone never reaches halfway to a neighbour (the dot included)
    fitter = FITTERS[options.fit]
    zones = np.minimum(fitter.zone_factor * options.edges.blur_size, 0.5 * _edge_gaps(params))
    if not keep.any():
        return Ellipses(np.zeros((0, 5)), np.zeros((0, 2, 2)), np.zeros(0))
    refit, covariances = fitter.refine(params[keep], fits.covariances[keep][:, :2, :2], grads,
                                       zones[keep])
    return Ellipses(refit, covariances, fits.rms[keep])
