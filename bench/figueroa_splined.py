"""mrcal's splined solution of its Figueroa corners against rigcal's (issue #22).

Data: ../shared/data/mrcal-figueroa-overpass/figueroa-overpass-looking-S/splined-0.cameramodel,
whose optimization_inputs hold mrcal's 186 views of a 10x10 board (0.077 m) and its solve:
LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=30_Ny=20_fov_x_deg=170 on a 6016x4016 imager,
core held, regularized, board deflection estimated, every corner an inlier.

- rigcal: `rigcal calibrate` on those corners (a corners.vnl), the same lens model, its
  defaults but outlier rejection (mrcal kept every corner); its core is its own
  stereographic fit's, held, as mrcal-calibrate-cameras holds its seed's.
- cross-validation: each tool's fits to the even and to the odd views (mrcal.optimize on
  each half of mrcal's inputs, started from its solution; `rigcal calibrate` on each half).
- differences: mrcal.projection_diff (an implied rotation fitted, mrcal's default focus),
  median and 95th percentile over a 60-wide grid of the imager, px.
- the corners' levels: mrcal weights each corner's residual by 1/2^level (15 % of these
  at 0.5 or less); the corners.vnl written here carries each corner's level
  (-log2 of mrcal's weight), and rigcal's reader weights its squared error by 1/4^level,
  the same problem (calib.corners).
- mrcal's file is not at an optimum of mrcal 2.2's own problem (an older mrcal wrote it):
  mrcal.optimize from it lowers its cost 13001 -> 6983.  So rigcal is compared with the
  file and with mrcal 2.2's re-solve from it (same weights, same options).
- the same problem: each tool holds its own seed's core; rigcal's splined solve
  (calibrate_single, in-process, the same weights) started from mrcal's core, against
  mrcal 2.2's re-solve: what is left when nothing separates the two.
- as each tool runs by default: `rigcal calibrate` with its outlier rejection (on the
  weighted error, calib.outliers) against mrcal 2.2's re-solve with its own.

    .venv/bin/python -m bench.figueroa_splined
"""
from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from bench import SHARED_DATA
from rigcal.calib.mrcal_model import load_mrcal

MODEL = (SHARED_DATA / "mrcal-figueroa-overpass" / "figueroa-overpass-looking-S"
         / "splined-0.cameramodel")
RIGCAL = str(Path(sys.executable).with_name("rigcal"))


def levels(weights: np.ndarray) -> np.ndarray:
    """mrgingham's decimation levels (int) of mrcal's corner weights 1/2^level (> 0)."""
    return np.rint(-np.log2(weights)).astype(int)


def _corners_vnl(observations: np.ndarray, views: np.ndarray, path: Path) -> None:
    """mrcal's corners.vnl of observations (V, 10, 10, 3) at `views`, row-major corners,
    each with its level (mrcal's weight 1/2^level; a weight <= 0, none here: '-')."""
    lines = ["# filename x y level"]
    for v in views:
        for x, y, w in observations[v].reshape(-1, 3):
            level = levels(np.array([w]))[0] if w > 0 else "-"
            lines.append(f"view{v:03d}.png {x!r} {y!r} {level}")
    path.write_text("\n".join(lines) + "\n")


def rigcal_fit(inputs: dict, views: np.ndarray, folder: Path, *, reject: bool = False):
    """`rigcal calibrate` on the views' corners -> its .cameramodel (mrcal's class); with
    `reject`, its default outlier rejection, else none (mrcal's file kept every corner)."""
    folder.mkdir(parents=True)
    _corners_vnl(inputs["observations_board"], views, folder / "corners.vnl")
    width, height = inputs["imagersizes"][0]
    model = inputs["lensmodel"].replace("LENSMODEL_SPLINED_STEREOGRAPHIC_", "splined_stereographic_")
    run = subprocess.run([RIGCAL, "calibrate", "--corners", "corners.vnl", "--object-spacing",
                          str(inputs["calibration_object_spacing"]), "--object-width-n",
                          str(inputs["observations_board"].shape[2]), "--imagersize", str(width),
                          str(height), "--model", model, "--out", "out"]
                         + ([] if reject else ["--no-outlier-rejection"]),
                         cwd=folder, capture_output=True, text=True)
    if run.returncode != 0:
        raise RuntimeError(f"rigcal calibrate failed: {run.stderr.strip()[-400:]}")
    return load_mrcal().cameramodel(str(folder / "out" / "camera-0.cameramodel"))


def mrcal_fit(inputs: dict, views: np.ndarray):
    """mrcal.optimize on the views of mrcal's own inputs, from its solution -> cameramodel."""
    mrcal = load_mrcal()
    half = dict(inputs)
    half["observations_board"] = inputs["observations_board"][views].copy()
    half["frames_rt_toref"] = inputs["frames_rt_toref"][views].copy()
    indices = inputs["indices_frame_camintrinsics_camextrinsics"][views].copy()
    indices[:, 0] = np.arange(len(views))
    half["indices_frame_camintrinsics_camextrinsics"] = indices
    half["intrinsics"] = inputs["intrinsics"].copy()
    half["calobject_warp"] = inputs["calobject_warp"].copy()
    half["do_apply_outlier_rejection"] = False
    mrcal.optimize(**half)
    return mrcal.cameramodel(imagersize=inputs["imagersizes"][0],
                             intrinsics=(inputs["lensmodel"], half["intrinsics"][0]))


def _cost(inputs: dict) -> float:
    """mrcal's cost (sum of squared weighted residuals and priors) at `inputs`' state."""
    x = load_mrcal().optimizer_callback(**inputs, no_jacobian=True)[1]
    return float(x @ x)


def _rejected(inputs: dict, solved: dict) -> int:
    """Corners an inlier in `inputs` and rejected (weight <= 0) in `solved`."""
    return int(np.sum((inputs["observations_board"][..., 2] > 0)
                      & (solved["observations_board"][..., 2] <= 0)))


def mrcal_resolved(inputs: dict, *, reject: bool = False):
    """(cameramodel, cost before, cost after, corners rejected) of mrcal 2.2's re-solve of its file's problem
    from its solution (its weights, options; outlier rejection off as the file's every
    corner is an inlier, or on with `reject`, as mrcal-calibrate-cameras runs by default)."""
    mrcal = load_mrcal()
    again = dict(inputs)
    for key in ("intrinsics", "frames_rt_toref", "calobject_warp", "observations_board"):
        again[key] = inputs[key].copy()
    again["do_apply_outlier_rejection"] = reject
    before = _cost(again)
    mrcal.optimize(**again)
    return mrcal.cameramodel(imagersize=inputs["imagersizes"][0],
                             intrinsics=(inputs["lensmodel"], again["intrinsics"][0])), \
        before, _cost(again), _rejected(inputs, again)


def same_problem(inputs: dict):
    """rigcal's solve from mrcal's core, with mrcal's weights (squared: calib.corners), as
    a cameramodel: the problem mrcal_resolved solves, in rigcal."""
    import dataclasses

    from rigcal.calib import single
    mrcal = load_mrcal()
    size = inputs["imagersizes"][0]
    core = np.asarray(inputs["intrinsics"][0][:4])
    seed = single._start_splined

    def from_mrcals_core(*args, **kwargs):      # in place of rigcal's stereographic seed
        name, start = seed(*args, **kwargs)
        params = start.params.copy()
        params[:4] = core
        return name, dataclasses.replace(start, params=params) \
            if dataclasses.is_dataclass(start) else start._replace(params=params)
    observations = inputs["observations_board"]
    n = observations.shape[1]
    i, j = np.mgrid[0:n, 0:n].astype(float)
    points = np.stack([j.ravel(), i.ravel(), np.zeros(n * n)], -1) * \
        inputs["calibration_object_spacing"]
    model = inputs["lensmodel"].replace("LENSMODEL_SPLINED_STEREOGRAPHIC_",
                                        "splined_stereographic_")
    single._start_splined = from_mrcals_core
    try:
        ours = single.calibrate_single(
            points, observations[..., :2].reshape(len(observations), -1, 2), model=model,
            image_size=tuple(size), options=single.SingleOptions(compute_covariance=False,
                                                                 estimate_target_shape=True),
            weights=observations[..., 2].reshape(len(observations), -1) ** 2)
    finally:
        single._start_splined = seed
    return mrcal.cameramodel(imagersize=size, intrinsics=(inputs["lensmodel"], ours.params))


def difference(a, b) -> tuple[float, float]:
    """(median, 95th percentile) |projection difference| px of two cameramodels."""
    values, *_ = load_mrcal().projection_diff([a, b], gridn_width=60, use_uncertainties=False)
    values = values[np.isfinite(values)]
    return float(np.median(values)), float(np.percentile(values, 95))


def main(argv=()) -> int:
    if not MODEL.exists():
        print(f"skipped: {MODEL} is absent")
        return 0
    mrcal = load_mrcal()
    reference = mrcal.cameramodel(str(MODEL))
    inputs = reference.optimization_inputs()
    views = np.arange(len(inputs["observations_board"]))
    with tempfile.TemporaryDirectory() as tmp:
        ours = rigcal_fit(inputs, views, Path(tmp) / "all")
        rigcal_halves = [rigcal_fit(inputs, views[k::2], Path(tmp) / f"half{k}") for k in (0, 1)]
        ours_rejecting = rigcal_fit(inputs, views, Path(tmp) / "rejecting", reject=True)
    mrcal_halves = [mrcal_fit(inputs, views[k::2]) for k in (0, 1)]
    resolved, before, after, _ = mrcal_resolved(inputs)
    resolved_rejecting, *_, mrcal_rejected = mrcal_resolved(inputs, reject=True)
    rigcal_rejected = _rejected(inputs, ours_rejecting.optimization_inputs())
    ours_same = same_problem(inputs)
    rows = [("rigcal (corner levels as weights) vs mrcal's file", difference(ours, reference)),
            ("rigcal vs mrcal 2.2's re-solve of the file", difference(ours, resolved)),
            ("the same problem: rigcal from mrcal's core vs mrcal 2.2's re-solve",
             difference(ours_same, resolved)),
            ("mrcal's file vs mrcal 2.2's re-solve of it", difference(reference, resolved)),
            ("both rejecting outliers (their defaults): rigcal vs mrcal 2.2",
             difference(ours_rejecting, resolved_rejecting)),
            ("mrcal 2.2 rejecting vs not", difference(resolved_rejecting, resolved)),
            ("mrcal's odd/even", difference(*mrcal_halves)),
            ("rigcal's odd/even", difference(*rigcal_halves))]
    weights = inputs["observations_board"][..., 2]
    print(f"{int((weights > 0).sum())} corners, "
          f"{100 * float(np.mean(weights[weights > 0] <= 0.5)):.1f} % at level >= 1; "
          f"mrcal 2.2 from the file's solution: cost {before:.0f} -> {after:.0f}")
    print("| projection difference | median px | p95 px |\n|---|---|---|")
    for name, (median, p95) in rows:
        print(f"| {name} | {median:.3f} | {p95:.2f} |")
    core = lambda model: np.round(np.asarray(model.intrinsics()[1][:4]), 2).tolist()  # noqa: E731
    print(f"\nrejecting outliers: rigcal {rigcal_rejected}, mrcal 2.2 {mrcal_rejected} corners")
    print(f"cores (fx fy cx cy, each held from its seed): rigcal {core(ours)}, mrcal's "
          f"file {core(reference)}, mrcal 2.2's re-solve {core(resolved)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
