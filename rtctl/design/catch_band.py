"""The chain's catch band, and what the swing-up recovers of the grid with a full turn allowed.

The band. Near upright the chain catches a pendulum only where it can still stop it: on the
report's 2-D grid (the cart at rest at the centre) its recovered set is a diagonal strip, the
angle and its rate of opposite signs. The band ``|theta + lead * theta_dot| <= band`` is the
strip with the most grid points inside the handover window such that the chain, started
there, recovers every one of them; the swing-up then hands over only inside it (the swing-up
file's ``[swingup.catch.<controller>]``, read by the runtime's decision and by the study).

The full turn. From every grid point the energy law swings from wherever the pendulum is and
hands over inside the band; a point counts when the chain then holds the pendulum upright,
the force within the clamp and the cart within the soft limit throughout. The limit with a
full turn allowed: a point the swing-up recovers is witnessed by its own run on the model,
within the limits; each other point is asked of the trajectory optimisation without the
angle window (:mod:`rtctl.design.limit`).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from plants.base import Plant

from ..controller.swingup import NO_BAND, CatchBand, SwingupGains, swing_up

LEADS_S = np.round(np.arange(0.0, 0.6001, 0.01), 4)  # the band's leads tried
CHAIN_SECONDS = 6.0      # the chain alone, from a grid point
SWING_SECONDS = 25.0     # the swing and the catch, from a grid point
FULL_TURN_HORIZON_S = 8.0  # the program's horizon for a point the swing-up missed


@dataclass(frozen=True)
class BandSettings:
    force_limit_n: float = 6.0
    travel_limit_m: float = 0.42
    rate_hz: float = 1000.0
    points: int = 25         # the report's grid: +-0.3 rad x +-1.5 rad/s, points x points


@dataclass
class ControllerBand:
    """One controller's band, the chain's own map it was fitted in and the swing-up's map."""

    controller: str
    band: CatchBand
    band_points: int                 # grid points inside the band and the window
    chain_map: np.ndarray            # bool (q, p): the chain alone recovers
    swing_map: np.ndarray            # bool (q, p): the swing-up and the catch recover
    catch_s: np.ndarray              # when the final catch began (nan: missed)
    peak_abs_x_m: float
    limit_map: np.ndarray | None = None   # bool: recoverable with a full turn (None: not computed)
    program_asked: int = 0                # points the swing-up missed, asked of the program
    program_found: int = 0                # of those, the ones it found a witness for
    no_band_share: float = math.nan       # the swing-up's share handing over on the window and energy alone
    hanging: "HangingCheck | None" = None

    @property
    def swing_share(self) -> float:
        return float(self.swing_map.mean())

    @property
    def limit_share(self) -> float:
        return float(self.limit_map.mean()) if self.limit_map is not None else math.nan

    @property
    def ratio_to_limit(self) -> float:
        if self.limit_map is None or not self.limit_map.any():
            return math.nan
        return float((self.swing_map & self.limit_map).sum() / self.limit_map.sum())


def grid_axes(points: int) -> tuple[np.ndarray, np.ndarray]:
    return np.linspace(-0.3, 0.3, points), np.linspace(-1.5, 1.5, points)


def fit_band(caught: np.ndarray, q: np.ndarray, p: np.ndarray, window_rad: float,
             leads: Sequence[float] = LEADS_S) -> tuple[CatchBand, int]:
    """The band with the most grid points inside ``window_rad`` all of which ``caught`` (bool,
    (len(q), len(p))) holds, and that count; ties go to the smaller lead. ValueError when no
    grid point inside the window is recovered by a band at any lead."""
    qq, pp = np.meshgrid(q, p, indexing="ij")
    inside = np.abs(qq) < window_rad
    best: tuple[int, float, float] = (0, 0.0, 0.0)
    for lead in leads:
        reach = np.abs(qq + lead * pp)
        missed = reach[inside & ~caught]
        band = float(missed.min()) if missed.size else math.inf
        count = int((inside & (reach < band)).sum())
        band_kept = float(reach[inside & (reach < band)].max()) if count else 0.0
        if count > best[0]:
            best = (count, float(lead), band_kept)
    if best[0] == 0:
        raise ValueError("the chain does not recover the grid's points near upright at rest: no catch band")
    return CatchBand(best[1], best[2]), best[0]


def chain_map(plant: Plant, gains: SwingupGains, chain, q: np.ndarray, p: np.ndarray,
              settings: BandSettings) -> np.ndarray:
    """Whether the chain alone, started at each grid point, holds the pendulum upright."""
    step, buf, layout = chain
    out = np.zeros((len(q), len(p)), dtype=bool)
    for i, qi in enumerate(q):
        for j, pj in enumerate(p):
            run = swing_up(plant, gains, np.array([0.0, qi, 0.0, pj]), chain_step=step, chain_buffer=buf,
                           chain_layout=layout, duration_s=CHAIN_SECONDS, rate_hz=settings.rate_hz,
                           travel_limit_m=settings.travel_limit_m, force_limit_n=settings.force_limit_n,
                           max_handovers=1, start_on_chain=True)
            out[i, j] = run.caught
    return out


def swing_map(plant: Plant, gains: SwingupGains, chain, q: np.ndarray, p: np.ndarray, band: CatchBand,
              settings: BandSettings, progress: Callable[[int, int], None] | None = None
              ) -> tuple[np.ndarray, np.ndarray, float]:
    """The swing-up from each grid point, handing over inside ``band``: (caught, catch time
    (nan: missed), the largest |x| of the runs caught)."""
    step, buf, layout = chain
    caught = np.zeros((len(q), len(p)), dtype=bool)
    catch_s = np.full((len(q), len(p)), math.nan)
    peak = 0.0
    for i, qi in enumerate(q):
        for j, pj in enumerate(p):
            run = swing_up(plant, gains, np.array([0.0, qi, 0.0, pj]), chain_step=step, chain_buffer=buf,
                           chain_layout=layout, duration_s=SWING_SECONDS, rate_hz=settings.rate_hz,
                           travel_limit_m=settings.travel_limit_m, force_limit_n=settings.force_limit_n, band=band)
            caught[i, j] = run.caught
            if run.caught:
                catch_s[i, j] = run.caught_s
                peak = max(peak, run.peak_abs_x)
        if progress:
            progress(i + 1, len(q))
    return caught, catch_s, peak


def full_turn_limit(plant: Plant, result: ControllerBand, q: np.ndarray, p: np.ndarray,
                    settings: BandSettings) -> None:
    """``result.limit_map``: the swing-up's own runs as witnesses, the program (no angle window,
    the soft limit, the clamp) at each point they missed."""
    from .limit import LimitSolver, cached_point, plant_problem

    limit = result.swing_map.copy()
    missed = np.argwhere(~limit)
    if len(missed):
        bound = np.array([settings.travel_limit_m, math.inf, math.inf, math.inf])
        problem = plant_problem(plant, input_limit=(settings.force_limit_n,), state_bound=bound,
                                horizon_s=FULL_TURN_HORIZON_S, intervals=160, rate_hz=settings.rate_hz)
        solver: LimitSolver | None = None
        for i, j in missed:
            x0 = np.array([0.0, q[i], 0.0, p[j]])

            def solve(x0=x0):
                nonlocal solver
                solver = solver or LimitSolver(problem)
                return solver.point(x0)[0]
            verdict = cached_point(problem.key, ("full-turn", float(q[i]), float(p[j])), solve)
            limit[i, j] = verdict["feasible"]
    result.limit_map = limit
    result.program_asked, result.program_found = len(missed), int(limit.sum() - result.swing_map.sum())


def design_band(plant: Plant, gains: SwingupGains, controller: str, settings: BandSettings,
                progress: Callable[[str], None] | None = None, with_limit: bool = True,
                compare: bool = False) -> ControllerBand:
    """The band of ``controller`` (a controller spec: tuned, tuned-lqr or a file) and the
    swing-up's full-turn map with it (``compare``: and without it)."""
    from .swingup import chain_for

    say = progress or (lambda text: None)
    chain = chain_for(plant, controller, settings.force_limit_n)
    q, p = grid_axes(settings.points)
    say(f"{controller}: the chain alone from {q.size * p.size} grid points")
    alone = chain_map(plant, gains, chain, q, p, settings)
    band, count = fit_band(alone, q, p, gains.handover_rad)
    say(f"{controller}: band |theta + {band.lead_s:.2f} s theta_dot| <= {band.band_rad:.3f} rad "
        f"({count} grid points); the swing-up from every point")
    caught, catch_s, peak = swing_map(plant, gains, chain, q, p, band, settings,
                                      progress=lambda i, n: say(f"{controller}: swing-up row {i}/{n}")
                                      if i % 5 == 0 else None)
    result = ControllerBand(controller, band, count, alone, caught, catch_s, peak)
    if compare:
        say(f"{controller}: the swing-up from every point without the band")
        result.no_band_share = float(swing_map(plant, gains, chain, q, p, NO_BAND, settings)[0].mean())
    if with_limit:
        full_turn_limit(plant, result, q, p, settings)
    return result


@dataclass
class HangingCheck:
    """The swing-ups from hanging with the band: the file's plan and the energy law."""

    plan_caught: int
    plan_starts: int
    plan_worst_catch_s: float
    energy_caught: int
    energy_starts: int
    energy_worst_catch_s: float
    limit_s: float


def hanging_check(plant: Plant, gains: SwingupGains, swingup_path: str, controller: str, band: CatchBand,
                  settings: BandSettings) -> HangingCheck:
    """The shipped swing-ups from hanging with ``band`` at the handover: the file's plan
    (tracked on the measured state) from the plan's check starts, the energy law from its
    design's starts."""
    import tomllib

    from .swingup import SwingupSettings, chain_for, hanging_starts
    from .swingup_track import TrackEvaluator, TrackSettings, check_starts

    with open(swingup_path, "rb") as f:
        plan = tomllib.load(f)["swingup"].get("plan")
    ev = TrackEvaluator(plant, force_limit_n=settings.force_limit_n, travel_limit_m=settings.travel_limit_m,
                        starts=check_starts(), chain=controller, band=band)
    if plan is not None:
        out = ev.evaluate(TrackSettings(plan["time_margin"], plan["force_margin"], plan["handover_rad"]))
        plan_caught = sum(r.caught for r in out.runs)
        plan_worst = max((r.caught_s for r in out.runs if r.caught), default=math.nan)
        plan_starts = len(out.runs)
    else:
        plan_caught, plan_worst, plan_starts = 0, math.nan, 0
    step, buf, layout = chain_for(plant, controller, settings.force_limit_n)
    starts = hanging_starts(SwingupSettings(starts=8))
    runs = [swing_up(plant, gains, x0, chain_step=step, chain_buffer=buf, chain_layout=layout, duration_s=SWING_SECONDS,
                     rate_hz=settings.rate_hz, travel_limit_m=settings.travel_limit_m,
                     force_limit_n=settings.force_limit_n, band=band) for x0 in starts]
    return HangingCheck(plan_caught, plan_starts, plan_worst, sum(r.caught for r in runs), len(runs),
                        max((r.caught_s for r in runs if r.caught), default=math.nan), float(ev.limit.feasible_s))


def format_check(check: HangingCheck) -> str:
    return (f"  from hanging with the band: the plan caught {check.plan_caught}/{check.plan_starts}, latest "
            f"{check.plan_worst_catch_s:.2f} s = {check.plan_worst_catch_s / check.limit_s:.2f} x the minimum time "
            f"({check.limit_s:.3f} s); the energy law caught {check.energy_caught}/{check.energy_starts}, latest "
            f"{check.energy_worst_catch_s:.2f} s")


# -- the file, the figure, the command line -----------------------------------------------
def catch_table(result: ControllerBand, settings: BandSettings, command: str) -> dict:
    caught = result.catch_s[np.isfinite(result.catch_s)]
    table = {
        "lead_s": result.band.lead_s, "band_rad": result.band.band_rad,
        "certificate": {
            "command": command,
            "grid": f"theta0 in [-0.3, 0.3] x theta_dot0 in [-1.5, 1.5], {settings.points} x {settings.points}, "
                    f"cart at rest at the centre, the true state, {settings.rate_hz:g} Hz",
            "force_limit_n": settings.force_limit_n, "travel_limit_m": settings.travel_limit_m,
            "band_points": result.band_points,
            "chain_share": float(result.chain_map.mean()),
            "full_turn_share": result.swing_share,
            "worst_catch_s": float(caught.max()) if caught.size else -1.0,
            "caught_peak_abs_x_m": result.peak_abs_x_m,
        }}
    if result.limit_map is not None:
        table["certificate"].update(full_turn_limit_share=result.limit_share, ratio_to_limit=result.ratio_to_limit,
                                    limit_program_asked=result.program_asked,
                                    limit_program_found=result.program_found)
    if math.isfinite(result.no_band_share):
        table["certificate"]["no_band_share"] = result.no_band_share
    if result.hanging is not None:
        h = result.hanging
        table["certificate"].update(hanging_plan_caught=h.plan_caught, hanging_plan_starts=h.plan_starts,
                                    hanging_plan_worst_catch_s=h.plan_worst_catch_s,
                                    hanging_energy_caught=h.energy_caught, hanging_energy_starts=h.energy_starts,
                                    hanging_energy_worst_catch_s=h.energy_worst_catch_s)
    return table


def write_bands(path: str, results: Sequence[ControllerBand], settings: BandSettings, command: str) -> None:
    """Each controller's ``[swingup.catch.<controller>]`` table into the swing-up file."""
    import tomllib

    import tomli_w

    with open(path, "rb") as f:
        doc = tomllib.load(f)
    catch = doc["swingup"].setdefault("catch", {})
    for result in results:
        catch[result.controller] = catch_table(result, settings, command)
    with open(path, "wb") as f:
        tomli_w.dump(doc, f)


def format_result(result: ControllerBand) -> str:
    caught = result.catch_s[np.isfinite(result.catch_s)]
    latest = caught.max() if caught.size else math.nan
    no_band = (f" ({100 * result.no_band_share:.1f}% without the band)" if math.isfinite(result.no_band_share)
               else "")
    line = (f"{result.controller}: band |theta + {result.band.lead_s:.2f} s theta_dot| <= "
            f"{result.band.band_rad:.3f} rad ({result.band_points} grid points); the chain alone recovers "
            f"{100 * result.chain_map.mean():.1f}% of the grid, the swing-up and the catch "
            f"{100 * result.swing_share:.1f}%{no_band} (latest catch {latest:.2f} s, "
            f"|x| <= {result.peak_abs_x_m:.3f} m)")
    if result.limit_map is not None:
        line += (f"; the limit with a full turn {100 * result.limit_share:.1f}% (the program found a witness at "
                 f"{result.program_found} of the {result.program_asked} points missed), the swing-up "
                 f"{100 * result.ratio_to_limit:.1f}% of it")
    return line


def plot(results: Sequence[ControllerBand], path: str, settings: BandSettings) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    from .swingup import save_figure

    q, p = grid_axes(settings.points)
    fig, axes = plt.subplots(1, len(results), figsize=(6.2 * len(results), 5.2), squeeze=False)
    cmap = ListedColormap(["#d62728", "#9ecae1", "#2ca02c"])
    for ax, result in zip(axes[0], results):
        code = np.where(result.swing_map, np.where(result.chain_map, 2, 1), 0)
        ax.pcolormesh(q, p, code.T, cmap=cmap, vmin=0, vmax=2, shading="nearest")
        lead, band = result.band.lead_s, result.band.band_rad
        for sign in (-1.0, 1.0):
            ax.plot(q, (sign * band - q) / lead if lead > 0 else np.full_like(q, np.nan), "k--", lw=1.2)
        ax.set_ylim(p[0], p[-1])
        ax.set_xlabel("theta0 [rad]")
        ax.set_ylabel("theta_dot0 [rad/s]")
        ax.set_title(f"{result.controller}: {100 * result.swing_share:.1f}% recovered\n"
                     f"green: the chain alone recovers it too; blue: after a full turn; red: missed", fontsize=10)
    fig.suptitle(f"Swing-up and catch from the grid, |F| <= {settings.force_limit_n:g} N, "
                 f"|x| <= {settings.travel_limit_m:g} m; dashed: the catch band", fontsize=11)
    save_figure(fig, path)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rtctl.design.catch_band",
                                 description="Fit each controller's catch band on the report's 2-D grid, then swing "
                                             "up and catch from every grid point with a full turn allowed; print "
                                             "the shares against the full-turn limit.")
    ap.add_argument("--swingup", default="rtctl/tuned/cartpole-swingup.toml",
                    help="the swing-up file (default the shipped one)")
    ap.add_argument("--controllers", nargs="+", default=["tuned", "tuned-lqr"],
                    help="controller specs to fit a band for (default: tuned tuned-lqr)")
    ap.add_argument("--points", type=int, default=25, help="grid points a side (default 25, the report's)")
    ap.add_argument("--travel", type=float, default=0.42, help="the soft limit |x| in m (default 0.42)")
    ap.add_argument("--force", type=float, default=6.0, help="the force clamp |F| in N (default 6)")
    ap.add_argument("--no-limit", action="store_true", help="skip the full-turn limit at the missed points")
    ap.add_argument("--plot", metavar="PNG", help="write the maps (PNG)")
    ap.add_argument("--write", action="store_true", help="write the bands into the swing-up file")
    args = ap.parse_args(argv)
    if args.points < 3:
        ap.error(f"--points must be at least 3, not {args.points}")

    import plants

    from ..controller.swingup import load_swingup

    try:
        gains = load_swingup(args.swingup)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    plant = plants.get("cartpole")
    settings = BandSettings(force_limit_n=args.force, travel_limit_m=args.travel, points=args.points)
    say = lambda line: print("  " + line, file=sys.stderr, flush=True)  # noqa: E731
    t0 = time.perf_counter()
    results = []
    for controller in args.controllers:
        try:
            results.append(design_band(plant, gains, controller, settings, progress=say,
                                       with_limit=not args.no_limit, compare=True))
        except ValueError as exc:
            print(f"error: {controller}: {exc}", file=sys.stderr)
            return 1
    for result in results:
        say(f"{result.controller}: the swing-ups from hanging with the band")
        result.hanging = hanging_check(plant, gains, args.swingup, result.controller, result.band, settings)
    for result in results:
        print(format_result(result))
        print(format_check(result.hanging))
    print(f"  {time.perf_counter() - t0:.0f} s")
    if args.plot:
        plot(results, args.plot, settings)
        print(f"wrote {args.plot}")
    if args.write:
        argv_text = " ".join(sys.argv[1:] if argv is None else argv)
        write_bands(args.swingup, results, settings, f"python -m rtctl.design.catch_band {argv_text}")
        print(f"wrote the [swingup.catch] tables of {args.swingup}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
