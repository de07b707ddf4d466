"""`rigcal stratify` end to end on vnl files, its outputs, and bad input files."""
from __future__ import annotations

import numpy as np
import pytest

from rigcal.app.cli import EXIT_BAD_INPUT, main
from rigcal.recon.ply import read_ply
from rigcal.recon.stratified import io, synthetic

#: The known length is reproduced to rounding of the 9-digit vnl output (m).
LENGTH_TOLERANCE_M = 1e-6


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    scene = synthetic.urban_scene(synthetic.SceneOptions(views=5, facade_points=30, seed=4))
    folder = tmp_path_factory.mktemp("stratify")
    return scene, synthetic.write_inputs(scene, folder), folder


def _args(paths, output, *extra):
    return ["stratify", str(paths["tracks"]), "--segments", str(paths["segments"]),
            "--directions", str(paths["directions"]), "--orthogonal", str(paths["orthogonal"]),
            "--max-draws", "60", "-o", str(output), *extra]


def test_stratify_writes_every_stratum(inputs, capsys):
    scene, paths, folder = inputs
    first, second = np.flatnonzero(~scene.outlier_tracks)[:2]
    metres = float(np.linalg.norm(scene.points[first] - scene.points[second]))
    out = folder / "out"
    code = main(_args(paths, out, "--length", f"p{first}", f"p{second}", f"{metres:.9f}"))
    assert code == 0
    report = capsys.readouterr().out
    assert "eq. 6 draws 117" in report and "bundle refinement" in report
    for name in ("projective", "affine", "euclidean"):
        rows = io.read_table(out / f"{name}-points.vnl", io.ANCHOR_COLUMNS)
        assert len(rows) > 50
    points = {row[0]: np.array(row[1:], float)
              for _, row in io.read_table(out / "euclidean-points.vnl", io.ANCHOR_COLUMNS)}
    assert np.linalg.norm(points[f"p{first}"] - points[f"p{second}"]) == pytest.approx(
        metres, abs=LENGTH_TOLERANCE_M)
    cameras = io.read_cameras(out / "cameras.vnl")
    assert cameras.shape == (5, 3, 4) and np.all(np.linalg.det(cameras[:, :, :3]) > 0)
    cloud, _ = read_ply(out / "euclidean-points.ply")
    assert len(cloud) == len(points)
    obj = (out / "euclidean.obj").read_text()
    assert obj.count("\nl ") > 20
    for name in ("affine-views.png", "euclidean-views.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # Each wrong observation (one per outlier track) is listed, its track kept.
    left_out = io.read_table(out / "outliers.vnl", io.OUTLIER_COLUMNS)
    listed = {(int(row[0]), row[1]) for _, row in left_out}
    wrong = {(int(v), f"p{i}") for v, i in zip(*np.nonzero(scene.outlier_observations))}
    assert wrong <= listed and len(listed) <= len(wrong) + 2
    assert {row[5] for _, row in left_out} == {"kept"}
    assert f"outlier observations {len(listed)} of" in report


def _write(folder, name, text):
    path = folder / name
    path.write_text(text)
    return path


@pytest.mark.parametrize("which, text, message", [
    ("tracks", "0 p0 1 2\n", "data before the header"),
    ("tracks", "# view point x\n0 p0 1\n", "header lacks column(s) y"),
    ("tracks", "# view point x y\n0 p0 1 two\n", ":2: field 'y': 'two' is not a number"),
    ("tracks", "# view point x y\n-1 p0 1 2\n", "field 'view': must be >= 0"),
    ("tracks", "# view point x y\n0 p0 1 2\n0 p0 3 4\n", "appears twice"),
    ("directions", "# line direction\nnope A-x\n", "line 'nope' has no segment"),
    ("directions", "# line direction\nL0 A-x\n", "no direction for line"),
    ("orthogonal", "# direction_a direction_b\nA-x up\n", "unknown direction 'up'"),
])
def test_bad_files_exit_2_naming_file_and_line(inputs, tmp_path, capsys, which, text, message):
    _, paths, _ = inputs
    paths = dict(paths, **{which: _write(tmp_path, f"{which}.vnl", text)})
    assert main(_args(paths, tmp_path / "out")) == EXIT_BAD_INPUT
    error = capsys.readouterr().err
    assert message in error and str(paths[which]) in error


def test_unknown_length_track_is_refused(inputs, tmp_path, capsys):
    _, paths, _ = inputs
    assert main(_args(paths, tmp_path / "out", "--length", "p0", "nowhere", "2")) == \
        EXIT_BAD_INPUT
    assert "--length: track 'nowhere'" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


#: Anchors are exact truth; the other points carry 0.5 px noise: ~1-3 cm at 22 m.
ANCHORED_TOLERANCE_M = 0.1


def test_anchors_give_a_metric_frame_without_orthogonal_pairs(inputs, tmp_path, capsys):
    scene, paths, _ = inputs
    clean = np.flatnonzero(~scene.outlier_tracks)[::10][:7]
    anchors = _write(tmp_path, "anchors.vnl", "# point X Y Z\n" + "".join(
        f"p{i} {x!r} {y!r} {z!r}\n" for i, (x, y, z) in zip(clean, scene.points[clean])))
    args = ["stratify", str(paths["tracks"]), "--segments", str(paths["segments"]),
            "--directions", str(paths["directions"]), "--anchors", str(anchors),
            "--max-draws", "60", "-o", str(tmp_path / "out")]
    assert main(args) == 0
    rows = io.read_table(tmp_path / "out" / "euclidean-points.vnl", io.ANCHOR_COLUMNS)
    points = {label: np.array(xyz, float) for _, (label, *xyz) in rows}
    errors = [np.linalg.norm(points[f"p{i}"] - scene.points[i]) for i in range(30)
              if f"p{i}" in points]
    assert np.median(errors) < ANCHORED_TOLERANCE_M
    assert "metres" in (tmp_path / "out" / "cameras.vnl").read_text()
    # Without pairs or anchors the Euclidean step is refused, naming both remedies.
    args = [a for a in args if a not in ("--anchors", str(anchors))]
    assert main(args) == EXIT_BAD_INPUT
    assert "anchor" in capsys.readouterr().err


def test_covariance_outputs_with_anchors(inputs, tmp_path):
    scene, paths, _ = inputs
    clean = np.flatnonzero(~scene.outlier_tracks)[::10][:7]
    anchors = _write(tmp_path, "anchors.vnl", "# point X Y Z\n" + "".join(
        f"p{i} {x!r} {y!r} {z!r}\n" for i, (x, y, z) in zip(clean, scene.points[clean])))
    out = tmp_path / "out"
    assert main(["stratify", str(paths["tracks"]), "--segments", str(paths["segments"]),
                 "--directions", str(paths["directions"]), "--anchors", str(anchors),
                 "--max-draws", "60", "--covariance", "-o", str(out)]) == 0
    rows = io.read_table(out / "euclidean-covariance.vnl", io.COVARIANCE_COLUMNS)
    assert len(rows) == len(io.read_table(out / "euclidean-points.vnl", io.ANCHOR_COLUMNS))
    upper = np.array([row[1:] for _, row in rows], float)
    covariance = np.zeros((len(upper), 3, 3))
    covariance[:, [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]] = upper
    covariance = covariance + np.triu(covariance, 1).transpose(0, 2, 1)
    assert np.all(np.linalg.eigvalsh(covariance) > 0)
    document = __import__("json").loads((out / "uncertainty.json").read_text())
    assert document["format"] == "rigcal-stratify-uncertainty"
    assert len(document["fundamental"]) == 4 and len(document["centre_covariance"]) == 5
    # The estimated noise is the synthetic 0.5 px (inliers), within 20 %.
    assert abs(document["sigma_px"] / 0.5 - 1) < 0.2


def test_covariance_without_anchors_is_refused(inputs, tmp_path, capsys):
    _, paths, _ = inputs
    assert main(_args(paths, tmp_path / "out", "--covariance")) == EXIT_BAD_INPUT
    assert "--covariance: needs --anchors" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_square_pixels_summary_says_why_self_calibration_was_not_used(inputs, capsys):
    # The synthetic cameras are on a level arc (near-critical for self-calibration,
    # test_stratified_self_calibration): the summary says the linear frame was kept.
    _, paths, folder = inputs
    code = main(_args(paths, folder / "square", "--cameras", "square-pixels"))
    report = capsys.readouterr().out
    assert code == 0
    assert "square pixels: fy/fx" in report
    assert "note: self-calibration not used" in report and "do not fix" in report
