"""The report's figures: each function draws one PNG (matplotlib, Agg) and returns its bytes.

Pixel convention throughout: (0, 0) is the centre of the top-left pixel, y down, so
images are drawn with the y axis inverted and limits [-0.5, size - 0.5].
"""
from __future__ import annotations

import io
from typing import Sequence

import numpy as np

from rigcal.calib import poses
from rigcal.calib.camera import Camera, CameraRig
from rigcal.rig.evaluate import Evaluation

DPI = 100
METHOD_STYLE = {"ONE": dict(color="#7f7f7f", marker="s"),
                "INITIAL": dict(color="#e4892b", marker="o"),
                "LM": dict(color="#3b75af", marker="^"),
                "SLM": dict(color="#2e9e5b", marker="D")}
FLAG_COLOR, OK_COLOR = "#c8372d", "#4c78a8"


def _pyplot():
    """matplotlib.pyplot on the Agg backend.  Imported here, on the first figure: it is
    about a second of start-up, and only the report draws (the commands and the session
    that can write one import this module)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _png(fig) -> bytes:
    plt = _pyplot()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=DPI)  # one draw: layout is constrained
    plt.close(fig)
    return buffer.getvalue()


def _image_axes(ax, image_size: tuple[int, int]) -> None:
    width, height = image_size
    ax.set_xlim(-0.5, width - 0.5)
    ax.set_ylim(height - 0.5, -0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (px)")
    ax.set_ylabel("y (px)")


def accuracy_vs_positions(evaluation: Evaluation, *, field: str, ylabel: str,
                          title: str, scale: float = 1e3) -> bytes:
    """Personnaz & Sturm's figures 3 and 4: δ or σ (× scale: mm for metres) vs number of
    positions, one curve per method with a finite value; ONE (one position always) as a
    dashed horizontal line.  The caller leaves the figure out when no method has one."""
    plt = _pyplot()
    fig, ax = plt.subplots(layout="constrained", figsize=(6.0, 3.8))
    for method in evaluation.methods:
        rows = [r for r in evaluation.rows if r.method == method and r.accuracy is not None
                and np.isfinite(getattr(r.accuracy, field))]
        values = [getattr(r.accuracy, field) * scale for r in rows]
        if not rows:
            continue
        if method == "ONE":
            ax.axhline(values[0], ls="--", lw=1.5, label="ONE (1 position)",
                       color=METHOD_STYLE[method]["color"])
        else:
            ax.plot([r.num_positions for r in rows], values, lw=1.8, ms=5, label=method,
                    **METHOD_STYLE.get(method, {}))
    ax.set_xlabel("number of calibration positions k")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=11)
    ax.set_xticks(evaluation.ks)
    ax.grid(alpha=0.3)
    ax.legend(frameon=False, fontsize=9)
    return _png(fig)


def residual_map(camera: Camera, pixels: np.ndarray, residuals: np.ndarray, *,
                 scale: float | None = None) -> bytes:
    """Residual vectors (projection − observation) drawn at the observed pixels.
    pixels, residuals (..., 2) with NaN where unseen; arrows scaled so that the
    95th percentile residual is 4 % of the image width (the scale is printed)."""
    plt = _pyplot()
    seen = np.all(np.isfinite(pixels), axis=-1) & np.all(np.isfinite(residuals), axis=-1)
    p, r = pixels[seen], residuals[seen]
    norms = np.linalg.norm(r, axis=-1)
    reference = float(np.percentile(norms, 95)) if norms.size else 1.0
    scale = scale or (0.04 * camera.image_size[0] / max(reference, 1e-12))
    fig, ax = plt.subplots(layout="constrained", figsize=(5.2, 4.2))
    arrows = ax.quiver(p[:, 0], p[:, 1], r[:, 0] * scale, r[:, 1] * scale, norms,
                       cmap="viridis", angles="xy", scale_units="xy", scale=1.0, width=0.003)
    fig.colorbar(arrows, ax=ax, shrink=0.8, label="|residual| (px)")
    _image_axes(ax, camera.image_size)
    ax.set_title(f"{camera.name}: residuals ×{scale:.0f} ({norms.size} points)", fontsize=10)
    return _png(fig)


def residual_histogram(camera_names: Sequence[str], residuals: np.ndarray) -> bytes:
    """Histograms of the x and y residual components per camera (residuals (C, ..., 2))."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(camera_names), layout="constrained", squeeze=False,
                             figsize=(3.4 * len(camera_names), 2.8), sharey=True)
    for ax, name, r in zip(axes[0], camera_names, residuals):
        r = r[np.all(np.isfinite(r), axis=-1)]
        limit = max(float(np.percentile(np.abs(r), 99.5)) if r.size else 1.0, 1e-6)
        bins = np.linspace(-limit, limit, 41)
        ax.hist(r[:, 0], bins=bins, alpha=0.6, label="x", color="#3b75af")
        ax.hist(r[:, 1], bins=bins, alpha=0.6, label="y", color="#e4892b")
        rms = np.sqrt(np.mean(np.sum(r ** 2, axis=-1))) if r.size else np.nan
        ax.set_title(f"{name}: RMS {rms:.3f} px", fontsize=10)
        ax.set_xlabel("residual (px)")
    axes[0][0].set_ylabel("count")
    axes[0][0].legend(frameon=False, fontsize=8)
    return _png(fig)


def position_rms(camera_names: Sequence[str], position_names: Sequence[str],
                 rms: np.ndarray, flagged: np.ndarray) -> bytes:
    """Bars of the RMS (px) per calibration position (rms (C, M)); flagged (M,) in red."""
    plt = _pyplot()
    cameras, positions = rms.shape
    fig, ax = plt.subplots(layout="constrained",
                           figsize=(max(5.0, 0.45 * positions * cameras + 2), 3.2))
    width = 0.8 / cameras
    for c in range(cameras):
        colors = [FLAG_COLOR if f else OK_COLOR for f in flagged]
        ax.bar(np.arange(positions) + (c - (cameras - 1) / 2) * width, rms[c], width,
               color=colors, alpha=0.55 + 0.45 * (c == 0), edgecolor="white")
    ax.set_xticks(np.arange(positions), position_names, rotation=45, ha="right", fontsize=8)
    ax.set_ylabel("RMS (px)")
    ax.set_title("RMS per calibration position (bars: " + ", ".join(camera_names)
                 + "; red = flagged)", fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    return _png(fig)


def coverage(camera: Camera, pixels: np.ndarray, occupied: np.ndarray) -> bytes:
    """Every observed point (pixels (..., 2), NaN unseen) over the imager, on the grid of
    cells used by the coverage check (occupied (rows, cols) bool; empty cells shaded)."""
    plt = _pyplot()
    width, height = camera.image_size
    rows, cols = occupied.shape
    fig, ax = plt.subplots(layout="constrained", figsize=(5.2, 4.2))
    for i in range(rows):
        for j in range(cols):
            if not occupied[i, j]:
                ax.add_patch(plt.Rectangle((j * width / cols - 0.5, i * height / rows - 0.5),
                                           width / cols, height / rows, color=FLAG_COLOR,
                                           alpha=0.15, lw=0))
    p = pixels[np.all(np.isfinite(pixels), axis=-1)]
    ax.scatter(p[:, 0], p[:, 1], s=3, color=OK_COLOR, alpha=0.6)
    for j in range(1, cols):
        ax.axvline(j * width / cols - 0.5, color="grey", lw=0.5, alpha=0.5)
    for i in range(1, rows):
        ax.axhline(i * height / rows - 0.5, color="grey", lw=0.5, alpha=0.5)
    _image_axes(ax, camera.image_size)
    ax.set_title(f"{camera.name}: {occupied.sum()} of {occupied.size} cells seen "
                 f"(red = no point)", fontsize=10)
    return _png(fig)


def _frustum(camera: Camera, depth: float) -> np.ndarray:
    """(5, 3) camera centre and the 4 image corners at `depth`, in the rig frame.  Drawn
    with the pinhole part (fx, fy, cx, cy: every model's first four parameters), which
    stays finite where a distortion model cannot unproject the corners."""
    width, height = camera.image_size
    fx, fy, cx, cy = camera.params[:4]
    corners = np.array([[-0.5, -0.5], [width - 0.5, -0.5], [width - 0.5, height - 0.5],
                        [-0.5, height - 0.5]])
    rays = np.column_stack([(corners[:, 0] - cx) / fx, (corners[:, 1] - cy) / fy, np.ones(4)])
    in_cam = np.vstack([np.zeros(3), rays * depth])
    return poses.transform(*poses.invert(*camera.cam_from_rig), in_cam)


def rig_geometry(rig: CameraRig, rig_from_target: poses.Pose, target_points: np.ndarray,
                 *, unit: str = "m") -> bytes:
    """The rig in 3-D: camera frusta, and the target at every position of the motion;
    axes in `unit`, the target's ("m", or "squares")."""
    plt = _pyplot()
    fig = plt.figure(layout="constrained", figsize=(6.4, 5.0))
    ax = fig.add_subplot(projection="3d")
    targets = poses.transform(rig_from_target.R[:, None], rig_from_target.t[:, None],
                              target_points[None])
    extent = np.ptp(targets.reshape(-1, 3), axis=0).max() if targets.size else 1.0
    distance = float(np.median(np.linalg.norm(targets.reshape(-1, 3), axis=1)))
    colors = plt.cm.viridis(np.linspace(0, 1, max(len(targets), 1)))
    for points, color in zip(targets, colors):
        ax.scatter(points[:, 0], points[:, 2], -points[:, 1], s=2, color=color)
    for camera in rig.cameras:
        f = _frustum(camera, 0.25 * distance)
        for a, b in [(0, 1), (0, 2), (0, 3), (0, 4), (1, 2), (2, 3), (3, 4), (4, 1)]:
            ax.plot(*(f[[a, b]][:, [0, 2, 1]] * [1, 1, -1]).T, color="k", lw=1)
        ax.text(f[0, 0], f[0, 2], -f[0, 1], f"  {camera.name}", fontsize=9)
    everything = np.vstack([targets.reshape(-1, 3)]
                           + [_frustum(c, 0.25 * distance) for c in rig.cameras])
    centre = (everything.max(axis=0) + everything.min(axis=0)) / 2
    half = max(np.ptp(everything, axis=0).max() / 2, extent)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[2] - half, centre[2] + half)
    ax.set_zlim(-centre[1] - half, -centre[1] + half)
    ax.set_xlabel(f"x ({unit})")
    ax.set_ylabel(f"z ({unit})")
    ax.set_zlabel(f"−y ({unit})")
    ax.view_init(elev=20, azim=-60)
    ax.set_title("rig frame (camera 0); targets coloured by position", fontsize=10)
    return _png(fig)


def crossval_maps(differences: Sequence, *, range_m: float, unit: str = "m",
                  title: str | None = None, label: str = "even vs odd half (px)") -> bytes:
    """One panel per camera: the odd/even halves' reprojection difference (px) over the
    imager (calib.projection_diff.CameraDifference), with its RMS and 95th percentile;
    `title` and the colour bar's `label` for other pairs of calibrations (rigcal diff)."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(differences), layout="constrained", squeeze=False,
                             figsize=(4.4 * len(differences), 3.8))
    # The scale stops at twice the worst camera's 95th percentile: the imager's corners,
    # where no board was seen, extrapolate the lens model and would flatten the rest.
    top = max([2 * d.p95_px for d in differences if np.isfinite(d.p95_px)] + [1e-3])
    for ax, d in zip(axes[0], differences):
        grid = d.grid_px
        filled = ax.contourf(grid[0, :, 0], grid[:, 0, 1], np.ma.masked_invalid(d.difference_px),
                             levels=np.linspace(0, top, 13), cmap="viridis", extend="max")
        _image_axes(ax, (int(grid[0, -1, 0]) + 1, int(grid[-1, 0, 1]) + 1))
        ax.set_title(f"{d.camera}: RMS {d.rms_px:.2f} px, 95% {d.p95_px:.2f} px", fontsize=10)
    fig.colorbar(filled, ax=axes[0].tolist(), shrink=0.8, label=label)
    fig.suptitle(title or f"cross-validation: the same point at {range_m:.3g} {unit}, "
                 f"projected by each half's rig", fontsize=10)
    return _png(fig)


def projection_uncertainty_maps(maps: Sequence, image_sizes: Sequence[tuple[int, int]], *,
                                unit: str = "m") -> bytes:
    """Rows of cameras, columns of ranges: the worst-direction projection std (px) over the
    imager (rig.uncertainty.UncertaintyMap, mrcal's definition), median and worst in each
    title.  image_sizes: (width, height) per map."""
    plt = _pyplot()
    cameras = list(dict.fromkeys(m.camera_index for m in maps))
    ranges = list(dict.fromkeys(m.range_m for m in maps))
    fig, axes = plt.subplots(len(cameras), len(ranges), layout="constrained", squeeze=False,
                             figsize=(4.2 * len(ranges), 3.6 * len(cameras)))
    for m, size in zip(maps, image_sizes):
        ax = axes[cameras.index(m.camera_index), ranges.index(m.range_m)]
        std = np.ma.masked_invalid(m.std_px)
        # The scale stops at 3x the panel's median at most: the imager's corners, where no
        # board was seen, extrapolate the lens model and would flatten the rest.
        top = max(min(m.worst_px, 3 * m.median_px), 1e-6) if np.isfinite(m.median_px) \
            else 1.0
        filled = ax.contourf(m.grid_px[0, :, 0], m.grid_px[:, 0, 1], std,
                             levels=np.linspace(0, top, 13), cmap="magma_r", extend="max")
        fig.colorbar(filled, ax=ax, shrink=0.8, label="1σ, worst direction (px)")
        _image_axes(ax, size)
        where = "infinity" if np.isinf(m.range_m) else f"{m.range_m:g} {unit}"
        ax.set_title(f"{m.camera}, {where}: median {m.median_px:.3f}, "
                     f"worst {m.worst_px:.3f} px", fontsize=8)
    fig.suptitle("projection uncertainty (calibration noise through the rig frame, "
                 "mrcal's definition)", fontsize=10)
    return _png(fig)
