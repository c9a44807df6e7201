"""A swing-up near the minimum time: the optimised plan, tracked by a time-varying LQR,
handed over to the certified chain.

The plan is the swing-up limit's program (:mod:`rtctl.design.swingup_limit`, built by
:func:`rtctl.design.limit.plant_problem`, solved by :class:`rtctl.design.limit.LimitSolver`)
from hanging at rest to upright at rest, posed with room for feedback: the horizon is
``(1 + time_margin)`` x the minimum time (the limit's feasible end at the physical bounds),
the force bound ``(1 - force_margin)`` x the clamp and the travel bound ``travel_margin_m``
inside the soft limit. With the horizon longer than the program needs, its small input
regulariser picks the gentlest of the plans that arrive. The plan is sampled at the loop's
rate (each interval integrated on the plant's compiled RK4 from the plan's own state at its
start) with the time-varying LQR's gains from the plan's linearisation (backward Riccati on
the Euler discretisation, ending on the upright LQR: :class:`PlanTracker`).

:func:`tracking_force` is the swing law for :func:`rtctl.controller.swingup.swing_up`
(``swing_force``): ``F = u_ff(k) - K(k) (x - x_ref(k))``, the state as the loop measures it
(:class:`MeasuredDeviation`: counted positions, the plan's rates plus the filtered rate of
the deviation); the chain takes over when the angle modulo a turn enters the handover
window with the energy to reach upright, normally before the plan's end. The search
(:func:`search_tracking`) picks the two margins and the handover angle for the earliest
worst catch over :func:`search_starts` (hanging at rest, and swinging as the rig is let go),
every start caught and held with the cart ``TRAVEL_HEADROOM_M`` inside the travel limit;
of the grid's best the first that also holds ``CHECK_STARTS`` further random starts is
chosen. :func:`add_track` writes the choice for the runtime (one row a cycle).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import itertools
import math
import sys
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from plants.base import Plant

from ..controller.swingup import NO_BAND, CatchBand
from .limit import FORMULATION, MARGIN, TERMINAL_TOL, LimitSolver, _kept, plant_problem
from .swingup_limit import SEARCH_VERSION, PlanTracker, swingup_min_time

PLAN_VERSION = "swingup-track-plan-v1"      # part of the plan's cache key
TRACK_SEARCH_VERSION = "swingup-track-search-v2"  # part of the search's cache key
MISS_COST = 100.0   # s: the cost of a start that is not caught and held (as rtctl.design.swingup)
ENERGY_LAW_WORST_CATCH_S = 5.61  # the energy law's searched worst catch (rtctl.design.swingup), for comparison
# Bryson scales of the swing's tracking LQR (m, rad, m/s, rad/s), and the time constant of
# its rate estimate (the filtered difference of the measured deviation from the plan:
# rtctl.runtime's decision does the same). Through the loop's counts the gain on the angle
# turns each count (3 mrad) into force: scales of (0.03, 0.06, 0.3, 0.6) and 30 ms moved the
# force 1.0 N a cycle on average while swinging; these 0.22 N, with the same catches.
SWING_TRACKING_SCALES = (0.2, 0.5, 2.0, 4.0)
RATE_FILTER_S = 0.05
CHECK_STARTS = 24   # further random hanging starts (seed CHECK_SEED) the chosen settings must also catch
CHECK_SEED = 7
# The check starts' box: the rig let go hanging with a swing of up to this angle and rate
# (the HIL rig's `initial = "hanging"` draws from it), the cart at the centre
RIG_SWING_RAD, RIG_SWING_RATE_RAD_S = 0.2, 0.5
# The start boxes a design tries, widest first: the plan is certified for the first whose
# every search and check start it catches (the runtime tracks it only from inside that box
# and swings on the energy law from further out). The last is the HIL rig's default swing.
START_BOXES = ((RIG_SWING_RAD, RIG_SWING_RATE_RAD_S), (0.1, 0.25), (0.05, 0.1))
# a check start counts only if the cart also kept this far inside the travel limit: the
# loop's estimate, delay and quantised encoders cost the model's run some of it
TRAVEL_HEADROOM_M = 0.035
TRAVEL_MARGIN_M = 0.04  # the plan's travel bound this far inside the soft limit: room for the feedback

# The search grid (time margin, force margin, handover angle); below a time margin of 0.02
# the program finds no plan even at the full clamp (0.42 m less 2 cm of travel)
TIME_MARGINS = (0.05, 0.075, 0.1, 0.15, 0.2, 0.3)
FORCE_MARGINS = (0.0, 0.02, 0.05, 0.1)
HANDOVERS_RAD = (0.2, 0.3, 0.4)
SEARCH_STARTS = 8   # the search's own starts: hanging at rest, then random ones as the rig is let go (seed 0)


@dataclass(frozen=True)
class PlanSettings:
    plant: str
    force_limit_n: float       # the clamp
    travel_limit_m: float      # the soft limit
    time_margin: float         # horizon = (1 + time_margin) x the minimum time
    force_margin: float        # the plan's force bound = (1 - force_margin) x the clamp
    travel_margin_m: float     # the plan's travel bound = soft limit - travel_margin_m
    intervals: int
    rate_hz: float


@dataclass(frozen=True)
class SwingupPlan:
    """The plan at the loop's rate: ``t`` (n + 1), the reference ``x_ref`` ((n + 1) x 4: x,
    theta unwrapped from pi, x_dot, theta_dot), the feed-forward ``u_ff`` and the tracking
    gain ``K`` ((n + 1) x 4) of each step; the last row is the plan's end (upright at rest)
    with the equilibrium's force and the upright LQR's gain, held after the plan."""

    t: np.ndarray
    x_ref: np.ndarray
    u_ff: np.ndarray
    K: np.ndarray
    horizon_s: float
    min_time_s: float          # the physical minimum (the limit's feasible end) the horizon is a multiple of
    force_bound_n: float       # the program's bounds (it keeps MARGIN inside them)
    travel_bound_m: float
    settings: PlanSettings
    u_plan: np.ndarray         # the program's piecewise-constant inputs (intervals)
    x_plan: np.ndarray         # its states at the interval starts (intervals + 1) x 4
    program_error: float
    seconds: float             # the program's solve time (when it was solved)
    from_cache: bool = False

    @property
    def steps(self) -> int:
        return len(self.t) - 1


class PlanInfeasible(RuntimeError):
    """The program found no plan with these margins (the horizon too short for the bounds)."""


def _plan_key(plant: Plant, settings: PlanSettings, min_time_s: float) -> str:
    from plants.numeric import plant_module_key

    text = repr((plant.name, plant_module_key(plant), tuple(plant.param_vector()), dataclasses.astuple(settings),
                 float(min_time_s), FORMULATION, MARGIN, TERMINAL_TOL, PLAN_VERSION))
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def plan_swingup(plant: Plant, *, force_limit_n: float, travel_limit_m: float, time_margin: float,
                 force_margin: float, travel_margin_m: float = TRAVEL_MARGIN_M, intervals: int = 60,
                 rate_hz: float = 1000.0,
                 min_time_s: float | None = None, use_cache: bool = True,
                 tracker: PlanTracker | None = None) -> SwingupPlan:
    """The swing-up plan from hanging at rest to upright at rest over ``(1 + time_margin)``
    x the minimum time (rounded to a whole step), with |F| <= ``(1 - force_margin)`` x the
    clamp and |x| <= the soft limit less ``travel_margin_m``; sampled at ``rate_hz`` with its
    time-varying LQR. ``min_time_s`` defaults to the swing-up limit's feasible end at the
    physical bounds (:func:`swingup_min_time`, cached). The program's answer is kept on disk;
    raises :class:`PlanInfeasible` when there is none."""
    if plant.n != 2 or plant.actuated_index != (0,) or len(plant.input_names) != 1 or not plant.hanging:
        raise ValueError(f"{plant.name}: the swing-up plan is for one actuated coordinate and then a pendulum that "
                         f"hangs (a cart or an arm, one input)")
    if not (0.0 <= force_margin < 1.0 and time_margin >= 0.0 and 0.0 <= travel_margin_m < travel_limit_m):
        raise ValueError(f"margins out of range: time {time_margin}, force {force_margin}, travel {travel_margin_m}")
    if min_time_s is None:
        lim = swingup_min_time(plant, force_limit_n=force_limit_n, travel_limit_m=travel_limit_m, rate_hz=rate_hz)
        if lim.feasible_s is None:
            raise PlanInfeasible("the swing-up limit found no feasible horizon")
        min_time_s = lim.feasible_s
    settings = PlanSettings(plant.name, float(force_limit_n), float(travel_limit_m), float(time_margin),
                            float(force_margin), float(travel_margin_m), int(intervals), float(rate_hz))
    dt = 1.0 / rate_hz
    horizon = round((1.0 + time_margin) * min_time_s * rate_hz) / rate_hz
    force_bound = (1.0 - force_margin) * force_limit_n
    travel_bound = travel_limit_m - travel_margin_m
    x0 = np.array([0.0, math.pi, 0.0, 0.0])

    def compute() -> dict:
        t0 = time.perf_counter()
        bound = np.array([travel_bound, np.inf, np.inf, np.inf])
        pr = plant_problem(plant, input_limit=(force_bound,), state_bound=bound,
                           horizon_s=horizon, intervals=intervals, rate_hz=rate_hz)
        pr = dataclasses.replace(pr, resimulate=None)  # judged by the tracking run, not the catch limit's replay
        pt, _ = LimitSolver(pr, max_iter=1000).point(x0)
        ok = pt.feasible and pt.u is not None
        return {"feasible": bool(ok), "program_error": pt.program_error if math.isfinite(pt.program_error) else None,
                "u": pt.u.tolist() if ok else None, "x": pt.x.tolist() if ok else None,
                "seconds": time.perf_counter() - t0}

    computed = {"yes": False}

    def compute_marked() -> dict:
        computed["yes"] = True
        return compute()

    data = _kept(_plan_key(plant, settings, min_time_s), "swingup-track-plan", compute_marked) if use_cache \
        else compute_marked()
    if not data["feasible"]:
        raise PlanInfeasible(f"no plan in {horizon:g} s with |F| <= {force_bound:.3g} N, |x| <= {travel_bound:.3g} m")
    u = np.array(data["u"], dtype=float).reshape(-1, 1)
    xp = np.array(data["x"], dtype=float).reshape(-1, 4)
    tracker = tracker or PlanTracker(plant, force_limit_n=force_limit_n, travel_limit_m=travel_limit_m,
                                     rate_hz=rate_hz, scales=SWING_TRACKING_SCALES)
    X, U = tracker.sample(horizon, u, xp, dt)
    K = tracker.gains(X, U, dt)
    u_ff = np.append(U, float(tracker.tau_eq[0]))
    K = np.vstack([K, tracker.K_end])
    n = len(U)
    return SwingupPlan(t=np.arange(n + 1) * dt, x_ref=X, u_ff=u_ff, K=K, horizon_s=horizon,
                       min_time_s=float(min_time_s), force_bound_n=force_bound, travel_bound_m=travel_bound,
                       settings=settings, u_plan=u, x_plan=xp, program_error=float(data["program_error"] or 0.0),
                       seconds=float(data["seconds"]), from_cache=not computed["yes"])


class MeasuredDeviation:
    """What the loop knows of the state while it tracks the plan: the cart and the pendulum
    as the encoders count them (the rig's default scales), their rates the plan's plus the
    filtered difference (time constant ``RATE_FILTER_S``) of the measured deviation from the
    plan. The plan's rates are exact; only the slow deviation is differenced, so the filter's
    lag and the counts' noise touch the small part of the motion."""

    def __init__(self, x_ref: np.ndarray, rate_hz: float, filter_s: float = RATE_FILTER_S) -> None:
        from firmware_protocol.encoder_scales import DEFAULT_CART_COUNTS_PER_METRE, DEFAULT_PEND_COUNTS_PER_REV

        self.x_ref, self.rate_hz = x_ref, rate_hz
        self.alpha = 1.0 if filter_s <= 0.0 else 1.0 / (1.0 + filter_s * rate_hz)
        self.counts = np.array([DEFAULT_CART_COUNTS_PER_METRE, DEFAULT_PEND_COUNTS_PER_REV / (2.0 * math.pi)])
        self.previous: np.ndarray | None = None
        self.rates = np.zeros(2)

    def __call__(self, k: int, x: np.ndarray) -> np.ndarray:
        ref = self.x_ref[min(max(k, 0), len(self.x_ref) - 1)]
        q = np.round(np.asarray(x[:2], dtype=float) * self.counts) / self.counts
        deviation = q - ref[:2]
        if self.previous is None:  # the loop starts from the rates its difference filter had while armed
            self.rates = np.asarray(x[2:4], dtype=float) - ref[2:4]
        else:
            self.rates += self.alpha * ((deviation - self.previous) * self.rate_hz - self.rates)
        self.previous = deviation
        return np.array([q[0], q[1], ref[2] + self.rates[0], ref[3] + self.rates[1]])


def tracking_force(plan: SwingupPlan, measured: bool = False) -> Callable[[int, np.ndarray], float]:
    """``swing_force`` for :func:`rtctl.controller.swingup.swing_up`: at step ``k`` (from the
    start, at the plan's rate) and the state ``x`` (theta unwrapped from the start at pi,
    as the plan's), ``u_ff(k) - K(k) (x - x_ref(k))``; after the plan's end its last row
    (upright at rest, the equilibrium's force, the upright LQR's gain). ``measured``: the
    law sees the state as the loop does (:class:`MeasuredDeviation`), not the true one."""
    X, U, K = plan.x_ref, plan.u_ff, plan.K
    last = len(U) - 1
    seen = MeasuredDeviation(X, plan.settings.rate_hz) if measured else None

    def force(k: int, x: np.ndarray) -> float:
        i = k if 0 <= k < last else last
        state = seen(k, x) if seen is not None else np.asarray(x, dtype=float)
        return float(U[i] - K[i] @ (state - X[i]))

    return force


# -- one set of settings against the starts, and the search -------------------------------
@dataclass(frozen=True)
class TrackSettings:
    time_margin: float
    force_margin: float
    handover_rad: float


@dataclass
class TrackOutcome:
    settings: TrackSettings
    plan: SwingupPlan | None
    runs: list                 # SwingupRun per start
    cost: float                # the worst catch (s), or MISS_COST and more when a start is missed

    @property
    def caught(self) -> bool:
        return bool(self.runs) and all(r.caught for r in self.runs)

    @property
    def worst_catch_s(self) -> float:
        return max(r.caught_s for r in self.runs) if self.caught else math.nan

    @property
    def worst_settled_s(self) -> float:
        return max(r.settled_s for r in self.runs) if self.caught else math.nan


class TrackEvaluator:
    """Swing-ups tracking a plan from every start, the chain catching."""

    def __init__(self, plant: Plant, *, force_limit_n: float = 6.0, travel_limit_m: float = 0.42,
                 travel_margin_m: float = TRAVEL_MARGIN_M, intervals: int = 60, rate_hz: float = 1000.0,
                 starts: Sequence[np.ndarray] | None = None, chain: str = "tuned", duration_s: float = 12.0,
                 scales: Sequence[float] = SWING_TRACKING_SCALES, measured: bool = True,
                 band: CatchBand = NO_BAND) -> None:
        """``measured``: the tracking law sees the state as the loop measures it
        (:class:`MeasuredDeviation`), else the true state; ``band``: the chain's catch band."""
        from .swingup import chain_for

        self.plant = plant
        self.force_limit_n, self.travel_limit_m, self.travel_margin_m = force_limit_n, travel_limit_m, travel_margin_m
        self.intervals, self.rate_hz, self.duration_s = intervals, rate_hz, duration_s
        lim = swingup_min_time(plant, force_limit_n=force_limit_n, travel_limit_m=travel_limit_m, rate_hz=rate_hz)
        if lim.feasible_s is None:
            raise PlanInfeasible("the swing-up limit found no feasible horizon")
        self.limit = lim
        self.starts = list(starts) if starts is not None else search_starts()
        self.step, self.buffer, self.layout = chain_for(plant, chain, force_limit_n)
        self.scales = tuple(float(v) for v in scales)
        self.measured = measured
        self.band = band
        self.tracker = PlanTracker(plant, force_limit_n=force_limit_n, travel_limit_m=travel_limit_m, rate_hz=rate_hz,
                                   scales=self.scales)
        self._plans: dict[tuple[float, float], SwingupPlan | None] = {}
        self.evaluations = 0

    def plan(self, time_margin: float, force_margin: float) -> SwingupPlan | None:
        key = (round(time_margin, 9), round(force_margin, 9))
        if key not in self._plans:
            try:
                self._plans[key] = plan_swingup(self.plant, force_limit_n=self.force_limit_n,
                                                travel_limit_m=self.travel_limit_m, time_margin=time_margin,
                                                force_margin=force_margin, travel_margin_m=self.travel_margin_m,
                                                intervals=self.intervals, rate_hz=self.rate_hz,
                                                min_time_s=self.limit.feasible_s, tracker=self.tracker)
            except PlanInfeasible:
                self._plans[key] = None
        return self._plans[key]

    def run(self, plan: SwingupPlan, handover_rad: float, x0: np.ndarray):
        from ..controller.swingup import SwingupGains, swing_up

        return swing_up(self.plant, SwingupGains(handover_rad=handover_rad), x0, chain_step=self.step,
                        chain_buffer=self.buffer, chain_layout=self.layout, duration_s=self.duration_s,
                        rate_hz=self.rate_hz, travel_limit_m=self.travel_limit_m, force_limit_n=self.force_limit_n,
                        swing_force=tracking_force(plan, measured=self.measured), band=self.band)

    def evaluate(self, s: TrackSettings, starts: Sequence[np.ndarray] | None = None) -> TrackOutcome:
        """The settings from every start (the evaluator's, or ``starts``)."""
        plan = self.plan(s.time_margin, s.force_margin)
        if plan is None:
            return TrackOutcome(s, None, [], 2.0 * MISS_COST)
        self.evaluations += 1
        runs = [self.run(plan, s.handover_rad, x0) for x0 in (self.starts if starts is None else starts)]
        worst = 0.0
        for r in runs:
            if held_within(r, self.travel_limit_m):
                worst = max(worst, r.caught_s)
            else:
                worst = max(worst, MISS_COST + max(0.0, r.peak_abs_x - self.travel_limit_m) * 100.0)
        return TrackOutcome(s, plan, runs, worst)


@dataclass
class TrackSearch:
    best: TrackOutcome          # the choice, from the evaluator's starts
    check: TrackOutcome | None  # the choice from the check starts (None: no check asked)
    fastest: TrackSettings      # the grid's earliest worst catch over the evaluator's starts alone
    table: list[tuple[TrackSettings, float, float]]   # every candidate: settings, worst catch, worst settled (nan)
    checked: list[tuple[TrackSettings, int]]          # candidates tried on the check starts, how many caught
    evaluations: int
    seconds: float
    from_cache: bool = False


def search_starts(count: int = SEARCH_STARTS, box: tuple[float, float] = START_BOXES[0]) -> list[np.ndarray]:
    """The search's starts: hanging at rest, then ``count - 1`` random ones of
    :func:`check_starts`' kind (seed 0)."""
    return [np.array([0.0, math.pi, 0.0, 0.0]), *check_starts(count - 1, seed=0, box=box)]


def check_starts(count: int = CHECK_STARTS, seed: int = CHECK_SEED,
                 box: tuple[float, float] = START_BOXES[0]) -> list[np.ndarray]:
    """``count`` further random hanging starts as the rig is let go: the cart at the centre,
    the pendulum within ``box[0]`` of hanging, swinging at up to ``box[1]`` (by default
    ``RIG_SWING_RAD`` and ``RIG_SWING_RATE_RAD_S``)."""
    rng = np.random.default_rng(seed)
    swing, rate = box
    return [np.array([0.0, math.pi + rng.uniform(-swing, swing), 0.0, rng.uniform(-rate, rate)])
            for _ in range(count)]


def held_within(run, travel_limit_m: float) -> bool:
    """The start was caught and held with the cart ``TRAVEL_HEADROOM_M`` inside the limit."""
    return bool(run.caught and run.peak_abs_x <= travel_limit_m - TRAVEL_HEADROOM_M)


def _search_key(ev: TrackEvaluator, grid, check: Sequence[np.ndarray]) -> str:
    from plants.numeric import plant_module_key

    starts = ([np.round(s, 12).tolist() for s in ev.starts], [np.round(s, 12).tolist() for s in check])
    text = repr((ev.plant.name, plant_module_key(ev.plant), tuple(ev.plant.param_vector()), ev.force_limit_n,
                 ev.travel_limit_m, ev.travel_margin_m, ev.intervals, ev.rate_hz, ev.duration_s, starts, grid,
                 ev.scales, ev.measured, RATE_FILTER_S, TRAVEL_HEADROOM_M, float(ev.limit.feasible_s), FORMULATION, MARGIN, SEARCH_VERSION, PLAN_VERSION, TRACK_SEARCH_VERSION))
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def search_tracking(ev: TrackEvaluator, *, time_margins: Sequence[float] = TIME_MARGINS,
                    force_margins: Sequence[float] = FORCE_MARGINS, handovers_rad: Sequence[float] = HANDOVERS_RAD,
                    check: Sequence[np.ndarray] | None = None, max_checked: int = 40,
                    progress: Callable[[str], None] | None = None, use_cache: bool = True) -> TrackSearch:
    """The grid over (time margin, force margin, handover angle), ranked by the worst catch
    over the evaluator's starts, every one caught and held (ties: the earlier worst settling,
    then the larger margins). With ``check`` (further starts) the choice is the best-ranked
    of the first ``max_checked`` that also catches every check start (else the one that
    catches most). The table and the choice are kept on disk; the choice is run again (its
    plan from the plan cache)."""
    say = progress or (lambda text: None)
    grid = (tuple(float(v) for v in time_margins), tuple(float(v) for v in force_margins),
            tuple(float(v) for v in handovers_rad))
    check = list(check or [])
    computed = {"yes": False}
    t0 = time.perf_counter()

    def rank(row) -> tuple:
        tm, fm, _, catch, settled = row
        return (catch, settled, -tm, -fm)

    def compute() -> dict:
        computed["yes"] = True
        rows = []
        best: tuple | None = None
        for tm, fm in itertools.product(*grid[:2]):
            plan = ev.plan(tm, fm)
            if plan is None:
                say(f"time margin {tm:.3f}, force margin {fm:.3f}: no plan")
                for ho in grid[2]:
                    rows.append([tm, fm, ho, None, None])
                continue
            line = []
            for ho in grid[2]:
                out = ev.evaluate(TrackSettings(tm, fm, ho))
                catch, settled = out.worst_catch_s, out.worst_settled_s
                held = out.cost < MISS_COST  # every start caught, the cart TRAVEL_HEADROOM_M inside the limit
                rows.append([tm, fm, ho, catch if held else None, settled if held else None])
                line.append(f"{catch:.3f}" if held else "miss")
                if held:
                    best = min(best or (math.inf,), (catch, settled, -tm, -fm))
            say(f"time margin {tm:.3f}, force margin {fm:.3f} (T = {plan.horizon_s:.3f} s): worst catch per "
                f"handover {', '.join(line)}; best so far " + (f"{best[0]:.3f} s" if best else "none"))
        caught = sorted((row for row in rows if row[3] is not None), key=rank)
        if not caught:
            return {"rows": rows, "checked": [], "choice": None, "fastest": None, "evaluations": ev.evaluations,
                    "seconds": time.perf_counter() - t0}
        checked = []
        choice = caught[0]
        if check:
            for row in caught[:max_checked]:
                out = ev.evaluate(TrackSettings(*row[:3]), starts=check)
                n = sum(held_within(r, ev.travel_limit_m) for r in out.runs)
                checked.append([*row[:3], n])
                say(f"check: time margin {row[0]:.3f}, force margin {row[1]:.3f}, handover {row[2]:.2f} rad "
                    f"(worst catch {row[3]:.3f} s): {n}/{len(check)} further starts caught {TRAVEL_HEADROOM_M:g} m "
                    f"inside the travel limit")
                if n == len(check):
                    break
            top = max(checked, key=lambda c: c[3])  # the first with the most (max keeps the first of equals)
            choice = next(row for row in caught if row[:3] == top[:3])
        return {"rows": rows, "checked": checked, "choice": choice[:3], "fastest": caught[0][:3],
                "evaluations": ev.evaluations, "seconds": time.perf_counter() - t0}

    data = _kept(_search_key(ev, grid, check), "swingup-track-search", compute) if use_cache else compute()
    table = [(TrackSettings(tm, fm, ho), math.nan if c is None else float(c), math.nan if s is None else float(s))
             for tm, fm, ho, c, s in data["rows"]]
    if data["choice"] is None:
        raise PlanInfeasible("no settings on the grid catch every start")
    choice = TrackSettings(*data["choice"])
    best = ev.evaluate(choice)
    checked_out = ev.evaluate(choice, starts=check) if check else None
    return TrackSearch(best, checked_out, TrackSettings(*data["fastest"]), table,
                       [(TrackSettings(*c[:3]), int(c[3])) for c in data["checked"]], int(data["evaluations"]),
                       float(data["seconds"]), not computed["yes"])


# -- the plan for the runtime ------------------------------------------------------------
def track_rows(plan: SwingupPlan) -> np.ndarray:
    """The plan as the runtime tracks it: a row a cycle (rtctl.controller.swingup.TRACK_COLUMNS)."""
    return np.column_stack([plan.x_ref, plan.u_ff, plan.K])


def force_step(out: TrackOutcome) -> float:
    """How much the force moves a cycle while swinging, on average over the starts (N): what
    the counts' noise costs the motor."""
    steps = [float(np.mean(np.abs(np.diff(r.force[r.phase == 0])))) for r in out.runs if np.sum(r.phase == 0) > 1]
    return float(np.mean(steps)) if steps else 0.0


def track_table(out: TrackOutcome, check: TrackOutcome | None, file: str, limit, command: str = "",
                box: tuple[float, float] = START_BOXES[0]) -> dict:
    """The swing-up file's ``[swingup.plan]`` table: where the rows are, what the runtime
    checks against the rig config and the start (``box``: the swing it was certified from),
    and what was measured of it on the model."""
    plan, s = out.plan, out.settings
    table = {
        "file": file, "rate_hz": plan.settings.rate_hz, "handover_rad": s.handover_rad,
        "start_swing_rad": box[0], "start_rate_rad_s": box[1],
        "rate_filter_ms": RATE_FILTER_S * 1e3,
        "force_limit_n": plan.settings.force_limit_n, "travel_limit_m": plan.settings.travel_limit_m,
        "horizon_s": plan.horizon_s, "min_time_s": plan.min_time_s, "time_margin": s.time_margin,
        "force_margin": s.force_margin, "travel_margin_m": plan.settings.travel_margin_m,
        "certificate": {
            "command": command, "starts": len(out.runs), "worst_catch_s": out.worst_catch_s,
            "worst_settled_s": out.worst_settled_s, "peak_abs_x_m": max(r.peak_abs_x for r in out.runs),
            "limit_feasible_s": limit.feasible_s, "limit_infeasible_s": limit.infeasible_s,
            "catch_over_limit": out.worst_catch_s / limit.feasible_s,
            "force_step_n": force_step(out),
        }}
    if check is not None:
        caught = [r for r in check.runs if r.caught]
        table["certificate"].update({
            "check_starts": len(check.runs), "check_seed": CHECK_SEED, "check_swing_rad": box[0],
            "check_swing_rate_rad_s": box[1], "check_caught": len(caught),
            "check_worst_catch_s": max((r.caught_s for r in caught), default=-1.0),
            "check_peak_abs_x_m": max(r.peak_abs_x for r in check.runs)})
    return table


def add_track(path: str, out: TrackOutcome, check: TrackOutcome | None, limit, command: str = "",
              box: tuple[float, float] = START_BOXES[0]) -> str:
    """Write the plan's rows beside the swing-up file at ``path`` (``<stem>-plan.npz``) and its
    ``[swingup.plan]`` table into the file; the rows' path."""
    import tomllib
    from pathlib import Path

    import tomli_w

    target = Path(path)
    rows_path = target.with_name(target.stem + "-plan.npz")
    np.savez_compressed(rows_path, rows=track_rows(out.plan))
    with open(target, "rb") as f:
        doc = tomllib.load(f)
    doc["swingup"]["plan"] = track_table(out, check, rows_path.name, limit, command, box)
    with open(target, "wb") as f:
        tomli_w.dump(doc, f)
    return str(rows_path)


def design_track(plant: Plant, *, force_limit_n: float, travel_limit_m: float,
                 progress: Callable[[str], None] | None = None, use_cache: bool = True,
                 boxes: Sequence[tuple[float, float]] = START_BOXES,
                 ) -> tuple[TrackEvaluator, TrackSearch, tuple[float, float]]:
    """The searched plan for the rig's clamp and soft limit (what ``rtctl tune --swingup``
    ships): the grid over :func:`search_starts`, the choice checked on :func:`check_starts`,
    in the widest of ``boxes`` whose every start the choice catches (the evaluator, the
    search and that box); PlanInfeasible when none is."""
    say = progress or (lambda text: None)
    ev = TrackEvaluator(plant, force_limit_n=force_limit_n, travel_limit_m=travel_limit_m,
                        starts=search_starts(box=boxes[0]))
    for i, box in enumerate(boxes):
        if i:
            say(f"starts within {box[0]:g} rad, {box[1]:g} rad/s of hanging")
            ev.starts = search_starts(box=box)
        check = check_starts(box=box)
        try:
            search = search_tracking(ev, check=check, progress=progress, use_cache=use_cache)
        except PlanInfeasible as exc:
            say(f"starts within {box[0]:g} rad, {box[1]:g} rad/s of hanging: {exc}")
            continue
        if search.check is not None and all(r.caught for r in search.check.runs):
            return ev, search, box
        say(f"starts within {box[0]:g} rad, {box[1]:g} rad/s of hanging: the choice misses some check starts")
    raise PlanInfeasible(f"no settings on the grid catch every start, from any of the start boxes "
                         f"{', '.join(f'{a:g} rad, {b:g} rad/s' for a, b in boxes)}")


# -- command line ------------------------------------------------------------------------
def format_outcome(out: TrackOutcome, limit_s: float, limit_lo_s: float | None = None,
                   energy_worst_s: float | None = None) -> str:
    s, plan = out.settings, out.plan
    lo = "-" if limit_lo_s is None else f"{limit_lo_s:.3f}"
    lines = [f"tracking the plan: time margin {s.time_margin:g} (T = {plan.horizon_s:.3f} s), force margin "
             f"{s.force_margin:g} (plan |F| <= {plan.force_bound_n:.2f} N), plan |x| <= {plan.travel_bound_m:.2f} m, "
             f"handover {s.handover_rad:g} rad",
             f"  the limit: minimum time in ({lo}, {limit_s:.3f}] s; ratios below are to {limit_s:.3f} s"]
    for i, r in enumerate(out.runs):
        if r.caught:
            what = (f"caught {r.caught_s:.3f} s ({r.caught_s / limit_s:.3f} x), settled {r.settled_s:.3f} s "
                    f"({r.settled_s / limit_s:.3f} x)")
        else:
            what = "NOT caught"
        lines.append(f"  start {i}: {what}; peak |x| {r.peak_abs_x:.3f} m, peak |F| {r.peak_abs_force:.2f} N, "
                     f"handovers {r.handovers}")
    if out.caught:
        lines.append(f"  worst catch {out.worst_catch_s:.3f} s ({out.worst_catch_s / limit_s:.3f} x the limit), "
                     f"worst settled {out.worst_settled_s:.3f} s ({out.worst_settled_s / limit_s:.3f} x); "
                     + (f"the energy law's worst catch {energy_worst_s:.2f} s; " if energy_worst_s else "")
                     + f"the input moves {force_step(out):.2f} a cycle while swinging")
    return "\n".join(lines)


def format_check(out: TrackOutcome, limit_s: float) -> str:
    """One line on the check starts."""
    caught = [r for r in out.runs if r.caught]
    line = f"  check: {len(caught)}/{len(out.runs)} further random hanging starts caught and held"
    if caught:
        line += (f"; of those the worst catch {max(r.caught_s for r in caught):.3f} s, worst settled "
                 f"{max(r.settled_s for r in caught):.3f} s ({max(r.settled_s for r in caught) / limit_s:.3f} x)")
    return line + f", peak |x| {max(r.peak_abs_x for r in out.runs):.3f} m"


def worst_run(out: TrackOutcome):
    """The start caught last (or the first one missed)."""
    missed = [r for r in out.runs if not r.caught]
    return missed[0] if missed else max(out.runs, key=lambda r: (r.caught_s, r.settled_s))


def plot(out: TrackOutcome, path: str, *, travel_limit_m: float, force_limit_n: float, limit_s: float) -> None:
    """The worst start's swing-up figure (design.swingup.swingup_figure) with the plan's
    reference dotted and the limit's time marked."""
    from .swingup import save_figure, swingup_figure

    import plants

    run, plan = worst_run(out), out.plan
    fig, axes = swingup_figure(run, travel_limit_m, force_limit_n, plants.get(plan.settings.plant))
    for ax in axes:
        ax.axvline(limit_s, color="0.4", lw=0.8, ls="-.", label=f"the limit {limit_s:.3f} s")
    axes[0].plot(plan.t, plan.x_ref[:, 0], color="k", ls=":", lw=1.2, label="plan")
    axes[1].plot(plan.t, np.degrees(plan.x_ref[:, 1]), color="k", ls=":", lw=1.2, label="plan")
    axes[2].plot(plan.t, plan.u_ff, color="k", ls=":", lw=1.2, label="plan's feed-forward")
    end = max(plan.horizon_s, run.settled_s if run.caught else 0.0) + 1.5
    axes[2].set_xlim(0.0, min(run.t[-1], end))
    axes[0].legend(loc="upper left", fontsize=8, ncol=2)
    s = out.settings
    state = (f"caught {run.caught_s:.3f} s, settled {run.settled_s:.3f} s" if run.caught else "NOT caught")
    axes[0].set_title(f"swing-up tracking the plan (T = {plan.horizon_s:.3f} s, force margin {s.force_margin:g}, "
                      f"handover {s.handover_rad:g} rad)\nworst start: {state}; the minimum time {limit_s:.3f} s")
    save_figure(fig, path)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rtctl.design.swingup_track",
                                 description="Swing the cart-pole up by tracking the minimum-time plan (solved with "
                                             "margins) with a time-varying LQR, handing over to the certified chain; "
                                             "the margins and the handover angle searched on a grid for the earliest "
                                             "worst catch over the hanging starts (kept in the rtctl cache). Prints "
                                             "per start the catch and settled times, the peaks and the ratio to the "
                                             "minimum time.")
    ap.add_argument("--travel", type=float, default=0.42, help="cart travel limit |x| in m (default 0.42, the rig's "
                                                                "safety.travel_soft_limit)")
    ap.add_argument("--force", type=float, default=None, help="force clamp |F| in N (default the plant's, 6)")
    ap.add_argument("--travel-margin", type=float, default=TRAVEL_MARGIN_M,
                    help=f"the plan's travel bound this far inside the limit, in m (default {TRAVEL_MARGIN_M:g})")
    ap.add_argument("--time-margin", type=float, default=None, help="skip the search: this time margin (with "
                                                                    "--force-margin and --handover)")
    ap.add_argument("--force-margin", type=float, default=None, help="skip the search: this force margin")
    ap.add_argument("--handover", type=float, default=None, help="skip the search: this handover angle in rad")
    ap.add_argument("--check", type=int, default=CHECK_STARTS, help="further random hanging starts the choice must "
                                                                   f"also catch (default {CHECK_STARTS}; 0: none)")
    ap.add_argument("--plot", metavar="PATH", help="write a figure of the worst start (PNG)")
    ap.add_argument("--write", metavar="SWINGUP_TOML", help="add the chosen plan to this swing-up file (from rtctl "
                                                            "tune --swingup): its [swingup.plan] table and the rows "
                                                            "in <stem>-plan.npz beside it, for the runtime to track")
    ap.add_argument("--no-cache", action="store_true", help="solve the plans and search again even if cached")
    args = ap.parse_args(argv)
    fixed = [args.time_margin, args.force_margin, args.handover]
    if any(v is not None for v in fixed) and not all(v is not None for v in fixed):
        ap.error("--time-margin, --force-margin and --handover go together")

    import plants

    plant = plants.get("cartpole")
    force = args.force if args.force is not None else float(plant.input_limit[0])
    say = lambda line: print("  " + line, file=sys.stderr, flush=True)  # noqa: E731
    t0 = time.perf_counter()
    try:
        ev = TrackEvaluator(plant, force_limit_n=force, travel_limit_m=args.travel, travel_margin_m=args.travel_margin)
        check = check_starts(args.check) if args.check > 0 else []
        if all(v is not None for v in fixed):
            out = ev.evaluate(TrackSettings(args.time_margin, args.force_margin, args.handover))
            if out.plan is None:
                print(f"no plan with time margin {args.time_margin:g} and force margin {args.force_margin:g}")
                return 1
            checked = ev.evaluate(out.settings, starts=check) if check else None
            how = "the settings given"
        else:
            search = search_tracking(ev, check=check, progress=say, use_cache=not args.no_cache)
            out, checked = search.best, search.check
            f = search.fastest
            how = (f"the best of {len(search.table)} grid points over the {len(ev.starts)} starts"
                   + (f" that also catches the {len(check)} check starts ({len(search.checked)} tried; the "
                      f"fastest on the {len(ev.starts)} starts alone: time margin {f.time_margin:g}, force margin "
                      f"{f.force_margin:g}, handover {f.handover_rad:g} rad)" if check else "")
                   + f"; {'read from the cache' if search.from_cache else 'computed'}, the search took "
                     f"{search.seconds:.0f} s")
    except PlanInfeasible as e:
        print(f"no swing-up: {e}")
        return 1
    print(format_outcome(out, ev.limit.feasible_s, ev.limit.infeasible_s, ENERGY_LAW_WORST_CATCH_S))
    if checked is not None:
        print(format_check(checked, ev.limit.feasible_s))
    print(f"  {how}; {time.perf_counter() - t0:.1f} s")
    if args.plot:
        plot(out, args.plot, travel_limit_m=args.travel, force_limit_n=force, limit_s=ev.limit.feasible_s)
        print(f"wrote {args.plot}")
    if args.write and out.caught:
        argv_text = " ".join(sys.argv[1:] if argv is None else argv)
        rows = add_track(args.write, out, checked, ev.limit, f"python -m rtctl.design.swingup_track {argv_text}")
        print(f"wrote {rows} and the [swingup.plan] table of {args.write}")
    return 0 if out.caught else 1


if __name__ == "__main__":
    raise SystemExit(main())
