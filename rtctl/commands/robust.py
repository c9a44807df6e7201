"""``rtctl robust``: the worst case of a controller and its peer over declared model error."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..jsonout import strict_dumps
from .common import CliError, add_command, positive_int, user_message


def register(subparsers) -> None:
    import plants

    robust = add_command(subparsers, "robust", run,
                         help="the worst case of the law and its peer over a box of plant parameters",
                         description="Run a controller and its peer, each designed on the nominal model, on "
                                     "plants whose physical parameters lie anywhere in a box (the nominal, every "
                                     "corner, and seeded samples inside), in the digital scenario, and print each "
                                     "one's nominal and worst figures side by side: the 2-D region, the largest "
                                     "angle alone, settling, RMS input at rest and the linearised loop's slowest "
                                     "pole. The default box (masses +-10%, lengths +-5%, inertias +-20%, viscous "
                                     "friction x0.5 to x2, gravity fixed) is argued in docs/robustness.md.")
    robust.add_argument("plant", help=f"one of: {', '.join(plants.NAMES)}")
    robust.add_argument("--law", default="tuned",
                        help="the controller: 'tuned' (the shipped file), 'book' or a controller file")
    robust.add_argument("--peer", default="tuned-lqr",
                        help="the peer it is compared with: 'tuned-lqr' (the shipped LQR), or a controller file")
    robust.add_argument("--box", default="",
                        help="change the default box: NAME=LO:HI as factors of the nominal, NAME=LO..HI in the "
                             "parameter's units, NAME=1:1 to hold one fixed; e.g. b=0.2:5,J=0.9:1.1")
    robust.add_argument("--samples", type=int, default=16,
                        help="uniform samples inside the box, besides the nominal and the corners")
    robust.add_argument("--seed", type=int, default=0, help="the samples' seed")
    robust.add_argument("--grid-points", type=positive_int, default=25,
                        help="points per axis of the 2-D grid (the certificate's: 25)")
    robust.add_argument("--out", default=str(Path.home() / "rtctl-report" / "robust"),
                        help="directory for PLANT.json and PLANT.png (default: ~/rtctl-report/robust)")
    robust.add_argument("--dask", metavar="ADDRESS",
                        help="run one task a parameter vector on this Dask scheduler (e.g. tcp://lab-pc:8786; "
                             "docs/robustness.md says how to start one and its workers); default: this process")
    robust.add_argument("--json", action="store_true", help="print the JSON on stdout instead of the table")


def run(args: argparse.Namespace) -> int:
    import plants

    from ..controller.gains import ChainGains, GainsError, load_controller
    from ..design.certificate import default_grid
    from ..design.robust import parse_parameter_box, robust_certificate
    from ..design.robust_text import format_robust, plot_robust
    from .common import progress_bar

    if args.plant not in plants.NAMES:
        raise CliError(f"unknown plant {args.plant!r}; choose from: {', '.join(plants.NAMES)}")
    if args.samples < 0:
        raise CliError(f"--samples {args.samples}: give 0 or more")
    plant = plants.get(args.plant)
    try:
        box = parse_parameter_box(args.box, plant)
    except ValueError as exc:
        raise CliError(f"--box: {exc}") from None
    if not box.ranges:
        raise CliError("--box: no parameter is varied (every one is held fixed)")
    controllers = []
    for option, spec in (("--law", args.law), ("--peer", args.peer)):
        try:
            kind, gains = load_controller(spec, plant)
        except (GainsError, ValueError) as exc:
            raise CliError(f"{option}: {user_message(exc)}") from None
        label = "LQR" if kind == "lqr" else ("chain" if isinstance(gains, ChainGains) else "law")
        if any(label == seen for seen, _, _ in controllers):
            label = f"{label} ({option[2:]})"
        controllers.append((label, kind, gains))
    out = Path(args.out).expanduser()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CliError(f"--out {args.out}: {exc.strerror or exc}") from None
    grid = default_grid(plant, args.grid_points)
    from ..design.robust import MAX_CORNERS

    vectors = 1 + min(2 ** len(box.ranges), MAX_CORNERS) + args.samples
    print(f"rtctl robust: {plant.name}, {vectors} parameter vectors x {len(controllers)} controllers; "
          f"box: {box.describe(plant)}", file=sys.stderr)
    bars: dict[str, object] = {}

    def progress(label: str, done: int, total: int) -> None:
        bar = bars.get(label)
        if bar is None:
            bar = bars[label] = progress_bar(total, label)
        bar.update(1)
        if done == 1 or done == total or done % 8 == 0:
            print(f"  {label}: {done} of {total} vectors", file=sys.stderr, flush=True)
        if done == total:
            bar.close()

    if args.dask:
        try:
            import dask.distributed  # noqa: F401 - only to say so before any work
        except ImportError:
            raise CliError("--dask needs dask.distributed: pip install 'rtctl[design]'") from None
    try:
        result = robust_certificate(plant, controllers, box, samples=args.samples, seed=args.seed, grid=grid,
                                    dask=args.dask, progress=progress)
    except OSError as exc:  # the scheduler unreachable (distributed raises OSError on a connect timeout)
        raise CliError(f"--dask {args.dask}: {exc}") from None
    public = {k: v for k, v in result.items() if not k.startswith("_")}
    json_path, png_path = out / f"{plant.name}.json", out / f"{plant.name}.png"
    json_path.write_text(strict_dumps(public, indent=2) + "\n")
    plot_robust(result, plant, png_path)
    print(strict_dumps(public, indent=2) if args.json else format_robust(result, plant))
    print(f"wrote {json_path} and {png_path}", file=sys.stderr)
    return 0
