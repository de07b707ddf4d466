"""Progress bars for long stages: progress(done, total) callables."""
from __future__ import annotations

import sys
from typing import Callable, TextIO

Progress = Callable[[int, int], None]


class ProgressBar:
    """progress(done, total) → a bar on stderr (redrawn on a terminal, else at the end)."""

    WIDTH = 30

    def __init__(self, label: str, stream: TextIO | None = None):
        self.label, self.stream = label, stream or sys.stderr

    def __call__(self, done: int, total: int) -> None:
        tty = self.stream.isatty()
        if not tty and done != total:
            return
        filled = self.WIDTH * done // max(total, 1)
        self.stream.write(f"{chr(13) if tty else ''}  {self.label} [{'#' * filled}"
                          f"{'.' * (self.WIDTH - filled)}] {done}/{total}")
        if done == total:
            self.stream.write("\n")
        self.stream.flush()


def no_progress(done: int, total: int) -> None:
    """A progress callable that shows nothing."""
