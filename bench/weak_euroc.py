"""The Devernay upgrade on a real moving rig: EuRoC V1_01's stereo pairs
(../shared/data/euroc-v101-stereo-pairs, its PROVENANCE.md), against EuRoC's
published calibration and the ground-truth poses.

From the raw images with the defaults plus one stated assumption about the lenses:
EuRoC's published radial-tangential distortion (written here as two mrcal
.cameramodel files, LENSMODEL_OPENCV4) undistorts the points into one pinhole
(recon.weak.undistortion: f = the mean published focal length, c = the image
centre), which is then the truth of the upgraded K; the rig (rotation, baseline
direction) is compared with EuRoC's T_BS extrinsics, the motions with the ground
truth.  Two runs: without any assumption about the intrinsics (nearly parallel
rotation axes: the covariance names what is not determined) and with zero skew
and square pixels.

    .venv/bin/python -m bench.weak_euroc
"""
from __future__ import annotations

import io
import math
import tempfile
from contextlib import redirect_stdout
from pathlib import Path
from typing import NamedTuple

import numpy as np

from bench import SHARED_DATA
from bench.timing import clock, since

EUROC = SHARED_DATA / "euroc-v101-stereo-pairs"
#: EuRoC's labels of the five positions, in the order of their file names (pairs.csv).
LABELS = ("S", "Q1", "M1", "Q2", "M2")


class Reference(NamedTuple):
    """EuRoC's calibration: cam1_from_cam0 (R (3, 3), t (3,) m) and the ground-truth
    world_from_cam0 (5, 4, 4) of the positions."""

    R: np.ndarray
    t: np.ndarray
    world_from_cam0: np.ndarray


def _sensor(path: Path) -> dict:
    """A Kalibr/EuRoC sensor.yaml (its '%YAML:1.0' line is OpenCV's, not YAML's)."""
    import yaml
    text = path.read_text().replace("%YAML:1.0", "")
    return yaml.safe_load(text)


def write_lenses(folder: Path, out: Path) -> tuple[list[Path], Reference]:
    """camera-0/1.cameramodel of EuRoC's published lenses (opencv4) in `out`, and the
    Reference (extrinsics from the two T_BS, ground truth from gt/)."""
    from rigcal.calib.mrcal_model import load_mrcal
    mrcal = load_mrcal()
    sensors = [_sensor(folder / "calib" / f"cam{c}_sensor.yaml") for c in (0, 1)]
    body_from = [np.array(s["T_BS"]["data"], float).reshape(4, 4) for s in sensors]
    cam1_from_cam0 = np.linalg.inv(body_from[1]) @ body_from[0]
    paths = []
    for c, sensor in enumerate(sensors):
        intrinsics = np.concatenate([sensor["intrinsics"], sensor["distortion_coefficients"]])
        Rt = np.vstack([np.eye(3), np.zeros(3)]) if c == 0 else np.vstack(
            [cam1_from_cam0[:3, :3], cam1_from_cam0[:3, 3]])
        model = mrcal.cameramodel(intrinsics=("LENSMODEL_OPENCV4", intrinsics),
                                  imagersize=np.array(sensor["resolution"]),
                                  extrinsics_Rt_fromref=Rt)
        paths.append(out / f"euroc-cam{c}.cameramodel")
        model.write(str(paths[-1]))
    rows = np.loadtxt(folder / "gt" / "poses_world_T_cam0.csv", delimiter=",", comments="#")
    world_from_cam0 = np.tile(np.eye(4), (len(rows), 1, 1))
    world_from_cam0[:, :3, :] = rows[:, 2:].reshape(-1, 3, 4)
    return paths, Reference(cam1_from_cam0[:3, :3], cam1_from_cam0[:3, 3], world_from_cam0)


def _angle_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))


def _direction_deg(u: np.ndarray, v: np.ndarray) -> float:
    cosine = u @ v / (np.linalg.norm(u) * np.linalg.norm(v))
    return math.degrees(math.acos(np.clip(cosine, -1.0, 1.0)))


def rig_errors(result, K_true: np.ndarray, reference: Reference) -> dict:
    """Errors of the upgraded rig: focal (worst of fx, fy of both cameras, %), principal
    point (worst camera, px), rotation and baseline direction (deg) against EuRoC."""
    focal = result.K[:, [0, 1], [0, 1]] / K_true[0, 0] - 1
    centre = np.linalg.norm(result.K[:, :2, 2] - K_true[:2, 2], axis=1)
    R, t = result.cam1_from_cam0
    return {"focal %": 100 * float(np.max(np.abs(focal))),
            "principal point px": float(np.max(centre)),
            "rotation deg": _angle_deg(R.T @ reference.R),
            "baseline direction deg": _direction_deg(t, reference.t)}


def _motion_error(M: np.ndarray, truth: np.ndarray) -> tuple[float, float, float]:
    """(rotation deg, translation direction deg, length %) of M against truth (4, 4)."""
    return (_angle_deg(M[:3, :3].T @ truth[:3, :3]), _direction_deg(M[:3, 3], truth[:3, 3]),
            100 * (np.linalg.norm(M[:3, 3]) / np.linalg.norm(truth[:3, 3]) - 1))


def motion_errors(result, positions, reference: Reference, calibrated=None
                  ) -> list[tuple[str, tuple, tuple | None]]:
    """Per moving position: (label, errors of the upgrade's X_k = M_k X_ref against the
    ground truth, those of the `calibrated` motion (calibrated_motions) or None);
    errors as _motion_error, the upgrade's unit EuRoC's baseline; positions (n,): the
    file index of each upgrade position."""
    baseline_m = float(np.linalg.norm(reference.t))
    rows = []
    for k, g in enumerate(result.groups.of):
        if g < 0 or k in result.groups.references:
            continue
        ref = result.groups.references[g]
        world_from = reference.world_from_cam0
        truth = np.linalg.inv(world_from[positions[k]]) @ world_from[positions[ref]]
        M = np.array(result.motions[k])
        M[:3, 3] *= baseline_m if result.scale == "baseline" else 1.0
        other = None if calibrated is None else _motion_error(calibrated[k], truth)
        rows.append((f"{LABELS[positions[ref]]}->{LABELS[positions[k]]}",
                     _motion_error(M, truth), other))
    return rows


def calibrated_motions(result, matches, K: np.ndarray, reference: Reference
                       ) -> dict[int, np.ndarray]:
    """{moving position index: X_k = M X_ref (4, 4), metres}: the same tracks (those the
    upgrade kept) triangulated at both positions with EuRoC's calibrated rig (pinhole K
    of the undistorted points, its extrinsics) and aligned (absolute orientation) - the
    motion the images give with EuRoC's rig, to tell the upgrade's errors from the
    ground truth's."""
    from rigcal.calib.absolute_orientation import absolute_orientation
    from rigcal.calib.triangulation import triangulate_two_view
    P0 = K @ np.eye(3, 4)
    P1 = K @ np.column_stack([reference.R, reference.t])
    kept = set(result.point_ids.tolist())
    motions = {}
    for k, g in enumerate(result.groups.of):
        if g < 0 or k in result.groups.references:
            continue
        a, b = (matches.stereo(matches.positions[i]) for i in (result.groups.references[g], k))
        common, i, j = np.intersect1d(a.point, b.point, return_indices=True)
        use = np.array([c in kept for c in common.tolist()])
        X_ref = triangulate_two_view(a.x0[i[use]], a.x1[i[use]], P0, P1).points
        X_k = triangulate_two_view(b.x0[j[use]], b.x1[j[use]], P0, P1).points
        # A triangulated point's error grows as depth^2 (0.11 m baseline): weights, and
        # no point nearer than 0.5 m (a wrong match) or beyond 10 m (no parallax).
        depth = np.minimum(X_ref[:, 2], X_k[:, 2])
        valid = (depth > 0.5) & (np.maximum(X_ref[:, 2], X_k[:, 2]) < 10)
        fit = absolute_orientation(X_k[valid], X_ref[valid], weights=depth[valid]**-2.0)
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = fit.R_a_from_b, fit.t_a_from_b
        motions[k] = M
    return motions


def _run(name: str, argv: list) -> str:
    """A weak command in this process (its output captured); raises its InputError."""
    import argparse
    from rigcal.app.commands import weak as cli
    command = next(c for c in cli.COMMANDS if c.name == name)
    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    output = io.StringIO()
    with redirect_stdout(output):
        command.run(parser.parse_args([str(a) for a in argv]))
    return output.getvalue()


class Run(NamedTuple):
    """One upgrade: its result (None when refused), the refusal, the CPU seconds."""

    result: object
    refusal: str
    seconds: float


def _upgrade(matches, cameras, *, assume: bool) -> Run:
    from rigcal.app.pipeline.weak import UpgradeOptions, upgrade
    from rigcal.errors import InputError
    options = dict(zero_skew=True, square_pixels=True) if assume else {}
    start = clock()
    try:
        upgrade(matches, cameras, UpgradeOptions(**options))
        refusal = ""
    except InputError as exc:
        refusal = exc.message
    seconds = since(start).cpu
    kept = upgrade(matches, cameras, UpgradeOptions(**options, check=False))
    return Run(kept, refusal, seconds)


def _row(name: str, run: Run, errors: dict) -> str:
    std = run.result.uncertainty.std
    predicted = {"focal %": max(std["camera 0 focal %"], std["camera 1 focal %"]),
                 "principal point px": max(std["camera 0 principal point px"],
                                           std["camera 1 principal point px"]),
                 "rotation deg": std["rotation deg"],
                 "baseline direction deg": std["baseline direction deg"]}
    cells = " | ".join(f"{errors[k]:.3g} ± {predicted[k]:.2g}" for k in errors)
    verdict = "refused: not determined" if run.refusal else "accepted"
    return f"| {name} | {cells} | {run.result.rms_px:.3f} | {verdict} |"


def bench_weak_euroc() -> str:
    """Markdown: the EuRoC comparison (module doc)."""
    if not (EUROC / "cam0").is_dir():
        return f"### Devernay upgrade on EuRoC V1_01\n\nskipped: {EUROC} is absent\n"
    from rigcal.app.pipeline.weak import load_matches, read_weak_rig
    from rigcal.recon.weak.undistortion import undistortion_from
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        lenses, reference = write_lenses(EUROC, tmp)
        start = clock()
        _run("weak-calibrate", [EUROC, "-o", tmp / "weak.json", "--image-size", 752, 480,
                                "--undistort", *lenses])
        printed = _run("upgrade", [EUROC, "--weak", tmp / "weak.json", "-o", tmp / "out",
                                   "--undistort", *lenses, "--zero-skew", "--square-pixels"])
        command_seconds = since(start).cpu
        undistortion = undistortion_from(lenses)
        matches = load_matches(EUROC, min_positions=2, undistort=undistortion)
        cameras = read_weak_rig(tmp / "weak.json")[1]
    runs = {"no assumption": _upgrade(matches, cameras, assume=False),
            "zero skew, square pixels": _upgrade(matches, cameras, assume=True)}
    lines = ["### Devernay upgrade on EuRoC V1_01 (5 raw stereo pairs, distortion from "
             "EuRoC's calibration)", "",
             f"weak-calibrate + upgrade --zero-skew --square-pixels from the images: "
             f"{command_seconds:.1f} s CPU. Error ± predicted 1 sigma (bundle covariance); "
             f"truth: the undistorted pinhole f = {undistortion.focal_px:.2f} px, c = "
             f"({undistortion.centre[0]:.1f}, {undistortion.centre[1]:.1f}); EuRoC's "
             "rotation and baseline direction.", "",
             "| intrinsics assumed | focal err % | principal point err px | rotation err deg "
             "| baseline direction err deg | image RMS px | verdict |",
             "|---|---|---|---|---|---|---|"]
    for name, run in runs.items():
        lines.append(_row(name, run, rig_errors(run.result, undistortion.K, reference)))
    free = runs["no assumption"].result
    labels = [LABELS[p] for p in matches.positions]
    lines += ["", f"Pairs {', '.join(f'{labels[a]}-{labels[b]}' for a, b in free.pairs)}, "
              f"rotation axes {free.axes_angle_deg:.1f} deg apart; not determined without "
              f"an assumption: {', '.join(free.uncertainty.undetermined) or 'nothing'}.", "",
              "| motion | motion from | rotation err deg | translation direction err deg | "
              "length err % |", "|---|---|---|---|---|"]
    calibrated = calibrated_motions(runs["zero skew, square pixels"].result, matches,
                                    undistortion.K, reference)
    for name, run in runs.items():
        for label, ours, theirs in motion_errors(run.result, matches.positions, reference,
                                                 calibrated):
            lines.append(f"| {label} | upgrade, {name} | {ours[0]:.3f} | {ours[1]:.2f} | "
                         f"{ours[2]:+.1f} |")
    for label, _, theirs in motion_errors(runs["no assumption"].result, matches.positions,
                                          reference, calibrated):
        lines.append(f"| {label} | EuRoC's calibrated rig, same tracks | {theirs[0]:.3f} | "
                     f"{theirs[1]:.2f} | {theirs[2]:+.1f} |")
    lines += ["", "Motion errors are against the ground truth (gt/poses_world_T_cam0.csv); "
              "the upgrade's unit is EuRoC's baseline (0.110 m)."]
    lines += ["", "The command's summary:", "", "```text", printed.strip(), "```"]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(bench_weak_euroc())
