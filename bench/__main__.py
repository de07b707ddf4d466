"""`make bench`: rigcal side by side with mrcal and OpenCV, on the same data, in one run.

Each benchmark prints a markdown table; times are the minimum over repeats
(the least disturbed run), ratios are peer time / rigcal time (> 1: rigcal is
faster).  Benchmarks are registered in BENCHMARKS; `python -m bench NAME`
runs one (from the repository root).

    .venv/bin/python -m bench            # all
    .venv/bin/python -m bench projection
    .venv/bin/python -m bench --list     # the names, and the modules with their own options
"""
from __future__ import annotations

import argparse
import importlib
import inspect
from typing import Callable

#: name -> "module:function" returning a markdown string; imported only when run.
BENCHMARKS: dict[str, str] = {
    "projection": "bench.projection:bench_projection",
    "cli": "bench.cli:bench_cli_startup",
    "startup": "bench.startup:bench_startup",
    "single": "bench.single:bench_single",
    "disks": "bench.disks:bench_disks",
    "tags": "bench.tags:bench_tags",
    "tags-real": "bench.tags:bench_tags_real",
    "tags-time": "bench.tags:bench_tags_breakdown",
    "charuco": "bench.charuco:bench_charuco",
    "boards": "bench.boards:bench_boards",
    "fisheye": "bench.fisheye:bench_fisheye",
    "splined": "bench.splined:bench_splined",
    "rig": "bench.rig:bench_rig",
    "recon": "bench.recon:bench_recon",
    "recon-fisheye": "bench.recon_fisheye:bench_recon_fisheye",
    "weak": "bench.weak:bench_weak",
    "weak-images": "bench.weak:bench_images",
    "weak-euroc": "bench.weak_euroc:bench_weak_euroc",
    "stratified": "bench.stratified:bench_stratified",
    "real_rigs": "bench.real_rigs:bench_real_rigs",
    "model_comparison": "bench.model_comparison:bench_model_comparison",
    "multi_board": "bench.multi_board:bench_multi_board",
    "uncertainty": "bench.uncertainty:bench_all",
    "capture_guidance": "bench.capture_guidance:bench_capture_guidance",
}

#: Runs with options of their own, outside `make bench`: command line -> what it does.
STANDALONE: dict[str, str] = {
    "python -m bench.bundle [--mrcal --timings --baseline-native SO]":
        "the bundle adjuster alone, C=4, M=200 (A/B against another build)",
    "python -m bench.personnaz [--seeds N --sigma PX]":
        "Personnaz & Sturm §4.3 reproduced on the personnaz preset",
    "python -m bench.rig [--quick | --scaling | --consistency SEEDS]":
        "the rig table's subsets, and SLM's covariance against its errors",
    "python -m bench.recon [sparse|dense|box|boofcv]": "one recon table",
    "python -m bench.recon_fisheye [--side PX --rig RIG | --sparse | --write DIR]":
        "dense latlon stereo (or sparse SIFT) through 190-degree lenses, or the pair",
    "python -m bench.weak [--failures | --images]":
        "the Devernay upgrade's wrong-solution rate, or the upgrade from rendered images",
    "python -m bench.stratified [synthetic|house|eq3|fountain]": "one stratified table",
    "python -m bench.tags": "the three AprilGrid tables in a row",
    "python -m bench.charuco [--quick]": "the ChArUco table (--quick: tilts 0 and 55 only)",
    "python -m bench.boards [--quick --boards NAME,...]":
        "the ECoCheck, chessboard and square-grid tables, or some (--quick: tilts 0 and 55)",
    "python -m bench.multi_board [--write-detections DIR]":
        "the outward rig calibrated through 3 boards, or one scene as detection files",
    "python -m bench.uncertainty [--draws N]":
        "projection uncertainty vs Monte Carlo with N re-solves (default 400) and vs mrcal",
    "python -m bench.capture_guidance [--seeds N]":
        "guided vs random board poses, views to the same worst-case uncertainty",
    "python -m bench.real_rigs [--repeats N --work DIR --rigs NAME,...]":
        "the real-rig table, some rigs, files (and detections) kept in DIR",
    "python -m bench.figueroa_splined":
        "mrcal's splined Figueroa solution against rigcal's, and both tools' odd/even",
    "python -m bench.fisheye_renders SESSION... [--rig RIG]":
        "detection (and the rig) on `rigcal render --preset fisheye_stereo` sessions",
    "python -m bench.model_comparison [--work DIR]":
        "several lens models on the real cameras and rigs, files kept in DIR",
}


def benchmark(name: str) -> Callable[..., str]:
    """The function registered under `name`."""
    module, function = BENCHMARKS[name].split(":")
    return getattr(importlib.import_module(module), function)


def listing() -> str:
    """The registered benchmarks and the standalone command lines, one a line."""
    width = max(map(len, BENCHMARKS))
    lines = ["benchmarks (python -m bench NAME ...):"]
    lines += [f"  {name:<{width}}  {target}" for name, target in BENCHMARKS.items()]
    lines.append("with options of their own (from the repository root):")
    lines += [f"  {command}\n      {what}" for command, what in STANDALONE.items()]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true",
                        help="small cases only, for benchmarks that offer them (e.g. rig)")
    parser.add_argument("--list", action="store_true",
                        help="list the benchmarks (and the standalone runs) and exit")
    parser.add_argument("names", nargs="*", metavar="NAME",
                        help=f"benchmarks to run (default: all of {', '.join(BENCHMARKS)})")
    args = parser.parse_args(argv)
    if args.list:
        print(listing())
        return 0
    unknown = [n for n in args.names if n not in BENCHMARKS]
    if unknown:
        parser.error(f"unknown benchmark(s) {', '.join(unknown)}; known: {', '.join(BENCHMARKS)}")
    for name in args.names or list(BENCHMARKS):
        function = benchmark(name)
        quick = {"quick": True} if args.quick and "quick" in inspect.signature(
            function).parameters else {}
        print(function(**quick), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
