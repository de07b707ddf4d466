"""`make bench`: rigcal side by side with mrcal and OpenCV, on the same data, in one run.

Each benchmark prints a markdown table; times are the minimum over repeats
(the least disturbed run), ratios are peer time / rigcal time (> 1: rigcal is
faster).  Benchmarks are registered in BENCHMARKS; `python -m rigcal.bench NAME`
runs one.

    .venv/bin/python -m rigcal.bench            # all
    .venv/bin/python -m rigcal.bench projection
"""
from __future__ import annotations

import argparse
import importlib
import inspect
import time
from typing import Callable

import numpy as np


def timed(function: Callable[[], object], *, repeats: int = 2) -> tuple[object, float]:
    """(the last result of `function()`, minimum wall-clock seconds over `repeats` runs)."""
    best, result = float("inf"), None
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        best = min(best, time.perf_counter() - start)
    return result, best


def best_time(function: Callable[[], object], *, repeats: int = 5) -> float:
    """Minimum wall-clock seconds of `function()` over `repeats` runs (after one warm-up)."""
    function()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return min(times)


def bench_projection(*, points: int = 1_000_000, seed: int = 1) -> str:
    """Projection of `points` random points through OpenCV-family models, with and
    without gradients: rigcal.calib.project vs mrcal.project vs cv2.projectPoints."""
    import cv2
    import mrcal

    from rigcal import calib

    rng = np.random.default_rng(seed)
    xyz = np.concatenate([rng.uniform(-0.5, 0.5, (points, 2)), np.ones((points, 1))], 1)
    xyz *= rng.uniform(1, 4, (points, 1))
    rows = ["| model | gradients | rigcal ms | mrcal ms | OpenCV ms | mrcal/rigcal | "
            "OpenCV/rigcal | max abs diff vs mrcal (px) |",
            "|---|---|---|---|---|---|---|---|"]
    for model in ("opencv4", "opencv8", "opencv12"):
        info = calib.model_info(model)
        params = np.array([1200, 1190, 640, 512] + [0.01 * (-1) ** i for i in
                                                    range(info.opencv_num_distortion)])
        K = np.array([[params[0], 0, params[2]], [0, params[1], params[3]], [0, 0, 1.0]])
        zeros = np.zeros(3)
        for gradients in (False, True):
            ours = best_time(lambda: calib.project(xyz, model, params, get_gradients=gradients))
            theirs = best_time(lambda: mrcal.project(xyz, info.mrcal_lensmodel, params,
                                                     get_gradients=gradients))
            opencv = best_time(lambda: cv2.projectPoints(xyz, zeros, zeros, K, params[4:]))
            diff = np.max(np.abs(calib.project(xyz, model, params) -
                                 mrcal.project(xyz, info.mrcal_lensmodel, params)))
            # cv2.projectPoints' Python binding always returns (so computes) its
            # Jacobian, so the same call stands for both rows.
            rows.append(f"| {model} | {'yes' if gradients else 'no'} | {1e3 * ours:.1f} | "
                        f"{1e3 * theirs:.1f} | {1e3 * opencv:.1f} | {theirs / ours:.2f} | "
                        f"{opencv / ours:.2f} | {diff:.1e} |")
    return (f"### Projection, {points:,} points (min of 5 runs)\n\n" + "\n".join(rows) + "\n")


#: name -> "module:function" returning a markdown string; imported only when run.
BENCHMARKS: dict[str, str] = {
    "projection": "rigcal.bench:bench_projection",
    "cli": "rigcal.bench_cli:bench_cli_startup",
    "single": "rigcal.calib.bench_single:bench_single",
    "disks": "rigcal.rig.bench_disks:bench_disks",
    "tags": "rigcal.rig.bench_tags:bench_tags",
    "tags-real": "rigcal.rig.bench_tags:bench_tags_real",
    "tags-time": "rigcal.rig.bench_tags:bench_tags_breakdown",
    "rig": "rigcal.rig.bench_rig:bench_rig",
    "recon": "rigcal.recon.bench_recon:bench_recon",
    "weak": "rigcal.recon.weak.bench_weak:bench_weak",
    "weak-images": "rigcal.recon.weak.bench_weak:bench_images",
    "stratified": "rigcal.recon.stratified.bench_stratified:bench_stratified",
}


def benchmark(name: str) -> Callable[[], str]:
    """The function registered under `name`."""
    module, function = BENCHMARKS[name].split(":")
    return getattr(importlib.import_module(module), function)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m rigcal.bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true",
                        help="small cases only, for benchmarks that offer them (e.g. rig)")
    parser.add_argument("names", nargs="*", metavar="NAME",
                        help=f"benchmarks to run (default: all of {', '.join(BENCHMARKS)})")
    args = parser.parse_args(argv)
    parser_quick = args.quick
    unknown = [n for n in args.names if n not in BENCHMARKS]
    if unknown:
        parser.error(f"unknown benchmark(s) {', '.join(unknown)}; known: {', '.join(BENCHMARKS)}")
    for name in args.names or list(BENCHMARKS):
        function = benchmark(name)
        quick = {"quick": True} if parser_quick and "quick" in inspect.signature(
            function).parameters else {}
        print(function(**quick), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
