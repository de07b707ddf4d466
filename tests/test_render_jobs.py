"""`rigcal render --jobs`: parallel rendering gives the very same images."""
from __future__ import annotations

from rigcal.app.cli import main


def test_parallel_render_is_byte_identical(tmp_path):
    for jobs in (1, 2):
        assert main(["render", "--preset", "personnaz", "--positions", "1", "--jobs", str(jobs),
                     "-o", str(tmp_path / f"jobs{jobs}")]) == 0
    one = sorted((tmp_path / "jobs1" / "images").rglob("*.png"))
    assert len(one) == 2
    for path in one:
        other = tmp_path / "jobs2" / path.relative_to(tmp_path / "jobs1")
        assert path.read_bytes() == other.read_bytes(), path.name


def test_bad_jobs_is_bad_input(tmp_path, capsys):
    assert main(["render", "--preset", "personnaz", "--positions", "1", "--jobs", "0",
                 "-o", str(tmp_path)]) == 2
    assert "--jobs" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # refused before writing anything
