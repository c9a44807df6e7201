"""``python -m hil.netns [--join PID] -- CMD ...``: run CMD in a fresh network namespace with
loopback multicast (for python-can's ``udp_multicast``), or in the namespace of a running
process, e.g. a rig and a controller in one namespace:
``python -m hil.netns -- sh -c 'python -m hil -c hil.toml & rtctl daemon --config rig.toml'``.

The namespaces themselves are :mod:`firmware_protocol.netns` (both sides use them).
"""

from __future__ import annotations

import argparse
import os
import sys

from firmware_protocol.netns import NetnsError, enter_private_netns, join_namespace_of


def main(argv: list[str] | None = None) -> int:
    """``python -m hil.netns [--join PID] -- CMD ...``: exec CMD inside a private (or PID's) namespace."""
    parser = argparse.ArgumentParser(
        prog="python -m hil.netns",
        description="Run a command in a fresh network namespace with loopback multicast (for python-can "
                    "udp_multicast), or in the namespace of a running process. Needs root. Children of the "
                    "command inherit the namespace; it disappears when the last of them exits.",
    )
    parser.add_argument("--join", type=int, metavar="PID", help="enter the namespace of process PID instead")
    parser.add_argument("command", nargs=argparse.REMAINDER, help="-- CMD [ARGS...]")
    args = parser.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        parser.error("give the command to run after --")
    try:
        if args.join is not None:
            join_namespace_of(args.join)
        else:
            enter_private_netns()
    except (NetnsError, OSError) as exc:
        print(f"hil.netns: {exc}", file=sys.stderr)
        return 1
    try:
        os.execvp(command[0], command)
    except OSError as exc:
        print(f"hil.netns: cannot run {command[0]}: {exc.strerror}", file=sys.stderr)
        return 127
    return 0  # not reached: execvp replaced the process


if __name__ == "__main__":
    sys.exit(main())
