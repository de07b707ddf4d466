"""A session's configuration: session.yaml (rigcal-session v1) and, for a synthetic session,
observations.json (rigcal-observations v1, written by `rigcal render`): their readers, the
observations they give, and `rigcal session init`'s writer.  The folder's layout is in
rigcal.app.session.stages."""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Sequence

import numpy as np
import yaml

from rigcal.app.pipeline.detect import images_in
from rigcal.calib.models import model_info
from rigcal.errors import InputError
from rigcal.fileio import Fields, atomic_write_text, read_json, read_yaml_fields, shown
from rigcal.rig import sources
from rigcal.rig.observations import RigObservations
from rigcal.targets.images import read_image
from rigcal.targets.specs.loader import format_spec, load_spec, resolve_spec

SESSION_FORMAT, OBSERVATIONS_FORMAT = "rigcal-session", "rigcal-observations"
#: The version of every session file format (session, observations, views, manifests).
FORMAT_VERSION = 1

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


def _image_folders(fields: Fields, document: dict, folder: Path,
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


def _read_camera(fields: Fields, entry, where: str, image_folder: Path | None
                 ) -> SessionCamera:
    """cameras[c] of session.yaml: name (a folder name: detections/<name>/), model (a
    registered model), image_size [w, h] px."""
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


def _read_cameras(fields: Fields, document: dict, folder: Path) -> tuple[SessionCamera, ...]:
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
    document, fields = read_yaml_fields(source, what="session file")
    document = fields.header(document, SESSION_FORMAT, FORMAT_VERSION)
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
    fields = Fields(path)
    document = fields.header(read_json(path, what="observations file"), OBSERVATIONS_FORMAT,
                             FORMAT_VERSION)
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


def _view_rows(fields: Fields, view: dict, where: str, index_of: dict[int, int]) -> list[int]:
    """The target rows (points() order) of a view's point_ids; each id must be one of the
    target's, and listed once."""
    ids = fields.get(view, "point_ids", f"{where}.point_ids", list)
    rows = []
    for n, point_id in enumerate(ids):
        field = f"{where}.point_ids[{n}]"
        if isinstance(point_id, bool) or not isinstance(point_id, int):
            fields.fail(field, f"must be an integer point id, got {shown(point_id)}")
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
    for path in images_in(folder):
        try:
            image = read_image(path, grey=False)
        except InputError:
            continue
        return image.shape[1], image.shape[0]
    raise InputError("holds no image OpenCV can read", source=str(folder))


def init_session(folder: str | Path, *, images: str | Path, target: str,
                 models: Sequence[str]) -> SessionConfig:
    """Writes `folder`/session.yaml and target.yaml for a folder of images.

    images  a folder with one subfolder of images per camera (sorted by name)
    target  a target spec file or built-in name (copied to target.yaml, in metres)
    models  one model for every camera, or one per camera
    """
    folder, images = Path(folder), Path(images)
    if not images.is_dir():
        raise InputError("is not a folder of camera folders", source=str(images))
    camera_folders = sorted(p for p in images.iterdir() if p.is_dir() and images_in(p))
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
    relative = [relative_or_absolute(p, folder) for p in camera_folders]
    document = {"format": SESSION_FORMAT, "version": FORMAT_VERSION, "target": "target.yaml",
                "cameras": [{"name": p.name, "model": m, "image_size": list(_first_image_size(p))}
                            for p, m in zip(camera_folders, models)],
                "image_folders": relative}
    atomic_write_text(folder / "session.yaml", yaml.safe_dump(document, sort_keys=False))
    return read_session(folder)


def relative_or_absolute(path: Path, base: Path) -> str:
    """`path` relative to `base` when it is inside it, else absolute (as session files
    name their files)."""
    try:
        return str(path.resolve().relative_to(base.resolve()))
    except ValueError:
        return str(path.resolve())


def detection_folder(config: SessionConfig, camera: SessionCamera) -> Path:
    """SESSION/detections/<camera>/: the detect stage's files of one camera."""
    return config.folder / "detections" / camera.name


def camera_images(config: SessionConfig) -> tuple[dict[str, list[Path]], list[str]]:
    """({camera name: images}, messages about camera folders that are missing/empty)."""
    images, problems = {}, []
    for camera in config.cameras:
        folder = camera.image_folder
        if folder is None or not folder.is_dir():
            problems.append(f"camera {camera.name!r}: no image folder {folder}")
            continue
        found = images_in(folder)
        if not found:
            problems.append(f"camera {camera.name!r}: no images in {folder}")
            continue
        images[camera.name] = found
    return images, problems
