"""`detect -> rig -> evaluate -> report` on real stereo rigs, as a user runs them: the
defaults only (plus the pairing of left01/right01), every command's output the next one's
input.  Skips when ../shared/data is absent."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytestmark = [pytest.mark.realdata, pytest.mark.slow]

# folder: (spec YAML, the unit the tables must use)
RIGS = {
    # OpenCV's sample: 9x6 inner corners, square size unknown (its sample uses 1.0)
    "opencv-stereo-chessboard": ("kind: chessboard\ncols: 9\nrows: 6\nsquareSize: 1\n"
                                 "units: square\nmargin: 0\n", "squares"),
    # BoofCV's Bumblebee2: 7x5 squares of 30 mm (info.txt) = 6x4 inner corners
    "boofcv-stereo-calibration/Bumblebee2_Chess": (
        "kind: chessboard\ncols: 6\nrows: 4\nsquareSize: 30\nunits: mm\nmargin: 0\n", "mm"),
}


def rigcal(*args, returncode=0):
    run = subprocess.run([sys.executable, "-m", "rigcal", *map(str, args)],
                         capture_output=True, text=True)
    assert run.returncode == returncode, run.stderr
    assert "Warning" not in run.stderr, run.stderr     # matplotlib's, numpy's
    return run


@pytest.mark.parametrize("name", sorted(RIGS))
def test_detect_rig_evaluate_report_with_defaults(shared_data, tmp_path, name):
    folder = shared_data / name
    if not folder.is_dir():
        pytest.skip(f"{name} not present")
    spec_text, unit = RIGS[name]
    spec = tmp_path / "target.yaml"
    spec.write_text(spec_text)
    cameras = []
    for camera in ("left", "right"):
        rigcal("detect", *sorted(folder.glob(f"{camera}*.jpg")), "--target", spec,
               "-o", tmp_path / camera, "--jobs", "2")
        cameras.append(tmp_path / camera)
    inputs = ["--detections", *cameras, "--target", spec, "--position-key", r"(\d+)\.jpg$"]
    rigcal("rig", *inputs, "-o", tmp_path / "rig")
    rigcal("evaluate", *inputs, "-o", tmp_path / "evaluation.json")
    report = rigcal("report", *inputs, "-o", tmp_path / "report")

    evaluation = json.loads((tmp_path / "evaluation.json").read_text())
    assert evaluation["units"]["delta_m"] == ("square" if unit == "squares" else "m")
    ok = [r for r in evaluation["rows"] if r["delta_m"] is not None]
    assert {r["method"] for r in ok} >= {"INITIAL", "LM", "SLM"}
    # a plane needs 3 views per camera: k = 1, 2 are not run, each with its reason
    assert [n["num_positions"] for n in evaluation["not_run"]] == [1, 2]
    assert min(r["num_positions"] for r in ok) == 3
    tables = (tmp_path / "evaluation.md").read_text()
    assert f"held-out positions, {unit}" in tables and "| ONE |" not in tables

    # the report's parameters are the full calibration's, the one `rig` wrote
    ours = json.loads((tmp_path / "report" / "calibration.json").read_text())
    rig = json.loads((tmp_path / "rig" / "calibration-SLM.json").read_text())
    for a, b in zip(ours["cameras"], rig["cameras"]):
        assert a["params"]["fx"] == pytest.approx(b["params"]["fx"], rel=1e-9)
    assert len(ours["rig_from_target"]) == len(rig["rig_from_target"])
    page = (tmp_path / "report" / "index.html").read_text()
    assert f"({unit})" in page and "Not evaluated at k = 1" in report.stdout

    # K = 2 leaves nothing a plane can be calibrated from: said per k, exit code 2
    refused = rigcal("evaluate", *inputs, "--max-positions", "2", returncode=2)
    assert "nothing could be evaluated" in refused.stderr
    assert "k = 1: not run" in refused.stderr and "k = 2: not run" in refused.stderr
