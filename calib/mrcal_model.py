"""mrcal's view of a rigcal calibration: the mrcal module itself (imported quickly) and the
problem a solution came from stated as mrcal's `optimization_inputs`, so that a written
.cameramodel works in mrcal's own tools (mrcal-show-residuals,
mrcal-show-projection-uncertainty, mrcal.projection_uncertainty).

mrcal states a calibration with one lens model for every camera, camera poses relative to a
reference frame (here the rig frame: rt_cam_ref = cam_from_rig, a camera at the rig frame has
no extrinsics row) and a planar board: a width_n x height_n lattice of `spacing` whose pose at
each frame is frames_rt_toref.  A rigcal target maps onto that board when its points are nodes
of such a lattice in one plane z = const of the target frame (chessboards, disk grids,
AprilGrids whose gap is a simple fraction of the tag); lattice nodes without a target point
are observations of weight -1 (mrcal: missing)."""
from __future__ import annotations

import dataclasses
import importlib.machinery
import sys
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np

from rigcal.calib import poses
from rigcal.calib.models import model_info

# A lattice larger than this (nodes per side) is refused: mrcal stores every node of every
# observation, and a target this irregular is not a board anyway.
MAX_LATTICE_SIDE = 400


def load_mrcal():
    """The mrcal module.  mrcal imports numpysane, which imports distutils.version; on a
    system with setuptools, a .pth hook installed at interpreter start redirects that to
    setuptools' own distutils, importing setuptools and pkg_resources: 0.25 s of a small
    job's start-up.  The standard library's distutils (Python < 3.12) serves numpysane the
    same, so the hook is bypassed while mrcal is imported when that module exists."""
    if "mrcal" in sys.modules:
        return sys.modules["mrcal"]
    hooks = [finder for finder in sys.meta_path
             if type(finder).__module__ == "_distutils_hack"]
    stdlib = "distutils" not in sys.modules and \
        importlib.machinery.PathFinder.find_spec("distutils") is not None
    if not (hooks and stdlib):
        import mrcal
        return mrcal
    for finder in hooks:
        sys.meta_path.remove(finder)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            import mrcal
    finally:
        sys.meta_path[:0] = hooks
    return mrcal


@dataclasses.dataclass(frozen=True)
class BoardLattice:
    """A planar target's points as nodes of mrcal's board.

    width_n, height_n  nodes along the target frame's x and y
    spacing            node spacing, metres
    origin             (3,) the target-frame position of node (0, 0)
    node               (P,) the node of each target point, row-major: j * width_n + i
    """

    width_n: int
    height_n: int
    spacing: float
    origin: np.ndarray
    node: np.ndarray


def board_lattice(points: np.ndarray, *, rtol: float = 1e-6) -> BoardLattice | None:
    """The smallest mrcal board whose nodes hold every target point (P, 3), or None when
    the points are not on one plane z = const or not on a lattice of at most
    MAX_LATTICE_SIDE nodes a side.  The lattice spans the points' bounding box exactly, so
    mrcal's calobject_warp and calib.target_warp (both: deflection over the extent, edges
    fixed) are the same two numbers."""
    points = np.asarray(points, dtype=float)
    extent = float(np.ptp(points[:, :2], axis=0).max()) if len(points) else 0.0
    if len(points) < 4 or extent <= 0 or np.ptp(points[:, 2]) > rtol * extent:
        return None
    low = points[:, :2].min(axis=0)
    offsets = points[:, :2] - low                     # (P, 2), >= 0
    spacing = _common_step(offsets[offsets > rtol * extent], rtol * extent, extent)
    if spacing is None:
        return None
    index = np.rint(offsets / spacing).astype(int)   # (P, 2): (i, j)
    width_n, height_n = index.max(axis=0) + 1
    if max(width_n, height_n) > MAX_LATTICE_SIDE or \
            np.abs(index * spacing - offsets).max() > 10 * rtol * extent:
        return None
    node = index[:, 1] * width_n + index[:, 0]
    if np.unique(node).size != node.size:
        return None
    return BoardLattice(int(width_n), int(height_n), float(spacing),
                        np.array([low[0], low[1], points[0, 2]]), node)


def _common_step(values: np.ndarray, tolerance: float, extent: float) -> float | None:
    """The largest s with every value (> 0) a whole multiple of s within `tolerance` (a
    tolerant Euclid's algorithm), or None when there is none of at least
    extent / MAX_LATTICE_SIDE."""
    step = 0.0
    for value in np.unique(values):
        a, b = (float(value), step) if value > step else (step, float(value))
        while b > tolerance:
            remainder = a % b
            a, b = b, 0.0 if min(remainder, b - remainder) <= tolerance else remainder
        step = a
        if step * MAX_LATTICE_SIDE < extent:
            return None
    return step or None


def optimization_inputs(*, lattice: BoardLattice, pixels: np.ndarray, outliers: np.ndarray,
                        models: Sequence[str], intrinsics: Sequence[np.ndarray],
                        image_sizes: Sequence[tuple[int, int]],
                        cam_from_rig: Sequence[poses.Pose], rig_from_target: poses.Pose,
                        target_warp: np.ndarray | None, regularized: bool = False,
                        fixed_core: bool = False, weights: np.ndarray | None = None
                        ) -> dict | None:
    """mrcal's optimization_inputs of a solved rig, or None when mrcal cannot state it (the
    cameras' models differ or one has no mrcal lens model).

    pixels (C, M, P, 2) observed, NaN unseen; outliers (C, M, P) rejected by the solve;
    intrinsics C arrays (N,); cam_from_rig C Poses; rig_from_target Pose(R (M, 3, 3),
    t (M, 3)); target_warp (2,) or None; regularized: the solve had calib.regularization's
    priors, which are mrcal's; fixed_core: the solve held fx fy cx cy (a splined model's
    core, as mrcal-calibrate-cameras does); weights (C, M, P) the observations' weights on
    their squared error, or None (all 1): mrcal weights the residual, so it is given their
    square roots (calib.corners).  Positions no camera saw are left out; the state is rigcal's
    solution (mrcal's outlier rejection off: rigcal's outliers are given weight -1)."""
    lensmodels = {model_info(model).mrcal_lensmodel for model in models}
    if len(lensmodels) != 1 or "" in lensmodels:   # "": the registry's "no mrcal model"
        return None
    seen = np.isfinite(pixels[..., 0]) & ~outliers                  # (C, M, P)
    views = [(j, c) for j in range(pixels.shape[1]) for c in range(pixels.shape[0])
             if seen[c, j].any()]
    frames = sorted({j for j, _ in views})
    frame_index = {j: k for k, j in enumerate(frames)}
    extrinsics, extrinsics_index = [], []
    for pose in cam_from_rig:
        at_reference = np.allclose(pose.R, np.eye(3), atol=1e-12) and \
            np.allclose(pose.t, 0.0, atol=1e-12)
        extrinsics_index.append(-1 if at_reference else len(extrinsics))
        if not at_reference:
            extrinsics.append(_rt(pose.R, pose.t))
    board = np.zeros((len(views), lattice.height_n * lattice.width_n, 3))
    board[..., 2] = -1.0                                   # mrcal: weight < 0 = missing
    for k, (j, c) in enumerate(views):
        kept = seen[c, j]
        board[k, lattice.node[kept], :2] = pixels[c, j, kept]
        board[k, lattice.node[kept], 2] = 1.0 if weights is None else np.sqrt(
            weights[c, j, kept])
    # mrcal's board frame has its origin at node (0, 0): rig_from_board = rig_from_target
    # composed with the translation to that node.
    t_board = rig_from_target.t + np.einsum("mij,j->mi", rig_from_target.R, lattice.origin)
    return dict(
        intrinsics=np.array([np.asarray(p, float) for p in intrinsics]),
        extrinsics_rt_fromref=np.array(extrinsics).reshape(-1, 6),
        frames_rt_toref=np.array([_rt(rig_from_target.R[j], t_board[j]) for j in frames]
                                 ).reshape(-1, 6),
        points=None,
        observations_board=board.reshape(len(views), lattice.height_n, lattice.width_n, 3),
        indices_frame_camintrinsics_camextrinsics=np.array(
            [(frame_index[j], c, extrinsics_index[c]) for j, c in views], np.int32
        ).reshape(-1, 3),
        observations_point=None, indices_point_camintrinsics_camextrinsics=None,
        lensmodel=lensmodels.pop(),
        imagersizes=np.array(image_sizes, np.int32).reshape(-1, 2),
        calibration_object_spacing=lattice.spacing,
        calobject_warp=None if target_warp is None else np.array(target_warp, float),
        do_optimize_intrinsics_core=not fixed_core, do_optimize_intrinsics_distortions=True,
        do_optimize_extrinsics=True, do_optimize_frames=True,
        do_optimize_calobject_warp=target_warp is not None,
        do_apply_regularization=bool(regularized), do_apply_outlier_rejection=False)


def _rt(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.concatenate([poses.rotvec_from_matrix(R), t])


def _registry_model(lensmodel: str) -> str | None:
    """The registry's name of mrcal lens model `lensmodel`, or None when rigcal has none."""
    if lensmodel.startswith("LENSMODEL_SPLINED_STEREOGRAPHIC_"):
        return "splined_stereographic_" + lensmodel[len("LENSMODEL_SPLINED_STEREOGRAPHIC_"):]
    from rigcal.calib.models import models
    return next((m.name for m in models() if m.mrcal_lensmodel == lensmodel), None)


def read_cameramodel(path) -> "Camera":
    """A calib.camera.Camera from a mrcal .cameramodel file (its lens model, intrinsics,
    imager size, and rt_cam_ref as cam_from_rig); FileFormatError naming the file when
    mrcal cannot read it or rigcal has no such lens model."""
    from rigcal.calib.camera import Camera
    from rigcal.errors import FileFormatError, InputError
    mrcal = load_mrcal()
    try:
        model = mrcal.cameramodel(str(path))
    except Exception as exc:   # mrcal raises plain Exceptions for unreadable files
        raise FileFormatError(f"not a readable mrcal .cameramodel ({exc})",
                              source=str(path)) from None
    lensmodel, intrinsics = model.intrinsics()
    name = _registry_model(lensmodel)
    if name is None:
        raise FileFormatError(f"rigcal has no camera model for mrcal's {lensmodel}",
                              source=str(path))
    rt = np.asarray(model.extrinsics_rt_fromref(), float)
    try:
        return Camera(Path(path).stem, name, np.asarray(intrinsics, float),
                      tuple(int(v) for v in model.imagersize()),
                      poses.Pose(poses.matrix_from_rotvec(rt[:3]), rt[3:]))
    except InputError as exc:
        raise FileFormatError(exc.message, source=str(path), field=exc.field) from None
