"""Projection uncertainty through a reduced state: the camera block and the frames' mean.

calib.uncertainty.projection_gradient sees the motion only through one 6-vector.  In frame
j's term the rig-frame point p moves by -[p - t_j]x w_j + dt_j (finite range; -[p]x w_j at
infinity), i.e. E(p) L_j dm_j with

    dm_j = (w_j, dt_j),  L_j = [[I, 0], [[t_j]x, I]],  E(p) = [-[p]x, I]  ([-[p]x, 0] at inf)

so the frames' mean moves it by E(p) u, u = (1/n) sum_j L_j dm_j, whatever p is.  Var(q) is
then g_z Var(z) g_z^T over z = (b_c, u), b_c every free column but the motion's.  An
observation sees one position, so the motion block of A = J^T W J + priors is block
diagonal (A_jj, 6 x 6), and with the Schur complement S = A_cc - sum_j A_cj A_jj^-1 A_jc

    Var(b_c) = S^-1,   Cov(b_c, u) = -S^-1 K^T,   Var(u) = M_u / n^2 + K S^-1 K^T
    K = (1/n) sum_j L_j A_jj^-1 A_jc,   M_u = sum_j L_j A_jj^-1 L_j^T

times sigma^2 (the block inverse of A, mapped by z = T b).  With priors P (on intrinsics,
inside b_c) the covariance is the sandwich sigma^2 A^-1 O A^-1 = sigma^2 (A^-1 - A^-1 P A^-1),
which subtracts X P X^T, X = T A^-1 restricted to b_c's columns = [S^-1; -K S^-1].

A view added at a new position (calib.uncertainty.with_added_view, first order) adds its
J_b^T J_b to A_cc and one term to each sum: O(F_c^3) per candidate view, F_c the camera
block's size, whatever the number of positions -- what capture guidance evaluates by the
hundred.  The result equals covariance_from_information + projection_uncertainty to
round-off (tests/test_capture_guidance.py).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from rigcal.calib.bundle_checks import POSE_DOF
from rigcal.calib.models import project
from rigcal.calib.poses import Pose
from rigcal.calib.uncertainty import (Solution, StateInformation, _AddedView, _check_camera,
                                     normal_inverse,
                                      checked_added_view, _observation_jacobian, _pose_derivative,
                                      _query_points, _skew, worst_direction_stdev)
from rigcal.errors import InputError


@dataclasses.dataclass(frozen=True)
class ReducedInformation:
    """A StateInformation with its motion eliminated (module docstring).

    solution          Solution (its frames: the positions of the mean, n = frames.size)
    A_cc, prior_cc    (F_c, F_c) the camera block of A (priors in) and of the priors
    schur_sum         (F_c, F_c) sum_j A_cj A_jj^-1 A_jc
    mean_sum          (6, F_c) sum_j L_j A_jj^-1 A_jc
    mean_var_sum      (6, 6) sum_j L_j A_jj^-1 L_j^T
    varies_motion     the positions' poses are free (SLM) or held fixed (LM)
    intrinsics_columns, cam_from_rig_columns (C, 6), warp_columns: b_c's columns (-1 fixed)
    points (P, 3), warp_basis (P, 3, 2) or None, warp (2,)   for added views' Jacobians
    sigma_px          the input noise std (px, per coordinate)
    """

    solution: Solution
    A_cc: np.ndarray
    prior_cc: np.ndarray
    schur_sum: np.ndarray
    mean_sum: np.ndarray
    mean_var_sum: np.ndarray
    varies_motion: bool
    intrinsics_columns: tuple[np.ndarray, ...]
    cam_from_rig_columns: np.ndarray
    warp_columns: np.ndarray | None
    points: np.ndarray
    warp_basis: np.ndarray | None
    warp: np.ndarray
    sigma_px: float

    @property
    def size(self) -> int:
        """F_c + 6: the reduced state z = (b_c, u)."""
        return self.A_cc.shape[0] + POSE_DOF


def _mean_map(t: np.ndarray) -> np.ndarray:
    """(..., 6, 6) L_j of translations t (..., 3): (w, dt) -> (w, [t]x w + dt)."""
    out = np.zeros(t.shape[:-1] + (POSE_DOF, POSE_DOF))
    out[..., :3, :3] = out[..., 3:, 3:] = np.eye(3)
    out[..., 3:, :3] = _skew(t)
    return out


def _frame_terms(A_jj: np.ndarray, A_jc: np.ndarray, t: np.ndarray):
    """(schur (F_c, F_c), mean (6, F_c), mean_var (6, 6)) summed over frames, from their
    blocks A_jj (n, 6, 6), A_jc (n, 6, F_c) and translations t (n, 3)."""
    inverse = np.linalg.inv(A_jj)
    L = _mean_map(t)
    solved = inverse @ A_jc                                       # (n, 6, F_c)
    L_t = np.swapaxes(L, -1, -2)
    return ((np.swapaxes(A_jc, -1, -2) @ solved).sum(axis=0), (L @ solved).sum(axis=0),
            (L @ inverse @ L_t).sum(axis=0))


def reduce_information(information: StateInformation) -> ReducedInformation:
    """The ReducedInformation of `information` (its motion eliminated, module docstring)."""
    motion = information.rig_from_target_columns
    free = np.flatnonzero(motion[:, 0] >= 0)
    size = information.observed.shape[0]
    is_camera = np.ones(size, bool)
    is_camera[motion[free].ravel()] = False
    camera_columns = np.flatnonzero(is_camera)
    compact = np.full(size + 1, -1)          # compact[-1]: a fixed column's -1 stays -1
    compact[camera_columns] = np.arange(camera_columns.size)
    A = information.observed + information.prior
    A_cc = A[np.ix_(camera_columns, camera_columns)]
    num_camera = camera_columns.size
    schur, mean, mean_var = (np.zeros((num_camera, num_camera)),
                             np.zeros((POSE_DOF, num_camera)), np.zeros((POSE_DOF,) * 2))
    if free.size:
        blocks = motion[free]                                          # (n, 6)
        A_jj = A[blocks[:, :, None], blocks[:, None, :]]
        A_jc = A[blocks[:, :, None], camera_columns[None, None, :]]
        schur, mean, mean_var = _frame_terms(A_jj, A_jc,
                                             information.solution.rig_from_target.t[free])
    remap = lambda columns: None if columns is None else compact[columns]  # noqa: E731
    return ReducedInformation(
        information.solution, A_cc, information.prior[np.ix_(camera_columns, camera_columns)],
        schur, mean, mean_var, bool(free.size), tuple(remap(c) for c in
                                                      information.intrinsics_columns),
        remap(information.cam_from_rig_columns), remap(information.warp_columns),
        information.points, information.warp_basis, information.warp, information.sigma_px)


def reduced_with_view(reduced: ReducedInformation, rig_from_target: Pose, camera, point
                      ) -> ReducedInformation:
    """`reduced` with one more position observed (first order; calib.uncertainty.
    with_added_view's meaning): rig_from_target Pose(R (3, 3), t (3,)), camera and
    point (K,) int the view's observations."""
    camera, point, R, t = checked_added_view(rig_from_target, camera, point)
    s = reduced.solution
    position = s.rig_from_target.R.shape[0]
    solution = dataclasses.replace(
        s, rig_from_target=Pose(np.concatenate([s.rig_from_target.R, R[None]]),
                                np.concatenate([s.rig_from_target.t, t[None]])),
        frames=np.append(s.frames, position))
    num_camera = reduced.A_cc.shape[0]
    motion = np.full((position + 1, POSE_DOF), -1)
    if reduced.varies_motion:
        motion[position] = np.arange(num_camera, num_camera + POSE_DOF)
    out = dataclasses.replace(reduced, solution=solution)
    if not camera.size:
        return out
    layout = (list(reduced.intrinsics_columns), reduced.cam_from_rig_columns, motion,
              reduced.warp_columns, num_camera + (POSE_DOF if reduced.varies_motion else 0))
    view = _AddedView(reduced.points, camera, np.full(camera.size, position), point,
                      np.ones(camera.size), reduced.warp_basis, reduced.warp)
    J = _observation_jacobian(view, np.ones(camera.size, bool), solution, layout).toarray()
    J_c, J_m = J[:, :num_camera], J[:, num_camera:]
    A_cc = reduced.A_cc + J_c.T @ J_c
    if not reduced.varies_motion:
        return dataclasses.replace(out, A_cc=A_cc)
    A_jj = J_m.T @ J_m
    if np.linalg.matrix_rank(A_jj) < POSE_DOF:
        raise InputError("the added view does not determine its own pose (too few or "
                         "collinear points)", source="point")
    schur, mean, mean_var = _frame_terms(A_jj[None], (J_m.T @ J_c)[None], t[None])
    return dataclasses.replace(out, A_cc=A_cc, schur_sum=reduced.schur_sum + schur,
                               mean_sum=reduced.mean_sum + mean,
                               mean_var_sum=reduced.mean_var_sum + mean_var)


def reduced_covariance(reduced: ReducedInformation) -> np.ndarray:
    """(F_c + 6, F_c + 6) Var(z), z = (b_c, u), px-scaled by sigma^2 (module docstring).
    InputError when the camera block is not determined (S singular)."""
    S_inv = normal_inverse(reduced.A_cc - reduced.schur_sum)
    n = reduced.solution.frames.size
    K = reduced.mean_sum / n
    X = np.vstack([S_inv, -K @ S_inv])                                 # (F_c + 6, F_c)
    cov = X @ np.hstack([np.eye(len(S_inv)), -K.T])                  # rows of T A^-1 T^T
    cov[-POSE_DOF:, -POSE_DOF:] += reduced.mean_var_sum / n ** 2
    if np.any(reduced.prior_cc != 0):
        cov -= X @ reduced.prior_cc @ X.T
    cov *= reduced.sigma_px ** 2
    return 0.5 * (cov + cov.T)


def reduced_gradient(points_in_cam, reduced: ReducedInformation, camera: int, *,
                     at_infinity: bool = False) -> np.ndarray:
    """(..., 2, F_c + 6) dq'/dz of points (..., 3) of `camera` (projection_gradient's
    derivative, the motion through u).  It depends on the cameras' state alone, not on
    the positions: the same for every view added."""
    camera = _check_camera(camera, reduced.solution)
    points = _query_points(points_in_cam, at_infinity)
    flat = points.reshape(-1, 3)
    s = reduced.solution
    R_c, t_c = s.cam_from_rig.R[camera], s.cam_from_rig.t[camera]
    moved = flat if at_infinity else flat - t_c
    in_rig = moved @ R_c                                               # R_c^T (p - t_c)
    proj = project(flat, s.models[camera], s.intrinsics[camera], get_gradients=True)
    dq_dx = proj.dpixels_dpoints
    out = np.zeros((flat.shape[0], 2, reduced.size))
    for columns, values in ((reduced.intrinsics_columns[camera], proj.dpixels_dparams),
                            (reduced.cam_from_rig_columns[camera],
                             dq_dx @ _pose_derivative(moved, at_infinity))):
        kept = columns >= 0
        out[..., columns[kept]] = values[..., kept]
    if reduced.varies_motion:
        out[..., -POSE_DOF:] = dq_dx @ R_c @ _pose_derivative(in_rig, at_infinity)
    return out.reshape(points.shape[:-1] + (2, reduced.size))


def reduced_stdev(gradient: np.ndarray, covariance: np.ndarray) -> np.ndarray:
    """(...) worst-direction 1-sigma (px) of gradients (..., 2, F_c + 6) through Var(z)."""
    var_q = np.einsum("...in,...jn->...ij", gradient @ covariance, gradient)
    return worst_direction_stdev(var_q)
