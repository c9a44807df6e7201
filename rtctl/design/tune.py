"""``rtctl tune``: the search for a controller's parameters, one optimiser for the law and
its LQR peer, on the objective users care about.

The optimiser is scipy's differential evolution (seeded: a seed reproduces the run),
vectorised: each generation is one batch of compiled closed-loop runs, all candidates
from all initial states in parallel (:func:`rtctl.sim.rollout.batch_runs`), handed over in
chunks so that progress shows from the first evaluation. The budget is the number of
candidates evaluated, honoured exactly (population x generations).

What is scored (the objectives, the constraints, the evaluator) is
:mod:`rtctl.design.evaluate`'s; what a candidate is (the law, its LQR peer, a chain's first
stage) is its family's (:mod:`rtctl.design.families`).
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import scipy.optimize

from plants.base import Plant

from ..controller.gains import Gains, LqrGains
from ..controller.kernel import Kernel, load_kernel
from ..controller.linear import linearise, zero_dynamics_eigs
from ..controller.lqr import design_lqr
from .evaluate import Evaluation, Evaluator, Objective, TuneConfig
from .families import Family, LawFamily, LqrFamily, WeightedLawFamily

CHUNK = 8                    # candidates per compiled batch (progress is reported after each)


def min_budget(dim: int) -> int:
    """The smallest budget the search accepts: one population of MIN_POPULATION and one generation."""
    return 2 * MIN_POPULATION


MIN_POPULATION = 6


def population_plan(budget: int, dim: int) -> tuple[int, int]:
    """(population, generations after the first) with population x (generations + 1) <= budget."""
    if budget < min_budget(dim):
        raise ValueError(f"--budget must be at least {min_budget(dim)} (a population of {MIN_POPULATION} "
                         f"and one generation)")
    pop = int(np.clip(budget // 8, MIN_POPULATION, 6 * dim))
    return pop, max(1, budget // pop - 1)


@dataclass
class TuneResult:
    kind: str
    gains: Gains | LqrGains
    accel_noise: float | None
    evaluation: Evaluation
    start: Gains | LqrGains | None
    start_evaluation: Evaluation | None
    evaluations: int
    runs: int
    seconds: float
    population: int
    generations: int
    history: list[float] = field(default_factory=list)
    theta: np.ndarray | None = None  # the best point in the family's own coordinates

    @property
    def score(self) -> float:
        return self.evaluation.score


Progress = Callable[[str, int, int, str], None]   # (phase, done, total, note)


def search(kernel: Kernel, family: Family, config: TuneConfig, progress: Progress | None = None,
           phase: str = "search", seeds: tuple[np.ndarray, ...] = (), reference: Evaluation | None = None) -> TuneResult:
    """Differential evolution over the family on the objective, within the budget;
    ``seeds`` join the first population after the start (members 1, 2, ...); ties are
    broken towards designs no worse than ``reference`` (the peer's best), if given."""
    t0 = time.perf_counter()
    ev = Evaluator(kernel, family, config, reference=reference)
    bounds = family.bounds()
    dim = len(bounds)
    pop, generations = population_plan(config.budget, dim)
    total = pop * (generations + 1)
    lo, hi = np.array(bounds).T
    start = np.clip(family.start(), lo, hi)
    rng = np.random.default_rng(config.seed)
    # The first population: a Latin hypercube around the start (a sixth of the box either
    # side), the start itself its first member; mutation then reaches the whole box.
    init = np.empty((pop, dim))
    for j in range(dim):
        u = (rng.permutation(pop) + rng.uniform(size=pop)) / pop
        half = (hi[j] - lo[j]) / 6.0
        init[:, j] = np.clip(start[j] + (2.0 * u - 1.0) * half, lo[j], hi[j])
    init[0] = start
    for i, seed in enumerate(seeds[:pop - 1]):
        init[1 + i] = np.clip(seed, lo, hi)
    best = {"value": math.inf, "theta": start, "eval": None}
    first = {"theta": None, "eval": None}
    history: list[float] = []

    pool = None
    if config.dask:
        from .dask_search import DaskChunks

        pool = DaskChunks(config.dask, kernel, family, config, reference)
    evaluated = [0]

    def f(x: np.ndarray) -> np.ndarray:
        thetas = np.atleast_2d(x.T)
        values = np.empty(len(thetas))
        starts = range(0, len(thetas), CHUNK)
        chunks = [thetas[a:a + CHUNK] for a in starts]
        results = (ev.evaluate(c) for c in chunks) if pool is None else pool.results(chunks)
        for a, chunk, evs in zip(starts, chunks, results):
            evaluated[0] += len(chunk)
            for j, e in enumerate(evs):
                values[a + j] = e.value
                if first["eval"] is None:
                    first["theta"], first["eval"] = chunk[j].copy(), e
                if e.value < best["value"]:
                    best.update(value=e.value, theta=chunk[j].copy(), eval=e)
            if progress:
                be = best["eval"]
                progress(phase, min(evaluated[0], total), total,
                         f"best {be.score:.3g}" + (" (constraints violated)" if be.violations else ""))
        return values

    def callback(intermediate_result) -> None:
        history.append(float(best["eval"].score))

    try:
        scipy.optimize.differential_evolution(
            f, bounds, init=init, rng=config.seed, maxiter=generations, tol=0.0, atol=0.0,
            mutation=(0.5, 1.0), recombination=0.7, polish=False, updating="deferred", vectorized=True,
            callback=callback,
        )
    finally:
        if pool is not None:
            pool.close()
    # never worse than where it started (the start is the population's first member)
    cand = family.candidate(best["theta"])
    start_cand = family.candidate(start)
    return TuneResult(kind=family.kind, gains=cand.gains, accel_noise=cand.accel_noise, evaluation=best["eval"],
                      start=start_cand.gains, start_evaluation=first["eval"], evaluations=evaluated[0],
                      runs=ev.runs if pool is None else pool.runs, seconds=time.perf_counter() - t0,
                      population=pop, generations=generations,
                      history=history, theta=np.array(best["theta"]))


# -- starts -------------------------------------------------------------------------------
def _match_poles(targets: np.ndarray, actual: np.ndarray) -> np.ndarray:
    """Residual between two pole sets (sorted, real and imaginary parts)."""
    t = np.sort_complex(targets)
    a = np.sort_complex(actual)
    if len(a) != len(t):
        return np.full(2 * len(t), 1e3)
    return np.concatenate([(a - t).real, (a - t).imag])


@functools.lru_cache(maxsize=None)
def _pole_placement_cached(plant: Plant, lqr_K: tuple | None, seed: int) -> Gains:
    import scipy.optimize as so

    lin = linearise(plant)
    k = plant.n2 * plant.n1
    if lqr_K is not None:
        cl = np.linalg.eigvals(lin.A - lin.B @ np.asarray(lqr_K))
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

        sol = so.least_squares(res, x0, max_nfev=400)
        cost = float(np.sum(sol.fun**2))
        if cost < best_cost:
            best, best_cost = sol.x, cost
        if cost < 1e-10:
            break
    c1, c2, lam = _error_gains_for(fast)
    K1 = best[:k].reshape(plant.n2, plant.n1)
    K2 = best[k:].reshape(plant.n2, plant.n1)
    return Gains(K1=tuple(tuple(float(v) for v in r) for r in K1), K2=tuple(tuple(float(v) for v in r) for r in K2),
                 c1=c1, c2=c2, lam=lam, source="rtctl tune")


def _error_gains_for(fast: np.ndarray) -> tuple[float, float, float]:
    """c1, c2 (lambda = 0) whose (z1, z2) poles are the two slowest of ``fast``, where
    s^2 + (c1 + c2) s + 1 + c1 c2 can have them (product > 1, imaginary part <= 1); else
    c1 = c2 from their speed, with a little integral action."""
    f = np.sort_complex(np.asarray(fast, dtype=complex))
    f = f[np.argsort(np.abs(f))][:2]
    if len(f) == 2:
        s, p = float(-(f[0] + f[1]).real), float((f[0] * f[1]).real)
        disc = s * s - 4.0 * (p - 1.0)
        if s > 0 and p > 1.0 and disc >= 0:
            c1 = 0.5 * (s - math.sqrt(disc))
            c2 = 0.5 * (s + math.sqrt(disc))
            if c1 > 0:
                return c1, c2, 0.0
    speed = float(np.clip(np.median(np.abs(fast)), 1.0, 30.0)) if len(fast) else 5.0
    c = max(speed / 2.0, 1.0)
    return c, c, 0.1


def pole_placement_start(plant: Plant, lqr: LqrGains | None, seed: int = 0) -> Gains:
    """K1, K2 placing the zero dynamics on the LQR's slow poles; c1, c2, lambda from the fast ones."""
    return _pole_placement_cached(plant, None if lqr is None else tuple(map(tuple, lqr.K)), seed)


def law_start(plant: Plant, input_limit: tuple[float, ...] | None, dt: float, seed: int = 0) -> Gains:
    try:
        lqr = design_lqr(plant, input_limit=input_limit, dt=dt)
    except ValueError:
        lqr = None
    return pole_placement_start(plant, lqr, seed=seed)



def tune(plant: Plant, config: TuneConfig, progress: Progress | None = None, *, start: Gains | None = None,
         saturation: bool = True, accel0: float = 0.03, peer: TuneResult | None = None,
         phase: str = "search (law)") -> TuneResult:
    """The law's search (from ``start`` or a pole-placement start). ``peer``: the LQR peer's
    search, whose best weights (and filter) seed the law's first population where the law
    is searched on the same weights: the law's family holds the LQR's linear closed loop
    (lambda 0, no saturation) wherever the pole split is realisable, so the law's search
    starts from where the peer's ended as well as from where the peer's began."""
    kernel = load_kernel(plant)
    sc = config.objective.scenario
    reference = peer.evaluation if peer is not None else None
    start = start or law_start(plant, config.input_limit, 1.0 / sc.rate_hz, seed=config.seed)
    digital = sc.estimator is not None
    bound = output_bound_searched(config.objective)
    if plant.n1 == 1 and plant.n2 == 1:
        weighted = WeightedLawFamily(plant, config.input_limit, 1.0 / sc.rate_hz, start, digital=digital,
                                     saturation=saturation, accel0=accel0, output_bound=bound)
        seeds = () if peer is None or peer.theta is None else (weighted.from_peer(peer.theta),)
        return search(kernel, weighted, config, progress, phase=phase, seeds=seeds, reference=reference)
    family = LawFamily(plant, start, digital=digital, saturation=saturation, accel0=accel0, output_bound=bound)
    return search(kernel, family, config, progress, phase=phase, reference=reference)


def output_bound_searched(objective: Objective) -> bool:
    """Whether the law's search has the bound of the saturated h among its knobs: for the
    book's initial conditions, far from the equilibrium, where an unbounded h asks the
    actuated coordinates for more than the coupling allows (the VTOL from a 2 rad roll: with
    h linear psi vanishes on the way, bounded it converges). The rig's region objectives
    keep the searches (and the shipped files they made) as they were."""
    return objective.kind == "book"


def tune_lqr(plant: Plant, config: TuneConfig, progress: Progress | None = None, accel0: float = 0.03,
             phase: str = "search (LQR)") -> TuneResult:
    """The LQR peer's search: the same optimiser, objective and budget as the law's."""
    kernel = load_kernel(plant, kind="lqr")
    sc = config.objective.scenario
    family = LqrFamily(plant, config.input_limit, 1.0 / sc.rate_hz, digital=sc.estimator is not None, accel0=accel0)
    return search(kernel, family, config, progress, phase=phase)
