"""``rtctl bench``: benchmarks that print figures beside their baselines, never asserted."""

from __future__ import annotations

import argparse
import sys

from ..jsonout import strict_dumps
from .common import EXIT_REFUSED, CliError, add_command, positive_float, positive_int

KERNEL_CALLS = 20000  # rtctl bench kernel and protocol: calls per timing repeat
CTL_BENCH_CALLS = 30  # rtctl.ctl_bench.DEFAULT_CALLS, restated for --help (a test keeps the two equal)

DESCRIPTION = ("Benchmarks; figures are printed with their baseline, never asserted. kernel: ns per "
               "control call beside a sympy-lambdify baseline, and a fresh process's start-up with "
               "the kernel cached; startup: the cold start (empty caches: compile the shipped sources) and "
               "the warm start of 'rtctl sim PLANT', as a user meets them, and the daemon's; protocol: "
               "codec cost; faults: balancing on the HIL rig through loss, delay, jitter and "
               "corruption, one at a time and all together; ctl: 'rtctl ctl --config RIG status' in "
               "fresh processes against a live control socket, beside 'python -c pass'; live: the "
               "loop's wake-up and SYNC->COMMAND with two live-view clients against none, "
               "alternating windows of one wall-clock HIL run; dask: a parameter box of rtctl robust in this "
               "process, then on a local Dask cluster of one and of two workers, with the ratios and whether "
               "the figures are the same.")


def register(subparsers) -> None:
    bench = add_command(subparsers, "bench", run, help="benchmarks that print figures", description=DESCRIPTION)
    bench.add_argument("what", choices=("kernel", "startup", "protocol", "faults", "ctl", "live", "dask"),
                       help="which benchmark")
    bench.add_argument("--plants", help="comma-separated plants (kernel: default all; startup: default cartpole)")
    bench.add_argument("--calls", type=positive_int, metavar="N",
                       help=f"calls per timing repeat (kernel, protocol; default {KERNEL_CALLS}); status calls "
                            f"(ctl; default {CTL_BENCH_CALLS})")
    bench.add_argument("--repeats", type=int, default=3, help="warm starts timed per plant (startup)")
    bench.add_argument("--duration", type=positive_float, default=60.0,
                       help="faults: seconds of balancing per case; live: seconds of the run (80 s suits it)")
    bench.add_argument("--cases", help="faults: comma-separated cases (default all: none, loss 5%%, delay 3 ms, "
                                       "jitter 0-400 us, corruption 1%%, all together)")
    bench.add_argument("--json", action="store_true", help="print JSON")


def _plants(text: str | None, default: list[str]) -> list[str]:
    """``--plants``: the comma-separated names, each one of the plants, else ``default``."""
    import plants

    names = text.split(",") if text else default
    unknown = [n for n in names if n not in plants.NAMES]
    if unknown:
        raise CliError(f"unknown plant {unknown[0]!r}; choose from: {', '.join(plants.NAMES)}")
    return names


def run(args: argparse.Namespace) -> int:
    import plants

    if args.what == "kernel":
        from ..bench import format_kernel_bench, run_kernel_bench

        names = _plants(args.plants, list(plants.NAMES))
        result = run_kernel_bench(names, calls=args.calls or KERNEL_CALLS,
                                  progress=None if args.json else lambda n: print(f"  timing {n} ...", file=sys.stderr))
        print(strict_dumps(result, indent=2) if args.json else format_kernel_bench(result))
        return 0
    if args.what == "startup":
        from ..bench import format_startup_bench, run_startup_bench

        names = _plants(args.plants, ["cartpole"])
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
        from ..fault_bench import CASES, format_fault_bench, run_fault_bench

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
        from ..scope.bench import main as live_bench

        # --duration's default is the faults bench's 60 s; the live bench alternates 10 s windows
        return live_bench(["--duration", f"{args.duration:g}"] + (["--json"] if args.json else []))
    if args.what == "dask":
        try:
            import dask.distributed  # noqa: F401 - said before any work
        except ImportError:
            raise CliError("bench dask needs dask.distributed: pip install 'rtctl[design]'") from None
        from ..design.robust_bench import format_dask_bench, run_dask_bench

        result = run_dask_bench(progress=None if args.json else lambda what: print(f"  {what} ...", file=sys.stderr))
        print(strict_dumps(result, indent=2) if args.json else format_dask_bench(result))
        return 0 if all(r["same_figures"] for r in result["rows"]) else EXIT_REFUSED
    if args.what == "ctl":
        from ..ctl_bench import format_ctl_bench, run_ctl_bench

        try:
            result = run_ctl_bench(calls=args.calls or CTL_BENCH_CALLS)
        except RuntimeError as exc:  # a status call failed: no figure to print
            print(f"rtctl: bench ctl: {exc}", file=sys.stderr)
            return EXIT_REFUSED
        print(strict_dumps(result, indent=2) if args.json else format_ctl_bench(result))
        return 0
    raise CliError(f"unknown benchmark {args.what!r}")  # pragma: no cover - argparse restricts it
