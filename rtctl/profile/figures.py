"""The profile for a person: the table of figures and the OSADL-style histogram plot."""

from __future__ import annotations

from typing import Any

import numpy as np


def plot_histograms(result: dict[str, Any], path: str) -> None:
    """OSADL-style: latency on x, sample count on a log axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4.5))
    edges = np.geomspace(0.1, 1e5, 121)  # microseconds, 20 bins a decade (a spinning wake-up is < 1 us)
    for name, h in result["_histograms"].items():
        values, counts = [], []
        for item in h.get_recorded_iterator():
            values.append(item.value_iterated_to / 1000.0)
            counts.append(item.count_added_in_this_iter_step)
        if values:
            binned, _ = np.histogram(values, bins=edges, weights=counts)
            shown = np.where(binned > 0, binned, np.nan)
            ax.step(np.sqrt(edges[:-1] * edges[1:]), shown, where="mid", label=name.replace("_", " "), lw=1.2)
    ax.set_yscale("log")
    ax.set_xscale("log")
    ax.set_xlabel("latency [us]")
    ax.set_ylabel("samples")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ctx = result["context"]
    ax.set_title(f"rtctl profile at {result['rate_hz']:g} Hz: {ctx['kernel']} {ctx['preemption']}, "
                 f"steal {ctx['steal_s']:.2f} s", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def format_profile(r: dict[str, Any]) -> str:
    """The human-readable table of :func:`profile`'s result."""
    def row(name: str, s: dict[str, float] | None, note: str = "") -> str:
        if not s or not s.get("count"):
            return f"{name:<30} {'-':>8}"
        return (f"{name:<30} " + " ".join(f"{s[k]:>8.1f}" for k in ("p50", "p90", "p99", "p99.9", "max"))
                + f" {int(s['count']):>8}" + (f"  {note}" if note else ""))

    def fmt(v: float | None) -> str:
        return "-" if v is None else f"{v:.2f}x"

    k, late, cpu = r["kernel"], r["wakeup_lateness_us"], r.get("wakeup_cpu_percent", {})

    missed = r.get("wakeup_overruns", {})

    def cpu_of(name: str) -> str:
        text = f"{cpu[name]:.0f}% CPU" if cpu.get(name) is not None else ""
        return text + (f", {missed[name]} more than a period late" if missed.get(name) else "")

    lines = [
        f"kernel ({k['plant']}, {k['controller']}): {k['loop_call_ns']:.0f} ns per cycle from the loop's call site "
        f"(the cycle decision: SENSOR frame -> COMMAND frame, the law included), {k['njit_floor_ns']:.0f} ns "
        f"inside Numba",
        f"{'microseconds':<30} {'p50':>8} {'p90':>8} {'p99':>8} {'p99.9':>8} {'max':>8} {'count':>8}",
        row("wake-up, no RT, sleep", late["without_rt"], cpu_of("plain")),
        row("wake-up, RT, sleep", late.get("with_rt_sleep"), cpu_of("sleep")),
        row(f"wake-up, RT, spin {r['spin_us']:g} us", late.get("with_rt_spin"), cpu_of("spin")),
        row("cyclictest", r["cyclictest"].get("lateness_us") if r["cyclictest"].get("available") else None),
        row("SYNC -> SENSOR", r["io_us"]["sync_to_sensor"]),
        row("SYNC -> SENSOR -> COMMAND", r["io_us"]["sync_to_command"]),
        row("raw ping-pong (same link)", r["io_us"]["raw_ping_pong"]),
        row("  block warm-ups, loop", r["io_us"]["warmup"]["sync_to_command"]),
        row("  block warm-ups, raw", r["io_us"]["warmup"]["raw_ping_pong"]),
    ]
    ratios = r["ratios"]
    if late.get("with_rt_sleep") is None:
        lines.append(f"wake-up p99 / cyclictest p99 = {fmt(ratios['wakeup_p99_vs_cyclictest'])} without RT settings "
                     f"(both; the 1.2x target is for the RT settings: drop --no-rt)")
    else:
        lines.append(f"wake-up p99 / cyclictest p99 = {fmt(ratios['wakeup_p99_vs_cyclictest'])} with the configured "
                     f"loop.wake = {r['wake']!r} (target <= 1.2x); sleep {fmt(ratios.get('wakeup_p99_vs_cyclictest_sleep'))}, "
                     f"spin {fmt(ratios.get('wakeup_p99_vs_cyclictest_spin'))}")
    lines.append(f"SYNC->COMMAND p99 / raw ping-pong p99 = {fmt(ratios['sync_to_command_p99_vs_raw_ping_pong'])} "
                 f"(target <= 1.3x)")
    floor = ratios.get("noise_floor") or {}
    lines.append(f"noise floor (p99 of each baseline's even blocks against its odd ones, larger / smaller): "
                 f"cyclictest {fmt(floor.get('cyclictest_halves_p99_spread'))}, raw ping-pong "
                 f"{fmt(floor.get('raw_ping_pong_halves_p99_spread'))}; one run's ratio is good to about that "
                 "factor (a longer --duration narrows it)")
    if not r["cyclictest"].get("available"):
        lines.append(f"cyclictest not found: {r['cyclictest']['how']}")
    c = r["context"]
    lines.append(f"context: {c['kernel']} ({c['preemption']}), {c['cpus']} CPUs, steal {c['steal_s']:.2f} s in "
                 f"{c['wall_s']:.1f} s, page faults {c['minor_page_faults']} minor / {c['major_page_faults']} major, "
                 f"context switches {c['voluntary_context_switches']} voluntary / {c['involuntary_context_switches']} involuntary")
    rt = c.get("realtime") or {}
    if rt:
        lines.append(f"RT granted: {rt.get('granted')}; refused: {rt.get('refused') or 'nothing'}")
    io = r["io_us"]
    lines.append(f"I/O over {io['transport']}, {io['blocks']} alternating blocks: loop {io['overruns']} overruns, "
                 f"{io['sensor_missing']} SENSOR missing; raw ping-pong {io.get('raw_missing', 0)} replies missing "
                 f"(both left out of their histograms); the first {io['warmup_cycles_per_block']} cycles of every "
                 "block are the warm-up rows, apart")
    rehearsed = "; the cycle rehearsed while spinning" if r.get("rehearse") and r["wake"] == "spin" else ""
    lines.append(f"loop cycles: {io['loop_cycles']}, the law ran in {io['law_cycles']} (after the warm-up rows), "
                 f"{io['decided_on_read']} decided on the SENSOR's bytes as read{rehearsed}")
    return "\n".join(lines)
