"""Bundle adjustment: cameras of a rig observe a known target at several positions.

One engine (Ceres, calib/native/bundle_problem.cc) for every calibration in rigcal:
single camera (C = 1), and the rig refinements of Personnaz & Sturm 2002 §3.3 /
§4.1: "LM" (intrinsics and cam_from_rig vary, the motion rig_from_target is
fixed) and "SLM" (everything jointly, exploiting the block structure of eq. 13
by Schur elimination of the position blocks).

Model (Personnaz eq. 5): minimise  chi = sum_l w_l ||x_l - x^_l||^2  over the
free parameters, x^_l = project(intrinsics[c], cam_from_rig[c] * rig_from_target[j] * X_i)
for observation l = (camera c, position j, target point i).

Parameterization (documented at the solver, bundle_problem.h): rotations are unit
quaternions on Ceres' QuaternionManifold (Personnaz §2.1-2.2), translations
3-vectors; a pose is one 7-parameter block with a 6-dimensional tangent.  At
this boundary poses are Pose(R (n, 3, 3), t (n, 3)) named a_from_b
(x_a = R x_b + t).  Uncertainties of a pose are given in its tangent
(rx, ry, rz, tx, ty, tz): a rotation vector w in radians applied on the left,
R <- Exp(w) R, and a translation change in metres.

Residual blocks (for speed; the least-squares problem is the same): one Ceres
block per view (camera c, position j) holding all its observations, with
analytic Jacobians: the two poses' rotation matrices once per block, the chain
x_cam = R_c (R_j X + t_j) + t_c written out including d(R(q) x)/dq in the
quaternion's 4 ambient coordinates (Ceres' QuaternionManifold then maps them to
the tangent), and d pixel / d (x_cam, intrinsics) from calib/native/projection.h
(analytic OpenCV distortion Jacobians; a ceres::Jet through the CamCal
distortions, or through the whole model for the others).  A view of more than
(N + 7) / 2 points is then handed to Ceres compressed: R of the Householder QR
of [J r] in the poses' tangent spaces (one view sees only the composed pose, so
the camera pose's columns are a fixed 6 x 6 map of the target pose's: N + 7
rows instead of 2 P, N + 9 with a target warp), which has the same J^T J,
J^T r and ||r||^2, hence the same LM steps, Schur complement
and covariance ("square-root" bundle adjustment, per view).  A robust loss acts
on a block's squared norm, so with a loss each observation is its own block
(BundleOptions.group_views).

Example (problem: a BundleProblem; see bench/bundle.py make_synthetic_rig):

    result = bundle_adjust(problem, BundleOptions(loss="huber", loss_scale_px=1.0,
                                                  outlier_threshold_px=3.0,
                                                  compute_covariance=True))
    result.rms_px, result.linear_solver, result.outliers.sum(), result.intrinsics_std
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple, Sequence

import numpy as np

from rigcal.calib import _bundle
from rigcal.calib.bundle_checks import (POSE_DOF, CheckedProblem, board_count,
                                        check_observability, check_problem, check_start,
                                        free_counts, warp_count)
from rigcal.calib.models import model_info
from rigcal.calib.poses import Pose
from rigcal.calib.target_warp import TARGET_WARP_NAMES
from rigcal.errors import InputError

#: Robust losses by name (Ceres HuberLoss / CauchyLoss on the squared pixel error).
LOSSES = ("none", "huber", "cauchy")
#: Linear solvers one may force; "auto" chooses by problem size (see bundle_problem.cc).
LINEAR_SOLVERS = ("auto", "DENSE_SCHUR", "SPARSE_SCHUR", "ITERATIVE_SCHUR", "DENSE_QR",
                  "DENSE_NORMAL_CHOLESKY", "SPARSE_NORMAL_CHOLESKY")
_SCHUR_SOLVERS = ("DENSE_SCHUR", "SPARSE_SCHUR", "ITERATIVE_SCHUR")
#: Names of a pose's tangent coordinates (rad, rad, rad, m, m, m).
POSE_TANGENT_NAMES = ("rx", "ry", "rz", "tx", "ty", "tz")


# ----------------------------------------------------------------- types --

@dataclasses.dataclass(frozen=True)
class Observations:
    """K observations of target points.

    camera    (K,) int   camera index c in [0, C)
    position  (K,) int   target position j in [0, M)
    point     (K,) int   target point i in [0, P)
    pixels    (K, 2)     observed pixel (0, 0) = centre of the top-left pixel
    weights   (K,) > 0   multiplies the squared pixel error (1/sigma^2 up to a
                         common factor); None = all 1
    """

    camera: np.ndarray
    position: np.ndarray
    point: np.ndarray
    pixels: np.ndarray
    weights: np.ndarray | None = None


@dataclasses.dataclass(frozen=True)
class BundleProblem:
    """What is observed and where the solver starts.

    models           (C,) registered model names, one per camera
    intrinsics       C arrays (N_c,) in the model's parameter order
    cam_from_rig     Pose(R (C, 3, 3), t (C, 3)), a (R, t) pair, or (C, 4, 4) matrices;
                     the rig frame is camera `reference_camera`'s frame
    rig_from_target  Pose(R (M, 3, 3), t (M, 3)), (R, t), or (M, 4, 4): the motion
    target_points    (P, 3) in the target frame, metres; held fixed
    observations     Observations of K points
    target_warp_basis  (P, 3, 2) or None: with it the target's shape is estimated too,
                     point i at X_i + B_i k with k = target_warp (2,) free (e.g.
                     target_warp_basis(points): a board deflection); None: rigid target
    target_warp      (2,) start of k (None: zeros)
    intrinsics_priors  (C,) calib.regularization.IntrinsicsPrior (size 0: none) or None:
                     residuals added per camera, e.g. regularization_priors(...)
    object_from_board  Pose(R (B, 3, 3), t (B, 3)) or None: a target of B boards whose
                     relative poses are estimated too (MC-Calib's calibration object;
                     bundle_boards.h): point i is given in board point_board[i]'s frame,
                     at object_from_board[b] in the target frame; board 0's pose must be
                     the identity (it is the target frame, held fixed).  Not with a warp.
    point_board      (P,) int in [0, B): the board of every target point
    """

    models: Sequence[str]
    intrinsics: Sequence[np.ndarray]
    cam_from_rig: Pose | tuple | np.ndarray
    rig_from_target: Pose | tuple | np.ndarray
    target_points: np.ndarray
    observations: Observations
    target_warp_basis: np.ndarray | None = None
    target_warp: np.ndarray | None = None
    intrinsics_priors: Sequence | None = None
    object_from_board: Pose | tuple | None = None
    point_board: np.ndarray | None = None


@dataclasses.dataclass(frozen=True)
class BundleOptions:
    """Which blocks vary, the loss, stopping and reporting.

    vary_intrinsics, vary_extrinsics, vary_motion
        the block choices of Personnaz §4.1: LM = (True, True, False),
        SLM = (True, True, True); a single camera with known motion = (True, *, False).
    reference_camera     its cam_from_rig is held fixed (the rig frame); None: none
                         (only allowed with fixed motion: otherwise the gauge is free)
    fixed_intrinsics     parameters held fixed: None; a tuple of names for every camera,
                         e.g. ("cx", "cy"); or per camera (C,) a tuple of names or a
                         (N_c,) bool mask
    loss                 "none" | "huber" | "cauchy" (on the weighted pixel error)
    loss_scale_px        the robust loss's scale, px (> 0)
    outlier_threshold_px observations whose weighted pixel error sqrt(w / max w) |r| (a
                         threshold in pixels of the best-weighted ones) exceeds this after a
                         solve are removed and the problem re-solved, until none is; None:
                         never
    max_outlier_rounds   at most this many re-solves
    max_iterations, function_tolerance, gradient_tolerance, parameter_tolerance
                         Ceres' stopping rules (per solve); the function tolerance applies to
                         accepted steps only (a rejected step's small cost change is no sign
                         of convergence)
    linear_solver        "auto" (by size; reported in the result) or one of LINEAR_SOLVERS
    compute_covariance   compute parameter standard deviations and the covariance
    num_threads          Ceres threads; None: 1.  Ceres' threads add into the Schur
                         complement in an order that varies run to run, and a nearly
                         flat problem (opencv8's rational terms on OpenCV's stereo sample)
                         then ends at another point each run (fx 532-534 px); one thread
                         gives the same rig every run, as mrcal does
    group_views          one Ceres residual block per view (camera, position) holding all
                         its observations (fast); False: one block per observation.  With a
                         robust loss every observation is its own block regardless (the loss
                         acts on each point's squared error).  Same least-squares problem
                         either way.
    compress_views       hand a view block of many points to Ceres as the R factor of the
                         QR of its [J r] (N + 7 rows; same normal equations); False: its
                         2 P rows as they are
    initial_trust_region Ceres' initial trust-region radius (Levenberg-Marquardt's 1/mu_0,
                         Jacobi-scaled units; > 0).  Large = start near Gauss-Newton steps,
                         which suits a start from INITIAL; LM shrinks it on a failed step.
                         Ceres' default 1e4 took 7 instead of 5 iterations on the benchmark rig
                         (bench/bundle.py, C=4, M=200) to the same minimum.
    """

    vary_intrinsics: bool = True
    vary_extrinsics: bool = True
    vary_motion: bool = True
    reference_camera: int | None = 0
    fixed_intrinsics: Sequence | None = None
    loss: str = "none"
    loss_scale_px: float = 1.0
    outlier_threshold_px: float | None = None
    max_outlier_rounds: int = 10
    max_iterations: int = 100
    function_tolerance: float = 1e-10
    gradient_tolerance: float = 1e-12
    parameter_tolerance: float = 1e-10
    linear_solver: str = "auto"
    compute_covariance: bool = False
    num_threads: int | None = None
    group_views: bool = True
    initial_trust_region: float = 1e6
    compress_views: bool = True


class ParameterLabel(NamedTuple):
    """One row of a covariance matrix: block ("intrinsics" | "cam_from_rig"),
    camera index, and the parameter's name (a model name or POSE_TANGENT_NAMES)."""

    block: str
    index: int
    name: str


@dataclasses.dataclass(frozen=True)
class ParameterCovariance:
    """Joint covariance of the free camera parameters (intrinsics, cam_from_rig).

    matrix  (F, F), scaled by the residual variance; pose rows in the tangent
            (rad, m) of POSE_TANGENT_NAMES
    labels  (F,) ParameterLabel of each row
    With free motion it is the marginal over the positions (those blocks of the
    full inverse); with the motion fixed (LM) it is conditional on the given motion,
    hence smaller than the truth when that motion is itself uncertain.
    """

    matrix: np.ndarray
    labels: tuple[ParameterLabel, ...]


@dataclasses.dataclass(frozen=True)
class BundleResult:
    """The solution and how it was obtained.

    intrinsics          C arrays (N_c,)
    cam_from_rig        Pose(R (C, 3, 3), t (C, 3))
    rig_from_target     Pose(R (M, 3, 3), t (M, 3))
    residuals           (K, 2) x^ - x in px, unweighted, at the solution, for every
                        observation (outliers included)
    rms_px              sqrt(mean ||x^ - x||^2) over inliers (per point, like OpenCV;
                        mrcal's per-coordinate RMS is this / sqrt(2))
    rms_px_per_camera   (C,) the same per camera (NaN for a camera without inliers)
    outliers            (K,) bool, rejected by the outlier loop (never silently)
    outlier_round       (K,) int, the 0-based round that rejected it, -1 inlier
    iterations          Ceres iterations over all rounds;  rounds: number of solves
    termination         Ceres' termination type, e.g. "CONVERGENCE", "NO_CONVERGENCE"
    converged           termination == "CONVERGENCE"
    message, report     Ceres' message and full report (timings, solver) of the last solve
    profile             Ceres' time split (s) and step counts summed over every solve
                        (its iteration 0 counts as a successful step)
                        (keys: solves, successful_steps, unsuccessful_steps, residual_blocks,
                        parameter_blocks, preprocessor, residual_evaluation,
                        jacobian_evaluation, linear_solver, minimizer, postprocessor, total;
                        seconds, cost: (I,) after each iteration of each solve, the seconds
                        since the run began and Ceres' cost)
    linear_solver       the linear solver Ceres used, e.g. "DENSE_SCHUR"
    initial_cost, final_cost   Ceres' 1/2 sum rho(w ||r||^2) of the first / last solve
    num_free_parameters tangent dimension F_total of all free blocks
    residual_variance   sigma^2 = sum_inliers w ||r||^2 / (2 K_in - F_total), px^2
    covariance_status   "ok", "not requested", or why it failed (e.g. rank deficient)
    intrinsics_std      C arrays (N_c,), NaN where fixed or not computed
    cam_from_rig_std    (C, 6) tangent std (rad, m), NaN where fixed
    rig_from_target_std (M, 6)
    rig_from_target_covariance (M, 6, 6) or None; NaN where fixed
    covariance          ParameterCovariance or None (camera parameters; the warp's rows
                        are in target_warp_covariance, the marginal of the same inverse)
    warnings            tuple of messages (e.g. a position left with too few inliers)
    target_warp         (2,) the estimated warp k (BundleProblem.target_warp_basis), or None
    target_warp_std     (2,) its std, NaN when not computed; None without a warp
    target_warp_covariance  (2, 2) or None
    object_from_board   Pose(R (B, 3, 3), t (B, 3)) of a target of several boards, or None
    object_from_board_std  (B, 6) tangent std (rad, m); NaN for board 0 and when not computed
    """

    intrinsics: list[np.ndarray]
    cam_from_rig: Pose
    rig_from_target: Pose
    residuals: np.ndarray
    rms_px: float
    rms_px_per_camera: np.ndarray
    outliers: np.ndarray
    outlier_round: np.ndarray
    iterations: int
    rounds: int
    termination: str
    converged: bool
    message: str
    report: str
    linear_solver: str
    initial_cost: float
    final_cost: float
    num_free_parameters: int
    residual_variance: float
    covariance_status: str
    intrinsics_std: list[np.ndarray]
    cam_from_rig_std: np.ndarray
    rig_from_target_std: np.ndarray
    rig_from_target_covariance: np.ndarray | None
    covariance: ParameterCovariance | None
    warnings: tuple[str, ...]
    target_warp: np.ndarray | None = None
    target_warp_std: np.ndarray | None = None
    target_warp_covariance: np.ndarray | None = None
    object_from_board: Pose | None = None
    object_from_board_std: np.ndarray | None = None
    profile: dict = dataclasses.field(default_factory=dict)


def _check_options(options: BundleOptions, num_cameras: int) -> None:
    if options.loss not in LOSSES:
        raise InputError(f"must be one of {LOSSES}, got {options.loss!r}", source="options.loss")
    if not (np.isfinite(options.loss_scale_px) and options.loss_scale_px > 0):
        raise InputError("must be a finite number > 0 (px)", source="options.loss_scale_px")
    threshold = options.outlier_threshold_px
    if threshold is not None and not (np.isfinite(threshold) and threshold > 0):
        raise InputError("must be None or a finite number > 0 (px)",
                         source="options.outlier_threshold_px")
    for name in ("max_iterations", "max_outlier_rounds"):
        value = getattr(options, name)
        if not isinstance(value, (int, np.integer)) or value < (1 if name == "max_iterations"
                                                                 else 0):
            raise InputError(f"must be an integer >= 1 (0 for rounds), got {value!r}",
                             source=f"options.{name}")
    for name in ("function_tolerance", "gradient_tolerance", "parameter_tolerance"):
        value = getattr(options, name)
        if not (np.isfinite(value) and value >= 0):
            raise InputError("must be a finite number >= 0", source=f"options.{name}")
    radius = options.initial_trust_region
    if not (isinstance(radius, (int, float, np.floating)) and np.isfinite(radius) and radius > 0):
        raise InputError("must be a finite number > 0", source="options.initial_trust_region")
    if options.linear_solver not in LINEAR_SOLVERS:
        raise InputError(f"must be one of {LINEAR_SOLVERS}", source="options.linear_solver")
    if options.linear_solver in _SCHUR_SOLVERS and not options.vary_motion:
        raise InputError("a Schur solver eliminates the positions, which are fixed here "
                         "(vary_motion=False)", source="options.linear_solver")
    reference = options.reference_camera
    if reference is not None and not (isinstance(reference, (int, np.integer))
                                      and 0 <= reference < num_cameras):
        raise InputError(f"must be None or a camera index in [0, {num_cameras})",
                         source="options.reference_camera")
    if reference is None and options.vary_motion and options.vary_extrinsics:
        raise InputError("with free motion and free extrinsics one camera must be held "
                         "fixed (the rig frame); otherwise the gauge is undetermined",
                         source="options.reference_camera")
    if options.num_threads is not None and not (isinstance(options.num_threads, int)
                                                and options.num_threads >= 1):
        raise InputError("must be None or an integer >= 1", source="options.num_threads")


# ---------------------------------------------------------------- solver --

def _native_options(options: BundleOptions, fixed: list[np.ndarray],
                    priors: list | None = None) -> "_bundle.SolveOptions":
    native = _bundle.SolveOptions()
    native.vary_intrinsics = bool(options.vary_intrinsics)
    native.vary_extrinsics = bool(options.vary_extrinsics)
    native.vary_motion = bool(options.vary_motion)
    native.reference_camera = -1 if options.reference_camera is None else int(
        options.reference_camera)
    native.fixed_intrinsics = [np.flatnonzero(mask).tolist() for mask in fixed]
    if priors is not None:
        native.prior_index = [p.index.tolist() for p in priors]
        native.prior_target = [p.target.tolist() for p in priors]
        native.prior_scale = [p.scale.tolist() for p in priors]
        if any(p.partner is not None for p in priors):
            rows = [p.partners() for p in priors]
            native.prior_partner = [partner.tolist() for partner, _, _ in rows]
            native.prior_partner_target = [target.tolist() for _, target, _ in rows]
            native.prior_cross = [cross.tolist() for _, _, cross in rows]
    native.loss = options.loss
    native.loss_scale = float(options.loss_scale_px)
    native.max_iterations = int(options.max_iterations)
    native.function_tolerance = float(options.function_tolerance)
    native.gradient_tolerance = float(options.gradient_tolerance)
    native.parameter_tolerance = float(options.parameter_tolerance)
    native.outlier_threshold = (np.inf if options.outlier_threshold_px is None
                                else float(options.outlier_threshold_px))
    native.max_outlier_rounds = int(options.max_outlier_rounds)
    native.linear_solver = options.linear_solver
    native.compute_covariance = bool(options.compute_covariance)
    native.num_threads = int(options.num_threads or 1)
    native.group_views = bool(options.group_views)
    native.compress_views = bool(options.compress_views)
    native.initial_trust_region_radius = float(options.initial_trust_region)
    return native


def bundle_adjust(problem: BundleProblem, options: BundleOptions | None = None) -> BundleResult:
    """Refines the problem's parameters (Personnaz eq. 5) and reports how.

    Every input is validated first (InputError naming the argument); Ceres'
    own failures (e.g. no convergence) are reported in the result, never raised.
    See BundleProblem, BundleOptions and BundleResult for shapes.
    """
    options = BundleOptions() if options is None else options
    if not isinstance(problem, BundleProblem):
        raise TypeError(f"problem must be a BundleProblem, got {type(problem).__name__}")
    if not isinstance(options, BundleOptions):
        raise TypeError(f"options must be a BundleOptions, got {type(options).__name__}")
    _check_options(options, len(list(problem.models)))
    checked = check_problem(problem, options)
    check_observability(checked, options)
    check_start(checked)
    raw = _bundle.solve(
        checked.models, checked.intrinsics, checked.cam_from_rig.R, checked.cam_from_rig.t,
        checked.rig_from_target.R, checked.rig_from_target.t, checked.points,
        checked.camera, checked.position, checked.point, checked.pixels, checked.weights,
        checked.warp, np.zeros(0) if checked.warp_basis is None else checked.warp_basis,
        _native_options(options, checked.fixed, checked.priors),
        **({} if checked.object_from_board is None else dict(
            board_R=checked.object_from_board.R, board_t=checked.object_from_board.t,
            point_board=checked.point_board)))
    return _result(raw, checked, options)


def _result(raw: dict, checked: CheckedProblem, options: BundleOptions) -> BundleResult:
    outlier_round = np.asarray(raw["outlier_round"], dtype=int)
    inlier = outlier_round < 0
    residuals = raw["residuals"]
    squared = np.sum(residuals ** 2, axis=1)
    per_camera, per_position = free_counts(checked, options)
    used_positions = np.bincount(checked.position[inlier], minlength=per_position.size) > 0
    num_free = int(per_camera.sum() + per_position[used_positions].sum()) + warp_count(checked) \
        + board_count(checked)
    dof = 2 * int(inlier.sum()) - num_free
    variance = float(np.sum(checked.weights[inlier] * squared[inlier]) / dof) if dof > 0 \
        else float("nan")
    stds = _standard_deviations(raw, checked, variance)
    warp = None if checked.warp_basis is None else np.asarray(raw["target_warp"])
    boards = None if checked.object_from_board is None else Pose(
        np.asarray(raw["object_from_board_R"]), np.asarray(raw["object_from_board_t"]))
    return BundleResult(
        intrinsics=list(raw["intrinsics"]),
        cam_from_rig=Pose(raw["cam_from_rig_R"], raw["cam_from_rig_t"]),
        rig_from_target=Pose(raw["rig_from_target_R"], raw["rig_from_target_t"]),
        residuals=residuals,
        rms_px=float(np.sqrt(np.mean(squared[inlier]))) if inlier.any() else float("nan"),
        rms_px_per_camera=_rms_per_camera(squared, checked.camera, inlier, len(checked.models)),
        outliers=~inlier,
        outlier_round=outlier_round,
        iterations=int(raw["iterations"]),
        rounds=int(raw["rounds"]),
        termination=raw["termination"],
        converged=raw["termination"] == "CONVERGENCE",
        message=raw["message"],
        report=raw["report"],
        linear_solver=raw["linear_solver"],
        initial_cost=float(raw["initial_cost"]),
        final_cost=float(raw["final_cost"]),
        num_free_parameters=num_free,
        residual_variance=variance,
        covariance_status=raw["covariance_status"],
        **stds,
        warnings=_warnings(checked, options, inlier),
        target_warp=warp,
        object_from_board=boards,
        profile=dict(raw.get("profile", {})),  # {} from an older build (bench A/B)
    )


def _rms_per_camera(squared: np.ndarray, camera: np.ndarray, inlier: np.ndarray,
                    num_cameras: int) -> np.ndarray:
    """(C,) sqrt(mean ||r||^2) over each camera's inliers; squared (K,), camera (K,)."""
    total = np.bincount(camera[inlier], weights=squared[inlier], minlength=num_cameras)
    count = np.bincount(camera[inlier], minlength=num_cameras)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sqrt(total / count)


def _standard_deviations(raw: dict, checked: CheckedProblem, variance: float) -> dict:
    """The std/covariance fields of BundleResult (NaN where fixed or not computed)."""
    intrinsics_std = [np.full(p.size, np.nan) for p in checked.intrinsics]
    cam_std = np.full((len(checked.models), POSE_DOF), np.nan)
    num_positions = checked.rig_from_target.R.shape[0]
    warped = checked.warp_basis is not None
    fields = dict(intrinsics_std=intrinsics_std, cam_from_rig_std=cam_std,
                  rig_from_target_std=np.full((num_positions, POSE_DOF), np.nan),
                  rig_from_target_covariance=None, covariance=None,
                  target_warp_std=np.full(len(TARGET_WARP_NAMES), np.nan) if warped else None,
                  target_warp_covariance=None,
                  object_from_board_std=None if checked.object_from_board is None else
                  np.full((checked.object_from_board.R.shape[0], POSE_DOF), np.nan))
    if raw["covariance_status"] != "ok":
        return fields
    matrix = raw["camera_covariance"] * variance
    labels, warp_rows, row = [], [], 0
    board_rows = []
    for kind, camera, parameters in raw["covariance_blocks"]:
        if kind == "target_warp":
            warp_rows = list(range(row, row + len(parameters)))
        elif kind == "object_from_board":   # reported apart, like the warp
            board_rows += list(range(row, row + len(parameters)))
            fields["object_from_board_std"][camera] = np.sqrt(np.diag(matrix))[
                row:row + len(parameters)]
        else:
            names = (model_info(checked.models[camera]).param_names if kind == "intrinsics"
                     else POSE_TANGENT_NAMES)
            labels += [ParameterLabel(kind, camera, names[i]) for i in parameters]
            target = intrinsics_std[camera] if kind == "intrinsics" else cam_std[camera]
            target[list(parameters)] = np.sqrt(np.diag(matrix))[row:row + len(parameters)]
        row += len(parameters)
    camera_rows = [r for r in range(matrix.shape[0]) if r not in warp_rows + board_rows]
    if warp_rows:  # the marginals of the joint covariance: sub-matrices
        fields["target_warp_covariance"] = matrix[np.ix_(warp_rows, warp_rows)]
        fields["target_warp_std"] = np.sqrt(np.diag(fields["target_warp_covariance"]))
    fields["covariance"] = ParameterCovariance(matrix[np.ix_(camera_rows, camera_rows)],
                                               tuple(labels))
    if raw["motion_covariance"] is not None:
        motion = raw["motion_covariance"] * variance
        fields["rig_from_target_covariance"] = motion
        fields["rig_from_target_std"] = np.sqrt(np.diagonal(motion, axis1=1, axis2=2))
    return fields


def _warnings(checked: CheckedProblem, options: BundleOptions, inlier: np.ndarray) -> tuple[str, ...]:
    """Blocks left under-determined once the outliers were removed."""
    per_camera, per_position = free_counts(checked, options)
    camera_obs = np.bincount(checked.camera[inlier], minlength=per_camera.size)
    position_obs = np.bincount(checked.position[inlier], minlength=per_position.size)
    notes = [f"camera {c}: {camera_obs[c]} inlier observations for {per_camera[c]} free "
             f"parameters" for c in np.flatnonzero(2 * camera_obs < per_camera)]
    notes += [f"position {j}: {position_obs[j]} inlier observations for 6 free parameters"
              for j in np.flatnonzero(2 * position_obs < per_position)]
    return tuple(notes)
