"""``rtctl plot LOG``: states, force and loop lateness of a telemetry log.

One panel per estimated coordinate (the cart's set point drawn under x), the
commanded force, and the wake-up lateness; every axis in its unit. The moment
the loop's mode turns FAULT is a red line through every panel, labelled with
the trip's reason from the log's sidecar (``<stem>.json``: ``"fault": {"reason",
"cycle"}``, written at the end of a run) or "FAULT" when it has none; the
sidecar's ``"events"`` (``{"cycle", "text"}``) are thin grey lines with their text.
"""

from __future__ import annotations

import json
import textwrap
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .runtime.modes import Mode
from .runtime.telemetry import load

REQUIRED = ("cycle", "deadline_ns", "force_cmd", "lateness_us")


def read_sidecar(path: str | Path) -> dict[str, Any]:
    """The log's ``<stem>.json`` (columns, plant, rate, fault, events), or {} when absent or unreadable."""
    p = Path(path)
    stem = p.with_suffix("") if p.suffix in (".f64", ".json", ".npz", ".mat") else p
    try:
        data = json.loads(stem.with_suffix(".json").read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def _units(meta: Mapping[str, Any]) -> dict[str, str]:
    """State units of the log's plant (its sidecar names it), else by the name's look."""
    try:
        import plants

        return dict(plants.get(str(meta.get("plant"))).state_units)
    except (KeyError, ImportError):
        return {}


def _unit_of(name: str, units: Mapping[str, str]) -> str:
    if name in units:
        return units[name]
    return "m" if name in ("x", "y", "z") else "rad"  # the rigs' coordinates: a cart, or angles


def fault_moment(log: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> tuple[int, str] | None:
    """(row, label) where the loop went to FAULT: the first row whose mode is FAULT, else the
    row of the sidecar's fault cycle; None when the run had no fault."""
    fault = meta.get("fault") if isinstance(meta.get("fault"), dict) else None
    label = str(fault.get("reason") or "FAULT") if fault else "FAULT"
    if "mode" in log:
        rows = np.flatnonzero(log["mode"] == int(Mode.FAULT))
        if len(rows):
            return int(rows[0]), label
    if fault and isinstance(fault.get("cycle"), (int, float)):
        rows = np.flatnonzero(log["cycle"] >= fault["cycle"])
        if len(rows):
            return int(rows[0]), label
    return None


def _events(log: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> list[tuple[int, str]]:
    out = []
    events = meta.get("events")
    for event in events if isinstance(events, list) else []:
        if not isinstance(event, dict) or not isinstance(event.get("cycle"), (int, float)):
            continue  # the daemon's summary keeps its events as strings: nothing to place
        rows = np.flatnonzero(log["cycle"] >= event["cycle"])
        if len(rows) and event["cycle"] <= log["cycle"][-1]:
            out.append((int(rows[0]), str(event.get("text", ""))))
    return out


def plot_log(path: str, out: str) -> str:
    """Write the figure of the telemetry log at ``path`` to ``out``; ValueError for a log it cannot plot."""
    import matplotlib.pyplot as plt

    fig = log_figure(path)
    try:
        fig.savefig(out, dpi=100)
    finally:
        plt.close(fig)
    return out


def log_figure(path: str):
    """The matplotlib figure of the telemetry log at ``path`` (the caller closes it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    log = load(path)
    missing = [c for c in REQUIRED if c not in log]
    if missing:
        raise ValueError(f"{path}: not a telemetry log of rtctl daemon: no column {missing[0]!r}")
    if not len(log["cycle"]):
        raise ValueError(f"{path}: the log has no cycles")
    meta = read_sidecar(path)
    units = _units(meta)
    t = (log["deadline_ns"] - log["deadline_ns"][0]) * 1e-9
    positions = [k for k in log if k.startswith("est_") and not k.endswith("_dot")]
    panels = len(positions) + 2
    fig, axes = plt.subplots(panels, 1, figsize=(9, 2.1 * panels), sharex=True, squeeze=False)
    axes = axes[:, 0]
    for ax, key in zip(axes, positions):
        name = key[4:]
        unit = _unit_of(name, units)
        if name == "x" and "ref" in log:
            ax.plot(t, log["ref"], lw=1.2, ls="--", color="0.55", zorder=1, label=f"reference [{unit}]")
        ax.plot(t, log[key], lw=0.8, color="tab:blue", zorder=2, label=f"{name} (estimate) [{unit}]")
        ax.set_ylabel(f"{name} [{unit}]")
    force = axes[-2]
    if "force_raw" in log:
        force.plot(t, log["force_raw"], lw=0.5, color="0.6", label="law's force before the clamp [N]")
    force.plot(t, log["force_cmd"], lw=0.6, color="tab:orange", label="commanded force F [N]")
    force.set_ylabel("F [N]")
    late = axes[-1]
    late.plot(t, log["lateness_us"], lw=0.5, color="tab:green", label="wake-up lateness [us]")
    lateness = log["lateness_us"][np.isfinite(log["lateness_us"])]
    if len(lateness) and np.max(np.abs(lateness)) > 20 * max(abs(float(np.median(lateness))), 10.0):
        late.set_yscale("symlog", linthresh=10)  # the VM's 100 ms stalls beside 20 us wake-ups
    late.set_ylabel("lateness [us]")
    late.set_xlabel("time since the first cycle [s]")
    for row, text in _events(log, meta):
        for ax in axes:
            ax.axvline(t[row], color="0.5", lw=0.6, ls=":", zorder=0)
        axes[0].annotate(textwrap.shorten(text, 40), (t[row], 1.0), xycoords=("data", "axes fraction"),
                         xytext=(2, -2), textcoords="offset points", fontsize=7, color="0.35", va="top",
                         rotation=90)
    fault = fault_moment(log, meta)
    if fault is not None:
        row, label = fault
        for ax in axes:
            ax.axvline(t[row], color="tab:red", lw=1.2, zorder=3)
        right = t[row] > 0.6 * t[-1]  # keep the label inside the figure
        axes[0].annotate("\n".join(textwrap.wrap(f"FAULT at {t[row]:.3f} s: {label}" if label != "FAULT" else
                                                 f"FAULT at {t[row]:.3f} s", 60)),
                         (t[row], 1.0), xycoords=("data", "axes fraction"), xytext=(-4 if right else 4, -4),
                         textcoords="offset points", fontsize=8, color="tab:red", va="top",
                         ha="right" if right else "left",
                         bbox={"boxstyle": "round,pad=0.2", "fc": "white", "ec": "tab:red", "alpha": 0.9}, zorder=5)
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower right", fontsize=7)
    overruns = int(np.sum(log["overrun"])) if "overrun" in log else 0
    title = f"{Path(path).name}: {len(t)} cycles, {overruns} overruns"
    if meta.get("plant"):
        title = f"{meta['plant']} " + title
    fig.suptitle(title)
    fig.tight_layout()
    return fig
