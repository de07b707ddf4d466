"""The unknowns of the Devernay upgrade and what they give (seed 001 eq. 9, §5).

L (4, 4) is lower triangular with L[3,3] = 1 and L[0,0] = sign = +-1 (scale and
handedness), so 8 parameters (`params_from_lower`): L[1,0], L[1,1], L[2,0],
L[2,1], L[2,2], L[3,0], L[3,1], L[3,2].  A displacement D (4, 4) is 6 parameters:
angle-axis (rad) then translation.  The Euclidean cameras are P_c L^-1.
"""
from __future__ import annotations

import numpy as np
import scipy.linalg

from rigcal.calib import poses


#: Parameters of L (seed 001 §5: "8 unknowns for the matrix L").
NUM_L_PARAMS = 8
#: Parameters of a displacement: angle-axis + translation.
NUM_D_PARAMS = 6


def lower_from_params(params: np.ndarray, sign: float) -> np.ndarray:
    """L (4, 4) from its 8 parameters (module doc) and L[0,0] = sign."""
    L = np.eye(4)
    L[0, 0] = sign
    L[1, 0], L[1, 1] = params[0], params[1]
    L[2, 0], L[2, 1], L[2, 2] = params[2], params[3], params[4]
    L[3, 0], L[3, 1], L[3, 2] = params[5], params[6], params[7]
    return L


def params_from_lower(L: np.ndarray) -> np.ndarray:
    """The 8 parameters (8,) of a lower-triangular L (4, 4) with L[3,3] = 1."""
    return np.array([L[1, 0], L[1, 1], L[2, 0], L[2, 1], L[2, 2], L[3, 0], L[3, 1], L[3, 2]])


def displacement_from_params(params: np.ndarray) -> np.ndarray:
    """D (4, 4) from (angle-axis (3,) rad, translation (3,))."""
    return poses.matrix_from_pose(poses.matrix_from_rotvec(params[:3]), params[3:])


def intrinsics(cameras: np.ndarray, L: np.ndarray) -> np.ndarray:
    """K (2, 3, 3) of the Euclidean cameras P_c L^-1."""
    L_inverse = np.linalg.inv(L)
    Ks = []
    for P in cameras:
        upper = scipy.linalg.rq((P @ L_inverse)[:, :3])[0]
        upper = upper * np.sign(np.diag(upper))
        Ks.append(upper / upper[2, 2])
    return np.stack(Ks)


def skews(cameras: np.ndarray, L: np.ndarray) -> np.ndarray:
    """Skew of each Euclidean camera P_c L^-1 relative to its vertical focal length
    (2,): K[0,1] / K[1,1] of `intrinsics`, from A = M M^T = lambda^2 K K^T
    (M = (P_c L^-1)[:, :3]) without decomposing, as recon/native/residuals.h's
    ZeroSkewError."""
    M = (cameras @ np.linalg.inv(L))[:, :, :3]
    A = M @ np.swapaxes(M, 1, 2)
    return ((A[:, 0, 1] * A[:, 2, 2] - A[:, 0, 2] * A[:, 1, 2])
            / (A[:, 1, 1] * A[:, 2, 2] - A[:, 1, 2]**2))


#: Rows of each intrinsic constraint (zero skew, square pixels): one per camera.
NUM_CONSTRAINT_ROWS = 2
