"""Capture guidance of a calibration (rig.capture_guidance) as the front ends show it:
`rigcal session status` prints it, the report's uncertainty section tables it."""
from __future__ import annotations

import math
from typing import Callable

from rigcal.calib.camera import CameraRig
from rigcal.rig.calibrate import RigCalibration, RigOptions
from rigcal.rig.capture_guidance import (Guidance, GuidanceOptions, capture_guidance,
                                         describe, observed_fields_deg, region_name,
                                         rig_state_information)
from rigcal.rig.crossval import median_range
from rigcal.rig.observations import RigObservations
from rigcal.targets.specs.base import TargetSpec

#: Candidate poses listed, best first.
TOP = 5


def calibration_guidance(data: RigObservations, calibration: RigCalibration,
                         spec: TargetSpec, options: RigOptions, *,
                         guidance: GuidanceOptions = GuidanceOptions(),
                         say: Callable[[str], None] = lambda message: None) -> Guidance:
    """The Guidance of an LM / SLM `calibration` of `data` solved with `options`, scored
    at the median target distance and at infinity (the report's ranges)."""
    information = rig_state_information(data, calibration, options)
    distance = median_range(data, calibration)
    say(f"capture guidance: ranking board poses ({guidance.regions}x{guidance.regions} "
        f"regions x {len(guidance.distances)} distances x 5 tilts per camera)...")
    return capture_guidance(information, calibration.rig, spec,
                            ranges=(distance, math.inf), median_distance_m=distance,
                            options=guidance,
                            fields_deg=observed_fields_deg(data, calibration.rig))


def _where(range_m: float, unit: str) -> str:
    return "infinity" if math.isinf(range_m) else f"{range_m:.3g} {unit}"


def worst_rows(guidance: Guidance, rig: CameraRig, unit: str) -> list[tuple[str, str, str, str]]:
    """(camera, range, worst region, std px) per camera and range."""
    return [(rig.cameras[w.camera].name, _where(w.range_m, unit),
             region_name(w.region, guidance.options.regions), f"{w.std_px:.3f}")
            for w in guidance.worst_regions]


def next_view_rows(guidance: Guidance, rig: CameraRig, unit: str, top: int = TOP
                   ) -> list[tuple[str, str, str, str]]:
    """(rank, pose, predicted worst px, change) of the `top` best candidates."""
    rows = []
    for k, ranked in enumerate(guidance.ranked[:top]):
        change = ranked.score_px / guidance.current_px - 1
        rows.append((str(k + 1), describe(ranked.view, rig, regions=guidance.options.regions,
                                          unit=unit),
                     f"{ranked.score_px:.3f}", f"{change:+.0%}"))
    return rows


def guidance_lines(guidance: Guidance, rig: CameraRig, unit: str, top: int = TOP) -> list[str]:
    """The text `rigcal session status` prints."""
    metric = "worst" if guidance.options.metric == "worst" else "mean"
    ranges = " and ".join(_where(r, unit) for r in guidance.ranges)
    lines = [f"capture guidance (projection uncertainty, worst-direction 1 sigma, px; "
             f"{metric} over the imagers at {ranges}): now {guidance.current_px:.3f} px",
             "  worst region per camera and range:"]
    limited = [(rig.cameras[c].name, f) for c, f in enumerate(guidance.fields_deg or ())
               if f is not None]
    if limited:
        lines.insert(1, "  wide-angle lenses: only the field their views covered, "
                     + ", ".join(f"{name} {field:.0f} deg" for name, field in limited))
    lines += [f"    {c} at {r}: {region} {std} px" for c, r, region, std in
              worst_rows(guidance, rig, unit)]
    lines.append(f"  next view, best first (predicted {metric} once added, first order):")
    lines += [f"    {k}. {pose}: {score} px ({change})" for k, pose, score, change in
              next_view_rows(guidance, rig, unit, top)]
    return lines
