"""Detection on rendered fisheye sessions (`rigcal render --preset fisheye_stereo`): how many
of the truth's visible points each image's detector finds, their error against the exact
corners, and the time per image.

    .venv/bin/rigcal render --preset fisheye_stereo -o /tmp/fisheye
    .venv/bin/python -m bench.fisheye_renders /tmp/fisheye
    .venv/bin/rigcal render --preset fisheye_stereo --target charuco_7x5 -o /tmp/fisheye_ch
    .venv/bin/python -m bench.fisheye_renders /tmp/fisheye_ch

and the calibration of the detections (`rigcal detect` per camera, `rigcal rig --models
kannala_brandt`) against the render's truth:

    .venv/bin/python -m bench.fisheye_renders /tmp/fisheye --rig /tmp/fisheye/rig/rig.json

A point counts as expected when the truth has it visible and, for an AprilGrid, every corner
of its tag is visible (a fully visible tag); "wrong" are detected points more than WRONG_PX
from their exact image (the truth's visibility, which wants a board within 80 degrees of
facing the camera, is stricter than the detectors: they also find, exactly, corners it
calls hidden).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from rigcal.calib.camera import read_rig
from rigcal.calib.models import project
from rigcal.rig.synthetic import CameraTruth
from rigcal.targets.detections import detector_for
from rigcal.targets.images import read_image
from rigcal.targets.specs.loader import load_spec

WRONG_PX = 3.0


@dataclasses.dataclass
class DetectionTally:
    """Sums over a session's images: expected and found points, errors (px), times (s)."""

    expected: int = 0
    found_expected: int = 0
    found: int = 0
    wrong: int = 0
    errors: list = dataclasses.field(default_factory=list)
    seconds: list = dataclasses.field(default_factory=list)
    raw_seconds: list = dataclasses.field(default_factory=list)   # AprilGrid only

    def row(self, name: str) -> str:
        e = np.concatenate(self.errors) if self.errors else np.zeros(0)
        rate = self.found_expected / max(self.expected, 1)
        ratio = (f"{np.sum(self.seconds) / np.sum(self.raw_seconds):.2f}"
                 if self.raw_seconds else "–")
        return (f"| {name} | {len(self.seconds)} | {self.found_expected}/{self.expected} "
                f"({100 * rate:.1f} %) | {self.wrong} | {np.sqrt(np.mean(e ** 2)):.3f} | "
                f"{np.max(e):.3f} | {1e3 * np.median(self.seconds):.0f} | "
                f"{1e3 * np.max(self.seconds):.0f} | {ratio} |")


def _raw_libapriltag_seconds(image: np.ndarray, spec) -> float:
    """Raw libapriltag's time (s) on `image`: one pass at its defaults, one thread, the
    spec's family and border (what "x raw" divides by; its tags are not used)."""
    from rigcal.targets import _apriltag
    options = _apriltag.DetectorOptions()
    options.nthreads = 1
    detector = _apriltag.Detector("tag36h11", spec.borderBits, options)   # the one family
    start = time.perf_counter()
    detector.detect(image)
    return time.perf_counter() - start


def expected_points(spec, visible: np.ndarray) -> np.ndarray:
    """(N,) bool: visible points that a detector should find (AprilGrid: whole tags)."""
    if spec.kind == "aprilgrid":
        return np.repeat(visible.reshape(-1, 4).all(axis=1), 4)
    return visible


def tally_session(session: Path) -> DetectionTally:
    """Detects the target in every image of a rendered session and compares with truth.json."""
    truth = json.loads((session / "truth.json").read_text())
    spec = load_spec(session / "target.yaml")
    entry = detector_for(spec)
    tally = DetectionTally()
    for view in truth["views"]:
        image = read_image(session / f"images/cam{view['camera']}/pos{view['position']:03d}.png")
        start = time.perf_counter()
        found = entry.detect(image, spec)
        tally.seconds.append(time.perf_counter() - start)
        if spec.kind == "aprilgrid":
            tally.raw_seconds.append(_raw_libapriltag_seconds(image, spec))
        pixels = np.array([[np.nan if v is None else v for v in p] for p in view["pixels"]])
        visible = np.asarray(view["visible"])
        index = {int(i): k for k, i in enumerate(view["point_ids"])}
        rows = np.array([index[int(i)] for i in found.ids], int)
        expected = expected_points(spec, visible)
        errors = np.linalg.norm(found.pixels - pixels[rows], axis=1) if len(rows) else np.zeros(0)
        good = errors <= WRONG_PX
        tally.expected += int(expected.sum())
        tally.found_expected += int(expected[rows[good]].sum())
        tally.found += len(rows)
        tally.wrong += int((~good).sum())
        tally.errors.append(errors[good])
    return tally


def circle_rays(camera: CameraTruth, *, step_px: float = 4.0) -> np.ndarray:
    """(R, 3) rays of a grid of pixels (step_px apart) inside the camera's image circle."""
    width, height = camera.image_size
    xs, ys = np.meshgrid(np.arange(0, width, step_px), np.arange(0, height, step_px))
    rays = camera.unproject(np.stack([xs.ravel(), ys.ravel()], axis=-1).astype(float))
    return rays[np.all(np.isfinite(rays), axis=-1)]


def truth_camera(document: dict) -> CameraTruth:
    """A truth.json camera entry as CameraTruth."""
    pose = document["cam_from_rig"]
    return CameraTruth(document["name"], document["model"], np.array(document["params"]),
                       tuple(document["image_size"]), np.array(pose["R"]), np.array(pose["t"]),
                       document.get("fov_deg"))


class CameraError(NamedTuple):
    """One calibrated camera against the truth: name, fx and (cx, cy) errors (px), the
    projection difference (R,) px over the image circle's rays, the baseline (m) and its
    error (m; 0 for camera 0)."""

    name: str
    fx_error: float
    centre_error: np.ndarray
    difference: np.ndarray
    baseline: float
    baseline_error: float


def camera_errors(session: Path, rig_path: Path) -> list[CameraError]:
    """Each camera of the rig at rig_path against the session's truth.json (the same
    camera-frame rays projected through both)."""
    truth = json.loads((session / "truth.json").read_text())
    rig = read_rig(rig_path)
    errors = []
    for document, camera in zip(truth["cameras"], rig.cameras):
        cam = truth_camera(document)
        rays = circle_rays(cam)
        diff = np.linalg.norm(project(rays, camera.model, camera.params) - cam.project(rays),
                              axis=-1)
        baseline = float(np.linalg.norm(camera.cam_from_rig.t))
        errors.append(CameraError(cam.name, camera.params[0] - cam.params[0],
                                  camera.params[2:4] - cam.params[2:4], diff, baseline,
                                  baseline - float(np.linalg.norm(cam.t_cam_from_rig))))
    return errors


def rig_against_truth(session: Path, rig_path: Path) -> str:
    """Markdown table of camera_errors."""
    rows = ["| camera | fx error px | cx, cy error px | projection diff RMS / worst px "
            "(image circle) | baseline mm (error) |", "|---|---|---|---|---|"]
    for e in camera_errors(session, rig_path):
        rows.append(f"| {e.name} | {e.fx_error:+.3f} | {e.centre_error[0]:+.3f}, "
                    f"{e.centre_error[1]:+.3f} | {np.sqrt(np.mean(e.difference ** 2)):.3f} / "
                    f"{e.difference.max():.3f} | {1e3 * e.baseline:.2f} "
                    f"({1e3 * e.baseline_error:+.2f}) |")
    return "\n".join(rows)


HEADER = ("| session | images | expected points found | wrong | RMS px | worst px | "
          "median ms | worst ms | time × raw libapriltag |\n|---|---|---|---|---|---|---|---|---|")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sessions", nargs="+", type=Path)
    parser.add_argument("--rig", type=Path, default=None,
                        help="a rig.json calibrated from the (one) session's detections")
    args = parser.parse_args(argv)
    if args.rig is not None:
        print(rig_against_truth(args.sessions[0], args.rig))
        return
    print(HEADER)
    for session in args.sessions:
        print(tally_session(session).row(session.name))


if __name__ == "__main__":
    main()
