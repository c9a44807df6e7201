"""The certificate of a controller: what is known about how far it works, and how far
anything could.

Collected for ``rtctl tune`` (written into the controller file and printed with
``--json``) and for ``rtctl report``. Keys promised to users: ``plant``,
``controllable``, ``brockett_ok``, ``zero_dynamics_eigs``, ``closed_loop_eigs``,
``psi_margin``, ``roa_estimate``, ``gains``; with a limit (:mod:`rtctl.design.limit`)
also ``limit`` and ``regions_2d`` (per scenario: the share of the 2-D grid the
controller recovers, the physical limit's share on the same grid and their ratio), and
``performance`` (settling, RMS input at rest, slowest pole, offset, peak, swing).
Eigenvalues are ``[re, im]`` pairs. ``quantisation_floor`` gives, per scenario with
encoders, the residual motion of each state at rest (None: the controller fails even
there); those scenarios' tolerances are widened to twice it when it is within the caps
(``rtctl.sim.region.judged_scenario``).

Every region figure is a closed-loop simulation in the scenario named beside it (the
search's coarse, faster runs are never reported): the walk along a direction runs every
scale, the 2-D grid every point, at the scenario's plant integration rate.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from plants.base import Plant

from ..controller.gains import ChainGains, LqrChainGains
from ..controller.kernel import load_kernel
from ..controller.linear import linearise, zero_dynamics_eigs
from ..controller.structure import StructureReport, analyse_structure
from ..sim.diagnosis import diagnose
from ..sim.region import (FLOOR_COUNTS, Scenario, judged_scenario, psi_margin, scenario_for, spec_of)
from ..sim.rollout import (COL_FINAL, COL_OUTCOME, COL_PEAK, COL_RMS_REST, COL_SETTLE, COL_SWING, OUTCOME_CONVERGED,
                       OUTCOME_NAMES, batch_bisect, batch_runs, rollout_batch)
from .evaluate import book_direction
from .families import closed_loop_eigs

# Where the region is probed: multiples of the book's initial condition (fine near 0,
# where the book's conditions are far too large), and the first unactuated coordinate alone.
BOOK_SCALES = np.round(np.concatenate([[0.005, 0.01, 0.02, 0.03, 0.05, 0.07], np.arange(0.1, 5.0001, 0.05)]), 4)
AXIS_VALUES = np.round(np.arange(0.01, 1.5001, 0.01), 4)
REFINE_ITERS = 7   # bisection steps between the walk's last success and first failure (0.01 / 128)


@dataclass(frozen=True)
class Grid2D:
    """The 2-D grid of initial (q_index, q_index_dot), other states 0."""

    index: int
    q_values: np.ndarray
    p_values: np.ndarray

    def states(self, n: int) -> np.ndarray:
        qq, pp = np.meshgrid(self.q_values, self.p_values, indexing="ij")
        X = np.zeros((qq.size, 2 * n))
        X[:, self.index] = qq.ravel()
        X[:, n + self.index] = pp.ravel()
        return X

    def describe(self, plant: Plant) -> str:
        q = plant.q_names[self.index]
        return (f"{q}0 in [{self.q_values[0]:g}, {self.q_values[-1]:g}] x {q}_dot0 in [{self.p_values[0]:g}, "
                f"{self.p_values[-1]:g}], {len(self.q_values)} x {len(self.p_values)}, other states 0")


def default_grid(plant: Plant, points: int = 25) -> Grid2D | None:
    """The report's 2-D grid for the rig's plants (those with state limits): +-0.3 rad x +-1.5 rad/s."""
    if not plant.state_limits:
        return None
    return Grid2D(plant.unactuated_index[0], np.linspace(-0.3, 0.3, points), np.linspace(-1.5, 1.5, points))


def default_box(plant: Plant) -> np.ndarray:
    """Operating box for the psi search: +-pi/2 rad or +-0.5 m, +-3 per second."""
    q = [0.5 if plant.state_units.get(n) == "m" else np.pi / 2 for n in plant.q_names]
    return np.array(q + [3.0] * plant.n)


def _pairs(eigs: np.ndarray) -> list[list[float]]:
    return [[float(z.real), float(z.imag)] for z in np.sort_complex(np.asarray(eigs, dtype=complex))]


def _walk(kernel, buf, direction: np.ndarray, scenario: Scenario, scales: np.ndarray, refine: bool,
          params: np.ndarray | None = None):
    """Every scale run (in parallel); the largest with every smaller one converged, refined by
    bisection towards the first failure; (scale, settle_s, failure name, failure scale).
    ``params``: the simulated plant's parameters (default: the controller's model's)."""
    out = batch_runs(kernel, buf, np.outer(scales, direction), spec_of(scenario), params=params)[0]
    ok = out[:, COL_OUTCOME] == OUTCOME_CONVERGED
    if ok.all():
        return float(scales[-1]), float(out[-1, COL_SETTLE] / scenario.rate_hz), None, None
    first = int(np.argmin(ok))
    failure = OUTCOME_NAMES[int(out[first, COL_OUTCOME])]
    if first == 0:
        return 0.0, None, failure, float(scales[0])
    scale, settle = float(scales[first - 1]), float(out[first - 1, COL_SETTLE] / scenario.rate_hz)
    if refine:
        r = batch_bisect(kernel, buf, (direction,), spec_of(scenario), lo=scale, hi=float(scales[first]),
                         iters=REFINE_ITERS, params=params)[0, 0]
        if r[0] >= scale and r[1] >= 0:
            scale, settle = float(r[0]), float(r[1])
    return scale, settle, failure, float(scales[first])


def largest_along_axis(kernel, buf, plant: Plant, scenario: Scenario, params: np.ndarray | None = None) -> float:
    """The largest initial value of the first unactuated coordinate alone recovered (every
    smaller one too, refined by bisection): the certificate's ``largest_<q>0``."""
    axis = np.zeros(2 * plant.n)
    axis[plant.unactuated_index[0]] = 1.0
    return _walk(kernel, buf, axis, scenario, AXIS_VALUES, refine=True, params=params)[0]


def roa_estimate(plant: Plant, kind: str, gains, scenarios: list[Scenario],
                 input_limit: tuple[float, ...] | None) -> dict[str, Any]:
    """Largest recovered multiple of the book's initial condition, and the largest initial
    value of the first unactuated coordinate alone (refined by bisection), per scenario."""
    kernel = load_kernel(plant, kind=kind)
    buf = kernel.new_buffer(gains, input_limit=input_limit)
    book = book_direction(plant)
    axis = np.zeros(2 * plant.n)
    i1 = plant.unactuated_index[0]
    axis[i1] = 1.0
    q = plant.q_names[i1]
    out: dict[str, Any] = {"book_initial_condition": dict(zip(plant.state_names, map(float, book))), "axis": q}
    for sc in scenarios:
        scale, settle, failure, fscale = _walk(kernel, buf, book, sc, BOOK_SCALES, refine=False)
        a_scale, a_settle, a_failure, _ = _walk(kernel, buf, axis, sc, AXIS_VALUES, refine=True)
        why = None if failure is None else diagnose(kernel, buf, fscale * book, sc, failure)
        out[sc.name] = {"book_ic_scale": scale, "settle_s_at_scale": settle,
                        "beyond_fails_by": failure, "beyond_scale": fscale, "why": why,
                        f"largest_{q}0": a_scale, "settle_s_at_largest": a_settle,
                        f"beyond_{q}0_fails_by": a_failure, "scenario": sc.describe()}
    return out


def what_it_achieves(plant: Plant, kind: str, gains, scenario: Scenario,
                     input_limit: tuple[float, ...] | None) -> dict[str, Any]:
    """From the book's initial condition: the outcome and, per state, where it ends up."""
    from ..sim.rollout import simulate

    kernel = load_kernel(plant, kind=kind)
    buf = kernel.new_buffer(gains, input_limit=input_limit)
    x0 = book_direction(plant)
    outcome = rollout_batch(kernel, buf, x0[None, :], duration_s=scenario.duration_s, rate_hz=scenario.rate_hz,
                            internal_hz=scenario.internal_hz, delay_steps=scenario.delay_steps,
                            state_bound=scenario.state_bound, tol=scenario.tol, estimator=scenario.estimator,
                            estimator_start=scenario.estimator_start)[0]
    res = simulate(kernel, buf, x0, duration_s=scenario.duration_s, rate_hz=scenario.rate_hz,
                   internal_hz=scenario.internal_hz, delay_steps=scenario.delay_steps, estimator=scenario.estimator,
                   estimator_start=scenario.estimator_start)
    final = res.states[-1]
    return {
        "converged": bool(outcome[0] == OUTCOME_CONVERGED),
        "settle_s": float(outcome[1]) if outcome[0] == OUTCOME_CONVERGED else None,
        "peak_input": float(outcome[2]),
        "stopped_at_s": float(res.t[-1]) if res.t[-1] < scenario.duration_s - 1e-9 else None,
        "states": {name: {"final": float(v), "within_tolerance": bool(abs(v) <= tol)}
                   for name, v, tol in zip(plant.state_names, final, scenario.tol)},
    }


REST_STARTS = 32   # where the RMS input at rest is measured from (random, within FLOOR_COUNTS counts)
REST_S = 60.0      # and for how long (the RMS is over the second half): the limit cycle takes that long
# to settle. The cart-pole's LQR peer (mean over the 32 starts): 0.0710 N over 7.5-15 s, 0.0731 over
# 15-30 s, 0.0738 over 30-60 s, 0.0737 over 60-120 s; its cart's wander 5.8, 4.8, 4.0, 3.8 mm. The
# law's chain of 2 (before its rest stage) is there sooner: 0.0748 N and 5.4, 6.0, 5.9, 5.9 mm.


def rest_starts(plant: Plant, scenario: Scenario, count: int = REST_STARTS, seed: int = 0) -> np.ndarray:
    """Where the RMS input at rest is measured from: ``count`` states with every position
    within FLOOR_COUNTS counts of the equilibrium (uniform, the same every time), at rest
    (one start, the equilibrium, for exact states).

    With encoders the input at rest is a quantisation limit cycle, and which one a run
    falls into depends on where it starts and for how long it runs. Measured over 5 s, the
    cart-pole's figure moved by 5-7% from one start to another. From the one start this
    used to use (3 counts off in every position) the shipped law and its LQR peer differed
    by 0.4%, while over many starts the law was 13% above the peer. The mean over these
    starts, over the last 30 s of REST_S each, moves by 0.3-0.8% when a gain moves by 1e-6 to
    1e-4 (which limit cycle each run falls into); the median wander by 0.1-1 mm. ``seed`` 0 is
    the certificate's set; others are other sets of as many starts (:func:`rest_spread`)."""
    n = plant.n
    if scenario.estimator is None:
        return np.zeros((1, 2 * n))
    res = np.asarray(scenario.estimator.resolution, dtype=float)
    rng = np.random.default_rng(seed)
    x = np.zeros((count, 2 * n))
    x[:, :n] = rng.uniform(-FLOOR_COUNTS, FLOOR_COUNTS, size=(count, n)) * res
    return x


PROBE_SCALES = (0.8, 0.9, 1.0, 1.1, 1.2)   # the probes about the book's condition: its multiples,
PROBE_RATES = (-0.1, 0.0, 0.1)             # with the unactuated coordinate's rate nudged by these
PROBES = len(PROBE_SCALES) * len(PROBE_RATES)
CENTRE_SPAN = 4.0 / 3.0   # the centre at t is the mean over the second half of a run of this times t


def probes_about(plant: Plant, x0: np.ndarray) -> np.ndarray:
    """States about ``x0``: each multiple in PROBE_SCALES with each nudge in PROBE_RATES added
    to the first unactuated coordinate's rate (rad/s or m/s)."""
    i1 = plant.n + plant.unactuated_index[0]
    out = []
    for s in PROBE_SCALES:
        for w in PROBE_RATES:
            x = s * np.asarray(x0, dtype=float)
            x[i1] += w
            out.append(x)
    return np.array(out)


def _at_rest(kernel, buf: np.ndarray, plant: Plant, scenario: Scenario, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """From each of :func:`rest_starts` (set ``seed``): the RMS input over the second half of
    REST_S, and how far the actuated coordinate wanders in the limit cycle there (the largest
    |q| over the second half): a quieter loop may hold the cart less tightly."""
    rest = batch_runs(kernel, buf, rest_starts(plant, scenario, seed=seed),
                      spec_of(scenario, duration_s=max(REST_S, scenario.duration_s)))[0]
    return rest[:, COL_RMS_REST], rest[:, COL_FINAL + 2 * plant.n + plant.actuated_index[0]]


def rest_spread(plant: Plant, kind: str, gains, scenario: Scenario, input_limit: tuple[float, ...] | None,
                sets: int) -> dict[str, list[float]]:
    """The certificate's figures at rest (the mean RMS input, the median wander of the actuated
    coordinate) over ``sets`` sets of REST_STARTS starts each (set 0 is the certificate's): how
    much another set of random starts moves them."""
    kernel = load_kernel(plant, kind=kind)
    buf = kernel.new_buffer(gains, input_limit=input_limit)
    scenario = scenario_for(plant, scenario, getattr(gains, "accel_noise", None))
    key = f"{plant.q_names[plant.actuated_index[0]]}_wander_at_rest"
    out: dict[str, list[float]] = {"rms_input_at_rest": [], key: []}
    for seed in range(sets):
        rms, wander = _at_rest(kernel, buf, plant, scenario, seed)
        out["rms_input_at_rest"].append(float(np.mean(rms)))
        out[key].append(float(np.median(wander)))
    return out


def performance(plant: Plant, kind: str, gains, scenario: Scenario, input_limit: tuple[float, ...] | None,
                probe: np.ndarray | None = None, probe_s: float = 10.0, swing_tol: float = 0.01) -> dict[str, Any]:
    """From the probe (the book's condition) in the scenario: settling, peak input, the actuated
    coordinate's offset at ``probe_s`` (and its median over :func:`probes_about` the probe), where
    it is centred at ``probe_s`` (|its mean over 2/3 to 4/3 of probe_s|: the median and range over
    the probes about it; with encoders the offset at one instant is a sample of the limit cycle),
    the swing's settling within ``swing_tol``; at rest
    (the scenario's estimator, from each of :func:`rest_starts`): the RMS input about its
    equilibrium value over the second half, its mean (and range) over the starts, and how far
    the actuated coordinate wanders there (the largest |q| over the second half, the median
    and range over the starts); the slowest pole of the linearised closed loop."""
    kernel = load_kernel(plant, kind=kind)
    buf = kernel.new_buffer(gains, input_limit=input_limit)
    x0 = book_direction(plant) if probe is None else np.asarray(probe, dtype=float)
    i1, ia = plant.unactuated_index[0], plant.actuated_index[0]
    row = batch_runs(kernel, buf, x0[None, :], spec_of(scenario, duration_s=max(probe_s, scenario.duration_s),
                                                     swing_index=i1, swing_tol=swing_tol))[0, 0]
    # with encoders the offset at one instant is a sample of the limit cycle; about the probe
    # (its scale and the unactuated rate nudged) the median is the cart's offset a user sees
    near = batch_runs(kernel, buf, probes_about(plant, x0), spec_of(scenario, duration_s=probe_s))[0]
    short = near[PROBE_SCALES.index(1.0) * len(PROBE_RATES) + PROBE_RATES.index(0.0)]  # the probe itself
    # where that limit cycle is centred at probe_s: the mean over a window centred on it, 2/3 to 4/3
    # of probe_s (the second half of a run of 4/3 probe_s; for a decaying offset, no less than the
    # offset at probe_s). A sample at one instant moves by a millimetre when a gain moves by 1e-6
    # (which point of the cycle it catches); the centre is what a slow pole leaves off
    centred = batch_runs(kernel, buf, probes_about(plant, x0),
                         spec_of(scenario, duration_s=CENTRE_SPAN * probe_s))[0]
    centre = np.abs(centred[:, COL_FINAL + 4 * plant.n + ia])
    conv = row[COL_OUTCOME] == OUTCOME_CONVERGED
    rest_rms, wander = _at_rest(kernel, buf, plant, scenario)
    lin = linearise(plant)
    if kind == "lqr":
        poles = np.linalg.eigvals(lin.A - lin.B @ np.asarray(gains.K))
    else:
        poles = closed_loop_eigs(plant, gains.final if isinstance(gains, ChainGains) else gains)
    return {
        "probe": dict(zip(plant.state_names, map(float, x0))),
        "converged": bool(conv),
        "settle_s": float(row[COL_SETTLE] / scenario.rate_hz) if conv else None,
        "peak_input": float(row[COL_PEAK]),
        f"{plant.q_names[i1]}_stays_below_{swing_tol:g}_after_s": float(row[COL_SWING] / scenario.rate_hz) if conv else None,
        f"{plant.q_names[ia]}_offset_at_{probe_s:g}_s": float(abs(short[COL_FINAL + ia])),
        f"{plant.q_names[ia]}_offset_at_{probe_s:g}_s_median": float(np.median(np.abs(near[:, COL_FINAL + ia]))),
        f"{plant.q_names[ia]}_centre_at_{probe_s:g}_s": float(np.median(centre)),
        f"{plant.q_names[ia]}_centre_at_{probe_s:g}_s_range": [float(np.min(centre)), float(np.max(centre))],
        "rms_input_at_rest": float(np.mean(rest_rms)),
        "rms_input_at_rest_range": [float(np.min(rest_rms)), float(np.max(rest_rms))],
        f"{plant.q_names[ia]}_wander_at_rest": float(np.median(wander)),
        f"{plant.q_names[ia]}_wander_at_rest_range": [float(np.min(wander)), float(np.max(wander))],
        "slowest_pole": float(np.max(np.real(poles))),
        "scenario": scenario.describe(),
    }


def regions_2d(plant: Plant, kind: str, gains, scenarios: list[Scenario], input_limit, grid: Grid2D,
               limit: "Any | None" = None) -> dict[str, Any]:
    """Share of the grid recovered per scenario; with the limit's grid, its share, the ratio,
    and the points the controller recovered that the limit program missed (its own run is
    the witness: the limit counts them)."""
    kernel = load_kernel(plant, kind=kind)
    buf = kernel.new_buffer(gains, input_limit=input_limit)
    X = grid.states(plant.n)
    out: dict[str, Any] = {"grid": grid.describe(plant)}
    maps: dict[str, np.ndarray] = {}
    for sc in scenarios:
        rec = batch_runs(kernel, buf, X, spec_of(sc))[0][:, COL_OUTCOME] == OUTCOME_CONVERGED
        m = rec.reshape(len(grid.q_values), len(grid.p_values))
        maps[sc.name] = m
        entry: dict[str, Any] = {"share": float(m.mean()), "scenario": sc.describe()}
        if limit is not None:
            missed = m & ~limit.feasible
            lim = limit.feasible | missed
            entry.update(limit_share=float(lim.mean()), ratio_to_limit=float(m.mean() / lim.mean()) if lim.any()
                         else None, limit_missed_points=int(missed.sum()))
        out[sc.name] = entry
    digital = next((sc for sc in scenarios if sc.estimator is not None), None)
    if digital is not None:
        # the same estimator started on the true velocity: the catch, where the loop adopts a
        # difference that tracked the motion (the region is otherwise what a push meets)
        from dataclasses import replace

        warm = replace(digital, estimator_start="warm")
        rec = batch_runs(kernel, buf, X, spec_of(warm))[0][:, COL_OUTCOME] == OUTCOME_CONVERGED
        m = rec.reshape(len(grid.q_values), len(grid.p_values))
        entry = {"share": float(m.mean()), "scenario": warm.describe()}
        if limit is not None:
            lim = limit.feasible | (m & ~limit.feasible)
            entry.update(limit_share=float(lim.mean()), ratio_to_limit=float(m.mean() / lim.mean()) if lim.any()
                         else None, limit_missed_points=int((m & ~limit.feasible).sum()))
        out["digital_catch"] = entry
    out["_maps"] = maps
    return out


def certificate(plant: Plant, kind: str, gains, scenarios: list[Scenario],
                input_limit: tuple[float, ...] | None, box: np.ndarray | None = None,
                structure: StructureReport | None = None, grid: Grid2D | None = None, limit: Any | None = None,
                limit_summary: dict | None = None, progress: Callable[[str, int, int, str], None] | None = None,
                swing_tol: float = 0.01) -> dict[str, Any]:
    """Everything known about one controller. Scenarios with an estimator are run with the
    controller's own estimator bandwidth when its file names one."""
    steps = 6
    done = [0]
    t0 = time.perf_counter()

    def tick(what: str) -> None:
        done[0] += 1
        if progress:
            progress("certificate", done[0], steps, what)

    accel = getattr(gains, "accel_noise", None)
    scenarios = [scenario_for(plant, sc, accel) for sc in scenarios]
    structure = structure or analyse_structure(plant)
    lin = linearise(plant)
    cert: dict[str, Any] = {
        "plant": plant.name,
        "controller": ("chain" if isinstance(gains, ChainGains) else
                       "lqr-chain" if isinstance(gains, LqrChainGains) else kind),
        "controllable": structure.controllable,
        "controllability_rank": structure.controllability_rank,
        "brockett_ok": structure.brockett_ok,
        "verdict": structure.verdict,
        "input_limit": list(input_limit) if input_limit else "none",  # what it was designed and certified under
        "open_loop_eigs": _pairs(np.linalg.eigvals(lin.A)),
        "gains": gains.as_dict(),
    }
    if accel is not None:
        cert["estimator"] = {"accel_noise": accel}
    if kind == "lqr":
        cert["zero_dynamics_eigs"] = []
        cert["closed_loop_eigs"] = _pairs(np.linalg.eigvals(lin.A - lin.B @ np.asarray(gains.K)))
        cert["psi_margin"] = None
    else:
        law = gains.final if isinstance(gains, ChainGains) else gains
        cert["zero_dynamics_eigs"] = _pairs(zero_dynamics_eigs(plant, np.asarray(law.K1), np.asarray(law.K2)))
        cert["closed_loop_eigs"] = _pairs(closed_loop_eigs(plant, law))
        kernel = load_kernel(plant)
        buf = kernel.new_buffer(law, input_limit=input_limit)
        box = default_box(plant) if box is None else box
        cert["psi_margin"] = {**psi_margin(kernel, buf, box), "box": dict(zip(plant.state_names, map(float, box)))}
    tick("linear analysis")
    # with encoders, each controller is judged against its own quantisation floor
    kernel = load_kernel(plant, kind=kind)
    buf = kernel.new_buffer(gains, input_limit=input_limit)
    judged, floors = [], {}
    for sc in scenarios:
        jsc, floor = judged_scenario(kernel, buf, sc)
        judged.append(jsc)
        if sc.estimator is not None:
            floors[sc.name] = None if floor is None else dict(zip(plant.state_names, map(float, floor)))
    cert["quantisation_floor"] = floors
    tick("quantisation floor")
    cert["roa_estimate"] = roa_estimate(plant, kind, gains, judged, input_limit)
    tick("regions along the book's condition and the axis")
    cert["from_book_initial_condition"] = {sc.name: what_it_achieves(plant, kind, gains, sc, input_limit)
                                           for sc in judged}
    tick("from the book's condition")
    cert["performance"] = {sc.name: performance(plant, kind, gains, sc, input_limit, swing_tol=swing_tol)
                           for sc in judged}
    tick("performance")
    if grid is not None:
        r = regions_2d(plant, kind, gains, judged, input_limit, grid, limit)
        cert["_region_maps"] = r.pop("_maps")
        cert["regions_2d"] = r
    if limit_summary is not None:
        cert["limit"] = dict(limit_summary)
        axis = cert["roa_estimate"]["axis"]
        lim_axis = limit_summary.get(f"largest_{axis}0")
        if lim_axis is not None:
            # a controller's own run is a witness: where it recovers beyond what the program
            # found, the limit is at least that (and the certificate says the program missed it)
            best = max([lim_axis] + [cert["roa_estimate"][sc.name][f"largest_{axis}0"] for sc in judged])
            if best > lim_axis:
                cert["limit"][f"largest_{axis}0_witnessed_by_the_controller"] = best
            for sc in judged:
                r = cert["roa_estimate"][sc.name]
                r[f"largest_{axis}0_to_limit"] = r[f"largest_{axis}0"] / best if best > 0 else None
        lim_book = limit_summary.get("book_ic_scale")
        if lim_book is not None:
            best = max([lim_book] + [cert["roa_estimate"][sc.name]["book_ic_scale"] for sc in judged])
            if best > lim_book:
                cert["limit"]["book_ic_scale_witnessed_by_the_controller"] = best
    tick("2-D regions")
    cert["certificate_seconds"] = round(time.perf_counter() - t0, 2)
    return cert
