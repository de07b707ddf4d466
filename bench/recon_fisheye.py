"""Dense stereo through 190° fisheye lenses: latitude–longitude rectification
(recon.latlon) against the truth of a rendered room.

    .venv/bin/python -m bench.recon_fisheye            # the table (1024 px lenses)
    .venv/bin/python -m bench.recon_fisheye --side 512
    .venv/bin/python -m bench.recon_fisheye --sparse      # SIFT matches triangulated
    .venv/bin/python -m bench.recon_fisheye --rig fe/rig/rig.json   # a calibrated rig
    .venv/bin/python -m bench.recon_fisheye --write DIR   # DIR/rig.json, cam0.png, cam1.png

The stereo head is `rigcal render --preset fisheye_stereo`'s (rig.synthetic.
fisheye_stereo_cameras, seed 0: two kannala_brandt 190° lenses 0.128 m apart).
The scene: the inside of a 3 m textured room around the head (walls 0.7–2.3 m
away, the floor and ceiling reached beyond 90° from the axes) and a 0.4 m cube
0.9 m ahead, rendered through each lens (recon.synthetic_scene, exact through
the model).  Dense SGBM (recon.dense defaults) on the latlon rectified pair;
each rectified camera-0 pixel's range is compared with the true range along its
ray, by the ray's angle from camera 0's axis.  Sparse (--sparse): SIFT matches
gated by the rig's epipolar geometry and triangulated, against the true range
along each point's direction.
"""
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import cv2
import numpy as np

from rigcal.calib import poses
from rigcal.calib.camera import Camera, CameraRig, read_rig, write_rig
from rigcal.calib.models import unproject
from rigcal.fileio import atomic_write_bytes
from rigcal.recon import synthetic_scene
from rigcal.recon.dense import SgbmParameters, reconstruct_dense, source_inside
from rigcal.recon.latlon import LatlonOptions, LatlonRectification, rectify_latlon
from rigcal.recon.matching import match_features
from rigcal.recon.triangulate import triangulate
from rigcal.rig.synthetic import FISHEYE_FOV_DEG, fisheye_stereo_cameras

#: Off-axis bands (deg from camera 0's axis) the table reports.
ANGLE_BANDS_DEG = ((0, 30), (30, 60), (60, 90), (90, FISHEYE_FOV_DEG / 2))

#: 1.4826 x median absolute deviation = sigma for a Gaussian; robust to SGBM outliers.
_MAD_TO_SIGMA = 1.4826


def fisheye_rig(*, seed: int = 0, image_side: int = 1024) -> CameraRig:
    """The fisheye_stereo preset's stereo head (seed as `rigcal render --seed`)."""
    truths, _, _ = fisheye_stereo_cameras(np.random.default_rng([seed, 1]), image_side)
    return CameraRig(tuple(Camera(t.name, t.model, t.params, t.image_size,
                                  poses.Pose(t.R_cam_from_rig, t.t_cam_from_rig))
                           for t in truths))


def room_scene(rng: np.random.Generator, *, texel_m: float) -> list:
    """A 3 m room around the head (centre 0.8 m ahead) and a 0.4 m cube 0.9 m ahead."""
    texture = synthetic_scene.random_texture(rng)
    room = synthetic_scene.box_patches([0.06, 0.2, 0.8], 3.0, np.eye(3), texture,
                                       texel_m=texel_m)
    turn = poses.matrix_from_rotvec([0.2, np.radians(35), 0.1])
    cube = synthetic_scene.box_patches([0.25, 0.05, 0.9], 0.4, turn, texture, texel_m=texel_m)
    return room + cube


def true_ranges(rectification: LatlonRectification, patches) -> np.ndarray:
    """(H, W) true range (m) from camera 0 along each rectified camera-0 pixel's ray."""
    R, t = rectification.rig_from_rect0
    rays = rectification.pixel_rays() @ R.T
    height, width = rays.shape[:2]
    return synthetic_scene.ray_distances(patches, t, rays.reshape(-1, 3)).reshape(height, width)


@dataclasses.dataclass(frozen=True)
class BandRow:
    """One off-axis band: imaged pixels with truth, share with a range, median and
    robust sigma of the relative range error, share within 1 % of the range."""

    band_deg: tuple[float, float]
    pixels: int
    valid_fraction: float
    median_relative: float
    robust_sigma_relative: float
    within_1pct: float


@dataclasses.dataclass(frozen=True)
class FisheyeDense:
    """The rectification used and the rows of the table."""

    rectification: LatlonRectification
    rows: list[BandRow]


def _band_row(band, relative: np.ndarray, has_truth: np.ndarray) -> BandRow:
    valid = relative[np.isfinite(relative)]
    median = float(np.median(valid)) if len(valid) else np.nan
    sigma = _MAD_TO_SIGMA * float(np.median(np.abs(valid - median))) if len(valid) else np.nan
    return BandRow(band, int(has_truth.sum()), len(valid) / max(int(has_truth.sum()), 1),
                   median, sigma, float(np.mean(np.abs(valid) < 0.01)) if len(valid) else 0.0)


def room_images(rig: CameraRig, patches, *, supersample: int = 2) -> list[np.ndarray]:
    """(H, W) uint8 renders of `patches` through each camera (supersample² rays a pixel),
    black outside the lens's image circle (FISHEYE_FOV_DEG)."""
    images = [synthetic_scene.render(c, patches, supersample=supersample).image
              for c in rig.cameras]
    for image, camera in zip(images, rig.cameras):
        image[~_in_circle(camera)] = 0
    return images


def write_example(folder: Path, *, image_side: int = 1024, seed: int = 0) -> None:
    """folder/rig.json (the head, rigcal-rig) and folder/cam0.png, cam1.png (the room):
    a fisheye pair for `rigcal reconstruct --mode dense`."""
    rig = fisheye_rig(seed=seed, image_side=image_side)
    texel = 0.7 * 1.5 / rig.cameras[0].params[0]
    images = room_images(rig, room_scene(np.random.default_rng([seed, 7]), texel_m=texel))
    folder.mkdir(parents=True, exist_ok=True)
    write_rig(folder / "rig.json", rig)
    for k, image in enumerate(images):
        ok, encoded = cv2.imencode(".png", image)
        atomic_write_bytes(folder / f"cam{k}.png", encoded.tobytes())


def fisheye_dense(*, image_side: int = 1024, seed: int = 0,
                  fov_deg: float | None = FISHEYE_FOV_DEG,
                  parameters: SgbmParameters = SgbmParameters(),
                  calibrated: CameraRig | None = None,
                  supersample: int = 2) -> FisheyeDense:
    """Dense range error on the rendered room, by band of angle from camera 0's axis;
    fov_deg: the lenses' field of view given to the rectification (None: not given);
    calibrated: a rig to rectify and reconstruct with instead of the truth (e.g. `rigcal
    rig`'s of the preset's render; its frame is camera 0's, as the truth's); supersample:
    the renders' rays per pixel side."""
    truth_rig = fisheye_rig(seed=seed, image_side=image_side)
    rig = truth_rig if calibrated is None else calibrated
    # Texels ~0.7 px at 1.5 m (f px per radian at the centre): the same look as bench.recon.
    texel = 0.7 * 1.5 / truth_rig.cameras[0].params[0]
    patches = room_scene(np.random.default_rng([seed, 7]), texel_m=texel)
    images = room_images(truth_rig, patches, supersample=supersample)
    rectification = rectify_latlon(rig, options=LatlonOptions(fov_deg=fov_deg))
    result = reconstruct_dense(rig, *images, rectification=rectification,
                               parameters=parameters)
    truth = true_ranges(rectification, patches)
    imaged = source_inside(rectification, rig, 0) & source_inside(rectification, rig, 1) & \
        (_camera0_off_axis_deg(rectification) <= FISHEYE_FOV_DEG / 2)
    relative = result.depth / truth - 1
    angle = _camera0_off_axis_deg(rectification)
    rows = []
    for low, high in ANGLE_BANDS_DEG:
        band = imaged & np.isfinite(truth) & (angle >= low) & (angle < high)
        rows.append(_band_row((low, high), np.where(band, relative, np.nan)[band], band))
    every = imaged & np.isfinite(truth)
    rows.append(_band_row((0, FISHEYE_FOV_DEG / 2), relative[every], every))
    return FisheyeDense(rectification, rows)


def _in_circle(camera: Camera) -> np.ndarray:
    """(H, W) bool: pixels whose ray is within the lens's field of view."""
    width, height = camera.image_size
    u, v = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
    rays = unproject(np.stack([u, v], axis=-1), camera.model, camera.params)
    with np.errstate(invalid="ignore"):
        angle = np.degrees(np.arctan2(np.linalg.norm(rays[..., :2], axis=-1), rays[..., 2]))
        return angle <= FISHEYE_FOV_DEG / 2


def _camera0_off_axis_deg(rectification: LatlonRectification) -> np.ndarray:
    """(H, W) angle (deg) of each rectified camera-0 pixel's ray from camera 0's axis."""
    rays_in_cam0 = rectification.pixel_rays() @ rectification.rect_from_cam[0]
    return np.degrees(np.arctan2(np.linalg.norm(rays_in_cam0[..., :2], axis=-1),
                                 rays_in_cam0[..., 2]))


@dataclasses.dataclass(frozen=True)
class SparseRow:
    """SIFT matches triangulated (recon.matching + recon.triangulate, the path of
    `rigcal reconstruct --pairs` in sparse mode), in a band of angle from camera 0's
    axis: points, share OK, median relative range error, share within 1 %."""

    band_deg: tuple[float, float]
    points: int
    ok_fraction: float
    median_relative: float
    within_1pct: float


def fisheye_sparse(*, image_side: int = 1024, seed: int = 0) -> list[SparseRow]:
    """Sparse range error on the rendered room: matched features, triangulated, against
    the true range along each point's direction from camera 0."""
    rig = fisheye_rig(seed=seed, image_side=image_side)
    texel = 0.7 * 1.5 / rig.cameras[0].params[0]
    patches = room_scene(np.random.default_rng([seed, 7]), texel_m=texel)
    images = room_images(rig, patches)
    matches = match_features(rig, *images)
    estimate = triangulate(rig, np.stack([matches.pixels0, matches.pixels1]))
    centre = poses.invert(*rig.cameras[0].cam_from_rig).t
    offsets = estimate.points - centre
    ranges = np.linalg.norm(offsets, axis=1)
    truth = synthetic_scene.ray_distances(patches, centre, offsets / ranges[:, None])
    relative = ranges / truth - 1
    in_cam0 = poses.transform(*rig.cameras[0].cam_from_rig, estimate.points)
    angle = np.degrees(np.arctan2(np.linalg.norm(in_cam0[:, :2], axis=1), in_cam0[:, 2]))
    rows = []
    for low, high in ANGLE_BANDS_DEG + ((0, FISHEYE_FOV_DEG / 2),):
        band = (angle >= low) & (angle < high)
        ok = band & estimate.ok & np.isfinite(relative)
        rows.append(SparseRow((low, high), int(band.sum()), ok.sum() / max(int(band.sum()), 1),
                              float(np.median(relative[ok])) if ok.any() else np.nan,
                              float(np.mean(np.abs(relative[ok]) < 0.01)) if ok.any() else 0.0))
    return rows


def sparse_table(*, image_side: int = 1024, seed: int = 0) -> str:
    """The markdown table of fisheye_sparse."""
    rows = fisheye_sparse(image_side=image_side, seed=seed)
    lines = ["| off-axis deg | SIFT points | ok % | median error % | within 1 % |",
             "|---|---|---|---|---|"]
    for row in rows:
        low, high = row.band_deg
        name = f"{low:g}–{high:g}" if row is not rows[-1] else f"all (0–{high:g})"
        lines.append(f"| {name} | {row.points} | {100 * row.ok_fraction:.1f} | "
                     f"{100 * row.median_relative:+.3f} | {100 * row.within_1pct:.1f} % |")
    return "\n".join(lines)


def table(*, image_side: int = 1024, seed: int = 0, rig_path: Path | None = None) -> str:
    """The markdown table of fisheye_dense (with the rig of rig_path if given)."""
    calibrated = None if rig_path is None else read_rig(rig_path)
    run = fisheye_dense(image_side=image_side, seed=seed, calibrated=calibrated)
    rect = run.rectification
    lines = [f"latlon rectified {rect.image_size[0]} x {rect.image_size[1]} px, "
             f"f = {rect.focal_px:.1f} px/rad, B = {rect.baseline_m:.4f} m, "
             f"lenses {image_side} px, rig: {rig_path or 'the truth'}",
             "", "| off-axis deg | pixels | with range % | median error % | "
             "robust sigma % | within 1 % |", "|---|---|---|---|---|---|"]
    for row in run.rows:
        low, high = row.band_deg
        name = f"{low:g}–{high:g}" if row is not run.rows[-1] else f"all (0–{high:g})"
        lines.append(f"| {name} | {row.pixels} | {100 * row.valid_fraction:.1f} | "
                     f"{100 * row.median_relative:+.3f} | {100 * row.robust_sigma_relative:.3f}"
                     f" | {100 * row.within_1pct:.1f} % |")
    return "\n".join(lines)


def bench_recon_fisheye() -> str:
    """The table as markdown (the function `make bench` registers)."""
    return ("### recon fisheye (latlon)\n\n" + table() +
            "\n\n### recon fisheye (sparse)\n\n" + sparse_table())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--side", type=int, default=1024, help="lens image side, px (1024)")
    parser.add_argument("--seed", type=int, default=0, help="the preset's seed (0)")
    parser.add_argument("--sparse", action="store_true",
                        help="the sparse table (SIFT matches triangulated) instead")
    parser.add_argument("--rig", type=Path, metavar="RIG.json",
                        help="rectify with this rig (e.g. calibrated from `rigcal render "
                             "--preset fisheye_stereo`) instead of the truth")
    parser.add_argument("--write", metavar="DIR", type=Path,
                        help="write DIR/rig.json, cam0.png, cam1.png (the pair) instead")
    args = parser.parse_args(argv)
    if args.write:
        write_example(args.write, image_side=args.side, seed=args.seed)
        print(f"wrote {args.write}/rig.json, cam0.png, cam1.png")
        return 0
    if args.sparse:
        print(sparse_table(image_side=args.side, seed=args.seed))
        return 0
    print(table(image_side=args.side, seed=args.seed, rig_path=args.rig))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
