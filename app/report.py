"""`rigcal report`: one static HTML page about a rig calibration and its evaluation.

Contents: a plain-words verdict; Personnaz & Sturm's figures 3–4 (δ and σ vs the
number of positions, per method) and tables; for the final calibration (SLM from
every position, as `rigcal rig` calibrates, with covariance) per-camera residual maps and
histograms, per-position RMS with the worst flagged, coverage of each imager, the
rig in 3-D, the parameters with standard deviations and a projection-uncertainty
map per camera.  The folder holds index.html, figures/*.png, evaluation.json /
.md and calibration.json; it references nothing outside itself (no scripts, no
fonts, no network) and is written to a temporary sibling, then swapped in.

Projection uncertainty: mrcal's definition (rig.uncertainty, calib.uncertainty): the
final calibration's input noise propagated through its solve to the projection of a
point at a given range, the rig frame itself averaged over the target positions (a
camera's pose is not held fixed).  The maps show the worst-direction 1σ (px) at the
median target distance and at infinity, per camera.  It assumes the bundle's noise model
(independent, isotropic pixels, std estimated from the residuals).
"""
from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

import numpy as np

from rigcal.app import report_figures as figures
from rigcal.app.pipeline.guidance import calibration_guidance, next_view_rows, worst_rows
from rigcal.app.report_lens import lens_figure, lens_samples
from rigcal.calib import poses
from rigcal.calib.camera import Camera
from rigcal.calib.models import model_info, project, unproject
from rigcal.errors import InputError
from rigcal.rig.calibrate import RigCalibration, RigOptions, calibrate_rig
from rigcal.rig.capture_guidance import describe
from rigcal.rig.crossval import cross_validate, median_range
from rigcal.rig.evaluate import Evaluation, failure_lines
from rigcal.rig.evaluation_output import LengthUnits, evaluated_methods, length_units
from rigcal.rig.observations import RigObservations
from rigcal.rig.orientation import with_turns
from rigcal.rig.uncertainty import UncertaintyMap, camera_uncertainty, rig_state_covariance
from rigcal.targets.specs.base import TargetSpec

#: Coverage grid over each imager (rows, columns); the 4 corner cells are "the corners".
COVERAGE_GRID = (5, 5)
#: A position whose RMS exceeds this multiple of the median position RMS is flagged.
WORST_POSITION_RATIO = 1.5
#: A camera whose RMS exceeds this multiple of the others' median is called out.
CAMERA_RMS_RATIO = 1.5
#: "Did not shrink": the last k's value is above this share of the first k's.
SHRINK_RATIO = 0.9
#: Corner / centre projection-uncertainty ratio above which corners are called weak.
CORNER_UNCERTAINTY_RATIO = 2.0
#: Held-out / calibration reprojection ratio above which over-fitting is suspected.
HELD_OUT_RATIO = 1.5
UNCERTAINTY_GRID = (18, 24)  # rows, columns of the uncertainty map's samples
FINAL_METHODS = ("SLM", "LM", "INITIAL")  # the report's calibration: first that succeeds


@dataclasses.dataclass(frozen=True)
class Figure:
    """One PNG of the report: file name (figures/<name>.png), section, caption, bytes."""

    name: str
    section: str
    caption: str
    png: bytes


@dataclasses.dataclass(frozen=True)
class Table:
    """A table of the report: header (n,), rows of n strings; `flagged` rows are red."""

    section: str
    title: str
    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    flagged: tuple[int, ...] = ()
    note: str = ""


@dataclasses.dataclass(frozen=True)
class CameraFacts:
    """What the checks know about one camera of the final calibration.

    coverage (rows, cols) bool occupied cells; corner_cells_seen of 4
    uncertainty_px (rows, cols) projection std over the imager at the median target
                   distance (mrcal's definition), NaN without covariance
    grid_x (cols,), grid_y (rows,) where it was sampled
    uncertainty_maps  rig.uncertainty.UncertaintyMap at each of the report's ranges
    """

    camera: Camera
    rms_px: float
    coverage: np.ndarray
    uncertainty_px: np.ndarray
    grid_x: np.ndarray
    grid_y: np.ndarray
    uncertainty_maps: tuple[UncertaintyMap, ...] = ()

    @property
    def corner_cells_seen(self) -> int:
        c = self.coverage
        return int(c[0, 0]) + int(c[0, -1]) + int(c[-1, 0]) + int(c[-1, -1])


@dataclasses.dataclass(frozen=True)
class Report:
    """Everything the page shows (rigcal.app.report_html renders and writes it)."""

    title: str
    source: str
    evaluation: Evaluation
    final: RigCalibration | None
    final_positions: tuple[int, ...]
    cameras: tuple[CameraFacts, ...]
    position_rms_px: np.ndarray
    flagged_positions: tuple[int, ...]
    verdict: tuple[str, ...]
    figures: tuple[Figure, ...]
    tables: tuple[Table, ...]
    omitted: tuple[tuple[str, str], ...] = ()   # (section, why a figure is left out)


# ----------------------------------------------------------------- analysis --

def coverage_cells(pixels: np.ndarray, image_size: tuple[int, int],
                   grid: tuple[int, int] = COVERAGE_GRID) -> np.ndarray:
    """(rows, cols) bool: which cells of the imager hold an observed point (pixels (..., 2))."""
    width, height = image_size
    p = pixels[np.all(np.isfinite(pixels), axis=-1)]
    rows, cols = grid
    occupied = np.zeros(grid, bool)
    col = np.clip(((p[:, 0] + 0.5) * cols / width).astype(int), 0, cols - 1)
    row = np.clip(((p[:, 1] + 0.5) * rows / height).astype(int), 0, rows - 1)
    occupied[row, col] = True
    return occupied


def intrinsics_covariance(calibration: RigCalibration, camera: int) -> np.ndarray | None:
    """(N, N) covariance of camera `camera`'s intrinsics in model order (0 where fixed),
    or None when the calibration has no covariance."""
    bundle = calibration.bundle
    if bundle is None or bundle.covariance is None:
        return None
    names = model_info(calibration.rig.cameras[camera].model).param_names
    rows = [(i, names.index(label.name)) for i, label in enumerate(bundle.covariance.labels)
            if label.block == "intrinsics" and label.index == camera]
    covariance = np.zeros((len(names), len(names)))
    source, target = (np.array(v, int) for v in zip(*rows)) if rows else (np.zeros(0, int),) * 2
    covariance[np.ix_(target, target)] = bundle.covariance.matrix[np.ix_(source, source)]
    return covariance


def projection_uncertainty(camera: Camera, covariance: np.ndarray,
                           grid: tuple[int, int] = UNCERTAINTY_GRID):
    """(grid_x (cols,), grid_y (rows,), std (rows, cols) px): √λmax of J Σ Jᵀ at pixel
    centres over the imager, J = ∂pixel/∂intrinsics at the pixel's own ray (module doc)."""
    width, height = camera.image_size
    rows, cols = grid
    grid_x = np.linspace(0, width - 1, cols)
    grid_y = np.linspace(0, height - 1, rows)
    pixels = np.stack(np.meshgrid(grid_x, grid_y), axis=-1)
    rays = unproject(pixels, camera.model, camera.params)
    J = project(rays, camera.model, camera.params, get_gradients=True).dpixels_dparams
    pixel_covariance = J @ covariance @ np.swapaxes(J, -1, -2)
    std = np.sqrt(np.clip(np.linalg.eigvalsh(pixel_covariance)[..., -1], 0, None))
    return grid_x, grid_y, std


def uncertainty_at_ranges(data: RigObservations, calibration: RigCalibration
                          ) -> tuple[tuple[UncertaintyMap, ...], ...]:
    """Per camera, its projection uncertainty maps (rig.uncertainty, mrcal's definition) at
    the median target distance and at infinity, on grids of about UNCERTAINTY_GRID samples;
    () per camera when the calibration has none to propagate (not LM / SLM)."""
    cameras = calibration.rig.cameras
    if calibration.method not in ("LM", "SLM") or calibration.bundle is None:
        return ((),) * len(cameras)
    covariance = rig_state_covariance(data, calibration, RigOptions(method=calibration.method))
    ranges = (median_range(data, calibration), np.inf)
    return tuple(tuple(camera_uncertainty(
        covariance, calibration.rig, c, r,
        step_px=max(4, round((camera.image_size[0] - 1) / (UNCERTAINTY_GRID[1] - 1))))
        for r in ranges) for c, camera in enumerate(cameras))


def position_rms(residuals: np.ndarray) -> np.ndarray:
    """(C, M) RMS of |residual| per camera and position (residuals (C, M, P, 2)); NaN unseen."""
    squared = np.sum(residuals ** 2, axis=-1)
    with np.errstate(invalid="ignore"):
        count = np.isfinite(squared).sum(axis=-1)
        total = np.nansum(squared, axis=-1)
        return np.where(count > 0, np.sqrt(total / np.maximum(count, 1)), np.nan)


def flag_worst_positions(rms: np.ndarray, ratio: float = WORST_POSITION_RATIO) -> np.ndarray:
    """(M,) bool: positions whose worst-camera RMS exceeds `ratio` × the median of those."""
    finite = np.isfinite(rms)
    seen = finite.any(axis=0)                   # a position no camera has residuals at: never
    if not seen.any():
        return seen
    worst = np.max(np.where(finite, rms, -np.inf), axis=0)
    return seen & (worst > ratio * np.median(worst[seen]))


# ----------------------------------------------------------------- verdict --

@dataclasses.dataclass(frozen=True)
class _Facts:
    evaluation: Evaluation
    final: RigCalibration | None
    cameras: tuple[CameraFacts, ...]
    flagged: tuple[str, ...]

    @property
    def units(self) -> LengthUnits:
        return length_units(self.evaluation.length_unit)

    def accuracy(self, value: float) -> str:
        """A length of the evaluation (δ, σ) in the target's unit, e.g. '0.123 mm'."""
        u = self.units
        return f"{value * u.accuracy_scale:.{u.digits}f} {u.accuracy}"


def _accuracy_series(evaluation: Evaluation, method: str, field: str) -> list[tuple[int, float]]:
    return [(r.num_positions, getattr(r.accuracy, field)) for r in evaluation.rows
            if r.method == method and r.accuracy is not None
            and np.isfinite(getattr(r.accuracy, field))]


def _summary(f: _Facts) -> list[str]:
    k = max(f.evaluation.ks)
    parts = []
    for method in f.evaluation.methods:
        row = f.evaluation.row(method, k)
        if row is not None and row.accuracy is not None:
            where = "" if row.num_positions == k else f" ({row.num_positions} position)"
            parts.append(f"{method}{where} δ = {f.accuracy(row.accuracy.delta_m)}")
    return [f"With {k} calibration position(s), the held-out target is reconstructed to "
            + "; ".join(parts) + "."] if parts else []


def _ranking(f: _Facts) -> list[str]:
    k = max(f.evaluation.ks)
    rows = [f.evaluation.row(m, k) for m in f.evaluation.methods]
    rows = [r for r in rows if r is not None and r.accuracy is not None]
    if len(rows) < 2:
        return []
    best = min(rows, key=lambda r: r.accuracy.delta_m)
    worst = max(rows, key=lambda r: r.accuracy.delta_m)
    gain = 1 - best.accuracy.delta_m / worst.accuracy.delta_m
    return [f"{best.method} is the most accurate, {gain:.0%} below {worst.method}."]


def _shrinks(field: str, words: str) -> Callable[[_Facts], list[str]]:
    """A rule: the quantity at the largest k is not below SHRINK_RATIO × its first value."""
    def rule(f: _Facts) -> list[str]:
        stuck = []
        for method in ("INITIAL", "LM", "SLM"):
            series = _accuracy_series(f.evaluation, method, field)
            if len(series) >= 3 and series[-1][1] > SHRINK_RATIO * series[0][1]:
                stuck.append(f"{method} {f.accuracy(series[0][1])} at k = {series[0][0]}, "
                             f"{f.accuracy(series[-1][1])} at k = {series[-1][0]}")
        if not stuck:
            return []
        return [f"{words} did not shrink with more positions ({'; '.join(stuck)}): the "
                f"held-out pixel noise, not the calibration, may dominate the held-out error."]
    return rule


def _camera_rms(f: _Facts) -> list[str]:
    if len(f.cameras) < 2:
        return []
    rms = np.array([c.rms_px for c in f.cameras])
    messages = []
    for i, facts in enumerate(f.cameras):
        others = np.median(np.delete(rms, i))
        if others > 0 and rms[i] > CAMERA_RMS_RATIO * others:
            messages.append(f"Camera {facts.camera.name} RMS ({rms[i]:.3f} px) is "
                            f"{rms[i] / others:.1f}× the others': check its detections and "
                            f"its lens model.")
    return messages


def _coverage(f: _Facts) -> list[str]:
    messages = []
    for c in f.cameras:
        if c.corner_cells_seen < 3:
            messages.append(f"Coverage of the image corners is poor for {c.camera.name} "
                            f"({c.corner_cells_seen} of 4 corner cells hold a point): "
                            f"distortion there is extrapolated; add positions near the "
                            f"corners.")
        elif c.coverage.mean() < 0.5:
            messages.append(f"{c.camera.name} sees the target in only "
                            f"{c.coverage.mean():.0%} of its image cells.")
    return messages


def _uncertainty(f: _Facts) -> list[str]:
    messages = []
    for c in f.cameras:
        std = c.uncertainty_px
        centre = std[std.shape[0] // 2, std.shape[1] // 2]
        corners = np.array([std[0, 0], std[0, -1], std[-1, 0], std[-1, -1]])
        if not np.isfinite(centre) or not np.any(np.isfinite(corners)):
            continue
        corners = float(np.nanmax(corners))
        if centre > 0 and corners > CORNER_UNCERTAINTY_RATIO * centre:
            messages.append(f"{c.camera.name}: projection uncertainty in the corners "
                            f"({corners:.3f} px) is {corners / centre:.1f}× the centre's.")
    return messages


def _worst_positions(f: _Facts) -> list[str]:
    if not f.flagged:
        return []
    return [f"Position(s) {', '.join(f.flagged)} have an RMS above {WORST_POSITION_RATIO}× "
            f"the median: look at their detections."]


def _held_out_reprojection(f: _Facts) -> list[str]:
    k = max(f.evaluation.ks)
    row = f.evaluation.row("SLM", k)
    if row is None or row.accuracy is None or not row.reprojection_ave_px > 0:
        return []
    ratio = row.accuracy.reprojection_ave_px / row.reprojection_ave_px
    if ratio > HELD_OUT_RATIO:
        return [f"SLM's reprojection error on held-out positions is {ratio:.1f}× that on "
                f"its calibration positions: the model may be over-fitted or the "
                f"held-out positions lie where the calibration saw nothing."]
    return []


def _counts(f: _Facts) -> list[str]:
    return [f"Numbers of calibration positions: {f.evaluation.counts}"] \
        if f.evaluation.counts else []


def _failures(f: _Facts) -> list[str]:
    """One line per k not evaluated, each with its own reason (rig.evaluate)."""
    return [f"Not evaluated at {line}" if line.startswith("k =") else f"Not evaluated: {line}"
            for line in failure_lines(f.evaluation)]


def _solver(f: _Facts) -> list[str]:
    return [f"Final calibration: {w}" for w in (f.final.warnings if f.final else ())] or \
        ([] if f.final else ["No method could calibrate the rig from the calibration "
                             "positions."])


#: The checks, in the order their findings are listed.
VERDICT_RULES: tuple[Callable[[_Facts], list[str]], ...] = (
    _summary, _counts, _ranking, _shrinks("delta_m", "δ"), _shrinks("sigma_m", "σ"), _camera_rms,
    _coverage, _uncertainty, _worst_positions, _held_out_reprojection, _failures, _solver)


#: The first VERDICT_RULES only tell (summary, counts, ranking); the others find problems.
NUM_TELLING_RULES = 3


def verdict(facts: _Facts) -> tuple[str, ...]:
    told = [message for rule in VERDICT_RULES[:NUM_TELLING_RULES] for message in rule(facts)]
    problems = [message for rule in VERDICT_RULES[NUM_TELLING_RULES:]
                for message in rule(facts)]
    if not problems:
        problems.append("No problem found by the checks (coverage, per-camera RMS, worst "
                        "positions, uncertainty, held-out error).")
    return tuple(told + problems)


# ------------------------------------------------------------------ tables --

def _fmt(value, digits: int) -> str:
    return "–" if value is None or not np.isfinite(value) else f"{value:.{digits}f}"


def evaluation_tables(evaluation: Evaluation) -> tuple[Table, ...]:
    """The paper's two tables (δ, σ in the target's unit, rig.evaluation_output;
    reprojection ave., std. in px) vs k, a row per method that calibrated."""
    ks = evaluation.ks
    u = length_units(evaluation.length_unit)
    specs = ((f"Reconstruction accuracy on held-out positions ({u.accuracy})", ("δ", "σ"),
              lambda r: (r.accuracy.delta_m * u.accuracy_scale if r.accuracy else None,
                         r.accuracy.sigma_m * u.accuracy_scale if r.accuracy else None),
              (u.digits, u.digits + 1)),
             ("Reprojection error on calibration positions (px)", ("ave.", "std."),
              lambda r: (r.reprojection_ave_px, r.reprojection_std_px), (3, 3)))
    tables = []
    for title, names, values, digits in specs:
        header = ("method",) + tuple(f"{k}: {n}" for k in ks for n in names)
        rows = []
        for method in evaluated_methods(evaluation):
            cells = [method]
            for k in ks:
                row = evaluation.row(method, k)
                shown = row if row is not None and row.num_positions == k else None
                pair = values(shown) if shown else (None, None)
                cells += [_fmt(v, d) for v, d in zip(pair, digits)]
            rows.append(tuple(cells))
        tables.append(Table("evaluation", title, header, tuple(rows),
                            note="columns: number of calibration positions k; ONE always "
                                 "uses one position."))
    return tuple(tables)


def parameter_table(calibration: RigCalibration, length: str = "m") -> Table:
    """Every camera's intrinsics and pose in the rig, value ± std; translations in
    `length` (the target's unit: "m" or "squares")."""
    rows = []
    for camera, std, pose_std in zip(calibration.rig.cameras, calibration.intrinsics_std,
                                     calibration.cam_from_rig_std):
        for name, value, s in zip(model_info(camera.model).param_names, camera.params, std):
            rows.append((camera.name, name, f"{value:.6g}",
                         "–" if not np.isfinite(s) else f"{s:.3g}"))
        rotvec = poses.rotvec_from_matrix(camera.cam_from_rig.R)
        for i, axis in enumerate("xyz"):
            rows.append((camera.name, f"r{axis} (deg)", f"{np.degrees(rotvec[i]):.5f}",
                         _fmt(np.degrees(pose_std[i]), 5)))
        for i, axis in enumerate("xyz"):
            rows.append((camera.name, f"t{axis} ({length})", f"{camera.cam_from_rig.t[i]:.6f}",
                         _fmt(pose_std[3 + i], 6)))
    positions = calibration.rig_from_target.t.shape[0]
    return Table("parameters", f"Parameters of the {calibration.method} calibration from "
                 f"all {positions} positions",
                 ("camera", "parameter", "value", "std"), tuple(rows),
                 note="std from the bundle's covariance (residual variance × (JᵀJ)⁻¹, "
                      "marginal over the motion); – where not estimated. cam_from_rig "
                      "rotation as a rotation vector.")


def position_table(names: Sequence[str], camera_names: Sequence[str], rms: np.ndarray,
                   flagged: np.ndarray) -> Table:
    rows = tuple((name,) + tuple(_fmt(v, 3) for v in rms[:, j]) + ("worst" if flagged[j]
                                                                   else "",)
                 for j, name in enumerate(names))
    return Table("positions", "RMS per position of the final calibration (px)",
                 ("position",) + tuple(camera_names) + ("flag",), rows,
                 tuple(int(j) for j in np.flatnonzero(flagged)),
                 note=f"flagged: worst-camera RMS above {WORST_POSITION_RATIO}× the median.")


# ------------------------------------------------------------------- build --

def final_calibration(data: RigObservations, positions: Sequence[int]):
    """(calibration or None, warnings) of the first method in FINAL_METHODS that succeeds
    on `positions`, with covariance."""
    subset = data.subset(positions)
    notes = []
    for method in FINAL_METHODS:
        try:
            return calibrate_rig(subset, RigOptions(method=method,
                                                    compute_covariance=True)), notes
        except InputError as exc:
            notes.append(f"{method} failed: {exc}")
    return None, notes


def _camera_facts(calibration: RigCalibration, subset: RigObservations) -> tuple[CameraFacts, ...]:
    facts = []
    for c, (camera, maps) in enumerate(zip(calibration.rig.cameras,
                                           uncertainty_at_ranges(subset, calibration))):
        if maps:
            grid_x, grid_y, std = maps[0].grid_px[0, :, 0], maps[0].grid_px[:, 0, 1], \
                maps[0].std_px
        else:
            grid_x, grid_y = (np.linspace(0, s - 1, n) for s, n in
                              zip(camera.image_size, UNCERTAINTY_GRID[::-1]))
            std = np.full(UNCERTAINTY_GRID, np.nan)
        facts.append(CameraFacts(camera, float(calibration.camera_rms_px[c]),
                                 coverage_cells(subset.pixels[c], camera.image_size),
                                 std, grid_x, grid_y, maps))
    return tuple(facts)


def _accuracy_figures(evaluation: Evaluation):
    """(figures, omitted): δ and σ vs k (the paper's figures 3-4), each left out with the
    reason when no calibration has a value to draw."""
    u = length_units(evaluation.length_unit)
    out, omitted = [], []
    for name, field, symbol, caption, title in (
            ("accuracy", "delta_m", "δ", "Reconstruction accuracy δ (eq. 19) on the held-out "
             "positions vs the number of calibration positions (paper, fig. 3).", "accuracy δ"),
            ("accuracy_std", "sigma_m", "σ", "Its standard deviation σ (eq. 20, the std of the "
             "mean) vs the number of positions (paper, fig. 4).", "standard deviation σ of δ")):
        if not any(r.accuracy is not None and np.isfinite(getattr(r.accuracy, field))
                   for r in evaluation.rows):
            omitted.append(("evaluation", f"The plot of {symbol} is left out: no calibration "
                            f"has a {symbol} (see the reasons in the verdict)."))
            continue
        out.append(Figure(name, "evaluation", caption, figures.accuracy_vs_positions(
            evaluation, field=field, ylabel=f"{symbol} ({u.accuracy})",
            scale=u.accuracy_scale, title=title)))
    return out, omitted


def _figures(evaluation, calibration, data, cameras, rms, flagged):
    out, omitted = _accuracy_figures(evaluation)
    if calibration is None:
        return tuple(out), tuple(omitted)
    names = [c.name for c in calibration.rig.cameras]
    for c, facts in enumerate(cameras):
        camera = facts.camera
        out.append(Figure(f"residuals_{c}", "residuals", f"{camera.name}: residual vectors "
                          "(projection − observation) over the image, magnified.",
                          figures.residual_map(camera, data.pixels[c],
                                               calibration.residuals[c])))
    out.append(Figure("histograms", "residuals", "Residual components per camera.",
                      figures.residual_histogram(names, calibration.residuals)))
    out.append(Figure("positions", "positions", "RMS per position; the worst are red.",
                      figures.position_rms(names, data.position_names, rms, flagged)))
    for c, facts in enumerate(cameras):
        out.append(Figure(f"coverage_{c}", "coverage", f"{facts.camera.name}: every "
                          "observed point; red cells saw none.",
                          figures.coverage(facts.camera, data.pixels[c], facts.coverage)))
    out.append(Figure("rig", "rig", "The calibrated rig and the target at each position.",
                      figures.rig_geometry(calibration.rig, calibration.rig_from_target,
                                           data.target_points,
                                           unit=length_units(evaluation.length_unit).length)))
    for c, facts in enumerate(cameras):
        out.append(Figure(f"lens_{c}", "lens", f"{facts.camera.name}: each pixel's ray angle "
                          "from the optical axis over the whole imager (rays beyond 90° "
                          "included, the model's domain's outside hatched; dots: observed "
                          "points) and the lens mapping beside the pinhole, equidistant and "
                          "stereographic ones.",
                          lens_figure(facts.camera, lens_samples(facts.camera),
                                      data.pixels[c])))
    for c, facts in enumerate(cameras):
        if np.any(np.isfinite(facts.uncertainty_px)):  # NaN where a pixel cannot unproject
            maps = facts.uncertainty_maps
            out.append(Figure(f"uncertainty_{c}", "uncertainty", f"{facts.camera.name}: "
                              "projection uncertainty at the median target distance and at "
                              "infinity (see the note).",
                              figures.projection_uncertainty_maps(
                                  maps, [facts.camera.image_size] * len(maps),
                                  unit=length_units(evaluation.length_unit).length)))
    return tuple(out), tuple(omitted)


def crossval_section(used: RigObservations, unit: str
                     ) -> tuple[list[Figure], list[Table], list[str], list[tuple[str, str]]]:
    """(figures, tables, verdict lines, omitted) of the odd/even cross-validation of the
    final calibration's positions (rig.crossval, the defaults of `rigcal rig`)."""
    try:
        cv = cross_validate(used, RigOptions(compute_covariance=False))
    except InputError as exc:
        return [], [], [], [("crossval", f"No cross-validation: {exc.message}")]
    worst = max(cv.cameras, key=lambda d: d.median_px)
    line = (f"Odd/even cross-validation: two calibrations from alternate positions put the "
            f"same point (at {cv.range_m:.3g} {unit}) within a median {worst.median_px:.2f} px "
            f"of each other in the worst camera ({worst.camera}; 95 %: {worst.p95_px:.2f} px).")
    rows = tuple((d.camera, _fmt(d.median_px, 3), _fmt(d.p95_px, 3), _fmt(d.max_px, 3),
                  "reference" if np.isnan(d.baseline_change) else _fmt(d.baseline_change, 5),
                  "" if np.isnan(d.rotation_change_deg) else _fmt(d.rotation_change_deg, 4))
                 for d in cv.cameras)
    table = Table("crossval", "Reprojection difference of the two halves over each imager",
                  ("camera", "median px", "95 % px", "max px", f"baseline change ({unit})",
                   "rotation change (deg)"), rows,
                  note=f"Halves of {len(cv.halves[0])} and {len(cv.halves[1])} positions; one "
                  "rigid transform of the whole rig fitted (rigcal crossval).")
    figure = Figure("crossval", "crossval", "Where the two halves disagree, per camera.",
                    figures.crossval_maps(cv.cameras, range_m=cv.range_m, unit=unit))
    return [figure], [table], [line], []


def guidance_section(used: RigObservations, calibration: RigCalibration,
                     spec: TargetSpec | None, unit: str
                     ) -> tuple[list[Table], list[str], list[tuple[str, str]]]:
    """(tables, verdict lines, omitted) of the capture guidance (app.pipeline.guidance) of
    the final calibration: where the uncertainty is worst, and the best next board poses."""
    if spec is None:
        return [], [], [("uncertainty", "No capture guidance: the report was not given the "
                         "target's spec.")]
    if calibration.method not in ("LM", "SLM"):
        return [], [], [("uncertainty", f"No capture guidance: the final calibration is "
                         f"{calibration.method}, not a least-squares solve.")]
    try:
        guidance = calibration_guidance(used, calibration, spec,
                                        RigOptions(method=calibration.method))
    except InputError as exc:
        return [], [], [("uncertainty", f"No capture guidance: {exc.message}")]
    rig = calibration.rig
    best = guidance.ranked[0]
    pose = describe(best.view, rig, regions=guidance.options.regions, unit=unit)
    line = (f"Capture guidance: the view that would reduce the worst-case projection "
            f"uncertainty most ({guidance.current_px:.3f} px now, {best.score_px:.3f} px "
            f"predicted): {pose}.")
    return [Table("uncertainty", "Capture guidance: where the uncertainty is worst",
                  ("camera", "range", "worst region", "std (px)"),
                  tuple(worst_rows(guidance, rig, unit))),
            Table("uncertainty", "Capture guidance: the next view, best first",
                  ("rank", "board pose", "predicted worst (px)", "change"),
                  tuple(next_view_rows(guidance, rig, unit)),
                  note=f"Now {guidance.current_px:.3f} px, the worst over the imagers at the "
                  "median target distance and at infinity; each pose scored by that worst "
                  "once its observations are added (first order, rig.capture_guidance).")], \
        [line], []


def build_report(data: RigObservations, evaluation: Evaluation, *,
                 source: str = "", spec: TargetSpec | None = None) -> Report:
    """Calibrates the final rig from every position the evaluation used (calibration and
    held out: the calibration `rigcal rig` gives, covariance on), runs the checks and
    draws every figure; the evaluation's own calibrations only fill its tables.  With the
    target's `spec`, the capture guidance too."""
    positions = tuple(sorted(evaluation.split.calibration + evaluation.split.held_out))
    calibration, notes = final_calibration(data, positions)
    used = data.subset(positions)
    if calibration is not None:
        used = with_turns(used, calibration.view_turns)  # the labels it was solved with
        cameras = _camera_facts(calibration, used)
        rms = position_rms(calibration.residuals)
        flagged = flag_worst_positions(rms)
    else:
        cameras, rms, flagged = (), np.zeros((0, len(positions))), np.zeros(len(positions),
                                                                             bool)
    flagged_names = tuple(used.position_names[j] for j in np.flatnonzero(flagged))
    findings = verdict(_Facts(evaluation, calibration, cameras, flagged_names)) + tuple(notes)
    tables = evaluation_tables(evaluation)
    if calibration is not None:
        tables += (position_table(used.position_names, data.camera_names, rms, flagged),
                   parameter_table(calibration, length_units(evaluation.length_unit).length))
    figs, omitted = _figures(evaluation, calibration, used, cameras, rms, flagged)
    if calibration is not None:
        cv_figures, cv_tables, cv_lines, cv_omitted = crossval_section(
            used, length_units(evaluation.length_unit).length)
        figs, tables = figs + tuple(cv_figures), tables + tuple(cv_tables)
        findings, omitted = findings + tuple(cv_lines), omitted + tuple(cv_omitted)
        guide_tables, guide_lines, guide_omitted = guidance_section(
            used, calibration, spec, length_units(evaluation.length_unit).length)
        tables, omitted = tables + tuple(guide_tables), omitted + tuple(guide_omitted)
        findings += tuple(guide_lines)
    return Report("rigcal report", source, evaluation, calibration, positions,
                  cameras, rms, flagged_names, findings, figs, tables, omitted)
