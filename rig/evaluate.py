"""The evaluation protocol of Personnaz & Sturm 2002 §4.2, for any number of cameras.

The target positions are split into a calibration subset and a held-out subset
(seeded and reproducible, or given by the user; with partial visibility,
split_observations holds out only positions two cameras see).  For each k the rig is
calibrated from the first k calibration positions with INITIAL, LM and SLM (ONE
always uses one position: the first every camera sees); the ks start where the data
supports them (rig.evaluation_counts).  Each calibration then reconstructs the
held-out positions, which it never saw:

1. triangulate the matched points of each held-out position in the rig frame
   (camera 0's, "the first camera reference"): Hartley–Sturm [2] for a pair of
   cameras, the N-view method (linear + Gauss–Newton in pixels) for more;
2. register them to the known target points (absolute orientation [12], one rigid
   motion per held-out position, no scale: a wrong baseline shows as error);
3. pool the distances d_l = |Q~_l − Q_l| over all held-out points (l = 1 … s):
     δ  = (1/s) Σ d_l                               (eq. 19)
     σ² = Σ (d_l − δ)² / (s (s − 1))                (eq. 20)
   σ is, as printed in the paper, the standard deviation of the mean δ (not of
   the d_l).
Beside accuracy, the paper's table: the average and standard deviation of the
reprojection error |x^ − x| (px, per point) over the calibration data.  We also
report the reprojection error on the held-out data (target at its registered
pose, projected by the calibration), which the paper does not.

A method that cannot calibrate a subset (e.g. ONE with a planar target) is recorded
with its reason, not raised: an evaluation is a table of outcomes; only an
evaluation with no outcome at all is an InputError.  Lengths are the target's: metres,
or squares for a board of unknown size (Evaluation.length_unit).
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from rigcal.calib import poses
from rigcal.calib.absolute_orientation import absolute_orientation
from rigcal.calib.calibration_inputs import MIN_PLANAR_VIEWS
from rigcal.calib.camera import CameraRig
from rigcal.calib.models import unproject
from rigcal.calib.triangulation import triangulate_pair, triangulate_views
from rigcal.errors import InputError
from rigcal.rig.calibrate import METHODS, RigCalibration, RigOptions, initial, one, refine
from rigcal.rig.evaluation_counts import counts_to_run
from rigcal.rig.observations import RigObservations
from rigcal.rig.orientation import board_symmetry, with_turns

EVALUATION_FORMAT, EVALUATION_VERSION = "rigcal-evaluation", 1
DEFAULT_HELD_OUT_FRACTION = 0.4
#: A held-out position needs this many triangulated points to be registered
#: (absolute orientation needs 3 non-collinear; more keeps the fit meaningful).
MIN_REGISTERED_POINTS = 6


# ------------------------------------------------------------------- split --

@dataclasses.dataclass(frozen=True)
class PositionSplit:
    """Which positions calibrate and which are held out (indices into the observations).

    calibration  (n,) in the order they are added: k positions = calibration[:k]
    held_out     (h,) sorted
    seed         the seed that ordered them (None when given entirely by the user)
    """

    calibration: tuple[int, ...]
    held_out: tuple[int, ...]
    seed: int | None


def split_positions(num_positions: int, *, held_out: Sequence[int] | None = None,
                    held_out_fraction: float = DEFAULT_HELD_OUT_FRACTION,
                    seed: int = 0) -> PositionSplit:
    """A seeded, reproducible split of `num_positions` positions.

    held_out           explicit held-out indices (overrides the fraction); the
                       calibration positions are then the others, in seeded order
    held_out_fraction  share of positions held out when `held_out` is None, in (0, 1)
    The same arguments give the same split on every machine (numpy's PCG64).
    """
    if not isinstance(num_positions, (int, np.integer)) or num_positions < 2:
        raise InputError(f"an evaluation needs at least 2 positions, got {num_positions}",
                         source="num_positions")
    order = [int(j) for j in np.random.default_rng(seed).permutation(num_positions)]
    if held_out is not None:
        held = sorted({int(j) for j in held_out})
        bad = [j for j in held if not 0 <= j < num_positions]
        if bad or not held or len(held) == num_positions:
            raise InputError(f"must be a non-empty proper subset of [0, {num_positions}), "
                             f"got {list(held_out)}", source="held_out")
    else:
        if not 0 < held_out_fraction < 1:
            raise InputError(f"must be in (0, 1), got {held_out_fraction}",
                             source="held_out_fraction")
        count = min(num_positions - 1, max(1, round(held_out_fraction * num_positions)))
        held = sorted(order[:count])
    calibration = tuple(j for j in order if j not in held)
    return PositionSplit(calibration, tuple(held), seed)


def registrable_positions(data: RigObservations) -> np.ndarray:
    """(M,) bool: positions with MIN_REGISTERED_POINTS points seen by two or more
    cameras, the only ones a held-out position can measure anything at."""
    seen_by_two = data.seen.sum(axis=0) >= 2                    # (M, P)
    return seen_by_two.sum(axis=1) >= MIN_REGISTERED_POINTS


def _spared_positions(data: RigObservations, order: Sequence[int], count: int) -> tuple[int, ...]:
    """Up to `count` positions to hold out, sorted: the first registrable ones in `order`
    whose loss leaves every camera the views per-view calibration needs (MIN_PLANAR_VIEWS
    of a plane, else one), so that holding out never makes a camera uncalibratable."""
    need = MIN_PLANAR_VIEWS if data.planar else 1
    views = data.usable_views.sum(axis=1)                                   # (C,)
    registrable, held = registrable_positions(data), []
    for j in order:
        if len(held) == count:
            break
        left = views - data.usable_views[:, j]
        if registrable[j] and np.all(left >= np.minimum(need, views)):
            held.append(j)
            views = left
    return tuple(sorted(held))


def split_observations(data: RigObservations, *, held_out: Sequence[int] | None = None,
                       held_out_fraction: float = DEFAULT_HELD_OUT_FRACTION,
                       seed: int = 0) -> PositionSplit:
    """split_positions for partial visibility: the same seeded order, but a position no
    camera sees is in neither set, and the held-out share (of the seen positions) is
    taken in that order from the registrable ones (registrable_positions), which alone
    can measure anything, that every camera can spare (_spared_positions).  When every
    position is registrable and spared this is split_positions."""
    split = split_positions(data.num_positions, held_out=held_out,
                            held_out_fraction=held_out_fraction, seed=seed)
    usable = data.usable_views.any(axis=0)
    if held_out is None:
        order = [int(j) for j in np.random.default_rng(seed).permutation(data.num_positions)
                 if usable[j]]
        count = min(len(order) - 1, max(1, round(held_out_fraction * len(order))))
        held = _spared_positions(data, order, count)
        split = PositionSplit(tuple(j for j in order if j not in held), held, seed)
    calibration = tuple(j for j in split.calibration if usable[j])
    if not calibration or not split.held_out:
        raise InputError(f"{int(usable.sum())} position(s) are seen by a camera, "
                         f"{int(registrable_positions(data).sum())} by two: an evaluation needs "
                         f"calibration positions and held-out positions seen by two cameras",
                         source="observations")
    return PositionSplit(calibration, split.held_out, seed)


# ----------------------------------------------------------------- accuracy --

@dataclasses.dataclass(frozen=True)
class HeldOutAccuracy:
    """Reconstruction accuracy of one calibration on the held-out positions.

    delta_m          δ of eq. 19, metres
    sigma_m          σ of eq. 20 (std of the mean δ), metres
    distances_m      (s,) |Q~_l − Q_l| of every registered point, metres
    position_delta_m (h,) δ of each held-out position alone (NaN if not registered)
    num_unregistered held-out positions with too few triangulated points
    reprojection_ave_px, reprojection_std_px   |x^ − x| on the held-out views, the
                     target at its registered pose (beyond the paper)
    """

    delta_m: float
    sigma_m: float
    distances_m: np.ndarray
    position_delta_m: np.ndarray
    num_unregistered: int
    reprojection_ave_px: float
    reprojection_std_px: float

    @property
    def num_points(self) -> int:
        """s of eqs. 19–20."""
        return int(self.distances_m.size)


def delta_sigma(distances) -> tuple[float, float]:
    """(δ, σ) of eqs. 19–20 from distances (s,): the mean and the std of the mean.
    NaN when s = 0 (δ) or s < 2 (σ)."""
    d = np.asarray(distances, dtype=np.float64).ravel()
    s = d.size
    delta = float(d.mean()) if s else float("nan")
    sigma = float(np.sqrt(np.sum((d - delta) ** 2) / (s * (s - 1)))) if s >= 2 else float("nan")
    return delta, sigma


def reprojection_statistics(residuals) -> tuple[float, float]:
    """(average, sample std) of |r| (px) over the finite residuals (..., 2)."""
    norms = np.linalg.norm(np.asarray(residuals, dtype=np.float64), axis=-1)
    norms = norms[np.isfinite(norms)]
    if norms.size == 0:
        return float("nan"), float("nan")
    return float(norms.mean()), float(norms.std(ddof=1)) if norms.size > 1 else float("nan")


def triangulate_in_rig(rig: CameraRig, pixels) -> np.ndarray:
    """(P, 3) points in the rig frame from pixels (C, P, 2) of the rig's C cameras
    (NaN = unseen); NaN where fewer than two cameras see a point or it failed.
    Two cameras: Hartley–Sturm (Personnaz §4.2 [2]); more: N-view."""
    pixels = np.asarray(pixels, dtype=np.float64)
    cameras = rig.cameras
    if pixels.ndim != 3 or pixels.shape[0] != len(cameras) or pixels.shape[2] != 2:
        raise InputError(f"must have shape ({len(cameras)}, P, 2), got {pixels.shape}",
                         source="pixels")
    points = np.full((pixels.shape[1], 3), np.nan)
    # a pixel its model cannot unproject (outside the model's valid field) is unseen
    rays = np.stack([unproject(pixels[c], camera.model, camera.params)
                     for c, camera in enumerate(cameras)])
    pixels = np.where(np.all(np.isfinite(rays), axis=-1, keepdims=True), pixels, np.nan)
    if len(cameras) == 2:
        both = np.all(np.isfinite(pixels), axis=(0, 2))
        if not both.any():
            return points
        a, b = cameras
        b_from_a = poses.compose(*b.cam_from_rig, *poses.invert(*a.cam_from_rig))
        result = triangulate_pair(pixels[0, both], pixels[1, both], model0=a.model,
                                  params0=a.params, model1=b.model, params1=b.params,
                                  R_cam1_from_cam0=b_from_a.R, t_cam1_from_cam0=b_from_a.t)
        in_a = np.where(result.ok[:, None], result.points, np.nan)
        points[both] = poses.transform(*poses.invert(*a.cam_from_rig), in_a)
        return points
    result = triangulate_views(pixels, models=[c.model for c in cameras],
                               params=[c.params for c in cameras],
                               R_cam_from_world=np.array([c.cam_from_rig.R for c in cameras]),
                               t_cam_from_world=np.array([c.cam_from_rig.t for c in cameras]))
    return np.where(result.ok[:, None], result.points, np.nan)


def _register_position(rig: CameraRig, data: RigObservations, j: int):
    """(distances (s_j,), residuals (C, P, 2)) of held-out position j, or None when too
    few points triangulate.  target_from_rig by absolute orientation (eq. 19's frame)."""
    reconstructed = triangulate_in_rig(rig, data.pixels[:, j])
    good = np.all(np.isfinite(reconstructed), axis=1)
    if good.sum() < MIN_REGISTERED_POINTS:
        return None
    known = data.target_points[good]
    try:
        fit = absolute_orientation(known, reconstructed[good])
    except InputError:  # collinear points: this position cannot be registered
        return None
    registered = poses.transform(fit.R_a_from_b, fit.t_a_from_b, reconstructed[good])
    distances = np.linalg.norm(registered - known, axis=1)
    rig_from_target = poses.invert(fit.R_a_from_b, fit.t_a_from_b)
    in_rig = poses.transform(*rig_from_target, data.target_points)
    residuals = np.stack([c.project_from_rig(in_rig) for c in rig.cameras]) - data.pixels[:, j]
    return distances, residuals


def held_out_accuracy(rig: CameraRig, data: RigObservations,
                      positions: Sequence[int]) -> HeldOutAccuracy:
    """δ, σ (eqs. 19–20) of `rig` on `positions` of `data` (never used to calibrate it)."""
    distances, residuals, per_position, unregistered = [], [], [], 0
    for j in positions:
        registered = _register_position(rig, data, int(j))
        if registered is None:
            unregistered += 1
            per_position.append(np.nan)
            continue
        distances.append(registered[0])
        residuals.append(registered[1])
        per_position.append(float(registered[0].mean()))
    pooled = np.concatenate(distances) if distances else np.zeros(0)
    delta, sigma = delta_sigma(pooled)
    ave, std = reprojection_statistics(np.stack(residuals)) if residuals else (np.nan, np.nan)
    return HeldOutAccuracy(delta, sigma, pooled, np.array(per_position), unregistered, ave, std)


# --------------------------------------------------------------- the sweep --

@dataclasses.dataclass(frozen=True)
class EvaluationOptions:
    """How to evaluate.

    max_positions  K: the largest k; None = DEFAULT_NUM_COUNTS counts from the first k
                   the data supports (rig.evaluation_counts), at most every calibration
                   position.  Smaller k the data does not support are not run (their
                   reasons are kept).
    methods        subset of METHODS, in the order reported
    rig_options    options of every calibration (method and one_position are set
                   by the sweep; covariance off by default: the sweep needs none)
    """

    max_positions: int | None = None
    methods: tuple[str, ...] = METHODS
    rig_options: RigOptions = RigOptions(compute_covariance=False)


@dataclasses.dataclass(frozen=True)
class MethodEvaluation:
    """One method calibrated from k positions, evaluated on the held-out ones.

    method, num_positions (k), positions (indices calibrated from)
    accuracy        HeldOutAccuracy, None when the calibration failed
    reprojection_ave_px, reprojection_std_px   |x^ − x| on the calibration data (the
                    paper's table), NaN when failed
    rms_px          RMS of the same residuals
    error           why the calibration failed (None when it did not)
    calibration     the RigCalibration itself (not written to the JSON)
    """

    method: str
    num_positions: int
    positions: tuple[int, ...]
    accuracy: HeldOutAccuracy | None
    reprojection_ave_px: float
    reprojection_std_px: float
    rms_px: float
    error: str | None
    calibration: RigCalibration | None = dataclasses.field(default=None, repr=False)

    @property
    def ok(self) -> bool:
        return self.error is None


@dataclasses.dataclass(frozen=True)
class Evaluation:
    """The whole protocol's outcome.

    split        PositionSplit
    rows         MethodEvaluation per (method, k); ONE has k = 1 only
    camera_names, position_names   from the observations
    num_held_out_points  points seen by >= 2 cameras at held-out positions
    not_run      (k, reason) of the counts below the first supported k, which no
                 method was run at (the reason is true of that k)
    counts       why the ks are those they are (one sentence)
    length_unit  the target's length unit: "m", or "square" (targets.specs.base)
    """

    split: PositionSplit
    rows: tuple[MethodEvaluation, ...]
    camera_names: tuple[str, ...]
    position_names: tuple[str, ...]
    num_held_out_points: int
    not_run: tuple[tuple[int, str], ...] = ()
    counts: str = ""
    length_unit: str = "m"

    @property
    def ks(self) -> tuple[int, ...]:
        """Every k evaluated, ascending (ONE's 1 only when ONE calibrated)."""
        return tuple(sorted({r.num_positions for r in self.rows if r.method != "ONE" or r.ok}))

    @property
    def methods(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(r.method for r in self.rows))

    def row(self, method: str, k: int) -> MethodEvaluation | None:
        """The row of `method` at k positions (ONE: its single row at any k)."""
        for r in self.rows:
            if r.method == method and (r.num_positions == k or method == "ONE"):
                return r
        return None


def _evaluated(method: str, positions: Sequence[int], data: RigObservations,
               held_out: Sequence[int], calibration: RigCalibration) -> MethodEvaluation:
    ave, std = reprojection_statistics(calibration.residuals)
    return MethodEvaluation(method, len(positions), tuple(positions),
                            held_out_accuracy(calibration.rig, data, held_out), ave, std,
                            calibration.rms_px, None, calibration)


def _failed(method: str, positions: Sequence[int], error: Exception) -> MethodEvaluation:
    nan = float("nan")
    return MethodEvaluation(method, len(positions), tuple(positions), None, nan, nan, nan,
                            str(error))


def _evaluate_k(data: RigObservations, split: PositionSplit, k: int,
                options: EvaluationOptions) -> list[MethodEvaluation]:
    """INITIAL, LM and SLM from the first k calibration positions (one INITIAL shared
    by both refinements, as in §3.3)."""
    positions = split.calibration[:k]
    subset = data.subset(positions)
    wanted = [m for m in options.methods if m != "ONE"]
    rig_options = options.rig_options
    try:
        start = initial(subset, rig_options)
    except InputError as exc:
        return [_failed(m, positions, exc) for m in wanted]
    calibrations = {"INITIAL": lambda: start,
                    "LM": lambda: refine(subset, start, vary_motion=False, options=rig_options),
                    "SLM": lambda: refine(subset, start, vary_motion=True, options=rig_options)}
    rows = []
    for method in wanted:
        try:
            rows.append(_evaluated(method, positions, data, split.held_out,
                                   calibrations[method]()))
        except InputError as exc:
            rows.append(_failed(method, positions, exc))
    return rows


def _evaluate_one(data: RigObservations, split: PositionSplit,
                  options: EvaluationOptions) -> MethodEvaluation:
    """ONE (§4.1): one position alone, the first calibration position every camera sees."""
    everywhere = [j for j in split.calibration if data.usable_views[:, j].all()]
    position = everywhere[0] if everywhere else split.calibration[0]
    rig_options = dataclasses.replace(options.rig_options, method="ONE", one_position=position)
    try:
        if not everywhere:
            raise InputError("no calibration position is seen by every camera",
                             source="observations")
        return _evaluated("ONE", (position,), data, split.held_out, one(data, rig_options))
    except InputError as exc:
        return _failed("ONE", (position,), exc)


def _check_options(options: EvaluationOptions) -> None:
    unknown = [m for m in options.methods if m not in METHODS]
    if unknown or not options.methods:
        raise InputError(f"must be a non-empty subset of {', '.join(METHODS)}, got "
                         f"{list(options.methods)}", source="methods")
    if options.max_positions is not None and (
            not isinstance(options.max_positions, (int, np.integer))
            or options.max_positions < 1):
        raise InputError(f"must be None or an integer >= 1, got {options.max_positions!r}",
                         source="max_positions")


def evaluate(data: RigObservations, split: PositionSplit,
             options: EvaluationOptions = EvaluationOptions(), *,
             length_unit: str = "m", progress=None) -> Evaluation:
    """Runs the §4.2 protocol: every method for each k the data supports
    (evaluation_counts.counts_to_run) on split.calibration[:k], each evaluated on
    split.held_out.  `length_unit` is the target's ("m" or "square"); `progress(message)`
    is called per k if given.  InputError when nothing can be evaluated (no method
    calibrated at any k, or no held-out position was registered), naming why per k."""
    _check_options(options)
    if max(split.calibration + split.held_out) >= data.num_positions:
        raise InputError(f"refers to positions beyond the {data.num_positions} observed",
                         source="split")
    data = labelled_consistently(data, options.rig_options)
    counts = counts_to_run(data, split.calibration, max_positions=options.max_positions,
                           reference_camera=options.rig_options.reference_camera,
                           max_views=options.rig_options.initial_max_views)
    sweep = [m for m in options.methods if m != "ONE"]
    rows: list[MethodEvaluation] = []
    if "ONE" in options.methods:
        rows.append(_evaluate_one(data, split, options))
    for k in counts.ks if sweep else ():
        if progress:
            progress(f"k = {k}")
        rows += _evaluate_k(data, split, k, options)
    order = {m: i for i, m in enumerate(options.methods)}
    rows.sort(key=lambda r: (order[r.method], r.num_positions))
    seen_by_two = data.seen[:, list(split.held_out)].sum(axis=0) >= 2
    evaluation = Evaluation(split, tuple(rows), data.camera_names, data.position_names,
                            int(seen_by_two.sum()), counts.not_run if sweep else (),
                            counts.sentence if sweep else "", length_unit)
    if not any(r.accuracy is not None and np.isfinite(r.accuracy.delta_m) for r in rows):
        lines = failure_lines(evaluation) or [
            "no held-out position could be registered (fewer than "
            f"{MIN_REGISTERED_POINTS} points triangulated at each)"]
        raise InputError("nothing could be evaluated: " + "; ".join(lines),
                         source="observations")
    return evaluation


def labelled_consistently(data: RigObservations, rig_options: RigOptions) -> RigObservations:
    """`data` with a symmetric board's views labelled alike at every position, calibration
    and held-out (INITIAL over all of them relabels them, rig.orientation).  A held-out
    position must be labelled as the calibrations label theirs, or its triangulation pairs
    different corners.  The labelling is a discrete property of the detections, decided
    once from the views' own poses, not a fit: it carries no held-out measurement into a
    calibration.  `data` unchanged when the board is not symmetric or INITIAL fails."""
    if board_symmetry(data.target_points).order == 1 or np.all(data.orientation_known):
        return data
    try:
        return with_turns(data, initial(data, rig_options).view_turns)
    except InputError:   # the sweep's own calibrations will say why
        return data


def failure_lines(evaluation: Evaluation) -> list[str]:
    """Why each k (and ONE) was not evaluated, one line per k: the reason it was not
    run, or the methods that failed at it with their error (methods failing alike are
    named together); a calibration whose held-out positions none registered too."""
    lines = [f"k = {k}: not run: {reason}" for k, reason in evaluation.not_run]
    for method in ("ONE",):
        row = evaluation.row(method, 1)
        if row is not None and not row.ok:
            lines.append(f"ONE: {row.error}")
    sweep = [r for r in evaluation.rows if r.method != "ONE"]
    for k in sorted({r.num_positions for r in sweep}):
        errors: dict[str, list[str]] = {}
        for r in sweep:
            if r.num_positions == k:
                error = r.error if not r.ok else (None if r.accuracy.num_points else
                                                  "no held-out position was registered")
                if error:
                    errors.setdefault(error, []).append(r.method)
        lines += [f"k = {k}: {', '.join(methods)}: {error}" for error, methods in errors.items()]
    return lines
