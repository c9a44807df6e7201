"""Polish for the rest: the same second stage for the law and its LQR peer.

The region search scores designs on a coarse grid, where many tie; the RMS input at rest
is then whatever the tie-break left. ``rtctl tune --polish`` gives each design, the law's
and the peer's alike, one more search: over its linear closed loop at rest and its
Kalman filter's noise, for the lowest RMS input at rest, subject to:

- settling from the book's condition within a bound (alone: its own settling; in
  ``rtctl tune --polish`` the same for both, the slower of the two designs'), and within
  the objective's constraints (slowest pole, offset at 10 s, RMS);
- the 2-D region in the scored scenario no smaller than before;
- in ``rtctl tune --polish``, the cart held as tightly at rest (its wander, as a rest stage's:
  :func:`rtctl.design.rest_stage.held_bounds`);
- a chain's last stage still brings every sample of the set the front hands it,
  ``{V <= rho}`` at the same ``P`` and ``rho``, to the equilibrium (the stage's certificate).

Both are searched on the same coordinates: the coefficients of the linearised closed
loop's characteristic polynomial (and the filter's noise). The LQR places them by
Ackermann's formula; the law by its own gains, the zero dynamics by K1, K2 and the (z1, z2)
pair by c1, c2 and the coupling gamma (which is what lets it place any pair: with the
book's gamma = 1 the pair's imaginary part is at most 1), its saturations kept. Every
figure is the certificate's own
(:func:`rtctl.design.certificate.performance` in the controller's judged scenario), so what
the polish chooses on is what is reported. A design is replaced only by a quieter one.
Since the coordinates are shared, ``rtctl tune --polish`` then offers each design the loop
the other ends with (:func:`try_loop`, judged as its own candidates are): a quieter loop
that one kind has, or that its search happens to find, both get.
One actuated and one unactuated coordinate (the rig's plants); others are left as they are.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Any, Callable

import numpy as np
import scipy.optimize

from plants.base import Plant

from ..controller.gains import ChainGains, Gains, LqrChainGains, LqrGains
from ..controller.kernel import load_kernel
from ..controller.linear import linearise
from ..sim.region import Scenario, judged_scenario, scenario_for, snap_accel
from .certificate import Grid2D, performance, regions_2d
from .chain import certify_level, chain_of
from .evaluate import Constraints
from .families import LOG_ACCEL, LawFamily, closed_loop_eigs

SPAN = 1.0        # the loop's coordinates are searched within +- this of the design's (natural log)
ACCEPT_TRIES = 8  # the quietest candidates checked for region, in order, before giving up
Progress = Callable[[str, int, int, str], None]


def judged_figures(plant: Plant, kind: str, gains, scenario: Scenario,
                   input_limit: tuple[float, ...] | None) -> dict[str, Any]:
    """The certificate's performance figures of a controller in ``scenario`` (run with the
    controller's own filter), judged against its own quantisation floor as the certificate
    judges it."""
    scenario = scenario_for(plant, scenario, getattr(gains, "accel_noise", None))
    kernel = load_kernel(plant, kind=kind)
    judged, _ = judged_scenario(kernel, kernel.new_buffer(gains, input_limit=input_limit), scenario)
    return performance(plant, kind, gains, judged, input_limit)


def region_share(plant: Plant, kind: str, gains, scenario: Scenario, input_limit: tuple[float, ...] | None,
                 grid: Grid2D) -> float:
    """The share of the certificate's 2-D grid the controller recovers in ``scenario``."""
    scenario = scenario_for(plant, scenario, getattr(gains, "accel_noise", None))
    kernel = load_kernel(plant, kind=kind)
    judged, _ = judged_scenario(kernel, kernel.new_buffer(gains, input_limit=input_limit), scenario)
    return float(regions_2d(plant, kind, gains, [judged], input_limit, grid)[judged.name]["share"])


def ackermann(A: np.ndarray, B: np.ndarray, coeffs: np.ndarray) -> np.ndarray:
    """K (1 x n) with det(sI - (A - B K)) = s^n + coeffs[n-1] s^(n-1) + ... + coeffs[0]
    (Ackermann's formula, one input)."""
    n = len(A)
    ctrb = np.hstack([np.linalg.matrix_power(A, i) @ B for i in range(n)])
    phi = np.linalg.matrix_power(A, n) + sum(c * np.linalg.matrix_power(A, i) for i, c in enumerate(coeffs))
    return (np.eye(n)[-1] @ np.linalg.solve(ctrb, phi))[None, :]


@dataclass
class Loop:
    """How one design's loop is searched: its coordinates now, their box, and the design
    at given coordinates (None where there is none)."""

    kind: str
    x0: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    make: Callable[[np.ndarray], Any]
    certified: Callable[[Any], bool] = lambda design: True
    refused: Callable[[Any], str | None] = lambda design: None  # why else a candidate may not replace it
    # check both for every candidate within the bounds, inside the search (which then steers by
    # them), not only for the quietest few at the end: where few candidates pass them
    screen: bool = False


def _box(x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = x0 - SPAN, x0 + SPAN
    lo[-1], hi[-1] = max(lo[-1], LOG_ACCEL[0]), min(hi[-1], LOG_ACCEL[1])  # the filter's noise: its own range
    return lo, hi


def lqr_loop(plant: Plant, gains: LqrGains | LqrChainGains, certified_in: Scenario | None = None,
             input_limit: tuple[float, ...] | None = None) -> Loop:
    """The LQR's (a chain's: its last stage's) closed loop by its characteristic polynomial
    (log of each coefficient) and the filter's noise. A chain's last stage must keep its
    certified set, as a law's does (``certified_in``: the scenario it was certified in)."""
    lin = linearise(plant)
    chain = gains if isinstance(gains, LqrChainGains) else None
    coeffs = np.real(np.poly(np.linalg.eigvals(lin.A - lin.B @ np.asarray(gains.K))))[1:][::-1]
    x0 = np.concatenate([np.log(np.maximum(coeffs, 1e-9)), [math.log(gains.accel_noise)]])

    def make(x: np.ndarray) -> LqrGains | LqrChainGains | None:
        K = ackermann(lin.A, lin.B, np.exp(x[:-1]))
        if not np.all(np.isfinite(K)) or np.max(np.linalg.eigvals(lin.A - lin.B @ K).real) >= 0:
            return None
        K = tuple(tuple(float(v) for v in row) for row in K)
        accel = snap_accel(math.exp(x[-1]))
        if chain is None:
            return replace(gains, K=K, accel_noise=accel)
        last = chain.stages[-1]
        return replace(chain, stages=(*chain.stages[:-1], replace(last, gains=replace(last.gains, K=K))),
                       accel_noise=accel)

    def certified(design) -> bool:
        if chain is None:
            return True
        return stage_holds(plant, "lqr", design, certified_in, input_limit)

    return Loop("lqr", x0, *_box(x0), make, certified)


def stage_holds(plant: Plant, kind: str, design: ChainGains | LqrChainGains, certified_in: Scenario,
                input_limit: tuple[float, ...] | None) -> bool:
    """Whether a chain's last stage alone brings every sample of its set ``{V <= rho}`` to the
    equilibrium, as the certificate judges it: with encoders, within twice the stage's own
    quantisation floor where that is wider than the fixed tolerance (a quiet loop's limit
    cycle in x, 6 mm, is more than half of 0.01 m: held to the fixed tolerance it failed from
    every sample of any level)."""
    from .chain import lqr_chain_of

    kernel = load_kernel(plant, kind=kind)
    last = design.stages[-1]
    P = np.asarray(last.P)
    alone = (lqr_chain_of([(last.gains, math.inf, P)]) if kind == "lqr" else
             chain_of(kernel, [(last.gains, math.inf, P)]))
    buf = kernel.new_buffer(alone, input_limit=input_limit)
    sc, _ = judged_scenario(kernel, buf, scenario_for(plant, certified_in, design.accel_noise))
    return certify_level(kernel, buf, P, sc, rho_hi=last.rho, iters=0).rho >= last.rho


def coupled_error_gains(err: np.ndarray) -> tuple[float, float, float] | None:
    """(c1, c2, gamma) putting the (z1, z2) poles (lambda = 0) on the stable pair ``err``:
    s^2 + (c1 + c2) s + gamma + c1 c2. The book's gamma = 1 where it can; else c1 = c2 for a
    complex pair (gamma its imaginary part squared), or gamma half the product for a real one."""
    s, prod = float(-np.sum(err).real), float(np.prod(err).real)
    if not (s > 0 and prod > 0):
        return None
    disc = s * s - 4.0 * (prod - 1.0)
    if prod > 1.0 and disc >= 0 and s > math.sqrt(disc):
        return 0.5 * (s - math.sqrt(disc)), 0.5 * (s + math.sqrt(disc)), 1.0
    if s * s < 4.0 * prod:
        return 0.5 * s, 0.5 * s, prod - 0.25 * s * s
    d = math.sqrt(s * s - 2.0 * prod)  # c1 c2 = prod / 2: real and positive
    return 0.5 * (s - d), 0.5 * (s + d), 0.5 * prod


def law_with_poles(family: LawFamily, template: Gains, poles: np.ndarray) -> Gains | None:
    """The law (lambda = 0, ``template``'s saturations) whose linearised closed loop has the
    four ``poles``: the slowest conjugate-closed pair on the zero dynamics, the other on
    (z1, z2) with the coupling gamma free (:func:`coupled_error_gains`). None if none."""
    p = np.sort_complex(np.asarray(poles, dtype=complex))
    best = None
    for a in range(4):
        for b in range(a + 1, 4):
            zd = p[[a, b]]
            err = p[[i for i in range(4) if i not in (a, b)]]
            if abs(np.sum(zd).imag) > 1e-9 or abs(np.sum(err).imag) > 1e-9:
                continue
            gains = coupled_error_gains(err)
            key = float(np.max(np.abs(zd)))
            if gains is not None and (best is None or key < best[0]):
                best = (key, zd, gains)
    if best is None:
        return None
    _, zd, (c1, c2, gamma) = best
    K = family._gains_K(np.log(np.maximum(np.real(np.poly(zd))[1:][::-1], 1e-12)))
    if K is None:
        return None
    return replace(template, K1=((float(K[0][0, 0]),),), K2=((float(K[1][0, 0]),),), c1=float(c1), c2=float(c2),
                   lam=0.0, gamma=float(gamma))


def law_at(family: LawFamily, template: Gains, log_coeffs: np.ndarray) -> Gains | None:
    """The law (``template``'s form, :func:`law_with_poles`) whose linearised closed loop has
    the characteristic polynomial s^n + ... with these log coefficients (lowest first); None
    if that loop is unstable or no such law exists."""
    poles = np.roots(np.concatenate([[1.0], np.exp(log_coeffs)[::-1]]))
    if np.max(poles.real) >= 0:
        return None
    return law_with_poles(family, template, poles)


def law_loop(plant: Plant, gains: Gains | ChainGains, certified_in: Scenario,
             input_limit: tuple[float, ...] | None, *, saturated: bool = True) -> Loop | None:
    """The law's (a chain's: its last stage's) linearised closed loop by its characteristic
    polynomial, as the LQR's, and the filter's noise: any four stable poles, placed by the
    law's own gains (the zero dynamics by K1, K2; the (z1, z2) pair by c1, c2 and the
    coupling gamma); its saturations stay (``saturated=False``: the same law without them,
    the book's linear output). A chain's stage must keep its certified set
    (``certified_in``: the scenario it was certified in). None for a law with integral
    action (lambda > 0: a fifth pole)."""
    kernel = load_kernel(plant)
    chain = gains if isinstance(gains, ChainGains) else None
    law = chain.stages[-1].gains if chain else gains
    if law.lam != 0.0:
        return None
    if not saturated:
        law = replace(law, sat=(), hsat=())
    family = LawFamily(plant, law, digital=False, poles=True)
    coeffs = np.real(np.poly(closed_loop_eigs(plant, law)))[1:][::-1]
    x0 = np.concatenate([np.log(np.maximum(coeffs, 1e-9)), [math.log(gains.accel_noise)]])

    def make(x: np.ndarray) -> Gains | ChainGains | None:
        g = law_at(family, law, x[:-1])
        if g is None:
            return None
        accel = snap_accel(math.exp(x[-1]))
        if chain is None:
            return replace(g, accel_noise=accel)
        stages = [(s.gains, s.rho, np.asarray(s.P)) for s in chain.stages]
        stages[-1] = (g, stages[-1][1], stages[-1][2])
        return replace(chain_of(kernel, stages, hysteresis=chain.hysteresis, source=chain.source),
                       accel_noise=accel)

    def certified(design) -> bool:
        return chain is None or stage_holds(plant, "backstepping", design, certified_in, input_limit)

    return Loop("backstepping", x0, *_box(x0), make, certified)


def _seconds(value: float | None) -> str:
    return "the constraint's" if value is None else f"{value:.3g} s"


def bounds_of(before: dict[str, Any], settle_max: float | None, con: Constraints,
              offset_key: str) -> dict[str, float]:
    """The polish's bounds on a design's figures: settling within ``settle_max`` (else the
    objective's constraint), the objective's other constraints, each widened to the design's
    own figure where the design already exceeds it (a chain kept for its reach may settle
    slower than the region search's constraint: the polish asks it to be quieter, not to
    become another design)."""
    out: dict[str, float] = {}
    for key, limit, own in (("settle_s", settle_max if settle_max is not None else con.settle_s, before["settle_s"]),
                            ("rms_input", con.rms_input, before["rms_input_at_rest"]),
                            ("final_offset", con.final_offset, before[offset_key]),
                            ("slowest_pole", con.slowest_pole, before["slowest_pole"])):
        if limit is not None:
            out[key] = max(limit, own) if own is not None and math.isfinite(own) else limit
    return out


def figure_keys(plant: Plant) -> dict[str, str]:
    """The performance figure each bound of the polish limits (:func:`bounds_of`: ``final_offset``
    is where the actuated coordinate is centred at 10 s about the book's condition, the median over
    the probes; with encoders its position at one instant is a sample of the limit cycle, which a
    1e-6 change of a gain moves by a millimetre; and ``wander_at_rest``: how far it wanders in the
    limit cycle at rest)."""
    q = plant.q_names[plant.actuated_index[0]]
    return {"settle_s": "settle_s", "rms_input": "rms_input_at_rest", "final_offset": f"{q}_centre_at_10_s",
            "slowest_pole": "slowest_pole", "wander_at_rest": f"{q}_wander_at_rest"}


def _violations(perf: dict[str, Any], bounds: dict[str, float], keys: dict[str, str]) -> dict[str, float]:
    """How far figures are outside ``bounds`` (relative; empty: within all)."""
    out: dict[str, float] = {}
    for key, limit in bounds.items():
        value = perf.get(keys[key])
        if value is None or not math.isfinite(value):
            out[key] = 10.0
        elif value > limit:
            out[key] = min((value - limit) / max(abs(limit), 1e-12), 10.0)
    return out


def _accepted(plant: Plant, loop: Loop, design, cand, scored: Scenario, input_limit: tuple[float, ...] | None,
              grid: Grid2D | None, share_before: list[float]) -> tuple[bool, str, float | None]:
    """Whether ``cand`` (within the bounds, quieter) may replace ``design``: a chain's stage
    still holds the set the front hands it, and the 2-D region is no smaller. ``share_before``
    holds ``design``'s region share once measured (filled here: measured once per polish).
    (accepted, why not, the candidate's share)."""
    if not loop.certified(cand):
        return False, "the quieter stages do not hold the set the front hands them", None
    why = loop.refused(cand)
    if why:
        return False, why, None
    if grid is None:
        return True, "", None
    share = region_share(plant, loop.kind, cand, scored, input_limit, grid)
    if not share_before:
        share_before.append(region_share(plant, loop.kind, design, scored, input_limit, grid))
    if share < share_before[0]:
        return False, "the quieter designs recover less of the 2-D grid", share
    return True, "", share


def try_loop(plant: Plant, loop: Loop, design, x: np.ndarray, scored: Scenario,
             input_limit: tuple[float, ...] | None, grid: Grid2D | None, *, bounds: dict[str, float],
             rms_to_beat: float) -> tuple[Any | None, dict[str, Any]]:
    """``design`` moved to the loop coordinates ``x`` (the loop another design ends with: the
    coordinates are the same for the law and the LQR), judged as the polish judges its own
    candidates: within ``bounds``, quieter than ``rms_to_beat``, a chain's set held, the
    2-D region no smaller than ``design``'s. (the design there or None, what was found)."""
    cand = loop.make(x)
    if cand is None:
        return None, {"why": "no design of this kind has that loop"}
    perf = judged_figures(plant, loop.kind, cand, scored, input_limit)
    found: dict[str, Any] = {"rms_input_at_rest": perf["rms_input_at_rest"], "settle_s": perf["settle_s"]}
    viol = _violations(perf, bounds, figure_keys(plant))
    if viol:
        return None, {**found, "why": f"outside the bounds: {', '.join(sorted(viol))}"}
    if not perf["rms_input_at_rest"] < rms_to_beat:
        return None, {**found, "why": "not quieter"}
    share_before: list[float] = []
    ok, why, share = _accepted(plant, loop, design, cand, scored, input_limit, grid, share_before)
    if share is not None:
        found["region_share"] = {"before": share_before[0], "after": share}
    return (cand, found) if ok else (None, {**found, "why": why})


def polish(plant: Plant, loop: Loop, design, scored: Scenario, input_limit: tuple[float, ...] | None,
           grid: Grid2D | None, *, constraints: Constraints, settle_max: float | None = None,
           budget: int = 96, seed: int = 0, label: str = "", before: dict[str, Any] | None = None,
           extra_bounds: dict[str, float] | None = None,
           progress: Progress | None = None) -> tuple[Any, dict[str, Any]]:
    """``design`` searched along ``loop`` for the lowest RMS input at rest in ``scored``
    (module docstring): the quieter design, or ``design`` itself; and what was found.
    ``settle_max``: the settling bound (default: the design's own); ``before``: the design's
    own figures in ``scored`` (:func:`judged_figures`), when the caller has them already;
    ``extra_bounds``: more bounds, by the names of :func:`figure_keys`.
    The search runs in the loop's box, from a first population around the loop's point."""
    t0 = time.perf_counter()
    kind = loop.kind
    keys = figure_keys(plant)
    before = before or judged_figures(plant, kind, design, scored, input_limit)
    settle_max = before["settle_s"] if settle_max is None else settle_max
    bounds = {**bounds_of(before, settle_max, constraints, keys["final_offset"]), **(extra_bounds or {})}
    lo, hi = loop.lo, loop.hi
    feasible: list[tuple[float, int, Any, dict]] = []
    outside: dict[str, int] = {}  # how many candidates each bound (or the screen) turned away
    count = [0]
    pop = max(6, min(4 * len(loop.x0), budget // 4))
    generations = max(1, budget // pop - 1)
    total = pop * (generations + 1)
    phase = f"polish ({label or kind}, at rest)"

    def value(x: np.ndarray) -> float:
        count[0] += 1
        cand = loop.make(x)
        v = 11.0
        if cand is not None:
            perf = judged_figures(plant, kind, cand, scored, input_limit)
            viol = _violations(perf, bounds, keys)
            v = perf["rms_input_at_rest"] + sum(min(e, 10.0) for e in viol.values())
            for key in viol:
                outside[key] = outside.get(key, 0) + 1
            if not viol and loop.screen and (not loop.certified(cand) or loop.refused(cand)):
                v += 1.0
                outside["screen"] = outside.get("screen", 0) + 1
            elif not viol:
                feasible.append((v, count[0], cand, perf))
        if progress:
            best = min(feasible, key=lambda f: f[0])[3]["rms_input_at_rest"] if feasible else None
            progress(phase, min(count[0], total), total,
                     f"RMS at rest {best:.4g} (was {before['rms_input_at_rest']:.4g})" if best is not None
                     else "none within the bounds yet")
        return v

    # a polish is local: the first population is a Latin hypercube close around the loop's
    # point (a sixteenth of the box either side), the point itself its first member
    centre = np.clip(loop.x0, lo, hi)
    rng = np.random.default_rng(seed)
    init = np.empty((pop, len(lo)))
    for j in range(len(lo)):
        u = (rng.permutation(pop) + rng.uniform(size=pop)) / pop
        init[:, j] = np.clip(centre[j] + (2.0 * u - 1.0) * (hi[j] - lo[j]) / 16.0, lo[j], hi[j])
    init[0] = centre
    scipy.optimize.differential_evolution(value, list(zip(lo, hi)), init=init, rng=seed,
                                          maxiter=generations, tol=0.0, atol=0.0, mutation=(0.5, 1.0),
                                          recombination=0.7, polish=False, updating="deferred")
    note: dict[str, Any] = {
        "method": "differential evolution over the loop at rest and the filter's noise for the lowest RMS input "
                  f"at rest, settling within {_seconds(settle_max)} and the constraints, the 2-D region no smaller"
                  + (", the last stage's certified set held" if isinstance(design, ChainGains) else ""),
        "evaluations": count[0],
        "before": {"rms_input_at_rest": before["rms_input_at_rest"], "settle_s": before["settle_s"]},
        "settle_max": settle_max,
        "bounds": bounds,
        "outside": outside,
    }
    chosen, why = None, "no design within the bounds was quieter"
    share_before: list[float] = []  # measured once, and only if a quieter design is there to compare
    quieter = sorted((f for f in feasible if f[3]["rms_input_at_rest"] < before["rms_input_at_rest"]),
                     key=lambda f: (f[0], f[1]))
    for _, _, cand, perf in quieter[:ACCEPT_TRIES]:
        ok, why, share = _accepted(plant, loop, design, cand, scored, input_limit, grid, share_before)
        if not ok:
            continue
        chosen = cand
        note["after"] = {"rms_input_at_rest": perf["rms_input_at_rest"], "settle_s": perf["settle_s"],
                         "accel_noise": cand.accel_noise}
        if share is not None:
            note["region_share"] = {"before": share_before[0], "after": share}
        break
    note.update(kept=chosen is not None, seconds=round(time.perf_counter() - t0, 1))
    if chosen is None:
        note["why"] = why
    return (chosen if chosen is not None else design), note
