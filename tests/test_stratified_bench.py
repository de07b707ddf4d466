"""The stratified benchmark's tables build (tiny settings; the numbers are `make bench`'s)."""
from __future__ import annotations

from bench import stratified as bench_stratified


def test_synthetic_table_has_a_row_per_seed_and_method():
    table = bench_stratified.bench_synthetic(seeds=1, views=5, max_draws=30)
    rows = [line for line in table.splitlines() if line.startswith("| seed")]
    assert len(rows) == 2 and "joint" in rows[0] and "vanishing-points" in rows[1]
    assert "found" in rows[0]


def test_eq3_table_compares_both_routes():
    table = bench_stratified.bench_eq3(seeds=1, views=5, max_draws=30, noises=(0.5,))
    rows = [line for line in table.splitlines() if line.startswith("| 0.5 |")]
    assert [row.split(" | ")[2] for row in rows] == list(bench_stratified.pj.BASIS_CAMERAS)
