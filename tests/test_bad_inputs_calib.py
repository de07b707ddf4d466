"""Bad inputs of the calib layer: rig files (through `rigcal inspect`), the numbers reaching
the linear and non-linear solvers (degenerate targets and views, refused before any solver
runs), and CamCal raw images.  Each row: a short id, how the input is made bad, and the
fragment the InputError must hold (the file and the field, or the argument and reason)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from rigcal.app.cli import main
from rigcal.app.commands.camcal import read_grey_image
from rigcal.calib import linear, planar_view, pnp, single, view_calibration
from rigcal.calib.camera import Camera, CameraRig, read_rig, write_rig
from rigcal.calib.models import model_info, models, param_problems, project
from rigcal.calib.poses import Pose
from rigcal.errors import FileFormatError, InputError

# ----------------------------------------------------------------------------- rig files


@pytest.fixture
def rig_text(tmp_path) -> str:
    """A valid two-camera rig file's text (opencv5 and personnaz), by rigcal's writer."""
    personnaz = model_info("personnaz").param_names
    values = {"fx": 800.0, "fy": 790.0, "cx": 320.0, "cy": 240.0, "xc": 320.0, "yc": 240.0}
    rig = CameraRig((
        Camera("left", "opencv5", [800.0, 790.0, 320.0, 240.0, 0.1, 0.0, 0.0, 0.0, 0.0],
               (640, 480)),
        Camera("right", "personnaz", [values.get(n, 0.0) for n in personnaz], (640, 480),
               Pose(np.eye(3), np.array([-0.1, 0.0, 0.0])))))
    write_rig(tmp_path / "valid.json", rig)
    return (tmp_path / "valid.json").read_text()


def _set(path: str, value):
    """An edit of the parsed rig document: document[path] = value (dotted, list indices)."""
    def edit(document):
        *parents, last = path.split(".")
        node = document
        for key in parents:
            node = node[int(key)] if key.isdigit() else node[key]
        node[int(last) if last.isdigit() else last] = value
    return edit


BAD_RIGS = [
    # (id, edit of the document or raw text replacement, expected fragment)
    ("fx-zero", _set("cameras.0.params.fx", 0), "field 'cameras[0].params.fx'"),
    ("fx-negative", _set("cameras.0.params.fx", -800.0), "focal length must be > 0"),
    ("fy-negative", _set("cameras.1.params.fy", -1.0), "field 'cameras[1].params.fy'"),
    ("focal-absurd", _set("cameras.0.params.fx", 1e12), "field 'cameras[0].params.fx'"),
    ("principal-point-far", _set("cameras.0.params.cx", 1e9), "field 'cameras[0].params.cx'"),
    ("distortion-centre-text", _set("cameras.1.params.yc", "far"),
     "field 'cameras[1].params'"),
    ("param-true", _set("cameras.0.params.k1", True), "field 'cameras[0].params'"),
    ("param-string", _set("cameras.0.params.k1", "0.1"), "field 'cameras[0].params'"),
    ("param-huge-integer", ('"k1": 0.1', '"k1": 1' + "0" * 400), "field 'cameras[0].params'"),
    ("param-nan-constant", ('"k1": 0.1', '"k1": NaN'), "NaN is not a JSON number"),
    ("param-infinity", ('"k1": 0.1', '"k1": Infinity'), "Infinity is not a JSON number"),
    ("image-size-zero", _set("cameras.0.image_size", [0, 480]), "field 'cameras[0].image_size'"),
    ("image-size-negative", _set("cameras.1.image_size", [640, -480]),
     "field 'cameras[1].image_size'"),
    ("image-size-absurd", _set("cameras.0.image_size", [1000000000, 480]),
     "field 'cameras[0].image_size'"),
    ("image-size-fraction", _set("cameras.0.image_size", [640.5, 480]),
     "field 'cameras[0].image_size'"),
    ("image-size-ragged", _set("cameras.0.image_size", [[640], 480]),
     "field 'cameras[0].image_size'"),
    ("translation-absurd", _set("cameras.1.cam_from_rig.t", [1e300, 0, 0]),
     "field 'cameras[1].cam_from_rig.t'"),
    ("rotation-ragged", _set("cameras.1.cam_from_rig.R", [[1, 0], [0, 1, 0], [0, 0, 1]]),
     "field 'cameras[1].cam_from_rig.R'"),
    ("not-utf8", ('"left"', '"l\udcffeft"'), "is not UTF-8"),
    ("not-an-object", ("{", "[{"), "field 'format'"),
]


def _bad_rig(tmp_path, text: str, change) -> str:
    """The rig file made bad by `change` (an edit of the document, or (old, new) text)."""
    path = tmp_path / "bad.json"
    if callable(change):
        document = json.loads(text)
        change(document)
        path.write_text(json.dumps(document, indent=2))
    else:
        old, new = change
        assert old in text
        text = text.replace(old, new, 1)
        if text.startswith("[{"):
            text += "]"
        path.write_bytes(text.encode("utf-8", "surrogateescape"))
    return str(path)


@pytest.mark.parametrize("change, fragment", [r[1:] for r in BAD_RIGS],
                         ids=[r[0] for r in BAD_RIGS])
def test_bad_rig_files_exit_2_naming_file_and_field(tmp_path, capsys, rig_text, change,
                                                    fragment):
    path = _bad_rig(tmp_path, rig_text, change)
    with pytest.raises(FileFormatError) as info:
        read_rig(path)
    assert path in str(info.value) and fragment in str(info.value)
    assert main(["inspect", path]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and path in err and fragment in err


def test_valid_rig_is_inspected(tmp_path, capsys, rig_text):
    (tmp_path / "rig.json").write_text(rig_text)
    assert main(["inspect", str(tmp_path / "rig.json")]) == 0
    assert "left: opencv5" in capsys.readouterr().out


@pytest.mark.parametrize("argument", ["missing.json", "."], ids=["missing", "a-folder"])
def test_unreadable_rig_files_exit_2(tmp_path, capsys, argument):
    path = str(tmp_path / argument)
    assert main(["inspect", path]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and f"{path}: cannot read the rig file" in err


def test_parameter_checks_come_from_the_registry_groups():
    """Every model's focal lengths are its 'focal length' group (fx, fy first, as the
    registry lays them out), and fx = 0 is refused for all of them."""
    for info in models():
        groups = {g.kind: g.names for g in info.param_groups}
        assert groups["focal length"] == ("fx", "fy") and groups["centre"][:2] == ("cx", "cy")
        assert sum(len(names) for names in groups.values()) == info.num_params, info.name
        params = np.zeros(info.num_params)
        params[:4] = [800.0, 800.0, 320.0, 240.0]
        params[[info.param_names.index(n) for n in groups["centre"]]] = 300.0
        assert param_problems(info.name, params, (640, 480)) == [], info.name
        params[0] = 0.0
        assert [name for name, _ in param_problems(info.name, params, (640, 480))] == ["fx"]
        with pytest.raises(InputError, match="focal length must be > 0"):
            Camera("c", info.name, params, (640, 480))


# ----------------------------------------------------------------------------- solvers

RNG = np.random.default_rng(3)
CUBE = RNG.uniform(-0.1, 0.1, (20, 3))                          # a 3-D target, metres
BOARD = np.column_stack([RNG.uniform(-0.1, 0.1, (20, 2)), np.zeros(20)])
LINE = np.column_stack([np.linspace(0, 0.2, 20), np.zeros(20), np.zeros(20)])
K = [800.0, 800.0, 320.0, 240.0]


def _pixels(points, t=(0.02, -0.01, 0.6), tilt=0.3):
    c, s = np.cos(tilt), np.sin(tilt)
    R = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    return project(points @ R.T + t, "pinhole", K)


def _views(points, count):
    return np.stack([_pixels(points, tilt=0.2 + 0.2 * k, t=(0.01 * k, 0, 0.6))
                     for k in range(count)])


EQUAL = np.full((20, 2), 100.0)
COLLINEAR_PIXELS = np.column_stack([np.linspace(0, 300, 20), np.full(20, 50.0)])
#: Pixels unrelated to the target (wrong ids): well spread, but no camera sees them so.
RANDOM_PIXELS = np.random.default_rng(0).uniform(0, 640, (2, 20, 2))

BAD_SOLVER_INPUTS = [
    # (id, call, expected fragment of the InputError)
    ("dlt-equal-pixels", lambda: linear.dlt(CUBE, EQUAL), "the 20 pixels all coincide"),
    ("dlt-collinear-pixels", lambda: linear.dlt(CUBE, COLLINEAR_PIXELS),
     "the 20 pixels are collinear"),
    ("dlt-collinear-target", lambda: linear.dlt(LINE, _pixels(CUBE)),
     "the 20 target points are collinear"),
    ("dlt-zero-size-target", lambda: linear.dlt(np.zeros((20, 3)), _pixels(CUBE)),
     "the 20 target points all coincide"),
    ("dlt-fewer-points-than-unknowns", lambda: linear.dlt(CUBE[:5], _pixels(CUBE)[:5]),
     "at least 6"),
    ("dlt-huge-coordinates", lambda: linear.dlt(CUBE * 1e200, _pixels(CUBE)),
     "not a real scene"),
    ("toscani-equal-pixels", lambda: linear.toscani(CUBE, EQUAL), "all coincide"),
    ("homography-equal-pixels", lambda: linear.homography(BOARD[:, :2], EQUAL),
     "the 20 pixels all coincide"),
    ("zhang-one-view", lambda: linear.zhang([BOARD], [_pixels(BOARD)]), "at least 3 views"),
    ("zhang-equal-pixels", lambda: linear.zhang([BOARD] * 3, [EQUAL] * 3),
     "field '[0]': the 20 pixels all coincide"),
    ("zhang-zero-size-board", lambda: linear.zhang([np.zeros((20, 3))] * 3,
                                                   list(_views(BOARD, 3))),
     "the 20 target points all coincide"),
    ("pnp-equal-pixels", lambda: pnp.solve_pnp(CUBE, EQUAL, model="pinhole", params=K),
     "the 20 pixels all coincide"),
    ("pnp-collinear-target", lambda: pnp.solve_pnp(LINE, _pixels(LINE), model="pinhole",
                                                   params=K), "are collinear"),
    ("pnp-huge-coordinates", lambda: pnp.solve_pnp(CUBE * 1e200, EQUAL, model="pinhole",
                                                   params=K), "not a real scene"),
    ("pnp-pixels-of-no-pose", lambda: pnp.solve_pnp(CUBE, RANDOM_PIXELS[0], model="pinhole",
                                                    params=K), "behind the camera"),
    ("object-space-pixels-of-no-camera", lambda: single.calibrate_single(
        CUBE, RANDOM_PIXELS, model="opencv5", image_size=(640, 480),
        options=single.SingleOptions(error_space="object")), "pixels"),
    ("view-collinear-target", lambda: view_calibration.calibrate_view(
        LINE, _pixels(CUBE), model="pinhole", image_size=(640, 480)),
     "the 20 target points are collinear: a planar target needs points spanning a plane"),
    ("view-equal-pixels", lambda: view_calibration.calibrate_view(
        CUBE, EQUAL, model="pinhole", image_size=(640, 480)), "pixels of view 0 all coincide"),
    ("view-pixels-wrong-shape", lambda: view_calibration.calibrate_view(
        CUBE, _pixels(CUBE)[:15], model="pinhole", image_size=(640, 480)), "shape"),
    ("view-pixels-text", lambda: view_calibration.calibrate_view(
        CUBE, "abc", model="pinhole", image_size=(640, 480)), "array of numbers"),
    ("view-zero-image", lambda: view_calibration.calibrate_view(
        CUBE, _pixels(CUBE), model="pinhole", image_size=(0, 480)), "image_size"),
    ("single-one-planar-view", lambda: single.calibrate_single(
        BOARD, _pixels(BOARD), model="pinhole", image_size=(640, 480)),
     "cannot determine K"),
    ("single-zero-size-board", lambda: single.calibrate_single(
        np.zeros((20, 3)), _views(BOARD, 3), model="pinhole", image_size=(640, 480)),
     "the 20 target points all coincide"),
    ("single-collinear-board", lambda: single.calibrate_single(
        LINE, _views(BOARD, 3), model="pinhole", image_size=(640, 480)),
     "the 20 target points are collinear: a planar target needs points spanning a plane"),
    ("single-equal-pixels-in-a-view", lambda: single.calibrate_single(
        BOARD, np.concatenate([_views(BOARD, 2), EQUAL[None]]), model="pinhole",
        image_size=(640, 480)), "the 20 pixels of view 2 all coincide"),
    ("single-huge-pixels", lambda: single.calibrate_single(
        BOARD, _views(BOARD, 3) * 1e200, model="pinhole", image_size=(640, 480)),
     "not a real scene"),
    ("planar-view-equal-pixels", lambda: planar_view.calibrate_view_planar(
        BOARD, EQUAL, image_size=(640, 480)), "the 20 pixels all coincide"),
]


@pytest.mark.parametrize("call, fragment", [r[1:] for r in BAD_SOLVER_INPUTS],
                         ids=[r[0] for r in BAD_SOLVER_INPUTS])
def test_degenerate_numbers_are_refused_before_the_solvers(call, fragment):
    with pytest.raises(InputError) as info:
        call()
    assert fragment in str(info.value)


@pytest.mark.parametrize("scale", [1e-4, 1.0, 1e3], ids=["0.1mm", "1m", "1km"])
def test_pnp_works_at_any_target_scale(scale):
    """SQPnP's absolute thresholds refused a 0.1 mm target; solve_pnp rescales for it."""
    points = CUBE * scale
    pixels = project(points + np.array([0.0, 0.0, 6.0]) * scale, "pinhole", K)
    result = pnp.solve_pnp(points, pixels, model="pinhole", params=K)
    assert result.rms_px < 1e-6
    np.testing.assert_allclose(result.t_cam_from_target / scale, [0, 0, 6], atol=1e-6)


# ----------------------------------------------------------------------------- CamCal images

@pytest.mark.parametrize("width, height, fragment", [
    (0, 512, "-x/-y"), (-5, -5, "-x/-y"), (100_000, 100_000, "-x/-y"),
    (640, 512, "has 327680 bytes, the file has 10"),
], ids=["zero-width", "negative", "absurd", "wrong-byte-count"])
def test_raw_camcal_images_refused_naming_the_size(tmp_path, width, height, fragment):
    path = tmp_path / "view"
    path.write_bytes(b"0123456789")
    with pytest.raises(InputError) as info:
        read_grey_image(path, width=width, height=height)
    assert fragment in str(info.value)


def test_unreadable_camcal_image_names_the_file(tmp_path):
    path = tmp_path / "view.png"
    path.write_bytes(b"\x89PNG\r\n\x1a\n broken")
    with pytest.raises(InputError, match="view.png: not an image"):
        read_grey_image(path, width=640, height=512)
