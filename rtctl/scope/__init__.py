"""``rtctl scope``: the live view of a running rig, a web page and a Foxglove WebSocket.

It reads what the daemon records (the open telemetry segment, ``events.jsonl``) and
never talks to the loop: the loop does not know it is there. ``run_scope`` is the
command (``rtctl scope`` and ``python -m rtctl.scope``, which the daemon starts as a
child when its config asks for a live view); docs/live-view.md says how to watch.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from ..runtime.daemon_signals import SignalFlag

__all__ = ["add_arguments", "resolve_run", "run_scope"]


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The scope's arguments, as ``rtctl scope`` has them (``python -m rtctl.scope``)."""
    parser.add_argument("run", metavar="RUN", nargs="?",
                        help="a run directory, or <telemetry.path>/latest to follow each new run (default: "
                             "--config's <telemetry.path>/latest, else runs/latest)")
    parser.add_argument("--config", help="rig configuration: the run to follow and the loop's CPU")
    parser.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1: this PC only)")
    parser.add_argument("--port", type=int, default=8080, help="the web page's port (default 8080; 0 picks one)")
    parser.add_argument("--foxglove-port", type=int, default=8765,
                        help="the Foxglove WebSocket's port (default 8765; 0 picks one; -1 none)")
    parser.add_argument("--rate", type=float, default=100.0, help="samples per second sent (default 100)")
    parser.add_argument("--max-clients", type=int, default=4, help="clients served at once (default 4)")
    return parser


def resolve_run(run: str | None, config: str | None) -> Path:
    """The run to follow: RUN, else ``<telemetry.path>/latest`` of ``config``, else runs/latest."""
    from .offcpu import DEFAULT_RUN, run_from_config

    if run:
        return Path(run)
    if config:
        return run_from_config(config)
    return DEFAULT_RUN


def _say(text: str) -> None:
    print(f"rtctl scope: {text}", file=sys.stderr, flush=True)


def run_scope(args: argparse.Namespace) -> int:
    """Serve the live view until SIGTERM or SIGINT (then 0); 2 for bad arguments or config,
    1 when a port cannot be had."""
    from .offcpu import ScopeConfigError, loop_cpus, place_off_loop, plant_from_config

    config = getattr(args, "config", None)
    try:
        run = resolve_run(getattr(args, "run", None), config)
        cpus, source = loop_cpus(config)
        plant = plant_from_config(config) if config else None
    except ScopeConfigError as exc:
        _say(str(exc))
        return 2
    placed = place_off_loop(cpus)  # before any thread of ours starts: they inherit it
    from .service import ScopeService

    try:
        service = ScopeService(run, host=args.host, port=args.port, foxglove_port=args.foxglove_port,
                               rate=args.rate, max_clients=args.max_clients, plant=plant)
    except ValueError as exc:
        _say(str(exc))
        return 2
    stop = SignalFlag()  # set by a signal handler: no lock in it
    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for signum in (signal.SIGTERM, signal.SIGINT):
            previous[signum] = signal.signal(signum, lambda *_: stop.set())
    try:
        try:
            service.start()
        except OSError as exc:
            _say(f"cannot serve on {args.host}: {exc.strerror or exc}")
            return 1
        except RuntimeError as exc:  # the Foxglove SDK's bind failure
            _say(f"cannot start the Foxglove WebSocket on {args.host}:{args.foxglove_port}: {exc}")
            service.stop()
            return 1
        urls = service.urls
        print(f"scope: {urls['scope']}" + (f"  foxglove: {urls['foxglove']}" if "foxglove" in urls else ""),
              flush=True)
        _say(f"following {run}; off the loop's CPUs {sorted(cpus)} ({source}): {placed}")
        while not stop.wait(0.5):
            pass
        service.stop()
        return 0
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
