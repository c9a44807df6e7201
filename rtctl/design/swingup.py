"""The swing-up's design: the energy law's gains searched for the earliest catch.

Each candidate swings the model up from a few hanging starts (at rest, and with a small
random swing and cart offset, as a hand lets go) and the certified chain must catch and
hold it within the force clamp and the travel soft limit. The objective is the latest
catch over the starts; a start that is not caught costs ``MISS_COST`` plus how far the
cart went past the limit, so the search is led back inside. Random samples over the
box (log-uniform where the scale is open), then Nelder-Mead from the best.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from plants.base import Plant

from ..controller.swingup import GAIN_NAMES, SwingupGains, SwingupRun, load_swingup, swing_up  # noqa: F401

MISS_COST = 100.0  # s: a start the chain does not catch and hold
POLISH_STARTS = 3  # local searches, from the best candidates of the sampling
# The search box of the cart-pole at its 6 N clamp: (low, high, log-scaled). Another plant
# or clamp scales the acceleration bound by the actuated acceleration the clamp gives at
# hanging rest, and the energy gain by that over the pendulum's energy deficit
# (:func:`search_box`).
BOX = {
    "k_energy": (5.0, 300.0, True),
    "accel_max": (1.0, 5.5, False),
    "k_x": (0.5, 40.0, True),
    "k_v": (0.3, 20.0, True),
    "energy_target": (0.0, 0.3, False),
    "handover_rad": (0.08, 0.5, False),
}


def clamp_acceleration(plant: Plant, force_limit: float) -> float:
    """The actuated coordinate's acceleration the clamp gives from hanging at rest."""
    from plants.numeric import compiled_plant

    cp = compiled_plant(plant)
    x = np.array([float(plant.hanging.get(name, 0.0)) for name in plant.state_names])
    ia = plant.n + plant.actuated_index[0]
    return abs(cp.derivative(x, [force_limit])[ia] - cp.derivative(x, [0.0])[ia])


def search_box(plant: Plant, force_limit: float) -> dict[str, tuple[float, float, bool]]:
    """:data:`BOX` scaled to ``plant`` at ``force_limit`` (the cart-pole at 6 N: BOX itself)."""
    import plants

    reference = plants.get("cartpole")
    accel = clamp_acceleration(plant, force_limit) / clamp_acceleration(reference, 6.0)
    energy = accel * reference.pendulum_constants()[1] / plant.pendulum_constants()[1]
    box = dict(BOX)
    for name, scale in (("accel_max", accel), ("k_energy", energy)):
        lo, hi, log = BOX[name]
        box[name] = (lo * scale, hi * scale, log)
    return box


@dataclass(frozen=True)
class SwingupSettings:
    travel_limit_m: float = 0.42
    force_limit_n: float = 6.0
    rate_hz: float = 1000.0
    duration_s: float = 25.0
    starts: int = 4          # hanging at rest, then this many - 1 random small swings
    seed: int = 0


@dataclass
class SwingupDesign:
    gains: SwingupGains
    worst_catch_s: float
    runs: list[SwingupRun]
    evaluations: int
    seconds: float
    settings: SwingupSettings
    history: list[float] = field(default_factory=list)


def hanging_starts(settings: SwingupSettings) -> list[np.ndarray]:
    """Hanging at rest, then small random swings (+-0.1 rad, +-0.3 rad/s, cart +-2 cm)."""
    rng = np.random.default_rng(settings.seed)
    starts = [np.array([0.0, math.pi, 0.0, 0.0])]
    for _ in range(settings.starts - 1):
        starts.append(np.array([rng.uniform(-0.02, 0.02), math.pi + rng.uniform(-0.1, 0.1), 0.0,
                                rng.uniform(-0.3, 0.3)]))
    return starts


def _to_unit(gains: SwingupGains, box: dict) -> np.ndarray:
    out = []
    for name in GAIN_NAMES:
        lo, hi, log = box[name]
        value = getattr(gains, name)
        out.append((math.log(value / lo) / math.log(hi / lo)) if log else (value - lo) / (hi - lo))
    return np.array(out)


def _from_unit(u: np.ndarray, box: dict) -> SwingupGains:
    values = {}
    for name, ui in zip(GAIN_NAMES, np.clip(u, 0.0, 1.0)):
        lo, hi, log = box[name]
        values[name] = float(lo * (hi / lo) ** ui) if log else float(lo + ui * (hi - lo))
    return SwingupGains(**values)


class Evaluator:
    """Swing-ups of one candidate from every start against the chain."""

    def __init__(self, plant: Plant, chain_step, chain_buffer: np.ndarray, chain_layout,
                 settings: SwingupSettings) -> None:
        self.plant, self.step, self.buffer, self.layout = plant, chain_step, chain_buffer, chain_layout
        self.settings = settings
        self.starts = hanging_starts(settings)
        self.evaluations = 0

    def runs(self, gains: SwingupGains) -> list[SwingupRun]:
        s = self.settings
        self.evaluations += 1
        return [swing_up(self.plant, gains, x0, chain_step=self.step, chain_buffer=self.buffer,
                         chain_layout=self.layout, duration_s=s.duration_s, rate_hz=s.rate_hz,
                         travel_limit_m=s.travel_limit_m, force_limit_n=s.force_limit_n) for x0 in self.starts]

    def cost(self, gains: SwingupGains) -> tuple[float, list[SwingupRun]]:
        runs = self.runs(gains)
        worst = 0.0
        for run in runs:
            if run.caught:
                worst = max(worst, run.caught_s)
            else:
                worst = max(worst, MISS_COST + max(0.0, run.peak_abs_x - self.settings.travel_limit_m) * 100.0)
        return worst, runs


def design_swingup(plant: Plant, chain_step, chain_buffer: np.ndarray, chain_layout, *,
                   settings: SwingupSettings = SwingupSettings(), samples: int = 60, polish: int = 120,
                   start: SwingupGains | None = None,
                   progress: Callable[[str], None] | None = None) -> SwingupDesign:
    """Search the energy law's gains: ``samples`` random ones, then ``polish`` Nelder-Mead
    evaluations shared by local searches from the best few. Returns the best and its runs."""
    from scipy.optimize import minimize

    started = time.perf_counter()
    box = search_box(plant, settings.force_limit_n)
    if start is None:  # the default gains, scaled as the box is
        default = SwingupGains()
        start = _from_unit(_to_unit(default, BOX), box)
    evaluator = Evaluator(plant, chain_step, chain_buffer, chain_layout, settings)
    rng = np.random.default_rng(settings.seed + 1)
    best_cost, best_runs = evaluator.cost(start)
    best = start
    history = [best_cost]
    say = progress or (lambda text: None)
    say(f"start: worst catch {best_cost:.2f} s")
    ranked: list[tuple[float, SwingupGains]] = [(best_cost, start)]
    for i in range(samples):
        candidate = _from_unit(rng.uniform(0.0, 1.0, len(GAIN_NAMES)), box)
        cost, runs = evaluator.cost(candidate)
        ranked.append((cost, candidate))
        if cost < best_cost:
            best, best_cost, best_runs = candidate, cost, runs
        history.append(best_cost)
        if (i + 1) % 10 == 0:
            say(f"sample {i + 1}/{samples}: best worst-catch {best_cost:.2f} s")

    def objective(u: np.ndarray) -> float:
        nonlocal best, best_cost, best_runs
        candidate = _from_unit(u, box)
        cost, runs = evaluator.cost(candidate)
        if cost < best_cost:
            best, best_cost, best_runs = candidate, cost, runs
        history.append(best_cost)
        if (len(history) - samples - 1) % 20 == 0:
            say(f"polish {len(history) - samples - 1}/{polish}: best worst-catch {best_cost:.2f} s")
        return cost

    # Nelder-Mead from the best POLISH_STARTS candidates (the landscape steps with the number
    # of swings: one local search often stays a swing behind)
    ranked.sort(key=lambda item: item[0])
    seeds = [gains for _, gains in ranked[:POLISH_STARTS]]
    for k, seed_gains in enumerate(seeds):
        share = polish // len(seeds) + (1 if k < polish % len(seeds) else 0)
        if share > len(GAIN_NAMES):
            minimize(objective, _to_unit(seed_gains, box), method="Nelder-Mead",
                     options={"maxfev": share, "xatol": 1e-3, "fatol": 1e-3})
    return SwingupDesign(gains=best, worst_catch_s=best_cost, runs=best_runs, evaluations=evaluator.evaluations,
                         seconds=time.perf_counter() - started, settings=settings, history=history)


# -- the chain it hands over to, the file it writes, what it prints ---------------------------
def chain_for(plant: Plant, spec: str, force_limit_n: float):
    """The compiled chain (``spec``: tuned, or a controller file) the swing hands over to:
    its entry point, a buffer with its gains and the clamp, its layout."""
    from ..controller.gains import load_controller
    from ..controller.kernel import load_kernel

    kind, gains = load_controller(spec, plant)
    kernel = load_kernel(plant, kind=kind)
    return kernel.fast_step(), kernel.new_buffer(gains, input_limit=(force_limit_n,)), kernel.layout


def tune_swingup(plant: Plant, *, chain: str = "tuned", settings: SwingupSettings = SwingupSettings(),
                 budget: int = 160, progress: Callable[[str], None] | None = None) -> SwingupDesign:
    """``budget`` candidate evaluations: a quarter random samples, the rest Nelder-Mead."""
    if plant.pendulum is None or not plant.hanging:
        raise ValueError(f"{plant.name} declares no swinging pendulum and no hanging start: nothing to swing up")
    if budget < 8:
        raise ValueError(f"--budget for the swing-up must be at least 8 evaluations, not {budget}")
    step, buf, layout = chain_for(plant, chain, settings.force_limit_n)
    samples = budget // 4
    return design_swingup(plant, step, buf, layout, settings=settings, samples=samples,
                          polish=budget - samples - 1, progress=progress)


def limit_fields(limit, worst_settled_s: float, worst_catch_s: float | None = None) -> dict:
    """The certificate's lines on the swing-up limit (``swingup_limit.SwingupLimit``): the
    minimum time's bracket from hanging at rest to upright at rest, and the design's latest
    settling (and catch) as a multiple of its feasible end."""
    out = {"limit_feasible_s": limit.feasible_s, "limit_infeasible_s": limit.infeasible_s,
           "settled_over_limit": worst_settled_s / limit.feasible_s if limit.feasible_s else -1.0}
    if worst_catch_s is not None:
        out["catch_over_limit"] = worst_catch_s / limit.feasible_s if limit.feasible_s else -1.0
    return out


def swingup_document(design: SwingupDesign, plant: Plant, chain: str, command: str = "", limit=None) -> dict:
    """The controller file's ``[swingup]`` table and what was measured of it; ``limit``:
    the swing-up limit for the same clamp and travel (``swingup_limit.swingup_min_time``)."""
    s = design.settings
    runs = design.runs
    settled = [r.settled_s for r in runs if r.caught and math.isfinite(r.settled_s)]
    extra = limit_fields(limit, max(settled) if settled else math.inf, design.worst_catch_s) if limit is not None else {}
    return {"swingup": {
        "kind": "energy", "plant": plant.name, "chain": chain, **design.gains.as_dict(),
        "certificate": {
            "command": command,
            "travel_limit_m": s.travel_limit_m, "force_limit_n": s.force_limit_n, "rate_hz": s.rate_hz,
            "starts": s.starts, "seed": s.seed, "caught": [r.caught for r in runs],
            "worst_catch_s": design.worst_catch_s,
            "catch_s": [r.caught_s if r.caught else -1.0 for r in runs],
            "settled_s": [r.settled_s if r.caught and math.isfinite(r.settled_s) else -1.0 for r in runs],
            "peak_abs_x_m": max(r.peak_abs_x for r in runs),
            "peak_abs_force_n": max(r.peak_abs_force for r in runs),
            "evaluations": design.evaluations, "seconds": design.seconds, **extra,
        }}}


def write_swingup(path: str, doc: dict) -> None:
    import tomli_w

    with open(path, "wb") as f:
        tomli_w.dump(doc, f)


def format_limit(limit, design: SwingupDesign) -> str:
    """One line: the design's latest settling against the minimum time."""
    settled = [r.settled_s for r in design.runs if r.caught and math.isfinite(r.settled_s)]
    if limit.feasible_s is None or not settled:
        return "  the swing-up limit: not found within its horizons"
    return (f"  against the limit: caught at {design.worst_catch_s:.2f} s at the latest = "
            f"{design.worst_catch_s / limit.feasible_s:.2f} x, settled upright at {max(settled):.2f} s = "
            f"{max(settled) / limit.feasible_s:.2f} x the minimum time from hanging at rest "
            f"({limit.infeasible_s:.4g} s infeasible, {limit.feasible_s:.4g} s feasible)")


def format_swingup(design: SwingupDesign, plant: Plant | None = None) -> str:
    s = design.settings
    u, q = ("F", "x") if plant is None else (plant.input_names[0], plant.q_names[0])
    u_unit, q_unit = ("N", "m") if plant is None else (plant.input_units[0], plant.state_units.get(q, "rad"))
    lines = [f"swing-up from hanging (energy law, hands over to the chain), |{u}| <= {s.force_limit_n:g} {u_unit}, "
             f"|{q}| <= {s.travel_limit_m:.4g} {q_unit}, {s.starts} starts",
             "  " + ", ".join(f"{k} = {v:.4g}" for k, v in design.gains.as_dict().items())]
    for i, run in enumerate(design.runs):
        what = (f"caught at {run.caught_s:.2f} s, settled {run.settled_s:.2f} s" if run.caught
                else "NOT caught")
        lines.append(f"  start {i}: {what}; peak |{q}| {run.peak_abs_x:.3f} {q_unit}, peak |{u}| "
                     f"{run.peak_abs_force:.2f} {u_unit}, handovers {run.handovers}")
    lines.append(f"  worst catch {design.worst_catch_s:.2f} s ({design.evaluations} evaluations, {design.seconds:.0f} s)")
    return "\n".join(lines)


def swingup_figure(run: SwingupRun, travel_limit_m: float, force_limit_n: float, plant: Plant | None = None):
    """The figure of one swing-up: the cart (or arm), theta (degrees, unwrapped) and the input
    against time, the travel limit and the clamp dashed, the chain's part shaded (labels the
    cart-pole's unless ``plant`` is given). Returns (fig, axes)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(9, 7.5))
    t = run.t
    chain = run.phase.astype(bool)
    for ax in axes:
        if chain.any():
            ax.axvspan(t[np.argmax(chain)], t[-1], color="tab:green", alpha=0.12, label="chain (block backstepping)")
        ax.grid(alpha=0.3)
    axes[0].plot(t, run.states[:, 0], color="tab:blue", label=plant.q_names[0] if plant is not None else "x")
    axes[1].plot(t, np.degrees(run.states[:, 1]), color="tab:purple", label="theta")
    axes[2].plot(t, run.force, color="tab:orange", lw=0.9, label="F")
    for sign in (-1, 1):
        axes[0].axhline(sign * travel_limit_m, color="tab:red", ls="--", lw=1)
        axes[2].axhline(sign * force_limit_n, color="tab:red", ls="--", lw=1)
    for level in (-360, -180, 0, 180, 360):
        axes[1].axhline(level, color="0.7", lw=0.6)
    if plant is None or plant.name == "cartpole":
        axes[0].set_ylabel("cart x [m]")
        axes[2].set_ylabel("force [N]")
    else:
        q = plant.q_names[0]
        axes[0].set_ylabel(f"{q} [{plant.state_units.get(q, 'rad')}]")
        axes[2].set_ylabel(f"{plant.input_names[0]} [{plant.input_units[0]}]")
    axes[1].set_ylabel("theta [deg] (0 upright)")
    axes[2].set_xlabel("time [s]")
    return fig, axes


def save_figure(fig, path: str) -> None:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_swingup(run: SwingupRun, path: str, settings: SwingupSettings, title: str = "",
                 plant: Plant | None = None) -> None:
    """The swing-up's figure (:func:`swingup_figure`) with its catch in the title."""
    fig, axes = swingup_figure(run, settings.travel_limit_m, settings.force_limit_n, plant)
    axes[0].legend(loc="upper right", fontsize=8)
    name = f"{plant.name} " if plant is not None else ""
    default = f"{name}swing-up: caught at {run.caught_s:.2f} s" if run.caught else f"{name}swing-up: not caught"
    axes[0].set_title(title or default)
    save_figure(fig, path)
