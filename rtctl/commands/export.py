"""``rtctl export``: convert a run to MCAP, CSV or MATLAB for other tools."""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import CliError, add_command

DESCRIPTION = ("Write a run directory's telemetry and events in a format other tools open: MCAP "
               "(Foxglove, PlotJuggler) with a JSON schema per channel, CSV with a header of names "
               "and units, or a MATLAB .mat. Streams the segments; nothing is loaded whole.")


def register(subparsers) -> None:
    export = add_command(subparsers, "export", run, help="convert a run to MCAP, CSV or MATLAB for other tools",
                         description=DESCRIPTION)
    export.add_argument("run", metavar="RUN", help="a run directory (or its latest link) or one segment stem")
    fmt = export.add_mutually_exclusive_group(required=True)
    fmt.add_argument("--mcap", dest="format", action="store_const", const="mcap", help="one .mcap file")
    fmt.add_argument("--csv", dest="format", action="store_const", const="csv",
                     help="a telemetry .csv and an events .csv")
    fmt.add_argument("--mat", dest="format", action="store_const", const="mat", help="a MATLAB v5 .mat per segment")
    export.add_argument("--out", metavar="PATH", help="the file (or, for --csv, the stem) to write; default: beside "
                                                      "the run, named after it")


def run(args: argparse.Namespace) -> int:
    from ..export import ExportError, export_run

    try:
        for path in export_run(Path(args.run), args.format, Path(args.out) if args.out else None):
            print(path)
    except ExportError as exc:
        raise CliError(str(exc)) from None
    return 0
