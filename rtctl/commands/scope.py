"""``rtctl scope``: watch the running rig live in a browser (and Foxglove)."""

from __future__ import annotations

import argparse

from .common import add_command

DESCRIPTION = ("Serve a live scope of a run on localhost: a web page (x with its reference, theta, "
               "force with its clamp, lateness, the mode as bands, faults marked) and a Foxglove "
               "WebSocket that Foxglove and PlotJuggler open. It reads what the daemon records (the "
               "telemetry segments and the event log) and never touches the loop.")


def register(subparsers) -> None:
    scope = add_command(subparsers, "scope", run, help="watch the running rig live in a browser (and Foxglove)",
                        description=DESCRIPTION)
    from ..scope import add_arguments as scope_arguments  # argparse only: the scope's own, once

    scope_arguments(scope)


def run(args: argparse.Namespace) -> int:
    from ..scope import run_scope

    return run_scope(args)
