"""``rtctl profile``: whether this PC holds the loop rate, figures beside their baselines."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..jsonout import strict_dumps
from .common import EXIT_REFUSED, CliError, add_command, load_config, positive_float, progress_bar

EXAMPLE_RIG_CONFIG = Path(__file__).parent.parent / "examples" / "rig-cartpole.toml"


def register(subparsers) -> None:
    prof = add_command(subparsers, "profile", run, help="latency profile: kernel, wake-up, I/O, against baselines",
                       description="Measure whether this PC holds the loop rate: kernel cost, wake-up lateness "
                                   "with and without RT settings, SYNC->SENSOR->COMMAND against a responder and "
                                   "the raw ping-pong, cyclictest when installed, and the context (steal time).")
    prof.add_argument("--config", help="rig configuration (plant, controller, RT settings, loop.wake); default: "
                                       "the shipped cart-pole rig, rtctl/examples/rig-cartpole.toml")
    prof.add_argument("--rate", type=positive_float, help="loop rate in Hz (default: the config's, 1000)")
    prof.add_argument("--duration", type=positive_float, default=10.0, help="seconds in all (default 10)")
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


def run(args: argparse.Namespace) -> int:
    from ..profile import format_profile, plot_histograms, profile, write_hgrm
    from ..runtime.realtime import CpuTaken

    # Without --config: the shipped cart-pole rig configuration (its plant, controller,
    # RT settings and wait), which is what a lab starts its own from.
    cfg = load_config(args.config or str(EXAMPLE_RIG_CONFIG))
    bar = progress_bar(100, "profile")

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
