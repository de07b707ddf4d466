"""`rigcal uncertainty`: a rendered session (observations only), the defaults and chosen
ranges; bad options refused with exit code 2 before anything is written."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from rigcal.app.cli import main


def _rigcal(*args, cwd):
    return subprocess.run([sys.executable, "-m", "rigcal", *args], capture_output=True,
                          text=True, cwd=cwd)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    folder = tmp_path_factory.mktemp("unc")
    run = _rigcal("render", "--preset", "personnaz", "--positions", "8", "--no-images",
                  "-o", "s", cwd=folder)
    assert run.returncode == 0, run.stderr
    return folder


def test_chosen_camera_and_ranges(session):
    run = _rigcal("uncertainty", "s", "--camera", "1", "--range", "1,5,inf", "--step", "64",
                  "-o", "u", cwd=session)
    assert run.returncode == 0, run.stderr
    document = json.loads((session / "u" / "uncertainty.json").read_text())
    assert [(m["camera"], m["range"]) for m in document["maps"]] == \
        [("cam1", 1.0), ("cam1", 5.0), ("cam1", "inf")]
    for m in document["maps"]:
        # the renderer's noise is 0.1 px: a calibration from 8 positions predicts its
        # projection within a few times that, never 0 and never pixels
        assert 0.01 < m["centre_px"] <= m["median_px"] * 2 and m["worst_px"] < 2.0
        assert len(m["std_px"]) == len(m["grid_y"]) and len(m["std_px"][0]) == len(m["grid_x"])
    assert (session / "u" / "uncertainty.png").stat().st_size > 10_000
    assert "cam1 at 5 m: centre" in run.stdout and "worst per region" in run.stdout


@pytest.mark.parametrize("args, named", [
    (("--range", "1,0"), "--range"), (("--range", "near"), "--range"),
    (("--camera", "2"), "--camera"), (("--method", "INITIAL"), "--method"),
    (("--step", "0"), "--step"), (("--loss", "huber"), "--loss")])
def test_bad_options_exit_2_and_write_nothing(session, args, named, capsys):
    out = session / "bad"
    assert main(["uncertainty", str(session / "s"), *args, "-o", str(out)]) == 2
    assert named in capsys.readouterr().err
    assert not out.exists()
