"""Accuracy and LMedS throughput of the stratified pipeline (seed 000), as markdown.

    .venv/bin/python -m bench.stratified          # all
    .venv/bin/python -m bench.stratified synthetic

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

import sys

import numpy as np

from bench import SHARED_DATA
from bench.timing import clock, since
from rigcal.recon.stratified import evaluate, pipeline, synthetic, upgrade, vgg_house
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
            found = ~result.projective.inliers
            extra = (f"{int(np.sum(found & scene.outlier_tracks))}/"
                     f"{int(scene.outlier_tracks.sum())} found, "
                     f"{int(np.sum(found & ~scene.outlier_tracks))} clean lost")
            rows.append(_row(f"seed {seed}, {method}", accuracy, result, seconds, extra))
    return (f"### Stratified reconstruction, synthetic urban scenes ({views} views, "
            f"max {max_draws} LMedS draws)\n\n" + "\n".join(rows) + "\n")


def bench_house(*, max_draws: int = 2000) -> str:
    """VGG Model House, all 10 views, Euclidean frame from 13 anchors.

    max_draws caps eq. 6's draw count; the default leaves it uncapped (602 draws for the
    first block).  A cap of 500 is a different, unlucky run: 1.39 % 3-D error and 4.4 deg
    median orthogonality error instead of ~1.0 % and ~1.9 deg."""
    if not (SHARED_DATA / "vgg-model-house-geometry").is_dir():
        return "### VGG Model House\n\n(skipped: ../shared/data absent)\n"
    house = vgg_house.load_house(SHARED_DATA)
    keep = np.sum(np.isfinite(house.pixels[..., 0]), axis=0) >= 2
    reference = house.reference_points[keep]
    anchors = np.arange(0, len(reference), len(reference) // 12)
    start = clock()
    result = pipeline.stratify(house.pixels[:, keep], pipeline.SceneConstraints(
        house.lines, house.line_direction, house.orthogonal, anchor_tracks=anchors,
        anchor_xyz=reference[anchors]),
        options=pj.ProjectiveOptions(max_draws=max_draws, min_block_tracks=30))
    seconds = since(start).wall
    accuracy = evaluate.accuracy(result, house.lines, house.line_direction, house.orthogonal,
                                 reference)
    segments = read_array(SHARED_DATA / "vgg-model-house-geometry/3D/house.l3d",
                          ["X0", "Y0", "Z0", "X1", "Y1", "Z1"], header=False, what="3-D lines")
    directions = segments[:, 3:] - segments[:, :3]
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    ortho, parallel = evaluate.line_angles(directions, house.line_direction,
                                           np.ones(len(directions), bool), house.orthogonal)
    outliers = f"{int((~result.projective.inliers).sum())} of {int(keep.sum())} tracks"
    rows = [_HEADER, _row("VGG house, anchors", accuracy, result, seconds, outliers),
            f"| VGG's reference lines | {np.median(ortho):.2f} / {np.max(ortho):.2f} | "
            f"{np.median(parallel):.2f} / {np.max(parallel):.2f} | 0 | - | - | - | - | - |"]
    blocks = ", ".join(f"{b.views[0]}..{b.views[-1]}" for b in result.projective.blocks)
    return (f"### Stratified reconstruction, VGG Model House (10 views, blocks {blocks}, "
            f"max {max_draws} LMedS draws)\n\n" + "\n".join(rows) + "\n")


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
            "(median) | outliers lost/found | LMedS bases/s | wall s | CPU s |",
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
                found = ~result.projective.inliers
                rate = sum(b.draws for b in blocks) / max(sum(b.seconds for b in blocks), 1e-9)
                rows.append(
                    f"| {noise} | {seed} | {route} | "
                    f"{' / '.join(f'{b.median_r2:.2f}' for b in blocks)} | "
                    f"{r.rms_before_px:.2f} -> {r.rms_after_px:.3f} | "
                    f"{100 * a.point_rms_relative:.2f} | "
                    f"{np.median(a.orthogonal_error_deg):.2f} | "
                    f"{int(np.sum(found & ~scene.outlier_tracks))}/"
                    f"{int(np.sum(found & scene.outlier_tracks))} of "
                    f"{int(scene.outlier_tracks.sum())} | {rate:.0f} | {seconds:.1f} | "
                    f"{cpu:.1f} |")
    return (f"### Eq. 3 as written vs the pair-cameras route ({views} views, {max_draws} "
            f"LMedS draws, 10 % outlier tracks)\n\n" + "\n".join(rows) + "\n")


def bench_fountain(*, scale: float = 0.25, max_draws: int = 300) -> str:
    """Strecha fountain-P11: SIFT tracks at `scale`, projective structure + bundle
    adjustment, Euclidean upgrade from the known K, camera centres and rotations
    against the ground truth after a similarity alignment."""
    from rigcal.recon.stratified import fountain
    if not (SHARED_DATA / fountain.FOLDER).is_dir():
        return "### Strecha fountain-P11\n\n(skipped: ../shared/data absent)\n"
    truth = fountain.load_ground_truth(SHARED_DATA)
    start = clock()
    pixels = fountain.fountain_tracks(SHARED_DATA, fountain.TrackOptions(scale=scale))
    tracks_s = since(start).wall
    structure = pj.projective_structure(pixels, options=pj.ProjectiveOptions(
        max_draws=max_draws, min_block_tracks=30, max_iterations=100, refine_blocks=True,
        glue="whitened-points"))
    known_K = fountain.upgrade_with_known_K(structure.P, truth.K)
    seen = np.isfinite(pixels[..., 0]) & structure.inliers[None]
    H = fountain.oriented(known_K.H, structure.P, np.nan_to_num(structure.points), seen)
    errors = fountain.camera_errors(
        fountain.poses(structure.P @ np.linalg.inv(H), truth.K), truth)
    seconds, cpu = since(start)
    rms = float(np.sqrt(np.mean(errors.centre_error_m**2)))
    blocks = ", ".join(f"{b.views[0]}..{b.views[-1]}" for b in structure.blocks)
    r = structure.refinement
    return (f"### Strecha fountain-P11 (11 views, SIFT at {scale}x, blocks {blocks})\n\n"
            "| tracks (>= 2 views) | inliers | reprojection px (before -> after BA) | "
            "known-K residual (linear -> refined) | centre RMS / max m | % of extent | "
            "rotation error deg (median / max) | tracks s | total wall s | CPU s |\n"
            "|---|---|---|---|---|---|---|---|---|---|\n"
            f"| {pixels.shape[1]} | {int(structure.inliers.sum())} | "
            f"{r.rms_before_px:.2f} -> {r.rms_after_px:.3f} | {known_K.rms_linear:.3f} -> "
            f"{known_K.rms_refined:.3f} | {rms:.3f} / {np.max(errors.centre_error_m):.3f} | "
            f"{100 * rms / errors.extent_m:.1f} (extent {errors.extent_m:.2f} m) | "
            f"{np.median(errors.rotation_error_deg):.2f} / "
            f"{np.max(errors.rotation_error_deg):.2f} | {tracks_s:.1f} | {seconds:.1f} | "
            f"{cpu:.1f} |\n")


BENCHMARKS = {"synthetic": bench_synthetic, "house": bench_house, "eq3": bench_eq3,
              "fountain": bench_fountain}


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
