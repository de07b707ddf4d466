"""Stratified reconstruction without hand-written tables: directions of parallel
segments found in space (vanishing.py), the Manhattan frame with square pixels
(manhattan.py), and `rigcal stratify FOLDER`'s refusals."""
from __future__ import annotations

import numpy as np
import pytest

from rigcal.app.cli import main
from rigcal.errors import InputError
from rigcal.recon.stratified import evaluate, pipeline, synthetic, upgrade, vanishing
from rigcal.recon.stratified import projective as pj

#: Outlier-free 6-view urban scenes, seeds 0-2 (bench.stratified images): median 3-D
#: error 0.45-0.60 % of the radius with seed 000's 9 orthogonal pairs, about as much
#: with the Manhattan triple's 3 pairs and square pixels (the cameras' fy/fx are drawn
#: within +-2 %, which the assumption ignores).  1 % is ~1.3-2x those.
MAX_MEDIAN_ERROR = 0.01
#: fy/fx of the synthetic cameras: 1 +- 0.02 (synthetic._cameras), +0.01 for noise.
MAX_ASPECT_ERROR = 0.03


@pytest.fixture(scope="module")
def scene():
    return synthetic.urban_scene(synthetic.SceneOptions(views=6, seed=0,
                                                        outlier_fraction=0.0))


def _constraints(scene, axes=(0, 1, 2)):
    # The triple's three pairs taken as orthogonal (a Manhattan triple, or not).
    lines = upgrade.ImageLines(*scene.lines)
    a, b, c = axes
    return lines, pipeline.SceneConstraints(lines, scene.line_direction,
                                            np.array([(a, b), (a, c), (b, c)]), axes=axes,
                                            cameras="square-pixels")


def test_square_pixels_route_needs_only_the_manhattan_triple(scene):
    # seed 000's route needs >= 5 pairs, some of non-axis directions; with square
    # pixels the triple's 3 pairs are enough.
    lines, constraints = _constraints(scene)
    result = pipeline.stratify(scene.pixels, constraints,
                               options=pj.ProjectiveOptions(max_draws=300))
    accuracy = evaluate.accuracy(result, lines, scene.line_direction, scene.orthogonal,
                                 scene.points)
    assert result.euclidean_method == "square-pixels"
    assert accuracy.point_median_relative < MAX_MEDIAN_ERROR
    assert np.max(np.abs(result.orthogonality.aspect - 1)) < MAX_ASPECT_ERROR


def test_square_pixels_route_refuses_non_orthogonal_axes(scene):
    # Direction 3 is the second (yawed) building's horizontal, oblique to direction 0
    # (synthetic.py): given as orthogonal to it, the square-pixel frame finds the pair
    # far from 90 degrees, or the constraints contradict each other.
    _, constraints = _constraints(scene, axes=(0, 2, 3))
    with pytest.raises(InputError, match="not orthogonal|contradict"):
        pipeline.stratify(scene.pixels, constraints,
                          options=pj.ProjectiveOptions(max_draws=300))


def test_geometric_fit_recovers_a_point_at_infinity(scene, rng):
    # Exact cameras, the true vertical's segments (0.3 px noise), a start 5 % off:
    # the fit must return to the truth within the segments' noise (a segment's
    # direction scatters by ~0.4 deg at 0.3 px endpoint noise over ~60-200 px; the 48
    # together ~0.06 deg; 0.2 deg is ~3 sigma; the start is several degrees off).
    view, line, segments = scene.lines
    members = scene.line_direction[line] == 2
    truth = np.array([0.0, 0.0, 1.0, 0.0])
    start = truth + np.append(rng.normal(0, 0.05, 3), 0.0)
    V = vanishing.geometric_fit(scene.P, view[members], segments[members], start)
    V = V / np.linalg.norm(V[:3]) * np.sign(V[2])
    assert np.degrees(np.arccos(min(1.0, V[2]))) < 0.2
    assert abs(V[3]) < 1e-3
    distances = vanishing.vanishing_distances(scene.P, view[members], segments[members], V)
    assert np.median(distances) < 1.0


def test_folder_with_too_few_images_is_refused(tmp_path, capsys):
    import cv2
    for k in range(2):
        cv2.imwrite(str(tmp_path / f"v{k}.png"), np.zeros((40, 40), np.uint8))
    assert main(["stratify", str(tmp_path), "-o", str(tmp_path / "out")]) == 2
    assert "needs >= 3 views" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_folder_refuses_table_options(tmp_path, capsys):
    assert main(["stratify", str(tmp_path), "--segments", "s.vnl", "-o",
                 str(tmp_path / "out")]) == 2
    assert "--segments" in capsys.readouterr().err


def test_tables_only_writes_tables_that_rerun(tmp_path):
    # The rendered corner: its measured tables are complete vnl files the tables route
    # reads back (whatever the Euclidean stage would decide), with d0 d1 d2 as the
    # orthogonal guess.
    from rigcal.recon.stratified import io, synthetic_images
    synthetic_images.write_sequence(tmp_path / "images", views=3, arc=0.25)
    out = tmp_path / "out"
    # --max-draws: the tables, not the projective structure, are the point (default 2000)
    assert main(["stratify", str(tmp_path / "images"), "--tables-only", "--max-draws", "300",
                 "-o", str(out)]) == 0
    tracks = io.read_tracks(out / "tracks.vnl")
    lines = io.read_lines(out / "segments.vnl", out / "directions.vnl", out / "orthogonal.vnl",
                          views=tracks.pixels.shape[0])
    assert tracks.pixels.shape[0] == 3 and tracks.pixels.shape[1] > 100
    assert lines.direction_labels[:3] == ("d0", "d1", "d2")
    assert sorted(map(tuple, lines.orthogonal.tolist())) == [(0, 1), (0, 2), (1, 2)]
