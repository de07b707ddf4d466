"""Start-up time of the `rigcal` command: lazy command index vs importing every module.

    .venv/bin/python -m bench.cli

"eager" replays the start-up before the lazy index (every command module imported,
then the parser built); "lazy" is `python -m rigcal ...` as shipped.  Both run in
one interleaved loop; the table gives the minimum wall-clock and the child CPU
time of that same run.
"""
from __future__ import annotations

import resource
import subprocess
import sys
import time

EAGER = ("import sys; from rigcal.app import cli; cli.registered_commands(); "
         "sys.exit(cli.main(sys.argv[1:]))")
CASES = (("--help",), ("render", "--help"), ("models", "--help"))


def _run_once(argv: list[str]) -> tuple[float, float]:
    """(wall seconds, child CPU seconds) of one run of argv."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def bench_cli_startup(*, repeats: int = 5) -> str:
    """Markdown table: best of `repeats` wall/CPU times, eager vs lazy, per command line."""
    rows = ["| command line | eager wall s | lazy wall s | eager/lazy | eager CPU s | "
            "lazy CPU s |", "|---|---|---|---|---|---|"]
    for case in CASES:
        best = {"eager": (float("inf"),) * 2, "lazy": (float("inf"),) * 2}
        for _ in range(repeats):  # interleaved, so both see the same load
            for kind, prefix in (("eager", [sys.executable, "-c", EAGER]),
                                 ("lazy", [sys.executable, "-m", "rigcal"])):
                best[kind] = min(best[kind], _run_once(prefix + list(case)))
        (eager_wall, eager_cpu), (lazy_wall, lazy_cpu) = best["eager"], best["lazy"]
        rows.append(f"| rigcal {' '.join(case)} | {eager_wall:.2f} | {lazy_wall:.2f} | "
                    f"{eager_wall / lazy_wall:.1f} | {eager_cpu:.2f} | {lazy_cpu:.2f} |")
    return f"### `rigcal` start-up (best of {repeats})\n\n" + "\n".join(rows) + "\n"


if __name__ == "__main__":
    print(bench_cli_startup())
