"""``rtctl tune``: design a controller with a certificate, beside its LQR peer (``--swingup``: the
swing-up that hands over to it)."""

from __future__ import annotations

import argparse
import math
import shlex
import sys
from pathlib import Path

from ..jsonout import strict_dumps
from .common import CliError, add_command, limits, positive_float, user_message


def register(subparsers) -> None:
    import plants

    from ..design.choices import DEFAULT_BUDGET, OBJECTIVES

    tune = add_command(subparsers, "tune", run, help="design a controller with a certificate, beside its LQR peer",
                       description="Search the law's gains (and the estimator's bandwidth, digitally) on the "
                                   "plant's objective, search the LQR peer the same way, compute the physical "
                                   "limit by trajectory optimisation, and certify both: structure, zero dynamics, "
                                   "psi, regions against the limit, performance.")
    tune.add_argument("plant", help=f"one of: {', '.join(plants.NAMES)}")
    tune.add_argument("--input-limit", type=limits, help="clamp of each physical input (default: the plant's)")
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
    tune.add_argument("--duration", type=positive_float, help="seconds each run may take to settle")
    tune.add_argument("--no-state-limits", action="store_true", help="drop the plant's state limits (the cart's rail)")
    tune.add_argument("--max-settle", type=positive_float, metavar="S", help="constraint: settling from the book's condition")
    tune.add_argument("--max-rms-input", type=positive_float, metavar="U", help="constraint: RMS input at rest")
    tune.add_argument("--max-slowest-pole", type=float, metavar="P", help="constraint: largest real part of the closed-loop poles")
    tune.add_argument("--max-offset", type=positive_float, metavar="X", help="constraint: the actuated coordinate's offset at 10 s")
    tune.add_argument("--max-peak-input", type=positive_float, metavar="U", help="constraint: peak input from the book's condition")
    tune.add_argument("--stages", type=int, choices=range(1, 5), metavar="N",
                      help="a chain of N laws (1-4; default: 1, and for the book objective up to 4 while the "
                           "chain falls short of the book's condition)")
    tune.add_argument("--reach", action="store_true",
                      help="region objective: put laws designed for the largest angle from rest in front of the "
                           "law found (a chain; the law keeps its certified region), kept if it recovers more; the "
                           "LQR peer gets the same with LQRs (a chain of LQRs), searched alike")
    tune.add_argument("--polish", action="store_true",
                      help="then search each design (the law's last stage and the peer alike) along its loop at "
                           "rest and its filter for the lowest RMS input at rest, no slower to settle and no "
                           "smaller in region, then offer each the loop the other ends with; with --certify, the files "
                           "given")
    tune.add_argument("--rest-stage", action="store_true",
                      help="then put a quieter controller behind each design's last stage (a law behind the "
                           "law's, an LQR behind the peer's), taking over inside a small set near rest that it is "
                           "certified to hold (a chain one stage longer): the lowest RMS input at rest, settling no "
                           "slower than the slower design, the region no smaller, the cart held as tightly (kept "
                           "only then)")
    tune.add_argument("--polish-budget", type=int, default=None, metavar="N",
                      help="candidates --polish evaluates per design (default 64) and --rest-stage evaluates (default 160)")
    tune.add_argument("--robust", action="store_true",
                      help="score every candidate of both searches (and a chain's stages) on the worst of the model "
                           "and the corners of a box of plant parameters where the peer's start does worst, then "
                           "certify both over the whole box (the corners and samples; see docs/robustness.md)")
    tune.add_argument("--robust-box", default="", metavar="BOX",
                      help="with --robust: change the default box (as rtctl robust --box: M=0.9:1.1,b=0.02..0.1)")
    tune.add_argument("--robust-corners", type=int, default=4, metavar="N",
                      help="with --robust: the corners each candidate is scored on besides the model")
    tune.add_argument("--robust-samples", type=int, default=8, metavar="N",
                      help="with --robust: the robust certificate's samples inside the box, besides every corner")
    tune.add_argument("--spread", type=int, default=0, metavar="N",
                      help="then the figures at rest (RMS input, the cart's wander) of the law and the peer over N "
                           "sets of random starts (set 0 is the certificate's), and which is lower in how many: a "
                           "side is called lower only when it is in every set")
    tune.add_argument("--dask", metavar="ADDRESS",
                      help="run the searches' populations on the Dask scheduler at ADDRESS (tcp://host:8786; its "
                           "workers need rtctl installed), the same designs as here; the polish, the rest stage "
                           "and the certificates run in this process (docs/robustness.md says how a lab starts one)")
    tune.add_argument("--lqr", action="store_true", help="design only the LQR peer")
    tune.add_argument("--no-peer", action="store_true", help="design only the law (no LQR peer to compare with)")
    tune.add_argument("--no-limit", action="store_true", help="skip the physical limit (trajectory optimisation)")
    tune.add_argument("--out", metavar="TOML", help="write the controller and its certificate to this file")
    tune.add_argument("--peer-out", metavar="TOML", help="write the LQR peer and its certificate to this file")
    tune.add_argument("--json", action="store_true", help="print the certificate as JSON")
    tune.add_argument("--swingup", action="store_true",
                      help="design the swing-up from hanging that hands over to the chain (cart-pole): the energy "
                           "law (--budget evaluations, each four swing-ups), then the minimum-time plan tracked "
                           "by a time-varying LQR (a grid of margins, about 2 min, cached), then the chain's catch "
                           "band (about 1 min); --out writes the file, the plan's rows and a figure of each beside it")
    tune.add_argument("--no-plan", action="store_true",
                      help="with --swingup: the energy law only (the runtime swings up on it)")
    tune.add_argument("--no-band", action="store_true",
                      help="with --swingup: no catch band (the handover on the window and the energy alone)")
    tune.add_argument("--chain", default="tuned", help="with --swingup: the chain it hands over to (default: tuned)")
    tune.add_argument("--travel-limit", type=positive_float, default=None, metavar="M",
                      help="with --swingup: the actuated coordinate's travel limit (default: the cart's 0.42 m, the "
                           "rig config's soft limit; the Furuta arm's pi rad, half a turn either way)")
    tune.add_argument("--certify", nargs="+", metavar="TOML",
                      help="no search: certify these controller files (the law's, then optionally its LQR "
                           "peer's) with today's code and limit; with --out/--peer-out, write them back")


def run(args: argparse.Namespace) -> int:
    import plants

    from ..design.choices import MIN_POLISH_BUDGET, POLISH_BUDGET, REST_BUDGET
    from ..design.certificate_text import format_certificate
    from ..design.progress import ProgressPrinter, estimate_for
    from ..design.run import TuneRequest, run_tune
    from ..sim.command import parse_ic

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
                          rest_budget=args.polish_budget if args.polish_budget is not None else REST_BUDGET,
                          robust=args.robust, robust_box=args.robust_box, robust_corners=args.robust_corners,
                          robust_samples=args.robust_samples,
                          command=shlex.join(["rtctl", *args.argv]) if getattr(args, "argv", None) else "",
                          spread=args.spread, dask=args.dask)
    if args.dask:
        try:
            import dask.distributed  # noqa: F401 - said before any work
        except ModuleNotFoundError:
            raise CliError("--dask needs dask.distributed: pip install 'rtctl[design]'") from None
    if args.spread < 0 or args.spread == 1:
        raise CliError("--spread N needs at least 2 sets of starts (set 0 is the certificate's)")
    if args.spread and (args.lqr or args.no_peer):
        raise CliError("--spread sets the law beside its peer: it needs both (no --lqr, no --no-peer)")
    if not args.robust and (args.robust_box or args.robust_corners != 4 or args.robust_samples != 8):
        raise CliError("--robust-box, --robust-corners and --robust-samples shape --robust: give it too")
    if args.robust and (args.robust_corners < 1 or args.robust_samples < 0):
        raise CliError("--robust-corners must be at least 1 and --robust-samples at least 0")
    if request.certify and (args.reach or args.stages or args.lqr):
        raise CliError("--certify certifies the files as they are: --reach, --stages and --lqr are for a search")
    if args.polish_budget is not None and not (args.polish or args.rest_stage):
        raise CliError("--polish-budget is the budget of --polish and --rest-stage: give one of them")
    if args.polish_budget is not None and args.polish_budget < MIN_POLISH_BUDGET:
        raise CliError(f"--polish-budget must be at least {MIN_POLISH_BUDGET} (a population of 6 and one generation)")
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
        from ..controller.gains import jsonable

        print(strict_dumps(jsonable(cert), indent=1))
    else:
        print(format_certificate(cert))
        if "robust" in cert:
            from ..design.robust_text import format_tuned_robust

            print()
            print(format_tuned_robust(cert, plants.get(args.plant)))
        if cert.get("beside_shipped"):
            from ..design.shipped import format_beside_shipped

            for label, entry in sorted(cert["beside_shipped"].items(), key=lambda item: item[0] == "LQR"):
                print()
                print(format_beside_shipped(label, entry))
    return 0


def _tune_swingup(args: argparse.Namespace, plant) -> int:
    from ..design.swingup import (SwingupSettings, format_limit, format_swingup, plot_swingup, swingup_document,
                                  tune_swingup, write_swingup)
    from ..design.swingup_limit import default_travel, swingup_min_time

    if args.lqr or args.certify or args.reach or args.polish or args.rest_stage:
        raise CliError("--swingup designs the swing-up for the shipped chain: --lqr, --certify, --reach, --polish "
                       "and --rest-stage are for the chain's own search")
    force = args.input_limit[0] if args.input_limit else plant.input_limit[0]
    if args.travel_limit is None:
        args.travel_limit = default_travel(plant)
    settings = SwingupSettings(travel_limit_m=args.travel_limit, force_limit_n=force, seed=args.seed)
    say = lambda text: print(f"rtctl tune --swingup: {text}", file=sys.stderr, flush=True)  # noqa: E731
    try:
        design = tune_swingup(plant, chain=args.chain, settings=settings, budget=args.budget, progress=say)
    except (KeyError, ValueError) as exc:
        raise CliError(user_message(exc)) from None
    say("the limit: the minimum time from hanging at rest to upright at rest (trajectory optimisation, cached)")
    limit = swingup_min_time(plant, force_limit_n=force, travel_limit_m=args.travel_limit, progress=say)
    print(format_swingup(design, plant))
    print(format_limit(limit, design))
    if args.out:
        command = " ".join(["rtctl", "tune", plant.name, "--swingup", "--budget", str(args.budget), "--seed",
                            str(args.seed), "--travel-limit", f"{args.travel_limit:g}", "--chain", args.chain]
                           + (["--no-plan"] if args.no_plan else []) + (["--no-band"] if args.no_band else []))
        write_swingup(args.out, swingup_document(design, plant, args.chain, command, limit=limit))
        figure = str(Path(args.out).with_suffix(".png"))
        worst = max(design.runs, key=lambda run: run.caught_s if run.caught else math.inf)
        plot_swingup(worst, figure, settings, plant=plant)
        print(f"wrote {args.out} and {figure} (the latest catch of the starts)")
    code = 0 if args.no_plan else _tune_track(args, plant, force, command if args.out else "", design.worst_catch_s)
    if code or args.no_band:
        return code
    return _tune_band(args, plant, force, design.gains, command if args.out else "")


def _tune_band(args: argparse.Namespace, plant, force: float, gains, command: str) -> int:
    """The chain's catch band, fitted on the report's grid and checked by swinging up from
    every grid point; added to the swing-up file for the chain it was tuned for."""
    from ..design.catch_band import BandSettings, design_band, format_result, write_bands

    say = lambda text: print(f"rtctl tune --swingup: {text}", file=sys.stderr, flush=True)  # noqa: E731
    say("the catch band: fitted inside the chain's own region, then the swing-up from every grid point")
    settings = BandSettings(force_limit_n=force, travel_limit_m=args.travel_limit)
    try:
        result = design_band(plant, gains, args.chain, settings, progress=say, with_limit=False)
    except ValueError as exc:
        print(f"  no catch band: {exc} (the swing-up hands over on the window and the energy alone)")
        return 0
    print(format_result(result))
    print("  the full-turn limit and the peer's band: python -m rtctl.design.catch_band --swingup FILE")
    if args.out:
        write_bands(args.out, [result], settings, command)
        print(f"wrote the [swingup.catch.{args.chain}] table of {args.out}")
    return 0


def _tune_track(args: argparse.Namespace, plant, force: float, command: str, energy_worst_s: float) -> int:
    """The minimum-time plan tracked by a time-varying LQR, beside the energy law: searched,
    printed against the limit, and added to the swing-up file (the runtime tracks it)."""
    from ..design.swingup_track import PlanInfeasible, add_track, design_track, format_check, format_outcome, plot

    say = lambda text: print(f"rtctl tune --swingup: {text}", file=sys.stderr, flush=True)  # noqa: E731
    say("the tracked plan: the minimum-time plan with margins, its margins and handover searched (cached)")
    try:
        ev, search, box = design_track(plant, force_limit_n=force, travel_limit_m=args.travel_limit, progress=say)
    except PlanInfeasible as exc:
        print(f"  no tracked plan: {exc} (the energy law alone swings up)")
        return 0
    print(format_outcome(search.best, ev.limit.feasible_s, ev.limit.infeasible_s, energy_worst_s))
    print(f"  certified from hanging within {box[0]:g} rad, {box[1]:g} rad/s (the runtime tracks it only from "
          f"there, and swings on the energy law from further out)")
    if search.check is not None:
        print(format_check(search.check, ev.limit.feasible_s))
    if args.out:
        rows = add_track(args.out, search.best, search.check, ev.limit, command, box)
        figure = str(Path(args.out).with_name(Path(args.out).stem + "-plan.png"))
        plot(search.best, figure, travel_limit_m=args.travel_limit, force_limit_n=force, limit_s=ev.limit.feasible_s)
        print(f"wrote {rows}, {figure} and the [swingup.plan] table of {args.out}")
    return 0
