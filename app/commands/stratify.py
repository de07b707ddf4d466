"""`rigcal stratify`: projective -> affine -> Euclidean reconstruction from point
tracks and line segments (Faugeras et al. 1995), inputs as vnl tables
(recon/stratified/io.py) or an image sequence (a folder: the tables are measured,
used and written out, rigcal.app.pipeline.stratify_images); recon.stratified.pipeline.
stratify computes, the stage's files are rigcal.app.pipeline.stratification's."""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from rigcal.app.cli import Command, Output
from rigcal.app.pipeline.stratification import write_outputs, write_uncertainty
from rigcal.errors import InputError
from rigcal.recon.arguments import renamed_sources
from rigcal.recon.stratified import io, upgrade
from rigcal.recon.stratified.pipeline import (CAMERA_ASSUMPTIONS, INFINITY_METHODS,
                                              SceneConstraints,
                                              StratifiedReconstruction, euclidean_uncertainty,
                                              stratify)
from rigcal.recon.stratified.projective import ProjectiveOptions
from rigcal.recon.stratified.refinement import REFINEMENTS

EXAMPLE = ("rigcal stratify images/ -o out/   (an image sequence: tables measured and "
           "written to out/)\n  rigcal stratify tracks.vnl --segments segments.vnl "
           "--directions directions.vnl --orthogonal orthogonal.vnl --length p3 p7 4.5 -o out/")


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("tracks", metavar="TRACKS.vnl|FOLDER",
                        help="point tracks '# view point x y', or a folder of images of "
                             "one camera in sequence (sorted names): SIFT tracks, LSD "
                             "segments and their directions found, and written to -o")
    parser.add_argument("--segments", metavar="VNL",
                        help="line segments '# view line x0 y0 x1 y1' (with TRACKS.vnl)")
    parser.add_argument("--directions", metavar="VNL",
                        help="'# line direction': lines of one direction are parallel "
                             "(with TRACKS.vnl)")
    parser.add_argument("--cameras", choices=CAMERA_ASSUMPTIONS,
                        help="assume of the cameras: square-pixels (zero skew, square "
                             "pixels: the Euclidean frame from them and any orthogonal pairs, "
                             "then the plane at infinity self-calibrated from them; default "
                             "for a FOLDER) or none (the orthogonal pairs alone, >= 5 "
                             "with non-axis ones; default for tables)")
    parser.add_argument("--tables-only", action="store_true",
                        help="with a FOLDER: measure and write the tables (tracks, segments, "
                             "directions, orthogonal: d0 d1 d2 as a first guess) and stop, to "
                             "correct them by hand and rerun from them")
    parser.add_argument("--orthogonal", metavar="VNL",
                        help="'# direction_a direction_b' pairs of orthogonal directions "
                             "(>= 5 pairs; or give --anchors)")
    parser.add_argument("--anchors", metavar="VNL",
                        help="'# point X Y Z' known coordinates (m) of >= 5 tracks")
    parser.add_argument("--length", nargs=3, metavar=("P", "Q", "METRES"),
                        help="the distance between tracks P and Q, fixing the scale")
    parser.add_argument("--axes", nargs=3, metavar=("DX", "DY", "DZ"),
                        help="directions of the X, Y, Z axes (default: an orthogonal triple)")
    parser.add_argument("--origin", metavar="P", help="track used as the origin C (§3.1.3)")
    parser.add_argument("--fifth", metavar="P", help="track used as the fifth point S")
    parser.add_argument("--infinity", choices=tuple(INFINITY_METHODS), default="joint",
                        help="points at infinity: all views jointly (§3.1.1, default) or "
                             "per-image vanishing points (the Remark)")
    parser.add_argument("--refinement", choices=tuple(REFINEMENTS), default="bundle",
                        help="§2.5: projective bundle adjustment (default) or epipolar "
                             "line adjustment")
    parser.add_argument("--max-draws", type=int, default=ProjectiveOptions.max_draws,
                        help="cap on the LMedS subsamples of eq. 6 (default %(default)s)")
    parser.add_argument("--outlier-fraction", type=float,
                        default=ProjectiveOptions.outlier_fraction,
                        help="eps of eq. 6 (default %(default)s)")
    parser.add_argument("--min-block-tracks", type=int,
                        default=ProjectiveOptions.min_block_tracks,
                        help="complete tracks per block of views (default %(default)s)")
    parser.add_argument("--covariance", action="store_true",
                        help="also write euclidean-covariance.vnl (3x3 per point) and "
                             "uncertainty.json (F of consecutive views, camera centres): "
                             "first-order, seed 000 §2.3; needs --anchors")
    parser.add_argument("--sigma-px", type=float,
                        help="image noise for --covariance (default: from the residuals)")
    parser.add_argument("--seed", type=int, default=0, help="sampler seed")
    parser.add_argument("-o", "--output", required=True, metavar="DIR", help="output folder")


def _track(labels: tuple, label: str | None, argument: str) -> int | None:
    if label is None:
        return None
    if label not in labels:
        raise InputError(f"track {label!r} is not in the tracks file", source=argument)
    return labels.index(label)


def _direction(labels: tuple, label: str, argument: str) -> int:
    if label not in labels:
        raise InputError(f"direction {label!r} is not in the directions file", source=argument)
    return labels.index(label)


def _constraints(args, tracks: io.Tracks, line_input: io.LineInput) -> SceneConstraints:
    anchors = (np.zeros(0, int), np.zeros((0, 3)))
    if args.anchors:
        anchors = io.read_anchors(args.anchors, tracks.labels)
        if len(anchors[0]) < upgrade.MIN_ANCHORS:  # fewer would be ignored silently
            raise InputError(f"has {len(anchors[0])} anchors; the anchors route needs >= "
                             f"{upgrade.MIN_ANCHORS} (or leave out --anchors)",
                             source=args.anchors)
        upgrade.check_anchor_geometry(anchors[1], source=args.anchors)
    length = None
    if args.length:
        p, q, metres = args.length
        try:
            metres = float(metres)
        except ValueError:
            raise InputError(f"METRES must be a number, got {metres!r}", source="--length") \
                from None
        if not 0 < metres < math.inf:
            raise InputError(f"METRES must be a positive length, got {metres}",
                             source="--length")
        length = (_track(tracks.labels, p, "--length"), _track(tracks.labels, q, "--length"),
                  metres)
    axes = None
    if args.axes:
        axes = tuple(_direction(line_input.direction_labels, d, "--axes") for d in args.axes)
    return SceneConstraints(line_input.lines, line_input.line_direction,
                            line_input.orthogonal, axes=axes,
                            origin=_track(tracks.labels, args.origin, "--origin"),
                            fifth=_track(tracks.labels, args.fifth, "--fifth"),
                            anchor_tracks=anchors[0], anchor_xyz=anchors[1], length=length,
                            infinity_method=args.infinity, cameras=args.cameras or "none")


def _summary(result: StratifiedReconstruction, pixels: np.ndarray) -> str:
    p = result.projective
    seen = np.all(np.isfinite(pixels), axis=-1)
    left_out = seen & ~p.used(pixels)
    partly = int(np.sum(left_out.any(axis=0) & p.inliers))
    lines = [f"views {p.P.shape[0]}, tracks {len(p.inliers)}, reconstructed "
             f"{int(p.inliers.sum())}, dropped {int((~p.inliers).sum())}",
             f"outlier observations {int(left_out.sum())} of {int(seen.sum())} (image noise "
             f"{p.sigma_px:.3g} px): {partly} tracks kept from their other observations "
             f"(outliers.vnl)"]
    for block in p.blocks:
        lines.append(f"block views {block.views[0]}..{block.views[-1]}: eq. 6 draws "
                     f"{block.draws_eq6}, drawn {block.draws} ({block.degenerate} degenerate), "
                     f"median r^2 {block.median_r2:.3g} px^2")
    r = p.refinement
    lines.append(f"{r.method} refinement: RMS reprojection {r.rms_before_px:.3f} -> "
                 f"{r.rms_after_px:.3f} px")
    if result.euclidean_method == "square-pixels":
        fit = result.orthogonality
        lines.append(f"square pixels: fy/fx {np.min(fit.aspect):.4f}..{np.max(fit.aspect):.4f}, "
                     f"skew {np.max(np.abs(fit.skew_deg)):.3f} deg at most (null-vector ratio "
                     f"{fit.condition:.3g}; the assumption of the Euclidean frame)")
        if len(fit.angles_deg):
            lines.append(f"orthogonal pairs: worst "
                         f"{np.max(np.abs(90 - fit.angles_deg)):.3f} deg off 90")
    elif result.euclidean_method == "self-calibration":
        fit = result.orthogonality
        lines.append(f"self-calibration (zero skew, square pixels: the assumption of the "
                     f"Euclidean frame): fy/fx {np.min(fit.start_aspect):.4f}.."
                     f"{np.max(fit.start_aspect):.4f} on the directions' plane at infinity -> "
                     f"{np.min(fit.aspect):.4f}..{np.max(fit.aspect):.4f} refined, skew "
                     f"{np.max(np.abs(fit.skew_deg)):.3f} deg at most (Jacobian condition "
                     f"{fit.condition:.3g}, standard deviations <= {np.max(fit.std):.2g}); "
                     f"the directions {np.max(fit.direction_offset):.3f} "
                     f"scene radii off the plane at infinity at most")
    elif result.orthogonality is not None:
        fit = result.orthogonality
        lines.append(f"orthogonality: worst pair {np.max(np.abs(90 - fit.initial_deg)):.2f} deg "
                     f"-> {np.max(np.abs(90 - fit.angles_deg)):.3f} deg off 90 "
                     f"(condition {fit.condition:.3g})")
    lines.extend(f"note: {note}" for note in result.notes)
    lines.append(f"scale factor {result.scale:.6g}")
    return "\n".join(lines)


def _check_options(args: argparse.Namespace) -> None:
    """The options the pipeline does not check itself, before any file is read."""
    if args.covariance and not args.anchors:
        raise InputError("needs --anchors: only the anchors route's Euclidean frame is "
                         "propagated (the orthogonality route's depends on the line "
                         "segments' noise)", source="--covariance")
    if args.sigma_px is not None and not 0 < args.sigma_px < math.inf:
        raise InputError(f"must be a positive number of pixels, got {args.sigma_px}",
                         source="--sigma-px")
    if args.seed < 0:
        raise InputError(f"must be >= 0, got {args.seed}", source="--seed")


def _argument_names(args: argparse.Namespace) -> dict[str, str]:
    """What the command line calls each argument of the pipeline that its errors name
    (pixels, anchors, max_draws...): a file or an option."""
    tracks, segments = str(args.tracks), str(args.segments)
    return {"pixels": tracks, "x0": tracks, "x1": tracks, "views": tracks,
            "segments": segments, "lines": segments, "lines.segments": segments,
            "lines.view": segments, "lines.line": segments,
            "line_direction": str(args.directions), "directions": str(args.directions),
            "orthogonal": str(args.orthogonal or "--orthogonal"),
            "anchors": str(args.anchors or "--anchors"), "length": "--length",
            "axes": "--axes", "origin": "--origin", "fifth": "--fifth",
            "max_draws": "--max-draws", "outlier_fraction": "--outlier-fraction",
            "min_block_tracks": "--min-block-tracks", "refinement": "--refinement",
            "infinity_method": "--infinity", "sigma_px": "--sigma-px"}


def _run(args: argparse.Namespace) -> int:
    _check_options(args)
    if not Path(args.tracks).exists():
        raise InputError("no such file or folder", source=str(args.tracks))
    if Path(args.tracks).is_dir():
        return _run_images(args)
    for option in ("segments", "directions"):
        if getattr(args, option) is None:
            raise InputError(f"is needed with a tracks table (or give a folder of images)",
                             source=f"--{option}")
    tracks = io.read_tracks(args.tracks)
    line_input = io.read_lines(args.segments, args.directions, args.orthogonal,
                               views=tracks.pixels.shape[0])
    constraints = _constraints(args, tracks, line_input)
    with renamed_sources(_argument_names(args)):
        options = ProjectiveOptions(max_draws=args.max_draws,
                                    outlier_fraction=args.outlier_fraction,
                                    min_block_tracks=args.min_block_tracks,
                                    refinement=args.refinement, seed=args.seed)
        result = stratify(tracks.pixels, constraints, options=options)
        covariance = euclidean_uncertainty(tracks.pixels, result, constraints,
                                           sigma_px=args.sigma_px) if args.covariance else None
    write_outputs(Path(args.output), result, tracks.labels, line_input.lines,
                  len(line_input.line_labels), tracks.pixels)
    if covariance is not None:
        write_uncertainty(Path(args.output), covariance, tracks.labels)
    print(_summary(result, tracks.pixels))
    print(f"rigcal stratify: wrote {args.output}", file=sys.stderr)
    return 0


def _run_images(args: argparse.Namespace) -> int:
    """`rigcal stratify FOLDER`: tables measured, used, and written to the output."""
    from rigcal.app.pipeline import stratify_images
    for option in ("segments", "directions", "orthogonal", "axes", "covariance"):
        if getattr(args, option):
            raise InputError(f"is for tables; with a folder the directions are found (and "
                             f"written to {args.output}/): correct those tables and rerun "
                             f"from them", source=f"--{option}")
    options = stratify_images.ImageRunOptions(projective=ProjectiveOptions(
        max_draws=args.max_draws, outlier_fraction=args.outlier_fraction,
        min_block_tracks=args.min_block_tracks, refinement=args.refinement, seed=args.seed))
    with renamed_sources(_argument_names(args)):
        measured = stratify_images.measure(args.tracks, options)
    out = Path(args.output)
    if args.tables_only:
        paths = stratify_images.write_tables(out, measured, np.array([(0, 1), (0, 2), (1, 2)]))
        print(_directions_line(measured, np.array([(0, 1), (0, 2), (1, 2)])))
        print(f"rigcal stratify: wrote the tables to {out}; after correcting them: "
              f"{_rerun(paths, 'square-pixels', out)}", file=sys.stderr)
        return 0
    tracks = io.Tracks(measured.pixels, measured.labels)
    args.cameras = args.cameras or "square-pixels"
    line_input = io.LineInput(measured.lines, tuple(f"l{k}" for k in range(len(
        measured.line_direction))), measured.line_direction, measured.direction_labels,
        np.zeros((0, 2), int))
    constraints = _constraints(args, tracks, line_input)
    with renamed_sources(_argument_names(args)):
        try:
            result, measured, orthogonal = stratify_images.reconstruct(measured, constraints)
        except InputError as error:
            raise InputError(f"{error.message} (to write the measured tables and correct "
                             f"them by hand: --tables-only)", source=error.source,
                             line=error.line, field=error.field) from error
    line_input = line_input._replace(lines=measured.lines, line_labels=tuple(
                                         f"l{k}" for k in range(len(measured.line_direction))),
                                     line_direction=measured.line_direction,
                                     direction_labels=measured.direction_labels)
    paths = stratify_images.write_tables(out, measured, orthogonal)
    write_outputs(out, result, tracks.labels, line_input.lines, len(line_input.line_labels),
                  tracks.pixels)
    print(_summary(result, tracks.pixels))
    print(_directions_line(measured, orthogonal))
    print(f"rigcal stratify: wrote {out}; to correct the tables and rerun: "
          f"{_rerun(paths, args.cameras, out)}", file=sys.stderr)
    return 0


def _directions_line(measured, orthogonal: np.ndarray) -> str:
    labels = measured.direction_labels
    return (f"directions: {len(labels)} ("
            + ", ".join(f"{d} {int(np.sum(measured.line_direction == k))} segments"
                        for k, d in enumerate(labels)) + "); orthogonal: "
            + (" ".join(f"{labels[a]}-{labels[b]}" for a, b in orthogonal) or "none"))


def _rerun(paths: dict, cameras: str, out: Path) -> str:
    orthogonal = f" --orthogonal {paths['orthogonal']}" if "orthogonal" in paths else ""
    return (f"rigcal stratify {paths['tracks']} --segments {paths['segments']} --directions "
            f"{paths['directions']}{orthogonal} --cameras {cameras} -o {out}")


COMMANDS = (Command("stratify", "projective -> affine -> Euclidean reconstruction from tracks "
                    "and parallel/orthogonal lines (Faugeras 1995)", EXAMPLE, _add_arguments,
                    _run, outputs=(Output("output", "-o/--output"),)),)
