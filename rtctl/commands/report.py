"""``rtctl report``: regenerate docs/case-studies.md and its plots."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .common import CliError, add_command


def register(subparsers) -> None:
    report = add_command(subparsers, "report", run, help="regenerate docs/case-studies.md and its plots",
                         description="Run the book's gains, the shipped controllers and their LQR peers on every "
                                     "plant against the physical limit, and write the case studies with plots.")
    report.add_argument("--out", default="docs", help="directory for case-studies.md")
    report.add_argument("--plants", help="comma-separated plants (default: all); in an existing "
                        "case-studies.md only their sections are replaced")
    report.add_argument("--no-limit", action="store_true", help="skip the physical limit (trajectory optimisation)")


def run(args: argparse.Namespace) -> int:
    import plants

    from ..report import build_report

    names = tuple(args.plants.split(",")) if args.plants else None
    unknown = [n for n in names or () if n not in plants.NAMES]
    if unknown:
        raise CliError(f"unknown plant {unknown[0]!r}; choose from: {', '.join(plants.NAMES)}")
    path = build_report(Path(args.out), progress=lambda what: print(f"  {what} ...", file=sys.stderr), names=names,
                        limit=not args.no_limit)
    print(f"wrote {path} and its plots in {path.parent / 'case-studies'}")
    return 0
