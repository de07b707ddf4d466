"""The YAML fields of a target-spec kind: Field (name, Kalibr's aliases, parser, default)
and the parsers, each an InputError naming the field for a value outside its limits."""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable

from rigcal.errors import InputError

REQUIRED = "<required>"


@dataclasses.dataclass(frozen=True)
class Field:
    """One YAML field of a spec kind: its name, aliases (Kalibr's names), parser, default.

    kalibr: Kalibr's own target file must give it (its parser requires it), so a Kalibr
    file without it is refused rather than read with rigcal's default.
    """

    name: str
    parse: Callable[[Any, str], Any]
    default: Any = None          # REQUIRED: the field must be given
    aliases: tuple[str, ...] = ()
    is_length: bool = False
    kalibr: bool = False


#: Most features along one side of a grid target (a 1000 x 1000 grid is already 10^6 points).
MAX_GRID_SIDE = 1000
#: Lengths (metres, after `units`) outside this range are a unit mix-up or a damaged file,
#: not a target: 1 um marks, 1 km boards; also the bound on CamCal setup coordinates.
MIN_LENGTH_M, MAX_LENGTH_M = 1e-6, 1e3


def shown(value: Any, limit: int = 60) -> str:
    """repr(value), cut to `limit` characters (a damaged file may hold a huge value)."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _number(value) -> float | None:
    """`value` as a finite float if it is a YAML number (not a bool), else None."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        number = float(value)
    except OverflowError:       # an integer beyond the float range
        return None
    return number if math.isfinite(number) else None


def _not_a_number(value) -> str:
    """'got <value>' for a value that should be a number, with YAML 1.1's trap spelled out:
    1e-3 (an exponent without a sign) and quoted numbers are text."""
    hint = ""
    if isinstance(value, str):
        try:
            float(value)
            hint = (" (text, not a number: YAML reads quoted numbers and exponents without a "
                    "sign, like 1e-3, as text; write 0.001 or 1.0e-3)")
        except ValueError:
            pass
    return f"got {shown(value)}{hint}"


def parse_positive_int(minimum: int = 1, maximum: int = MAX_GRID_SIDE):
    def parse(value, name):
        if isinstance(value, bool) or not isinstance(value, int) or not \
                minimum <= value <= maximum:
            raise InputError(f"must be an integer in {minimum}..{maximum}, "
                             f"{_not_a_number(value)}", field=name)
        return value
    return parse


def parse_positive_float(value, name):
    number = _number(value)
    if number is None or number <= 0:
        raise InputError(f"must be a positive finite number, {_not_a_number(value)}",
                         field=name)
    return number


def parse_non_negative_float(value, name):
    number = _number(value)
    if number is None or number < 0:
        raise InputError(f"must be a finite number >= 0, {_not_a_number(value)}", field=name)
    return number


def parse_boolean(value, name):
    if not isinstance(value, bool):
        raise InputError(f"must be true or false, got {shown(value)}", field=name)
    return value


def parse_family(value, name):
    if not isinstance(value, str) or value.lower() not in ("36h11", "t36h11", "tag36h11"):
        raise InputError(f"only the tag36h11 family is supported, got {shown(value)}",
                         field=name)
    return "36h11"


def parse_text(value, name):
    if not isinstance(value, str) or not value:
        raise InputError(f"must be a non-empty string, got {shown(value)}", field=name)
    return value


def check_length(metres: float, name: str) -> None:
    """InputError unless a length (m) is 0 (margins) or within MIN_LENGTH_M..MAX_LENGTH_M."""
    if metres != 0 and not MIN_LENGTH_M <= metres <= MAX_LENGTH_M:
        raise InputError(f"{metres:g} m is not a target's size (between {MIN_LENGTH_M:g} and "
                         f"{MAX_LENGTH_M:g} m; check `units`)", field=name)
