"""`rigcal target print|show`: printable targets and a summary of a spec."""
from __future__ import annotations

import argparse

import numpy as np

from rigcal.app.cli import Command, Output
from rigcal.targets.printing import layout, write_printable
from rigcal.targets.specs.base import SQUARE_UNIT
from rigcal.targets.specs.loader import builtin_specs, resolve_spec, spec_source


def _add_target_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    printing = sub.add_parser("print", help="write a 1:1 printable target (SVG or PDF)")
    printing.add_argument("spec", help=f"spec file or built-in name ({', '.join(builtin_specs())})")
    printing.add_argument("-o", "--output", required=True, help="out.svg or out.pdf")
    show = sub.add_parser("show", help="summarise a spec: kind, size, features")
    show.add_argument("spec", help="spec file or built-in name")


def _run_target(args: argparse.Namespace) -> int:
    spec = resolve_spec(args.spec)
    if args.action == "print":
        path = write_printable(spec, args.output)
        page = layout(spec)
        print(f"{path}: {spec.name} ({spec.kind}), {page.width_mm:.1f} x {page.height_mm:.1f} mm; "
              "print at 100 % scale")
        return 0
    points = spec.points()
    print(f"{spec.name}: kind {spec.kind}, {len(points)} {spec.feature_type} features "
          f"(from {spec_source(args.spec)})")
    for field, value in spec.fields().items():
        print(f"  {field}: {value}")
    lo, hi = points.min(axis=0), points.max(axis=0)
    squares = spec.length_unit == SQUARE_UNIT          # lengths in squares, size unknown
    unit, scale = ("squares", 1.0) if squares else ("mm", 1000.0)
    print(f"  features span x {lo[0]:.4f}..{hi[0]:.4f}, y {lo[1]:.4f}..{hi[1]:.4f}, "
          f"z {lo[2]:.4f}..{hi[2]:.4f} {'squares' if squares else 'm'}")
    if spec.kind == "multi":   # several boards, poses unknown: each board's own frame
        for board in spec.boards:
            ids = board.point_ids()
            print(f"  board {board.name}: {board.spec.kind}, point ids {ids.min()}..{ids.max()}")
        return 0
    for i, s in enumerate(spec.surfaces()):
        print(f"  surface {i}: {s.size[0] * scale:.1f} x {s.size[1] * scale:.1f} {unit}, "
              f"front normal {np.round(s.front_normal, 3).tolist()}")
    return 0


COMMANDS = (
    Command("target", "print a target 1:1 (SVG/PDF) or show a target spec",
            "rigcal target print aprilgrid_6x6 -o aprilgrid.pdf", _add_target_arguments,
            _run_target, outputs=(Output("output", "-o/--output", "file", actions=("print",)),)),
)
