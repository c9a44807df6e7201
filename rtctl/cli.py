"""The ``rtctl`` command line: wiring only; the work is done by the modules it calls.

One convention for every command: bad usage or configuration gives one line
``rtctl: error: ...`` on stderr and exit status 2 (before any work: output paths
are checked first); a request that is refused, or a run that fails what it was
asked to do (``rtctl sim`` that does not converge), exits 1 with the reason on
stderr, and its result still on stdout (JSON with ``--json``). Never a traceback.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import threading
import time
from pathlib import Path
from typing import Callable, Sequence

from .jsonout import strict_dumps

# ``plants`` is imported where it is used, not here: ``rtctl ctl`` (a status call under
# ``watch``) needs neither it nor the full parser (main's short way to _ctl_parser).

EXAMPLE_RIG_CONFIG = Path(__file__).parent / "examples" / "rig-cartpole.toml"

EXIT_REFUSED = 1
EXIT_USAGE = 2

KERNEL_CALLS = 20000  # rtctl bench kernel and protocol: calls per timing repeat
CTL_BENCH_CALLS = 30  # rtctl.ctl_bench.DEFAULT_CALLS, restated for --help (a test keeps the two equal)

# rtctl.sim.command's DEFAULT_TOLERANCE and DEFAULT_VELOCITY_TOLERANCE, restated so that --help
# shows them without importing numpy and Numba (a test keeps the two equal).
DEFAULT_POSITION_TOL = 0.01
DEFAULT_VELOCITY_TOL = 0.05

# What matplotlib writes (Figure.savefig infers the format from the suffix).
IMAGE_SUFFIXES = (".png", ".pdf", ".svg", ".svgz", ".jpg", ".jpeg", ".tif", ".tiff", ".webp", ".eps", ".ps")


def threading_main() -> bool:
    """Signal handlers can be installed only from the main thread (tests call main() from others)."""
    return threading.current_thread() is threading.main_thread()


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


def user_message(exc: Exception) -> str:
    """The one-line text of a bad-input error: a KeyError's own message, without the quotes
    its str() adds (every other error as it is, so a message ending in a quote keeps it)."""
    if isinstance(exc, KeyError) and len(exc.args) == 1 and isinstance(exc.args[0], str):
        return exc.args[0]
    return str(exc)


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every sub-command's ``--help``: the defaults shown, unless the help already says its
    default or there is none to show (None, a flag's False)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "default" in text.lower() or action.default is None or action.default is argparse.SUPPRESS \
                or action.nargs == 0 or not action.option_strings:  # flags, positionals: nothing to show
            return text
        return text + " (default: %(default)s)"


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


def check_output_path(path: str, option: str, *, image: bool = False) -> None:
    """Raise :class:`CliError` unless ``path`` can be written as a file: run before the work
    it is the output of, so a typo costs nothing."""
    target = Path(path)
    if target.is_dir():
        raise CliError(f"{option} {path}: is a directory; give a file name in it")
    if image and target.suffix.lower() not in IMAGE_SUFFIXES:
        raise CliError(f"{option} {path}: give an image file name ending in .png, .pdf or .svg")
    parent = target.parent
    if not parent.exists():
        raise CliError(f"{option} {path}: directory {parent} does not exist; create it first")
    if not parent.is_dir():
        raise CliError(f"{option} {path}: {parent} is not a directory")
    if not os.access(parent, os.W_OK) or (target.exists() and not os.access(target, os.W_OK)) \
            or os.statvfs(parent).f_flag & os.ST_RDONLY:
        raise CliError(f"{option} {path}: not writable here; choose another place")


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return value


def _positive_int(text: str) -> int:
    """A count (``--calls``): a whole number from 1."""
    if not text.strip().isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number from 1")
    return int(text)


def _cpu(text: str) -> int:
    """A CPU number (``--cpu``): a whole number from 0."""
    if not text.strip().isdigit():
        raise argparse.ArgumentTypeError(f"a CPU is a number from 0, not {text!r}")
    return int(text)


def _limits(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of numbers") from None
    if not all(v > 0 for v in values):
        raise argparse.ArgumentTypeError("input limits must be > 0")
    return values


class _Tolerances(tuple):
    """``--tol POS,VEL`` (or one value for every state); printed as it is written."""

    def __str__(self) -> str:
        return ",".join(f"{v:g}" for v in self)


def _tolerances(text: str) -> _Tolerances:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of numbers") from None
    if not all(v > 0 for v in values):
        raise argparse.ArgumentTypeError(f"{text!r}: tolerances must be > 0")
    if len(values) not in (1, 2):
        raise argparse.ArgumentTypeError(f"{text!r}: give POSITIONS,VELOCITIES (e.g. 0.01,0.05) or one value")
    return _Tolerances(values * 2 if len(values) == 1 else values)


def _progress_bar(total: int, desc: str):
    """A tqdm bar on stderr that shows itself only on a terminal and for long runs."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="step", disable=None, leave=False, mininterval=0.3)


# -- sim ----------------------------------------------------------------------------------
def _cmd_sim(args: argparse.Namespace) -> int:
    import plants

    from .sim.command import SimRequest, format_summary, parse_assignments, parse_ic, plot, run, summarize

    if args.list:
        for name in plants.NAMES:
            p = plants.get(name)
            print(f"{name:<12} {p.title}")
            print(f"{'':<12} states: {', '.join(p.state_names)}; inputs: {', '.join(p.input_names)}")
        return 0
    if not args.plant:
        raise CliError(f"name a plant ({', '.join(plants.NAMES)}) or use --list")
    if args.plant not in plants.NAMES:
        raise CliError(f"unknown plant {args.plant!r}; choose one of: {', '.join(plants.NAMES)}")
    try:
        ic = parse_ic(args.ic or "")
        plant_params = parse_assignments(args.plant_param or "", "--plant-param")
        plants.get(args.plant).param_vector(plant_params)  # names and values, before any work
    except (KeyError, ValueError) as exc:
        raise CliError(user_message(exc)) from None
    if args.plot:
        check_output_path(args.plot, "--plot", image=True)
    request = SimRequest(
        plant=args.plant, gains=args.gains, ic=ic, duration_s=args.duration, rate_hz=args.rate,
        mode=args.mode, delay_steps=(1 if args.digital else 0) if args.delay_steps is None else args.delay_steps,
        input_limit=args.input_limit, unlimited=args.no_limit, tolerance=args.tol[0], velocity_tolerance=args.tol[1],
        digital=args.digital, plant_params=plant_params,
    )
    if request.delay_steps < 0:
        raise CliError("--delay-steps must be >= 0")
    if request.mode == "continuous" and (request.digital or request.delay_steps):
        raise CliError("--digital and --delay-steps need --mode zoh")
    bar = None

    def progress(done: int, total: int) -> None:
        nonlocal bar
        if bar is None:
            bar = _progress_bar(total, f"sim {args.plant}")
        bar.n = done
        bar.refresh()

    started = time.perf_counter()

    def stage(what: str) -> None:
        print(f"rtctl: first run of this kernel: {what} ...", file=sys.stderr, flush=True)

    try:
        sim = run(request, progress=progress, stage=stage)
    except (KeyError, ValueError) as exc:
        raise CliError(user_message(exc)) from None
    finally:
        if bar is not None:
            bar.close()
    if sim.cold:
        print(f"rtctl: derived, compiled and ran in {time.perf_counter() - started:.1f} s; later runs load the "
              f"kernel from the cache", file=sys.stderr, flush=True)
    summary = summarize(sim, request)
    if args.plot:
        try:
            plot(sim.plant, sim.result, args.plot)
        except OSError as exc:
            raise CliError(f"--plot {args.plot}: cannot write it: {exc.strerror or exc}") from None
        summary["plot"] = args.plot
    if args.json:
        print(strict_dumps(summary, indent=2))
    else:
        print(format_summary(summary, sim.plant))
        if args.plot:
            print(f"plot         {args.plot}")
    if not summary["converged"]:
        print(f"rtctl: sim {args.plant}: did not converge: {summary['why']}", file=sys.stderr)
        return EXIT_REFUSED
    return 0


# -- tune ---------------------------------------------------------------------------------
def _cmd_tune(args: argparse.Namespace) -> int:
    import plants

    from .design.choices import MIN_POLISH_BUDGET, POLISH_BUDGET, REST_BUDGET
    from .design.certificate_text import format_certificate
    from .design.progress import ProgressPrinter, estimate_for
    from .design.run import TuneRequest, run_tune
    from .sim.command import parse_ic

    if args.plant not in plants.NAMES:
        raise CliError(f"unknown plant {args.plant!r}; choose one of: {', '.join(plants.NAMES)}")
    if args.swingup:
        return _tune_swingup(args, plants.get(args.plant))
    try:
        box = parse_ic(args.box) if args.box else None
    except ValueError as exc:
        raise CliError(f"--box: {exc}") from None
    request = TuneRequest(plant=args.plant, input_limit=args.input_limit, box=box, seed=args.seed,
                          budget=args.budget, lqr=args.lqr, peer=not args.no_peer, scenario=args.scenario,
                          objective=args.objective, duration_s=args.duration, out=args.out, peer_out=args.peer_out,
                          no_state_limits=args.no_state_limits, limit=not args.no_limit,
                          max_settle_s=args.max_settle, max_rms_input=args.max_rms_input,
                          max_slowest_pole=args.max_slowest_pole, max_offset=args.max_offset,
                          max_peak_input=args.max_peak_input, stages=args.stages, reach=args.reach,
                          certify=tuple(args.certify or ()), polish=args.polish,
                          rest_stage=args.rest_stage,
                          polish_budget=args.polish_budget if args.polish_budget is not None else POLISH_BUDGET,
                          rest_budget=args.polish_budget if args.polish_budget is not None else REST_BUDGET)
    if request.certify and (args.reach or args.stages or args.lqr):
        raise CliError("--certify certifies the files as they are: --reach, --stages and --lqr are for a search")
    if args.polish_budget is not None and not (args.polish or args.rest_stage):
        raise CliError("--polish-budget is the budget of --polish and --rest-stage: give one of them")
    if args.polish_budget is not None and args.polish_budget < MIN_POLISH_BUDGET:
        raise CliError(f"--polish-budget must be at least {MIN_POLISH_BUDGET} (a population of 6 and one generation)")
    if args.rest_stage and args.lqr:
        raise CliError("--rest-stage puts a stage behind the law's chain: --lqr designs only the peer, which has none")
    progress = ProgressPrinter(sys.stderr, estimate=estimate_for(request))
    try:
        cert = run_tune(request, progress=progress)
    except (KeyError, ValueError) as exc:
        raise CliError(user_message(exc)) from None
    finally:
        progress.close()
    cert.pop("_certs", None)
    cert.pop("_region_maps", None)
    if args.json:
        from .controller.gains import jsonable

        print(strict_dumps(jsonable(cert), indent=1))
    else:
        print(format_certificate(cert))
    return 0


def _tune_swingup(args: argparse.Namespace, plant) -> int:
    from .design.swingup import (SwingupSettings, format_limit, format_swingup, plot_swingup, swingup_document,
                                 tune_swingup, write_swingup)
    from .design.swingup_limit import swingup_min_time

    if args.lqr or args.certify or args.reach or args.polish or args.rest_stage:
        raise CliError("--swingup designs the swing-up for the shipped chain: --lqr, --certify, --reach, --polish "
                       "and --rest-stage are for the chain's own search")
    force = args.input_limit[0] if args.input_limit else plant.input_limit[0]
    settings = SwingupSettings(travel_limit_m=args.travel_limit, force_limit_n=force, seed=args.seed)
    say = lambda text: print(f"rtctl tune --swingup: {text}", file=sys.stderr, flush=True)  # noqa: E731
    try:
        design = tune_swingup(plant, chain=args.chain, settings=settings, budget=args.budget, progress=say)
    except (KeyError, ValueError) as exc:
        raise CliError(user_message(exc)) from None
    say("the limit: the minimum time from hanging at rest to upright at rest (trajectory optimisation, cached)")
    limit = swingup_min_time(plant, force_limit_n=force, travel_limit_m=args.travel_limit, progress=say)
    print(format_swingup(design))
    print(format_limit(limit, design))
    if args.out:
        command = " ".join(["rtctl", "tune", plant.name, "--swingup", "--budget", str(args.budget), "--seed",
                            str(args.seed), "--travel-limit", f"{args.travel_limit:g}", "--chain", args.chain])
        write_swingup(args.out, swingup_document(design, plant, args.chain, command, limit=limit))
        figure = str(Path(args.out).with_suffix(".png"))
        worst = max(design.runs, key=lambda run: run.caught_s if run.caught else math.inf)
        plot_swingup(worst, figure, settings)
        print(f"wrote {args.out} and {figure} (the latest catch of the starts)")
    return 0 if args.no_plan else _tune_track(args, plant, force, command if args.out else "")


def _tune_track(args: argparse.Namespace, plant, force: float, command: str) -> int:
    """The minimum-time plan tracked by a time-varying LQR, beside the energy law: searched,
    printed against the limit, and added to the swing-up file (the runtime tracks it)."""
    from .design.swingup_track import PlanInfeasible, add_track, design_track, format_check, format_outcome, plot

    say = lambda text: print(f"rtctl tune --swingup: {text}", file=sys.stderr, flush=True)  # noqa: E731
    say("the tracked plan: the minimum-time plan with margins, its margins and handover searched (cached)")
    try:
        ev, search = design_track(plant, force_limit_n=force, travel_limit_m=args.travel_limit, progress=say)
    except PlanInfeasible as exc:
        print(f"  no tracked plan: {exc} (the energy law alone swings up)")
        return 0
    print(format_outcome(search.best, ev.limit.feasible_s, ev.limit.infeasible_s))
    if search.check is not None:
        print(format_check(search.check, ev.limit.feasible_s))
    if args.out:
        rows = add_track(args.out, search.best, search.check, ev.limit, command)
        figure = str(Path(args.out).with_name(Path(args.out).stem + "-plan.png"))
        plot(search.best, figure, travel_limit_m=args.travel_limit, force_limit_n=force, limit_s=ev.limit.feasible_s)
        print(f"wrote {rows}, {figure} and the [swingup.plan] table of {args.out}")
    return 0


# -- report -------------------------------------------------------------------------------
def _cmd_report(args: argparse.Namespace) -> int:
    from pathlib import Path

    import plants

    from .report import build_report

    names = tuple(args.plants.split(",")) if args.plants else None
    unknown = [n for n in names or () if n not in plants.NAMES]
    if unknown:
        raise CliError(f"unknown plant {unknown[0]!r}; choose from: {', '.join(plants.NAMES)}")
    path = build_report(Path(args.out), progress=lambda what: print(f"  {what} ...", file=sys.stderr), names=names,
                        limit=not args.no_limit)
    print(f"wrote {path} and its plots in {path.parent / 'case-studies'}")
    return 0


# -- runtime --------------------------------------------------------------------------------
def _load_config(path: str):
    from .config import ConfigError, load_config

    try:
        return load_config(path)
    except ConfigError as exc:
        raise CliError(str(exc)) from None


EXIT_REFUSED = 1


def _cmd_daemon(args: argparse.Namespace) -> int:
    from .runtime.daemon_signals import StartupInterrupted

    try:
        return _daemon(args)
    except StartupInterrupted:
        print("rtctl daemon: stopped by a signal during start-up; nothing was sent to the driver", file=sys.stderr)
        return 0


def _daemon(args: argparse.Namespace) -> int:
    if args.help_config:
        from .config import describe_defaults

        print(describe_defaults())
        return 0
    if not args.config:
        raise CliError("--config is required (see --help-config for the keys)")
    signals = getattr(args, "stop_signals", None)
    cfg = _load_config(args.config)
    from .config import ConfigError
    from .runtime.daemon import Daemon, DaemonRefused
    from .controller.gains import GainsError
    from .runtime.loop import HandshakeError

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
        print(_format_run(summary))
    return 0 if summary.get("fault") is None and not summary.get("problems") else 1


def _figure(value: float | None, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def _estimator_counts(c: dict) -> str:
    """The estimator's counters as the run summary and the status word them."""
    return f"estimator pushes {c.get('estimator_pushes', 0)}, outliers held off {c.get('estimator_outliers', 0)}"


def _stall_lines(reply: dict) -> list[str]:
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


def _format_run(summary: dict) -> str:
    c = summary["counters"]
    lines = [f"stopped in {summary['mode']}" + (f": {summary['fault']['reason']} (cycle {summary['fault']['cycle']})"
                                                if summary.get("fault") else "")]
    if c:
        lines.append(f"cycles {c['cycles']}, overruns {c['overruns']}, skipped deadlines {c['skipped_deadlines']}, "
                     f"SENSOR missing {c['sensors_missing']}, late {c['sensors_late']}, stale {c['sensors_stale']}, "
                     f"CRC errors {c['crc_errors']}, malformed frames {c['malformed_frames']}, " + _estimator_counts(c))
    perf = summary.get("performance", {})
    if perf.get("from_cycle"):  # a long run: the figures below are of its newest rows only
        lines.append(f"the figures below are of the newest {perf.get('cycles', 0)} cycles (from cycle "
                     f"{perf['from_cycle']})")
    if "settling_s" in perf:
        # a run stopped a cycle or two after the catch has no steady half to measure: "-"
        lines.append(f"balanced {_figure(perf['balanced_s'], '.2f')} s; settling (|theta| < 0.005 rad) "
                     f"{_figure(perf['settling_s'], '.2f')} s; "
                     f"steady RMS theta {_figure(perf['rms_theta_steady'], '.2e')} rad; "
                     f"steady force RMS {_figure(perf['force_rms_steady'], '.3f')} N")
    if "lateness_us" in perf:
        la = perf["lateness_us"]
        lines.append(f"wake-up lateness p50 {la['p50']:.1f} us, p99 {la['p99']:.1f} us, max {la['max']:.0f} us")
    lines += _stall_lines(summary)
    if summary.get("run_dir"):
        lines.append(f"telemetry    {summary['run_dir']}")
    for problem in summary.get("problems", []):
        lines.append(f"problem      {problem}")
    return "\n".join(lines)


def _format_status(reply: dict) -> str:
    driver = reply["driver"]
    age = driver.get("state_age_s")
    fault = reply.get("fault")
    lines = [f"mode         {reply['mode']} at cycle {reply['cycle']} ({reply['plant']}, {reply['controller']})",
             "fault        " + ("none" if fault is None else f"{fault['reason']} (cycle {fault['cycle']})"),
             f"driver       {driver['state']}" + ("" if age is None else f", reported {age:.2f} s ago")
             + (f"; faults {', '.join(driver['faults'])}" if driver["faults"] else ""),
             f"reference    x = {_figure(reply['reference_m'], '+.3f')} m"]
    state = reply.get("state")
    if state:  # a figure the daemon has not (a NaN estimate) comes as null: "-"
        lines.append("state        " + ", ".join(f"{name} = {_figure(v['value'], '+.4f')} {v['unit']}"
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
                 f"overruns {c['overruns']}, " + _estimator_counts(c))
    lines += _stall_lines(reply)
    if reply.get("telemetry"):
        lines.append(f"telemetry    {reply['telemetry']}")
    for event in reply.get("events", [])[-5:]:
        lines.append(f"event        {event}")
    return "\n".join(lines)


def _cmd_ctl(args: argparse.Namespace) -> int:
    import os

    # The socket from the config by tomllib alone: rtctl.config (pydantic, the codecs,
    # python-can) would cost a status call many times its answer (rtctl.runtime.ctl).
    from .runtime.ctl import DEFAULT_SOCKET, CtlConfigError, parse_setpoint, send_command, socket_from_config

    try:
        path = args.socket or (socket_from_config(args.config) if args.config else DEFAULT_SOCKET)
    except CtlConfigError as exc:
        raise CliError(str(exc)) from None
    arg = None
    extra: dict = {}
    if args.command == "encoders":
        from .runtime.ctl import watch_encoders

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
            print(_format_status(reply) if args.command == "status" else
                  f"ok: {args.command}: {reply.get('did') or ''}; mode {reply.get('mode')}",
                  flush=True)
        except BrokenPipeError:  # `rtctl ctl status | head -3`: the reader has what it wanted
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from .demo import demo_stem, format_table, run_demo

    start = getattr(args, "start", "upright")
    if start == "hanging" and args.plant != "cartpole":
        raise CliError(f"--from hanging: only the cart-pole swings up, not the {args.plant}")
    controller = args.controller or "both"
    if args.cpu is not None and args.cpu not in os.sched_getaffinity(0):
        raise CliError(f"--cpu {args.cpu}: not a CPU this process may use "
                       f"({', '.join(map(str, sorted(os.sched_getaffinity(0))))})")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CliError(f"--out {out}: a file is in the way; give a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CliError(f"--out {out}: cannot create it: {exc.strerror}") from None
    if args.transport == "udp_multicast" and os.geteuid() != 0:
        raise CliError("--transport udp_multicast needs a private network namespace, which needs root; "
                       "use --transport serial (a pty)")
    from firmware_protocol.c_build import CBuildError

    try:
        results, report = run_demo(args.plant, controller, args.transport, args.rate, out, loop_cpu=args.cpu,
                                   driver=args.driver, start=start)
    except CBuildError as exc:  # --driver c without a C compiler: one line, not a traceback
        raise CliError(str(exc)) from None
    if args.json:
        print(strict_dumps(report, indent=1, default=str))
    else:
        print(format_table(results))
        for result in results:
            if result.figure:
                print(f"figure       {result.figure}")
        if report.get("comparison_figure"):
            print(f"figure       {report['comparison_figure']}")
        print(f"report       {out / (demo_stem(args.plant, start) + '-demo.json')}  ({report['wall_s']:.0f} s)")
    return 0 if results and all(r.balanced for r in results) else 1


def _cmd_plot(args: argparse.Namespace) -> int:
    check_output_path(args.out, "--out", image=True)
    from .plot import plot_log

    try:
        print(plot_log(args.log, args.out))
    except (FileNotFoundError, ValueError, KeyError) as exc:
        raise CliError(user_message(exc)) from None
    except OSError as exc:
        raise CliError(f"{args.log}: cannot read or write: {exc.strerror or exc}") from None
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from .export import ExportError, export_run

    try:
        for path in export_run(Path(args.run), args.format, Path(args.out) if args.out else None):
            print(path)
    except ExportError as exc:
        raise CliError(str(exc)) from None
    return 0


def _cmd_scope(args: argparse.Namespace) -> int:
    from .scope import run_scope

    return run_scope(args)


def _cmd_hil(args: argparse.Namespace) -> int:
    try:
        from hil.cli import main as hil_main
    except ImportError:
        raise CliError("the HIL rig is not available in this build") from None
    return hil_main(args.hil_args, prog="rtctl hil")


# -- profile ------------------------------------------------------------------------------
def _cmd_profile(args: argparse.Namespace) -> int:
    from .profile import format_profile, plot_histograms, profile, write_hgrm
    from .runtime.realtime import CpuTaken

    # Without --config: the shipped cart-pole rig configuration (its plant, controller,
    # RT settings and wait), which is what a lab starts its own from.
    cfg = _load_config(args.config or str(EXAMPLE_RIG_CONFIG))
    bar = _progress_bar(100, "profile")

    def progress(what: str, done: float) -> None:
        bar.set_postfix_str(what)
        bar.n = int(100 * done)
        bar.refresh()

    try:
        result = profile(cfg, rate_hz=args.rate or cfg.loop.rate_hz, duration_s=args.duration, rt=args.rt,
                         transport=args.transport, target=args.target, progress=progress)
    except PermissionError as exc:
        raise CliError(f"--transport udp_multicast: {exc}") from None
    except CpuTaken as exc:  # another real-time loop holds the config's CPU: a measurement beside it is of it
        print(f"rtctl: refused: {exc}", file=sys.stderr)
        return EXIT_REFUSED
    except RuntimeError as exc:  # the peer process did not come up
        raise CliError(f"--target {args.target}: {exc}") from None
    finally:
        bar.close()
    histograms = result.pop("_histograms")
    if args.hgrm:
        write_hgrm(next(iter(histograms.values())), args.hgrm)
        result["hgrm"] = args.hgrm
    if args.plot:
        plot_histograms({**result, "_histograms": histograms}, args.plot)
        result["plot"] = args.plot
    print(strict_dumps(result, indent=1, default=str) if args.json else format_profile(result))
    return 0


# -- bench --------------------------------------------------------------------------------
def _cmd_bench(args: argparse.Namespace) -> int:
    import plants

    if args.what == "kernel":
        from .bench import format_kernel_bench, run_kernel_bench

        names = args.plants.split(",") if args.plants else list(plants.NAMES)
        unknown = [n for n in names if n not in plants.NAMES]
        if unknown:
            raise CliError(f"unknown plant {unknown[0]!r}; choose from: {', '.join(plants.NAMES)}")
        result = run_kernel_bench(names, calls=args.calls or KERNEL_CALLS,
                                  progress=None if args.json else lambda n: print(f"  timing {n} ...", file=sys.stderr))
        print(strict_dumps(result, indent=2) if args.json else format_kernel_bench(result))
        return 0
    if args.what == "startup":
        from .bench import format_startup_bench, run_startup_bench

        names = args.plants.split(",") if args.plants else ["cartpole"]
        unknown = [n for n in names if n not in plants.NAMES]
        if unknown:
            raise CliError(f"unknown plant {unknown[0]!r}; choose from: {', '.join(plants.NAMES)}")
        if args.repeats < 1:
            raise CliError("--repeats must be at least 1")
        try:
            result = run_startup_bench(names, repeats=args.repeats, progress=None if args.json else lambda n: print(
                f"  rtctl sim {n}: cold, then {args.repeats} warm ...", file=sys.stderr))
        except RuntimeError as exc:
            print(f"rtctl: bench startup: {exc}", file=sys.stderr)
            return EXIT_REFUSED
        print(strict_dumps(result, indent=2) if args.json else format_startup_bench(result))
        return 0
    if args.what == "faults":
        from .fault_bench import CASES, format_fault_bench, run_fault_bench

        names = [n.strip() for n in args.cases.split(",")] if args.cases else None
        unknown = [n for n in names or () if n not in {c.name for c in CASES}]
        if unknown:
            raise CliError(f"unknown case {unknown[0]!r}; cases: {', '.join(c.name for c in CASES)}")
        result = run_fault_bench(args.duration, names, progress=lambda what: print(f"  {what} ...", file=sys.stderr))
        print(strict_dumps(result, indent=2) if args.json else format_fault_bench(result))
        return 0 if all(r["balanced"] for r in result["rows"]) else EXIT_REFUSED
    if args.what == "protocol":
        try:
            from firmware_protocol.bench import format_protocol_bench, run_protocol_bench
        except ImportError:
            raise CliError("the protocol benchmark is not available in this build") from None
        result = run_protocol_bench(cycles=args.calls or KERNEL_CALLS)
        print(strict_dumps(result, indent=2) if args.json else format_protocol_bench(result))
        return 0
    if args.what == "live":
        from .scope.bench import main as live_bench

        # --duration's default is the faults bench's 60 s; the live bench alternates 10 s windows
        return live_bench(["--duration", f"{args.duration:g}"] + (["--json"] if args.json else []))
    if args.what == "ctl":
        from .ctl_bench import format_ctl_bench, run_ctl_bench

        try:
            result = run_ctl_bench(calls=args.calls or CTL_BENCH_CALLS)
        except RuntimeError as exc:  # a status call failed: no figure to print
            print(f"rtctl: bench ctl: {exc}", file=sys.stderr)
            return EXIT_REFUSED
        print(strict_dumps(result, indent=2) if args.json else format_ctl_bench(result))
        return 0
    raise CliError(f"unknown benchmark {args.what!r}")  # pragma: no cover - argparse restricts it


CTL_DESCRIPTION = ("status | arm | start | swingup | stop | estop | reset | setpoint x=0.1 | trajectory FILE | "
                   "encoders [SECONDS] (the encoder check: the loop cycles with the driver IDLE)")


def _ctl_arguments(ctl: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """``rtctl ctl``'s arguments, on its sub-parser and on :func:`_ctl_parser` alike."""
    ctl.add_argument("command", choices=("status", "arm", "start", "swingup", "stop", "estop", "reset", "setpoint",
                                            "trajectory", "encoders"))
    ctl.add_argument("arg", nargs="?", help="x=METRES for setpoint, a TOML [reference] file for trajectory, "
                                            "SECONDS for encoders (default: until Ctrl-C)")
    ctl.add_argument("--socket", help="the daemon's socket (default: from --config, else /run/rtctl/rtctl.sock)")
    ctl.add_argument("--config", help="rig configuration, to find the socket (only daemon.socket is read)")
    ctl.add_argument("--json", action="store_true", help="print the daemon's reply as JSON")
    ctl.set_defaults(func=_cmd_ctl)
    return ctl


def _ctl_parser() -> argparse.ArgumentParser:
    """``rtctl ctl`` alone: the same arguments, help and errors as its sub-parser, without
    building every other command's (which imports ``plants`` for their help)."""
    return _ctl_arguments(argparse.ArgumentParser(prog="rtctl ctl", description=CTL_DESCRIPTION,
                                                  formatter_class=HelpFormatter))


def build_parser() -> argparse.ArgumentParser:
    import plants

    parser = argparse.ArgumentParser(
        prog="rtctl",
        description="Real-time block backstepping controller for underactuated lab rigs.",
        epilog="Exit status: 0 done; 1 refused, or the run failed what it was asked (the reason on stderr); "
               "2 usage or configuration error.",
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--version", action=_VersionAction)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    def add(name: str, **kwargs) -> argparse.ArgumentParser:
        return sub.add_parser(name, formatter_class=HelpFormatter, **kwargs)

    sim = add("sim", help="simulate a plant's closed loop offline",
              description="Simulate the block backstepping (or LQR) closed loop of one of the book's plants and "
                          "say what happened: converged (every position and velocity within its tolerance to the "
                          "end, and never outside the plant's state limits, e.g. the cart's rail), when, peaks, "
                          "and why not. Exit status 1 when the run did not converge.")
    sim.add_argument("plant", nargs="?", help=f"one of: {', '.join(plants.NAMES)}")
    sim.add_argument("--list", action="store_true", help="list the plants with their state names")
    sim.add_argument("--gains", help="'tuned' or 'tuned-lqr' (the controller files rtctl tune wrote, shipped in "
                                     "rtctl/tuned/), 'book' (the case study's), or a controller file "
                                     "(default: tuned where it ships, else book)")
    sim.add_argument("--ic", help="initial condition overrides, e.g. theta=0.2,x_dot=0 (others: the book's)")
    sim.add_argument("--duration", type=_positive_float, help="simulated seconds (default: the book's span)")
    sim.add_argument("--rate", type=_positive_float, default=1000.0, help="control rate in Hz")
    sim.add_argument("--mode", choices=("zoh", "continuous"), default="zoh",
                     help="zoh: digital loop with zero-order hold; continuous: ideal continuous-time law")
    sim.add_argument("--delay-steps", type=int, help="transport delay in control periods (zoh; default 0, 1 with --digital)")
    sim.add_argument("--digital", action="store_true",
                     help="the controller sees 2048-count encoders through the daemon's Kalman filter (the "
                          "controller file's [estimator] accel_noise, else 0.03; with 1 period of delay)")
    sim.add_argument("--input-limit", type=_limits, help="clamp of each physical input (default: the plant's)")
    sim.add_argument("--no-limit", action="store_true", help="no input clamp at all")
    sim.add_argument("--plant-param", metavar="NAME=VALUE,...",
                     help="simulate a plant with other parameters than the controller's model (model mismatch), "
                          "e.g. m=0.1425; the names are the plant's parameters")
    sim.add_argument("--tol", type=_tolerances, metavar="POS,VEL",
                     default=_Tolerances((DEFAULT_POSITION_TOL, DEFAULT_VELOCITY_TOL)),
                     help="convergence tolerance of the positions (m, rad) and of the velocities (m/s, rad/s); "
                          "one value: every state")
    sim.add_argument("--plot", metavar="PNG", help="write states and input versus time to this image")
    sim.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    sim.set_defaults(func=_cmd_sim)

    from .design.choices import DEFAULT_BUDGET, OBJECTIVES

    tune = add("tune", help="design a controller with a certificate, beside its LQR peer",
               description="Search the law's gains (and the estimator's bandwidth, digitally) on the "
                           "plant's objective, search the LQR peer the same way, compute the physical "
                           "limit by trajectory optimisation, and certify both: structure, zero dynamics, "
                           "psi, regions against the limit, performance.")
    tune.add_argument("plant", help=f"one of: {', '.join(plants.NAMES)}")
    tune.add_argument("--input-limit", type=_limits, help="clamp of each physical input (default: the plant's)")
    tune.add_argument("--box", help="operating box half-widths for the psi search, e.g. theta=1.2,x=0.5")
    tune.add_argument("--seed", type=int, default=0, help="random seed: the same seed gives the same gains")
    tune.add_argument("--budget", type=int, default=DEFAULT_BUDGET,
                      help="candidates each search evaluates (the law's and the peer's: the same)")
    tune.add_argument("--objective", choices=OBJECTIVES,
                      help="what is searched for: region (2-D grid share), book (multiple of the book's initial "
                           "condition), axis (the first unactuated coordinate alone), swing (time to damp it); "
                           "default: region for the cart-pole, swing for the crane, book otherwise")
    tune.add_argument("--scenario", choices=("exact", "digital"),
                      help="what the search scores: exact states, or 1 kHz ZOH + 1 ms delay + 2048-count encoders "
                           "with the Kalman filter (default: digital for the rig's plants, exact otherwise)")
    tune.add_argument("--duration", type=_positive_float, help="seconds each run may take to settle")
    tune.add_argument("--no-state-limits", action="store_true", help="drop the plant's state limits (the cart's rail)")
    tune.add_argument("--max-settle", type=_positive_float, metavar="S", help="constraint: settling from the book's condition")
    tune.add_argument("--max-rms-input", type=_positive_float, metavar="U", help="constraint: RMS input at rest")
    tune.add_argument("--max-slowest-pole", type=float, metavar="P", help="constraint: largest real part of the closed-loop poles")
    tune.add_argument("--max-offset", type=_positive_float, metavar="X", help="constraint: the actuated coordinate's offset at 10 s")
    tune.add_argument("--max-peak-input", type=_positive_float, metavar="U", help="constraint: peak input from the book's condition")
    tune.add_argument("--stages", type=int, choices=range(1, 5), metavar="N",
                      help="a chain of N laws (1-4; default: 1, and for the book objective up to 4 while the "
                           "chain falls short of the book's condition)")
    tune.add_argument("--reach", action="store_true",
                      help="region objective: put laws designed for the largest angle from rest in front of the "
                           "law found (a chain; the law keeps its certified region), kept if it recovers more")
    tune.add_argument("--polish", action="store_true",
                      help="then search each design (the law's last stage and the peer alike) along its loop at "
                           "rest and its filter for the lowest RMS input at rest, no slower to settle and no "
                           "smaller in region, then offer each the loop the other ends with; with --certify, the files "
                           "given")
    tune.add_argument("--rest-stage", action="store_true",
                      help="then put a quieter law behind the law's last stage, taking over inside a small set "
                           "near rest that it is certified to hold (a chain one stage longer): the lowest RMS input "
                           "at rest, settling no slower than the slower design, the region no smaller, the cart held as "
                           "tightly (kept only then)")
    tune.add_argument("--polish-budget", type=int, default=None, metavar="N",
                      help="candidates --polish evaluates per design (default 64) and --rest-stage evaluates (default 160)")
    tune.add_argument("--lqr", action="store_true", help="design only the LQR peer")
    tune.add_argument("--no-peer", action="store_true", help="design only the law (no LQR peer to compare with)")
    tune.add_argument("--no-limit", action="store_true", help="skip the physical limit (trajectory optimisation)")
    tune.add_argument("--out", metavar="TOML", help="write the controller and its certificate to this file")
    tune.add_argument("--peer-out", metavar="TOML", help="write the LQR peer and its certificate to this file")
    tune.add_argument("--json", action="store_true", help="print the certificate as JSON")
    tune.add_argument("--swingup", action="store_true",
                      help="design the swing-up from hanging that hands over to the chain (cart-pole): the energy "
                           "law (--budget evaluations, each four swing-ups), then the minimum-time plan tracked "
                           "by a time-varying LQR (a grid of margins, about 2 min, cached); --out writes the file, "
                           "the plan's rows and a figure of each beside it")
    tune.add_argument("--no-plan", action="store_true",
                      help="with --swingup: the energy law only (the runtime swings up on it)")
    tune.add_argument("--chain", default="tuned", help="with --swingup: the chain it hands over to (default: tuned)")
    tune.add_argument("--travel-limit", type=_positive_float, default=0.42, metavar="M",
                      help="with --swingup: the cart's travel soft limit (default 0.42 m, the rig config's)")
    tune.add_argument("--certify", nargs="+", metavar="TOML",
                      help="no search: certify these controller files (the law's, then optionally its LQR "
                           "peer's) with today's code and limit; with --out/--peer-out, write them back")
    tune.set_defaults(func=_cmd_tune)

    report = add("report", help="regenerate docs/case-studies.md and its plots",
                 description="Run the book's gains, the shipped controllers and their LQR peers on every "
                             "plant against the physical limit, and write the case studies with plots.")
    report.add_argument("--out", default="docs", help="directory for case-studies.md")
    report.add_argument("--plants", help="comma-separated plants (default: all); in an existing "
                        "case-studies.md only their sections are replaced")
    report.add_argument("--no-limit", action="store_true", help="skip the physical limit (trajectory optimisation)")
    report.set_defaults(func=_cmd_report)

    daemon = add("daemon", help="the lab daemon: run the rig's control loop",
                            description="Run the control loop against the driver (or the HIL rig) with a local "
                                        "control socket; SIGTERM, SIGINT, SIGHUP and SIGQUIT stop safely, "
                                        "SIGUSR1/2 are ignored.")
    daemon.add_argument("--config", help="rig configuration (TOML; examples in rtctl/examples/)")
    daemon.add_argument("--help-config", action="store_true", help="list every configuration key with its default and range")
    daemon.add_argument("--autostart", nargs="?", const="start", choices=("start", "swingup"),
                        help="arm and start at once (catch, then balance); --autostart swingup: arm, then swing "
                             "the hanging pendulum up (needs [swingup] gains)")
    daemon.add_argument("--duration", type=_positive_float, help="stop after this many seconds of cycling")
    daemon.add_argument("--no-socket", action="store_true", help="no control socket (batch runs)")
    daemon.add_argument("--json", action="store_true",
                        help="print the run summary as JSON on stdout (events go to stderr)")
    daemon.set_defaults(func=_cmd_daemon)

    _ctl_arguments(add("ctl", help="talk to a running daemon", description=CTL_DESCRIPTION))

    demo = add("demo", help="the book's rig experiment on the simulated rig, end to end",
                          description="Start the HIL rig and the lab daemon as processes placed for this machine, "
                                      "arm, pause, start, and run the book's real-time experiment (cart-pole: "
                                      "section 4.6.2, crane: 4.7) with the tuned law and then the LQR peer; print "
                                      "them side by side and write telemetry and figures. --from hanging: the "
                                      "pendulum starts down and swingup swings it up for the law to catch. Exit 0 "
                                      "only if every run balanced to the end.")
    demo.add_argument("--plant", choices=("cartpole", "crane"), default="cartpole", help="which experiment")
    demo.add_argument("--controller", choices=("tuned", "tuned-lqr", "both"),
                      help="the tuned law, the LQR peer, or both one after the other (default: both; from "
                           "hanging each catches what the same swing-up brings up)")
    demo.add_argument("--from", dest="start", choices=("upright", "hanging"), default="upright",
                      help="upright: the book's experiment (held near upright, start); hanging: the pendulum "
                           "hangs, swingup swings it up (the cart-pole)")
    demo.add_argument("--transport", choices=("serial", "udp_multicast"), default="serial",
                      help="a pty, or python-can udp_multicast in a private network namespace (root)")
    demo.add_argument("--rate", type=_positive_float, default=1000.0, help="control rate [Hz]")
    demo.add_argument("--out", default="demo-out", help="directory for telemetry, figures and the report")
    demo.add_argument("--cpu", type=_cpu, metavar="N",
                      help="the loop's CPU, where its HIL rig runs too, below it; default: one no other "
                           "real-time loop holds (rtctl/placement.py, docs/several-rigs.md)")
    demo.add_argument("--driver", choices=("python", "c"), default="python",
                      help="the HIL rig's driver firmware: the Python reference or the C firmware built for "
                           "this host (docs/firmware.md)")
    demo.add_argument("--json", action="store_true", help="print the report as JSON")
    demo.set_defaults(func=_cmd_demo)

    plot = add("plot", help="plot a run of the daemon",
               description="States (with the reference under x), force and timing of a daemon run, in SI units: "
                           "each arming after the last on one time axis, modes as bands, the clamp and the "
                           "limits dashed, every FAULT with its reason and every event at its cycle.")
    plot.add_argument("log", metavar="RUN", help="a run directory (or its latest link), a segment, or a .npz")
    plot.add_argument("--out", required=True, metavar="PNG", help="the image to write")
    plot.set_defaults(func=_cmd_plot)

    export = add("export", help="convert a run to MCAP, CSV or MATLAB for other tools",
                 description="Write a run directory's telemetry and events in a format other tools open: MCAP "
                             "(Foxglove, PlotJuggler) with a JSON schema per channel, CSV with a header of names "
                             "and units, or a MATLAB .mat. Streams the segments; nothing is loaded whole.")
    export.add_argument("run", metavar="RUN", help="a run directory (or its latest link) or one segment stem")
    fmt = export.add_mutually_exclusive_group(required=True)
    fmt.add_argument("--mcap", dest="format", action="store_const", const="mcap", help="one .mcap file")
    fmt.add_argument("--csv", dest="format", action="store_const", const="csv",
                     help="a telemetry .csv and an events .csv")
    fmt.add_argument("--mat", dest="format", action="store_const", const="mat", help="a MATLAB v5 .mat per segment")
    export.add_argument("--out", metavar="PATH", help="the file (or, for --csv, the stem) to write; default: beside "
                                                      "the run, named after it")
    export.set_defaults(func=_cmd_export)

    scope = add("scope", help="watch the running rig live in a browser (and Foxglove)",
                description="Serve a live scope of a run on localhost: a web page (x with its reference, theta, "
                            "force with its clamp, lateness, the mode as bands, faults marked) and a Foxglove "
                            "WebSocket that Foxglove and PlotJuggler open. It reads what the daemon records (the "
                            "telemetry segments and the event log) and never touches the loop.")
    from .scope import add_arguments as scope_arguments  # argparse only: the scope's own, once

    scope_arguments(scope)
    scope.set_defaults(func=_cmd_scope)

    hil = add("hil", help="the simulated rig (hardware in the loop)", add_help=False,
              description="Everything after 'hil' goes to the HIL rig (rtctl hil --help).")
    hil.add_argument("hil_args", nargs=argparse.REMAINDER)
    hil.set_defaults(func=_cmd_hil)

    prof = add("profile", help="latency profile: kernel, wake-up, I/O, against baselines",
                          description="Measure whether this PC holds the loop rate: kernel cost, wake-up lateness "
                                      "with and without RT settings, SYNC->SENSOR->COMMAND against a responder and "
                                      "the raw ping-pong, cyclictest when installed, and the context (steal time).")
    prof.add_argument("--config", help="rig configuration (plant, controller, RT settings, loop.wake); default: "
                                       "the shipped cart-pole rig, rtctl/examples/rig-cartpole.toml")
    prof.add_argument("--rate", type=_positive_float, help="loop rate in Hz (default: the config's, 1000)")
    prof.add_argument("--duration", type=_positive_float, default=10.0, help="seconds in all (default 10)")
    prof.add_argument("--transport", choices=("serial", "udp_multicast"), default="serial",
                      help="I/O path to the peer: a pty (default), or python-can udp_multicast in a private "
                           "network namespace the profile creates (root)")
    prof.add_argument("--target", choices=("minimal", "hil"), default="minimal",
                      help="the peer in another process: the minimal responder (default) or the HIL rig")
    rt_group = prof.add_mutually_exclusive_group()
    rt_group.add_argument("--rt", dest="rt", action="store_true", default=True, help="also measure with RT settings (default)")
    rt_group.add_argument("--no-rt", dest="rt", action="store_false", help="only without RT settings")
    prof.add_argument("--json", action="store_true", help="print the figures as JSON")
    prof.add_argument("--plot", metavar="PNG", help="OSADL-style latency histogram (log counts)")
    prof.add_argument("--hgrm", metavar="FILE", help="HdrHistogram percentile distribution of the wake-up lateness "
                                                     "(RT settings, the configured wait)")
    prof.set_defaults(func=_cmd_profile)

    bench = add("bench", help="benchmarks that print figures",
                description="Benchmarks; figures are printed with their baseline, never asserted. kernel: ns per "
                            "control call beside a sympy-lambdify baseline, and a fresh process's start-up with "
                            "the kernel cached; startup: the cold start (empty caches: derive and compile) and "
                            "the warm start of 'rtctl sim PLANT', as a user meets them, and the daemon's; protocol: "
                            "codec cost; faults: balancing on the HIL rig through loss, delay, jitter and "
                            "corruption, one at a time and all together; ctl: 'rtctl ctl --config RIG status' in "
                            "fresh processes against a live control socket, beside 'python -c pass'; live: the "
                            "loop's wake-up and SYNC->COMMAND with two live-view clients against none, "
                            "alternating windows of one wall-clock HIL run.")
    bench.add_argument("what", choices=("kernel", "startup", "protocol", "faults", "ctl", "live"),
                       help="which benchmark")
    bench.add_argument("--plants", help="comma-separated plants (kernel: default all; startup: default cartpole)")
    bench.add_argument("--calls", type=_positive_int, metavar="N",
                       help=f"calls per timing repeat (kernel, protocol; default {KERNEL_CALLS}); status calls "
                            f"(ctl; default {CTL_BENCH_CALLS})")
    bench.add_argument("--repeats", type=int, default=3, help="warm starts timed per plant (startup)")
    bench.add_argument("--duration", type=_positive_float, default=60.0,
                       help="faults: seconds of balancing per case; live: seconds of the run (80 s suits it)")
    bench.add_argument("--cases", help="faults: comma-separated cases (default all: none, loss 5%%, delay 3 ms, "
                                       "jitter 0-400 us, corruption 1%%, all together)")
    bench.add_argument("--json", action="store_true", help="print JSON")
    bench.set_defaults(func=_cmd_bench)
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
        func: Callable[[argparse.Namespace], int] | None = _cmd_hil
        args = argparse.Namespace(hil_args=argv[1:])
    else:
        try:
            if argv[:1] == ["ctl"]:  # the short way: a status call under `watch` pays for nothing else
                parser = _ctl_parser()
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
    try:
        return func(args)
    except CliError as exc:
        print(f"rtctl: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("rtctl: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
