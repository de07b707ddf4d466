"""Input checks shared by the multiple-view geometry primitives (linear, pnp,
triangulation, absolute_orientation).  Every check raises InputError naming the
argument, so a caller learns which input was wrong.
"""
from __future__ import annotations

import numpy as np

from rigcal.errors import InputError


def float_array(value, argument: str) -> np.ndarray:
    """`value` as a float64 array; InputError naming `argument` if it is not numeric."""
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"must be an array of numbers ({exc})", source=argument) from None


def finite(array: np.ndarray, argument: str) -> np.ndarray:
    """`array` unchanged; InputError if any entry is NaN or infinite."""
    if not np.all(np.isfinite(array)):
        raise InputError("contains NaN or infinite values", source=argument)
    return array


def rows(value, argument: str, width: int, *, min_rows: int = 1,
         allow_nan: bool = False) -> np.ndarray:
    """`value` as a finite (N, width) float array with N >= min_rows.

    Returns (N, width).
    """
    array = float_array(value, argument)
    if array.ndim != 2 or array.shape[1] != width:
        raise InputError(f"must have shape (N, {width}), got {array.shape}", source=argument)
    if array.shape[0] < min_rows:
        raise InputError(f"needs at least {min_rows} rows, got {array.shape[0]}",
                         source=argument)
    if not allow_nan:
        finite(array, argument)
    return array


def same_count(a: np.ndarray, a_name: str, b: np.ndarray, b_name: str) -> None:
    """InputError unless a and b have the same number of rows."""
    if a.shape[0] != b.shape[0]:
        raise InputError(f"has {b.shape[0]} rows but {a_name} has {a.shape[0]}",
                         source=b_name)


def shaped(value, argument: str, shape: tuple[int, ...]) -> np.ndarray:
    """`value` as a finite float array of exactly `shape`."""
    array = float_array(value, argument)
    if array.shape != shape:
        raise InputError(f"must have shape {shape}, got {array.shape}", source=argument)
    return finite(array, argument)


def rotation(value, argument: str, *, tolerance: float = 1e-6) -> np.ndarray:
    """`value` as a (3, 3) rotation matrix (orthonormal within `tolerance`, det +1)."""
    R = shaped(value, argument, (3, 3))
    if (np.abs(R @ R.T - np.eye(3)).max() > tolerance or np.linalg.det(R) < 0):
        raise InputError("is not a rotation matrix (R R^T = I, det R = +1)", source=argument)
    return R


def affine_rank(points: np.ndarray) -> tuple[int, np.ndarray]:
    """Rank of the affine hull of points (N, d) and its relative singular values (d,).

    Singular values of the centred points divided by the largest: a value below
    ~1e-9 means the points (nearly) lie in a lower-dimensional flat.
    """
    centred = points - points.mean(axis=0)
    singular = np.linalg.svd(centred, compute_uv=False)
    if singular[0] == 0:
        return 0, np.zeros_like(singular)
    relative = singular / singular[0]
    return int(np.sum(relative > 1e-9)), relative


#: Largest coordinate magnitude accepted for target points and pixels (m or px): the linear
#: solvers square them (1e12 squared is still far from overflow), and no scene is that big.
MAX_COORDINATE = 1e12

_SPAN_WORDS = {0: "all coincide", 1: "are collinear", 2: "are coplanar"}


def bounded(array: np.ndarray, argument: str, limit: float = MAX_COORDINATE) -> np.ndarray:
    """`array` unchanged; InputError naming `argument` if any |entry| exceeds `limit`."""
    if array.size and not np.abs(array).max() <= limit:
        raise InputError(f"has a coordinate of magnitude {np.abs(array).max():.3g}, beyond "
                         f"{limit:g}: not a real scene", source=argument)
    return array


def spanning(points: np.ndarray, argument: str, rank: int, *, what: str, purpose: str,
             field: str | None = None) -> np.ndarray:
    """`points` (N, d) unchanged; InputError before any solver runs when their affine hull
    has a dimension below `rank` (all equal: 0, on a line: 1, on a plane: 2), e.g. "the 20
    target points are collinear: a planar target needs points spanning a plane"."""
    found, _ = affine_rank(points)
    if found < rank:
        raise InputError(f"the {len(points)} {what} {_SPAN_WORDS[found]}: {purpose}",
                         source=argument, field=field)
    return points
