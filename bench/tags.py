"""Benchmark of the AprilGrid detector against raw libapriltag and cv2.aruco on renders.

    .venv/bin/python -m bench tags        # renders: rate, corner errors, time
    .venv/bin/python -m bench tags-time   # where rigcal's time goes (cProfile)
    .venv/bin/python -m bench tags-real   # real EuRoC frames: homography residual

Renders (targets.render) Kalibr's 6x6 AprilGrid (tag36h11, 88 mm tags, spacing 0.3, corner
squares) through a 752x480 pinhole camera (f = 460 px, EuRoC-like; tags ~25-40 px) at tilts
0/30/45/60 degrees, blur sigma 0.5/1.0/1.5 px with noise 1/2/3 % of full scale (one image per
pair and tilt; a random tilt axis and roll), once with Kalibr's 2-bit tag border and once with
a 1-bit border.  Ground truth = the exact images of the tag corners.  Rows:

  rigcal                  targets.apriltag.detect_aprilgrid (default AprilGrid passes,
                          template fit, grid completion), one thread
  raw libapriltag         one pass, libapriltag's own edge refinement (decimate 2, no
                          dilation), with the family's border widened to the print's
  cv2.aruco APRILTAG      cv2.aruco.detectMarkers, DICT_APRILTAG_36h11,
                          CORNER_REFINE_APRILTAG, markerBorderBits = the print's border;
                          its corners shifted by -0.5 px to rigcal's pixel convention
  rigcal, 2 threads       the same with AprilTagOptions.nthreads = 2 (libapriltag's threads
                          and the template fits')
  raw libapriltag, 2 threads  libapriltag's nthreads = 2

detected = correct tags / fully visible tags (a tag counts as correct when its id is on the grid
and its corners lie within 3 px of the truth; others are counted as wrong).  Errors are
|measured - true| corner distances in pixels over correct tags; bias = |mean error vector|;
"on common tags" compares rigcal's RMS with cv2.aruco's on the tags both found.  Times per
image: the methods run interleaved on each image, REPEATS times, best wall-clock and best CPU
(time.process_time) kept; "× raw" = a row's wall time / raw libapriltag's on as many threads,
measured in the same run.  Renders use 16x16 samples per pixel at edges
(RenderOptions.supersample), so the truth is exact to ~0.01 px (4x4 samples quantise an
axis-aligned edge to 1/4 px).
"""
from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import cv2
import numpy as np

from bench import SHARED_DATA
from bench.renders import pinhole_camera, tilted
from bench.timing import best_of, load_average


SIZE = (752, 480)
FOCAL_PX = 460.0
DISTANCE_M = 0.95
TILTS_DEG = (0, 30, 45, 60)
BLURS_PX = (0.5, 1.0, 1.5)
NOISES = (0.01, 0.02, 0.03)
BORDERS = (2, 1)
FACING_CAMERA = np.diag([1.0, -1.0, -1.0])
CORRECT_WITHIN_PX = 3.0   # a detection farther than this from its id's truth is a wrong one
SUPERSAMPLE = 16
REPEATS = 3
# issue 4's targets
TARGET_RMS_PX = 0.05
TARGET_DETECTED = 0.99
TARGET_TIME_RATIO = 1.5


@dataclasses.dataclass(frozen=True)
class Scene:
    tilt_deg: int
    border_bits: int
    image: np.ndarray      # (H, W) uint8
    truth: np.ndarray      # (T, 4, 2) true corners, libapriltag/Kalibr corner order
    visible: np.ndarray    # (T,) bool: all four corners inside the image
    spec: object           # AprilGridSpec


@dataclasses.dataclass(frozen=True)
class MethodResult:
    ids: np.ndarray        # (N,)
    corners: np.ndarray    # (N, 4, 2)
    seconds: float         # best wall-clock
    cpu_seconds: float = float("nan")   # best CPU (process) time


def _scenes(seed: int, tilts=TILTS_DEG) -> list[Scene]:
    from rigcal.targets import render
    from rigcal.targets.specs.aprilgrid import AprilGridSpec
    project, unproject, rays = pinhole_camera(FOCAL_PX, SIZE)
    rng = np.random.default_rng(seed)
    scenes = []
    for border in BORDERS:
        spec = AprilGridSpec(borderBits=border)
        corners = spec.corner_positions()
        for tilt in tilts:
            for blur, noise in zip(BLURS_PX, NOISES):
                # Board y up -> camera y down, the printed side facing the camera.
                R = tilted(rng, tilt, max_roll_rad=0.5) @ FACING_CAMERA
                t = np.array([0.0, 0.0, DISTANCE_M]) - R @ corners.mean(axis=0)
                options = render.RenderOptions(blur_sigma_px=blur, read_noise=noise,
                                               supersample=SUPERSAMPLE)
                image = render.render(spec, (R, t), unproject=unproject, image_size=SIZE,
                                      project=project, rays=rays, options=options,
                                      noise_rng=np.random.default_rng(
                                          [seed, border, tilt, int(blur * 10)])).image
                truth = project(corners @ R.T + t).reshape(-1, 4, 2)
                inside = ((truth >= 1) & (truth <= np.array(SIZE) - 2)).all(axis=(1, 2))
                scenes.append(Scene(tilt, border, _as_u8(image), truth, inside, spec))
    return scenes


def _as_u8(image: np.ndarray) -> np.ndarray:
    if image.dtype == np.uint8:
        return image
    scale = 255.0 if image.max() <= 1.0 else 1.0
    return np.clip(np.rint(image * scale), 0, 255).astype(np.uint8)


def _rigcal(scene: Scene, threads: int = 1) -> MethodResult:
    from rigcal.targets.apriltag import detect_aprilgrid
    from rigcal.targets.apriltag_passes import APRILGRID_PASSES, AprilTagOptions
    options = AprilTagOptions(black_border_bits=scene.border_bits, passes=APRILGRID_PASSES,
                              nthreads=threads)
    tag_corners = scene.spec.corner_positions().reshape(-1, 4, 3)
    found, best = best_of(lambda: detect_aprilgrid(scene.image, tag_corners, options=options),
                          repeats=REPEATS)
    return MethodResult(found.ids, found.corners, *best)


def _raw_libapriltag(scene: Scene, threads: int = 1) -> MethodResult:
    from rigcal.targets import _apriltag
    native = _apriltag.DetectorOptions()
    native.nthreads = threads
    detector = _apriltag.Detector("tag36h11", scene.border_bits, native)
    (ids, _, _, corners, _, _), best = best_of(lambda: detector.detect(scene.image),
                                               repeats=REPEATS)
    return MethodResult(ids.astype(int), corners, *best)


def _aruco(scene: Scene) -> MethodResult:
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    params = cv2.aruco.DetectorParameters_create()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_APRILTAG
    params.markerBorderBits = scene.border_bits
    (corners, ids, _), best = best_of(
        lambda: cv2.aruco.detectMarkers(scene.image, dictionary, parameters=params),
        repeats=REPEATS)
    if ids is None:
        return MethodResult(np.zeros(0, int), np.zeros((0, 4, 2)), *best)
    # OpenCV 4.6's DICT_APRILTAG_36h11 returns the upright tag's bottom-right, bottom-left,
    # top-left, top-right (measured on these renders): reorder to libapriltag's BL, BR, TR, TL.
    # Its CORNER_REFINE_APRILTAG corners put pixel (0, 0)'s centre at (0.5, 0.5), libapriltag's
    # convention (mean error (+0.47, +0.47) px on these renders before the shift): convert.
    quads = np.array(corners, float).reshape(-1, 4, 2)[:, [1, 0, 3, 2]] - 0.5
    return MethodResult(ids.reshape(-1).astype(int), quads, *best)


THREADS = 2   # the second rigcal and raw rows: both on this many threads
RAW, RAW_THREADED = "raw libapriltag", f"raw libapriltag, {THREADS} threads"
# name: (method, the raw libapriltag row its "× raw" divides by: the same number of threads)
METHODS = {"rigcal": (_rigcal, RAW), RAW: (_raw_libapriltag, RAW),
           "cv2.aruco APRILTAG": (_aruco, RAW),
           f"rigcal, {THREADS} threads": (functools.partial(_rigcal, threads=THREADS),
                                          RAW_THREADED),
           RAW_THREADED: (functools.partial(_raw_libapriltag, threads=THREADS), RAW_THREADED)}


def _score(scene: Scene, result: MethodResult):
    """(errors {tag: (4, 2)} of correct visible tags, wrong count)."""
    on_grid = (result.ids >= 0) & (result.ids < len(scene.truth))
    errors, wrong = {}, int((~on_grid).sum())
    for tag, quad in zip(result.ids[on_grid], result.corners[on_grid]):
        e = quad - scene.truth[tag]
        if np.linalg.norm(e, axis=1).max() > CORRECT_WITHIN_PX:
            wrong += 1
        elif scene.visible[tag]:
            errors[int(tag)] = e
    return errors, wrong


def _rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(e ** 2, axis=-1)))) if len(e) else float("nan")


@dataclasses.dataclass
class _Tally:
    """One method's totals over a group of scenes."""

    errors: list = dataclasses.field(default_factory=list)   # (4, 2) per correct tag
    correct: int = 0
    wrong: int = 0
    wall: list = dataclasses.field(default_factory=list)
    cpu: list = dataclasses.field(default_factory=list)


def _stats(e: np.ndarray) -> str:
    if not len(e):
        return "– | – | –"
    norms = np.linalg.norm(e, axis=1)
    return (f"{np.sqrt(np.mean(norms ** 2)):.4f} | {np.percentile(norms, 95):.4f} | "
            f"{np.linalg.norm(e.mean(axis=0)):.4f}")


def _group_rows(group: list[Scene]) -> tuple[list[str], dict]:
    """Table rows of one (border, tilt) group and rigcal's figures for the verdict."""
    total = sum(int(s.visible.sum()) for s in group)
    tallies = {name: _Tally() for name in METHODS}
    common_rigcal, common_aruco = [], []
    for scene in group:
        per_method = {}
        for name, (method, _) in METHODS.items():   # interleaved on the same image
            result = method(scene)
            errors, wrong = _score(scene, result)
            per_method[name] = errors
            t = tallies[name]
            t.errors += list(errors.values())
            t.correct += len(errors)
            t.wrong += wrong
            t.wall.append(result.seconds)
            t.cpu.append(result.cpu_seconds)
        both = set(per_method["rigcal"]) & set(per_method["cv2.aruco APRILTAG"])
        common_rigcal += [per_method["rigcal"][k] for k in both]
        common_aruco += [per_method["cv2.aruco APRILTAG"][k] for k in both]
    rows = []
    for name, t in tallies.items():
        e = np.concatenate(t.errors) if t.errors else np.zeros((0, 2))
        ms, cpu_ms = 1e3 * np.mean(t.wall), 1e3 * np.mean(t.cpu)
        raw_ms = 1e3 * np.mean(tallies[METHODS[name][1]].wall)
        rows.append(f"| {name} | {t.correct}/{total} ({100 * t.correct / total:.1f} %) | "
                    f"{t.wrong} | {_stats(e)} | {ms:.1f} | {cpu_ms:.1f} | {ms / raw_ms:.2f} |")
    rigcal, threaded = tallies["rigcal"], f"rigcal, {THREADS} threads"
    e = np.concatenate(rigcal.errors) if rigcal.errors else np.zeros((0, 2))
    verdict = dict(rate=rigcal.correct / total, rms=_rms(e), wrong=rigcal.wrong,
                   ratio=np.mean(rigcal.wall) / np.mean(tallies[RAW].wall),
                   threaded_ratio=np.mean(tallies[threaded].wall)
                   / np.mean(tallies[RAW_THREADED].wall),
                   common=(len(common_rigcal), _rms(np.array(common_rigcal)),
                           _rms(np.array(common_aruco))))
    return rows, verdict


def _verdict_line(border: int, tilt: int, v: dict) -> str:
    n, ours, aruco = v["common"]
    checks = [f"detected {100 * v['rate']:.1f} % "
              f"({'met' if v['rate'] >= TARGET_DETECTED else 'NOT met'})",
              f"RMS {v['rms']:.4f} px ({'met' if v['rms'] <= TARGET_RMS_PX else 'NOT met'})",
              f"time {v['ratio']:.2f}x raw ({'met' if v['ratio'] <= TARGET_TIME_RATIO else 'NOT met'}; "
              f"{v['threaded_ratio']:.2f}x on {THREADS} threads each)",
              f"wrong ids {v['wrong']}"]
    if n:
        checks.append(f"on {n} tags both found: rigcal {ours:.4f} vs cv2.aruco {aruco:.4f} px "
                      f"({'met' if ours <= aruco else 'NOT met'})")
    return f"- border {border}, tilt {tilt}: " + "; ".join(checks)


def bench_tags(*, seed: int = 4, quick: bool = False) -> str:
    """Markdown table: per border, tilt and method, detection rate, corner RMS / p95, bias,
    wall and CPU ms per image and the time ratio to raw libapriltag; then issue 4's targets."""
    scenes = _scenes(seed, tilts=(0, 60) if quick else TILTS_DEG)
    rows = ["| border bits | tilt (deg) | method | detected | wrong | RMS (px) | p95 (px) | "
            "|bias| (px) | wall ms / image | CPU ms / image | × raw |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    verdicts = []
    for border in BORDERS:
        for tilt in sorted({s.tilt_deg for s in scenes}):
            group = [s for s in scenes if s.tilt_deg == tilt and s.border_bits == border]
            group_rows, verdict = _group_rows(group)
            rows += [f"| {border} | {tilt} " + r for r in group_rows]
            verdicts.append(_verdict_line(border, tilt, verdict))
    load = load_average()
    return (f"### AprilGrid corners, {SIZE[0]}x{SIZE[1]} renders, 6x6 tag36h11 grid with corner "
            f"squares, blur {'/'.join(map(str, BLURS_PX))} px, noise "
            f"{'/'.join(f'{100 * n:.0f}' for n in NOISES)} % (3 images per tilt and border, "
            f"seed {seed}; load average {load})\n\n" + "\n".join(rows)
            + "\n\nissue 4's targets (rigcal): RMS <= 0.05 px, >= 99 % found, <= 1.5x raw "
              "libapriltag, no worse than cv2.aruco on common tags\n\n"
            + "\n".join(verdicts) + "\n")


# ---------------------------------------------------------------- where rigcal's time goes

def bench_tags_breakdown(*, seed: int = 4) -> str:
    """Markdown table: rigcal's CPU time per image split into the template fits, the
    libapriltag passes and the rest (Python), measured with cProfile (whose own overhead falls
    on the Python share) over the renders of bench_tags."""
    import cProfile
    import pstats
    from rigcal.targets.apriltag import detect_aprilgrid
    from rigcal.targets.apriltag_passes import APRILGRID_PASSES, AprilTagOptions
    rows = ["| border bits | images | total ms / image | template fits ms | libapriltag ms | "
            "Python ms | raw libapriltag ms |", "|---|---|---|---|---|---|---|"]
    for border in BORDERS:
        scenes = [s for s in _scenes(seed) if s.border_bits == border]
        options = AprilTagOptions(black_border_bits=border, passes=APRILGRID_PASSES)
        tag_corners = scenes[0].spec.corner_positions().reshape(-1, 4, 3)
        detect_aprilgrid(scenes[0].image, tag_corners, options=options)   # caches built
        profile = cProfile.Profile()
        profile.enable()
        for scene in scenes:
            detect_aprilgrid(scene.image, tag_corners, options=options)
        profile.disable()
        stats = pstats.Stats(profile).stats   # {(file, line, name): (cc, nc, tottime, cumtime, _)}
        total = sum(v[3] for k, v in stats.items() if k[2] == "detect_aprilgrid")
        fits = sum(v[2] for k, v in stats.items() if "fit_tag_templates" in k[2])
        passes = sum(v[2] for k, v in stats.items() if k[2].endswith("_apriltag.detect>"))
        raw = np.mean([_raw_libapriltag(scene).cpu_seconds for scene in scenes])
        n = len(scenes)
        rows.append(f"| {border} | {n} | {1e3 * total / n:.1f} | {1e3 * fits / n:.1f} | "
                    f"{1e3 * passes / n:.1f} | {1e3 * (total - fits - passes) / n:.1f} | "
                    f"{1e3 * raw:.1f} |")
    return ("### Where rigcal's AprilGrid time goes (CPU, under cProfile)\n\n" + "\n".join(rows)
            + "\n")


# ---------------------------------------------------------------- real EuRoC frames

EUROC = SHARED_DATA / "euroc-cam-april-aprilgrid"
# EuRoC's published cam0/cam1 calibration (reference/imu_april_config.yaml): pinhole fx, fy,
# cx, cy and radtan k1, k2, p1, p2 (OpenCV's first four coefficients).
EUROC_CAMERAS = {
    "cam0": ((458.654, 457.296, 367.215, 248.375),
             (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05)),
    "cam1": ((457.587, 456.134, 379.999, 255.238),
             (-0.28368365, 0.07451284, -0.00010473, -3.555e-05)),
}


def _euroc_frames() -> list[tuple[Path, str]]:
    """(image, camera) of the EuRoC cam_april frames in ../shared/data."""
    frames = [(EUROC / "aprilgrid" / "aprilgrid.png", "cam0")]
    for path in sorted((EUROC / "stereo_pair").glob("cam*.png")):
        frames.append((path, path.name[:4]))
    return [(p, cam) for p, cam in frames if p.is_file()]


def _homography_residual(ids: np.ndarray, corners: np.ndarray, camera: str,
                         tag_corners: np.ndarray) -> float:
    """RMS (px) of a homography fitted to the corners (ids (N,), corners (N, 4, 2)) after
    undistortion with EuRoC's calibration: a planar board's undistorted corners lie on one
    homography, so what is left is detector error plus that calibration's own error."""
    (fx, fy, cx, cy), dist = EUROC_CAMERAS[camera]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    pixels = cv2.undistortPoints(corners.reshape(-1, 1, 2).astype(np.float64), K,
                                 np.array(dist), P=K).reshape(-1, 2)
    board = tag_corners[ids][..., :2].reshape(-1, 2)
    H, _ = cv2.findHomography(board, pixels, 0)
    fitted = cv2.perspectiveTransform(board.reshape(1, -1, 2), H).reshape(-1, 2)
    return _rms(fitted - pixels)


def _rows_of(ids: np.ndarray, corners: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """(len(wanted), 4, 2) corners of the first detection of each wanted id."""
    return np.stack([corners[np.flatnonzero(ids == t)[0]] for t in wanted])


def _real_methods() -> dict:
    from rigcal.targets.apriltag import detect_aprilgrid
    from rigcal.targets.apriltag_passes import APRILGRID_PASSES, AprilTagOptions

    def rigcal(refine):
        options = AprilTagOptions(black_border_bits=2, passes=APRILGRID_PASSES, refine=refine)

        def run(image, tag_corners):
            found = detect_aprilgrid(image, tag_corners, options=options)
            return found.ids, found.corners
        return run

    from rigcal.targets.specs.aprilgrid import AprilGridSpec

    def from_scene(method):
        def run(image, tag_corners):
            r = method(Scene(0, 2, image, np.zeros((len(tag_corners), 4, 2)),
                             np.zeros(len(tag_corners), bool), AprilGridSpec()))
            return r.ids, r.corners
        return run

    return {"rigcal (template fit)": rigcal("template"), "rigcal (edge fits)": rigcal("edges"),
            "raw libapriltag": from_scene(_raw_libapriltag),
            "cv2.aruco APRILTAG": from_scene(_aruco)}


def bench_tags_real() -> str:
    """Markdown table: on the real EuRoC AprilGrid frames, per method, the tags found and the
    homography residual of the undistorted corners, on the tags it shares with rigcal."""
    frames = _euroc_frames()
    if not frames:
        return "### AprilGrid corners on real EuRoC frames\n\n(skipped: ../shared/data absent)\n"
    from rigcal.targets.specs.aprilgrid import AprilGridSpec
    tag_corners = AprilGridSpec().corner_positions().reshape(-1, 4, 3)
    methods = _real_methods()
    rows = ["| frame | method | tags found | homography residual (px) | rigcal on the same tags (px) |",
            "|---|---|---|---|---|"]
    for path, camera in frames:
        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        found = {name: method(image, tag_corners) for name, method in methods.items()}
        ours_ids, ours = found["rigcal (template fit)"]
        for name, (ids, corners) in found.items():
            on_grid = (ids >= 0) & (ids < len(tag_corners))
            common = np.intersect1d(ids[on_grid], ours_ids)
            if len(common) < 4:
                rows.append(f"| {path.name} | {name} | {on_grid.sum()} | – | – |")
                continue
            theirs, mine = _rows_of(ids, corners, common), _rows_of(ours_ids, ours, common)
            rows.append(f"| {path.name} | {name} | {on_grid.sum()} | "
                        f"{_homography_residual(common, theirs, camera, tag_corners):.4f} | "
                        f"{_homography_residual(common, mine, camera, tag_corners):.4f} |")
    return ("### AprilGrid corners on real EuRoC frames (cam_april, 752x480; residual of one "
            "homography to the corners undistorted with EuRoC's published calibration)\n\n"
            + "\n".join(rows) + "\n\nThe residual includes the published calibration's own "
            "error, so it is a floor for every method; lower is better.\n")


if __name__ == "__main__":
    print(bench_tags())
    print(bench_tags_breakdown())
    print(bench_tags_real())
