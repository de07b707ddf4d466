"""rigcal weak-calibrate / upgrade end to end on a synthetic rig (the commands are
called through their Command objects, as `rigcal` would)."""
from __future__ import annotations

import argparse

import numpy as np
import pytest

from rigcal.app.commands import weak as cli
from rigcal.app.pipeline.weak import read_weak_rig
from rigcal.errors import InputError
from rigcal.recon.weak.synthetic import make_scene, matches_text

#: 0.1 px noise, 3 positions: absolute points in camera 0's frame within 3 cm of
#: truth at 2.5 m (they inherit the recovered principal point's error: ~1.8 cm seen).
POINTS_M = 0.03


def _run(name: str, argv: list[str]) -> int:
    command = next(c for c in cli.COMMANDS if c.name == name)
    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    return command.run(parser.parse_args(argv))


def test_weak_calibrate_then_upgrade(tmp_path):
    import mrcal
    scene = make_scene(positions=3, points=30, noise_px=0.1, seed=1)
    matches = tmp_path / "m.vnl"
    matches.write_text(matches_text(scene))
    weak = tmp_path / "weak.json"
    assert _run("weak-calibrate", [str(matches), "-o", str(weak),
                                   "--image-size", "640", "480"]) == 0
    metres = float(np.linalg.norm(scene.points[0] - scene.points[5]))
    out = tmp_path / "out"
    assert _run("upgrade", [str(matches), "--weak", str(weak), "-o", str(out),
                            "--length", "0", "5", str(metres)]) == 0
    table = np.loadtxt(out / "points.vnl")
    assert np.max(np.abs(table[:, 1:] - scene.points)) < POINTS_M
    model = mrcal.cameramodel(str(out / "camera-1.cameramodel"))
    fx = model.intrinsics()[1][0]
    assert fx == pytest.approx(scene.K[1, 0, 0], rel=0.01)


def test_bad_weak_file(tmp_path):
    path = tmp_path / "w.json"
    path.write_text('{"format": "something"}')
    with pytest.raises(InputError, match="w.json: field 'format'"):
        read_weak_rig(path)


def test_upgrade_in_disparity_space(tmp_path):
    """--space disparity on a rectified rig: no weak rig file, (x, y, d, 1) positions."""
    scene = make_scene(positions=3, points=30, noise_px=0.1, seed=1, rectified=True)
    matches = tmp_path / "m.vnl"
    matches.write_text(matches_text(scene))
    metres = float(np.linalg.norm(scene.points[0] - scene.points[5]))
    out = tmp_path / "out"
    assert _run("upgrade", [str(matches), "--space", "disparity", "--image-size", "640",
                            "480", "-o", str(out), "--length", "0", "5", str(metres)]) == 0
    table = np.loadtxt(out / "points.vnl")
    assert np.max(np.abs(table[:, 1:] - scene.points)) < POINTS_M


@pytest.mark.parametrize("argv, message", [
    (["--space", "disparity"], "--image-size"),
    ([], "--weak"),
])
def test_upgrade_missing_options(tmp_path, argv, message):
    scene = make_scene(positions=2, points=10, seed=1, rectified=True)
    matches = tmp_path / "m.vnl"
    matches.write_text(matches_text(scene))
    with pytest.raises(InputError, match=message):
        _run("upgrade", [str(matches), "-o", str(tmp_path / "out")] + argv)


def _lenses(folder, k1: float, focal: float = 800.0) -> list[str]:
    """Two opencv4 .cameramodel files of 640x480 lenses with radial distortion k1."""
    from rigcal.calib.camera import Camera, CameraRig
    from rigcal.calib.export import write_mrcal
    cameras = tuple(Camera(f"lens-{c}", "opencv4",
                           np.array([focal, focal, 320, 240, k1, 0, 0, 0]), (640, 480))
                    for c in (0, 1))
    folder.mkdir(exist_ok=True)
    write_mrcal(CameraRig(cameras), folder, prefix="lens-")
    return [str(folder / f"lens-{c}.cameramodel") for c in (0, 1)]


def test_upgrade_states_its_assumptions(tmp_path, capsys):
    scene = make_scene(positions=3, points=30, noise_px=0.1, seed=1)
    matches = tmp_path / "m.vnl"
    matches.write_text(matches_text(scene))
    weak = tmp_path / "weak.json"
    _run("weak-calibrate", [str(matches), "-o", str(weak), "--image-size", "640", "480"])
    assert _run("upgrade", [str(matches), "--weak", str(weak), "-o", str(tmp_path / "out"),
                            "--zero-skew"]) == 0
    printed = capsys.readouterr().out
    assert "assumed: zero skew\n" in printed
    assert "predicted 1 sigma" in printed and "pairs of positions: 0-1, 0-2, 1-2" in printed
    # The scene's pixels are not square (fy / fx = 0.98, 1.01): that assumption is refused.
    with pytest.raises(InputError, match="image residuals"):
        _run("upgrade", [str(matches), "--weak", str(weak), "-o", str(tmp_path / "out2"),
                         "--zero-skew", "--square-pixels"])


def test_undistortion_must_match_the_weak_rig(tmp_path, capsys):
    """weak-calibrate --undistort records its pinhole; the upgrade refuses matches
    undistorted otherwise (exit code 2 from rigcal), and states the assumption."""
    scene = make_scene(positions=3, points=30, noise_px=0.0, seed=1)
    matches = tmp_path / "m.vnl"
    matches.write_text(matches_text(scene))
    lenses = _lenses(tmp_path, 0.0)
    weak = tmp_path / "weak.json"
    _run("weak-calibrate", [str(matches), "-o", str(weak), "--image-size", "640", "480",
                            "--undistort", *lenses])
    assert "the lens distortion is assumed" in capsys.readouterr().out
    with pytest.raises(InputError, match="--undistort: the weak rig .* undistorted points"):
        _run("upgrade", [str(matches), "--weak", str(weak), "-o", str(tmp_path / "out")])
    with pytest.raises(InputError, match="--undistort: differs from the weak rig"):
        _run("upgrade", [str(matches), "--weak", str(weak), "-o", str(tmp_path / "out"),
                         "--undistort", *_lenses(tmp_path / "other", 0.0, focal=700.0)])
    assert not (tmp_path / "out").exists()
    # Without distortion the undistorted pixels are the lens's own pinhole's: the same rig.
    assert _run("upgrade", [str(matches), "--weak", str(weak), "-o", str(tmp_path / "out"),
                            "--undistort", *lenses]) == 0
