"""A planar target that is not flat: its two-parameter deflection (mrcal's calobject_warp
idea), estimated with the cameras by calib.bundle (BundleProblem.target_warp_basis), and
how rig and camera files and command summaries give it."""
from __future__ import annotations

import numpy as np

from rigcal.calib import _validation as check
from rigcal.errors import InputError


#: Names of the warp parameters of target_warp_basis.
TARGET_WARP_NAMES = ("kx", "ky")


def target_warp_document(warp: np.ndarray | None, std: np.ndarray | None) -> dict | None:
    """The estimated deflection (2,) and its std (2,) (m) as written to rig and camera files
    (NaN std -> null); None when the shape was not estimated."""
    if warp is None:
        return None
    return {"names": list(TARGET_WARP_NAMES), "values": [float(v) for v in warp],
            "std": [float(v) if np.isfinite(v) else None for v in std],
            "units": "m: deflection at the target's centre along its normal "
                     "(calib.bundle.target_warp_basis)"}


def target_warp_summary(warp: np.ndarray, std: np.ndarray, unit: str = "m") -> str:
    """One line for the command's summary: "kx 1.000 ± 0.040 mm, ky ..." for a target in
    metres, in squares for one of unknown size (unit "square")."""
    scale, name, digits = (1e3, "mm", 3) if unit == "m" else (1.0, "squares", 4)
    return ", ".join(f"{k} {scale * v:.{digits}f} ± {scale * s:.{digits}f} {name}"
                     for k, v, s in zip(TARGET_WARP_NAMES, warp, std))


# A deflection whose std exceeds this fraction of the target's extent is not determined by
# the views: real boards bend by about 0.1 % of their extent (mrcal's Figueroa board: 0.5-1
# mm over 0.7 m), so a warp known only to half of that is noise, and estimating it adds
# its uncertainty to the rest (EuRoC's near-equal poses: a 3-5 mm std moved fx by 20 %).
# The automatic choice (estimate_target_shape None) then solves the target flat.
WARP_DETERMINED_FRACTION = 5e-4


def warp_determined(points: np.ndarray, std: np.ndarray | None) -> bool:
    """True when a warp of std (2,) (m) is determined for the target points (P, 3)."""
    extent = float(np.ptp(points, axis=0).max())
    return std is not None and bool(np.all(np.isfinite(std))) and \
        float(np.max(std)) <= WARP_DETERMINED_FRACTION * extent


def undetermined_warp_warning(std: np.ndarray | None) -> str:
    worst = float(np.nanmax(std)) if std is not None and np.isfinite(std).any() else np.nan
    return (f"the target's deflection is not determined by these views (std {worst:.3g} m); "
            f"solved with a flat target")


def target_warp_basis(points: np.ndarray) -> np.ndarray:
    """(P, 3, 2) the basis of a planar target's two-parameter deflection (mrcal's
    calobject_warp idea): point i moves along the plane's normal n by
    kx (1 - u_i^2) + ky (1 - v_i^2), with (u, v) the in-plane coordinates scaled to
    [-1, 1] over the target's extent, so k is the deflection at the centre (m) and the
    edges stay put.  The plane axes are the target frame's x, y, n = +z when the points
    have a constant z (every target spec here), else the principal axes of the points.

    points (P, 3) coplanar, metres."""
    points = check.finite(check.float_array(points, "points"), "points")
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"must have shape (n, 3), got {points.shape}", source="points")
    centred = points - points.mean(axis=0)
    _, singular, axes = np.linalg.svd(centred, full_matrices=False)
    if points.shape[0] < 4 or singular[2] > 1e-9 * singular[0] or singular[1] <= 0:
        raise InputError("a target warp needs a planar target of 4+ points spanning a "
                         "plane", source="target_points")
    if np.ptp(points[:, 2]) <= 1e-12 * max(1.0, np.abs(points).max()):
        axes = np.eye(3)
    elif axes[2, 2] < 0:
        axes = -axes
    in_plane = centred @ axes[:2].T  # (P, 2)
    low, high = in_plane.min(axis=0), in_plane.max(axis=0)
    scaled = 2.0 * (in_plane - low) / (high - low) - 1.0
    return axes[2][None, :, None] * (1.0 - scaled ** 2)[:, None, :]


def warped_points(points: np.ndarray, basis: np.ndarray | None,
                  warp: np.ndarray | None) -> np.ndarray:
    """(P, 3) X_i + B_i k, or points when basis is None."""
    if basis is None:
        return points
    return points + basis @ np.asarray(warp, float)
