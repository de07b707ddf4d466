"""rigcal.app.session: the resumable lab session (stages, manifests, interruption, bad sessions).

Small sessions keep this fast: 4 positions without images (observations.json, the
render's noisy truth) where detection is not the point; one 3-position rendered
session for the detection paths (corrupt image, missing camera, wrong target).
"""
from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rigcal.app.session import runner, stages
from rigcal.app.session.config import from_session, init_session, read_session
from rigcal.app.session.views import read_views
from rigcal.calib.camera import read_rig
from rigcal.errors import FileFormatError, InputError
from rigcal.rig import calibrate
from rigcal.rig.calibrate import RigOptions

RIGCAL = Path(sys.executable).with_name("rigcal")
QUIET = stages.RunOptions(progress=False, max_positions=2)
TO_SLM = stages.RunOptions(progress=False, max_positions=2, stop_after="SLM")
#: LM/SLM agree between runs to this relative tolerance, not bit for bit: Ceres
#: evaluates the Jacobian on several threads, which changes the order of sums, and a
#: 2-position problem's flattest direction amplifies that to ~3e-7 (seen under load).
#: A wrongly resumed stage would differ by far more (its start or data would change).
CERES_RTOL = 1e-5
#: Seconds a killed run is given to reach the stage it is killed in; a bound for a
#: stuck subprocess, not a timing assertion.
SUBPROCESS_LIMIT_S = 120


def _render(folder: Path, *, positions: int, images: bool) -> Path:
    command = [str(RIGCAL), "render", "--preset", "personnaz", "--positions", str(positions),
               "--supersample", "2", "-o", str(folder)] + ([] if images else ["--no-images"])
    subprocess.run(command, check=True, capture_output=True)
    return folder


@pytest.fixture(scope="module")
def observations_session(tmp_path_factory) -> Path:
    return _render(tmp_path_factory.mktemp("obs") / "s", positions=4, images=False)


@pytest.fixture(scope="module")
def finished_session(observations_session, tmp_path_factory) -> Path:
    """observations_session after one complete, uninterrupted run (the reference)."""
    folder = tmp_path_factory.mktemp("ref") / "s"
    shutil.copytree(observations_session, folder)
    runner.run_session(folder, QUIET, say=lambda m: None)
    return folder


@pytest.fixture(scope="module")
def image_session(tmp_path_factory) -> Path:
    """3 positions with images, detected once (later copies reuse the detection cache)."""
    folder = _render(tmp_path_factory.mktemp("img") / "s", positions=3, images=True)
    runner.run_session(folder, stages.RunOptions(progress=False, stop_after="detect"),
                        say=lambda m: None)
    return folder


def _copy(folder: Path, tmp_path: Path) -> Path:
    target = tmp_path / "s"
    shutil.copytree(folder, target)
    return target


def _states(outcomes) -> dict[str, str]:
    return {o.name: o.state for o in outcomes}


def _cameras(folder: Path, method: str = "SLM"):
    return read_rig(folder / "results" / method / "rig.json").cameras


def _assert_same_results(a: Path, b: Path) -> None:
    assert (a / "results/perview/views.json").read_bytes() == \
        (b / "results/perview/views.json").read_bytes()
    for ca, cb in zip(_cameras(a, "INITIAL"), _cameras(b, "INITIAL")):
        np.testing.assert_array_equal(ca.params, cb.params)  # no solver threads: exact
        np.testing.assert_array_equal(ca.cam_from_rig.R, cb.cam_from_rig.R)
    for method in ("LM", "SLM"):
        for ca, cb in zip(_cameras(a, method), _cameras(b, method)):
            np.testing.assert_allclose(ca.params, cb.params, rtol=CERES_RTOL)
            np.testing.assert_allclose(ca.cam_from_rig.t, cb.cam_from_rig.t, rtol=CERES_RTOL,
                                       atol=1e-12)  # metres


# ------------------------------------------------------------ the stages --

def test_initial_from_stored_views_equals_rig_calibrate_initial(finished_session):
    """The session splits INITIAL into per-view (parallel, stored) + the rest; the rig
    must be exactly rig.calibrate.initial's."""
    data = from_session(finished_session)
    direct = calibrate.initial(data, RigOptions(method="INITIAL"))
    stored = read_views(read_session(finished_session), data)
    staged = calibrate.initial_from_views(data, stored.views, RigOptions(method="INITIAL"),
                                          warnings=stored.warnings)
    for a, b in zip(direct.rig.cameras, staged.rig.cameras):
        np.testing.assert_array_equal(a.params, b.params)
        np.testing.assert_array_equal(a.cam_from_rig.t, b.cam_from_rig.t)
    np.testing.assert_array_equal(direct.rig_from_target.t, staged.rig_from_target.t)
    assert direct.warnings == staged.warnings


def test_a_complete_run_writes_every_stage_and_a_rerun_redoes_nothing(finished_session):
    for path in ("results/perview/views.json", "results/SLM/rig.json",
                 "results/evaluation.json", "report/index.html", "export"):
        assert (finished_session / path).exists(), path
    manifest = json.loads((finished_session / "manifests/SLM.json").read_text())
    assert manifest["format"] == "rigcal-stage" and "observations.json" in manifest["inputs"]
    again = runner.run_session(finished_session, QUIET, say=lambda m: None)
    assert set(_states(again).values()) <= {"up to date", "skipped"}
    assert _states(again)["detect"] == "skipped"  # no images: observations.json is used


def test_only_stages_whose_inputs_changed_rerun(finished_session, tmp_path):
    folder = _copy(finished_session, tmp_path)
    os.utime(folder / "observations.json")  # a newer time alone changes nothing
    assert set(_states(runner.run_session(folder, QUIET, say=lambda m: None)).values()) <= \
        {"up to date", "skipped"}
    document = json.loads((folder / "observations.json").read_text())
    document["views"][0]["pixels"][0][0] += 0.05  # one observation moved by 0.05 px
    (folder / "observations.json").write_text(json.dumps(document))
    status = {s.name: s for s in runner.session_status(folder, QUIET)}
    assert status["perview"].state == "to run" and "observations.json" in status["perview"].why
    assert status["evaluate"].state == "to run" and status["export"].state == "done"
    states = _states(runner.run_session(folder, TO_SLM, say=lambda m: None))
    assert states["perview"] == states["SLM"] == "ran"


def test_changed_options_rerun_only_the_stages_they_concern(finished_session, tmp_path):
    folder = _copy(finished_session, tmp_path)
    options = stages.RunOptions(progress=False, max_positions=2, held_out_fraction=0.5)
    states = _states(runner.run_session(folder, options, say=lambda m: None))
    assert states["SLM"] == "up to date" and states["evaluate"] == "ran"


def test_changed_calibration_options_rerun_the_solves(finished_session, tmp_path):
    """`session run --no-regularization` (RunOptions.calibration) is an option of the
    solves: SLM reruns with it, unlike with the evaluation's options alone."""
    folder = _copy(finished_session, tmp_path)
    options = dataclasses.replace(TO_SLM, calibration=RigOptions(regularize=False))
    states = _states(runner.run_session(folder, options, say=lambda m: None))
    assert states["LM"] == states["SLM"] == "ran"
    states = _states(runner.run_session(folder, options, say=lambda m: None))
    assert states["SLM"] == "up to date"


def test_a_modified_output_is_detected_and_redone(finished_session, tmp_path):
    folder = _copy(finished_session, tmp_path)
    (folder / "results/LM/rig.json").write_text("{ half a file")
    status = {s.name: s for s in runner.session_status(folder, QUIET)}
    assert "results/LM/rig.json" in status["LM"].why
    states = _states(runner.run_session(folder, TO_SLM, say=lambda m: None))
    assert states["LM"] == "ran" and states["INITIAL"] == states["SLM"] == "up to date"
    read_rig(folder / "results/LM/rig.json")  # readable again


# ---------------------------------------------------------- interruption --

def _run_and_kill(folder: Path, *, after_manifest: str, sig: int) -> int:
    """Starts `rigcal session run` and sends `sig` once manifests/<after>.json exists."""
    # The run pauses after `after_manifest` (a test hook), so the signal lands there.
    environment = {**os.environ, runner.PAUSE_AFTER_ENV: after_manifest}
    # SIGINT as the default in the child: a shell without job control starts background
    # commands with SIGINT ignored, and Python keeps an ignored SIGINT ignored.
    process = subprocess.Popen([str(RIGCAL), "session", "run", str(folder), "--no-progress",
                                "--max-positions", "2", "--until", "SLM"], stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL, env=environment,
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    manifest = folder / "manifests" / f"{after_manifest}.json"
    deadline = time.monotonic() + SUBPROCESS_LIMIT_S
    while not manifest.exists() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    process.send_signal(sig)
    return process.wait(timeout=SUBPROCESS_LIMIT_S)


@pytest.mark.parametrize("sig, after", [(signal.SIGKILL, "perview"),
                                        (signal.SIGINT, "INITIAL"),
                                        (signal.SIGTERM, "LM")])
@pytest.mark.slow
def test_killed_and_rerun_gives_the_uninterrupted_result(observations_session,
                                                         finished_session, tmp_path, sig,
                                                         after):
    folder = _copy(observations_session, tmp_path)
    code = _run_and_kill(folder, after_manifest=after, sig=sig)
    assert code != 0, "the run finished before it could be interrupted"
    if sig != signal.SIGKILL:
        assert code == 130  # rigcal's "interrupted" exit code
        assert not list(folder.rglob(".*.tmp")), "temporary files left behind"
    # What finished before the signal is kept and not redone.
    messages = []
    states = _states(runner.run_session(folder, TO_SLM, say=messages.append))
    assert states[after] == "up to date" and states["perview"] == "up to date"
    assert not list(folder.rglob(".*.tmp"))
    _assert_same_results(folder, finished_session)


def test_an_interruption_inside_a_stage_keeps_the_previous_outputs(finished_session,
                                                                   tmp_path, monkeypatch):
    folder = _copy(finished_session, tmp_path)
    (folder / "manifests/SLM.json").unlink()  # SLM must rerun
    before = (folder / "results/SLM/rig.json").read_bytes()

    def interrupted(ctx):
        raise KeyboardInterrupt  # as SIGINT would, mid-stage
    replaced = tuple(s if s.name != "SLM" else stages.Stage(s.name, s.summary, s.inputs,
                                                            s.options, interrupted)
                     for s in stages.STAGES)
    monkeypatch.setattr(stages, "STAGES", replaced)
    with pytest.raises(KeyboardInterrupt):
        runner.run_session(folder, TO_SLM, say=lambda m: None)
    assert (folder / "results/SLM/rig.json").read_bytes() == before
    assert not (folder / "manifests/SLM.json").exists()
    monkeypatch.undo()
    states = _states(runner.run_session(folder, TO_SLM, say=lambda m: None))
    assert states["SLM"] == "ran" and states["LM"] == "up to date"


def test_a_second_concurrent_run_is_refused(finished_session, tmp_path):
    import fcntl
    folder = _copy(finished_session, tmp_path)
    with open(folder / ".lock", "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        with pytest.raises(InputError, match="another `rigcal session run`"):
            runner.run_session(folder, QUIET, say=lambda m: None)


# ---------------------------------------------------- sessions with images --

@pytest.mark.slow
def test_a_corrupt_image_is_reported_and_every_valid_view_is_used(image_session, tmp_path):
    folder = _copy(image_session, tmp_path)
    (folder / "images/cam1/pos001.png").write_bytes(b"\x89PNG\r\n\x1a\n not really")
    messages = []
    states = _states(runner.run_session(
        folder, stages.RunOptions(progress=False, stop_after="perview"), say=messages.append))
    assert states["perview"] == "ran"
    warning = next(m for m in messages if m.startswith("warning") and "pos001.png" in m)
    assert "not an image OpenCV can read" in warning and "cam1" in warning
    views = json.loads((folder / "results/perview/views.json").read_text())["views"]
    seen = {(v["camera"], v["position"]) for v in views}
    assert ("cam1", "pos001") not in seen and ("cam0", "pos001") in seen
    assert len(list((folder / "detections/cam1").glob("*.json"))) == 2


def test_a_missing_camera_folder_names_it_and_keeps_the_other_detections(image_session,
                                                                         tmp_path):
    folder = _copy(image_session, tmp_path)
    shutil.rmtree(folder / "images/cam1")
    with pytest.raises(InputError, match=r"camera 'cam1': no image folder .*images/cam1"):
        runner.run_session(folder, QUIET, say=lambda m: None)
    assert len(list((folder / "detections/cam0").glob("*.json"))) == 3


def test_a_wrong_target_spec_is_a_clear_error(image_session, tmp_path):
    folder = _copy(image_session, tmp_path)
    from rigcal.targets.specs.loader import format_spec, resolve_spec
    # An AprilGrid spec for images of disks: nothing decodes.
    (folder / "target.yaml").write_text(format_spec(resolve_spec("aprilgrid_6x6")))
    with pytest.raises(InputError, match="wrong target spec"):
        runner.run_session(folder, QUIET, say=lambda m: None)


def test_an_unreadable_target_spec_names_the_file(image_session, tmp_path):
    folder = _copy(image_session, tmp_path)
    (folder / "target.yaml").write_text("kind: [unclosed\n")
    with pytest.raises(InputError, match="target.yaml"):
        runner.run_session(folder, QUIET, say=lambda m: None)


def test_init_from_a_folder_of_camera_folders(image_session, tmp_path):
    config = init_session(tmp_path / "lab", images=image_session / "images",
                                  target=str(image_session / "target.yaml"),
                                  models=["personnaz"])
    assert [c.name for c in config.cameras] == ["cam0", "cam1"]
    assert config.cameras[0].image_size == (768, 576)
    assert config.cameras[1].image_folder.resolve() == (image_session / "images/cam1").resolve()
    assert (tmp_path / "lab/target.yaml").is_file()


# ----------------------------------------------------------- bad inputs --

def _session_yaml(folder: Path, text: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "session.yaml").write_text(text)
    return folder


GOOD_CAMERA = "cameras: [{name: cam0, model: pinhole, image_size: [640, 480]}]\n"
HEADER = "format: rigcal-session\nversion: 1\n"
BAD_SESSIONS = [
    (None, InputError, "not a session folder"),
    ("cameras: [unclosed\n", FileFormatError, r"session.yaml:\d+: not valid YAML"),
    ("format: something-else\n", FileFormatError, "field 'format'"),
    ("format: rigcal-session\ntarget: t.yaml\n" + GOOD_CAMERA, FileFormatError,
     "field 'version'"),
    ("format: rigcal-session\nversion: 42\ntarget: t.yaml\n" + GOOD_CAMERA, FileFormatError,
     "session.yaml:2: field 'version': unsupported version 42"),
    (HEADER + "target: t.yaml\ncameras: []\n", FileFormatError, "field 'cameras'"),
    (HEADER + "target: t.yaml\ncameras: [{name: c, model: pinhole}]\n",
     FileFormatError, r"session.yaml:4: field 'cameras\[0\].image_size'"),
    (HEADER + "target: t.yaml\ncameras: [{name: c, image_size: [640, 480]}]\n",
     FileFormatError, r"session.yaml:4: field 'cameras\[0\].model'"),
    (HEADER + GOOD_CAMERA, FileFormatError, "field 'target'"),
    (HEADER + "target: t.yaml\nimage_folders: [a, b]\n" + GOOD_CAMERA,
     FileFormatError, "session.yaml:4: field 'image_folders'"),
]


@pytest.mark.parametrize("text, error, message", BAD_SESSIONS)
def test_bad_session_files_name_the_file_and_field(tmp_path, text, error, message):
    folder = tmp_path / "s"
    if text is not None:
        _session_yaml(folder, text)
    with pytest.raises(error, match=message) as raised:
        read_session(folder)
    assert type(raised.value) is error


BAD_INITS = [
    ({"images": "missing"}, "is not a folder"),
    ({"images": "empty"}, "no subfolder with images"),
    ({"models": ["pinhole", "pinhole", "pinhole"]}, "--models"),
    ({"models": ["no_such_model"]}, "no_such_model"),
    ({"target": "no_such_target"}, "no_such_target"),
]


@pytest.mark.parametrize("change, message", BAD_INITS)
def test_bad_init_arguments(image_session, tmp_path, change, message):
    (tmp_path / "empty").mkdir()
    arguments = {"images": image_session / "images",
                 "target": str(image_session / "target.yaml"), "models": ["personnaz"],
                 **change}
    if isinstance(arguments["images"], str):
        arguments["images"] = tmp_path / arguments["images"]
    with pytest.raises((InputError, ValueError), match=message):
        init_session(tmp_path / "lab", **arguments)


@pytest.mark.parametrize("kwargs, argument", [({"source": "camera"}, "--source"),
                                              ({"stop_after": "BA"}, "--until")])
def test_bad_run_options(kwargs, argument):
    with pytest.raises(InputError, match=argument):
        stages.RunOptions(**kwargs)


def test_observations_source_without_observations_file(image_session, tmp_path):
    folder = _copy(image_session, tmp_path)
    (folder / "observations.json").unlink()
    with pytest.raises(InputError, match="no observations file"):
        runner.run_session(folder, stages.RunOptions(progress=False, source="observations"),
                            say=lambda m: None)


def test_cli_status_and_run_exit_codes(finished_session, tmp_path):
    status = subprocess.run([str(RIGCAL), "session", "status", str(finished_session),
                             "--max-positions", "2"], capture_output=True, text=True)
    assert status.returncode == 0 and "SLM" in status.stdout and "done" in status.stdout
    bad = subprocess.run([str(RIGCAL), "session", "run", str(tmp_path / "none")],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "not a session folder" in bad.stderr


@pytest.mark.parametrize("stage, goes_on", [("LM", True), ("SLM", False)])
def test_a_refused_comparison_method_does_not_stop_the_session(finished_session, tmp_path,
                                                               monkeypatch, stage, goes_on):
    """LM is a comparison only: refused as implausible, it is said and the run goes on to
    SLM (its manifest removed: status says to run it); SLM, which later stages read, is
    not: its refusal stops the run."""
    from rigcal.rig.plausibility import ImplausibleCalibration
    folder = _copy(finished_session, tmp_path)
    for name in ("LM", "SLM"):
        (folder / f"manifests/{name}.json").unlink()

    def refused(ctx):
        raise ImplausibleCalibration("LM calibration is implausible: test", source="calibration")
    replaced = tuple(dataclasses.replace(s, run=refused) if s.name == stage else s
                     for s in stages.STAGES)
    monkeypatch.setattr(stages, "STAGES", replaced)
    said = []
    if not goes_on:
        with pytest.raises(ImplausibleCalibration):
            runner.run_session(folder, TO_SLM, say=said.append)
        return
    states = _states(runner.run_session(folder, TO_SLM, say=said.append))
    assert states["LM"] == "refused" and states["SLM"] == "ran"
    assert any("LM: refused" in line for line in said)
    assert not (folder / "manifests/LM.json").exists()
