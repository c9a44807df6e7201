"""A rest stage: one more law at the end of a chain, quieter than the one it takes over from.

With encoders, the input at rest is the quantisation limit cycle through the loop's gains:
a slower loop at rest is quieter (on the cart-pole, the shipped law's last stage with its
poles at 0.7x gives 0.053 N against 0.075 N), but a single loop that slow settles slower
too. In a chain it need not: the stage that settles stays in front, and the rest stage
takes over only inside a small set ``{V <= rho}`` around the equilibrium, which it is
certified to hold (Burridge, Rizzi & Koditschek's funnels, as every stage: :mod:`.chain`).

``rtctl tune --rest-stage`` searches it as the polish searches a loop
(:func:`rtctl.design.polish.polish`, the same bounds and judging): its coordinates are the
rest stage's characteristic polynomial (placed by the law's own gains, without saturation:
it acts only near rest) and the log of its level rho; the chain's filter stays (the
chain has one). A candidate is kept when it is quieter, within the bounds (settling, centring,
slowest pole: the rest stage's are the chain's at rest), the 2-D region no smaller, and
both sets hold: the rest stage brings every sample of its own set to the equilibrium, and
the stage before it, with the rest stage behind, still brings in every sample of the set
it was certified for. Two more bounds keep it from trading what it was not asked to trade
(both were traded by a search without them: ``docs/tuning.md``): the actuated coordinate's
wander in the limit cycle at rest (the certificate's median over its starts) may not grow by
more than WANDER_MARGIN, and a step of the set point may not overshoot by more than a count
beyond what it does without the rest stage (one that takes over while the cart still moves
lets it run past). Where the cart is centred at 10 s about the book's condition is the
polish's own bound (the objective's constraint, 1 mm on the cart-pole): a slower loop at rest
recentres slower.

On the cart-pole a search without these bounds finds rest stages 17-23% quieter that leave
the cart centred 1.35 mm off at 10 s or let a step overshoot; within them, the search of
``rtctl tune cartpole --rest-stage`` finds one 21% quieter with the cart held more tightly at
rest than without it (``docs/tuning.md``, "A rest stage").

The LQR peer gets the same: an LQR behind its last stage (a chain of LQRs, switched as the
law's chain), its loop at rest placed by Ackermann's formula on the same coordinates, with
the same search, bounds and budget.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np

from plants.base import Plant

from ..controller.gains import ChainGains, Gains, LqrChainGains, LqrGains
from ..controller.kernel import load_kernel
from ..controller.layout import MAX_STAGES
from ..controller.linear import linearise
from ..controller.lqr import default_state_scales
from ..sim.region import Scenario, judged_scenario, scenario_for
from .certificate import Grid2D
from .chain import certify_level, chain_of, lqr_chain_of, region_matrix
from .evaluate import Constraints
from .families import LawFamily, closed_loop_eigs
from .polish import SPAN, Loop, Progress, ackermann, figure_keys, judged_figures, law_at, polish

STEP = 0.1           # the set-point step of the actuated coordinate it may not worsen (the demo's square wave)
STEP_S = 4.0         # over this long (the demo's plateau)
REST_SCALE = 0.8     # the search's centre: the last stage's poles times this (slower: quieter)
REST_LEVEL = 1.0 / 12.0   # and its level: this fraction of the last stage's (a set well inside it)
LEVEL_SPAN = 2.5     # the level is searched within +- this of its centre (natural log)


def one_count(plant: Plant, scenario: Scenario) -> float:
    """One encoder count of the actuated coordinate in ``scenario`` (0 with exact states)."""
    if scenario.estimator is None:
        return 0.0
    return float(np.asarray(scenario.estimator.resolution)[plant.actuated_index[0]])


def step_overshoot(plant: Plant, design: Gains | ChainGains | LqrGains | LqrChainGains, scenario: Scenario,
                   input_limit: tuple[float, ...] | None, kind: str = "backstepping") -> float:
    """How far past its set point the actuated coordinate goes after a step of the set point by
    +-STEP from rest, in ``scenario`` (with the design's filter): the largest |q - r| once q
    has first reached r, over STEP_S, the worse direction. A rest stage that takes over too
    early, still moving, lets the cart run past and come back slowly."""
    from ..sim.rollout import simulate

    kernel = load_kernel(plant, kind=kind)
    buf = kernel.new_buffer(design, input_limit=input_limit)
    sc = scenario_for(plant, scenario, design.accel_noise)
    ia = plant.actuated_index[0]
    worst = 0.0
    for sign in (1.0, -1.0):
        x0 = np.zeros(2 * plant.n)
        x0[ia] = -sign * STEP  # the set point a step ahead: the same as the state a step behind
        run = simulate(kernel, buf, x0, duration_s=STEP_S, rate_hz=sc.rate_hz, internal_hz=sc.internal_hz,
                       delay_steps=sc.delay_steps, estimator=sc.estimator, estimator_start=sc.estimator_start)
        q = sign * run.states[:, ia]
        reached = np.nonzero(q >= 0.0)[0]
        if len(reached) == 0 or len(run.states) < int(STEP_S * sc.rate_hz):
            return math.inf  # never there, or the run stopped (a limit, a fault)
        worst = max(worst, float(np.max(np.abs(q[reached[0]:]))))
    return worst


def rest_stage_loop(plant: Plant, design: Gains | ChainGains | LqrGains | LqrChainGains, certified_in: Scenario,
                    input_limit: tuple[float, ...] | None, scored: Scenario | None = None,
                    kind: str = "backstepping") -> tuple[Loop | None, str]:
    """The rest stage's search (module docstring) behind ``design`` (a chain, or a single law
    that becomes the chain's first stage; with ``kind="lqr"`` the peer's LQR or chain of
    LQRs), or None and why there is none. With ``scored`` (the scenario with encoders), a
    candidate is also refused when a set-point step overshoots more than ``design``'s
    (:func:`step_overshoot`, within one count of the encoder)."""
    kernel = load_kernel(plant, kind=kind)
    nx = 2 * plant.n
    chained = isinstance(design, (ChainGains, LqrChainGains))
    stages = ([(s.gains, s.rho, np.asarray(s.P)) for s in design.stages] if chained
              else [(design, math.inf, np.zeros((nx, nx)))])
    if len(stages) >= MAX_STAGES:
        return None, f"the chain has {len(stages)} stages already, as many as the kernel holds"
    last, last_rho, last_P = stages[-1]
    hysteresis = getattr(design, "hysteresis", 1.2)
    if kind == "lqr":
        lin = linearise(plant)
        coeffs = np.real(np.poly(np.linalg.eigvals(lin.A - lin.B @ np.asarray(last.K)) * REST_SCALE))[1:][::-1]

        def rest_at(log_coeffs: np.ndarray) -> LqrGains | None:
            K = ackermann(lin.A, lin.B, np.exp(log_coeffs))
            if not np.all(np.isfinite(K)) or np.max(np.linalg.eigvals(lin.A - lin.B @ K).real) >= 0:
                return None
            return LqrGains(K=tuple(tuple(float(v) for v in row) for row in K), source="rtctl tune (rest stage)")

        def build(parts, source: str = "rtctl tune (LQR chain)"):
            return lqr_chain_of(parts, hysteresis=hysteresis, source=source)
    else:
        if last.lam != 0.0:
            return None, "the last stage has integral action (lambda > 0): a fifth pole the search does not place"
        template = replace(last, sat=(), hsat=())
        family = LawFamily(plant, template, digital=False, poles=True)
        coeffs = np.real(np.poly(closed_loop_eigs(plant, last) * REST_SCALE))[1:][::-1]

        def rest_at(log_coeffs: np.ndarray) -> Gains | None:
            return law_at(family, template, log_coeffs)

        def build(parts, source: str = "rtctl tune (chain)"):
            return chain_of(kernel, parts, hysteresis=hysteresis, source=source)
    level0 = math.log((last_rho if math.isfinite(last_rho) else 1.0) * REST_LEVEL)
    x0 = np.concatenate([np.log(np.maximum(coeffs, 1e-9)), [level0]])
    lo, hi = x0 - SPAN, x0 + SPAN
    lo[-1], hi[-1] = level0 - LEVEL_SPAN, min(level0 + LEVEL_SPAN,
                                              math.log(last_rho) if math.isfinite(last_rho) else math.inf)
    scales = default_state_scales(plant)

    def make(x: np.ndarray):
        rest = rest_at(x[:-1])
        if rest is None:
            return None
        try:
            P = region_matrix(kernel, rest, scales)
        except ValueError:
            return None
        chain = build(stages + [(rest, math.exp(x[-1]), P)], *([design.source] if chained else []))
        return replace(chain, accel_noise=design.accel_noise)

    def holds(sub: list[tuple[Gains, float, np.ndarray]], P: np.ndarray, rho: float, accel: float | None) -> bool:
        """The chain ``sub`` (its first stage alone in front, everywhere) brings every sample of
        {V <= rho} in, judged as the certificate judges it (within twice its own floor)."""
        alone = kernel.new_buffer(build([(sub[0][0], math.inf, P)] + sub[1:]), input_limit=input_limit)
        sc, _ = judged_scenario(kernel, alone, scenario_for(plant, certified_in, accel))
        return certify_level(kernel, alone, P, sc, rho_hi=rho, iters=0).rho >= rho

    def certified(cand) -> bool:
        rest = cand.stages[-1]
        if not holds([(rest.gains, math.inf, np.asarray(rest.P))], np.asarray(rest.P), rest.rho, cand.accel_noise):
            return False
        if not math.isfinite(last_rho):  # a single law in front: everywhere, nothing to re-certify
            return True
        tail = [(s.gains, s.rho, np.asarray(s.P)) for s in cand.stages[-2:]]
        return holds(tail, last_P, last_rho, cand.accel_noise)

    step_before = step_overshoot(plant, design, scored, input_limit, kind) if scored is not None else None

    def refused(cand) -> str | None:
        if step_before is None:
            return None
        after = step_overshoot(plant, cand, scored, input_limit, kind)
        if after > step_before + one_count(plant, scored):
            return (f"a {STEP:g} step of the set point overshoots by {after:.4g} against {step_before:.4g} "
                    "without the rest stage")
        return None

    return Loop(kind, x0, lo, hi, make, certified, refused, screen=True), ""


HELD = ("wander_at_rest",)  # how well the cart is held at rest: what a rest stage may not give up
WANDER_MARGIN = 0.05         # by more than this (relative): a 1e-6 to 1e-4 change of the law's gains moves it 2-4%


def held_bounds(plant: Plant, before: dict[str, Any], scored: Scenario) -> dict[str, float]:
    """The bounds (:func:`rtctl.design.polish.figure_keys`) that keep a rest stage from holding
    the cart less tightly than ``before`` (the design's figures): its wander at rest grows by at
    most WANDER_MARGIN, or one encoder count where that is more. (Where the cart is centred at
    10 s is the polish's own bound, the objective's constraint.)"""
    keys = figure_keys(plant)
    return {k: max(before[keys[k]] * (1.0 + WANDER_MARGIN), before[keys[k]] + one_count(plant, scored))
            for k in HELD}


def add_rest_stage(plant: Plant, design, scored: Scenario, certified_in: Scenario,
                   input_limit: tuple[float, ...] | None, grid: Grid2D | None, *, constraints: Constraints,
                   settle_max: float | None, budget: int, seed: int, label: str = "law",
                   before: dict[str, Any] | None = None, progress: Progress | None = None,
                   kind: str = "backstepping") -> tuple[Any, dict[str, Any]]:
    """``design`` (a law or chain; with ``kind="lqr"`` an LQR or chain of LQRs) with the
    quietest rest stage found behind it (the chain one stage longer), or ``design`` itself;
    and the search's note (``kept``, what it found, why not)."""
    loop, why = rest_stage_loop(plant, design, certified_in, input_limit, scored, kind)
    if loop is None:
        return design, {"kept": False, "why": why}
    keys = figure_keys(plant)
    before = before or judged_figures(plant, kind, design, scored, input_limit)
    out, note = polish(plant, loop, design, scored, input_limit, grid, constraints=constraints,
                       settle_max=settle_max, budget=budget, seed=seed, label=f"{label}, rest stage", before=before,
                       extra_bounds=held_bounds(plant, before, scored), progress=progress)
    shown = HELD + ("final_offset",)  # the bounds on holding the cart, before and after
    for k in shown:
        note[k] = {"before": before[keys[k]]}
    settle = "the constraint's" if note["settle_max"] is None else f"{note['settle_max']:.3g} s"
    placed = "Ackermann's formula" if kind == "lqr" else "the law's gains without saturation"
    note["method"] = ("differential evolution over a rest stage behind the chain (its loop at rest, placed by "
                      f"{placed}, and its level) for the lowest RMS input at rest, settling "
                      f"within {settle} and the constraints, the 2-D region no smaller; the rest stage holds its "
                      "set and the stage before it still brings its own set in; the cart held as tightly (its "
                      "wander at rest, where it is centred at 10 s about the book's condition, a set-point step's "
                      "overshoot)")
    note["step_overshoot"] = {"before": step_overshoot(plant, design, scored, input_limit, kind)}
    if note.get("kept"):
        rest = out.stages[-1]
        note["step_overshoot"]["after"] = step_overshoot(plant, out, scored, input_limit, kind)
        after = judged_figures(plant, kind, out, scored, input_limit)
        for k in shown:
            note[k]["after"] = after[keys[k]]
        if kind == "lqr":
            lin = linearise(plant)
            poles = np.linalg.eigvals(lin.A - lin.B @ np.asarray(rest.gains.K))
        else:
            poles = closed_loop_eigs(plant, rest.gains)
        note["after"].update(stages=len(out.stages), rho=rest.rho,
                             poles=[[float(p.real), float(p.imag)] for p in poles])
    return out, note
