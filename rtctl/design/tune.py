"""``rtctl tune``: choose (K1, K2, c1, c2, lambda) for the largest region of attraction
under the input limit, and write the certificate beside the gains.

Search: differential evolution (scipy, seeded, so a seed reproduces the run)
over K1, K2 (every entry), log c1, log c2 and log lambda. Each candidate is
screened on its linearisation first (zero dynamics must be stable: a cheap
invariant-zero computation) and then scored by compiled closed-loop runs from
initial states ``s * d`` along the book's initial condition ``d``, walking ``s``
outwards until one fails: the score is the largest ``s`` recovered within the
state limits and settling tolerance, with the settling time as a tie-break.

Starting point: pole placement. K1, K2 are solved so that the zero dynamics'
poles sit on the LQR's slowest closed-loop poles (the LQR is the best linear
design for the same weights; its slow modes are what the zero dynamics of a
law with the same linearisation must reproduce), c1, c2, lambda put the
(chi, z1, z2) poles near its fast ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import scipy.optimize

from plants.base import Plant

from ..gains import Gains
from ..kernel import Kernel, load_kernel
from .linear import error_subsystem_eigs, linearise, zero_dynamics_eigs
from .lqr import LqrGains, design_lqr
from .region import Scenario, judged_scenario, largest_recoverable_scale

ZERO_DYNAMICS_MARGIN = 0.05  # 1/s: candidates with slower (or unstable) zero dynamics are rejected


@dataclass(frozen=True)
class TuneConfig:
    scenario: Scenario
    input_limit: tuple[float, ...] | None
    scales: np.ndarray            # multiples of the book's initial condition, ascending
    seed: int = 0
    budget: int = 600             # closed-loop evaluations (each a walk over scales)
    direction: np.ndarray | None = None  # default: the book's initial condition


@dataclass
class TuneResult:
    gains: Gains
    score: float                  # largest recovered multiple of the direction
    settle_s: float | None
    evaluations: int
    start: Gains
    start_score: float
    history: list[float] = field(default_factory=list)


def book_direction(plant: Plant) -> np.ndarray:
    d = np.array(plant.initial_state(), dtype=float)
    if not np.any(d):
        raise ValueError(f"{plant.name} has no initial condition to scale")
    return d


# -- parametrisation -------------------------------------------------------------------
def _unpack(plant: Plant, theta: np.ndarray) -> Gains:
    k = plant.n2 * plant.n1
    K1 = theta[:k].reshape(plant.n2, plant.n1)
    K2 = theta[k:2 * k].reshape(plant.n2, plant.n1)
    c1, c2, lam = np.exp(theta[2 * k:2 * k + 3])
    def rows(K: np.ndarray) -> tuple[tuple[float, ...], ...]:
        return tuple(tuple(float(v) for v in row) for row in K)

    return Gains(K1=rows(K1), K2=rows(K2), c1=float(c1), c2=float(c2), lam=float(lam), source="rtctl tune")


def _pack(gains: Gains) -> np.ndarray:
    return np.concatenate([np.ravel(gains.K1), np.ravel(gains.K2),
                           np.log([max(gains.c1, 1e-6), max(gains.c2, 1e-6), max(gains.lam, 1e-6)])])


def _match_poles(targets: np.ndarray, actual: np.ndarray) -> np.ndarray:
    """Residual between two pole sets (sorted, real and imaginary parts)."""
    t = np.sort_complex(targets)
    a = np.sort_complex(actual)
    if len(a) != len(t):
        return np.full(2 * len(t), 1e3)
    return np.concatenate([(a - t).real, (a - t).imag])


def pole_placement_start(plant: Plant, lqr: LqrGains | None, seed: int = 0) -> Gains:
    """K1, K2 placing the zero dynamics on the LQR's slow poles; c1, c2, lambda from the fast ones."""
    lin = linearise(plant)
    k = plant.n2 * plant.n1
    if lqr is not None:
        cl = np.linalg.eigvals(lin.A - lin.B @ np.asarray(lqr.K))
        order = np.argsort(np.abs(cl))
        slow = cl[order[: 2 * plant.n1]]
        fast = cl[order[2 * plant.n1:]]
    else:
        slow = np.array([-1.0, -2.0] * plant.n1)[: 2 * plant.n1].astype(complex)
        fast = np.array([-5.0])
    rng = np.random.default_rng(seed)
    best, best_cost = None, np.inf
    # K's natural size is 1 / |g(0)|: the zero dynamics need K g(0) of order one (e.g. k g0 > 1 for
    # an inverted pendulum), so the starts span several orders of magnitude around it.
    g_scale = 1.0 / max(float(np.min(np.abs(lin.g0[np.abs(lin.g0) > 1e-12]))) if np.any(np.abs(lin.g0) > 1e-12) else 1.0, 1e-6)
    for spread in np.geomspace(1.0, max(3.0 * g_scale, 3.0), 8).repeat(4):
        x0 = rng.normal(0.0, spread, 2 * k)

        def res(x: np.ndarray) -> np.ndarray:
            z = zero_dynamics_eigs(plant, x[:k].reshape(plant.n2, plant.n1), x[k:].reshape(plant.n2, plant.n1))
            return _match_poles(slow, z)

        sol = scipy.optimize.least_squares(res, x0, max_nfev=400)
        cost = float(np.sum(sol.fun**2))
        if cost < best_cost:
            best, best_cost = sol.x, cost
        if cost < 1e-10:
            break
    speed = float(np.clip(np.median(np.abs(fast)), 1.0, 30.0))
    c = max(speed / 2.0, 1.0)
    theta = np.concatenate([best, np.log([c, c, 0.1])])
    return _unpack(plant, theta)


# -- scoring ---------------------------------------------------------------------------
def score_gains(kernel: Kernel, gains: Gains, config: TuneConfig, direction: np.ndarray) -> tuple[float, float | None]:
    """(largest recovered scale, settling time there); 0 for linearly unstable candidates."""
    plant = kernel.plant
    z = zero_dynamics_eigs(plant, np.asarray(gains.K1), np.asarray(gains.K2))
    if len(z) != 2 * plant.n1 or np.max(z.real) >= -ZERO_DYNAMICS_MARGIN:
        return 0.0, None
    buf = kernel.new_buffer(gains, input_limit=config.input_limit)
    scenario, _ = judged_scenario(kernel, buf, config.scenario)  # with encoders: against its own floor
    return largest_recoverable_scale(kernel, buf, direction, scenario, config.scales)


def _objective(score: float, settle: float | None, duration: float) -> float:
    # Larger recovered scale first; faster settling as a tie-break worth < one scale step.
    return -score + (1e-3 * settle / duration if settle is not None else 1e-3)


def tune(plant: Plant, config: TuneConfig, progress: Callable[[int, int, float], None] | None = None) -> TuneResult:
    """Search the gains; ``progress(evaluations, budget, best_score)`` after each generation."""
    kernel = load_kernel(plant)
    direction = config.direction if config.direction is not None else book_direction(plant)
    try:
        lqr = design_lqr(plant, input_limit=config.input_limit, dt=1.0 / config.scenario.rate_hz)
    except ValueError:
        lqr = None
    start = pole_placement_start(plant, lqr, seed=config.seed)
    start_score, start_settle = score_gains(kernel, start, config, direction)
    theta0 = _pack(start)
    k = plant.n2 * plant.n1
    spread = np.maximum(2.0 * np.abs(theta0[: 2 * k]), 2.0)
    bounds = [(t - s, t + s) for t, s in zip(theta0[: 2 * k], spread)]
    bounds += [(math.log(0.3), math.log(40.0))] * 2 + [(math.log(1e-3), math.log(5.0))]
    theta0 = np.clip(theta0, [b[0] for b in bounds], [b[1] for b in bounds])
    dim = len(bounds)
    popsize = 8
    per_generation = popsize * dim
    maxiter = max(1, config.budget // per_generation - 1)
    evaluations = 0
    history: list[float] = []
    cache: dict[bytes, float] = {}

    def f(theta: np.ndarray) -> float:
        nonlocal evaluations
        key = np.round(theta, 12).tobytes()
        if key in cache:
            return cache[key]
        evaluations += 1
        score, settle = score_gains(kernel, _unpack(plant, theta), config, direction)
        value = _objective(score, settle, config.scenario.duration_s)
        cache[key] = value
        return value

    best_value = _objective(start_score, start_settle, config.scenario.duration_s)

    def callback(xk: np.ndarray, convergence: float = 0.0) -> None:
        nonlocal best_value
        best_value = min(best_value, f(xk))
        history.append(-best_value)
        if progress:
            progress(min(evaluations, config.budget), config.budget, -best_value)

    result = scipy.optimize.differential_evolution(
        f, bounds, x0=theta0, seed=config.seed, popsize=popsize, maxiter=maxiter, tol=0.0,
        mutation=(0.5, 1.0), recombination=0.7, polish=False, init="latinhypercube",
        updating="immediate", callback=callback,
    )
    best = _unpack(plant, result.x)
    score, settle = score_gains(kernel, best, config, direction)
    if score < start_score or (score == start_score and start_settle is not None
                               and (settle is None or settle > start_settle)):
        best, score, settle = start, start_score, start_settle  # never worse than where it started
    return TuneResult(gains=best, score=score, settle_s=settle, evaluations=evaluations,
                      start=start, start_score=start_score, history=history)


def tune_lqr(plant: Plant, config: TuneConfig, rhos: np.ndarray | None = None) -> tuple[LqrGains, float, float | None]:
    """The LQR peer with its one knob (rho) chosen for the same score as the law."""
    kernel = load_kernel(plant, kind="lqr")
    direction = config.direction if config.direction is not None else book_direction(plant)
    best: tuple[LqrGains, float, float | None] | None = None
    for rho in (rhos if rhos is not None else np.geomspace(0.03, 30.0, 9)):
        gains = design_lqr(plant, rho=float(rho), input_limit=config.input_limit, dt=1.0 / config.scenario.rate_hz)
        buf = kernel.new_buffer(gains, input_limit=config.input_limit)
        scenario, _ = judged_scenario(kernel, buf, config.scenario)
        score, settle = largest_recoverable_scale(kernel, buf, direction, scenario, config.scales)
        if best is None or (score, -(settle or 1e9)) > (best[1], -(best[2] or 1e9)):
            best = (gains, score, settle)
    assert best is not None
    return best


def closed_loop_eigs(plant: Plant, gains: Gains) -> np.ndarray:
    """Linearised closed loop: the zero dynamics and the (chi, z1, z2) poles."""
    return np.sort_complex(np.concatenate([
        zero_dynamics_eigs(plant, np.asarray(gains.K1), np.asarray(gains.K2)),
        error_subsystem_eigs(gains.c1, gains.c2, gains.lam, plant.n2),
    ]))
