"""``rtctl tune PLANT``: structure checks, the search (or the LQR peer), the certificate
and the gains file, in the order a user reads them."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

import plants
from plants.base import Plant

from ..gains import Gains, LqrGains, write_controller_file
from .certificate import certificate
from .region import Scenario, digital_scenario, exact_scenario
from .structure import analyse_structure
from .tune import TuneConfig, tune, tune_lqr


@dataclass(frozen=True)
class TuneRequest:
    plant: str
    input_limit: tuple[float, ...] | None = None
    box: dict[str, float] | None = None
    seed: int = 0
    budget: int = 600
    lqr: bool = False
    scenario: str = "exact"         # what the search optimises: exact or digital
    duration_s: float | None = None
    out: str | None = None


def scales_for(plant: Plant) -> np.ndarray:
    """Multiples of the book's initial condition the search walks: fine below 0.1 (where
    the book's conditions are far too large), then up to 4x."""
    return np.round(np.concatenate([[0.01, 0.02, 0.03, 0.05, 0.07], np.arange(0.1, 4.0001, 0.1)]), 4)


def run_tune(request: TuneRequest, progress: Callable[[int, int, float], None] | None = None) -> dict[str, Any]:
    """Tune (or design the LQR), certify, write the file if asked; the certificate dict."""
    plant = plants.get(request.plant)
    limit = request.input_limit or plant.input_limit
    box = None
    if request.box:
        full = dict(zip(plant.state_names, _default_box_values(plant)))
        for k, v in request.box.items():
            if k not in full:
                raise KeyError(f"{plant.name} has no state {k!r} for --box; states: {', '.join(plant.state_names)}")
            full[k] = abs(float(v))
        box = np.array([full[n] for n in plant.state_names])
    exact = exact_scenario(plant, request.duration_s)
    digital = digital_scenario(plant, request.duration_s)
    search: Scenario = digital if request.scenario == "digital" else exact
    structure = analyse_structure(plant)
    config = TuneConfig(scenario=search, input_limit=limit, scales=scales_for(plant), seed=request.seed,
                        budget=request.budget)
    search_note: dict[str, Any]
    kind: str
    gains: Gains | LqrGains
    if request.lqr:
        if not structure.controllable:
            raise ValueError(f"{plant.name}: the linearisation is not controllable, so there is no LQR peer "
                             f"({structure.verdict})")
        gains, score, settle = tune_lqr(plant, config)
        kind = "lqr"
        search_note = {"method": "LQR, rho chosen from a grid for the largest recovered scale",
                       "score": score, "settle_s": settle}
    elif not (structure.controllable and structure.brockett_ok):
        kind, gains = "backstepping", Gains.book(plant)
        search_note = {"method": "none: " + structure.verdict + "; the book's gains are certified as they are",
                       "score": None, "settle_s": None}
    else:
        result = tune(plant, config, progress=progress)
        kind, gains = "backstepping", result.gains
        search_note = {"method": "differential evolution from a pole-placement start", "seed": request.seed,
                       "budget": request.budget, "evaluations": result.evaluations, "score": result.score,
                       "settle_s": result.settle_s, "start_gains": result.start.as_dict(),
                       "start_score": result.start_score}
    cert = certificate(plant, kind, gains, [exact, digital], limit, box=box, structure=structure)
    cert["search"] = {**search_note, "scenario": search.describe()}
    if request.out:
        write_controller_file(request.out, plant, kind, gains, cert)
        cert["written_to"] = request.out
    return cert


def _default_box_values(plant: Plant) -> list[float]:
    from .certificate import default_box

    return list(default_box(plant))


def format_certificate(cert: dict[str, Any]) -> str:
    """The certificate as a person reads it."""
    def eigs(pairs: list[list[float]]) -> str:
        return ", ".join(f"{re:.3g}{im:+.3g}j" if abs(im) > 1e-9 else f"{re:.3g}" for re, im in pairs) or "-"

    lines = [
        f"plant            {cert['plant']} ({cert['controller']})",
        f"structure        {cert['verdict']}",
        f"open loop        {eigs(cert['open_loop_eigs'])}",
    ]
    g = cert["gains"]
    if cert["controller"] == "lqr":
        lines.append(f"gains            K = {[[round(v, 4) for v in r] for r in g['K']]} (rho {g['rho']:g})")
    else:
        lines.append(f"gains            K1 = {[[round(v, 4) for v in r] for r in g['K1']]}  "
                     f"K2 = {[[round(v, 4) for v in r] for r in g['K2']]}  c1 = {g['c1']:.4g}  c2 = {g['c2']:.4g}  "
                     f"lambda = {g['lambda']:.4g}")
        lines.append(f"zero dynamics    {eigs(cert['zero_dynamics_eigs'])}")
    lines.append(f"closed loop      {eigs(cert['closed_loop_eigs'])}")
    pm = cert.get("psi_margin")
    if pm:
        axis = "never in the box" if pm["axis_margin"] is None else f"|{cert['roa_estimate']['axis']}| = {pm['axis_margin']:.3g}"
        lines.append(f"psi margin       {pm['margin']:.3g} of the box along the worst ray; on the axis: {axis}; "
                     f"{100 * pm['singular_fraction']:.1f}% of the box singular")
    roa = cert["roa_estimate"]
    axis = roa["axis"]
    for name in ("exact", "digital"):
        r = roa.get(name)
        if r:
            lines.append(f"region ({name:<7}) book IC x {r['book_ic_scale']:.2f};  largest {axis}0 alone "
                         f"{r[f'largest_{axis}0']:.2f}  [{r['scenario']}]")
            if r.get("why"):
                lines.append(f"  beyond, at x {r['beyond_scale']:.3g}: {r['beyond_fails_by']}: {r['why']}")
    floors = {k: v for k, v in (cert.get("quantisation_floor") or {}).items()}
    for name, floor in floors.items():
        text = "none: it fails even 3 counts off the equilibrium" if floor is None else \
            ", ".join(f"{k} {v:.2g}" for k, v in floor.items())
        lines.append(f"quantisation floor ({name}) {text}")
    for name, res in cert["from_book_initial_condition"].items():
        status = f"converged in {res['settle_s']:.2f} s" if res["converged"] else "does not converge"
        stalled = [f"{k}={v['final']:.3g}" for k, v in res["states"].items() if not v["within_tolerance"]]
        extra = f"; not settled: {', '.join(stalled)}" if stalled else ""
        lines.append(f"from book IC     ({name}) {status}, peak input {res['peak_input']:.3g}{extra}")
    s = cert["search"]
    lines.append(f"search           {s['method']}" + (f", {s['evaluations']} evaluations" if "evaluations" in s else ""))
    if cert.get("written_to"):
        lines.append(f"written to       {cert['written_to']}")
    return "\n".join(lines)
