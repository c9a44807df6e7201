"""``rtctl build``: compile a rig config's loop before the daemon's first start."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .common import CliError, add_command, user_message

DESCRIPTION = ("Build what the daemon compiles for a rig config (the plant, the kernel, the estimator and the "
               "cycle's compiled decision) into this user's cache ($RTCTL_CACHE_DIR), and stamp it built: under "
               "systemd the daemon refuses a config that is not, rather than compile at its first start. Run it "
               "as the daemon's user after each install or config change. Needs no design tools: the models and "
               "kernels of every plant at its default parameters ship as generated source.")


def register(subparsers) -> None:
    build = add_command(subparsers, "build", run, help="compile a rig config's loop for the daemon (once per install)",
                        description=DESCRIPTION)
    build.add_argument("--config", action="append", metavar="RIG.toml", default=None,
                       help="a rig config to build (repeat for several); default: every shipped "
                            "rtctl/examples/rig-*.toml")
    build.add_argument("--check", action="store_true",
                       help="only say whether each config is built for this user (exit 1 if one is not)")
    build.add_argument("--refresh-shipped", action="store_true",
                       help="developers: derive the shipped models and kernels again with sympy (needs "
                            "rtctl[design]) into plants/generated/, instead of building configs")


def _say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    from plants import codegen

    from ..build import BuildError, build_config, refresh_shipped, shipped_configs
    from ..runtime.build_stamp import stamp_path
    from ..config import ConfigError, load_config

    try:
        if args.refresh_shipped:
            written = refresh_shipped(say=_say)
            print(f"{len(written)} generated modules in {codegen.SHIPPED_DIR}")
            return 0
        configs = [Path(c) for c in args.config] if args.config else shipped_configs()
        status = 0
        for path in configs:
            if args.check:
                built = stamp_path(load_config(path)).exists()
                print(f"{path}: {'built' if built else 'NOT built'} (cache {codegen.cache_dir()})")
                status |= 0 if built else 1
                continue
            done = build_config(path, _say)
            print(f"{path}: built ({done.plant}, {done.controller}) in {done.seconds:.1f} s")
        return status
    except (BuildError, ConfigError, ValueError, KeyError) as exc:
        raise CliError(user_message(exc)) from None
