"""``rtctl hil``: the simulated rig; everything after ``hil`` goes to the HIL rig's own parser."""

from __future__ import annotations

import argparse

from .common import CliError, add_command


def register(subparsers) -> None:
    hil = add_command(subparsers, "hil", run, help="the simulated rig (hardware in the loop)", add_help=False,
                      description="Everything after 'hil' goes to the HIL rig (rtctl hil --help).")
    hil.add_argument("hil_args", nargs=argparse.REMAINDER)


def run(args: argparse.Namespace) -> int:
    try:
        from hil.cli import main as hil_main
    except ImportError:
        raise CliError("the HIL rig is not available in this build") from None
    return hil_main(args.hil_args, prog="rtctl hil")
