"""A lab calibration session: one folder, resumable stages, content-hash manifests.

Session folder layout (`rigcal session init` writes session.yaml and target.yaml;
`rigcal render` writes the same layout for a synthetic session)::

  SESSION/
    session.yaml            format rigcal-session v1: target (spec file), cameras
                            (name, model, image_size), and where the images are:
                            image_folders (one per camera, relative to SESSION or
                            absolute) or the render's pattern images/cam{camera}/...;
                            optional observations (observations.json: a detector
                            stand-in written by rigcal render)
    target.yaml             the target spec (rigcal-target v1; see targets/spec.py)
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
    manifests/<stage>.json  rigcal-stage v1: the stage's inputs' SHA-256, its
                            options, the rigcal version and its outputs' SHA-256

Stages run in this order: detect → perview → INITIAL → LM → SLM → evaluate →
report → export.  A stage is up to date when its manifest exists and its inputs'
hashes, options and the rigcal version are those recorded and its outputs are
intact (their hashes too); otherwise it reruns.  Every output is written
atomically and the manifest last, so an interrupted run (SIGINT, SIGTERM, kill -9)
leaves each stage either finished or to be redone; detection keeps every image it
finished (its per-image cache is by content hash).  One run at a time holds
SESSION/.lock.
"""
from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import math
import os
import signal
import sys
import time
from pathlib import Path
from typing import Callable, Iterator, NamedTuple, Sequence

import numpy as np
import yaml

import rigcal
from rigcal.errors import FileFormatError, InputError
from rigcal.fileio import atomic_write_json, atomic_write_text, read_json, read_yaml
from rigcal.app.distributed import Execution, run_tasks
from rigcal.rig import sources
from rigcal.rig.observations import RigObservations
from rigcal.targets.specs.loader import load_spec

SESSION_FORMAT, MANIFEST_FORMAT, VIEWS_FORMAT = "rigcal-session", "rigcal-stage", "rigcal-views"
OBSERVATIONS_FORMAT = "rigcal-observations"
FORMAT_VERSION = 1
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
SOURCES = ("auto", "detections", "observations")


# ------------------------------------------------------------------ config --

#: Most target positions a session may have (num_positions; `rigcal render --positions`):
#: the observations are a dense (C, M, P, 2) array, and more is a typo.
MAX_POSITIONS = 100_000

#: Largest image side (px) a session camera may declare: a larger one is a typo, and the
#: detectors and the renderer would allocate images of that size.
MAX_IMAGE_SIDE_PX = 1 << 16


@dataclasses.dataclass(frozen=True)
class SessionCamera:
    """One camera of the session: name, model, image_size (w, h) px, image_folder."""

    name: str
    model: str
    image_size: tuple[int, int]
    image_folder: Path | None


@dataclasses.dataclass(frozen=True)
class SessionConfig:
    """session.yaml, resolved against the session folder.

    folder         the session folder
    target_file    the target spec file
    cameras        (C,) SessionCamera
    observations   observations.json of a synthetic session, else None
    num_positions  M, the target positions observations.json's views index (given with
                   observations), else None
    """

    folder: Path
    target_file: Path
    cameras: tuple[SessionCamera, ...]
    observations: Path | None
    num_positions: int | None = None

    @property
    def has_images(self) -> bool:
        return any(c.image_folder is not None for c in self.cameras)


class _Fields:
    """Typed access to a parsed session file (session.yaml, observations.json, views.json,
    a manifest): every error is a FileFormatError naming the file and the field."""

    def __init__(self, source: Path):
        self.source = str(source)

    def fail(self, field: str, message: str):
        raise FileFormatError(message, source=self.source, field=field)

    def get(self, mapping: dict, key: str, field: str, kind: type | tuple[type, ...],
            default=...):
        """mapping[key], which must be of `kind` (bool is not an int); `default` when it
        is absent and a default is given."""
        if key not in mapping:
            if default is not ...:
                return default
            self.fail(field, "is missing")
        value = mapping[key]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        if (isinstance(value, bool) and bool not in kinds) or not isinstance(value, kinds):
            names = " or ".join(_KIND_NAMES.get(k, k.__name__) for k in kinds)
            self.fail(field, f"must be {names}, got {value!r}"[:200])
        return value

    def mapping(self, value, field: str) -> dict:
        if not isinstance(value, dict):
            self.fail(field, f"must be a mapping, got {type(value).__name__}")
        return value

    def header(self, document, expected_format: str) -> dict:
        """The top-level mapping of a `expected_format` file of FORMAT_VERSION: format
        first, then version (a file of another version is refused, not half-understood)."""
        if not isinstance(document, dict) or document.get("format") != expected_format:
            self.fail("format", f"must be a {expected_format!r} file")
        version = self.get(document, "version", "version", int)
        if version != FORMAT_VERSION:
            self.fail("version", f"unsupported version {version} (this rigcal reads version "
                      f"{FORMAT_VERSION})")
        return document

    def index(self, mapping: dict, key: str, field: str, count: int, what: str) -> int:
        """An integer in [0, count): the index of one of `count` `what`s."""
        value = self.get(mapping, key, field, int)
        if not 0 <= value < count:
            self.fail(field, f"{what} {value} does not exist (there are {count}: 0..{count - 1})")
        return value

    def numbers(self, value, field: str, shape: tuple[int, ...]) -> np.ndarray:
        """`value` as a finite float array of exactly `shape`."""
        try:
            array = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            self.fail(field, f"must be numbers of shape {shape}")
        if array.shape != shape:
            self.fail(field, f"must have shape {shape}, got {array.shape}")
        if not np.all(np.isfinite(array)):
            self.fail(field, "must be finite numbers")
        return array


_KIND_NAMES = {str: "a string", int: "an integer", float: "a number", list: "a list",
               dict: "a mapping", bool: "true/false", type(None): "null"}


def _image_folders(fields: _Fields, document: dict, folder: Path,
                   count: int) -> list[Path | None]:
    """Per camera: image_folders[c], else the parent of the render's images pattern
    (`images`, e.g. images/cam{camera}/pos{position:03d}.png), else None."""
    if "image_folders" in document:
        folders = fields.get(document, "image_folders", "image_folders", list)
        if len(folders) != count:
            fields.fail("image_folders", f"has {len(folders)} entries for {count} cameras")
        for c, name in enumerate(folders):
            if not isinstance(name, str) or not name:
                fields.fail(f"image_folders[{c}]", f"must be a folder name, got {name!r}")
        return [folder / f for f in folders]
    pattern = fields.get(document, "images", "images", (str, type(None)), None)
    if not pattern:
        return [None] * count
    try:
        return [(folder / pattern.format(camera=c, position=0)).parent for c in range(count)]
    except (KeyError, IndexError, ValueError) as exc:
        fields.fail("images", f"must be a path pattern with {{camera}} and {{position}}, "
                    f"got {pattern!r} ({exc})")


def _read_camera(fields: _Fields, entry, where: str, image_folder: Path | None
                 ) -> SessionCamera:
    """cameras[c] of session.yaml: name (a folder name: detections/<name>/), model (a
    registered model), image_size [w, h] px."""
    from rigcal.calib.models import model_info
    entry = fields.mapping(entry, where)
    name = fields.get(entry, "name", f"{where}.name", str)
    if not name or "/" in name or "\\" in name or name in (".", ".."):
        fields.fail(f"{where}.name", f"must be a file name (detections/<name>/), got {name!r}")
    model = fields.get(entry, "model", f"{where}.model", str)
    try:
        model_info(model)
    except InputError as exc:
        fields.fail(f"{where}.model", exc.message)
    size = fields.get(entry, "image_size", f"{where}.image_size", list)
    if not (len(size) == 2 and all(isinstance(v, int) and not isinstance(v, bool)
                                   and 0 < v <= MAX_IMAGE_SIDE_PX for v in size)):
        fields.fail(f"{where}.image_size", f"must be [width, height] in px (integers in "
                    f"1..{MAX_IMAGE_SIDE_PX}), got {size!r}")
    return SessionCamera(name, model, (size[0], size[1]), image_folder)


def _read_cameras(fields: _Fields, document: dict, folder: Path) -> tuple[SessionCamera, ...]:
    entries = fields.get(document, "cameras", "cameras", list)
    if not entries:
        fields.fail("cameras", "names no camera")
    folders = _image_folders(fields, document, folder, len(entries))
    cameras = tuple(_read_camera(fields, entry, f"cameras[{c}]", image_folder)
                    for c, (entry, image_folder) in enumerate(zip(entries, folders)))
    names = [c.name for c in cameras]
    for c, name in enumerate(names):
        if name in names[:c]:
            fields.fail(f"cameras[{c}].name", f"{name!r} is also cameras[{names.index(name)}]"
                        "'s name: camera names must differ")
    return cameras


def read_session(folder: str | Path) -> SessionConfig:
    """SessionConfig of `folder`/session.yaml (errors name the file and field).

    A session of another format version is refused; `observations` (a file name in the
    folder) comes with `num_positions` >= 1, the positions its views index."""
    folder = Path(folder)
    source = folder / "session.yaml"
    if not source.is_file():
        raise InputError("not a session folder (it has no session.yaml); create one with "
                         "`rigcal session init`", source=str(folder))
    fields = _Fields(source)
    document = fields.header(read_yaml(source, what="session file"), SESSION_FORMAT)
    target = fields.get(document, "target", "target", str)
    cameras = _read_cameras(fields, document, folder)
    observations = fields.get(document, "observations", "observations", (str, type(None)),
                              None)
    num_positions = fields.get(document, "num_positions", "num_positions",
                               (int, type(None)), None)
    if num_positions is not None and not 1 <= num_positions <= MAX_POSITIONS:
        fields.fail("num_positions", f"must be in 1..{MAX_POSITIONS}, got {num_positions}")
    if observations and num_positions is None:
        fields.fail("num_positions", "is missing: it says how many target positions the "
                    "views of `observations` index")
    return SessionConfig(folder, folder / target, cameras,
                         folder / observations if observations else None, num_positions)


def read_observations(config: SessionConfig, point_ids: np.ndarray) -> np.ndarray:
    """The pixels (C, M, P, 2) of config.observations (rigcal-observations v1, written by
    `rigcal render`), NaN where a camera did not see a point; C cameras and M =
    num_positions of session.yaml, P = len(point_ids), the target's ids in points() order.

    Each view names a camera and a position in range, at most once, and lists point ids
    the target has (each once) with one finite [x, y] per id; anything else is a
    FileFormatError naming the file and the view's field."""
    path = config.observations
    if path is None or not path.is_file():
        raise InputError("the session has no observations file (only rigcal render writes "
                         "one); use --source detections", source=str(config.folder))
    fields = _Fields(path)
    document = fields.header(read_json(path, what="observations file"), OBSERVATIONS_FORMAT)
    index_of = {int(i): k for k, i in enumerate(point_ids)}
    num_cameras, num_positions = len(config.cameras), config.num_positions
    pixels = np.full((num_cameras, num_positions, len(index_of), 2), np.nan)
    first_view: dict[tuple[int, int], int] = {}
    for k, view in enumerate(fields.get(document, "views", "views", list)):
        where = f"views[{k}]"
        view = fields.mapping(view, where)
        camera = fields.index(view, "camera", f"{where}.camera", num_cameras, "camera")
        position = fields.index(view, "position", f"{where}.position", num_positions,
                                "position")
        if (camera, position) in first_view:
            fields.fail(where, f"camera {camera} at position {position} is also "
                        f"views[{first_view[camera, position]}]: one view per pair")
        first_view[camera, position] = k
        rows = _view_rows(fields, view, where, index_of)
        pixels[camera, position, rows] = fields.numbers(
            fields.get(view, "pixels", f"{where}.pixels", list), f"{where}.pixels",
            (len(rows), 2))
    return pixels


def _view_rows(fields: _Fields, view: dict, where: str, index_of: dict[int, int]) -> list[int]:
    """The target rows (points() order) of a view's point_ids; each id must be one of the
    target's, and listed once."""
    ids = fields.get(view, "point_ids", f"{where}.point_ids", list)
    rows = []
    for n, point_id in enumerate(ids):
        field = f"{where}.point_ids[{n}]"
        if isinstance(point_id, bool) or not isinstance(point_id, int):
            fields.fail(field, f"must be an integer point id, got {point_id!r}"[:200])
        if point_id not in index_of:
            fields.fail(field, f"point id {point_id} is not a point of the session's target "
                        f"({len(index_of)} points)")
        rows.append(index_of[point_id])
    if len(set(rows)) != len(rows):
        repeated = next(i for n, i in enumerate(ids) if i in ids[:n])
        fields.fail(f"{where}.point_ids", f"lists point id {repeated} twice")
    return rows


def from_session(folder: str | Path, *, models: Sequence[str] | None = None) -> RigObservations:
    """A `rigcal render` session: its target spec, cameras and observations.json."""
    return from_session_config(read_session(folder), models=models)


def from_session_config(config: SessionConfig, *,
                        models: Sequence[str] | None = None) -> RigObservations:
    """The observations of a session already read (read_session): its target
    spec and observations.json (read_observations checks every view)."""
    if config.observations is None:
        raise InputError("the session has no observations file (only `rigcal render` writes "
                         "one); a session of images is calibrated by `rigcal session run`",
                         source=str(config.folder / "session.yaml"))
    spec = load_spec(config.target_file)
    pixels = read_observations(config, spec.point_ids())
    cameras = config.cameras
    return RigObservations(spec.points(), pixels,
                           tuple(sources.camera_models(len(cameras), models,
                                                     [c.model for c in cameras])),
                           tuple(c.image_size for c in cameras), tuple(c.name for c in cameras),
                           # observations.json holds images of the disk centres, not
                           # ellipse centres: there is no bias to remove (circles=None).
                           tuple(f"pos{j:03d}" for j in range(config.num_positions)),
                           view_sources=((str(config.observations),) * config.num_positions,)
                           * len(cameras))


def _first_image_size(folder: Path) -> tuple[int, int]:
    from rigcal.targets.images import read_image
    for path in _images_in(folder):
        try:
            image = read_image(path, grey=False)
        except InputError:
            continue
        return image.shape[1], image.shape[0]
    raise InputError("holds no image OpenCV can read", source=str(folder))


def _images_in(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def init_session(folder: str | Path, *, images: str | Path, target: str,
                 models: Sequence[str]) -> SessionConfig:
    """Writes `folder`/session.yaml and target.yaml for a folder of images.

    images  a folder with one subfolder of images per camera (sorted by name)
    target  a target spec file or built-in name (copied to target.yaml, in metres)
    models  one model for every camera, or one per camera
    """
    from rigcal.calib.models import model_info
    from rigcal.targets.specs.loader import format_spec, resolve_spec
    folder, images = Path(folder), Path(images)
    if not images.is_dir():
        raise InputError("is not a folder of camera folders", source=str(images))
    camera_folders = sorted(p for p in images.iterdir() if p.is_dir() and _images_in(p))
    if not camera_folders:
        raise InputError("has no subfolder with images (one per camera)", source=str(images))
    models = list(models) * len(camera_folders) if len(models) == 1 else list(models)
    if len(models) != len(camera_folders):
        raise InputError(f"give one model or one per camera ({len(camera_folders)}: "
                         f"{', '.join(p.name for p in camera_folders)})", source="--models")
    for model in models:
        model_info(model)
    spec = resolve_spec(target)
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_text(folder / "target.yaml", format_spec(spec))
    relative = [_relative_or_absolute(p, folder) for p in camera_folders]
    document = {"format": SESSION_FORMAT, "version": FORMAT_VERSION, "target": "target.yaml",
                "cameras": [{"name": p.name, "model": m, "image_size": list(_first_image_size(p))}
                            for p, m in zip(camera_folders, models)],
                "image_folders": relative}
    atomic_write_text(folder / "session.yaml", yaml.safe_dump(document, sort_keys=False))
    return read_session(folder)


def _relative_or_absolute(path: Path, base: Path) -> str:
    try:
        return str(path.resolve().relative_to(base.resolve()))
    except ValueError:
        return str(path.resolve())


# --------------------------------------------------------------- manifests --

def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _hashes(paths: Sequence[Path], base: Path) -> dict[str, str]:
    """{path relative to base (or absolute): sha256} of the existing files."""
    return {_relative_or_absolute(p, base): sha256_of(p) for p in sorted(set(paths))
            if p.is_file()}


class StageState(NamedTuple):
    """name; state "done" | "to run" | "skipped"; why (a sentence)."""

    name: str
    state: str
    why: str


def _manifest_path(config: SessionConfig, stage: str) -> Path:
    return config.folder / "manifests" / f"{stage}.json"


def _read_manifest(path: Path) -> dict | None:
    """The rigcal-stage manifest at `path` (inputs and outputs {file: sha256}, options a
    mapping, rigcal_version a string), None when there is none; FileFormatError naming
    the file and field when it is not such a file."""
    if not path.is_file():
        return None
    fields = _Fields(path)
    document = fields.header(read_json(path, what="stage manifest"), MANIFEST_FORMAT)
    fields.get(document, "rigcal_version", "rigcal_version", str)
    fields.get(document, "options", "options", dict)
    for key in ("inputs", "outputs"):
        for name, digest in fields.get(document, key, key, dict).items():
            if not isinstance(digest, str):
                fields.fail(f"{key}.{name}", f"must be a SHA-256 string, got {digest!r}"[:200])
    return document


def _staleness(manifest: dict | None, inputs: dict, options: dict, base: Path) -> str | None:
    """Why a stage must rerun, or None when it is up to date."""
    if manifest is None:
        return "never finished"
    if manifest.get("rigcal_version") != rigcal.__version__:
        return f"made by rigcal {manifest.get('rigcal_version')}, this is {rigcal.__version__}"
    if manifest.get("options") != options:
        return "its options changed"
    if manifest.get("inputs") != inputs:
        changed = sorted(set(inputs.items()) ^ set(manifest.get("inputs", {}).items()))
        return f"input {changed[0][0]} changed" + (f" (+{len(changed) - 1} more)"
                                                   if len(changed) > 1 else "")
    for name, digest in manifest.get("outputs", {}).items():
        path = Path(name) if Path(name).is_absolute() else base / name
        if not path.is_file() or sha256_of(path) != digest:
            return f"output {name} is missing or was modified"
    return None


# ------------------------------------------------------------------- stages --

@dataclasses.dataclass(frozen=True)
class RunOptions:
    """Options of `rigcal session run`.

    source             "auto" (detections when the session has images, else
                       observations.json) | "detections" | "observations"
    execution          where detection and per-view tasks run (jobs / Dask)
    held_out_fraction, max_positions, split_seed   the evaluation (rig.evaluate)
    progress           progress bars on stderr
    stop_after         run up to this stage only (None: all)
    """

    source: str = "auto"
    execution: Execution = Execution()
    held_out_fraction: float = 0.4
    max_positions: int = 3
    split_seed: int = 0
    progress: bool = True
    stop_after: str | None = None

    def __post_init__(self):
        if self.source not in SOURCES:
            raise InputError(f"must be one of {', '.join(SOURCES)}, got {self.source!r}",
                             source="--source")
        if self.stop_after is not None and self.stop_after not in STAGE_NAMES:
            raise InputError(f"must be one of {', '.join(STAGE_NAMES)}, got "
                             f"{self.stop_after!r}", source="--until")


class Context:
    """One run over a session: its config and options, and what the stages share."""

    def __init__(self, config: SessionConfig, options: RunOptions,
                 say: Callable[[str], None]):
        self.config, self.options, self.say = config, options, say
        self._data: RigObservations | None = None
        self._initial = None
        self.evaluation = None

    @property
    def source(self) -> str:
        if self.options.source != "auto":
            return self.options.source
        return "detections" if self.config.has_images else "observations"

    @property
    def models(self) -> tuple[str, ...]:
        return tuple(c.model for c in self.config.cameras)

    def progress(self, label: str) -> Callable[[int, int], None]:
        return ProgressBar(label) if self.options.progress else (lambda done, total: None)

    def data(self) -> RigObservations:
        """The observations the calibration stages use (loaded once per run)."""
        if self._data is None:
            self._data = _load_observations(self)
        return self._data

    def initial(self):
        if self._initial is None:
            from rigcal.rig.calibrate import RigOptions
            self._initial = initial_from_views(self.data(), read_views(self),
                                               RigOptions(method="INITIAL"))
        return self._initial


class ProgressBar:
    """progress(done, total) → a bar on stderr (redrawn on a terminal, else at the end)."""

    WIDTH = 30

    def __init__(self, label: str, stream=None):
        self.label, self.stream = label, stream or sys.stderr

    def __call__(self, done: int, total: int) -> None:
        tty = self.stream.isatty()
        if not tty and done != total:
            return
        filled = self.WIDTH * done // max(total, 1)
        self.stream.write(f"{chr(13) if tty else ''}  {self.label} [{'#' * filled}"
                          f"{'.' * (self.WIDTH - filled)}] {done}/{total}")
        if done == total:
            self.stream.write("\n")
        self.stream.flush()


def detection_folder(config: SessionConfig, camera: SessionCamera) -> Path:
    return config.folder / "detections" / camera.name


def _camera_images(config: SessionConfig) -> tuple[dict[str, list[Path]], list[str]]:
    """({camera name: images}, messages about camera folders that are missing/empty)."""
    images, problems = {}, []
    for camera in config.cameras:
        folder = camera.image_folder
        if folder is None or not folder.is_dir():
            problems.append(f"camera {camera.name!r}: no image folder {folder}")
            continue
        found = _images_in(folder)
        if not found:
            problems.append(f"camera {camera.name!r}: no images in {folder}")
            continue
        images[camera.name] = found
    return images, problems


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

class DetectTask(NamedTuple):
    """One image to detect: image path, the target spec."""

    image: Path
    spec: object


class DetectOutcome(NamedTuple):
    """What a worker found: image size (w, h) and points, or why it could not."""

    image: Path
    image_size: tuple[int, int] | None
    points: object | None
    problem: str | None


def detect_task(task: DetectTask) -> DetectOutcome:
    """Runs on a worker: reads one image and detects the target in it."""
    from rigcal.targets import detections as det
    from rigcal.targets.images import read_image
    try:
        image = read_image(task.image, grey=False)
    except InputError as exc:   # one bad image does not stop the others
        return DetectOutcome(task.image, None, None, exc.message)
    points = det.detector_for(task.spec).detect(image, task.spec)
    return DetectOutcome(task.image, (image.shape[1], image.shape[0]), points, None)


def _detect_one_camera(ctx: Context, camera: SessionCamera, images: list[Path], spec
                       ) -> tuple[list[Path], list[str], int]:
    """Detects the camera's new images (cached ones by hash); returns (files, problems,
    number of images with points).  Stale detection files of replaced images go."""
    from rigcal.targets import detections as det
    entry = det.detector_for(spec)
    info = det.DetectorInfo(entry.name, entry.version, entry.options(spec))
    target = det.target_info(spec)
    out = detection_folder(ctx.config, camera)
    wanted, todo, sha_of = {}, [], {}
    for image in images:
        sha = sha_of[image] = det.sha256_of_file(image)
        path = out / f"{image.stem}.{sha[:8]}.json"
        wanted[path] = sha
        if not _cached_detection(path, sha, target, info):
            todo.append(DetectTask(image, spec))
    outcomes = run_tasks(detect_task, todo, execution=ctx.options.execution,
                         progress=ctx.progress(f"detect {camera.name}"))
    problems = []
    for outcome in outcomes:
        sha = sha_of[outcome.image]
        if outcome.problem:
            problems.append(f"{outcome.image}: {outcome.problem} (skipped; the other images "
                            f"are used)")
            wanted.pop(out / f"{outcome.image.stem}.{sha[:8]}.json", None)
            continue
        det.write_detections(out / f"{outcome.image.stem}.{sha[:8]}.json",
                             det.Detections(str(outcome.image), sha, outcome.image_size,
                                            target, info, outcome.points))
    for stale in set(out.glob("*.json")) - set(wanted):
        stale.unlink()
    found = sum(len(det.read_detections(p).points) > 0 for p in wanted)
    return sorted(wanted), problems, found


def _cached_detection(path: Path, sha: str, target, info) -> bool:
    from rigcal.targets import detections as det
    if not path.is_file():
        return False
    try:
        old = det.read_detections(path)
    except InputError:
        return False
    return old.image_sha256 == sha and old.target == target and old.detector == info


def _detect_inputs(ctx: Context) -> list[Path]:
    images, _ = _camera_images(ctx.config)
    return [p for found in images.values() for p in found] + [ctx.config.target_file]


def _detect_options(ctx: Context) -> dict:
    return {"cameras": [c.name for c in ctx.config.cameras]}


def _run_detect(ctx: Context) -> list[Path]:
    from rigcal.targets.specs.loader import load_spec
    spec = load_spec(ctx.config.target_file)
    images, missing_folders = _camera_images(ctx.config)
    outputs, unreadable, empty = [], [], []
    for camera in ctx.config.cameras:
        if camera.name not in images:
            continue
        files, bad, found = _detect_one_camera(ctx, camera, images[camera.name], spec)
        outputs += files
        unreadable += bad
        if found == 0:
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


# ---- per view

class ViewTask(NamedTuple):
    """One per-view calibration task: camera c at positions (one position for a 3-D
    target; all of the camera's usable positions for a planar one, Zhang needing
    several).  points (P, 3), pixels (V, P, 2)."""

    camera: int
    positions: tuple[int, ...]
    points: np.ndarray
    pixels: np.ndarray
    model: str
    image_size: tuple[int, int]
    planar: bool


def view_task(task: ViewTask) -> list:
    """Runs on a worker: the ViewCalibration(s) of one task (rig.calibrate's functions)."""
    from rigcal.rig.calibrate import ViewCalibration, calibrate_camera_planar, calibrate_view
    if task.planar:
        params, R, t, rms = calibrate_camera_planar(task.points, task.pixels, model=task.model)
        return [ViewCalibration(task.camera, j, params, R[k], t[k], float(rms[k]))
                for k, j in enumerate(task.positions)]
    params, R, t, rms = calibrate_view(task.points, task.pixels[0], model=task.model,
                                       image_size=task.image_size)
    return [ViewCalibration(task.camera, task.positions[0], params, R, t, rms)]


def view_tasks(data: RigObservations) -> tuple[list[ViewTask], list[str]]:
    """The per-view tasks in rig.calibrate's order, and the views that cannot be
    calibrated alone (too few points, one plane only), by name, for the warning."""
    from rigcal.rig import calibrate as cal
    tasks, skipped = [], []
    if data.planar:
        for c in range(data.num_cameras):
            positions = tuple(int(j) for j in np.flatnonzero(data.usable_views[c]))
            if len(positions) < cal.MIN_PLANAR_VIEWS:
                raise InputError(f"camera {data.camera_names[c]!r} sees the planar target at "
                                 f"{len(positions)} position(s); a planar target needs "
                                 f"{cal.MIN_PLANAR_VIEWS}", source="observations")
            tasks.append(ViewTask(c, positions, data.target_points,
                                  data.pixels[c, list(positions)], data.models[c],
                                  data.image_sizes[c], True))
        return tasks, skipped
    usable, skipped = cal.views_calibrated_alone(data)
    tasks = [ViewTask(c, (j,), data.target_points, data.pixels[c, j][None], data.models[c],
                      data.image_sizes[c], False) for c, j in usable]
    return tasks, skipped


def _views_path(config: SessionConfig) -> Path:
    return config.folder / "results" / "perview" / "views.json"


def _run_perview(ctx: Context) -> list[Path]:
    data = ctx.data()
    ctx.say(f"calibrating from {ctx.source}: {data.num_cameras} cameras, "
            f"{data.num_positions} positions, {int(data.seen.sum())} observations")
    tasks, skipped = view_tasks(data)
    results = run_tasks(view_task, tasks, execution=ctx.options.execution,
                        progress=ctx.progress("per-view calibration"))
    views = [v for result in results for v in result]
    from rigcal.rig.calibrate import skipped_views_warning
    warnings = skipped_views_warning(skipped)
    for warning in warnings:
        ctx.say(f"warning: {warning}")
    path = _views_path(ctx.config)
    atomic_write_json(path, views_document(data, views, warnings))
    return [path]


def views_document(data: RigObservations, views: Sequence, warnings: Sequence[str]) -> dict:
    """results/perview/views.json (floats written exactly: JSON uses repr)."""
    return {"format": VIEWS_FORMAT, "version": FORMAT_VERSION, "warnings": list(warnings),
            "views": [{"camera": data.camera_names[v.camera],
                       "position": data.position_names[v.position],
                       "params": np.asarray(v.params).tolist(),
                       "R_cam_from_target": np.asarray(v.R_cam_from_target).tolist(),
                       "t_cam_from_target": np.asarray(v.t_cam_from_target).tolist(),
                       "rms_px": float(v.rms_px)} for v in views]}


class PerViewResults(NamedTuple):
    """views.json read back: ViewCalibration list and the warnings."""

    views: list
    warnings: tuple[str, ...]


def read_views(ctx: Context) -> PerViewResults:
    """results/perview/views.json (rigcal-views v1) of this session's observations; a
    view names a camera and a position of them, params of the camera's model and a
    finite pose (FileFormatError naming the file and field otherwise)."""
    path, data = _views_path(ctx.config), ctx.data()
    fields = _Fields(path)
    document = fields.header(read_json(path, what="per-view results file"), VIEWS_FORMAT)
    cameras = {n: c for c, n in enumerate(data.camera_names)}
    positions = {n: j for j, n in enumerate(data.position_names)}
    views = [_read_view(fields, view, f"views[{k}]", data, cameras, positions)
             for k, view in enumerate(fields.get(document, "views", "views", list))]
    warnings = fields.get(document, "warnings", "warnings", list, [])
    if not all(isinstance(w, str) for w in warnings):
        fields.fail("warnings", "must be a list of strings")
    return PerViewResults(views, tuple(warnings))


def _read_view(fields: _Fields, view, where: str, data: RigObservations,
               cameras: dict[str, int], positions: dict[str, int]):
    """One ViewCalibration of views.json: camera and position by name, params (N,) of the
    camera's model, R (3, 3) a rotation, t (3,), rms_px >= 0."""
    from rigcal.calib.models import model_info
    from rigcal.calib.poses import is_rotation
    from rigcal.rig.calibrate import ViewCalibration
    view = fields.mapping(view, where)
    indices = []
    for key, by_name in (("camera", cameras), ("position", positions)):
        name = fields.get(view, key, f"{where}.{key}", str)
        if name not in by_name:
            fields.fail(f"{where}.{key}", f"{name!r} is not a {key} of the session's "
                        "observations; rerun the session")
        indices.append(by_name[name])
    camera, position = indices
    params = fields.numbers(fields.get(view, "params", f"{where}.params", list),
                            f"{where}.params", (model_info(data.models[camera]).num_params,))
    R = fields.numbers(fields.get(view, "R_cam_from_target", f"{where}.R_cam_from_target",
                                  list), f"{where}.R_cam_from_target", (3, 3))
    if not is_rotation(R, tolerance=1e-6):
        fields.fail(f"{where}.R_cam_from_target", "is not a rotation matrix")
    t = fields.numbers(fields.get(view, "t_cam_from_target", f"{where}.t_cam_from_target",
                                  list), f"{where}.t_cam_from_target", (3,))
    rms = fields.get(view, "rms_px", f"{where}.rms_px", (int, float))
    if not (math.isfinite(rms) and rms >= 0):
        fields.fail(f"{where}.rms_px", f"must be a finite number >= 0, got {rms!r}")
    return ViewCalibration(camera, position, params, R, t, float(rms))


def initial_from_views(data: RigObservations, per_view: PerViewResults, options):
    """INITIAL (Personnaz §3.2) from per-view calibrations already made: what
    rig.calibrate.initial computes after its per-view step (means §3.2.1, Pennec mean
    rotation eq. 9, motion by triangulation + absolute orientation §3.2.2).
    tests/test_session.py checks it equals rig.calibrate.initial on the same data."""
    from rigcal.rig import calibrate as cal
    return cal.initial_from_views(data, per_view.views, options, warnings=per_view.warnings)


# ---- INITIAL, LM, SLM

def _method_folder(config: SessionConfig, method: str) -> Path:
    return config.folder / "results" / method


def _write_calibration(ctx: Context, result) -> list[Path]:
    from rigcal.calib.camera import write_rig
    from rigcal.app.commands.rig import calibration_document
    folder = _method_folder(ctx.config, result.method)
    write_rig(folder / "rig.json", result.rig)
    atomic_write_json(folder / f"calibration-{result.method}.json", calibration_document(result))
    ctx.say(f"{result.method}: RMS {result.rms_px:.4f} px over {result.num_observations} "
            f"observations")
    return [folder / "rig.json", folder / f"calibration-{result.method}.json"]


def _run_initial(ctx: Context) -> list[Path]:
    return _write_calibration(ctx, ctx.initial())


def _refiner(vary_motion: bool) -> Callable[[Context], list[Path]]:
    def run(ctx: Context) -> list[Path]:
        from rigcal.rig.calibrate import RigOptions, refine
        method = "SLM" if vary_motion else "LM"
        result = refine(ctx.data(), ctx.initial(), vary_motion=vary_motion,
                        options=RigOptions(method=method))
        return _write_calibration(ctx, result)
    return run


def _calibration_inputs(ctx: Context) -> list[Path]:
    return _source_inputs(ctx) + [_views_path(ctx.config)]


def _calibration_options(ctx: Context) -> dict:
    return {"source": ctx.source, "models": list(ctx.models)}


# ---- evaluate, report, export

def _evaluation_options(ctx: Context) -> dict:
    o = ctx.options
    return {**_calibration_options(ctx), "held_out_fraction": o.held_out_fraction,
            "max_positions": o.max_positions, "seed": o.split_seed}


def _evaluation(ctx: Context):
    """rig.evaluate's protocol on the session's observations (once per run)."""
    if ctx.evaluation is None:
        from rigcal.rig.calibrate import RigOptions
        from rigcal.rig.evaluate import EvaluationOptions, evaluate, split_positions
        data, o = ctx.data(), ctx.options
        split = split_positions(data.num_positions, held_out_fraction=o.held_out_fraction,
                                seed=o.split_seed)
        options = EvaluationOptions(max_positions=o.max_positions,
                                    rig_options=RigOptions(compute_covariance=False))
        ctx.evaluation = evaluate(data, split, options,
                                  progress=lambda m: ctx.say(f"evaluating, {m}"))
    return ctx.evaluation


def _run_evaluate(ctx: Context) -> list[Path]:
    from rigcal.rig.evaluate import evaluation_document, markdown_tables
    evaluation = _evaluation(ctx)
    out = ctx.config.folder / "results" / "evaluation.json"
    atomic_write_json(out, evaluation_document(evaluation, source=str(ctx.config.folder)))
    atomic_write_text(out.with_suffix(".md"), markdown_tables(evaluation))
    return [out, out.with_suffix(".md")]


def _report_folder(config: SessionConfig) -> Path:
    return config.folder / "report"


def _run_report(ctx: Context) -> list[Path]:
    from rigcal.app.report import build_report, write_report
    report = build_report(ctx.data(), _evaluation(ctx), source=str(ctx.config.folder))
    folder = _report_folder(ctx.config)
    write_report(report, folder)
    ctx.say(f"report: {folder / 'index.html'}")
    return sorted(p for p in folder.rglob("*") if p.is_file())


def _export_folder(config: SessionConfig) -> Path:
    return config.folder / "export"


def _run_export(ctx: Context) -> list[Path]:
    from rigcal.calib.camera import read_rig
    from rigcal.rig.export import export_rig
    rig = read_rig(_method_folder(ctx.config, "SLM") / "rig.json")
    reports = export_rig(rig, _export_folder(ctx.config))
    ctx.say(f"exported {len(reports)} camera file(s) to {_export_folder(ctx.config)}")
    return sorted(p for p in _export_folder(ctx.config).rglob("*") if p.is_file()
                  and not p.name.startswith("."))


def _needs_images(ctx: Context) -> str | None:
    if ctx.config.has_images:
        return None
    return "the session has no images (calibrating from its observations file)"


def _needs_module(module: str, what: str) -> Callable[[Context], str | None]:
    def skip(ctx: Context) -> str | None:
        import importlib.util
        if importlib.util.find_spec(module) is None:
            return f"{module} ({what}) is not available in this rigcal yet"
        return None
    return skip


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


STAGES: tuple[Stage, ...] = (
    Stage("detect", "target points in every image (cached per image by content hash)",
          _detect_inputs, _detect_options, _run_detect, _needs_images),
    Stage("perview", "every camera calibrated alone at every position (Personnaz §3.2.1)",
          lambda ctx: _source_inputs(ctx), _calibration_options, _run_perview),
    Stage("INITIAL", "means, Pennec mean rotation, motion by triangulation (§3.2)",
          _calibration_inputs, _calibration_options, _run_initial),
    Stage("LM", "rig refined, motion fixed (§3.3)", _calibration_inputs,
          _calibration_options, _refiner(False)),
    Stage("SLM", "rig and motion refined jointly, sparse (§3.3)", _calibration_inputs,
          _calibration_options, _refiner(True)),
    Stage("evaluate", "held-out reconstruction accuracy of ONE/INITIAL/LM/SLM (§4.2)",
          lambda ctx: _source_inputs(ctx), _evaluation_options, _run_evaluate,
          _needs_module("rigcal.rig.evaluate", "issue 7")),
    Stage("report", "HTML report", lambda ctx: _source_inputs(ctx), _evaluation_options,
          _run_report, _needs_module("rigcal.app.report", "issue 7")),
    Stage("export", "mrcal, OpenCV, CamCal, Kalibr files of the SLM rig",
          lambda ctx: [_method_folder(ctx.config, "SLM") / "rig.json"],
          lambda ctx: {}, _run_export),
)
STAGE_NAMES = tuple(s.name for s in STAGES)


# --------------------------------------------------------------------- run --

class StageOutcome(NamedTuple):
    """name; state "ran" | "up to date" | "skipped"; detail."""

    name: str
    state: str
    detail: str


def stage_status(ctx: Context, stage: Stage) -> StageState:
    """Whether `stage` is up to date, without running anything."""
    base = ctx.config.folder
    skip = stage.skip(ctx)
    if skip:
        return StageState(stage.name, "skipped", skip)
    try:
        inputs = _hashes(stage.inputs(ctx), base)
    except InputError as exc:
        return StageState(stage.name, "to run", str(exc))
    try:
        manifest = _read_manifest(_manifest_path(ctx.config, stage.name))
    except InputError as exc:
        # A manifest only vouches for finished work: a damaged one means redo the stage.
        return StageState(stage.name, "to run", f"its manifest is unreadable ({exc})")
    why = _staleness(manifest, inputs, stage.options(ctx), base)
    return StageState(stage.name, "to run" if why else "done", why or "up to date")


def _run_stage(ctx: Context, stage: Stage) -> StageOutcome:
    base = ctx.config.folder
    state = stage_status(ctx, stage)
    if state.state == "done":
        ctx.say(f"== {stage.name}: up to date")
        return StageOutcome(stage.name, "up to date", "inputs unchanged")
    if state.state == "skipped":
        ctx.say(f"== {stage.name}: skipped: {state.why}")
        return StageOutcome(stage.name, "skipped", state.why)
    ctx.say(f"== {stage.name}: {stage.summary} ({state.why})")
    outputs = stage.run(ctx)
    # Inputs hashed again after the run: detection writes the inputs of later stages,
    # and what the manifest vouches for must be what the stage actually read.
    manifest = {"format": MANIFEST_FORMAT, "version": FORMAT_VERSION, "stage": stage.name,
                "rigcal_version": rigcal.__version__, "options": stage.options(ctx),
                "inputs": _hashes(stage.inputs(ctx), base), "outputs": _hashes(outputs, base)}
    atomic_write_json(_manifest_path(ctx.config, stage.name), manifest)
    _pause_for_tests(stage.name)
    return StageOutcome(stage.name, "ran", f"{len(outputs)} output file(s)")


#: Test hook: `RIGCAL_SESSION_PAUSE_AFTER=<stage>` makes a run wait after that stage's
#: manifest is written, so tests can interrupt it at a known point (a fast stage would
#: otherwise race the signal).  Never set in normal use.
PAUSE_AFTER_ENV = "RIGCAL_SESSION_PAUSE_AFTER"
_PAUSE_S = 60.0


def _pause_for_tests(stage: str) -> None:
    if os.environ.get(PAUSE_AFTER_ENV) == stage:
        time.sleep(_PAUSE_S)


@contextlib.contextmanager
def _session_lock(folder: Path) -> Iterator[None]:
    with open(folder / ".lock", "a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise InputError("another `rigcal session run` is using this session",
                             source=str(folder)) from None
        yield


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM (kill) unwinds like SIGINT, so temporary files are removed."""
    def handler(signum, frame):
        raise KeyboardInterrupt
    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread: leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _remove_temporaries(folder: Path) -> None:
    """Temporary files left by a process killed with SIGKILL (atomic_writer's names)."""
    for sub in ("detections", "results", "report", "export", "manifests"):
        for path in (folder / sub).rglob(".*.tmp"):
            path.unlink(missing_ok=True)


def run_session(folder: str | Path, options: RunOptions = RunOptions(), *,
                say: Callable[[str], None] = print) -> list[StageOutcome]:
    """Runs every stage that is not up to date, in order (see the module docstring).
    A stage's InputError stops the run; finished stages and outputs are kept."""
    config = read_session(folder)
    ctx = Context(config, options, say)
    outcomes = []
    with _session_lock(config.folder), _sigterm_as_interrupt():
        _remove_temporaries(config.folder)
        for stage in STAGES:
            outcomes.append(_run_stage(ctx, stage))
            if stage.name == options.stop_after:
                break
    return outcomes


def session_status(folder: str | Path, options: RunOptions = RunOptions()) -> list[StageState]:
    """Each stage's state: "done" or "to run" (and why)."""
    ctx = Context(read_session(folder), options, lambda message: None)
    return [stage_status(ctx, stage) for stage in STAGES]
