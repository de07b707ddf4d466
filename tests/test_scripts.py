"""scripts/: shellcheck-clean, -h usage with a real example, exit codes, and the
lab-session path end to end (the demo's: render → lab-session.sh → report)."""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SCRIPTS = ["lab-session.sh", "calibrate-rig.sh", "reconstruct.sh", "demo.sh"]
USER_SCRIPTS = SCRIPTS[:3]
RIGCAL = Path(sys.executable).with_name("rigcal")


def _script(name: str, *args: str, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([str(REPO / "scripts" / name), *args], capture_output=True,
                          text=True, env={"PATH": "/usr/bin:/bin", "RIGCAL": str(RIGCAL)},
                          **kwargs)


@pytest.mark.skipif(shutil.which("shellcheck") is None, reason="shellcheck not installed "
                    "(Debian package shellcheck; make setup installs it)")
@pytest.mark.parametrize("name", SCRIPTS)
def test_shellcheck_clean(name):
    result = subprocess.run(["shellcheck", str(REPO / "scripts" / name)], capture_output=True,
                            text=True)
    assert result.returncode == 0, result.stdout


@pytest.mark.parametrize("name", SCRIPTS)
def test_strict_mode(name):
    assert "set -euo pipefail" in (REPO / "scripts" / name).read_text()


@pytest.mark.parametrize("name", USER_SCRIPTS)
def test_help_shows_usage_a_real_example_and_exit_codes(name):
    result = _script(name, "-h")
    assert result.returncode == 0
    assert result.stdout.startswith(f"Usage: scripts/{name}")
    assert f"  scripts/{name} " in result.stdout.split("Example:")[1]
    assert "Exit codes:" in result.stdout


@pytest.mark.parametrize("name", USER_SCRIPTS)
def test_unknown_option_is_exit_code_2_with_a_message(name):
    result = _script(name, "--no-such-option")
    assert result.returncode == 2
    assert f"{name}: error: unknown option --no-such-option" in result.stderr


@pytest.mark.parametrize("name, args, message", [
    ("lab-session.sh", [], "give a SESSION folder"),
    ("lab-session.sh", ["--images", "/nonexistent", "/tmp/x"], "--images needs --target"),
    ("lab-session.sh", ["--capture", "zero", "/tmp/x"], "--capture needs a positive number"),
    ("calibrate-rig.sh", ["--target", "camcal_planes_7x6", "-o", "/tmp/x", "a"],
     "at least two camera folders"),
    ("reconstruct.sh", ["/nonexistent-rig.json", "a.png", "b.png"], "no rig file"),
    ("reconstruct.sh", ["rig.json", "a.png", "b.png", "c.png"], "LEFT RIGHT pairs"),
])
def test_bad_arguments_are_named(name, args, message):
    result = _script(name, *args)
    assert result.returncode == 2 and message in result.stderr


def test_capture_without_a_camera_is_skipped_cleanly(tmp_path):
    """No /dev/video* here: capture says so and exits 3 when there is nothing else."""
    if list(Path("/dev").glob("video*")):
        pytest.skip("this machine has a camera")
    result = _script("lab-session.sh", "--capture", "2", "--target", "camcal_planes_7x6",
                     str(tmp_path / "s"))
    assert result.returncode == 3
    assert "no camera found: capture skipped" in result.stderr


@pytest.fixture(scope="module")
def demo_session(tmp_path_factory) -> Path:
    """The demo's session, small: 3 rendered positions, then lab-session.sh on it."""
    folder = tmp_path_factory.mktemp("demo") / "s"
    subprocess.run([str(RIGCAL), "render", "--preset", "personnaz", "--positions", "3",
                    "--supersample", "2", "-o", str(folder)], check=True, capture_output=True)
    result = _script("lab-session.sh", "--jobs", "2", str(folder))
    assert result.returncode == 0, result.stderr[-2000:]
    return folder


@pytest.mark.slow
def test_the_demo_session_runs_every_stage_and_reports(demo_session):
    for path in ("detections/cam0", "detections/cam1", "results/perview/views.json",
                 "results/SLM/rig.json", "results/evaluation.json", "export"):
        assert (demo_session / path).exists(), path
    if (demo_session / "manifests/report.json").exists():
        assert (demo_session / "report/index.html").is_file()


def test_a_rerun_of_the_lab_session_redoes_nothing(demo_session):
    result = _script("lab-session.sh", str(demo_session))
    assert result.returncode == 0
    assert "0 stage(s) ran" in result.stdout


@pytest.mark.slow
def test_calibrate_rig_from_camera_folders(demo_session, tmp_path):
    # The session's detection files hit rigcal detect's content-hash cache: no re-detection.
    shutil.copytree(demo_session / "detections", tmp_path / "detections")
    result = _script("calibrate-rig.sh", "--target", str(demo_session / "target.yaml"),
                     "--models", "personnaz", "--method", "INITIAL", "-o", str(tmp_path),
                     str(demo_session / "images/cam0"), str(demo_session / "images/cam1"))
    assert result.returncode == 0, result.stderr[-2000:]
    assert (tmp_path / "rig.json").is_file() and (tmp_path / "export").is_dir()


def test_reconstruct_from_the_session_rig(demo_session, tmp_path):
    left = sorted((demo_session / "detections/cam0").glob("pos000.*.json"))
    right = sorted((demo_session / "detections/cam1").glob("pos000.*.json"))
    result = _script("reconstruct.sh", "-o", str(tmp_path), str(demo_session),
                     str(left[0]), str(right[0]))
    assert result.returncode == 0, result.stderr[-2000:]
    assert list(tmp_path.rglob("*.ply"))
