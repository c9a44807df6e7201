"""``rtctl sim``: run a plant's closed loop offline and say truthfully what happened.

:func:`run` wires plant, gains, kernel and rollout; :func:`summarize` turns the
log into the figures ``rtctl sim`` prints and its ``--json`` object carries.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

import plants
from plants import codegen
from plants.base import Plant

from ..controller.gains import Gains, LqrGains, load_controller, tuned_path
from ..controller.kernel import Kernel, load_kernel
from ..controller.layout import STATUS_NON_FINITE, STATUS_PSI_SINGULAR
from .rollout import SimResult, simulate

# Convergence: every position within DEFAULT_TOLERANCE (m or rad) and every velocity within
# DEFAULT_VELOCITY_TOLERANCE (m/s or rad/s) to the end of the run (the tuner's tolerances,
# rtctl.sim.region.default_tolerance). With encoders the estimated velocities ripple by a
# few hundredths long after the positions have settled, so one tolerance of 0.01 on every
# state called a settled digital run unsettled for seconds.
DEFAULT_TOLERANCE = 1e-2
DEFAULT_VELOCITY_TOLERANCE = 5e-2


def default_gains(plant: Plant) -> str:
    """What ``rtctl sim PLANT`` runs without ``--gains``: the tuned gains where they ship, else the book's."""
    return "tuned" if tuned_path(plant).is_file() else "book"


@dataclass(frozen=True)
class SimRequest:
    """Everything ``rtctl sim`` takes from the command line, validated."""

    plant: str
    gains: str | None = None   # None: default_gains(plant)
    ic: Mapping[str, float] = field(default_factory=dict)
    duration_s: float | None = None
    rate_hz: float = 1000.0
    mode: str = "zoh"
    delay_steps: int = 0
    input_limit: tuple[float, ...] | None = None   # None: the plant's own (the rig's 6 N)
    unlimited: bool = False
    tolerance: float = DEFAULT_TOLERANCE                      # positions
    velocity_tolerance: float = DEFAULT_VELOCITY_TOLERANCE    # velocities
    digital: bool = False   # 2048-count encoders + Kalman filter instead of exact states
    # The simulated plant's parameters where they differ from the controller's model
    # (model mismatch: the kernel keeps the nominal values it was derived with).
    plant_params: Mapping[str, float] = field(default_factory=dict)

    def input_limit_for(self, plant: Plant) -> tuple[float, ...] | None:
        """The clamp to apply: none with ``unlimited``, else the request's or the plant's."""
        return None if self.unlimited else (self.input_limit or plant.input_limit)

    def gains_for(self, plant: Plant) -> str:
        return self.gains or default_gains(plant)

    def tolerances_for(self, plant: Plant) -> np.ndarray:
        """One tolerance per state: positions, then velocities."""
        return np.concatenate([np.full(plant.n, self.tolerance), np.full(plant.n, self.velocity_tolerance)])


def parse_assignments(text: str, what: str = "initial condition") -> dict[str, float]:
    """``"theta=0.2,x=0.1"`` -> ``{"theta": 0.2, "x": 0.1}``; ValueError names the bad item."""
    out: dict[str, float] = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise ValueError(f"{what} {item!r} is not NAME=VALUE")
        try:
            number = float(value)
        except ValueError:
            raise ValueError(f"{what} {item!r}: {value!r} is not a number") from None
        if not math.isfinite(number):
            raise ValueError(f"{what} {item!r} must be finite")
        out[name.strip()] = number
    return out


def parse_ic(text: str) -> dict[str, float]:
    """``"theta=0.2,x=0.1"`` -> ``{"theta": 0.2, "x": 0.1}``; ValueError names the bad item."""
    return parse_assignments(text, "initial condition")


@dataclass(frozen=True)
class SimRun:
    """One run and what it was made of (the kernel and buffer, for the diagnosis)."""

    plant: Plant
    spec: str                 # the --gains it ran: "tuned", "book", "tuned-lqr" or a file
    gains: "Gains | LqrGains"
    kernel: Kernel
    buf: np.ndarray
    x0: np.ndarray
    result: SimResult
    estimator: Any = None     # the KalmanDesign of a digital run
    accel_noise: float | None = None  # its acceleration noise (the controller file's, else the default)
    cold: bool = False        # the kernel was compiled in this process
    derived: bool = False     # ... and derived with sympy first (no cached or shipped source)


def run(request: SimRequest, progress: Callable[[int, int], None] | None = None,
        stage: Callable[[str], None] | None = None) -> SimRun:
    """Simulate the request's closed loop; KeyError/ValueError for bad input.

    ``progress(done, total)`` follows the simulation; ``stage(what)`` is called only on a
    cold start (nothing cached): before each derivation step and before the compile."""
    plant = plants.get(request.plant)
    spec = request.gains_for(plant)
    kind, gains = load_controller(spec, plant)
    x0 = np.array(plant.initial_state(request.ic), dtype=np.float64)
    true_params = np.array(plant.param_vector(request.plant_params), dtype=np.float64)
    cold: list[str] = []

    def on_stage(what: str) -> None:
        cold.append(what)
        if stage is not None:
            stage(what)

    kernel = load_kernel(plant, kind=kind, progress=on_stage)
    if cold:
        on_stage(f"compiling the kernel and the simulation loop with Numba (once: cached in {codegen.cache_dir()})")
    buf = kernel.new_buffer(gains, input_limit=request.input_limit_for(plant))
    duration = request.duration_s if request.duration_s is not None else plant.book_duration_s
    estimator, accel = None, None
    if request.digital:
        from .region import encoder_resolution
        from ..config import controller_accel_noise
        from ..controller.estimate import design_kalman

        # The filter is the controller's: designed on its model, not on the mismatched plant,
        # with the controller file's bandwidth, as the daemon and the certificate run it (it
        # ran design_kalman's own default, 0.1, which neither does)
        accel = controller_accel_noise(getattr(gains, "accel_noise", None))
        estimator = design_kalman(plant, 1.0 / request.rate_hz, encoder_resolution(plant), accel_noise=accel)
    result = simulate(kernel, buf, x0, duration_s=duration, rate_hz=request.rate_hz, mode=request.mode,
                      delay_steps=request.delay_steps, progress=progress, estimator=estimator,
                      params=true_params if request.plant_params else None)
    return SimRun(plant=plant, spec=spec, gains=gains, kernel=kernel, buf=buf, x0=x0, result=result,
                  estimator=estimator, accel_noise=accel, cold=bool(cold),
                  derived=any(what.startswith("deriving") for what in cold))


def time_to_converge(t: np.ndarray, states: np.ndarray, tol: "float | np.ndarray") -> float | None:
    """The first time after which every state stays within ``tol`` (one value, or one per state) to the end."""
    inside = np.all(np.abs(states) <= tol, axis=1)
    if len(inside) == 0 or not inside[-1]:
        return None
    outside = np.flatnonzero(~inside)
    return float(t[0] if len(outside) == 0 else t[outside[-1] + 1])


def saturated_fraction(tau: np.ndarray, limit: tuple[float, ...] | None) -> float:
    """Fraction of control steps at which some input sat on its limit."""
    if limit is None or len(tau) == 0:
        return 0.0
    at_limit = np.abs(tau) >= np.asarray(limit, dtype=np.float64) * (1 - 1e-12)
    return float(np.mean(np.any(at_limit, axis=1)))


def state_limit_violations(plant: Plant, t: np.ndarray, states: np.ndarray) -> dict[str, float]:
    """For each limited coordinate that left its limit: the first time it did."""
    out: dict[str, float] = {}
    for name, limit in plant.state_limits.items():
        over = np.flatnonzero(np.abs(states[:, plant.q_names.index(name)]) > limit)
        if len(over):
            out[name] = float(t[over[0]])
    return out


def _peak_abs(column: np.ndarray) -> float | None:
    finite = column[np.isfinite(column)]
    return float(np.max(np.abs(finite))) if len(finite) else None


def _diagnosis(sim: SimRun, request: SimRequest, failure: str) -> str | None:
    """Why the run failed (rtctl.sim.diagnosis), where that diagnosis applies: a zoh run
    of the controller's own model (it simulates the nominal plant, not a mismatched one)."""
    if request.mode != "zoh" or request.plant_params:
        return None
    from .diagnosis import diagnose
    from .region import Scenario, default_state_bound

    duration = request.duration_s if request.duration_s is not None else sim.plant.book_duration_s
    scenario = Scenario(name="sim", duration_s=duration, state_bound=default_state_bound(sim.plant),
                        tol=request.tolerances_for(sim.plant), rate_hz=request.rate_hz,
                        internal_hz=max(10.0 * request.rate_hz, 10_000.0), delay_steps=request.delay_steps,
                        estimator=sim.estimator)
    return diagnose(sim.kernel, sim.buf, sim.x0, scenario, failure)


def summarize(sim: SimRun, request: SimRequest, explain: bool = True) -> dict[str, Any]:
    """The figures of a run, JSON-ready (the keys ``rtctl sim --json`` promises).

    With ``explain`` a run that did not converge is diagnosed (``why``: a few more
    simulations)."""
    plant, gains, result = sim.plant, sim.gains, sim.result
    states, tau, u, status = result.states, result.tau, result.u, result.status
    duration = request.duration_s if request.duration_s is not None else plant.book_duration_s
    finished = len(result.t) > 0 and result.t[-1] >= duration - 0.5 / request.rate_hz
    final_ok = bool(finished and np.all(np.isfinite(states[-1])))
    left = state_limit_violations(plant, result.t, states)
    ttc = time_to_converge(result.t, states, request.tolerances_for(plant)) if final_ok and not left else None
    singular = np.flatnonzero(status == STATUS_PSI_SINGULAR)
    nonfinite = np.flatnonzero(status == STATUS_NON_FINITE)
    stopped = None
    failure = None
    if len(singular):
        stopped = f"psi near-singular at t = {result.t[singular[0]]:.4f} s: the law is undefined there"
        failure = "psi near-singular"
    elif len(nonfinite) or not finished:
        stopped = "non-finite state or input: the closed loop diverged"
        failure = "non-finite"
    elif ttc is None and not left:
        failure = "not converged"
    why = None
    if left:
        name = min(left, key=left.get)
        i = plant.q_names.index(name)
        unit = plant.state_units.get(name, "")
        why = (f"{name} left its limit +-{plant.state_limits[name]:g} {unit} at t = {left[name]:.3f} s "
               f"(peak |{name}| {_peak_abs(states[:, i]):.3g} {unit}; the simulation goes on as if there were "
               f"no limit, the rig would not)")
    elif failure is not None:
        why = (_diagnosis(sim, request, failure) if explain else None) or stopped or \
            "the states are not within the tolerance at the end of the run"
    limit = request.input_limit_for(plant)
    finite_u = u[np.all(np.isfinite(u), axis=1)] if len(u) else u
    finite_tau = tau[np.all(np.isfinite(tau), axis=1)] if len(tau) else tau
    book_ic = dict(zip(plant.state_names, plant.initial_state()))
    return {
        "plant": plant.name,
        "controller": "lqr" if isinstance(gains, LqrGains) else "backstepping",
        "gains_spec": sim.spec,
        "gains_default": request.gains is None,
        "gains": gains.as_dict(),
        "mode": request.mode,
        "digital": request.digital,
        "accel_noise": sim.accel_noise,
        "delay_steps": request.delay_steps,
        "rate_hz": request.rate_hz,
        "duration_s": duration,
        "simulated_s": float(result.t[-1]) if len(result.t) else 0.0,
        "initial_state": dict(zip(plant.state_names, map(float, states[0]))) if len(states) else {},
        "book_initial_state": sim.x0.tolist() == list(book_ic.values()),
        "plant_params": {k: float(v) for k, v in request.plant_params.items()},
        "controller_params": {k: float(plant.params[k]) for k in request.plant_params},
        "tolerance": request.tolerance,
        "velocity_tolerance": request.velocity_tolerance,
        "converged": ttc is not None,
        "time_to_converge_s": ttc,
        "state_limits": {k: float(v) for k, v in plant.state_limits.items()},
        "left_state_limits": bool(left),
        "left_state_limits_at_s": min(left.values()) if left else None,
        "peak_abs_state": {n: _peak_abs(states[:, i]) for i, n in enumerate(plant.state_names)},
        # u, the normal-form input, is the law's: the LQR peer has none
        "max_abs_u": float(np.max(np.abs(finite_u))) if len(finite_u) and not isinstance(gains, LqrGains) else None,
        "max_abs_input": float(np.max(np.abs(finite_tau))) if len(finite_tau) else None,
        "input_limit": list(limit) if limit else [],
        "input_saturated_fraction": saturated_fraction(finite_tau, limit),
        "psi_singular_at_s": float(result.t[singular[0]]) if len(singular) else None,
        "stopped": stopped,
        "why": why,
        "final_state": dict(zip(plant.state_names, map(float, states[-1]))) if len(states) else {},
    }


def _state_text(values: Mapping[str, float]) -> str:
    return ", ".join(f"{n}={v:g}" for n, v in values.items() if v != 0.0) or "the equilibrium"


def format_summary(summary: Mapping[str, Any], plant: Plant) -> str:
    """A short human table of one run."""
    def num(v: Any, unit: str = "") -> str:
        return "-" if v is None else f"{v:.4g}{unit}"

    g = summary["gains"]
    spec = summary.get("gains_spec", "")
    if spec in ("tuned", "tuned-lqr"):
        controller = f"{spec}{' (the default)' if summary.get('gains_default') else ''}: {g['source']}, written by rtctl tune"
        if summary.get("gains_default"):
            controller += "; --gains book for the book's"
    elif spec == "book":
        controller = (f"the book's gains ({g['source'].removeprefix('book: ')})"
                      + (f"; no tuned gains ship for {plant.name}" if summary.get("gains_default") else ""))
    else:
        controller = f"from {g['source']}"
    if summary.get("controller") == "lqr":
        gains_line = f"gains        LQR K={[[round(v, 4) for v in row] for row in g['K']]}"
    else:
        gains_line = (f"gains        K1={[[round(v, 4) for v in r] for r in g['K1']]} "
                      f"K2={[[round(v, 4) for v in r] for r in g['K2']]} c1={g['c1']:.4g} c2={g['c2']:.4g} "
                      f"lambda={g['lambda']:.4g}")
    lines = [
        f"plant        {plant.name}: {plant.title}",
        f"controller   {controller}",
        gains_line,
    ]
    if summary.get("plant_params"):
        units = plant.param_units
        lines.append("plant params " + ", ".join(f"{k}={v:g} {units.get(k, '')}".rstrip()
                                                  for k, v in summary["plant_params"].items())
                     + " (the controller's model: " + ", ".join(f"{k}={v:g}" for k, v in summary["controller_params"].items())
                     + ")")
    lines.append(
        f"run          {summary['mode']} at {summary['rate_hz']:g} Hz, {summary['simulated_s']:.3f} of {summary['duration_s']:g} s simulated"
        + (f", 2048-count encoders + Kalman filter (acceleration noise {summary['accel_noise']:g})"
           if summary.get("digital") else "")
        + (f", {summary['delay_steps']} period(s) delay" if summary.get("delay_steps") else ""))
    lines.append("from         " + _state_text(summary["initial_state"])
                 + (" (the book's initial condition)" if summary.get("book_initial_state") else ""))
    if summary["state_limits"]:
        parts = []
        for name, lim in summary["state_limits"].items():
            unit = plant.state_units.get(name, "")
            parts.append(f"|{name}| <= {lim:g} {unit}: peak {num(summary['peak_abs_state'].get(name))} {unit}")
        lines.append("limits       " + "; ".join(parts)
                     + (f"; LEFT at t = {summary['left_state_limits_at_s']:.3f} s" if summary["left_state_limits"] else ""))
    tol = f"positions within {summary['tolerance']:g}, velocities within {summary['velocity_tolerance']:g}"
    lines.append(f"converged    {'yes' if summary['converged'] else 'no'}"
                 + (f" ({tol} from t = {summary['time_to_converge_s']:.3f} s)" if summary['converged'] else f" ({tol} to the end: not reached)"))
    lines += [
        f"peak u       {num(summary['max_abs_u'])}   peak input {num(summary['max_abs_input'])} ({', '.join(f'{n} [{u}]' for n, u in zip(plant.input_names, plant.input_units))})"
        + (f" (limit {summary['input_limit']}, saturated {100 * summary['input_saturated_fraction']:.1f}% of steps)" if summary['input_limit'] else ""),
        f"psi singular {num(summary['psi_singular_at_s'], ' s') if summary['psi_singular_at_s'] is not None else 'never'}",
    ]
    if summary["stopped"]:
        lines.append(f"stopped      {summary['stopped']}")
    if summary.get("why"):
        lines.append(f"why          {summary['why']}")
    if spec == "book" and summary.get("book_initial_state"):
        verdict = "converge" if summary["converged"] else "do not converge"
        lines.append(f"note         the book's gains {verdict} from the book's initial condition in this law"
                     + ("" if summary["converged"] else " (docs/book-errata.md)")
                     + (f"; the default, tuned gains: rtctl sim {plant.name}" if tuned_path(plant).is_file() else ""))
    lines.append("final state  " + ", ".join(f"{n}={v:.4g}" for n, v in summary["final_state"].items()))
    return "\n".join(lines)


def plot(plant: Plant, result: SimResult, path: str, title: str = "") -> None:
    """States and input versus time, one panel per coordinate and one for the input."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = plant.n
    fig, axes = plt.subplots(n + 1, 1, figsize=(8, 2.2 * (n + 1)), sharex=True)
    t, x = result.t, result.states
    for i, name in enumerate(plant.q_names):
        ax = axes[i]
        ax.plot(t, x[:, i], label=f"{name} [{plant.state_units.get(name, '')}]")
        ax.plot(t, x[:, n + i], label=f"{name}_dot [{plant.state_units.get(name + '_dot', '')}]", alpha=0.7)
        ax.axhline(0.0, color="k", lw=0.5)
        if name in plant.state_limits:
            limit = plant.state_limits[name]
            for sign in (1.0, -1.0):
                ax.axhline(sign * limit, color="tab:red", lw=0.8, ls="--",
                           label=f"{name} limit +-{limit:g} {plant.state_units.get(name, '')}" if sign > 0 else None)
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(True, alpha=0.3)
    ax = axes[-1]
    for j, name in enumerate(plant.input_names):
        ax.plot(t, result.tau[:, j], label=f"{name} [{plant.input_units[j]}]")
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(True, alpha=0.3)
    ax.set_xlabel("time [s]")
    fig.suptitle(title or f"{plant.title}: closed loop ({result.mode})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
