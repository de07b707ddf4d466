"""Strecha fountain-P11 (../shared/data/strecha-fountain-P11): tracks from the images,
the stratified pipeline's projective reconstruction, a Euclidean upgrade from the
known intrinsics K, and the camera centres and rotations against the ground truth.

Upgrade route: the facade has few long, reliable parallel or orthogonal lines to
label, so the Euclidean stratum comes from the known K (seed 000 §3's framework:
once the plane at infinity and the absolute conic are known the structure is
Euclidean; with K known the absolute conic's image in every view is (K K^T)^-1, the
plane at infinity is the only unknown).  With the projective frame moved so that
K^-1 P_0 = [I | 0] and K^-1 P_j = [M_j | m_j], every Euclidean frame with camera 0
at the origin is X_e = G X, G^-1 = [[I, 0], [v^T, 1]] (the plane at infinity is
(v, 1)), and K^-1 P_j G^-1 = [M_j + m_j v^T | m_j] must be a scaled rotation:
    min_v  sum_j |N_j N_j^T / (tr(N_j N_j^T) / 3) - I|^2,  N_j = M_j + m_j v^T
(over the upper triangles; recon.least_squares.scaled_rotations, Ceres).
v starts from the linear estimate of the dual absolute quadric (HZ §19.3, K K^T ~
P_j Q* P_j^T, 10 + V unknowns, SVD), whose last column is (v, v^T v) in this frame.

Tracks: SIFT (cv2) on images downscaled by `scale` (pixels converted back to full
resolution), Lowe's ratio test, consecutive views only, each pair's matches kept
when the robust F (recon.weak.fundamental, LMedS) accepts them, chained through
shared keypoints into tracks (a track claiming two keypoints in one view dropped).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from rigcal.calib.absolute_orientation import absolute_orientation
from rigcal.errors import InputError
from rigcal.recon import least_squares
from rigcal.recon.table import read_numbers
from rigcal.recon.weak.fundamental import robust_fundamental
from rigcal.targets.images import read_image

FOLDER = "strecha-fountain-P11"
#: Strecha's .camera file: K (9), distortion (3), R (9), t (3), width, height.
_CAMERA_NUMBERS = 26


class GroundTruth(NamedTuple):
    """K (3, 3) shared intrinsics (full resolution); R_world_from_cam (V, 3, 3);
    centres (V, 3) metres (PROVENANCE.md: R is camera-to-world, t the centre)."""

    K: np.ndarray
    R_world_from_cam: np.ndarray
    centres: np.ndarray


def image_paths(data: Path) -> list[Path]:
    """The 11 images in view order."""
    paths = sorted((Path(data) / FOLDER / "images").glob("*.jpg"))
    if len(paths) < 2:
        raise InputError(f"no images under {Path(data) / FOLDER / 'images'}", source="data")
    return paths


def load_ground_truth(data: Path) -> GroundTruth:
    """K, rotations and centres from gt_dense_cameras/*.camera."""
    files = sorted((Path(data) / FOLDER / "gt_dense_cameras").glob("*.camera"))
    K, R, C = [], [], []
    for path in files:
        numbers = np.array(read_numbers(path, _CAMERA_NUMBERS, what="Strecha .camera file"))
        K.append(numbers[:9].reshape(3, 3))
        R.append(numbers[12:21].reshape(3, 3))
        C.append(numbers[21:24])
    if not files:
        raise InputError(f"no .camera files under {Path(data) / FOLDER}", source="data")
    return GroundTruth(K[0], np.array(R), np.array(C))


@dataclasses.dataclass(frozen=True)
class TrackOptions:
    """scale: image downscaling for SIFT; max_features per image; ratio: Lowe's test;
    min_matches a consecutive pair needs; seed of the robust F."""

    scale: float = 0.25
    max_features: int = 4000
    ratio: float = 0.75
    min_matches: int = 50
    seed: int = 0


class Features(NamedTuple):
    """pixels (K, 2) full-resolution; descriptors (K, 128) float32."""

    pixels: np.ndarray
    descriptors: np.ndarray


def detect(path: Path, options: TrackOptions) -> Features:
    """SIFT on the image downscaled by options.scale; pixel centres mapped back
    ((x + 0.5) / scale - 0.5, rigcal's pixel convention)."""
    image = read_image(path, grey=True)
    small = cv2.resize(image, None, fx=options.scale, fy=options.scale,
                       interpolation=cv2.INTER_AREA)
    keypoints, descriptors = cv2.SIFT_create(nfeatures=options.max_features).detectAndCompute(
        small, None)
    pixels = (np.array([k.pt for k in keypoints]).reshape(-1, 2) + 0.5) / options.scale - 0.5
    return Features(pixels, descriptors)


def pair_matches(a: Features, b: Features, options: TrackOptions) -> np.ndarray:
    """(M, 2) keypoint index pairs passing the ratio test and the robust F."""
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(a.descriptors, b.descriptors, k=2)
    kept = np.array([(p[0].queryIdx, p[0].trainIdx) for p in pairs
                     if len(p) == 2 and p[0].distance < options.ratio * p[1].distance])
    if len(kept) < options.min_matches:
        raise InputError(f"only {len(kept)} ratio-test matches", source="images")
    estimate = robust_fundamental(a.pixels[kept[:, 0]], b.pixels[kept[:, 1]],
                                  seed=options.seed)
    return kept[estimate.inliers]


def chain_tracks(features: list[Features], matches: list[np.ndarray]) -> np.ndarray:
    """Tracks (V, N, 2) pixels, NaN = not seen, from the matches of consecutive views
    (matches[j] (M, 2) keypoints of view j, j + 1); union-find over (view, keypoint)."""
    offsets = np.cumsum([0] + [len(f.pixels) for f in features])
    parent = np.arange(offsets[-1])

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for j, pairs in enumerate(matches):
        for k0, k1 in pairs:
            r0, r1 = root(offsets[j] + k0), root(offsets[j + 1] + k1)
            if r0 != r1:
                parent[r1] = r0
    roots = np.array([root(i) for i in range(offsets[-1])])
    view = np.repeat(np.arange(len(features)), np.diff(offsets))
    matched = np.zeros(offsets[-1], bool)
    for j, pairs in enumerate(matches):
        matched[offsets[j] + pairs[:, 0]] = matched[offsets[j + 1] + pairs[:, 1]] = True
    labels, track = np.unique(roots[matched], return_inverse=True)
    members_view = view[matched]
    # A track with two keypoints in one view is ambiguous: dropped.
    counts = np.zeros((len(labels), len(features)), int)
    np.add.at(counts, (track, members_view), 1)
    good = np.all(counts <= 1, axis=1) & (counts.sum(axis=1) >= 2)
    renumber = np.full(len(labels), -1)
    renumber[good] = np.arange(good.sum())
    pixels = np.full((len(features), int(good.sum()), 2), np.nan)
    all_pixels = np.vstack([f.pixels for f in features])[matched]
    keep = renumber[track] >= 0
    pixels[members_view[keep], renumber[track[keep]]] = all_pixels[keep]
    return pixels


def fountain_tracks(data: Path, options: TrackOptions = TrackOptions()) -> np.ndarray:
    """(V, N, 2) full-resolution pixel tracks of fountain-P11 (module doc)."""
    features = [detect(path, options) for path in image_paths(data)]
    matches = [pair_matches(features[j], features[j + 1], options)
               for j in range(len(features) - 1)]
    return chain_tracks(features, matches)


# ----------------------------------------------------------- known-K upgrade

def _canonical_frame(P: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """H0 with K^-1 P_0 H0 = [I | 0]; returns (K^-1 P H0 (V, 3, 4), H0 (4, 4))."""
    normalized = np.linalg.solve(K, P)
    M0, m0 = normalized[0, :, :3], normalized[0, :, 3]
    H0 = np.eye(4)
    H0[:3, :3] = np.linalg.inv(M0)
    H0[:3, 3] = -np.linalg.solve(M0, m0)
    cameras = normalized @ H0
    return cameras / np.linalg.norm(cameras[:, :, :3], axis=(1, 2), keepdims=True), H0


def _linear_quadric(cameras: np.ndarray) -> np.ndarray:
    """Q* (4, 4) with P_j Q* P_j^T ~ I (normalized cameras (V, 3, 4)), linear least squares."""
    upper = np.triu_indices(4)
    rows = []
    for j, P in enumerate(cameras):
        for a, b in zip(*np.triu_indices(3)):
            # (P Q P^T)_ab - lambda_j delta_ab = 0, linear in the 10 entries of Q.
            outer = np.outer(P[a], P[b])
            symmetric = outer + outer.T - np.diag(np.diag(outer))
            row = np.zeros(10 + len(cameras))
            row[:10] = symmetric[upper]
            row[10 + j] = -1.0 if a == b else 0.0
            rows.append(row)
    _, _, Vt = np.linalg.svd(np.array(rows))
    q = Vt[-1, :10]
    Q = np.zeros((4, 4))
    Q[upper] = q
    return Q + np.triu(Q, 1).T


class KnownKUpgrade(NamedTuple):
    """H (4, 4): X_euclidean = H X_projective; v (3,) the plane at infinity (v, 1) in
    the camera-0 frame; rms_linear / rms_refined: RMS of the scaled-rotation residuals."""

    H: np.ndarray
    v: np.ndarray
    rms_linear: float
    rms_refined: float


def upgrade_with_known_K(P: np.ndarray, K: np.ndarray) -> KnownKUpgrade:
    """Euclidean upgrade of projective pixel cameras P (V, 3, 4), V >= 3, with the
    shared intrinsics K (3, 3) (module doc).  The result is up to scale, camera 0
    at the origin, not oriented: see oriented_euclidean."""
    if len(P) < 3:
        raise InputError(f"needs >= 3 views for the plane at infinity, got {len(P)}",
                         source="P")
    cameras, H0 = _canonical_frame(P, K)
    Q = _linear_quadric(cameras)
    Q = Q / (np.trace(Q[:3, :3]) / 3)
    v0 = Q[:3, 3]
    v, solved = least_squares.scaled_rotations(v0, cameras)
    G = np.eye(4)
    G[3, :3] = -v                       # G^-1 = [[I, 0], [v^T, 1]]
    rows = len(solved.residuals)
    return KnownKUpgrade(G @ np.linalg.inv(H0), v, float(np.sqrt(2 * solved.initial_cost / rows)),
                         float(np.sqrt(2 * solved.final_cost / rows)))


def _depth_positive_fraction(P_euclidean, points, seen) -> float:
    """Fraction of observations (seen (V, N)) in front of the cameras (HZ §6.2.3:
    depth sign = sign(det M) (P X)_3 X_4)."""
    sign = np.sign(np.linalg.det(P_euclidean[:, :, :3]))
    depth = np.einsum("vj,nj->vn", P_euclidean[:, 2], points) * sign[:, None] * \
        np.sign(points[:, 3])[None]
    return float(np.mean(depth[seen] > 0))


def oriented(H: np.ndarray, P: np.ndarray, points: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """H or diag(1, 1, 1, -1) H (the point reflection through camera 0's centre, which
    K and the rotations cannot see), whichever puts most observed points (points (N, 4)
    projective, seen (V, N)) in front of the cameras P (V, 3, 4)."""
    candidates = [H, np.diag([1.0, 1.0, 1.0, -1.0]) @ H]
    scores = [_depth_positive_fraction(P @ np.linalg.inv(c), points @ c.T, seen)
              for c in candidates]
    return candidates[int(np.argmax(scores))]


class Poses(NamedTuple):
    """R_cam_from_world (V, 3, 3) and centres (V, 3) in the reconstruction's frame."""

    R_cam_from_world: np.ndarray
    centres: np.ndarray


def poses(P_euclidean: np.ndarray, K: np.ndarray) -> Poses:
    """Nearest rotations and the centres of Euclidean pixel cameras (V, 3, 4), K (3, 3)."""
    R, centres = [], []
    for camera in P_euclidean:
        A = np.linalg.solve(K, camera)
        A = A * np.sign(np.linalg.det(A[:, :3]))
        U, _, Vt = np.linalg.svd(A[:, :3])
        R.append(U @ Vt)
        centres.append(-np.linalg.solve(A[:, :3], A[:, 3]))
    return Poses(np.array(R), np.array(centres))


class CameraErrors(NamedTuple):
    """After the similarity (scale, R, t) taking the estimated centres onto the truth:
    centre_error_m (V,), extent_m (the truth centres' largest pairwise distance),
    rotation_error_deg (V,) angle of R_est R_align^T vs the truth's, scale."""

    centre_error_m: np.ndarray
    extent_m: float
    rotation_error_deg: np.ndarray
    scale: float


def camera_errors(estimated: Poses, truth: GroundTruth) -> CameraErrors:
    """Centres and rotations of `estimated` against `truth` after similarity alignment."""
    fit = absolute_orientation(truth.centres, estimated.centres, with_scale=True)
    errors = np.linalg.norm(fit.residuals, axis=1)
    differences = truth.centres[:, None] - truth.centres[None]
    extent = float(np.max(np.linalg.norm(differences, axis=-1)))
    # Truth world-to-camera is R_world_from_cam^T; the estimate's in the truth frame
    # is R_est R_align^T.
    relative = estimated.R_cam_from_world @ fit.R_a_from_b.T @ truth.R_world_from_cam
    cosine = np.clip((np.trace(relative, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    return CameraErrors(errors, extent, np.degrees(np.arccos(cosine)), float(fit.scale))

