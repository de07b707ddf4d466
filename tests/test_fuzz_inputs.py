"""Property tests: damaged copies of every input format give exit code 2 and a message naming
the file, or success; never a traceback, a hang or a partial output.

Two levels, one corpus of valid files made by rigcal's own commands and writers:
- readers (`test_reader_*`): FUZZ_EXAMPLES mutants per format through the format's one reader,
  which must return or raise InputError naming the file;
- commands (`test_command_*`): FUZZ_COMMAND_EXAMPLES mutants per format through the `rigcal`
  command a user would run on it, in-process: exit 0 or 2, the file named, no traceback, and
  no output folder left behind by a failure.
Examples are drawn deterministically (derandomize), so CI sees the same inputs every run;
`make test` draws 200 + 25 per format to stay within its time budget; set RIGCAL_FUZZ_SEED to
explore others by hand, and RIGCAL_FUZZ_EXAMPLES / RIGCAL_FUZZ_COMMAND_EXAMPLES for longer
runs (e.g. 3000 / 1000 before a release).
"""
from __future__ import annotations

import contextlib
import os
import shutil
import signal
import tempfile
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np
import pytest
from hypothesis import HealthCheck, given, seed, settings

from fuzzing import byte_faults, json_faults, mutants_of, table_faults, yaml_faults
from rigcal.app.cli import main
from rigcal.errors import InputError

FUZZ_EXAMPLES = int(os.environ.get("RIGCAL_FUZZ_EXAMPLES", "200"))
FUZZ_COMMAND_EXAMPLES = int(os.environ.get("RIGCAL_FUZZ_COMMAND_EXAMPLES", "25"))
FUZZ_SEED = os.environ.get("RIGCAL_FUZZ_SEED")
#: One example may take this long before it counts as a hang (s): a reader takes
#: milliseconds, a command on the corpus' 2-camera 4-position rig well under a second.
HANG_SECONDS = 60


def _settings(examples: int):
    options = dict(max_examples=examples, deadline=None, database=None,
                   derandomize=FUZZ_SEED is None,
                   suppress_health_check=list(HealthCheck))
    decorator = settings(**options)
    if FUZZ_SEED is None:
        return decorator
    return lambda test: seed(int(FUZZ_SEED))(decorator(test))


@contextlib.contextmanager
def _no_hang(what: str):
    """Fails the example if it runs longer than HANG_SECONDS."""
    def alarm(signum, frame):
        raise AssertionError(f"{what}: no answer after {HANG_SECONDS} s (a hang)")
    previous = signal.signal(signal.SIGALRM, alarm)
    signal.alarm(HANG_SECONDS)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


# ----------------------------------------------------------------------------- the corpus

class Corpus(NamedTuple):
    """Valid inputs: a rendered session (2 positions, no images), its INITIAL calibration,
    detection folders, a mrcal corners.vnl, a matches table, Kalibr's aprilgrid.yaml, a PNG."""

    root: Path
    session: Path          # session.yaml, target.yaml, observations.json
    results: Path          # rig.json, calibration-INITIAL.json
    detections: Path       # cam0/, cam1/: rigcal-detections files
    corners: Path          # corners.vnl (10x10 board, two cameras, 5 positions)
    matches: Path          # matches.vnl ('# camera point x y')
    kalibr: Path           # aprilgrid.yaml
    image: Path            # a PNG of a chessboard


def _write_detections(session: Path, out: Path) -> None:
    """One rigcal-detections file per camera and position, from observations.json."""
    import json

    from rigcal.targets import detections as det
    from rigcal.targets.specs.loader import load_spec
    spec = load_spec(session / "target.yaml")
    document = json.loads((session / "observations.json").read_text())
    for view in document["views"]:
        folder = out / f"cam{view['camera']}"
        folder.mkdir(parents=True, exist_ok=True)
        pixels = np.asarray(view["pixels"], float).reshape(-1, 2)
        detections = det.Detections(
            f"pos{view['position']:03d}.png", "0" * 64, (768, 576), det.target_info(spec),
            det.DetectorInfo("disks", "1", {}),
            det.PointSet(np.asarray(view["point_ids"]), pixels))
        det.write_detections(folder / f"pos{view['position']:03d}.json", detections)


def _write_corners(path: Path) -> None:
    """mrcal corners.vnl of a 10x10 board (spacing 0.03 m) seen by a pinhole stereo pair."""
    rng = np.random.default_rng(7)
    i, j = np.meshgrid(np.arange(10), np.arange(10))
    board = np.stack([i.ravel() * 0.03, j.ravel() * 0.03, np.zeros(100)], axis=1) - [0.135,
                                                                                      0.135, 0]
    lines = ["# filename x y level"]
    for position in range(5):
        angle = rng.uniform(-0.4, 0.4, 3)
        R = _rotation(angle)
        t = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.8, 1.2)])
        for camera, baseline in enumerate((0.0, -0.1)):
            points = board @ R.T + t + [baseline, 0, 0]
            pixels = 500 * points[:, :2] / points[:, 2:] + [320, 240]
            pixels += rng.normal(scale=0.2, size=pixels.shape)
            name = f"cam{camera}-{position:03d}.png"
            lines += [f"{name} {x:.3f} {y:.3f} 0" for x, y in pixels]
    path.write_text("\n".join(lines) + "\n")


def _rotation(angle_axis: np.ndarray) -> np.ndarray:
    theta = np.linalg.norm(angle_axis)
    k = np.array([[0, -angle_axis[2], angle_axis[1]], [angle_axis[2], 0, -angle_axis[0]],
                  [-angle_axis[1], angle_axis[0], 0]]) / theta
    return np.eye(3) + np.sin(theta) * k + (1 - np.cos(theta)) * k @ k


def _write_matches(session: Path, path: Path) -> None:
    """'# camera point x y' rows of position 0 of observations.json."""
    import json
    document = json.loads((session / "observations.json").read_text())
    lines = ["# camera point x y"]
    for view in (v for v in document["views"] if v["position"] == 0):
        pixels = np.asarray(view["pixels"], float).reshape(-1, 2)
        lines += [f"cam{view['camera']} p{i} {x:.4f} {y:.4f}"
                  for i, (x, y) in zip(view["point_ids"], pixels)]
    path.write_text("\n".join(lines) + "\n")


def _write_chessboard_png(path: Path) -> None:
    import cv2
    squares = (np.indices((7, 10)).sum(axis=0) % 2).astype(np.uint8) * 255
    image = np.kron(squares, np.ones((40, 40), np.uint8))
    image = cv2.copyMakeBorder(image, 40, 40, 40, 40, cv2.BORDER_CONSTANT, value=255)
    cv2.imwrite(str(path), cv2.GaussianBlur(image, (5, 5), 1.0))


def _run(argv: list[str], capsys) -> tuple[int, str]:
    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:   # argparse
        code = exc.code
    return code, capsys.readouterr().err


@pytest.fixture(scope="module")
def corpus() -> Corpus:
    root = Path(tempfile.mkdtemp(prefix="rigcal-fuzz-"))
    session, results = root / "session", root / "results"
    for argv in (["render", "--preset", "personnaz", "--no-images", "--positions", "2",
                  "-o", session],
                 ["rig", session, "--method", "INITIAL", "-o", results]):
        assert main([str(a) for a in argv]) == 0, argv
    _write_detections(session, root / "detections")
    for folder in ("corners", "matches", "kalibr", "image"):
        (root / folder).mkdir()
    _write_corners(root / "corners" / "corners.vnl")
    _write_matches(session, root / "matches" / "matches.vnl")
    kalibr = root / "kalibr" / "aprilgrid.yaml"
    kalibr.write_text("target_type: 'aprilgrid'\ntagCols: 6\ntagRows: 6\ntagSize: 0.088\n"
                      "tagSpacing: 0.3\n")
    _write_chessboard_png(root / "image" / "board.png")
    yield Corpus(root, session, results, root / "detections", root / "corners" / "corners.vnl",
                 root / "matches" / "matches.vnl", kalibr, root / "image" / "board.png")
    shutil.rmtree(root, ignore_errors=True)


# ----------------------------------------------------------------------------- formats

class Format(NamedTuple):
    """One input format: where its valid file is in a copy of the corpus, how to damage it,
    its reader, and a command that reads it (argv of `rigcal`, given the work folder and a
    fresh output path)."""

    name: str
    valid: Callable[[Corpus], Path]
    mutants: Callable[[bytes], object]
    read: Callable[[Path, Corpus], object]
    command: Callable[[Path, Path, Path], list] | None   # (file, work copy, out) -> argv


def _reader_rig(path, corpus):
    from rigcal.calib.camera import read_rig
    return read_rig(path)


def _reader_calibration(path, corpus):
    from rigcal.calib.camera import read_rig
    from rigcal.recon.rig_input import rig_covariance_from_calibration
    return rig_covariance_from_calibration(path, read_rig(corpus.results / "rig.json"))


def _reader_detections(path, corpus):
    from rigcal.targets.detections import read_detections
    return read_detections(path)


def _reader_session(path, corpus):
    from rigcal.app.session.config import from_session, read_session
    read_session(path.parent)
    return from_session(path.parent)


def _reader_spec(path, corpus):
    from rigcal.targets.specs.loader import load_spec
    return load_spec(path)


def _reader_corners(path, corpus):
    from rigcal.calib.corners import read_mrcal_corners
    return read_mrcal_corners(path, globs=["cam0-*", "cam1-*"], width_n=10, height_n=10)


def _reader_matches(path, corpus):
    from rigcal.recon.vnl import read_matches
    return read_matches(path)


def _rig_on_session(path, work, out):
    return ["rig", path.parent, "--method", "INITIAL", "-o", out]


FORMATS = [
    Format("rig", lambda c: c.results / "rig.json", json_faults, _reader_rig,
           lambda path, work, out: ["export", path, "-o", out]),
    Format("calibration", lambda c: c.results / "calibration-INITIAL.json", json_faults,
           _reader_calibration,
           lambda path, work, out: ["reconstruct", work / "results" / "rig.json", "--points",
                                    work / "matches" / "matches.vnl", "--calibration", path, "-o", out]),
    Format("detections", lambda c: c.detections / "cam0" / "pos001.json", json_faults,
           _reader_detections,
           lambda path, work, out: ["rig", "--detections", work / "detections" / "cam0",
                                    work / "detections" / "cam1", "--target",
                                    work / "session" / "target.yaml", "--method", "INITIAL",
                                    "-o", out]),
    Format("session-yaml", lambda c: c.session / "session.yaml", yaml_faults, _reader_session,
           _rig_on_session),
    Format("observations", lambda c: c.session / "observations.json", json_faults,
           _reader_session, _rig_on_session),
    Format("target-yaml", lambda c: c.session / "target.yaml", yaml_faults, _reader_spec,
           _rig_on_session),
    Format("kalibr-yaml", lambda c: c.kalibr, yaml_faults, _reader_spec,
           lambda path, work, out: ["target", "print", path, "-o", out / "grid.svg"]),
    Format("corners-vnl", lambda c: c.corners, table_faults, _reader_corners,
           lambda path, work, out: ["calibrate", "--corners", path, "--glob", "cam0-*",
                                    "--object-spacing", "0.03", "--object-width-n", "10",
                                    "--imagersize", "640", "480", "--model", "pinhole",
                                    "--out", out]),
    Format("matches-vnl", lambda c: c.matches, table_faults, _reader_matches,
           lambda path, work, out: ["reconstruct", work / "results" / "rig.json", "--points",
                                    path, "-o", out]),
]

BY_NAME = {f.name: f for f in FORMATS}


def _mutant_file(corpus: Corpus, fmt: Format, data: bytes, work: Path, *,
                 whole: bool) -> Path:
    """fmt's file replaced by `data` in a copy in `work` of the whole corpus (`whole`, for
    a command) or of the file's folder only (for its reader); the mutant's path."""
    valid = fmt.valid(corpus)
    source = corpus.root if whole else valid.parent
    shutil.copytree(source, work, symlinks=True)
    path = work / valid.relative_to(source)
    path.write_bytes(data)
    return path


def _names_the_file(message: str, path: Path) -> bool:
    return path.name in message or path.parent.name in message


# ----------------------------------------------------------------------------- tests

@pytest.mark.parametrize("name", [f.name for f in FORMATS])
def test_valid_corpus_file_is_read(corpus, name):
    """The unmutated file reads: the mutants below start from valid input."""
    fmt = BY_NAME[name]
    fmt.read(fmt.valid(corpus), corpus)


@pytest.mark.parametrize("name", [f.name for f in FORMATS])
def test_reader_refuses_damage_with_input_error(corpus, name):
    fmt = BY_NAME[name]
    valid = fmt.valid(corpus)

    @_settings(FUZZ_EXAMPLES)
    @given(data=mutants_of(valid.read_bytes(), fmt.mutants))
    def check(data):
        with tempfile.TemporaryDirectory() as tmp:
            path = _mutant_file(corpus, fmt, data, Path(tmp) / "work", whole=False)
            with _no_hang(name):
                try:
                    fmt.read(path, corpus)
                except InputError as exc:
                    assert _names_the_file(str(exc), path), f"{name}: {exc} names no file"

    check()


@pytest.mark.parametrize("name", [f.name for f in FORMATS if f.command])
def test_command_exits_0_or_2_naming_the_file(corpus, name, capsys):
    fmt = BY_NAME[name]
    valid = fmt.valid(corpus)

    @_settings(FUZZ_COMMAND_EXAMPLES)
    @given(data=mutants_of(valid.read_bytes(), fmt.mutants))
    def check(data):
        with tempfile.TemporaryDirectory() as tmp:
            work, out = Path(tmp) / "work", Path(tmp) / "out"
            path = _mutant_file(corpus, fmt, data, work, whole=True)
            argv = fmt.command(path, work, out)
            with _no_hang(name):
                code, err = _run(argv, capsys)
            assert "Traceback" not in err and code in (0, 2), f"{argv}: exit {code}\n{err}"
            if code == 2:
                assert not out.exists(), f"{argv}: failed but left {out}"
                assert _names_the_file(err, path) or "--" in err, f"{argv}: {err}"

    check()


def test_damaged_png_is_refused_by_detect(corpus, capsys):
    """Byte faults of a PNG: `rigcal detect` reports it and exits 0 (other images are
    usable) or 2, never a traceback."""
    valid = corpus.image.read_bytes()

    @_settings(FUZZ_COMMAND_EXAMPLES)
    @given(data=byte_faults(valid))
    def check(data):
        with tempfile.TemporaryDirectory() as tmp:
            images, out = Path(tmp) / "images", Path(tmp) / "out"
            images.mkdir()
            (images / "board.png").write_bytes(data)
            code, err = _run(["detect", images, "--target", "chessboard_9x6", "-o", out],
                             capsys)
            assert "Traceback" not in err and code in (0, 2), f"exit {code}\n{err}"

    check()
