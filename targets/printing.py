"""Printable targets with exact physical dimensions: SVG (and PDF via matplotlib).

The page holds every surface of the spec side by side (CamCal's two faces: left face
first), 1:1 in millimetres: the SVG's width/height carry "mm" units and its viewBox
is in mm, so a printer at 100 % scale reproduces the spec. Marks are the spec's own
vector shapes (Surface.circles / Surface.rects), the same marks the renderer draws.
"""
from __future__ import annotations

import dataclasses
import io
from pathlib import Path

import numpy as np

from rigcal.errors import InputError
from rigcal.fileio import atomic_write_bytes
from rigcal.targets.specs.base import SQUARE_UNIT, Surface, TargetSpec, surfaces_of

MM_PER_M = 1000.0
GAP_MM = 10.0          # between surfaces on one page


@dataclasses.dataclass(frozen=True)
class PageLayout:
    """Page size (width_mm, height_mm) and each surface's offset (x_mm, y_mm) on it."""

    width_mm: float
    height_mm: float
    offsets_mm: tuple[tuple[float, float], ...]


def _flips_v(spec: TargetSpec, surface: Surface) -> bool:
    """True when the surface's v axis points up the page (Kalibr's AprilGrid)."""
    return float(spec.page_down() @ surface.axis_v) < 0


def layout(spec: TargetSpec) -> PageLayout:
    """Surfaces side by side, left to right, top-aligned.  InputError for a spec whose
    lengths are in squares (its physical size is unknown: nothing to print 1:1)."""
    if spec.length_unit == SQUARE_UNIT:
        raise InputError(f"{spec.name}'s lengths are in squares (its file gives no unit, e.g. "
                         "BoofCV's calibration_target.yaml): a 1:1 print needs them in m or mm; "
                         "write a rigcal spec with `units: mm`", source="spec")
    surfaces = surfaces_of(spec)
    offsets, x = [], 0.0
    for s in surfaces:
        offsets.append((x, 0.0))
        x += s.size[0] * MM_PER_M + GAP_MM
    return PageLayout(x - GAP_MM, max(s.size[1] for s in surfaces) * MM_PER_M, tuple(offsets))


def _shapes_mm(spec: TargetSpec, surface: Surface, offset) -> tuple[np.ndarray, np.ndarray]:
    """(circles (K, 3) cx, cy, r; rects (K, 4) x, y, w, h) in page mm, y down."""
    circles = surface.circles * MM_PER_M
    rects = surface.rects * MM_PER_M
    height = surface.size[1] * MM_PER_M
    if _flips_v(spec, surface):
        circles = circles.copy()
        rects = rects.copy()
        circles[:, 1] = height - circles[:, 1]
        rects[:, 1] = height - rects[:, 1] - rects[:, 3]
    circles[:, :2] += offset
    rects[:, :2] += offset
    return circles, rects


def svg_text(spec: TargetSpec) -> str:
    """The SVG document of `spec` at 1:1 scale (mm)."""
    page = layout(spec)
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" version="1.1" '
           f'width="{page.width_mm:.4f}mm" height="{page.height_mm:.4f}mm" '
           f'viewBox="0 0 {page.width_mm:.4f} {page.height_mm:.4f}">',
           f"<title>{spec.name} ({spec.kind}), 1:1 scale in mm; print at 100 %</title>"]
    for surface, offset in zip(surfaces_of(spec), page.offsets_mm):
        w, h = surface.size[0] * MM_PER_M, surface.size[1] * MM_PER_M
        out.append(f'<rect x="{offset[0]:.4f}" y="{offset[1]:.4f}" width="{w:.4f}" '
                   f'height="{h:.4f}" fill="white" stroke="none"/>')
        circles, rects = _shapes_mm(spec, surface, offset)
        out.append('<g fill="black" stroke="none">')
        out.extend(f'<circle cx="{cx:.4f}" cy="{cy:.4f}" r="{r:.4f}"/>' for cx, cy, r in circles)
        out.extend(f'<rect x="{x:.4f}" y="{y:.4f}" width="{rw:.4f}" height="{rh:.4f}"/>'
                   for x, y, rw, rh in rects)
        out.append("</g>")
    out.append("</svg>")
    return "\n".join(out) + "\n"


def pdf_bytes(spec: TargetSpec) -> bytes:
    """A one-page PDF of `spec` at 1:1 scale (matplotlib's PDF backend)."""
    from matplotlib.backends.backend_pdf import FigureCanvasPdf
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle, Rectangle
    page = layout(spec)
    figure = Figure(figsize=(page.width_mm / 25.4, page.height_mm / 25.4))
    FigureCanvasPdf(figure)
    axes = figure.add_axes([0, 0, 1, 1])
    axes.set_xlim(0, page.width_mm)
    axes.set_ylim(page.height_mm, 0)
    axes.set_axis_off()
    for surface, offset in zip(surfaces_of(spec), page.offsets_mm):
        circles, rects = _shapes_mm(spec, surface, offset)
        for cx, cy, r in circles:
            axes.add_patch(Circle((cx, cy), r, facecolor="black", edgecolor="none"))
        for x, y, w, h in rects:
            axes.add_patch(Rectangle((x, y), w, h, facecolor="black", edgecolor="none",
                                     antialiased=False))
    buffer = io.BytesIO()
    figure.savefig(buffer, format="pdf")
    return buffer.getvalue()


WRITERS = {".svg": lambda spec: svg_text(spec).encode("utf-8"), ".pdf": pdf_bytes}


def write_printable(spec: TargetSpec, path: str | Path) -> Path:
    """Writes `spec` as .svg or .pdf (by the suffix), atomically."""
    path = Path(path)
    writer = WRITERS.get(path.suffix.lower())
    if writer is None:
        raise InputError(f"output must end in {' or '.join(WRITERS)}", source=str(path))
    atomic_write_bytes(path, writer(spec))
    return path
