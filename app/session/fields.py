"""Typed access to a parsed session file (session.yaml, observations.json, views.json, a
stage manifest): every error is a FileFormatError naming the file and the field."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from rigcal.errors import FileFormatError

#: The version of every session file format (session, observations, views, manifests).
FORMAT_VERSION = 1


class Fields:
    """Typed access to a parsed session file (session.yaml, observations.json, views.json,
    a manifest): every error is a FileFormatError naming the file and the field."""

    def __init__(self, source: Path):
        self.source = str(source)

    def fail(self, field: str, message: str):
        raise FileFormatError(message, source=self.source, field=field)

    def get(self, mapping: dict, key: str, field: str, kind: type | tuple[type, ...],
            default=...):
        """mapping[key], which must be of `kind` (bool is not an int); `default` when it
        is absent and a default is given."""
        if key not in mapping:
            if default is not ...:
                return default
            self.fail(field, "is missing")
        value = mapping[key]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        if (isinstance(value, bool) and bool not in kinds) or not isinstance(value, kinds):
            names = " or ".join(_KIND_NAMES.get(k, k.__name__) for k in kinds)
            self.fail(field, f"must be {names}, got {value!r}"[:200])
        return value

    def mapping(self, value, field: str) -> dict:
        if not isinstance(value, dict):
            self.fail(field, f"must be a mapping, got {type(value).__name__}")
        return value

    def header(self, document, expected_format: str) -> dict:
        """The top-level mapping of a `expected_format` file of FORMAT_VERSION: format
        first, then version (a file of another version is refused, not half-understood)."""
        if not isinstance(document, dict) or document.get("format") != expected_format:
            self.fail("format", f"must be a {expected_format!r} file")
        version = self.get(document, "version", "version", int)
        if version != FORMAT_VERSION:
            self.fail("version", f"unsupported version {version} (this rigcal reads version "
                      f"{FORMAT_VERSION})")
        return document

    def index(self, mapping: dict, key: str, field: str, count: int, what: str) -> int:
        """An integer in [0, count): the index of one of `count` `what`s."""
        value = self.get(mapping, key, field, int)
        if not 0 <= value < count:
            self.fail(field, f"{what} {value} does not exist (there are {count}: 0..{count - 1})")
        return value

    def numbers(self, value, field: str, shape: tuple[int, ...]) -> np.ndarray:
        """`value` as a finite float array of exactly `shape`."""
        try:
            array = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            self.fail(field, f"must be numbers of shape {shape}")
        if array.shape != shape:
            self.fail(field, f"must have shape {shape}, got {array.shape}")
        if not np.all(np.isfinite(array)):
            self.fail(field, "must be finite numbers")
        return array


_KIND_NAMES = {str: "a string", int: "an integer", float: "a number", list: "a list",
               dict: "a mapping", bool: "true/false", type(None): "null"}
