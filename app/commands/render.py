"""`rigcal render`: a whole synthetic session folder with exact ground truth.

Layout of SESSION/ (every file written atomically):
  session.yaml              format rigcal-session v1: target (spec file name), cameras
                            (name, model, image_size), image path pattern, positions
  target.yaml               the target spec (+ setup.ex for CamCal setup targets)
  images/cam<i>/pos<jjj>.png  grey 8- or 16-bit renders (unless --no-images)
  truth.json                format rigcal-truth v1: seeds, cameras (model, params,
                            image_size, cam_from_rig R/t, fov_deg for a lens
                            with an image circle), rig_from_target R/t per
                            position, per camera and position: point_ids, visible,
                            pixels (exact image of each feature), and for disks
                            ellipse_centres (projected-circle conic centre) and
                            region_centroids (imaged disk's area centroid)
  observations.json         format rigcal-observations v1: the truth pixels + Gaussian
                            noise (sigma, noise seed), visible features only
Truth (cameras, poses) is seeded by --seed; image and pixel noise by --noise-seed.
"""
from __future__ import annotations

import argparse
import concurrent.futures
import os
from pathlib import Path
from typing import Sequence

import numpy as np
import yaml

from rigcal.app.cli import Command, Output, path_argument
from rigcal.app.progress import Progress, ProgressBar, no_progress
from rigcal.app.session.config import (FORMAT_VERSION, MAX_POSITIONS, OBSERVATIONS_FORMAT,
                                       SESSION_FORMAT)
from rigcal.errors import InputError
from rigcal.fileio import atomic_write_bytes, atomic_write_json, atomic_write_text
from rigcal.rig.synthetic import PRESETS, Scene, noisy_pixels, preset_scene
from rigcal.targets.render import RenderOptions, ray_grids, render
from rigcal.targets.specs.camcal_setup import CamcalSetupSpec, format_camcal_setup
from rigcal.targets.specs.loader import format_spec, resolve_spec

TRUTH_FORMAT = "rigcal-truth"
IMAGE_PATTERN = "images/cam{camera}/pos{position:03d}.png"


def _pose(R, t) -> dict:
    return {"R": np.asarray(R).tolist(), "t": np.asarray(t).tolist()}


def _nan_to_none(array: np.ndarray) -> list:
    """JSON has no NaN: non-finite values become null."""
    values = np.asarray(array, dtype=object)   # Python floats, from one conversion
    values[~np.isfinite(np.asarray(array, float))] = None
    return values.tolist()


def truth_document(scene: Scene, *, preset: str, seed: int) -> dict:
    """The truth.json document of `scene` (see the module docstring)."""
    ids = scene.spec.point_ids().tolist()
    views = []
    for c in range(len(scene.cameras)):
        for j in range(len(scene.R_rig_from_target)):
            view = {"camera": c, "position": j, "point_ids": ids,
                    "visible": scene.visible[c, j].tolist(),
                    "pixels": _nan_to_none(scene.pixels[c, j])}
            if scene.ellipse_centres is not None:
                view["ellipse_centres"] = _nan_to_none(scene.ellipse_centres[c, j])
                view["region_centroids"] = _nan_to_none(scene.region_centroids[c, j])
            views.append(view)
    return {
        "format": TRUTH_FORMAT, "version": FORMAT_VERSION, "preset": preset, "truth_seed": seed,
        "units": "metres, pixels ((0,0) = centre of the top-left pixel)",
        "target": {"kind": scene.spec.kind, "feature_type": scene.spec.feature_type,
                   "points": scene.spec.points().tolist()},
        "cameras": [{"name": cam.name, "model": cam.model, "params": cam.params.tolist(),
                     "image_size": list(cam.image_size),
                     "cam_from_rig": _pose(cam.R_cam_from_rig, cam.t_cam_from_rig),
                     **({} if cam.fov_deg is None else {"fov_deg": cam.fov_deg})}
                    for cam in scene.cameras],
        "rig_from_target": [_pose(R, t) for R, t in zip(scene.R_rig_from_target,
                                                        scene.t_rig_from_target)],
        "views": views,
    }


def observations_document(scene: Scene, *, sigma_px: float, noise_seed: int) -> dict:
    """Noisy pixel observations of the visible features (a detector stand-in)."""
    noisy = noisy_pixels(scene, sigma_px=sigma_px, seed=noise_seed)
    ids = scene.spec.point_ids()
    views = []
    for c in range(len(scene.cameras)):
        for j in range(len(scene.R_rig_from_target)):
            seen = scene.visible[c, j]
            views.append({"camera": c, "position": j, "point_ids": ids[seen].tolist(),
                          "pixels": noisy[c, j][seen].tolist()})
    return {"format": OBSERVATIONS_FORMAT, "version": FORMAT_VERSION, "sigma_px": sigma_px,
            "noise_seed": noise_seed, "views": views}


def session_document(scene: Scene, *, preset: str, images: bool, bit_depth: int) -> dict:
    return {"format": SESSION_FORMAT, "version": FORMAT_VERSION, "preset": preset,
            "target": "target.yaml", "truth": "truth.json", "observations": "observations.json",
            "cameras": [{"name": cam.name, "model": cam.model, "image_size": list(cam.image_size)}
                        for cam in scene.cameras],
            "num_positions": int(len(scene.R_rig_from_target)),
            "images": IMAGE_PATTERN if images else None, "bit_depth": bit_depth}


def write_target(scene: Scene, folder: Path) -> None:
    spec = scene.spec
    if isinstance(spec, CamcalSetupSpec):
        atomic_write_text(folder / "setup.ex", format_camcal_setup(spec))
        fields = {**spec.fields(), "file": "setup.ex", "units": "mm"}
        atomic_write_text(folder / "target.yaml", yaml.safe_dump(fields, sort_keys=False))
    else:
        atomic_write_text(folder / "target.yaml", format_spec(spec))


#: Positions rendered per task: each task computes its camera's ray grids once.
_POSITIONS_PER_TASK = 4


def _render_task(scene: Scene, folder: Path, options, camera: int, positions: Sequence[int],
                 seeds: Sequence[np.random.SeedSequence]) -> int:
    """Renders camera `camera` at `positions` (one noise seed each); returns the count.
    Module-level so that a process pool can run it."""
    import cv2  # 0.7 s of start-up, for PNG encoding: only when images are written
    cam = scene.cameras[camera]
    # The camera's own unprojection: no ray (black) beyond a fisheye's field of view.
    rays = ray_grids(cam.unproject, cam.image_size)
    for j, seed in zip(positions, seeds):
        result = render(scene.spec, scene.cam_from_target(camera, j), unproject=cam.unproject,
                        project=cam.project, rays=rays, image_size=cam.image_size,
                        options=options, noise_rng=np.random.default_rng(seed))
        ok, png = cv2.imencode(".png", result.image)
        if not ok:
            raise RuntimeError("cv2.imencode failed to encode a PNG")
        atomic_write_bytes(folder / IMAGE_PATTERN.format(camera=camera, position=j), png.tobytes())
    return len(positions)


def write_images(scene: Scene, folder: Path, *, options, noise_seed: int, jobs: int = 1,
                 progress: Progress = no_progress) -> int:
    """Renders every (camera, position) image with `jobs` processes; returns how many
    were written.  Noise seeds depend only on (noise_seed, camera, position), so the
    images are the same whatever `jobs` is."""
    num_positions = len(scene.R_rig_from_target)
    seeds = [s.spawn(num_positions)
             for s in np.random.SeedSequence([noise_seed, 7]).spawn(len(scene.cameras))]
    tasks = [(c, list(range(j, min(j + _POSITIONS_PER_TASK, num_positions))))
             for c in range(len(scene.cameras))
             for j in range(0, num_positions, _POSITIONS_PER_TASK)]
    total = len(scene.cameras) * num_positions
    count = 0
    if jobs <= 1:
        for c, positions in tasks:
            count += _render_task(scene, folder, options, c, positions,
                                  [seeds[c][j] for j in positions])
            progress(count, total)
        return count
    with concurrent.futures.ProcessPoolExecutor(max_workers=jobs) as pool:
        futures = [pool.submit(_render_task, scene, folder, options, c, positions,
                               [seeds[c][j] for j in positions]) for c, positions in tasks]
        for future in concurrent.futures.as_completed(futures):
            count += future.result()
            progress(count, total)
    return count


def _add_render_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", required=True, choices=sorted(PRESETS),
                        help="; ".join(f"{p.name}: {p.description}" for p in PRESETS.values()))
    parser.add_argument("-o", "--output", required=True, type=path_argument,
                        help="session folder")
    parser.add_argument("--target", default=None,
                        help="a target spec (file or built-in name) instead of the preset's; "
                             "the target's distances scale with its size")
    parser.add_argument("--seed", type=int, default=0, help="truth seed (cameras, positions)")
    parser.add_argument("--noise-seed", type=int, default=1, help="image / pixel noise seed")
    parser.add_argument("--positions", type=int, default=None,
                        help="number of target positions (default: the preset's)")
    parser.add_argument("--pixel-noise", type=float, default=0.1,
                        help="sigma (px) of the noise in observations.json (default 0.1)")
    parser.add_argument("--no-images", action="store_true", help="write truth files only")
    parser.add_argument("--bit-depth", type=int, choices=(8, 16), default=8)
    parser.add_argument("--supersample", type=int, default=4,
                        help="samples per axis in pixels an edge crosses (default 4)")
    parser.add_argument("--blur", type=float, default=0.6, help="defocus sigma, px")
    parser.add_argument("--read-noise", type=float, default=0.004,
                        help="read-noise sigma, full-scale units")
    parser.add_argument("--shot-noise", type=float, default=0.0004,
                        help="shot-noise variance per unit signal, full-scale units")
    parser.add_argument("--vignetting", type=float, default=0.15)
    parser.add_argument("--gamma", type=float, default=1.0)
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                        help="render with this many processes (default: every CPU)")


#: The numeric options of `rigcal render`: (argument, attribute, lowest, highest or None),
#: both bounds included, checked before anything is written.  The bounds keep each option
#: meaningful (vignetting is the gain lost at the corners, gamma an exponent, noise levels in
#: full-scale units) and the work finite (a blur of sigma s px is a kernel of ~6 s px).
RENDER_RANGES = (
    ("--seed", "seed", 0, None),
    ("--noise-seed", "noise_seed", 0, None),
    ("--positions", "positions", 1, MAX_POSITIONS),
    ("--pixel-noise", "pixel_noise", 0.0, 100.0),
    ("--supersample", "supersample", 1, 64),
    ("--blur", "blur", 0.0, 50.0),
    ("--read-noise", "read_noise", 0.0, 1.0),
    ("--shot-noise", "shot_noise", 0.0, 1.0),
    ("--vignetting", "vignetting", 0.0, 1.0),
    ("--gamma", "gamma", 0.1, 10.0),
    ("--jobs", "jobs", 1, 1024),
)


def check_render_options(args: argparse.Namespace) -> None:
    """InputError naming the first option of RENDER_RANGES out of its range (NaN is out of
    every range); --positions may be absent (the preset's count)."""
    for argument, attribute, lowest, highest in RENDER_RANGES:
        value = getattr(args, attribute)
        if value is None and attribute == "positions":
            continue
        if highest is None and not value >= lowest:
            raise InputError(f"must be >= {lowest}, got {value}", source=argument)
        if highest is not None and not lowest <= value <= highest:
            raise InputError(f"must be in [{lowest}, {highest}], got {value}", source=argument)


def _run_render(args: argparse.Namespace) -> int:
    check_render_options(args)
    try:  # RenderOptions' own checks, in case they are stricter than RENDER_RANGES
        options = RenderOptions(supersample=args.supersample, blur_sigma_px=args.blur,
                                read_noise=args.read_noise, shot_noise=args.shot_noise,
                                vignetting=args.vignetting, gamma=args.gamma,
                                bit_depth=args.bit_depth)
    except ValueError as exc:
        raise InputError(str(exc), source="render options") from None
    target = None if args.target is None else resolve_spec(args.target)
    scene = preset_scene(args.preset, seed=args.seed, num_positions=args.positions,
                         target=target)
    # Every document is made before the first file is written, and session.yaml is written
    # last: a render that fails or is interrupted leaves no session a command would read.
    truth = truth_document(scene, preset=args.preset, seed=args.seed)
    observations = observations_document(scene, sigma_px=args.pixel_noise,
                                         noise_seed=args.noise_seed)
    session = yaml.safe_dump(session_document(scene, preset=args.preset,
                                              images=not args.no_images,
                                              bit_depth=args.bit_depth), sort_keys=False)
    folder = args.output
    folder.mkdir(parents=True, exist_ok=True)
    write_target(scene, folder)
    atomic_write_json(folder / "truth.json", truth)
    atomic_write_json(folder / "observations.json", observations)
    count = 0
    if not args.no_images:
        count = write_images(scene, folder, options=options, noise_seed=args.noise_seed,
                             jobs=args.jobs, progress=ProgressBar("render"))
    atomic_write_text(folder / "session.yaml", session)
    seen = int(scene.visible.sum())
    print(f"{folder}: {len(scene.cameras)} cameras x {len(scene.R_rig_from_target)} positions, "
          f"{seen} visible features, {count} images")
    return 0


COMMANDS = (
    Command("render", "write a synthetic session: rendered images + exact ground truth",
            "rigcal render --preset personnaz -o /tmp/session", _add_render_arguments,
            _run_render, outputs=(Output("output", "-o/--output"),)),
)
