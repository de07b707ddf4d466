"""The one reader of the whitespace-separated tables recon reads (mrcal's vnlog).

    #!/usr/bin/env vnl-filter         optional, before the header
    # camera point x y                the header: the first other '#' line names the columns
    ## a comment                      '##' lines, later '#' lines and '# ...' after a row
    left p0 312.25 240.5              one row: as many fields as the header names
    left p1 - -                       '-' is vnlog's missing value

Columns may come in any order and the header may name more columns than a reader
needs.  Files without a header (VGG's geometry files, Strecha's .camera) are read
with header=False: the columns are then positional (read_table, read_array for a
table of numbers only) or the file is a flat list of numbers (read_numbers).

Every error is a FileFormatError naming the file, the 1-based line (lines are
counted at '\\n', as editors count them) and the column: the file is not UTF-8, a
row has the wrong number of fields, a field is not a number or an integer, a
number is NaN, infinite or beyond MAX_MAGNITUDE, an integer is out of its range,
or a key (e.g. view and point) is given twice.
"""
from __future__ import annotations

import dataclasses
import math
import os
from typing import Hashable, Iterator, NamedTuple, NoReturn, Sequence

import numpy as np

from rigcal.errors import FileFormatError
from rigcal.fileio import read_text

#: vnlog's missing value.
MISSING = "-"
#: Largest magnitude of a number read from a table.  1e308 is finite, but its square
#: (every solver forms squares and products of coordinates) is not; no pixel, metre
#: or camera-matrix entry a user measures comes near 1e9.
MAX_MAGNITUDE = 1e9
#: Largest integer (ids, views, positions) read from a table: int32 holds it.
MAX_INTEGER = 2**31 - 1


class Row(NamedTuple):
    """One data row: line (1-based) and fields in the order of the requested columns."""

    line: int
    fields: tuple[str, ...]


@dataclasses.dataclass(frozen=True)
class Table:
    """Rows of a table; its methods convert fields, naming file, line and column on error.

    source   the file, as given
    columns  (C,) the requested column names, the order of every Row.fields
    rows     (R,) Row, file order
    Iterating a Table yields its rows; len() is their count.
    """

    source: str
    columns: tuple[str, ...]
    rows: tuple[Row, ...]

    def __iter__(self) -> Iterator[Row]:
        return iter(self.rows)

    def __len__(self) -> int:
        return len(self.rows)

    def fail(self, message: str, *, line: int | None = None,
             column: str | None = None) -> NoReturn:
        """Raises FileFormatError naming this table's file, `line` and `column`."""
        raise FileFormatError(message, source=self.source, line=line, field=column)

    def text(self, row: Row, column: str) -> str:
        """The raw field of `column` in `row`."""
        return row.fields[self.columns.index(column)]

    def number(self, row: Row, column: str, *, limit: float = MAX_MAGNITUDE) -> float:
        """The field as a finite float with |value| <= limit."""
        text = self.text(row, column)
        try:
            value = float(text)
        except ValueError:
            self.fail(f"'{text}' is not a number", line=row.line, column=column)
        if not math.isfinite(value):
            self.fail(f"must be a finite number, got '{text}'", line=row.line, column=column)
        if abs(value) > limit:
            self.fail(f"'{text}' is out of range (|value| <= {limit:g})", line=row.line,
                      column=column)
        return value

    def integer(self, row: Row, column: str, *, minimum: int = 0,
                maximum: int = MAX_INTEGER, meaning: str = "") -> int:
        """The field as an integer in [minimum, maximum].  `meaning` (e.g. "a stereo
        rig: camera 0 or 1") explains the range in messages."""
        text = self.text(row, column)
        try:
            value = int(text)
        except ValueError:
            self.fail(f"'{text}' is not an integer", line=row.line, column=column)
        why = f" ({meaning})" if meaning else ""
        if value < minimum:
            self.fail(f"must be >= {minimum}, got {value}{why}", line=row.line, column=column)
        if value > maximum:
            self.fail(f"must be <= {maximum}, got {value}{why}", line=row.line, column=column)
        return value

    def check_unique(self, keys: Sequence[Hashable], columns: Sequence[str]) -> None:
        """Refuses a key (one per row, the values of `columns`) given on two rows."""
        first: dict = {}
        for row, key in zip(self.rows, keys):
            if key in first:
                values = key if isinstance(key, tuple) else (key,)
                named = ", ".join(f"{c} {v}" for c, v in zip(columns, values))
                self.fail(f"{named} appears twice (first on line {first[key]})",
                          line=row.line)
            first[key] = row.line


def _lines(text: str, first_line: int) -> Iterator[tuple[int, str]]:
    """(line number, text without surrounding blanks) of every line of `text`."""
    for number, line in enumerate(text.removeprefix("\ufeff").split("\n"), start=first_line):
        yield number, line.strip()


def _header(names: list[str], table: Table, line: int) -> list[int]:
    """Positions of the requested columns among the header's names."""
    expected = "# " + " ".join(table.columns)
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        table.fail(f"header names {' '.join(repeated)} twice; expected '{expected}'",
                   line=line)
    missing = [c for c in table.columns if c not in names]
    if missing:
        table.fail(f"header lacks column(s) {' '.join(missing)}; expected '{expected}'",
                   line=line)
    return [names.index(c) for c in table.columns]


def read_table(path: str | os.PathLike, columns: Sequence[str], *, what: str = "rows",
               header: bool = True) -> Table:
    """The rows of the table at `path` with the fields of `columns` (module doc).

    what    plural noun of the rows ("tracks", "matches"), for the messages
    header  False for a file without a header: `columns` are then its columns in order
    Raises FileFormatError (InputError when unreadable) naming file and line; a table
    without rows is refused.
    """
    return parse_table(read_text(path, what=f"{what} table"), columns, source=str(path),
                       what=what, header=header)


def parse_table(text: str, columns: Sequence[str], *, source: str, what: str = "rows",
                header: bool = True, first_line: int = 1) -> Table:
    """read_table of `text` read from `source`, whose first line is line `first_line`
    of the file (a table inside a file, e.g. an ASCII PLY's body)."""
    shell = Table(source, tuple(columns), ())
    positions = None if header else list(range(len(columns)))
    width = len(columns)
    rows = []
    for number, line in _lines(text, first_line):
        if line.startswith("#"):
            if positions is None and not line.startswith(("##", "#!")):
                names = line[1:].split()
                positions, width = _header(names, shell, number), len(names)
            continue
        fields = line.split("#", 1)[0].split()
        if not fields:
            continue
        if positions is None:
            shell.fail(f"data before the header '# {' '.join(columns)}'", line=number)
        if len(fields) != width:
            shell.fail(f"has {len(fields)} fields, the {'header' if header else 'format'} "
                       f"{width}", line=number)
        rows.append(Row(number, tuple(fields[k] for k in positions)))
    if positions is None:
        shell.fail(f"no header; expected '# {' '.join(columns)}'")
    if not rows:
        shell.fail(f"has no rows: no {what}")
    return dataclasses.replace(shell, rows=tuple(rows))


def read_array(path: str | os.PathLike, columns: Sequence[str], *, what: str = "rows",
               header: bool = True, rows: int | None = None,
               limit: float = MAX_MAGNITUDE) -> np.ndarray:
    """(R, C) floats of a table whose every field is a number (read_table, then
    Table.number); exactly `rows` rows when given."""
    table = read_table(path, columns, what=what, header=header)
    if rows is not None and len(table) != rows:
        table.fail(f"has {len(table)} rows, expected {rows}")
    return np.array([[table.number(row, c, limit=limit) for c in table.columns]
                     for row in table]).reshape(len(table), len(table.columns))


def read_numbers(path: str | os.PathLike, count: int, *, what: str = "numbers",
                 limit: float = MAX_MAGNITUDE) -> list[float]:
    """The `count` whitespace-separated numbers of a headerless file (any line breaks,
    '#' comments), each finite with |value| <= limit; errors name file and line."""
    source = str(path)
    values = []
    for number, line in _lines(read_text(path, what=what), 1):
        for field in line.split("#", 1)[0].split():
            # A one-field table per number: its column names the number's position.
            table = Table(source, (f"number {len(values) + 1}",), ())
            if len(values) == count:
                table.fail(f"has more than {count} numbers", line=number)
            values.append(table.number(Row(number, (field,)), table.columns[0], limit=limit))
    if len(values) != count:
        raise FileFormatError(f"has {len(values)} numbers, expected {count} (truncated?)",
                              source=source)
    return values
