"""Bad inputs of the rig layer: session folders (session.yaml, observations.json, manifests,
views.json), detection folders given with a target, mrcal corners.vnl and its options, and
the options of render / rig / evaluate.  Each row builds one bad input from a valid one made
by rigcal itself and expects exit code 2, a message naming the file (and line or field) or
the argument, no traceback and no new output."""
from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from bad_input_checks import assert_names, run
from rigcal.app.cli import main
from rigcal.errors import FileFormatError, InputError
from rigcal.targets.detections import (Detections, DetectorInfo, PointSet, TargetInfo,
                                       target_info, write_detections)
from rigcal.targets.specs.loader import resolve_spec


# ------------------------------------------------------------------ sessions --

@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> Path:
    """A 4-position personnaz session without images (rigcal render)."""
    folder = tmp_path_factory.mktemp("rendered") / "session"
    assert main(["render", "--preset", "personnaz", "--no-images", "--positions", "4",
                 "-o", str(folder)]) == 0
    return folder


def copy_session(rendered: Path, tmp_path: Path) -> Path:
    folder = tmp_path / "s"
    shutil.copytree(rendered, folder)
    return folder


def yaml_edit(old: str, new: str) -> Callable[[Path], None]:
    """Replaces `old` (which must be there) by `new` in session.yaml."""
    def edit(folder: Path) -> None:
        path = folder / "session.yaml"
        text = path.read_text()
        assert old in text, old
        path.write_text(text.replace(old, new, 1))
    return edit


def json_edit(change: Callable[[dict], None]) -> Callable[[Path], None]:
    """Applies `change` to the parsed observations.json and writes it back."""
    def edit(folder: Path) -> None:
        path = folder / "observations.json"
        document = json.loads(path.read_text())
        change(document)
        path.write_text(json.dumps(document))
    return edit


def write(name: str, data: bytes) -> Callable[[Path], None]:
    return lambda folder: (folder / name).write_bytes(data)


def set_view(key: str, value, view: int = 0) -> Callable[[dict], None]:
    return lambda document: document["views"][view].__setitem__(key, value)


def set_first_pixel(value) -> Callable[[dict], None]:
    return lambda document: document["views"][0]["pixels"][0].__setitem__(0, value)


SECOND_CAMERA_NAME = "- name: cam1"
BAD_SESSIONS = [
    # session.yaml
    ("yaml syntax", yaml_edit("cameras:", "cameras: [unclosed"),
     ["session.yaml:", "not valid YAML"]),
    ("not utf-8", write("session.yaml", b"format: rigcal-session\n\xff\n"),
     ["session.yaml:2", "not UTF-8"]),
    ("not a mapping", write("session.yaml", b"- 1\n- 2\n"), ["session.yaml", "'format'"]),
    ("unknown version", yaml_edit("version: 1", "version: 42"),
     ["session.yaml", "'version'", "42"]),
    ("no version", yaml_edit("version: 1\n", ""), ["session.yaml", "'version'"]),
    ("no target", yaml_edit("target: target.yaml\n", ""), ["session.yaml", "'target'"]),
    ("no cameras", yaml_edit("cameras:", "kameras:"), ["session.yaml", "'cameras'"]),
    ("num_positions 0", yaml_edit("num_positions: 4", "num_positions: 0"),
     ["session.yaml", "'num_positions'"]),
    ("num_positions text", yaml_edit("num_positions: 4", "num_positions: four"),
     ["session.yaml", "'num_positions'"]),
    ("num_positions absurd", yaml_edit("num_positions: 4", "num_positions: 1000000000"),
     ["session.yaml", "'num_positions'"]),
    ("no num_positions", yaml_edit("num_positions: 4\n", ""),
     ["session.yaml", "'num_positions'"]),
    ("image size text", yaml_edit("  - 576\n" + SECOND_CAMERA_NAME,
                                  "  - abc\n" + SECOND_CAMERA_NAME),
     ["session.yaml", "'cameras[0].image_size'"]),
    ("unknown model", yaml_edit("model: personnaz", "model: no_such_model"),
     ["session.yaml", "'cameras[0].model'", "no_such_model"]),
    ("duplicate camera", yaml_edit("name: cam1", "name: cam0"),
     ["session.yaml", "'cameras[1].name'"]),
    ("camera name a path", yaml_edit("name: cam1", "name: ../cam1"),
     ["session.yaml", "'cameras[1].name'"]),
    ("images pattern", yaml_edit("images: null", "images: 'cam{foo}/x.png'"),
     ["session.yaml", "'images'"]),
    ("no observations", yaml_edit("observations: observations.json\n", ""),
     ["session.yaml", "no observations file"]),
    ("target missing", lambda folder: (folder / "target.yaml").unlink(), ["target.yaml"]),
    # observations.json
    ("observations missing", lambda folder: (folder / "observations.json").unlink(),
     ["no observations file"]),
    ("observations not utf-8", write("observations.json", b'{"format": "\xff"}'),
     ["observations.json:1", "not UTF-8"]),
    ("observations truncated", write("observations.json", b'{"format": "rigcal-obs'),
     ["observations.json:1", "not valid JSON"]),
    ("observations NaN", write("observations.json",
                               b'{"format": "rigcal-observations", "version": NaN}'),
     ["observations.json", "NaN"]),
    ("observations format", json_edit(lambda d: d.__setitem__("format", "rigcal-truth")),
     ["observations.json", "'format'"]),
    ("observations version", json_edit(lambda d: d.__setitem__("version", 7)),
     ["observations.json", "'version'", "7"]),
    ("no views", json_edit(lambda d: d.pop("views")), ["observations.json", "'views'"]),
    ("view not an object", json_edit(lambda d: d["views"].__setitem__(0, 3)),
     ["observations.json", "'views[0]'"]),
    ("camera out of range", json_edit(set_view("camera", 2)),
     ["observations.json", "'views[0].camera'", "camera 2"]),
    ("camera true", json_edit(set_view("camera", True)),
     ["observations.json", "'views[0].camera'"]),
    ("position negative", json_edit(set_view("position", -1)),
     ["observations.json", "'views[0].position'", "-1"]),
    ("position out of range", json_edit(set_view("position", 4)),
     ["observations.json", "'views[0].position'", "position 4"]),
    ("duplicate view", json_edit(lambda d: d["views"].append(d["views"][0])),
     ["observations.json", "views[8]", "views[0]"]),
    ("unknown point id", json_edit(lambda d: d["views"][0]["point_ids"].__setitem__(0, 9999)),
     ["observations.json", "'views[0].point_ids[0]'", "9999"]),
    ("point id text", json_edit(lambda d: d["views"][0]["point_ids"].__setitem__(0, "a")),
     ["observations.json", "'views[0].point_ids[0]'"]),
    ("point id twice", json_edit(lambda d: d["views"][0]["point_ids"].__setitem__(
        1, d["views"][0]["point_ids"][0])), ["observations.json", "'views[0].point_ids'"]),
    ("pixel count", json_edit(lambda d: d["views"][0]["pixels"].pop()),
     ["observations.json", "'views[0].pixels'", "shape"]),
    ("pixel text", json_edit(set_first_pixel("x")), ["observations.json", "'views[0].pixels'"]),
    ("pixel null", json_edit(set_first_pixel(None)),
     ["observations.json", "'views[0].pixels'"]),
    ("pixel huge", json_edit(set_first_pixel(1e400)), ["observations.json"]),
]


@pytest.mark.parametrize("edit, fragments", [row[1:] for row in BAD_SESSIONS],
                         ids=[row[0] for row in BAD_SESSIONS])
def test_bad_session_files(rendered, tmp_path, capsys, edit, fragments):
    folder = copy_session(rendered, tmp_path)
    edit(folder)
    out = tmp_path / "out"
    message = run(capsys, "rig", folder, "--method", "INITIAL", "-o", out)
    assert_names(message, *fragments)
    assert not out.exists()


@pytest.mark.parametrize("command", [["evaluate"], ["report", "-o", "REPORT"],
                                     ["session", "run", "--until", "perview"]])
def test_every_session_command_refuses_an_unknown_version(rendered, tmp_path, capsys,
                                                          command):
    """One reader of session.yaml: `rigcal render`'s sessions are refused by every command
    that reads them (version 42 used to run the whole session)."""
    folder = copy_session(rendered, tmp_path)
    yaml_edit("version: 1", "version: 42")(folder)
    before = sorted(p.name for p in folder.iterdir())
    argv = [str(tmp_path / "report") if a == "REPORT" else a for a in command]
    message = run(capsys, *argv[:2], folder, *argv[2:]) if command[0] == "session" else \
        run(capsys, argv[0], folder, *argv[1:])
    assert_names(message, "session.yaml", "'version'")
    assert sorted(p.name for p in folder.iterdir()) == before
    assert not (tmp_path / "report").exists()


def test_a_damaged_manifest_reruns_its_stage(rendered, tmp_path):
    from rigcal.app.session.runner import session_status
    folder = copy_session(rendered, tmp_path)
    (folder / "manifests").mkdir()
    (folder / "manifests" / "perview.json").write_bytes(b'{"format": "rigcal-stage", "\xff')
    (folder / "manifests" / "INITIAL.json").write_text(json.dumps(
        {"format": "rigcal-stage", "version": 1, "rigcal_version": "x", "options": {},
         "inputs": [], "outputs": {}}))
    states = {s.name: s for s in session_status(folder)}
    assert states["perview"].state == "to run"
    assert_names(states["perview"].why, "manifest is unreadable", "perview.json:1")
    assert states["INITIAL"].state == "to run"
    assert_names(states["INITIAL"].why, "INITIAL.json", "'inputs'")


BAD_VIEWS = [
    ("unknown camera", lambda v: v.__setitem__("camera", "cam9"), "'views[0].camera'"),
    ("position number", lambda v: v.__setitem__("position", 0), "'views[0].position'"),
    ("params count", lambda v: v["params"].pop(), "'views[0].params'"),
    ("not a rotation", lambda v: v.__setitem__("R_cam_from_target", [[2, 0, 0], [0, 1, 0],
                                                                     [0, 0, 1]]),
     "'views[0].R_cam_from_target'"),
    ("rms negative", lambda v: v.__setitem__("rms_px", -1), "'views[0].rms_px'"),
]


@pytest.mark.parametrize("change, field", [row[1:] for row in BAD_VIEWS],
                         ids=[row[0] for row in BAD_VIEWS])
def test_bad_per_view_results(rendered, tmp_path, change, field):
    from rigcal.app.session.config import read_session
    from rigcal.app.session.stages import Context, RunOptions
    from rigcal.app.session.views import read_views
    folder = copy_session(rendered, tmp_path)
    from rigcal.calib.models import model_info
    params = [1.0] * model_info("personnaz").num_params  # the rendered session's model
    view = {"camera": "cam0", "position": "pos000", "params": params,
            "R_cam_from_target": np.eye(3).tolist(), "t_cam_from_target": [0.0, 0.0, 2.0],
            "rms_px": 0.1}
    change(view)
    path = folder / "results" / "perview" / "views.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps({"format": "rigcal-views", "version": 1, "views": [view]}))
    ctx = Context(read_session(folder), RunOptions(progress=False),
                          lambda message: None)
    with pytest.raises(FileFormatError) as raised:
        read_views(ctx.config, ctx.data())
    assert_names(str(raised.value), "views.json", field)


# --------------------------------------------------------------- detections --

SIZE = (1280, 1024)


def write_camera(folder: Path, spec, *, target: TargetInfo | None = None, views: int = 3,
                 ids=None, sizes=None) -> Path:
    """`views` detection files of a fronto-parallel view of `spec` in `folder`."""
    for k in range(views):
        pixels = 100.0 + 1000.0 * spec.points()[:, :2] + [3.0 * k, 2.0 * k]
        point_ids = spec.point_ids() if ids is None or k != 1 else np.asarray(ids)
        write_detections(folder / f"pos{k:03d}.json", Detections(
            f"pos{k:03d}.png", "0" * 64, SIZE if sizes is None else sizes[k],
            target or target_info(spec), DetectorInfo("synthetic", "1", {}),
            PointSet(point_ids, pixels)))
    return folder


CHESS = "chessboard_9x6"


def disk_detections(tmp_path: Path) -> Path:
    return write_camera(tmp_path / "cam0", resolve_spec("diskgrid_7x6"))


def renamed_fields(tmp_path: Path) -> Path:
    spec = resolve_spec(CHESS)
    recorded = TargetInfo(CHESS, "chessboard", "f" * 64)
    return write_camera(tmp_path / "cam0", spec, target=recorded)


def unknown_id(tmp_path: Path) -> Path:
    spec = resolve_spec(CHESS)
    ids = spec.point_ids().copy()
    ids[5] = 999
    return write_camera(tmp_path / "cam0", spec, ids=ids)


def mixed_sizes(tmp_path: Path) -> Path:
    return write_camera(tmp_path / "cam0", resolve_spec(CHESS),
                        sizes=[SIZE, SIZE, (640, 480)])


def no_target(tmp_path: Path) -> Path:
    """Three images without the target, as `rigcal detect` writes them (no point)."""
    spec = resolve_spec(CHESS)
    folder = tmp_path / "cam0"
    folder.mkdir()
    for k in range(3):
        write_detections(folder / f"pos{k:03d}.json", Detections(
            f"pos{k:03d}.png", "0" * 64, SIZE, target_info(spec),
            DetectorInfo("synthetic", "1", {}), PointSet(np.zeros(0, int), np.zeros((0, 2)))))
    return folder


BAD_DETECTIONS = [
    ("no target in any image", no_target, ["cam0", "none of its 3"]),
    ("another target", disk_detections,
     ["pos000.json", "'diskgrid_7x6'", "'chessboard_9x6'"]),
    ("same name other fields", renamed_fields, ["pos000.json", "fields", "differ"]),
    ("unknown point id", unknown_id, ["pos001.json", "'points[5].id'", "999"]),
    ("mixed image sizes", mixed_sizes, ["cam0", "image size"]),
]


@pytest.mark.parametrize("command", ["rig", "calibrate"])
@pytest.mark.parametrize("build, fragments", [row[1:] for row in BAD_DETECTIONS],
                         ids=[row[0] for row in BAD_DETECTIONS])
def test_bad_detections(tmp_path, capsys, build, fragments, command):
    folder = build(tmp_path)
    out = tmp_path / "out"
    if command == "rig":
        argv = ["rig", "--detections", folder, "--target", CHESS, "-o", out]
    else:
        argv = ["calibrate", folder, "--target", CHESS, "--out", out]
    assert_names(run(capsys, *argv), *fragments)
    assert not out.exists()


# ---------------------------------------------------------------- corners.vnl --

WIDTH_N, HEIGHT_N = 4, 3


def corners_text(images: int = 3) -> str:
    """A corners.vnl of a 4x3 board in `images` images, one image without the board."""
    lines = ["# filename x y level"]
    for k in range(images):
        lines += [f"img{k}.png {100 + 20 * i + k:.3f} {100 + 20 * j:.3f} 0"
                  for j in range(HEIGHT_N) for i in range(WIDTH_N)]
    lines.append("empty.png - -")
    return "\n".join(lines) + "\n"


def corners_file(tmp_path: Path, text: str | bytes) -> Path:
    path = tmp_path / "corners.vnl"
    path.write_bytes(text.encode() if isinstance(text, str) else text)
    return path


def replace_line(number: int, line: str) -> str:
    """corners_text() with line `number` (1-based) replaced."""
    lines = corners_text().splitlines()
    lines[number - 1] = line
    return "\n".join(lines) + "\n"


GOOD_OPTIONS = {"--object-spacing": "0.03", "--object-width-n": str(WIDTH_N),
                "--object-height-n": str(HEIGHT_N), "--imagersize": ["640", "480"]}
BAD_CORNERS = [
    # the file
    ("not utf-8", corners_text().encode().replace(b"img1.png 101", b"img1.png \xff01"), {},
     ["corners.vnl:14", "not UTF-8"]),
    ("inf coordinate", replace_line(3, "img0.png inf 100.0 0"), {},
     ["corners.vnl:3", "'inf'", "finite"]),
    ("nan coordinate", replace_line(3, "img0.png 120.0 nan 0"), {},
     ["corners.vnl:3", "'nan'"]),
    ("nan level", replace_line(3, "img0.png 120.0 100.0 nan"), {}, ["corners.vnl:3", "level"]),
    ("text coordinate", replace_line(3, "img0.png 120.0 abc 0"), {}, ["corners.vnl:3", "abc"]),
    ("one dash", replace_line(3, "img0.png - 100.0 0"), {}, ["corners.vnl:3", "'-'"]),
    ("five fields", replace_line(3, "img0.png 1 2 3 4"), {}, ["corners.vnl:3"]),
    ("missing row", replace_line(3, ""), {}, ["corners.vnl:2", "img0.png has 11 rows"]),
    ("one real row", corners_text() + "img9.png 1.0 2.0 0\n", {},
     ["corners.vnl:39", "img9.png has 1 rows"]),
    # the options
    ("width 0", corners_text(), {"--object-width-n": "0"}, ["--object-width-n"]),
    ("height negative", corners_text(), {"--object-height-n": "-3"}, ["--object-height-n"]),
    ("width absurd", corners_text(), {"--object-width-n": "100000"}, ["--object-width-n"]),
    ("spacing negative", corners_text(), {"--object-spacing": "-0.03"}, ["--object-spacing"]),
    ("spacing 0", corners_text(), {"--object-spacing": "0"}, ["--object-spacing"]),
    ("spacing nan", corners_text(), {"--object-spacing": "nan"}, ["--object-spacing"]),
    ("imagersize 0", corners_text(), {"--imagersize": ["0", "480"]}, ["--imagersize"]),
]


def corners_argv(command: str, path: Path, out: Path, options: dict) -> list:
    merged = {**GOOD_OPTIONS, **options}
    flat = [v for k, value in merged.items()
            for v in [k, *(value if isinstance(value, list) else [value])]]
    if command == "rig":
        return ["rig", "--corners", path, "--glob", "img*", *flat, "-o", out]
    return ["calibrate", "--corners", path, "--glob", "img*", *flat, "--out", out]


@pytest.mark.parametrize("command", ["rig", "calibrate"])
@pytest.mark.parametrize("text, options, fragments", [row[1:] for row in BAD_CORNERS],
                         ids=[row[0] for row in BAD_CORNERS])
def test_bad_corners(tmp_path, capsys, text, options, fragments, command):
    path = corners_file(tmp_path, text)
    out = tmp_path / "out"
    message = run(capsys, *corners_argv(command, path, out, options))
    assert_names(message, *fragments)
    if any(f.startswith("--") for f in fragments):
        assert "corners.vnl" not in message  # an option's error is not blamed on the file
    assert not out.exists()


def test_corners_reader_checks_its_board_and_globs(tmp_path):
    from rigcal.calib.corners import read_mrcal_corners
    path = corners_file(tmp_path, corners_text())
    with pytest.raises(InputError) as raised:
        read_mrcal_corners(path, globs=["img*"], width_n=1, height_n=HEIGHT_N)
    assert raised.value.source == "--object-width-n"
    with pytest.raises(InputError, match="matched by globs"):
        read_mrcal_corners(path, globs=["img*", "img1*"], width_n=WIDTH_N, height_n=HEIGHT_N)


# ------------------------------------------------------------------ options --

BAD_RENDER_OPTIONS = [
    ("--pixel-noise", "-0.1"), ("--pixel-noise", "nan"), ("--blur", "-1"), ("--blur", "inf"),
    ("--supersample", "0"), ("--positions", "0"), ("--positions", "10000000"),
    ("--seed", "-1"), ("--noise-seed", "-1"), ("--read-noise", "nan"),
    ("--shot-noise", "-0.5"), ("--vignetting", "2"), ("--gamma", "0"), ("--jobs", "0"),
]


@pytest.mark.parametrize("existing", [False, True], ids=["new folder", "existing folder"])
@pytest.mark.parametrize("argument, value", BAD_RENDER_OPTIONS,
                         ids=[f"{a} {v}" for a, v in BAD_RENDER_OPTIONS])
def test_bad_render_options_write_nothing(tmp_path, capsys, argument, value, existing):
    out = tmp_path / "session"
    if existing:
        out.mkdir()
    message = run(capsys, "render", "--preset", "personnaz", "--no-images", "-o", out,
                  argument, value)
    assert_names(message, argument)
    assert (not out.exists()) if not existing else not any(out.iterdir())


BAD_RIG_OPTIONS = [
    (["--loss", "huber", "--loss-scale", "-1"], "--loss-scale"),
    (["--loss-scale", "nan"], "--loss-scale"),
    (["--outlier-threshold", "-3"], "--outlier-threshold"),
    (["--outlier-threshold", "inf"], "--outlier-threshold"),
    (["--models", ","], "--models"),
    (["--models", "personnaz,no_such_model"], "--models"),
    (["--models", "personnaz,personnaz,personnaz"], "--models"),
    (["--corners", "corners.vnl"], "--corners"),
]


@pytest.mark.parametrize("options, argument", BAD_RIG_OPTIONS,
                         ids=[" ".join(o) for o, _ in BAD_RIG_OPTIONS])
def test_bad_rig_options(rendered, tmp_path, capsys, options, argument):
    out = tmp_path / "out"
    message = run(capsys, "rig", rendered, "--method", "ONE", *options, "-o", out)
    assert_names(message, argument)
    assert not out.exists()


BAD_EVALUATE_OPTIONS = [
    (["--seed", "-1"], "--seed"),
    (["--held-out-fraction", "1.5"], "--held-out-fraction"),
    (["--held-out-fraction", "nan"], "--held-out-fraction"),
    (["--max-positions", "0"], "--max-positions"),
    (["--held-out", "a,b"], "--held-out"),
    (["--methods", ","], "--methods"),
    (["--models", "no_such_model"], "--models"),
]


@pytest.mark.parametrize("command", ["evaluate", "report"])
@pytest.mark.parametrize("options, argument", BAD_EVALUATE_OPTIONS,
                         ids=[" ".join(o) for o, _ in BAD_EVALUATE_OPTIONS])
def test_bad_evaluate_options(rendered, tmp_path, capsys, options, argument, command):
    out = tmp_path / "out"
    message = run(capsys, command, rendered, *options, "-o", out)
    assert_names(message, argument)
    assert not out.exists()


# --------------------------------------------------------------- the library --

@pytest.mark.parametrize("sizes", [((768, "abc"),), ((768,),), ((768, float("nan")),),
                                   ((0, 576),), ((76.8, 576),), (None,)],
                         ids=["text", "one value", "nan", "zero", "fraction", "none"])
def test_rig_observations_refuse_bad_image_sizes(sizes):
    from rigcal.rig.observations import RigObservations
    with pytest.raises(InputError) as raised:
        RigObservations(np.random.default_rng(0).random((5, 3)), np.zeros((1, 1, 5, 2)),
                        ("pinhole",), sizes, ("c",), ("p",))
    assert raised.value.source == "image_sizes[0]"


def test_rig_observations_refuse_non_numeric_pixels():
    from rigcal.rig.observations import RigObservations
    with pytest.raises(InputError) as raised:
        RigObservations(np.zeros((1, 3)), [[[["x", 1.0]]]], ("pinhole",), ((640, 480),),
                        ("c",), ("p",))
    assert raised.value.source == "pixels"


def test_synthetic_refuses_negative_seeds_and_infinite_noise():
    from rigcal.rig import synthetic
    with pytest.raises(InputError, match="seed"):
        synthetic.preset_scene("personnaz", seed=-1, num_positions=1)
    scene = synthetic.preset_scene("personnaz", num_positions=1)
    with pytest.raises(InputError, match="sigma_px"):
        synthetic.noisy_pixels(scene, sigma_px=float("inf"), seed=0)
    with pytest.raises(InputError, match="seed"):
        synthetic.noisy_pixels(scene, sigma_px=0.1, seed=-3)
