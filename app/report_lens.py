"""The report's lens figure: what a camera's model does over its whole imager, for a
fisheye the whole image circle (rays at and beyond 90 degrees from the axis included),
not a pinhole patch.

- the off-axis angle map: every sampled pixel unprojected (calib.unproject, exact over
  the model's field of view) and the angle of its ray from the optical axis, degrees;
  blank (hatched) where the pixel is outside the model's domain (NaN), the 90-degree
  contour drawn bold;
- the lens mapping: the image radius r (px from the principal point) of rays at angle
  theta along the imager's x and y axes, from 0 to the largest angle on the imager, beside
  the classical mappings at the model's paraxial focal length f (calib.wide_start.
  paraxial_focal): pinhole r = f tan(theta) (undefined at 90 degrees), equidistant
  r = f theta, stereographic r = 2 f tan(theta / 2).  The distance between the curve and
  those references is the lens's distortion, whatever the model's parameterization.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from rigcal.app.report_figures import _image_axes, _png, _pyplot
from rigcal.calib.camera import Camera
from rigcal.calib.models import project, unproject
from rigcal.calib.wide_start import paraxial_focal

#: Samples along the imager's longer side for the angle map.
MAP_SAMPLES = 96
#: Angles sampled along each axis for the lens mapping curves.
CURVE_SAMPLES = 361
#: Azimuths (degrees from the image x axis) of the lens mapping curves, and their labels.
AZIMUTHS = ((0.0, "along x"), (90.0, "along y"))


@dataclasses.dataclass(frozen=True)
class LensSamples:
    """What a camera's model does over its imager.

    grid_x (cols,), grid_y (rows,)   the sampled pixel centres (imager edge to edge)
    theta_deg (rows, cols)           off-axis angle of each pixel's ray; NaN outside the
                                     model's domain
    curve_theta_deg (T,)             angles of the lens mapping curves, 0..max on the imager
    curve_radius_px (A, T)           image radius along each of AZIMUTHS; NaN outside
                                     the domain
    focal_px                         paraxial focal length (mean of x and y)
    """

    grid_x: np.ndarray
    grid_y: np.ndarray
    theta_deg: np.ndarray
    curve_theta_deg: np.ndarray
    curve_radius_px: np.ndarray
    focal_px: float

    @property
    def max_theta_deg(self) -> float:
        finite = self.theta_deg[np.isfinite(self.theta_deg)]
        return float(finite.max()) if finite.size else float("nan")

    @property
    def beyond_90_fraction(self) -> float:
        """Share of the sampled imager whose rays are beyond 90 degrees from the axis."""
        return float(np.mean(np.nan_to_num(self.theta_deg, nan=0.0) > 90.0))

    @property
    def outside_fraction(self) -> float:
        """Share of the sampled imager outside the model's domain."""
        return float(np.mean(~np.isfinite(self.theta_deg)))


def off_axis_angles(camera: Camera, samples: int = MAP_SAMPLES
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(grid_x (cols,), grid_y (rows,), theta_deg (rows, cols)): the angle from the
    optical axis of every sampled pixel's ray, NaN where the model cannot unproject."""
    width, height = camera.image_size
    step = max(width, height) / samples
    grid_x = np.linspace(0, width - 1, max(2, round(width / step)))
    grid_y = np.linspace(0, height - 1, max(2, round(height / step)))
    rays = unproject(np.stack(np.meshgrid(grid_x, grid_y), axis=-1), camera.model,
                     camera.params)
    cosine = rays[..., 2] / np.linalg.norm(rays, axis=-1)
    return grid_x, grid_y, np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))


def lens_mapping(camera: Camera, max_theta_deg: float, samples: int = CURVE_SAMPLES
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(theta_deg (T,), radius_px (A, T)): the image radius from the principal point of
    rays at angles 0..max_theta_deg along each of AZIMUTHS; NaN outside the domain."""
    theta = np.radians(np.linspace(0.0, max_theta_deg, samples))
    centre = np.asarray(camera.params[2:4], float)
    radius = []
    for azimuth, _ in AZIMUTHS:
        phi = np.radians(azimuth)
        rays = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi),
                         np.cos(theta)], axis=-1)
        radius.append(np.linalg.norm(project(rays, camera.model, camera.params) - centre,
                                     axis=-1))
    return np.degrees(theta), np.array(radius)


def lens_samples(camera: Camera) -> LensSamples:
    """The angle map and the lens mapping curves of one camera (module docstring)."""
    grid_x, grid_y, theta = off_axis_angles(camera)
    finite = theta[np.isfinite(theta)]
    top = float(finite.max()) if finite.size else 90.0
    curve_theta, curve_radius = lens_mapping(camera, top)
    focal = float(np.mean(paraxial_focal(camera.model, camera.params)))
    return LensSamples(grid_x, grid_y, theta, curve_theta, curve_radius, focal)


def _reference_curves(theta_deg: np.ndarray, focal: float, limit: float) -> dict:
    """The classical mappings at focal (px), blank beyond `limit` px (pinhole near 90)."""
    theta = np.radians(theta_deg)
    with np.errstate(divide="ignore", invalid="ignore"):
        pinhole = np.where(theta < np.pi / 2, focal * np.tan(theta), np.nan)
    pinhole[pinhole > limit] = np.nan
    return {"pinhole f·tan θ": pinhole, "equidistant f·θ": focal * theta,
            "stereographic 2f·tan(θ/2)": 2 * focal * np.tan(theta / 2)}


def lens_figure(camera: Camera, samples: LensSamples, pixels: np.ndarray | None = None
                ) -> bytes:
    """Two panels (module docstring): the off-axis angle map over the imager, with the
    observed pixels (..., 2) (NaN unseen) dotted when given, and the lens mapping."""
    plt = _pyplot()
    fig, (left, right) = plt.subplots(1, 2, layout="constrained", figsize=(10.4, 4.2))
    theta = np.ma.masked_invalid(samples.theta_deg)
    left.set_facecolor("#d9d9d9")   # the domain's outside shows through the masked map
    if samples.outside_fraction > 0:
        left.add_patch(plt.Rectangle((-0.5, -0.5), camera.image_size[0], camera.image_size[1],
                                     fill=False, hatch="//", color="#9a9a9a", lw=0, zorder=0))
    top = max(10.0 * np.ceil(samples.max_theta_deg / 10.0), 10.0) \
        if np.isfinite(samples.max_theta_deg) else 90.0
    filled = left.contourf(samples.grid_x, samples.grid_y, theta,
                           levels=np.arange(0.0, top + 10.0, 10.0), cmap="viridis")
    fig.colorbar(filled, ax=left, shrink=0.8, label="ray angle from the optical axis (deg)")
    # Only the levels the map reaches: matplotlib warns of a contour with none.
    low = float(theta.min()) if theta.count() else np.inf
    levels = [a for a in range(30, int(top) + 1, 30)
              if a != 90 and low < a < samples.max_theta_deg]
    if levels:
        lines = left.contour(samples.grid_x, samples.grid_y, theta, levels=levels,
                             colors="white", linewidths=0.6)
        left.clabel(lines, fontsize=7, fmt="%d°")
    if samples.max_theta_deg > 90.0:
        ninety = left.contour(samples.grid_x, samples.grid_y, theta, levels=[90.0],
                              colors="#c8372d", linewidths=1.8)
        left.clabel(ninety, fontsize=8, fmt="90°")
    if pixels is not None:
        seen = pixels[np.all(np.isfinite(pixels), axis=-1)]
        left.scatter(seen[:, 0], seen[:, 1], s=1, color="white", alpha=0.5)
    _image_axes(left, camera.image_size)
    outside = (f"\nhatched: outside the model's domain ({samples.outside_fraction:.1%})"
               if samples.outside_fraction > 0 else "")
    left.set_title(f"{camera.name}: up to {samples.max_theta_deg:.0f}° off-axis, "
                   f"{samples.beyond_90_fraction:.0%} beyond 90°{outside}", fontsize=9)
    limit = 1.5 * np.nanmax(samples.curve_radius_px) if np.isfinite(
        samples.curve_radius_px).any() else 1.0
    for (_, label), radius in zip(AZIMUTHS, samples.curve_radius_px):
        right.plot(samples.curve_theta_deg, radius, lw=2, label=f"{camera.model}, {label}")
    for (label, curve), style in zip(_reference_curves(samples.curve_theta_deg,
                                                       samples.focal_px, limit).items(),
                                     (":", "--", "-.")):
        right.plot(samples.curve_theta_deg, curve, style, color="#555555", lw=1, label=label)
    if samples.curve_theta_deg[-1] > 90.0:
        right.axvline(90.0, color="#c8372d", lw=1)
    right.set_xlim(0, samples.curve_theta_deg[-1])
    right.set_ylim(0, limit)
    right.set_xlabel("ray angle from the optical axis θ (deg)")
    right.set_ylabel("image radius from (cx, cy) (px)")
    right.set_title(f"lens mapping; references at the paraxial f = {samples.focal_px:.1f} px",
                    fontsize=9)
    right.grid(alpha=0.3)
    right.legend(frameon=False, fontsize=7)
    return _png(fig)
