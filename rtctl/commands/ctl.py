"""``rtctl ctl``: talk to a running daemon, and the status as it prints it.

A status call under ``watch`` pays for nothing else: standard library only, here and at
run time (``rtctl.cli.main`` builds :func:`parser` alone for ``rtctl ctl``)."""

from __future__ import annotations

import argparse
import os
import sys

from ..jsonout import strict_dumps
from .common import EXIT_REFUSED, CliError, HelpFormatter, add_command

DESCRIPTION = ("status | arm | start | swingup | stop | estop | reset | setpoint x=0.1 | trajectory FILE | "
               "encoders [SECONDS] (the encoder check: the loop cycles with the driver IDLE)")


def add_arguments(ctl: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """``rtctl ctl``'s arguments, on its sub-parser and on :func:`parser` alike."""
    ctl.add_argument("command", choices=("status", "arm", "start", "swingup", "stop", "estop", "reset", "setpoint",
                                         "trajectory", "encoders"))
    ctl.add_argument("arg", nargs="?", help="x=METRES for setpoint, a TOML [reference] file for trajectory, "
                                            "SECONDS for encoders (default: until Ctrl-C)")
    ctl.add_argument("--socket", help="the daemon's socket (default: from --config, else /run/rtctl/rtctl.sock)")
    ctl.add_argument("--config", help="rig configuration, to find the socket (only daemon.socket is read)")
    ctl.add_argument("--json", action="store_true", help="print the daemon's reply as JSON")
    ctl.set_defaults(func=run)
    return ctl


def register(subparsers) -> None:
    add_arguments(add_command(subparsers, "ctl", run, help="talk to a running daemon", description=DESCRIPTION))


def parser() -> argparse.ArgumentParser:
    """``rtctl ctl`` alone: the same arguments, help and errors as its sub-parser, without
    building every other command's (which imports ``plants`` for their help)."""
    return add_arguments(argparse.ArgumentParser(prog="rtctl ctl", description=DESCRIPTION,
                                                 formatter_class=HelpFormatter))


def figure(value: float | None, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def estimator_counts(c: dict) -> str:
    """The estimator's counters as the run summary and the status word them."""
    return f"estimator pushes {c.get('estimator_pushes', 0)}, outliers held off {c.get('estimator_outliers', 0)}"


def stall_lines(reply: dict) -> list[str]:
    """The daemon's ``stall`` (its longest loop stall and SENSOR gap, and a sentence when one
    outlasted the driver's watchdog), as the status and the run summary show it; none if absent."""
    stall = reply.get("stall")
    if not isinstance(stall, dict):
        return []

    def ms(key: str) -> str:
        value = stall.get(key)
        return "-" if value is None else f"{value:.1f} ms"

    def cycle(key: str) -> str:
        return "" if stall.get(key) is None else f" at cycle {stall[key]}"

    lines = [f"stall        longest loop stall {ms('loop_ms')}{cycle('loop_cycle')}, SENSOR gap "
             f"{ms('sensor_gap_ms')}{cycle('sensor_gap_cycle')}; driver watchdog {ms('watchdog_ms')}"]
    if stall.get("text"):
        lines.append(f"stall        {stall['text']}")
    return lines


def format_status(reply: dict) -> str:
    driver = reply["driver"]
    age = driver.get("state_age_s")
    fault = reply.get("fault")
    lines = [f"mode         {reply['mode']} at cycle {reply['cycle']} ({reply['plant']}, {reply['controller']})",
             "fault        " + ("none" if fault is None else f"{fault['reason']} (cycle {fault['cycle']})"),
             f"driver       {driver['state']}" + ("" if age is None else f", reported {age:.2f} s ago")
             + (f"; faults {', '.join(driver['faults'])}" if driver["faults"] else ""),
             "reference    {name} = {value} {unit}".format(value=figure(reply['reference_m'], '+.3f'),
                                                            **reply.get("reference", {"name": "x", "unit": "m"}))]
    state = reply.get("state")
    if state:  # a figure the daemon has not (a NaN estimate) comes as null: "-"
        lines.append("state        " + ", ".join(f"{name} = {figure(v['value'], '+.4f')} {v['unit']}"
                                                 for name, v in state.items())
                     + ("" if reply["mode"] in ("ARMED", "CATCHING", "RUNNING", "SWINGING") else " (as last estimated)"))
    window = reply.get("catch_window")
    if reply["mode"] == "CATCHING" and window:
        lines.append(f"catching     waits for |{window['coordinate']}| < {window['angle_rad']:g} rad and its rate "
                     f"< {window['rate_rad_s']:g} rad/s; trips {window['timeout_s']:g} s after start if it never comes")
    swing = reply.get("swing")
    if reply["mode"] == "SWINGING" and swing:
        law = {"plan": ", tracking the plan", "energy": ", on the energy law"}.get(swing.get("law"), "")
        lines.append(f"swinging     {swing['since_s']:.1f} s of the {swing['budget_s']:g} s budget{law}; the law takes over "
                     f"within {swing['handover_rad']:.2f} rad of upright with the energy to reach it; "
                     f"{swing['retries_left']} failed catch{'es' if swing['retries_left'] != 1 else ''} may swing again")
    c = reply["counters"]
    lines.append(f"counters     cycles {c['cycles']}, SENSOR missing {c['sensors_missing']}, late {c['sensors_late']}, "
                 f"stale {c['sensors_stale']}, CRC errors {c['crc_errors']}, malformed {c['malformed_frames']}, "
                 f"overruns {c['overruns']}, " + estimator_counts(c))
    lines += stall_lines(reply)
    if reply.get("telemetry"):
        lines.append(f"telemetry    {reply['telemetry']}")
    for event in reply.get("events", [])[-5:]:
        lines.append(f"event        {event}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    # The socket from the config by tomllib alone: rtctl.config (pydantic, the codecs,
    # python-can) would cost a status call many times its answer (rtctl.runtime.ctl).
    from ..runtime.ctl import DEFAULT_SOCKET, CtlConfigError, parse_setpoint, send_command, socket_from_config

    try:
        path = args.socket or (socket_from_config(args.config) if args.config else DEFAULT_SOCKET)
    except CtlConfigError as exc:
        raise CliError(str(exc)) from None
    arg = None
    extra: dict = {}
    if args.command == "encoders":
        from ..runtime.ctl import watch_encoders

        try:
            seconds = float(args.arg) if args.arg else None
        except ValueError:
            raise CliError(f"encoders takes the seconds to watch (or none: until Ctrl-C), not {args.arg!r}") from None
        try:
            return watch_encoders(path, seconds, lambda line: print(line, flush=True))
        except OSError as exc:
            raise CliError(f"no daemon on {path}: {exc.strerror or exc} (is `rtctl daemon` running with this "
                           f"socket?)") from None
    if args.command in ("setpoint", "trajectory"):
        if not args.arg:
            raise CliError(f"{args.command} needs an argument ({'x=0.1' if args.command == 'setpoint' else 'FILE'})")
        try:
            # a trajectory file is named from here: the daemon gets its absolute path
            if args.command == "setpoint":
                name, arg = parse_setpoint(args.arg)
                extra = {} if name is None else {"name": name}
            else:
                arg = os.path.abspath(args.arg)
        except ValueError as exc:
            raise CliError(str(exc)) from None
    try:
        reply = send_command(path, args.command, arg, **extra)
    except OSError as exc:
        raise CliError(f"no daemon on {path}: {exc.strerror or exc} (is `rtctl daemon` running with this "
                       f"socket?)") from None
    except ValueError as exc:
        raise CliError(f"the daemon on {path} did not answer in JSON: {exc}") from None
    if args.json:
        print(strict_dumps(reply, indent=1))
    if not reply.get("ok"):
        print(f"rtctl: refused: {reply.get('error', 'no reason given')}", file=sys.stderr)
        return EXIT_REFUSED
    if not args.json:
        try:
            print(format_status(reply) if args.command == "status" else
                  f"ok: {args.command}: {reply.get('did') or ''}; mode {reply.get('mode')}",
                  flush=True)
        except BrokenPipeError:  # `rtctl ctl status | head -3`: the reader has what it wanted
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
    return 0
