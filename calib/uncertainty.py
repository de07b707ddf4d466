"""Projection uncertainty as mrcal defines it: the input noise propagated through the
calibration's optimization to the projection of a point, the reference frame included.

A calibration is a least-squares solve (calib.bundle) of the state b = (intrinsics of every
camera, cam_from_rig, rig_from_target of every position, the target's warp).  Pixel noise of
std sigma on the observations moves the solution by db with (mrcal "Projection uncertainty",
https://mrcal.secretsauce.net/uncertainty.html, "Propagating input noise")

    Var(b) = sigma^2 A^-1 (J_o^T W J_o) A^-1,      A = J_o^T W J_o + J_p^T J_p

where J_o is the Jacobian of the observations' residuals (W their weights) and J_p the
regularization priors' (calib.regularization): the priors are not noisy, so the sandwich;
without priors it is sigma^2 A^-1.  sigma defaults to the solve's own estimate
(BundleResult.residual_variance, per coordinate, like mrcal's).

What a user asks is where a point q of camera c projects, and a camera's pose is no fixed
thing: the rig frame itself is only known through the solve.  mrcal's answer ("Propagating
through projection", the mean over the frames): a point seen at q and range r is
p_cam = r unproject(q); in the rig frame p_rig = rig_from_cam p_cam; the target poses fix it
physically, p_target_j = target_j_from_rig p_rig at every observed position j.  A perturbed
solution b' puts it at p_rig' = mean_j rig'_from_target_j p_target_j (the boards stay where
they were, the frame moves with the solve), then q' = project'(cam'_from_rig p_rig').  So

    Var(q) = (dq'/db) Var(b) (dq'/db)^T,   dq'/db through the intrinsics of c, its
    cam_from_rig, and every position's rig_from_target (each with weight 1/M)

At infinity (at_infinity=True) the point is a direction, and only the rotations act.
The derivatives use calib.bundle's tangent: a rotation vector w on the left, R <- Exp(w) R,
and a translation change; the result does not depend on that choice.

    covariance = state_covariance(problem, result, options)      # after bundle_adjust
    rays = unproject(pixels, model, params)                       # (..., 3)
    Var_q = projection_uncertainty(5.0 * rays / |rays|, covariance, camera=1)   # (..., 2, 2)
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np
import scipy.linalg
import scipy.sparse

from rigcal.calib.bundle import BundleOptions, BundleProblem, BundleResult
from rigcal.calib.bundle_checks import POSE_DOF, check_problem
from rigcal.calib.models import project
from rigcal.calib.poses import Pose
from rigcal.errors import InputError

#: Observations whose Jacobian rows are built at once (J^T J is summed over such chunks).
_CHUNK_OBSERVATIONS = 50_000
#: What projection_uncertainty returns, as mrcal.projection_uncertainty's `what`.
WHAT = ("covariance", "worstdirection-stdev", "rms-stdev")


@dataclasses.dataclass(frozen=True)
class Solution:
    """A solved calibration state, as the uncertainty sees it.

    models            (C,) model names
    intrinsics        C arrays (N_c,)
    cam_from_rig      Pose(R (C, 3, 3), t (C, 3))
    rig_from_target   Pose(R (M, 3, 3), t (M, 3))
    frames            (n,) int: the positions the solve observed, those the rig frame is
                      averaged over (mrcal's frames)
    """

    models: tuple[str, ...]
    intrinsics: tuple[np.ndarray, ...]
    cam_from_rig: Pose
    rig_from_target: Pose
    frames: np.ndarray

    @classmethod
    def of(cls, models, result: BundleResult, frames: np.ndarray) -> "Solution":
        """The Solution of a BundleResult over the observed positions `frames` (n,)."""
        return cls(tuple(models), tuple(np.asarray(p, float) for p in result.intrinsics),
                   Pose(*result.cam_from_rig), Pose(*result.rig_from_target),
                   np.asarray(frames, int))


@dataclasses.dataclass(frozen=True)
class StateCovariance:
    """Var(b) of a solution's free state (see the module docstring).

    solution              Solution at which it was computed
    matrix                (F, F): sigma^2 A^-1 J_o^T W J_o A^-1; rotation rows in rad,
                          translations in metres, intrinsics in the model's units
    intrinsics_columns    C arrays (N_c,) int: each parameter's row in `matrix`, -1 if fixed
    cam_from_rig_columns  (C, 6) int, -1 where fixed (the reference camera)
    rig_from_target_columns (M, 6) int, -1 where fixed or not observed
    sigma_px              the input noise std it assumed (per coordinate, px)
    """

    solution: Solution
    matrix: np.ndarray
    intrinsics_columns: tuple[np.ndarray, ...]
    cam_from_rig_columns: np.ndarray
    rig_from_target_columns: np.ndarray
    sigma_px: float


# ------------------------------------------------------------- the state's columns --

def _columns(checked, options: BundleOptions, frames: np.ndarray):
    """Column indices of the free state (the layout is ours; only consistency matters)."""
    count = 0

    def take(n: int) -> np.ndarray:
        nonlocal count
        count += n
        return np.arange(count - n, count)

    intrinsics = []
    for mask in checked.fixed:
        columns = np.full(mask.size, -1)
        if options.vary_intrinsics:
            columns[~mask] = take(int(np.sum(~mask)))
        intrinsics.append(columns)
    num_cameras, num_positions = len(checked.models), checked.rig_from_target.R.shape[0]
    cam = np.full((num_cameras, POSE_DOF), -1)
    for c in range(num_cameras):
        if options.vary_extrinsics and c != options.reference_camera:
            cam[c] = take(POSE_DOF)
    motion = np.full((num_positions, POSE_DOF), -1)
    if options.vary_motion:
        for j in frames:
            motion[j] = take(POSE_DOF)
    warp = take(checked.warp_basis.shape[-1]) if checked.warp_basis is not None else None
    return intrinsics, cam, motion, warp, count


def _skew(v: np.ndarray) -> np.ndarray:
    """(..., 3, 3) [v]x of v (..., 3): [v]x u = v x u."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def _pose_derivative(moved: np.ndarray, rotation_only: bool = False) -> np.ndarray:
    """(..., 3, 6) d(Exp(w) a + t + dt)/d(w, dt) at 0 for a = `moved` (..., 3), the part
    the rotation acts on: [-[a]x, I] (translation columns 0 at infinity)."""
    out = np.zeros(moved.shape[:-1] + (3, POSE_DOF))
    out[..., :3] = -_skew(moved)
    if not rotation_only:
        out[..., 3:] = np.eye(3)
    return out


# ----------------------------------------------------------------- the Jacobian --

class _Triplets:
    """COO entries of a sparse Jacobian, gathered block by block."""

    def __init__(self):
        self.rows, self.cols, self.values = [], [], []

    def add(self, rows: np.ndarray, columns: np.ndarray, values: np.ndarray) -> None:
        """rows (K, 2), columns (n,) or (K, n) with -1 = fixed, values (K, 2, n)."""
        columns = np.broadcast_to(columns, (values.shape[0], values.shape[2]))
        r = np.broadcast_to(rows[:, :, None], values.shape)
        c = np.broadcast_to(columns[:, None, :], values.shape)
        kept = c >= 0
        self.rows.append(r[kept]), self.cols.append(c[kept]), self.values.append(values[kept])

    def matrix(self, num_rows: int, num_columns: int) -> scipy.sparse.csr_matrix:
        if not self.rows:
            return scipy.sparse.csr_matrix((num_rows, num_columns))
        return scipy.sparse.coo_matrix(
            (np.concatenate(self.values), (np.concatenate(self.rows), np.concatenate(self.cols))),
            shape=(num_rows, num_columns)).tocsr()


def _observation_jacobian(checked, inlier: np.ndarray, solution: Solution, layout
                          ) -> scipy.sparse.csr_matrix:
    """(2 K_in, F) Jacobian of sqrt(w) (x^ - x) of the inlier observations at `solution`."""
    intrinsics_cols, cam_cols, motion_cols, warp_cols, num_columns = layout
    camera, position, point = (a[inlier] for a in (checked.camera, checked.position,
                                                    checked.point))
    sqrt_w = np.sqrt(checked.weights[inlier])
    rows = np.arange(2 * camera.size).reshape(-1, 2)
    points = checked.points[point]
    if checked.warp_basis is not None:
        points = points + checked.warp_basis[point] @ checked.warp
    R_j, t_j = solution.rig_from_target.R[position], solution.rig_from_target.t[position]
    R_c, t_c = solution.cam_from_rig.R[camera], solution.cam_from_rig.t[camera]
    rotated_target = np.einsum("kij,kj->ki", R_j, points)
    in_cam = np.einsum("kij,kj->ki", R_c, rotated_target + t_j) + t_c
    triplets = _Triplets()
    for c in np.unique(camera):
        k = np.flatnonzero(camera == c)
        proj = project(in_cam[k], solution.models[c], solution.intrinsics[c],
                       get_gradients=True)
        dq_dx = proj.dpixels_dpoints * sqrt_w[k, None, None]               # (k, 2, 3)
        triplets.add(rows[k], intrinsics_cols[c],
                     proj.dpixels_dparams * sqrt_w[k, None, None])
        triplets.add(rows[k], cam_cols[c], dq_dx @ _pose_derivative(in_cam[k] - t_c[k]))
        dq_dy = dq_dx @ R_c[k]                                             # (k, 2, 3)
        triplets.add(rows[k], motion_cols[position[k]],
                     dq_dy @ _pose_derivative(rotated_target[k]))
        if warp_cols is not None:
            triplets.add(rows[k], warp_cols,
                         dq_dy @ R_j[k] @ checked.warp_basis[point[k]])
    return triplets.matrix(2 * camera.size, num_columns)


def _prior_jacobian(checked, layout) -> scipy.sparse.csr_matrix:
    """(R, F) Jacobian of the priors' rows scale (params[index] - target) + cross
    (params[partner] - its target)."""
    intrinsics_cols, num_columns = layout[0], layout[-1]
    rows, cols, values, offset = [], [], [], 0
    for c, prior in enumerate(checked.priors or ()):
        partner, _, cross = prior.partners()
        for index, weight in ((np.asarray(prior.index), np.asarray(prior.scale, float)),
                              (partner, cross)):
            columns = np.where(index >= 0, intrinsics_cols[c][np.maximum(index, 0)], -1)
            kept = columns >= 0                    # a fixed parameter's prior is constant
            rows.append(offset + np.arange(prior.size)[kept])
            cols.append(columns[kept]), values.append(weight[kept])
        offset += prior.size
    if not rows:
        return scipy.sparse.csr_matrix((0, num_columns))
    return scipy.sparse.coo_matrix(
        (np.concatenate(values), (np.concatenate(rows), np.concatenate(cols))),
        shape=(offset, num_columns)).tocsr()


@dataclasses.dataclass(frozen=True)
class StateInformation:
    """The normal equations of a solve at its solution, before they are inverted: what a
    view added to the problem adds to, to first order (with_added_view).

    solution        Solution at which the Jacobians are taken
    observed        (F, F) J_o^T W J_o of the inlier observations (J_o in px per unit)
    prior           (F, F) J_p^T J_p of the regularization priors (zeros without)
    intrinsics_columns, cam_from_rig_columns (C, 6), rig_from_target_columns (M, 6)
                    as StateCovariance's; warp_columns (2,) or None
    points          (P, 3) the target's points, object frame
    warp_basis      (P, 3, 2) or None;  warp (2,) the solved deflection (zeros without)
    sigma_px        the input noise std (per coordinate, px)
    """

    solution: Solution
    observed: np.ndarray
    prior: np.ndarray
    intrinsics_columns: tuple[np.ndarray, ...]
    cam_from_rig_columns: np.ndarray
    rig_from_target_columns: np.ndarray
    warp_columns: np.ndarray | None
    points: np.ndarray
    warp_basis: np.ndarray | None
    warp: np.ndarray
    sigma_px: float


def state_information(problem: BundleProblem, result: BundleResult,
                      options: BundleOptions | None = None, *,
                      observed_pixel_uncertainty: float | None = None) -> StateInformation:
    """The StateInformation of the solution `result` of `problem` solved with `options`,
    over its inliers (result.outliers left out).  observed_pixel_uncertainty: the pixel
    noise std (px, per coordinate); None: the solve's sqrt(result.residual_variance)."""
    options = BundleOptions() if options is None else options
    checked = check_problem(problem, options)
    inlier = ~np.asarray(result.outliers, bool)
    if inlier.shape != checked.camera.shape:
        raise InputError(f"result has {inlier.size} observations, the problem "
                         f"{checked.camera.size}", source="result")
    sigma = np.sqrt(result.residual_variance) if observed_pixel_uncertainty is None \
        else float(observed_pixel_uncertainty)
    if not (np.isfinite(sigma) and sigma > 0):
        raise InputError(f"must be a finite std > 0 (px), got {sigma}",
                         source="observed_pixel_uncertainty")
    frames = np.flatnonzero(np.bincount(checked.position[inlier],
                                        minlength=checked.rig_from_target.R.shape[0]))
    solution = Solution.of(checked.models, result, frames)
    layout = _columns(checked, options, frames)
    observed = np.zeros((layout[-1], layout[-1]))
    rows = np.flatnonzero(inlier)
    for start in range(0, rows.size, _CHUNK_OBSERVATIONS):   # bounded memory for big rigs
        chunk = np.zeros_like(inlier)
        chunk[rows[start:start + _CHUNK_OBSERVATIONS]] = True
        J_o = _observation_jacobian(checked, chunk, solution, layout)
        observed += (J_o.T @ J_o).toarray()
    J_p = _prior_jacobian(checked, layout)
    return StateInformation(solution, observed, (J_p.T @ J_p).toarray(), tuple(layout[0]),
                            layout[1], layout[2], layout[3], checked.points,
                            checked.warp_basis, checked.warp, float(sigma))



def normal_inverse(A: np.ndarray) -> np.ndarray:
    """A^-1 of a normal matrix A (F, F) (Cholesky); InputError when the observations do
    not determine every free parameter (A singular)."""
    try:
        factor = scipy.linalg.cho_factor(A)
    except np.linalg.LinAlgError:
        raise InputError("the observations do not determine every free parameter (the "
                         "normal equations are singular): no uncertainty",
                         source="problem") from None
    return scipy.linalg.cho_solve(factor, np.eye(A.shape[0]))

def covariance_from_information(information: StateInformation) -> StateCovariance:
    """Var(b) = sigma^2 A^-1 J_o^T W J_o A^-1, A = observed + prior (module docstring;
    sigma^2 A^-1 without priors).  InputError when the observations do not determine the
    state (a singular A)."""
    observed = information.observed
    inverse = normal_inverse(observed + information.prior)
    has_priors = bool(np.any(information.prior != 0))
    matrix = information.sigma_px ** 2 * (inverse @ observed @ inverse if has_priors
                                          else inverse)
    return StateCovariance(information.solution, 0.5 * (matrix + matrix.T),
                           information.intrinsics_columns, information.cam_from_rig_columns,
                           information.rig_from_target_columns, information.sigma_px)


def state_covariance(problem: BundleProblem, result: BundleResult,
                     options: BundleOptions | None = None, *,
                     observed_pixel_uncertainty: float | None = None) -> StateCovariance:
    """Var(b) of the solution `result` of `problem` solved with `options` (the module
    docstring's formula, at the solution, over its inliers: result.outliers left out).

    observed_pixel_uncertainty: the pixel noise std (px, per coordinate); None: the solve's
    sqrt(result.residual_variance).  InputError when the state is not determined by the
    observations (a singular A) or sigma is not a finite number > 0.
    """
    return covariance_from_information(state_information(
        problem, result, options, observed_pixel_uncertainty=observed_pixel_uncertainty))


class _AddedView(NamedTuple):
    """The fields of a CheckedProblem that _observation_jacobian reads, for one view."""

    points: np.ndarray
    camera: np.ndarray
    position: np.ndarray
    point: np.ndarray
    weights: np.ndarray
    warp_basis: np.ndarray | None
    warp: np.ndarray


def checked_added_view(rig_from_target: Pose, camera, point):
    """(camera (K,) int, point (K,) int, R (3, 3), t (3,)) of an added view's arguments
    (with_added_view's), checked."""
    camera, point = np.asarray(camera, int).ravel(), np.asarray(point, int).ravel()
    if camera.shape != point.shape:
        raise InputError(f"camera {camera.shape} and point {point.shape} must have one "
                         "entry per observation", source="camera")
    R, t = np.asarray(rig_from_target.R, float), np.asarray(rig_from_target.t, float)
    if R.shape != (3, 3) or t.shape != (3,):
        raise InputError(f"must be one pose, R (3, 3) and t (3,), got {R.shape}, {t.shape}",
                         source="rig_from_target")
    return camera, point, R, t


def with_added_view(information: StateInformation, rig_from_target: Pose, camera, point
                    ) -> StateInformation:
    """`information` with one more target position observed, to first order: the view's
    rows J_v join the Jacobian at the current solution (no re-solve), J^T J grows by
    J_v^T J_v.  The position's pose is a new free state block when the solve varied the
    motion (SLM; held fixed under LM), and it joins the frames the rig frame is averaged
    over (as it would in the solve that includes it).

    rig_from_target  Pose(R (3, 3), t (3,)) of the added position
    camera, point    (K,) int: camera index and target point index of each observation
                     (the pixels themselves do not enter the first order; unit weights)
    """
    camera, point, R, t = checked_added_view(rig_from_target, camera, point)
    s = information.solution
    position = s.rig_from_target.R.shape[0]
    varies_motion = bool(np.any(information.rig_from_target_columns >= 0))
    size = information.observed.shape[0]
    grown = size + (POSE_DOF if varies_motion else 0)
    new_columns = np.arange(size, grown) if varies_motion else np.full(POSE_DOF, -1)
    motion_columns = np.vstack([information.rig_from_target_columns, new_columns])
    solution = dataclasses.replace(
        s, rig_from_target=Pose(np.concatenate([s.rig_from_target.R, R[None]]),
                                np.concatenate([s.rig_from_target.t, t[None]])),
        frames=np.append(s.frames, position))
    observed = np.zeros((grown, grown))
    observed[:size, :size] = information.observed
    prior = np.zeros((grown, grown))
    prior[:size, :size] = information.prior
    layout = (list(information.intrinsics_columns), information.cam_from_rig_columns,
              motion_columns, information.warp_columns, grown)
    if camera.size:
        view = _AddedView(information.points, camera, np.full(camera.size, position), point,
                          np.ones(camera.size), information.warp_basis, information.warp)
        J_v = _observation_jacobian(view, np.ones(camera.size, bool), solution,
                                    layout).toarray()          # one view: small and dense
        observed += J_v.T @ J_v
    return dataclasses.replace(information, solution=solution, observed=observed,
                               prior=prior, rig_from_target_columns=motion_columns)


# --------------------------------------------------------- through the projection --

def _query_points(points_in_cam, at_infinity: bool) -> np.ndarray:
    points = np.asarray(points_in_cam, dtype=float)
    if points.ndim < 1 or points.shape[-1] != 3 or not np.all(np.isfinite(points)):
        raise InputError(f"must be finite points (..., 3), got shape {points.shape}",
                         source="points_in_cam")
    if at_infinity:
        points = points / np.linalg.norm(points, axis=-1, keepdims=True)
    return points


def _check_camera(camera, solution: Solution) -> int:
    if isinstance(camera, bool) or not isinstance(camera, (int, np.integer)) or \
            not 0 <= camera < len(solution.models):
        raise InputError(f"must be a camera index in [0, {len(solution.models)}), got "
                         f"{camera!r}", source="camera")
    return int(camera)


def projection_gradient(points_in_cam: np.ndarray, covariance: StateCovariance, camera: int,
                        *, at_infinity: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """dq'/db of points (G, 3) of `camera` through the frames' mean (module docstring):
    (G, 2, n) on the state columns (n,) it touches."""
    s = covariance.solution
    R_c, t_c = s.cam_from_rig.R[camera], s.cam_from_rig.t[camera]
    in_rig = (points_in_cam - (0 if at_infinity else t_c)) @ R_c     # R_c^T (p - t_c)
    proj = project(points_in_cam, s.models[camera], s.intrinsics[camera], get_gradients=True)
    dq_dx = proj.dpixels_dpoints                                        # (G, 2, 3)
    moved = points_in_cam if at_infinity else points_in_cam - t_c
    blocks = [(covariance.intrinsics_columns[camera], proj.dpixels_dparams),
              (covariance.cam_from_rig_columns[camera],
               dq_dx @ _pose_derivative(moved, at_infinity))]
    dq_drig = dq_dx @ R_c
    for j in s.frames:
        arm = in_rig if at_infinity else in_rig - s.rig_from_target.t[j]
        blocks.append((covariance.rig_from_target_columns[j],
                       dq_drig @ _pose_derivative(arm, at_infinity) / s.frames.size))
    columns = np.concatenate([c for c, _ in blocks])
    values = np.concatenate([v for _, v in blocks], axis=-1)
    kept = columns >= 0
    return values[..., kept], columns[kept]


def projection_uncertainty(points_in_cam, covariance: StateCovariance, camera: int, *,
                           at_infinity: bool = False, what: str = "covariance") -> np.ndarray:
    """The projection uncertainty of points seen by `camera` (mrcal.projection_uncertainty).

    points_in_cam  (..., 3) point_in_cam, metres (at_infinity: directions, range ignored)
    covariance     StateCovariance of the calibration (state_covariance)
    camera         the camera's index in the calibration
    what           "covariance": Var(q) (..., 2, 2) px^2; "worstdirection-stdev": the
                   1-sigma ellipse's major semi-axis (...), px; "rms-stdev":
                   sqrt(trace(Var(q)) / 2) (...), px
    NaN where the model cannot project the point.
    """
    if what not in WHAT:
        raise InputError(f"must be one of {', '.join(WHAT)}, got {what!r}", source="what")
    camera = _check_camera(camera, covariance.solution)
    points = _query_points(points_in_cam, at_infinity)
    flat = points.reshape(-1, 3)
    gradient, columns = projection_gradient(flat, covariance, camera, at_infinity=at_infinity)
    block = covariance.matrix[np.ix_(columns, columns)]
    var_q = np.einsum("gin,gjn->gij", gradient @ block, gradient)
    var_q = var_q.reshape(points.shape[:-1] + (2, 2))
    if what == "covariance":
        return var_q
    if what == "rms-stdev":
        return np.sqrt(np.trace(var_q, axis1=-2, axis2=-1) / 2)
    return worst_direction_stdev(var_q)


def worst_direction_stdev(var_q: np.ndarray) -> np.ndarray:
    """(...) the major semi-axis sqrt(l_max) of 2x2 covariances (..., 2, 2)."""
    a, b, c = var_q[..., 0, 0], var_q[..., 0, 1], var_q[..., 1, 1]
    return np.sqrt((a + c) / 2 + np.sqrt((a - c) ** 2 / 4 + b ** 2))


def reproject_through(points_in_cam, nominal: Solution, perturbed: Solution, camera: int, *,
                      at_infinity: bool = False) -> np.ndarray:
    """(..., 2) where `perturbed` projects the points (..., 3) that `nominal`'s camera
    sees at points_in_cam: through nominal's rig frame to the targets, back through
    perturbed's target poses averaged over nominal.frames, then perturbed's camera (the
    nonlinear map projection_uncertainty linearizes; a Monte Carlo draw's outcome)."""
    camera = _check_camera(camera, nominal)
    points = _query_points(points_in_cam, at_infinity)
    R_c, t_c = nominal.cam_from_rig.R[camera], nominal.cam_from_rig.t[camera]
    in_rig = (points - (0 if at_infinity else t_c)) @ R_c
    frames = nominal.frames
    R_j, t_j = nominal.rig_from_target.R[frames], nominal.rig_from_target.t[frames]
    R_jp, t_jp = perturbed.rig_from_target.R[frames], perturbed.rig_from_target.t[frames]
    shift = 0 if at_infinity else 1
    # p_target_j = R_j^T (p - t_j), then R'_j p_target_j + t'_j, mean over j
    relative = np.einsum("jab,jcb->jac", R_jp, R_j)                    # R'_j R_j^T
    in_rig_p = np.einsum("jab,...b->...ja", relative, in_rig)
    in_rig_p = in_rig_p + shift * (t_jp - np.einsum("jab,jb->ja", relative, t_j))
    in_rig_p = in_rig_p.mean(axis=-2)
    Rp, tp = perturbed.cam_from_rig.R[camera], perturbed.cam_from_rig.t[camera]
    in_cam_p = in_rig_p @ Rp.T + shift * tp
    return project(in_cam_p, perturbed.models[camera], perturbed.intrinsics[camera])
