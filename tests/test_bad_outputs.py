"""Bad output paths: every writing command x every kind of bad path exits 2 with a
message naming the argument, before any work and without creating anything; a command
that fails after its output folder was created removes that folder; an error while
writing (disk full) keeps the previous file and leaves no temporary."""
from __future__ import annotations

import errno
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from rigcal import fileio
from rigcal.app import cli
from rigcal.app.cli import EXIT_BAD_INPUT, main
from rigcal.calib.camera import Camera, CameraRig, write_rig
from rigcal.calib.poses import Pose


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> dict[str, Path]:
    """Valid inputs of the writing commands, made with the project's own writers.  The
    output checks come before any input is read, so none of these is read by the
    bad-output cases: a slow input (detections, a CamCal set-up) is an empty file."""
    from rigcal.recon.stratified import synthetic as urban
    from rigcal.recon.vnl import write_matches
    from rigcal.recon.weak.synthetic import make_scene, matches_text
    root = tmp_path_factory.mktemp("inputs")
    assert main(["render", "--preset", "personnaz", "--no-images", "--positions", "3",
                 "-o", str(root / "session")]) == 0
    rig = CameraRig(tuple(Camera(f"c{i}", "pinhole", [500.0, 500.0, 320.0, 240.0], (640, 480),
                                 Pose(np.eye(3), np.array([-0.1 * i, 0.0, 0.0])))
                          for i in range(2)))
    write_rig(root / "rig.json", rig)
    (root / "images" / "cam0").mkdir(parents=True)
    cv2.imwrite(str(root / "images" / "cam0" / "pos000.png"), np.full((64, 64), 200, np.uint8))
    write_matches(root / "matches.vnl", ["c0", "c1"], ["p0", "p1"],
                  np.array([[[100.0, 100.0], [200.0, 150.0]], [[90.0, 100.0], [190.0, 150.0]]]))
    (root / "weak-matches.vnl").write_text(matches_text(make_scene(positions=2, points=20)))
    (root / "weak.json").write_text("{}\n")
    paths = urban.write_inputs(urban.urban_scene(urban.SceneOptions(views=3, facade_points=10)),
                               root / "urban")
    (root / "detections").mkdir()
    (root / "setup.ex").write_text("")
    return {"root": root, "session": root / "session", "rig": root / "rig.json",
            "image": root / "images" / "cam0" / "pos000.png", "images": root / "images",
            "matches": root / "matches.vnl", "weak_matches": root / "weak-matches.vnl",
            "weak": root / "weak.json", "detections": root / "detections",
            "setup": root / "setup.ex", **paths}


def _argv(command: str, i: dict[str, Path], out: str) -> list[str]:
    """The command line of `command` (an id of WRITERS) writing to `out`."""
    s = {k: str(v) for k, v in i.items()}
    return {
        "target print": ["target", "print", "aprilgrid_6x6", "-o", out],
        "detect": ["detect", s["image"], "--target", "chessboard_9x6", "-o", out],
        "camcal": ["camcal", "-i", s["image"], "-g", s["setup"], "-r", out],
        "calibrate": ["calibrate", s["detections"], "--target", "chessboard_9x6", "--out", out],
        "render": ["render", "--preset", "personnaz", "--no-images", "-o", out],
        "rig": ["rig", s["session"], "--method", "ONE", "-o", out],
        "export": ["export", s["rig"], "-o", out],
        "evaluate": ["evaluate", s["session"], "-o", out],
        "report": ["report", s["session"], "-o", out],
        "session init": ["session", "init", out, "--images", s["images"], "--target",
                         "chessboard_9x6"],
        "session run": ["session", "run", out],
        "session capture": ["session", "capture", out, "--frames", "1"],
        "reconstruct": ["reconstruct", s["rig"], "--points", s["matches"], "-o", out],
        "weak-calibrate": ["weak-calibrate", s["weak_matches"], "--image-size", "640", "480",
                           "-o", out],
        "upgrade": ["upgrade", s["weak_matches"], "--weak", s["weak"], "-o", out],
        "stratify": ["stratify", s["tracks"], "--segments", s["segments"], "--directions",
                     s["directions"], "--orthogonal", s["orthogonal"], "-o", out],
    }[command]


#: (command id, kind of output, the argument the message names, file suffix).
WRITERS = [
    ("target print", "file", "-o/--output", ".svg"),
    ("detect", "folder", "-o/--output", ""),
    ("camcal", "file", "-r", ".cam"),
    ("calibrate", "folder", "--out", ""),
    ("render", "folder", "-o/--output", ""),
    ("rig", "folder", "-o/--output", ""),
    ("export", "folder", "-o/--output", ""),
    ("evaluate", "file", "-o/--output", ".json"),
    ("report", "folder", "-o/--output", ""),
    ("session init", "folder", "SESSION", ""),
    ("session run", "folder", "SESSION", ""),
    ("session capture", "folder", "SESSION", ""),
    ("reconstruct", "folder", "-o/--output", ""),
    ("weak-calibrate", "file", "-o/--output", ".json"),
    ("upgrade", "folder", "-o/--output", ""),
    ("stratify", "folder", "-o/--output", ""),
]

#: (id, kinds it applies to, how to make the bad path in tmp (suffix) -> str, message fragment).
BAD_PATHS = [
    ("existing-file", ("folder",), lambda tmp, sfx: _touch(tmp / "taken.txt"),
     "exists and is not a folder"),
    ("existing-folder", ("file",), lambda tmp, sfx: _mkdir(tmp / f"taken{sfx}"),
     "is a folder"),
    ("under-a-file", ("file", "folder"), lambda tmp, sfx: _touch(tmp / "taken.txt") + f"/x{sfx}",
     "taken.txt is not a folder"),
    ("proc", ("file", "folder"), lambda tmp, sfx: f"/proc/rigcal-out{sfx}", "is under /proc"),
    ("sys", ("file", "folder"), lambda tmp, sfx: f"/sys/rigcal-out{sfx}", "is under /sys"),
    ("device", ("file",), lambda tmp, sfx: "/dev/null", "not a regular file"),
    ("long-name", ("file", "folder"), lambda tmp, sfx: str(tmp / ("n" * 300 + sfx)),
     "name of 30"),
    ("long-path", ("file", "folder"),
     lambda tmp, sfx: str(tmp / "/".join(["d" * 200] * 21) / f"x{sfx}"), "bytes long"),
    ("under-dev", ("file", "folder"), lambda tmp, sfx: f"/dev/rigcal-out{sfx}",
     "is under /dev"),
    ("read-only", ("file", "folder"), lambda tmp, sfx: str(tmp / "read-only" / f"x{sfx}"),
     "is not writable"),
    ("empty", ("file", "folder"), lambda tmp, sfx: "", "empty"),
]


def _touch(path: Path) -> str:
    path.write_text("keep me\n")
    return str(path)


def _mkdir(path: Path) -> str:
    path.mkdir()
    return str(path)


@pytest.fixture
def read_only(tmp_path, monkeypatch) -> Path:
    """tmp_path/read-only, a folder nobody may write; as root (who may write any folder)
    fileio is told it is read-only, as a read-only mount would say."""
    folder = tmp_path / "read-only"
    folder.mkdir()
    folder.chmod(0o555)
    if os.access(folder, os.W_OK):
        real = os.access
        monkeypatch.setattr(fileio.os, "access", lambda path, mode, **kw: (
            False if Path(path) == folder and mode & os.W_OK else real(path, mode, **kw)))
    yield folder
    folder.chmod(0o755)


def _exit_code(argv: list[str]) -> int:
    """main's exit code, or argparse's (it exits itself on an argument it refuses)."""
    try:
        return main(argv)
    except SystemExit as exc:
        return exc.code


def _tree(root: Path) -> dict[str, bytes | None]:
    """Every path under `root` with the contents of its files."""
    return {str(p.relative_to(root)): (p.read_bytes() if p.is_file() else None)
            for p in sorted(root.rglob("*"))}


CASES = [pytest.param(command, kind, argument, suffix, bad, make, fragment,
                      id=f"{command.replace(' ', '-')}-{bad}")
         for command, kind, argument, suffix in WRITERS
         for bad, kinds, make, fragment in BAD_PATHS if kind in kinds]


@pytest.mark.parametrize("command, kind, argument, suffix, bad, make, fragment", CASES)
def test_bad_output_path_exits_2_naming_the_argument_and_creates_nothing(
        command, kind, argument, suffix, bad, make, fragment, inputs, read_only, tmp_path,
        capsys):
    out = make(tmp_path, suffix)
    before, inputs_before = _tree(tmp_path), _tree(inputs["root"])
    assert _exit_code(_argv(command, inputs, out)) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert fragment in err
    if bad != "empty":  # argparse refuses "" itself, naming the option its own way
        assert f"{argument} {out}" in err
    assert _tree(tmp_path) == before and _tree(inputs["root"]) == inputs_before
    assert not Path("/proc/rigcal-out" + suffix).exists()


def test_output_is_checked_before_any_input_is_read(tmp_path, capsys):
    taken = _touch(tmp_path / "taken.txt")
    assert main(["rig", str(tmp_path / "no-such-session"), "-o", taken]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "-o/--output" in err and "no-such-session" not in err


def test_every_output_argument_is_declared():
    """Each command's -o/--output/--out (and session's SESSION) is in its Command.outputs,
    and every declared output is an argument of the command: rigcal.app.cli checks exactly
    those.  camcal's derived outputs (-r, -p, -e) are checked by its run function."""
    commands = {c.name: c for c in cli.registered_commands()}
    parser = cli.build_parser(cli.COMMAND_INDEX, commands)

    def destinations(p, name: str) -> set[str]:
        found = set()
        for action in p._actions:
            if isinstance(action.choices, dict):
                for child in action.choices.values():
                    found |= destinations(child, name)
            elif set(action.option_strings) & {"-o", "--output", "--out"} or \
                    (name == "session" and action.dest == "session"):
                found.add(action.dest)
        return found

    subcommands = next(a for a in parser._actions if isinstance(a.choices, dict)).choices
    for name, command in commands.items():
        declared = {o.dest for o in command.outputs}
        assert destinations(subcommands[name], name) == declared, name


@pytest.mark.parametrize("argv, fragment", [
    (lambda i, t: ["rig", str(t / "no-such-session"), "-o", str(t / "new" / "results")],
     "no-such-session"),
    (lambda i, t: ["render", "--preset", "personnaz", "--no-images", "--positions", "0",
                   "-o", str(t / "new" / "session")], "--positions"),
    (lambda i, t: ["detect", str(i["image"]), "--target", "chessboard_9x6",
                   "-o", str(t / "new" / "detections")], "nothing usable"),
    (lambda i, t: ["export", str(t / "missing.json"), "-o", str(t / "new")], "missing.json"),
    (lambda i, t: ["session", "init", str(t / "new"), "--images", str(t / "no-images"),
                   "--target", "chessboard_9x6"], "no-images"),
    (lambda i, t: ["session", "run", str(t / "new")], "session.yaml"),
    (lambda i, t: ["calibrate", str(t / "empty-folder"), "--target", "chessboard_9x6",
                   "--out", str(t / "new")], "empty-folder"),
    (lambda i, t: ["reconstruct", str(i["rig"]), "-o", str(t / "new")], "--pairs"),
    (lambda i, t: ["stratify", str(t / "missing.vnl"), "--segments", str(i["segments"]),
                   "--directions", str(i["directions"]), "-o", str(t / "new")], "missing.vnl"),
    (lambda i, t: ["upgrade", str(t / "missing.vnl"), "--weak", str(t / "missing.json"),
                   "-o", str(t / "new")], "missing."),
], ids=["rig", "render", "detect", "export", "session-init", "session-run",
        "calibrate", "reconstruct", "stratify", "upgrade"])
def test_a_failed_command_removes_the_output_folder_it_created(argv, fragment, inputs,
                                                               tmp_path, capsys):
    (tmp_path / "empty-folder").mkdir()
    assert main(argv(inputs, tmp_path)) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert fragment in err and "Traceback" not in err
    assert not (tmp_path / "new").exists()


def test_a_command_failing_midway_removes_its_new_folder_keeps_an_existing_one(
        tmp_path, monkeypatch, capsys):
    from rigcal.app.commands import render as render_cli
    real = render_cli.atomic_write_json

    def broken(path, document):  # truth.json is written, then a bug
        if Path(path).name != "truth.json":
            raise RuntimeError(f"a bug before {Path(path).name} was written")
        real(path, document)
    monkeypatch.setattr(render_cli, "atomic_write_json", broken)
    argv = ["render", "--preset", "personnaz", "--no-images", "--positions", "2", "-o"]
    assert main(argv + [str(tmp_path / "new")]) == cli.EXIT_INTERNAL
    assert not (tmp_path / "new").exists()
    existing = tmp_path / "existing"
    existing.mkdir()
    _touch(existing / "notes.txt")
    assert main(argv + [str(existing)]) == cli.EXIT_INTERNAL
    assert "internal error" in capsys.readouterr().err
    assert (existing / "notes.txt").read_text() == "keep me\n"
    assert sorted(p.name for p in existing.iterdir()) == ["notes.txt", "target.yaml",
                                                          "truth.json"]


def test_disk_full_keeps_the_previous_file_and_leaves_no_temporary(tmp_path, monkeypatch,
                                                                   capsys):
    session = tmp_path / "session"
    argv = ["render", "--preset", "personnaz", "--no-images", "--positions", "2",
            "-o", str(session)]
    assert main(argv) == 0
    before = _tree(session)

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    monkeypatch.setattr(fileio.os, "fsync", full)
    assert main(argv[:-2] + ["--seed", "5", "-o", str(session)]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "No space left on device" in err and "target.yaml" in err
    assert "Traceback" not in err
    assert _tree(session) == before  # the previous files, whole; no temporaries


def test_evaluate_markdown_twin_is_an_output_too(inputs, tmp_path, capsys):
    assert main(["evaluate", str(inputs["session"]), "-o",
                 str(tmp_path / "e.md")]) == EXIT_BAD_INPUT
    assert "must not end in .md" in capsys.readouterr().err
    (tmp_path / "e.md").mkdir()
    assert main(["evaluate", str(inputs["session"]), "-o",
                 str(tmp_path / "e.json")]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "-o/--output (.md)" in err and "is a folder" in err
    assert not (tmp_path / "e.json").exists()


def test_camcal_points_and_edge_outputs_are_checked(inputs, tmp_path, capsys):
    (tmp_path / "p.pt").mkdir()
    assert main(["camcal", "-i", str(inputs["image"]), "-g", str(inputs["setup"]),
                 "-r", str(tmp_path / "c.cam"), "-p", str(tmp_path / "p.pt")]) == EXIT_BAD_INPUT
    assert f"-p {tmp_path / 'p.pt'}: is a folder" in capsys.readouterr().err
    assert main(["camcal", "-i", str(inputs["image"]), "-g", str(inputs["setup"]),
                 "-r", str(tmp_path / "c.cam"), "-e", "/proc/x.edg"]) == EXIT_BAD_INPUT
    assert "-e /proc/x.edg: is under /proc" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.pt"]


@pytest.mark.parametrize("argv, fragment", [
    (lambda i, t: ["calibrate", str(i["detections"]), "--target", "chessboard_9x6",
                   "--out", str(t / "out"), "--name", "../escaped"],
     "--name: '../escaped' cannot be part of a file name"),
    (lambda i, t: ["calibrate", str(i["detections"]), "--target", "chessboard_9x6",
                   "--out", str(t / "out"), "--name", "n" * 250], "--name"),
    (lambda i, t: ["weak-calibrate", str(t / "in.vnl"), "--image-size", "640", "480",
                   "-o", str(t / "in.vnl")], "is also an input"),
    (lambda i, t: ["evaluate", "--detections", str(t / "in.vnl"), "--target",
                   "chessboard_9x6", "-o", str(t / "in.vnl")], "is also an input"),
], ids=["calibrate-name-with-slash", "calibrate-name-too-long", "weak-calibrate-onto-input",
        "evaluate-onto-input"])
def test_outputs_made_from_other_arguments_are_checked(argv, fragment, inputs, tmp_path,
                                                       capsys):
    _touch(tmp_path / "in.vnl")
    before = _tree(tmp_path)
    assert main(argv(inputs, tmp_path)) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert fragment in err and "Traceback" not in err
    assert _tree(tmp_path) == before
