"""rigcal's exception types.

Library code raises these (or ValueError/TypeError) and never exits the process;
the command line maps InputError to exit code 2 and anything else to 1.
"""
from __future__ import annotations


class RigcalError(Exception):
    """Base class of every error rigcal raises on purpose."""


class InputError(RigcalError, ValueError):
    """Bad user input: a wrong argument, file or field.

    `source` names the argument or file, `line` (1-based) and `field` (a dotted
    path such as "cameras[1].params") locate the problem inside a file.
    """

    def __init__(self, message: str, *, source: str | None = None,
                 line: int | None = None, field: str | None = None):
        self.source, self.line, self.field = source, line, field
        where = ""
        if source is not None:
            where = str(source) + (f":{line}" if line is not None else "")
            where += ": "
        if field is not None:
            where += f"field '{field}': "
        super().__init__(where + message)
        self.message = message


class FileFormatError(InputError):
    """A file that cannot be read as the format it claims (or should) be."""


#: Names a message lists before it says "and N more".
MAX_NAMED = 6


def listed(names, *, limit: int = MAX_NAMED) -> str:
    """'a, b, c' for a message: at most `limit` names, then "and N more"."""
    names = [str(n) for n in names]
    shown = ", ".join(names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")
