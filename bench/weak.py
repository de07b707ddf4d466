"""Accuracy of the Devernay upgrade on synthetic rigs, side by side with the same
points triangulated by the fully calibrated (true) rig.

    .venv/bin/python -m bench.weak              # accuracy table
    .venv/bin/python -m bench.weak --failures   # wrong-solution rate
    .venv/bin/python -m bench.weak --images     # from rendered images
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from bench.timing import clock, since
from rigcal.calib import poses
from rigcal.calib.absolute_orientation import absolute_orientation
from rigcal.calib.triangulation import triangulate_two_view
from rigcal.recon.table import read_array
from rigcal.recon.weak.devernay import upgrade as devernay
from rigcal.recon.weak.synthetic import make_scene, weak_rig


def _relative_shape_error(truth: np.ndarray, points: np.ndarray) -> float:
    fit = absolute_orientation(truth, points, with_scale=True)
    return fit.rms / np.sqrt(np.mean(np.sum((truth - truth.mean(0))**2, axis=1)))


#: A run is "wrong" when its shape error or focal error exceeds these: the right
#: solutions at 0.5 px, 4 positions stay below 1.6 % and 5 % over seeds 0-49; the
#: wrong ones are above 7 % and 17 %.
WRONG_SHAPE, WRONG_FOCAL = 0.03, 0.10


def _one(noise_px: float, positions: int, seed: int, **options):
    scene = make_scene(positions=positions, points=40, noise_px=noise_px, seed=seed)
    cameras, stereo = weak_rig(scene, method="lmeds")
    result = devernay.upgrade(stereo, cameras, **options)
    calibrated = triangulate_two_view(scene.pixels[0, 0], scene.pixels[0, 1],
                                      scene.projection(0), scene.projection(1)).points
    focal = np.abs(result.K[:, [0, 1], [0, 1]] / scene.K[:, [0, 1], [0, 1]] - 1).max()
    centre = np.abs(result.K[:, :2, 2] - scene.K[:, :2, 2]).max()
    rotation = np.degrees(poses.rotation_angle(result.cam1_from_cam0.R.T
                                               @ scene.cam1_from_cam0.R))
    return (_relative_shape_error(scene.points[result.point_ids], result.points),
            _relative_shape_error(scene.points, calibrated), focal, centre, rotation,
            result.rms_px)


def bench_weak(*, noises=(0.1, 0.5, 1.0), position_counts=(3, 5), seeds=(0, 1, 2)) -> str:
    """Markdown table: median over seeds of each error (a refused run counts as inf)."""
    rows = ["| noise px | positions | shape err upgrade % | shape err calibrated rig % | "
            "focal err % | centre err px | extrinsic rot err deg | image RMS px |",
            "|---|---|---|---|---|---|---|---|"]
    for noise in noises:
        for n in position_counts:
            values = []
            for seed in seeds:
                try:
                    values.append(_one(noise, n, seed))
                except (devernay.DegenerateMotionError, devernay.ImplausibleUpgradeError):
                    values.append((np.inf,) * 6)      # refused: counted as a failure
            m = np.median(np.array(values), axis=0)
            rows.append(f"| {noise} | {n} | {100 * m[0]:.2f} | {100 * m[1]:.2f} | "
                        f"{100 * m[2]:.2f} | {m[3]:.2f} | {m[4]:.3f} | {m[5]:.3f} |")
    return ("### Devernay upgrade vs calibrated rig, 40 points, median of "
            f"{len(seeds)} seeds\n\n" + "\n".join(rows) + "\n")


def failure_rate(*, noise_px: float = 0.5, positions: int = 4, seeds=range(50),
                 **options) -> str:
    """Markdown: how often the upgrade returns a wrong rig (WRONG_SHAPE/WRONG_FOCAL),
    refuses a general motion (degenerate or implausible) or is right, over seeds."""
    outcomes = {"right": [], "wrong (returned)": [], "refused: implausible": [],
                "refused: degenerate": []}
    for seed in seeds:
        try:
            shape, _, focal, *_ = _one(noise_px, positions, seed, **options)
        except devernay.ImplausibleUpgradeError:
            outcomes["refused: implausible"].append(seed)
            continue
        except devernay.DegenerateMotionError:
            outcomes["refused: degenerate"].append(seed)
            continue
        wrong = shape > WRONG_SHAPE or focal > WRONG_FOCAL
        outcomes["wrong (returned)" if wrong else "right"].append(seed)
    rows = ["| outcome | runs | seeds |", "|---|---|---|"] + [
        f"| {name} | {len(found)} | {' '.join(map(str, found)) if name != 'right' else ''} |"
        for name, found in outcomes.items()]
    return (f"### Devernay upgrade outcomes, {noise_px} px, {positions} positions, 40 points, "
            f"{len(list(seeds))} seeds (general motions: every refusal is a failure)\n\n"
            + "\n".join(rows) + "\n")


class ImageUpgrade(NamedTuple):
    """`rigcal upgrade FOLDER` against the rendered truth: focal_error (relative, worst
    of fx, fy of both cameras), shape_error (similarity-aligned RMS over the best
    KEPT_FRACTION of the points / their RMS radius), points (compared), seconds (CPU)."""

    focal_error: float
    shape_error: float
    points: int
    seconds: float


#: A tracked point on a cube edge gets the wrong face's truth (nearest pixel): the
#: shape error is measured on the best 90 %, after a first alignment of all of them.
KEPT_FRACTION = 0.9


def _run_command(name: str, argv: list) -> None:
    import argparse
    from rigcal.app.commands import weak as cli
    command = next(c for c in cli.COMMANDS if c.name == name)
    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    command.run(parser.parse_args([str(a) for a in argv]))


def upgrade_folder(folder, truth_map: np.ndarray, out) -> ImageUpgrade:
    """weak-calibrate + upgrade of an image folder (recon.weak.rendered), vs truth_map
    (H, W, 3) of camera 0 at position 0."""
    from pathlib import Path
    import mrcal
    from rigcal.recon.weak import images, rendered
    out = Path(out)
    start = clock()
    size = [str(v) for v in rendered.IMAGE_SIZE]
    _run_command("weak-calibrate", [folder, "-o", out / "weak.json", "--image-size", *size])
    _run_command("upgrade", [folder, "--weak", out / "weak.json", "-o", out])
    seconds = since(start).cpu
    focal = np.array([mrcal.cameramodel(str(out / f"camera-{c}.cameramodel")).intrinsics()[1][:2]
                      for c in (0, 1)])
    focal_error = float(np.max(np.abs(focal / np.array(rendered.INTRINSICS[:2]) - 1)))
    table = read_array(out / "points.vnl", ["point", "X", "Y", "Z"], what="points")
    first = images.match_positions(images.read_image_pairs(folder)[0],
                                   min_positions=2).stereo(0)
    _, a, b = np.intersect1d(table[:, 0].astype(int), first.point, return_indices=True)
    ij = np.round(first.x0[b]).astype(int)
    truth, points = truth_map[ij[:, 1], ij[:, 0]], table[a, 1:]
    fit = absolute_orientation(truth, points, with_scale=True)
    kept = np.argsort(np.linalg.norm(fit.residuals, axis=1))[:int(KEPT_FRACTION * len(a))]
    return ImageUpgrade(focal_error, _relative_shape_error(truth[kept], points[kept]),
                        len(a), seconds)


def bench_images() -> str:
    """Markdown row: the upgrade from rendered images (3 positions, 10 deg)."""
    import tempfile
    from rigcal.recon.weak import rendered
    with tempfile.TemporaryDirectory() as tmp:
        truth = rendered.write_rig_images(tmp)
        r = upgrade_folder(tmp, truth, tmp)
    return ("### Devernay upgrade from rendered images (3 positions, 10 deg, 400x300)\n\n"
            "| points | focal err % | shape err % | CPU s |\n|---|---|---|---|\n"
            f"| {r.points} | {100 * r.focal_error:.2f} | {100 * r.shape_error:.2f} | "
            f"{r.seconds:.1f} |\n")


if __name__ == "__main__":
    import sys
    if "--images" in sys.argv[1:]:
        print(bench_images())
    else:
        print(failure_rate() if "--failures" in sys.argv[1:] else bench_weak())
