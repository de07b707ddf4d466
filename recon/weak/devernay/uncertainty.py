"""What the data determine: the first-order covariance of the upgraded rig.

From the Jacobian J of the final refinement (rig_bundle.py: the intrinsics, camera
1's rotation and baseline direction, the motions, the points) at its optimum,
cov = sigma^2 (J^T J)^-1 with sigma^2 the image residuals' variance per degree of
freedom; the points are eliminated by their 3x3 blocks (Schur complement).  The
intrinsics held by an assumption (zero skew, square pixels) have no variance.  A
quantity whose predicted 1 sigma exceeds its bound in DETERMINED is named as not
determined: with rotation axes nearly parallel the absolute conic is free along a
direction that moves the focal lengths, aspects and principal points together (seed
001 §4), while the rig's rotation and baseline direction stay determined.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import scipy.sparse

#: Predicted 1-sigma of an intrinsic beyond which it is "not determined" (units in the
#: names): 5 % of focal length or aspect, 50 px of principal point, skew 5 % of the
#: focal length (what the absolute conic fixes; the rotation and baseline direction
#: are reported, not judged: F's epipole sets them, noisy with a far epipole).
DETERMINED = {"focal %": 5.0, "aspect %": 5.0, "principal point px": 50.0, "skew %": 5.0}


#: Curvature (relative to the largest) below which a direction is taken as free.
_ROUND_OFF = 1e-15


class RigUncertainty(NamedTuple):
    """Predicted 1-sigma of the upgraded rig (first order).

    std           {"camera 0 focal %": ..., "camera 1 principal point px": ..., ...,
                   "rotation deg": ..., "baseline direction deg": ...}
    undetermined  names (keys of std) of intrinsics whose 1 sigma exceeds DETERMINED
    sigma_px      the image noise the covariance assumes (px per coordinate)
    """

    std: dict
    undetermined: tuple[str, ...]
    sigma_px: float

    def describe(self) -> str:
        """'camera 0 focal 0.8 %, ...' (for messages)."""
        return ", ".join(f"{name} {value:.3g}" for name, value in self.std.items())


def _head_covariance(jacobian, residuals: np.ndarray, image_rows: int,
                      head: int) -> tuple[np.ndarray, float]:
    """(cov (head, head) of the Jacobian's first `head` columns, sigma px): the other
    columns are 3-column point blocks, eliminated (Schur)."""
    J = scipy.sparse.csr_matrix(jacobian)
    unknowns = J.shape[1]
    image = residuals[:image_rows]
    sigma2 = float(image @ image) / max(image_rows - unknowns, 1)
    N = (J.T @ J).tocsr()
    A = N[:head, :head].toarray()
    B = N[:head, head:].toarray()
    count = (unknowns - head) // 3
    points = N[head:, head:].tocoo()          # block diagonal: a point meets only itself
    blocks = np.zeros((count, 3, 3))
    blocks[points.row // 3, points.row % 3, points.col % 3] = points.data
    Bb = B.reshape(head, count, 3)
    reduced = A - np.einsum("hij,ijk,gik->hg", Bb, np.linalg.inv(blocks), Bb)
    # Not a pseudo-inverse, which would give a free direction no variance at all: a
    # direction the data do not see gets the variance of a curvature at round-off.
    values, vectors = np.linalg.eigh(0.5 * (reduced + reduced.T))
    values = np.maximum(values, _ROUND_OFF * values[-1])
    covariance = sigma2 * (vectors / values) @ vectors.T
    return covariance, math.sqrt(sigma2)


def rig_uncertainty(solution, moving: int) -> RigUncertainty:
    """RigUncertainty of a refined rig_bundle.RigSolution whose Jacobian has `moving`
    motions."""
    free = list(solution.free)
    residuals = solution.residuals
    cov, sigma = _head_covariance(solution.jacobian, residuals, len(residuals),
                                  len(free) + 5 + 6 * moving)
    variance = np.zeros(10)
    variance[free] = np.diag(cov)[:len(free)]
    std: dict[str, float] = {}
    for c in (0, 1):
        fx, v = solution.K[c, 0, 0], variance[5 * c:5 * c + 5]
        std[f"camera {c} focal %"] = 100 * math.sqrt(v[0]) / fx
        std[f"camera {c} aspect %"] = 100 * math.sqrt(v[1])
        std[f"camera {c} principal point px"] = math.sqrt(v[2] + v[3])
        std[f"camera {c} skew %"] = 100 * math.sqrt(v[4]) / fx
    pose = np.diag(cov)[len(free):len(free) + 5]
    std["rotation deg"] = math.degrees(math.sqrt(np.sum(pose[:3])))
    std["baseline direction deg"] = math.degrees(math.sqrt(np.sum(pose[3:])))
    undetermined = tuple(name for name, value in std.items() if name.startswith("camera")
                         and not value <= DETERMINED[name.split(" ", 2)[-1]])
    return RigUncertainty(std, undetermined, sigma)
