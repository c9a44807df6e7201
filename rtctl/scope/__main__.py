"""``python -m rtctl.scope RUN --port P --foxglove-port F ...``: the scope as its own process
(the daemon starts it so when its config asks for a live view); the same arguments as
``rtctl scope``."""

from __future__ import annotations

import argparse
import sys

from . import add_arguments, run_scope


def main(argv: list[str] | None = None) -> int:
    parser = add_arguments(argparse.ArgumentParser(
        prog="python -m rtctl.scope", description="Serve a live scope of a run (a web page and a Foxglove "
                                                  "WebSocket) on localhost; it only reads the run's files."))
    return run_scope(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
