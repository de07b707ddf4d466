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
