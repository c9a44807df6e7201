"""The ``rtctl`` command line: wiring only. Each command's arguments and work are in a module
of :mod:`rtctl.commands` (``register(subparsers)``, ``run(args)``); here the parser is put
together from them, and :func:`main` runs the one asked for.

One convention for every command: bad usage or configuration gives one line
``rtctl: error: ...`` on stderr and exit status 2 (before any work: output paths
are checked first); a request that is refused, or a run that fails what it was
asked to do (``rtctl sim`` that does not converge), exits 1 with the reason on
stderr, and its result still on stdout (JSON with ``--json``). Never a traceback.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
from typing import Callable, Sequence

from .commands.common import EXIT_USAGE, CliError, HelpFormatter

DESIGN_TOOLS = ("sympy", "scipy", "casadi")  # rtctl[design]: a lean install lacks them

# The command modules are imported where they are used, not here: ``rtctl ctl`` (a status call
# under ``watch``) needs neither them, ``plants`` nor the full parser (main's short way to the
# ctl parser alone), and ``rtctl hil`` only its own.


def threading_main() -> bool:
    """Signal handlers can be installed only from the main thread (tests call main() from others)."""
    return threading.current_thread() is threading.main_thread()


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("rtctl")
    except PackageNotFoundError:  # pragma: no cover - run from a source tree without installing
        return "unknown (not installed)"


class _VersionAction(argparse.Action):
    """``--version``: the installed version, looked up only when asked (importlib.metadata
    is not free, and every other command, ``rtctl ctl status`` among them, would pay it)."""

    def __init__(self, option_strings: Sequence[str], dest: str = argparse.SUPPRESS, **kwargs) -> None:
        super().__init__(option_strings, dest=dest, default=argparse.SUPPRESS, nargs=0,
                         help="show program's version number and exit", **kwargs)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values, option_string=None):
        print(f"{parser.prog} {_version()}")  # on stdout, as argparse's own version action
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rtctl",
        description="Real-time block backstepping controller for underactuated lab rigs.",
        epilog="Exit status: 0 done; 1 refused, or the run failed what it was asked (the reason on stderr); "
               "2 usage or configuration error.",
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--version", action=_VersionAction)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    # The commands, one module each, in the order `rtctl --help` lists them: a new command is
    # its module named once more in this import and in the tuple below.
    from .commands import bench, build, ctl, daemon, demo, export, hil, plot, profile, report, robust, scope, sim, tune

    for command in (sim, tune, robust, report, daemon, build, ctl, demo, plot, export, scope, hil, profile, bench):
        command.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from .runtime.daemon_signals import StartupInterrupted  # light: the signal handling, nothing else

    argv = list(sys.argv[1:] if argv is None else argv)
    stop_signals = None
    asks_help = bool({"-h", "--help", "--help-config"} & set(argv))  # prints and exits: nothing starts
    if argv[:1] == ["daemon"] and not asks_help and threading_main():
        # Before anything else: a SIGTERM during start-up must end it cleanly, never
        # by the default action half-way through (rtctl.runtime.daemon.StopSignals).
        from .runtime.daemon_signals import install_stop_signals

        stop_signals = install_stop_signals()
        print(f"rtctl daemon: starting (pid {os.getpid()})", file=sys.stderr, flush=True)
    if argv[:1] == ["hil"]:
        # everything after 'hil' belongs to the HIL rig's own parser (its --help included)
        from .commands import hil

        func: Callable[[argparse.Namespace], int] | None = hil.run
        args = argparse.Namespace(hil_args=argv[1:])
    else:
        try:
            if argv[:1] == ["ctl"]:  # the short way: a status call under `watch` pays for nothing else
                from .commands import ctl

                parser = ctl.parser()
                args = parser.parse_args(argv[1:])
            else:
                parser = build_parser()
                args = parser.parse_args(argv)
        except StartupInterrupted:  # a signal while the arguments were read: nothing was sent yet
            print("rtctl daemon: stopped by a signal during start-up; nothing was sent to the driver", file=sys.stderr)
            return 0
        func = getattr(args, "func", None)
        if func is None:
            parser.print_help(sys.stderr)
            return EXIT_USAGE
    if stop_signals is not None:
        args.stop_signals = stop_signals
    args.argv = argv  # what was asked for: ``rtctl tune`` records it in the certificate
    try:
        return func(args)
    except CliError as exc:
        print(f"rtctl: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except ModuleNotFoundError as exc:
        if (exc.name or "").split(".")[0] not in DESIGN_TOOLS:
            raise
        print(f"rtctl: error: rtctl {argv[0]} needs the design tools and {exc.name} is not installed: "
              f"pip install 'rtctl[design]'", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("rtctl: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
