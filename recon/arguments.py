"""Errors of the recon library re-named for the command line.

The library's InputErrors name its arguments ("pixels", "max_draws", "stereo"); on the
command line those come from a file or an option, which the message must name instead.
"""
from __future__ import annotations

import contextlib
from typing import Iterator, Mapping

from rigcal.errors import InputError


@contextlib.contextmanager
def renamed_sources(names: Mapping[str, str], *, default: str | None = None) -> Iterator[None]:
    """Re-raises an InputError whose source is a key of `names` (a library argument)
    naming names[source] (a file or an option) instead; any other source is renamed
    `default` when given.  Type, line and field are kept."""
    try:
        yield
    except InputError as exc:
        name = names.get(exc.source, default)
        if name is None or name == exc.source:
            raise
        raise type(exc)(exc.message, source=name, line=exc.line, field=exc.field) from None
