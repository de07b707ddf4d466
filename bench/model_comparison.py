"""Which lens model do real views support?  `rigcal calibrate --model A,B,C` on the real
single cameras of ../shared/data (issue #22 item 3), as a user runs it: `rigcal detect`
with the data's own target, then `rigcal calibrate` with its defaults (outlier
rejection, target deflection when determined, priors) and the models compared; the table
is the command's model-comparison.json.

Cases:
- BoofCV's fisheye camera, its chessboard (26 images, 6x4 corners) and its square grid
  (22 images, 4x3 squares), 640x720, each with BoofCV's own calibration_target.yaml;
  kannala_brandt, mei, double_sphere, eucm, opencv8;
- OpenCV's stereo sample, each camera alone (13 images, chessboard 9x6, 640x480);
  pinhole, opencv5, opencv8 and mrcal's splined stereographic (order 3, 16 x 12 knots);
and as rigs (`rigcal rig --compare-models`, its defaults: SLM, outlier rejection):
- OpenCV's stereo sample, both cameras (pairs by the number in the names); pinhole,
  opencv5, opencv8;
- the cv::omnidir stereo pair (opencv-omnidir-corners/omni_stereocalib_data.xml, 39
  views of an 8 x 6, 80 mm board, 704x576, written as a corners.vnl); kannala_brandt,
  mei, double_sphere, eucm.

    .venv/bin/python -m bench.model_comparison [--work DIR]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench import SHARED_DATA
from bench.real_rigs import rigcal_launcher

FISHEYE = SHARED_DATA / "boofcv-fisheye-calibration"
STEREO = SHARED_DATA / "opencv-stereo-chessboard"
FISHEYE_MODELS = "kannala_brandt,mei,double_sphere,eucm,opencv8"
PINHOLE_MODELS = "pinhole,opencv5,opencv8,splined_stereographic"
#: (name, images, target spec, models)
CASES = (
    ("BoofCV fisheye, chessboard", [FISHEYE / "chessboard"],
     FISHEYE / "chessboard" / "calibration_target.yaml", FISHEYE_MODELS),
    ("BoofCV fisheye, square grid", [FISHEYE / "square_grid"],
     FISHEYE / "square_grid" / "calibration_target.yaml", FISHEYE_MODELS),
    ("OpenCV stereo sample, left", sorted(STEREO.glob("left*.jpg")), "chessboard_9x6",
     PINHOLE_MODELS),
    ("OpenCV stereo sample, right", sorted(STEREO.glob("right*.jpg")), "chessboard_9x6",
     PINHOLE_MODELS),
)


OMNIDIR = SHARED_DATA / "opencv-omnidir-corners" / "omni_stereocalib_data.xml"
RIG_FISHEYE_MODELS = "kannala_brandt,mei,double_sphere,eucm"
RIG_PINHOLE_MODELS = "pinhole,opencv5,opencv8"


def omnidir_corners(path: Path) -> list:
    """`rigcal rig` arguments of the cv::omnidir stereo pair, its corners written to path
    as a corners.vnl (left00.png ..., right00.png ...)."""
    import cv2

    storage = cv2.FileStorage(str(OMNIDIR), cv2.FILE_STORAGE_READ)
    lines = ["# filename x y level"]
    for camera, key in (("left", "imagePoints1"), ("right", "imagePoints2")):
        node = storage.getNode(key)
        for view in range(node.size()):
            lines += [f"{camera}{view:02d}.png {u!r} {v!r} 0"
                      for u, v in node.at(view).mat().reshape(-1, 2)]
    storage.release()
    path.write_text("\n".join(lines) + "\n")
    return ["--corners", path, "--glob", "left*", "--glob", "right*", "--object-spacing",
            "0.08", "--object-width-n", "6", "--object-height-n", "8", "--imagersize",
            "704", "576"]


def _stereo_detections(work: Path) -> list:
    """`rigcal rig` arguments of OpenCV's stereo sample, both cameras detected in work."""
    for camera in ("left", "right"):
        _run(["detect", *sorted(STEREO.glob(f"{camera}*.jpg")), "--target", "chessboard_9x6",
              "-o", work / camera], work / f"detect-{camera}.log")
    return ["--detections", work / "left", work / "right", "--target", "chessboard_9x6",
            "--position-key", r"(\d+)\.jpg$"]


def compare_rig(name: str, arguments: list, models: str, work: Path) -> dict:
    """The model-comparison.json of `rigcal rig --compare-models` on one rig."""
    start = time.perf_counter()
    _run(["rig", *arguments, "--compare-models", models, "-o", work / "out"],
         work / "rig.log")
    table = json.loads((work / "out" / "model-comparison.json").read_text())
    table.update(name=name, seconds=time.perf_counter() - start)
    return table


def _run(argv: list, log: Path) -> None:
    run = subprocess.run([*rigcal_launcher(), *map(str, argv)], capture_output=True,
                         text=True)
    log.write_text(run.stdout + run.stderr)
    if run.returncode != 0:
        raise RuntimeError(f"rigcal {argv[0]} failed ({run.returncode}): "
                           f"{run.stderr.strip()[-400:]}")


def compare(name: str, images: list, target, models: str, work: Path) -> dict:
    """The model-comparison.json of one case, with the command's wall time."""
    _run(["detect", *images, "--target", target, "-o", work / "detections"],
         work / "detect.log")
    start = time.perf_counter()
    _run(["calibrate", work / "detections", "--target", target, "--model", models,
          "--out", work / "out"], work / "calibrate.log")
    table = json.loads((work / "out" / "model-comparison.json").read_text())
    table.update(name=name, seconds=time.perf_counter() - start)
    return table


def _pair(spread) -> str:
    return "—" if spread is None else f"{spread['median_px']:.3f} / {spread['worst_px']:.2f}"


def markdown(table: dict) -> str:
    lines = [f"{table['name']}: {table['views']} views, {table['seconds']:.0f} s; "
             f"reference (R) {table['reference']}, recommended (*) "
             f"{table['recommended']}", "",
             "| model | params | RMS px | held-out px | odd/even median / worst px | "
             "vs reference median / worst px |", "|---|---|---|---|---|---|"]
    for m in table["models"]:
        mark = ("*" if m["model"] == table["recommended"] else "") + \
            ("R" if m["model"] == table["reference"] else "")
        name = f"`{m['model']}` {mark}".strip()
        if m["crossval"] is None:
            lines.append(f"| {name} | | failed: {m['error']} | | | |")
            continue
        held_out = "unposed view" if m["held_out_px"] is None else f"{m['held_out_px']:.4f}"
        lines.append(f"| {name} | {m['num_params']} | {m['rms_px']:.4f} | {held_out} | "
                     f"{_pair(m['crossval'])} | {_pair(m['vs_reference'])} |")
    return "\n".join(lines + ["", f"Why: {table['reason']}.", ""])


def main(argv=()) -> int:
    parser = argparse.ArgumentParser(prog="bench.model_comparison")
    parser.add_argument("--work", type=Path, help="keep the detections and outputs here")
    args = parser.parse_args(list(argv))
    if not (FISHEYE.exists() and STEREO.exists()):
        print(f"skipped: {FISHEYE} or {STEREO} is absent")
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        root = args.work or Path(tmp)
        for c, (name, images, target, models) in enumerate(CASES):
            work = root / f"case{c}"
            work.mkdir(parents=True, exist_ok=True)
            print(markdown(compare(name, images, target, models, work)), flush=True)
        work = root / "rig-stereo"
        work.mkdir(parents=True, exist_ok=True)
        print(markdown(compare_rig("OpenCV stereo sample, rig", _stereo_detections(work),
                                   RIG_PINHOLE_MODELS, work)), flush=True)
        if OMNIDIR.exists():
            work = root / "rig-omnidir"
            work.mkdir(parents=True, exist_ok=True)
            print(markdown(compare_rig("cv::omnidir stereo pair, rig",
                                       omnidir_corners(work / "corners.vnl"),
                                       RIG_FISHEYE_MODELS, work)), flush=True)
    return 0


def bench_model_comparison() -> str:
    """`make bench`'s section: main's tables."""
    import contextlib
    import io
    text = io.StringIO()
    with contextlib.redirect_stdout(text):
        main()
    return "### Which lens model the views support (rigcal calibrate / rig, several models)\n\n" \
        + text.getvalue()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
