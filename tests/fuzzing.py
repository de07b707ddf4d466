"""Mutations of valid input files, as Hypothesis strategies (for tests/test_fuzz_inputs.py).

A damaged file is what a user really hands rigcal: a truncated copy, a flipped byte, a
non-UTF-8 editor's save, a hand edit that put text where a number goes, NaN or 1e308 from a
broken exporter, a deleted or repeated line.  Each strategy takes the bytes of one valid file
and draws 1-3 such faults, at the byte level or in the file's own structure (JSON and YAML
trees, whitespace-separated tables), so most mutants stay parseable and reach the validation
behind the parser, not only the parser.
"""
from __future__ import annotations

import json
import math
from typing import Any, Callable

import yaml
from hypothesis import strategies as st

#: Values that a damaged or hand-edited file puts where another value was.
POISON_VALUES: tuple[Any, ...] = (
    None, True, False, 0, -1, 1, 7, 2**31, 10**40, -10**40, 0.5, -0.0, 1e-300, 1e308,
    -1e308, math.nan, math.inf, -math.inf, "", "x", "\u00e9", "1", "nan", [], {}, [1.0, 2.0],
    [[1.0, 2.0], [3.0]], {"x": 1}, [None], "-",
)

#: Tokens that a damaged table holds where a number was.
POISON_TOKENS: tuple[str, ...] = (
    "nan", "NaN", "inf", "-inf", "1e308", "-1e308", "1e40", "0", "-1", "-0", "0.5", "x", "-",
    "1,5", "0x10", "\u00e9", "1e-320", "99999999999999999999", "#",
)

#: Byte strings that are not UTF-8 or that no text format expects.
BAD_BYTES: tuple[bytes, ...] = (b"\xff", b"\xfe\xff", b"\xc3", b"\x00", b"\x80abc", b"\r",
                                b"\xef\xbb\xbf", b"\n\n\n")

Path_ = tuple  # a path into a JSON/YAML tree: keys and list indices


# ----------------------------------------------------------------------------- bytes

@st.composite
def byte_faults(draw, data: bytes) -> bytes:
    """`data` with one byte-level fault: truncated, a byte flipped, bytes inserted,
    a range deleted or repeated."""
    size = len(data)
    at = draw(st.integers(0, max(size - 1, 0)))
    kind = draw(st.sampled_from(("truncate", "flip", "insert", "delete", "repeat")))
    if kind == "truncate":
        return data[:at]
    if kind == "flip" and size:
        return data[:at] + bytes([data[at] ^ draw(st.integers(1, 255))]) + data[at + 1:]
    if kind == "insert":
        return data[:at] + draw(st.sampled_from(BAD_BYTES)) + data[at:]
    end = min(size, at + draw(st.integers(1, 64)))
    if kind == "delete":
        return data[:at] + data[end:]
    return data[:end] + data[at:end] + data[end:]


# ----------------------------------------------------------------------------- trees

def tree_paths(node: Any, prefix: Path_ = ()) -> list[Path_]:
    """Every path into a parsed JSON/YAML tree (the root is ())."""
    paths = [prefix]
    if isinstance(node, dict):
        for key, value in node.items():
            paths += tree_paths(value, prefix + (key,))
    elif isinstance(node, list):
        for index, value in enumerate(node):
            paths += tree_paths(value, prefix + (index,))
    return paths


def _parent(tree: Any, path: Path_) -> Any:
    for key in path[:-1]:
        tree = tree[key]
    return tree


def _copy(tree: Any) -> Any:
    return json.loads(json.dumps(tree))   # a deep copy that keeps only JSON types


@st.composite
def tree_fault(draw, tree: Any, paths: list[Path_] | None = None) -> Any:
    """A deep copy of `tree` with one structural fault: a value replaced by a poison value,
    a key deleted, an unknown key added, a list element repeated or removed.  `paths`:
    tree_paths(tree), when the caller has it already."""
    path = draw(st.sampled_from(paths if paths is not None else tree_paths(tree)))
    if not path:
        return draw(st.sampled_from(POISON_VALUES))
    tree = _copy(tree)
    parent, key = _parent(tree, path), path[-1]
    kind = draw(st.sampled_from(("replace", "replace", "replace", "delete", "extra",
                                 "repeat")))
    if kind == "delete":
        del parent[key]
    elif kind == "extra" and isinstance(parent, dict):
        parent["unexpected_field"] = draw(st.sampled_from(POISON_VALUES))
    elif kind == "repeat" and isinstance(parent, list):
        parent.insert(key, _copy(parent[key]))
    else:
        parent[key] = draw(st.sampled_from(POISON_VALUES))
    return tree


def _dump_json(tree: Any) -> bytes:
    return json.dumps(tree, indent=1).encode()   # NaN/Infinity written as a broken tool would


def _dump_yaml(tree: Any) -> bytes:
    return yaml.safe_dump(tree, sort_keys=False).encode()


def structured(parse: Callable[[bytes], Any], dump: Callable[[Any], bytes]):
    """Strategy factory: data -> mutants of `data` made by 1-3 tree faults, each mutant
    serialized with `dump` (`data` is parsed once, not per example)."""

    def mutants(data: bytes) -> st.SearchStrategy[bytes]:
        original = parse(data)
        paths = tree_paths(original)

        @st.composite
        def draw_mutant(draw) -> bytes:
            tree = draw(tree_fault(original, paths))
            for _ in range(draw(st.integers(0, 2))):
                tree = draw(tree_fault(tree))
            return dump(tree)

        return draw_mutant()

    return mutants


json_faults = structured(lambda data: json.loads(data), _dump_json)
yaml_faults = structured(lambda data: yaml.safe_load(data), _dump_yaml)


# ----------------------------------------------------------------------------- tables

@st.composite
def table_faults(draw, data: bytes) -> bytes:
    """`data` (a whitespace-separated text table) with 1-3 faults: a token replaced by a
    poison token, a token deleted or added, a line deleted, repeated or swapped."""
    lines = data.decode().split("\n")
    for _ in range(draw(st.integers(1, 3))):
        if not lines:
            break
        row = draw(st.integers(0, len(lines) - 1))
        tokens = lines[row].split()
        kind = draw(st.sampled_from(("token", "token", "token", "drop-token", "add-token",
                                     "drop-line", "repeat-line", "swap-lines")))
        if kind in ("token", "drop-token", "add-token") and tokens:
            at = draw(st.integers(0, len(tokens) - 1))
            if kind == "token":
                tokens[at] = draw(st.sampled_from(POISON_TOKENS))
            elif kind == "drop-token":
                del tokens[at]
            else:
                tokens.insert(at, draw(st.sampled_from(POISON_TOKENS)))
            lines[row] = " ".join(tokens)
        elif kind == "drop-line":
            del lines[row]
        elif kind == "repeat-line":
            lines.insert(row, lines[row])
        elif kind == "swap-lines":
            other = draw(st.integers(0, len(lines) - 1))
            lines[row], lines[other] = lines[other], lines[row]
    return "\n".join(lines).encode()


def mutants_of(data: bytes, structure) -> st.SearchStrategy[bytes]:
    """Mutants of one valid file: structural faults (3 in 4) or byte faults (1 in 4)."""
    return st.one_of(structure(data), structure(data), structure(data), byte_faults(data))
