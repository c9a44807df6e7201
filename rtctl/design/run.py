"""``rtctl tune PLANT``: structure checks, the physical limit, the searches (the law and its
LQR peer, one optimiser, one objective, one budget), the certificates and the controller
files, in the order a user reads them.

What is searched for, per plant (each can be overridden):

- the rig's cart-pole: the share of the 2-D grid of initial (theta, theta_dot) it
  recovers in the digital scenario (the rig's encoders, delay and Kalman filter, whose
  bandwidth is part of the design), under the rail, with settling from 0.1 rad, the RMS
  force at rest, the slowest pole and the cart's offset at 10 s as constraints;
- the crane: how soon the swing stays below 0.01 rad from 0.3 rad (digital), with the
  peak force and the cart's offset as constraints;
- the book's other plants: the largest multiple of the book's initial condition
  recovered with exact states and the book's unlimited inputs.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

import plants
from plants.base import Plant

from ..controller.gains import Gains, write_controller_file
from ..controller.structure import analyse_structure
from ..sim.region import Scenario, digital_scenario, exact_scenario, rig_accel_noise, scenario_for
from .certificate import Grid2D, certificate, default_grid
from .certificate_text import comparison, effort, spread_claims
from .choices import DEFAULT_BUDGET, OBJECTIVES, POLISH_BUDGET, REST_BUDGET  # noqa: F401 - re-exported for the tuner's callers
from .evaluate import Constraints, Objective, TuneConfig, book_direction
from .tune import TuneResult, tune, tune_lqr

SEARCH_POINTS = 9          # the search's 2-D grid (the certificate's has 25 x 25)

Progress = Callable[[str, int, int, str], None]


@dataclass(frozen=True)
class TuneRequest:
    plant: str
    input_limit: tuple[float, ...] | None = None
    box: dict[str, float] | None = None
    seed: int = 0
    budget: int = DEFAULT_BUDGET
    lqr: bool = False               # the LQR peer only
    peer: bool = True               # with the law, search the LQR peer too (same objective and budget)
    scenario: str | None = None     # what the search scores: exact or digital (None: the plant's default)
    objective: str | None = None    # region | book | axis | swing (None: the plant's default)
    duration_s: float | None = None
    out: str | None = None
    peer_out: str | None = None
    no_state_limits: bool = False   # drop the plant's state limits (the cart without its rail)
    limit: bool = True              # compute the physical limit (trajectory optimisation; cached on disk)
    max_settle_s: float | None = None
    max_rms_input: float | None = None
    max_slowest_pole: float | None = None
    max_offset: float | None = None
    max_peak_input: float | None = None
    stages: int | None = None       # a chain of this many stages (None: book objectives add stages in
    chain_target: float = 1.0       # front, up to 4, while the chain falls short of this multiple)
    reach: bool = False             # region objective: laws designed for reach put in front of the law
    certify: tuple[str, ...] = ()   # no search: certify these files (the law's, then its LQR peer's)
    polish: bool = False            # then search each design's loop at rest for the lowest RMS input there
    polish_budget: int = POLISH_BUDGET  # candidates each polish evaluates (the law's and the peer's: the same)
    rest_stage: bool = False        # then search a quieter stage behind the law's chain, for rest
    rest_budget: int = REST_BUDGET  # candidates that search evaluates
    robust: bool = False            # score both searches on the worst of the model and the box's worst corners
    robust_box: str = ""            # the box (rtctl.design.robust.parse_parameter_box; "": the default)
    robust_corners: int = 4         # how many corners (those where the peer's start scores worst)
    robust_samples: int = 8         # the robust certificate's samples inside the box, besides its corners
    command: str = ""               # the command line asked for (the certificate's commands list)
    spread: int = 0                 # the figures at rest over this many sets of starts (0: the certificate's one)
    dask: str | None = None         # a Dask scheduler's address: the searches' populations run on its workers


@dataclass
class Plan:
    plant: Plant
    input_limit: tuple[float, ...] | None
    objective: Objective
    scenarios: list[Scenario]
    grid: Grid2D | None
    state_bound: np.ndarray


def _default_objective(plant: Plant) -> tuple[str, str]:
    if plant.name == "crane":
        return "swing", "digital"
    if plant.state_limits:
        return "region", "digital"
    return "book", "exact"


def _default_constraints(plant: Plant, kind: str) -> Constraints:
    if kind == "region":
        return Constraints(settle_s=2.5, rms_input=0.25, slowest_pole=-0.5, final_offset=1e-3)
    if kind == "swing":
        return Constraints(peak_input=4.0, final_offset=1e-4, slowest_pole=-0.5)
    return Constraints()


def make_plan(request: TuneRequest) -> Plan:
    plant = plants.get(request.plant)
    limit = request.input_limit or plant.input_limit
    kind, scen = _default_objective(plant)
    kind = request.objective or kind
    scen = request.scenario or scen
    if kind not in OBJECTIVES:
        raise ValueError(f"objective must be one of {', '.join(OBJECTIVES)}, not {kind!r}")
    exact = exact_scenario(plant, request.duration_s)
    digital = digital_scenario(plant, request.duration_s)
    if request.no_state_limits:
        from .limit import angle_window

        bound = exact.state_bound.copy()
        for i, name in enumerate(plant.q_names):
            if name in plant.state_limits:
                bound[i] = 1e3
        window = angle_window(plant)
        for i in plant.unactuated_index:
            if plant.state_units.get(plant.q_names[i], "rad") == "rad" and math.isfinite(window):
                bound[i] = window
        exact, digital = replace(exact, state_bound=bound), replace(digital, state_bound=bound)
    scored = digital if scen == "digital" else exact
    # the search's runs are shorter than the certificate's; the book's condition's are never
    # shorter than the plant's own span (the TORA needs 30 s)
    search_s = {"region": 6.0, "book": max(10.0, plant.book_duration_s)}.get(kind, 10.0)
    search_sc = replace(scored, duration_s=min(scored.duration_s, search_s))
    base = _default_constraints(plant, kind)
    over = {k: v for k, v in (("settle_s", request.max_settle_s), ("rms_input", request.max_rms_input),
                              ("slowest_pole", request.max_slowest_pole), ("final_offset", request.max_offset),
                              ("peak_input", request.max_peak_input)) if v is not None}
    constraints = replace(base, **over)
    grid = None if request.no_state_limits else default_grid(plant)
    i1 = plant.unactuated_index[0]
    probe = book_direction(plant)
    if kind == "region":
        g = grid or Grid2D(i1, np.linspace(-0.3, 0.3, 25), np.linspace(-1.5, 1.5, 25))
        objective = Objective(kind="region", scenario=search_sc, probe=probe, constraints=constraints, index=g.index,
                              q_values=np.linspace(g.q_values[0], g.q_values[-1], SEARCH_POINTS),
                              p_values=np.linspace(g.p_values[0], g.p_values[-1], SEARCH_POINTS),
                              symmetric=_is_odd(plant))
    elif kind in ("book", "axis"):
        d = probe if kind == "book" else np.eye(2 * plant.n)[i1]
        hi = 4.0 if kind == "book" else 1.2
        # unlimited inputs make stiff closed loops: the search integrates the plant as the certificate does
        objective = Objective(kind="book", scenario=search_sc, probe=probe, constraints=constraints, direction=d,
                              scale_hi=hi, internal_hz=2000.0 if limit else search_sc.internal_hz)
    else:
        objective = Objective(kind="swing", scenario=search_sc, probe=probe, constraints=constraints,
                              swing_index=i1, swing_tol=0.01)
    return Plan(plant=plant, input_limit=limit, objective=objective, scenarios=[exact, digital], grid=grid,
                state_bound=exact.state_bound)


def _is_odd(plant: Plant) -> bool:
    """Whether the dynamics are odd (x -> -x, u -> -u maps solutions to solutions) at random states."""
    from plants.numeric import compiled_plant

    from ..controller.linear import linearise

    cp = compiled_plant(plant)
    if np.any(linearise(plant).tau_eq != 0):
        return False
    rng = np.random.default_rng(0)
    for _ in range(20):
        x = rng.normal(0, 0.5, 2 * plant.n)
        u = rng.normal(0, 1.0, len(plant.input_names))
        if not np.allclose(cp.derivative(-x, -u), -cp.derivative(x, u), rtol=1e-9, atol=1e-12):
            return False
    return True


# -- the limit ------------------------------------------------------------------------------
MAX_LIMIT_INTERVALS = 400  # a long horizon (the TORA's 20 s) gets coarser intervals, not a larger program


def compute_limit(plan: Plan, progress: Progress | None = None) -> tuple[Any, dict | None]:
    """The physical limit on the plan's grid and along the first unactuated axis (and the
    book's direction), cached on disk: (LimitGrid or None, summary)."""
    from .limit import (LimitSolver, cached, cached_limit_grid, cached_point, limit_along, plant_problem,
                        plant_state_bound)

    plant = plan.plant
    bound = plant_state_bound(plant)  # the rail (unless the plan dropped it) and the angle window
    for i, name in enumerate(plant.q_names):
        if name in plant.state_limits and not plan.state_bound[i] < 1e3:
            bound[i] = math.inf
    t0 = time.perf_counter()
    dropped = any(name in plant.state_limits and not plan.state_bound[i] < 1e3 for i, name in enumerate(plant.q_names))
    # without the rail the cart may take its time (0.434 rad at 4 s, 0.457 at 6 s, 0.461 at 10 s)
    horizon = 8.0 if dropped else (4.0 if plan.input_limit else 3.0)
    horizon = max(horizon, plant.limit_horizon_s or 0.0)
    per_second = 20 if plan.input_limit else 60  # unlimited inputs make fast plans
    intervals = min(int(per_second * horizon), MAX_LIMIT_INTERVALS)
    try:
        problem = plant_problem(plant, input_limit=plan.input_limit, state_bound=bound, horizon_s=horizon,
                                intervals=intervals)
    except ValueError as exc:  # no LQR to hold the end: not controllable
        return None, {"error": str(exc)}
    summary: dict[str, Any] = {"method": problem.describe()}
    solver: list[LimitSolver] = []

    def get_solver() -> LimitSolver:
        if not solver:
            solver.append(LimitSolver(problem))
        return solver[0]

    i1 = plant.unactuated_index[0]
    q = plant.q_names[i1]
    axis = np.eye(2 * plant.n)[i1]
    if progress:
        progress("limit", 0, 3, f"{q}0 from rest")
    along = cached(problem.key, ("axis", i1), lambda: limit_along(get_solver(), axis, lo=0.0, hi=0.25, iters=10))
    if along["note"]:
        summary[f"largest_{q}0_note"] = f"{along['note']} ({along['scale']:g})"
    summary[f"largest_{q}0"] = None if along["note"] else along["scale"]
    above = along["infeasible_above"]
    summary[f"largest_{q}0_bracket"] = [along["scale"], math.inf if above is None else above]
    if progress:
        progress("limit", 1, 3, "the book's condition")
    book = book_direction(plant)
    b = cached(problem.key, ("book",), lambda: limit_along(get_solver(), book, lo=0.0, hi=1.0, iters=8))
    summary["book_ic_scale"] = b["scale"]
    if b["note"]:
        summary["book_ic_note"] = f"{b['note']} (x {b['scale']:g})"
    point = cached_point(problem.key, ("book-point",), lambda: get_solver().point(book)[0])
    summary["book_ic_feasible"] = bool(point["feasible"] or b["scale"] >= 1.0)
    summary["book_ic_program"] = point
    grid = None
    if plan.grid is not None:
        def rows(done: int, total: int) -> None:
            if progress:
                progress("limit", 2, 3, f"2-D grid row {done}/{total}")

        grid = cached_limit_grid(problem, plant.n, plan.grid.index, plan.grid.q_values, plan.grid.p_values,
                                 progress=rows, solver=get_solver)
        summary["grid_share"] = grid.share
        summary["grid"] = plan.grid.describe(plant)
        summary["grid_solves"] = grid.solves
        summary["grid_program_only"] = grid.program_only
    if progress:
        progress("limit", 3, 3, "done")
    # A cached limit costs a file read: say so, or a recertified file's "seconds" reads as the
    # cost of the trajectory optimisation (0.1 s for the cart-pole's 79 solves).
    summary["from_cache"] = not solver
    summary["seconds"] = round(time.perf_counter() - t0, 2)
    return grid, summary


# -- the whole run ----------------------------------------------------------------------
def _config(plan: Plan, request: TuneRequest) -> TuneConfig:
    return TuneConfig(objective=plan.objective, input_limit=plan.input_limit, seed=request.seed,
                      budget=request.budget, dask=request.dask)


def _with_accel(result: TuneResult):
    g = result.gains
    if result.accel_noise is None:
        return g
    return replace(g, accel_noise=float(result.accel_noise))


def _search_note(result: TuneResult, request: TuneRequest, method: str) -> dict:
    note = {"method": method, "seed": request.seed, "budget": request.budget, "evaluations": result.evaluations,
            "population": result.population, "generations": result.generations, "runs": result.runs,
            "seconds": round(result.seconds, 2), **result.evaluation.as_dict()}
    if result.start_evaluation is not None:
        note["start"] = result.start_evaluation.as_dict()
    if result.start is not None:
        note["start_gains"] = result.start.as_dict()
    return note


def run_tune(request: TuneRequest, progress: Progress | None = None) -> dict[str, Any]:
    """Tune (the law and its LQR peer, or the peer alone), certify, write the files asked
    for; the certificate dict (the law's, with the peer's as ``peer`` and the comparison)."""
    t_start = time.perf_counter()
    plan = make_plan(request)
    plant = plan.plant
    box = None
    if request.box:
        from .certificate import default_box

        full = dict(zip(plant.state_names, list(default_box(plant))))
        for k, v in request.box.items():
            if k not in full:
                raise KeyError(f"{plant.name} has no state {k!r} for --box; states: {', '.join(plant.state_names)}")
            full[k] = abs(float(v))
        box = np.array([full[n] for n in plant.state_names])
    if request.reach and plan.objective.kind != "region":
        raise ValueError(f"--reach puts laws in front of a region design; {plant.name}'s objective here is "
                         f"{plan.objective.kind!r} (use --objective region)")
    structure = analyse_structure(plant)
    config = _config(plan, request)
    from .tune import population_plan

    population_plan(request.budget, 8)  # refuses a budget below the minimum before any work
    if request.lqr and not structure.controllable:
        raise ValueError(f"{plant.name}: the linearisation is not controllable, so there is no LQR peer "
                         f"({structure.verdict})")
    searchable = structure.controllable and structure.brockett_ok
    robust_box, robust_note = None, None
    if request.robust:
        from .robust import design_corners, factors_of, parse_parameter_box

        try:
            robust_box = parse_parameter_box(request.robust_box, plant)
        except ValueError as exc:
            raise ValueError(f"--robust-box: {exc}") from None
        if not robust_box.ranges:
            raise ValueError("--robust-box: no parameter is varied")
        if progress:
            progress("robust: the corners the searches are scored on", 0, 1, "")
        corners, scores = design_corners(plant, config, robust_box, request.robust_corners, rig_accel_noise())
        config = replace(config, plant_params=corners)
        robust_note = {"box": robust_box.as_dict(), "corners": [
            {"factors": factors_of(plant, robust_box, np.array(c)), "peer_start_score": sc}
            for c, sc in zip(corners, scores)]}
        if progress:
            progress("robust: the corners the searches are scored on", 1, 1, f"{len(corners)} corners")
    limit_grid, limit_summary = (None, None)
    if request.limit and structure.controllable:
        limit_grid, limit_summary = compute_limit(plan, progress)
    designs: list[tuple[str, str, Any, dict]] = []  # (label, kind, gains, search note)
    if request.certify:
        designs = certified_designs(plant, request.certify)
    elif searchable or request.lqr:
        peer = None
        if request.lqr or request.peer:
            r = peer = tune_lqr(plant, config, progress, accel0=rig_accel_noise())
            peer_gains = _with_accel(r)
            peer_note = _search_note(r, request, "differential evolution over log diag(Q) of a discrete LQR"
                                     + (" and the Kalman filter's acceleration noise"
                                        if plan.objective.scenario.estimator is not None else ""))
            if request.reach and plan.objective.kind == "region":  # the law's structure, for the peer too
                peer_gains, peer_note["reach"] = reach_in_front(plan, request, peer_gains, progress, kind="lqr")
            designs.append(("LQR", "lqr", peer_gains, peer_note))
        if not request.lqr:
            r = tune(plant, config, progress, accel0=rig_accel_noise(), peer=peer)
            if r.gains is None:
                why = ", ".join(sorted(r.evaluation.violations)) if r.evaluation is not None else "none built"
                raise ValueError(f"{plant.name}: the law's search found no gains to certify in {r.evaluations} "
                                 f"evaluations (the best one: {why}); loosen the constraints or the input "
                                 f"limit ({plan.input_limit})")
            note = _search_note(r, request, "differential evolution on the LQR peer's weights (the law's "
                                "linearisation placed on the LQR(Q)'s poles) with the law's own lambda and "
                                "saturation" + (" and the Kalman filter's acceleration noise"
                                                if plan.objective.scenario.estimator is not None else "")
                                + ("; its first population holds Bryson's weights and the peer's best"
                                   if peer is not None and plant.n1 == 1 and plant.n2 == 1 else ""))
            gains = _with_accel(r)
            stages = request.stages or (MAX_AUTO_STAGES if plan.objective.kind == "book" else 1)
            if stages > 1 and (request.stages or r.score < request.chain_target):
                gains, chain_note = design_chain(plan, config, r, request, progress, max_stages=stages)
                gains = _with_accel_value(gains, r.accel_noise)
                note["chain"] = chain_note
            if request.reach and plan.objective.kind == "region" and isinstance(gains, Gains):
                gains, note["reach"] = reach_in_front(plan, request, gains, progress)
            designs.append(("law", "backstepping", gains, note))
    else:
        designs.append(("law", "backstepping", Gains.book(plant),
                        {"method": "none: " + structure.verdict + "; the book's gains are certified as they are",
                         "score": None, "settle_s": None}))
    if request.polish:
        designs = polish_designs(plan, request, designs, progress)
    if request.rest_stage:
        designs = rest_stage_designs(plan, request, designs, progress)
    if request.command:  # how each design was made: its file's commands, then this one
        designs = [(label, kind, gains, {**note, "commands": [*note.get("commands", []), request.command]})
                   for label, kind, gains, note in designs]
    certs: dict[str, dict] = {}
    for label, kind, gains, note in designs:
        def cprog(phase: str, done: int, total: int, what: str, _label=label) -> None:
            if progress:
                progress(f"certificate ({_label})", done, total, what)

        cert = certificate(plant, kind, gains, plan.scenarios, plan.input_limit, box=box, structure=structure,
                           grid=plan.grid, limit=limit_grid, limit_summary=limit_summary, progress=cprog)
        cert["search"] = {**note, "objective": plan.objective.describe(),
                          "constraints": plan.objective.constraints.as_dict(),
                          "scenario": plan.objective.scenario.describe()}
        # a recertified file keeps what its own search was scored on
        cert["search"].update({k: note[k] for k in ("objective", "constraints", "scenario") if k in note})
        if robust_note is not None:
            cert["search"]["robust"] = robust_note
        certs[label] = cert
    if robust_box is not None:
        from .robust import about_the_box, robust_certificate

        def rprog(label: str, done: int, total: int) -> None:
            if progress:
                progress(f"robust certificate ({label})", done, total, "")

        worst = robust_certificate(plant, [(label, kind, gains) for label, kind, gains, _ in designs], robust_box,
                                   samples=request.robust_samples, grid=plan.grid, progress=rprog)
        for label in certs:
            certs[label]["robust"] = {**about_the_box(worst), **worst["controllers"][label]}
    if not request.certify:  # a search: where the shipped files are ahead of it, and what made them
        from .shipped import beside_shipped

        beside = {label: beside_shipped(plant, "lqr" if label == "LQR" else "backstepping", c)
                  for label, c in certs.items()}
        beside = {label: entry for label, entry in beside.items() if entry is not None}
    main_label = "LQR" if request.lqr or all(label == "LQR" for label, *_ in designs) else "law"
    cert = certs[main_label]
    if "LQR" in certs and "law" in certs:
        cert["peer"] = {k: v for k, v in certs["LQR"].items() if not k.startswith("_")}
        cert["comparison"] = comparison(certs["law"], certs["LQR"])
        cert["effort"] = {"law": effort(certs["law"]), "LQR": effort(certs["LQR"])}
        digital = next((sc for sc in plan.scenarios if sc.estimator is not None), None)
        if request.spread > 1 and digital is not None:
            from .certificate import rest_spread

            if progress:
                progress("the figures at rest over sets of starts", 0, 2, "")
            by = {label: rest_spread(plant, kind, gains, digital, plan.input_limit, request.spread)
                  for label, kind, gains, _ in designs}
            if progress:
                progress("the figures at rest over sets of starts", 2, 2, "")
            cert["spread"] = spread_claims(by["law"], by["LQR"])
    if request.out:
        kind = "lqr" if main_label == "LQR" else "backstepping"
        gains = next(g for label, _, g, _ in designs if label == main_label)
        write_controller_file(request.out, plant, kind, gains, _public(cert, drop=("peer",)))
        cert["written_to"] = request.out
    if request.peer_out and "LQR" in certs:
        gains = next(g for label, _, g, _ in designs if label == "LQR")
        write_controller_file(request.peer_out, plant, "lqr", gains, _public(certs["LQR"]))
        cert["peer_written_to"] = request.peer_out
    if not request.certify and beside:
        cert["beside_shipped"] = beside
    cert["tune_seconds"] = round(time.perf_counter() - t_start, 2)
    cert["_certs"] = certs
    return cert


MAX_AUTO_STAGES = 4


def certified_designs(plant: Plant, paths: tuple[str, ...]) -> list[tuple[str, str, Any, dict]]:
    """``rtctl tune --certify``: the designs of controller files, no search; each keeps the
    search note its file's certificate holds (how it was found), marked recertified."""
    import datetime
    import tomllib

    from ..controller.gains import load_controller

    if not 1 <= len(paths) <= 2:
        raise ValueError("--certify takes the law's file and, optionally, its LQR peer's")
    designs = []
    for path in paths:
        kind, gains = load_controller(path, plant)  # GainsError (a ValueError) names the file
        label = "LQR" if kind == "lqr" else "law"
        if any(label == d[0] for d in designs):
            raise ValueError(f"--certify {path}: two {label} files; give the law's, then its LQR peer's")
        search = tomllib.loads(Path(path).read_text()).get("certificate", {}).get("search", {})
        note = dict(search)
        note.setdefault("method", f"none: {path} as it was given")
        note["recertified"] = f"{datetime.date.today().isoformat()}, from {path}"
        designs.append((label, kind, gains, note))
    return designs


def polish_designs(plan: Plan, request: TuneRequest, designs: list[tuple[str, str, Any, dict]],
                   progress: Progress | None = None) -> list[tuple[str, str, Any, dict]]:
    """``--polish``: each design, the law's and the peer's alike, searched once more along its
    loop at rest for the lowest RMS input there (:mod:`rtctl.design.polish`). Both search the
    same coordinates (the closed loop's characteristic polynomial and the filter's noise),
    each around its own loop with the same budget and seed, under the same settling bound:
    the slower of the two designs' settling (a faster one may trade its lead for quiet;
    neither becomes slower than both were). Then each tries the loop the other ends with
    (polished or not), judged as its own candidates are: whatever loop either has or finds,
    both designs get. The search note of each says what it found."""
    from .polish import judged_figures, law_loop, lqr_loop, polish, try_loop
    from .rest_stage import held_bounds

    plant = plan.plant
    digital = next((s for s in plan.scenarios if s.estimator is not None), None)

    def loop_of(kind: str, gains):
        return lqr_loop(plant, gains, plan.objective.scenario, plan.input_limit) if kind == "lqr" else \
            law_loop(plant, gains, plan.objective.scenario, plan.input_limit)

    loops: dict[str, Any] = {}
    whys: dict[str, str] = {}
    for label, kind, gains, _ in designs:
        if plant.n1 != 1 or plant.n2 != 1:
            whys[label] = f"{plant.name} has more than one actuated or unactuated coordinate"
        elif getattr(gains, "accel_noise", None) is None or digital is None:
            whys[label] = "a design without a filter of its own has no RMS input at rest to polish"
        else:
            loop = loop_of(kind, gains)
            if loop is None:
                whys[label] = "a law with integral action (lambda > 0) has a fifth pole the polish does not place"
            else:
                loops[label] = loop
    figures = {label: judged_figures(plant, kind, gains, digital, plan.input_limit)
               for label, kind, gains, _ in designs if label in loops}
    settles = [f["settle_s"] for f in figures.values()]
    settle_max = max(settles) if settles and None not in settles else None
    polished: dict[str, tuple[Any, dict]] = {}
    for label, kind, gains, _ in designs:
        if label in loops:
            # the cart held as tightly at rest, as a rest stage must (a quieter loop may let it wander)
            polished[label] = polish(plant, loops[label], gains, digital, plan.input_limit, plan.grid,
                                     constraints=plan.objective.constraints, settle_max=settle_max,
                                     budget=request.polish_budget, seed=request.seed, label=label,
                                     before=figures[label], extra_bounds=held_bounds(plant, figures[label], digital),
                                     progress=progress)
    # each design's loop after its own polish (polished or as it was): the other may take it
    found = {label: loop_of(kind, polished[label][0]).x0 for label, kind, _, _ in designs if label in polished}
    out = []
    for label, kind, gains, note in designs:
        if label not in loops:
            out.append((label, kind, gains, {**note, "polish": {"kept": False, "why": whys[label]}}))
            continue
        design, pnote = polished[label]
        # the law may take the other's loop with its saturations or without (then at rest it is
        # the LQR's linear loop exactly, recentring included)
        variants = [loops[label]]
        if kind != "lqr" and (any(_last_law(gains).sat) or any(_last_law(gains).hsat)):
            variants.append(law_loop(plant, gains, plan.objective.scenario, plan.input_limit, saturated=False))
        for other, x in found.items():
            if other == label:
                continue
            rms = (pnote["after"] if pnote["kept"] else pnote["before"])["rms_input_at_rest"]
            if progress:
                progress(f"polish ({label}, the {other}'s loop)", 0, len(variants), "")
            cand, attempts = None, []
            for i, variant in enumerate(variants):
                c, t = try_loop(plant, variant, gains, x, digital, plan.input_limit, plan.grid,
                                bounds=pnote["bounds"], rms_to_beat=rms)
                attempts.append({"saturated": i == 0, "kept": c is not None, **t})
                if c is not None:  # a later variant must be quieter still
                    cand, rms = c, t["rms_input_at_rest"]
                if progress:
                    progress(f"polish ({label}, the {other}'s loop)", i + 1, len(variants),
                             "kept" if c is not None else t["why"])
            tried = next((a for a in reversed(attempts) if a["kept"]), attempts[0])
            pnote = {**pnote, "other_loop": {"from": other, **tried, "attempts": attempts}}
            if cand is not None:
                design = cand
                pnote.update(kept=True, after={"rms_input_at_rest": tried["rms_input_at_rest"],
                                               "settle_s": tried["settle_s"], "accel_noise": cand.accel_noise})
                pnote.pop("why", None)
                if "region_share" in tried:
                    pnote["region_share"] = tried["region_share"]
        out.append((label, kind, design, {**note, "polish": pnote}))
    return out


def rest_stage_designs(plan: Plan, request: TuneRequest, designs: list[tuple[str, str, Any, dict]],
                       progress: Progress | None = None) -> list[tuple[str, str, Any, dict]]:
    """``--rest-stage``: each design's chain one stage longer, a quieter controller of its own
    kind behind its last one that takes over near rest (:mod:`rtctl.design.rest_stage`; the
    peer's an LQR, its chain of LQRs), searched alike with the polish's seed and bounds (its
    own budget: few candidates pass all its bounds): settling within the slower of the
    designs', the region no smaller."""
    from .polish import judged_figures
    from .rest_stage import add_rest_stage

    plant = plan.plant
    digital = next((s for s in plan.scenarios if s.estimator is not None), None)
    if digital is None or plant.n1 != 1 or plant.n2 != 1:
        why = ("a scenario without encoders has no RMS input at rest to lower" if digital is None
               else f"{plant.name} has more than one actuated or unactuated coordinate")
        return [(label, kind, gains, {**note, "rest_stage": {"kept": False, "why": why}})
                for label, kind, gains, note in designs]
    figures = {label: judged_figures(plant, kind, gains, digital, plan.input_limit)
               for label, kind, gains, _ in designs if getattr(gains, "accel_noise", None) is not None}
    settles = [f["settle_s"] for f in figures.values()]
    settle_max = max(settles) if settles and None not in settles else None
    out = []
    for label, kind, gains, note in designs:
        if label not in figures:
            out.append((label, kind, gains, {**note, "rest_stage": {
                "kept": False, "why": "a design without a filter of its own has no RMS input at rest to lower"}}))
            continue
        design, rnote = add_rest_stage(plant, gains, digital, plan.objective.scenario, plan.input_limit, plan.grid,
                                       constraints=plan.objective.constraints, settle_max=settle_max,
                                       budget=request.rest_budget, seed=request.seed, label=label,
                                       before=figures[label], progress=progress, kind=kind)
        out.append((label, kind, design, {**note, "rest_stage": rnote}))
    return out


def _last_law(gains) -> Gains:
    """A chain's last stage's law (the one that holds the equilibrium), or the law itself."""
    return gains.stages[-1].gains if hasattr(gains, "stages") else gains


def _with_accel_value(gains, accel: float | None):
    return gains if accel is None else replace(gains, accel_noise=float(accel))


def _chain_kind(kind: str, plan: Plan):
    """What a chain of ``kind`` ("backstepping" or "lqr") is made of: (its kernel, the chain
    from (gains, rho, P) per stage, the family of a front stage in front of a later chain)."""
    from ..controller.kernel import load_kernel
    from .chain import chain_of, lqr_chain_of
    from .families import ChainFamily, LawFamily, LqrChainFamily, LqrFamily
    from .tune import output_bound_searched

    plant = plan.plant
    kernel = load_kernel(plant, kind=kind)
    if kind == "lqr":
        dt = 1.0 / plan.objective.scenario.rate_hz
        return (kernel, lambda stages: lqr_chain_of(stages),
                lambda head, later, accel: LqrChainFamily(LqrFamily(plant, plan.input_limit, dt, digital=False),
                                                          later, accel_noise=accel))
    return (kernel, lambda stages: chain_of(kernel, stages),
            lambda head, later, accel: ChainFamily(LawFamily(plant, head, digital=False, poles=False,
                                                             zero_dynamics_margin=-1.0,
                                                             output_bound=output_bound_searched(plan.objective)),
                                                   later, kernel, accel_noise=accel))


def design_chain(plan: Plan, config: TuneConfig, first: TuneResult, request: TuneRequest,
                 progress: Progress | None, max_stages: int = MAX_AUTO_STAGES,
                 kind: str = "backstepping") -> tuple[Any, dict]:
    """Sequential composition: certify the design's region, search a design of the same
    kind (a law, or an LQR for the peer) in front of it that brings the state there from
    further out, and repeat while the chain falls short of the target (at most MAX_STAGES
    stages). Each stage is the same search, on the chain's score."""
    from ..controller.layout import MAX_STAGES
    from ..controller.lqr import default_state_scales
    from .chain import certify_level, region_matrix
    from .tune import search

    plant = plan.plant
    kernel, build, front_family = _chain_kind(kind, plan)
    scales = default_state_scales(plant)
    sc = plan.objective.scenario
    stages = [(first.gains, math.inf, np.zeros((2 * plant.n, 2 * plant.n)))]
    best_gains, best_score = first.gains, first.score
    history = [{"stages": 1, "score": first.score}]
    label = "LQR chain" if kind == "lqr" else "chain"
    for count in range(2, min(MAX_STAGES, max_stages) + 1):
        head = stages[0][0]
        try:
            P = region_matrix(kernel, head, scales)
        except ValueError as exc:
            history.append({"stages": count, "stopped": f"the first stage has no region: {exc}"})
            break
        buf = kernel.new_buffer(head if len(stages) == 1 else build([(head, math.inf, P)] + stages[1:]),
                                input_limit=plan.input_limit)
        sc_est = sc if first.accel_noise is None else scenario_for(plant, sc, first.accel_noise)
        cert = certify_level(kernel, buf, P, sc_est, rho_hi=1.0)
        if cert.rho <= 0:
            history.append({"stages": count, "stopped": "no sampled level of the first stage's region is certified"})
            break
        stages[0] = (head, cert.rho, P)
        family = front_family(head, build(stages), first.accel_noise)
        r = search(kernel, family, config, progress, phase=f"search ({label}, stage {count})")
        history.append({"stages": count, "score": r.score, "region_rho": cert.rho, "seconds": round(r.seconds, 2),
                        "evaluations": r.evaluations})
        if r.score <= best_score:
            break
        best_gains, best_score = r.gains, r.score
        stages = [(g.gains, g.rho, np.asarray(g.P)) for g in r.gains.stages]
        if plan.objective.kind == "book" and best_score >= request.chain_target:
            break
    return best_gains, {"history": history, "stages": len(getattr(best_gains, "stages", ())) or 1,
                        "score": best_score}


def reach_in_front(plan: Plan, request: TuneRequest, law, progress: Progress | None = None,
                   kind: str = "backstepping") -> tuple[Any, dict]:
    """Sequential composition for the region objective: the design found (quiet at rest,
    fast to settle, under the constraints; the law, or with ``kind="lqr"`` its peer) keeps
    the neighbourhood of the equilibrium it is certified for, and in front of it go the
    designs of the same kind for the axis objective (the largest angle from rest, no
    constraints: they let the cart run and recentre it slowly), designed as their own
    chain with the same search and budget. The composition is kept only when it recovers
    more of the 2-D grid in the scored scenario and reaches at least as far along the axis
    from rest; the note says what it found either way."""
    from ..controller.layout import MAX_STAGES
    from ..controller.lqr import default_state_scales
    from ..sim.region import judged_scenario
    from .certificate import largest_along_axis, regions_2d
    from .chain import certify_level, region_matrix
    from .tune import tune_lqr

    t0 = time.perf_counter()
    plant = plan.plant
    axis_request = replace(request, objective="axis", stages=None, reach=False, out=None, peer_out=None)
    axis_plan = make_plan(axis_request)
    axis_config = _config(axis_plan, axis_request)
    if kind == "lqr":
        first = tune_lqr(plant, axis_config, progress, accel0=rig_accel_noise(), phase="search (reach: the axis LQR)")
    else:
        first = tune(plant, axis_config, progress, accel0=rig_accel_noise(), phase="search (reach: the axis law)")
    front, front_note = design_chain(axis_plan, axis_config, first, axis_request, progress,
                                     max_stages=MAX_STAGES - 1, kind=kind)
    front_stages = ([(st.gains, st.rho, np.asarray(st.P)) for st in front.stages] if hasattr(front, "stages")
                    else [(front, math.inf, np.zeros((2 * plant.n, 2 * plant.n)))])[:MAX_STAGES - 1]
    kernel, build, _ = _chain_kind(kind, plan)
    sc = plan.objective.scenario if law.accel_noise is None else scenario_for(plant, plan.objective.scenario,
                                                                            law.accel_noise)
    P = region_matrix(kernel, law, default_state_scales(plant))
    alone = kernel.new_buffer(build([(law, math.inf, P)]), input_limit=plan.input_limit)
    level = certify_level(kernel, alone, P, sc, rho_hi=1.0)
    what = "LQRs" if kind == "lqr" else "laws"
    note: dict[str, Any] = {"method": f"the axis objective's {what} (their own chain) in front of the "
                                      f"{'LQR' if kind == 'lqr' else 'law'}, which keeps its certified region "
                                      "V <= rho", "front_stages": len(front_stages), "law_rho": level.rho,
                            "evaluations": first.evaluations + sum(h.get("evaluations", 0)
                                                                   for h in front_note["history"])}
    if level.rho <= 0:
        note.update(kept=False, why="no sampled level of the design's region is certified")
        return law, note
    chain = replace(build(front_stages + [(law, level.rho, P)]), accel_noise=law.accel_noise)
    scored = next(s for s in plan.scenarios if (s.estimator is None) == (sc.estimator is None))
    scored = scored if law.accel_noise is None else scenario_for(plant, scored, law.accel_noise)
    figures = {}
    for name, g in (("law", law), ("chain", chain)):
        buf = kernel.new_buffer(g, input_limit=plan.input_limit)
        judged, _ = judged_scenario(kernel, buf, scored)
        share = regions_2d(plant, kind, g, [judged], plan.input_limit, plan.grid)[judged.name]["share"] \
            if plan.grid is not None else 0.0
        reach = largest_along_axis(kernel, buf, plant, judged)
        figures[name] = {"region_share": float(share), "largest_from_rest": float(reach)}
    kept = (figures["chain"]["region_share"] > figures["law"]["region_share"]
            and figures["chain"]["largest_from_rest"] >= figures["law"]["largest_from_rest"])
    note.update(kept=kept, figures=figures, seconds=round(time.perf_counter() - t0, 1))
    return (chain if kept else law), note


def _public(cert: dict, drop: tuple[str, ...] = ()) -> dict:
    return {k: v for k, v in cert.items() if not k.startswith("_") and k not in drop}
