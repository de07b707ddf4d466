"""The report in a real browser: headless Chromium loads every figure and shows the
JSON's numbers; a screenshot is left in test-artifacts/report.png.  Skipped when
Debian's chromium is not installed (scripts/setup.sh installs it)."""
from __future__ import annotations

import html
import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from rigcal.app.report import build_report
from rigcal.app.report_html import write_report
from rigcal.rig import synthetic
from rigcal.rig.evaluate import EvaluationOptions, evaluate, split_positions
from rigcal.rig.observations import from_arrays

REPO = Path(__file__).resolve().parent.parent

CHROMIUM = shutil.which("chromium")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed")
# No network, no background services, no profile outside the test's folder.
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run",
         "--disable-extensions", "--hide-scrollbars")
# Page's virtual time for the load event (ms): local files only, generous.
VIRTUAL_TIME_MS = 5000
# Chromium's own time limit (s): a hung browser fails the test rather than the suite.
CHROMIUM_TIMEOUT_S = 120


def chromium(profile, *args) -> subprocess.CompletedProcess:
    return subprocess.run([CHROMIUM, *FLAGS, f"--user-data-dir={profile}", *args],
                          capture_output=True, text=True, timeout=CHROMIUM_TIMEOUT_S)


@pytest.fixture(scope="module")
def written_report(tmp_path_factory):
    scene = synthetic.preset_scene("personnaz", seed=4, num_positions=6)
    pixels = synthetic.noisy_pixels(scene, sigma_px=0.25, seed=5)
    data = from_arrays(scene.spec.points(), np.where(scene.visible[..., None], pixels, np.nan),
                       models=[c.model for c in scene.cameras],
                       image_sizes=[c.image_size for c in scene.cameras])
    evaluation = evaluate(data, split_positions(6, held_out=[4, 5], seed=0),
                          EvaluationOptions(max_positions=3))
    folder = tmp_path_factory.mktemp("browser")
    index = write_report(build_report(data, evaluation, source="browser test"),
                         folder / "report")
    return folder, index


@pytest.fixture(scope="module")
def dom(written_report) -> str:
    folder, index = written_report
    run = chromium(folder / "profile", f"--virtual-time-budget={VIRTUAL_TIME_MS}",
                   "--dump-dom", index.as_uri())
    assert run.returncode == 0, run.stderr[-2000:]
    return run.stdout


@pytest.mark.slow
def test_every_figure_loads(written_report, dom):
    _, index = written_report
    images = re.findall(r"<img [^>]*>", dom)
    assert len(images) >= 11
    assert all('data-loaded="yes"' in image for image in images), images
    assert f'data-images="{len(images)} images, 0 broken"' in dom
    for source in re.findall(r'src="([^"]+)"', " ".join(images)):
        assert (index.parent / source).is_file()


def test_tables_hold_the_json_numbers(written_report, dom):
    _, index = written_report
    document = json.loads((index.parent / "evaluation.json").read_text())
    cells = {html.unescape(c) for c in re.findall(r"<td>([^<]*)</td>", dom)}
    checked = 0
    for row in document["rows"]:
        if row["status"] != "ok":
            continue
        assert f"{row['delta_m'] * 1e3:.3f}" in cells, row
        assert f"{row['sigma_m'] * 1e3:.4f}" in cells, row
        assert f"{row['reprojection_ave_px']:.3f}" in cells, row
        assert f"{row['reprojection_std_px']:.3f}" in cells, row
        checked += 1
    assert checked == 1 + 3 * 3  # ONE once, INITIAL/LM/SLM for k = 1..3


def test_screenshot_is_written_as_an_artifact(written_report):
    folder, index = written_report
    artifacts = REPO / "test-artifacts"
    artifacts.mkdir(exist_ok=True)
    shot = artifacts / "report.png"
    shot.unlink(missing_ok=True)
    run = chromium(folder / "profile-shot", f"--virtual-time-budget={VIRTUAL_TIME_MS}",
                   "--window-size=1280,5200", f"--screenshot={shot}", index.as_uri())
    assert run.returncode == 0, run.stderr[-2000:]
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
