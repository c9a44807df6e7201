"""``rtctl report``: regenerate ``docs/case-studies.md`` and its plots.

For every plant: the structure verdict, the physical limit (trajectory optimisation,
:mod:`rtctl.design.limit`: how far ANY admissible input gets, from rest along the first
unactuated coordinate and along the book's condition), and for the book's gains, the
tuned controller (shipped in ``rtctl/tuned``: a law or a chain of laws) and its LQR
peer, each from the book's initial condition in the exact and the digital scenario:
converged or not, settling time, peak input, the estimated region and its share of the
limit, psi margin -- and, where a controller does not converge from the book's
condition, the largest scaled-down condition that does and what stops it beyond. The
rig's plants get the law-vs-LQR comparison and 2-D regions of attraction
(theta0, theta_dot0) beside the limit's.
"""

from __future__ import annotations

import datetime
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

import plants
from plants.base import Plant

from .controller.gains import Gains, load_controller
from .controller.kernel import load_kernel
from .controller.structure import analyse_structure
from .design.certificate import certificate
from .sim.region import (FLOOR_CAP_POSITION, FLOOR_CAP_VELOCITY, FLOOR_MARGIN, digital_scenario, exact_scenario,
                            floor_within_caps)
from .sim.rollout import simulate


def controllers_for(plant: Plant) -> list[tuple[str, str, Any]]:
    """(label, kind, gains) of the controllers compared for ``plant``."""
    out: list[tuple[str, str, Any]] = [("book", "backstepping", Gains.book(plant))]
    for label, spec in (("tuned", "tuned"), ("LQR", "tuned-lqr")):
        try:
            kind, gains = load_controller(spec, plant)
        except ValueError:
            continue
        out.append((label, kind, gains))
    return out


def _fmt(v: Any, spec: str = ".3g", none: str = "-") -> str:
    return none if v is None else format(v, spec)


def _plot_responses(plant: Plant, runs: list[tuple[str, Any]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    i1 = plant.unactuated_index[0]
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for label, res in runs:
        style = "--" if label.startswith("LQR") else "-"  # the peer dashed: where it and the law coincide, both show
        axes[0].plot(res.t, res.states[:, i1], style, label=label)
        axes[1].plot(res.t, res.states[:, plant.actuated_index[0]], style, label=label)
        axes[2].plot(res.t, res.tau[:, 0], style, label=label, lw=0.8)
    axes[0].set_ylabel(f"{plant.q_names[i1]} [{plant.state_units.get(plant.q_names[i1], '')}]")
    a2 = plant.q_names[plant.actuated_index[0]]
    axes[1].set_ylabel(f"{a2} [{plant.state_units.get(a2, '')}]")
    axes[2].set_ylabel(f"{plant.input_names[0]} [{plant.input_units[0]}]")
    axes[2].set_xlabel("time [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _plot_regions(maps: list[tuple[str, np.ndarray]], q: np.ndarray, p: np.ndarray, path: Path,
                  qname: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(len(maps), 3)
    rows = -(-len(maps) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.6 * rows), sharex=True, sharey=True, squeeze=False)
    limit = next((grid for label, grid in maps if label == "physical limit"), None)
    for ax, (label, grid) in zip(axes.ravel(), maps):
        ax.imshow(grid.T, origin="lower", extent=(q[0], q[-1], p[0], p[-1]), aspect="auto",
                  cmap="Greens" if label != "physical limit" else "Blues", vmin=0, vmax=1.4)
        if limit is not None and label != "physical limit":
            ax.contour(q, p, limit.T.astype(float), levels=[0.5], colors="k", linewidths=0.8)
        ax.set_title(f"{label}: {100 * grid.mean():.0f}% of the grid", fontsize=9)
        ax.set_xlabel(f"{qname}0 [rad]")
    for ax in axes.ravel()[len(maps):]:
        ax.axis("off")
    for ax in axes[:, 0]:
        ax.set_ylabel(f"{qname}_dot0 [rad/s]")
    fig.suptitle("Region of attraction (green: recovered within the rail and 6 N; black line: the physical limit)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plant_section(plant: Plant, fig_dir: Path, rel: str, progress: Callable[[str], None] | None,
                  limit: bool = True) -> tuple[list[str], dict]:
    from .design.run import TuneRequest, compute_limit, make_plan

    structure = analyse_structure(plant)
    scenarios = [exact_scenario(plant), digital_scenario(plant)]
    plan = make_plan(TuneRequest(plant=plant.name))
    limit_grid, limit_summary = None, None
    if limit and structure.controllable:
        if progress:
            progress(f"{plant.name}: the physical limit")
        limit_grid, limit_summary = compute_limit(plan)
    lines = [f"## {plant.title}", "", f"`{plant.name}` (book {plant.book_section}). {structure.verdict}.", ""]
    book_ic = ", ".join(f"{k} = {v:.4g}" for k, v in plant.book_initial_condition.items())
    declared = ", ".join(f"|{name}| <= {v:g} {unit}" for name, v, unit in
                         zip(plant.input_names, plant.input_limit or (), plant.input_units))
    lines += [f"Book's initial condition: {book_ic}. Input limit: {declared or 'none in the book'}"
              f"{' (declared in plants/' + plant.name + '.py)' if declared else ''}.", ""]
    q1 = plant.q_names[plant.unactuated_index[0]]
    if limit_summary and "error" not in limit_summary:
        la = limit_summary.get(f"largest_{q1}0")
        la_text = format(la, ".3f") if la is not None else limit_summary.get(f"largest_{q1}0_note", "-")
        lines += [f"**Physical limit** (any admissible input: {limit_summary['method']}): from rest, "
                  f"|{q1}0| up to {la_text}; along the book's condition up to "
                  f"{limit_summary['book_ic_scale']:.3g} x it"
                  + (f" ({'feasible' if limit_summary['book_ic_feasible'] else 'infeasible'} from the book's condition)")
                  + (f"; {100 * limit_summary['grid_share']:.1f}% of the 2-D grid ({limit_summary['grid']})"
                     if "grid_share" in limit_summary else "") + ".", ""]
    header = ("| controller | from book IC (exact) | from book IC (digital) | peak input | region: x book IC "
              "(exact / digital) | largest " + q1 + "0 alone (exact / digital) | of the limit (exact / digital) "
              "| beyond, fails by | psi margin | zero dynamics |")
    lines += [header, "|" + "---|" * 10]
    certs: dict[str, dict] = {}
    runs = []
    for label, kind, gains in controllers_for(plant):
        if progress:
            progress(f"{plant.name}: {label}")
        cert = certificate(plant, kind, gains, scenarios, plant.input_limit, structure=structure, grid=plan.grid,
                           limit=limit_grid, limit_summary=limit_summary)
        if limit_grid is not None:
            cert["_limit_map"] = limit_grid.feasible
        certs[label] = cert
        fb = cert["from_book_initial_condition"]
        roa = cert["roa_estimate"]
        axis = roa["axis"]

        def outcome(name: str) -> str:
            r = fb[name]
            return f"yes, {r['settle_s']:.2f} s" if r["converged"] else "no"

        pm = cert.get("psi_margin")
        pm_text = "-" if not pm else (f"{pm['margin']:.2f} of box" + (f", at {axis} = {pm['axis_margin']:.2f}" if pm["axis_margin"] is not None else ""))
        zd = ", ".join(f"{re:.3g}" + (f"{im:+.3g}j" if abs(im) > 1e-9 else "") for re, im in cert["zero_dynamics_eigs"]) or "-"
        def share(name: str) -> str:
            v = roa[name].get(f"largest_{axis}0_to_limit")
            return "-" if v is None else f"{100 * v:.0f}%"

        kind_text = label if cert["controller"] != "chain" else f"{label} (chain of {len(cert['gains']['stages'])})"
        lines.append(
            f"| {kind_text} | {outcome('exact')} | {outcome('digital')} | {fb['exact']['peak_input']:.3g} "
            f"| {roa['exact']['book_ic_scale']:.3g} / {roa['digital']['book_ic_scale']:.3g} "
            f"| {roa['exact'][f'largest_{axis}0']:.3f} / {roa['digital'][f'largest_{axis}0']:.3f} "
            f"| {share('exact')} / {share('digital')} "
            f"| {roa['exact']['beyond_fails_by'] or '-'} | {pm_text} | {zd} |"
        )
        kernel = load_kernel(plant, kind=kind)
        buf = kernel.new_buffer(gains, input_limit=plant.input_limit)
        scale = 1.0 if fb["exact"]["converged"] else max(roa["exact"]["book_ic_scale"], 0.0)
        if scale > 0:
            x0 = scale * np.array(plant.initial_state())
            res = simulate(kernel, buf, x0, duration_s=scenarios[0].duration_s, rate_hz=1000.0, internal_hz=5000.0)
            runs.append((f"{label} (x{scale:.3g} book IC)", res))
    lines.append("")
    notes = []
    for label, cert in certs.items():
        fb = cert["from_book_initial_condition"]["exact"]
        roa = cert["roa_estimate"]["exact"]
        if not fb["converged"]:
            if roa["book_ic_scale"] > 0:
                notes.append(f"- **{label}**: does not converge from the book's condition; the largest scaled-down "
                             f"condition that does is {roa['book_ic_scale']:.3g} x the book's. Beyond it, at "
                             f"{roa['beyond_scale']:.3g} x: {roa['beyond_fails_by']}; why: {roa['why']}.")
            else:
                notes.append(f"- **{label}**: converges from no scaled-down book condition down to 0.005 x "
                             f"(fails by: {roa['beyond_fails_by']}; why: {roa['why']}).")
        floor = (cert.get("quantisation_floor") or {}).get("digital", "absent")
        if floor is None:
            notes.append(f"- **{label}**, digital: fails even from 3 counts off the equilibrium (no floor to settle into).")
        elif isinstance(floor, dict):
            widened = {k: v for k, v, base in zip(floor, floor.values(), digital_scenario(plant).tol)
                       if FLOOR_MARGIN * v > base}
            if not floor_within_caps(np.array(list(floor.values()))):
                notes.append(f"- **{label}**, digital: does not hold the equilibrium with encoders: from 3 counts off "
                             "it keeps moving by " + ", ".join(f"{k} {v:.2g}" for k, v in widened.items())
                             + f" (more than {FLOOR_CAP_POSITION:g} or {FLOOR_CAP_VELOCITY:g}/s: judged by the "
                             "fixed tolerance).")
            elif widened:
                notes.append(f"- **{label}**, digital: quantisation floor " + ", ".join(
                    f"{k} {v:.2g}" for k, v in widened.items()) + " (tolerance widened to twice that).")
        if not structure.brockett_ok:
            stalled = {k: v["final"] for k, v in fb["states"].items() if not v["within_tolerance"]}
            settled = [k for k, v in fb["states"].items() if v["within_tolerance"]]
            notes.append(f"- **{label}** achieves: {', '.join(settled) or 'no state'} within tolerance; "
                         f"{', '.join(f'{k} stalls at {v:.3g}' for k, v in stalled.items()) or 'nothing stalls'} "
                         f"after {exact_scenario(plant).duration_s:g} s.")
    lines += notes + ([""] if notes else [])
    if runs:
        fig = fig_dir / f"{plant.name}.png"
        _plot_responses(plant, runs, fig, f"{plant.title}")
        lines += [f"![{plant.name} responses]({rel}/{fig.name})", ""]
    return lines, certs


def rig_comparison(plant: Plant, fig_dir: Path, rel: str, certs: dict[str, dict]) -> list[str]:
    """The shipped controller vs its LQR peer on the rig, with 2-D regions beside the limit's."""
    from .design.certificate_text import comparison

    lines = [f"## The rig ({plant.name}): the shipped controller vs its LQR peer (6 N, cart within +-0.5 m)", ""]
    if "tuned" not in certs or "LQR" not in certs:
        return lines + [f"A shipped controller or its LQR peer is missing: run `rtctl tune {plant.name}`.", ""]
    law, lqr = certs["tuned"], certs["LQR"]
    lines += ["| figure | shipped | LQR peer |", "|---|---|---|"]
    for r in comparison(law, lqr):
        lines.append(f"| {r['figure']} | {_fmt(r['law'], '.4g')} | {_fmt(r['lqr'], '.4g')} |")
    lines.append("")
    maps = []
    for label, cert in (("shipped", law), ("LQR", lqr)):
        for name, grid in (cert.get("_region_maps") or {}).items():
            maps.append((f"{label}, {name}", grid))
    lim = law.get("limit") or {}
    r2 = law.get("regions_2d") or {}
    if maps:
        from .design.certificate import default_grid

        g = default_grid(plant)
        limit_map = _limit_map(law)
        if limit_map is not None:
            maps.append(("physical limit", limit_map))
        fig = fig_dir / f"{plant.name}-regions.png"
        _plot_regions(maps, g.q_values, g.p_values, fig, plant.q_names[g.index])
        lines += [f"Share of the grid ({r2.get('grid', '')}) recovered:", ""]
        lines += [f"- {label}: {100 * grid.mean():.1f}%" for label, grid in maps]
        if lim.get("grid_share") is not None:
            lines += ["", f"The limit's grid is computed by {lim['method']}; where a controller recovers from a point "
                          "the program missed, its own run is the witness and the limit counts the point "
                          f"({r2.get('digital', {}).get('limit_missed_points', 0)} such points digitally for the "
                          "shipped controller)."]
        lines += ["", f"![regions of attraction]({rel}/{fig.name})", ""]
    return lines


def _limit_map(cert: dict) -> np.ndarray | None:
    maps = cert.get("_limit_map")
    return None if maps is None else np.asarray(maps, dtype=bool)


def build_report(out_dir: Path, progress: Callable[[str], None] | None = None,
                 names: tuple[str, ...] | None = None, limit: bool = True) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    fig_dir = out_dir / "case-studies"
    fig_dir.mkdir(exist_ok=True)
    rel = fig_dir.name
    today = datetime.date.today().isoformat()
    lines = [
        "# Case studies: the book's ten plants",
        "",
        f"Generated by `rtctl report --out docs` on {today}; do not edit by hand. Each controller is run from the book's "
        "initial condition in two scenarios: **exact** (1 kHz zero-order hold, exact states) and **digital** "
        "(1 kHz zero-order hold, 2048-count encoders, one period of SENSOR latency, and the runtime's own "
        "estimator, `rtctl.controller.cycle_estimator`, with the controller file's acceleration noise or the rig's default "
        "0.03, started at rest at the first reading). A run "
        "converges when every state is within 0.01 (0.05 for velocities) at the end and stays there; in the "
        "digital case within twice the controller's **quantisation floor** where that is wider (the limit "
        "cycle a few counts of quantisation leave at rest, measured from a run started 3 counts off the "
        "equilibrium; listed under each table where it widens a tolerance; a residual motion over 0.05 rad or m, "
        "or 1 per s, is not a floor). It fails "
        "when it leaves the state limits (the rig's +-0.5 m rail), psi becomes near-singular or it diverges. "
        "'Region: x book IC' is the largest multiple of the book's initial condition recovered along that "
        "direction (every smaller multiple too); 'of the limit' compares the largest initial value of the first "
        "unactuated coordinate alone with the **physical limit**: what any input within the input limit, keeping "
        "the state within its limits and the unactuated angle within +-pi/2, achieves (direct collocation solved "
        "by IPOPT, every point re-simulated; `docs/tuning.md`). The psi margin is the smallest fraction of the "
        "operating box (+-pi/2 rad or +-0.5 m, +-3 per s) at which |det psi| falls to 1% of its nominal value. "
        "Shipped controllers: `rtctl/tuned/`, from `rtctl tune PLANT --out rtctl/tuned/PLANT.toml "
        "--peer-out rtctl/tuned/PLANT-lqr.toml`, the cart-pole's with `--reach`, then `--polish` and "
        "`--rest-stage` (the certificate in each file says how).",
        "",
    ]
    path = out_dir / "case-studies.md"
    # a run on some plants replaces their sections of an existing file; a run on all writes it anew
    partial = names is not None and set(names) != set(plants.NAMES)
    old = path.read_text() if partial and path.is_file() else None

    def write(parts: list[str]) -> None:
        """The file as it stands: what is done so far (the other plants' sections as they were)."""
        text = "\n".join(parts) + "\n"
        path.write_text(merge_sections(old, text) if old is not None else text)

    say = progress or (lambda what: None)
    todo = list(names or plants.NAMES)
    all_certs: dict[str, dict] = {}
    started = time.perf_counter()
    for i, name in enumerate(todo):
        section, certs = plant_section(plants.get(name), fig_dir, rel, progress, limit=limit)
        all_certs[name] = certs
        lines += section
        write(lines)  # each plant as it finishes: an interrupted run keeps what it did
        spent = time.perf_counter() - started
        left = spent / (i + 1) * (len(todo) - i - 1)
        say(f"{i + 1} of {len(todo)} plants written to {path} ({name}, {spent:.0f} s so far"
            + (f"; about {left:.0f} s to go)." if left > 0 else ")."))
    for name in ("cartpole", "crane"):
        if name in all_certs:
            lines += rig_comparison(plants.get(name), fig_dir, rel, all_certs[name])
    write(lines)
    return path


def _sections(text: str) -> tuple[str, list[tuple[str, str]]]:
    """(the part before the first ``## `` heading, [(heading, the section's text), ...])."""
    parts = text.split("\n## ")
    return parts[0], [(part.split("\n", 1)[0], "## " + part) for part in parts[1:]]


def merge_sections(old: str, new: str) -> str:
    """``old`` with each section ``new`` has (by its ``## `` heading) replaced, the others
    kept in place, sections new to ``old`` appended; the header is ``new``'s."""
    header, fresh = _sections(new)
    _, kept = _sections(old)
    fresh_by_heading = dict(fresh)
    merged = [fresh_by_heading.pop(heading, body) for heading, body in kept]
    merged += [body for heading, body in fresh if heading in fresh_by_heading]
    return "\n".join([header.rstrip("\n") + "\n"] + [body.rstrip("\n") + "\n" for body in merged])
