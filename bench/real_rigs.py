"""Issue 20's table: rigcal, mrcal and OpenCV on the real rigs of ../shared/data, each with
its defaults, on one set of detections per rig.

    .venv/bin/python -m bench real_rigs
    .venv/bin/python -m bench.real_rigs [--repeats N] [--work DIR] [--rigs NAME,...]

Per rig (a rig whose folder is absent is skipped, and said so):
- detections, once: `rigcal detect` with defaults (EuRoC's cam_april ships Kalibr-style
  AprilGrid detections, csv, no images: they are converted to rigcal detection files).  The
  same points go to every tool: to mrcal as corners.vnl (bench/rig_peers.py), to OpenCV as
  object/image points.  A symmetric board's ids are made consistent by rig.orientation
  (the labelling `rigcal rig` solves with), so that mrcal and OpenCV, which cannot choose,
  see the same consistent labels.
- each tool's full calibration, as a user runs it (whole processes, interleaved):
  `rigcal rig --detections ...` (SLM, outlier rejection, target warp when determined);
  `mrcal-calibrate-cameras` (its defaults: outlier rejection, board warp), --focal = the
  image width (a 53° field-of-view guess); OpenCV (bench/rig_peers.calibrate_opencv,
  cv2.calibrateCamera + cv2.stereoCalibrate with its default CALIB_FIX_INTRINSIC), run in
  a child Python.  All three solve opencv5 (k1 k2 p1 p2 k3).
- RMS per point over the inliers (mrcal's from its residual vector; OpenCV's of
  calibrateCamera, pooled), with the outliers each rejected; views = camera views used.
- odd/even cross-validation, the same metric for all: the positions' even and odd halves
  (rig.crossval.odd_even_halves) calibrated apart by each tool with its defaults (`rigcal
  crossval`; mrcal-calibrate-cameras on each half's corners.vnl; OpenCV on each half),
  compared by rig.crossval.compare at the range `rigcal crossval` chose: the median and
  95th percentile, per camera, of the reprojection difference over the imager after one
  rigid transform of the whole rig.
- baseline |t| of each camera's cam_from_rig (target units: mm for metric targets, else
  squares); time = wall seconds of the full calibration (best of --repeats).
- rigcal's chain with defaults: `evaluate`, `report`, `export` after `rig` (exit codes).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Sequence

import numpy as np

from bench import SHARED_DATA
from bench import rig_peers
from bench.startup import run_process
from bench.timing import load_average
from rigcal.calib.camera import read_rig
from rigcal.errors import InputError
from rigcal.rig.crossval import compare, odd_even_halves

TOOLS = ("rigcal", "mrcal", "OpenCV")
#: Positions are paired across cameras by the number in the image names (left01/right01).
NUMBERED = r"(\d+)\.jpg$"


@dataclasses.dataclass(frozen=True)
class RealRig:
    """One real rig of ../shared/data.

    name      its folder (under SHARED_DATA)
    cameras   (camera name, image folder relative to the rig's, glob) per camera
    spec      the target spec: rigcal-target YAML fields, or the name of the rig's own
              spec file (read unchanged, as a user would give it)
    position_key  --position-key (None: image stems pair the views)
    about     the board, for the table's notes
    """

    name: str
    cameras: tuple[tuple[str, str, str], ...]
    spec: dict | str
    position_key: str | None
    about: str

    @property
    def folder(self) -> Path:
        return SHARED_DATA / self.name


def _chessboard(name: str, cols: int, rows: int, square: float | None) -> dict:
    """A chessboard spec; square None: its size unknown, lengths in squares."""
    units = {"units": "square"} if square is None else {}
    square = 1.0 if square is None else square
    return {"format": "rigcal-target", "version": 1, "kind": "chessboard", "name": name,
            "cols": cols, "rows": rows, "squareSize": square, "margin": square / 2, **units}


RIGS = (
    RealRig("opencv-stereo-chessboard",
            (("left", ".", "left*.jpg"), ("right", ".", "right*.jpg")),
            _chessboard("opencv_9x6", 9, 6, None), NUMBERED,
            "9x6 inner corners, square size unknown (unit: one square)"),
    RealRig("boofcv-stereo-calibration/Bumblebee2_Chess",
            (("left", ".", "left*.jpg"), ("right", ".", "right*.jpg")),
            _chessboard("bumblebee_4x6", 4, 6, 0.03), NUMBERED,
            "4x6 inner corners (5x7 squares: 180°-symmetric), 30 mm (info.txt)"),
    RealRig("boofcv-trinocular-ecocheck",
            (("left", "left", "*.jpg"), ("middle", "middle", "*.jpg"),
             ("right", "right", "*.jpg")),
            "left/calibration_target.yaml", NUMBERED,
            "ECoCheck 14x10 squares (13x9 inner corners), BoofCV's calibration_target.yaml "
            "read unchanged, unit: one square"),
    RealRig("euroc-cam-april-aprilgrid",
            (("cam0", "cam_april/cam0", "*.csv"), ("cam1", "cam_april/cam1", "*.csv")),
            {"target_type": "aprilgrid", "tagCols": 6, "tagRows": 6, "tagSize": 0.088,
             "tagSpacing": 0.3}, None,
            "Kalibr AprilGrid 6x6, 88 mm tags; its csv detections (no images)"),
)


# ------------------------------------------------------------------ detections --

def write_spec(rig: RealRig, folder: Path) -> Path:
    """The rig's target spec as a YAML file in `folder`."""
    path = folder / "target.yaml"
    if isinstance(rig.spec, str):
        path.write_bytes((rig.folder / rig.spec).read_bytes())
    else:
        path.write_text("".join(f"{key}: {value}\n" for key, value in rig.spec.items()))
    return path


def _detect(rig: RealRig, spec: Path, folder: Path) -> str:
    """`rigcal detect` per camera into folder/<camera>; a summary line."""
    found = []
    for camera, sub, glob in rig.cameras:
        images = sorted(str(p) for p in (rig.folder / sub).glob(glob))
        run = subprocess.run([*rigcal_launcher(), "detect", *images, "--target", str(spec),
                              "-o", str(folder / camera)], capture_output=True, text=True,
                             check=True)
        found.append(run.stderr.strip().splitlines()[-1].split(": ", 1)[-1])
    return "rigcal detect: " + "; ".join(found)


def _kalibr_csv_detections(rig: RealRig, spec: Path, folder: Path) -> str:
    """EuRoC's csv rows (ts, tag_rows, tag_cols, tag_size, tag_spacing, kp_x, kp_y, p_x,
    p_y, p_z, tag_id, corner_idx) -> rigcal detection files, point id 4 tag + corner
    (targets/specs/aprilgrid.py); each row's board point checked against the spec's."""
    from rigcal.targets.detections import (DetectorInfo, Detections, PointSet, sha256_of_file,
                                           target_info, write_detections)
    from rigcal.targets.specs.loader import resolve_spec

    target = resolve_spec(spec)
    points = target.points()
    count = 0
    for camera, sub, glob in rig.cameras:
        for path in sorted((rig.folder / sub).glob(glob)):
            rows = np.loadtxt(path, delimiter=",", comments="#", ndmin=2)
            ids = (4 * rows[:, 10] + rows[:, 11]).astype(int)
            if not np.allclose(points[ids], rows[:, 7:10], atol=1e-6):
                raise ValueError(f"{path}: board points differ from the spec's")
            found = PointSet(ids, rows[:, 5:7].copy())
            write_detections(folder / camera / f"{path.stem}.json", Detections(
                str(path), sha256_of_file(path), (752, 480), target_info(target),
                DetectorInfo("kalibr-csv", "1", {}), found))
            count += 1
    return f"{count} Kalibr csv detection files converted"


def rigcal_launcher() -> list[str]:
    script = Path(sys.executable).with_name("rigcal")     # the console script, as users run it
    return [str(script)] if script.exists() else [sys.executable, "-m", "rigcal"]


# ---------------------------------------------------------------------- tools --

@dataclasses.dataclass
class ToolRow:
    """One tool's line of the table; error: why a step failed ("" when none did)."""

    tool: str
    views: int = 0
    rms_px: float = float("nan")
    inliers: int = 0
    outliers: int = 0
    median_px: tuple[float, ...] = ()
    p95_px: tuple[float, ...] = ()
    baselines: tuple[float, ...] = ()
    seconds: float = float("inf")
    error: str = ""


@dataclasses.dataclass(frozen=True)
class Calibrated:
    """What rig.crossval.compare reads of a calibration: its rig."""

    rig: object


def _input_arguments(rig: RealRig, spec: Path, detections: Path) -> list[str]:
    key = ["--position-key", rig.position_key] if rig.position_key else []
    return ["--detections", *[str(detections / c) for c, _, _ in rig.cameras],
            "--target", str(spec), *key]


def _commands(rig: RealRig, inputs: list[str], data, grid, work: Path) -> dict[str, list[str]]:
    """tool -> the argv of its full calibration (the timed run)."""
    everything = range(data.num_positions)
    (work / "mrcal").mkdir(exist_ok=True)
    (work / "mrcal" / "corners.vnl").write_text(
        rig_peers.corners_vnl(data.pixels, grid, data.camera_names, everything))
    np.savez(work / "opencv.npz", target_points=data.target_points, pixels=data.pixels,
             image_sizes=np.array(data.image_sizes))
    return {
        "rigcal": [*rigcal_launcher(), "rig", *inputs, "-o", str(work / "rigcal")],
        "mrcal": rig_peers.mrcal_command(work / "mrcal" / "corners.vnl", data.camera_names,
                                         grid, data.image_sizes[0], data.image_sizes[0][0],
                                         work / "mrcal"),
        "OpenCV": [sys.executable, "-m", "bench.real_rigs", "--opencv", str(work / "opencv.npz")],
    }


def _baselines(rig) -> tuple[float, ...]:
    return tuple(float(np.linalg.norm(c.cam_from_rig.t)) for c in rig.cameras[1:])


def _time_tools(commands: dict[str, list[str]], rows: dict[str, ToolRow], repeats: int,
                cwd: Path) -> None:
    """Best wall seconds of each tool's full calibration, the tools interleaved."""
    for _ in range(repeats):
        for tool, argv in commands.items():
            if rows[tool].error:
                continue
            try:
                rows[tool].seconds = min(rows[tool].seconds, run_process(argv, cwd).wall)
            except subprocess.CalledProcessError as exc:
                message = (exc.stderr or b"").decode(errors="replace").strip().splitlines()
                rows[tool].error = f"exit {exc.returncode}: {message[-1] if message else ''}"


def _full_results(rows, data, work: Path) -> None:
    """Views, RMS, outliers and baselines of each tool's full calibration."""
    rigcal = rows["rigcal"]
    if not rigcal.error:
        summary = json.loads((work / "rigcal" / "calibration-SLM.json").read_text())
        rigcal.rms_px, rigcal.outliers = summary["rms_px"], summary["solver"]["outliers"]
        usable = data.usable_views
        rigcal.inliers = int(np.isfinite(data.pixels[usable][..., 0]).sum()) - rigcal.outliers
        rigcal.views = int(usable.sum())
        rigcal.baselines = _baselines(read_rig(work / "rigcal" / "rig.json"))
    peers = {"mrcal": lambda: rig_peers.read_mrcal(work / "mrcal", data.num_cameras),
             "OpenCV": lambda: _opencv(data, range(data.num_positions))}
    for tool, result in peers.items():
        if rows[tool].error:
            continue
        try:
            peer = result()
        except (RuntimeError, ValueError, OSError) as exc:
            rows[tool].error = str(exc)
            continue
        rows[tool].views, rows[tool].rms_px = peer.views, peer.rms_px
        rows[tool].inliers, rows[tool].outliers = peer.inliers, peer.outliers
        rows[tool].baselines = _baselines(peer.rig)


def _opencv(data, positions):
    return rig_peers.calibrate_opencv(data.target_points, data.pixels, data.image_sizes,
                                      data.camera_names, positions)


def _crossval(rows, rig: RealRig, inputs, data, grid, work: Path) -> str:
    """Odd/even differences of every tool into rows; a note on the halves and range."""
    halves = odd_even_halves(data)
    run = subprocess.run([*rigcal_launcher(), "crossval", *inputs, "-o", str(work / "cv")],
                         capture_output=True, text=True)
    if run.returncode == 0:
        document = json.loads((work / "cv" / "crossval.json").read_text())
        if [tuple(h["positions"]) for h in document["halves"]] != list(halves):
            raise RuntimeError(f"{rig.name}: rigcal crossval's halves are not the bench's")
        rows["rigcal"].median_px = tuple(c["median_px"] for c in document["cameras"])
        rows["rigcal"].p95_px = tuple(c["p95_px"] for c in document["cameras"])
        range_m, source = document["range"], "rigcal crossval's"
    else:
        last = (run.stderr.strip().splitlines() or [""])[-1]
        rows["rigcal"].error = rows["rigcal"].error or f"crossval exit {run.returncode}: {last}"
        if rows["mrcal"].error:
            return "odd/even: no range to compare at (rigcal crossval and mrcal failed)"
        range_m, source = rig_peers.mrcal_median_range(work / "mrcal", grid), "mrcal's"
    solvers = {
        "mrcal": lambda half, name: rig_peers.run_mrcal(
            data.pixels, grid, data.camera_names, half, data.image_sizes[0],
            data.image_sizes[0][0], work / f"mrcal-{name}"),
        "OpenCV": lambda half, name: _opencv(data, half)}
    for tool, solve in solvers.items():
        try:
            a, b = (Calibrated(solve(h, n).rig) for h, n in zip(halves, ("even", "odd")))
        except (RuntimeError, ValueError) as exc:
            rows[tool].error = rows[tool].error or f"odd/even: {exc}"
            continue
        differences = compare(a, b, range_m)
        rows[tool].median_px = tuple(d.median_px for d in differences)
        rows[tool].p95_px = tuple(d.p95_px for d in differences)
    return (f"odd/even: {len(halves[0])} + {len(halves[1])} positions, compared at "
            f"{source} range {range_m:.3g} (target units)")


def _chain(inputs: list[str], work: Path) -> str:
    """rigcal evaluate, report and export after rig, with defaults: 'name ok' or the exit."""
    steps = {"evaluate": ["evaluate", *inputs, "-o", str(work / "evaluate")],
             "report": ["report", *inputs, "-o", str(work / "report")],
             "export": ["export", str(work / "rigcal" / "rig.json"), "-o", str(work / "export")]}
    said = []
    for name, argv in steps.items():
        run = subprocess.run([*rigcal_launcher(), *argv], capture_output=True, text=True)
        last = (run.stderr.strip().splitlines() or [""])[-1]
        said.append(f"{name} ok" if run.returncode == 0 else
                    f"{name} exit {run.returncode} ({last[:160]})")
    return ", ".join(said)


# ----------------------------------------------------------------------- a rig --

@dataclasses.dataclass
class RigRun:
    rig: RealRig
    rows: dict[str, ToolRow]
    notes: list[str]
    unit: str


def run_rig(rig: RealRig, work: Path, *, repeats: int) -> RigRun:
    """Every step of the module docstring for one rig, its files under `work`."""
    from rigcal.rig.calibrate import RigOptions, calibrate_rig
    from rigcal.rig.orientation import with_turns
    from rigcal.rig.sources import from_detections
    from rigcal.targets.specs.loader import resolve_spec

    work.mkdir(parents=True, exist_ok=True)
    spec = write_spec(rig, work)
    detections = work / "detections"
    convert = _kalibr_csv_detections if rig.cameras[0][2].endswith(".csv") else _detect
    notes = [f"board: {rig.about}", convert(rig, spec, detections)]
    data = from_detections([detections / c for c, _, _ in rig.cameras], target=spec,
                           models=["opencv5"] * len(rig.cameras),
                           position_key=rig.position_key)
    try:                                           # the labelling rigcal rig solves with
        data = with_turns(data, calibrate_rig(data, RigOptions()).view_turns)
    except InputError as exc:                      # `rigcal rig` fails alike: its row says so
        notes.append(f"rigcal cannot calibrate it ({exc}): the peers get the detector's ids")
    turned = int(np.count_nonzero(data.view_turns)) if data.view_turns is not None else 0
    notes.append(f"{data.num_positions} positions, {int(data.usable_views.sum())} views; "
                 f"{turned} view(s) relabelled by rig.orientation for every tool")
    grid = rig_peers.board_grid(data.target_points)
    inputs = _input_arguments(rig, spec, detections)
    rows = {tool: ToolRow(tool) for tool in TOOLS}
    _time_tools(_commands(rig, inputs, data, grid, work), rows, repeats, work)
    _full_results(rows, data, work)
    notes.append(_crossval(rows, rig, inputs, data, grid, work))
    if not rows["rigcal"].error:
        notes.append("rigcal chain with defaults: " + _chain(inputs, work))
    unit = "sq" if resolve_spec(spec).length_unit == "square" else "mm"
    return RigRun(rig, rows, notes, unit)


# ---------------------------------------------------------------------- table --

def _per_camera(values: Sequence[float], digits: int = 2) -> str:
    return " / ".join(f"{v:.{digits}f}" for v in values) if values else "–"


def _row_text(run: RigRun, row: ToolRow) -> str:
    scale = 1e3 if run.unit == "mm" else 1.0
    baseline = _per_camera([b * scale for b in row.baselines], 1 if run.unit == "mm" else 3)
    rms = f"{row.rms_px:.3f} ({row.inliers} / {row.outliers})" if row.views else "–"
    seconds = f"{row.seconds:.1f}" if np.isfinite(row.seconds) else "–"
    text = (f"| {run.rig.name} | {row.tool} | {row.views or '–'} | {rms} | "
            f"{_per_camera(row.median_px)} | {_per_camera(row.p95_px)} | "
            f"{baseline} {run.unit if row.baselines else ''} | {seconds} |")
    return text + (f" {row.error} |" if row.error else " |")


def best_tool(rows: dict[str, ToolRow]) -> str:
    """The tool whose worst camera's odd/even median is the smallest ('none' if no tool's
    is known)."""
    known = {t: max(r.median_px) for t, r in rows.items()
             if r.median_px and all(np.isfinite(r.median_px))}
    return min(known, key=known.get) if known else "none"


def table(runs: Sequence[RigRun], skipped: Sequence[str]) -> str:
    head = ["| rig | tool | views | RMS px (inliers / outliers) | odd/even median px per "
            "camera | odd/even p95 px | baseline(s) | time s | failed |",
            "|---|---|---|---|---|---|---|---|---|"]
    lines = head + [_row_text(run, run.rows[t]) for run in runs for t in TOOLS]
    lines.append("")
    lines.append("Best on the odd/even difference (the worst camera's median): " + "; ".join(
        f"{run.rig.name}: {best_tool(run.rows)}" for run in runs) + ".")
    for run in runs:
        lines.append(f"\n{run.rig.name}:")
        lines += [f"- {note}" for note in run.notes]
    lines += [f"\n{name}: skipped, {SHARED_DATA / name} is absent" for name in skipped]
    return "\n".join(lines) + "\n"


def bench_real_rigs(*, repeats: int = 1, work: str | None = None,
                    names: Sequence[str] | None = None) -> str:
    """Markdown table of every real rig present (module docstring)."""
    chosen = [r for r in RIGS if names is None or r.name.split("/")[0] in names
              or r.name in names]
    with tempfile.TemporaryDirectory(prefix="rigcal-bench-real-") as temporary:
        root = Path(work) if work else Path(temporary)
        runs = [run_rig(r, root / r.name.replace("/", "-"), repeats=repeats)
                for r in chosen if r.folder.is_dir()]
    skipped = [r.name for r in chosen if not r.folder.is_dir()]
    return (f"### Real rigs: rigcal, mrcal and OpenCV with their defaults, same detections\n\n"
            f"Command: `.venv/bin/python -m bench real_rigs`; time: best of {repeats} "
            f"whole-process run(s), interleaved; load average {load_average()}\n\n"
            + table(runs, skipped))


def _opencv_child(path: str) -> int:
    """The OpenCV calibration as its own process (the timed run of _commands)."""
    arrays = np.load(path)
    pixels = arrays["pixels"]
    rig_peers.calibrate_opencv(arrays["target_points"], pixels,
                               [tuple(s) for s in arrays["image_sizes"]],
                               [f"cam{c}" for c in range(len(pixels))], range(pixels.shape[1]))
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m bench.real_rigs", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=1, help="interleaved runs per tool")
    parser.add_argument("--work", help="keep the files here (detections are cached)")
    parser.add_argument("--rigs", help="comma-separated rig folder names (default: all)")
    parser.add_argument("--opencv", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.opencv:
        raise SystemExit(_opencv_child(args.opencv))
    print(bench_real_rigs(repeats=args.repeats, work=args.work,
                          names=args.rigs.split(",") if args.rigs else None))
