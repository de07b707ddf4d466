"""Accuracy and LMedS throughput of the stratified pipeline (seed 000), as markdown.

    .venv/bin/python -m bench.stratified          # all
    .venv/bin/python -m bench.stratified synthetic
    .venv/bin/python -m bench.stratified outliers

Synthetic: urban scenes (recon/stratified/synthetic.py) with truth; for each infinity method,
angles between reconstructed lines of orthogonal directions (|angle - 90|) and
of one direction, the 3-D RMS after similarity alignment (relative to the scene
radius), the reprojection RMS before/after the projective bundle adjustment,
outliers found vs injected, and the LMedS throughput (5-point bases scored per
second).  VGG Model House (../shared/data): the same on real corners and
segments, the Euclidean frame from anchors (its orthogonal pairs do not fix the
axis scales, see test_stratified_real), against VGG's reference points; its own
reference lines' angles for comparison.
"""
from __future__ import annotations

import dataclasses

import sys
from pathlib import Path
from typing import NamedTuple

import numpy as np

from bench import SHARED_DATA
from bench.timing import clock, since
from rigcal.calib.absolute_orientation import absolute_orientation
from rigcal.recon.stratified import (evaluate, observations, pipeline, synthetic, uncertainty,
                                     upgrade, vgg_house)
from rigcal.recon.stratified import geometry as geo
from rigcal.recon.stratified import projective as pj
from rigcal.recon.table import read_array

def _row(name, accuracy, result, seconds, extra="") -> str:
    r = result.projective.refinement
    bases = sum(b.draws for b in result.projective.blocks)
    lmeds_seconds = sum(b.seconds for b in result.projective.blocks)
    return (f"| {name} | {np.median(accuracy.orthogonal_error_deg):.2f} / "
            f"{np.max(accuracy.orthogonal_error_deg):.2f} | "
            f"{np.median(accuracy.parallel_error_deg):.2f} / "
            f"{np.max(accuracy.parallel_error_deg):.2f} | "
            f"{100 * accuracy.point_rms_relative:.2f} | {r.rms_before_px:.2f} -> "
            f"{r.rms_after_px:.3f} | {extra} | "
            f"{' + '.join(str(b.draws_eq6) for b in result.projective.blocks)} | "
            f"{bases / max(lmeds_seconds, 1e-9):.0f} | {seconds:.1f} |")


_HEADER = ("| case | orthogonal err deg (median / max) | parallel deg (median / max) | "
           "3-D RMS % radius | reprojection px (before -> after BA) | outliers | "
           "eq. 6 draws per block | LMedS bases/s | total s |\n"
           "|---|---|---|---|---|---|---|---|---|")


def _outliers_found(scene, result) -> str:
    """The wrong observations left out, the clean ones lost, the tracks dropped."""
    used = result.projective.used(scene.pixels)
    wrong = scene.outlier_observations
    clean = np.isfinite(scene.pixels[..., 0]) & ~wrong
    return (f"{int(np.sum(wrong & ~used))}/{int(wrong.sum())} observations found, "
            f"{int(np.sum(clean & ~used))} clean lost, "
            f"{int(np.sum(~result.projective.inliers))} tracks dropped")


def bench_synthetic(*, seeds: int = 3, views: int = 8, max_draws: int = 500) -> str:
    """Urban scenes, 0.5 px point noise, 0.3 px segment noise, 10 % outlier tracks."""
    rows = [_HEADER]
    options = pj.ProjectiveOptions(max_draws=max_draws)
    for seed in range(seeds):
        scene = synthetic.urban_scene(synthetic.SceneOptions(views=views, seed=seed))
        lines = upgrade.ImageLines(*scene.lines)
        for method in pipeline.INFINITY_METHODS:
            start = clock()
            result = pipeline.stratify(scene.pixels, pipeline.SceneConstraints(
                lines, scene.line_direction, scene.orthogonal, infinity_method=method),
                options=options)
            seconds = since(start).wall
            accuracy = evaluate.accuracy(result, lines, scene.line_direction, scene.orthogonal,
                                         scene.points)
            extra = _outliers_found(scene, result)
            rows.append(_row(f"seed {seed}, {method}", accuracy, result, seconds, extra))
    return (f"### Stratified reconstruction, synthetic urban scenes ({views} views, "
            f"max {max_draws} LMedS draws)\n\n" + "\n".join(rows) + "\n")


class OutlierCase(NamedTuple):
    """One seed of bench_outliers: wrong (injected wrong observations), flagged (of
    them, left out), clean_flagged (clean observations left out), reconstructed
    (points), points, median_error / clean_median_error (3-D, relative to the scene
    radius, with wrong observations and on the outlier-free twin), orthogonal_deg
    (median), seconds (both runs)."""

    wrong: int
    flagged: int
    clean_flagged: int
    reconstructed: int
    points: int
    median_error: float
    clean_median_error: float
    orthogonal_deg: float
    seconds: float


def outlier_case(seed: int, *, views: int = 6, wrong: float = 0.1,
                 max_draws: int = 500) -> OutlierCase:
    """The urban scene as a new user renders it (two gabled box buildings, `views`
    views, 0.5 px noise, `wrong` of the observations displaced by 8-40 px), and its
    outlier-free twin (synthetic.SceneOptions), through the same pipeline."""
    start = clock()
    results = []
    for fraction in (wrong, 0.0):
        scene = synthetic.urban_scene(synthetic.SceneOptions(
            views=views, seed=seed, outlier_fraction=0.0, wrong_observations=fraction))
        lines = upgrade.ImageLines(*scene.lines)
        result = pipeline.stratify(scene.pixels, pipeline.SceneConstraints(
            lines, scene.line_direction, scene.orthogonal),
            options=pj.ProjectiveOptions(max_draws=max_draws))
        results.append((scene, result, evaluate.accuracy(
            result, lines, scene.line_direction, scene.orthogonal, scene.points)))
    (scene, result, a), (_, _, clean) = results
    used = result.projective.used(scene.pixels)
    seen = np.isfinite(scene.pixels[..., 0])
    w = scene.outlier_observations
    return OutlierCase(int(w.sum()), int(np.sum(w & ~used)), int(np.sum(seen & ~w & ~used)),
                       int(result.projective.inliers.sum()), len(scene.points),
                       a.point_median_relative, clean.point_median_relative,
                       float(np.median(a.orthogonal_error_deg)), since(start).wall)


def bench_outliers(*, seeds: int = 3, views: int = 6, max_draws: int = 500) -> str:
    """Wrong observations, not wrong tracks (outlier_case): each is left out and its
    track kept from its other views (targets: >= 95 % of the points, every wrong
    observation flagged, median 3-D error within 1.5x of the outlier-free twin's)."""
    rows = ["| seed | wrong observations flagged | clean observations flagged | points "
            "reconstructed | median 3-D error % radius (10 % wrong / outlier-free) | ratio | "
            "orthogonal deg (median) | s (both runs) |", "|---|---|---|---|---|---|---|---|"]
    for seed in range(seeds):
        c = outlier_case(seed, views=views, max_draws=max_draws)
        rows.append(f"| {seed} | {c.flagged} / {c.wrong} | {c.clean_flagged} | "
                    f"{c.reconstructed} / {c.points} ({100 * c.reconstructed / c.points:.1f} %)"
                    f" | {100 * c.median_error:.2f} / {100 * c.clean_median_error:.2f} | "
                    f"{c.median_error / c.clean_median_error:.2f} | {c.orthogonal_deg:.2f} | "
                    f"{c.seconds:.1f} |")
    return (f"### Stratified reconstruction, 10 % wrong observations ({views} views, 0.5 px, "
            f"max {max_draws} LMedS draws)\n\n" + "\n".join(rows) + "\n")


def _reference_outliers(house, pixels: np.ndarray) -> np.ndarray:
    """(V, N) the observations VGG's own reconstruction cannot fit: the per-observation
    test of the pipeline (observations.judge) with VGG's reference cameras instead of
    ours.  The 'truly inconsistent' observations the pipeline's should be near."""
    norm = geo.normalization(pixels)
    seen = np.isfinite(pixels[..., 0])
    verdict = observations.judge(norm.to_normalized(house.reference_P), norm.apply(pixels),
                                 norm.scales, seen)
    return seen & ~verdict.inliers


def _house_errors(result, reference, house, pixels) -> str:
    """3-D error (% of the radius, after similarity alignment) over every
    reconstructed track, and over those whose VGG point reprojects within 2 px of
    every observation the pipeline kept (VGG's point of a mismatched track is a
    compromise of its wrong corners: track 140's reprojects 8-12 px off)."""
    used = result.projective.used(pixels)
    vgg = geo.distances(house.reference_P, geo.homogeneous(reference), pixels)
    agrees = np.all(~used | (vgg <= 2.0), axis=0)
    radius = np.sqrt(np.mean(np.sum((reference - reference.mean(0))**2, axis=1)))
    texts = []
    for chosen in (result.projective.inliers, result.projective.inliers & agrees):
        fit = absolute_orientation(reference[chosen], result.euclidean_points[chosen],
                                   with_scale=True)
        texts.append(f"{100 * fit.rms / radius:.2f} ({int(chosen.sum())} tracks)")
    return " / ".join(texts)


def _predicted_errors(result, reference, anchors, pixels) -> str:
    """The first-order 3-D error the observations allow (uncertainty.propagate: image
    noise from the bundle's residuals, the anchors' frame included), RMS % of the radius
    over the reconstructed tracks, and the median NEES of the measured errors against it."""
    inliers = result.projective.inliers
    chosen = anchors[inliers[anchors]]
    spread = uncertainty.propagate(pixels, result.projective,
                                   uncertainty.anchor_frame(reference[chosen]), chosen)
    radius = np.sqrt(np.mean(np.sum((reference - reference.mean(0))**2, axis=1)))
    covariance = spread.points[inliers]
    predicted = np.sqrt(np.nanmean(np.trace(covariance, axis1=1, axis2=2)))
    fit = absolute_orientation(reference[inliers], result.euclidean_points[inliers],
                               with_scale=True)
    nees = [e @ np.linalg.pinv(c) @ e for e, c in zip(fit.residuals, covariance)]
    return (f"{100 * predicted / radius:.2f} % predicted ({spread.sigma_px:.3f} px noise), "
            f"median NEES {np.nanmedian(nees):.2f} (chi2(3) median 2.37)")


def _triangulated(P: np.ndarray, x: np.ndarray, *, iterations: int = 10) -> np.ndarray:
    """(N, 3) points of the observations x (V, N, 2) (NaN: not used) with the pixel
    cameras P (V, 3, 4): linear intersection, then Gauss-Newton on the reprojection
    error (the points are independent given the cameras)."""
    seen = np.isfinite(x[..., 0])
    X = upgrade.to_inhomogeneous(geo.intersect_rays(P, x))
    for _ in range(iterations):
        h = np.einsum("vij,nj->vni", P, geo.homogeneous(X))
        projected = h[..., :2] / h[..., 2:]
        r = np.where(seen[..., None], projected - x, 0.0)
        J = (P[:, None, :2, :3] - projected[..., None] * P[:, None, 2:3, :3]) / h[..., 2:, None]
        J = np.where(seen[..., None, None], J, 0.0)                       # (V, N, 2, 3)
        X = X - np.linalg.solve(np.einsum("vnai,vnaj->nij", J, J),
                                np.einsum("vnai,vna->ni", J, r)[..., None])[..., 0]
    return X


def _vgg_cameras_errors(result, reference, house, pixels) -> str:
    """What the observations determine: the same tracks triangulated with VGG's own
    cameras, from all their observations and from those the pipeline kept, 3-D RMS
    against VGG's points (% radius); then ours and VGG's on the tracks that kept every
    observation (ours aligned by a similarity on those, and in the best 4x4 frame), and
    how well each camera set fits the kept observations."""
    chosen = result.projective.inliers
    seen = np.isfinite(pixels[..., 0])
    used = result.projective.used(pixels)
    radius = np.sqrt(np.mean(np.sum((reference - reference.mean(0))**2, axis=1)))

    def rms(points, tracks):
        return 100 * np.sqrt(np.mean(np.sum((points[tracks] - reference[tracks])**2, 1))) / radius

    every = _triangulated(house.reference_P, pixels)
    kept = _triangulated(house.reference_P, np.where(used[..., None], pixels, np.nan))
    whole = chosen & ~np.any(seen & ~used, axis=0)
    ours = absolute_orientation(reference[whole], result.euclidean_points[whole],
                                with_scale=True)
    moved = np.linalg.norm(kept[chosen] - every[chosen], axis=1) / radius
    # Our projective structure in the best 4x4 frame of those tracks (a DLT on all of
    # them, not 13 anchors), and both camera sets' fit to the kept observations.
    H = upgrade.euclidean_from_anchors(result.projective.points[whole], reference[whole])
    best = upgrade.to_inhomogeneous((H @ result.projective.points.T).T)
    x = np.where(used[..., None], pixels, np.nan)
    fitted = used & chosen[None]
    vgg_px = geo.distances(house.reference_P, geo.homogeneous(kept), x)[fitted]
    ours_px = geo.distances(result.projective.P, np.nan_to_num(result.projective.points),
                            x)[fitted]
    return (f"with VGG's cameras from all observations {rms(every, chosen):.2f}, from the "
            f"kept ones {rms(kept, chosen):.2f} % radius (a point moved by "
            f"{100 * np.max(moved):.1f} % at most); on the {int(whole.sum())} tracks "
            f"that kept every observation, VGG's cameras {rms(kept, whole):.2f}, ours "
            f"{100 * ours.rms / radius:.2f} (in the best 4x4 frame of those tracks "
            f"{rms(best, whole):.2f} % radius), while ours fit the kept observations at "
            f"{np.sqrt(np.mean(ours_px**2)):.3f} px RMS and VGG's cameras at "
            f"{np.sqrt(np.mean(vgg_px**2)):.3f} px")


def bench_house(*, max_draws: int = 2000) -> str:
    """VGG Model House, all 10 views, Euclidean frame from 13 anchors; outliers per
    observation against those of VGG's own cameras (_reference_outliers)."""
    if not (SHARED_DATA / "vgg-model-house-geometry").is_dir():
        return "### VGG Model House\n\n(skipped: ../shared/data absent)\n"
    house = vgg_house.load_house(SHARED_DATA)
    keep = np.sum(np.isfinite(house.pixels[..., 0]), axis=0) >= 2
    pixels, reference = house.pixels[:, keep], house.reference_points[keep]
    anchors = np.arange(0, len(reference), len(reference) // 12)
    start = clock()
    result = pipeline.stratify(pixels, pipeline.SceneConstraints(
        house.lines, house.line_direction, house.orthogonal, anchor_tracks=anchors,
        anchor_xyz=reference[anchors]),
        options=pj.ProjectiveOptions(max_draws=max_draws, min_block_tracks=30))
    seconds = since(start).wall
    accuracy = evaluate.accuracy(result, house.lines, house.line_direction, house.orthogonal,
                                 reference, pixels=pixels)
    segments = read_array(SHARED_DATA / "vgg-model-house-geometry/3D/house.l3d",
                          ["X0", "Y0", "Z0", "X1", "Y1", "Z1"], header=False, what="3-D lines")
    directions = segments[:, 3:] - segments[:, :3]
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    ortho, parallel = evaluate.line_angles(directions, house.line_direction,
                                           np.ones(len(directions), bool), house.orthogonal)
    flagged = np.isfinite(pixels[..., 0]) & ~result.projective.used(pixels)
    truth = _reference_outliers(house, pixels)
    outliers = (f"{int((~result.projective.inliers).sum())} of {int(keep.sum())} tracks "
                f"dropped; {int(flagged.sum())} of {int(np.isfinite(pixels[..., 0]).sum())} "
                f"observations ({int(np.sum(flagged & truth))} of VGG's cameras' "
                f"{int(truth.sum())})")
    rows = [_HEADER, _row("VGG house, anchors", accuracy, result, seconds, outliers),
            f"| VGG's reference lines | {np.median(ortho):.2f} / {np.max(ortho):.2f} | "
            f"{np.median(parallel):.2f} / {np.max(parallel):.2f} | 0 | - | - | - | - | - |"]
    blocks = ", ".join(f"{b.views[0]}..{b.views[-1]}" for b in result.projective.blocks)
    return (f"### Stratified reconstruction, VGG Model House (10 views, blocks {blocks}, "
            f"max {max_draws} LMedS draws)\n\n" + "\n".join(rows) + "\n\n"
            f"3-D RMS % radius, all reconstructed tracks / those whose VGG point agrees "
            f"with their kept observations (2 px): {_house_errors(result, reference, house, pixels)}; "
            f"median {100 * accuracy.point_median_relative:.2f}; against "
            f"{_predicted_errors(result, reference, anchors, pixels)}. The same tracks "
            f"triangulated {_vgg_cameras_errors(result, reference, house, pixels)}.\n")


def _route_run(scene, lines, route: str, max_draws: int):
    options = pj.ProjectiveOptions(max_draws=max_draws, basis_cameras=route)
    start = clock()
    result = pipeline.stratify(scene.pixels, pipeline.SceneConstraints(
        lines, scene.line_direction, scene.orthogonal), options=options)
    return (result, *since(start))


def bench_eq3(*, seeds: int = 3, views: int = 8, max_draws: int = 500,
              noises: tuple = (0.5, 1.0)) -> str:
    """Eq. 3 as written vs the former pair-cameras route, same scenes and draws
    (interleaved): LMedS median r^2, reprojection after BA, 3-D error, throughput."""
    rows = ["| noise px | seed | route | LMedS median r^2 px^2 (per block) | "
            "reprojection px (before -> after BA) | 3-D RMS % radius | orthogonal deg "
            "(median) | outliers | LMedS bases/s | wall s | CPU s |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    for noise in noises:
        for seed in range(seeds):
            scene = synthetic.urban_scene(synthetic.SceneOptions(views=views, seed=seed,
                                                                 pixel_sigma=noise))
            lines = upgrade.ImageLines(*scene.lines)
            for route in pj.BASIS_CAMERAS:
                result, seconds, cpu = _route_run(scene, lines, route, max_draws)
                a = evaluate.accuracy(result, lines, scene.line_direction, scene.orthogonal,
                                      scene.points)
                blocks = result.projective.blocks
                r = result.projective.refinement
                rate = sum(b.draws for b in blocks) / max(sum(b.seconds for b in blocks), 1e-9)
                rows.append(
                    f"| {noise} | {seed} | {route} | "
                    f"{' / '.join(f'{b.median_r2:.2f}' for b in blocks)} | "
                    f"{r.rms_before_px:.2f} -> {r.rms_after_px:.3f} | "
                    f"{100 * a.point_rms_relative:.2f} | "
                    f"{np.median(a.orthogonal_error_deg):.2f} | "
                    f"{_outliers_found(scene, result)} | {rate:.0f} | {seconds:.1f} | "
                    f"{cpu:.1f} |")
    return (f"### Eq. 3 as written vs the pair-cameras route ({views} views, {max_draws} "
            f"LMedS draws, 10 % outlier tracks)\n\n" + "\n".join(rows) + "\n")


def _fountain_row(pixels, truth, min_block_tracks: int, max_draws: int) -> str:
    """One block size of bench_fountain: a markdown row, or the refusal's message."""
    from rigcal.errors import InputError
    from rigcal.recon.stratified import fountain
    start = clock()
    try:
        structure = pj.projective_structure(pixels, options=pj.ProjectiveOptions(
            max_draws=max_draws, min_block_tracks=min_block_tracks, max_iterations=100,
            refine_blocks=True, glue="whitened-points"))
    except InputError as error:
        return f"| {min_block_tracks} | refused: {error} | - | - | - | - | - | - | - |"
    known_K = fountain.upgrade_with_known_K(structure.P, truth.K)
    H = fountain.oriented(known_K.H, structure.P, np.nan_to_num(structure.points),
                          structure.used(pixels))
    errors = fountain.camera_errors(
        fountain.poses(structure.P @ np.linalg.inv(H), truth.K), truth)
    seconds, cpu = since(start)
    rms = float(np.sqrt(np.mean(errors.centre_error_m**2)))
    blocks = ", ".join(f"{b.views[0]}..{b.views[-1]}" for b in structure.blocks)
    r = structure.refinement
    left_out = int(np.sum(np.isfinite(pixels[..., 0]) & ~structure.used(pixels)))
    return (f"| {min_block_tracks} | {blocks} | {int(structure.inliers.sum())} / {left_out} | "
            f"{r.rms_before_px:.2f} -> {r.rms_after_px:.3f} | {known_K.rms_linear:.3f} -> "
            f"{known_K.rms_refined:.3f} | {rms:.4f} / {np.max(errors.centre_error_m):.3f} | "
            f"{np.median(errors.rotation_error_deg):.2f} / "
            f"{np.max(errors.rotation_error_deg):.2f} | {seconds:.1f} | {cpu:.1f} |")


def bench_fountain(*, scale: float = 0.25, max_draws: int = 300,
                   block_sizes: tuple = (30, 100, 300)) -> str:
    """Strecha fountain-P11: SIFT tracks at `scale`, projective structure + bundle
    adjustment for each min_block_tracks of block_sizes (more tracks per block, more
    blocks to glue; or refused), Euclidean upgrade from the known K, camera centres
    and rotations against the ground truth after a similarity alignment."""
    from rigcal.recon.stratified import fountain
    if not (SHARED_DATA / fountain.FOLDER).is_dir():
        return "### Strecha fountain-P11\n\n(skipped: ../shared/data absent)\n"
    truth = fountain.load_ground_truth(SHARED_DATA)
    start = clock()
    pixels = fountain.fountain_tracks(SHARED_DATA, fountain.TrackOptions(scale=scale))
    tracks_s = since(start).wall
    rows = [_fountain_row(pixels, truth, size, max_draws) for size in block_sizes]
    return (f"### Strecha fountain-P11 (11 views, SIFT at {scale}x: {pixels.shape[1]} tracks "
            f"seen >= 2 times, {tracks_s:.1f} s)\n\n"
            "| min block tracks | blocks | tracks kept / observations left out | "
            "reprojection px (before -> after BA) | known-K residual (linear -> refined) | "
            "centre RMS / max m | rotation error deg (median / max) | wall s | CPU s |\n"
            "|---|---|---|---|---|---|---|---|---|\n" + "\n".join(rows) + "\n")


def _known_K_directions(measured, K: np.ndarray) -> str:
    """The directions found, seen in the known-K Euclidean frame of the same projective
    structure (fountain.upgrade_with_known_K): each one's distance from the plane at
    infinity (self_calibration.direction_offsets: |W| / |XYZ| in the frame of unit RMS
    scene radius, the inverse distance of the finite point it stands for), and the
    angles between the three nearest the plane."""
    from rigcal.recon.stratified import fountain, self_calibration, vanishing
    structure = measured.structure
    points = np.nan_to_num(structure.points)
    known = fountain.upgrade_with_known_K(structure.P, K)
    H = fountain.oriented(known.H, structure.P, points, structure.used(measured.pixels))
    V = []
    for k in range(len(measured.direction_labels)):
        members = measured.line_direction == k
        start, _ = geo.null_vector(np.einsum("si,sij->sj", upgrade.homogeneous_lines(
            measured.lines.segments[members]), structure.P[measured.lines.view[members]]))
        V.append(vanishing.geometric_fit(structure.P, measured.lines.view[members],
                                         measured.lines.segments[members], start))
    H = self_calibration.unit_scene(H, points[structure.inliers]) @ H
    E = (H @ np.array(V).T).T
    off = self_calibration.direction_offsets(H, np.array(V))
    nearest = np.argsort(off)[:3]
    unit = geo.unit_rows(E[nearest, :3])
    angles = np.degrees(np.arccos(np.clip(np.abs(unit @ unit.T), 0, 1)))
    labels = [measured.direction_labels[k] for k in nearest]
    return ("off the known-K plane at infinity (scene radii): "
            + ", ".join(f"{d} {o:.3f}" for d, o in zip(measured.direction_labels, off))
            + f"; nearest three {', '.join(labels)}: angles {angles[0, 1]:.1f}, "
            f"{angles[0, 2]:.1f}, {angles[1, 2]:.1f} deg")


def _known_plane_centres(measured, K: np.ndarray, truth_centres: np.ndarray) -> str:
    """Camera centre RMS / max (m, after similarity) with the known-K frame's plane at
    infinity and the square-pixel absolute conic (manhattan.py): what the folder route
    would reach with an exact plane at infinity."""
    from rigcal.recon.stratified import fountain, manhattan
    structure = measured.structure
    known = fountain.upgrade_with_known_K(structure.P, K)
    H = fountain.oriented(known.H, structure.P, np.nan_to_num(structure.points),
                          structure.used(measured.pixels))
    plane = geo.unit_rows(H.T @ np.array([0.0, 0.0, 0.0, 1.0]))
    H_affine = np.vstack([np.linalg.svd(plane[None])[2][1:], plane])  # plane -> W = 0
    fit = manhattan.euclidean_from_square_pixels(
        structure.P @ np.linalg.inv(H_affine), geo.normalization(measured.pixels).matrices,
        H_affine, np.eye(3), np.zeros((0, 2), int))
    cameras = structure.P @ np.linalg.inv(fit.H)
    centres = np.array([-np.linalg.solve(c[:, :3], c[:, 3]) for c in cameras])
    errors = np.linalg.norm(absolute_orientation(truth_centres, centres,
                                                 with_scale=True).residuals, axis=1)
    return f"{np.sqrt(np.mean(errors**2)):.4f} / {np.max(errors):.4f}"


def _images_row(name: str, folder, truth_centres=None, K=None) -> str:
    """`rigcal stratify FOLDER`'s route (app.pipeline.stratify_images) on one folder:
    the directions found, the triple, and the camera centres after similarity
    alignment, or the refusal."""
    from rigcal.app.pipeline import stratify_images as si
    from rigcal.errors import InputError
    from rigcal.recon.stratified import fountain
    start = clock()
    try:
        measured = si.measure(folder)
    except InputError as error:
        return f"| {name} | - | - | refused: {error} | - | {since(start).wall:.0f} |"
    counts = ", ".join(str(int(np.sum(measured.line_direction == k)))
                       for k in range(len(measured.direction_labels)))
    if K is not None:
        counts += f" ({_known_K_directions(measured, K)})"
    constraints = pipeline.SceneConstraints(measured.lines, measured.line_direction,
                                            cameras="square-pixels")
    try:
        result, used, pairs = si.reconstruct(measured, constraints)
        linear, _, _ = si.reconstruct(measured, dataclasses.replace(constraints,
                                                                    self_calibrate=False))
    except InputError as error:
        return (f"| {name} | {measured.pixels.shape[1]} | {counts} | refused: {error} | - | "
                f"{since(start).wall:.0f} |")
    text = "-"
    if truth_centres is not None:
        text = (f"{_centre_errors(result, truth_centres)} (the directions' plane at infinity "
                f"alone: {_centre_errors(linear, truth_centres)}")
        if K is not None:
            text += (f"; the known-K plane at infinity: "
                     f"{_known_plane_centres(measured, K, truth_centres)}")
        text += ")"
    fit = result.orthogonality
    method = result.euclidean_method + "".join(f" ({note})" for note in result.notes)
    if result.euclidean_method == "self-calibration":
        method += (f" (Jacobian condition {fit.condition:.0f}, standard deviations <= "
                   f"{np.max(fit.std):.4f}; fy/fx {np.min(fit.start_aspect):.4f}.."
                   f"{np.max(fit.start_aspect):.4f} before)")
    return (f"| {name} | {measured.pixels.shape[1]} | {counts} | triple "
            f"{', '.join(used.direction_labels[:3])}, {len(pairs)} pairs, {method}, fy/fx "
            f"{np.min(fit.aspect):.4f}..{np.max(fit.aspect):.4f} | {text} | "
            f"{since(start).wall:.0f} |")


def _centre_errors(result, truth_centres: np.ndarray) -> str:
    """Camera centre RMS / max (m) of result's Euclidean cameras after a similarity."""
    centres = [-np.linalg.solve(c[:, :3], c[:, 3]) for c in result.euclidean_cameras]
    fit = absolute_orientation(truth_centres, np.array(centres), with_scale=True)
    errors = np.linalg.norm(fit.residuals, axis=1)
    return f"{np.sqrt(np.mean(errors**2)):.4f} / {np.max(errors):.4f}"


def _house_row(max_draws: int = 2000) -> str:
    """VGG house (no images: its corners and segments) through the folder route's
    later steps: its segments' directions found with our cameras (not VGG's labels),
    the Manhattan triple with square pixels, 3-D error against VGG's points."""
    from rigcal.app.pipeline import stratify_images as si
    from rigcal.errors import InputError
    from rigcal.recon.stratified import vanishing
    house = vgg_house.load_house(SHARED_DATA)
    keep = np.sum(np.isfinite(house.pixels[..., 0]), axis=0) >= 2
    pixels, reference = house.pixels[:, keep], house.reference_points[keep]
    start = clock()
    structure = pj.projective_structure(pixels, options=pj.ProjectiveOptions(
        max_draws=max_draws, min_block_tracks=30))
    # 223 hand-picked segments: a direction may have fewer than the default 20.
    found = vanishing.group_directions(structure.P, house.lines.view, house.lines.segments,
                                       vanishing.DirectionOptions(min_segments=8))
    assigned = found.direction >= 0
    lines = upgrade.ImageLines(house.lines.view[assigned], np.arange(int(assigned.sum())),
                               house.lines.segments[assigned])
    measured = si.Measured(pixels, tuple(f"p{i}" for i in range(pixels.shape[1])), lines,
                           found.direction[assigned],
                           tuple(f"d{k}" for k in range(len(found.V))), structure, ())
    counts = ", ".join(str(int(np.sum(measured.line_direction == k)))
                       for k in range(len(found.V)))
    try:
        result, used, pairs = si.reconstruct(measured, pipeline.SceneConstraints(
            lines, measured.line_direction, cameras="square-pixels"))
    except InputError as error:
        return (f"| VGG house (its corners and {len(house.lines.segments)} segments) | "
                f"{pixels.shape[1]} | {counts} | refused: {error} | - | "
                f"{since(start).wall:.0f} |")
    chosen = result.projective.inliers
    fit = absolute_orientation(reference[chosen], result.euclidean_points[chosen],
                               with_scale=True)
    radius = np.sqrt(np.mean(np.sum((reference - reference.mean(0))**2, axis=1)))
    errors = np.linalg.norm(fit.residuals, axis=1) / radius
    o = result.orthogonality
    return (f"| VGG house (its corners and {len(house.lines.segments)} segments) | "
            f"{pixels.shape[1]} | {counts} | triple {', '.join(used.direction_labels[:3])}, "
            f"{len(pairs)} pairs, fy/fx {np.min(o.aspect):.3f}..{np.max(o.aspect):.3f} | "
            f"3-D median / RMS {100 * np.median(errors):.2f} / "
            f"{100 * np.sqrt(np.mean(errors**2)):.2f} % radius | {since(start).wall:.0f} |")


def bench_images(*, seeds: int = 3) -> str:
    """Without hand-written tables (InputError: a refusal is a result here).  The Euclidean stage alone (synthetic urban
    scenes, outlier-free, 6 views, their line tables): seed 000's orthogonal pairs vs
    the Manhattan triple with square pixels; then the whole `rigcal stratify FOLDER`
    route on the rendered corner (synthetic_images.py) and on fountain-P11."""
    from rigcal.errors import InputError
    from rigcal.recon.stratified import fountain, synthetic_images
    rows = ["| seed | 3-D median % radius: 9 orthogonal pairs / square pixels + the triple's 3 "
            "pairs / square pixels alone | fy/fx range, square pixels alone (drawn within "
            "0.98-1.02) |", "|---|---|---|"]
    for seed in range(seeds):
        scene = synthetic.urban_scene(synthetic.SceneOptions(views=6, seed=seed,
                                                             outlier_fraction=0.0))
        lines = upgrade.ImageLines(*scene.lines)
        errors, aspect = [], ""
        for cameras, pairs in (("none", scene.orthogonal),
                               ("square-pixels", np.array([(0, 1), (0, 2), (1, 2)])),
                               ("square-pixels", np.zeros((0, 2), int))):
            try:
                result = pipeline.stratify(scene.pixels, pipeline.SceneConstraints(
                    lines, scene.line_direction, pairs, axes=(0, 1, 2), cameras=cameras),
                    options=pj.ProjectiveOptions(max_draws=300))
            except InputError as error:
                errors.append(f"refused ({error})")
                continue
            errors.append(f"{100 * evaluate.accuracy(result, lines, scene.line_direction, scene.orthogonal, scene.points).point_median_relative:.2f}")
            if cameras == "square-pixels":
                fit = result.orthogonality
                aspect = f"{np.min(fit.aspect):.3f}..{np.max(fit.aspect):.3f}"
        rows.append(f"| {seed} | {' / '.join(errors)} | {aspect} |")
    import tempfile
    folder = Path(tempfile.mkdtemp(prefix="rigcal-corner-"))
    truth = synthetic_images.write_sequence(folder)
    image_rows = ["| images | tracks | segments per direction | Euclidean stage | centre RMS / "
                  "max after similarity | s |", "|---|---|---|---|---|---|",
                  _images_row("synthetic corner (5 views, 640x480)", folder, truth.centres)]
    if (SHARED_DATA / "vgg-model-house-geometry").is_dir():
        image_rows.append(_house_row())
    if (SHARED_DATA / fountain.FOLDER).is_dir():
        truth = fountain.load_ground_truth(SHARED_DATA)
        image_rows.append(_images_row("fountain-P11 (11 views)",
                                      SHARED_DATA / fountain.FOLDER / "images",
                                      truth.centres, truth.K))
    return ("### Stratified reconstruction without tables: the Manhattan frame\n\n"
            + "\n".join(rows) + "\n\n### `rigcal stratify FOLDER`\n\n"
            + "\n".join(image_rows) + "\n")


BENCHMARKS = {"synthetic": bench_synthetic, "outliers": bench_outliers, "house": bench_house,
              "eq3": bench_eq3, "fountain": bench_fountain, "images": bench_images}


def bench_stratified() -> str:
    """Every table (for python -m bench)."""
    return "\n".join(function() for function in BENCHMARKS.values())


def main(argv=None) -> int:
    names = (argv if argv is not None else sys.argv[1:]) or list(BENCHMARKS)
    for name in names:
        if name not in BENCHMARKS:
            print(f"unknown benchmark {name!r}; known: {', '.join(BENCHMARKS)}",
                  file=sys.stderr)
            return 2
        print(BENCHMARKS[name]())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
