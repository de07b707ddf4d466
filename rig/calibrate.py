"""Rig calibration: Personnaz & Sturm 2002 §3–4.1 — ONE, INITIAL, LM, SLM — for any
number of cameras, with partial visibility.

- ONE (§4.1): every camera calibrated from a single target position, the relative
  poses taken from that position alone.
- INITIAL (§3.2): per-view calibration of every camera at every position (§3.2.1,
  rig.per_view); intrinsics and distortion = means of the per-view estimates;
  extrinsics = mean translation and the Pennec mean rotation (eq. 9) of the
  per-position relative poses; the motion by triangulating the points seen by
  several cameras (Hartley–Sturm for a pair) and registering them to the target (3-D
  absolute orientation, §3.2.2).
- LM (§3.3, first minimization): chi of eq. (5) over the rig parameters, the motion
  fixed at INITIAL's.
- SLM (§3.3): chi over the rig and the motion jointly; the block structure of
  eq. (13) is exploited by Ceres' Schur elimination of the motion blocks
  (calib.bundle).

Beyond the paper: C > 2 cameras are initialised over the co-visibility graph (a
maximum spanning tree from the reference camera, relative poses chained along it);
planar targets, for which per-view intrinsics are ill-posed, use a documented
multi-view initialisation (Zhang over the camera's views, then a single-camera
bundle: the "means" are then of one estimate) and ONE is refused; robust loss,
outlier rejection and covariances come from calib.bundle.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from rigcal.calib import poses
from rigcal.calib.absolute_orientation import absolute_orientation
from rigcal.calib.bundle import BundleOptions, BundleProblem, BundleResult, bundle_adjust
from rigcal.calib.calibration_inputs import MIN_POINTS_3D_VIEW
from rigcal.calib.camera import Camera, CameraRig, default_provenance
from rigcal.calib.models import model_info, project, unproject
from rigcal.calib.pnp import solve_pnp
from rigcal.calib.outliers import OutlierThreshold, adjust_rejecting_outliers
from rigcal.calib.regularization import board_measurements, regularization_priors
from rigcal.calib.target_warp import (target_warp_basis, undetermined_warp_warning,
                                      warp_determined)
from rigcal.calib.triangulation import triangulate_pair, triangulate_views
from rigcal.errors import InputError
from rigcal.rig.mean_rotation import mean_rotation
from rigcal.rig.observations import RigObservations
from rigcal.rig.orientation import orient_views, with_turns
from rigcal.rig.per_view import (ViewCalibration, covisibility_tree, naming_the_view,
                                 naming_the_views, per_view_calibrations)
from rigcal.rig.plausibility import checked
from rigcal.targets.disk_bias import perspective_bias

METHODS = ("ONE", "INITIAL", "LM", "SLM")



@dataclasses.dataclass(frozen=True)
class RigOptions:
    """How to calibrate.

    method               "ONE" | "INITIAL" | "LM" | "SLM"
    one_position         the position ONE uses (index into the observations)
    reference_camera     its frame is the rig frame
    loss, loss_scale_px  robust loss (calib.bundle)
    reject_outliers      LM/SLM reject observations beyond outlier_threshold_px; SLM, when it
                         is None, beyond calib.outliers.automatic_threshold of a first solve
    fixed_intrinsics     parameter names held fixed for every camera, e.g. ("s",)
    compute_covariance   standard deviations of every rig parameter (LM, SLM)
    disk_bias_rounds     for disk targets (observations with circles): LM/SLM re-solve this
                         many times after subtracting each disk's perspective/distortion bias
                         (ellipse centre − image of the centre) predicted by the current rig
                         and motion; 0 = never
    estimate_target_shape  LM/SLM also estimate the planar target's deflection (two
                         parameters, calib.bundle.target_warp_basis: kx, ky in metres at
                         its centre), reported with their std; for boards that are not flat.
                         None: for every planar target, kept when the views determine it
                         (calib.target_warp.warp_determined),
                         else the target is solved flat and a warning says so
    initial_max_views    planar targets: INITIAL's per-camera Zhang + bundle uses at most
                         about this many views of each camera (initial_subset: the
                         positions seen by most cameras first), None = all.  INITIAL only
                         seeds SLM, which uses every view: the same optimum, and INITIAL's
                         cost stops growing with M (C=4, M=200: 40 of 200 views)
    regularize           LM/SLM add mrcal's light priors (calib.regularization): distortion
                         towards 0, the principal point towards the imager's centre; they
                         keep the extrapolation tame where no board was seen
    accept_implausible   return a calibration rig.plausibility refuses (did not converge,
                         residuals beyond detector noise), its reasons among the warnings,
                         instead of raising ImplausibleCalibration
    """

    method: str = "SLM"
    one_position: int = 0
    reference_camera: int = 0
    loss: str = "none"
    loss_scale_px: float = 1.0
    reject_outliers: bool = True
    outlier_threshold_px: float | None = None
    fixed_intrinsics: Sequence[str] | None = None
    compute_covariance: bool = True
    disk_bias_rounds: int = 2
    estimate_target_shape: bool | None = None
    initial_max_views: int | None = 40
    regularize: bool = True
    accept_implausible: bool = False


@dataclasses.dataclass(frozen=True)
class RigCalibration:
    """A calibrated rig and how well it explains the observations.

    method            the method that produced it
    rig               CameraRig: intrinsics and cam_from_rig of every camera
    rig_from_target   Pose(R (M, 3, 3), t (M, 3)): the motion, one pose per position
    residuals         (C, M, P, 2) projection − observation, px; NaN where not seen
                      (outliers keep theirs)
    rms_px            RMS over the inliers of |residual| (per point, like OpenCV),
                      unweighted (data.weights, when given, weigh the LM / SLM solve and
                      its unit-weight variance, bundle.residual_variance; ONE and
                      INITIAL, linear starts, are unweighted)
    camera_rms_px     (C,) the same per camera
    intrinsics_std    C arrays (N_c,), NaN where not estimated (ONE, INITIAL, fixed)
    cam_from_rig_std  (C, 6) tangent std (rad, rad, rad, m, m, m), NaN where not estimated
    num_observations  number of inliers: the observed points the RMS is over
    views             per-view calibrations used by ONE / INITIAL
    bundle            the BundleResult of LM / SLM, else None
    warnings          tuple of messages for the user
    target_warp       (2,) the target's estimated deflection (kx, ky, m;
                      RigOptions.estimate_target_shape), None when not estimated
    target_warp_std   (2,) its std (NaN when not computed), or None
    outlier_threshold calib.outliers.OutlierThreshold the solve rejected beyond, or None
    outliers          (C, M, P) bool: observations the solve rejected (LM / SLM with an
                      outlier threshold); seen = inliers + outliers
    view_turns        (C, M) int: how INITIAL relabelled each view of a symmetric board
                      (rig.orientation; RigObservations.view_turns): residuals and outliers
                      are of the observations so relabelled, rig.orientation.with_turns
    regularized       LM / SLM solved with calib.regularization's priors (RigOptions.regularize)
    """

    method: str
    rig: CameraRig
    rig_from_target: poses.Pose
    residuals: np.ndarray
    rms_px: float
    camera_rms_px: np.ndarray
    num_observations: int
    intrinsics_std: list[np.ndarray]
    cam_from_rig_std: np.ndarray
    views: tuple[ViewCalibration, ...]
    bundle: BundleResult | None
    warnings: tuple[str, ...]
    target_warp: np.ndarray | None = None
    target_warp_std: np.ndarray | None = None
    outliers: np.ndarray | None = None
    outlier_threshold: OutlierThreshold | None = None
    view_turns: np.ndarray | None = None
    regularized: bool = False

    @property
    def num_outliers(self) -> int:
        return 0 if self.outliers is None else int(self.outliers.sum())


# --------------------------------------------------------- initialisation --

def _mean_intrinsics(data: RigObservations, views: list[ViewCalibration]) -> list[np.ndarray]:
    """§3.2.1: K (and distortion) of each camera = means over its per-view estimates."""
    means = []
    for c in range(data.num_cameras):
        own = [v.params for v in views if v.camera == c]
        if not own:
            raise InputError(f"camera {data.camera_names[c]!r} has no view with "
                             f"{MIN_POINTS_3D_VIEW}+ points: it cannot be calibrated",
                             source="observations")
        means.append(np.mean(own, axis=0))
    return means


#: A position's relative pose agrees with the others when it is within this many times their
#: median distance from the median (translation) or from the mean rotation (angle).
AGREEMENT_SPREADS = 5.0


def _relative_pose(views: list[ViewCalibration], parent: int, child: int) -> poses.Pose:
    """child_from_parent from the positions both were calibrated at (§3.2.1):
    Q_j = R'_j R_j^T, s_j = t'_j − Q_j t_j; t = mean of s_j, R = Pennec mean (eq. 9), over
    the positions whose (Q_j, s_j) agree with the others (_agreeing): a partial view of a
    few points can have a wild pose (t ~ 1e13 seen on a ChArUco session), and one such
    position would carry the means anywhere."""
    by_position = {(v.camera, v.position): v for v in views}
    Q, s = [], []
    for (camera, position), pv in by_position.items():
        cv = by_position.get((child, position))
        if camera != parent or cv is None:
            continue
        Qj = cv.R_cam_from_target @ pv.R_cam_from_target.T
        Q.append(Qj)
        s.append(cv.t_cam_from_target - Qj @ pv.t_cam_from_target)
    keep = _agreeing(np.array(Q), np.array(s))
    return poses.Pose(mean_rotation(np.array(Q)[keep]).R, np.mean(np.array(s)[keep], axis=0))


def _agreeing(Q: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(n,) bool: the relative poses (Q (n, 3, 3), s (n, 3)) within AGREEMENT_SPREADS times
    the median distance of the translations from their median and of the rotations from
    their mean (its angle); every pose when fewer than 3 (no majority to agree with)."""
    if len(s) < 3:
        return np.ones(len(s), bool)
    distance = np.linalg.norm(s - np.median(s, axis=0), axis=1)
    near = distance <= AGREEMENT_SPREADS * np.median(distance) + 1e-12 * (1 + distance.min())
    mean = mean_rotation(Q[near]).R
    cosine = (np.einsum("nij,ij->n", Q, mean) - 1) / 2     # trace(Q_j mean^T) = 1 + 2 cos
    angle = np.arccos(np.clip(cosine, -1.0, 1.0))
    return near & (angle <= AGREEMENT_SPREADS * np.median(angle[near]) + 1e-9)


def _initial_extrinsics(data, views, reference) -> list[poses.Pose]:
    """cam_from_rig of every camera, chained along the co-visibility tree."""
    cam_from_rig: list[poses.Pose | None] = [None] * data.num_cameras
    cam_from_rig[reference] = poses.Pose(np.eye(3), np.zeros(3))
    for parent, child in covisibility_tree(data, views, reference):
        child_from_parent = _relative_pose(views, parent, child)
        cam_from_rig[child] = poses.compose(*child_from_parent, *cam_from_rig[parent])
    return cam_from_rig


#: A ray this close to 90 degrees from the axis (cos) is too far out for the pinhole plane.
MIN_RAY_COS = 0.05


def _on_pinhole_plane(pixels: np.ndarray, model: str, params) -> np.ndarray:
    """(P,) bool: pixels (P, 2) observed (finite) whose rays lie in front of the camera,
    within acos(MIN_RAY_COS) of its axis."""
    observed = np.all(np.isfinite(pixels), axis=-1)
    if not model_info(model).wide_angle:
        return observed
    rays = np.full((len(pixels), 3), np.nan)
    rays[observed] = unproject(pixels[observed], model, params)
    with np.errstate(invalid="ignore"):
        cos = rays[:, 2] / np.linalg.norm(rays, axis=-1)
        return observed & (cos > MIN_RAY_COS)


def _points_in_rig(data, positions, cameras, intrinsics, cam_from_rig) -> np.ndarray:
    """(n, P, 3) points of the n `positions` triangulated by `cameras` (the cameras that
    see each of those positions); NaN where fewer than two of them see a point.
    A pair uses Hartley–Sturm (Personnaz §3.2.2 [2]); more cameras the N-view method.
    All positions seen by the same cameras go in one vectorized call.  No Gauss–Newton
    refinement on top: this is an initialiser and SLM refines the motion (the default
    ten steps cost 9 s of a 15 s INITIAL at C=4, M=200)."""
    pixels = data.pixels[np.ix_(cameras, positions)]             # (V, n, P, 2)
    shape = pixels.shape[1:3]
    flat = pixels.reshape(len(cameras), -1, 2)
    points = np.full((flat.shape[1], 3), np.nan)
    if len(cameras) == 2:
        a, b = cameras
        # Hartley-Sturm works on the pinhole plane: a fisheye's rays at and beyond 90 degrees
        # from the axis have no point there and are left to SLM.
        both = (_on_pinhole_plane(flat[0], data.models[a], intrinsics[a])
                & _on_pinhole_plane(flat[1], data.models[b], intrinsics[b]))
        b_from_a = poses.compose(*cam_from_rig[b], *poses.invert(*cam_from_rig[a]))
        if both.sum() >= 3:
            result = triangulate_pair(flat[0, both], flat[1, both], model0=data.models[a],
                                      params0=intrinsics[a], model1=data.models[b],
                                      params1=intrinsics[b], R_cam1_from_cam0=b_from_a.R,
                                      t_cam1_from_cam0=b_from_a.t, refine_iterations=0)
            in_a = np.where(result.ok[:, None], result.points, np.nan)
            points[both] = poses.transform(*poses.invert(*cam_from_rig[a]), in_a)
        return points.reshape(shape + (3,))
    result = triangulate_views(flat, models=[data.models[c] for c in cameras],
                               params=[intrinsics[c] for c in cameras],
                               R_cam_from_world=np.array([cam_from_rig[c].R for c in cameras]),
                               t_cam_from_world=np.array([cam_from_rig[c].t for c in cameras]),
                               refine_iterations=0)
    points = np.where(result.ok[:, None], result.points, np.nan)
    return points.reshape(shape + (3,))


def _registered_pose(points_in_rig: np.ndarray, target_points: np.ndarray) -> poses.Pose | None:
    """rig_from_target by absolute orientation of triangulated points (P, 3), NaN rows
    ignored; None when fewer than 4 points were triangulated or they lie on one line (two
    cameras' partial views may share one row of a board only): PnP decides then."""
    good = np.all(np.isfinite(points_in_rig), axis=1)
    if good.sum() < 4:
        return None
    try:
        fit = absolute_orientation(points_in_rig[good], target_points[good])
    except InputError:   # collinear: the rotation about their line is undetermined
        return None
    return poses.Pose(fit.R_a_from_b, fit.t_a_from_b)


def _pnp_pose(data, j, cameras, intrinsics, cam_from_rig) -> poses.Pose:
    """rig_from_target of position j from the camera that sees most of it (PnP)."""
    c = max(cameras, key=lambda k: data.seen[k, j].sum())
    seen = data.seen[c, j]
    with naming_the_view(data, c, j):
        pnp = solve_pnp(data.target_points[seen], data.pixels[c, j, seen],
                        model=data.models[c], params=intrinsics[c])
    return poses.compose(*poses.invert(*cam_from_rig[c]), pnp.R_cam_from_target,
                         pnp.t_cam_from_target)


def _initial_motion(data, intrinsics, cam_from_rig) -> poses.Pose:
    """rig_from_target per position (§3.2.2): triangulation + absolute orientation;
    a position seen by one camera only (or triangulated at < 4 points): PnP."""
    by_cameras: dict[tuple[int, ...], list[int]] = {}
    for j in range(data.num_positions):
        cameras = tuple(int(c) for c in np.flatnonzero(data.usable_views[:, j]))
        if not cameras:
            raise InputError(f"position {data.position_names[j]!r} is seen by no camera",
                             source="observations")
        by_cameras.setdefault(cameras, []).append(j)
    motion: dict[int, poses.Pose] = {}
    for cameras, positions in by_cameras.items():
        with naming_the_views(data, cameras, positions):
            points = (_points_in_rig(data, positions, list(cameras), intrinsics, cam_from_rig)
                      if len(cameras) >= 2 else [None] * len(positions))
        for j, points_j in zip(positions, points):
            pose = None if points_j is None else _registered_pose(points_j, data.target_points)
            motion[j] = pose or _pnp_pose(data, j, cameras, intrinsics, cam_from_rig)
    return poses.Pose(np.array([motion[j].R for j in range(data.num_positions)]),
                      np.array([motion[j].t for j in range(data.num_positions)]))


# ----------------------------------------------------------------- results --

def rig_residuals(data: RigObservations, rig: CameraRig,
                  rig_from_target: poses.Pose) -> np.ndarray:
    """(C, M, P, 2) projection − observation, px; NaN where not seen."""
    points_in_rig = poses.transform(rig_from_target.R[:, None], rig_from_target.t[:, None],
                                    data.target_points[None])  # (M, P, 3)
    predicted = np.stack([camera.project_from_rig(points_in_rig) for camera in rig.cameras])
    return predicted - data.pixels


def _scattered(data: RigObservations, values: np.ndarray) -> np.ndarray:
    """(C, M, P, 2) from per-observation values (K, 2) in as_bundle_observations' order."""
    out = np.full(data.pixels.shape, np.nan)
    out[np.nonzero(data.seen)] = values
    return out


def _rms(residuals: np.ndarray) -> float:
    squared = np.sum(residuals ** 2, axis=-1)
    return float(np.sqrt(np.nanmean(squared)))


def _build_rig(data: RigObservations, intrinsics, cam_from_rig, options: RigOptions,
               extra: dict) -> CameraRig:
    cameras = tuple(Camera(data.camera_names[c], data.models[c], intrinsics[c],
                           data.image_sizes[c], poses.Pose(*cam_from_rig[c]))
                    for c in range(data.num_cameras))
    return CameraRig(cameras, default_provenance(
        options={**dataclasses.asdict(options), **extra}))


def _result(method, data, intrinsics, cam_from_rig, motion, options, views, bundle,
            warnings=()) -> RigCalibration:
    rig = _build_rig(data, intrinsics, cam_from_rig, options,
                     {"positions": list(data.position_names)})
    warp = None if bundle is None else bundle.target_warp
    # LM/SLM: the solver's own residuals at its solution (target shape included),
    # scattered to (C, M, P, 2), rather than projecting every point again (~10 % of
    # the solve at C=4, M=200).
    residuals = rig_residuals(data, rig, motion) if bundle is None else \
        _scattered(data, bundle.residuals)
    outliers = np.zeros(data.seen.shape, bool)
    if bundle is not None:
        outliers[np.nonzero(data.seen)] = bundle.outliers
    inlier_residuals = np.where(outliers[..., None], np.nan, residuals)
    nan_std = [np.full(model_info(m).num_params, np.nan) for m in data.models]
    intrinsics_std = bundle.intrinsics_std if bundle is not None else nan_std
    extrinsics_std = bundle.cam_from_rig_std if bundle is not None else \
        np.full((data.num_cameras, 6), np.nan)
    return RigCalibration(method, rig, motion, residuals, _rms(inlier_residuals),
                          np.array([_rms(inlier_residuals[c]) for c in range(data.num_cameras)]),
                          int(data.seen.sum() - outliers.sum()), list(intrinsics_std),
                          np.asarray(extrinsics_std), tuple(views), bundle,
                          tuple(warnings) + (bundle.warnings if bundle else ()), warp,
                          None if warp is None else bundle.target_warp_std, outliers,
                          view_turns=data.view_turns)


# ------------------------------------------------------------- disk bias --

def disk_bias(data: RigObservations, rig: CameraRig, rig_from_target: poses.Pose) -> np.ndarray:
    """(C, M, P, 2) ellipse centre − image of the disk centre, predicted by `rig` and the
    motion for every seen disk (exact projected-circle conic for undistorted models, the
    ellipse fitted to the projected boundary otherwise; targets.disk_bias.perspective_bias);
    NaN where unseen."""
    bias = np.full(data.pixels.shape, np.nan)
    for c, j in zip(*np.nonzero(data.seen.any(axis=2))):
        camera = rig.cameras[c]
        R, t = poses.compose(*camera.cam_from_rig, rig_from_target.R[j], rig_from_target.t[j])
        bias[c, j] = perspective_bias(
            lambda points, camera=camera: project(points, camera.model, camera.params),
            R, t, data.circles, samples=32).bias
    return np.where(data.seen[..., None], bias, np.nan)


def _debiased(data: RigObservations, bias: np.ndarray) -> RigObservations:
    return dataclasses.replace(data, pixels=data.pixels - bias)


# ----------------------------------------------------------------- methods --

def initial(data: RigObservations, options: RigOptions = RigOptions()) -> RigCalibration:
    """INITIAL (§3.2): means of per-view calibrations, Pennec mean rotation, motion by
    triangulation + absolute orientation."""
    _check_reference(data, options)
    per_view = per_view_calibrations(data, fixed_intrinsics=options.fixed_intrinsics,
                                     max_views=options.initial_max_views)
    return initial_from_views(data, per_view.views, options, warnings=per_view.warnings)


def initial_from_views(data: RigObservations, views: Sequence[ViewCalibration],
                       options: RigOptions = RigOptions(), *,
                       warnings: Sequence[str] = ()) -> RigCalibration:
    """INITIAL from per-view calibrations already made (e.g. in parallel by a lab
    session): intrinsics as means (§3.2.1; for a planar target every view of a camera
    carries its one multi-view estimate), the labels of a symmetric board's views made
    consistent (rig.orientation: the result's view_turns), extrinsics over the co-visibility
    tree, motion."""
    _check_reference(data, options)
    views = list(views)
    intrinsics = _mean_intrinsics(data, views)
    oriented = orient_views(data, views, intrinsics, reference=options.reference_camera)
    data, views = oriented.data, list(oriented.views)
    warnings = tuple(warnings) + oriented.warnings
    cam_from_rig = _initial_extrinsics(data, views, options.reference_camera)
    motion = _initial_motion(data, intrinsics, cam_from_rig)
    return _result("INITIAL", data, intrinsics, cam_from_rig, motion, options, views, None,
                   warnings)


def one(data: RigObservations, options: RigOptions = RigOptions()) -> RigCalibration:
    """ONE (§4.1): the standard calibration from a single position (options.one_position)."""
    if data.planar:
        raise InputError("ONE calibrates each camera from a single view, which a planar "
                         "target cannot determine (Zhang needs 3 views); use INITIAL, LM or "
                         "SLM", source="method")
    if not 0 <= options.one_position < data.num_positions:
        raise InputError(f"must be in [0, {data.num_positions}), got {options.one_position}",
                         source="one_position")
    single = data.subset([options.one_position])
    result = initial(single, options)
    return dataclasses.replace(result, method="ONE")


def refine(data: RigObservations, start: RigCalibration, *, vary_motion: bool,
           options: RigOptions = RigOptions()) -> RigCalibration:
    """LM (vary_motion=False) or SLM (True) from `start` (§3.3), minimizing eq. (5); with
    options.reject_outliers, observations beyond the outlier threshold are rejected and
    the problem re-solved (calib.outliers); the target's deflection as
    options.estimate_target_shape says.  `data` is relabelled as INITIAL relabelled it
    (start.view_turns)."""
    data = with_turns(data, start.view_turns)
    wanted = data.planar if options.estimate_target_shape is None \
        else options.estimate_target_shape
    result = _refine(data, start, vary_motion, options, warp=wanted)
    if options.estimate_target_shape is not None or result.target_warp is None or \
            warp_determined(data.target_points, result.target_warp_std):
        return result
    flat = _refine(data, start, vary_motion, options, warp=False)
    return dataclasses.replace(flat, warnings=flat.warnings + (
        undetermined_warp_warning(result.target_warp_std),))


def bundle_problem(data: RigObservations, start: RigCalibration, options: RigOptions, *,
                   vary_motion: bool, warp: bool) -> tuple[BundleProblem, BundleOptions]:
    """The LM / SLM least-squares problem (calib.bundle) of `data` (labelled as solved),
    starting at `start`, with a target warp when `warp`, and its options; what _refine
    solves and calib.uncertainty linearizes."""
    basis = target_warp_basis(data.target_points) if warp else None
    observations = data.as_bundle_observations()
    priors = regularization_priors(data.models, data.image_sizes,
                                   board_measurements(observations, len(data.target_points))) \
        if options.regularize else None
    problem = BundleProblem(
        list(data.models), [c.params for c in start.rig.cameras],
        poses.Pose(np.array([c.cam_from_rig.R for c in start.rig.cameras]),
                   np.array([c.cam_from_rig.t for c in start.rig.cameras])),
        start.rig_from_target, data.target_points, observations,
        target_warp_basis=basis,
        target_warp=None if basis is None else start.target_warp, intrinsics_priors=priors)
    bundle_options = BundleOptions(
        vary_motion=vary_motion, reference_camera=options.reference_camera,
        fixed_intrinsics=options.fixed_intrinsics, loss=options.loss,
        loss_scale_px=options.loss_scale_px, outlier_threshold_px=options.outlier_threshold_px,
        # the automatic choice of the target's shape judges the deflection by its std
        compute_covariance=options.compute_covariance
        or (warp and options.estimate_target_shape is None))
    return problem, bundle_options


def solve_rejecting_outliers(problem, bundle_options: BundleOptions, options: RigOptions, *,
                             vary_motion: bool):
    """(BundleResult, OutlierThreshold or None) of the bundle `problem`, with options'
    outlier rejection.  LM holds INITIAL's motion fixed: its residuals carry that motion's
    error, systematic per view rather than noise, and a threshold from their spread would
    reject whole views.  So LM rejects only at a threshold the user gave."""
    if options.reject_outliers and (vary_motion or options.outlier_threshold_px is not None):
        return adjust_rejecting_outliers(problem, bundle_options)
    return bundle_adjust(problem, dataclasses.replace(bundle_options,
                                                      outlier_threshold_px=None)), None


def _refine(data: RigObservations, start: RigCalibration, vary_motion: bool,
            options: RigOptions, *, warp: bool) -> RigCalibration:
    problem, bundle_options = bundle_problem(data, start, options, vary_motion=vary_motion,
                                             warp=warp)
    priors = problem.intrinsics_priors
    bundle, threshold = solve_rejecting_outliers(problem, bundle_options, options,
                                                 vary_motion=vary_motion)
    warnings = () if bundle.converged else (f"the solver stopped without converging "
                                            f"({bundle.termination}: {bundle.message})",)
    cam_from_rig = [poses.Pose(R, t) for R, t in zip(*bundle.cam_from_rig)]
    result = _result("SLM" if vary_motion else "LM", data, bundle.intrinsics, cam_from_rig,
                     bundle.rig_from_target, options, start.views, bundle, warnings)
    return dataclasses.replace(result, outlier_threshold=threshold,
                               regularized=priors is not None)


def _check_reference(data: RigObservations, options: RigOptions) -> None:
    if not 0 <= options.reference_camera < data.num_cameras:
        raise InputError(f"must be in [0, {data.num_cameras}), got {options.reference_camera}",
                         source="reference_camera")


def calibrate_rig(data: RigObservations, options: RigOptions = RigOptions()) -> RigCalibration:
    """Calibrates the rig with options.method ("ONE" | "INITIAL" | "LM" | "SLM")."""
    if options.method not in METHODS:
        raise InputError(f"must be one of {', '.join(METHODS)}, got {options.method!r}",
                         source="method")
    if options.estimate_target_shape is True and options.method not in ("LM", "SLM"):
        raise InputError(f"the target's shape is estimated by LM or SLM, not {options.method}",
                         source="estimate_target_shape")
    if options.method == "ONE":
        return checked(data, one(data, options), accept=options.accept_implausible)
    start = initial(data, options)
    if options.method == "INITIAL":
        return checked(with_turns(data, start.view_turns), start,
                       accept=options.accept_implausible)
    return refine_rig(data, start, options)


def refine_rig(data: RigObservations, start: RigCalibration,
               options: RigOptions = RigOptions()) -> RigCalibration:
    """The LM or SLM stage (options.method) from `start` (INITIAL): refine, then for a
    disk target (data.circles) options.disk_bias_rounds re-solves on the pixels less each
    disk's perspective/distortion bias predicted by the current solution (disk_bias).
    ImplausibleCalibration (rig.plausibility) unless options.accept_implausible."""
    if options.method not in ("LM", "SLM"):
        raise InputError(f"must be LM or SLM, got {options.method!r}", source="method")
    data = with_turns(data, start.view_turns)
    vary_motion = options.method == "SLM"
    result = refine(data, start, vary_motion=vary_motion, options=options)
    for _ in range(options.disk_bias_rounds if data.circles is not None else 0):
        corrected = _debiased(data, disk_bias(data, result.rig, result.rig_from_target))
        result = refine(corrected, result, vary_motion=vary_motion, options=options)
    # INITIAL's warnings (views relabelled or not calibrated alone) hold for the result too
    result = dataclasses.replace(result, warnings=start.warnings + result.warnings)
    return checked(data, result, accept=options.accept_implausible)
