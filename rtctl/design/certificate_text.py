"""A certificate as a person reads it: the figures of the law beside its LQR peer's (the
comparison a tuned file keeps) and the text ``rtctl tune`` prints."""

from __future__ import annotations

from typing import Any

from .certificate import PROBES


def comparison(law: dict, lqr: dict) -> list[dict]:
    """The figures users compare, the law's beside the LQR peer's (same run). A figure a
    certificate lacks (a file's: TOML has no None) is None: never reached."""
    rows = []
    axis = law["roa_estimate"]["axis"]

    def row(name: str, a, b, better: str) -> None:
        rows.append({"figure": name, "law": a, "lqr": b, "better": better})

    for sc in ("exact", "digital", "digital_catch"):
        ra, rb = (law.get("regions_2d") or {}).get(sc), (lqr.get("regions_2d") or {}).get(sc)
        if ra and rb:
            row(f"2-D region share ({sc})", ra["share"], rb["share"], "higher")
            if ra.get("ratio_to_limit") is not None:
                row(f"2-D region / limit ({sc})", ra["ratio_to_limit"], rb["ratio_to_limit"], "higher")
            if sc == "digital":
                row("2-D region, law / LQR (digital)", ra["share"] / rb["share"] if rb["share"] else None, 1.0,
                    "higher")
        if sc == "digital_catch":
            continue
        row(f"largest {axis}0 from rest ({sc})", law["roa_estimate"][sc].get(f"largest_{axis}0"),
            lqr["roa_estimate"][sc].get(f"largest_{axis}0"), "higher")
        pa, pb = law["performance"][sc], lqr["performance"][sc]
        row(f"settling from the book's condition ({sc}) [s]", pa.get("settle_s"), pb.get("settle_s"), "lower")
        if sc == "digital":
            row("RMS input at rest (digital)", pa.get("rms_input_at_rest"), pb.get("rms_input_at_rest"), "lower")
            wander = next((k for k in pa if k.endswith("_wander_at_rest")), None)
            if wander and wander in pb:
                row(f"{wander.replace('_', ' ')}, median of the starts (digital) [m or rad]", pa[wander],
                    pb[wander], "lower")
        off = next(k for k in {**pb, **pa} if k.endswith("_s") and "_offset_at_" in k)
        row(f"{off.replace('_', ' ')} ({sc}) [m or rad]", pa.get(off), pb.get(off), "lower")
        if f"{off}_median" in pa and f"{off}_median" in pb:
            row(f"{off.replace('_', ' ')}, median of {PROBES} probes about it ({sc}) [m or rad]", pa[f"{off}_median"],
                pb[f"{off}_median"], "lower")
        centre = next((k for k in pa if k.endswith("_s") and "_centre_at_" in k), None)
        if centre and centre in pb:
            row(f"{centre.replace('_', ' ')} (the mean about then), median of {PROBES} probes ({sc}) [m or rad]",
                pa[centre], pb[centre], "lower")
        row(f"peak input from the book's condition ({sc})", pa.get("peak_input"), pb.get("peak_input"), "lower")
        sw = next((k for k in {**pb, **pa} if "_stays_below_" in k), None)
        if sw:
            row(f"{sw.replace('_', ' ')} ({sc}) [s]", pa.get(sw), pb.get(sw), "lower")
    row("slowest closed-loop pole [1/s]", law["performance"]["exact"].get("slowest_pole"),
        lqr["performance"]["exact"].get("slowest_pole"), "lower")
    return rows


def effort(cert: dict[str, Any]) -> dict[str, Any]:
    """What one design is and what its searches cost: its structure (a single controller or
    a chain of N) and the candidates every search evaluated (the search, a chain's stages,
    the reach front's, the polish, the rest stage), as its certificate records them."""
    s = cert.get("search") or {}
    stages = len((cert.get("gains") or {}).get("stages") or ()) or 1
    parts = {"search": s.get("evaluations", 0),
             "chain": sum(h.get("evaluations", 0) for h in (s.get("chain") or {}).get("history", [])),
             "reach": (s.get("reach") or {}).get("evaluations", 0),
             "polish": (s.get("polish") or {}).get("evaluations", 0),
             "rest_stage": (s.get("rest_stage") or {}).get("evaluations", 0)}
    return {"structure": "single" if stages == 1 else f"chain of {stages}", "stages": stages,
            "evaluations": sum(parts.values()), "evaluations_by_search": parts}


def spread_claims(law: dict[str, list[float]], lqr: dict[str, list[float]]) -> list[dict[str, Any]]:
    """Each figure at rest over the sets of starts, the law's beside the peer's: in how many
    sets the law is lower, and the claim that holds (a side is lower only when it is lower in
    every set; otherwise the difference is within the spread and no claim is made)."""
    rows = []
    for key, mine in law.items():
        theirs = lqr[key]
        lower = sum(a < b for a, b in zip(mine, theirs))
        claim = "law lower" if lower == len(mine) else "LQR lower" if lower == 0 else "within the spread"
        rows.append({"figure": key, "law": mine, "lqr": theirs, "law_lower_in": lower, "sets": len(mine),
                     "claim": claim})
    return rows


def format_certificate(cert: dict[str, Any]) -> str:
    """The certificate as a person reads it."""
    def eigs(pairs: list[list[float]]) -> str:
        return ", ".join(f"{re:.3g}{im:+.3g}j" if abs(im) > 1e-9 else f"{re:.3g}" for re, im in pairs) or "-"

    def num(v, spec=".3g") -> str:
        return "-" if v is None else format(v, spec)

    lines = [
        f"plant            {cert['plant']} ({cert['controller']})",
        f"structure        {cert['verdict']}",
        f"open loop        {eigs(cert['open_loop_eigs'])}",
    ]
    g = cert["gains"]
    if cert["controller"] in ("lqr", "lqr-chain"):
        lines.append(f"gains            K = {[[round(v, 4) for v in r] for r in g['K']]}")
        if g.get("stages"):
            lines.append(f"chain            {len(g['stages'])} LQRs; the last holds the equilibrium")
    else:
        sat = "".join(f"  {key} = {[round(v, 4) for v in g[key]]}" for key in ("sat", "hsat") if g.get(key))
        lines.append(f"gains            K1 = {[[round(v, 4) for v in r] for r in g['K1']]}  "
                     f"K2 = {[[round(v, 4) for v in r] for r in g['K2']]}  c1 = {g['c1']:.4g}  c2 = {g['c2']:.4g}  "
                     f"lambda = {g['lambda']:.4g}{sat}")
        if g.get("stages"):
            lines.append(f"chain            {len(g['stages'])} stages; the last holds the equilibrium")
        lines.append(f"zero dynamics    {eigs(cert['zero_dynamics_eigs'])}")
    if cert.get("estimator"):
        lines.append(f"estimator        Kalman filter, acceleration noise {cert['estimator']['accel_noise']:.3g} "
                     f"(the runtime runs it unless the rig configuration sets estimator.accel_noise)")
    lines.append(f"closed loop      {eigs(cert['closed_loop_eigs'])}")
    pm = cert.get("psi_margin")
    if pm:
        axis = "never in the box" if pm["axis_margin"] is None else f"|{cert['roa_estimate']['axis']}| = {pm['axis_margin']:.3g}"
        lines.append(f"psi margin       {pm['margin']:.3g} of the box along the worst ray; on the axis: {axis}; "
                     f"{100 * pm['singular_fraction']:.1f}% of the box singular")
    roa = cert["roa_estimate"]
    axis = roa["axis"]
    lim = cert.get("limit") or {}
    for name in ("exact", "digital"):
        r = roa.get(name)
        if r:
            to = r.get(f"largest_{axis}0_to_limit")
            lines.append(f"region ({name:<7}) book IC x {r['book_ic_scale']:.2f};  largest {axis}0 alone "
                         f"{r[f'largest_{axis}0']:.3f}" + (f" ({100 * to:.0f}% of the limit)" if to else "")
                         + f"  [{r['scenario']}]")
            if r.get("why"):
                lines.append(f"  beyond, at x {r['beyond_scale']:.3g}: {r['beyond_fails_by']}: {r['why']}")
    if lim and "error" not in lim:
        missed = [k for k in lim if k.endswith("_witnessed_by_the_controller")]
        if missed:
            lines.append("physical limit   the program missed what the controller's own runs witness: "
                         + ", ".join(f"{k.replace('_witnessed_by_the_controller', '')} >= {lim[k]:.3g}"
                                     for k in missed))
    if lim and "error" not in lim:
        la = lim.get(f"largest_{axis}0")
        lines.append(f"physical limit   largest {axis}0 from rest "
                     f"{format(la, '.3f') if la is not None else lim.get(f'largest_{axis}0_note', '-')}; the book's "
                     f"condition x {lim.get('book_ic_scale', 0):.3g}"
                     + (f"; 2-D grid {100 * lim['grid_share']:.1f}%" if "grid_share" in lim else "")
                     + f"  [{lim['method']}]")
    r2 = cert.get("regions_2d")
    if r2:
        for name in ("exact", "digital", "digital_catch"):
            e = r2.get(name)
            if e:
                extra = "" if e.get("ratio_to_limit") is None else \
                    f" = {100 * e['ratio_to_limit']:.0f}% of the limit's {100 * e['limit_share']:.1f}%"
                lines.append(f"2-D region ({name:<7}) {100 * e['share']:.1f}% of the grid{extra}")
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
    perf = cert.get("performance", {}).get("digital") or cert.get("performance", {}).get("exact")
    if perf:
        off = next(k for k in perf if "_offset_at_" in k)
        sw = next(k for k in perf if "_stays_below_" in k)
        centre = next((k for k in perf if k.endswith("_s") and "_centre_at_" in k), None)
        centred = f" ({centre.replace('_', ' ')} {num(perf[centre], '.2g')})" if centre else ""
        lines.append(f"performance      settle {num(perf['settle_s'], '.2f')} s, {sw.replace('_', ' ')} "
                     f"{num(perf[sw], '.2f')} s, {off.replace('_', ' ')} {num(perf[off], '.2g')}{centred}, "
                     "RMS input at rest "
                     f"{num(perf['rms_input_at_rest'], '.3g')}, slowest pole {perf['slowest_pole']:.3g}  "
                     f"[{'digital' if 'digital' in cert.get('performance', {}) else 'exact'}]")
    s = cert["search"]
    lines.append(f"search           {s['method']}" + (f", {s['evaluations']} evaluations in {s['seconds']:.1f} s"
                                                    if "evaluations" in s else ""))
    if s.get("objective"):
        lines.append(f"  objective      {s['objective']}; constraints {s.get('constraints') or 'none'}")
    pol = s.get("polish")
    if pol:
        if pol.get("kept"):
            b, a = pol["before"], pol["after"]
            lines.append(f"  polish         RMS input at rest {b['rms_input_at_rest']:.4g} -> {a['rms_input_at_rest']:.4g}, "
                         f"settling {num(b['settle_s'], '.3g')} -> {num(a['settle_s'], '.3g')} s, filter's noise "
                         f"{a['accel_noise']:.3g} ({pol['evaluations']} evaluations, {pol['seconds']:.0f} s)")
        else:
            lines.append(f"  polish         not kept: {pol.get('why')}")
        other = pol.get("other_loop")
        if other:
            for a in other.get("attempts", [other]):
                how = "" if a.get("saturated", True) else " without the law's saturation"
                lines.append(f"  polish         the {other['from']}'s loop{how}: "
                             + ("taken" if a["kept"] else f"not taken ({a.get('why')})")
                             + (f", RMS input at rest {a['rms_input_at_rest']:.4g}" if "rms_input_at_rest" in a
                                else ""))
    rest = s.get("rest_stage")
    if rest:
        if rest.get("kept"):
            b, a = rest["before"], rest["after"]
            lines.append(f"  rest stage     RMS input at rest {b['rms_input_at_rest']:.4g} -> {a['rms_input_at_rest']:.4g}, "
                         f"settling {num(b['settle_s'], '.3g')} -> {num(a['settle_s'], '.3g')} s, stage {a['stages']} "
                         f"takes over inside V <= {a['rho']:.3g} ({rest['evaluations']} evaluations, "
                         f"{rest['seconds']:.0f} s)")
            step, wander, off = (rest.get(k, {}) for k in ("step_overshoot", "wander_at_rest", "final_offset"))
            if "after" in step and "after" in wander and "after" in off:
                lines.append(f"  rest stage     wander at rest {wander['before']:.3g} -> {wander['after']:.3g}, centred at "
                             f"10 s about the book's condition {off['before']:.3g} -> {off['after']:.3g}, a step of the "
                             f"set point overshoots {step['before']:.3g} -> {step['after']:.3g}")
        else:
            out = sorted((rest.get("outside") or {}).items(), key=lambda kv: -kv[1])
            names = {"screen": "sets or step"}
            lines.append(f"  rest stage     not kept: {rest.get('why')}"
                         + (f" (of {rest['evaluations']} candidates, outside: "
                            + ", ".join(f"{names.get(k, k)} {n}" for k, n in out) + ")" if out else ""))
    comp = cert.get("comparison")
    if comp:
        lines.append("")
        lines.append(f"{'the law beside its LQR peer (same objective, optimiser and budget)':<58} {'law':>10} {'LQR':>10}")
        if cert.get("peer"):
            mine, theirs = effort(cert), effort(cert["peer"])
            lines.append(f"  {'structure':<56} {mine['structure']:>10} {theirs['structure']:>10}")
            lines.append(f"  {'candidates evaluated, every search':<56} {mine['evaluations']:>10} "
                         f"{theirs['evaluations']:>10}")
        for r in comp:
            lines.append(f"  {r['figure']:<56} {num(r['law'], '.4g'):>10} {num(r['lqr'], '.4g'):>10}")
    for r in cert.get("spread") or ():
        lines.append(f"  {r['figure'].replace('_', ' ')} over {r['sets']} sets of starts: law "
                     f"{min(r['law']):.4g}-{max(r['law']):.4g}, LQR {min(r['lqr']):.4g}-{max(r['lqr']):.4g}; the law "
                     f"lower in {r['law_lower_in']} of {r['sets']}: {r['claim']}")
    if cert.get("written_to"):
        lines.append(f"written to       {cert['written_to']}")
    if cert.get("peer_written_to"):
        lines.append(f"peer written to  {cert['peer_written_to']}")
    if "tune_seconds" in cert:
        lines.append(f"wall time        {cert['tune_seconds']:.1f} s")
    return "\n".join(lines)
