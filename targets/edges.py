"""Sub-pixel edges and closed edge chains: steps a) and b) of CamCal (manual §3).

a) Canny–Deriche-style edges: the image is smoothed (Gaussian, standing in for Deriche's
   recursive filter [manual ref. 1]), differentiated, thinned by non-maximum suppression
   along the gradient and kept by hysteresis (CamCal's `-s` low / `-S` high thresholds,
   manual §4.5). Every kept pixel is then moved to the sub-pixel maximum of the gradient
   magnitude along the gradient direction (a parabola through the magnitudes bilinearly
   sampled one pixel before and after it, as in Devernay's sub-pixel NMS).
b) Chains: 8-connected runs of edge pixels. CamCal keeps only closed chains (`-c`): a
   chain is closed when walking around it (by angle about its centroid, which orders the
   points of a convex curve such as an ellipse) never jumps by more than `closure_gap`
   pixels. closed_chain_set does every chain of an image in one pass (a ChainSet: the
   chains' rows one after the other), closed_chains gives them one by one.

Pixel convention: (0, 0) is the centre of the top-left pixel, x right, y down.
Gradient magnitudes are in grey levels per pixel of an 8-bit image (16-bit images are
scaled to 8-bit levels first), so CamCal's thresholds keep their meaning.
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from rigcal.errors import InputError

# Fixed-point scale used to pass float gradients to cv2.Canny (which wants int16).
_CANNY_SCALE = 16.0


@dataclasses.dataclass(frozen=True)
class EdgeOptions:
    """CamCal's edge and chain options (manual §4.5), same defaults.

    blur_size       `-b`: width in pixels of the blurred zone around an edge; the smoothing
                    Gaussian has sigma = blur_size / 3 (its +-1.5 sigma core spans the zone).
    min_distance    `-l`: shortest distance in pixels between the edges of two ellipses
                    (closer ellipses disturb each other's gradients and are refused).
    closure_gap     `-c`: a chain whose largest gap exceeds this (pixels) is open.
    low_threshold   `-s`: hysteresis low threshold, grey levels per pixel, in [0, 255].
    high_threshold  `-S`: hysteresis high threshold, grey levels per pixel, in [0, 255].
    min_chain_length shortest chain kept, in edge pixels (an ellipse needs many points).
    """

    blur_size: float = 3.0
    min_distance: float = 7.0
    closure_gap: float = 4.0
    low_threshold: float = 20.0
    high_threshold: float = 40.0
    min_chain_length: int = 20

    def __post_init__(self):
        for name in ("blur_size", "min_distance", "closure_gap"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise InputError(f"must be a positive number of pixels, got {value!r}", field=name)
        for name in ("low_threshold", "high_threshold"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0 <= value <= 255):
                raise InputError(f"must be in [0, 255], got {value!r}", field=name)
        if self.low_threshold > self.high_threshold:
            raise InputError(f"low threshold {self.low_threshold} exceeds the high threshold "
                             f"{self.high_threshold}", field="low_threshold")
        if not (isinstance(self.min_chain_length, int) and self.min_chain_length >= 6):
            raise InputError(f"must be an int >= 6, got {self.min_chain_length!r}",
                             field="min_chain_length")

    @property
    def sigma(self) -> float:
        """Smoothing Gaussian sigma, pixels."""
        return self.blur_size / 3.0


@dataclasses.dataclass(frozen=True)
class Gradients:
    """Smoothed-image derivatives: gx, gy, magnitude (H, W) float32, grey levels / pixel;
    grey (H, W) float32 the unsmoothed image they came from (None if not kept)."""

    gx: np.ndarray
    gy: np.ndarray
    magnitude: np.ndarray
    grey: np.ndarray | None = None


@dataclasses.dataclass(frozen=True)
class Chain:
    """One closed chain of sub-pixel edge points.

    points (P, 2) sub-pixel edge positions (x, y); pixels (P, 2) int the edge pixels they
    came from; normals (P, 2) unit gradient directions (dark -> bright);
    strength (P,) gradient magnitudes.
    """

    points: np.ndarray
    pixels: np.ndarray
    normals: np.ndarray
    strength: np.ndarray


def as_grey_float(image: np.ndarray, *, name: str = "image") -> np.ndarray:
    """(H, W) float32 in 8-bit grey levels from a uint8/uint16/float grey or BGR image."""
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] in (3, 4):
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY if image.shape[2] == 4
                             else cv2.COLOR_BGR2GRAY)
    if image.ndim != 2 or min(image.shape) < 8:
        raise InputError(f"must be a grey (H, W) or colour (H, W, 3) image of at least 8x8 "
                         f"pixels, got shape {image.shape}", field=name)
    if image.dtype == np.uint8:
        return image.astype(np.float32)
    if image.dtype == np.uint16:
        return image.astype(np.float32) / 257.0
    if image.dtype.kind == "f":
        if not np.all(np.isfinite(image)):
            raise InputError("has NaN or infinite pixels", field=name)
        return (image * 255.0).astype(np.float32)     # float images are full-scale 0..1
    raise InputError(f"unsupported pixel type {image.dtype}", field=name)


def gradients(grey: np.ndarray, *, sigma: float) -> Gradients:
    """Derivatives of the Gaussian-smoothed image (grey (H, W) float32) by central differences."""
    smooth = cv2.GaussianBlur(grey, (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
    # Scharr-free central differences: (f(x+1) - f(x-1)) / 2, unbiased at the pixel centre.
    gx = cv2.Sobel(smooth, cv2.CV_32F, 1, 0, ksize=1, scale=0.5, borderType=cv2.BORDER_REPLICATE)
    gy = cv2.Sobel(smooth, cv2.CV_32F, 0, 1, ksize=1, scale=0.5, borderType=cv2.BORDER_REPLICATE)
    return Gradients(gx, gy, cv2.magnitude(gx, gy), grey)


def edge_map(grads: Gradients, options: EdgeOptions) -> np.ndarray:
    """(H, W) uint8 255 on edges: non-maximum suppression + hysteresis (cv2.Canny on our
    own gradients, so the smoothing and the thresholds are CamCal's)."""
    # scaled, rounded and saturated to int16 in one pass (np.clip is 3x slower)
    dx = cv2.addWeighted(grads.gx, _CANNY_SCALE, grads.gx, 0.0, 0.0, dtype=cv2.CV_16S)
    dy = cv2.addWeighted(grads.gy, _CANNY_SCALE, grads.gy, 0.0, 0.0, dtype=cv2.CV_16S)
    return cv2.Canny(dx, dy, options.low_threshold * _CANNY_SCALE,
                     options.high_threshold * _CANNY_SCALE, L2gradient=True)


def _bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """image (H, W) sampled at float positions x, y (P,) (clamped to the image)."""
    h, w = image.shape
    x = np.minimum(np.maximum(x, 0), w - 1.001)     # np.clip is slower (numpy 1.24)
    y = np.minimum(np.maximum(y, 0), h - 1.001)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    return ((1 - fy) * ((1 - fx) * image[y0, x0] + fx * image[y0, x0 + 1])
            + fy * ((1 - fx) * image[y0 + 1, x0] + fx * image[y0 + 1, x0 + 1]))


def subpixel_edges(grads: Gradients, pixels: np.ndarray):
    """Sub-pixel edge points (P, 2), unit normals (P, 2) and strengths (P,) of edge pixels
    (P, 2) int (x, y): the parabolic peak of the magnitude along the gradient direction."""
    x, y = pixels[:, 0].astype(float), pixels[:, 1].astype(float)
    gx, gy = grads.gx[pixels[:, 1], pixels[:, 0]], grads.gy[pixels[:, 1], pixels[:, 0]]
    norm = np.hypot(gx, gy)
    nx, ny = gx / norm, gy / norm
    m0 = grads.magnitude[pixels[:, 1], pixels[:, 0]]
    m_plus = _bilinear(grads.magnitude, x + nx, y + ny)
    m_minus = _bilinear(grads.magnitude, x - nx, y - ny)
    curvature = m_minus - 2 * m0 + m_plus
    with np.errstate(divide="ignore", invalid="ignore"):
        offset = np.where(curvature < 0, 0.5 * (m_minus - m_plus) / curvature, 0.0)
    offset = np.minimum(np.maximum(offset, -0.5), 0.5)
    points = np.column_stack([x + offset * nx, y + offset * ny])
    return points, np.column_stack([nx, ny]), m0


def _is_closed(points: np.ndarray, closure_gap: float) -> bool:
    """True if the chain's points (P, 2), ordered by angle about their centroid, never jump
    by more than closure_gap pixels (the chain goes all the way round)."""
    centred = points - points.mean(axis=0)
    order = np.argsort(np.arctan2(centred[:, 1], centred[:, 0]))
    ring = points[order]
    jumps = np.linalg.norm(np.diff(np.vstack([ring, ring[:1]]), axis=0), axis=1)
    return bool(jumps.max() <= closure_gap)


@dataclasses.dataclass(frozen=True)
class ChainSet:
    """K closed chains stored one after the other (the batched form of [Chain]): chain k
    owns rows starts[k]:starts[k+1] of points (N, 2), pixels (N, 2) int, normals (N, 2)
    and strength (N,) (as in Chain); starts (K+1,) int."""

    points: np.ndarray
    pixels: np.ndarray
    normals: np.ndarray
    strength: np.ndarray
    starts: np.ndarray

    def __len__(self) -> int:
        return len(self.starts) - 1

    def chains(self) -> list[Chain]:
        return [Chain(self.points[a:b], self.pixels[a:b], self.normals[a:b], self.strength[a:b])
                for a, b in zip(self.starts[:-1], self.starts[1:])]


def _closed_runs(points: np.ndarray, counts: np.ndarray, closure_gap: float) -> np.ndarray:
    """(K,) bool: _is_closed of every run of points (N, 2) (consecutive runs of counts (K,)
    >= 2 rows), all at once: each run ordered by angle about its centroid, wrapped."""
    K = len(counts)
    seg = np.repeat(np.arange(K), counts)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    centroid = np.add.reduceat(points, starts, axis=0) / counts[:, None]
    centred = points - centroid[seg]
    ring = points[np.lexsort((np.arctan2(centred[:, 1], centred[:, 0]), seg))]
    following = np.arange(1, len(ring) + 1)
    last = starts + counts - 1
    following[last] = starts                        # each run closes on its first point
    jumps = np.linalg.norm(ring[following] - ring, axis=1)
    return np.maximum.reduceat(jumps, starts) <= closure_gap


def closed_chain_set(grads: Gradients, edges: np.ndarray, options: EdgeOptions) -> ChainSet:
    """The closed chains (CamCal step b) of an edge map (H, W) uint8, as one ChainSet: the
    8-connected components of at least min_chain_length pixels whose sub-pixel points go
    all the way round (_is_closed), in label order."""
    count, labels, stats, _ = cv2.connectedComponentsWithStats(edges, connectivity=8)
    long_enough = np.zeros(count, bool)
    long_enough[1:] = stats[1:, cv2.CC_STAT_AREA] >= options.min_chain_length
    found = cv2.findNonZero(edges)                 # row-major, as np.nonzero, ~10x faster
    if found is None:
        found = np.zeros((0, 1, 2), np.int32)
    xs, ys = found[:, 0, 0], found[:, 0, 1]
    lab = labels[ys, xs]
    keep = long_enough[lab]
    xs, ys, lab = xs[keep], ys[keep], lab[keep]
    order = np.argsort(lab, kind="stable")
    pixels = np.column_stack([xs[order], ys[order]])
    lab = lab[order]
    kept_labels, counts = np.unique(lab, return_counts=True)
    if len(kept_labels) == 0:
        return ChainSet(np.zeros((0, 2)), np.zeros((0, 2), int), np.zeros((0, 2)), np.zeros(0),
                        np.zeros(1, int))
    points, normals, strength = subpixel_edges(grads, pixels)
    closed = _closed_runs(points, counts, options.closure_gap)
    rows = np.repeat(closed, counts)
    starts = np.concatenate([[0], np.cumsum(counts[closed])]).astype(int)
    return ChainSet(points[rows], pixels[rows], normals[rows], strength[rows], starts)


def closed_chains(grads: Gradients, edges: np.ndarray, options: EdgeOptions) -> list[Chain]:
    """The closed chains (CamCal step b) of an edge map (H, W) uint8."""
    return closed_chain_set(grads, edges, options).chains()
