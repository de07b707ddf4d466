"""Weakly calibrated stereo rigs: the weak-calibrate stage (robust F and the projective
camera pair, written as a weak rig file) and the upgrade stage (Devernay & Faugeras: a
Euclidean reconstruction from a weak rig moved rigidly).  The computations are
recon.weak's; a stage adds its files.

    load_matches(path)                       -> projective.Matches (vnl table or image folder)
    weak_calibrate(matches, image_size)      -> WeakCalibration; write_weak_rig, read_weak_rig
    upgrade(matches, cameras, options)       -> EuclideanUpgrade; write_upgrade

Weak rig file (JSON, format "rigcal-weak-rig", version 1): F (x1^T F x0 = 0), the
image sizes, the projective basis (kind and its five matches), the projective
camera pair P0, P1 in that basis, the noise estimate and F's covariance.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from rigcal.calib.camera import Camera, CameraRig, default_provenance
from rigcal.calib.export import write_mrcal
from rigcal.errors import FileFormatError, InputError
from rigcal.fileio import atomic_write_json, atomic_write_text, read_json
from rigcal.recon.arguments import renamed_sources
from rigcal.recon.table import MAX_MAGNITUDE
from rigcal.recon.weak import fundamental, projective
from rigcal.recon.weak.devernay import upgrade as devernay
from rigcal.recon.weak.projective import read_matches
from rigcal.targets.images import check_image_size

WEAK_FORMAT, WEAK_VERSION = "rigcal-weak-rig", 1

#: The projective bases weak-calibrate can put the camera pair in.
BASES = {
    "virtual": lambda F, x0, x1, size0, size1: fundamental.virtual_basis(F, size0, size1),
    "real": lambda F, x0, x1, size0, size1: fundamental.real_basis(F, x0, x1),
    "canonical": lambda F, x0, x1, size0, size1: fundamental.canonical_basis(),
}


def load_matches(path, *, min_positions: int = 1, image_size=None,
                 size_source: str = "image_size", link: bool = True,
                 undistort=None) -> projective.Matches:
    """projective.Matches of a vnl table, or of an image folder (cam0/, cam1/ paired by
    name: SIFT matches, and with `link` tracks across the positions that overlap,
    recon.weak.images; only tracks seen at min_positions positions, and images of
    `image_size` (W, H), from `size_source`, when given).  With `undistort`
    (recon.weak.undistortion.Undistortion) the pixels are undistorted; a table's rows
    the lens model cannot invert are dropped."""
    if Path(path).is_dir():
        from rigcal.recon.weak import images  # cv2's SIFT: 1.8 s of start-up, folders only
        pairs, names = images.read_image_pairs(path)
        height, width = pairs[0][0].shape[:2]
        if image_size is not None and tuple(image_size) != (width, height):
            raise InputError(f"is {image_size[0]}x{image_size[1]}, the images of {path} "
                             f"{width}x{height} (cam0/{names[0]})", source=size_source)
        return images.match_positions(pairs, min_positions=min_positions, link=link,
                                      undistort=undistort)
    matches = read_matches(path)
    if undistort is None:
        return matches
    xy = np.array(matches.xy)
    for camera in (0, 1):
        rows = matches.camera == camera
        xy[rows] = undistort.pixels(camera, xy[rows])
    valid = np.all(np.isfinite(xy), axis=1)
    return projective.Matches(matches.position[valid], matches.camera[valid],
                              matches.point[valid], xy[valid])


def pooled_stereo(matches: projective.Matches) -> tuple[np.ndarray, np.ndarray]:
    """All stereo matches of every position (the rig's F is fixed): (x0, x1) (N, 2)."""
    pairs = [matches.stereo(p) for p in matches.positions]
    return (np.concatenate([p.x0 for p in pairs]), np.concatenate([p.x1 for p in pairs]))


@dataclasses.dataclass(frozen=True)
class WeakCalibration:
    """The weak-calibrate stage's outcome: the estimate of F (fundamental.estimate_fundamental:
    F (3, 3), inliers (N,), noise, covariance), the projective basis, the camera pair P
    (2, 3, 4) in it, the image size (w, h) px of both cameras, the number of matches and
    the options (method, basis) that produced it."""

    estimate: object
    basis: object
    P: np.ndarray
    image_size: tuple[int, int]
    num_matches: int
    options: dict
    undistorted: dict | None = None


def weak_calibrate(matches: projective.Matches, image_size: tuple[int, int], *,
                   method: str = "lmeds", threshold_px: float = 1.0, basis: str = "virtual",
                   source: str = "matches", undistorted: dict | None = None
                   ) -> WeakCalibration:
    """F from every position's stereo matches (the rig's F is fixed), robustly unless
    method is "linear", and the projective camera pair in `basis`; InputError naming
    `source` (the matches) when they do not determine the epipolar geometry.
    undistorted: Undistortion.record() of the matches' undistortion, kept in the file."""
    x0, x1 = pooled_stereo(matches)
    reason = fundamental.degeneracy(x0, x1)
    if reason is not None:  # before the solver: it would fail on these, naming no file
        raise InputError("the stereo matches (points seen by both cameras at one position) "
                         f"do not determine the epipolar geometry: {reason}", source=source)
    options = {} if method == "linear" else {"threshold_px": threshold_px}
    estimate = fundamental.estimate_fundamental(x0, x1, method=method, **options)
    chosen = BASES[basis](estimate.F, x0[estimate.inliers], x1[estimate.inliers],
                          image_size, image_size)
    P0, P1 = fundamental.projective_cameras(estimate.F, chosen, image_size0=image_size,
                                            image_size1=image_size)
    return WeakCalibration(estimate, chosen, np.array([P0, P1]), tuple(image_size), len(x0),
                           {"method": method, "basis": basis}, undistorted)


def write_weak_rig(path: Path, weak: WeakCalibration) -> None:
    """The weak rig file (see the module docstring), atomically."""
    estimate, basis, size = weak.estimate, weak.basis, list(weak.image_size)
    extra = {} if weak.undistorted is None else {"undistorted": weak.undistorted}
    atomic_write_json(path, {**extra,
        "format": WEAK_FORMAT, "version": WEAK_VERSION,
        "F": estimate.F.tolist(), "image_size": [size, size],
        "basis": {"kind": basis.kind, "points0": basis.points0.tolist(),
                  "points1": basis.points1.tolist()},
        "P": [weak.P[0].tolist(), weak.P[1].tolist()],
        "sigma_px": estimate.sigma_px, "rms_px": estimate.rms_px,
        "inliers": int(np.sum(estimate.inliers)), "matches": weak.num_matches,
        "method": estimate.method, "covariance_F": estimate.covariance.tolist(),
        "provenance": default_provenance(options=weak.options)})


def read_weak_rig(path) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """(F (3, 3), cameras (2, 3, 4), image_size of camera 0) of a weak rig file, checked:
    format and version, F finite of rank 2, the image sizes, P0 and P1 finite of rank 3
    and consistent with F.  FileFormatError names the file and the field."""
    source = str(path)
    document = read_json(path, what="weak rig file (rigcal weak-calibrate)")
    if not isinstance(document, dict) or document.get("format") != WEAK_FORMAT:
        raise FileFormatError(f"not a {WEAK_FORMAT} file (written by rigcal weak-calibrate)",
                              source=source, field="format")
    version = document.get("version")
    if version != WEAK_VERSION or isinstance(version, bool):
        raise FileFormatError(f"version {version!r} is not supported (this rigcal reads "
                              f"version {WEAK_VERSION})", source=source, field="version")
    F = _matrix(document, "F", (3, 3), source)
    singular = np.linalg.svd(F, compute_uv=False)
    if not singular[1] > _RANK_TOLERANCE * singular[0] or \
            singular[2] > _RANK_TOLERANCE * singular[0]:
        raise FileFormatError(f"must have rank 2 (singular values {singular[0]:.3g}, "
                              f"{singular[1]:.3g}, {singular[2]:.3g})", source=source,
                              field="F")
    sizes = document.get("image_size")
    if not isinstance(sizes, list) or len(sizes) != 2:
        raise FileFormatError("must be [[W, H], [W, H]], one per camera", source=source,
                              field="image_size")
    size = [image_size_of(value, source, f"image_size[{c}]") for c, value in enumerate(sizes)]
    cameras = _matrix(document, "P", (2, 3, 4), source)
    for c, P in enumerate(cameras):
        singular = np.linalg.svd(P, compute_uv=False)
        if not singular[2] > _RANK_TOLERANCE * singular[0]:
            raise FileFormatError("must have rank 3 (a projective camera)", source=source,
                                  field=f"P[{c}]")
    implied = projective.fundamental_of(*cameras)
    unit = F / np.linalg.norm(F)
    if min(np.linalg.norm(implied - unit), np.linalg.norm(implied + unit)) > _AGREEMENT:
        raise FileFormatError("P[0] and P[1] do not have the epipolar geometry F (was the "
                              "file edited?)", source=source, field="P")
    return F, cameras, size[0]


def read_weak_undistortion(path) -> np.ndarray | None:
    """The pinhole (f, cx, cy) (3,) the weak rig's matches were undistorted into
    (field "undistorted", written by weak-calibrate --undistort), or None."""
    document = read_json(path, what="weak rig file (rigcal weak-calibrate)")
    if not isinstance(document, dict) or "undistorted" not in document:
        return None
    record = document["undistorted"]
    pinhole = record.get("pinhole") if isinstance(record, dict) else None
    if not (isinstance(pinhole, list) and len(pinhole) == 3 and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and abs(v) <= MAX_MAGNITUDE
            for v in pinhole)):
        raise FileFormatError("must hold 'pinhole': [f, cx, cy], three finite numbers",
                              source=str(path), field="undistorted")
    return np.array(pinhole, dtype=float)


#: A singular value below this fraction of the largest is zero (F's third, P's ...);
#: the writer's F and P are exact to ~1e-15.
_RANK_TOLERANCE = 1e-9
#: |F(P0, P1) - F| (unit norms, up to sign) of a consistent weak rig file.
_AGREEMENT = 1e-6


def _matrix(document: dict, key: str, shape: tuple[int, ...], source: str) -> np.ndarray:
    """document[key], nested lists of `shape` of JSON numbers (not true/false) each
    finite with |value| <= MAX_MAGNITUDE, as an array; FileFormatError naming the field."""
    if key not in document:
        raise FileFormatError("is missing", source=source, field=key)
    items = [document[key]]
    for size in shape:
        if not all(isinstance(v, list) and len(v) == size for v in items):
            raise FileFormatError(f"must be {'x'.join(map(str, shape))} nested lists of "
                                  "numbers", source=source, field=key)
        items = [x for v in items for x in v]
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and
               abs(v) <= MAX_MAGNITUDE for v in items):  # 1e400 parses as inf
        raise FileFormatError(f"must hold finite numbers (|value| <= {MAX_MAGNITUDE:g})",
                              source=source, field=key)
    return np.array(items, dtype=float).reshape(shape)


def image_size_of(value, source: str, field: str | None = None) -> tuple[int, int]:
    """A (W, H) imager size, two positive integers (targets.images.check_image_size's
    limits), from the command line or a file; InputError naming source and field."""
    if not isinstance(value, (list, tuple)) or len(value) != 2 or any(
            isinstance(v, bool) or not isinstance(v, int) for v in value):
        raise InputError(f"must be W H, two positive integers, got {value!r}", source=source,
                         field=field)
    check_image_size(*value, source=source, field=field)
    return int(value[0]), int(value[1])


@dataclasses.dataclass(frozen=True)
class UpgradeOptions:
    """space: "image" (any weak pair) or "disparity" (a rectified pair); zero_skew: assume
    it (None: decide from the motion); square_pixels: assume fx = fy; length: (p, q,
    metres) a known distance that sets the scale; check: refuse a result that fails the
    plausibility checks or that its motions do not determine."""

    space: str = "image"
    zero_skew: bool | None = None
    square_pixels: bool = False
    length: tuple[int, int, float] | None = None
    check: bool = True


def upgrade(matches: projective.Matches, cameras: np.ndarray | None,
            options: UpgradeOptions = UpgradeOptions(), *,
            source: str = "matches") -> devernay.EuclideanUpgrade:
    """The upgrade stage: the Euclidean reconstruction of the points seen at two or more
    positions, from the weak rig's camera pair `cameras` (2, 3, 4) (None in disparity
    space).  devernay.upgrade's errors name its arguments (stereo, H12, X1...), which
    all come from the matches: they name `source` instead (length: "length")."""
    for point in options.length[:2] if options.length else ():
        if point not in matches.point:
            raise InputError(f"point {point} is not in the matches {source}", source="length")
    stereo = [matches.stereo(p) for p in matches.positions]
    for position, pair in zip(matches.positions, stereo):
        if len(pair.point) == 0:
            raise InputError(f"position {position} has no point seen by both cameras",
                             source=source)
    with renamed_sources({"length": "length"}, default=source):
        return devernay.upgrade(stereo, cameras, zero_skew=options.zero_skew,
                                square_pixels=options.square_pixels, length=options.length, refuse_implausible=options.check,
                                space=options.space)


def write_upgrade(folder: Path, result: devernay.EuclideanUpgrade,
                  image_size: tuple[int, int]) -> list[Path]:
    """folder/points.vnl ("# point X Y Z", camera 0's frame at the first position of the
    first group of positions), points-position<K>.vnl for every other group (camera 0 at
    its first position K, counted in the upgrade's positions: the groups share no
    points, so no frame) and
    camera-0/1.cameramodel (pinhole: the skew is dropped); returns the points files."""
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for g, reference in enumerate(result.groups.references):
        mine = result.point_groups == g
        lines = ["# point X Y Z"] + [
            f"{i} {x:.9g} {y:.9g} {z:.9g}"
            for i, (x, y, z) in zip(result.point_ids[mine], result.points[mine])]
        name = "points.vnl" if g == 0 else f"points-position{reference}.vnl"
        atomic_write_text(folder / name, "\n".join(lines) + "\n")
        written.append(folder / name)
    rig = CameraRig(tuple(
        Camera(f"camera-{c}", "pinhole", result.K[c][[0, 1, 0, 1], [0, 1, 2, 2]], image_size,
               pose) for c, pose in enumerate([(np.eye(3), np.zeros(3)),
                                               result.cam1_from_cam0])))
    write_mrcal(rig, folder)
    return written
