"""``rtctl report``: the case studies and their plots, by default outside the repository."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .common import CliError, add_command


def register(subparsers) -> None:
    report = add_command(subparsers, "report", run, help="write the case studies and their plots",
                         description="Run the book's gains, the shipped controllers and their LQR peers on every "
                                     "plant against the physical limit, and write the case studies with plots, "
                                     "each plant as it finishes (N of 10, with an estimate of the time left). "
                                     "The repository's own are regenerated with --out docs.")
    report.add_argument("--out", default=str(Path.home() / "rtctl-report"),
                        help="directory for case-studies.md and its plots (default: ~/rtctl-report; the "
                             "repository's docs/case-studies.md: --out docs)")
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
    out = Path(args.out).expanduser()
    print(f"rtctl report: writing {out / 'case-studies.md'}, each plant as it finishes", file=sys.stderr)
    def say(what: str) -> None:  # an activity ("furuta: tuned ...") or a milestone, a sentence
        print(f"  {what}" if what.endswith(".") else f"  {what} ...", file=sys.stderr, flush=True)

    path = build_report(out, progress=say, names=names, limit=not args.no_limit)
    print(f"wrote {path} and its plots in {path.parent / 'case-studies'}")
    return 0
