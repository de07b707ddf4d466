"""The native rig file: round trip, atomic writes, and a table of bad files."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from rigcal import calib
from rigcal.calib import camera as camfile
from rigcal.calib import poses
from rigcal.errors import FileFormatError, InputError


@pytest.fixture
def rig():
    left = camfile.Camera("left", "opencv5", [1200, 1199, 640, 512, -0.2, 0.05, 1e-4, -2e-4, 0.01],
                          (1280, 1024))
    R = poses.matrix_from_rotvec([0.01, -0.2, 0.003])
    right = camfile.Camera("right", "personnaz",
                           [1190, 1191, 630, 500, 0.3, -2e-5, 1e-9, 640, 512], (1280, 1024),
                           poses.Pose(R, np.array([-1.0, 0.02, 0.05])))
    return camfile.CameraRig((left, right), camfile.default_provenance(
        inputs={"detections/cam0/pos000.json": "ab12"}, options={"method": "SLM"}))


def test_round_trip_is_exact(tmp_path, rig):
    path = tmp_path / "rig.json"
    camfile.write_rig(path, rig)
    back = camfile.read_rig(path)
    assert [c.name for c in back.cameras] == ["left", "right"]
    for a, b in zip(rig.cameras, back.cameras):
        assert a.model == b.model and a.image_size == b.image_size
        assert np.array_equal(a.params, b.params)  # JSON keeps doubles exactly (repr)
        assert np.array_equal(a.cam_from_rig.R, b.cam_from_rig.R)
        assert np.array_equal(a.cam_from_rig.t, b.cam_from_rig.t)
    assert back.provenance["options"] == {"method": "SLM"}
    assert back.provenance["producer"].startswith("rigcal ")
    document = json.loads(path.read_text())
    assert document["format"] == "rigcal-rig" and document["version"] == 1
    assert list(document["cameras"][1]["params"]) == \
        ["fx", "fy", "cx", "cy", "s", "k1", "k2", "xc", "yc"]


def test_project_from_rig_uses_the_extrinsics(rig):
    right = rig.camera("right")
    point_in_rig = np.array([0.2, -0.1, 3.0])
    expected = calib.project(poses.transform(*right.cam_from_rig, point_in_rig),
                               "personnaz", right.params)
    assert np.allclose(right.project_from_rig(point_in_rig), expected, atol=1e-12)


def test_writer_is_atomic_and_keeps_the_old_file_on_failure(tmp_path, rig, monkeypatch):
    path = tmp_path / "rig.json"
    camfile.write_rig(path, rig)
    before = path.read_bytes()

    def crash(*_args, **_kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(os, "fsync", crash)
    with pytest.raises(InputError, match="disk full"):  # fileio names the file
        camfile.write_rig(path, rig)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["rig.json"]  # no temporary left


def _valid_document(rig, tmp_path):
    path = tmp_path / "ok.json"
    camfile.write_rig(path, rig)
    return json.loads(path.read_text())


def _break(document, edit):
    edit(document)
    return document


BAD_FILES = [
    ("format", lambda d: d.update(format="mrcal")),
    ("version", lambda d: d.update(version=7)),
    ("version", lambda d: d.update(version="1")),
    ("cameras", lambda d: d.update(cameras=[])),
    ("cameras", lambda d: d["cameras"].append(dict(d["cameras"][0]))),  # duplicate name
    ("cameras[0].model", lambda d: d["cameras"][0].update(model="fisheye9")),
    ("cameras[1].params", lambda d: d["cameras"][1]["params"].pop("k2")),
    ("cameras[0].params", lambda d: d["cameras"][0]["params"].update(fx="big")),
    ("cameras[0].params", lambda d: d["cameras"][0]["params"].update(fx=True)),
    ("cameras[0].image_size", lambda d: d["cameras"][0].update(image_size=[1280])),
    ("cameras[0].image_size", lambda d: d["cameras"][0].update(image_size=[1280, -4])),
    ("cameras[1].cam_from_rig.R", lambda d: d["cameras"][1]["cam_from_rig"].update(
        R=[[1, 0, 0], [0, 1, 0], [0, 0, -1]])),
    ("cameras[1].cam_from_rig.t", lambda d: d["cameras"][1]["cam_from_rig"].update(t=[0, 0])),
    ("cameras[0].name", lambda d: d["cameras"][0].pop("name")),
]


@pytest.mark.parametrize("field, edit", BAD_FILES, ids=[f for f, _ in BAD_FILES])
def test_bad_files_are_rejected_naming_file_and_field(tmp_path, rig, field, edit):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(_break(_valid_document(rig, tmp_path), edit)))
    with pytest.raises(FileFormatError) as info:
        camfile.read_rig(path)
    assert info.value.source == str(path)
    assert info.value.field == field
    assert str(path) in str(info.value) and field in str(info.value)


def test_json_syntax_error_names_the_line(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text('{\n  "format": "rigcal-rig",\n  "version": 1,,\n}\n')
    with pytest.raises(FileFormatError) as info:
        camfile.read_rig(path)
    assert info.value.line == 3
    assert f"{path}:3" in str(info.value)


def test_missing_file_is_input_error(tmp_path):
    with pytest.raises(InputError, match="cannot read"):
        camfile.read_rig(tmp_path / "absent.json")


@pytest.mark.parametrize("kwargs, argument", [
    ({"params": [1, 2, 3]}, "params"),
    ({"image_size": (0, 480)}, "image_size"),
    ({"cam_from_rig": poses.Pose(2 * np.eye(3), np.zeros(3))}, "cam_from_rig"),
])
def test_camera_constructor_validates(kwargs, argument):
    arguments = {"name": "c", "model": "pinhole", "params": [500, 500, 320, 240],
                 "image_size": (640, 480), **kwargs}
    with pytest.raises(InputError) as info:
        camfile.Camera(**arguments)
    assert info.value.source == argument


def test_inspect_command(tmp_path, rig):
    path = tmp_path / "rig.json"
    camfile.write_rig(path, rig)
    ok = subprocess.run([sys.executable, "-m", "rigcal", "inspect", str(path)],
                        capture_output=True, text=True, check=False)
    assert ok.returncode == 0, ok.stderr
    assert "right: personnaz, 1280x1024 px" in ok.stdout
    path.write_text("{}")
    bad = subprocess.run([sys.executable, "-m", "rigcal", "inspect", str(path)],
                         capture_output=True, text=True, check=False)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert str(path) in bad.stderr and "format" in bad.stderr
