"""Projection difference (calib.projection_diff) and `rigcal diff`: a calibration agrees
with itself and with itself moved as a whole; a focal change shows by its radial size; the
files rigcal writes (rig.json, .cameramodel) read alike; bad inputs exit 2."""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from rigcal.app.cli import main
from rigcal.calib import poses
from rigcal.calib.camera import Camera, CameraRig, write_rig
from rigcal.calib.projection_diff import compare_rigs, diff_rigs
from rigcal.errors import InputError

SIZE = (640, 480)


def _rig(focal: float = 500.0, cx: float = 319.5) -> CameraRig:
    turn = poses.matrix_from_rotvec(np.array([0.0, 0.05, 0.0]))
    return CameraRig((
        Camera("left", "opencv5", np.array([focal, focal, cx, 239.5, -0.1, 0.02, 0, 0, 0]),
               SIZE),
        Camera("right", "opencv5", np.array([510.0, 505.0, 322.0, 241.0, -0.08, 0.01, 0, 0, 0]),
               SIZE, poses.Pose(turn, np.array([-0.12, 0.0, 0.0])))))


def _moved(rig: CameraRig, b_from_a: poses.Pose) -> CameraRig:
    """The same rig in another frame: cam_from_rig_b = cam_from_rig_a a_from_b."""
    a_from_b = poses.invert(*b_from_a)
    return CameraRig(tuple(dataclasses.replace(c, cam_from_rig=poses.Pose(
        *poses.compose(*c.cam_from_rig, *a_from_b))) for c in rig.cameras))


@pytest.mark.parametrize("range_m", [math.inf, 2.0])
@pytest.mark.parametrize("fit", ["pixels", "points"])
def test_a_rig_moved_as_a_whole_is_no_difference(range_m, fit):
    # Both fits recover an exact rigid motion (the closed form exactly; least squares
    # from it stays): what is left is round-off of the unprojection (~1e-9 px).
    shift = poses.Pose(poses.matrix_from_rotvec(np.array([0.01, -0.02, 0.005])),
                       np.array([0.003, 0.001, -0.002]))
    rig = _rig()
    for d in compare_rigs(rig, _moved(rig, shift), range_m, fit=fit, step_px=32):
        assert d.max_px < 1e-6


def test_a_focal_change_shows_by_its_radial_size():
    # fx, fy x (1 + 1e-3) about a centred principal point: no rotation can absorb a scale,
    # and by symmetry the fitted rotation is 0, so the difference at pixel q is
    # 1e-3 |q - c| (to the distortion's second order, < 1 % of it here).
    a, b = _rig(), _rig(focal=500.5)
    d = diff_rigs(CameraRig(a.cameras[:1]), CameraRig(b.cameras[:1]), step_px=32)
    left = d.cameras[0]
    radius = np.linalg.norm(left.grid_px - np.array([319.5, 239.5]), axis=-1)
    assert np.allclose(left.difference_px, 1e-3 * radius, rtol=0.02, atol=1e-3)
    assert np.degrees(np.linalg.norm(poses.rotvec_from_matrix(d.b_from_a[0].R))) < 1e-4


def test_the_pixel_fit_is_no_worse_than_the_closed_form():
    # The pixel fit minimizes the very sum of squares the RMS reports, from the closed
    # form's start: its RMS can only be lower (or equal, to the solver's 1e-12 tolerance).
    a, b = _rig(), _rig(focal=502.0, cx=322.0)
    for range_m in (math.inf, 1.5):
        pixels = compare_rigs(a, b, range_m, fit="pixels", step_px=32)
        points = compare_rigs(a, b, range_m, fit="points", step_px=32)
        assert sum(d.rms_px ** 2 for d in pixels) <= sum(d.rms_px ** 2 for d in points) + 1e-9


@pytest.mark.parametrize("change, match", [
    (lambda r: CameraRig(r.cameras[:1]), "cameras"),
    (lambda r: CameraRig((dataclasses.replace(r.cameras[0], image_size=(800, 600)),
                          r.cameras[1])), "imagers")])
def test_different_cameras_are_refused(change, match):
    with pytest.raises(InputError, match=match):
        diff_rigs(_rig(), change(_rig()))


def test_the_command_reads_rig_files_and_cameramodels(tmp_path, capsys, monkeypatch):
    pytest.importorskip("mrcal")
    from rigcal.calib.export import write_mrcal
    write_rig(tmp_path / "a.json", _rig())
    write_rig(tmp_path / "b.json", _rig(focal=500.5))
    write_mrcal(_rig(), tmp_path)                     # camera-0/1.cameramodel of rig A
    monkeypatch.chdir(tmp_path)
    assert main(["diff", "a.json", "b.json", "--step", "32", "-o", "d"]) == 0
    document = json.loads((tmp_path / "d" / "diff.json").read_text())
    assert [c["camera"] for c in document["cameras"]] == ["left", "right"]
    assert document["range"] == "inf"
    assert 0.1 < document["cameras"][0]["max_px"] < 0.5    # 1e-3 x the corner's 400 px
    assert (tmp_path / "d" / "diff.png").stat().st_size > 10_000
    assert "median px" in capsys.readouterr().out
    # a .cameramodel of the same camera: the same camera, to the file's precision
    assert main(["diff", "camera-1.cameramodel", "camera-1.cameramodel", "--range", "2",
                 "-o", "same"]) == 0
    document = json.loads((tmp_path / "same" / "diff.json").read_text())
    assert document["cameras"][0]["max_px"] < 1e-6


@pytest.mark.parametrize("args, named", [
    (("a.json", "missing.json"), "missing.json"),
    (("a.json", "junk.cameramodel"), "junk.cameramodel"),
    (("a.json", "one.json"), "cameras"),
    (("a.json", "a.json", "--range", "0"), "--range"),
    (("a.json", "a.json", "--step", "0"), "--step")])
def test_bad_inputs_exit_2_and_write_nothing(tmp_path, args, named, capsys, monkeypatch):
    write_rig(tmp_path / "a.json", _rig())
    write_rig(tmp_path / "one.json", CameraRig(_rig().cameras[:1]))
    (tmp_path / "junk.cameramodel").write_text("not a model\n")
    monkeypatch.chdir(tmp_path)
    assert main(["diff", *args, "-o", "out"]) == 2
    assert named in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
