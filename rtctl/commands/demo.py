"""``rtctl demo``: the book's rig experiment on the simulated rig, end to end."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from ..jsonout import strict_dumps
from .common import CliError, add_command, cpu, positive_float


def register(subparsers) -> None:
    demo = add_command(subparsers, "demo", run, help="the book's rig experiment on the simulated rig, end to end",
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
    demo.add_argument("--rate", type=positive_float, default=1000.0, help="control rate [Hz]")
    demo.add_argument("--out", default="demo-out", help="directory for telemetry, figures and the report")
    demo.add_argument("--cpu", type=cpu, metavar="N",
                      help="the loop's CPU, where its HIL rig runs too, below it; default: one no other "
                           "real-time loop holds (rtctl/placement.py, docs/several-rigs.md)")
    demo.add_argument("--driver", choices=("python", "c"), default="python",
                      help="the HIL rig's driver firmware: the Python reference or the C firmware built for "
                           "this host (docs/firmware.md)")
    demo.add_argument("--json", action="store_true", help="print the report as JSON")


def run(args: argparse.Namespace) -> int:
    from ..demo import demo_stem, format_table, run_demo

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
