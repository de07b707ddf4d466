"""Capture guidance for a lab session: which board pose to take next (issue #24, item 4).

From the views so far (a LM / SLM rig calibration and its observations), the projection
uncertainty (calib.uncertainty, mrcal's definition) says where each imager and which ranges
are worst.  For the next view, a small grid of board poses is tried for each camera -- the
board centred on one of regions x regions image regions, at a few distances (multiples of
the median target distance), facing the camera or tilted about its horizontal or vertical
axis -- and each is scored by the predicted uncertainty after adding its synthetic
observations to the problem.  To first order no re-solve is needed: the view's rows J_v
join the Jacobian at the current solution, so the normal equations grow by J_v^T J_v (and,
under SLM, by the view's own pose block; calib.uncertainty.with_added_view), and

    score(pose) = max over cameras, grid pixels q, ranges r of the worst-direction 1-sigma
                  of Var(q) = (dq'/db) Var'(b) (dq'/db)^T             (metric "worst")

Var'(b) = sigma^2 A'^-1 (the sandwich A'^-1 J^T J A'^-1 with priors), the rig frame
averaged over the positions, the added one included (or the mean over the grids: metric
"mean").  The candidates are ranked by it.  It is evaluated through the reduced state of
calib.reduced_uncertainty (the motion eliminated exactly), so a candidate costs the same
whatever the number of positions.  Which points a camera would see at a pose is what the
synthetic renderer decides (rig.synthetic.visibility: in front, facing within 80 degrees,
inside the imager), with the calibrated cameras; a wide-angle lens within the cone of rays
its views covered (observed_fields_deg).

    information = rig_state_information(data, result, options)
    guidance = capture_guidance(information, result.rig, spec, ranges=(2.5, math.inf),
                                median_distance_m=2.5,
                                fields_deg=observed_fields_deg(data, result.rig))
    describe(guidance.ranked[0].view, result.rig), guidance.ranked[0].score_px
    guidance.worst_regions          # per camera and range, the worst of 3 x 3 regions
"""
from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np

from rigcal.calib import poses
from rigcal.calib.camera import CameraRig
from rigcal.calib.models import model_info, project, unproject
from rigcal.calib.poses import matrix_from_rotvec
from rigcal.calib.projection_diff import imager_grid
from rigcal.calib.reduced_uncertainty import (ReducedInformation, reduce_information,
                                              reduced_covariance, reduced_gradient,
                                              reduced_stdev, reduced_with_view)
from rigcal.calib.uncertainty import StateInformation, state_information
from rigcal.errors import InputError
from rigcal.rig.calibrate import RigCalibration, RigOptions
from rigcal.rig.observations import RigObservations
from rigcal.rig.synthetic import CameraTruth, canonical_rotation, look_at_rotation, visibility
from rigcal.rig.uncertainty import rig_problem
from rigcal.targets.specs.base import TargetSpec

METRICS = ("worst", "mean")
#: The tilts tried: none, then about the camera's x axis (top / bottom edge nearer) and
#: its y axis (left / right edge nearer), each by GuidanceOptions.tilt_deg.
TILTS = (("facing", (0.0, 0.0)), ("top nearer", (1.0, 0.0)), ("bottom nearer", (-1.0, 0.0)),
         ("right nearer", (0.0, 1.0)), ("left nearer", (0.0, -1.0)))
REGION_ROWS = ("top", "middle", "bottom")
REGION_COLUMNS = ("left", "centre", "right")


@dataclasses.dataclass(frozen=True)
class GuidanceOptions:
    """The candidate grid and the score.

    regions        the imager cut into regions x regions cells; a candidate board is centred
                   on each cell's centre (3: top-left ... bottom-right)
    distances      board distances from the camera as multiples of the median target
                   distance of the views so far
    tilt_deg       tilt of the tilted candidates (deg, about the camera's x or y axis)
    metric         "worst" (max over the imagers and ranges) or "mean"
    step_px        spacing of the pixel grid the score is evaluated on (px)
    min_points     a camera counts as seeing a candidate from this many points
    """

    regions: int = 3
    distances: tuple[float, ...] = (0.6, 1.0, 1.5)
    tilt_deg: float = 35.0
    metric: str = "worst"
    step_px: int = 96
    min_points: int = 6

    def __post_init__(self):
        if self.metric not in METRICS:
            raise InputError(f"must be one of {', '.join(METRICS)}, got {self.metric!r}",
                             source="metric")
        if not (isinstance(self.regions, int) and 1 <= self.regions <= 9):
            raise InputError(f"must be an integer in [1, 9], got {self.regions!r}",
                             source="regions")
        if not self.distances or not all(math.isfinite(d) and d > 0 for d in self.distances):
            raise InputError(f"must be finite multiples > 0, got {self.distances!r}",
                             source="distances")
        if not 0 <= self.tilt_deg < 80:
            raise InputError(f"must be in [0, 80) deg, got {self.tilt_deg!r}",
                             source="tilt_deg")
        if self.step_px < 1 or self.min_points < 1:
            raise InputError("step_px and min_points must be >= 1", source="options")


@dataclasses.dataclass(frozen=True)
class CandidateView:
    """One board pose the guidance may propose.

    camera          index of the camera the pose is placed for (its region and distance)
    region          (row, col) of the cell of that camera's imager the board is centred on
    distance_m      the board centre's distance from that camera (target units)
    tilt            a TILTS name;  tilt_deg its angle (0 facing)
    rig_from_target Pose(R (3, 3), t (3,))
    observed_camera, observed_point  (K,) int: what every camera would see of it
    """

    camera: int
    region: tuple[int, int]
    distance_m: float
    tilt: str
    tilt_deg: float
    rig_from_target: poses.Pose
    observed_camera: np.ndarray
    observed_point: np.ndarray

    @property
    def seen_by(self) -> tuple[int, ...]:
        return tuple(int(c) for c in np.unique(self.observed_camera))

    def region_name(self, regions: int) -> str:
        return region_name(self.region, regions)


def region_name(region: tuple[int, int], regions: int) -> str:
    """'top-left' ... 'bottom-right' of a (row, col) cell of 3 x 3; 'cell (r, c) of nxn'."""
    if regions == 3:
        row, col = REGION_ROWS[region[0]], REGION_COLUMNS[region[1]]
        return "centre" if (row, col) == ("middle", "centre") else f"{row}-{col}"
    return f"cell ({region[0]}, {region[1]}) of {regions}x{regions}"


@dataclasses.dataclass(frozen=True)
class RankedView:
    """A candidate and its predicted uncertainty once added (px, the options' metric)."""

    view: CandidateView
    score_px: float


@dataclasses.dataclass(frozen=True)
class WorstRegion:
    """Where one camera's uncertainty is worst at one range: the region (row, col) of
    regions x regions cells and its worst-direction 1-sigma (px)."""

    camera: int
    range_m: float
    region: tuple[int, int]
    std_px: float


@dataclasses.dataclass(frozen=True)
class Guidance:
    """current_px: the metric now; ranked: every candidate seen by a camera, best first;
    worst_regions: per camera and range, the worst cell; ranges: those scored (m, inf);
    fields_deg: per camera the field it was limited to (observed_fields_deg), or None."""

    current_px: float
    ranked: tuple[RankedView, ...]
    worst_regions: tuple[WorstRegion, ...]
    ranges: tuple[float, ...]
    options: GuidanceOptions
    fields_deg: tuple[float | None, ...] | None = None


def rig_state_information(data: RigObservations, result: RigCalibration,
                          options: RigOptions = RigOptions()) -> StateInformation:
    """calib.uncertainty.state_information of `result`'s LM / SLM solve from `data`."""
    problem, bundle_options = rig_problem(data, result, options)
    if result.bundle.outliers.shape != problem.observations.camera.shape:
        raise InputError("the result was not solved from these observations",
                         source="result")
    return state_information(problem, result.bundle, bundle_options)


# ---------------------------------------------------------------- the candidates --

def _as_truth(rig: CameraRig, camera: int, fields_deg=None) -> CameraTruth:
    """The calibrated camera as the renderer's camera, its field of view fields_deg[camera]
    (None: the model's whole domain)."""
    c = rig.cameras[camera]
    return CameraTruth(c.name, c.model, c.params, c.image_size, c.cam_from_rig.R,
                       c.cam_from_rig.t, None if fields_deg is None else fields_deg[camera])


def observed_fields_deg(data: RigObservations, rig: CameraRig) -> tuple[float | None, ...]:
    """Per camera, the field the guidance may use: for a wide-angle model, the full angle
    (deg) of the cone its observations span (twice their largest angle from the axis): a
    fisheye's image circle is not known from a calibration, and beyond what was seen nothing
    says the lens images anything (the frame's corners are often black); None (the whole
    imager) for the others."""
    out = []
    for c, camera in enumerate(rig.cameras):
        pixels = data.pixels[c].reshape(-1, 2)
        pixels = pixels[np.all(np.isfinite(pixels), axis=1)]
        if not model_info(camera.model).wide_angle or not pixels.size:
            out.append(None)
            continue
        rays = unproject(pixels, camera.model, camera.params)
        angles = np.arctan2(np.linalg.norm(rays[:, :2], axis=1), rays[:, 2])
        out.append(float(np.degrees(2 * np.nanmax(angles))))
    return tuple(out)


def observed_by(rig: CameraRig, spec: TargetSpec, rig_from_target: poses.Pose, *,
                min_points: int = 6, fields_deg=None) -> tuple[np.ndarray, np.ndarray]:
    """(camera (K,), point (K,)) int: the target points each camera of `rig` would see
    with the target at rig_from_target (rig.synthetic.visibility; within fields_deg[c],
    observed_fields_deg, when given), cameras seeing fewer than min_points left out."""
    points = spec.points()
    cameras, indices = [], []
    for c, camera in enumerate(rig.cameras):
        R = camera.cam_from_rig.R @ rig_from_target.R
        t = camera.cam_from_rig.R @ rig_from_target.t + camera.cam_from_rig.t
        with np.errstate(all="ignore"):
            pixels = project(points @ R.T + t, camera.model, camera.params)
        seen = np.flatnonzero(visibility(spec, _as_truth(rig, c, fields_deg), R, t, pixels))
        if seen.size >= min_points:
            cameras.append(np.full(seen.size, c)), indices.append(seen)
    if not cameras:
        return np.zeros(0, int), np.zeros(0, int)
    return np.concatenate(cameras), np.concatenate(indices)


def candidate_views(rig: CameraRig, spec: TargetSpec, median_distance_m: float,
                    options: GuidanceOptions = GuidanceOptions(), *, fields_deg=None
                    ) -> tuple[CandidateView, ...]:
    """The grid of board poses (module docstring) for every camera, those some camera
    sees (options.min_points) only: regions^2 x distances x len(TILTS) per camera, the
    regions whose centre lies outside fields_deg[c] (observed_fields_deg) left out."""
    if not (math.isfinite(median_distance_m) and median_distance_m > 0):
        raise InputError(f"must be a finite distance > 0, got {median_distance_m!r}",
                         source="median_distance_m")
    base = canonical_rotation(spec)                  # fronto-parallel, upright
    centroid = spec.points().mean(axis=0)
    out = []
    for c, camera in enumerate(rig.cameras):
        width, height = camera.image_size
        n = options.regions
        for row in range(n):
            for col in range(n):
                pixel = np.array([(col + 0.5) * width / n - 0.5, (row + 0.5) * height / n - 0.5])
                ray = unproject(pixel, camera.model, camera.params)
                if not _as_truth(rig, c, fields_deg).in_field_of_view(ray):
                    continue
                ray = ray / np.linalg.norm(ray)
                along_ray = look_at_rotation(np.zeros(3), ray).T    # its z axis: the ray
                rig_from_cam = poses.invert(*camera.cam_from_rig)
                for multiple in options.distances:
                    distance = multiple * median_distance_m
                    for name, (about_x, about_y) in TILTS:
                        tilt = matrix_from_rotvec(math.radians(options.tilt_deg) *
                                                  np.array([about_x, about_y, 0.0]))
                        R_cam = along_ray @ tilt @ base
                        t_cam = distance * ray - R_cam @ centroid
                        pose = poses.Pose(rig_from_cam.R @ R_cam,
                                          rig_from_cam.R @ t_cam + rig_from_cam.t)
                        seen_camera, seen_point = observed_by(
                            rig, spec, pose, min_points=options.min_points,
                            fields_deg=fields_deg)
                        if seen_camera.size:
                            angle = 0.0 if name == "facing" else options.tilt_deg
                            out.append(CandidateView(c, (row, col), distance, name, angle,
                                                     pose, seen_camera, seen_point))
    return tuple(out)


def reduced(information: StateInformation | ReducedInformation) -> ReducedInformation:
    """The motion-eliminated form the scores use (calib.reduced_uncertainty: exact, and
    O(F_c^3) per candidate whatever the number of positions)."""
    return information if isinstance(information, ReducedInformation) \
        else reduce_information(information)


def add_view(information: StateInformation | ReducedInformation, view: CandidateView
             ) -> ReducedInformation:
    """`information` with `view`'s observations added (first order: J^T J grows by the
    view's J_v^T J_v and its pose block, no re-solve; calib.uncertainty.with_added_view)."""
    return reduced_with_view(reduced(information), view.rig_from_target,
                             view.observed_camera, view.observed_point)


# ------------------------------------------------------------------- the score --

@dataclasses.dataclass(frozen=True)
class ScoreGrid:
    """Where the score is evaluated: per camera, the grid's pixels (G, 2) and, per range,
    dq'/dz (G, 2, F_c + 6) of the points seen there (calib.reduced_uncertainty: the same
    for every view added, the cameras' state does not change to first order)."""

    gradients: tuple[tuple[np.ndarray, ...], ...]
    pixels: tuple[np.ndarray, ...]
    ranges: tuple[float, ...]


def score_grid(information: StateInformation | ReducedInformation, rig: CameraRig,
               ranges: Sequence[float], step_px: int, *, fields_deg=None) -> ScoreGrid:
    """The ScoreGrid of `rig`'s cameras (the solution's) over their imagers (imager_grid,
    edges in; within fields_deg[c], observed_fields_deg, when given) at `ranges` (target
    units; math.inf: at infinity)."""
    if not ranges or not all(r > 0 for r in ranges):
        raise InputError(f"must be distances > 0 (or inf), got {tuple(ranges)!r}",
                         source="ranges")
    state = reduced(information)
    gradients, pixels = [], []
    for c, camera in enumerate(rig.cameras):
        grid = imager_grid(camera.image_size, step_px).reshape(-1, 2)
        rays = unproject(grid, camera.model, camera.params)
        finite = _as_truth(rig, c, fields_deg).in_field_of_view(rays)
        unit = rays[finite] / np.linalg.norm(rays[finite], axis=1, keepdims=True)
        gradients.append(tuple(reduced_gradient(unit if math.isinf(r) else r * unit, state,
                                                c, at_infinity=math.isinf(r))
                               for r in ranges))
        pixels.append(grid[finite])
    return ScoreGrid(tuple(gradients), tuple(pixels), tuple(float(r) for r in ranges))


def uncertainty_over(information: StateInformation | ReducedInformation, grid: ScoreGrid
                     ) -> tuple[tuple[np.ndarray, ...], ...]:
    """Per camera, per range, the worst-direction 1-sigma (G,) px at the grid's points
    (calib.uncertainty.projection_uncertainty's, through the reduced state)."""
    covariance = reduced_covariance(reduced(information))
    return tuple(tuple(reduced_stdev(g, covariance) for g in per_camera)
                 for per_camera in grid.gradients)


def score(information: StateInformation | ReducedInformation, grid: ScoreGrid,
          metric: str = "worst") -> float:
    """The metric (px) of the uncertainty over every camera's grid at every range."""
    values = np.concatenate([s for per_camera in uncertainty_over(information, grid)
                             for s in per_camera])
    values = values[np.isfinite(values)]
    return float(values.max() if metric == "worst" else values.mean())


def worst_regions(information: StateInformation | ReducedInformation, grid: ScoreGrid,
                  rig: CameraRig, regions: int = 3) -> tuple[WorstRegion, ...]:
    """Per camera and range, the cell of regions x regions with the largest std."""
    out = []
    for c, per_range in enumerate(uncertainty_over(information, grid)):
        width, height = rig.cameras[c].image_size
        pixels = grid.pixels[c]
        col = np.clip(((pixels[:, 0] + 0.5) * regions / width).astype(int), 0, regions - 1)
        row = np.clip(((pixels[:, 1] + 0.5) * regions / height).astype(int), 0, regions - 1)
        for r, std in zip(grid.ranges, per_range):
            k = int(np.nanargmax(std))
            out.append(WorstRegion(c, r, (int(row[k]), int(col[k])), float(std[k])))
    return tuple(out)


def rank_views(information: StateInformation | ReducedInformation,
               views: Sequence[CandidateView], grid: ScoreGrid, metric: str = "worst"
               ) -> tuple[RankedView, ...]:
    """Every view scored by the metric once added (first order), best (lowest) first; a
    view whose points do not determine its own pose (a single row of a grid) is left out."""
    information = reduced(information)
    scored = []
    for view in views:
        try:
            scored.append(RankedView(view, score(add_view(information, view), grid, metric)))
        except InputError as exc:
            if exc.source != "point":              # only the undetermined pose is expected
                raise
    return tuple(sorted(scored, key=lambda r: r.score_px))


def capture_guidance(information: StateInformation, rig: CameraRig, spec: TargetSpec, *,
                     ranges: Sequence[float], median_distance_m: float,
                     options: GuidanceOptions = GuidanceOptions(),
                     fields_deg: Sequence[float | None] | None = None) -> Guidance:
    """The Guidance of a calibration: its information (rig_state_information), its rig
    (result.rig), the target's spec, the ranges scored (target units; math.inf: at
    infinity), the median target distance the candidates' distances scale, and each
    camera's usable field (observed_fields_deg; None: every imager whole)."""
    information = reduced(information)
    grid = score_grid(information, rig, ranges, options.step_px, fields_deg=fields_deg)
    views = candidate_views(rig, spec, median_distance_m, options, fields_deg=fields_deg)
    if not views:
        raise InputError("no candidate board pose is seen by any camera: the target is "
                         "too large or too small for the imagers at these distances",
                         source="distances")
    ranked = rank_views(information, views, grid, options.metric)
    if not ranked:
        raise InputError("no candidate board pose would determine its own pose (each "
                         "camera would see too few points)", source="distances")
    return Guidance(score(information, grid, options.metric), ranked,
                    worst_regions(information, grid, rig, options.regions), grid.ranges,
                    options, None if fields_deg is None else tuple(fields_deg))


def describe(view: CandidateView, rig: CameraRig, *, regions: int = 3,
             unit: str = "m") -> str:
    """One line a person at the board can follow."""
    names = [rig.cameras[c].name for c in view.seen_by]
    name = rig.cameras[view.camera].name
    tilt = "facing it" if view.tilt == "facing" else \
        f"tilted {view.tilt_deg:.0f} deg ({view.tilt.replace(' nearer', ' edge nearer')})"
    return (f"board {view.distance_m:.3g} {unit} from {name}, centred in the "
            f"{view.region_name(regions)} of its image, {tilt}; seen by {', '.join(names)}")
