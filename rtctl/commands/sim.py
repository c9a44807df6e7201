"""``rtctl sim``: simulate a plant's closed loop offline and say what happened."""

from __future__ import annotations

import argparse
import sys
import time

from ..jsonout import strict_dumps
from .common import (EXIT_REFUSED, CliError, Tolerances, add_command, check_output_path, limits, positive_float,
                     progress_bar, tolerances, user_message)

# rtctl.sim.command's DEFAULT_TOLERANCE and DEFAULT_VELOCITY_TOLERANCE, restated so that --help
# shows them without importing numpy and Numba (a test keeps the two equal).
DEFAULT_POSITION_TOL = 0.01
DEFAULT_VELOCITY_TOL = 0.05


def register(subparsers) -> None:
    import plants

    sim = add_command(subparsers, "sim", run, help="simulate a plant's closed loop offline",
                      description="Simulate the block backstepping (or LQR) closed loop of one of the book's plants "
                                  "and say what happened: converged (every position and velocity within its "
                                  "tolerance to the end, and never outside the plant's state limits, e.g. the cart's "
                                  "rail), when, peaks, and why not. Exit status 1 when the run did not converge.")
    sim.add_argument("plant", nargs="?", help=f"one of: {', '.join(plants.NAMES)}")
    sim.add_argument("--list", action="store_true", help="list the plants with their state names")
    sim.add_argument("--gains", help="'tuned' or 'tuned-lqr' (the controller files rtctl tune wrote, shipped in "
                                     "rtctl/tuned/), 'book' (the case study's), or a controller file "
                                     "(default: tuned where it ships, else book)")
    sim.add_argument("--ic", help="initial condition overrides, e.g. theta=0.2,x_dot=0 (others: the book's)")
    sim.add_argument("--duration", type=positive_float, help="simulated seconds (default: the book's span)")
    sim.add_argument("--rate", type=positive_float, default=1000.0, help="control rate in Hz")
    sim.add_argument("--mode", choices=("zoh", "continuous"), default="zoh",
                     help="zoh: digital loop with zero-order hold; continuous: ideal continuous-time law")
    sim.add_argument("--delay-steps", type=int, help="transport delay in control periods (zoh; default 0, 1 with --digital)")
    sim.add_argument("--digital", action="store_true",
                     help="the controller sees 2048-count encoders through the daemon's Kalman filter (the "
                          "controller file's [estimator] accel_noise, else 0.03; with 1 period of delay)")
    sim.add_argument("--input-limit", type=limits, help="clamp of each physical input (default: the plant's)")
    sim.add_argument("--no-limit", action="store_true", help="no input clamp at all")
    sim.add_argument("--plant-param", metavar="NAME=VALUE,...",
                     help="simulate a plant with other parameters than the controller's model (model mismatch), "
                          "e.g. m=0.1425; the names are the plant's parameters")
    sim.add_argument("--tol", type=tolerances, metavar="POS,VEL",
                     default=Tolerances((DEFAULT_POSITION_TOL, DEFAULT_VELOCITY_TOL)),
                     help="convergence tolerance of the positions (m, rad) and of the velocities (m/s, rad/s); "
                          "one value: every state")
    sim.add_argument("--plot", metavar="PNG", help="write states and input versus time to this image")
    sim.add_argument("--json", action="store_true", help="print one JSON object instead of the table")


def run(args: argparse.Namespace) -> int:
    import plants

    from ..sim.command import SimRequest, format_summary, parse_assignments, parse_ic, plot, summarize
    from ..sim.command import run as simulate  # this module's run is the command's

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
            bar = progress_bar(total, f"sim {args.plant}")
        bar.n = done
        bar.refresh()

    started = time.perf_counter()

    def stage(what: str) -> None:
        print(f"rtctl: first run of this kernel: {what} ...", file=sys.stderr, flush=True)

    try:
        sim = simulate(request, progress=progress, stage=stage)
    except (KeyError, ValueError) as exc:
        raise CliError(user_message(exc)) from None
    finally:
        if bar is not None:
            bar.close()
    if sim.cold:
        print(f"rtctl: {'derived, ' if sim.derived else ''}compiled and ran in {time.perf_counter() - started:.1f} s; "
              f"later runs load the kernel from the cache", file=sys.stderr, flush=True)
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
