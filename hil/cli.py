"""``python -m hil`` / ``rtctl hil``: start the simulated rig on a bus or a pty.

Wiring only: parse the arguments, load the config, check the output paths,
enter a private network namespace if asked, build the rig and its endpoint,
announce where to connect, serve, write the results.

Exit status (the same convention as ``rtctl``): 0 done; 1 refused (the
transport or the network namespace could not be had), the reason on stderr;
2 usage or configuration error (a bad option or key, an output path that
cannot be written), one line on stderr before any work.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import os
import signal
import sys
import time
from pathlib import Path

from firmware_protocol import PROTOCOL_VERSION

from .config import ConfigError, HilConfig, check_config, describe_keys, load_config
from .strict_json import strict_dumps

_DESCRIPTION = """\
The simulated cart-pendulum rig as its own process: the plant (fixed-step RK4,
>= 10 kHz, paced to wall-clock time), the motor driver (hard limit, clamp, lag,
deadband, brake), two encoders latched at SYNC, and the driver firmware (IDLE /
ENABLED / FAULT, HELLO, watchdog, e-stop, SET_LIMITS, STATUS, POWER) exactly as
docs/protocol.md specifies, with seeded fault injection. Transports: python-can
udp_multicast (in a private network namespace with --netns), socketcan (vcan0),
or a pseudo-terminal (the controller opens the printed slave path with pyserial).
On start it prints one line saying where to connect (and writes it as JSON with
--ready-file). SIGTERM / SIGINT stop it cleanly and write the results.
See docs/hil.md; config keys: --help-config.

Exit status: 0 done; 1 refused (the transport or the network namespace could
not be had); 2 usage or configuration error."""

EXIT_REFUSED = 1
EXIT_USAGE = 2
DEFAULT_PROG = "python -m hil"


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Defaults shown where there is one to show (not None, not a flag's False); the
    description kept as written. (rtctl.cli has the same for its own commands.)"""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "default" in text.lower() or action.default is None or action.default is argparse.SUPPRESS \
                or action.nargs == 0 or not action.option_strings:
            return text
        return text + " (default: %(default)s)"


def build_parser(prog: str = DEFAULT_PROG) -> argparse.ArgumentParser:
    """The rig's options; ``prog`` is how it was started (``rtctl hil`` or ``python -m hil``)."""
    parser = argparse.ArgumentParser(prog=prog, description=_DESCRIPTION, formatter_class=_HelpFormatter)
    parser.add_argument("-c", "--config", metavar="TOML", help="rig config (default: the book's cart-pole on "
                        "udp_multicast 239.74.163.2:43113, node 0)")
    parser.add_argument("--ready-file", metavar="PATH", help="write the connection info as JSON here once ready")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds of wall time")
    parser.add_argument("--idle-exit", type=float, metavar="S",
                        help="stop after S seconds without a frame from the host (counted from the start too)")
    parser.add_argument("--netns", action="store_true",
                        help="enter a fresh private network namespace first (udp_multicast; needs root); the "
                             "ready file gives its pid: python -m hil.netns --join PID -- CMD")
    parser.add_argument("--truth", metavar="NPZ", help="ground-truth file (overrides output.truth)")
    parser.add_argument("--record-steps", action="store_true", help="ground truth at every internal step too")
    parser.add_argument("--summary", metavar="JSON", help="summary file (overrides output.summary)")
    parser.add_argument("--seed", type=int, help="fault-injection seed (overrides faults.seed)")
    parser.add_argument("--quiet", action="store_true", help="print only the ready line and errors")
    parser.add_argument("--help-config", action="store_true", help="list every config key with its default and range")
    parser.add_argument("--cpu", type=_cpu_list, metavar="LIST",
                        help="run on these CPUs (e.g. 0 or 0,2-3; as taskset -c): off the controller loop's CPU")
    parser.add_argument("--fifo", type=_fifo_priority, metavar="PRIO",
                        help="serve under SCHED_FIFO at PRIO (1-99; as chrt -f), below the loop's (the shipped "
                             "placement: 70 under the loop's 80); set once the rig is built, just before serving")
    parser.add_argument("--bench", action="store_true",
                        help="measure the rig's CPU use and real-time factor at 1 kHz SYNC, 10 kHz internal steps")
    parser.add_argument("--bench-seconds", type=float, default=10.0, metavar="S", help="length of the bench run")
    parser.add_argument("--bench-transport", choices=("auto", "udp_multicast", "serial"), default="auto",
                        help="bench transport (auto: udp_multicast in a netns if possible, else serial)")
    return parser


def _cpu_list(text: str) -> frozenset[int]:
    """``--cpu``: the kernel's CPU list format (``1``, ``0,2-3``), CPUs this process may use."""
    cpus: set[int] = set()
    for part in text.split(","):
        low, dash, high = part.strip().partition("-")
        if not low.isdigit() or (dash and not high.isdigit()) or (dash and int(high) < int(low)):
            raise argparse.ArgumentTypeError(f"not a CPU list: {text!r} (e.g. 0 or 0,2-3)")
        cpus.update(range(int(low), int(high if dash else low) + 1))
    allowed = os.sched_getaffinity(0)
    if not cpus <= allowed:
        raise argparse.ArgumentTypeError(f"CPU {min(cpus - allowed)} is not one this process may use "
                                         f"({','.join(map(str, sorted(allowed)))})")
    return frozenset(cpus)


def _fifo_priority(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if not 1 <= value <= 99:
        raise argparse.ArgumentTypeError(f"a SCHED_FIFO priority is 1-99, not {text!r}")
    return value


def place_process(cpus: frozenset[int] | None, fifo: int | None) -> list[str]:
    """Pin this process to ``cpus`` and put it under SCHED_FIFO ``fifo`` (either may be None);
    the warnings for what the OS refused (the rig still serves, with more jitter)."""
    warnings = []
    if cpus:
        try:
            os.sched_setaffinity(0, cpus)
        except OSError as exc:
            warnings.append(f"--cpu {','.join(map(str, sorted(cpus)))} refused: {exc.strerror}")
    if fifo:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo))
        except OSError as exc:
            warnings.append(f"--fifo {fifo} refused: {exc.strerror} (root or LimitRTPRIO needed); the rig "
                            f"runs at SCHED_OTHER, and a busy machine delays its SENSORs")
        why = lock_memory()
        if why:
            warnings.append(f"--fifo {fifo}: mlockall refused ({why}); a page the kernel dropped stalls the "
                            f"rig for as long as reading it back takes")
    return warnings


def lock_memory() -> str | None:
    """mlockall(MCL_CURRENT | MCL_FUTURE), as the daemon's loop does: a firmware never waits on
    a page fault, and neither may the rig standing in for it (a kernel that reclaims cold
    pages proactively would otherwise make the next SENSOR wait for the disk; see
    docs/several-rigs.md). None when locked, else why not."""
    import ctypes
    import ctypes.util

    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    if libc.mlockall(1 | 2) == 0:  # MCL_CURRENT | MCL_FUTURE
        return None
    return os.strerror(ctypes.get_errno())


def leave_realtime() -> None:
    """Back to SCHED_OTHER once serving is over: the ground truth's file is written in tens of
    milliseconds, which at SCHED_FIFO would hold the CPU against another rig at the same
    priority there (docs/several-rigs.md)."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        pass  # it only ever lowers: nothing can refuse it but a vanished thread


def _apply_overrides(config: HilConfig, args: argparse.Namespace) -> HilConfig:
    output, faults, transport = config.output, config.faults, config.transport
    if args.truth is not None:
        output = dataclasses.replace(output, truth=args.truth)
    if args.record_steps:
        output = dataclasses.replace(output, record_steps=True)
    if args.summary is not None:
        output = dataclasses.replace(output, summary=args.summary)
    if args.seed is not None:
        faults = dataclasses.replace(faults, seed=args.seed)
    if args.netns:
        if transport.interface != "udp_multicast" or transport.kind != "can":
            raise ConfigError("--netns: a private namespace is only for transport.interface = 'udp_multicast'")
        transport = dataclasses.replace(transport, netns=True)
    return dataclasses.replace(config, output=output, faults=faults, transport=transport)


def _ready_line(info: dict) -> str:
    where = (f"pyserial {info['serial_path']}" + (f" (link {info['serial_link']})" if info.get("serial_link") else "")
             if info["transport"] == "serial" else
             f"python-can interface={info['interface']} channel={info['channel']}"
             + (f" port={info['port']}" if "port" in info else ""))
    line = f"hil ready: {info['plant']} node {info['node_id']}; connect with {where}"
    if info.get("netns_pid"):
        line += f"; in the network namespace of pid {info['netns_pid']} (python -m hil.netns --join " \
                f"{info['netns_pid']} -- CMD)"
    return line


def _write_json(path: str, payload: dict) -> None:
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(target.name + ".tmp")
    tmp.write_text(strict_dumps(payload, indent=2) + "\n")
    os.replace(tmp, target)  # a reader polling for the file never sees half of it


def _format_summary(summary: dict) -> str:
    run, fw, inj = summary["run"], summary["rig"]["firmware"], summary["rig"]["faults_injected"]
    lines = [
        f"hil stopped ({run['stop_reason']}): {summary['rig']['rig_time_s']:.3f} s rig time in {run['wall_s']:.3f} s "
        f"wall, real-time factor {run['real_time_factor']:.4f}, CPU {run['cpu_percent_of_one_core']:.1f}% of a core",
        "  firmware: " + ", ".join(f"{k} {v}" for k, v in fw.items()),
        "  faults injected: " + ", ".join(f"{k} {v:g}" if isinstance(v, float) else f"{k} {v}"
                                          for k, v in inj.items() if k != "tx_by_message"),
        "  wire: " + ", ".join(f"{k} {v}" for k, v in summary["wire"].items()),
        f"  final state {summary['rig']['final_state']} faults {summary['rig']['final_faults'] or 'none'}",
    ]
    if "sync_turnaround_median_us" in run:
        lines.append(f"  SYNC -> SENSOR turnaround in the rig: median {run['sync_turnaround_median_us']:.1f} us, "
                     f"p99 {run['sync_turnaround_p99_us']:.1f} us")
    return "\n".join(lines)


def serve(config: HilConfig, args: argparse.Namespace) -> int:
    """Run the rig until duration, idle exit or a signal; write the results."""
    _warn(args, place_process(args.cpu, None))  # off the loop's CPU from the start
    netns_pid = None
    if config.transport.netns:
        from firmware_protocol.netns import NetnsError, enter_private_netns

        try:
            enter_private_netns()  # before any socket exists, so the bus lives in the namespace
        except NetnsError as exc:
            print(f"{_prog(args)}: error: {exc}", file=sys.stderr)
            return EXIT_REFUSED
        netns_pid = os.getpid()

    if args.ready_file:
        Path(args.ready_file).unlink(missing_ok=True)  # a waiter must never read a previous run's file
    from .rig import Rig
    from .server import RigServer
    from .transport import open_endpoint
    from .truth import write_npz

    rig = Rig(config, record_truth=bool(config.output.truth))
    try:
        endpoint = open_endpoint(config.transport, config.rig.node_id)
    except OSError as exc:
        reason = " (this kernel has no CAN: use interface = 'udp_multicast' with --netns)" \
            if config.transport.interface == "socketcan" else ""
        print(f"{_prog(args)}: error: cannot open the {config.transport.kind} transport: {exc}{reason}",
              file=sys.stderr)
        return EXIT_REFUSED

    stop = {"flag": False, "release": False}

    def request_stop(signum, frame) -> None:  # noqa: ARG001 - signal handler signature
        stop["flag"] = True

    def request_release(signum, frame) -> None:  # noqa: ARG001 - signal handler signature
        stop["release"] = True  # the hand lets go of a held plant (rig.hold)

    signal.signal(signal.SIGTERM, request_stop)
    signal.signal(signal.SIGINT, request_stop)
    signal.signal(signal.SIGUSR1, request_release)
    info = {**endpoint.connect_info(), "plant": config.rig.plant, "pid": os.getpid(), "netns_pid": netns_pid,
            "netns_path": f"/proc/{netns_pid}/ns/net" if netns_pid else None,
            "protocol_version": f"{PROTOCOL_VERSION[0]}.{PROTOCOL_VERSION[1]}",
            "internal_hz": config.rig.internal_hz, "started_unix": time.time()}

    def on_ready() -> None:
        if args.ready_file:
            _write_json(args.ready_file, info)
        print(_ready_line(info), flush=True)

    gc.collect()
    gc.freeze()  # everything built so far is permanent: collections stay short while serving
    server = RigServer(rig, endpoint)
    # real-time only now: building the rig (a second of loading) at SCHED_FIFO would hold its CPU
    _warn(args, place_process(None, args.fifo))
    try:
        stats = server.run(duration_s=args.duration, should_stop=lambda: stop["flag"],
                           idle_exit_s=args.idle_exit, on_ready=on_ready, should_release=lambda: stop["release"])
    finally:
        endpoint.close()
        if args.ready_file:
            Path(args.ready_file).unlink(missing_ok=True)  # not serving any more
        if args.fifo:
            leave_realtime()  # writing the results takes tens of ms: never at FIFO, beside another rig
    summary = {"connect": info, "run": stats.as_dict(rig.t), "rig": rig.summary(),
               "wire": dataclasses.asdict(endpoint.stats)}
    if config.output.truth:
        write_npz(config.output.truth, rig.truth_arrays(), summary)
    if config.output.summary:
        _write_json(config.output.summary, summary)
    if not args.quiet:
        print(_format_summary(summary), flush=True)
    return 0


def _warn(args: argparse.Namespace, warnings: list[str]) -> None:
    for warning in warnings:
        print(f"{_prog(args)}: warning: {warning}", file=sys.stderr, flush=True)


def _prog(args: argparse.Namespace) -> str:
    return getattr(args, "prog", DEFAULT_PROG)


def output_path_problem(path: str) -> str | None:
    """Why the rig could not write a file at ``path`` (its parent directories are created
    when missing), or None: checked before the rig starts, not after the run."""
    target = Path(path)
    if target.is_dir():
        return "is a directory; give a file name in it"
    ancestor = target.parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        return f"{ancestor} is not a directory"
    if not os.access(ancestor, os.W_OK) or (target.exists() and not os.access(target, os.W_OK)) \
            or os.statvfs(ancestor).f_flag & os.ST_RDONLY:
        return "not writable here; choose another place"
    return None


def main(argv: list[str] | None = None, prog: str = DEFAULT_PROG) -> int:
    """Entry point of ``python -m hil`` and ``rtctl hil`` (``prog`` says which, for help and errors);
    returns the exit status."""
    args = build_parser(prog).parse_args(argv)
    args.prog = prog
    if args.help_config:
        print(describe_keys())
        return 0
    if args.bench:
        from .bench import format_bench, run_bench

        print(format_bench(run_bench(seconds=args.bench_seconds, transport=args.bench_transport,
                                     config_path=args.config)))
        return 0
    try:
        config = load_config(args.config) if args.config else HilConfig()
        config = _apply_overrides(config, args)
        check_config(config)  # again: the overrides may combine badly with the file
    except ConfigError as exc:
        print(f"{prog}: error: config: {exc}", file=sys.stderr)
        return EXIT_USAGE
    for what, path in (("--ready-file", args.ready_file), ("--truth / output.truth", config.output.truth),
                       ("--summary / output.summary", config.output.summary)):
        problem = output_path_problem(path) if path else None
        if problem:
            print(f"{prog}: error: {what} {path}: {problem}", file=sys.stderr)
            return EXIT_USAGE
    return serve(config, args)
