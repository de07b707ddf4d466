"""What a single-camera calibration takes, checked before any solver runs: target points
(P, 3), pixels (V, P, 2) with NaN where unseen, the image size, and a view geometry that
spans a plane and an area of the image; and the counts each kind of target needs."""
from __future__ import annotations

import numpy as np

from rigcal.calib import _validation as check
from rigcal.errors import InputError

# A 3-D target view needs this many points for DLT + distortion (DLT alone needs 6).
MIN_POINTS_3D_VIEW = 12
# Zhang needs 3 views of a plane for a K with skew, 2 without.
MIN_PLANAR_VIEWS = 3
# Relative coplanarity tolerance (smallest / largest singular value of the centred points).
_COPLANAR_TOLERANCE = 1e-6


def check_points(points) -> np.ndarray:
    points = check.float_array(points, "points")
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"must have shape (P, 3), got {points.shape}", source="points")
    if not np.all(np.isfinite(points)):
        raise InputError("contains NaN or infinite values", source="points")
    return check.bounded(points, "points")


def check_pixels(pixels, num_points: int) -> np.ndarray:
    """(P, 2) or (V, P, 2) -> (V, P, 2); NaN marks unseen, infinities are refused."""
    pixels = check.float_array(pixels, "pixels")
    if pixels.ndim == 2:
        pixels = pixels[None]
    if pixels.ndim != 3 or pixels.shape[1:] != (num_points, 2):
        raise InputError(f"must have shape (V, {num_points}, 2), got {pixels.shape}",
                         source="pixels")
    if np.any(np.isinf(pixels)) or np.any(np.isnan(pixels[..., 0]) != np.isnan(pixels[..., 1])):
        raise InputError("must be finite, or NaN in both coordinates for an unseen point",
                         source="pixels")
    check.bounded(pixels[np.isfinite(pixels)], "pixels")
    return pixels


def check_weights(weights, pixels: np.ndarray) -> np.ndarray | None:
    """weights (V, P) or (P,) for pixels (V, P, 2): each observation's weight on its squared
    pixel error (1/sigma^2 up to a common factor) -> (V, P), NaN where unseen; None stays
    None (all 1).  InputError unless finite and > 0 wherever a point is seen."""
    if weights is None:
        return None
    weights = check.float_array(weights, "weights")
    if weights.ndim == 1:
        weights = weights[None]
    if weights.shape != pixels.shape[:2]:
        raise InputError(f"must have shape {pixels.shape[:2]} (V, P), like the pixels, got "
                         f"{weights.shape}", source="weights")
    seen = np.isfinite(pixels[..., 0])
    bad = seen & ~(np.isfinite(weights) & (weights > 0))
    if bad.any():
        v, i = (int(k[0]) for k in np.nonzero(bad))
        raise InputError(f"must be finite and > 0 where a point is seen; view {v}, point {i} "
                         f"has {weights[v, i]!r}", source="weights")
    return np.where(seen, weights, np.nan)


def check_image_size(image_size) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in image_size)
    except (TypeError, ValueError):
        raise InputError(f"must be (width, height), got {image_size!r}",
                         source="image_size") from None
    if width <= 0 or height <= 0:
        raise InputError(f"must be positive, got {image_size!r}", source="image_size")
    return width, height


def check_view_geometry(points: np.ndarray, pixels: np.ndarray) -> None:
    """InputError, before any solver runs, when the target points seen (P, 3) do not span
    a plane, or a view's pixels (V, P, 2), NaN unseen, do not span an area: a degenerate
    target (all points on a line, a zero-size board) or view (all pixels equal)."""
    seen = np.isfinite(pixels[..., 0])
    check.spanning(points[seen.any(axis=0)], "points", 2, what="target points",
                   purpose="a planar target needs points spanning a plane")
    for view, mask in enumerate(seen):
        check.spanning(points[mask], "points", 2, what=f"target points seen in view {view}",
                       purpose="a view needs target points spanning a plane")
        check.spanning(pixels[view, mask], "pixels", 2, what=f"pixels of view {view}",
                       purpose="a view needs pixels spanning an area of the image (the "
                               "target seen edge-on, or wrong detections?)")


def spans_3d(points: np.ndarray) -> bool:
    """True when points (N, 3) are not coplanar (relative tolerance 1e-6)."""
    singular = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    return bool(singular[2] > _COPLANAR_TOLERANCE * singular[0])


def image_centre(image_size: tuple[int, int]) -> np.ndarray:
    """(2,) the image centre in rigcal's pixels (pixel (0, 0)'s centre at the origin)."""
    return (np.asarray(image_size, dtype=np.float64) - 1) / 2
