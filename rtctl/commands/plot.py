"""``rtctl plot``: plot a run of the daemon."""

from __future__ import annotations

import argparse

from .common import CliError, add_command, check_output_path, user_message

DESCRIPTION = ("States (with the reference under x), force and timing of a daemon run, in SI units: "
               "each arming after the last on one time axis, modes as bands, the clamp and the "
               "limits dashed, every FAULT with its reason and every event at its cycle.")


def register(subparsers) -> None:
    plot = add_command(subparsers, "plot", run, help="plot a run of the daemon", description=DESCRIPTION)
    plot.add_argument("log", metavar="RUN", help="a run directory (or its latest link), a segment, or a .npz")
    plot.add_argument("--out", required=True, metavar="PNG", help="the image to write")


def run(args: argparse.Namespace) -> int:
    check_output_path(args.out, "--out", image=True)
    from ..plot import plot_log

    try:
        print(plot_log(args.log, args.out))
    except (FileNotFoundError, ValueError, KeyError) as exc:
        raise CliError(user_message(exc)) from None
    except OSError as exc:
        raise CliError(f"{args.log}: cannot read or write: {exc.strerror or exc}") from None
    return 0
