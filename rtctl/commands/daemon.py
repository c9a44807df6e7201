"""``rtctl daemon``: the lab daemon, the rig's control loop, and its run summary.

Nothing heavy at import: ``rtctl.cli.main`` installs the stop signals before it builds the
parser, and numpy, Numba and the configuration are imported only in :func:`run`."""

from __future__ import annotations

import argparse
import sys

from ..jsonout import strict_dumps
from .common import EXIT_REFUSED, CliError, add_command, load_config, positive_float
from .ctl import estimator_counts, figure, stall_lines


def register(subparsers) -> None:
    daemon = add_command(subparsers, "daemon", run, help="the lab daemon: run the rig's control loop",
                         description="Run the control loop against the driver (or the HIL rig) with a local "
                                     "control socket; SIGTERM, SIGINT, SIGHUP and SIGQUIT stop safely, "
                                     "SIGUSR1/2 are ignored.")
    daemon.add_argument("--config", help="rig configuration (TOML; examples in rtctl/examples/)")
    daemon.add_argument("--help-config", action="store_true", help="list every configuration key with its default and range")
    daemon.add_argument("--autostart", nargs="?", const="start", choices=("start", "swingup"),
                        help="arm and start at once (catch, then balance); --autostart swingup: arm, then swing "
                             "the hanging pendulum up (needs [swingup] gains)")
    daemon.add_argument("--duration", type=positive_float, help="stop after this many seconds of cycling")
    daemon.add_argument("--no-socket", action="store_true", help="no control socket (batch runs)")
    daemon.add_argument("--json", action="store_true",
                        help="print the run summary as JSON on stdout (events go to stderr)")


def run(args: argparse.Namespace) -> int:
    from ..runtime.daemon_signals import StartupInterrupted

    try:
        return _serve(args)
    except StartupInterrupted:
        print("rtctl daemon: stopped by a signal during start-up; nothing was sent to the driver", file=sys.stderr)
        return 0


def _serve(args: argparse.Namespace) -> int:
    if args.help_config:
        from ..config import describe_defaults

        print(describe_defaults())
        return 0
    if not args.config:
        raise CliError("--config is required (see --help-config for the keys)")
    signals = getattr(args, "stop_signals", None)
    cfg = load_config(args.config)
    from ..config import ConfigError
    from ..runtime.daemon import Daemon, DaemonRefused
    from ..controller.gains import GainsError
    from ..runtime.loop import HandshakeError

    daemon = Daemon(cfg, signals=signals, config_path=args.config)
    try:
        summary = daemon.serve(autostart=args.autostart, duration_s=args.duration, with_socket=not args.no_socket)
    except (ConfigError, GainsError) as exc:
        raise CliError(f"{args.config}: {exc}") from None
    except DaemonRefused as exc:
        print(f"rtctl: refused: {exc}", file=sys.stderr)
        return EXIT_REFUSED
    except HandshakeError as exc:
        print(f"rtctl: error: {exc}", file=sys.stderr)
        return EXIT_REFUSED
    except OSError as exc:
        where = cfg.transport.device if cfg.transport.kind == "serial" else cfg.transport.channel
        print(f"rtctl: error: cannot open the {cfg.transport.kind} transport {where}: {exc.strerror or exc}",
              file=sys.stderr)
        return EXIT_REFUSED
    if args.json:
        print(strict_dumps(summary, indent=1, default=str))
    else:
        print(format_run(summary))
    return 0 if summary.get("fault") is None and not summary.get("problems") else 1


def format_run(summary: dict) -> str:
    c = summary["counters"]
    lines = [f"stopped in {summary['mode']}" + (f": {summary['fault']['reason']} (cycle {summary['fault']['cycle']})"
                                                if summary.get("fault") else "")]
    if c:
        lines.append(f"cycles {c['cycles']}, overruns {c['overruns']}, skipped deadlines {c['skipped_deadlines']}, "
                     f"SENSOR missing {c['sensors_missing']}, late {c['sensors_late']}, stale {c['sensors_stale']}, "
                     f"CRC errors {c['crc_errors']}, malformed frames {c['malformed_frames']}, " + estimator_counts(c))
    perf = summary.get("performance", {})
    if perf.get("from_cycle"):  # a long run: the figures below are of its newest rows only
        lines.append(f"the figures below are of the newest {perf.get('cycles', 0)} cycles (from cycle "
                     f"{perf['from_cycle']})")
    if "settling_s" in perf:
        # a run stopped a cycle or two after the catch has no steady half to measure: "-"
        lines.append(f"balanced {figure(perf['balanced_s'], '.2f')} s; settling (|theta| < 0.005 rad) "
                     f"{figure(perf['settling_s'], '.2f')} s; "
                     f"steady RMS theta {figure(perf['rms_theta_steady'], '.2e')} rad; "
                     f"steady force RMS {figure(perf['force_rms_steady'], '.3f')} {perf.get('input_unit', 'N')}")
    if "lateness_us" in perf:
        la = perf["lateness_us"]
        lines.append(f"wake-up lateness p50 {la['p50']:.1f} us, p99 {la['p99']:.1f} us, max {la['max']:.0f} us")
    lines += stall_lines(summary)
    if summary.get("run_dir"):
        lines.append(f"telemetry    {summary['run_dir']}")
    for problem in summary.get("problems", []):
        lines.append(f"problem      {problem}")
    return "\n".join(lines)
