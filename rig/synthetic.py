"""Synthetic rigs with exact ground truth: cameras, target positions, projections.

A scene is a rig of C cameras (any registered model, via rigcal.calib.project /
unproject) seeing one target at M positions. The rig frame is camera 0's frame.
Per camera c, position j and feature i the truth holds
  pixels[c, j, i]           exact image of the feature's reference point
  visible[c, j, i]          in front of the camera, facing it, inside the image
and, for disk targets,
  ellipse_centres[c, j, i]  centre of the imaged disk's boundary conic. For models
      without distortion (ModelInfo.distortion_space == "none") it is exact: the
      projected circle's conic C' = H^-T C H^-1 (H = K [u v c] maps the unit circle
      a^2 + b^2 = 1 of the disk x = c + a u + b v, C = diag(1, 1, -1)), centre
      -A^-1 b of C' = [[A, b], [b^T, f]]. With distortion the boundary is no conic:
      we fit a conic (normalised algebraic least squares) to 256 projected boundary
      points and report its centre — a definition, good to the fit's accuracy.
  region_centroids[c, j, i] area centroid of the imaged disk (polygon of 256
      projected boundary points, error O(1/256^2) of the radius): what an ideal
      intensity centroid measures; equal to the ellipse centre without distortion.
Truth (cameras, poses) and pixel noise come from separately seeded generators.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np

from rigcal.calib import model_info, project, unproject
from rigcal.calib.poses import matrix_from_rotvec
from rigcal.errors import InputError
from rigcal.targets.specs.base import Circles, TargetSpec, surfaces_of
from rigcal.targets.specs.loader import resolve_spec

BOUNDARY_SAMPLES = 256


@dataclasses.dataclass(frozen=True)
class CameraTruth:
    """One camera: model name, params (N,), image_size (width, height), cam_from_rig, and
    fov_deg: the lens's full field of view (a fisheye's image circle: rays farther than
    fov_deg / 2 from the axis are not imaged), None for the model's whole domain."""

    name: str
    model: str
    params: np.ndarray
    image_size: tuple[int, int]
    R_cam_from_rig: np.ndarray
    t_cam_from_rig: np.ndarray
    fov_deg: float | None = None

    def in_field_of_view(self, rays: np.ndarray) -> np.ndarray:
        """(...) bool: rays (..., 3) in the camera frame within fov_deg / 2 of the axis
        (every finite ray when fov_deg is None)."""
        finite = np.all(np.isfinite(rays), axis=-1)
        if self.fov_deg is None:
            return finite
        with np.errstate(invalid="ignore"):
            angle = np.arctan2(np.linalg.norm(rays[..., :2], axis=-1), rays[..., 2])
            return finite & (angle <= math.radians(self.fov_deg) / 2)

    def unproject(self, pixels: np.ndarray) -> np.ndarray:
        """Rays (..., 3) of pixels (..., 2); NaN outside the field of view (no light)."""
        rays = unproject(pixels, self.model, self.params)
        rays[~self.in_field_of_view(rays)] = np.nan
        return rays

    def project(self, points_in_cam: np.ndarray) -> np.ndarray:
        """Pixels (..., 2) of points (..., 3) in the camera frame (the model's, whatever
        the field of view)."""
        return project(points_in_cam, self.model, self.params)


@dataclasses.dataclass(frozen=True)
class PlacementOptions:
    """Where the target goes: distance (m) from the rig origin along the aim, a lateral
    spread (m, uniform in a square at that distance), tilt (deg) away from facing the
    aim point and in-plane roll (deg), each uniform in [min, max]; `aim` (3,) the unit
    direction in the rig frame the target positions are spread around; spread_deg: the
    direction to the target is `aim` turned by an angle uniform in [0, spread_deg] about a
    random axis across it (0: along `aim`; a fisheye's boards reach its image edges)."""

    distance: tuple[float, float] = (2.0, 3.0)
    lateral: float = 0.3
    tilt_deg: tuple[float, float] = (0.0, 35.0)
    roll_deg: tuple[float, float] = (-20.0, 20.0)
    aim: tuple[float, float, float] = (0.0, 0.0, 1.0)
    spread_deg: float = 0.0


@dataclasses.dataclass(frozen=True)
class Scene:
    """Ground truth of a synthetic session (shapes in the module docstring).

    R_rig_from_target (M, 3, 3), t_rig_from_target (M, 3); pixels (C, M, N, 2);
    visible (C, M, N) bool; ellipse_centres, region_centroids (C, M, N, 2) or None.
    """

    spec: TargetSpec
    cameras: tuple[CameraTruth, ...]
    R_rig_from_target: np.ndarray
    t_rig_from_target: np.ndarray
    pixels: np.ndarray
    visible: np.ndarray
    ellipse_centres: np.ndarray | None
    region_centroids: np.ndarray | None
    truth_seed: int

    def cam_from_target(self, camera: int, position: int) -> tuple[np.ndarray, np.ndarray]:
        """(R (3, 3), t (3,)) of camera `camera` at position `position`."""
        cam = self.cameras[camera]
        R = cam.R_cam_from_rig @ self.R_rig_from_target[position]
        t = cam.R_cam_from_rig @ self.t_rig_from_target[position] + cam.t_cam_from_rig
        return R, t


# ----------------------------------------------------------------------------- conics

def conic_centre(conic: np.ndarray) -> np.ndarray:
    """Centre (..., 2) of conics (..., 3, 3) [[A, B, D], [B, C, E], [D, E, F]]."""
    A = conic[..., :2, :2]
    b = conic[..., :2, 2]
    return -np.linalg.solve(A, b[..., None])[..., 0]


def homography_matrix(model: str, params) -> np.ndarray | None:
    """K (3, 3) of a distortion-free model (pixels = K (X/Z, Y/Z, 1)); None with distortion.

    Read off the model's own projection, so any distortion-free model works.
    """
    if model_info(model).distortion_space != "none":
        return None
    basis = project(np.array([[0.0, 0, 1], [1.0, 0, 1], [0.0, 1, 1]]), model, params)
    return np.column_stack([np.append(basis[1] - basis[0], 0), np.append(basis[2] - basis[0], 0),
                            np.append(basis[0], 1)])


def disk_image_conic(K: np.ndarray, centre_cam: np.ndarray, axis_u_cam: np.ndarray,
                     axis_v_cam: np.ndarray) -> np.ndarray:
    """Exact image conics (..., 3, 3) of disks (centre, semi-axes (..., 3), camera frame).

    H = K [u v c] maps (a, b, 1) on the disk to the image; the boundary a^2 + b^2 = 1
    (C = diag(1, 1, -1)) maps to C' = H^-T C H^-1 (projective transformation of a
    conic), normalised to unit Frobenius norm.
    """
    H = K @ np.stack([axis_u_cam, axis_v_cam, centre_cam], axis=-1)
    H_inv = np.linalg.inv(H)
    conic = np.swapaxes(H_inv, -1, -2) @ np.diag([1.0, 1.0, -1.0]) @ H_inv
    return conic / np.linalg.norm(conic, axis=(-2, -1), keepdims=True)


def fit_conic(points: np.ndarray) -> np.ndarray:
    """Algebraic least-squares conics (..., 3, 3) through points (..., P, 2), P >= 5,
    with Hartley-style normalisation (centroid, mean distance sqrt 2)."""
    mean = points.mean(axis=-2, keepdims=True)
    scale = np.sqrt(2) / np.mean(np.linalg.norm(points - mean, axis=-1), axis=-1)[..., None, None]
    x, y = np.moveaxis((points - mean) * scale, -1, 0)
    design = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], axis=-1)
    # smallest right singular vector = eigenvector of the 6x6 scatter matrix
    _, vectors = np.linalg.eigh(np.swapaxes(design, -1, -2) @ design)
    a, b, c, d, e, f = np.moveaxis(vectors[..., :, 0], -1, 0)
    normalised = np.stack([np.stack([a, b / 2, d / 2], -1), np.stack([b / 2, c, e / 2], -1),
                           np.stack([d / 2, e / 2, f], -1)], -2)
    T = np.zeros(points.shape[:-2] + (3, 3))
    T[..., 0, 0] = T[..., 1, 1] = scale[..., 0, 0]
    T[..., :2, 2] = -mean[..., 0, :] * scale[..., 0]
    T[..., 2, 2] = 1
    conic = np.swapaxes(T, -1, -2) @ normalised @ T
    return conic / np.linalg.norm(conic, axis=(-2, -1), keepdims=True)


def polygon_centroid(polygons: np.ndarray) -> np.ndarray:
    """Area centroids (..., 2) of closed polygons (..., P, 2) (shoelace formula)."""
    x, y = polygons[..., 0], polygons[..., 1]
    xn, yn = np.roll(x, -1, axis=-1), np.roll(y, -1, axis=-1)
    cross = x * yn - xn * y
    area = cross.sum(-1) / 2
    cx = ((x + xn) * cross).sum(-1) / (6 * area)
    cy = ((y + yn) * cross).sum(-1) / (6 * area)
    return np.stack([cx, cy], -1)


def disk_image_centres(circles: Circles, camera: CameraTruth, R: np.ndarray, t: np.ndarray):
    """(ellipse_centres (N, 2), region_centroids (N, 2)) of every disk, cam_from_target R, t."""
    centre = circles.centres @ R.T + t
    axis_u, axis_v = circles.axis_u @ R.T, circles.axis_v @ R.T
    boundary = circles.boundary(BOUNDARY_SAMPLES) @ R.T + t
    boundary_px = project(boundary, camera.model, camera.params)
    region = polygon_centroid(boundary_px)
    K = homography_matrix(camera.model, camera.params)
    if K is not None:
        ellipse = conic_centre(disk_image_conic(K, centre, axis_u, axis_v))
    else:
        ellipse = conic_centre(fit_conic(boundary_px))
    return ellipse, region


# ----------------------------------------------------------------------------- placement

def canonical_rotation(spec: TargetSpec) -> np.ndarray:
    """cam_from_target rotation (3, 3) showing the target upright and fronto-parallel:
    its front normal towards the camera (-z), the page's down direction along +y."""
    z = -spec.front_normal()
    y = spec.page_down() - (spec.page_down() @ z) * z
    y /= np.linalg.norm(y)
    return np.stack([np.cross(y, z), y, z])


def _rotation_taking_z_to(direction: np.ndarray) -> np.ndarray:
    direction = direction / np.linalg.norm(direction)
    axis = np.cross([0.0, 0, 1], direction)
    s, c = np.linalg.norm(axis), direction[2]
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1, -1])
    return matrix_from_rotvec(axis / s * math.atan2(s, c))


def target_poses(spec: TargetSpec, num_positions: int, placement: PlacementOptions,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(R (M, 3, 3), t (M, 3)) rig_from_target: the target's centroid at the sampled
    distance along `aim` (plus lateral offsets), tilted and rolled as `placement` says."""
    aim = np.asarray(placement.aim, float)
    aim /= np.linalg.norm(aim)
    base = canonical_rotation(spec)
    centroid = spec.points().mean(axis=0)
    Rs, ts = [], []
    for _ in range(num_positions):
        distance = rng.uniform(*placement.distance)
        lateral = np.append(rng.uniform(-placement.lateral, placement.lateral, 2), 0.0)
        ahead = np.array([0, 0, distance])
        if placement.spread_deg > 0:        # drawn only then: the other presets' draws stay
            off = math.radians(rng.uniform(0, placement.spread_deg))
            azimuth = rng.uniform(0, 2 * np.pi)
            ahead = distance * np.array([math.sin(off) * math.cos(azimuth),
                                         math.sin(off) * math.sin(azimuth), math.cos(off)])
        to_target = _rotation_taking_z_to(aim) @ (ahead + lateral)
        tilt_axis_angle = rng.uniform(0, 2 * np.pi)
        tilt = math.radians(rng.uniform(*placement.tilt_deg))
        roll = math.radians(rng.uniform(*placement.roll_deg))
        tilt_axis = np.array([math.cos(tilt_axis_angle), math.sin(tilt_axis_angle), 0.0])
        R_local = matrix_from_rotvec(tilt_axis * tilt) @ matrix_from_rotvec(np.array([0, 0, roll]))
        R = _rotation_taking_z_to(to_target) @ R_local @ base
        Rs.append(R)
        ts.append(to_target - R @ centroid)
    return np.array(Rs), np.array(ts)


# ----------------------------------------------------------------------------- scenes

def _feature_normals(spec: TargetSpec) -> np.ndarray:
    """(N, 3) front normal of the surface each feature lies on."""
    points = spec.points()
    normals = np.zeros_like(points)
    for surface in surfaces_of(spec):
        n = np.cross(surface.axis_u, surface.axis_v)
        on = np.abs((points - surface.origin) @ n) < 1e-9
        normals[on] = surface.front_normal
    return normals


def visibility(spec: TargetSpec, camera: CameraTruth, R: np.ndarray, t: np.ndarray,
               pixels: np.ndarray, *, border_px: float = 2.0,
               max_view_angle_deg: float = 80.0) -> np.ndarray:
    """(N,) bool: feature in the camera's field of view (in front, z > 0, for a model that
    is not wide-angle), its surface facing the camera within the angle, and its image at
    least `border_px` inside the image."""
    points_cam = spec.points() @ R.T + t
    normals_cam = _feature_normals(spec) @ R.T
    to_camera = -points_cam / np.linalg.norm(points_cam, axis=-1, keepdims=True)
    facing = np.sum(normals_cam * to_camera, axis=-1) > math.cos(math.radians(max_view_angle_deg))
    width, height = camera.image_size
    with np.errstate(invalid="ignore"):
        inside = ((pixels[:, 0] >= border_px - 0.5) & (pixels[:, 0] <= width - 0.5 - border_px)
                  & (pixels[:, 1] >= border_px - 0.5) & (pixels[:, 1] <= height - 0.5 - border_px))
    in_front = camera.in_field_of_view(points_cam)
    if not model_info(camera.model).wide_angle:
        in_front &= points_cam[:, 2] > 0
    return facing & inside & in_front & np.all(np.isfinite(pixels), axis=-1)


def make_scene(spec: TargetSpec, cameras: Sequence[CameraTruth], *, num_positions: int,
               placement: PlacementOptions = PlacementOptions(), seed: int = 0,
               min_visible_cameras: int = 1, max_attempts: int = 50) -> Scene:
    """Samples M target positions (seeded) and computes every exact projection.

    A sampled position is kept only if at least `min_visible_cameras` cameras see
    at least 4 features (partial visibility is allowed and recorded).
    """
    if not isinstance(num_positions, int) or num_positions < 1:
        raise InputError(f"num_positions must be an int >= 1, got {num_positions!r}",
                         source="num_positions")
    if not cameras:
        raise InputError("at least one camera is needed", source="cameras")
    rng = np.random.default_rng(seed)
    circles = spec.circles()
    Rs, ts, per_position = [], [], []
    attempts = 0
    while len(Rs) < num_positions:
        attempts += 1
        if attempts > max_attempts * num_positions:
            raise InputError(f"only {len(Rs)} of {num_positions} sampled target positions are "
                             f"seen by {min_visible_cameras} camera(s); widen the images or "
                             "bring the target closer", source="placement")
        R, t = (a[0] for a in target_poses(spec, 1, placement, rng))
        observed = [_observe(spec, circles, cam, R, t) for cam in cameras]
        if sum(o[1].sum() >= 4 for o in observed) >= min_visible_cameras:
            Rs.append(R)
            ts.append(t)
            per_position.append(observed)

    def stack(k):
        return np.array([[per_position[j][c][k] for j in range(num_positions)]
                         for c in range(len(cameras))])
    return Scene(spec, tuple(cameras), np.array(Rs), np.array(ts), stack(0), stack(1),
                 stack(2) if circles is not None else None,
                 stack(3) if circles is not None else None, seed)


def _observe(spec, circles, camera: CameraTruth, R_rig_from_target, t_rig_from_target):
    R = camera.R_cam_from_rig @ R_rig_from_target
    t = camera.R_cam_from_rig @ t_rig_from_target + camera.t_cam_from_rig
    pixels = project(spec.points() @ R.T + t, camera.model, camera.params)
    seen = visibility(spec, camera, R, t, pixels)
    if circles is None:
        return pixels, seen, None, None
    with np.errstate(all="ignore"):
        ellipse, region = disk_image_centres(circles, camera, R, t)
    return pixels, seen, ellipse, region


def noisy_pixels(scene: Scene, *, sigma_px: float, seed: int) -> np.ndarray:
    """(C, M, N, 2) feature pixels + isotropic Gaussian noise (sigma_px), own generator."""
    if not (isinstance(sigma_px, (int, float, np.number)) and np.isfinite(sigma_px)
            and sigma_px >= 0):
        raise InputError(f"must be a finite number >= 0, got {sigma_px!r}", source="sigma_px")
    _check_seed(seed, "seed")
    rng = np.random.default_rng(seed)
    return scene.pixels + sigma_px * rng.standard_normal(scene.pixels.shape)


# ----------------------------------------------------------------------------- presets

def look_at_rotation(position: np.ndarray, target: np.ndarray) -> np.ndarray:
    """R_cam_from_rig (3, 3) of a camera at `position` (rig frame) looking at `target`,
    its y axis as close as possible to the rig's +y (down)."""
    z = target - position
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


def cameras_in_rig(names, models, params, sizes, positions, look_at: np.ndarray):
    """Cameras at `positions` (C, 3) of a world frame, each aimed at `look_at` (3,),
    re-expressed in the rig frame (= camera 0's frame):
    cam_i_from_rig = (R_i R_0^T, R_i (p_0 - p_i)). Returns (cameras, aim (3,) unit and
    distance from camera 0 to `look_at`, in the rig frame)."""
    rotations = [look_at_rotation(np.asarray(p, float), look_at) for p in positions]
    R0, p0 = rotations[0], np.asarray(positions[0], float)
    cameras = tuple(CameraTruth(n, m, np.asarray(k, float), tuple(z), R @ R0.T,
                                R @ (p0 - np.asarray(p, float)))
                    for n, m, k, z, R, p in zip(names, models, params, sizes, rotations, positions))
    aim = R0 @ (look_at - p0)
    return cameras, aim / np.linalg.norm(aim), float(np.linalg.norm(look_at - p0))


def personnaz_cameras(rng: np.random.Generator):
    """Personnaz & Sturm §4.1: two cameras 1 ± 0.1 m apart, both aimed at the target
    region 2.5 m ahead; Personnaz's model (skew, radial distortion with own centre),
    768x576 (JAI). Returns (cameras, aim, distance) as cameras_in_rig."""
    baseline = rng.uniform(0.9, 1.1)
    positions = [np.zeros(3), np.array([baseline, rng.uniform(-0.02, 0.02),
                                        rng.uniform(-0.02, 0.02)])]

    def params():
        f = rng.uniform(1950, 2050)
        return [f, f * rng.uniform(0.995, 1.005), 384 + rng.uniform(-8, 8),
                288 + rng.uniform(-8, 8), rng.uniform(-0.5, 0.5), rng.uniform(-2e-4, 2e-4),
                rng.uniform(-2e-7, 2e-7), 384 + rng.uniform(-10, 10), 288 + rng.uniform(-10, 10)]
    return cameras_in_rig(["cam0", "cam1"], ["personnaz"] * 2, [params(), params()],
                          [(768, 576)] * 2, positions, np.array([baseline / 2, 0.0, 2.5]))


def rig8_cameras(rng: np.random.Generator, num_cameras: int = 8):
    """4-8 cameras on an arc of radius 2.5 m spanning 100 degrees, aimed at its centre,
    opencv8 lenses with mild distortion; 640x480. Returns as cameras_in_rig."""
    if not 2 <= num_cameras <= 16:
        raise InputError(f"num_cameras must be in [2, 16], got {num_cameras}",
                         source="num_cameras")
    angles = np.radians(np.linspace(-50, 50, num_cameras))
    radius = 2.5
    positions = np.column_stack([radius * np.sin(angles), rng.uniform(-0.05, 0.05, num_cameras),
                                 radius - radius * np.cos(angles)])

    def params():
        f = rng.uniform(560, 620)
        return [f, f, 320 + rng.uniform(-5, 5), 240 + rng.uniform(-5, 5),
                rng.uniform(-0.3, -0.2), rng.uniform(0.05, 0.1), rng.uniform(-1e-3, 1e-3),
                rng.uniform(-1e-3, 1e-3), rng.uniform(-0.02, 0.0), 0.0, 0.0, 0.0]
    return cameras_in_rig([f"cam{i}" for i in range(num_cameras)], ["opencv8"] * num_cameras,
                          [params() for _ in range(num_cameras)], [(640, 480)] * num_cameras,
                          positions, np.array([0.0, 0.0, radius]))


#: fisheye_stereo: the lenses' full field of view (deg) and the image circle's radius as a
#: fraction of the image side (the circle lies inside the frame, black around it).
FISHEYE_FOV_DEG = 190.0
FISHEYE_CIRCLE_RADIUS = 0.46


def fisheye_stereo_cameras(rng: np.random.Generator, image_side: int = 1024):
    """A stereo head (robot, drone, headset): two kannala_brandt cameras 0.12 +- 0.01 m
    apart, side by side, looking ahead; 190-degree lenses whose image circle (radius
    FISHEYE_CIRCLE_RADIUS of the side) lies inside the image_side x image_side frame;
    distortion a few percent of theta_d over the field. Returns as cameras_in_rig."""
    baseline = rng.uniform(0.11, 0.13)
    positions = [np.zeros(3), np.array([baseline, rng.uniform(-2e-3, 2e-3),
                                        rng.uniform(-2e-3, 2e-3)])]
    edge = math.radians(FISHEYE_FOV_DEG) / 2

    def params():
        k = [rng.uniform(0.01, 0.03), rng.uniform(-6e-3, -2e-3), rng.uniform(0, 1e-3),
             rng.uniform(-1e-4, 1e-4)]
        theta_d = edge * (1 + sum(ki * edge ** (2 * i + 2) for i, ki in enumerate(k)))
        f = FISHEYE_CIRCLE_RADIUS * image_side / theta_d * rng.uniform(0.98, 1.0)
        centre = (image_side - 1) / 2
        return [f, f * rng.uniform(0.998, 1.002), centre + rng.uniform(-6, 6),
                centre + rng.uniform(-6, 6), *k]
    cameras, aim, distance = cameras_in_rig(
        ["cam0", "cam1"], ["kannala_brandt"] * 2, [params(), params()],
        [(image_side, image_side)] * 2, positions, np.array([baseline / 2, 0.0, 30.0]))
    cameras = tuple(dataclasses.replace(c, fov_deg=FISHEYE_FOV_DEG) for c in cameras)
    return cameras, aim, distance


@dataclasses.dataclass(frozen=True)
class Preset:
    """A named scene recipe: target, cameras and placement, all from one truth seed."""

    name: str
    target: str
    num_positions: int
    description: str


PRESETS = {
    "personnaz": Preset("personnaz", "camcal_planes_7x6", 10,
                        "Personnaz & Sturm §4.1: 2 cameras 1±0.1 m apart, CamCal two-plane "
                        "target at 2.5±0.5 m"),
    "rig8": Preset("rig8", "aprilgrid_6x6", 200,
                   "8 opencv8 cameras on a 100° arc, AprilGrid 6x6, partial visibility"),
    "fisheye_stereo": Preset("fisheye_stereo", "aprilgrid_6x6", 24,
                             "stereo head of 2 kannala_brandt 190° lenses 0.12 m apart, "
                             "1024x1024, AprilGrid 6x6 out to the image circle's edge"),
}


def _target_extent(spec: TargetSpec) -> float:
    """The largest side of the box around a target's features, metres."""
    points = spec.points()
    return float(np.max(points.max(axis=0) - points.min(axis=0)))


def _scaled(placement: PlacementOptions, scale: float) -> PlacementOptions:
    """placement with its distances and lateral spread times `scale`."""
    return dataclasses.replace(placement, distance=tuple(d * scale for d in placement.distance),
                               lateral=placement.lateral * scale)


def preset_scene(name: str, *, seed: int = 0, num_positions: int | None = None,
                 target: TargetSpec | None = None) -> Scene:
    """The scene of preset `name` (a key of PRESETS), deterministic for `seed`.

    target: another target instead of the preset's; the target positions' distances and
    spread scale with its size (the largest side of its features' box) against the preset
    target's, so that it fills the images alike (the cameras stay the preset's).
    """
    if name not in PRESETS:
        raise InputError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}", source="preset")
    _check_seed(seed, "seed")
    preset = PRESETS[name]
    positions = preset.num_positions if num_positions is None else num_positions
    own = resolve_spec(preset.target)
    spec = own if target is None else target
    scale = _target_extent(spec) / _target_extent(own)
    rng = np.random.default_rng([seed, 1])              # cameras; positions use [seed, 2]
    if name == "personnaz":
        cameras, aim, _ = personnaz_cameras(rng)
        placement = PlacementOptions(distance=(2.0, 3.0), lateral=0.12, tilt_deg=(0, 15),
                                     roll_deg=(-10, 10), aim=tuple(aim))
        return make_scene(spec, cameras, num_positions=positions,
                          placement=_scaled(placement, scale),
                          seed=_position_seed(seed), min_visible_cameras=2)
    if name == "fisheye_stereo":
        cameras, aim, _ = fisheye_stereo_cameras(rng)
        # Boards 0.45-0.9 m away (about 35-70 deg across) anywhere up to 85 deg off the
        # axis: the outer ones reach past the image circle, where they are cut off.
        placement = PlacementOptions(distance=(0.45, 0.9), lateral=0.05, tilt_deg=(0, 40),
                                     roll_deg=(-45, 45), aim=tuple(aim), spread_deg=85.0)
        return make_scene(spec, cameras, num_positions=positions,
                          placement=_scaled(placement, scale),
                          seed=_position_seed(seed), min_visible_cameras=2)
    cameras, aim, distance = rig8_cameras(rng)
    placement = PlacementOptions(distance=(distance - 0.6, distance + 0.4), lateral=0.5,
                                 tilt_deg=(0, 45), roll_deg=(-180, 180), aim=tuple(aim))
    return make_scene(spec, cameras, num_positions=positions, placement=_scaled(placement, scale),
                      seed=_position_seed(seed), min_visible_cameras=2)


def _check_seed(seed, argument: str) -> None:
    """numpy's generators take integer seeds >= 0 only (ValueError otherwise)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"must be an integer >= 0, got {seed!r}", source=argument)


def _position_seed(seed: int) -> int:
    return int(np.random.SeedSequence([seed, 2]).generate_state(1)[0])
