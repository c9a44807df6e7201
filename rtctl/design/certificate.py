"""The certificate of a controller: what is known about how far it works.

Collected for ``rtctl tune`` (written into the gains file and printed with
``--json``) and for ``rtctl report``. Keys promised to users: ``plant``,
``controllable``, ``brockett_ok``, ``zero_dynamics_eigs``, ``closed_loop_eigs``,
``psi_margin``, ``roa_estimate``, ``gains``. Eigenvalues are ``[re, im]`` pairs.
``quantisation_floor`` gives, per scenario with encoders, the residual motion of
each state at rest (None: the controller fails even there); those scenarios'
tolerances are widened to twice it when it is within the caps
(``rtctl.design.region.judged_scenario``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from plants.base import Plant

from ..gains import Gains, LqrGains
from ..kernel import load_kernel
from ..rollout import OUTCOME_CONVERGED, rollout_batch
from .diagnosis import diagnose
from .linear import linearise, zero_dynamics_eigs
from .region import Scenario, judged_scenario, psi_margin, recovery
from .structure import StructureReport, analyse_structure
from .tune import book_direction, closed_loop_eigs


# Where the region is probed: multiples of the book's initial condition (fine near 0,
# where the book's conditions are far too large), and the first unactuated coordinate alone.
BOOK_SCALES = np.round(np.concatenate([[0.005, 0.01, 0.02, 0.03, 0.05, 0.07], np.arange(0.1, 5.0001, 0.05)]), 4)
AXIS_VALUES = np.round(np.arange(0.01, 1.5001, 0.01), 4)


def default_box(plant: Plant) -> np.ndarray:
    """Operating box for the psi search: +-pi/2 rad or +-0.5 m, +-3 per second."""
    q = [0.5 if plant.state_units.get(n) == "m" else np.pi / 2 for n in plant.q_names]
    return np.array(q + [3.0] * plant.n)


def _pairs(eigs: np.ndarray) -> list[list[float]]:
    return [[float(z.real), float(z.imag)] for z in np.sort_complex(np.asarray(eigs, dtype=complex))]


def roa_estimate(plant: Plant, kind: str, gains: Gains | LqrGains, scenarios: list[Scenario],
                 input_limit: tuple[float, ...] | None) -> dict[str, Any]:
    """Largest recovered multiple of the book's initial condition, and the largest
    initial angle of the first unactuated coordinate alone, per scenario."""
    kernel = load_kernel(plant, kind=kind)
    buf = kernel.new_buffer(gains, input_limit=input_limit)
    book = book_direction(plant)
    axis = np.zeros(2 * plant.n)
    i1 = plant.unactuated_index[0]
    axis[i1] = 1.0
    out: dict[str, Any] = {"book_initial_condition": dict(zip(plant.state_names, map(float, book))),
                           "axis": plant.q_names[i1]}
    for sc in scenarios:
        along = recovery(kernel, buf, book, sc, BOOK_SCALES)
        alone = recovery(kernel, buf, axis, sc, AXIS_VALUES)
        why = None if along.failure is None else \
            diagnose(kernel, buf, along.failure_scale * book, sc, along.failure)
        out[sc.name] = {"book_ic_scale": along.scale, "settle_s_at_scale": along.settle_s,
                        "beyond_fails_by": along.failure, "beyond_scale": along.failure_scale, "why": why,
                        f"largest_{plant.q_names[i1]}0": alone.scale, "settle_s_at_largest": alone.settle_s,
                        f"beyond_{plant.q_names[i1]}0_fails_by": alone.failure,
                        "scenario": sc.describe()}
    return out


def what_it_achieves(plant: Plant, kind: str, gains: Gains | LqrGains, scenario: Scenario,
                     input_limit: tuple[float, ...] | None) -> dict[str, Any]:
    """From the book's initial condition: the outcome and, per state, where it ends up."""
    from ..rollout import simulate

    kernel = load_kernel(plant, kind=kind)
    buf = kernel.new_buffer(gains, input_limit=input_limit)
    x0 = book_direction(plant)
    outcome = rollout_batch(kernel, buf, x0[None, :], duration_s=scenario.duration_s, rate_hz=scenario.rate_hz,
                            internal_hz=scenario.internal_hz, delay_steps=scenario.delay_steps,
                            state_bound=scenario.state_bound, tol=scenario.tol, estimator=scenario.estimator)[0]
    res = simulate(kernel, buf, x0, duration_s=scenario.duration_s, rate_hz=scenario.rate_hz,
                   internal_hz=scenario.internal_hz, delay_steps=scenario.delay_steps, estimator=scenario.estimator)
    final = res.states[-1]
    return {
        "converged": bool(outcome[0] == OUTCOME_CONVERGED),
        "settle_s": float(outcome[1]) if outcome[0] == OUTCOME_CONVERGED else None,
        "peak_input": float(outcome[2]),
        "stopped_at_s": float(res.t[-1]) if res.t[-1] < scenario.duration_s - 1e-9 else None,
        "states": {name: {"final": float(v), "within_tolerance": bool(abs(v) <= tol)}
                   for name, v, tol in zip(plant.state_names, final, scenario.tol)},
    }


def certificate(plant: Plant, kind: str, gains: Gains | LqrGains, scenarios: list[Scenario],
                input_limit: tuple[float, ...] | None, box: np.ndarray | None = None,
                structure: StructureReport | None = None) -> dict[str, Any]:
    structure = structure or analyse_structure(plant)
    lin = linearise(plant)
    cert: dict[str, Any] = {
        "plant": plant.name,
        "controller": kind,
        "controllable": structure.controllable,
        "controllability_rank": structure.controllability_rank,
        "brockett_ok": structure.brockett_ok,
        "verdict": structure.verdict,
        "input_limit": list(input_limit) if input_limit else None,
        "open_loop_eigs": _pairs(np.linalg.eigvals(lin.A)),
        "gains": gains.as_dict(),
    }
    if kind == "lqr":
        cert["zero_dynamics_eigs"] = []
        cert["closed_loop_eigs"] = _pairs(np.linalg.eigvals(lin.A - lin.B @ np.asarray(gains.K)))
        cert["psi_margin"] = None
    else:
        cert["zero_dynamics_eigs"] = _pairs(zero_dynamics_eigs(plant, np.asarray(gains.K1), np.asarray(gains.K2)))
        cert["closed_loop_eigs"] = _pairs(closed_loop_eigs(plant, gains))
        kernel = load_kernel(plant)
        buf = kernel.new_buffer(gains, input_limit=input_limit)
        box = default_box(plant) if box is None else box
        cert["psi_margin"] = {**psi_margin(kernel, buf, box), "box": dict(zip(plant.state_names, map(float, box)))}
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
    cert["roa_estimate"] = roa_estimate(plant, kind, gains, judged, input_limit)
    cert["from_book_initial_condition"] = {sc.name: what_it_achieves(plant, kind, gains, sc, input_limit)
                                           for sc in judged}
    return cert
