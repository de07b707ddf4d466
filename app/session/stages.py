"""The stages of a lab session, each over the pipeline's function of the same name
(rigcal.app.pipeline): what the session adds is where each stage's files go, which files
and options decide whether it is up to date (manifests), and where its tasks run.

Session folder layout (`rigcal session init` writes session.yaml and target.yaml;
`rigcal render` writes the same layout for a synthetic session)::

  SESSION/
    session.yaml            format rigcal-session v1: target (spec file), cameras
                            (name, model, image_size), and where the images are:
                            image_folders (one per camera, relative to SESSION or
                            absolute) or the render's pattern images/cam{camera}/...;
                            optional observations (observations.json: a detector
                            stand-in written by rigcal render)
    target.yaml             the target spec (rigcal-target v1; see targets/specs/)
    images/<camera>/<position>.<ext>   one image per camera and target position; a
                            position is named by the image's stem, so
                            images/cam0/pos007.png and images/cam1/pos007.png are one
                            synchronized position
    detections/<camera>/<stem>.<sha8>.json   rigcal-detections v1, one per image
    results/perview/views.json   every camera calibrated alone at every position
    results/<METHOD>/rig.json, calibration-<METHOD>.json   INITIAL, LM, SLM
    results/evaluation.json, evaluation.md   held-out accuracy (Personnaz §4.2)
    report/index.html       the HTML report (rigcal.app.report)
    export/                 mrcal .cameramodel, OpenCV YAML, CamCal .cam, Kalibr
    manifests/<stage>.json  rigcal-stage v1 (rigcal.app.session.manifests)

Stages run in this order: detect → perview → INITIAL → LM → SLM → evaluate → report →
export (rigcal.app.session.runner).  The calibration uses the library's defaults
(RigOptions), as `rigcal rig` does.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable

from rigcal.app.distributed import Execution
from rigcal.app.pipeline.calibration import per_view, write_calibration
from rigcal.app.pipeline.export import write_cameramodels
from rigcal.app.pipeline.detect import detect
from rigcal.app.pipeline.evaluation import EvaluationRequest, evaluate, write_evaluation
from rigcal.app.pipeline.export import export
from rigcal.app.pipeline.report import report
from rigcal.app.progress import Progress, ProgressBar, no_progress
from rigcal.app.session.config import (SessionConfig, camera_images, detection_folder,
                                       from_session_config)
from rigcal.app.session.views import read_views, views_document, views_path
from rigcal.errors import InputError
from rigcal.fileio import atomic_write_json
from rigcal.rig import sources
from rigcal.rig.calibrate import RigCalibration, RigOptions, initial_from_views, refine_rig
from rigcal.rig.evaluate import Evaluation
from rigcal.rig.observations import RigObservations
from rigcal.targets.specs.loader import load_spec

SOURCES = ("auto", "detections", "observations")


@dataclasses.dataclass(frozen=True)
class RunOptions:
    """Options of `rigcal session run`.

    source             "auto" (detections when the session has images, else
                       observations.json) | "detections" | "observations"
    execution          where detection and per-view tasks run (jobs / Dask)
    held_out_fraction, max_positions, split_seed   the evaluation (rig.evaluate; max_positions
                       None: EvaluationRequest's default, chosen from the data)
    progress           progress bars on stderr
    stop_after         run up to this stage only (None: all)
    calibration        how INITIAL / LM / SLM solve (its method is each stage's)
    """

    source: str = "auto"
    execution: Execution = Execution()
    held_out_fraction: float = 0.4
    max_positions: int | None = None
    split_seed: int = 0
    progress: bool = True
    stop_after: str | None = None
    calibration: RigOptions = RigOptions()

    def __post_init__(self):
        if self.source not in SOURCES:
            raise InputError(f"must be one of {', '.join(SOURCES)}, got {self.source!r}",
                             source="--source")
        if self.stop_after is not None and self.stop_after not in STAGE_NAMES:
            raise InputError(f"must be one of {', '.join(STAGE_NAMES)}, got "
                             f"{self.stop_after!r}", source="--until")


class Context:
    """One run over a session: its config and options, and what the stages share (the
    observations, INITIAL and the evaluation, each computed once per run)."""

    def __init__(self, config: SessionConfig, options: RunOptions,
                 say: Callable[[str], None]):
        self.config, self.options, self.say = config, options, say
        self._data: RigObservations | None = None
        self._initial: RigCalibration | None = None
        self._evaluation: Evaluation | None = None

    @property
    def source(self) -> str:
        if self.options.source != "auto":
            return self.options.source
        return "detections" if self.config.has_images else "observations"

    @property
    def models(self) -> tuple[str, ...]:
        return tuple(c.model for c in self.config.cameras)

    def progress(self, label: str) -> Progress:
        return ProgressBar(label) if self.options.progress else no_progress

    def data(self) -> RigObservations:
        """The observations the calibration stages use."""
        if self._data is None:
            self._data = _load_observations(self)
            for note in self._data.notes:
                self.say(note)
        return self._data

    def initial(self) -> RigCalibration:
        """INITIAL from the stored per-view results (the perview stage's views.json)."""
        if self._initial is None:
            stored = read_views(self.config, self.data())
            self._initial = initial_from_views(self.data(), stored.views,
                                               _options(self, "INITIAL"),
                                               warnings=stored.warnings)
        return self._initial

    def evaluation(self) -> Evaluation:
        """The held-out evaluation (the evaluate and report stages share it)."""
        if self._evaluation is None:
            o = self.options
            unit = load_spec(self.config.target_file).length_unit   # m, or squares
            request = EvaluationRequest(held_out_fraction=o.held_out_fraction,
                                        seed=o.split_seed, max_positions=o.max_positions,
                                        length_unit=unit)
            data = self.data()
            self._evaluation = evaluate(data, request.split(data), request,
                                        progress=lambda m: self.say(f"evaluating, {m}"))
        return self._evaluation


def _options(ctx: "Context", method: str) -> RigOptions:
    """The session's calibration options for `method` (RunOptions.calibration)."""
    return dataclasses.replace(ctx.options.calibration, method=method)


def _detection_files(config: SessionConfig) -> list[Path]:
    return sorted(p for camera in config.cameras
                  for p in detection_folder(config, camera).glob("*.json"))


def _source_inputs(ctx: Context) -> list[Path]:
    if ctx.source == "observations":
        return [p for p in (ctx.config.observations,) if p is not None] + [ctx.config.target_file]
    return _detection_files(ctx.config) + [ctx.config.target_file]


def _load_observations(ctx: Context) -> RigObservations:
    config = ctx.config
    if ctx.source == "observations":
        if config.observations is None or not config.observations.is_file():
            raise InputError("the session has no observations file (only rigcal render writes "
                             "one); use --source detections", source=str(config.folder))
        return from_session_config(config, models=list(ctx.models))
    folders = [detection_folder(config, c) for c in config.cameras]
    missing = [str(f) for f in folders if not any(f.glob("*.json"))]
    if missing:
        raise InputError(f"no detections for camera folder(s) {', '.join(missing)}: run the "
                         f"detect stage first", source=str(config.folder))
    return sources.from_detections(folders, target=config.target_file, models=list(ctx.models))


# ---- detect

def _detect_inputs(ctx: Context) -> list[Path]:
    images, _ = camera_images(ctx.config)
    return [p for found in images.values() for p in found] + [ctx.config.target_file]


def _detect_options(ctx: Context) -> dict:
    return {"cameras": [c.name for c in ctx.config.cameras]}


def _run_detect(ctx: Context) -> list[Path]:
    """Every camera's images detected (pipeline.detect), the files of images no longer
    there removed; an unreadable image is a warning, a camera whose images show no
    target or a missing camera folder an error (after the others are detected)."""
    spec = load_spec(ctx.config.target_file)
    images, missing_folders = camera_images(ctx.config)
    outputs, unreadable, empty = [], [], []
    for camera in ctx.config.cameras:
        if camera.name not in images:
            continue
        folder = detection_folder(ctx.config, camera)
        outcomes = detect(images[camera.name], spec, folder, execution=ctx.options.execution,
                          progress=ctx.progress(f"detect {camera.name}"))
        files = {o.path for o in outcomes if o.path is not None}
        for stale in set(folder.glob("*.json")) - files:
            stale.unlink()
        outputs += sorted(files)
        unreadable += [f"{o.image}: {o.message} (skipped; the other images are used)"
                       for o in outcomes if o.status == "unreadable"]
        if not any(o.num_points > 0 for o in outcomes):
            empty.append(camera.name)
    for problem in unreadable:
        ctx.say(f"warning: {problem}")
    if empty:
        raise InputError(f"no image of camera(s) {', '.join(empty)} shows the target "
                         f"{spec.kind!r} of this spec: wrong target spec?",
                         source=str(ctx.config.target_file))
    if missing_folders:
        raise InputError("; ".join(missing_folders) + " (detections of the other cameras "
                         "are kept)", source=str(ctx.config.folder / "session.yaml"))
    return outputs


# ---- per view, INITIAL, LM, SLM

def _run_perview(ctx: Context) -> list[Path]:
    data = ctx.data()
    ctx.say(f"calibrating from {ctx.source}: {data.num_cameras} cameras, "
            f"{data.num_positions} positions, {int(data.seen.sum())} observations")
    results = per_view(data, _options(ctx, "INITIAL"), execution=ctx.options.execution,
                       progress=ctx.progress("per-view calibration"))
    for warning in results.warnings:
        ctx.say(f"warning: {warning}")
    path = views_path(ctx.config)
    atomic_write_json(path, views_document(data, results))
    return [path]


def method_folder(config: SessionConfig, method: str) -> Path:
    return config.folder / "results" / method


def _written(ctx: Context, result: RigCalibration) -> list[Path]:
    """The method's files, as `rigcal rig` writes them: rig.json, calibration-<METHOD>.json
    and .cameramodel files carrying mrcal's optimization_inputs."""
    folder = method_folder(ctx.config, result.method)
    files = list(write_calibration(result, folder))
    files += [r.path for r in write_cameramodels(ctx.data(), result, folder)]
    outliers = "" if result.outlier_threshold is None else \
        f", {result.num_outliers} outliers rejected {result.outlier_threshold.describe()}"
    ctx.say(f"{result.method}: RMS {result.rms_px:.4f} px over {result.num_observations} "
            f"inliers{outliers}")
    for warning in result.warnings:
        ctx.say(f"  warning: {warning}")
    return files


def _run_initial(ctx: Context) -> list[Path]:
    return _written(ctx, ctx.initial())


def _refiner(method: str) -> Callable[[Context], list[Path]]:
    def run(ctx: Context) -> list[Path]:
        return _written(ctx, refine_rig(ctx.data(), ctx.initial(), _options(ctx, method)))
    return run


def _calibration_inputs(ctx: Context) -> list[Path]:
    return _source_inputs(ctx) + [views_path(ctx.config)]


def _calibration_options(ctx: Context) -> dict:
    o = ctx.options.calibration
    return {"source": ctx.source, "models": list(ctx.models),
            "reject_outliers": o.reject_outliers, "outlier_threshold_px": o.outlier_threshold_px,
            "regularize": o.regularize, "estimate_target_shape": o.estimate_target_shape,
            "accept_implausible": o.accept_implausible}


# ---- evaluate, report, export

def _evaluation_options(ctx: Context) -> dict:
    o = ctx.options
    return {**_calibration_options(ctx), "held_out_fraction": o.held_out_fraction,
            "max_positions": o.max_positions, "seed": o.split_seed}


def _run_evaluate(ctx: Context) -> list[Path]:
    path = ctx.config.folder / "results" / "evaluation.json"
    return list(write_evaluation(ctx.evaluation(), path, source=str(ctx.config.folder)))


def _files_in(folder: Path) -> list[Path]:
    """Every file below `folder` but hidden ones (temporary files), sorted."""
    return sorted(p for p in folder.rglob("*") if p.is_file() and not p.name.startswith("."))


def _run_report(ctx: Context) -> list[Path]:
    folder = ctx.config.folder / "report"
    report(ctx.data(), ctx.evaluation(), folder, source=str(ctx.config.folder),
           spec=load_spec(ctx.config.target_file))
    ctx.say(f"report: {folder / 'index.html'}")
    return _files_in(folder)


def _export_inputs(ctx: Context) -> list[Path]:
    return [method_folder(ctx.config, "SLM") / "rig.json"]


def _run_export(ctx: Context) -> list[Path]:
    folder = ctx.config.folder / "export"
    reports = export(_export_inputs(ctx)[0], folder)
    ctx.say(f"exported {len(reports)} camera file(s) to {folder}")
    return _files_in(folder)


def _needs_images(ctx: Context) -> str | None:
    if ctx.config.has_images:
        return None
    return "the session has no images (calibrating from its observations file)"


def _never(ctx: Context) -> str | None:
    return None


@dataclasses.dataclass(frozen=True)
class Stage:
    """One step of the session: its input files, its options, what it does (returns
    its output files, written atomically) and, when it does not apply, why (skip)."""

    name: str
    summary: str
    inputs: Callable[[Context], list[Path]]
    options: Callable[[Context], dict]
    run: Callable[[Context], list[Path]]
    skip: Callable[[Context], str | None] = _never
    #: a comparison only (no later stage reads it): a calibration rig.plausibility refuses
    #: is reported and the run goes on, without its files (rerunning retries it)
    refusable: bool = False


STAGES: tuple[Stage, ...] = (
    Stage("detect", "target points in every image (cached per image by content hash)",
          _detect_inputs, _detect_options, _run_detect, _needs_images),
    Stage("perview", "every camera calibrated alone at every position (Personnaz §3.2.1)",
          _source_inputs, _calibration_options, _run_perview),
    Stage("INITIAL", "means, Pennec mean rotation, motion by triangulation (§3.2)",
          _calibration_inputs, _calibration_options, _run_initial),
    Stage("LM", "rig refined, motion fixed (§3.3)", _calibration_inputs,
          _calibration_options, _refiner("LM"), refusable=True),
    Stage("SLM", "rig and motion refined jointly, sparse (§3.3)", _calibration_inputs,
          _calibration_options, _refiner("SLM")),
    Stage("evaluate", "held-out reconstruction accuracy of ONE/INITIAL/LM/SLM (§4.2)",
          _source_inputs, _evaluation_options, _run_evaluate),
    Stage("report", "HTML report", _source_inputs, _evaluation_options, _run_report),
    Stage("export", "mrcal, OpenCV, CamCal, Kalibr files of the SLM rig",
          _export_inputs, lambda ctx: {}, _run_export),
)
STAGE_NAMES = tuple(s.name for s in STAGES)
